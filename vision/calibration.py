"""Calibration for the real rig: the camera's intrinsics (Zhang's method, cv2.calibrateCamera) and
the camera-to-end-effector mount (hand-eye, cv2.calibrateHandEye), both from views of the lever's
own marker board taken from several arm poses, so no extra target is needed. The thesis measured
the mount with a ruler and blamed its ~5 cm position errors on that.

A set of views is a folder of images with a `poses.json` beside them: {"image name": [q1, q2, q3, q4]}
(joint angles in radians when the image was taken; the lever must not move between views).

A camera that is not on the arm (the lever camera) is calibrated alone, from views of a printed
chessboard (`calibrate_chessboard`).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from models import omx
from models.errors import InvalidValue
from vision.estimator import Intrinsics, LeverEstimator, grayscale, marker_layout, transform


@dataclass(frozen=True)
class View:
    q: np.ndarray  # joint angles when the image was taken
    objects: np.ndarray  # (n, 3) marker corners in the marker frame
    pixels: np.ndarray  # (n, 2) where they were seen


def views_from_images(images: list[np.ndarray], joints: list[np.ndarray], estimator: LeverEstimator) -> list[View]:
    """The marker corners seen in each image (views with fewer than two markers are skipped)."""
    layout = marker_layout()
    views = []
    for image, q in zip(images, joints):
        found = estimator.find_markers(image)
        if len(found) < 2:
            continue
        views.append(View(np.asarray(q, dtype=float), np.concatenate([layout[i] for i, _ in found]),
                          np.concatenate([c for _, c in found]).astype(np.float64)))
    return views


def calibrate_intrinsics(views: list[View], width: int, height: int, guess: Intrinsics | None = None) -> Intrinsics:
    """Zhang's method over the views: focal length, principal point, radial distortion (k1, k2)."""
    if len(views) < 3:
        raise InvalidValue(f"intrinsics need at least 3 views of the markers from different poses, got {len(views)}")
    guess = guess or Intrinsics.pinhole(np.radians(60.0), width, height)
    objects = [v.objects.astype(np.float32) for v in views]
    pixels = [v.pixels.astype(np.float32) for v in views]
    # a board of 7.7 x 2.5 cm seen from a few poses does not pin down tangential distortion or a
    # second focal length; fixing them keeps the rest honest
    flags = cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_ASPECT_RATIO
    rms, matrix, distortion, _, _ = cv2.calibrateCamera(objects, pixels, (width, height), guess.matrix(),
                                                        np.zeros(5), flags=flags)
    d = tuple(float(x) for x in distortion.ravel()[:5])
    return Intrinsics(float(matrix[0, 0]), float(matrix[1, 1]), float(matrix[0, 2]), float(matrix[1, 2]),
                      width, height, d)


def calibrate_mount(views: list[View], intrinsics: Intrinsics) -> np.ndarray:
    """H_EF^C: hand-eye calibration (Daniilidis) from the arm's tool poses (kinematics) and the
    board's pose in each view (PnP), then refined by least squares on every corner's reprojection
    with the mount and the board's world pose as the unknowns: views taken from a small range of
    orientations leave AX = XB alone centimetres off, the reprojections pin it down."""
    if len(views) < 3:
        raise InvalidValue(f"hand-eye calibration needs at least 3 views from different poses, got {len(views)}")
    matrix, distortion = intrinsics.matrix(), np.array(intrinsics.distortion)
    tools, boards = [], []
    for view in views:
        ok, rvec, tvec = cv2.solvePnP(view.objects, view.pixels, matrix, distortion, flags=cv2.SOLVEPNP_IPPE)
        rvec, tvec = cv2.solvePnPRefineLM(view.objects, view.pixels, matrix, distortion, rvec, tvec)
        tools.append(omx.forward_kinematics(view.q))
        boards.append(transform(cv2.Rodrigues(rvec)[0], tvec.ravel()))
    rotation, translation = cv2.calibrateHandEye([t[:3, :3] for t in tools], [t[:3, 3] for t in tools],
                                                 [b[:3, :3] for b in boards], [b[:3, 3] for b in boards],
                                                 method=cv2.CALIB_HAND_EYE_DANIILIDIS)
    mount = transform(rotation, translation.ravel())
    board_in_world = tools[0] @ mount @ boards[0]

    def residuals(x: np.ndarray) -> np.ndarray:
        mount_x, board_x = _from_vector(x[:6]), _from_vector(x[6:])
        errors = []
        for view, tool in zip(views, tools):
            camera_to_board = np.linalg.inv(tool @ mount_x) @ board_x
            rvec, _ = cv2.Rodrigues(camera_to_board[:3, :3])
            projected, _ = cv2.projectPoints(view.objects, rvec, camera_to_board[:3, 3], matrix, distortion)
            errors.append((projected.reshape(-1, 2) - view.pixels).ravel())
        return np.concatenate(errors)

    from scipy.optimize import least_squares

    fitted = least_squares(residuals, np.concatenate([_to_vector(mount), _to_vector(board_in_world)]), method="lm")
    return _from_vector(fitted.x[:6])


def _to_vector(frame: np.ndarray) -> np.ndarray:
    return np.concatenate([cv2.Rodrigues(frame[:3, :3])[0].ravel(), frame[:3, 3]])


def _from_vector(x: np.ndarray) -> np.ndarray:
    return transform(cv2.Rodrigues(np.asarray(x[:3], dtype=float))[0], x[3:])


def read_folder_table(folder: Path, name: str, shape: str):
    """The JSON table `name` in a folder of views; `shape` says what it must look like, for the error."""
    table_file = Path(folder) / name
    if not table_file.exists():
        raise InvalidValue(f"{table_file} is missing: give a folder of images with {name} ({shape})")
    try:
        return json.loads(table_file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise InvalidValue(f"{table_file} is not JSON ({error})") from None


def load_views(folder: Path, estimator: LeverEstimator) -> tuple[list[View], tuple[int, int]]:
    folder = Path(folder)
    poses_file = folder / "poses.json"
    poses = read_folder_table(folder, "poses.json", '{"image name": [q1, q2, q3, q4]}')
    if not isinstance(poses, dict) or not all(_four_angles(q) for q in poses.values()):
        raise InvalidValue(f"{poses_file} must map each image's name to its four joint angles in radians "
                           f"({{\"image name\": [q1, q2, q3, q4]}})")
    images, joints = [], []
    for name, q in sorted(poses.items()):
        image = cv2.imread(str(folder / name))
        if image is None:
            raise InvalidValue(f"{folder / name} (named in poses.json) is not an image OpenCV can read")
        images.append(cv2.cvtColor(image, cv2.COLOR_BGR2RGB))
        joints.append(np.asarray(q, dtype=float))
    if not images:
        raise InvalidValue(f"{poses_file} names no images")
    return views_from_images(images, joints, estimator), (images[0].shape[1], images[0].shape[0])


def _four_angles(q) -> bool:
    return isinstance(q, list) and len(q) == 4 and all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) for v in q)


MIN_CHESSBOARD_VIEWS = 6  # Zhang's method wants the board at several tilts; fewer leave the focal length loose


def calibrate_chessboard(images: list[np.ndarray], pattern: tuple[int, int], square: float
                         ) -> tuple[Intrinsics, float, int]:
    """(intrinsics, rms reprojection px, views used) from images of a chessboard with `pattern` inner
    corners (columns, rows) and squares `square` m wide; images where the whole board is not found
    are skipped."""
    board = np.zeros((pattern[0] * pattern[1], 3), np.float32)
    board[:, :2] = np.mgrid[0:pattern[0], 0:pattern[1]].T.reshape(-1, 2) * square
    objects, pixels, size = [], [], None
    for image in images:
        gray = grayscale(image)
        if size is not None and gray.shape[::-1] != size:
            raise InvalidValue(f"the chessboard views differ in size ({gray.shape[1]}x{gray.shape[0]} against "
                               f"{size[0]}x{size[1]}): take them all with the camera at one resolution")
        size = gray.shape[::-1]
        found, corners = cv2.findChessboardCorners(gray, pattern, flags=cv2.CALIB_CB_ADAPTIVE_THRESH
                                                   | cv2.CALIB_CB_NORMALIZE_IMAGE)
        if not found:
            continue
        corners = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1),
                                   (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 1e-3))
        objects.append(board)
        pixels.append(corners)
    if len(objects) < MIN_CHESSBOARD_VIEWS:
        raise InvalidValue(f"the whole {pattern[0]}x{pattern[1]} chessboard was found in {len(objects)} of "
                           f"{len(images)} views; {MIN_CHESSBOARD_VIEWS} are needed: check --pattern counts the inner "
                           f"corners, and tilt the board between views")
    rms, matrix, distortion, _, _ = cv2.calibrateCamera(objects, pixels, size, None, None)
    intrinsics = Intrinsics(float(matrix[0, 0]), float(matrix[1, 1]), float(matrix[0, 2]), float(matrix[1, 2]),
                            int(size[0]), int(size[1]), tuple(float(d) for d in distortion.ravel()[:5]))
    return intrinsics, float(rms), len(objects)


def save(path: Path, intrinsics: Intrinsics, mount: np.ndarray | None) -> None:
    """The intrinsics, and the end-effector camera's mount if found (None: a camera calibrated alone)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"intrinsics": asdict(intrinsics), "mount": None if mount is None else mount.tolist()},
                               indent=2) + "\n")


def load(path: Path) -> tuple[Intrinsics, np.ndarray | None]:
    data = json.loads(Path(path).read_text())
    values = dict(data["intrinsics"])
    values["distortion"] = tuple(values["distortion"])
    return Intrinsics(**values), None if data["mount"] is None else np.array(data["mount"])
