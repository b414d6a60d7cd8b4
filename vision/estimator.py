"""The lever's pose from the end-effector camera: ArUco markers, PnP, and the arm's kinematics
(thesis §3.6.2, eqs. 3.6-3.12).

H_W^O = H_W^EF(q) . H_EF^C . H_C^O: the end effector's pose from models.omx, the camera mount
from the rig model (or a hand-eye calibration), the markers' pose from solvePnP on every detected
corner. The lever angle comes from the slopes of the markers' left and right corner columns in the
world (eq. 3.11), the hinge position from its place in the marker frame (eq. 3.12), both read from
models/rig.xml rather than measured with a ruler.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from models import ArmState, LeverReading, LeverSource, markers, omx, scene
from models.errors import InvalidValue

MAX_REPROJECTION_PX = 2.5  # a pose whose corners reproject worse than this (mean, px) is refused
OUTLIER_PX, OUTLIER_SHARE = 2.0, 4.0  # a corner off by more than both (px, x the median) is dropped


@dataclass(frozen=True)
class Intrinsics:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def pinhole(cls, vertical_fov: float, width: int, height: int) -> "Intrinsics":
        """Square pixels, principal point at the image's centre: MuJoCo's camera model. OpenCV puts
        pixel centres at whole numbers, so the centre of a W-pixel row is at (W - 1) / 2."""
        f = 0.5 * height / math.tan(0.5 * vertical_fov)
        return cls(f, f, 0.5 * (width - 1), 0.5 * (height - 1), width, height)

    @classmethod
    def d435(cls, width: int = 1920, height: int = 1080) -> "Intrinsics":
        """The original rig's D435 colour intrinsics (FACTS §4, at 1920x1080), scaled."""
        sx, sy = width / scene.D435_SIZE[0], height / scene.D435_SIZE[1]
        f, (cx, cy) = scene.D435_FOCAL, scene.D435_CENTRE
        return cls(f * sx, f * sy, cx * sx, cy * sy, width, height)

    @classmethod
    def simulated(cls, width: int = 640, height: int = 480, camera: str = scene.EE_CAMERA) -> "Intrinsics":
        """A simulated camera's (the end effector's unless named), from its fovy in models/rig.xml."""
        fovy = float(scene._tree().find(f".//camera[@name='{camera}']").get("fovy"))
        return cls.pinhole(math.radians(fovy), width, height)


def grayscale(image: np.ndarray) -> np.ndarray:
    """An RGB image as the grey one marker and chessboard detection work on (a grey one as it is)."""
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


def transform(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """A 4x4 homogeneous transform."""
    frame = np.eye(4)
    frame[:3, :3], frame[:3, 3] = rotation, translation
    return frame


def rotation_between(a: np.ndarray, b: np.ndarray) -> float:
    """The angle (rad) of the rotation taking frame `a` to frame `b` (4x4 or 3x3)."""
    return math.acos(float(np.clip((np.trace(a[:3, :3].T @ b[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)))


def model_mount() -> np.ndarray:
    """H_EF^C from the rig model: the OpenCV camera frame (x right, y down, z forward) in the tool
    frame. MuJoCo's camera looks along -Z with Y up: OpenCV's turned half a turn about X."""
    _, camera_pos, camera_axes = scene.frame_of("camera", scene.EE_CAMERA)
    _, tool_pos, _ = scene.frame_of("site", scene.TOOL_SITE)
    return transform(camera_axes @ np.diag([1.0, -1.0, -1.0]), camera_pos - tool_pos)


def marker_layout() -> dict[int, np.ndarray]:
    """Each marker's four corners in the marker (object) frame, in ArUco's order (top-left,
    top-right, bottom-right, bottom-left as seen from the arm), from the marker geoms."""
    _, origin, axes = scene.frame_of("site", "marker_frame")
    layout = {}
    for marker_id in markers.MARKER_IDS:
        _, centre, _ = scene.frame_of("geom", f"aruco_{marker_id}")
        half = scene.geom_half_size(f"aruco_{marker_id}")[1]
        centre = axes.T @ (centre - origin)  # in the object frame; its face is at x = 0
        y, z = centre[1], centre[2]
        layout[marker_id] = np.array([[0.0, y - half, z + half], [0.0, y + half, z + half],
                                      [0.0, y + half, z - half], [0.0, y - half, z - half]])
    return layout


def hinge_in_marker_frame() -> np.ndarray:
    """The lever's hinge (the lever_base body's origin) in the marker frame (eq. 3.12's X_lever^O)."""
    _, origin, axes = scene.frame_of("site", "marker_frame")
    return axes.T @ (np.zeros(3) - origin)


def column_angle(points_left: np.ndarray, points_right: np.ndarray) -> float:
    """Eq. 3.11: the lever angle from the slopes of the left and right corner columns (world
    points, bottom to top). The hinge turns about -Y, so a handle leaning toward the arm (-X) has
    a positive angle."""
    angles = []
    for column in (points_left, points_right):
        steps = np.diff(column, axis=0).sum(axis=0)
        angles.append(math.atan2(-steps[0], steps[2]))
    return 0.5 * (angles[0] + angles[1])


@dataclass
class Detection:
    ids: list[int]
    reprojection_px: float
    camera_to_object: np.ndarray  # H_C^O


@dataclass
class LeverEstimator:
    intrinsics: Intrinsics = field(default_factory=Intrinsics.simulated)
    mount: np.ndarray = field(default_factory=model_mount)  # H_EF^C
    max_reprojection_px: float = MAX_REPROJECTION_PX
    last: LeverReading | None = None
    last_detection: Detection | None = None
    rejected: int = 0

    @classmethod
    def from_calibration(cls, path) -> "LeverEstimator":
        """With the intrinsics and mount `mimir vision calibrate` wrote."""
        from vision.calibration import load

        intrinsics, mount = load(path)
        return cls(intrinsics=intrinsics, mount=mount)

    def __post_init__(self) -> None:
        parameters = cv2.aruco.DetectorParameters()
        parameters.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        parameters.cornerRefinementWinSize = 2  # the markers sit 1.5 mm apart: a wider window finds the neighbour's corner
        self._detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(markers.DICTIONARY), parameters)
        self._layout = marker_layout()
        self._hinge = hinge_in_marker_frame()

    def find_markers(self, image: np.ndarray) -> list[tuple[int, np.ndarray]]:
        """The lever's markers in an image: (id, its four corners in px, ArUco's order)."""
        corners, ids, _ = self._detector.detectMarkers(grayscale(image))
        if ids is None:
            return []
        return [(int(i), c.reshape(4, 2)) for i, c in zip(ids.ravel(), corners) if int(i) in self._layout]

    def detect(self, image: np.ndarray) -> Detection | None:
        """The markers' pose in the camera frame, or None (nothing seen, or a pose that does not fit)."""
        if image.shape[:2] != (self.intrinsics.height, self.intrinsics.width):
            raise InvalidValue(f"image is {image.shape[1]}x{image.shape[0]}, the intrinsics are for "
                             f"{self.intrinsics.width}x{self.intrinsics.height}; calibrate for this resolution")
        found = self.find_markers(image)
        if not found:
            return None
        objects = np.concatenate([self._layout[i] for i, _ in found])
        pixels = np.concatenate([c for _, c in found]).astype(np.float64)
        solved = self._solve(objects, pixels)
        if solved is None:
            return None
        residuals, pose = solved
        outliers = residuals > max(OUTLIER_SHARE * float(np.median(residuals)), OUTLIER_PX)
        if outliers.any() and (~outliers).sum() >= 4:  # a corner something covers: solve without it
            solved = self._solve(objects[~outliers], pixels[~outliers])
            if solved is None:
                return None
            residuals, pose = solved
        return Detection([i for i, _ in found], float(residuals.mean()), pose)

    def _solve(self, objects: np.ndarray, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """(per-corner reprojection error in px, H_C^O) from planar PnP refined by Levenberg-Marquardt."""
        matrix, distortion = self.intrinsics.matrix(), np.array(self.intrinsics.distortion)
        ok, rvec, tvec = cv2.solvePnP(objects, pixels, matrix, distortion, flags=cv2.SOLVEPNP_IPPE)
        if not ok:
            return None
        rvec, tvec = cv2.solvePnPRefineLM(objects, pixels, matrix, distortion, rvec, tvec)
        projected, _ = cv2.projectPoints(objects, rvec, tvec, matrix, distortion)
        residuals = np.linalg.norm(projected.reshape(-1, 2) - pixels, axis=1)
        return residuals, transform(cv2.Rodrigues(rvec)[0], tvec.ravel())

    def world_to_object(self, detection: Detection, q: np.ndarray) -> np.ndarray:
        """H_W^O = H_W^EF(q) . H_EF^C . H_C^O (eqs. 3.6-3.10)."""
        return omx.forward_kinematics(q) @ self.mount @ detection.camera_to_object

    def estimate(self, image: np.ndarray, arm_state: ArmState) -> LeverReading | None:
        """The lever as this frame shows it; when it shows nothing usable, the last estimate with
        its own (older) timestamp, so consumers see its age and can refuse it; None before any."""
        detection = self.detect(image)
        if detection is None:
            return self.last
        if detection.reprojection_px > self.max_reprojection_px:
            self.rejected += 1
            return self.last
        pose = self.world_to_object(detection, arm_state.q)
        to_world = lambda points: (pose[:3, :3] @ points.T).T + pose[:3, 3]  # noqa: E731
        corners = np.concatenate([self._layout[i] for i in sorted(detection.ids, key=lambda i: self._layout[i][3, 2])])
        left = to_world(corners[np.isclose(corners[:, 1], corners[:, 1].min())])
        right = to_world(corners[np.isclose(corners[:, 1], corners[:, 1].max())])
        left, right = left[np.argsort(left[:, 2])], right[np.argsort(right[:, 2])]
        angle = column_angle(left, right)
        self.last = LeverReading(angle, to_world(self._hinge[None])[0], LeverSource.VISION, arm_state.timestamp)
        self.last_detection = detection
        return self.last
