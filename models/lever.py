"""The lever: its potentiometer (shared/FACTS.md §3) and its handle's geometry as the gripper holds it.

The potentiometer is a 10-bit MCP3001 reading, linear in the angle, shared by sim/ (which quantizes
the true angle as the sensor would) and rig/ (which decodes the real ADC). Raw 124 reads -96
degrees, raw 917 reads +98 degrees.

The handle turns about the hinge (axis -Y), so a positive angle leans it toward the arm (-X). The
fingers clamp its sides (the handle lies in the X-Z plane, the fingers close along Y): the grasp
planner in sim/, the vision tracker and the run log all take the handle from here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from models import omx, scene
from models.errors import InvalidValue

ADC_BITS = 10
RAW_LOW, ANGLE_LOW = 124, math.radians(-96.0)
RAW_HIGH, ANGLE_HIGH = 917, math.radians(98.0)
RAD_PER_COUNT = (ANGLE_HIGH - ANGLE_LOW) / (RAW_HIGH - RAW_LOW)  # about 0.24 degrees

LEVER_RANGE = 1.57  # rad either way (models/rig.xml's hinge range)
GOAL_RANGE = (-1.2, 1.2)  # rad: the lever angles the task uses, goals and camera views alike (the expert reaches them)
HANDLE_LENGTH = float(scene.site_offset("lever_tip")[1][2])  # m from the hinge to the handle's tip

GRASP_HEIGHT = 0.078  # m along the handle from the hinge where the gripper takes it
PAD_CENTRE = 0.105  # m along the gripper from joint 4: where the handle sits between the pads
HANDLE_HALF_WIDTH = 0.017  # m, the handle's half width across Y (models/rig.xml)
FINGER_INNER_OFFSET = 0.020  # m: a finger's inner face is at this + finger position from the centre
CLAMPED_FINGERS = HANDLE_HALF_WIDTH - FINGER_INNER_OFFSET  # finger position that just touches the handle
# m: fingers stopped this near CLAMPED_FINGERS hold the handle; squeezed, they sink up to 4 mm past
# it (empty, they close to the end of their range, 7 mm past)
HOLD_FINGERS_BAND = (CLAMPED_FINGERS - 0.004, CLAMPED_FINGERS + 0.002)
HOLD_AXIS_DISTANCE = 0.02  # m: the point between the pads this near the handle's axis holds it
HANDLE_GRIP_SPAN = (0.02, 0.13)  # m along the handle from the hinge where the pads can hold it


@dataclass(frozen=True)
class Calibration:
    """Two (raw count, angle) points of the linear potentiometer; the rig's by default."""

    raw_low: int = RAW_LOW
    angle_low: float = ANGLE_LOW
    raw_high: int = RAW_HIGH
    angle_high: float = ANGLE_HIGH

    def __post_init__(self) -> None:
        if not 0 <= self.raw_low < self.raw_high < 2 ** ADC_BITS:
            raise InvalidValue(f"calibration raw counts {self.raw_low}, {self.raw_high} must rise within 0..1023")

    def to_angle(self, raw: int | np.ndarray) -> float | np.ndarray:
        slope = (self.angle_high - self.angle_low) / (self.raw_high - self.raw_low)
        if isinstance(raw, int):  # one count, as every simulated step reads: the same arithmetic without numpy's
            return self.angle_low + (raw - self.raw_low) * slope
        angle = self.angle_low + (np.asarray(raw) - self.raw_low) * slope
        return float(angle) if np.ndim(angle) == 0 else angle


RIG = Calibration()


def raw_to_angle(raw: int | np.ndarray) -> float | np.ndarray:
    """The rig's potentiometer reading as an angle (rad)."""
    return RIG.to_angle(raw)


def angle_to_raw(angle: float) -> int:
    """The ADC count the potentiometer gives at `angle` (rad), clipped to the 10-bit range."""
    raw = round(RAW_LOW + (angle - ANGLE_LOW) / RAD_PER_COUNT)
    return int(min(max(raw, 0), 2 ** ADC_BITS - 1))


def quantize(angle: float) -> float:
    """The angle as the potentiometer reports it."""
    return float(raw_to_angle(angle_to_raw(angle)))


def handle_point(hinge: np.ndarray, angle: float, height: float = GRASP_HEIGHT) -> np.ndarray:
    """A point on the handle's axis `height` above the hinge (world, m)."""
    return np.asarray(hinge, dtype=float) + height * np.array([-math.sin(angle), 0.0, math.cos(angle)])


def handle_tip(hinge: np.ndarray, angle: float) -> np.ndarray:
    return handle_point(hinge, angle, HANDLE_LENGTH)


def pad_centre(q: np.ndarray) -> np.ndarray:
    """The point between the finger pads (world), from the kinematics."""
    frame = omx.forward_kinematics(q)
    return frame[:3, 3] - (omx.A4 - PAD_CENTRE) * frame[:3, 0]


def held_lever_angle(q: np.ndarray, fingers: float, hinge: np.ndarray, angle: float) -> float | None:
    """The lever angle when the gripper holds the handle: the handle turns with the gripper, so its
    axis runs from the hinge through the point between the pads. None when the gripper does not
    hold it: the fingers are not stopped at the handle's width, or the pads are off the handle's
    axis as it stood at `angle`."""
    if not HOLD_FINGERS_BAND[0] <= fingers <= HOLD_FINGERS_BAND[1]:
        return None
    relative = pad_centre(q) - np.asarray(hinge, dtype=float)
    axis = np.array([-math.sin(angle), 0.0, math.cos(angle)])
    along = float(relative @ axis)
    if not HANDLE_GRIP_SPAN[0] <= along <= HANDLE_GRIP_SPAN[1] or \
            np.linalg.norm(relative - along * axis) > HOLD_AXIS_DISTANCE:
        return None
    return math.atan2(-relative[0], relative[2])
