"""Synthetic hands: a right hand's skeleton posed finger by finger, placed in front of the operator
camera and turned into MediaPipe-style landmarks (normalized image points and metric world
points). The scripted operator of `mimir demo` and the tests use it, so what they feed the hand
model has the shape of MediaPipe's output, not a shortcut around it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hmi.camera import OPERATOR_FOCAL_SHARE
from hmi.hand import Gesture, Hand

# the skeleton of a right hand held palm to the camera, fingers up: x toward the thumb, y along
# the fingers, metres from the wrist; each finger's knuckle, then its link lengths
KNUCKLES = {"thumb": (0.022, 0.022), "index": (0.024, 0.085), "middle": (0.004, 0.09),
            "ring": (-0.015, 0.085), "pinky": (-0.032, 0.074)}
LINKS = {"thumb": (0.035, 0.032, 0.026), "index": (0.040, 0.025, 0.021), "middle": (0.045, 0.028, 0.022),
         "ring": (0.042, 0.026, 0.021), "pinky": (0.032, 0.020, 0.018)}
THUMB_SPLAY = math.radians(35.0)  # an extended thumb points this far out from the fingers
CURL = (math.radians(75.0), math.radians(95.0), math.radians(60.0))  # a closed finger's three bends
THUMB_FOLD = math.radians(55.0)  # each thumb joint of a closed thumb folds this far across the palm
TILT_LEAN = math.radians(30.0)  # the lean of the whole hand for TILT_UP / TILT_DOWN


@dataclass(frozen=True)
class HandPose:
    extended: tuple[bool, bool, bool, bool, bool]  # thumb to pinky
    palm_to_camera: bool = True  # False: the back of the hand faces the camera (FLIP_HAND)
    lean: float = 0.0  # rad, the hand's roll in the image, positive toward the thumb


POSES = {
    Gesture.STOP: HandPose((True, False, False, False, False)),
    Gesture.GRIP: HandPose((False, False, False, False, False)),
    Gesture.UNGRIP: HandPose((True, True, True, True, True)),
    Gesture.FLIP_HAND: HandPose((True, True, True, True, True), palm_to_camera=False),
    Gesture.PRECISION: HandPose((False, False, False, False, True)),
    Gesture.MOVE_HEIGHT: HandPose((False, True, False, False, False)),
    Gesture.TILT_UP: HandPose((False, True, True, True, True), lean=-TILT_LEAN),
    Gesture.TILT_DOWN: HandPose((False, True, True, True, True), lean=TILT_LEAN),
}


def _finger(name: str, extended: bool) -> np.ndarray:
    """The finger's four points (knuckle first) in the hand frame (x thumbward, y up, z out of the palm)."""
    points = [np.array([*KNUCKLES[name], 0.0])]
    heading = THUMB_SPLAY if name == "thumb" else 0.0  # from +y toward +x
    pitch = 0.0  # from the palm plane toward +z (a curling finger bends out of the palm)
    for i, length in enumerate(LINKS[name]):
        if not extended:
            if name == "thumb":
                heading -= THUMB_FOLD
            else:
                pitch += CURL[i]
        step = length * np.array([math.sin(heading) * math.cos(pitch), math.cos(heading) * math.cos(pitch),
                                  math.sin(pitch)])
        points.append(points[-1] + step)
    return np.array(points)


def skeleton(pose: HandPose) -> np.ndarray:
    """21 points, MediaPipe's order, in the hand frame (metres)."""
    points = np.zeros((21, 3))
    for k, name in enumerate(("thumb", "index", "middle", "ring", "pinky")):
        points[1 + 4 * k: 5 + 4 * k] = _finger(name, pose.extended[k])
    return points


def landmarks(pose: HandPose, palm: tuple[float, float], distance: float, width: int, height: int,
              handedness: str = "Right") -> Hand:
    """The hand in front of the operator camera: its palm centre seen at normalized image point
    `palm`, `distance` metres away; landmarks as MediaPipe gives them (a left hand is the mirror
    image of the right)."""
    hand = skeleton(pose)
    if not pose.palm_to_camera:
        hand[:, 0] = -hand[:, 0]  # turned over: the thumb crosses to the other side
        hand[:, 2] = -hand[:, 2]
    c, s = math.cos(pose.lean), math.sin(pose.lean)
    hand[:, :2] = hand[:, :2] @ np.array([[c, -s], [s, c]])  # fingers toward +x (the thumb) by `lean`
    # camera axes: x right, y down, z away; the palm faces the camera (its normal is -z)
    camera = np.column_stack([hand[:, 0], -hand[:, 1], -hand[:, 2]])
    if handedness == "Left":
        camera[:, 0] = -camera[:, 0]
    palm_points = camera[[0, 1, 5, 9, 13, 17]].mean(axis=0)
    world = camera - palm_points
    focal_x = OPERATOR_FOCAL_SHARE
    focal_y = OPERATOR_FOCAL_SHARE * width / height
    centre = np.array([(palm[0] - 0.5) / focal_x * distance, (palm[1] - 0.5) / focal_y * distance, distance])
    points = world + centre
    image = np.column_stack([0.5 + focal_x * points[:, 0] / points[:, 2],
                             0.5 + focal_y * points[:, 1] / points[:, 2],
                             focal_x * (points[:, 2] - points[0, 2]) / distance])
    return Hand.from_arrays(image, world, handedness)
