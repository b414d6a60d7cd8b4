"""The user's workspace: the obstacles that stand around the rig, declared once in a scene file and
turned into geometry by the simulator (sim.arm) and the safety model (safety.model) alike.

A scene file is TOML, in the arm's base frame (the world frame), metres and radians:

    lever_x = 0.25                 # optional: where the lever's hinge stands (as --lever-x)

    [[obstacle]]
    name = "shelf"
    shape = "box"                  # box | cylinder | sphere | capsule
    center = [0.24, 0.0, 0.30]
    size = [0.16, 0.30, 0.02]      # box: full edge lengths
    rpy = [0.0, 0.0, 0.0]          # optional, roll-pitch-yaw (box, cylinder, capsule)

    [[obstacle]]
    name = "tripod"
    shape = "cylinder"             # cylinder and capsule: radius, length along their own z
    center = [0.32, -0.10, 0.16]
    radius = 0.015
    length = 0.36

A sphere has a radius. This module checks the file's form (keys, shapes, sizes, names); whether an
obstacle overlaps the arm's start pose or the lever's sweep needs the geometry of both and is
checked where that is (sim.arm.obstacles_in_the_way).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from models import scene
from models.config import read_toml
from models.errors import InvalidValue

SHAPES = ("box", "cylinder", "sphere", "capsule")
MAX_OBSTACLES = 64
LARGEST = 5.0  # m: no dimension of an obstacle beyond this (the arm reaches 0.38 m)
NAME = re.compile(r"[A-Za-z0-9_-]{1,40}")
# the keys each shape takes besides name, shape and center
SHAPE_KEYS = {"box": ("size", "rpy"), "cylinder": ("radius", "length", "rpy"), "sphere": ("radius",),
              "capsule": ("radius", "length", "rpy")}
OBSTACLE_PREFIX = "obstacle_"  # an obstacle's geometry is named this plus its name in the models built from it


@dataclass(frozen=True)
class Obstacle:
    """One obstacle: `half` its half extents along its own axes (a box's three; a cylinder's or a
    capsule's radius, radius and half length; a sphere's radius thrice)."""

    name: str
    shape: str
    center: tuple[float, float, float]
    half: tuple[float, float, float]
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def geom_name(self) -> str:
        return OBSTACLE_PREFIX + self.name

    @property
    def radius(self) -> float:
        """A round shape's radius (a box has none: 0)."""
        return 0.0 if self.shape == "box" else self.half[0]

    @property
    def length(self) -> float:
        """A cylinder's or a capsule's length along its own z (the capsule's straight part)."""
        return 2.0 * self.half[2] if self.shape in ("cylinder", "capsule") else 0.0

    def rotation(self) -> np.ndarray:
        """Its axes in the world: roll about x, then pitch about y, then yaw about z (R = Rz Ry Rx)."""
        roll, pitch, yaw = self.rpy
        cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw),
                                  math.sin(yaw))
        return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                         [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                         [-sp, cp * sr, cp * cr]])

    def pose(self) -> np.ndarray:
        """Its 4x4 pose in the world."""
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = self.rotation(), self.center
        return pose

    def bounding_radius(self) -> float:
        """The radius of a sphere about its centre that holds it."""
        if self.shape == "box":
            return float(np.linalg.norm(self.half))
        if self.shape == "cylinder":
            return math.hypot(self.half[0], self.half[2])
        return self.half[0] + (self.half[2] if self.shape == "capsule" else 0.0)

    def table(self) -> dict:
        """The obstacle as a scene file's [[obstacle]] table has it."""
        entry = {"name": self.name, "shape": self.shape, "center": list(self.center)}
        if self.shape == "box":
            entry["size"] = [2.0 * h for h in self.half]
        else:
            entry["radius"] = self.radius
        if self.shape in ("cylinder", "capsule"):
            entry["length"] = self.length
        if self.shape != "sphere" and any(self.rpy):
            entry["rpy"] = list(self.rpy)
        return entry


@dataclass(frozen=True)
class Workspace:
    """The obstacles of a rig's workspace, and where its lever stands when the scene says so."""

    obstacles: tuple[Obstacle, ...] = ()
    lever_x: float | None = None
    source: str = ""  # the file it was read from, for messages and the run log

    def table(self) -> dict:
        """The scene as its file has it (the run log records this)."""
        table: dict = {"obstacle": [o.table() for o in self.obstacles]}
        if self.lever_x is not None:
            table["lever_x"] = self.lever_x
        return table


EMPTY = Workspace()


def scene_toml(workspace: Workspace) -> str:
    """The scene as a scene file (read_scene reads it back the same)."""
    lines = [f"lever_x = {workspace.lever_x!r}"] if workspace.lever_x is not None else []
    for obstacle in workspace.obstacles:
        lines.append("\n[[obstacle]]")
        for key, value in obstacle.table().items():
            lines.append(f"{key} = {value!r}" if not isinstance(value, str) else f'{key} = "{value}"')
    return "\n".join(lines) + "\n"


def read_scene(path: str | Path) -> Workspace:
    """A scene file, checked for its form; one InvalidValue naming the problem and the fix."""
    return scene_from_table(read_toml(path), str(path))


def scene_from_table(table: dict, source: str = "scene") -> Workspace:
    unknown = set(table) - {"lever_x", "obstacle"}
    if unknown:
        raise InvalidValue(f"{source}: unknown key(s) {sorted(unknown)}; a scene has lever_x and [[obstacle]] tables")
    lever_x = table.get("lever_x")
    if lever_x is not None:
        if not _is_number(lever_x):
            raise InvalidValue(f"{source}: lever_x must be a number of metres, got {lever_x!r}")
        scene.check_lever_base_x(float(lever_x))
    entries = table.get("obstacle", [])
    if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries):
        raise InvalidValue(f"{source}: obstacles are [[obstacle]] tables, got {entries!r}")
    if len(entries) > MAX_OBSTACLES:
        raise InvalidValue(f"{source}: {len(entries)} obstacles, more than the {MAX_OBSTACLES} a scene may hold; "
                           f"merge small ones into boxes that hold them")
    obstacles = tuple(_obstacle(entry, i, source) for i, entry in enumerate(entries))
    names = [o.name for o in obstacles]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise InvalidValue(f"{source}: obstacle name(s) {twice} used more than once; give each obstacle its own name")
    return Workspace(obstacles, None if lever_x is None else float(lever_x), source)


def _obstacle(entry: dict, index: int, source: str) -> Obstacle:
    name = entry.get("name")
    if not isinstance(name, str) or not NAME.fullmatch(name):
        raise InvalidValue(f"{source}: obstacle {index + 1} needs a name of 1-40 letters, digits, _ or -, "
                           f"got {name!r}")
    where = f"{source}: obstacle {name!r}"
    shape = entry.get("shape")
    if shape not in SHAPES:
        raise InvalidValue(f"{where}: shape {shape!r} is not one of {', '.join(SHAPES)}")
    allowed = ("name", "shape", "center") + SHAPE_KEYS[shape]
    unknown = sorted(set(entry) - set(allowed))
    if unknown:
        raise InvalidValue(f"{where}: a {shape} has no key(s) {unknown}; it takes {', '.join(allowed)}")
    center = _vector(entry, "center", where, positive=False)
    rpy = _vector(entry, "rpy", where, positive=False) if "rpy" in entry else (0.0, 0.0, 0.0)
    if shape == "box":
        half = tuple(0.5 * v for v in _vector(entry, "size", where, positive=True))
    else:
        radius = _length(entry, "radius", where)
        half_length = 0.5 * _length(entry, "length", where) if shape != "sphere" else radius
        half = (radius, radius, half_length)
    return Obstacle(name, shape, center, half, rpy)


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _vector(entry: dict, key: str, where: str, positive: bool) -> tuple[float, float, float]:
    if key not in entry:
        raise InvalidValue(f"{where}: {key} is missing; give three numbers, e.g. {key} = [0.1, 0.0, 0.2]")
    value = entry[key]
    if not (isinstance(value, list) and len(value) == 3 and all(_is_number(v) for v in value)):
        raise InvalidValue(f"{where}: {key} must be three finite numbers, got {value!r}")
    if positive and not all(0 < v <= LARGEST for v in value):
        raise InvalidValue(f"{where}: every {key} must be above 0 and at most {LARGEST} m, got {value!r}")
    if not positive and key == "center" and not all(abs(v) <= LARGEST for v in value):
        raise InvalidValue(f"{where}: center {value!r} is more than {LARGEST} m from the arm; leave it out")
    return tuple(float(v) for v in value)


def _length(entry: dict, key: str, where: str) -> float:
    if key not in entry:
        raise InvalidValue(f"{where}: {key} is missing; give it in metres")
    value = entry[key]
    if not _is_number(value) or not 0 < value <= LARGEST:
        raise InvalidValue(f"{where}: {key} must be a number above 0 and at most {LARGEST} m, got {value!r}")
    return float(value)
