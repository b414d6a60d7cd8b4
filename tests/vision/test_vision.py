import math

import cv2
import numpy as np
import pytest

from mimir.sim_vision import place_in_view, rendered_views
from models import omx, scene
from models.errors import InvalidValue
from sim.arm import SimArm
from vision import lever_camera
from vision.calibration import calibrate_intrinsics, calibrate_mount
from vision.estimator import Intrinsics, LeverEstimator, column_angle, model_mount, rotation_between


@pytest.fixture(scope="module")
def rendered():
    """A few rendered end-effector frames of the lever with their truth (MuJoCo's)."""
    arm = SimArm()
    rng = np.random.default_rng(4)
    estimator = LeverEstimator()
    frames = []
    for angle in (-0.9, -0.3, 0.2, 0.5):
        place_in_view(arm, rng, estimator.intrinsics.matrix(), angle, 0.25)
        frames.append((arm.render(scene.EE_CAMERA, 640, 480), arm.state(), arm.lever_angle(), arm.lever_base.copy()))
    arm.close()
    return frames


def test_rendered_frames_give_the_true_lever(rendered):
    estimator = LeverEstimator()
    for image, state, angle, hinge in rendered:
        reading = estimator.estimate(image, state)
        assert reading is not None and reading.timestamp == state.timestamp
        assert abs(math.degrees(reading.angle - angle)) < 1.5
        assert np.linalg.norm(reading.position - hinge) < 0.005


def test_one_marker_is_enough(rendered):
    image, state, angle, _ = rendered[1]
    estimator = LeverEstimator()
    estimator.estimate(image, state)
    keep = estimator.last_detection
    # paint over everything but marker 0
    masked = image.copy()
    for marker_id, corners in estimator.find_markers(image):
        if marker_id != 0:
            cv2.fillConvexPoly(masked, corners.astype(np.int32), (255, 255, 255))
    reading = LeverEstimator().estimate(masked, state)
    assert reading is not None and keep is not None
    assert abs(math.degrees(reading.angle - angle)) < 5.0


def test_nothing_seen_keeps_the_last_estimate_with_its_age(rendered):
    image, state, _, _ = rendered[0]
    estimator = LeverEstimator()
    assert estimator.estimate(np.full_like(image, 128), state) is None  # nothing seen yet
    first = estimator.estimate(image, state)
    later = type(state)(state.q, state.dq, state.gripper, state.timestamp + 2.0)
    stale = estimator.estimate(np.full_like(image, 128), later)
    assert stale is first and stale.age(later.timestamp) == pytest.approx(2.0)


def test_a_corrupted_detection_is_refused(rendered):
    image, state, _, _ = rendered[2]
    estimator = LeverEstimator()
    good = estimator.estimate(image, state)
    corners = [c for _, c in estimator.find_markers(image)]
    # stretch and shear the image right of the first marker: the markers are still found, but no
    # one pose of the board fits them all
    centres = sorted(c[:, 0].mean() for c in corners)
    split = 0.5 * (centres[0] + centres[1])
    height, width = image.shape[:2]
    map_x, map_y = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
    right = map_x > split
    map_x[right] = split + (map_x[right] - split) / 1.3
    map_y[right] -= (map_x[right] - split) * 0.25
    corrupted = cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR)
    assert estimator.detect(corrupted).reprojection_px > estimator.max_reprojection_px
    later = type(state)(state.q, state.dq, state.gripper, state.timestamp + 1.0)
    assert estimator.estimate(corrupted, later) is good  # refused: the last good one, with its age
    assert estimator.rejected == 1


def test_wrong_image_size_names_the_fix(rendered):
    with pytest.raises(ValueError, match="calibrate for this resolution"):
        LeverEstimator().detect(np.zeros((100, 100, 3), np.uint8))


def test_column_slopes_give_the_angle():
    for angle in (-1.0, 0.0, 0.6):
        direction = np.array([-math.sin(angle), 0.0, math.cos(angle)])
        left = np.outer(np.arange(4), direction) * 0.02
        assert column_angle(left, left + [0.0, 0.02, 0.0]) == pytest.approx(angle)


@pytest.fixture(scope="module")
def calibration_views():
    """Sixteen rendered views of one still lever from different arm poses."""
    return rendered_views(16, seed=11), Intrinsics.simulated()


def test_calibration_recovers_the_intrinsics(calibration_views):
    views, truth = calibration_views
    found = calibrate_intrinsics(views, 640, 480)
    assert abs(found.fx / truth.fx - 1) < 0.01 and abs(found.fy / truth.fy - 1) < 0.01
    assert abs(found.cx - truth.cx) < 10 and abs(found.cy - truth.cy) < 10


def test_hand_eye_recovers_the_mount(calibration_views):
    views, truth = calibration_views
    mount = calibrate_mount(views, truth)
    expected = model_mount()
    angle = math.degrees(rotation_between(mount, expected))
    assert angle < 0.5
    assert np.linalg.norm(mount[:3, 3] - expected[:3, 3]) < 0.002


def test_calibrate_and_bench_commands_write_their_files(tmp_path):
    import json

    from mimir.cli import main
    from vision.estimator import LeverEstimator

    calibration = tmp_path / "camera.json"
    assert main(["vision", "calibrate", "--sim-views", "6", "--out", str(calibration)]) == 0
    estimator = LeverEstimator.from_calibration(calibration)
    assert estimator.intrinsics.width == 640 and estimator.mount.shape == (4, 4)
    figures_path, config = tmp_path / "vision.json", tmp_path / "fit.toml"
    assert main(["bench", "vision", "--frames", "6", "--json", str(figures_path), "--png", str(tmp_path / "v.png"),
                 "--write-config", str(config)]) == 0
    figures = json.loads(figures_path.read_text())
    for camera in ("lever_camera", "ee_camera"):
        for key in ("detection_rate", "angle_err_deg", "position_err_mm", "ms_per_frame"):
            assert key in figures[camera]
        assert set(figures[camera]["angle_err_deg"]) >= {"median", "p95", "max"}
    assert figures["lever_camera"]["during_grip"]["frames"] == 6
    following = figures["lever_camera_following"]  # a followed marker is read as well as a whole frame's
    assert following["followed_frames_searched_cold"] == 1  # the sequence's first frame only
    assert following["followed"]["detection_rate"] == following["whole_frame"]["detection_rate"] == 1.0
    assert following["followed"]["angle_err_deg"]["max"] == pytest.approx(
        following["whole_frame"]["angle_err_deg"]["max"], abs=0.02)
    from sim.lever_pull import LeverPullConfig

    fitted = LeverPullConfig.from_toml(config).estimate  # fitted to the lever camera's errors
    assert fitted.angle_sigma == pytest.approx(figures["lever_camera"]["estimate_noise_fit"]["angle_sigma"], abs=1e-6)


def test_the_tracker_follows_a_held_handle_and_keeps_its_last_reading_otherwise(rendered):
    from models import ArmState, omx
    from models.lever import CLAMPED_FINGERS
    from sim.grasp import GraspPlanner, perpendicular_pitch
    from vision.tracker import LeverTracker

    image, state, angle, hinge = rendered[1]
    tracker = LeverTracker()
    assert tracker.update(None, state) is None  # nothing seen, nothing held: nothing known
    seen = tracker.update(image, state)
    assert seen is not None and tracker.seen_frames == 1
    arm = SimArm()
    arm.reset(omx.HOME, omx.GRIPPER_RANGE[1], angle, lever_base_x=hinge[0])
    planner = GraspPlanner(arm.model)
    for step in (1, 2, 3):  # the gripper turns the handle 0.3 rad on from the camera's reading, 0.1 rad a frame
        turned = angle + 0.1 * step
        q, _ = planner.configuration(turned, perpendicular_pitch(turned), fingers=CLAMPED_FINGERS)
        held = ArmState(q, np.zeros(4), CLAMPED_FINGERS, state.timestamp + step)
        reading = tracker.update(None, held)
    arm.close()
    assert reading.timestamp == held.timestamp and tracker.held_frames == 3
    assert abs(reading.angle - (angle + 0.3)) < 0.03  # the camera's hinge is about a millimetre off
    opened = ArmState(q, np.zeros(4), omx.GRIPPER_RANGE[1], held.timestamp + 1.0)
    assert tracker.update(None, opened) is reading  # let go: the last reading, now a second old


def test_held_lever_angle_needs_closed_fingers_on_the_handle():
    from models import omx
    from models.lever import CLAMPED_FINGERS, held_lever_angle
    from sim.grasp import GraspPlanner, perpendicular_pitch

    arm = SimArm()
    arm.reset(omx.HOME, omx.GRIPPER_RANGE[1], -0.5, lever_base_x=0.25)
    q, _ = GraspPlanner(arm.model).configuration(-0.5, perpendicular_pitch(-0.5), fingers=CLAMPED_FINGERS)
    hinge = arm.lever_base.copy()
    arm.close()
    assert held_lever_angle(q, CLAMPED_FINGERS, hinge, -0.45) == pytest.approx(-0.5, abs=1e-4)
    assert held_lever_angle(q, omx.GRIPPER_RANGE[1], hinge, -0.45) is None  # open fingers hold nothing
    assert held_lever_angle(q, omx.GRIPPER_RANGE[0], hinge, -0.45) is None  # shut on nothing
    assert held_lever_angle(q, CLAMPED_FINGERS, hinge, 0.6) is None  # the pads are nowhere near that handle


def test_renders_are_spared_only_when_no_marker_can_show():
    from mimir.sim_vision import any_marker_may_show, markers_in_view
    from models import omx

    arm, matrix = SimArm(), LeverEstimator().intrinsics.matrix()
    place_in_view(arm, np.random.default_rng(1), matrix, -0.3, 0.25)
    assert markers_in_view(arm, matrix)[0] and any_marker_may_show(arm, matrix)
    looking_away = omx.HOME.copy()
    looking_away[0] = 1.5  # joint 1 turned to the side: the lever is out of the camera's field
    arm.reset(looking_away, omx.GRIPPER_RANGE[1], -0.3, lever_base_x=0.25)
    assert not any_marker_may_show(arm, matrix)
    assert LeverEstimator().find_markers(arm.render(scene.EE_CAMERA, 640, 480)) == []
    arm.close()


def test_the_in_loop_benchmark_splits_the_steps_by_where_the_angle_came_from():
    from mimir.bench.vision import format_in_loop, in_loop

    figures = in_loop(1, seed=0, source="ee_vision")  # starts on the lever at -32 deg, which the look sees
    shares = {name: f["share"] for name, f in figures["by_source"].items()}
    assert figures["started_unseen"] == 0.0 and sum(shares.values()) == pytest.approx(1.0)
    assert shares["grip"] > 0.1 and shares["stale"] > 0.1  # followed in hand, then kept after letting go
    assert figures["success_rate"] == 1.0
    assert "from the grip" in format_in_loop(figures)
    lever_camera = in_loop(1, seed=0, source="vision")
    assert lever_camera["by_source"]["camera"]["share"] == 1.0 and lever_camera["success_rate"] == 1.0
    assert lever_camera["ms_per_env_step"] > 0 and lever_camera["ms_per_env_step_measured"] > 0


def test_the_in_loop_benchmark_runs_a_policy_in_the_env_it_was_trained_in(untrained_policy):
    from mimir.bench.vision import format_in_loop, in_loop

    policy = untrained_policy("short", {"safety_filter": True, "max_episode_steps": 5})
    figures = in_loop(2, seed=0, source="vision", policy=policy)
    assert figures["agent"] == str(policy) and str(policy) in format_in_loop(figures)
    assert sum(f["share"] for f in figures["by_source"].values()) == pytest.approx(1.0)
    assert figures["by_source"]["camera"]["share"] == 1.0


def test_the_in_loop_benchmark_refuses_a_policy_of_another_environment(untrained_policy):
    import json

    from mimir.bench.vision import in_loop

    path = untrained_policy("other", {})
    meta = json.loads(path.with_suffix(".json").read_text())
    path.with_suffix(".json").write_text(json.dumps({**meta, "env_id": "mimir/Other-v0"}))
    with pytest.raises(InvalidValue, match="LeverPull-v0 policies"):
        in_loop(1, source="vision", policy=path)


def test_no_part_of_the_arm_facing_the_lever_can_come_between_the_lever_camera_and_marker_5():
    """The camera looks along the hinge axis from -Y at a dial beyond the housing: whatever the arm
    does with joint 1 facing the lever (as AI control holds it), all of it stays behind the dial."""
    import mujoco

    arm = SimArm()
    model, data = arm.model, arm.data
    corners_y = lever_camera.marker_corners_in_world(0.0, arm.lever_base)[:, 1]
    camera_y = float(data.cam_xpos[model.camera(scene.LEVER_CAMERA).id][1])
    toward = math.copysign(1.0, camera_y - corners_y.mean())  # the camera's side of the marker along Y
    face = float(np.max(toward * corners_y))
    arm_bodies = {model.body(name).id for name in scene.ARM_BODIES}
    geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] in arm_bodies]
    rng = np.random.default_rng(0)
    nearest = -np.inf  # how far toward the camera any part of the arm came
    for _ in range(200):
        q = rng.uniform(omx.LOWER, omx.UPPER)
        q[0] = 0.0
        arm.reset(q, omx.GRIPPER_RANGE[1], 0.0)
        mujoco.mj_kinematics(model, data)
        for g in geoms:  # each geom's box in its own frame (MuJoCo's geom_aabb: centre, half sizes) in the world
            rotation, centre = data.geom_xmat[g].reshape(3, 3), data.geom_xpos[g]
            box_centre, box_half = model.geom_aabb[g, :3], model.geom_aabb[g, 3:]
            reach = toward * (centre[1] + rotation[1] @ box_centre) + np.abs(rotation[1]) @ box_half
            nearest = max(nearest, reach)
    arm.close()
    assert nearest < face - 0.01  # a centimetre to spare, more than the alignment tolerance
