"""Random cluttered scenes: obstacles in the arm's reach, clear of the arm at home and of the
lever's sweep, some across the straight way from home to the lever. The safety and handover
benchmarks run among them, and LeverPull trains among a new one each episode (random_obstacles)."""

from __future__ import annotations

import numpy as np

from models import omx, scene
from models.workspace import Obstacle, Workspace
from sim.arm import SimArm, obstacles_in_the_way

RANDOM_SHAPES = ("box", "cylinder", "sphere")
HOME_CLEARANCE = 0.06  # m a random obstacle keeps from the arm at home: the env's starts spread about it


def random_scene(rng: np.random.Generator, lever_x: float, index: int = 0, across: int = 2,
                 count: int | None = None) -> Workspace:
    """`count` (default 3-8) boxes, cylinders and spheres in the arm's reach, none on the arm at home
    (by HOME_CLEARANCE) or in the lever's sweep, the first `across` of them across the straight way
    from home to the lever."""
    count = int(rng.integers(3, 9)) if count is None else count
    home_tool = omx.forward_kinematics(omx.HOME)[:3, 3]
    lever = np.array([lever_x, 0.0, scene.lever_base_position()[2]])
    placed: list[Obstacle] = []
    while len(placed) < count:
        candidate = _random_obstacle(rng, f"r{index}_{len(placed)}", home_tool, lever, across=len(placed) < across)
        alone = Workspace((candidate,))
        arm = SimArm(workspace=alone)  # at home: how near the arm the candidate stands, then its way
        in_the_way = arm.obstacle_clearance(within=0.2) < HOME_CLEARANCE or obstacles_in_the_way(alone, [lever_x], arm)
        arm.close()
        if not in_the_way:
            placed.append(candidate)
    return Workspace(tuple(placed), lever_x, f"random scene {index}")


def random_rig_scene(rng: np.random.Generator, index: int = 0, across: int = 2) -> Workspace:
    """A random scene about a lever placed at random on its rail (scene.LEVER_BASE_X_RANGE)."""
    return random_scene(rng, float(rng.uniform(*scene.LEVER_BASE_X_RANGE)), index, across)


def _random_obstacle(rng: np.random.Generator, name: str, home_tool: np.ndarray, lever: np.ndarray,
                     across: bool) -> Obstacle:
    shape = str(rng.choice(RANDOM_SHAPES))
    if across:  # on the straight way from the tool at home to above the lever, a little off it
        share = rng.uniform(0.3, 0.8)
        center = home_tool + share * (lever + [0.0, 0.0, 0.12] - home_tool) + rng.normal(0.0, 0.03, 3)
    else:
        radius, bearing = rng.uniform(0.12, 0.38), rng.uniform(-2.2, 2.2)
        center = np.array([omx.BASE_X + radius * np.cos(bearing), radius * np.sin(bearing), rng.uniform(0.0, 0.4)])
    rpy = tuple(float(v) for v in rng.uniform(-np.pi, np.pi, 3)) if shape != "sphere" else (0.0, 0.0, 0.0)
    if shape == "box":
        half = tuple(float(v) for v in rng.uniform(0.01, 0.05, 3))
    elif shape == "cylinder":
        radius = float(rng.uniform(0.008, 0.03))
        half = (radius, radius, float(rng.uniform(0.03, 0.12)))
    else:
        radius = float(rng.uniform(0.015, 0.04))
        half = (radius, radius, radius)
    return Obstacle(name, shape, tuple(float(v) for v in center), half, rpy)
