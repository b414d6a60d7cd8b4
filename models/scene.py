"""Where the rig's model file is, and the facts other packages read from it.

The MJCF file is the one home of the rig's geometry: this module parses it (no MuJoCo or Drake
needed) so kinematics, the simulator and the safety model all take their numbers from it.
"""

from __future__ import annotations

import contextlib
import enum
import logging
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from models.errors import InvalidValue

RIG_XML = Path(__file__).parent / "rig.xml"

ARM_JOINTS = ("joint1", "joint2", "joint3", "joint4")
FINGER_JOINTS = ("gripper_left", "gripper_right")
LEVER_JOINT = "lever"
LEVER_BASE_BODY = "lever_base"
LEVER_HANDLE_BODY = "lever_handle"  # the body the lever joint turns
TOOL_SITE = "tool"
EE_CAMERA = "ee_camera"
OPERATOR_CAMERA = "operator"
LEVER_CAMERA = "lever_camera"  # fixed beside the lever, looking along the hinge axis
HINGE_MARKER_GEOM = "aruco_5"  # the marker it reads, on the handle
CALIBRATION_MARKER_GEOM = "aruco_6"  # the marker on the lever base it is located by

LEVER_BASE_X_RANGE = (0.23, 0.28)  # m, where the lever base may stand (thesis §3.5)
# the RealSense D435's colour intrinsics on the original rig (FACTS §4): image size, focal length and
# principal point in pixels
D435_SIZE = (1920, 1080)
D435_FOCAL = 954.318
D435_CENTRE = (961.893, 534.266)


class Touches(str, enum.Enum):
    """What an arm geometry can be in contact with."""

    FLOOR = "floor"
    PLATFORM = "platform"
    LEVER_HOUSING = "lever_housing"
    LEVER_HANDLE = "lever_handle"
    OBSTACLE = "obstacle"  # one the user's scene declares (models.workspace)
    SELF = "self"


# Scene geometries by what they are; every geom on a body of the arm is "the arm".
SCENE_GEOMS = {
    "floor": Touches.FLOOR,
    "platform": Touches.PLATFORM,
    "lever_housing": Touches.LEVER_HOUSING,
    "lever_handle": Touches.LEVER_HANDLE,
    # the dial on the hinge axle's far end, beyond the housing: it turns with the handle, but the arm
    # has no business touching it any more than the housing
    "hinge_marker_plate": Touches.LEVER_HOUSING,
}
ARM_BODIES = ("link1", "link2", "link3", "link4", "link5", "finger_left", "finger_right")
# The parts of the arm that may touch the lever handle: that is the task.
GRIPPER_GEOMS = ("finger_left", "finger_right", "link5_palm")


@dataclass(frozen=True)
class JointSpec:
    name: str
    parent: str
    child: str
    origin: np.ndarray  # child body position in the parent body frame (m)
    axis: np.ndarray
    lower: float
    upper: float


def _floats(text: str) -> np.ndarray:
    return np.array([float(v) for v in text.split()])


@lru_cache(maxsize=1)
def _tree() -> ET.Element:
    return ET.parse(RIG_XML).getroot()


def _bodies_with_parents() -> list[tuple[ET.Element, ET.Element | None]]:
    pairs: list[tuple[ET.Element, ET.Element | None]] = []

    def walk(element: ET.Element, parent: ET.Element | None) -> None:
        for body in element.findall("body"):
            pairs.append((body, parent))
            walk(body, body)

    walk(_tree().find("worldbody"), None)
    return pairs


@lru_cache(maxsize=None)
def joint_spec(name: str) -> JointSpec:
    """A joint of the rig as the model file states it (origin, axis, range)."""
    for body, parent in _bodies_with_parents():
        joint = body.find(f"joint[@name='{name}']")
        if joint is None:
            continue
        lower, upper = _floats(joint.get("range") or _class_range(joint))
        return JointSpec(
            name=name,
            parent=parent.get("name") if parent is not None else "world",
            child=body.get("name"),
            origin=_floats(body.get("pos", "0 0 0")),
            axis=_floats(joint.get("axis", "0 0 1")),
            lower=float(lower),
            upper=float(upper),
        )
    raise KeyError(f"no joint named {name!r} in {RIG_XML}")


def _class_range(joint: ET.Element) -> str:
    cls = joint.get("class")
    default = _tree().find(f".//default[@class='{cls}']/joint")
    if default is None or default.get("range") is None:
        raise KeyError(f"joint {joint.get('name')!r} has no range in {RIG_XML}")
    return default.get("range")


@lru_cache(maxsize=None)
def site_offset(name: str) -> tuple[str, np.ndarray]:
    """(body name, position in that body's frame) of a site (Drake ignores sites; this is how it finds them)."""
    body, position, _ = frame_of("site", name)
    return body, position


def frame_of(kind: str, name: str) -> tuple[str, np.ndarray, np.ndarray]:
    """(body name, position, rotation matrix) of a site, camera or geom in its body's frame; the
    rotation's columns are the element's axes (MJCF `xyaxes`; identity when it has none); "world"
    for an element placed in the world body itself."""
    for body, _ in [(_tree().find("worldbody"), None), *_bodies_with_parents()]:
        element = body.find(f"{kind}[@name='{name}']")
        if element is None:
            continue
        rotation = np.eye(3)
        if element.get("xyaxes"):
            axes = _floats(element.get("xyaxes"))
            x, y = axes[:3] / np.linalg.norm(axes[:3]), axes[3:] / np.linalg.norm(axes[3:])
            rotation = np.column_stack([x, y, np.cross(x, y)])
        return body.get("name", "world"), _floats(element.get("pos", "0 0 0")), rotation
    raise KeyError(f"no {kind} named {name!r} in {RIG_XML}")


def geom_half_size(name: str) -> np.ndarray:
    """A geom's `size` (half extents for a box), falling back on its default class."""
    for body, _ in _bodies_with_parents():
        geom = body.find(f"geom[@name='{name}']")
        if geom is None:
            continue
        if geom.get("size"):
            return _floats(geom.get("size"))
        default = _tree().find(f".//default[@class='{geom.get('class')}']/geom")
        return _floats(default.get("size"))
    raise KeyError(f"no geom named {name!r} in {RIG_XML}")


def lever_base_position() -> np.ndarray:
    """The lever hinge as the model file places it (sim/ moves it along X per episode)."""
    for body, _ in _bodies_with_parents():
        if body.get("name") == LEVER_BASE_BODY:
            return _floats(body.get("pos"))
    raise KeyError(f"no body {LEVER_BASE_BODY!r} in {RIG_XML}")


@contextlib.contextmanager
def quiet_drake_parser():
    """Drake warns about every MJCF feature it ignores (sites, the finger coupling, MuJoCo's servo
    gains, visual settings); for this file those are expected, so only errors are shown."""
    drake = logging.getLogger("drake")
    level = drake.level
    drake.setLevel(logging.ERROR)
    try:
        yield
    finally:
        drake.setLevel(level)


def check_lever_base_x(x: float) -> float:
    low, high = LEVER_BASE_X_RANGE
    if not low <= x <= high:
        raise InvalidValue(f"lever base x = {x} m is outside [{low}, {high}] m; choose a value in that range")
    return float(x)
