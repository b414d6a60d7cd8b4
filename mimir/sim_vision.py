"""The cameras on the simulated rig. The end-effector camera: which views show the lever's markers,
poses that see them, calibration views rendered by MuJoCo, and LeverPull's `ee_vision` lever source
(each step's lever from a rendered frame through vision.LeverTracker). The fixed lever camera:
LeverPull's `vision` source (each step's lever from the window of its frame the marker can be in)
and its calibration views at potentiometer angles. It combines sim and vision, so it lives above both.
"""

from __future__ import annotations

import numpy as np

from models import LeverReading, LeverSource, lever, omx, scene
from sim.arm import SimArm
from sim.lever_sources import EstimateNoise
from vision.estimator import Intrinsics, LeverEstimator, marker_layout
from vision.lever_camera import CalibrationView, LeverCameraEstimator, calibration_view
from vision.tracker import LeverTracker

LOOK_TRIES = 2000  # random poses tried for a view of the markers before a vision episode
WIDTH, HEIGHT = 640, 480
MARGIN_PX = 15  # every marker corner this far inside the image
MIN_FACING = 0.3  # cosine between a marker's normal and the direction to the camera
POSE_LOW = np.array([-0.2, -1.3, -0.6, -0.9])  # where arm poses are drawn from (rad)
POSE_HIGH = np.array([0.9, 0.3, 1.0, 1.2])
# px: the centred window of the lever camera's frame that marker 5 can be in (the hinge moves +-25 mm
# on its rail, 35 px at 0.43 m; the plate's corners turn 37 mm about it, 51 px)
LEVER_WINDOW = (192, 128)


def camera_pose(arm: SimArm) -> tuple[np.ndarray, np.ndarray]:
    """The true OpenCV-frame camera pose (rotation, position) in the world, from MuJoCo."""
    cam = arm.model.cam(scene.EE_CAMERA).id
    return arm.data.cam_xmat[cam].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0]), arm.data.cam_xpos[cam].copy()


def _marker_views(arm: SimArm, matrix: np.ndarray) -> list[tuple[np.ndarray | None, float]]:
    """Per marker, where its corners project (px; None when one is behind the camera) and the
    cosine between its normal and the direction to the camera, from the simulator's truth."""
    rotation, position = camera_pose(arm)
    site = arm.model.site("marker_frame").id
    frame_rotation, frame_origin = arm.data.site_xmat[site].reshape(3, 3), arm.data.site_xpos[site]
    views = []
    for corners in marker_layout().values():
        world = corners @ frame_rotation.T + frame_origin
        towards = position - world.mean(axis=0)
        facing = float(frame_rotation[:, 0] @ towards / np.linalg.norm(towards))
        seen = (world - position) @ rotation
        if np.any(seen[:, 2] < 0.05):
            views.append((None, facing))
            continue
        pixels = seen @ matrix.T
        views.append((pixels[:, :2] / pixels[:, 2:], facing))
    return views


def _inside(pixels: np.ndarray, margin: float) -> np.ndarray:
    return (pixels[:, 0] >= margin) & (pixels[:, 1] >= margin) & (pixels[:, 0] <= WIDTH - margin) & \
        (pixels[:, 1] <= HEIGHT - margin)


def markers_in_view(arm: SimArm, matrix: np.ndarray) -> tuple[bool, float]:
    """(all corners inside the image and every marker facing the camera, camera distance to the hinge)."""
    for pixels, facing in _marker_views(arm, matrix):
        if pixels is None or not _inside(pixels, MARGIN_PX).all() or facing < MIN_FACING:
            return False, 0.0
    return True, float(np.linalg.norm(camera_pose(arm)[1] - arm.lever_base))


def any_marker_may_show(arm: SimArm, matrix: np.ndarray) -> bool:
    """False only when no marker can be in the frame: each has a corner behind the camera, all its
    corners outside the image, or its back to the camera (occlusion is left to the image)."""
    return any(pixels is not None and _inside(pixels, 0.0).any() and facing > 0.0
               for pixels, facing in _marker_views(arm, matrix))


def place_in_view(arm: SimArm, rng: np.random.Generator, matrix: np.ndarray, lever_angle: float,
                  lever_x: float, tries: int = 5000) -> float | None:
    """Put the arm in a random pose from which all markers are in view (the lever as given);
    returns the camera's distance to the hinge, or None when `tries` poses found none (a handle
    leaning far toward the arm faces the floor)."""
    for _ in range(tries):
        arm.reset(rng.uniform(POSE_LOW, POSE_HIGH), omx.GRIPPER_RANGE[1], lever_angle, lever_base_x=lever_x)
        visible, distance = markers_in_view(arm, matrix)
        if visible:
            return distance
    return None


def rendered_views(count: int, seed: int, lever_angle: float = -0.4, lever_x: float = 0.25):
    """`count` rendered views of one still lever from random arm poses that see all its markers,
    as calibration views (the simulator's answer to a folder of images with poses.json)."""
    from vision.calibration import views_from_images  # OpenCV's calibration: only this needs it

    arm, rng, truth = SimArm(), np.random.default_rng(seed), Intrinsics.simulated()
    images, joints = [], []
    for _ in range(count):
        place_in_view(arm, rng, truth.matrix(), lever_angle, lever_x)
        images.append(arm.render(scene.EE_CAMERA, WIDTH, HEIGHT))
        joints.append(arm.state().q.copy())
    arm.close()
    return views_from_images(images, joints, LeverEstimator())




class VisionLever:
    """LeverPull's `ee_vision` source, the end-effector camera alone (the thesis's). Before an
    episode the arm looks at the lever from a pose that shows all its markers (as the thesis's
    operator did before handing over); a lever leaning toward the arm by more than about 30 deg
    shows them from nowhere, and the episode starts unseen. Each step the tracker reads the camera
    when a marker may show (else spares the render), follows a held handle by the kinematics, or
    keeps its last reading; before it has any, the model's nominal lever (upright, at the model's
    hinge). Its uncertainty is the estimated model's bound, until the camera's own errors are fitted."""

    name = LeverSource.EE_VISION.value

    def __init__(self, tracker: LeverTracker | None = None, noise: EstimateNoise | None = None):
        self.tracker = tracker or LeverTracker()
        self.uncertainty = (noise or EstimateNoise()).angle_bound()

    def _frame(self, arm: SimArm) -> np.ndarray:
        size = self.tracker.estimator.intrinsics
        return arm.render(scene.EE_CAMERA, size.width, size.height)

    def start(self, arm: SimArm, rng: np.random.Generator) -> None:
        tracker = self.tracker
        tracker.reset()
        angle, base_x = arm.lever_angle(), float(arm.lever_base[0])
        if place_in_view(arm, rng, tracker.estimator.intrinsics.matrix(), angle, base_x, tries=LOOK_TRIES) is not None:
            tracker.update(self._frame(arm), arm.state())

    def read(self, arm: SimArm, rng: np.random.Generator) -> LeverReading:
        tracker, state = self.tracker, arm.state()
        if any_marker_may_show(arm, tracker.estimator.intrinsics.matrix()):
            seen = tracker.update(self._frame(arm), state)
        else:
            seen = tracker.update(None, state)
        if seen is None:
            return LeverReading(0.0, scene.lever_base_position(), LeverSource.EE_VISION, state.timestamp, self.uncertainty)
        return LeverReading(seen.angle, seen.position, LeverSource.EE_VISION, seen.timestamp, self.uncertainty)


def window_offset(window: tuple[int, int], intrinsics: Intrinsics) -> tuple[int, int]:
    """The top-left pixel of a centred window in the full frame."""
    return (intrinsics.width - window[0]) // 2, (intrinsics.height - window[1]) // 2


class LeverCameraLever:
    """LeverPull's `vision` source: the fixed lever camera every step. Only the window of its frame
    that the marker can be in is rendered (LEVER_WINDOW, without shadows). A frame that shows no
    usable marker keeps the last reading, its timestamp saying how old; before any, the model's
    nominal lever. Its uncertainty is the `estimated` source's bound, whose noise is this camera's
    bench with a real camera's margin (sim.lever_sources.EstimateNoise)."""

    name = LeverSource.VISION.value

    def __init__(self, estimator: LeverCameraEstimator | None = None, noise: EstimateNoise | None = None):
        self.estimator = estimator or LeverCameraEstimator()
        self.uncertainty = (noise or EstimateNoise()).angle_bound()
        self.seen_frames = 0  # readings from this step's frame

    def start(self, arm: SimArm, rng: np.random.Generator) -> None:
        self.estimator.last = None
        self.seen_frames = 0

    def read(self, arm: SimArm, rng: np.random.Generator) -> LeverReading:
        timestamp, intrinsics = arm.state().timestamp, self.estimator.intrinsics
        image = arm.render_window(scene.LEVER_CAMERA, LEVER_WINDOW, intrinsics.height)
        seen = self.estimator.estimate(image, timestamp, window_offset(LEVER_WINDOW, intrinsics))
        if seen is None:
            return LeverReading(0.0, scene.lever_base_position(), LeverSource.VISION, timestamp, self.uncertainty)
        self.seen_frames += seen.timestamp == timestamp
        return LeverReading(seen.angle, seen.position, LeverSource.VISION, seen.timestamp, self.uncertainty)


def lever_camera_views(angles: list[float], lever_x: float) -> list[CalibrationView]:
    """Full frames of the lever camera with the lever turned to each angle (as the potentiometer
    reads it: the ADC's count) and the arm at home; the views in which marker 5 is found."""
    arm, estimator, views = SimArm(), LeverCameraEstimator(), []
    for angle in angles:
        arm.reset(omx.HOME, omx.GRIPPER_RANGE[1], angle, lever_base_x=lever_x)
        image = arm.render(scene.LEVER_CAMERA, estimator.intrinsics.width, estimator.intrinsics.height)
        view = calibration_view(estimator, image, lever.quantize(arm.lever_angle()))
        if view is not None:
            views.append(view)
    arm.close()
    return views
