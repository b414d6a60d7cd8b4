"""The rig as Foxglove's SceneUpdate (hmi.scene3d)."""

import math

import numpy as np
import pytest

from hmi.scene3d import _quaternion, obstacles_update
from models.workspace import scene_from_table


@pytest.mark.parametrize("rpy", [(0.0, 0.0, math.pi / 2), (0.3, -0.7, 2.5), (math.pi, 0.0, 0.0),
                                 (math.pi, 0.0, math.pi / 2), (0.0, math.pi, math.pi / 4)])  # half turns too
def test_an_obstacle_s_orientation_is_the_unit_quaternion_of_its_rotation(rpy):
    [obstacle] = scene_from_table({"obstacle": [{"name": "b", "shape": "box", "center": [0.2, 0.0, 0.1],
                                                 "size": [0.1, 0.1, 0.1], "rpy": list(rpy)}]}).obstacles
    q = _quaternion(obstacle.rotation())
    w, x, y, z = q["w"], q["x"], q["y"], q["z"]
    assert w * w + x * x + y * y + z * z == pytest.approx(1.0)
    rotation = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                         [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                         [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    assert np.allclose(rotation, obstacle.rotation(), atol=1e-9)
    [entity] = obstacles_update(scene_from_table({"obstacle": [{"name": "b", "shape": "box", "center": [0.2, 0.0, 0.1],
                                                                "size": [0.1, 0.1, 0.1], "rpy": list(rpy)}]}))["entities"]
    assert entity["cubes"][0]["pose"]["orientation"] == q
