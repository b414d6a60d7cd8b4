import json
from pathlib import Path

import pytest

from mimir.cli import main


def test_bench_expert_prints_what_happened(capsys):
    assert main(["bench", "expert", "--episodes", "1", "--seed", "1"]) == 0
    out = capsys.readouterr().out
    for word in ("goal", "final", "SUCCESS", "steps", "collisions"):
        assert word in out


def test_demo_refuses_a_bad_lever_position(capsys):
    assert main(["demo", "--lever-x", "0.5"]) == 2
    assert "lever base x" in capsys.readouterr().err


def test_bench_sim_writes_its_figures(tmp_path, capsys):
    path = tmp_path / "bench.json"
    assert main(["bench", "sim", "--steps", "50", "--repeats", "3", "--configurations", "20", "--json", str(path)]) == 0
    figures = json.loads(path.read_text())
    assert figures["kinematics"]["configurations"] == 20
    assert figures["kinematics"]["drake_vs_mujoco_max_m"] < 1e-9
    assert figures["env_steps"] == 50 and figures["repeats"] == 3
    low, high = figures["env_to_raw_ratio_range"]
    assert figures["env_steps_per_s"] > 0 and 0 < low <= figures["env_to_raw_ratio"] <= high <= 1.5
    assert "env / raw" in capsys.readouterr().out


def test_a_negative_count_is_refused_naming_its_flag(capsys):
    for argv, flag in ((["bench", "vision", "--in-loop", "-1"], "--in-loop"),
                       (["bench", "safety", "--reference-samples", "-2"], "--reference-samples")):
        with pytest.raises(SystemExit) as stopped:
            main(argv)
        assert stopped.value.code == 2
        assert flag in capsys.readouterr().err


def test_options_prints_a_recipe_of_every_default(tmp_path, capsys):
    from agent.config import HerConfig
    from mimir.recipe import her_config, lever_pull_options, read_recipe, training_settings
    from sim.lever_pull import LeverPullConfig

    assert main(["options"]) == 0
    path = tmp_path / "defaults.toml"
    path.write_text(capsys.readouterr().out)
    recipe = read_recipe(path)
    assert lever_pull_options(path) == {"config": LeverPullConfig(), "safety_filter": False}
    assert her_config(recipe["her"], str(path)) == HerConfig()
    assert training_settings(recipe) == training_settings({})


@pytest.mark.parametrize("command", [["demo"], ["panel", "--screenshot", "x.png"], ["bench", "safety"], ["bench", "expert"],
                                     ["eval", "--policy", "models/policies/lever_pull"], ["bench", "handover"],
                                     ["train", "--epochs", "1"]])
def test_a_bad_scene_is_one_line_and_exit_2_before_anything_runs(tmp_path, capsys, command):
    scene = tmp_path / "bad.toml"
    scene.write_text('[[obstacle]]\nname = "box"\nshape = "box"\ncenter = [0.2, 0.0, 0.2]\nsize = [0.1, -0.1, 0.1]\n')
    assert main([*command, "--scene", str(scene)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "obstacle 'box': every size must be above 0" in err[0]


def test_a_demo_among_obstacles_logs_and_reports_its_scene(tmp_path):
    from hmi.report import load, summary
    from hmi.runlog import SCENE_TOPIC, read_log
    from mimir.session import SessionOptions, run_demo

    scene = Path(__file__).resolve().parents[2] / "models" / "scenes" / "shelf_and_tripod.toml"
    result = run_demo(SessionOptions(scene=scene, run_dir=tmp_path))
    assert result["success"] and result["collision_ticks"] == 0 and result["obstacles"] == ["shelf", "tripod"]
    [record] = read_log(tmp_path / "run.mcap")[SCENE_TOPIC]
    assert record["lever_x"] == 0.25 and [o["name"] for o in record["obstacle"]] == ["shelf", "tripod"]
    assert summary(load(tmp_path / "run.mcap"))["obstacles"] == ["shelf", "tripod"]
    from hmi import scene3d

    first = read_log(tmp_path / "run.mcap")[scene3d.TOPIC][0]  # the obstacles in Foxglove's 3D shapes, once
    shelf, tripod = first["entities"]
    assert (shelf["id"], len(shelf["cubes"]), tripod["id"], len(tripod["cylinders"])) == ("shelf", 1, "tripod", 1)
    assert [shelf["cubes"][0]["size"][k] for k in "xyz"] == pytest.approx([0.16, 0.30, 0.02])


@pytest.mark.parametrize("command", [["demo", "--lever-source", "vision"],  # rendering makes it last seconds
                                     ["train", "--env-option", "max_episode_steps=20", "--epochs", "50", "--cycles", "2",
                                      "--batches", "2", "--test-episodes", "2"]])
def test_ctrl_c_ends_a_command_in_one_line_with_exit_130_and_its_log_kept(tmp_path, command):
    import os
    import signal
    import subprocess
    import sys
    import time

    out = ["--run-dir", str(tmp_path / "run")] if command[0] == "demo" else ["--out", str(tmp_path / "p")]
    child = subprocess.Popen([sys.executable, "-m", "mimir", *command, *out], stderr=subprocess.PIPE, text=True,
                             cwd=Path(__file__).resolve().parents[2], env={**os.environ, "MUJOCO_GL": "egl"},
                             preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # a shell's `&` ignores it
    started = time.monotonic()
    wanted = tmp_path / ("run/run.mcap" if command[0] == "demo" else "p.json")
    while not (wanted.exists() and wanted.stat().st_size) and time.monotonic() - started < 120:
        time.sleep(0.1)  # until it runs: a log begun, or a first epoch saved
    child.send_signal(signal.SIGINT)
    _, err = child.communicate(timeout=60)
    lines = err.strip().splitlines()
    assert child.returncode == 130 and lines[-1] == f"mimir: {command[0]} interrupted"
    assert "Traceback" not in err and wanted.stat().st_size > 0


def test_bench_lever_link_counts_the_sensor_s_readings_under_a_flood(tmp_path, capsys):
    path = tmp_path / "link.json"
    assert main(["bench", "lever-link", "--flood", "3000", "--sources", "3", "--json", str(path)]) == 0
    figures = json.loads(path.read_text())
    assert figures["flood"] == 3000 and figures["readings_sent"] > 0
    assert 0 <= figures["readings_taken"] <= figures["readings_sent"] + 1
    refused = figures["refused"]  # every kind of the flood met its check, and none was taken
    assert refused["size"] > 0 and refused["tag"] + refused.get("rate", 0) > 0 and refused["unchallenged"] > 0
    assert "readings taken" in capsys.readouterr().out


@pytest.mark.parametrize("flags, message", [
    (["--hidden", "1000000"], "hidden must be at most 4,096"),
    (["--buffer-episodes", "1000000000"], "buffer_episodes must be at most 1,000,000"),
    (["--lr-actor", "-1"], "lr_actor must not be negative"),
    (["--random-eps", "2"], "random_eps must be in [0, 1]"),
])
def test_train_refuses_absurd_sizes_and_rates_in_one_line_before_memory_is_taken(tmp_path, capsys, flags, message):
    assert main(["train", *flags, "--out", str(tmp_path / "p")]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not (tmp_path / "p.json").exists()


def _mimir_on_a_small_disk(argv: list[str], room: int, cwd: Path):
    """`mimir ARGV` whose files may grow to `room` bytes, as on a disk that is nearly full (writes
    past it fail with EFBIG, as with ENOSPC on a full one)."""
    import os
    import resource
    import subprocess
    import sys

    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (room, room))
    return subprocess.run([sys.executable, "-m", "mimir", *argv], capture_output=True, text=True, timeout=600,
                          cwd=cwd, env={**os.environ, "MUJOCO_GL": "egl", "PYTHONDONTWRITEBYTECODE": "1"},
                          preexec_fn=limit)


def test_a_full_disk_during_a_demo_is_one_line_and_the_log_reads_to_its_last_whole_tick(tmp_path):
    from hmi.runlog import read_log

    result = _mimir_on_a_small_disk(["demo", "--run-dir", str(tmp_path / "run")], 600_000, tmp_path)  # half a demo's log
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert result.stderr.count("\n") == 1 and "could not be written" in result.stderr
    assert len(read_log(tmp_path / "run" / "run.mcap")["/tick"]) > 100


def test_a_full_disk_during_training_is_one_line_and_the_policy_saved_before_is_kept(tmp_path):
    settings = ["train", "--env-option", "max_episode_steps=20", "--epochs", "1", "--cycles", "1", "--batches", "2",
                "--test-episodes", "1", "--episodes-per-cycle", "1", "--num-envs", "1", "--out", str(tmp_path / "p")]
    assert main(settings) == 0
    before = {name: (tmp_path / name).read_bytes() for name in ("p.pt", "p.json")}
    result = _mimir_on_a_small_disk([*settings, "--seed", "2"], 20_000, tmp_path)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines()[-1].startswith("mimir: cannot write the")
    assert {name: (tmp_path / name).read_bytes() for name in before} == before
    assert not list(tmp_path.glob("**/.*partial*"))


def test_a_run_folder_whose_log_is_in_use_is_refused_before_the_rig_opens(tmp_path, capsys, monkeypatch):
    import mimir.session
    from hmi.runlog import claim

    held = claim(tmp_path / "run" / "run.mcap")  # a session still writing there
    held.write(b"the first session's ticks")
    held.flush()
    monkeypatch.setattr(mimir.session, "open_rig", lambda _: pytest.fail("the rig was opened"))
    assert main(["demo", "--run-dir", str(tmp_path / "run")]) == 2
    assert "is the log of a session still running" in capsys.readouterr().err
    assert (tmp_path / "run" / "run.mcap").read_bytes() == b"the first session's ticks"
    held.close()


def test_default_run_folders_made_in_one_second_are_each_a_run_s_own(tmp_path, monkeypatch):
    from mimir.session import default_run_dir

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr("time.strftime", lambda pattern: pattern.replace("%Y%m%d-%H%M%S", "20261222-101010"))
    folders = [default_run_dir("demo") for _ in range(3)]
    assert [f.name for f in folders] == ["demo-20261222-101010", "demo-20261222-101010-2", "demo-20261222-101010-3"]
    assert all(f.is_dir() for f in folders)


def test_training_that_cannot_start_says_so_in_one_line_without_a_blank_one(capsys):
    assert main(["train", "--env-module", "no_such_module_here", "--num-envs", "1", "--env-steps", "10"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("mimir: cannot import")
