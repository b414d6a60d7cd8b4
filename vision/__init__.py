"""The lever's pose from the end-effector camera (ArUco + PnP), and the camera's calibration."""

from vision.estimator import Intrinsics, LeverEstimator

__all__ = ["Intrinsics", "LeverEstimator"]
