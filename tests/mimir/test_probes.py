"""Hostile and careless input, one probe each: a clear line and exit code 2, never a traceback or a hang."""

import json
import math

import numpy as np
import pytest
from PIL import Image

from mimir.cli import main
from mimir.envs import make_lever_pull
from models.errors import InvalidValue
from sim.lever_pull import LeverPullConfig


def one_line(capsys, *argv) -> str:
    try:
        code = main(list(argv))
    except SystemExit as exit:  # argparse refused an argument
        code = exit.code
    assert code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("mimir"), err
    return err


@pytest.mark.parametrize("options, message", [
    (dict(min_goal_change=10.0), "min_goal_change"),  # it looped forever drawing goals
    (dict(action_scale=math.nan), "action_scale"),
    (dict(home_noise=math.nan), "home_noise"),
    (dict(control_period=math.inf), "control_period"),
    (dict(max_episode_steps=2.5), "max_episode_steps"),
    (dict(grip_chance=True), "grip_chance"),
])
def test_an_infeasible_or_non_finite_option_is_refused_when_the_config_is_made(options, message):
    with pytest.raises(InvalidValue, match=message):
        LeverPullConfig(**options)


def test_booleans_are_true_or_false_only():
    with pytest.raises(InvalidValue, match="true or false"):
        make_lever_pull(safety_filter="no")  # a truthy string turned the filter on


@pytest.mark.parametrize("text, message", [
    ("lever_pull = 5\n", "must be a table"),
    ("[lever_pull]\ncontrol_period = inf\n", "control_period"),
    ("[lever_pull]\nestimate = 3\n", "estimate"),
])
def test_a_bad_config_file_is_one_line(tmp_path, capsys, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    assert message in one_line(capsys, "bench", "expert", "--episodes", "1", "--config", str(path))


def test_bad_environment_options_are_one_line(capsys, tmp_path):
    policy = "models/policies/lever_pull"
    assert "max_episode_steps" in one_line(capsys, "eval", "--policy", policy, "--episodes", "1",
                                           "--env-option", "max_episode_steps=2.5")
    assert "safety_filter" in one_line(capsys, "eval", "--policy", policy, "--episodes", "1",
                                       "--env-option", 'safety_filter="no"')
    assert "is a folder" in one_line(capsys, "eval", "--policy", policy, "--episodes", "1", "--json", str(tmp_path))


def test_a_goal_out_of_range_is_refused_before_anything_moves(capsys, tmp_path):
    for goal in ("500", "nan", "inf"):
        err = one_line(capsys, "demo", "--goal-deg", goal, "--run-dir", str(tmp_path / goal))
        assert "goal" in err
        assert not (tmp_path / goal / "run.mcap").exists()


def test_a_log_that_is_not_a_run_log_is_one_line(tmp_path, capsys):
    from mcap.writer import Writer

    path = tmp_path / "empty.mcap"
    with open(path, "wb") as file:
        writer = Writer(file)
        writer.start()
        schema = writer.register_schema("x", "jsonschema", b"{}")
        channels = {topic: writer.register_channel(topic, "json", schema)
                    for topic in ("/tick", "/command/nominal", "/command/filtered", "/safety", "/arm", "/lever")}
        for channel in channels.values():
            writer.add_message(channel, 0, b"{}", 0)
        writer.finish()
    assert "lacks" in one_line(capsys, "report", str(path))
    assert "cannot write" in one_line(capsys, "report", str(path), "--out", "/proc/x")


def test_calibration_views_must_map_names_to_four_angles(tmp_path, capsys):
    Image.fromarray(np.zeros((48, 64, 3), np.uint8)).save(tmp_path / "a.png")
    for poses in ([1, 2, 3], {"a.png": [0.0, 0.1]}, {"a.png": "home"}):
        (tmp_path / "poses.json").write_text(json.dumps(poses))
        assert "four joint angles" in one_line(capsys, "vision", "calibrate", "--views", str(tmp_path),
                                               "--out", str(tmp_path / "c.json"))


def test_a_dead_camera_stops_the_arm_with_one_message(tmp_path, capsys):
    frames = tmp_path / "frames"
    frames.mkdir()
    for i in range(3):
        Image.fromarray(np.full((480, 640, 3), 40 * i, np.uint8)).save(frames / f"{i}.png")
    err = one_line(capsys, "panel", "--camera", str(frames), "--screenshot", str(tmp_path / "p.png"),
                   "--ticks", "50", "--agent", "expert", "--run-dir", str(tmp_path / "run"))
    assert "no more images" in err
    from hmi.runlog import read_log

    assert len(read_log(tmp_path / "run" / "run.mcap")["/tick"]) == 3  # the frames it had, then STOP


@pytest.mark.parametrize("argv", [["demo", "--seed", "-1"], ["eval", "--seed", "-2"], ["bench", "expert", "--seed", "-1"],
                                  ["train", "--seed", "-1"], ["vision", "calibrate", "--seed", "-1"]])
def test_a_negative_seed_is_one_line(capsys, tmp_path, argv):
    # the CLI fuzz found `demo --seed -1` ending in numpy's traceback
    try:
        code = main([*argv, *(["--run-dir", str(tmp_path)] if argv[0] == "demo" else [])])
    except SystemExit as exit:  # the argument parser's own refusal
        code = exit.code
    assert code == 2
    err = capsys.readouterr().err
    assert "whole number >= 0" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("argv", [["bench", "handover", "--run-dir", "run\x00"], ["demo", "--run-dir", "a\x00b"],
                                  ["lever-sensor", "listen", "--key", "key\x00", "--bind", "127.0.0.1:0"]])
def test_a_file_name_with_a_null_byte_is_one_line(capsys, argv):
    # the CLI fuzz found a --run-dir with a null byte ending in a traceback from the run log
    err = one_line(capsys, *argv)
    assert "null byte" in err or "not a file name" in err


@pytest.mark.parametrize("name", ["", ".", ".."])
def test_a_folder_given_as_the_policy_is_one_line(capsys, tmp_path, name):
    # the CLI fuzz found `panel --policy ''` ending in pathlib's "has an empty name"
    err = one_line(capsys, "demo", "--policy", name, "--agent", "policy", "--run-dir", str(tmp_path))
    assert "names a folder, not a policy" in err
