"""Motion control of the operator's states: the four proportional velocity controllers of thesis
§4.3.3 (r, beta, theta, Z) with the references of Table 4.2, and the binary gripper. Each becomes a
joint `Command` through the kinematics; obstacles are the safety filter's business, not this one's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hmi.camera import OPERATOR_FOCAL_SHARE
from hmi.fsm import State
from hmi.hand import Hand
from hmi.operator import FASTEST, OperatorRates, operator_command
from models import ArmState, Command, CommandSource, omx, task

SLOW_SHARE = 0.2  # the slow states run at a fifth of the speed (8.33 -> 1.67 cm/s, 19.10 -> 3.82 deg/s)
GRIP_WIDTH = -0.010  # m, the gripper's closed reference (Table 4.2: -1.0 cm)
UNGRIP_WIDTH = 0.010  # m, its open reference (+1.0 cm)
HAND_DISTANCE_RANGE = (0.44, 0.72)  # m the hand's distance is clamped to (FACTS §5)
HAND_NEUTRAL_DISTANCE = 0.58  # m: a hand closer than this raises the arm, farther lowers it
PALM_SEGMENTS = ((0, 5), (0, 17), (5, 17), (0, 9))  # the palm's rigid lines, for its apparent size

RATES = {
    State.MOVE_FORWARD: OperatorRates(radius=FASTEST.radius),
    State.MOVE_BACKWARD: OperatorRates(radius=-FASTEST.radius),
    State.TURN_LEFT: OperatorRates(bearing=FASTEST.bearing),
    State.TURN_RIGHT: OperatorRates(bearing=-FASTEST.bearing),
    State.TILT_UP: OperatorRates(tilt=-FASTEST.tilt),
    State.TILT_DOWN: OperatorRates(tilt=FASTEST.tilt),
}
for _fast, _slow in ((State.MOVE_FORWARD, State.MOVE_FORWARD_SLOW), (State.MOVE_BACKWARD, State.MOVE_BACKWARD_SLOW),
                     (State.TURN_LEFT, State.TURN_LEFT_SLOW), (State.TURN_RIGHT, State.TURN_RIGHT_SLOW)):
    _r = RATES[_fast]
    RATES[_slow] = OperatorRates(radius=_r.radius * SLOW_SHARE, bearing=_r.bearing * SLOW_SHARE)


def hand_distance(hand: Hand, width: int, height: int, depth: float | None = None) -> float | None:
    """The hand's distance from the operator camera (m): the camera's depth when it has one,
    otherwise the apparent size of the palm against its metric size (world landmarks)."""
    if depth is not None:
        return float(np.clip(depth, *HAND_DISTANCE_RANGE))
    if hand.world is None:
        return None
    pixels = hand.landmarks[:, :2] * np.array([width, height])
    focal = OPERATOR_FOCAL_SHARE * width
    seen = sum(np.linalg.norm(pixels[a] - pixels[b]) for a, b in PALM_SEGMENTS)
    real = sum(np.linalg.norm(hand.world[a] - hand.world[b]) for a, b in PALM_SEGMENTS)
    if seen <= 0:
        return None
    return float(np.clip(focal * real / seen, *HAND_DISTANCE_RANGE))


def height_rate(distance: float | None) -> float:
    """Z reference from the hand's distance: proportional, full speed at the ends of the range."""
    if distance is None:
        return 0.0
    low, high = HAND_DISTANCE_RANGE
    share = (HAND_NEUTRAL_DISTANCE - distance) / (HAND_NEUTRAL_DISTANCE - low if distance < HAND_NEUTRAL_DISTANCE
                                                   else high - HAND_NEUTRAL_DISTANCE)
    return FASTEST.height * float(np.clip(share, -1.0, 1.0))


@dataclass
class MotionController:
    """Operator states to joint commands; keeps the gripper's reference between frames."""

    period: float = task.CONTROL_PERIOD  # s, one control tick
    gripper: float = omx.GRIPPER_RANGE[1]
    last_error: str | None = None

    def command(self, state: State, arm: ArmState, hand_distance_m: float | None = None) -> Command:
        self.last_error = None
        if state is State.GRIP:
            self.gripper = GRIP_WIDTH
        elif state is State.UNGRIP:
            self.gripper = UNGRIP_WIDTH
        rates = RATES.get(state)
        if state is State.MOVE_HEIGHT:
            rates = OperatorRates(height=height_rate(hand_distance_m))
        if rates is None or rates == OperatorRates():
            return self.hold()
        try:
            return operator_command(arm.q, rates, self.gripper, self.period)
        except omx.UnreachableError as error:
            self.last_error = f"{state.value}: {error}"  # the edge of the workspace: hold there
            return self.hold()

    def hold(self) -> Command:
        return Command(dq=np.zeros(4), gripper=self.gripper, source=CommandSource.OPERATOR, duration=self.period)

