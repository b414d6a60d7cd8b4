"""The lever's potentiometer (shared/FACTS.md §3): a 10-bit MCP3001 reading, linear in the angle.

Shared by sim/ (which quantizes the true angle as the sensor would) and rig/ (which decodes the
real ADC). Raw 124 reads -96 degrees, raw 917 reads +98 degrees.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

ADC_BITS = 10
RAW_LOW, ANGLE_LOW = 124, math.radians(-96.0)
RAW_HIGH, ANGLE_HIGH = 917, math.radians(98.0)
RAD_PER_COUNT = (ANGLE_HIGH - ANGLE_LOW) / (RAW_HIGH - RAW_LOW)  # about 0.24 degrees
SUCCESS_THRESHOLD = 0.025  # rad: the lever is at its goal within this (thesis eq. 3.3)


LEVER_RANGE = 1.57  # rad either way (models/rig.xml's hinge range)
HANDLE_LENGTH = 0.09  # m from the hinge to the handle's tip (models/rig.xml's lever_tip site)


@dataclass(frozen=True)
class Calibration:
    """Two (raw count, angle) points of the linear potentiometer; the rig's by default."""

    raw_low: int = RAW_LOW
    angle_low: float = ANGLE_LOW
    raw_high: int = RAW_HIGH
    angle_high: float = ANGLE_HIGH

    def __post_init__(self) -> None:
        if not 0 <= self.raw_low < self.raw_high < 2 ** ADC_BITS:
            raise ValueError(f"calibration raw counts {self.raw_low}, {self.raw_high} must rise within 0..1023")

    def to_angle(self, raw: int | np.ndarray) -> float | np.ndarray:
        slope = (self.angle_high - self.angle_low) / (self.raw_high - self.raw_low)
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
