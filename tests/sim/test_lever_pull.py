import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from models import lever, omx
from sim.lever_pull import LeverPullConfig, LeverPullEnv


@pytest.fixture()
def env():
    environment = LeverPullEnv()
    yield environment
    environment.close()


def test_passes_the_gymnasium_checker(env):
    check_env(env, skip_render_check=True)


def test_observation_layout(env):
    obs, info = env.reset(seed=1, options={"start_on_lever": False, "lever_base_x": 0.26})
    assert obs["observation"].shape == (10,) and obs["achieved_goal"].shape == (1,)
    q = np.array([0.0, *obs["observation"][1:4]])
    tool = omx.forward_kinematics(q)[:3, 3]
    hinge = np.array([0.26, 0.0, 0.04])
    relative = hinge - tool
    np.testing.assert_allclose(obs["observation"][5:7], relative[[0, 2]], atol=1e-6)
    assert obs["observation"][4] == pytest.approx(info["lever_angle"], abs=lever.RAD_PER_COUNT)
    assert obs["achieved_goal"][0] == obs["observation"][4]
    assert obs["desired_goal"][0] == info["goal"]
    np.testing.assert_allclose(obs["observation"][7:], env.unwrapped._target[1:] - q[1:], atol=1e-12)


def test_joint_targets_never_wind_up_past_the_lead(env):
    obs, _ = env.reset(seed=3, options={"start_on_lever": False})
    lead = env.unwrapped.config.max_target_lead
    for _ in range(30):  # joints 2-4 forward and down until the arm meets the floor, and on
        before = obs["observation"][1:4].copy()
        obs, *_ = env.step(np.array([0.0, 1.0, 1.0, 1.0]))
        assert np.all(np.abs(env.unwrapped._target[1:] - before) <= lead + 1e-9)
    assert np.max(np.abs(obs["observation"][7:])) > 0.5 * lead  # held back by the floor: the lead shows


def test_action_moves_the_joints_by_the_scale(env):
    obs, _ = env.reset(seed=2, options={"start_on_lever": False})
    before = obs["observation"][1:4].copy()
    for _ in range(4):
        obs, *_ = env.step(np.array([0.0, 0.5, 0.0, 0.0]))
    for _ in range(10):  # let the servos catch up with their targets
        obs, *_ = env.step(np.zeros(4))
    assert obs["observation"][1] - before[0] == pytest.approx(4 * 0.5 * 0.2, abs=0.03)
    assert abs(obs["observation"][2] - before[1]) < 0.05


def test_sparse_and_dense_rewards_are_vectorised():
    achieved = np.array([[0.10], [0.50], [0.30]])
    desired = np.array([[0.11], [0.10], [0.30]])
    sparse = LeverPullEnv(reward="sparse")
    np.testing.assert_array_equal(sparse.compute_reward(achieved, desired, None), [0.0, -1.0, 0.0])
    dense = LeverPullEnv(reward="dense")
    infos = np.array([{"ee_lever_distance": d} for d in (0.1, 0.2, 0.0)])
    np.testing.assert_allclose(dense.compute_reward(achieved, desired, infos), [-1.11, -1.6, -1.0])
    with pytest.raises(ValueError, match="ee_lever_distance"):
        dense.compute_reward(achieved, desired, None)


def test_step_reward_agrees_with_compute_reward(env):
    obs, _ = env.reset(seed=3)
    obs, reward, _, _, info = env.step(env.action_space.sample())
    assert reward == env.compute_reward(obs["achieved_goal"], obs["desired_goal"], info)


@pytest.mark.parametrize("action", [[0.0, float("nan"), 0.0, 0.0], [0.0, 0.0, float("inf"), 0.0], [0.0, 0.0, 0.0]])
def test_an_action_that_is_not_four_finite_numbers_is_refused_naming_it(env, action):
    env.reset(seed=3)
    before = env.joint_targets
    with pytest.raises(ValueError, match="a LeverPull action is 4 finite numbers"):
        env.step(np.array(action))
    np.testing.assert_array_equal(env.joint_targets, before)  # nothing was sent


def test_episode_truncates_at_its_length():
    short = LeverPullEnv(max_episode_steps=5)
    short.reset(seed=0)
    flags = [short.step(np.zeros(4))[3] for _ in range(5)]
    assert flags == [False, False, False, False, True]


def test_start_on_the_lever_holds_the_gripper_shut_for_the_lock():
    env = LeverPullEnv(grip_lock_steps=10)
    obs, info = env.reset(seed=4, options={"start_on_lever": True})
    assert info["start_on_lever"] and obs["observation"][0] < 0.0
    for _ in range(10):
        obs, *_ = env.step(np.array([1.0, 0.0, 0.0, 0.0]))
    assert obs["observation"][0] < 0.0  # still shut
    for _ in range(5):
        obs, *_ = env.step(np.array([1.0, 0.0, 0.0, 0.0]))
    assert obs["observation"][0] > 0.01  # opened once the lock ran out


def test_grip_chance_zero_never_starts_on_the_lever():
    env = LeverPullEnv(grip_chance=0.0)
    assert not any(env.reset(seed=s)[1]["start_on_lever"] for s in range(6))


def test_the_workspace_check_knows_a_tool_behind_joint_1_or_in_the_inner_cylinder():
    assert omx.tool_in_workspace(omx.HOME, margin=0.02)
    leaning_back = np.array([0.0, -1.5, -0.5, 1.5])  # joints 2 and 3 back: the tool over and behind the base
    assert omx.tool_point_jacobian(leaning_back)[0][0] < omx.BASE_X and not omx.tool_in_workspace(leaning_back)
    inside = np.array([0.0, -1.5, 0.2, 0.7])  # 11 mm ahead of the axis: in the inner cylinder
    assert 0 < omx.tool_point_jacobian(inside)[0][0] - omx.BASE_X < omx.WORKSPACE_INNER_RADIUS
    assert not omx.tool_in_workspace(inside)
    assert not omx.tool_in_workspace(omx.HOME, margin=0.2)  # home is not 0.2 m inside the outer cylinder


def test_starts_from_home_keep_the_tool_in_the_workspace_and_ahead_of_joint_1():
    # twice the usual noise: a third of these draws would put the tool in the inner cylinder or behind
    env = LeverPullEnv(grip_chance=0.0, home_noise=0.4)
    starts = [env.reset(seed=s) and env.arm.state().q for s in range(40)]
    assert all(omx.tool_in_workspace(q) for q in starts)
    assert np.std([q[1] for q in starts]) > 0.2  # still spread about home, not home itself
    env.close()


def test_seeded_resets_are_reproducible(env):
    first, _ = env.reset(seed=7)
    second, _ = env.reset(seed=7)
    for key in first:
        np.testing.assert_array_equal(first[key], second[key])


def test_goals_are_drawn_in_range_and_away_from_the_start(env):
    for seed in range(10):
        _, info = env.reset(seed=seed)
        low, high = env.config.goal_range
        assert low <= info["goal"] <= high
        assert abs(info["goal"] - info["lever_angle"]) >= env.config.min_goal_change - 0.02


def test_estimated_source_errs_and_sometimes_drops_out():
    from sim.lever_sources import EstimateNoise

    noise = EstimateNoise(angle_sigma=0.02, angle_bias_sigma=0.0, dropout=0.2)
    env = LeverPullEnv(lever_source="estimated", estimate=noise)
    env.reset(seed=5, options={"start_on_lever": False})
    errors, repeats, previous = [], 0, None
    for _ in range(60):
        obs, _, _, _, info = env.step(np.zeros(4))
        seen = obs["observation"][4]
        errors.append(seen - info["lever_angle"])
        repeats += previous == seen
        previous = seen
    assert 0.01 < np.std(errors) < 0.04  # 0.02 rad, less the dropped readings' repeats
    assert repeats > 0


@pytest.mark.parametrize("options, message", [
    ({"lever_source": "psychic"}, "lever_source"),
    ({"reward": "shaped"}, "reward"),
    ({"grip_chance": -0.1}, "grip_chance"),
    ({"goal_range": (-2.0, 1.0)}, "goal_range"),
    ({"lever_base_x_range": (0.1, 0.28)}, "lever base x"),
    ({"wings": 2}, "unknown LeverPull option"),
])
def test_bad_options_are_refused_with_a_clear_error(options, message):
    with pytest.raises(ValueError, match=message):
        LeverPullEnv(**options)


def test_bad_reset_options_are_refused(env):
    with pytest.raises(ValueError, match="goal"):
        env.reset(seed=0, options={"goal": 1.5})
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(seed=0, options={"colour": "red"})
    with pytest.raises(ValueError, match="lever base x"):
        env.reset(seed=0, options={"lever_base_x": 0.4})


def test_config_defaults_follow_the_thesis():
    cfg = LeverPullConfig()
    assert (cfg.action_scale, cfg.grip_chance, cfg.grip_lock_steps, cfg.home_noise) == (0.2, 0.5, 75, 0.2)
    assert cfg.max_episode_steps * cfg.control_period == pytest.approx(20.0)


def test_a_config_written_as_toml_reads_back_the_same(tmp_path):
    from models.config import to_toml
    from sim.lever_sources import EstimateNoise

    changed = LeverPullConfig(goal_range=(-1.0, 0.5), reward="dense", grip_lock_steps=10,
                              estimate=EstimateNoise(dropout=0.1))
    path = tmp_path / "changed.toml"
    path.write_text(to_toml(changed, "lever_pull"))
    assert LeverPullConfig.from_toml(path) == changed != LeverPullConfig()


@pytest.mark.parametrize("text, message", [
    ("[lever_pull]\nreward = 'shaped'\n", "reward"),
    ("[lever_pull]\ngrip_chance = -1\n", "grip_chance"),
    ("[lever_pull]\nspeed = 3\n", "unknown \\[lever_pull\\] key"),
    ("[lever_pull.estimate]\nblur = 3\n", "unknown \\[lever_pull.estimate\\]"),
    ("[lever_pull\n", "not valid TOML"),
])
def test_a_bad_config_file_names_the_problem(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        LeverPullConfig.from_toml(path)
    with pytest.raises(ValueError, match="does not exist"):
        LeverPullConfig.from_toml(tmp_path / "missing.toml")


def test_random_obstacles_put_each_episode_among_a_new_scene_that_the_arm_and_the_filter_both_hold():
    from models.errors import InvalidValue
    from safety.wrapper import SafetyFilterWrapper

    env = SafetyFilterWrapper(LeverPullEnv(random_obstacles=True, max_episode_steps=5))
    centres = []
    for seed in (0, 1, 2, 0):
        env.reset(seed=seed)
        rig = env.unwrapped
        assert 3 <= len(rig.workspace.obstacles) <= 8
        assert rig.arm.workspace is rig.workspace and env.guard.model.workspace is rig.workspace
        assert rig.workspace.lever_x == pytest.approx(float(rig.arm.lever_base[0]))
        centres.append([o.center for o in rig.workspace.obstacles])
        for _ in range(5):
            env.step(env.action_space.sample())
    assert centres[0] != centres[1] != centres[2] and centres[3] == centres[0]  # drawn from the episode's seed
    env.close()
    with pytest.raises(InvalidValue, match="random_obstacles, not both"):
        LeverPullConfig(random_obstacles=True, scene="models/scenes/wall_left.toml")
    assert LeverPullEnv().workspace.obstacles == ()  # off by default
