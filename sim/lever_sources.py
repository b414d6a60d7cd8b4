"""How a LeverPull agent sees the lever: each source an object the env is handed (the vision source,
which needs cameras and OpenCV, is built above sim, by the application).

A source is told when an episode's lever is placed (`start`, before the arm takes its start pose)
and read once a step (`read`); its readings carry their uncertainty, which the safety filter allows
for around the handle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Protocol

import numpy as np

from models import LeverReading, LeverSource
from models.errors import InvalidValue, check_fields
from sim.arm import SimArm


class LeverSensor(Protocol):
    name: str  # the source's name in a config (LeverPullConfig.lever_source)

    def start(self, arm: SimArm, rng: np.random.Generator) -> None:
        """A new episode: the lever is placed, the arm about to take its start pose."""

    def read(self, arm: SimArm, rng: np.random.Generator) -> LeverReading: ...


@dataclass(frozen=True)
class EstimateNoise:
    """How the `estimated` lever source errs: a stand-in for the lever camera's estimate. The defaults
    are its bench on rendered frames (`mimir bench vision`, 2026-12-16: angle sigma 0.0011 rad, no
    bias, 0.45 mm off, no frame missed in 600) with a real camera's margin: five times the noise
    (sensor noise, motion blur of a turning handle), its pose calibration's error as bias (the lever
    read through a located camera: within 0.3 deg and 2 mm), and one frame in fifty lost."""

    angle_sigma: float = 0.005  # rad, per reading
    angle_bias_sigma: float = 0.005  # rad, drawn once per episode
    position_sigma: float = 0.001  # m, per reading and axis
    position_bias_sigma: float = 0.002  # m, per episode and axis
    dropout: float = 0.02  # chance a reading is lost and the previous one is kept

    def __post_init__(self) -> None:
        check_fields(self, "estimate")
        for f in fields(self):
            if getattr(self, f.name) < 0:
                raise InvalidValue(f"estimate {f.name} must not be negative, got {getattr(self, f.name)}")
        if not self.dropout < 1.0:
            raise InvalidValue(f"estimate dropout {self.dropout} must be below 1: some readings must arrive")

    def angle_bound(self) -> float:
        """rad an estimate is off by, but for about 0.3 % of readings: 3 sigma of noise and bias."""
        return 3.0 * math.hypot(self.angle_sigma, self.angle_bias_sigma)


class MeasuredLever:
    """The potentiometer: the true angle quantized to its ADC count, the hinge where the rig has it."""

    name = LeverSource.MEASURED.value

    def start(self, arm: SimArm, rng: np.random.Generator) -> None:
        pass

    def read(self, arm: SimArm, rng: np.random.Generator) -> LeverReading:
        return arm.lever_reading(LeverSource.MEASURED)


class EstimatedLever:
    """The true lever with a per-episode bias, per-reading noise and dropped readings (`noise`)."""

    name = LeverSource.ESTIMATED.value

    def __init__(self, noise: EstimateNoise | None = None):
        self.noise = noise or EstimateNoise()
        self._angle_bias = 0.0
        self._position_bias = np.zeros(3)
        self._last: LeverReading | None = None

    def start(self, arm: SimArm, rng: np.random.Generator) -> None:
        self._angle_bias = float(rng.normal(0.0, self.noise.angle_bias_sigma))
        self._position_bias = rng.normal(0.0, self.noise.position_bias_sigma, size=3)
        self._last = None

    def read(self, arm: SimArm, rng: np.random.Generator) -> LeverReading:
        noise = self.noise
        if self._last is not None and rng.random() < noise.dropout:
            return self._last
        truth = arm.lever_reading(LeverSource.GROUND_TRUTH)
        self._last = replace(truth, angle=float(truth.angle + self._angle_bias + rng.normal(0.0, noise.angle_sigma)),
                             position=truth.position + self._position_bias + rng.normal(0.0, noise.position_sigma, size=3),
                             source=LeverSource.ESTIMATED, uncertainty=noise.angle_bound())
        return self._last
