"""The operator workspace zones (FACTS §6), in resolution-independent coordinates.

The original drew them on a 1920x1080 image: a circle centred 100 px below the image's bottom
edge with radii 375 and 800 px, the ring between split by two lines of slope +-1.229 through
(+-30 px, 0) from the centre. Here every length is a share of the image height and x is measured
from the image's centre, so the zones keep their shape on any resolution (on a 4:3 image the
outer zones simply reach further sideways).
"""

from __future__ import annotations

import enum
import math

import numpy as np

from models import scene

ORIGINAL_HEIGHT = float(scene.D435_SIZE[1])  # px: the original's operator image
CENTRE_BELOW = (1180.0 - ORIGINAL_HEIGHT) / ORIGINAL_HEIGHT  # circle centre below the bottom edge
INNER_RADIUS = 375.0 / ORIGINAL_HEIGHT
OUTER_RADIUS = 800.0 / ORIGINAL_HEIGHT
SPLIT_SLOPE = 1.229
SPLIT_OFFSET = 30.0 / ORIGINAL_HEIGHT


class Zone(enum.Enum):
    MOVE_BACKWARD = "move_backward"
    TURN_LEFT = "turn_left"
    TURN_RIGHT = "turn_right"
    MISC = "misc"
    MOVE_FORWARD = "move_forward"


def centred(point: np.ndarray, width: int, height: int) -> tuple[float, float]:
    """A normalized image point (x, y in [0, 1]) as (u, v): in image heights from the circle's
    centre, v up."""
    u = (float(point[0]) - 0.5) * width / height
    v = 1.0 + CENTRE_BELOW - float(point[1])
    return u, v


def zone_of(point: np.ndarray, width: int, height: int) -> Zone:
    """The zone a normalized image point (the palm) lies in; lookup order backward, left, right,
    misc, forward (FACTS §6)."""
    u, v = centred(point, width, height)
    radius = math.hypot(u, v)
    if radius < INNER_RADIUS:
        return Zone.MOVE_BACKWARD
    if radius <= OUTER_RADIUS:
        if u < 0 and v < -SPLIT_SLOPE * (u + SPLIT_OFFSET):
            return Zone.TURN_LEFT
        if u > 0 and v < SPLIT_SLOPE * (u - SPLIT_OFFSET):
            return Zone.TURN_RIGHT
        return Zone.MISC
    return Zone.MOVE_FORWARD


def zone_centre(zone: Zone, width: int, height: int) -> np.ndarray:
    """A normalized image point well inside `zone` (for scripted operators and tests)."""
    middle = 0.5 * (INNER_RADIUS + OUTER_RADIUS)
    side = math.atan(SPLIT_SLOPE) * 0.5  # half-way between the split line and the horizontal
    u, v = {
        Zone.MOVE_BACKWARD: (0.0, 0.5 * (CENTRE_BELOW + INNER_RADIUS)),
        Zone.TURN_LEFT: (-middle * math.cos(side), middle * math.sin(side)),
        Zone.TURN_RIGHT: (middle * math.cos(side), middle * math.sin(side)),
        Zone.MISC: (0.0, middle),
        Zone.MOVE_FORWARD: (0.0, OUTER_RADIUS + 0.5 * (1.0 + CENTRE_BELOW - OUTER_RADIUS)),
    }[zone]
    return np.array([0.5 + u * height / width, 1.0 + CENTRE_BELOW - v])


def zone_outline(zone: Zone, width: int, height: int, samples: int = 60) -> np.ndarray:
    """Pixel points along the zone's boundary, for drawing (the panel)."""
    angles = {Zone.TURN_LEFT: (math.pi - math.atan(SPLIT_SLOPE), math.pi),
              Zone.TURN_RIGHT: (0.0, math.atan(SPLIT_SLOPE)),
              Zone.MISC: (math.atan(SPLIT_SLOPE), math.pi - math.atan(SPLIT_SLOPE))}
    if zone in angles:
        a = np.linspace(*angles[zone], samples)
        ring = np.concatenate([np.column_stack([OUTER_RADIUS * np.cos(a), OUTER_RADIUS * np.sin(a)]),
                               np.column_stack([INNER_RADIUS * np.cos(a[::-1]), INNER_RADIUS * np.sin(a[::-1])])])
    else:
        radius = INNER_RADIUS if zone is Zone.MOVE_BACKWARD else OUTER_RADIUS
        a = np.linspace(0.0, math.pi, samples)
        ring = np.column_stack([radius * np.cos(a), radius * np.sin(a)])
    x = (0.5 * width / height + ring[:, 0]) * height
    y = (1.0 + CENTRE_BELOW - ring[:, 1]) * height
    return np.column_stack([x, y])
