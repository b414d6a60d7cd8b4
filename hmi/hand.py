"""The hand model: which fingers are extended (by the bends of the bones in the metric landmarks, or
the thesis's chained frames, eqs. 4.2-4.6, in the image) and the gestures.

Landmarks are MediaPipe's 21 points (0 wrist; 1-4 thumb; 5-8 index; 9-12 middle; 13-16 ring;
17-20 pinky): `landmarks` in normalized image coordinates (x right, y down, z depth relative to
the wrist, on x's scale), `world` in metres about the hand's centre. A left hand is mirrored
(x -> -x) before anything is measured, so every rule is written for a right hand and either hand
works.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from models.errors import InvalidValue, check_fields

WRIST = 0
FINGERS = {"thumb": (1, 2, 3, 4), "index": (5, 6, 7, 8), "middle": (9, 10, 11, 12), "ring": (13, 14, 15, 16),
           "pinky": (17, 18, 19, 20)}
PALM = (0, 1, 5, 9, 13, 17)  # the palm position is their mean (thesis §4.3.2)


class Gesture(enum.Enum):
    STOP = "stop"
    GRIP = "grip"
    UNGRIP = "ungrip"
    PRECISION = "precision"
    TILT_UP = "tilt_up"
    TILT_DOWN = "tilt_down"
    MOVE_HEIGHT = "move_height"
    FLIP_HAND = "flip_hand"


FINGER_RULES = ("world", "image")


@dataclass(frozen=True)
class Thresholds:
    """When a finger counts as extended, and the wrist's tilts, in radians (the panel shows degrees).

    The `world` rule reads MediaPipe's metric world landmarks: a finger is extended while its three
    joints bend less than `finger_bend` in all (the angles between its bones, from the palm's
    wrist-to-knuckle line on), the thumb while its tip lies past the index knuckle, away from the
    palm: the angle at the index knuckle between the pinky knuckle and the thumb tip exceeds
    `thumb_out`. Both hold whatever the hand's size, distance or turn. The `image` rule is the
    original's chained frames in image coordinates with its tuned `thumb` and `finger` (FACTS §5);
    it is also what a hand without world landmarks is read by."""

    thumb: float = math.radians(-15.0)  # image rule: thumb extended when delta of both outer joints exceeds this
    finger: float = math.radians(25.0)  # image rule: closed when any |delta| or |gamma| of its outer joints exceeds this
    wrist_up: float = math.radians(-10.0)  # wrist angle below this: TILT_UP
    wrist_down: float = math.radians(15.0)  # wrist angle above this: TILT_DOWN
    # world rule, set on the real-hands landmarks (shared/testdata/real_hands): extended fingers bent
    # 25-86 deg in all, folded ones 136 deg and more; thumbs out 98-168 deg, folded 43-78 deg
    finger_bend: float = math.radians(110.0)
    thumb_out: float = math.radians(90.0)
    rule: str = "world"

    def __post_init__(self) -> None:
        check_fields(self, "gesture threshold")
        if self.rule not in FINGER_RULES:
            raise InvalidValue(f"finger rule {self.rule!r} is not one of {', '.join(FINGER_RULES)}")


DEFAULT_THRESHOLDS = Thresholds()


@dataclass(frozen=True)
class Hand:
    landmarks: np.ndarray  # (21, 3) normalized image coordinates, as MediaPipe gives them
    world: np.ndarray | None  # (21, 3) metres, or None when only image landmarks are known
    handedness: str  # "Right" or "Left"
    score: float = 1.0

    @classmethod
    def from_arrays(cls, landmarks, world=None, handedness: str = "Right", score: float = 1.0) -> "Hand":
        landmarks = np.asarray(landmarks, dtype=float)
        if landmarks.ndim == 2 and landmarks.shape[-1] == 2:
            landmarks = np.column_stack([landmarks, np.zeros(len(landmarks))])
        if landmarks.shape != (21, 3):
            raise InvalidValue(f"a hand has 21 landmarks of (x, y[, z]); got an array of shape {landmarks.shape}")
        if world is not None:
            world = np.asarray(world, dtype=float)
            if world.shape != (21, 3):
                raise InvalidValue(f"world landmarks must be 21 points of (x, y, z) m; got shape {world.shape}")
        if handedness not in ("Right", "Left"):
            raise InvalidValue(f"handedness must be 'Right' or 'Left', got {handedness!r}")
        return cls(landmarks, world, handedness, float(score))

    def as_right_hand(self) -> np.ndarray:
        """The image landmarks, mirrored for a left hand so they look like a right hand's."""
        points = self.landmarks.copy()
        if self.handedness == "Left":
            points[:, 0] = -points[:, 0]
        return points

    def palm(self) -> np.ndarray:
        """Palm position (x, y) in normalized image coordinates, unmirrored."""
        return self.landmarks[list(PALM), :2].mean(axis=0)


def _rz(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _ry(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def finger_angles(points: np.ndarray) -> dict[str, np.ndarray]:
    """(delta, gamma) of every joint of every finger: rows of (4, 2) per finger, radians.

    Frame 0 sits at the wrist, turned by delta_0 = atan2(y0, x0) (eq. 4.2). Each joint is
    expressed in the previous joint's frame; delta = atan2(y, x), gamma = -atan2(z, sqrt(x^2 + y^2))
    (eqs. 4.5, 4.6); the next frame is [Rz(delta) Ry(gamma) | t] at that joint (eq. 4.3), so its
    X axis runs along the link just measured and the next angles are the bends at that joint."""
    wrist = points[WRIST]
    base_rotation = _rz(math.atan2(wrist[1], wrist[0]))
    base_origin = np.array([wrist[0], wrist[1], 0.0])
    angles = {}
    for name, joints in FINGERS.items():
        rotation, origin = base_rotation, base_origin
        rows = []
        for k in joints:
            x, y, z = rotation.T @ (points[k] - origin)
            delta, gamma = math.atan2(y, x), -math.atan2(z, math.hypot(x, y))
            rows.append((delta, gamma))
            origin = points[k]
            rotation = rotation @ _rz(delta) @ _ry(gamma)
        angles[name] = np.array(rows)
    return angles


def finger_states(hand: Hand, thresholds: Thresholds = DEFAULT_THRESHOLDS) -> tuple[bool, ...]:
    """Five booleans, thumb to pinky: True where the finger is extended (see Thresholds)."""
    if thresholds.rule == "world" and hand.world is not None:
        return _world_finger_states(hand.world, thresholds)
    angles = finger_angles(hand.as_right_hand())
    thumb = bool(np.all(angles["thumb"][2:, 0] > thresholds.thumb))
    others = tuple(bool(np.all(np.abs(angles[name][2:]) <= thresholds.finger))
                   for name in ("index", "middle", "ring", "pinky"))
    return (thumb, *others)


def finger_bends(world: np.ndarray) -> dict[str, float]:
    """Each finger's bend (rad): the sum of the angles between its successive bones, the first bone
    being the palm's line from the wrist to its knuckle; 0 for a finger straight out of the palm."""
    bends = {}
    for name, joints in FINGERS.items():
        if name == "thumb":
            continue
        bones = np.diff(world[[WRIST, *joints]], axis=0)
        bends[name] = float(sum(_angle(a, b) for a, b in zip(bones[:-1], bones[1:])))
    return bends


def thumb_spread(world: np.ndarray) -> float:
    """The angle (rad) at the index knuckle between the pinky knuckle and the thumb tip: small when the
    thumb lies across the palm, past 90 deg when its tip is out beyond the index finger's side."""
    index, pinky, tip = world[FINGERS["index"][0]], world[FINGERS["pinky"][0]], world[FINGERS["thumb"][-1]]
    return _angle(pinky - index, tip - index)


def _world_finger_states(world: np.ndarray, thresholds: Thresholds) -> tuple[bool, ...]:
    bends = finger_bends(world)
    return (thumb_spread(world) > thresholds.thumb_out,
            *(bends[name] < thresholds.finger_bend for name in ("index", "middle", "ring", "pinky")))


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    cosine = float(a @ b) / max(float(np.linalg.norm(a) * np.linalg.norm(b)), 1e-12)
    return math.acos(min(1.0, max(-1.0, cosine)))


def wrist_angle(hand: Hand) -> float:
    """The hand's lean in the image: the angle of the wrist-to-middle-knuckle line from straight
    up, positive when the fingers lean toward the thumb side of a right hand held palm to the camera
    (the original's wrist angle between the wrist and the fingertips, thesis §4.3.4)."""
    points = hand.as_right_hand()
    dx, dy = points[9, :2] - points[WRIST, :2]
    return math.atan2(dx, -dy)


def classify(hand: Hand | None, thresholds: Thresholds | None = None) -> Gesture | None:
    """The gesture of one frame by the original's decision order (FACTS §5); None for none."""
    if hand is None:
        return None
    thresholds = thresholds or DEFAULT_THRESHOLDS
    thumb, index, middle, ring, pinky = finger_states(hand, thresholds)
    fingers = (index, middle, ring, pinky)
    if not thumb and not any(fingers):
        return Gesture.GRIP
    if thumb and all(fingers):
        points = hand.as_right_hand()
        return Gesture.FLIP_HAND if points[4, 0] < points[20, 0] else Gesture.UNGRIP
    if pinky and not thumb and not any(fingers[:3]):
        return Gesture.PRECISION
    if not thumb and all(fingers):
        angle = wrist_angle(hand)
        if angle < thresholds.wrist_up:
            return Gesture.TILT_UP
        if angle > thresholds.wrist_down:
            return Gesture.TILT_DOWN
        return None
    if index and not thumb and not any(fingers[1:]):
        return Gesture.MOVE_HEIGHT
    if thumb and not any(fingers):
        return Gesture.STOP
    return None
