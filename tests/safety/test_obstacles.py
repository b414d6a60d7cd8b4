"""The user's obstacles in the safety model and the filter: measured as the other geometry is, kept
d_safe clear by every part of the arm, and never slowing motion away from or along them."""

from pathlib import Path

import numpy as np
import pytest

from hmi.operator import FASTEST, OperatorRates, operator_command
from models import ArmState, Command, CommandSource, LeverReading, LeverSource, lever, omx
from models.workspace import EMPTY, read_scene, scene_from_table
from safety import SafetyFilter
from safety.model import SafetyModel

PERIOD = 0.05
SCENES = Path(__file__).resolve().parents[2] / "models" / "scenes"
ONE_OF_EACH = scene_from_table({"obstacle": [
    {"name": "box", "shape": "box", "center": [0.2, 0.12, 0.25], "size": [0.06, 0.04, 0.08], "rpy": [0.3, 0.2, 0.1]},
    {"name": "ball", "shape": "sphere", "center": [0.18, -0.12, 0.28], "radius": 0.03},
    {"name": "rod", "shape": "capsule", "center": [0.05, 0.15, 0.2], "radius": 0.015, "length": 0.2,
     "rpy": [1.2, 0.0, 0.0]},
    {"name": "post", "shape": "cylinder", "center": [0.1, -0.15, 0.15], "radius": 0.02, "length": 0.3}]})


def at(q):
    return ArmState(q=np.asarray(q, dtype=float), dq=np.zeros(4), gripper=0.019, timestamp=0.0)


def operator(q, rates):
    return operator_command(q, rates, 0.019, PERIOD)


def test_each_shape_is_measured_as_drake_measures_it():
    model = SafetyModel(0.25, influence=0.3, workspace=ONE_OF_EACH)
    inspector = model.scene_graph.model_inspector()
    ids = {model._names[row]: model._ids[row] for row in range(len(model._ids))}
    rng = np.random.default_rng(4)
    seen = set()
    for _ in range(40):
        q = rng.uniform(omx.LOWER + 0.3, omx.UPPER - 0.3)
        q[0] = rng.uniform(-1.5, 1.5)
        model.set_configuration(q, 0.019, 0.0)
        clearances = model.clearances()
        query = model.plant.get_geometry_query_input_port().Eval(model._context())
        for (arm, faced), measured in zip(clearances.pairs, clearances.distance):
            if not faced.startswith("obstacle_") or measured < 0:
                continue
            drake = query.ComputeSignedDistancePairClosestPoints(ids[arm], ids[faced]).distance
            assert measured == pytest.approx(drake, abs=2e-4), (arm, faced)
            seen.add(faced)
    assert seen == {o.geom_name for o in ONE_OF_EACH.obstacles}
    assert inspector.GetName(ids["obstacle_post"]).endswith("obstacle_post")


def distance_to(guard: SafetyFilter, q: np.ndarray, geom: str) -> float:
    clearances = guard.model.clearances(q)
    return min((d for d, (_, faced) in zip(clearances.distance, clearances.pairs) if faced == geom), default=np.inf)


@pytest.mark.parametrize("rates", [OperatorRates(height=FASTEST.height),
                                   OperatorRates(height=FASTEST.height, radius=FASTEST.radius),
                                   OperatorRates(height=FASTEST.height, tilt=-FASTEST.tilt)])
def test_driving_into_the_shelf_stops_every_part_at_d_safe(rates):
    workspace = read_scene(SCENES / "shelf_and_tripod.toml")
    guard = SafetyFilter(lever_base_x=workspace.lever_x, workspace=workspace)
    q = omx.HOME.copy()
    for _ in range(6):  # forward, under the shelf
        q = guard.filter(at(q), operator(q, OperatorRates(radius=FASTEST.radius)))[0].setpoint
    seen = []
    for _ in range(100):
        try:
            nominal = operator(q, rates)
        except omx.UnreachableError:
            break  # the motion controller refuses past reach: the arm holds
        q = guard.filter(at(q), nominal)[0].setpoint
        seen.append(distance_to(guard, q, "obstacle_shelf"))
    assert min(seen) >= guard.config.d_safe - 1e-3
    assert min(seen) <= guard.config.d_safe + 2e-3  # it went as far as it was let: to the shelf


@pytest.fixture(scope="module")
def walled():
    """The operator's filter beside a wall 10 cm to the arm's left, parallel to its plane."""
    workspace = scene_from_table({"obstacle": [
        {"name": "wall", "shape": "box", "center": [0.15, 0.10, 0.2], "size": [0.5, 0.01, 0.4]}]})
    return SafetyFilter(lever_base_x=0.25, workspace=workspace)


def test_turning_toward_a_wall_slows_and_stops_at_d_safe(walled):
    walled.reset()
    q, turned, seen = omx.HOME.copy(), [], []
    for _ in range(40):
        nominal = operator(q, OperatorRates(bearing=FASTEST.bearing))
        safe, report = walled.filter(at(q), nominal)
        turned.append(float(safe.dq[0]))
        q = safe.setpoint
        seen.append(distance_to(walled, q, "obstacle_wall"))
    assert turned[0] == pytest.approx(FASTEST.bearing * PERIOD, rel=1e-3)  # at full speed while far
    assert min(seen) >= walled.config.d_safe - 1e-3
    reached = next(i for i, d in enumerate(seen) if d <= walled.config.d_safe + 1e-3)
    assert min(turned[reached:reached + 5]) < 0.5 * turned[0]  # slowed there
    assert report.intervened and report.closest_pair[1] == "obstacle_wall"


def test_motion_away_from_or_along_a_wall_is_never_slowed(walled):
    walled.reset()
    q = omx.HOME.copy()
    for _ in range(30):  # up to the wall first
        q = walled.filter(at(q), operator(q, OperatorRates(bearing=FASTEST.bearing)))[0].setpoint
    start = q.copy()
    for rates in (OperatorRates(bearing=-FASTEST.bearing), OperatorRates(height=FASTEST.height),
                  OperatorRates(radius=-FASTEST.radius), OperatorRates(tilt=FASTEST.tilt)):
        walled.reset(start)
        q = start.copy()
        for _ in range(10):
            nominal = operator(q, rates)
            safe, report = walled.filter(at(q), nominal)
            np.testing.assert_allclose(safe.dq, nominal.dq, atol=1e-6, err_msg=str(rates))
            q = safe.setpoint


@pytest.mark.parametrize("centre, expected", [
    ((0.1, 0.0, 0.0), 0.1 - 0.02 - 0.01),  # beside the side
    ((0.0, 0.0, 0.15), 0.15 - 0.1 - 0.01),  # over the top face
    ((0.05, 0.05, 0.15), float(np.hypot(np.hypot(0.05, 0.05) - 0.02, 0.05)) - 0.01),  # off the top rim
])
def test_a_cylinder_is_measured_exactly(centre, expected):
    """A vertical cylinder (radius 20 mm, 200 mm long) against a ball of 10 mm: the closed forms."""
    from safety import distance

    cylinder, ball = np.eye(4), np.eye(4)
    ball[:3, 3] = centre
    tilt = np.array([[1.0, 0, 0], [0, np.cos(0.4), -np.sin(0.4)], [0, np.sin(0.4), np.cos(0.4)]])
    for pose in (cylinder, ball):  # the same turn of both leaves the distance as it is
        pose[:3, :3], pose[:3, 3] = tilt @ pose[:3, :3], tilt @ pose[:3, 3]
    kept, signed, _, overlap = distance.pair_distances(
        np.array([cylinder, ball]), np.array([[0.0, 0.0, 0.1], [0.0, 0.0, 0.0]]), np.array([0.0, 0.01]),
        np.array([0.02, 0.0]), np.array([0]), np.array([1]), 1.0)
    assert kept.tolist() == [0] and not overlap[0]
    assert signed[0] == pytest.approx(expected, abs=1e-7)


def test_cores_that_touch_go_to_drake_with_no_division_by_zero():
    """A ball's centre on a cylinder's axis segment: GJK's round cores touch, it has no normal."""
    from safety import distance

    cylinder, ball = np.eye(4), np.eye(4)
    ball[:3, 3] = (0.0, 0.0, 0.03)
    kept, signed, _, overlap = distance.pair_distances(
        np.array([cylinder, ball]), np.array([[0.0, 0.0, 0.1], [0.0, 0.0, 0.0]]), np.array([0.0, 0.01]),
        np.array([0.02, 0.0]), np.array([0]), np.array([1]), 1.0)
    assert kept.tolist() == [0] and overlap[0] and signed[0] == -np.inf


def test_a_simplex_with_a_repeated_vertex_gives_weights_not_a_division_by_zero():
    """Round cores' support points can repeat a vertex GJK dropped before (a raw bench run met it)."""
    from safety.distance import _on_triangle

    simplex = np.array([[1.0, 1.0, 1.0], [1.0, 1.0, 1.0], [2.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    weights = _on_triangle(simplex, 0, 1, 2)
    assert np.all(np.isfinite(weights)) and sum(weights) == pytest.approx(1.0)


def touching_the_handle() -> tuple[np.ndarray, np.ndarray]:
    """(joints, tool point) with the shut gripper's fingertips on the upright lever handle's face (at 0.25 m)."""
    model = SafetyModel(0.25, influence=0.08)
    model.set_configuration(omx.HOME, omx.GRIPPER_RANGE[0], 0.0)
    tool = np.array([0.20, 0.0, 0.04 + lever.HANDLE_LENGTH / 2])
    while True:
        q = omx.inverse_kinematics(tool, 0.0)
        if model.handle_gap(q) < 0.002:
            return q, tool
        tool = tool + [0.001, 0.0, 0.0]


def lead_pushing_the_handle(workspace) -> float:
    """The shut gripper pushed on into the handle, which does not give: how far the set points come to
    lead the joints (rad, the most of any joint)."""
    q, tool = touching_the_handle()
    guard = SafetyFilter(lever_base_x=0.25, workspace=workspace)
    guard.set_lever(LeverReading(0.0, np.array([0.25, 0.0, 0.04]), LeverSource.MEASURED, 0.0, 0.0))
    held = ArmState(q=q, dq=np.zeros(4), gripper=omx.GRIPPER_RANGE[0], timestamp=0.0)
    setpoint, lead = q.copy(), 0.0
    for _ in range(15):
        tool = omx.forward_kinematics(setpoint)[:3, 3] + [0.005, 0.0, 0.0]
        push = Command(omx.inverse_kinematics(tool, 0.0, seed=setpoint) - setpoint, held.gripper,
                       CommandSource.AGENT, PERIOD)
        setpoint = guard.filter(held, push)[0].setpoint
        lead = max(lead, float(np.abs(setpoint - q).max()))
    return lead


def test_beside_an_obstacle_the_arm_pushes_the_lever_no_harder_than_touching_lag():
    """A pushed lever shoves the arm off its set point; beside an obstacle that could be onto it, so
    there the set point may lead the arm by touching_lag at most (how hard the servos push)."""
    q, tool = touching_the_handle()
    ball = scene_from_table({"obstacle": [  # 25 mm above the wrist
        {"name": "ball", "shape": "sphere", "center": [float(tool[0] - 0.06), 0.0, float(tool[2] + 0.06)],
         "radius": 0.02}]})
    config = SafetyFilter(lever_base_x=0.25).config
    assert lead_pushing_the_handle(ball) <= config.touching_lag + 1e-6
    assert lead_pushing_the_handle(EMPTY) > 2 * config.touching_lag  # away from obstacles it pushes as before
