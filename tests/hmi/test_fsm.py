import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from hmi.control import GRIP_WIDTH, MotionController, hand_distance, height_rate
from hmi.fsm import FsmConfig, State, StateMachine, state_for
from hmi.hand import Gesture, Hand, classify
from hmi.synthetic import POSES, landmarks
from hmi.zones import Zone, zone_centre, zone_of
from models import ArmState, omx

PERIOD = 0.05


def run(machine: StateMachine, frames, start: float = 0.0) -> list[State]:
    states = []
    for i, (gesture, zone) in enumerate(frames):
        t = start + i * PERIOD
        states.append(machine.step(gesture, zone, t, t))
    return states


def test_priorities_movement_zones_then_misc_gestures_then_flip():
    assert state_for(Gesture.GRIP, Zone.TURN_LEFT) is State.TURN_LEFT
    assert state_for(Gesture.PRECISION, Zone.MOVE_FORWARD) is State.MOVE_FORWARD_SLOW
    assert state_for(Gesture.STOP, Zone.MOVE_FORWARD) is State.STOP
    assert state_for(Gesture.GRIP, Zone.MISC) is State.GRIP
    assert state_for(Gesture.FLIP_HAND, Zone.MISC) is State.AI_CONTROL
    assert state_for(Gesture.PRECISION, Zone.MISC) is State.STOP
    assert state_for(None, Zone.MISC) is State.STOP


def test_a_new_gesture_acts_after_the_confirm_time_and_stop_at_once():
    machine = StateMachine(FsmConfig(confirm_time=0.1))
    states = run(machine, [(Gesture.GRIP, Zone.MISC)] * 4 + [(Gesture.STOP, Zone.MISC)])
    assert states == [State.STOP, State.STOP, State.GRIP, State.GRIP, State.STOP]


def test_losing_the_hand_stops_at_once_and_nothing_is_remembered():
    machine = StateMachine()
    states = run(machine, [(Gesture.FLIP_HAND, Zone.MISC)] * 5 + [(None, None)] + [(Gesture.FLIP_HAND, Zone.MISC)])
    assert states[4] is State.AI_CONTROL
    assert states[5] is State.STOP  # the original kept FLIP_HAND here and the agent ran on
    assert states[6] is State.STOP  # coming back, the gesture is confirmed afresh


def test_a_stale_frame_stops():
    machine = StateMachine(FsmConfig(max_frame_age=0.2))
    for i in range(5):
        machine.step(Gesture.FLIP_HAND, Zone.MISC, i * PERIOD, i * PERIOD)
    assert machine.state is State.AI_CONTROL
    assert machine.step(Gesture.FLIP_HAND, Zone.MISC, 0.2, 0.5) is State.STOP  # the camera stalled


def test_hand_distance_from_apparent_size_recovers_the_distance():
    for distance in (0.45, 0.58, 0.7):
        hand = landmarks(POSES[Gesture.MOVE_HEIGHT], (0.5, 0.5), distance, 640, 480)
        assert abs(hand_distance(hand, 640, 480) - distance) < 0.02
    assert height_rate(0.44) > 0 > height_rate(0.72)
    assert height_rate(None) == 0.0


def _state(q) -> ArmState:
    return ArmState(q=np.asarray(q, dtype=float), dq=np.zeros(4), gripper=0.01, timestamp=0.0)


def test_controller_moves_the_tool_as_the_state_asks():
    controller = MotionController(period=PERIOD)
    q = omx.HOME
    tool = omx.forward_kinematics(q)[:3, 3]
    forward = controller.command(State.MOVE_FORWARD, _state(q))
    moved = omx.forward_kinematics(q + forward.dq)[:3, 3]
    assert math.isclose(np.hypot(moved[0] - omx.BASE_X, moved[1]) - np.hypot(tool[0] - omx.BASE_X, tool[1]),
                        0.0833 * PERIOD, rel_tol=1e-3)
    left = controller.command(State.TURN_LEFT, _state(q))
    assert math.isclose(left.dq[0], math.radians(19.10) * PERIOD, rel_tol=1e-6)
    slow = controller.command(State.TURN_LEFT_SLOW, _state(q))
    assert math.isclose(slow.dq[0], math.radians(3.82) * PERIOD, rel_tol=1e-3)
    assert controller.command(State.GRIP, _state(q)).gripper == GRIP_WIDTH
    assert np.all(controller.command(State.STOP, _state(q)).dq == 0)


landmark_arrays = st.lists(st.floats(-0.5, 1.5, allow_nan=False), min_size=63, max_size=63)


@settings(max_examples=150, deadline=None)
@given(frames=st.lists(st.one_of(st.none(), landmark_arrays, st.sampled_from(list(POSES))), min_size=1, max_size=12),
       q=st.lists(st.floats(0.0, 1.0), min_size=4, max_size=4))
def test_random_landmark_streams_stay_within_the_limits_and_losing_the_hand_stops(frames, q):
    q = omx.LOWER + (omx.UPPER - omx.LOWER) * np.array(q)
    machine, controller = StateMachine(), MotionController(period=PERIOD)
    for i, frame in enumerate(frames + [None]):
        if frame is None:
            hand = None
        elif isinstance(frame, Gesture):
            hand = landmarks(POSES[frame], zone_centre(Zone.MISC, 640, 480), 0.6, 640, 480)
        else:
            hand = Hand.from_arrays(np.reshape(frame, (21, 3)))
        zone = zone_of(hand.palm(), 640, 480) if hand is not None else None
        state = machine.step(classify(hand), zone, i * PERIOD, i * PERIOD)
        command = controller.command(state, _state(q), hand_distance(hand, 640, 480) if hand else None)
        assert np.all(np.abs(command.dq) <= omx.SERVO_SPEED * PERIOD)
        assert omx.GRIPPER_RANGE[0] <= command.gripper <= omx.GRIPPER_RANGE[1]
        if hand is None:
            assert state is State.STOP and np.all(command.dq == 0)
