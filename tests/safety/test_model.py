"""The safety model's signed distances and their gradients with respect to the arm joints."""

import numpy as np
import pytest

from models import omx, scene
from safety import distance, kernels
from safety.model import KEPT_APART_BY, KEPT_APART_BY_LIMITS, SafetyModel

STEP = 1e-6  # rad, for central differences


def shapes(model, poses):
    """The model's poses and shape arrays, as distance.pair_distances takes them first."""
    return poses, model._half, model._radius, model._disc


@pytest.fixture(scope="module")
def model():
    return SafetyModel(influence=0.3)


def _distances(model: SafetyModel, q: np.ndarray) -> dict:
    found = model.clearances(q)
    return dict(zip(found.pairs, found.distance))


def test_distance_gradients_match_central_differences_of_the_distances(model):
    rng = np.random.default_rng(7)
    errors = []
    for _ in range(25):
        q = np.clip(omx.HOME + rng.normal(0.0, 0.5, 4), omx.LOWER + 0.1, omx.UPPER - 0.1)
        model.set_configuration(q, omx.GRIPPER_RANGE[1], rng.uniform(-0.5, 0.5))
        found = model.clearances(q)
        numeric = np.zeros_like(found.gradient)
        for joint in range(4):
            step = np.eye(4)[joint] * STEP
            ahead, behind = _distances(model, q + step), _distances(model, q - step)
            numeric[:, joint] = [(ahead[p] - behind[p]) / (2 * STEP) for p in found.pairs]
        apart = found.distance > 1e-3  # touching pairs take the numeric gradient anyway
        errors.append(np.abs(found.gradient[apart] - numeric[apart]).max(axis=1))
    errors = np.concatenate(errors)
    assert len(errors) > 200  # the arm against itself and the scene, not a handful of pairs
    # half the pairs agree to 1e-7 and nine in ten to 1e-4; Drake's GJK normals for some capsule-box
    # pairs are off by up to ~0.5 mm/rad, the same for any step
    assert np.median(errors) < 1e-6 and np.mean(errors < 1e-4) > 0.9 and errors.max() < 2e-3


def _random_states(model: SafetyModel, count: int, seed: int):
    """The model set to `count` random states over the joint limits, the finger and lever ranges and the
    lever base's rail: each state's geometry poses."""
    rng = np.random.default_rng(seed)
    for _ in range(count):
        model.set_lever_base_x(rng.uniform(*scene.LEVER_BASE_X_RANGE))
        model.set_configuration(rng.uniform(omx.LOWER, omx.UPPER), rng.uniform(*omx.GRIPPER_RANGE),
                                rng.uniform(-1.2, 1.2))
        yield distance.geometry_poses(model._body_poses(), model._posed_by, model._in_body)
    model.set_lever_base_x(scene.lever_base_position()[0])


def _project(poses: np.ndarray, half: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Each point's nearest point of its core (a box; a segment is a box with no width)."""
    local = np.einsum("pji,pj->pi", poses[:, :3, :3], points - poses[:, :3, 3])
    return np.einsum("pij,pj->pi", poses[:, :3, :3], np.clip(local, -half, half)) + poses[:, :3, 3]


def _core_gaps_by_alternating_projections(poses_a, half_a, poses_b, half_b, iterations=2000) -> np.ndarray:
    """Distances between cores that do not overlap, by projecting onto one and the other in turn: slow,
    and nothing shared with GJK (2,000 rounds meet GJK's distances to 1e-12 m; 500 leave 7e-6)."""
    on_a = poses_a[:, :3, 3].copy()
    for _ in range(iterations):
        on_b = _project(poses_b, half_b, on_a)
        on_a = _project(poses_a, half_a, on_b)
    return np.linalg.norm(on_a - on_b, axis=1)


def _on_surface(points: np.ndarray, half: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """Whether each point (in its geometry's frame) is on its box's faces, or its capsule's radius from
    the capsule's segment."""
    off_core = np.linalg.norm(points - np.clip(points, -half, half), axis=1)
    on_a_face = np.isclose(np.abs(points), half, atol=1e-12).any(axis=1)
    return np.isclose(off_core, radius, atol=1e-12) & ((radius > 0) | on_a_face)


def test_every_pair_s_distance_and_closest_points_are_those_found_by_alternating_projections(model):
    """safety.distance's GJK against a plain reference over all the candidate pairs, however far: the
    same signed distance to 1e-9 m, and the closest points on the two surfaces that far apart along
    the normal. (Drake's own query is no reference: it puts some box pairs up to 27 mm too far.)"""
    gaps, reference, apart = [], [], []
    for poses in _random_states(model, 40, seed=11):
        kept, signed, witnesses, overlap = distance.pair_distances(*shapes(model, poses), model._first,
                                                                   model._second, np.inf)
        assert len(kept) == len(model._first)  # no influence distance: every pair
        a, b = model._first[~overlap], model._second[~overlap]
        radii = model._radius[a] + model._radius[b]
        gaps.append(signed[~overlap] + radii)
        reference.append(_core_gaps_by_alternating_projections(poses[a], model._half[a], poses[b], model._half[b]))
        on_a = np.einsum("pij,pj->pi", poses[a, :3, :3], witnesses[~overlap, 0]) + poses[a, :3, 3]
        on_b = np.einsum("pij,pj->pi", poses[b, :3, :3], witnesses[~overlap, 1]) + poses[b, :3, 3]
        apart.append(np.abs(on_a - on_b - signed[~overlap, None] * witnesses[~overlap, 2]).max(axis=1))
        for side, rows in enumerate((a, b)):
            assert np.all(_on_surface(witnesses[~overlap, side], model._half[rows], model._radius[rows]))
    gaps, reference, apart = map(np.concatenate, (gaps, reference, apart))
    assert len(gaps) > 1500
    assert np.abs(gaps - reference).max() < 1e-9
    assert apart.max() < 1e-12


def test_pairs_within_the_influence_distance_are_kept_and_only_those(model):
    for poses in _random_states(model, 20, seed=12):
        every = distance.pair_distances(*shapes(model, poses), model._first, model._second, np.inf)
        near = distance.pair_distances(*shapes(model, poses), model._first, model._second,
                                       model.influence)
        within = every[0][(every[1] <= model.influence) | every[3]]
        assert np.array_equal(near[0], within)
        assert np.array_equal(near[1], every[1][np.isin(every[0], within)])


def test_where_the_cores_overlap_the_model_gives_drakes_signed_distance_and_normal(model):
    asked = 0
    for poses in _random_states(model, 60, seed=13):
        kept, _, _, overlap = distance.pair_distances(*shapes(model, poses), model._first, model._second,
                                                      model.influence)
        to_drake = set(zip(model._first[kept[overlap]], model._second[kept[overlap]]))
        found = model.clearances()
        query = model.plant.get_geometry_query_input_port().Eval(model._context())
        for i in range(len(found.distance)):
            first, second = (found.arm_rows[i], found.faced_rows[i])[::1 if found.arm_first[i] else -1]
            if (first, second) not in to_drake:
                continue
            pair = query.ComputeSignedDistancePairClosestPoints(model._ids[first], model._ids[second])
            sign = 1.0 if pair.id_A == model._ids[first] else -1.0
            assert found.distance[i] == pair.distance < 0
            assert np.array_equal(found.witnesses[i, 2], sign * pair.nhat_BA_W)
            asked += 1
    assert asked > 10


def test_the_nearest_pairs_are_the_closest_of_all_with_the_same_gradients(model):
    q = np.array([0.0, 0.9, 0.3, 0.2])
    every = model.clearances(q)
    nearest = model.clearances(q, nearest=5)
    order = np.argsort(every.distance)[:5]
    assert len(every.pairs) > 5
    assert nearest.pairs == [every.pairs[i] for i in order]
    assert np.array_equal(nearest.distance, every.distance[order])
    assert np.array_equal(nearest.gradient, every.gradient[order])


def test_one_plant_serves_every_lever_position_and_moving_the_lever_moves_its_geometry():
    near, far = SafetyModel(0.23, influence=0.3), SafetyModel(0.27, influence=0.3)
    assert near.plant is far.plant  # built once per process; each model has its own context
    q, pair = np.array([0.0, 0.6, 0.2, -0.8]), ("link2_servo", "lever_housing")  # facing each other about along X
    for m in (near, far):
        m.set_configuration(q, omx.GRIPPER_RANGE[1], 0.0)
    at_far = _distances(far, q)[pair]
    assert at_far - _distances(near, q)[pair] == pytest.approx(0.04, abs=1e-4)
    near.set_lever_base_x(0.27)
    assert _distances(near, q)[pair] == pytest.approx(at_far, abs=1e-12)
    with pytest.raises(ValueError, match="lever base x"):
        near.set_lever_base_x(0.5)


def test_the_arm_and_lever_bodies_are_where_drake_puts_them(model):
    """The model places the arm's and the lever's bodies from the joints itself; Drake's own poses are
    the reference."""
    rng = np.random.default_rng(3)
    for _ in range(50):
        model.set_lever_base_x(rng.uniform(*scene.LEVER_BASE_X_RANGE))
        model.set_configuration(rng.uniform(omx.LOWER, omx.UPPER), rng.uniform(*omx.GRIPPER_RANGE), rng.uniform(-1, 1))
        every = model.plant.get_body_poses_output_port().Eval(model._context())
        drake = np.array([every[int(body.index())].GetAsMatrix4() for body in model._posed_bodies])
        assert np.abs(model._body_poses() - drake).max() < 1e-12
    model.set_lever_base_x(scene.lever_base_position()[0])


def test_the_closest_point_on_the_handle_is_on_its_surface_and_turning_the_lever_moves_it_by_its_radius(model):
    """Each arm pair's closest point on the lever handle, in the handle's frame (the hinge at its
    origin, the hinge axis its Y): on the handle box's surface, and turning the lever changes the
    pair's distance by no more than that point's distance from the hinge axis per radian."""
    _, centre, _ = scene.frame_of("geom", "lever_handle")
    half = scene.geom_half_size("lever_handle")
    rng = np.random.default_rng(3)
    radii, rates = [], []
    while len(radii) < 40:
        q = np.clip(omx.HOME + rng.normal(0.0, 0.6, 4), omx.LOWER + 0.1, omx.UPPER - 0.1)
        angle = rng.uniform(-1.2, 1.2)
        model.set_configuration(q, omx.GRIPPER_RANGE[1], angle)
        found = model.clearances(q)
        for pair, gap, point in zip(found.pairs, found.distance, found.faced_points):
            if pair[1] != "lever_handle" or gap < 1e-3:
                continue
            offset = np.abs(point - centre)
            assert np.all(offset <= half + 1e-6) and np.any(np.abs(offset - half) < 1e-6)  # on the box's surface
            turned = []
            for sign in (1.0, -1.0):
                model.set_lever_angle(angle + sign * STEP)
                turned.append(_distances(model, q)[pair])
            model.set_lever_angle(angle)
            radii.append(np.hypot(point[0], point[2]))
            rates.append(abs(turned[0] - turned[1]) / (2 * STEP))
    radii, rates = np.array(radii), np.array(rates)
    assert np.all(rates <= radii + 1e-4)
    assert radii.min() < 0.8 * radii.max()  # points up and down the handle, not its tip alone


# m of distance a radian of a revolute joint (or a metre of a finger) may change any pair's distance by:
# no arm point is farther than this from any arm joint's axis
ARM_REACH = 0.5


def test_the_pairs_left_to_the_joint_limits_stay_apart_over_all_of_them(model):
    """KEPT_APART_BY_LIMITS: for each pair, the joints that move one geometry and not the other, over
    their whole limits (finger openings too), by branch and bound: a box of joint values whose centre
    is d away cannot come closer than d - ARM_REACH x its half-widths summed."""
    rows = {name: row for row, name in enumerate(model._names)}
    positions = model._positions.copy()

    def apart(pair, joints, values):  # the pair is measured though the model's pair list leaves it out
        positions[joints] = values
        poses = distance.geometry_poses(kernels.body_poses(positions, *model._chain), model._posed_by, model._in_body)
        _, signed, _, overlap = distance.pair_distances(*shapes(model, poses), np.array([rows[pair[0]]]),
                                                        np.array([rows[pair[1]]]), np.inf)
        return -np.inf if overlap[0] else signed[0]

    for pair in KEPT_APART_BY_LIMITS:
        joints = _joints_between(model, pair)
        lower, upper = model.plant.GetPositionLowerLimits()[joints], model.plant.GetPositionUpperLimits()[joints]
        rng = np.random.default_rng(0)
        for _ in range(5):  # the other joints do not change the distance
            positions[:] = rng.uniform(np.maximum(model.plant.GetPositionLowerLimits(), -1), np.minimum(
                model.plant.GetPositionUpperLimits(), 1))
            values = rng.uniform(lower, upper)
            held = apart(pair, joints, values)
            positions[:] = 0.0
            assert apart(pair, joints, values) == pytest.approx(held, abs=1e-12), pair
        closest = _least_over_box(lambda values: apart(pair, joints, values), lower, upper, KEPT_APART_BY)
        assert closest >= KEPT_APART_BY, pair


def _joints_between(model: SafetyModel, pair: tuple[str, str]) -> np.ndarray:
    """Position indices of the joints that move one geometry of `pair` and not the other."""
    slots = [model._slot[model._names.index(name)] for name in pair]
    moved = [model._moved_by[slot] if slot >= 0 else np.zeros(4) for slot in slots]
    joints = [model._arm_index[j] for j in np.flatnonzero(moved[0] != moved[1])]
    fingers = [model._finger_index[i] for i, name in enumerate(scene.ARM_BODIES[-2:]) if name in pair]
    return np.array(joints + fingers)


def _least_over_box(distance, lower: np.ndarray, upper: np.ndarray, claim: float) -> float:
    """The least distance found at box centres while proving distance >= claim over [lower, upper]
    (fails when a box below 1 mrad still cannot be proved)."""
    least, boxes = np.inf, [(lower, upper)]
    while boxes:
        low, high = boxes.pop()
        centre, half = (low + high) / 2, (high - low) / 2
        found = distance(centre)
        least = min(least, found)
        if found - ARM_REACH * half.sum() >= claim:
            continue
        assert half.max() > 1e-3, f"cannot prove {claim} m near {centre}: {found} m there"
        widest = int(np.argmax(half))
        split = high.copy()
        split[widest] = centre[widest]
        boxes.append((low, split))
        split = low.copy()
        split[widest] = centre[widest]
        boxes.append((split, high))
    return least


@pytest.mark.parametrize("q", [omx.HOME, np.array([0.3, -0.5, 0.9, 1.2])])
def test_the_closest_pair_s_points_are_that_far_apart_the_first_on_the_arm(model, q):
    model.set_configuration(q, omx.GRIPPER_RANGE[1], 0.0)
    clearances = model.clearances()
    on_arm, on_other = clearances.closest_points()
    distance, (arm_geometry, other) = clearances.closest()
    assert distance > 0 and np.linalg.norm(on_arm - on_other) == pytest.approx(distance, abs=1e-6)
    if other in ("floor", "platform"):  # flat and level: the arm's point straight above the other's
        assert on_arm[2] - on_other[2] == pytest.approx(distance, abs=1e-6)
        assert on_arm[:2] == pytest.approx(on_other[:2], abs=1e-6)


def test_the_gripper_s_gap_to_the_handle_is_drake_s_distance_and_never_a_pair_to_keep_clear(model):
    """The filter asks how far the gripper is from the lever handle (it may touch it: that is the task)."""
    unfiltered = model.diagram.CreateDefaultContext()  # the model's own context filters the pair out
    plant_context = model.plant.GetMyContextFromRoot(unfiltered)
    ids = {model._names[row]: model._ids[row] for row in range(len(model._ids))}
    rng = np.random.default_rng(11)
    gaps = []
    for _ in range(40):
        q = np.clip(omx.HOME + rng.normal(0.0, 0.4, 4), omx.LOWER + 0.1, omx.UPPER - 0.1)
        model.set_configuration(omx.HOME, rng.uniform(*omx.GRIPPER_RANGE), rng.uniform(-0.8, 0.8))
        found = model.handle_gap(q)
        assert not any(faced == "lever_handle" and arm in scene.GRIPPER_GEOMS for arm, faced in model.clearances().pairs)
        model.set_arm(q)
        model.plant.SetPositions(plant_context, model._positions)
        query = model.plant.get_geometry_query_input_port().Eval(plant_context)
        drake = min(query.ComputeSignedDistancePairClosestPoints(ids[g], ids["lever_handle"]).distance
                    for g in scene.GRIPPER_GEOMS)
        if drake < model.influence:
            assert found == pytest.approx(max(drake, 0.0), abs=2e-4)
            gaps.append(drake)
        else:
            assert found == np.inf
    assert len(gaps) >= 5
