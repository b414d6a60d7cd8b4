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
