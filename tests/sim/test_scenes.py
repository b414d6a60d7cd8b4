"""Random cluttered scenes (sim.scenes): what the benchmarks and LeverPull's random_obstacles stand among."""

import numpy as np
import pytest

from models import omx, scene
from sim.arm import SimArm, obstacles_in_the_way
from sim.scenes import HOME_CLEARANCE, RANDOM_SHAPES, random_scene


@pytest.mark.parametrize("seed", [0, 1])
def test_a_random_scene_is_clutter_clear_of_the_arm_at_home_and_of_the_lever_s_sweep(seed):
    rng = np.random.default_rng(seed)
    lever_x = float(rng.uniform(*scene.LEVER_BASE_X_RANGE))
    workspace = random_scene(rng, lever_x, index=seed)
    assert 3 <= len(workspace.obstacles) <= 8 and workspace.lever_x == lever_x
    assert {o.shape for o in workspace.obstacles} <= set(RANDOM_SHAPES)
    assert obstacles_in_the_way(workspace, [lever_x]) == []
    arm = SimArm(workspace=workspace)
    assert arm.obstacle_clearance(within=0.2) >= HOME_CLEARANCE - 1e-9
    arm.close()
    home_tool = omx.forward_kinematics(omx.HOME)[:3, 3]
    above_lever = np.array([lever_x, 0.0, scene.lever_base_position()[2] + 0.12])
    way = above_lever - home_tool

    def off_the_way(centre) -> float:  # m from the straight way from home to above the lever
        share = np.clip(np.dot(np.asarray(centre) - home_tool, way) / np.dot(way, way), 0.0, 1.0)
        return float(np.linalg.norm(np.asarray(centre) - (home_tool + share * way)))
    assert all(off_the_way(o.center) < 0.12 for o in workspace.obstacles[:2])  # the first two stand across it


def test_the_same_generator_draws_the_same_scene():
    first, second = (random_scene(np.random.default_rng(7), 0.25) for _ in range(2))
    assert first == second


def test_a_rig_scene_stands_its_lever_on_the_rail_and_draws_as_its_generator_says():
    from sim.scenes import random_rig_scene

    first, again = (random_rig_scene(np.random.default_rng(3), 4) for _ in range(2))
    low, high = scene.LEVER_BASE_X_RANGE
    assert low <= first.lever_x <= high and first == again
    assert random_rig_scene(np.random.default_rng(4), 4) != first
