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
