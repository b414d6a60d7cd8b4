"""The rig as a Foxglove 3D scene: `foxglove.SceneUpdate` messages (JSON), which Foxglove's 3D panel
draws with no setup, live (hmi.live) or from a run log. Each tick: the arm as a line through its joint
frames, the lever as a line from its hinge to its tip, and the safety filter's closest pair as a
line between its points; once, first: the obstacles, which stay.
"""

from __future__ import annotations

import math

import numpy as np

from models import lever, omx
from models.workspace import Obstacle, Workspace

TOPIC = "/scene3d"
SCHEMA_NAME = "foxglove.SceneUpdate"
FRAME = "world"  # the arm's base frame
LINE_STRIP = 0
ARM_RGBA, LEVER_RGBA, OBSTACLE_RGBA = (0.2, 0.45, 0.85, 1.0), (0.85, 0.3, 0.2, 1.0), (0.62, 0.55, 0.47, 0.8)
CLOSEST_RGBA = (1.0, 0.85, 0.1, 1.0)
# enough of Foxglove's JSON schema of foxglove.SceneUpdate to say what the messages hold: Foxglove
# knows the schema by its name
SCHEMA = {"type": "object", "title": SCHEMA_NAME,
          "properties": {"deletions": {"type": "array"}, "entities": {"type": "array"}}}


def _time(stamp_ns: int) -> dict:
    return {"sec": stamp_ns // 1_000_000_000, "nsec": stamp_ns % 1_000_000_000}


def _color(rgba) -> dict:
    return dict(zip("rgba", rgba))


def _point(p) -> dict:
    return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}


def _pose(position, rotation: np.ndarray | None = None) -> dict:
    return {"position": _point(position), "orientation": _quaternion(np.eye(3) if rotation is None else rotation)}


def _quaternion(r: np.ndarray) -> dict:
    """A rotation matrix as a unit quaternion, from its largest diagonal term (exact at half turns too)."""
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    if trace > max(r[0, 0], r[1, 1], r[2, 2]):
        s = 2.0 * math.sqrt(1.0 + trace)
        w, x, y, z = s / 4, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s
    elif r[0, 0] >= r[1, 1] and r[0, 0] >= r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        w, x, y, z = (r[2, 1] - r[1, 2]) / s, s / 4, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s
    elif r[1, 1] >= r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        w, x, y, z = (r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, s / 4, (r[1, 2] + r[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        w, x, y, z = (r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, s / 4
    return {"x": float(x), "y": float(y), "z": float(z), "w": float(w)}


def _entity(name: str, stamp_ns: int, **primitives) -> dict:
    entity = {"timestamp": _time(stamp_ns), "frame_id": FRAME, "id": name, "lifetime": {"sec": 0, "nsec": 0},
              "frame_locked": False, "metadata": []}
    for kind in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        entity[kind] = primitives.get(kind, [])
    return entity


def _line(points, rgba, thickness: float) -> dict:
    return {"type": LINE_STRIP, "pose": _pose((0.0, 0.0, 0.0)), "thickness": thickness, "scale_invariant": False,
            "points": [_point(p) for p in points], "color": _color(rgba), "colors": [], "indices": []}


def rig_update(q: np.ndarray, lever_hinge, lever_angle: float | None, stamp_ns: int, closest=None) -> dict:
    """The arm at joints `q`, the lever at `lever_angle` (None: unread) about its hinge, and `closest`,
    the safety filter's closest pair as its two points (None: no pair near), as a line between them."""
    arm = _entity("arm", stamp_ns, lines=[_line([f[:3, 3] for f in omx.joint_frames(q)], ARM_RGBA, 0.02)])
    entities = [arm]
    if closest is not None:
        entities.append(_entity("closest pair", stamp_ns, lines=[_line(closest, CLOSEST_RGBA, 0.003)]))
    if lever_angle is not None and lever_hinge is not None:
        hinge = np.asarray(lever_hinge, dtype=float)
        entities.append(_entity("lever", stamp_ns, lines=[_line([hinge, lever.handle_tip(hinge, lever_angle)],
                                                                LEVER_RGBA, 0.012)]))
    return {"deletions": [], "entities": entities}


def obstacles_update(workspace: Workspace, stamp_ns: int = 0) -> dict:
    """The workspace's obstacles, each its own entity, drawn as Foxglove's cube, cylinder or sphere
    (a capsule as its cylinder)."""
    return {"deletions": [], "entities": [_obstacle(o, stamp_ns) for o in workspace.obstacles]}


def _obstacle(obstacle: Obstacle, stamp_ns: int) -> dict:
    size = {"x": 2 * obstacle.half[0], "y": 2 * obstacle.half[1], "z": 2 * obstacle.half[2]}
    shape = {"pose": _pose(obstacle.center, obstacle.rotation()), "size": size, "color": _color(OBSTACLE_RGBA)}
    if obstacle.shape == "box":
        return _entity(obstacle.name, stamp_ns, cubes=[shape])
    if obstacle.shape == "sphere":
        return _entity(obstacle.name, stamp_ns, spheres=[shape])
    return _entity(obstacle.name, stamp_ns, cylinders=[{**shape, "bottom_scale": 1.0, "top_scale": 1.0}])
