"""The lever from the fixed lever camera (eye-to-hand).

The camera stands beside the lever and looks along the hinge axis at marker 5, a dial on the hinge
axle beyond the lever's housing, so the handle turns the marker in the image plane, no part of the
arm facing the lever comes between them, and no angle turns it away. Each detected
corner is cast onto the marker's plane (a plane of constant y in the world: the hinge axis is
world Y and the rig keeps the lever at y = 0), and a rotation about the hinge plus a shift in
that plane is fitted to the marker's corners as the model places them: the angle and the hinge
position in closed form, with the fit's residual as the check.

The camera's pose in the world comes from the model (`model_camera_pose`) or from
`calibrate_camera_pose`: views of the marker at angles the potentiometer reads, with the lever at
a known place on its rail, and of marker 6, a fixture on the lever base nearer the camera.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from models import LeverReading, LeverSource, markers, scene
from models.errors import InvalidValue
from vision.estimator import Intrinsics, grayscale, transform

MAX_FIT_MM = 2.0  # rms distance (mm, in the marker's plane) of the corners from the fitted marker: more is refused
MIN_CALIBRATION_VIEWS = 3
# px that OpenCV's AprilTag corner refinement puts corners right and down of where its other methods do (it
# counts pixel centres at +0.5): on rendered frames 0.42 px in x and in y, sub-pixel corners 0.00
APRILTAG_PIXEL_OFFSET = 0.5
# px searched about the box of marker 5's last corners before the whole frame: between frames at the
# 20 Hz control rate a corner 28 mm from the hinge moves 2-6 px, at the lever's fastest 8, and the
# marker's white border (6 mm, 8 px at 0.43 m) must be in the window for the marker to be found
TRACK_MARGIN_PX = 24
COARSE_SCALE = 0.5  # a frame with no marker to follow is searched at this scale first, then near what it shows


def model_camera_pose() -> np.ndarray:
    """H_W^C of the lever camera from the rig model, in OpenCV's camera frame (x right, y down, z forward)."""
    _, position, axes = scene.frame_of("camera", scene.LEVER_CAMERA)
    return transform(axes @ np.diag([1.0, -1.0, -1.0]), position)


def hinge_marker_corners() -> np.ndarray:
    """Marker 5's corners in the handle's frame (origin on the hinge; the lever upright), in ArUco's
    order as the lever camera sees them: top-left, top-right, bottom-right, bottom-left."""
    return _marker_corners(scene.HINGE_MARKER_GEOM, markers.HINGE_MARKER_SIZE)


def calibration_marker_corners(lever_x: float) -> np.ndarray:
    """Marker 6's corners in the world with the lever base at `lever_x` on its rail (ArUco's order)."""
    base = scene.lever_base_position()
    base[0] = lever_x
    return _marker_corners(scene.CALIBRATION_MARKER_GEOM, markers.CALIBRATION_MARKER_SIZE) + base


def _marker_corners(geom: str, size: float) -> np.ndarray:
    """A marker's corners in its body's frame; the marker geom's -X face is the marker, facing the camera."""
    _, centre, axes = scene.frame_of("geom", geom)
    depth = scene.geom_half_size(geom)[0]
    half = size / 2
    local = np.array([[-depth, half, half], [-depth, -half, half], [-depth, -half, -half], [-depth, half, -half]])
    return local @ axes.T + centre


def handle_rotation(angle: float) -> np.ndarray:
    """World-from-handle rotation: the hinge turns about -Y, so a positive angle leans the handle to -X."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])


def marker_corners_in_world(angle: float, hinge: np.ndarray) -> np.ndarray:
    return hinge_marker_corners() @ handle_rotation(angle).T + hinge


def _pixels_to_plane(pixels: np.ndarray, intrinsics: Intrinsics, camera_pose: np.ndarray, plane_y: float) -> np.ndarray:
    """Where each pixel's ray meets the world plane y = plane_y."""
    normalised = cv2.undistortPoints(pixels.reshape(-1, 1, 2).astype(np.float64), intrinsics.matrix(),
                                     np.array(intrinsics.distortion)).reshape(-1, 2)
    rays = np.column_stack([normalised, np.ones(len(normalised))]) @ camera_pose[:3, :3].T
    origin = camera_pose[:3, 3]
    if np.any(np.abs(rays[:, 1]) < 1e-9):
        return np.full((len(pixels), 3), np.nan)
    return origin + ((plane_y - origin[1]) / rays[:, 1])[:, None] * rays


def fit_turn(model_xz: np.ndarray, seen_xz: np.ndarray) -> tuple[float, np.ndarray, float]:
    """(angle, shift, rms residual) of the rotation about Y (as the hinge turns) and shift in the
    X-Z plane that best carry the model's corners onto the seen ones (least squares, closed form)."""
    model_mean, seen_mean = model_xz.mean(axis=0), seen_xz.mean(axis=0)
    m, o = model_xz - model_mean, seen_xz - seen_mean
    angle = math.atan2(float(np.sum(m[:, 0] * o[:, 1] - m[:, 1] * o[:, 0])), float(np.sum(m * o)))
    c, s = math.cos(angle), math.sin(angle)
    turn = np.array([[c, -s], [s, c]])
    shift = seen_mean - turn @ model_mean
    residual = float(np.sqrt(np.mean(np.sum((model_xz @ turn.T + shift - seen_xz) ** 2, axis=1))))
    return angle, shift, residual


@dataclass
class LeverCameraEstimator:
    intrinsics: Intrinsics = field(default_factory=lambda: Intrinsics.simulated(camera=scene.LEVER_CAMERA))
    camera_pose: np.ndarray = field(default_factory=model_camera_pose)  # H_W^C
    hinge_y: float = float(scene.lever_base_position()[1])  # m: the rail keeps the hinge in this plane
    max_fit_mm: float = MAX_FIT_MM
    last: LeverReading | None = None
    last_fit_mm: float = math.nan
    rejected: int = 0
    cold_searches: int = 0  # frames the marker was not found near where it was last: searched from cold
    _followed: np.ndarray | None = field(default=None, repr=False)  # marker 5's last corners (px, full frame)

    def __post_init__(self) -> None:
        parameters = cv2.aruco.DetectorParameters()
        # AprilTag's edge fit: on rendered frames 0.02 deg median against 0.20 for sub-pixel corners (2026-12-16)
        parameters.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_APRILTAG
        self._detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(markers.DICTIONARY), parameters)
        self._corners = hinge_marker_corners()
        self._plane_offset = float(self._corners[0, 1])  # the marker's face, off the hinge along Y

    def find_marker(self, image: np.ndarray, offset: tuple[int, int] = (0, 0)) -> np.ndarray | None:
        """Marker 5's corners (px in the full frame) in `image`, a window of the frame whose top-left
        pixel is at `offset`; None when it is not seen."""
        return self.find_markers(image, offset).get(markers.HINGE_MARKER_ID)

    def follow_marker(self, image: np.ndarray, offset: tuple[int, int] = (0, 0)) -> np.ndarray | None:
        """Marker 5's corners as `find_marker` gives them, found near where they were last (a small
        window, a fraction of a full frame's work), else in the frame at COARSE_SCALE and then near
        what that shows, else in the whole frame."""
        gray = grayscale(image)
        found = None if self._followed is None else self._find_near(gray, offset, self._followed)
        if found is None:
            self.cold_searches += 1
            found = self._find_coarse_first(gray, offset)
        self._followed = found
        return found

    def forget_marker(self) -> None:
        """Look for marker 5 in the whole of the next frame (the camera or the lever moved)."""
        self._followed = None

    def _find_near(self, gray: np.ndarray, offset: tuple[int, int], corners: np.ndarray) -> np.ndarray | None:
        low = np.floor(corners.min(axis=0) - offset - TRACK_MARGIN_PX).astype(int).clip(0)
        high = np.ceil(corners.max(axis=0) - offset + TRACK_MARGIN_PX).astype(int).clip(None, gray.shape[::-1])
        if np.any(high - low < 2 * TRACK_MARGIN_PX):  # the marker left the image
            return None
        return self.find_marker(gray[low[1]:high[1], low[0]:high[0]], (offset[0] + low[0], offset[1] + low[1]))

    def _find_coarse_first(self, gray: np.ndarray, offset: tuple[int, int]) -> np.ndarray | None:
        small = cv2.resize(gray, None, fx=COARSE_SCALE, fy=COARSE_SCALE, interpolation=cv2.INTER_AREA)
        rough = self.find_marker(small)
        found = None if rough is None else self._find_near(gray, offset, (rough + 0.5) / COARSE_SCALE + offset)
        return found if found is not None else self.find_marker(gray, offset)

    def find_markers(self, image: np.ndarray, offset: tuple[int, int] = (0, 0)) -> dict[int, np.ndarray]:
        """Every marker's corners (px in the full frame) in `image`, by id."""
        corners, ids, _ = self._detector.detectMarkers(grayscale(image))
        shift = np.asarray(offset, dtype=float) - APRILTAG_PIXEL_OFFSET
        return {} if ids is None else {int(found): quad.reshape(4, 2).astype(np.float64) + shift
                                       for found, quad in zip(ids.ravel(), corners)}

    def reading_from_corners(self, pixels: np.ndarray, timestamp: float) -> LeverReading | None:
        """The lever from the marker's corners, or None when they do not fit the marker (refused)."""
        plane_y = self.hinge_y + self._plane_offset
        seen = _pixels_to_plane(pixels, self.intrinsics, self.camera_pose, plane_y)
        if not np.all(np.isfinite(seen)):
            return None
        angle, shift, residual = fit_turn(self._corners[:, [0, 2]], seen[:, [0, 2]])
        self.last_fit_mm = residual * 1e3
        if self.last_fit_mm > self.max_fit_mm:
            self.rejected += 1
            return None
        hinge = np.array([shift[0], self.hinge_y, shift[1]])
        return LeverReading(angle, hinge, LeverSource.VISION, timestamp)

    def estimate(self, image: np.ndarray, timestamp: float, offset: tuple[int, int] = (0, 0)) -> LeverReading | None:
        """The lever as this frame (or window of it) shows it, the marker followed from the last frame
        (follow_marker); when it shows nothing usable, the last estimate with its own (older)
        timestamp; None before any."""
        pixels = self.follow_marker(image, offset)
        reading = None if pixels is None else self.reading_from_corners(pixels, timestamp)
        if reading is not None:
            self.last = reading
        return self.last


@dataclass(frozen=True)
class CalibrationView:
    angle: float  # rad, as the potentiometer read it
    pixels: np.ndarray  # (4, 2) marker 5's corners, ArUco's order
    fixed_pixels: np.ndarray | None = None  # (4, 2) marker 6's, when it is seen


def calibrate_camera_pose(views: list[CalibrationView], intrinsics: Intrinsics, hinge: np.ndarray,
                          guess: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """(H_W^C, rms reprojection px) of the lever camera from views of marker 5 at known angles with
    the hinge at `hinge` (the lever at a known place on its rail), and of marker 6 on the lever base
    where seen: every view's corners placed in the world by the model, one PnP over them all, refined
    by Levenberg-Marquardt. Marker 5 turns in one plane, which leaves the camera's distance resting on
    the marker's scale in the image; marker 6, 133 mm nearer the camera, adds a second depth."""
    angles = {round(v.angle, 3) for v in views}
    if len(views) < MIN_CALIBRATION_VIEWS or len(angles) < MIN_CALIBRATION_VIEWS:
        raise InvalidValue(f"the lever camera's pose needs views at {MIN_CALIBRATION_VIEWS} or more lever angles, "
                           f"got {len(views)} views at {len(angles)} angles: turn the lever between views")
    hinge = np.asarray(hinge, dtype=float)
    fixed = calibration_marker_corners(float(hinge[0]))
    world = np.concatenate([marker_corners_in_world(v.angle, hinge) for v in views]
                           + [fixed for v in views if v.fixed_pixels is not None])
    pixels = np.concatenate([v.pixels for v in views]
                            + [v.fixed_pixels for v in views if v.fixed_pixels is not None]).astype(np.float64)
    matrix, distortion = intrinsics.matrix(), np.array(intrinsics.distortion)
    start = np.linalg.inv(guess if guess is not None else model_camera_pose())  # H_C^W
    rvec, tvec = cv2.Rodrigues(start[:3, :3])[0], start[:3, 3].reshape(3, 1).copy()
    ok, rvec, tvec = cv2.solvePnP(world, pixels, matrix, distortion, rvec, tvec, useExtrinsicGuess=True,
                                  flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise InvalidValue("the lever camera's pose did not solve from these views: check the marker is marker 5 "
                           "and the angles are the potentiometer's")
    rvec, tvec = cv2.solvePnPRefineLM(world, pixels, matrix, distortion, rvec, tvec)
    projected, _ = cv2.projectPoints(world, rvec, tvec, matrix, distortion)
    rms = float(np.sqrt(np.mean(np.sum((projected.reshape(-1, 2) - pixels) ** 2, axis=1))))
    return np.linalg.inv(transform(cv2.Rodrigues(rvec)[0], tvec.ravel())), rms


def calibration_view(estimator: LeverCameraEstimator, image: np.ndarray, angle: float) -> CalibrationView | None:
    """The view an image gives at a potentiometer angle: marker 5's corners and marker 6's where seen
    (None without marker 5)."""
    found = estimator.find_markers(image)
    if markers.HINGE_MARKER_ID not in found:
        return None
    return CalibrationView(angle, found[markers.HINGE_MARKER_ID], found.get(markers.CALIBRATION_MARKER_ID))


def load_views(folder) -> list[CalibrationView]:
    """The views in a folder of lever camera images with `angles.json` ({"image name": angle in rad,
    as the potentiometer read it}); images in which marker 5 is not found are skipped."""
    from pathlib import Path

    from vision.calibration import read_folder_table

    folder = Path(folder)
    angles_file = folder / "angles.json"
    angles = read_folder_table(folder, "angles.json", '{"image name": lever angle in rad}')
    if not isinstance(angles, dict) or not all(isinstance(a, (int, float)) and not isinstance(a, bool)
                                                and math.isfinite(a) for a in angles.values()):
        raise InvalidValue(f"{angles_file} must map each image's name to the lever angle in radians")
    estimator, views = LeverCameraEstimator(), []
    for name, angle in sorted(angles.items()):
        image = cv2.imread(str(folder / name))
        if image is None:
            raise InvalidValue(f"{folder / name} (named in angles.json) is not an image OpenCV can read")
        view = calibration_view(estimator, cv2.cvtColor(image, cv2.COLOR_BGR2RGB), float(angle))
        if view is not None:
            views.append(view)
    return views
