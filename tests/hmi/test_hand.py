import json
import math

import numpy as np
import pytest

from hmi.hand import FINGERS, Gesture, Hand, Thresholds, classify, finger_angles, finger_bends, finger_states, thumb_spread
from hmi.synthetic import POSES, HandPose, landmarks
from hmi.zones import Zone, zone_centre, zone_of

NO_GESTURE = HandPose((False, True, True, False, False))  # victory: no gesture


@pytest.mark.parametrize("name, gesture", [
    ("fist", Gesture.GRIP), ("thumb_up", Gesture.STOP), ("pointing_up", Gesture.MOVE_HEIGHT), ("victory", None),
    ("thumb_up_rotated", Gesture.STOP), ("pointing_up_rotated", Gesture.MOVE_HEIGHT),
])
def test_real_photos_give_the_originals_gestures(photo_hand, name, gesture):
    assert classify(photo_hand(name)) is gesture


def test_finger_states_of_real_photos(photo_hand):
    assert finger_states(photo_hand("fist")) == (False,) * 5
    assert finger_states(photo_hand("pointing_up")) == (False, True, False, False, False)
    assert finger_states(photo_hand("victory")) == (False, True, True, False, False)


def test_thumb_up_sits_near_the_image_rules_threshold_and_moving_it_changes_the_gesture(photo_hand):
    hand = photo_hand("thumb_up")
    delta = finger_angles(hand.as_right_hand())["thumb"][2, 0]
    assert abs(math.degrees(delta) + 15.0) < 2.0
    assert classify(hand, Thresholds(rule="image")) is Gesture.STOP
    assert classify(hand, Thresholds(thumb=delta + math.radians(1.0), rule="image")) is Gesture.GRIP


def test_a_left_hand_is_the_mirror_of_a_right_hand(photo_hand):
    right = photo_hand("fist")
    mirrored = Hand.from_arrays(np.column_stack([1.0 - right.landmarks[:, 0], right.landmarks[:, 1:]]),
                                handedness="Left")
    assert finger_states(mirrored) == finger_states(right)
    assert classify(mirrored) is classify(right)
    # the photo pairs of left and right hands read alike
    assert finger_states(photo_hand("left_up_hand")) == finger_states(photo_hand("right_up_hand"))


def test_bad_arrays_are_refused_with_the_shape():
    with pytest.raises(ValueError, match="21 landmarks"):
        Hand.from_arrays(np.zeros((20, 3)))
    with pytest.raises(ValueError, match="handedness"):
        Hand.from_arrays(np.zeros((21, 3)), handedness="Middle")


@pytest.mark.parametrize("side", ["Right", "Left"])
@pytest.mark.parametrize("gesture", list(POSES) + [None])
def test_synthetic_poses_read_as_their_gesture_in_every_zone(gesture, side):
    pose = POSES[gesture] if gesture else NO_GESTURE
    for zone in Zone:
        for distance in (0.45, 0.6, 0.72):
            hand = landmarks(pose, zone_centre(zone, 640, 480), distance, 640, 480, side)
            assert classify(hand) is gesture
            assert zone_of(hand.palm(), 640, 480) is zone


def test_zones_keep_their_shape_across_resolutions():
    for zone in Zone:
        point = zone_centre(zone, 1920, 1080)
        assert zone_of(point, 1920, 1080) is zone
        assert zone_of(point, 1280, 720) is zone  # the same aspect: the same normalized point


def test_the_originals_zone_pixels():
    # at 1920 x 1080: the circle's centre is (960, 1180); r1 = 375 px, r2 = 800 px
    at = lambda x, y: zone_of(np.array([x / 1920, y / 1080]), 1920, 1080)  # noqa: E731
    assert at(960, 1180 - 300) is Zone.MOVE_BACKWARD
    assert at(960, 1180 - 500) is Zone.MISC
    assert at(960, 1180 - 900) is Zone.MOVE_FORWARD
    assert at(960 - 600, 1180 - 100) is Zone.TURN_LEFT
    assert at(960 + 600, 1180 - 100) is Zone.TURN_RIGHT


def _real_hands():
    from conftest import REAL_HANDS

    records = json.loads(REAL_HANDS.read_text())
    return [(r["label"], Hand.from_arrays(r["landmarks"], r["world_landmarks"], r["handedness"]))
            for r in records if r["found"]]


def test_the_world_rule_reads_real_hands_that_the_image_rule_misreads():
    four = [hand for label, hand in _real_hands() if label == "four"]
    assert all(finger_states(hand) == (False, True, True, True, True) for hand in four)
    # the original's rule reads the folded thumb as extended, and the arm goes to the agent
    assert all(classify(hand, Thresholds(rule="image")) is Gesture.FLIP_HAND for hand in four)
    assert not any(classify(hand) is Gesture.FLIP_HAND for hand in four)


def test_the_world_rule_holds_whatever_the_hands_turn_size_and_side():
    rng = np.random.default_rng(3)
    for _, hand in _real_hands():
        turn, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        turn *= np.sign(np.linalg.det(turn))  # a rotation
        scale = rng.uniform(0.6, 1.6)
        turned = Hand.from_arrays(hand.landmarks, hand.world @ turn.T * scale, hand.handedness)
        mirrored = Hand.from_arrays(hand.landmarks, hand.world * [-1.0, 1.0, 1.0], hand.handedness)
        assert finger_states(turned) == finger_states(mirrored) == finger_states(hand)


FINGERS_ORDER = list(FINGERS)


def test_finger_bend_and_thumb_spread_measure_the_pose():
    straight = np.zeros((21, 3))  # every finger straight out of the wrist, fanned out in the palm's plane
    for name, joints in FINGERS.items():
        fan = math.radians(15) * (FINGERS_ORDER.index(name) - 2)
        for k, joint in enumerate(joints):
            straight[joint] = np.array([math.sin(fan), math.cos(fan), 0.0]) * (0.05 + 0.03 * (k + 1))
    assert all(bend == pytest.approx(0.0, abs=1e-6) for bend in finger_bends(straight).values())
    curled = straight.copy()
    along = straight[6] - straight[5]
    down = np.array([0.0, 0.0, -0.02])
    curled[7] = straight[6] + down  # index: 90 deg at the PIP joint, 90 more at the DIP joint
    curled[8] = curled[7] - along
    assert finger_bends(curled)["index"] == pytest.approx(math.pi, abs=1e-6)
    out = straight.copy()
    out[4] = straight[5] + (straight[5] - straight[17])  # the thumb tip out beyond the index knuckle
    across = straight.copy()
    across[4] = straight[13]  # on the ring knuckle
    assert thumb_spread(out) > math.radians(90) > thumb_spread(across)
    with pytest.raises(ValueError, match="finger rule"):
        Thresholds(rule="palm")
    with pytest.raises(ValueError, match="finger_bend"):
        Thresholds(finger_bend=float("nan"))
