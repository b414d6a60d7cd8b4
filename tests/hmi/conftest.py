import json
from pathlib import Path

import pytest

from hmi.hand import Hand

# MediaPipe's own landmark outputs for real photos (google/mediapipe, mediapipe/tasks/testdata/vision,
# Apache-2.0), turned into JSON from shared/testdata/mediapipe_landmarks; the file records its source.
FIXTURES = json.loads((Path(__file__).parent / "mediapipe_landmarks.json").read_text())["hands"]
# MediaPipe Hands' landmarks (mediapipe 0.10.21, still-image mode) of 20 real photos of people showing
# the signs call, four, rock and none: the gesture-recognizer test photos of MediaPipe's model maker
# (google/mediapipe, Apache-2.0; from the HaGRID data set), as shared/testdata/real_hands has them
REAL_HANDS = Path(__file__).parent / "real_hands_landmarks.json"


@pytest.fixture
def photo_hand():
    def make(name: str, handedness: str | None = None) -> Hand:
        entry = FIXTURES[name]
        side = handedness or entry["handedness"] or ("Left" if name.startswith("left") else "Right")
        return Hand.from_arrays(entry["landmarks"], entry.get("world_landmarks"), side)
    return make
