"""The state machine (thesis Table 4.5, priorities of FACTS §7) with a dead man's rule.

Each frame the state is derived from that frame alone: no hand, an unknown gesture or a stale
frame is STOP at once, and no gesture outlives the frame it was seen in (the original kept a
stale FLIP_HAND and the agent ran on). The one memory is the debounce: a gesture other than STOP
takes effect once it has been seen in consecutive frames for `confirm_time`; until then the arm
holds still.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from hmi.hand import Gesture
from hmi.zones import Zone
from models.errors import InvalidValue, check_fields


class State(enum.Enum):
    STOP = "stop"
    MOVE_BACKWARD = "move_backward"
    MOVE_BACKWARD_SLOW = "move_backward_slow"
    MOVE_FORWARD = "move_forward"
    MOVE_FORWARD_SLOW = "move_forward_slow"
    TURN_LEFT = "turn_left"
    TURN_LEFT_SLOW = "turn_left_slow"
    TURN_RIGHT = "turn_right"
    TURN_RIGHT_SLOW = "turn_right_slow"
    GRIP = "grip"
    UNGRIP = "ungrip"
    MOVE_HEIGHT = "move_height"
    TILT_UP = "tilt_up"
    TILT_DOWN = "tilt_down"
    AI_CONTROL = "ai_control"


MOVEMENT = {
    Zone.MOVE_BACKWARD: (State.MOVE_BACKWARD, State.MOVE_BACKWARD_SLOW),
    Zone.MOVE_FORWARD: (State.MOVE_FORWARD, State.MOVE_FORWARD_SLOW),
    Zone.TURN_LEFT: (State.TURN_LEFT, State.TURN_LEFT_SLOW),
    Zone.TURN_RIGHT: (State.TURN_RIGHT, State.TURN_RIGHT_SLOW),
}
MISC_GESTURES = {
    Gesture.GRIP: State.GRIP,
    Gesture.UNGRIP: State.UNGRIP,
    Gesture.MOVE_HEIGHT: State.MOVE_HEIGHT,
    Gesture.TILT_UP: State.TILT_UP,
    Gesture.TILT_DOWN: State.TILT_DOWN,
}


@dataclass(frozen=True)
class FsmConfig:
    confirm_time: float = 0.1  # s a new gesture must be seen before it acts (STOP acts at once)
    max_frame_age: float = 0.2  # s: an older frame means the camera stalled: STOP

    def __post_init__(self) -> None:
        check_fields(self, "state machine setting")
        if self.confirm_time < 0 or self.max_frame_age <= 0:
            raise InvalidValue(f"confirm_time must be >= 0 and max_frame_age > 0 s, got {self}")


def state_for(gesture: Gesture | None, zone: Zone | None) -> State:
    """The state one confirmed gesture in one zone asks for (priority: movement zones, MISC
    gestures, FLIP_HAND, STOP)."""
    if gesture is None or gesture is Gesture.STOP or zone is None:
        return State.STOP
    if zone in MOVEMENT:
        fast, slow = MOVEMENT[zone]
        return slow if gesture is Gesture.PRECISION else fast
    if gesture in MISC_GESTURES:
        return MISC_GESTURES[gesture]
    if gesture is Gesture.FLIP_HAND:
        return State.AI_CONTROL
    return State.STOP


class StateMachine:
    def __init__(self, config: FsmConfig | None = None):
        self.config = config or FsmConfig()
        self.state = State.STOP
        self._candidate: Gesture | None = None
        self._seen_since = 0.0

    def step(self, gesture: Gesture | None, zone: Zone | None, frame_time: float, now: float) -> State:
        """The state for this frame: `gesture` and `zone` of a frame captured at `frame_time`, seen
        at `now` (both s, one clock)."""
        if now - frame_time > self.config.max_frame_age:
            gesture = None  # the camera stalled: nothing it shows is current
        if gesture != self._candidate:
            self._candidate, self._seen_since = gesture, frame_time
        confirmed = gesture is Gesture.STOP or frame_time - self._seen_since >= self.config.confirm_time - 1e-9
        self.state = state_for(gesture if confirmed else None, zone)
        return self.state
