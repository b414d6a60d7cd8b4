"""Every action of a LeverPull environment through the agent's safety filter before the arm, as in
the cooperation loop: a policy trained so learns motions the filter lets through.

The wrapper needs of the env it wraps (duck-typed, so safety imports no simulator): `arm` with
`state()`, `lever_base_x` (where the lever is said to stand), `config` with `action_scale` and
`control_period`, `lever_reading` (the lever as the agent saw it last, with its uncertainty),
`joint_targets` (where the arm is being sent) and `workspace` (the obstacles standing in it). One
filter serves every episode among the same obstacles; a reset moves its lever to the episode's, and
makes a new filter when the env stands among other obstacles (LeverPull's random_obstacles). Each
step's info["safety_applied"] is the action as filtered (a scripted expert steers by it).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from safety.filter import SafetyConfig, SafetyReport, agent_filter, filter_agent_action


class SafetyFilterWrapper(gym.Wrapper):
    def __init__(self, env: gym.Env, solver: str = SafetyConfig.solver):
        super().__init__(env)
        rig = env.unwrapped
        self.solver, self.workspace = solver, rig.workspace
        self.guard = agent_filter(float(rig.lever_base_x), rig.config.action_scale, rig.config.control_period,
                                  solver, rig.workspace)
        self.applied: np.ndarray | None = None  # the last action as filtered, sent to the env
        self.report: SafetyReport | None = None  # and what the filter said of it

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        rig = self.env.unwrapped
        if rig.workspace is not self.workspace:
            self.workspace = rig.workspace
            self.guard = agent_filter(float(rig.lever_base_x), rig.config.action_scale,
                                      rig.config.control_period, self.solver, rig.workspace)
        self.guard.set_lever_base_x(float(rig.lever_base_x))
        self.guard.reset(setpoint=rig.joint_targets)
        self.applied = self.report = None
        return obs, info

    def step(self, action):
        rig = self.env.unwrapped
        action = np.clip(np.asarray(action, dtype=np.float64).reshape(4), -1.0, 1.0)
        self.applied, self.report = filter_agent_action(self.guard, rig.arm.state(), action, rig.lever_reading,
                                                        rig.config.action_scale, rig.config.control_period)
        obs, reward, terminated, truncated, info = self.env.step(self.applied)
        return obs, reward, terminated, truncated, {**info, "safety_applied": self.applied.copy()}
