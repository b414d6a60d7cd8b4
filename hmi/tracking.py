"""Hand tracking over MediaPipe Hands (the legacy solution of mediapipe 0.10.21, whose models ship
inside the wheel, so it runs offline)."""

from __future__ import annotations

import numpy as np

from hmi.hand import Hand
from models.errors import DeviceFault, InvalidValue

CONFIDENCE = 0.5  # detection and tracking confidence (FACTS §5)


class HandTracker:
    def __init__(self, video: bool = True, confidence: float = CONFIDENCE):
        """`video`: frames of one stream (track between frames); False treats each as a still photo.
        In video mode a frame on which tracking drops the hand it had is looked at again as a still:
        MediaPipe's video mode only detects afresh on the next frame, so a hand that moved fast was
        missed for a frame (on a stream of unrelated photos, every other one). Frames after a frame
        without a hand need no second look: there the video mode runs its detector itself."""
        self.video, self.confidence = video, confidence
        self._hands = self._open(still=not video)
        self._stills = None  # the still-photo detector, made the first time tracking drops
        self._tracking = False  # the video mode had a hand on the last frame

    def _open(self, still: bool):
        try:
            import mediapipe as mp
        except ImportError:
            raise DeviceFault("hand tracking needs MediaPipe, the project's optional extra camera: run the command "
                              "through ./dev, or install it with .venv/bin/pip install -e '.[camera]'") from None

        return mp.solutions.hands.Hands(static_image_mode=still, max_num_hands=1,
                                        min_detection_confidence=self.confidence,
                                        min_tracking_confidence=self.confidence)

    def track(self, rgb: np.ndarray) -> Hand | None:
        """The most confident hand in an RGB image (uint8, height x width x 3), or None."""
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise InvalidValue(f"track() needs an RGB uint8 image of shape (height, width, 3), got "
                             f"{rgb.dtype} {rgb.shape}")
        image = np.ascontiguousarray(rgb)
        result = self._hands.process(image)
        dropped = self._tracking and not result.multi_hand_landmarks
        self._tracking = bool(result.multi_hand_landmarks)
        if dropped:
            self._stills = self._stills or self._open(still=True)
            result = self._stills.process(image)
        if not result.multi_hand_landmarks:
            return None
        points = np.array([[p.x, p.y, p.z] for p in result.multi_hand_landmarks[0].landmark])
        world = None
        if result.multi_hand_world_landmarks:
            world = np.array([[p.x, p.y, p.z] for p in result.multi_hand_world_landmarks[0].landmark])
        label = result.multi_handedness[0].classification[0]
        return Hand.from_arrays(points, world, label.label, label.score)

    def close(self) -> None:
        self._hands.close()
        if self._stills is not None:
            self._stills.close()

    def __enter__(self) -> "HandTracker":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def hand_frame(frame, tracker: HandTracker):
    """Track the hand in a camera frame; with depth, the hand's distance is the median depth under
    its landmarks (FACTS §5)."""
    from hmi.loop import HandFrame

    width, height = frame.size
    hand = tracker.track(frame.rgb)
    depth = None
    if hand is not None and frame.depth is not None:
        pixels = np.clip((hand.landmarks[:, :2] * [width, height]).astype(int), 0, [width - 1, height - 1])
        values = frame.depth[pixels[:, 1], pixels[:, 0]]
        values = values[values > 0]  # 0: no depth measured there
        depth = float(np.median(values)) if values.size else None
    return HandFrame(hand, frame.timestamp, width, height, depth)
