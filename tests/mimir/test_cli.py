import json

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
    assert main(["bench", "sim", "--steps", "50", "--configurations", "20", "--json", str(path)]) == 0
    figures = json.loads(path.read_text())
    assert figures["kinematics"]["configurations"] == 20
    assert figures["kinematics"]["drake_vs_mujoco_max_m"] < 1e-9
    assert figures["env_steps"] == 50
    assert figures["env_steps_per_s"] > 0 and 0 < figures["env_to_raw_ratio"] <= 1.5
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
