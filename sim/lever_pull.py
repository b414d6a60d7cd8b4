"""LeverPull: pull the lever to a goal angle (thesis §3.5), a gymnasium goal environment on the
simulated rig. Its observation, action, period, success rule and rewards are the task contract
(models.task); what it adds is the rig: the arm's start, the lever's placement and physics, and
the lever as the agent sees it, from a source it is handed (sim.lever_sources; the application
builds the vision source and, when asked, wraps the env in the safety filter).

One step is one control period (default 0.05 s, 20 Hz); an episode is max_episode_steps steps
(default 400 = 20 s, the thesis's length). The reward comes from what the agent sees
(achieved_goal); info["is_success"] is judged on the true lever angle, so success under noisy eyes
means real success.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from models import AGENT_LEVER_SOURCES, LeverReading, LeverSource, omx, scene, task
from models.config import from_table, read_toml
from models.errors import InvalidValue, check_fields
from models.lever import CLAMPED_FINGERS, GOAL_RANGE, LEVER_RANGE
from models.workspace import EMPTY, Workspace, read_scene
from sim.arm import RESET_REST, SimArm, check_workspace
from sim.grasp import GraspPlanner, perpendicular_pitch
from sim.lever_sources import EstimatedLever, EstimateNoise, LeverSensor, MeasuredLever
from sim.scenes import random_scene
from sim.variation import DrawnRig, RigVariation

JOINT_LOWER, JOINT_UPPER = omx.LOWER.tolist(), omx.UPPER.tolist()  # as floats, for the step's arithmetic
START_DRAWS = 100  # draws of a start from home before it falls back to home itself
# m a start keeps from the workspace's obstacles: beyond the safety filter's d_safe (12 mm), so no
# episode begins inside the margin the filter keeps
START_CLEARANCE = 0.02


@dataclass(frozen=True)
class LeverPullConfig:
    control_period: float = task.CONTROL_PERIOD
    max_episode_steps: int = task.EPISODE_STEPS
    action_scale: float = task.ACTION_SCALE
    # rad the joint targets may lead the measured joints by: an arm held back (by the lever, the floor)
    # does not wind its targets up without bound (unbounded, the lead reached 2.3 rad under random
    # actions); 0.6 still leaves the push the scripted expert needs against the lever's friction
    max_target_lead: float = 0.6
    gripper_action_scale: float = task.GRIPPER_ACTION_SCALE
    grip_chance: float = 0.5
    grip_lock_steps: int = 75
    home_noise: float = task.HOME_NOISE
    lever_base_x_range: tuple[float, float] = scene.LEVER_BASE_X_RANGE
    goal_range: tuple[float, float] = GOAL_RANGE
    min_goal_change: float = 0.1  # rad between the starting angle and the goal
    reward: str = "sparse"
    lever_source: str = LeverSource.MEASURED.value  # what the agent sees the lever by (AGENT_LEVER_SOURCES)
    estimate: EstimateNoise = field(default_factory=EstimateNoise)  # how the `estimated` source errs
    scene: str = ""  # a scene file of obstacles (models.workspace); "": the rig as models/rig.xml has it
    # each episode among a new random cluttered scene (sim.scenes) about the lever where it stands
    random_obstacles: bool = False
    variation: RigVariation = field(default_factory=RigVariation)  # a rig unlike the model, drawn each episode

    def __post_init__(self) -> None:
        check_fields(self, "LeverPull option")
        if not isinstance(self.estimate, EstimateNoise):
            raise InvalidValue(f"LeverPull option estimate must be a table of {EstimateNoise.__name__} fields")
        if not isinstance(self.variation, RigVariation):
            raise InvalidValue(f"LeverPull option variation must be a table of {RigVariation.__name__} fields")
        if self.reward not in task.REWARDS:
            raise InvalidValue(f"reward {self.reward!r} is not one of {task.REWARDS}")
        if self.lever_source not in AGENT_LEVER_SOURCES:
            raise InvalidValue(f"lever_source {self.lever_source!r} is not one of {AGENT_LEVER_SOURCES}")
        if not 0.0 <= self.grip_chance <= 1.0:
            raise InvalidValue(f"grip_chance {self.grip_chance} must be a probability in [0, 1]")
        low, high = self.goal_range
        if not -LEVER_RANGE <= low < high <= LEVER_RANGE:
            raise InvalidValue(f"goal_range {self.goal_range} must lie within the lever's range "
                             f"[-{LEVER_RANGE}, {LEVER_RANGE}] rad")
        for x in self.lever_base_x_range:
            scene.check_lever_base_x(x)
        for name in ("control_period", "action_scale", "gripper_action_scale", "max_target_lead"):
            if getattr(self, name) <= 0:
                raise InvalidValue(f"{name} must be positive, got {getattr(self, name)}")
        if self.max_episode_steps < 1 or self.grip_lock_steps < 0 or self.home_noise < 0:
            raise InvalidValue("max_episode_steps must be >= 1, grip_lock_steps and home_noise >= 0")
        if self.random_obstacles and self.scene:
            raise InvalidValue(f"give a scene ({self.scene}) or random_obstacles, not both")
        if not 0.0 <= self.min_goal_change <= (high - low) / 2:
            raise InvalidValue(f"min_goal_change {self.min_goal_change} rad cannot be met from every start in "
                               f"goal_range {self.goal_range}: give at most half its width, {(high - low) / 2:.3f} rad")

    @classmethod
    def from_toml(cls, path: str | Path) -> "LeverPullConfig":
        """Read the [lever_pull] table (and [lever_pull.estimate]) of a TOML file; absent keys keep
        their defaults (`mimir options` lists them all)."""
        return cls.from_table(read_toml(path).get("lever_pull", {}), str(path))

    @classmethod
    def from_table(cls, table: dict, where: str = "config") -> "LeverPullConfig":
        """The config from a [lever_pull] table already read; `where` names it in errors."""
        try:
            return from_table(cls, table, "[lever_pull]")
        except InvalidValue as error:
            raise InvalidValue(f"{where}: {error}") from None

    def with_overrides(self, **overrides) -> "LeverPullConfig":
        """This config with `overrides`, as a TOML table or JSON gives them too: lists for the ranges,
        a table for `estimate`."""
        return from_table(type(self), overrides, "LeverPull option", base=self)


def lever_sensor(config: LeverPullConfig) -> LeverSensor:
    """The source a config names, for the sources sim has itself."""
    if config.lever_source == LeverSource.MEASURED.value:
        return MeasuredLever()
    if config.lever_source == LeverSource.ESTIMATED.value:
        return EstimatedLever(config.estimate)
    raise InvalidValue(f"the {config.lever_source!r} lever source needs cameras: make the env with "
                       f"gymnasium.make('mimir/LeverPull-v0', lever_source={config.lever_source!r}) after "
                       f"importing mimir.envs, which builds it")


def _box(n: int, bound: float) -> spaces.Box:
    return spaces.Box(-bound, bound, shape=(n,), dtype=np.float64)


class LeverPullEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}
    observation_names = task.OBSERVATION_NAMES

    def __init__(self, config: LeverPullConfig | None = None, render_mode: str | None = None,
                 sensor: LeverSensor | None = None, workspace: Workspace | None = None, **overrides):
        """`workspace`: the obstacles, instead of those of the config's scene file."""
        self.config = (config or LeverPullConfig()).with_overrides(**overrides)
        self.workspace = workspace if workspace is not None else (
            read_scene(self.config.scene) if self.config.scene else EMPTY)
        self._lever_x_range = ((self.workspace.lever_x, self.workspace.lever_x) if self.workspace.lever_x is not None
                               else self.config.lever_base_x_range)
        self.sensor = sensor or lever_sensor(self.config)
        if self.sensor.name != self.config.lever_source:
            raise InvalidValue(f"the env was handed the {self.sensor.name!r} lever source but its config names "
                               f"{self.config.lever_source!r}")
        if render_mode not in (None, "rgb_array"):
            raise InvalidValue(f"render_mode {render_mode!r} is not supported; use 'rgb_array' or None")
        self.render_mode = render_mode
        self.arm = SimArm(workspace=self.workspace)
        check_workspace(self.workspace, list(np.linspace(*self._lever_x_range, 6)), self.arm)
        self.grasps = GraspPlanner(self.arm.model)
        self.observation_space = spaces.Dict({
            "observation": _box(len(self.observation_names), 10.0),  # metres and radians: all far inside
            "achieved_goal": _box(1, math.pi),
            "desired_goal": _box(1, math.pi),
        })
        self.action_space = spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.config.control_period)}
        self._gripper_step = task.gripper_step(self.config.gripper_action_scale)
        self._steps = 0
        self._target = omx.HOME.copy()
        self._gripper_target = omx.GRIPPER_RANGE[1]
        self._gripper_locked_until = 0
        self._goal = 0.0
        self._seen: LeverReading | None = None
        self._scenes_drawn = 0
        self.rig: DrawnRig | None = None  # how this episode's rig differs from the model (None: it does not)
        self._told_x = float(self.arm.lever_base[0])  # where the lever is said to stand
        self._sent: deque = deque(maxlen=1)  # commands on their way to the arm: the latency's queue

    # --- gymnasium API -------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        cfg = self.config
        rng = self.np_random
        base_x = float(options.pop("lever_base_x", rng.uniform(*self._lever_x_range)))
        start_angle = float(options.pop("lever_angle", rng.uniform(*cfg.goal_range)))
        goal = options.pop("goal", None)
        start_on_lever = options.pop("start_on_lever", None)
        rig = options.pop("rig", None)
        if options:
            raise InvalidValue(f"unknown reset option(s) {sorted(options)}; known: lever_base_x, lever_angle, "
                             f"goal, start_on_lever, rig")
        self._goal = self._check_goal(goal) if goal is not None else self._draw_goal(start_angle)
        if cfg.random_obstacles:
            self._stand_among(random_scene(rng, base_x, self._scenes_drawn))
            self._scenes_drawn += 1
        base_x = self._vary(rig if rig is not None else cfg.variation.draw(rng) if cfg.variation.varies else None,
                            base_x)
        if start_on_lever is None:
            start_on_lever = bool(rng.random() < cfg.grip_chance)

        self.arm.reset(omx.HOME, omx.GRIPPER_RANGE[1], start_angle, lever_base_x=base_x)
        self.sensor.start(self.arm, rng)
        q = self._grip_start(start_angle) if start_on_lever else None
        start_on_lever = q is not None  # no collision-free grasp at this angle: start from home
        if start_on_lever:
            fingers = CLAMPED_FINGERS
        else:
            q, fingers = self._home_start(), omx.GRIPPER_RANGE[1]
        self.arm.reset(q, fingers, start_angle)
        self._gripper_target = omx.GRIPPER_RANGE[0] if start_on_lever else omx.GRIPPER_RANGE[1]
        self.arm.grip(self._gripper_target)
        self.arm.advance(RESET_REST)
        self._target = self.arm.state().q.copy()
        self._target[0] = 0.0
        self._sent = deque([(self._target.copy(), self._gripper_target)] * (self._latency() + 1),
                           maxlen=self._latency() + 1)
        self._gripper_locked_until = cfg.grip_lock_steps if start_on_lever else 0
        self._steps = 0
        self._seen = None
        return self._observation(), self._info(start_on_lever=start_on_lever)

    def step(self, action):
        cfg = self.config
        # in Python floats: on four numbers numpy's per-call overhead is most of the work
        action = [min(max(value, -1.0), 1.0) for value in _finite_action(action)]
        measured, target = self.arm.joint_positions().tolist(), self._target.tolist()
        for i in (1, 2, 3):
            lead = min(max(target[i] + action[i] * cfg.action_scale, measured[i] - cfg.max_target_lead),
                       measured[i] + cfg.max_target_lead)
            target[i] = min(max(lead, JOINT_LOWER[i]), JOINT_UPPER[i])
        self._target = np.array(target)
        if self._steps >= self._gripper_locked_until:
            low, high = omx.GRIPPER_RANGE
            self._gripper_target = min(max(self._gripper_target + action[0] * self._gripper_step, low), high)
        self._sent.append((self._target, self._gripper_target))
        target, gripper = self._sent[0]  # what reaches the arm now: sent latency steps ago
        self.arm.follow(target, cfg.control_period)  # within the limits: clipped above
        self.arm.grip(gripper)
        self.arm.advance(cfg.control_period)
        self._steps += 1
        obs = self._observation()
        info = self._info()
        reward = float(task.reward(cfg.reward, self._seen.angle, self._goal, info["ee_lever_distance"]))
        truncated = self._steps >= cfg.max_episode_steps
        return obs, reward, False, truncated, info

    @property
    def lever_reading(self) -> LeverReading | None:
        """The lever as the agent saw it in the latest observation."""
        return self._seen

    @property
    def lever_base_x(self) -> float:
        """Where the lever is said to stand (m): on a varied rig its hinge may be off from here."""
        return self._told_x

    @property
    def joint_targets(self) -> np.ndarray:
        """Where the arm's joints are being sent (rad)."""
        return self._target.copy()

    def compute_reward(self, achieved_goal, desired_goal, info):
        """Vectorised reward (models.task.reward). The dense reward also needs the tool-to-lever
        distance: info["ee_lever_distance"] from one info dict, or an array of info dicts (as HER
        relabelling passes them)."""
        distance = None
        if self.config.reward == "dense":
            distance = _ee_lever_distance(info, np.shape(task.goal_error(achieved_goal, desired_goal)))
        return task.reward(self.config.reward, achieved_goal, desired_goal, distance)

    def render(self):
        if self.render_mode == "rgb_array":
            return self.arm.render(scene.OPERATOR_CAMERA)
        return None

    def close(self):
        self.arm.close()

    # --- pieces ----------------------------------------------------------------------------
    def _vary(self, rig: DrawnRig | None, told_x: float) -> float:
        """This episode's rig as `rig` has it (None: as the model has it); the lever's true x."""
        if rig is not None or self.rig is not None:
            self.arm.vary(rig or DrawnRig.nominal())
        self.rig, self._told_x = rig, told_x
        return told_x if rig is None else rig.lever_x(told_x)

    def _latency(self) -> int:
        return self.rig.latency_steps if self.rig is not None else 0

    def _as_told(self, reading: LeverReading) -> LeverReading:
        """The potentiometer on a varied rig: read off by its offset, the hinge where it is said to stand."""
        if self.rig is None or reading.source is not LeverSource.MEASURED:
            return reading
        return self.rig.as_told(reading, self._told_x)

    def _stand_among(self, workspace: Workspace) -> None:
        """A simulated rig with these obstacles in place of the one before (a few ms to build)."""
        self.arm.close()
        self.workspace = workspace
        self.arm = SimArm(workspace=workspace)
        self.grasps = GraspPlanner(self.arm.model)

    def _check_goal(self, goal: float) -> float:
        low, high = self.config.goal_range
        if not low <= float(goal) <= high:
            raise InvalidValue(f"goal {goal} rad is outside the reachable goal range [{low}, {high}] rad")
        return float(goal)

    def _draw_goal(self, start_angle: float) -> float:
        low, high = self.config.goal_range
        while True:
            goal = float(self.np_random.uniform(low, high))
            if abs(goal - start_angle) >= self.config.min_goal_change:
                return goal

    def _home_start(self) -> np.ndarray:
        """Home with noise on joints 2-4, drawn again until the tool is inside the operator workspace with
        room to move and in front of joint 1's axis (models.task.START_MARGIN)."""
        for _ in range(START_DRAWS):
            q = omx.HOME.copy()
            q[1:] += self.np_random.normal(0.0, self.config.home_noise, size=3)
            q = np.clip(q, omx.LOWER, omx.UPPER)
            if omx.tool_in_workspace(q, task.START_MARGIN) and self._clear_of_obstacles(q, omx.GRIPPER_RANGE[1]):
                return q
        return omx.HOME.copy()

    def _clear_of_obstacles(self, q: np.ndarray, fingers: float) -> bool:
        """Whether the arm at q keeps START_CLEARANCE from every obstacle (always, with none)."""
        if not self.workspace.obstacles:
            return True
        self.arm.reset(q, fingers, self.arm.lever_angle())
        return self.arm.obstacle_clearance() >= START_CLEARANCE

    def _grip_start(self, angle: float) -> np.ndarray | None:
        found = self.grasps.configuration(angle, perpendicular_pitch(angle), fingers=CLAMPED_FINGERS)
        if found is None:
            return None
        q, _ = found
        return None if abs(q[0]) > 1e-6 or not self._clear_of_obstacles(q, CLAMPED_FINGERS) else q

    def _observation(self) -> dict:
        self._seen = self._as_told(self.sensor.read(self.arm, self.np_random))
        return task.observe(self.arm.state(), self._seen.angle, self._seen.position, self.arm.tool_position(),
                            self._goal, self._target)

    def _info(self, **extra) -> dict:
        true_angle = self.arm.lever_angle()
        return {
            "is_success": task.is_success(true_angle, self._goal),
            "lever_angle": true_angle,
            "goal": self._goal,
            "ee_lever_distance": math.dist(self.arm.lever_base.tolist(), self.arm.tool_position().tolist()),
            "collisions": [(c.arm_geom, c.touches.value) for c in self.arm.collisions()],
            **extra,
        }


def _finite_action(action) -> list[float]:
    """An action's four numbers, refused in one line when it is not four finite numbers."""
    values = np.asarray(action, dtype=np.float64).ravel().tolist()
    if len(values) != 4 or not all(math.isfinite(v) for v in values):
        raise InvalidValue(f"a LeverPull action is 4 finite numbers (gripper, joints 2-4, each in [-1, 1]), got "
                           f"{np.asarray(action).tolist()!r}")
    return values


def _ee_lever_distance(info, shape) -> np.ndarray:
    if isinstance(info, dict):
        distance = np.asarray(info["ee_lever_distance"], dtype=float)
    elif info is not None and len(info) > 0:
        distance = np.array([i["ee_lever_distance"] for i in np.ravel(info)], dtype=float)
    else:
        raise InvalidValue("the dense reward needs info['ee_lever_distance'] (the info dicts of the steps)")
    return distance.reshape(shape) if distance.size == int(np.prod(shape)) else distance
