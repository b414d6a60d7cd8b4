"""`mimir bench hmi --landmarks`: the hand model on real hands' landmarks."""

import json
from pathlib import Path

import pytest

from mimir.cli import main

# MediaPipe's landmarks of 20 real photos of hand signs (see tests/hmi/conftest.py for their source)
REAL_HANDS = Path(__file__).parents[1] / "hmi" / "real_hands_landmarks.json"


def test_the_landmark_bench_scores_each_rule_on_real_hands(tmp_path, capsys):
    out = tmp_path / "hands.json"
    assert main(["bench", "hmi", "--landmarks", str(REAL_HANDS), "--json", str(out)]) == 0
    figures = json.loads(out.read_text())
    world, image = figures["rules"]
    assert (world["rule"], image["rule"]) == ("world", "image")
    assert figures["found"] == sum(r["found"] for r in json.loads(REAL_HANDS.read_text()))
    assert world["all_five_right"] >= 0.9 and world["false_flip_hand"] == 0.0
    assert image["sign_accuracy"]["four"] == 0.0  # the original's rule misreads every folded thumb
    assert world["finger_accuracy"]["thumb"] > image["finger_accuracy"]["thumb"]
    assert "rule world: all five fingers right on" in capsys.readouterr().out


@pytest.mark.parametrize("text, message", [
    ("{}", "must be a JSON list of records"),
    ('[{"label": "wave", "found": false}]', "label 'wave' is not one of call, four, rock, none"),
    ('[{"label": "four"}]', "'found' must be true or false"),
    ("[", "cannot read the landmark file"),
    ('[{"label": "four", "found": true}]', "record 0: a found hand needs its landmarks"),
    ('[{"label": "four", "found": true, "landmarks": "x"}]', "must be 21 points of 3 numbers"),
    ('[{"label": "four", "found": true, "landmarks": [[0, 0, 0]], "handedness": "Right"}]',
     "record 0: a hand has 21 landmarks"),
    ('[{"label": "four", "found": true, "landmarks": ' + str([[0.5, 0.5, 0.0]] * 21) + ', "handedness": "Up"}]',
     "handedness must be 'Right' or 'Left'"),
    ('[{"label": "none", "found": true, "landmarks": ' + str([[0.5, 0.5, 0.0]] * 20 + [[0.5, 0.5, "NaN"]]).replace("'", "")
     + ', "handedness": "Right"}]', "landmarks must be finite numbers"),
])
def test_a_bad_landmark_file_is_one_line(tmp_path, capsys, text, message):
    path = tmp_path / "bad.json"
    path.write_text(text)
    assert main(["bench", "hmi", "--landmarks", str(path)]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert main(["bench", "hmi", "--landmarks", str(tmp_path / "absent.json")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_the_photo_bench_needs_photos(tmp_path, capsys):
    assert main(["bench", "hmi", "--photos", str(tmp_path)]) == 2
    assert "no JPEG or PNG photos in" in capsys.readouterr().err
    (tmp_path / "broken.jpg").write_bytes(b"not a jpeg")
    assert main(["bench", "hmi", "--photos", str(tmp_path)]) == 2
    assert "cannot read the photo" in capsys.readouterr().err
