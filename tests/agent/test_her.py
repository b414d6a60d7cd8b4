import copy
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))  # point_env, the tests' own goal environment

from agent.evaluation import evaluate  # noqa: E402
from agent.her import DDPG, NETWORKS, EpisodeBuffer, HerConfig, Normalizer  # noqa: E402
from agent.policy import Policy, wilson_interval  # noqa: E402
from agent.train import TrainOptions, train  # noqa: E402
from models.errors import InvalidValue  # noqa: E402
from sim.lever_pull import LeverPullEnv  # noqa: E402


def test_normalizer_statistics_clip_and_std_floor():
    norm = Normalizer(2, clip_obs=200.0, clip_range=5.0, std_floor=0.01)
    data = np.column_stack([np.random.default_rng(0).normal(3.0, 2.0, 10_000), np.full(10_000, 7.0)])
    norm.update(data)
    np.testing.assert_allclose(norm.mean, [3.0, 7.0], atol=0.05)
    assert norm.std[0] == pytest.approx(2.0, abs=0.05) and norm.std[1] == pytest.approx(0.01)  # the floor
    assert norm(np.array([1e6, 7.0]))[0] == 5.0  # clipped twice: to clip_obs, then to the clip range
    norm.update(np.array([[1e9, 7.0]]))
    assert norm.mean[0] < 3.1  # an outlier enters clipped to clip_obs


def _dense_episode_in_buffer(steps: int) -> tuple[LeverPullEnv, EpisodeBuffer]:
    """One LeverPull episode of random actions (dense reward, which reads the step infos), stored."""
    env = LeverPullEnv(reward="dense", max_episode_steps=steps)
    obs, _ = env.reset(seed=0)
    episode = {"obs": [obs["observation"]], "achieved": [obs["achieved_goal"]], "goal": [], "action": [],
               "info": {"ee_lever_distance": []}}
    for _ in range(steps):
        episode["goal"].append(obs["desired_goal"])
        action = env.action_space.sample()
        obs, _, _, _, info = env.step(action)
        episode["obs"].append(obs["observation"])
        episode["achieved"].append(obs["achieved_goal"])
        episode["action"].append(action)
        episode["info"]["ee_lever_distance"].append(info["ee_lever_distance"])
    batch_episode = {k: np.asarray(v)[None] for k, v in episode.items() if k != "info"}
    batch_episode["info"] = {k: np.asarray(v)[None] for k, v in episode["info"].items()}
    dims = {"observation": len(LeverPullEnv.observation_names), "goal": 1, "action": 4}
    buffer = EpisodeBuffer(4, steps, dims, ["ee_lever_distance"])
    buffer.store(batch_episode)
    return env, buffer


def _reward(env: LeverPullEnv, buffer: EpisodeBuffer, t: int, goal: np.ndarray) -> float:
    """The reward of the buffer's transition t toward `goal`, as the env computes it."""
    return env.compute_reward(buffer.achieved[0, t + 1], goal, {"ee_lever_distance": buffer.info["ee_lever_distance"][0, t]})


def _step_of(buffer: EpisodeBuffer, obs: np.ndarray) -> int:
    return int(np.flatnonzero(np.all(buffer.obs[0, :-1] == obs, axis=1))[0])


def test_relabelled_rewards_match_compute_reward():
    env, buffer = _dense_episode_in_buffer(6)
    batch = buffer.sample(500, replay_k=4, compute_reward=env.compute_reward, rng=np.random.default_rng(1))
    relabelled = 0
    for i in range(500):
        t = _step_of(buffer, batch["obs"][i])
        assert batch["reward"][i] == pytest.approx(_reward(env, buffer, t, batch["goal"][i]))
        assert batch["return"][i] == batch["reward"][i] and batch["discount"][i] == 1.0  # one step, gamma 1
        np.testing.assert_array_equal(batch["next_obs"][i], buffer.obs[0, t + 1])
        relabelled += not np.array_equal(batch["goal"][i], buffer.goal[0, t])
        future = buffer.achieved[0, t + 1:]
        assert np.array_equal(batch["goal"][i], buffer.goal[0, t]) or any(np.array_equal(batch["goal"][i], f)
                                                                          for f in future)
    assert 0.7 < relabelled / 500 < 0.9  # k = 4: 80 % of the goals come from later in the episode


def test_n_step_returns_sum_the_discounted_rewards_up_to_the_episodes_end():
    env, buffer = _dense_episode_in_buffer(6)
    gamma = 0.9
    batch = buffer.sample(300, replay_k=4, compute_reward=env.compute_reward, rng=np.random.default_rng(2),
                          steps=3, gamma=gamma)
    cut_short = 0
    for i in range(300):
        t = _step_of(buffer, batch["obs"][i])
        taken = min(3, 6 - t)
        expected = sum(gamma ** k * _reward(env, buffer, t + k, batch["goal"][i]) for k in range(taken))
        assert batch["return"][i] == pytest.approx(expected)
        assert batch["reward"][i] == pytest.approx(_reward(env, buffer, t, batch["goal"][i]))
        assert batch["discount"][i] == pytest.approx(gamma ** taken)
        np.testing.assert_array_equal(batch["next_obs"][i], buffer.obs[0, t + taken])
        cut_short += taken < 3
    assert 0 < cut_short < 300  # both kinds were drawn: steps 4 and 5 reach the end before three rewards


def test_targets_are_clipped_to_the_return_range():
    agent = DDPG({"observation": 2, "goal": 2, "action": 2}, HerConfig(clip_return=3.0))
    batch = {"obs": np.zeros((8, 2)), "next_obs": np.zeros((8, 2)), "goal": np.zeros((8, 2)),
             "action": np.zeros((8, 2)), "reward": np.full(8, -10.0), "return": np.full(8, -10.0),
             "discount": np.full(8, 0.98)}
    critic_loss, _, _, _ = agent.update(batch)
    # with the critic near 0 and targets clipped to -3, the loss is about 9, not 100
    assert 4.0 < critic_loss < 16.0


def test_training_improves_on_a_generic_goal_environment(tmp_path):
    config = HerConfig(epochs=5, cycles=10, batches=30, batch_size=64, num_envs=1, episodes_per_cycle=2,
                       test_episodes=20, buffer_episodes=500, seed=7)
    policy, history = train(TrainOptions("test/PointReach-v0", config, env_module="point_env"))
    _, barely = train(TrainOptions("test/PointReach-v0", replace(config, epochs=1, cycles=1, batches=1), env_module="point_env"))
    # the last two epochs' mean: one epoch's 20 test episodes swing by 0.1-0.2 with the run's
    # floating-point arithmetic, which differs between machines
    late = np.mean([h["test_success"] for h in history[-2:]])
    assert late >= 0.7 and late >= barely[0]["test_success"] + 0.3  # against the same net after one update
    policy.save(tmp_path / "point")
    loaded = Policy.load(tmp_path / "point.json")
    obs = {"observation": np.array([0.2, -0.1]), "desired_goal": np.array([0.5, 0.5]),
           "achieved_goal": np.array([0.2, -0.1])}
    np.testing.assert_allclose(loaded.act(obs), policy.act(obs), atol=1e-6)
    result = evaluate(loaded, 20, seed=100)
    assert result["success_rate"] >= 0.6 and result["episodes"] == 20 and len(result["ci95"]) == 2
    assert evaluate(loaded, 20, seed=100, workers=3)["successes"] == result["successes"]  # the same episodes, shared out


def test_a_policy_refuses_an_environment_with_another_layout(tmp_path):
    config = HerConfig(epochs=1, cycles=1, batches=1, num_envs=1, test_episodes=1, buffer_episodes=10)
    policy, _ = train(TrainOptions("test/PointReach-v0", config, env_module="point_env"))
    with pytest.raises(ValueError, match="observation: policy 2, environment 10"):
        policy.check_env(LeverPullEnv())


def test_loading_needs_the_files(tmp_path):
    with pytest.raises(ValueError, match="no policy file"):
        Policy.load(tmp_path / "missing")


def test_wilson_interval():
    low, high = wilson_interval(29, 30)
    assert low == pytest.approx(0.833, abs=0.002) and high == pytest.approx(0.994, abs=0.002)
    assert wilson_interval(0, 10)[0] == 0.0


@pytest.mark.parametrize("average_epochs", [0, 2])
def test_a_resumed_run_continues_exactly_where_it_stopped(tmp_path, average_epochs):
    config = HerConfig(epochs=4, cycles=3, batches=5, num_envs=1, episodes_per_cycle=1, test_episodes=3,
                       buffer_episodes=50, seed=3, average_epochs=average_epochs)
    straight, straight_history = train(TrainOptions("test/PointReach-v0", config, env_module="point_env"))
    from dataclasses import replace

    train(TrainOptions("test/PointReach-v0", replace(config, epochs=2), env_module="point_env", state_dir=tmp_path / "state"))
    resumed, resumed_history = train(TrainOptions("test/PointReach-v0", config, env_module="point_env",
                                                  state_dir=tmp_path / "state", resume=True))
    assert [h["test_success"] for h in resumed_history] == [h["test_success"] for h in straight_history]
    assert [h["epoch"] for h in resumed_history] == [1, 2, 3, 4]
    for a, b in zip(straight.actor.parameters(), resumed.actor.parameters()):
        assert torch.allclose(a, b, atol=1e-6)
    with pytest.raises(ValueError, match="nothing to resume"):
        train(TrainOptions("test/PointReach-v0", config, env_module="point_env", state_dir=tmp_path / "empty", resume=True))
    saved = torch.load(tmp_path / "state" / "agent.pt", weights_only=True)
    saved.pop("adam")  # as a state of torch's optimisers has it
    torch.save(saved, tmp_path / "state" / "agent.pt")
    with pytest.raises(ValueError, match="holds torch's optimisers"):
        train(TrainOptions("test/PointReach-v0", config, env_module="point_env", state_dir=tmp_path / "state", resume=True))


def _linear_in_action(critic: torch.nn.Module, inputs: int, slope: float) -> None:
    """Set an MLP critic to Q = slope * sum(action + 1): its ReLUs pass the action (in [-1, 1]) through."""
    linears = [m for m in critic.net if isinstance(m, torch.nn.Linear)]
    actions = linears[0].in_features - inputs
    with torch.no_grad():
        for i, linear in enumerate(linears):
            linear.weight.zero_()
            linear.bias.zero_()
            if i == 0:
                linear.weight[range(actions), range(inputs, inputs + actions)] = 1.0
                linear.bias[:actions] = 1.0
            elif i < len(linears) - 1:
                linear.weight[range(actions), range(actions)] = 1.0
            else:
                linear.weight[0, :actions] = slope


@pytest.mark.parametrize("slope, imitates", [(0.5, True), (-0.5, False)])
def test_the_actor_imitates_demonstrations_only_where_the_critic_rates_them_higher(slope, imitates):
    """The critic held fixed (no learning rate) and linear in the action: rising, it rates the
    expert's 0.8 above the actor's first actions (near 0); falling, below them."""
    agent = DDPG({"observation": 2, "goal": 2, "action": 2}, HerConfig(action_l2=0.0, lr_critic=0.0, seed=1))
    for critic in (agent.critic, agent.critic_target):
        _linear_in_action(critic, 4, slope)
    obs = np.random.default_rng(0).normal(size=(64, 2))
    batch = {"obs": obs, "next_obs": obs, "goal": np.zeros((64, 2)), "action": np.zeros((64, 2)),
             "reward": np.zeros(64), "return": np.zeros(64), "discount": np.full(64, 0.98)}
    demo = {**batch, "action": np.full((64, 2), 0.8)}
    before = np.abs(agent.act(obs, batch["goal"]) - 0.8).mean()
    kept = [agent.update(batch, demo)[3] for _ in range(60)]
    after = np.abs(agent.act(obs, batch["goal"]) - 0.8).mean()
    if imitates:  # the expert's 0.8 ranks above the actor's actions: the actor takes it up
        assert kept[0] > 0.9 and after < 0.2 < before
    else:  # ranked below: imitation is filtered out, and the critic alone pulls the actor away from 0.8
        assert max(kept) < 0.1 and after > before


def test_demonstrations_keep_only_the_experts_successes():
    from agent.demonstrations import demonstrations

    demos = demonstrations("test/PointReach-v0", {}, "point_env:StraightToGoal", episodes=5, seed=3)
    assert len(demos) == 5 and all(d["success"][0] == 1.0 for d in demos)
    assert demos[0]["action"].shape == (1, 15, 2)
    with pytest.raises(ValueError, match="the expert succeeded in 0 of 4 episodes"):
        demonstrations("test/PointReach-v0", {}, "point_env:StandStill", episodes=2, seed=3)


def test_demonstrations_in_two_processes_are_the_same_however_they_run():
    from agent.demonstrations import demonstrations

    runs = [demonstrations("test/PointReach-v0", {}, "point_env:StraightToGoal", episodes=5, seed=3,
                           env_module="point_env", workers=2) for _ in range(2)]
    assert len(runs[0]) == 5
    goals = [[float(d["goal"][0, 0, 0]) for d in run] for run in runs]
    assert goals[0] == goals[1] and len(set(goals[0])) == 5  # five different episodes, in one order
    with pytest.raises(ValueError, match="succeeded in 0 of 4 episodes"):  # 2 tries for each of 2, in 2 workers
        demonstrations("test/PointReach-v0", {}, "point_env:StandStill", episodes=2, seed=3, env_module="point_env",
                       workers=2)


def test_training_with_demonstrations_records_the_expert(tmp_path):
    config = HerConfig(epochs=1, cycles=3, batches=5, batch_size=32, num_envs=1, test_episodes=4,
                       buffer_episodes=50, demo_episodes=4, demo_batch_size=16, seed=2)
    policy, history = train(TrainOptions("test/PointReach-v0", config, env_module="point_env", expert="point_env:StraightToGoal"))
    assert policy.meta["expert"] == "point_env:StraightToGoal" and policy.meta["config"]["demo_episodes"] == 4
    assert 0.0 <= history[-1]["demo_kept"] <= 1.0
    with pytest.raises(ValueError, match="demo_episodes needs an expert"):
        train(TrainOptions("test/PointReach-v0", config, env_module="point_env"))
    with pytest.raises(ValueError, match="cannot load the expert 'point_env:Nobody'"):
        train(TrainOptions("test/PointReach-v0", config, env_module="point_env", expert="point_env:Nobody"))


def test_bench_agent_runs_both_learners_to_the_target_on_a_generic_env():
    from mimir.bench.agent import benchmark, format_table

    config = HerConfig(epochs=4, cycles=10, batches=30, batch_size=64, num_envs=1, episodes_per_cycle=2,
                       test_episodes=10, seed=4)
    figures = benchmark("test/PointReach-v0", {}, "point_env", config, target=0.5)
    for who in ("mimir", "sb3"):
        run = figures[who]
        assert 1 <= run["epochs"] <= 4
        steps = [h["env_steps"] for h in run["history"]]
        assert steps == sorted(steps) and steps[0] == 10 * 2 * 15  # one epoch: 10 cycles of 2 15-step episodes
        assert run["reached"] == (run["history"][-1]["test_success"] >= 0.5)
    if figures["mimir"]["reached"]:
        assert figures["sb3_over_mimir"]["env_steps"] == figures["sb3"]["env_steps"] / figures["mimir"]["env_steps"]
    expected = "SB3 / mimir" if figures["mimir"]["reached"] else "mimir did not reach 50% test success"
    assert expected in format_table(figures)


def test_bench_agent_stops_each_learner_after_the_epoch_past_its_wall_clock_budget():
    from mimir.bench.agent import benchmark, format_table

    config = HerConfig(epochs=5, cycles=2, batches=2, batch_size=16, num_envs=1, episodes_per_cycle=2,
                       test_episodes=2, seed=1)
    figures = benchmark("test/PointReach-v0", {}, "point_env", config, target=1.01, budget_s=1e-3)
    assert figures["mimir"]["epochs"] == figures["sb3"]["epochs"] == 1  # an unreachable target, one epoch each
    assert figures["budget_s"] == 1e-3 and "5 epochs or 0 min" in format_table(figures)


def test_bench_agent_runs_sb3_alone_on_subprocess_envs_of_a_module_registered_env():
    from mimir.bench.agent import benchmark, format_table

    # SB3's SubprocVecEnv starts fresh interpreters: they must register the env themselves
    config = HerConfig(epochs=1, cycles=1, batches=2, batch_size=16, num_envs=2, episodes_per_cycle=2,
                       test_episodes=2, seed=2)
    figures = benchmark("test/PointReach-v0", {}, "point_env", config, target=1.01, learners=("sb3",))
    assert "mimir" not in figures and figures["sb3"]["history"][0]["env_steps"] == 2 * 15
    assert "SB3 / mimir" not in format_table(figures)
    with pytest.raises(ValueError, match="learners must be among mimir, sb3"):
        benchmark("test/PointReach-v0", {}, "point_env", config, learners=("ppo",))


def test_mimir_train_learns_from_demonstrations_and_stops_at_the_target(tmp_path, capsys):
    from mimir.cli import main

    out = tmp_path / "point"
    assert main(["train", "--env", "test/PointReach-v0", "--env-module", "point_env", "--epochs", "5",
                 "--cycles", "2", "--demo-episodes", "3", "--expert", "point_env:StraightToGoal", "--until", "0.0",
                 "--keep-epochs", "--out", str(out)]) == 0
    assert (tmp_path / "point.e1.pt").exists() and (tmp_path / "point.e1.json").exists()
    assert Policy.load(tmp_path / "point.e1").meta["history"][-1]["epoch"] == 1
    policy = Policy.load(out)
    assert policy.meta["expert"] == "point_env:StraightToGoal"
    assert len(policy.meta["history"]) == 1  # any success reaches 0.0: one epoch
    progress = capsys.readouterr().err
    assert "nan" not in progress and "reward       -" in progress  # no test yet: a dash, not nan
    assert progress.startswith("recording 3 demonstrations of point_env:StraightToGoal")


def test_the_policy_tested_and_saved_averages_the_actor_over_the_last_epochs():
    from agent.her import Actor
    from agent.train import EpochActors

    meta = {"env_id": "test/PointReach-v0", "layout": {}, "hidden": 8, "layers": 1, "clip_obs": 200.0, "clip_range": 5.0}
    normalizers = {"obs_mean": np.zeros(2), "obs_std": np.ones(2), "goal_mean": np.zeros(2), "goal_std": np.ones(2)}
    live = Actor(4, 2, 8, 1)
    snapshot = lambda actor=None: Policy(live if actor is None else actor, normalizers, meta)  # noqa: E731
    kept = EpochActors(2)
    assert kept.policy(snapshot).actor is live  # nothing kept yet: the actor as it stands
    ends = []
    for epoch in range(3):
        with torch.no_grad():
            for parameter in live.parameters():
                parameter.normal_()
        ends.append({k: v.clone() for k, v in live.state_dict().items()})
        kept.keep(live)
    with torch.no_grad():
        for parameter in live.parameters():  # moved on since: the kept actors are copies
            parameter.zero_()
    averaged = kept.policy(snapshot)
    for name, value in averaged.actor.state_dict().items():
        assert torch.allclose(value, (ends[1][name] + ends[2][name]) / 2)  # the last two epochs only
    assert averaged.meta["averaged"] == 2
    assert EpochActors(0).policy(snapshot).actor is live
    never = EpochActors(0)
    never.keep(live)
    assert never.policy(snapshot).actor is live


def test_average_takes_the_mean_of_the_actor_weights(tmp_path, untrained_policy):
    from agent.policy import average

    first, second = Policy.load(untrained_policy("a", {})), Policy.load(untrained_policy("b", {}))
    mean = average([first, second])
    for name, value in mean.actor.state_dict().items():
        expected = (first.actor.state_dict()[name] + second.actor.state_dict()[name]) / 2
        assert torch.allclose(value, expected)
    obs = {"observation": np.linspace(-1, 1, 10), "desired_goal": np.array([0.3])}
    assert mean.act(obs).shape == (4,)
    second.meta["hidden"] = 16
    with pytest.raises(ValueError, match="differ in \\['hidden'\\]"):
        average([first, second])


def test_a_training_recipe_sets_everything_and_flags_override_it(tmp_path):
    from mimir.cli import main

    recipe = tmp_path / "recipe.toml"
    recipe.write_text('[training]\nenv = "test/PointReach-v0"\nenv_module = "point_env"\n'
                      "[her]\nepochs = 1\ncycles = 3\nbatches = 2\nbatch_size = 16\nnum_envs = 1\ntest_episodes = 2\n"
                      "buffer_episodes = 20\nseed = 5\n")
    out = tmp_path / "point"
    assert main(["train", "--config", str(recipe), "--cycles", "1", "--out", str(out)]) == 0
    used = Policy.load(out).meta["recipe"]
    assert used["file"] == str(recipe) and used["env"] == "test/PointReach-v0"
    assert used["her"]["cycles"] == 1 and used["her"]["batch_size"] == 16 and used["her"]["seed"] == 5
    recipe.write_text("[her]\nepochs = 2.5\n")
    assert main(["train", "--config", str(recipe), "--out", str(out)]) == 2
    recipe.write_text("[her]\nlearning_speed = 3\n")
    assert main(["train", "--config", str(recipe), "--out", str(out)]) == 2


def test_the_shipped_recipe_reads(shipped_recipe):
    args = shipped_recipe("lever_pull.toml")
    assert args.env_kwargs == {"safety_filter": True, "max_episode_steps": 200} and args.her.seed == 1
    assert args.her.epochs == 300 and args.her.overlap_rollouts
    # a flag turns off what the recipe turns on (Ray's workers cannot overlap the updates)
    assert not shipped_recipe("lever_pull.toml", "--no-overlap-rollouts").her.overlap_rollouts


def test_the_varied_recipe_is_the_shipped_one_on_rigs_of_the_robustness_bench_s_spread(shipped_recipe):
    from sim.lever_pull import LeverPullConfig
    from sim.variation import WIDE

    shipped, varied = shipped_recipe("lever_pull.toml"), shipped_recipe("lever_pull_varied.toml")
    assert LeverPullConfig.from_table({"variation": varied.env_kwargs["variation"]}).variation == WIDE
    assert {k: v for k, v in varied.env_kwargs.items() if k != "variation"} == shipped.env_kwargs
    assert varied.her == shipped.her


@pytest.mark.parametrize("batches, target_updates", [(40, 1), (200, 5), (7, 3), (5, 5)])
def test_the_target_networks_move_evenly_through_a_cycle_and_after_its_last_update(batches, target_updates):
    from agent.train import _targets_due

    config = HerConfig(batches=batches, target_updates=target_updates)
    due = [update for update in range(batches) if _targets_due(update, config)]
    assert len(due) == target_updates and due[-1] == batches - 1
    gaps = np.diff([-1] + due)
    assert gaps.max() - gaps.min() <= 1


def test_more_target_updates_than_updates_is_refused():
    with pytest.raises(ValueError, match="target_updates \\(41\\) must not exceed batches \\(40\\)"):
        HerConfig(target_updates=41)


def _constant_buffer(action: float, dims: dict) -> EpisodeBuffer:
    buffer = EpisodeBuffer(2, 5, dims, [])
    buffer.store({"obs": np.full((1, 6, dims["observation"]), 3.0), "achieved": np.zeros((1, 6, dims["goal"])),
                  "goal": np.zeros((1, 5, dims["goal"])), "action": np.full((1, 5, dims["action"]), action), "info": {}})
    return buffer


def test_a_cycles_batches_are_drawn_at_once_normalised_with_their_demonstrations_last():
    from agent.train import _cycle_batches

    dims = {"observation": 2, "goal": 1, "action": 2}
    config = HerConfig(batches=4, batch_size=8, demo_batch_size=3)
    agent = DDPG(dims, config)
    agent.obs_norm.update(np.array([[1.0, 1.0], [3.0, 3.0]]))  # mean 2, std 1: the stored obs 3 becomes 1
    reward = lambda achieved, goal, info: -np.ones(len(goal))  # noqa: E731
    batches, mean_reward = _cycle_batches(agent, _constant_buffer(-0.5, dims), _constant_buffer(0.5, dims), config,
                                          reward, np.random.default_rng(0))
    assert len(batches) == 4 and mean_reward == -1.0
    for batch in batches:
        assert all(len(column) == 11 for column in batch.values())
        assert np.all(batch["action"][:8] == -0.5) and np.all(batch["action"][8:] == 0.5)
        np.testing.assert_allclose(batch["x"][:, :2], np.ones((11, 2)))


def _autograd_update(actor, critic, actor_target, critic_target, optimisers, batch, config, demos):
    """DDPG's update written plainly in torch, its gradients by autograd: the reference for agent.arrays."""
    x, x_next, action = (torch.from_numpy(batch[key]) for key in ("x", "x_next", "action"))
    with torch.no_grad():
        next_q = critic_target(x_next, actor_target(x_next))
        target = (torch.from_numpy(batch["return"]) + torch.from_numpy(batch["discount"]) * next_q)
        target = target.clamp(-config.clip_return, 0.0)
    q = critic(x, action)
    critic_loss = (q - target).pow(2).mean()
    chosen = actor(x)
    frozen = copy.deepcopy(critic).requires_grad_(False)  # the actor's loss moves the actor alone
    q_chosen = frozen(x, chosen)
    actor_loss = -q_chosen.mean() + config.action_l2 * chosen.pow(2).mean()
    if demos:
        better = (q.detach()[-demos:] > q_chosen.detach()[-demos:]).float()
        actor_loss = actor_loss + config.bc_weight * (
            better * (chosen[-demos:] - action[-demos:]).pow(2).sum(-1, keepdim=True)).mean()
    for optimiser in optimisers:
        optimiser.zero_grad()
    (critic_loss + actor_loss).backward()
    for optimiser in optimisers:
        optimiser.step()


@pytest.mark.parametrize("demos", [0, 16])
def test_the_numpy_update_gives_the_weights_autograd_and_torchs_adam_give(demos):
    config = HerConfig(hidden=32, lr_actor=1e-3, lr_critic=3e-3, action_l2=0.5, clip_return=5.0)
    agent = DDPG({"observation": 5, "goal": 2, "action": 3}, config)
    nets = [copy.deepcopy(getattr(agent, name)) for name in NETWORKS]
    optimisers = [torch.optim.Adam(nets[0].parameters(), lr=config.lr_actor),
                  torch.optim.Adam(nets[1].parameters(), lr=config.lr_critic)]
    rng = np.random.default_rng(4)
    for update in range(12):
        batch = {"x": rng.normal(size=(48, 7)), "x_next": rng.normal(size=(48, 7)),
                 "action": rng.uniform(-1, 1, (48, 3)), "return": -rng.uniform(0, 3, (48, 1)),
                 "discount": np.full((48, 1), 0.98 ** 3)}
        batch = {key: value.astype(np.float32) for key, value in batch.items()}
        agent.step(batch, demos)
        _autograd_update(*nets, optimisers, batch, config, demos)
        if update % 4 == 3:
            agent.update_targets()
            with torch.no_grad():
                for net, target in ((nets[0], nets[2]), (nets[1], nets[3])):
                    for p, p_target in zip(net.parameters(), target.parameters()):
                        p_target.mul_(config.polyak).add_((1 - config.polyak) * p)
    for name, reference in zip(NETWORKS, nets):
        for ours, theirs in zip(getattr(agent, name).parameters(), reference.parameters()):
            torch.testing.assert_close(ours, theirs, rtol=1e-4, atol=1e-6)
    moved = sum(float((a - b).abs().sum()) for a, b in zip(agent.actor.state_dict().values(), nets[2].state_dict().values()))
    assert moved > 0.01  # the actor did learn away from its targets


def test_the_torch_and_the_compiled_forward_passes_of_the_actor_agree():
    """The learner acts through torch (DDPG.act), a saved policy through agent.arrays.act."""
    config = HerConfig(hidden=32, layers=3, seed=5)
    agent = DDPG({"observation": 10, "goal": 1, "action": 4}, config)
    rng = np.random.default_rng(0)
    agent.obs_norm.update(rng.normal(2.0, 3.0, (500, 10)))
    agent.goal_norm.update(rng.normal(-1.0, 0.5, (500, 1)))
    with torch.no_grad():
        for parameter in agent.actor.parameters():  # weights large enough to drive tanh out of its linear part
            parameter.normal_(0.0, 0.5)
    normalizers = {"obs_mean": agent.obs_norm.mean, "obs_std": agent.obs_norm.std,
                   "goal_mean": agent.goal_norm.mean, "goal_std": agent.goal_norm.std}
    policy = Policy(copy.deepcopy(agent.actor), normalizers, {"clip_obs": config.clip_obs, "clip_range": config.clip_range})
    obs, goal = rng.normal(2.0, 10.0, (256, 10)), rng.normal(-1.0, 2.0, (256, 1))
    compiled = policy.act({"observation": obs, "desired_goal": goal})
    inputs = np.concatenate([agent.obs_norm(obs), agent.goal_norm(goal)], axis=-1)
    with torch.no_grad():  # the same arithmetic in the same precision: the two passes are one function
        in_float64 = copy.deepcopy(agent.actor).double()(torch.from_numpy(inputs)).numpy()
    assert np.abs(in_float64).max() > 0.99 and np.abs(in_float64).min() < 0.5  # saturated and linear actions
    np.testing.assert_allclose(compiled, in_float64, atol=1e-6, rtol=0)
    # the learner's own pass runs in float32: its rounding, at these large weights, stays below 1e-4
    np.testing.assert_allclose(compiled, agent.act(obs, goal), atol=1e-4, rtol=0)


def test_a_replay_buffer_larger_than_half_the_machine_is_refused_before_memory_is_taken():
    from agent.her import EpisodeBuffer

    with pytest.raises(InvalidValue, match="would take .* GiB, more than 50% of this machine's"):
        EpisodeBuffer(1_000_000, 10_000, {"observation": 30, "goal": 1, "action": 4}, ["collision"])
    assert EpisodeBuffer(10, 5, {"observation": 3, "goal": 1, "action": 2}, []).obs.shape == (10, 6, 3)


def test_resuming_with_other_network_or_buffer_sizes_is_one_line(tmp_path):
    config = HerConfig(epochs=1, cycles=1, batches=2, num_envs=1, episodes_per_cycle=2, test_episodes=1,
                       buffer_episodes=50, seed=3, hidden=16, layers=2)
    state = tmp_path / "state"
    train(TrainOptions("test/PointReach-v0", config, env_module="point_env", state_dir=state))
    for changes, message in ((dict(hidden=32), "another network \\(2 hidden layers of 16\\) than the one asked for "
                                               "\\(2 hidden layers of 32\\)"),
                             (dict(layers=3), "another network"),
                             (dict(buffer_episodes=1), "holds 2 episodes, more than buffer_episodes 1")):
        with pytest.raises(InvalidValue, match=message):
            train(TrainOptions("test/PointReach-v0", replace(config, epochs=2, **changes), env_module="point_env",
                               state_dir=state, resume=True))


def test_an_env_step_budget_stops_training_at_the_end_of_the_epoch_that_reaches_it():
    config = HerConfig(epochs=10, cycles=2, batches=2, num_envs=1, episodes_per_cycle=1, test_episodes=1,
                       buffer_episodes=50, seed=3)
    _, full = train(TrainOptions("test/PointReach-v0", replace(config, epochs=1), env_module="point_env"))
    per_epoch = full[-1]["env_steps"]
    _, history = train(TrainOptions("test/PointReach-v0", config, env_module="point_env",
                                    env_steps=2 * per_epoch + 1))
    assert [h["env_steps"] for h in history] == [per_epoch, 2 * per_epoch, 3 * per_epoch]
