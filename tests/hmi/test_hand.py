import math

import numpy as np
import pytest

from hmi.hand import Gesture, Hand, Thresholds, classify, finger_angles, finger_states
from hmi.synthetic import NO_GESTURE, POSES, landmarks
from hmi.zones import Zone, zone_centre, zone_of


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


def test_thumb_up_sits_near_its_threshold_and_moving_it_changes_the_gesture(photo_hand):
    hand = photo_hand("thumb_up")
    delta = finger_angles(hand.as_right_hand())["thumb"][2, 0]
    assert abs(math.degrees(delta) + 15.0) < 2.0
    assert classify(hand, Thresholds(thumb=delta + math.radians(1.0))) is Gesture.GRIP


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
