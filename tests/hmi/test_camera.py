import numpy as np
import pytest

from hmi.camera import CameraError, ImageFolder, open_camera
from hmi.tracking import HandTracker, hand_frame


def test_a_missing_camera_names_the_device():
    with pytest.raises(CameraError, match="no camera 'nowhere.mp4'"):
        open_camera("nowhere.mp4")
    with pytest.raises(CameraError, match="webcam 7"):
        open_camera("7")


def test_an_image_folder_is_read_in_order_and_mirrored(tmp_path):
    import cv2

    for i in range(2):
        image = np.zeros((4, 6, 3), np.uint8)
        image[:, 0] = (0, 0, 255 - i)  # BGR red in the left column
        cv2.imwrite(str(tmp_path / f"{i}.png"), image)
    camera = ImageFolder(tmp_path, mirror=True, clock=lambda: 1.0)
    first = camera.read()
    assert first.size == (6, 4) and first.rgb[0, -1, 0] == 255  # red, now in the right column
    assert camera.read().rgb[0, -1, 0] == 254
    with pytest.raises(CameraError, match="no more images"):
        camera.read()
    with pytest.raises(CameraError, match="no images"):
        ImageFolder(tmp_path / "empty")


def test_a_video_file_is_a_camera(tmp_path):
    import cv2

    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    for _ in range(3):
        writer.write(np.full((48, 64, 3), 128, np.uint8))
    writer.release()
    camera = open_camera(str(path), mirror=False)
    assert camera.read().size == (64, 48)
    for _ in range(2):
        camera.read()
    with pytest.raises(CameraError, match="no frame"):
        camera.read()
    camera.close()


def test_mediapipe_sees_no_hand_in_an_empty_frame_and_refuses_a_bad_image():
    from hmi.camera import Frame

    tracker = HandTracker(video=False)
    frame = hand_frame(Frame(np.full((480, 640, 3), 90, np.uint8), 2.0), tracker)
    assert frame.hand is None and (frame.width, frame.height) == (640, 480) and frame.timestamp == 2.0
    with pytest.raises(ValueError, match="RGB uint8"):
        tracker.track(np.zeros((480, 640), np.float32))
    tracker.close()


def _result(found: bool):
    """A MediaPipe Hands result: one right hand at the image centre, or none."""
    from types import SimpleNamespace as Result

    if not found:
        return Result(multi_hand_landmarks=None, multi_hand_world_landmarks=None, multi_handedness=None)
    points = Result(landmark=[Result(x=0.5, y=0.5, z=0.0)] * 21)
    side = Result(classification=[Result(label="Right", score=0.9)])
    return Result(multi_hand_landmarks=[points], multi_hand_world_landmarks=[points], multi_handedness=[side])


def test_video_tracking_that_drops_a_hand_looks_again_at_the_same_frame_as_a_still(monkeypatch):
    # what MediaPipe's two modes find on five frames of a stream of unrelated photos: video mode loses
    # the hand on the frame after each find (its track starts from the last frame's hand)
    video_finds = iter([True, False, False, True, False])
    still_finds = iter([True, False])  # asked only where tracking dropped: frames 2 and 5
    made = []

    def open_hands(self, still):
        made.append(still)
        finds = still_finds if still else video_finds
        return type("Hands", (), {"process": lambda _, image: _result(next(finds)), "close": lambda _: None})()

    monkeypatch.setattr(HandTracker, "_open", open_hands)
    tracker = HandTracker(video=True)
    frame = np.zeros((48, 64, 3), np.uint8)
    found = [tracker.track(frame) is not None for _ in range(5)]
    assert found == [True, True, False, True, False]  # frame 3 follows a frame without a hand: no second look
    assert made == [False, True] and next(still_finds, None) is None  # one still detector, asked twice
    tracker.close()


class FakeRealSense:
    """pyrealsense2 as far as hmi.camera.RealSense uses it: a pipeline whose one device has `serial`,
    a colour stream with factory intrinsics, frames of a constant image (no camera on a test machine)."""

    serial = "123456789012"

    class stream:
        color, depth = "color", "depth"

    class format:
        rgb8, z16 = "rgb8", "z16"

    class config:
        made = []

        def __init__(self):
            self.device, self.streams = None, []
            self.made.append(self)

        def enable_device(self, serial):
            self.device = serial

        def enable_stream(self, *stream):
            self.streams.append(stream)

    class pipeline:
        def start(self, config):
            if config.device not in (None, FakeRealSense.serial):
                raise RuntimeError(f"No device connected with serial {config.device}")
            return FakeRealSense.Profile()

        def wait_for_frames(self, timeout_ms):
            return "frames"

        def stop(self):
            pass

    class align:
        def __init__(self, stream):
            pass

        def process(self, frames):
            image, depth = np.full((480, 640, 3), 7, np.uint8), np.full((480, 640), 1000, np.uint16)
            frame = lambda data: type("Frame", (), {"get_data": lambda self: data})()  # noqa: E731
            return type("Frames", (), {"get_color_frame": lambda self: frame(image),
                                       "get_depth_frame": lambda self: frame(depth)})()

    class Profile:
        def get_device(self):
            sensor = type("Sensor", (), {"get_depth_scale": lambda self: 0.001})()
            return type("Device", (), {"first_depth_sensor": lambda self: sensor})()

        def get_stream(self, stream):
            found = type("Intrinsics", (), {"fx": 615.2, "fy": 615.9, "ppx": 321.4, "ppy": 243.1, "width": 640,
                                            "height": 480, "coeffs": [0.01, -0.02, 0.0, 0.0, 0.003]})()
            video = type("Video", (), {"get_intrinsics": lambda self: found})()
            return type("Stream", (), {"as_video_stream_profile": lambda self: video})()


def test_a_realsense_is_opened_by_its_serial_and_gives_its_factory_intrinsics(monkeypatch):
    import sys

    from hmi.camera import RealSense, is_live

    monkeypatch.setitem(sys.modules, "pyrealsense2", FakeRealSense)
    camera = open_camera(f"realsense:{FakeRealSense.serial}", mirror=False)
    assert isinstance(camera, RealSense) and is_live(f"realsense:{FakeRealSense.serial}")
    assert camera.color_intrinsics() == (615.2, 615.9, 321.4, 243.1, 640, 480, (0.01, -0.02, 0.0, 0.0, 0.003))
    frame = camera.read()
    assert frame.size == (640, 480) and frame.depth[0, 0] == pytest.approx(1.0)
    with pytest.raises(CameraError, match="RealSense camera 000000000000"):
        open_camera("realsense:000000000000")


def test_the_real_rig_s_lever_camera_takes_a_realsense_s_own_intrinsics(monkeypatch, tmp_path):
    import json
    import sys

    from mimir.rig_vision import LeverCamera, load_setup
    from vision.lever_camera import model_camera_pose

    monkeypatch.setitem(sys.modules, "pyrealsense2", FakeRealSense)
    pose = tmp_path / "pose.json"
    pose.write_text(json.dumps({"camera_pose": model_camera_pose().tolist()}))
    camera = LeverCamera(load_setup(f"realsense:{FakeRealSense.serial}", None, pose), warn=lambda line: None)
    try:
        intrinsics = camera.estimator.intrinsics
        assert (intrinsics.fx, intrinsics.cy, intrinsics.distortion[4]) == (615.2, 243.1, 0.003)
        assert camera.read_lever() is None  # a grey frame shows no marker: no reading, nothing made up
    finally:
        camera.close()


def test_a_camera_with_a_calibration_is_asked_for_frames_of_its_size(monkeypatch, tmp_path):
    import sys

    from mimir.rig_vision import LeverCamera, LeverCameraSetup
    from vision.estimator import Intrinsics
    from vision.lever_camera import model_camera_pose

    monkeypatch.setitem(sys.modules, "pyrealsense2", FakeRealSense)
    wide = Intrinsics(900.0, 900.0, 639.5, 359.5, 1280, 720)
    camera = LeverCamera(LeverCameraSetup("realsense", wide, model_camera_pose()), warn=lambda line: None)
    camera.close()
    assert FakeRealSense.config.made[-1].streams[0][1:3] == (1280, 720)
