"""The lever camera on the real rig: a camera (one of hmi.camera's sources) read, and each frame
searched for marker 5 (vision.lever_camera, following the marker from frame to frame), in a thread
of its own; the control tick takes the newest reading at once and never waits for a frame. A
reading carries its frame's capture time, so one the thread has not renewed in time reads as stale
to the loop, which pauses the agent (hmi.loop), as it does for a silent potentiometer.

The camera's intrinsics come from a calibration file (`mimir vision calibrate --chessboard`), or a
RealSense's own; its pose in the world from `mimir vision locate-lever-camera --views`: the
model's pose is only the simulated rig's.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from hmi.camera import Frame, is_live, is_realsense, open_camera
from hmi.latest import LatestFrame
from models import LeverReading, task
from models.errors import DeviceFault, InvalidValue
from vision import calibration
from vision.estimator import Intrinsics
from vision.lever_camera import LeverCameraEstimator

POSE_FILE_LIMIT = 64 * 1024  # bytes: a pose file is a few hundred


@dataclass(frozen=True)
class LeverCameraSetup:
    """Which camera films the lever, and what it takes to read it: its intrinsics (None: the device's
    own, a RealSense's) and its pose in the world, H_W^C."""

    device: str
    intrinsics: Intrinsics | None
    camera_pose: np.ndarray


def load_setup(device: str, calibration_file: Path | None, pose_file: Path | None) -> LeverCameraSetup:
    """The setup from the session's options, every file checked before any device is opened."""
    if pose_file is None:
        raise InvalidValue("the lever camera's pose on this rig is needed: run `mimir vision locate-lever-camera "
                           "--views DIR` and give its file with --lever-camera-pose")
    intrinsics = None
    if calibration_file is not None:
        intrinsics = read_intrinsics(calibration_file)
    elif not is_realsense(device):
        raise InvalidValue(f"the lever camera {device!r} needs its intrinsics: run `mimir vision calibrate "
                           f"--chessboard DIR` and give its file with --lever-camera-calibration (a RealSense "
                           f"gives its own)")
    return LeverCameraSetup(device, intrinsics, read_camera_pose(pose_file))


def read_intrinsics(path: Path) -> Intrinsics:
    try:
        return calibration.load(path)[0]
    except FileNotFoundError:
        raise InvalidValue(f"no calibration file {path}; give the file `mimir vision calibrate` wrote") from None
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise InvalidValue(f"{path} is not a camera calibration `mimir vision calibrate` wrote ({error})") from None


def read_camera_pose(path: Path) -> np.ndarray:
    """H_W^C from the file `mimir vision locate-lever-camera` writes, checked to be a rigid transform."""
    path = Path(path)
    try:
        if path.stat().st_size > POSE_FILE_LIMIT:
            raise InvalidValue(f"{path} is {path.stat().st_size} bytes, not a lever camera pose file")
        pose = np.array(json.loads(path.read_text())["camera_pose"], dtype=float)
    except FileNotFoundError:
        raise InvalidValue(f"no lever camera pose file {path}; give the file locate-lever-camera wrote") from None
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise InvalidValue(f"{path} is not a lever camera pose file ({error})") from None
    rotation = pose[:3, :3] if pose.shape == (4, 4) else None
    if rotation is None or not np.isfinite(pose).all() or not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6) \
            or not np.allclose(pose[3], [0.0, 0.0, 0.0, 1.0]) or np.linalg.det(rotation) < 0:
        raise InvalidValue(f"{path}'s camera_pose is not a 4x4 rigid transform; locate the camera again")
    return pose


class LeverCamera:
    """The lever camera of the real rig, off the control tick: `read_lever()` gives the newest
    reading at once (None before any); a camera that fails is told to `warn` once and its last
    reading left to age."""

    def __init__(self, setup: LeverCameraSetup, clock: Callable[[], float] = time.monotonic,
                 warn: Callable[[str], None] = print, period: float = task.CONTROL_PERIOD):
        size = None if setup.intrinsics is None else (setup.intrinsics.width, setup.intrinsics.height)
        self._source = open_camera(setup.device, mirror=False, clock=clock, size=size)
        try:
            intrinsics = setup.intrinsics or Intrinsics(*self._source.color_intrinsics())
            self.estimator = LeverCameraEstimator(intrinsics=intrinsics, camera_pose=setup.camera_pose)
        except BaseException:
            self._source.close()
            raise
        self._live, self._period, self._warn = is_live(setup.device), period, warn
        self._said_failure = False
        self._latest = LatestFrame(self._read)

    def _read(self) -> tuple[LeverReading | None]:
        began = time.monotonic()
        frame = self._source.read()
        reading = self.estimator.estimate(self._checked(frame).rgb, frame.timestamp)
        if not self._live:  # a recording plays at the control rate, a frame a period
            time.sleep(max(self._period - (time.monotonic() - began), 0.0))
        return (reading,)

    def _checked(self, frame: Frame) -> Frame:
        expected = (self.estimator.intrinsics.width, self.estimator.intrinsics.height)
        if frame.size != expected:
            raise DeviceFault(f"the lever camera delivers {frame.size[0]}x{frame.size[1]} frames, its calibration is "
                              f"for {expected[0]}x{expected[1]}: set the camera to that size or calibrate it at this one")
        return frame

    def read_lever(self) -> LeverReading | None:
        try:
            (reading,) = self._latest()
        except DeviceFault as error:
            if not self._said_failure:
                self._said_failure = True
                self._warn(f"the lever camera stopped: {error}; the agent pauses until the lever is seen")
            return self.estimator.last
        return reading

    def close(self) -> None:
        try:
            self._latest.close()
        finally:
            self._source.close()
