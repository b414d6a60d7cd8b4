import json
from pathlib import Path

import pytest

from hmi.hand import Hand

# MediaPipe's own landmark outputs for real photos (google/mediapipe, mediapipe/tasks/testdata/vision,
# Apache-2.0), turned into JSON from shared/testdata/mediapipe_landmarks; the file records its source.
FIXTURES = json.loads((Path(__file__).parent / "mediapipe_landmarks.json").read_text())["hands"]


@pytest.fixture
def photo_hand():
    def make(name: str, handedness: str | None = None) -> Hand:
        entry = FIXTURES[name]
        side = handedness or entry["handedness"] or ("Left" if name.startswith("left") else "Right")
        return Hand.from_arrays(entry["landmarks"], entry.get("world_landmarks"), side)
    return make
