"""The cooperation loop: camera frame -> hand -> gesture + zone -> state machine -> (operator
controller | AI control) -> safety filter -> arm, one tick per control period.

Everything the arm does passes `SafetyFilter.filter`; the arm is sent the set point the filtered
command carries, never a command of its own. The operator's commands go through a filter that may use all
four joints; the policy's through one with joint 1 held (the policy knows the lever only in the
arm's plane, so the filter may not turn it out of that plane). Both are the same filter with the
same configuration; when the policy starts, its filter starts from the measured joints (where the
policy's targets start), and when it stops the operator's starts from the policy's set point. What
each tick saw and did is returned as a `Tick` (the run log's record).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from hmi.ai import AiControl, Phase
from hmi.control import MotionController, hand_distance
from hmi.fsm import FsmConfig, State, StateMachine
from hmi.hand import DEFAULT_THRESHOLDS, Gesture, Hand, Thresholds, classify
from hmi.zones import Zone, zone_of
from models import Arm, ArmState, Command, LeverReading, lever, omx, task
from models.errors import InvalidValue
from safety.filter import SafetyFilter, SafetyReport


@dataclass(frozen=True)
class HandFrame:
    """What the camera side hands the loop each tick."""

    hand: Hand | None
    timestamp: float  # s, when the frame was captured (the loop's clock)
    width: int
    height: int
    depth: float | None = None  # m, the camera's depth at the palm, when it has depth


@dataclass(frozen=True)
class Tick:
    time: float
    state: State
    gesture: Gesture | None
    zone: Zone | None
    nominal: Command
    safe: Command
    report: SafetyReport
    arm: ArmState
    tool: np.ndarray  # the tool point (m, world) at the start of the tick
    lever: LeverReading | None
    goal: float
    ai_phase: Phase | None
    bulb: bool
    collisions: int  # arm parts touching what they may not (simulated rig only)


def state_name(state: str, ai_phase: str | None) -> str:
    """"ai_control:run" and the like: the state, with AI control's phase when there is one."""
    return state if ai_phase is None else f"{state}:{ai_phase}"


def visited(names) -> list[str]:
    """The names in order with consecutive repeats dropped: the states a run went through."""
    runs: list[str] = []
    for name in names:
        if not runs or runs[-1] != name:
            runs.append(name)
    return runs


@dataclass
class LoopSettings:
    period: float = task.CONTROL_PERIOD  # s, one tick (the agent's rate)
    thresholds: Thresholds = DEFAULT_THRESHOLDS
    fsm: FsmConfig = field(default_factory=FsmConfig)


class CooperationLoop:
    def __init__(self, arm: Arm, read_lever: Callable[[], LeverReading | None], ai: AiControl,
                 safety: SafetyFilter, agent_safety: SafetyFilter, clock: Callable[[], float],
                 wait: Callable[[float], None], settings: LoopSettings | None = None, goal: float = 0.0,
                 collisions: Callable[[], int] | None = None):
        """`collisions`: how many of the arm's parts touch what they may not (a simulated rig knows; none
        on the real one)."""
        if agent_safety.movable[0]:
            raise InvalidValue("the agent's safety filter must hold joint 1: SafetyFilter(movable=(False, True, True, True))")
        self.arm, self.read_lever, self.ai = arm, read_lever, ai
        self.safety, self.agent_safety = safety, agent_safety
        self.clock, self.wait = clock, wait
        self.collisions = collisions or (lambda: 0)
        self.settings = settings or LoopSettings()
        self.fsm = StateMachine(self.settings.fsm)
        self.controller = MotionController(period=self.settings.period, gripper=arm.state().gripper)
        self.goal = self.set_goal(goal)
        self._was_ai = False
        self._policy_was_acting = False
        self._sent: np.ndarray | None = None  # the set point the arm was last sent

    def set_goal(self, angle: float) -> float:
        """The lever's goal angle (rad), as the operator enters it on the panel."""
        if not math.isfinite(angle) or abs(angle) > lever.LEVER_RANGE:
            raise InvalidValue(f"goal {math.degrees(angle):.1f} deg is outside the lever's range "
                             f"+-{math.degrees(lever.LEVER_RANGE):.0f} deg")
        self.goal = float(angle)
        self.ai.reset()
        return self.goal

    def tick(self, frame: HandFrame) -> Tick:
        now = self.clock()
        arm = self.arm.state()
        gesture = classify(frame.hand, self.settings.thresholds)
        zone = zone_of(frame.hand.palm(), frame.width, frame.height) if frame.hand is not None else None
        state = self.fsm.step(gesture, zone, frame.timestamp, now)
        reading = self.read_lever()
        if reading is not None:
            self.safety.set_lever(reading)
            self.agent_safety.set_lever(reading)
        if state is State.AI_CONTROL:
            nominal = self.ai.command(arm, reading, self.goal, now, self._setpoint(arm))
        else:
            if self._was_ai:
                self.controller.gripper = float(np.clip(arm.gripper, *omx.GRIPPER_RANGE))  # where the agent left it
            distance = hand_distance(frame.hand, frame.width, frame.height, frame.depth) if frame.hand else None
            nominal = self.controller.command(state, arm, distance)
        policy_acting = state is State.AI_CONTROL and self.ai.policy_acting
        guard = self.agent_safety if policy_acting else self.safety
        if policy_acting and not self._policy_was_acting:
            guard.reset(setpoint=arm.q)  # the policy's joint targets start at the measured pose, as in training
        elif self._policy_was_acting and not policy_acting:
            guard.reset(setpoint=self._sent)  # where the policy's filter left the arm
        self._policy_was_acting = policy_acting
        self._was_ai = state is State.AI_CONTROL
        safe, report = guard.filter(arm, nominal)
        self._sent = safe.setpoint
        self.arm.move(safe.setpoint, safe.duration)
        self.arm.grip(safe.gripper)
        if state is State.AI_CONTROL:
            self.ai.applied(safe, report, now)
        tool = omx.forward_kinematics(arm.q)[:3, 3]
        self.wait(self.settings.period)
        collisions = self.collisions()
        return Tick(time=now, state=state, gesture=gesture, zone=zone, nominal=nominal, safe=safe, report=report,
                    arm=arm, tool=tool, lever=reading, goal=self.goal,
                    ai_phase=self.ai.phase if state is State.AI_CONTROL else None, bulb=self.ai.bulb(now),
                    collisions=collisions)

    def _setpoint(self, arm: ArmState) -> np.ndarray:
        """Where the arm is being sent: the set point it was last sent, else the measured joints."""
        return self._sent.copy() if self._sent is not None else arm.q.copy()

    def stop(self) -> None:
        """Hold the arm where it is (on any error, and at the end of a run). An arm whose driver
        already stopped it after a fault has nothing more to be told."""
        try:
            self.arm.stop()
        except RuntimeError:
            pass
