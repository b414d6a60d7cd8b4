"""The lever camera on the real rig's path: the arm on the Dynamixel bus emulator, the camera a
recording of frames rendered by the simulator, read off the control tick."""

import json
import time

import cv2
import numpy as np
import pytest

from mimir.rigs import open_rig
from mimir.session import SessionOptions, build_loop
from models import omx, scene
from models.errors import InvalidValue
from rig.dynamixel import ALL_IDS
from rig.emulator import BusEmulator, Servo
from vision import calibration
from vision.estimator import Intrinsics
from vision.lever_camera import model_camera_pose

LEVER_X = 0.25
ANGLES = np.radians(np.linspace(20.0, 40.0, 40))  # the lever turned half a degree a frame: 2 s at 20 Hz


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """(a video and a folder of the same lever camera frames, calibration file, pose file) as the
    simulator renders and knows them; the video lossless (FFV1), at the control rate."""
    from sim.arm import SimArm

    folder = tmp_path_factory.mktemp("lever_camera")
    frames, video_path = folder / "frames", folder / "lever.mkv"
    frames.mkdir()
    video = cv2.VideoWriter(str(video_path), cv2.VideoWriter_fourcc(*"FFV1"), 20, (640, 480))
    arm = SimArm(lever_base_x=LEVER_X)
    for i, angle in enumerate(ANGLES):
        arm.reset(omx.HOME, omx.GRIPPER_RANGE[1], float(angle))
        bgr = cv2.cvtColor(arm.render(scene.LEVER_CAMERA, 640, 480), cv2.COLOR_RGB2BGR)
        cv2.imwrite(str(frames / f"{i:03d}.png"), bgr)
        video.write(bgr)
    video.release()
    arm.close()
    calibration.save(folder / "intrinsics.json", Intrinsics.simulated(camera=scene.LEVER_CAMERA), None)
    (folder / "pose.json").write_text(json.dumps({"camera_pose": model_camera_pose().tolist()}))
    return {"video": video_path, "folder": frames}, folder / "intrinsics.json", folder / "pose.json"


def options(port, recording, device="video", **changes):
    recorded, intrinsics, pose = recording
    given = dict(rig="omx", port=port, lever_x=LEVER_X, lever_source="vision", lever_camera=str(recorded[device]),
                 lever_camera_calibration=intrinsics, lever_camera_pose=pose, agent="expert")
    return SessionOptions(**{**given, **changes})


def within_half_a_degree_of_a_recorded_angle(reading) -> bool:
    return reading is not None and np.degrees(np.abs(ANGLES - reading.angle).min()) < 0.5 \
        and abs(reading.position[0] - LEVER_X) < 0.002


@pytest.mark.parametrize("device", ["video", "folder"])
def test_the_real_rig_reads_the_lever_by_its_camera_off_the_tick(recording, device):
    from hmi.loop import HandFrame

    bus = BusEmulator([Servo(i) for i in ALL_IDS])
    rig = open_rig(options(bus.port, recording, device))
    try:
        first = rig.read_lever()
        assert within_half_a_degree_of_a_recorded_angle(first)
        later = first
        deadline = time.monotonic() + 2.0
        while later.timestamp == first.timestamp and time.monotonic() < deadline:
            time.sleep(0.01)
            later = rig.read_lever()  # at once: the camera's thread keeps it new
        assert later.timestamp > first.timestamp and within_half_a_degree_of_a_recorded_angle(later)
        loop, _ = build_loop(rig, agent="expert")
        tick = loop.tick(HandFrame(None, rig.clock(), 640, 480))
        assert within_half_a_degree_of_a_recorded_angle(tick.lever)
    finally:
        rig.close()
        bus.close()


def test_the_real_rig_s_lever_camera_needs_its_pose_and_intrinsics_before_the_arm_is_touched(recording, tmp_path):
    with pytest.raises(InvalidValue, match="locate-lever-camera"):
        open_rig(options("/dev/nonexistent", recording, lever_camera_pose=None))
    with pytest.raises(InvalidValue, match="vision calibrate"):
        open_rig(options("/dev/nonexistent", recording, lever_camera_calibration=None))
    bent = tmp_path / "bent.json"
    bent.write_text(json.dumps({"camera_pose": (2 * np.eye(4)).tolist()}))
    with pytest.raises(InvalidValue, match="rigid transform"):
        open_rig(options("/dev/nonexistent", recording, lever_camera_pose=bent))
    with pytest.raises(InvalidValue, match="go together"):
        SessionOptions(rig="omx", port="/dev/ttyUSB0", lever_source="vision")
    with pytest.raises(InvalidValue, match="real rig"):
        SessionOptions(lever_camera="0")


def test_the_panel_runs_the_real_rig_on_its_lever_camera(recording, tmp_path):
    from hmi.runlog import read_log
    from mimir.cli import main

    recorded, intrinsics, pose = recording
    bus = BusEmulator([Servo(i) for i in ALL_IDS])
    try:
        assert main(["panel", "--rig", "omx", "--port", bus.port, "--lever-x", str(LEVER_X), "--lever-source", "vision",
                     "--lever-camera", str(recorded["video"]), "--lever-camera-calibration", str(intrinsics),
                     "--lever-camera-pose", str(pose), "--agent", "expert", "--screenshot", str(tmp_path / "p.png"),
                     "--ticks", "6", "--run-dir", str(tmp_path / "run")]) == 0
    finally:
        bus.close()
    levers = read_log(tmp_path / "run" / "run.mcap")["/lever"]
    seen = [lever["angle_measured"] for lever in levers if lever["angle_measured"] is not None]
    assert seen and all(np.degrees(np.abs(ANGLES - angle).min()) < 0.5 for angle in seen)


def test_a_camera_at_another_size_than_its_calibration_is_said_once_and_reads_nothing(recording):
    from mimir.rig_vision import LeverCamera, LeverCameraSetup

    recorded, _, _ = recording
    said = []
    small = Intrinsics.simulated(320, 240, camera=scene.LEVER_CAMERA)
    camera = LeverCamera(LeverCameraSetup(str(recorded["folder"]), small, model_camera_pose()), warn=said.append)
    try:
        assert camera.read_lever() is None and camera.read_lever() is None
    finally:
        camera.close()
    assert len(said) == 1 and "640x480 frames, its calibration is for 320x240" in said[0]
