"""LeverPull as the application composes it: the vision source and the safety filter."""

import gymnasium
import numpy as np
import pytest

from mimir.envs import ENV_ID, make_lever_pull
from mimir.recipe import lever_pull_options
from models.errors import InvalidValue
from sim.lever_pull import LeverPullEnv


def test_an_end_effector_vision_episode_starts_from_a_look_at_the_markers():
    env = make_lever_pull(lever_source="ee_vision")
    obs, _ = env.reset(seed=3, options={"lever_angle": -0.4, "goal": 0.2, "start_on_lever": False})
    assert env.sensor.tracker.seen_frames == 1 and obs["achieved_goal"][0] == pytest.approx(-0.4, abs=0.03)
    obs, _ = env.reset(seed=3, options={"lever_angle": 0.9, "goal": 0.2, "start_on_lever": False})
    assert env.sensor.tracker.seen_frames == 0  # leaning 52 deg toward the arm, its markers face the floor
    assert obs["achieved_goal"][0] == 0.0  # nothing seen: the nominal upright lever
    env.close()


def test_the_safety_filter_option_keeps_random_actions_off_the_rig():
    def collision_steps(safety_filter: bool) -> int:
        env = make_lever_pull(safety_filter=safety_filter, max_episode_steps=120)
        rng, steps = np.random.default_rng(5), 0
        for seed in range(3):
            env.reset(seed=seed)
            for _ in range(120):
                _, _, _, _, info = env.step(rng.uniform(-1.0, 1.0, 4))
                steps += bool(info["collisions"])
        env.close()
        return steps

    assert collision_steps(False) > 0  # the same random streams do hit the floor or the housing raw
    assert collision_steps(True) == 0


def test_gymnasium_makes_the_composed_env_and_sim_alone_refuses_the_vision_source():
    env = gymnasium.make(ENV_ID, safety_filter=True, home_noise=0.1)
    assert type(env.unwrapped) is LeverPullEnv and env.unwrapped.config.home_noise == 0.1
    env.reset(seed=0)
    env.step(np.zeros(4, dtype=np.float32))
    env.close()
    for source in ("vision", "ee_vision"):
        with pytest.raises(InvalidValue, match="needs cameras"):
            LeverPullEnv(lever_source=source)
    with pytest.raises(InvalidValue, match="true or false"):
        make_lever_pull(safety_filter="no")


def test_a_config_file_may_ask_for_the_safety_filter(tmp_path):
    path = tmp_path / "recipe.toml"
    path.write_text("[lever_pull]\nsafety_filter = true\nhome_noise = 0.1\n")
    options = lever_pull_options(path)
    assert options["safety_filter"] is True and options["config"].home_noise == 0.1


def test_the_scripted_expert_records_demonstrations_through_the_filter_by_the_applied_action():
    from agent.demonstrations import demonstrations

    env = make_lever_pull(safety_filter=True, max_episode_steps=5)
    env.reset(seed=1)
    _, _, _, _, info = env.step(np.ones(4, dtype=np.float32))
    assert np.array_equal(info["safety_applied"], env.applied) and not np.allclose(env.applied, 1.0)
    env.close()
    # told what the filter let through, the expert reaches the lever from home and pulls it; steering by
    # its own actions it lost track of its joint targets (these seeds: 0 of 4 pulls)
    demos = demonstrations(ENV_ID, {"safety_filter": True, "max_episode_steps": 200, "grip_chance": 0.0},
                           "sim.expert:ScriptedExpert", episodes=2, seed=7, env_module="mimir.envs", workers=2)
    assert len(demos) == 2 and all(d["success"][0] == 1.0 for d in demos)
