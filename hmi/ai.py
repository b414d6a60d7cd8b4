"""AI control: what the loop does while the operator shows FLIP_HAND (thesis §4.5.4, FACTS §7).

To start: if joints 2-4 are not in a pose the policy was trained from (home within the training
noise, gripper open), move them there first, so the arm leaves the floor or the housing before it
turns. Align: turn joint 1 until the tool is in the lever's plane (|y_EF - y_lever| < 5 mm; slow
within 5 cm) and joint 1 is on the lever's bearing, as every LeverPull episode starts. Run: the
policy on the live lever reading, every action through the safety filter; a reading older than 0.5 s
pauses it. Once the lever has settled at its goal (models.task.Settled: in the band for the settle
time, and at rest) the bulb lights for 3 s while the arm lets go and retracts. Whether the run
succeeded is not AI control's to say: that is the task's rule on the lever as the run ends.
Leaving FLIP_HAND suspends all of this at once; flipping again resumes where it stopped.
The policy does not see obstacles; the filter does. When the filter has held the agent back for
BLOCKED_TIME with no progress toward the goal, AI control stops, holds the arm and hands it back
with one message naming what blocks it (the filter's closest pair): it never pushes on into an
obstacle until the time limit.
An arm handed over with its tool behind joint 1's axis is refused: no motion through the safety
filter's inner cylinder leads from there to the front (turning joint 1 keeps the tool behind the
axis; bringing it ahead moves it through the axis), so AI control holds and says so.
"""

from __future__ import annotations

import collections
import enum
import math
from dataclasses import dataclass

import numpy as np

from hmi.operator import FASTEST, OperatorRates, operator_command
from models import Agent, ArmState, Command, CommandSource, LeverReading, lever, omx, task
from safety.filter import SafetyReport

ALIGNED = 0.005  # m of |y_EF - y_lever| that counts as aligned
PRECISION_RANGE = 0.05  # m: within this, align at the slow rate
SLOW_SHARE = 0.2
STALE_READING = 0.5  # s: an older lever reading pauses the agent
BULB_TIME = 3.0  # s the success bulb stays lit
START_SPREAD = 1.0  # the trained starts: home plus this many sigmas of the training noise
START_SPEED = 1.0  # rad/s of each joint on the way to a trained start
START_SHARES = (1.0, 0.75, 0.5, 0.25)  # of the way from home to the nearest start, tried in turn
RETRACT_DISTANCE = 0.05  # m the tool backs away from the handle before going home
OPEN_TIME = 0.4  # s to open the gripper (Table 4.2's gripper path time)
BLOCKED_TIME = 2.0  # s of the filter holding the agent back with no progress before AI control hands back
PROGRESS = 0.01  # rad the lever must come nearer its goal within BLOCKED_TIME to count as progress
STUCK = 0.05  # rad: set points that moved less than this within BLOCKED_TIME (on every joint) hold the arm still
APPROACH = 0.01  # m the finger pads must come nearer the handle within BLOCKED_TIME for a moving arm to be on its way
HELD_SHARE = 0.5  # of the ticks in BLOCKED_TIME the filter must have held the agent back on


# rad of joint 1 from the lever's bearing that counts as aligned: 1 mm at the lever. The policy sees the
# lever only in the arm's plane; 0.04 rad off, its fingers met the handle 9 mm to one side and flung it past -60 deg.
ALIGNED_BEARING = 0.005
# s joint 1 gets to settle there once its set point is on the bearing; a servo that stops short of it (a
# following error of a few 0.0015 rad ticks) then hands over as it stands, if within LOOSE_BEARING
ALIGN_SETTLE = 1.0
LOOSE_BEARING = 0.05


def _bearing(position: np.ndarray) -> float:
    """Joint 1's angle that puts the lever in the arm's plane."""
    return math.atan2(position[1], position[0] - omx.BASE_X)


class Phase(enum.Enum):
    TO_START = "to_start"
    ALIGN = "align"
    RUN = "run"
    PAUSED = "paused"
    RELEASE = "release"
    RETRACT = "retract"
    HOME = "home"
    DONE = "done"
    TIMED_OUT = "timed_out"
    REFUSED = "refused"
    BLOCKED = "blocked"  # held back by the filter with no progress: handed back to the operator


BEHIND_AXIS = ("AI control refused: the tool is behind joint 1's axis, where no safe motion leads to the lever; "
               "bring the tool in front of the base (MOVE_FORWARD) and flip the hand again")


@dataclass(frozen=True)
class AiConfig:
    """AI control's settings; the task's (period, action scales, start noise) are the ones the policy
    was trained with (models.task)."""

    settle_time: float = task.SETTLE_TIME  # s the lever must stay in the band, at rest, before the arm lets go
    time_limit: float = task.TIME_LIMIT  # s the agent gets: one LeverPull episode
    period: float = task.CONTROL_PERIOD
    action_scale: float = task.ACTION_SCALE
    gripper_action_scale: float = task.GRIPPER_ACTION_SCALE
    home_noise: float = task.HOME_NOISE


class AiControl:
    """One tick at a time: `command(state, reading, goal, now) -> Command` (nominal; the loop filters
    it and reports the filtered one back with `applied`)."""

    def __init__(self, agent: Agent, config: AiConfig | None = None):
        self.agent = agent
        self.config = config or AiConfig()
        self.period = self.config.period
        self._gripper_step = task.gripper_step(self.config.gripper_action_scale)
        self.reset()

    def reset(self) -> None:
        self.phase = Phase.TO_START
        self.bulb_until = -math.inf
        self.let_go = False  # the lever settled at its goal and the arm let go of it
        self._gripper = omx.GRIPPER_RANGE[1]
        self._started = 0.0
        self._settled = task.Settled(settle_time=self.config.settle_time)
        self._phase_since = 0.0
        self._on_bearing_since: float | None = None  # when joint 1's set point reached the lever's bearing
        self._last_action: np.ndarray | None = None
        self._reference = omx.HOME.copy()
        self._resume = Phase.TO_START  # the phase a stale lever reading interrupted
        self.message: str | None = None  # why AI control would not take the arm, or handed it back
        self._goal_error = math.inf  # rad between the lever and its goal at the last policy step
        self._pads_to_handle = math.inf  # m from the finger pads to the handle's grasp point then
        # (time, held back, goal error, set point, pads to handle) over the last BLOCKED_TIME
        self._recent: collections.deque[tuple[float, bool, float, np.ndarray, float]] = collections.deque()
        self.blocked_after: float | None = None  # s from the first hold of the last BLOCKED_TIME to the hand-back

    @property
    def policy_acting(self) -> bool:
        """The policy drives (joint 1 must then stay where alignment left it)."""
        return self.phase is Phase.RUN or (self.phase is Phase.PAUSED and self._resume is Phase.RUN)

    def bulb(self, now: float) -> bool:
        return now < self.bulb_until

    # --- one tick ----------------------------------------------------------------------------
    def command(self, state: ArmState, reading: LeverReading | None, goal: float, now: float,
                setpoint: np.ndarray | None = None) -> Command:
        """The nominal command of this tick; joint moves are planned from `setpoint` (where the
        filter is sending the arm), or from the measured joints when there is none."""
        self._last_action = None
        self._reference = np.asarray(state.q if setpoint is None else setpoint, dtype=float)
        if self.phase in (Phase.TO_START, Phase.REFUSED):
            self._check_reachable(state, now)
        if self.phase in (Phase.DONE, Phase.TIMED_OUT, Phase.REFUSED, Phase.BLOCKED):
            return self._hold(state)
        if self.phase in (Phase.RELEASE, Phase.RETRACT, Phase.HOME):
            return self._retract(state, now)
        if reading is None or reading.age(now) > STALE_READING:
            if self.phase is not Phase.PAUSED:
                self._resume, self.phase = self.phase, Phase.PAUSED
            return self._hold(state)
        if self.phase is Phase.PAUSED:
            self.phase = self._resume
        if self.phase is Phase.TO_START:
            return self._to_start(state, reading, goal, now)
        if self.phase is Phase.ALIGN:
            return self._align(state, reading, goal, now)
        return self._run(state, reading, goal, now)

    def applied(self, command: Command, report: SafetyReport | None = None, now: float | None = None) -> None:
        """The filtered command that went to the arm, so the agent's idea of its targets stays true;
        with the filter's `report` and the time, whether the filter keeps the agent from its goal."""
        if self._last_action is None:
            return
        self.agent.applied(task.command_to_action(command, float(self._last_action[0]), self.config.action_scale))
        if report is not None and now is not None:
            self._watch_for_blocking(command, report, now)

    def _watch_for_blocking(self, command: Command, report: SafetyReport, now: float) -> None:
        """Hand back once, over the last BLOCKED_TIME, the filter held the agent back on most ticks,
        the lever came no nearer its goal, and the arm either stood still or, moving, brought the
        finger pads no nearer the handle (an agent casting about in front of an obstacle)."""
        recent = self._recent
        if self._goal_error <= task.SUCCESS_THRESHOLD:  # at the goal, settling: nothing to be kept from
            recent.clear()
            return
        recent.append((now, report.intervened, self._goal_error, command.setpoint, self._pads_to_handle))
        while recent and recent[0][0] < now - BLOCKED_TIME - 1e-9:
            recent.popleft()
        span = now - recent[0][0]
        held = [h for _, h, _, _, _ in recent]
        if span < BLOCKED_TIME - self.period - 1e-9 or sum(held) < HELD_SHARE * len(held):
            return
        if recent[0][2] - min(e for _, _, e, _, _ in recent) >= PROGRESS:
            return
        setpoints = np.array([q for _, _, _, q, _ in recent])
        if np.ptp(setpoints, axis=0).max() >= STUCK and recent[0][4] - recent[-1][4] >= APPROACH:
            return
        first_hold = next(t for t, h, _, _, _ in recent if h)
        self.blocked_after = now - first_hold
        part, what = report.closest_pair or ("the arm", "something")
        self.message = (f"AI control handed back: the safety filter held the agent back for {BLOCKED_TIME:.0f} s with "
                        f"no progress toward the goal, {part} at {report.min_clearance * 1e3:.0f} mm from "
                        f"{what.removeprefix('obstacle_')}; move the arm clear and flip the hand again")
        self._enter(Phase.BLOCKED, now)

    # --- phases --------------------------------------------------------------------------------
    def _check_reachable(self, state: ArmState, now: float) -> None:
        """Refuse an arm whose tool is behind joint 1's axis; take it once the operator has brought it ahead."""
        behind = omx.tool_radius_and_ahead(state.q)[1] <= 0
        if behind:
            self.message = BEHIND_AXIS
            self._enter(Phase.REFUSED, now)
        elif self.phase is Phase.REFUSED:
            self.message = None
            self._enter(Phase.TO_START, now)

    def _enter(self, phase: Phase, now: float) -> None:
        self.phase, self._phase_since = phase, now

    def _to_start(self, state: ArmState, reading: LeverReading, goal: float, now: float) -> Command:
        """Joints 2-4 (and the gripper) to the nearest trained start first, joint 1 as it is: the
        arm leaves wherever the operator put it (close to the floor, reaching over the housing)
        before it turns."""
        start = self.trained_start(state.q, reading.position)
        start[0] = self._reference[0]
        self._gripper = omx.GRIPPER_RANGE[1]
        opened = state.gripper > omx.GRIPPER_RANGE[1] - 0.004
        if np.max(np.abs(start - state.q)) < 0.02 and opened:
            self._enter(Phase.ALIGN, now)
            return self._align(state, reading, goal, now)
        return self._move_toward(start)

    def _align(self, state: ArmState, reading: LeverReading, goal: float, now: float) -> Command:
        """Turn joint 1 toward the lever's bearing (in joint space, so a tool folded back behind the
        base turns the right way too), slowly once the tool is within 5 cm of the lever's plane;
        then hand over to the policy."""
        tool = omx.forward_kinematics(state.q)[:3, 3]
        error = abs(float(tool[1] - reading.position[1]))
        bearing = _bearing(reading.position)
        if error < ALIGNED and self._on_bearing(state, bearing, now):
            self._enter(Phase.RUN, now)
            self._started = now
            self._recent.clear()
            self._settled.reset()
            self.agent.reset(self._observe(state, reading, goal))
            return self._run(state, reading, goal, now)
        rate = FASTEST.bearing * (SLOW_SHARE if error < PRECISION_RANGE else 1.0)
        step = float(np.clip(bearing - self._reference[0], -rate * self.period, rate * self.period))
        return Command(dq=np.array([step, 0.0, 0.0, 0.0]), gripper=self._gripper, source=CommandSource.AGENT,
                       duration=self.period)

    def _on_bearing(self, state: ArmState, bearing: float, now: float) -> bool:
        """Joint 1 on the lever's bearing, or as near it as its servo settles within ALIGN_SETTLE."""
        off = abs(float(state.q[0]) - bearing)
        if abs(float(self._reference[0]) - bearing) > 1e-6:
            self._on_bearing_since = None
        elif self._on_bearing_since is None:
            self._on_bearing_since = now
        settled = self._on_bearing_since is not None and now - self._on_bearing_since >= ALIGN_SETTLE
        return off < ALIGNED_BEARING or (settled and off < LOOSE_BEARING)

    def trained_start(self, q: np.ndarray, lever_position: np.ndarray) -> np.ndarray:
        """The nearest pose the policy was trained to start from: joint 1 facing the lever exactly
        (the policy knows the lever only in the arm's plane), joints 2-4 within the training noise
        of home, pulled toward home until the tool is inside the workspace as the env's starts are."""
        spread = START_SPREAD * self.config.home_noise
        start = np.asarray(q, dtype=float).copy()
        start[0] = _bearing(lever_position)
        start[1:] = np.clip(start[1:], omx.HOME[1:] - spread, omx.HOME[1:] + spread)
        home = np.array([start[0], *omx.HOME[1:]])
        for share in START_SHARES:  # as the env draws its starts: the tool inside the workspace, ahead of joint 1
            pulled = home + share * (start - home)
            if omx.tool_in_workspace(pulled, task.START_MARGIN):
                return pulled
        return home

    def _move_toward(self, target: np.ndarray) -> Command:
        dq = np.clip(target - self._reference, -START_SPEED * self.period, START_SPEED * self.period)
        return Command(dq=dq, gripper=self._gripper, source=CommandSource.AGENT, duration=self.period)

    def _observe(self, state: ArmState, reading: LeverReading, goal: float) -> dict:
        tool = omx.forward_kinematics(state.q)[:3, 3]
        return task.observe(state, reading.angle, reading.position, tool, goal, self._reference)

    def _run(self, state: ArmState, reading: LeverReading, goal: float, now: float) -> Command:
        if self._settled.update(reading.angle, goal, reading.timestamp):
            self.let_go = True
            self.bulb_until = now + BULB_TIME
            self._enter(Phase.RELEASE, now)
            return self._retract(state, now)
        if now - self._started > self.config.time_limit:
            self._enter(Phase.TIMED_OUT, now)
            return self._hold(state)
        self._goal_error = abs(reading.angle - goal)
        self._pads_to_handle = float(np.linalg.norm(lever.pad_centre(state.q) - lever.handle_point(reading.position,
                                                                                                    reading.angle)))
        action = np.clip(np.asarray(self.agent.act(self._observe(state, reading, goal)), dtype=float), -1.0, 1.0)
        self._gripper = float(np.clip(self._gripper + action[0] * self._gripper_step, *omx.GRIPPER_RANGE))
        self._last_action = action
        return task.action_to_command(action, self._gripper, self.config.action_scale, self.period)

    def _retract(self, state: ArmState, now: float) -> Command:
        """Let go, back away from the handle, go home: each step filtered like any other."""
        self._gripper = omx.GRIPPER_RANGE[1]
        elapsed = now - self._phase_since
        if self.phase is Phase.RELEASE:
            if elapsed < OPEN_TIME + 0.1:
                return self._hold(state)
            self._enter(Phase.RETRACT, now)
            elapsed = 0.0
        if self.phase is Phase.RETRACT:
            if elapsed < RETRACT_DISTANCE / FASTEST.radius:
                try:
                    return operator_command(state.q, OperatorRates(radius=-FASTEST.radius, height=FASTEST.height),
                                            self._gripper, self.period)
                except omx.UnreachableError:
                    pass
            self._enter(Phase.HOME, now)
        home = np.array([state.q[0], *omx.HOME[1:]])
        if np.max(np.abs(home - state.q)) < 0.02:
            self._enter(Phase.DONE, now)
            return self._hold(state)
        return self._move_toward(home)

    def _hold(self, state: ArmState) -> Command:
        return Command(dq=np.zeros(4), gripper=self._gripper, source=CommandSource.AGENT, duration=self.period)
