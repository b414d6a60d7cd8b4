"""Scene files: their form (models.workspace) and what stands in the way (sim.arm), each bad scene
one line naming the problem."""

import math

import numpy as np
import pytest

from models.errors import InvalidValue
from models.workspace import MAX_OBSTACLES, read_scene, scene_from_table
from sim.arm import check_workspace, obstacles_in_the_way

SHELF = {"name": "shelf", "shape": "box", "center": [0.24, 0.0, 0.30], "size": [0.16, 0.30, 0.02]}
TRIPOD = {"name": "tripod", "shape": "cylinder", "center": [0.32, -0.10, 0.16], "radius": 0.015, "length": 0.36}


def test_the_issue_s_example_reads_as_written(tmp_path):
    path = tmp_path / "scene.toml"
    path.write_text('lever_x = 0.25\n[[obstacle]]\nname = "shelf"\nshape = "box"\ncenter = [0.24, 0.0, 0.30]\n'
                    'size = [0.16, 0.30, 0.02]\nrpy = [0.0, 0.0, 0.1]\n[[obstacle]]\nname = "tripod"\n'
                    'shape = "cylinder"\ncenter = [0.32, -0.10, 0.16]\nradius = 0.015\nlength = 0.36\n')
    workspace = read_scene(path)
    shelf, tripod = workspace.obstacles
    assert workspace.lever_x == 0.25 and workspace.source == str(path)
    assert shelf.half == pytest.approx((0.08, 0.15, 0.01)) and shelf.rpy == (0.0, 0.0, 0.1)
    assert tripod.radius == 0.015 and tripod.length == pytest.approx(0.36)
    assert scene_from_table(workspace.table()) == workspace.__class__(workspace.obstacles, 0.25, "scene")


@pytest.mark.parametrize("change, message", [
    ({"colour": "red"}, r"a box has no key\(s\) \['colour'\]"),
    ({"shape": "cone"}, "shape 'cone' is not one of box, cylinder, sphere, capsule"),
    ({"size": [0.1, 0.0, 0.1]}, "every size must be above 0"),
    ({"size": [0.1, math.nan, 0.1]}, "size must be three finite numbers"),
    ({"size": [0.1, 0.1]}, "size must be three finite numbers"),
    ({"center": None}, "center must be three finite numbers"),
    ({"name": "a b"}, "needs a name of 1-40 letters"),
])
def test_a_bad_obstacle_is_one_line_naming_it(change, message):
    with pytest.raises(InvalidValue, match=message):
        scene_from_table({"obstacle": [{**SHELF, **change}]}, "bad.toml")


@pytest.mark.parametrize("entry, message", [
    ({k: v for k, v in TRIPOD.items() if k != "radius"}, "obstacle 'tripod': radius is missing"),
    ({**TRIPOD, "length": -0.1}, "length must be a number above 0"),
    ({**TRIPOD, "radius": math.inf}, "radius must be a number above 0"),
    ({**TRIPOD, "size": [1, 1, 1]}, r"a cylinder has no key\(s\) \['size'\]"),
])
def test_a_round_shape_needs_its_dimensions(entry, message):
    with pytest.raises(InvalidValue, match=message):
        scene_from_table({"obstacle": [entry]})


def test_names_are_unique_counts_bounded_and_keys_known():
    with pytest.raises(InvalidValue, match=r"name\(s\) \['shelf'\] used more than once"):
        scene_from_table({"obstacle": [SHELF, SHELF]})
    many = [{**SHELF, "name": f"b{i}"} for i in range(MAX_OBSTACLES + 1)]
    with pytest.raises(InvalidValue, match=f"more than the {MAX_OBSTACLES}"):
        scene_from_table({"obstacle": many})
    with pytest.raises(InvalidValue, match=r"unknown key\(s\) \['obstacles'\]"):
        scene_from_table({"obstacles": [SHELF]})
    with pytest.raises(InvalidValue, match="lever base x = 0.5 m is outside"):
        scene_from_table({"lever_x": 0.5})


def test_a_missing_or_broken_file_is_one_line(tmp_path):
    with pytest.raises(InvalidValue, match="does not exist"):
        read_scene(tmp_path / "none.toml")
    (tmp_path / "broken.toml").write_text("[[obstacle]\n")
    with pytest.raises(InvalidValue, match="not valid TOML"):
        read_scene(tmp_path / "broken.toml")


def test_an_obstacle_in_the_arm_or_the_lever_s_way_is_refused_by_name():
    standing = [SHELF, TRIPOD,
                {"name": "on_floor", "shape": "box", "center": [0.1, -0.2, -0.01], "size": [0.05, 0.05, 0.04]},
                {"name": "at_housing", "shape": "box", "center": [0.3051, -0.055, 0.02], "size": [0.04, 0.04, 0.04]}]
    assert obstacles_in_the_way(scene_from_table({"obstacle": standing}), [0.25]) == []  # on the floor, by the housing
    in_lever = {"name": "in_lever", "shape": "sphere", "center": [0.25, 0.0, 0.13], "radius": 0.02}
    on_arm = {"name": "on_arm", "shape": "capsule", "center": [-0.04, 0.0, 0.2], "radius": 0.02, "length": 0.1,
              "rpy": [0.0, 1.57, 0.0]}
    problems = obstacles_in_the_way(scene_from_table({"obstacle": [*standing, in_lever, on_arm]}), [0.25])
    assert problems == ["obstacle 'in_lever' stands in the lever's sweep (lever_handle)",
                        "obstacle 'on_arm' overlaps the arm at its start pose (link4_forearm)"]
    with pytest.raises(InvalidValue, match=r"^s.toml: obstacle 'in_lever' stands in the lever's sweep .* \(and 1 more\)"):
        check_workspace(scene_from_table({"obstacle": [in_lever, on_arm]}, "s.toml"), [0.25])


def test_the_lever_s_sweep_is_checked_where_the_lever_stands():
    # beside the dial when the lever stands at 0.25 m; in the dial's way at 0.28 m
    tripod = scene_from_table({"obstacle": [TRIPOD]})
    assert obstacles_in_the_way(tripod, [0.25]) == []
    assert obstacles_in_the_way(tripod, [0.28]) == ["obstacle 'tripod' stands in the lever's sweep (hinge_marker_plate)"]


def test_the_shipped_scenes_are_clear_of_the_arm_and_the_lever():
    from pathlib import Path

    folder = Path(__file__).resolve().parents[2] / "models" / "scenes"
    for path in sorted(folder.glob("*.toml")):
        workspace = read_scene(path)
        xs = [workspace.lever_x] if workspace.lever_x is not None else list(np.linspace(0.23, 0.28, 6))
        assert len(workspace.obstacles) >= 2 and obstacles_in_the_way(workspace, xs) == [], path
