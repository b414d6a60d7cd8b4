"""The lever's pose from cameras (ArUco + PnP): the end-effector camera (estimator), the fixed lever
camera (lever_camera), and their calibration."""

from vision.estimator import Intrinsics, LeverEstimator

__all__ = ["Intrinsics", "LeverEstimator"]
