"""The operator camera's model and its sources, all behind one interface: `read() -> Frame`.

Sources: a webcam (OpenCV), a RealSense D435 with depth aligned to colour (pyrealsense2, the
`realsense` extra), a video file, or a folder of images. Each frame is RGB, optionally mirrored
(so the operator sees themself as in a mirror), with its capture time on the loop's clock.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from models import scene
from models.errors import DeviceFault

# focal length of the operator camera (a D435's colour stream) as a share of the image width
OPERATOR_FOCAL_SHARE = scene.D435_FOCAL / scene.D435_SIZE[0]
OPERATOR_IMAGE = (640, 480)  # px the operator camera delivers
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")


class CameraError(DeviceFault):
    """A camera that is missing or stopped delivering; the message names the device and the fix."""


@dataclass(frozen=True)
class Frame:
    rgb: np.ndarray  # (height, width, 3) uint8
    timestamp: float  # s, when it was captured
    depth: np.ndarray | None = None  # (height, width) m, aligned to rgb, when the camera has depth

    @property
    def size(self) -> tuple[int, int]:
        return self.rgb.shape[1], self.rgb.shape[0]


class _OpenCvSource:
    def __init__(self, device, describe: str, mirror: bool, clock: Callable[[], float],
                 size: tuple[int, int] | None = None):
        """`size`: the frames (width, height) a camera is asked for (a recording is as it was made)."""
        import cv2

        self._cv2, self.describe, self.mirror, self.clock = cv2, describe, mirror, clock
        self._capture = cv2.VideoCapture(device)
        if not self._capture.isOpened():
            raise CameraError(f"cannot open {describe}; check that it exists and is not in use "
                              f"(give another with --camera)")
        if size is not None:
            self._capture.set(cv2.CAP_PROP_FRAME_WIDTH, size[0])
            self._capture.set(cv2.CAP_PROP_FRAME_HEIGHT, size[1])

    def read(self) -> Frame:
        ok, bgr = self._capture.read()
        if not ok or bgr is None:
            raise CameraError(f"{self.describe} delivered no frame (unplugged, or the end of the file)")
        rgb = self._cv2.cvtColor(bgr, self._cv2.COLOR_BGR2RGB)
        return Frame(rgb[:, ::-1].copy() if self.mirror else rgb, self.clock())

    def close(self) -> None:
        self._capture.release()


def image_files(folder: Path) -> list[Path]:
    """The images (IMAGE_SUFFIXES) of a folder, in name order."""
    return sorted(p for p in Path(folder).glob("*") if p.suffix.lower() in IMAGE_SUFFIXES)


class ImageFolder:
    """The images of a folder in name order, one per read; the end of the folder is an error."""

    def __init__(self, folder: Path, mirror: bool = False, clock: Callable[[], float] = time.monotonic):
        import cv2

        self._cv2, self.mirror, self.clock = cv2, mirror, clock
        folder = Path(folder)
        self._paths = image_files(folder)
        if not self._paths:
            raise CameraError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {folder}; give a folder of images")
        self._next = 0

    def read(self) -> Frame:
        if self._next >= len(self._paths):
            raise CameraError(f"the image folder {self._paths[0].parent} has no more images")
        path = self._paths[self._next]
        self._next += 1
        bgr = self._cv2.imread(str(path))
        if bgr is None:
            raise CameraError(f"{path} is not an image OpenCV can read")
        rgb = self._cv2.cvtColor(bgr, self._cv2.COLOR_BGR2RGB)
        return Frame(rgb[:, ::-1].copy() if self.mirror else rgb, self.clock())

    def close(self) -> None:
        pass


class RealSense:
    """A D435's colour stream with depth aligned to it (pyrealsense2); the one with `serial` when given."""

    def __init__(self, width: int = OPERATOR_IMAGE[0], height: int = OPERATOR_IMAGE[1], fps: int = 30, mirror: bool = False,
                 clock: Callable[[], float] = time.monotonic, serial: str | None = None):
        try:
            import pyrealsense2 as rs
        except ImportError:
            raise CameraError("the RealSense source needs pyrealsense2: pip install 'mimir[realsense]'") from None
        self._rs, self.mirror, self.clock = rs, mirror, clock
        self._pipeline = rs.pipeline()
        config = rs.config()
        if serial:
            config.enable_device(serial)
        config.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        config.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
        try:
            profile = self._pipeline.start(config)
        except RuntimeError as error:
            raise CameraError(f"cannot start the RealSense camera{' ' + serial if serial else ''} ({error}); is it "
                              f"plugged into USB 3{', and is that its serial number' if serial else ''}?") from None
        self._profile = profile
        self._scale = profile.get_device().first_depth_sensor().get_depth_scale()
        self._align = rs.align(rs.stream.color)

    def read(self) -> Frame:
        try:
            frames = self._align.process(self._pipeline.wait_for_frames(1000))
        except RuntimeError as error:
            raise CameraError(f"the RealSense camera stopped delivering frames ({error})") from None
        rgb = np.asanyarray(frames.get_color_frame().get_data()).copy()
        depth = np.asanyarray(frames.get_depth_frame().get_data()).astype(float) * self._scale
        if self.mirror:
            rgb, depth = rgb[:, ::-1].copy(), depth[:, ::-1].copy()
        return Frame(rgb, self.clock(), depth)

    def color_intrinsics(self) -> tuple:
        """(fx, fy, cx, cy, width, height, distortion) of the colour stream, as the camera was calibrated
        at the factory (OpenCV's distortion order: the D435's colour stream uses Brown-Conrady)."""
        found = self._profile.get_stream(self._rs.stream.color).as_video_stream_profile().get_intrinsics()
        return found.fx, found.fy, found.ppx, found.ppy, found.width, found.height, tuple(found.coeffs)

    def close(self) -> None:
        self._pipeline.stop()


def is_realsense(spec: str) -> bool:
    """A RealSense camera's name: "realsense" (the first one) or "realsense:SERIAL"."""
    return spec == "realsense" or spec.startswith("realsense:")


def is_live(spec: str) -> bool:
    """A camera that films now (a webcam, a RealSense), not a recording (a video file, an image folder)."""
    return is_realsense(spec) or spec.isdigit() or spec.startswith("/dev/video")


def open_camera(spec: str, mirror: bool = True, clock: Callable[[], float] = time.monotonic,
                size: tuple[int, int] | None = None):
    """A source from its name: a webcam index ("0") or device (/dev/video2), "realsense" (the first
    one) or "realsense:SERIAL", a video file or an image folder; a camera asked for frames of `size`
    (None: a webcam's own, a RealSense's OPERATOR_IMAGE)."""
    if is_realsense(spec):
        return RealSense(*(size or OPERATOR_IMAGE), mirror=mirror, clock=clock, serial=spec.partition(":")[2] or None)
    if spec.isdigit():
        return _OpenCvSource(int(spec), f"webcam {spec}", mirror, clock, size)
    if spec.startswith("/dev/video"):
        return _OpenCvSource(spec, f"camera {spec}", mirror, clock, size)
    path = Path(spec)
    if path.is_dir():
        return ImageFolder(path, mirror, clock)
    if path.is_file():
        return _OpenCvSource(str(path), f"video file {path}", mirror, clock)
    raise CameraError(f"no camera {spec!r}: give a webcam index (0) or device (/dev/video0), 'realsense' or "
                      f"'realsense:SERIAL', a video file or an image folder")
