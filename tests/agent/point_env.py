"""A tiny goal environment for the agent's tests: a point on a plane steered to a goal.

Registered as `test/PointReach-v0` on import, to show the agent trains on any gymnasium goal
environment with the Gymnasium-Robotics API, not only LeverPull."""

import gymnasium as gym
import numpy as np
from gymnasium import spaces

STEPS = 15
REACHED = 0.2


class PointReach(gym.Env):
    def __init__(self):
        box = lambda n: spaces.Box(-2.0, 2.0, shape=(n,), dtype=np.float64)  # noqa: E731
        self.observation_space = spaces.Dict({"observation": box(2), "achieved_goal": box(2),
                                              "desired_goal": box(2)})
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)

    def _obs(self):
        return {"observation": self.point.copy(), "achieved_goal": self.point.copy(), "desired_goal": self.goal.copy()}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.point = np.zeros(2)
        self.goal = self.np_random.uniform(-1.0, 1.0, 2)
        self.steps = 0
        return self._obs(), {}

    def step(self, action):
        self.point = np.clip(self.point + 0.2 * np.clip(action, -1, 1), -2.0, 2.0)
        self.steps += 1
        obs = self._obs()
        success = bool(np.linalg.norm(self.point - self.goal) < REACHED)
        reward = float(self.compute_reward(obs["achieved_goal"], obs["desired_goal"], {}))
        return obs, reward, False, self.steps >= STEPS, {"is_success": success}

    def compute_reward(self, achieved_goal, desired_goal, info):
        return -(np.linalg.norm(np.asarray(achieved_goal) - desired_goal, axis=-1) >= REACHED).astype(float)


if "test/PointReach-v0" not in gym.registry:
    gym.register("test/PointReach-v0", entry_point=PointReach)


class StraightToGoal:
    """The point env's expert: full speed straight at the goal (the demonstrations' tests)."""

    def __init__(self, env):
        self.env = env

    def reset(self, observation):
        pass

    def act(self, observation):
        offset = observation["desired_goal"] - observation["observation"]
        return np.clip(offset / 0.2, -1.0, 1.0)

    def applied(self, action):
        pass


class StandStill(StraightToGoal):
    """An expert that never gets there."""

    def act(self, observation):
        return np.zeros(2)
