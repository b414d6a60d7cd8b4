"""The LeverPull task contract (thesis §3.5): what an agent sees, what its actions mean, how often it
acts, when it has succeeded and what it is rewarded. Plain numpy: the simulated env, the safety
filter's agent path, AI control on the real rig, the scripted expert and the benchmarks all speak
it, so a policy trained in one runs in the others.

Observation (dict, as Gymnasium-Robotics' goal environments):
  observation   (10) gripper finger position (m), joints 2-4 (rad), lever angle (rad), lever hinge
                    minus tool point along X^W and Z^W (m), joint 2-4 targets minus the measured
                    joints (rad)
  achieved_goal (1) the lever angle as the agent sees it
  desired_goal  (1) the goal angle
Action (4, in [-1, 1]): gripper, joints 2-4. Each step the joint targets move by action *
action_scale rad and the finger target by action * gripper_action_scale * the finger stroke;
joint 1 stays where it is, aligned with the lever.
"""

from __future__ import annotations

import collections

import numpy as np

from models import omx
from models.errors import InvalidValue
from models.types import ArmState, Command, CommandSource

CONTROL_PERIOD = 0.05  # s, one agent step (20 Hz)
EPISODE_STEPS = 400  # steps of an episode: 20 s, the thesis's length
TIME_LIMIT = CONTROL_PERIOD * EPISODE_STEPS  # s an agent gets for one pull
ACTION_SCALE = 0.2  # rad of joint target per step at |action| = 1
GRIPPER_ACTION_SCALE = 0.2  # share of the finger stroke per step at |action| = 1
SUCCESS_THRESHOLD = 0.025  # rad: the lever is at its goal within this (thesis eq. 3.3)
SETTLED_RATE = 0.04  # rad/s: a lever turning slower has come to rest; let go of faster, it runs on past its goal
SETTLE_TIME = 0.5  # s the lever must stay in the band, and at rest, before the arm lets go of it
RATE_WINDOW = 0.2  # s of readings the lever's turning rate is taken over
# rad, sigma of the noise on joints 2-4 about home where episodes not begun on the lever start: AI
# control brings the arm within it before the policy takes over
HOME_NOISE = 0.2
# m the tool of such a start is inside the operator workspace by (models.omx.tool_in_workspace), ahead of
# joint 1's axis: from inside the inner cylinder or behind the axis no move of joints 2-4 the safety
# filter lets through leads out
START_MARGIN = 0.02

OBSERVATION_NAMES = ("gripper", "joint2", "joint3", "joint4", "lever_angle", "lever_dx", "lever_dz",
                     "joint2_lead", "joint3_lead", "joint4_lead")
REWARDS = ("sparse", "dense")


def observe(state: ArmState, lever_angle: float, lever_position: np.ndarray, tool_position: np.ndarray,
            goal: float, joint_targets: np.ndarray) -> dict:
    """The observation from the arm's state, the lever as seen and the joint targets the arm is being
    sent to. The targets' lead over the measured joints is part of it: an arm held back by the lever
    or the floor has targets ahead of it, and an agent that could not see them would act on a state
    it only half knows."""
    q = state.q
    observation = np.empty(len(OBSERVATION_NAMES))  # filled in place: a list of numpy scalars costs more
    observation[0], observation[1:4], observation[4] = state.gripper, q[1:], lever_angle
    observation[5] = lever_position[0] - tool_position[0]
    observation[6] = lever_position[2] - tool_position[2]
    observation[7:] = np.asarray(joint_targets, dtype=float)[1:] - q[1:]
    return {"observation": observation, "achieved_goal": np.array([lever_angle]), "desired_goal": np.array([goal])}


def gripper_step(gripper_action_scale: float = GRIPPER_ACTION_SCALE) -> float:
    """m the finger target moves per step at |action| = 1."""
    return gripper_action_scale * (omx.GRIPPER_RANGE[1] - omx.GRIPPER_RANGE[0])


def action_to_command(action: np.ndarray, gripper: float, action_scale: float = ACTION_SCALE,
                      duration: float = CONTROL_PERIOD) -> Command:
    """An action's joint part as joint increments (joint 1 stays), with the finger target `gripper`."""
    action = np.clip(np.asarray(action, dtype=float), -1.0, 1.0)
    return Command(dq=np.array([0.0, *action[1:4]]) * action_scale, gripper=gripper,
                   source=CommandSource.AGENT, duration=duration)


def command_to_action(command: Command, gripper_action: float, action_scale: float = ACTION_SCALE) -> np.ndarray:
    """Back from a (filtered) command to the action space; the gripper's part as given."""
    return np.array([gripper_action, *(command.dq[1:4] / action_scale)], dtype=np.float32)


def goal_error(achieved_goal, desired_goal) -> np.ndarray:
    """rad between the lever and its goal, vectorised over leading axes."""
    return np.abs(np.asarray(achieved_goal, dtype=float) - np.asarray(desired_goal, dtype=float)).max(axis=-1)


def is_success(lever_angle, goal) -> np.ndarray | bool:
    """The one success rule, on the final state: the lever at its goal (thesis eq. 3.3), vectorised.
    The env judges an episode by it at its last step, a session by it on the lever as the run ends
    (written into its run log), and every benchmark and report reads one of those."""
    if type(lever_angle) is float and type(goal) is float:  # one step's: no arrays to make
        return abs(lever_angle - goal) <= SUCCESS_THRESHOLD
    at_goal = np.abs(np.asarray(lever_angle, dtype=float) - np.asarray(goal, dtype=float)) <= SUCCESS_THRESHOLD
    return bool(at_goal) if at_goal.ndim == 0 else at_goal


class Settled:
    """When to let go of the lever: its angle in the band about the goal (SUCCESS_THRESHOLD unless
    told) for `settle_time` in a row, and turning slower than SETTLED_RATE over the last RATE_WINDOW
    of readings (a window, not one step, so that a sensor's count of jitter does not read as motion).
    Feed it every reading with `update(angle, goal, timestamp)`; `reset()` for a new pull."""

    def __init__(self, band: float = SUCCESS_THRESHOLD, settle_time: float = SETTLE_TIME):
        self.band, self.settle_time = band, settle_time
        self.reset()

    def reset(self) -> None:
        self._in_band_since: float | None = None
        self._seen: collections.deque[tuple[float, float]] = collections.deque()  # (timestamp, angle)

    def update(self, angle: float, goal: float, timestamp: float) -> bool:
        """Whether the lever has now settled at its goal."""
        at_rest = self._at_rest(angle, timestamp)
        if abs(angle - goal) > self.band:
            self._in_band_since = None
            return False
        if self._in_band_since is None:
            self._in_band_since = timestamp
        return timestamp - self._in_band_since >= self.settle_time - 1e-9 and at_rest

    def _at_rest(self, angle: float, timestamp: float) -> bool:
        seen = self._seen
        if not seen or timestamp > seen[-1][0]:
            seen.append((timestamp, angle))
        while len(seen) > 1 and seen[1][0] <= timestamp - RATE_WINDOW:
            seen.popleft()
        span = seen[-1][0] - seen[0][0]
        return span >= RATE_WINDOW - 1e-9 and abs(seen[-1][1] - seen[0][1]) <= SETTLED_RATE * span


def reward(kind: str, achieved_goal, desired_goal, ee_lever_distance=None) -> np.ndarray | float:
    """Sparse (thesis eq. 3.3: 0 at the goal, else -1) or dense (eq. 3.2: -1 - goal error - the tool's
    distance to the lever hinge), vectorised over leading axes; one step's floats give a float, with
    no arrays made."""
    one_step = type(achieved_goal) is float and type(desired_goal) is float
    error = abs(achieved_goal - desired_goal) if one_step else goal_error(achieved_goal, desired_goal)
    if kind == "sparse":
        return (-1.0 if error > SUCCESS_THRESHOLD else 0.0) if one_step else -(error > SUCCESS_THRESHOLD).astype(np.float64)
    if kind == "dense":
        if ee_lever_distance is None:
            raise InvalidValue("the dense reward needs the tool's distance to the lever (info['ee_lever_distance'])")
        return -1.0 - error - (float(ee_lever_distance) if one_step else np.asarray(ee_lever_distance, dtype=float))
    raise InvalidValue(f"reward {kind!r} is not one of {REWARDS}")
