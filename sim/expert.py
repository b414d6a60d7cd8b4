"""A scripted expert for LeverPull: approach, grip the handle, turn it to the goal, let go, back off.

It sees only what an agent sees (the observation and the goal) and plans with the kinematics of
models.omx: the lever hinge is the tool point (FK of the observed joints) plus the observed relative
position. It proves the task solvable with the physics as modelled and is a command source for
`mimir demo` and the safety benchmark.
"""

from __future__ import annotations

import enum

import numpy as np

from models import omx, task
from models.errors import InvalidValue
from models.lever import CLAMPED_FINGERS
from sim.grasp import CLEARANCE, HELD_HANDLE_CLEARANCE, LIMIT_MARGIN, GraspPlanner, perpendicular_pitch
from sim.lever_pull import LeverPullEnv

APPROACH_BACK_OFF = 0.05  # m short of the handle before going in
APPROACH_STEPS = 12
CLOSE_STEPS = 8
RELEASE_STEPS = 8
RETREAT_STEPS = 12
TURN_RATE = 0.04  # rad of lever a step
MAX_LEAD = 1.0  # rad the commanded handle angle may run past the goal to drag the lever there
REACH_SPEED = 0.015  # m of tool path a step on the way to the handle
REACH_TURN = 0.08  # rad of tool pitch a step on the way
# the task's let-go rule (task.Settled) in a tighter band and a shorter time: the expert steers the lever
# to the goal itself, so it can afford to wait for the middle of the band, where a lever that creeps on
# after it is let go still ends inside it
SETTLE_BAND = 0.3 * task.SUCCESS_THRESHOLD
EXPERT_SETTLE_TIME = 0.15  # s
ARRIVED = 0.03  # rad: joints this near their target count as there
OPENED = CLAMPED_FINGERS + 0.01  # m: the fingers have let go of the handle
EMPTY_GRIP = 0.004  # m the fingers close past the handle's sides when nothing is between them
HELD_BACK = 1e-3  # of an action: an applied action this far from the commanded one was cut short
HELD_WAIT = 25  # steps the turn waits for an arm held back before steering on regardless
# rad the pitch may change, nearest first, to back off as far as asked
RETREAT_PITCH_CHANGES = sorted(np.arange(-0.5, 0.501, 0.05), key=abs)
RETREAT_JUMP = 0.3  # rad a joint may move in a retreat step: more is the other elbow branch, not the way back


class Phase(enum.Enum):
    REACH = "reach"
    APPROACH = "approach"
    CLOSE = "close"
    TURN = "turn"
    RELEASE = "release"
    RETREAT = "retreat"
    DONE = "done"


class ScriptedExpert:
    """Call `reset(obs)` after env.reset, then `act(obs)` every step. If something between the
    expert and the env changes its action (a safety filter), report what was applied with
    `applied(action)`, so the expert's idea of the env's joint targets stays true."""

    def __init__(self, env: LeverPullEnv | None = None, *, model=None, action_scale: float | None = None,
                 period: float = task.CONTROL_PERIOD):
        """For an env, or, driving a rig outside one, for the rig's MuJoCo model, LeverPull's action
        scale and the control period."""
        if env is not None:
            config = env.unwrapped.config
            model, action_scale, period = env.unwrapped.arm.model, config.action_scale, config.control_period
        if model is None or action_scale is None:
            raise InvalidValue("ScriptedExpert needs an env, or the rig's model and the action scale")
        self.planner = GraspPlanner(model)
        self.scale = action_scale
        self.period = period
        self.phase = Phase.REACH

    # --- what the expert sees -------------------------------------------------------------
    @staticmethod
    def _joints(obs: dict) -> np.ndarray:
        return np.array([0.0, *obs["observation"][1:4]])

    @staticmethod
    def _lever_angle(obs: dict) -> float:
        return float(obs["observation"][4])

    def reset(self, obs: dict) -> None:
        self.target = self._joints(obs)  # the env starts its joint targets at the observed pose
        self._pending: np.ndarray | None = None
        self._held_back = 0  # steps in a row the action was cut short (by a safety filter)
        self.counter = 0
        self.settled = task.Settled(SETTLE_BAND, EXPERT_SETTLE_TIME)
        self._steps = 0  # the expert's clock: steps of the control period
        self.grasp_pitch = 0.0
        self.grasp_angle = 0.0
        self.turn_command = self._lever_angle(obs)
        self.released_at = self.target  # where the gripper let go of the handle
        gripping = obs["observation"][0] < CLAMPED_FINGERS + 0.002
        self.phase = Phase.TURN if gripping else Phase.REACH
        if gripping:
            self.grasp_angle = self._lever_angle(obs)
            self.grasp_pitch = omx.tool_pitch(self.target)

    # --- acting --------------------------------------------------------------------------------
    def applied(self, action: np.ndarray) -> None:
        applied = np.asarray(action, dtype=float)
        cut = self._pending is not None and bool(np.any(np.abs(applied - self._pending) > HELD_BACK))
        self._held_back = self._held_back + 1 if cut else 0
        self._pending = applied

    def _integrate_last_action(self) -> None:
        if self._pending is not None:
            step = np.array([0.0, *self._pending[1:4]]) * self.scale
            self.target = np.clip(self.target + step, omx.LOWER, omx.UPPER)
            self._pending = None

    def act(self, obs: dict) -> np.ndarray:
        self._integrate_last_action()
        goal = float(obs["desired_goal"][0])
        angle = self._lever_angle(obs)
        self._steps += 1
        gripper, wanted = 0.0, self.target
        if self.phase is Phase.REACH:
            gripper = 1.0
            found = self.planner.configuration(angle, perpendicular_pitch(angle), APPROACH_BACK_OFF,
                                               seed=self.target)
            if found is None:
                return self._command(0.0, self.target)
            pre_grasp, self.grasp_pitch = found
            self.grasp_angle = angle
            wanted = self._straight_toward(pre_grasp)
            if self._arrived(obs, pre_grasp) and obs["observation"][0] > OPENED:
                self._enter(Phase.APPROACH)
        elif self.phase is Phase.APPROACH:
            gripper = 1.0
            back_off = APPROACH_BACK_OFF * max(0.0, 1.0 - self.counter / APPROACH_STEPS)
            wanted = self._grasp(self.grasp_angle, self.grasp_pitch, back_off)
            if self.counter >= APPROACH_STEPS and self._arrived(obs, wanted):
                self._enter(Phase.CLOSE)
        elif self.phase is Phase.CLOSE:
            gripper = -1.0
            if self.counter >= CLOSE_STEPS:
                self.turn_command = angle
                self._enter(Phase.TURN)
        elif self.phase is Phase.TURN:
            gripper = -1.0
            if obs["observation"][0] < CLAMPED_FINGERS - EMPTY_GRIP:
                self._enter(Phase.REACH)  # the fingers closed on nothing: the grasp missed, try again
                return self._command(1.0, self.target)
            wanted = self._turn(angle, goal)
            if self.settled.update(angle, goal, self._steps * self.period):
                self._enter(Phase.RELEASE)
        elif self.phase is Phase.RELEASE:
            gripper = 1.0  # the env may hold the gripper shut for a while: wait until it opens
            if self.counter >= RELEASE_STEPS and obs["observation"][0] > OPENED:
                self.released_at = self.target.copy()
                self._enter(Phase.RETREAT)
        elif self.phase is Phase.RETREAT:
            gripper = 1.0
            wanted = self._pulled_back(APPROACH_BACK_OFF * min(1.0, self.counter / RETREAT_STEPS))
            if self.counter >= RETREAT_STEPS:
                self._enter(Phase.DONE)
        elif self.phase is Phase.DONE and abs(angle - goal) > task.SUCCESS_THRESHOLD:
            self._enter(Phase.REACH)  # the lever ran on after it was let go: take it again
        self.counter += 1
        return self._command(gripper, wanted)

    def _enter(self, phase: Phase) -> None:
        self.phase, self.counter = phase, 0
        if phase is Phase.TURN:
            self.settled.reset()

    def _arrived(self, obs: dict, wanted: np.ndarray) -> bool:
        return bool(np.max(np.abs(self._joints(obs)[1:] - wanted[1:])) < ARRIVED)

    def _straight_toward(self, goal: np.ndarray) -> np.ndarray:
        """The next waypoint on a straight tool path to `goal`: joint-space paths can dip to the floor."""
        here, there = omx.forward_kinematics(self.target)[:3, 3], omx.forward_kinematics(goal)[:3, 3]
        pitch_here, pitch_there = omx.tool_pitch(self.target), omx.tool_pitch(goal)
        share = min(1.0, REACH_SPEED / max(np.linalg.norm(there - here), 1e-9),
                    REACH_TURN / max(abs(pitch_there - pitch_here), 1e-9))
        try:
            return omx.inverse_kinematics(here + share * (there - here),
                                          pitch_here + share * (pitch_there - pitch_here), seed=self.target)
        except omx.UnreachableError:
            return goal

    def _pulled_back(self, distance: float) -> np.ndarray:
        """The pose `distance` straight back along the gripper from where it let go: the way out
        that does not sweep the fingers across the handle. Where the wrist cannot keep its pitch
        that far back (bent to its limit over a lever leaning toward the arm), the nearest pitch
        that can on the same elbow branch."""
        frame = omx.forward_kinematics(self.released_at)
        target, pitch = frame[:3, 3] - distance * frame[:3, 0], omx.tool_pitch(self.released_at)
        for change in RETREAT_PITCH_CHANGES:
            try:
                q = omx.inverse_kinematics(target, pitch + change, seed=self.target)
            except omx.UnreachableError:
                continue
            if omx.within_limits(q, LIMIT_MARGIN) and np.abs(q - self.target).max() <= RETREAT_JUMP:
                return q
        return self.target

    def _turn_pitch(self, angle: float) -> float:
        """The grip is firm, so the gripper turns with the handle."""
        return self.grasp_pitch - (angle - self.grasp_angle)

    def _turn(self, angle: float, goal: float) -> np.ndarray:
        # steer the commanded handle angle so the observed one comes to the goal; while the arm is held
        # back from where the last command asked, the command waits for it (no wind-up past the goal),
        # for a while: what holds the arm may be in the way of this pose but not of one further on.
        # The lead is capped past the goal only: from a lever further off than that, the command sets
        # out from where the lever is
        if not 0 < self._held_back <= HELD_WAIT:
            error = goal - angle
            self.turn_command = float(np.clip(self.turn_command + np.clip(0.5 * error, -TURN_RATE, TURN_RATE),
                                              min(goal - MAX_LEAD, angle), max(goal + MAX_LEAD, angle)))
        return self._grasp(self.turn_command, self._turn_pitch(self.turn_command), 0.0, HELD_HANDLE_CLEARANCE)

    def _grasp(self, angle: float, pitch: float, back_off: float, handle_clearance: float = CLEARANCE) -> np.ndarray:
        found = self.planner.configuration(angle, pitch, back_off, fingers=CLAMPED_FINGERS, seed=self.target,
                                           handle_clearance=handle_clearance)
        return self.target if found is None else found[0]

    def _command(self, gripper: float, wanted: np.ndarray) -> np.ndarray:
        step = np.clip((wanted - self.target) / self.scale, -1.0, 1.0)
        action = np.array([gripper, *step[1:]], dtype=np.float32)
        self._pending = action  # taken as applied unless applied() says otherwise
        return action


def run_episode(env: LeverPullEnv, seed: int | None = None, options: dict | None = None) -> dict:
    """One episode of the expert; what happened, for `mimir demo` and the success benchmark."""
    expert = ScriptedExpert(env)
    obs, info = env.reset(seed=seed, options=options)
    expert.reset(obs)
    start = dict(info)
    collisions: set[tuple[str, str]] = set()
    steps = 0
    truncated = False
    while not truncated:
        obs, _, _, truncated, info = env.step(expert.act(obs))
        if "safety_applied" in info:  # through a safety filter: what it let through
            expert.applied(info["safety_applied"])
        collisions.update(info["collisions"])
        steps += 1
    return {
        "goal": info["goal"],
        "start_angle": start["lever_angle"],
        "start_on_lever": start["start_on_lever"],
        "final_angle": info["lever_angle"],
        "success": info["is_success"],
        "steps": steps,
        "phase": expert.phase.value,
        "collisions": sorted(collisions),
    }
