"""`mimir/LeverPull-v0`: pull the lever to a goal angle (thesis §3.5), a gymnasium goal environment.

Observation (dict, as Gymnasium-Robotics' goal environments):
  observation   (10) gripper finger position (m), joints 2-4 (rad), lever angle (rad),
                    lever hinge minus tool point along X^W and Z^W (m), joint 2-4 targets minus
                    the measured joints (rad)
  achieved_goal (1) the lever angle as the agent sees it (measured, estimated or by vision)
  desired_goal  (1) the goal angle
Action (4, in [-1, 1]): gripper, joints 2-4. Each step the joint targets move by
action * action_scale rad (never more than max_target_lead from the measured joints) and the
finger target by action * gripper_action_scale * stroke (the
stroke is 0.029 m, so 0.2 moves a finger 5.8 mm a step); joint 1 stays at 0, aligned with the
lever. One step is one control period (default 0.05 s, 20 Hz); an episode is max_episode_steps
steps (default 400 = 20 s, the thesis's length).
The reward comes from what the agent sees (achieved_goal); info["is_success"] is judged on the true
lever angle, so success under noisy eyes means real success.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from models import ArmState, LeverSource, lever, omx, scene
from sim.arm import SimArm
from sim.grasp import CLAMPED_FINGERS, GraspPlanner, perpendicular_pitch

REWARDS = ("sparse", "dense")
VISION = "vision"  # each observation's lever from a rendered end-effector frame through vision.LeverTracker
LOOK_TRIES = 2000  # random poses tried for a view of the markers before a vision episode
LEVER_SOURCES = (LeverSource.MEASURED.value, LeverSource.ESTIMATED.value, VISION)
SETTLE_TIME = 0.3  # s the rig rests after a reset, so episodes start still


@dataclass(frozen=True)
class EstimateNoise:
    """How the `estimated` lever source errs: a stand-in for vision until vision/ measures it."""

    angle_sigma: float = 0.02  # rad, per reading
    angle_bias_sigma: float = 0.015  # rad, drawn once per episode
    position_sigma: float = 0.003  # m, per reading and axis
    position_bias_sigma: float = 0.005  # m, per episode and axis
    dropout: float = 0.1  # chance a reading is lost and the previous one is kept

    def angle_bound(self) -> float:
        """rad an estimate is off by, but for about 0.3 % of readings: 3 sigma of noise and bias."""
        return 3.0 * math.hypot(self.angle_sigma, self.angle_bias_sigma)


@dataclass(frozen=True)
class LeverPullConfig:
    control_period: float = 0.05
    max_episode_steps: int = 400
    action_scale: float = 0.2
    # rad the joint targets may lead the measured joints by: an arm held back (by the lever, the floor)
    # does not wind its targets up without bound (unbounded, the lead reached 2.3 rad under random
    # actions); 0.6 still leaves the push the scripted expert needs against the lever's friction
    max_target_lead: float = 0.6
    gripper_action_scale: float = 0.2
    grip_chance: float = 0.5
    grip_lock_steps: int = 75
    home_noise: float = 0.2
    lever_base_x_range: tuple[float, float] = scene.LEVER_BASE_X_RANGE
    goal_range: tuple[float, float] = (-1.2, 1.2)  # rad: the scripted expert reaches these (README)
    min_goal_change: float = 0.1  # rad between the starting angle and the goal
    reward: str = "sparse"
    lever_source: str = LeverSource.MEASURED.value
    # every action through the agent's safety filter (safety.filter.agent_filter) before the arm, as
    # in the cooperation loop: a policy trained so learns motions the filter lets through
    safety_filter: bool = False
    estimate: EstimateNoise = field(default_factory=EstimateNoise)

    def __post_init__(self) -> None:
        if self.reward not in REWARDS:
            raise ValueError(f"reward {self.reward!r} is not one of {REWARDS}")
        if self.lever_source not in LEVER_SOURCES:
            raise ValueError(f"lever_source {self.lever_source!r} is not one of {LEVER_SOURCES}")
        if not 0.0 <= self.grip_chance <= 1.0:
            raise ValueError(f"grip_chance {self.grip_chance} must be a probability in [0, 1]")
        low, high = self.goal_range
        if not -1.57 <= low < high <= 1.57:
            raise ValueError(f"goal_range {self.goal_range} must lie within the lever's range [-1.57, 1.57] rad")
        for x in self.lever_base_x_range:
            scene.check_lever_base_x(x)
        for name in ("control_period", "action_scale", "gripper_action_scale", "max_target_lead"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.max_episode_steps < 1 or self.grip_lock_steps < 0 or self.home_noise < 0:
            raise ValueError("max_episode_steps must be >= 1, grip_lock_steps and home_noise >= 0")
        if not 0.0 <= self.estimate.dropout < 1.0:
            raise ValueError(f"estimate.dropout {self.estimate.dropout} must be in [0, 1)")

    @classmethod
    def from_toml(cls, path: str | Path) -> "LeverPullConfig":
        """Read the [lever_pull] table (and [lever_pull.estimate]) of a TOML file; absent keys keep
        their defaults (sim/lever_pull.toml lists them all)."""
        path = Path(path)
        try:
            table = tomllib.loads(path.read_text()).get("lever_pull", {})
        except FileNotFoundError:
            raise ValueError(f"config file {path} does not exist; give the path of a TOML file") from None
        except tomllib.TOMLDecodeError as error:
            raise ValueError(f"config file {path} is not valid TOML: {error}") from None
        estimate = table.pop("estimate", {})
        known = {f.name for f in fields(EstimateNoise)}
        if set(estimate) - known:
            raise ValueError(f"{path}: unknown [lever_pull.estimate] key(s) {sorted(set(estimate) - known)}; "
                             f"known: {sorted(known)}")
        for key in ("goal_range", "lever_base_x_range"):
            if key in table:
                table[key] = tuple(table[key])
        try:
            return cls().with_overrides(estimate=EstimateNoise(**estimate), **table)
        except (TypeError, ValueError) as error:
            raise ValueError(f"{path}: {error}") from None

    def with_overrides(self, **overrides) -> "LeverPullConfig":
        known = {f.name for f in fields(self)}
        unknown = set(overrides) - known
        if unknown:
            raise ValueError(f"unknown LeverPull option(s) {sorted(unknown)}; known: {sorted(known)}")
        return replace(self, **overrides)


def _box(n: int, bound: float) -> spaces.Box:
    return spaces.Box(-bound, bound, shape=(n,), dtype=np.float64)


class LeverPullEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}
    observation_names = ("gripper", "joint2", "joint3", "joint4", "lever_angle", "lever_dx", "lever_dz",
                         "joint2_lead", "joint3_lead", "joint4_lead")

    def __init__(self, config: LeverPullConfig | None = None, render_mode: str | None = None, **overrides):
        self.config = (config or LeverPullConfig()).with_overrides(**overrides)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r} is not supported; use 'rgb_array' or None")
        self.render_mode = render_mode
        self.arm = SimArm()
        self.grasps = GraspPlanner(self.arm.model)
        self.observation_space = spaces.Dict({
            "observation": _box(len(self.observation_names), 10.0),  # metres and radians: all far inside
            "achieved_goal": _box(1, math.pi),
            "desired_goal": _box(1, math.pi),
        })
        self.action_space = spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.config.control_period)}
        self._gripper_step = self.config.gripper_action_scale * (omx.GRIPPER_RANGE[1] - omx.GRIPPER_RANGE[0])
        self._steps = 0
        self._target = omx.HOME.copy()
        self._gripper_target = omx.GRIPPER_RANGE[1]
        self._gripper_locked_until = 0
        self._goal = 0.0
        self._seen: tuple[float, np.ndarray] | None = None
        self._eyes = None  # the vision source's estimator, made on first use
        self._guard = None  # the safety filter, when config.safety_filter
        self._angle_bias = 0.0
        self._position_bias = np.zeros(3)

    # --- gymnasium API -------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        cfg = self.config
        rng = self.np_random
        base_x = float(options.pop("lever_base_x", rng.uniform(*cfg.lever_base_x_range)))
        start_angle = float(options.pop("lever_angle", rng.uniform(*cfg.goal_range)))
        goal = options.pop("goal", None)
        start_on_lever = options.pop("start_on_lever", None)
        if options:
            raise ValueError(f"unknown reset option(s) {sorted(options)}; known: lever_base_x, lever_angle, "
                             f"goal, start_on_lever")
        self._goal = self._check_goal(goal) if goal is not None else self._draw_goal(start_angle)
        if start_on_lever is None:
            start_on_lever = bool(rng.random() < cfg.grip_chance)

        self.arm.reset(omx.HOME, omx.GRIPPER_RANGE[1], start_angle, lever_base_x=base_x)
        if cfg.lever_source == VISION:
            self._look(start_angle, base_x)
        q = self._grip_start(start_angle) if start_on_lever else None
        start_on_lever = q is not None  # no collision-free grasp at this angle: start from home
        if start_on_lever:
            fingers = CLAMPED_FINGERS
        else:
            q = omx.HOME.copy()
            q[1:] += rng.normal(0.0, cfg.home_noise, size=3)
            q = np.clip(q, omx.LOWER, omx.UPPER)
            fingers = omx.GRIPPER_RANGE[1]
        self.arm.reset(q, fingers, start_angle)
        self._gripper_target = omx.GRIPPER_RANGE[0] if start_on_lever else omx.GRIPPER_RANGE[1]
        self.arm.grip(self._gripper_target)
        self.arm.advance(SETTLE_TIME)
        self._target = self.arm.state().q.copy()
        self._target[0] = 0.0
        if cfg.safety_filter:
            from safety.filter import agent_filter  # Drake: only this option needs it

            self._guard = agent_filter(base_x, cfg.action_scale, cfg.control_period)
            self._guard.reset(setpoint=self._target)
        self._gripper_locked_until = cfg.grip_lock_steps if start_on_lever else 0
        self._steps = 0
        self._seen = None
        est = cfg.estimate
        self._angle_bias = float(rng.normal(0.0, est.angle_bias_sigma))
        self._position_bias = rng.normal(0.0, est.position_bias_sigma, size=3)
        return self._observation(), self._info(start_on_lever=start_on_lever)

    def step(self, action):
        action = np.clip(np.asarray(action, dtype=np.float64).reshape(4), -1.0, 1.0)
        cfg = self.config
        state = self.arm.state()
        if self._guard is not None:
            from safety.filter import filter_agent_action

            action, _ = filter_agent_action(self._guard, state, action, self._seen[0],
                                            cfg.action_scale, cfg.control_period, self.lever_uncertainty)
        measured = state.q[1:]
        target = np.clip(self._target[1:] + action[1:] * cfg.action_scale,
                         measured - cfg.max_target_lead, measured + cfg.max_target_lead)
        self._target[1:] = np.clip(target, omx.LOWER[1:], omx.UPPER[1:])
        if self._steps >= self._gripper_locked_until:
            self._gripper_target = float(np.clip(self._gripper_target + action[0] * self._gripper_step,
                                                 *omx.GRIPPER_RANGE))
        self.arm.move(self._target, cfg.control_period)
        self.arm.grip(self._gripper_target)
        self.arm.advance(cfg.control_period)
        self._steps += 1
        obs = self._observation()
        info = self._info()
        reward = float(self.compute_reward(obs["achieved_goal"], obs["desired_goal"], info))
        truncated = self._steps >= cfg.max_episode_steps
        return obs, reward, False, truncated, info

    @property
    def lever_uncertainty(self) -> float:
        """rad the lever angle the agent sees may be off by: what the safety filter allows for. The
        estimated model stands in for vision too, until vision's own errors are fitted."""
        if self.config.lever_source == LeverSource.MEASURED.value:
            return 0.0  # half a count (0.12 deg) moves the handle's tip 0.2 mm: d_safe covers it
        return self.config.estimate.angle_bound()

    def compute_reward(self, achieved_goal, desired_goal, info):
        """Vectorised reward: sparse (thesis eq. 3.3) or dense (eq. 3.2).

        The dense reward also needs the tool-to-lever distance: info["ee_lever_distance"] from one
        info dict, or an array of info dicts (as HER relabelling passes them)."""
        error = np.abs(np.asarray(achieved_goal, dtype=float) - np.asarray(desired_goal, dtype=float)).max(axis=-1)
        if self.config.reward == "sparse":
            return -(error > lever.SUCCESS_THRESHOLD).astype(np.float64)
        return -1.0 - error - _ee_lever_distance(info, np.shape(error))

    def render(self):
        if self.render_mode == "rgb_array":
            return self.arm.render(scene.OPERATOR_CAMERA)
        return None

    def close(self):
        self.arm.close()

    # --- pieces ----------------------------------------------------------------------------
    def _check_goal(self, goal: float) -> float:
        low, high = self.config.goal_range
        if not low <= float(goal) <= high:
            raise ValueError(f"goal {goal} rad is outside the reachable goal range [{low}, {high}] rad")
        return float(goal)

    def _draw_goal(self, start_angle: float) -> float:
        low, high = self.config.goal_range
        while True:
            goal = float(self.np_random.uniform(low, high))
            if abs(goal - start_angle) >= self.config.min_goal_change:
                return goal

    def _grip_start(self, angle: float) -> np.ndarray | None:
        found = self.grasps.configuration(angle, perpendicular_pitch(angle), fingers=CLAMPED_FINGERS)
        if found is None:
            return None
        q, _ = found
        return None if abs(q[0]) > 1e-6 else q

    def _lever_seen(self) -> tuple[float, np.ndarray]:
        """The lever angle and hinge position as the chosen source reports them."""
        reading = self.arm.lever_reading(LeverSource.MEASURED)
        if self.config.lever_source == LeverSource.MEASURED.value:
            return reading.angle, reading.position
        if self.config.lever_source == VISION:
            return self._lever_by_vision()
        est, rng = self.config.estimate, self.np_random
        if self._seen is not None and rng.random() < est.dropout:
            return self._seen
        angle = self.arm.lever_angle() + self._angle_bias + rng.normal(0.0, est.angle_sigma)
        position = reading.position + self._position_bias + rng.normal(0.0, est.position_sigma, size=3)
        return float(angle), position

    def _tracker(self):
        if self._eyes is None:
            from vision.tracker import LeverTracker  # only this source needs OpenCV's ArUco and rendering

            self._eyes = LeverTracker()
        return self._eyes

    def _frame(self) -> np.ndarray:
        size = self._tracker().estimator.intrinsics
        return self.arm.render(scene.EE_CAMERA, size.width, size.height)

    def _look(self, angle: float, base_x: float) -> None:
        """Before a vision episode the arm looks at the lever from a pose that shows all its
        markers (as the thesis's operator did before handing over); a lever leaning toward the arm
        by more than about 30 deg shows them from nowhere, and the episode starts unseen."""
        from vision.bench import place_in_view

        tracker = self._tracker()
        tracker.reset()
        if place_in_view(self.arm, self.np_random, tracker.estimator.intrinsics.matrix(), angle, base_x,
                         tries=LOOK_TRIES) is not None:
            tracker.update(self._frame(), self.arm.state())

    def _lever_by_vision(self) -> tuple[float, np.ndarray]:
        """What the tracker makes of the lever this step (camera, grip or its last reading); before
        it has any, the model's nominal lever (upright, at the model's hinge)."""
        from vision.bench import any_marker_may_show

        tracker = self._tracker()
        if any_marker_may_show(self.arm, tracker.estimator.intrinsics.matrix()):
            seen = tracker.update(self._frame(), self.arm.state())
        else:  # nothing to see: spare the render, the tracker still follows a held handle
            seen = tracker.update(None, self.arm.state())
        if seen is None:
            return 0.0, scene.lever_base_position()
        return seen.angle, seen.position

    def _observation(self) -> dict:
        self._seen = self._lever_seen()
        return observe(self.arm.state(), *self._seen, self.arm.tool_position(), self._goal, self._target)

    def _info(self, **extra) -> dict:
        true_angle = self.arm.lever_angle()
        return {
            "is_success": bool(abs(true_angle - self._goal) <= lever.SUCCESS_THRESHOLD),
            "lever_angle": true_angle,
            "goal": self._goal,
            "ee_lever_distance": float(np.linalg.norm(self.arm.lever_base - self.arm.tool_position())),
            "collisions": [(c.arm_geom, c.touches.value) for c in self.arm.collisions()],
            **extra,
        }


def observe(state: ArmState, lever_angle: float, lever_position: np.ndarray, tool_position: np.ndarray,
            goal: float, joint_targets: np.ndarray) -> dict:
    """LeverPull's observation from the arm's state, the lever as seen and the joint targets the arm
    is being sent to: the one layout the env, and the cooperation loop feeding a policy on the live
    rig, both use. The targets' lead over the measured joints is part of it: an arm held back by the
    lever or the floor has targets ahead of it, and an agent that could not see them would act on a
    state it only half knows."""
    relative = np.asarray(lever_position, dtype=float) - np.asarray(tool_position, dtype=float)
    lead = np.asarray(joint_targets, dtype=float)[1:] - state.q[1:]
    return {
        "observation": np.array([state.gripper, *state.q[1:], lever_angle, relative[0], relative[2], *lead]),
        "achieved_goal": np.array([lever_angle]),
        "desired_goal": np.array([goal]),
    }


def _ee_lever_distance(info, shape) -> np.ndarray:
    if isinstance(info, dict):
        distance = np.asarray(info["ee_lever_distance"], dtype=float)
    elif info is not None and len(info) > 0:
        distance = np.array([i["ee_lever_distance"] for i in np.ravel(info)], dtype=float)
    else:
        raise ValueError("the dense reward needs info['ee_lever_distance'] (the info dicts of the steps)")
    return distance.reshape(shape) if distance.size == int(np.prod(shape)) else distance
