"""Rig variation: a simulated rig that differs from the model as a built one does, drawn anew each
episode (LeverPull's `variation` table). Servo gains and loads vary from unit to unit, friction
grows with wear, the lever's friction depends on how its potentiometer is mounted, a USB adapter
adds latency, the lever stands a few millimetres from where it is said to, the potentiometer reads
a little off. Each factor is a range drawn uniformly; the defaults leave the rig as models/rig.xml
has it. WIDE is the spread the robustness bench (`mimir bench robustness`) measures across.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from models import LeverReading, scene
from models.errors import InvalidValue, check_fields

MAX_SCALE = 10.0  # a factor of more than this on a physical constant is a typo, not a rig
MAX_LATENCY = 2  # control steps
MAX_HINGE_OFFSET = 0.02  # m
MAX_POT_OFFSET = math.radians(5.0)
SCALES = ("servo_stiffness", "servo_damping", "joint_friction", "gripper_force", "lever_friction",
          "lever_damping", "handle_mass")
PER_JOINT = ("servo_stiffness", "servo_damping", "joint_friction")  # drawn for each arm joint


@dataclass(frozen=True)
class RigVariation:
    servo_stiffness: tuple[float, float] = (1.0, 1.0)  # scale of each arm servo's stiffness (kp)
    servo_damping: tuple[float, float] = (1.0, 1.0)  # scale of each arm servo's damping (kv)
    joint_friction: tuple[float, float] = (1.0, 1.0)  # scale of each arm joint's friction
    gripper_force: tuple[float, float] = (1.0, 1.0)  # scale of the gripper's force limit
    lever_friction: tuple[float, float] = (1.0, 1.0)  # scale of the lever hinge's friction
    lever_damping: tuple[float, float] = (1.0, 1.0)  # scale of the lever hinge's damping
    handle_mass: tuple[float, float] = (1.0, 1.0)  # scale of the lever handle's mass and inertia
    latency_steps: int = 0  # at most this many control steps before the arm gets a command (0-2)
    hinge_offset: float = 0.0  # m: the lever's hinge stands up to this far along X from where it is said to
    pot_offset: float = 0.0  # rad: the potentiometer reads up to this far off, either way

    def __post_init__(self) -> None:
        check_fields(self, "variation")
        for name in SCALES:
            low, high = getattr(self, name)
            if not 0.0 < low <= high <= MAX_SCALE:
                raise InvalidValue(f"variation {name} {(low, high)} must be a range 0 < low <= high <= {MAX_SCALE:g}")
        for name, most in (("latency_steps", MAX_LATENCY), ("hinge_offset", MAX_HINGE_OFFSET),
                           ("pot_offset", MAX_POT_OFFSET)):
            if not 0 <= getattr(self, name) <= most:
                raise InvalidValue(f"variation {name} must be from 0 to {most:g}, got {getattr(self, name)}")

    @property
    def varies(self) -> bool:
        return self != RigVariation()

    def draw(self, rng: np.random.Generator) -> "DrawnRig":
        """One rig from these ranges."""
        scales = {name: rng.uniform(*getattr(self, name), size=4 if name in PER_JOINT else None) for name in SCALES}
        return DrawnRig(**{name: np.asarray(value, dtype=float) if name in PER_JOINT else float(value)
                           for name, value in scales.items()},
                        latency_steps=int(rng.integers(0, self.latency_steps + 1)),
                        hinge_offset=float(rng.uniform(-self.hinge_offset, self.hinge_offset)),
                        pot_offset=float(rng.uniform(-self.pot_offset, self.pot_offset)))

    def ends(self) -> list[tuple[str, "DrawnRig"]]:
        """Each factor alone at each end of its range, the others nominal: (what, rig)."""
        nominal, found = DrawnRig.nominal(), []
        for name in SCALES:
            for end in sorted(set(getattr(self, name)) - {1.0}):
                value = np.full(4, end) if name in PER_JOINT else end
                found.append((f"{name} x{end:g}", replace(nominal, **{name: value})))
        if self.latency_steps:
            found.append((f"latency {self.latency_steps} steps", replace(nominal, latency_steps=self.latency_steps)))
        for name, unit, scale in (("hinge_offset", "mm", 1000.0), ("pot_offset", "deg", math.degrees(1.0))):
            for end in (-getattr(self, name), getattr(self, name)):
                if end:
                    found.append((f"{name} {end * scale:+g} {unit}", replace(nominal, **{name: end})))
        return found


@dataclass(frozen=True)
class DrawnRig:
    """One varied rig: a scale per arm joint for the servo and joint factors, one for the others."""

    servo_stiffness: np.ndarray
    servo_damping: np.ndarray
    joint_friction: np.ndarray
    gripper_force: float
    lever_friction: float
    lever_damping: float
    handle_mass: float
    latency_steps: int
    hinge_offset: float
    pot_offset: float

    def lever_x(self, told_x: float) -> float:
        """Where the lever's hinge stands on this rig when it is said to stand at `told_x` (on its rail)."""
        return float(np.clip(told_x + self.hinge_offset, *scene.LEVER_BASE_X_RANGE))

    def as_told(self, reading: LeverReading, told_x: float) -> LeverReading:
        """The potentiometer's reading on this rig: off by its offset, the hinge where it is said to stand."""
        position = np.array(reading.position, dtype=float)
        position[0] = told_x
        return replace(reading, angle=reading.angle + self.pot_offset, position=position)

    @classmethod
    def nominal(cls) -> "DrawnRig":
        """The rig as models/rig.xml has it."""
        return RigVariation().draw(np.random.default_rng(0))

    def table(self) -> dict:
        """As plain numbers (a log, a JSON, a printout)."""
        return {f.name: (getattr(self, f.name).round(3).tolist() if isinstance(getattr(self, f.name), np.ndarray)
                         else round(getattr(self, f.name), 5)) for f in fields(self)}


# the spread a built rig may have: servo units and wear (stiffness 0.6-1.4, friction 0.5-3), the
# lever's mounting (friction 0.3-3, damping 0.5-5), a USB adapter's latency, the lever placed to
# 5 mm and its potentiometer to 1 degree
WIDE = RigVariation(servo_stiffness=(0.6, 1.4), servo_damping=(0.6, 1.4), joint_friction=(0.5, 3.0),
                    gripper_force=(0.7, 1.3), lever_friction=(0.3, 3.0), lever_damping=(0.5, 5.0),
                    handle_mass=(0.7, 1.5), latency_steps=2, hinge_offset=0.005, pot_offset=math.radians(1.0))


class DelayedArm:
    """An arm whose move commands reach it `steps` commands late, as through a slow adapter (one move a
    control tick). A stop is not delayed and forgets the moves on their way. Everything else is the arm's."""

    def __init__(self, arm, steps: int):
        self._arm, self._steps, self._sent = arm, steps, []

    def move(self, q_target: np.ndarray, duration: float) -> None:
        self._sent.append((np.array(q_target, dtype=float), duration))
        if len(self._sent) > self._steps:
            self._arm.move(*self._sent.pop(0))

    def stop(self) -> None:
        self._sent.clear()
        self._arm.stop()

    def __getattr__(self, name):
        return getattr(self._arm, name)
