"""The fixed lever camera: its estimate on rendered frames, its window, its calibration, its source."""

import json
import math

import numpy as np
import pytest

from mimir.sim_vision import LEVER_WINDOW, lever_camera_views, window_offset
from models import markers, omx, scene
from models.errors import InvalidValue
from sim.arm import SimArm
from vision.estimator import rotation_between
from vision.lever_camera import (
    CalibrationView,
    LeverCameraEstimator,
    calibrate_camera_pose,
    fit_turn,
    hinge_marker_corners,
    model_camera_pose,
)

ANGLE_TOLERANCE = math.radians(0.3)  # rendered frames read 0.03 deg median, 0.4 deg at worst (2026-12-16)


@pytest.fixture(scope="module")
def frames():
    """Full frames of the lever camera over the hinge's range at both ends of the rail, with their truth."""
    arm, shots = SimArm(), []
    for angle in (-1.5, -0.8, 0.0, 0.7, 1.5):
        for x in scene.LEVER_BASE_X_RANGE:
            arm.reset(omx.HOME, omx.GRIPPER_RANGE[1], angle, lever_base_x=x)
            shots.append((arm.render(scene.LEVER_CAMERA, 640, 480), arm.lever_angle(), arm.lever_base.copy()))
    arm.close()
    return shots


def test_the_lever_camera_reads_the_angle_and_the_hinge_over_the_whole_range(frames):
    estimator = LeverCameraEstimator()
    for image, angle, hinge in frames:
        estimator.last = None
        reading = estimator.estimate(image, timestamp=1.0)
        assert reading is not None and reading.timestamp == 1.0
        assert abs(reading.angle - angle) < ANGLE_TOLERANCE
        assert np.linalg.norm(reading.position - hinge) < 0.001


def test_the_marker_shows_while_the_gripper_holds_the_handle():
    from sim.lever_pull import LeverPullEnv

    env, estimator, held = LeverPullEnv(), LeverCameraEstimator(), 0
    for seed in range(6):
        _, info = env.reset(seed=seed, options={"start_on_lever": True})
        if not info["start_on_lever"]:
            continue
        held += 1
        arm = env.unwrapped.arm
        estimator.last = None
        reading = estimator.estimate(arm.render(scene.LEVER_CAMERA, 640, 480), 0.0)
        assert reading is not None and abs(reading.angle - arm.lever_angle()) < ANGLE_TOLERANCE
    env.close()
    assert held >= 3


def test_the_rendered_window_is_the_centre_of_the_full_frame():
    arm, estimator = SimArm(), LeverCameraEstimator()
    arm.reset(omx.HOME, omx.GRIPPER_RANGE[1], 0.6, lever_base_x=0.28)
    full = estimator.find_marker(arm.render(scene.LEVER_CAMERA, 640, 480))
    window = arm.render_window(scene.LEVER_CAMERA, LEVER_WINDOW)
    arm.close()
    assert window.shape == (LEVER_WINDOW[1], LEVER_WINDOW[0], 3)
    found = estimator.find_marker(window, window_offset(LEVER_WINDOW, estimator.intrinsics))
    assert np.abs(found - full).max() < 0.01  # px: the same corners, found in a twelfth of the pixels


def test_the_turn_fit_recovers_a_rotation_and_shift_exactly_and_scores_a_distorted_marker():
    square = hinge_marker_corners()[:, [0, 2]]
    angle, shift = 0.7, np.array([0.25, 0.04])
    c, s = math.cos(angle), math.sin(angle)
    seen = square @ np.array([[c, -s], [s, c]]).T + shift
    fitted, found_shift, residual = fit_turn(square, seen)
    assert fitted == pytest.approx(angle, abs=1e-12) and found_shift == pytest.approx(shift, abs=1e-12)
    assert residual < 1e-12
    seen[0] += [0.004, 0.0]  # one corner 4 mm off: no rigid turn fits
    assert fit_turn(square, seen)[2] > 0.001


def test_the_marker_followed_from_frame_to_frame_is_found_as_in_the_whole_frame_with_a_window_s_work():
    """A turning lever followed from frame to frame: the same corners as a search of the whole frame
    gives, found without one after the first; a frame without the marker, then one with it, found again."""
    arm, estimator = SimArm(), LeverCameraEstimator()
    windows = []
    searched = estimator.find_markers
    estimator.find_markers = lambda image, offset=(0, 0): windows.append(image.shape) or searched(image, offset)
    for angle in np.linspace(0.3, 0.6, 7):
        arm.reset(omx.HOME, omx.GRIPPER_RANGE[1], float(angle), lever_base_x=0.25)
        image = arm.render(scene.LEVER_CAMERA, 640, 480)
        followed = estimator.follow_marker(image)
        np.testing.assert_allclose(followed, searched(image)[markers.HINGE_MARKER_ID], atol=0.05)
    assert estimator.cold_searches == 1
    assert all(shape[0] * shape[1] < 0.1 * 640 * 480 for shape in windows[2:])  # after the first: a window
    assert estimator.follow_marker(np.zeros_like(image)) is None and estimator.cold_searches == 2
    assert estimator.follow_marker(image) is not None
    arm.close()


def test_corners_that_do_not_fit_the_marker_are_refused_and_the_last_reading_kept(frames):
    estimator = LeverCameraEstimator()
    image, angle, _ = frames[2]
    first = estimator.estimate(image, timestamp=1.0)
    pixels = estimator.find_marker(image)
    pixels[1] += [12.0, 0.0]  # a corner something else looks like
    assert estimator.reading_from_corners(pixels, 2.0) is None and estimator.rejected == 1
    assert estimator.estimate(np.zeros_like(image), timestamp=3.0) is first  # nothing seen: the last, its age kept


def test_the_cameras_pose_is_found_from_views_at_potentiometer_angles():
    angles = list(np.linspace(-1.2, 1.2, 12))
    views = lever_camera_views(angles, 0.245)
    assert len(views) == 12 and all(view.fixed_pixels is not None for view in views)  # marker 6 in every view
    hinge = scene.lever_base_position()
    hinge[0] = 0.245
    guess = model_camera_pose()
    guess[:3, 3] += [0.01, -0.02, 0.01]  # start the solve 2.4 cm off
    pose, rms = calibrate_camera_pose(views, LeverCameraEstimator().intrinsics, hinge, guess=guess)
    truth = model_camera_pose()
    turn = math.degrees(rotation_between(pose, truth))
    assert rms < 0.5 and turn < 0.5
    assert np.linalg.norm(pose[:3, 3] - truth[:3, 3]) < 0.002
    # marker 5 alone turns in one plane, which leaves the distance on its scale: the second depth is what helps
    alone = [CalibrationView(view.angle, view.pixels) for view in views]
    pose_alone, _ = calibrate_camera_pose(alone, LeverCameraEstimator().intrinsics, hinge, guess=guess)
    assert np.linalg.norm(pose_alone[:3, 3] - truth[:3, 3]) > 2 * np.linalg.norm(pose[:3, 3] - truth[:3, 3])
    calibrated = LeverCameraEstimator(camera_pose=pose)
    arm = SimArm()
    arm.reset(omx.HOME, omx.GRIPPER_RANGE[1], -0.4, lever_base_x=0.27)  # turned and moved since
    reading = calibrated.estimate(arm.render(scene.LEVER_CAMERA, 640, 480), 0.0)
    assert abs(reading.angle - arm.lever_angle()) < ANGLE_TOLERANCE
    assert np.linalg.norm(reading.position - arm.lever_base) < 0.002
    arm.close()


def test_calibration_needs_the_lever_turned_between_views():
    view = CalibrationView(0.1, np.zeros((4, 2)))
    with pytest.raises(InvalidValue, match="turn the lever between views"):
        calibrate_camera_pose([view] * 5, LeverCameraEstimator().intrinsics, scene.lever_base_position())


def test_locate_lever_camera_writes_the_pose_and_names_a_bad_folder(tmp_path, capsys):
    from mimir.cli import main

    out = tmp_path / "lever_camera.json"
    assert main(["vision", "locate-lever-camera", "--sim-views", "4", "--out", str(out)]) == 0
    assert np.array(json.loads(out.read_text())["camera_pose"]).shape == (4, 4)
    (tmp_path / "views").mkdir()
    (tmp_path / "views" / "angles.json").write_text('{"a.png": "up"}')
    assert main(["vision", "locate-lever-camera", "--views", str(tmp_path / "views")]) == 2
    assert "lever angle in radians" in capsys.readouterr().err


def test_the_vision_source_reads_the_lever_camera_every_step():
    from mimir.envs import make_lever_pull

    env = make_lever_pull(lever_source="vision", max_episode_steps=5)
    obs, _ = env.reset(seed=2, options={"lever_angle": 0.9, "goal": 0.2, "start_on_lever": False})
    assert env.sensor.seen_frames == 1  # the reset's observation
    for step in range(1, 4):
        obs, _, _, _, info = env.step(np.zeros(4))
        assert env.sensor.seen_frames == step + 1
        assert abs(obs["achieved_goal"][0] - info["lever_angle"]) < ANGLE_TOLERANCE  # leaning 52 deg toward the arm
    env.close()


def test_the_sheet_and_the_textures_are_what_the_code_draws():
    from PIL import Image

    sheet = Image.open(markers.sheet_path())
    assert sheet.info["dpi"][0] == pytest.approx(markers.SHEET_DPI, abs=0.01)
    np.testing.assert_array_equal(np.array(sheet), markers.sheet())
    black_per_row = (markers.sheet() == 0).sum(axis=1)
    assert round(0.1 / 0.0254 * markers.SHEET_DPI) in black_per_row  # the 100 mm bar, at true scale
