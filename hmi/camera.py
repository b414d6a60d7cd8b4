"""The operator camera's model (frames, sizes, intrinsics) and its sources."""

from __future__ import annotations

# focal length of the operator camera as a share of the image width (D435 RGB: fx 954.3 px at 1920)
OPERATOR_FOCAL_SHARE = 954.318 / 1920.0
