import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))  # point_env, the tests' own goal environment

from agent.arrays import tqc_step, tqc_target  # noqa: E402
from agent.config import LOG_STD_RANGE, HerConfig  # noqa: E402
from agent.policy import Policy  # noqa: E402
from agent.tqc import TQC  # noqa: E402
from agent.train import TrainOptions, train  # noqa: E402
from models.errors import InvalidValue  # noqa: E402

DIMS = {"observation": 2, "goal": 2, "action": 2}
POINT = {"observation": np.array([[0.2, -0.1]]), "desired_goal": np.array([[0.5, 0.5]]),
         "achieved_goal": np.array([[0.2, -0.1]])}


def squashed_sample(outputs: torch.Tensor, noise: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The reference in torch: an action drawn through tanh from an actor's outputs (each action's
    mean, then its log std) with the standard normal `noise`, and its log-probability by torch's
    Normal and the change of variables through tanh."""
    actions = noise.shape[1]
    mean, log_std = outputs[:, :actions], outputs[:, actions:].clamp(*LOG_STD_RANGE)
    raw = mean + noise * log_std.exp()
    action = torch.tanh(raw)
    log_prob = torch.distributions.Normal(mean, log_std.exp()).log_prob(raw) - torch.log(1.0 - action ** 2 + 1e-12)
    return action, log_prob.sum(dim=1)


def _batch(rows: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"x": rng.standard_normal((rows, 4)).astype(np.float32), "x_next": rng.standard_normal((rows, 4)).astype(np.float32),
            "action": rng.uniform(-1, 1, (rows, 2)).astype(np.float32),
            "return": -rng.random((rows, 1)).astype(np.float32), "discount": np.full((rows, 1), 0.98, np.float32)}


def test_tqc_learns_a_generic_goal_environment_and_saves_a_plain_policy(tmp_path):
    config = HerConfig(algorithm="tqc", epochs=5, cycles=10, batches=30, batch_size=64, num_envs=1,
                       episodes_per_cycle=2, test_episodes=20, buffer_episodes=500, random_eps=0.0, target_updates=10, seed=1)
    policy, history = train(TrainOptions("test/PointReach-v0", config, env_module="point_env"))
    _, barely = train(TrainOptions("test/PointReach-v0", replace(config, epochs=1, cycles=1, batches=1, target_updates=1),
                                   env_module="point_env"))
    late = np.mean([h["test_success"] for h in history[-2:]])
    assert late >= 0.7 and late >= barely[0]["test_success"] + 0.3
    policy.save(tmp_path / "point")
    loaded = Policy.load(tmp_path / "point")  # the same files as DDPG's: the actor's mean alone
    assert loaded.sampling is None and loaded.meta["config"]["algorithm"] == "tqc"
    np.testing.assert_allclose(loaded.act(POINT), policy.act(POINT), atol=1e-6)


def test_the_policy_is_the_tanh_of_the_actors_mean_and_explores_by_its_spread():
    agent = TQC(DIMS, HerConfig(algorithm="tqc", hidden=8, layers=1))
    last = agent.policy_net[-1]
    with torch.no_grad():  # log std of the second action's row: -5 (the floor), the first's +1
        last.weight[2:].zero_()
        last.bias[2:] = torch.tensor([1.0, -5.0])
    policy = Policy(agent.actor, {"obs_mean": np.zeros(2), "obs_std": np.ones(2), "goal_mean": np.zeros(2),
                                  "goal_std": np.ones(2)}, {"clip_obs": 200.0, "clip_range": 5.0},
                    sampling=agent.sampling_weights())
    mean = policy.act(POINT)[0]
    np.testing.assert_allclose(mean, agent.act(POINT["observation"], POINT["desired_goal"])[0], atol=1e-6)
    rng = np.random.default_rng(0)
    drawn = np.array([policy.sample(POINT, rng)[0] for _ in range(2000)])
    raw = np.arctanh(np.clip(drawn, -1 + 1e-7, 1 - 1e-7))
    assert raw[:, 0].std() == pytest.approx(np.e, rel=0.1)  # exp(1)
    assert raw[:, 1].std() == pytest.approx(np.exp(-5.0), rel=0.1)
    assert np.arctanh(mean[1]) == pytest.approx(raw[:, 1].mean(), abs=0.01)


def test_the_compiled_squashed_sample_is_the_density_of_the_drawn_action():
    from agent.arrays import squash

    outputs = np.array([[0.3, -0.5, 1.5, 4.0], [-2.0, 1.0, 0.0, -9.0]], dtype=np.float32)  # log stds 4, -9: clamped
    noise = np.random.default_rng(0).standard_normal((2, 2)).astype(np.float32)
    drawn, log_prob, std, clamped = squash(outputs, noise, *LOG_STD_RANGE)
    action, expected = squashed_sample(torch.from_numpy(outputs), torch.from_numpy(noise))
    np.testing.assert_allclose(drawn, action.numpy(), atol=1e-6)
    np.testing.assert_allclose(log_prob, expected.numpy(), atol=1e-4)
    np.testing.assert_array_equal(clamped, [[False, True], [False, True]])
    np.testing.assert_allclose(std, np.exp(np.clip(outputs[:, 2:], *LOG_STD_RANGE)), rtol=1e-6)


def test_tqc_targets_drop_the_highest_atoms_of_each_critic():
    agent = TQC(DIMS, HerConfig(algorithm="tqc", hidden=8, layers=1, critics=3, quantiles=20, drop_quantiles=5))
    atoms = torch.linspace(-1.0, 0.0, 20)
    with torch.no_grad():  # each target critic gives the same 20 atoms, whatever its input
        for net in agent.target_nets:
            net[-1].weight.zero_()
            net[-1].bias[:] = atoms
    batch = _batch(4)
    target = tqc_target(agent.actor_layers.net, tuple(t.net for t in agent.target_layers), batch["x_next"],
                        np.full((4, 1), -0.5, np.float32), np.full((4, 1), 0.5, np.float32),
                        np.zeros((4, 2), np.float32), np.float32(0.0), agent.kept_atoms)
    assert target.shape == (4, 3 * 15)  # 3 critics' atoms pooled, 3 x 5 of the highest dropped
    kept = -0.5 + 0.5 * atoms[:15].repeat_interleave(3)
    np.testing.assert_allclose(target, kept.expand(4, -1).numpy(), atol=1e-6)


def test_tqcs_compiled_gradients_are_those_of_its_losses():
    """The compiled update's gradients against torch's autograd of TQC's losses, the same weights and draws."""
    config = HerConfig(algorithm="tqc", hidden=16, layers=2, critics=2, quantiles=5, drop_quantiles=1,
                       lr_actor=0.0, lr_critic=0.0)  # steps of 0: the gradients stay to be read
    agent = TQC(DIMS, config)
    batch = _batch(32, seed=4)
    batch["return"] *= 5.0  # errors on both sides of the Huber loss's kink
    noise = np.random.default_rng(5).standard_normal((2, 32, 2)).astype(np.float32)
    alpha = 0.3
    _, actor_loss, _, _ = tqc_step(agent.actor_layers, agent.critic_layers, agent.target_layers,
                                   (agent.adam["actor"], agent.adam["critics"]), batch, noise, alpha, agent.kept_atoms,
                                   1.0, True)
    x, x_next, action, returns, discount = (torch.from_numpy(batch[k]) for k in ("x", "x_next", "action", "return",
                                                                                 "discount"))
    with torch.no_grad():
        next_action, next_log_prob = squashed_sample(agent.policy_net(x_next), torch.from_numpy(noise[0]))
        atoms = torch.cat([net(torch.cat([x_next, next_action], 1)) for net in agent.target_nets], 1)
        target = returns + discount * (atoms.sort(dim=1).values[:, :agent.kept_atoms] - alpha * next_log_prob[:, None])
    taus = (torch.arange(5) + 0.5) / 5
    for net, layers in zip(agent.critic_nets, agent.critic_layers):
        error = target[:, None, :] - net(torch.cat([x, action], 1))[:, :, None]  # (rows, quantiles, kept)
        huber = torch.where(error.abs() <= 1.0, 0.5 * error ** 2, error.abs() - 0.5)
        loss = ((taus[None, :, None] - (error.detach() < 0).float()).abs() * huber).sum(dim=1).mean()
        expected = torch.autograd.grad(loss, list(net.parameters()))
        np.testing.assert_allclose(layers.grads, torch.cat([g.reshape(-1) for g in expected]).numpy(), atol=1e-5)
    drawn, log_prob = squashed_sample(agent.policy_net(x), torch.from_numpy(noise[1]))
    rated = torch.stack([net(torch.cat([x, drawn], 1)) for net in agent.critic_nets]).mean()
    loss = alpha * log_prob.mean() - rated
    expected = torch.autograd.grad(loss, list(agent.policy_net.parameters()))
    np.testing.assert_allclose(agent.actor_layers.grads, torch.cat([g.reshape(-1) for g in expected]).numpy(),
                               atol=1e-5)
    assert actor_loss == pytest.approx(float(loss.detach()), abs=1e-5)


def test_tqc_quantile_regression_recovers_a_distributions_quantiles():
    """Critics trained on returns drawn uniformly from [-20, 0] learn their quantiles (each atom i at
    (i + 0.5) / n of the way), the property TQC's truncation relies on (a spread well beyond the Huber
    loss's quadratic part, which alone would learn expectiles)."""
    config = HerConfig(algorithm="tqc", hidden=16, layers=1, quantiles=5, drop_quantiles=0, lr_critic=1e-2,
                       policy_delay=1000)
    agent = TQC(DIMS, config)
    with torch.no_grad():  # the target critics give exactly 0 and stay so: the target is the drawn return
        for net in agent.target_nets:
            for parameter in net.parameters():
                parameter.zero_()
    agent.log_alpha.values[:] = -30.0  # no entropy bonus
    rng = np.random.default_rng(0)
    for _ in range(2000):
        batch = _batch(64, int(rng.integers(1 << 30)))
        batch["return"] = -20.0 * rng.random((64, 1)).astype(np.float32)
        agent.step(batch)
    x = torch.from_numpy(_batch(200)["x"])
    atoms = torch.stack([net(torch.cat([x, torch.zeros(200, 2)], dim=1)) for net in agent.critic_nets]).mean(dim=(0, 1))
    torch.testing.assert_close(atoms, torch.tensor([-18.0, -14.0, -10.0, -6.0, -2.0]), atol=1.0, rtol=0)


def test_the_actor_and_temperature_update_every_policy_delay_updates():
    agent = TQC(DIMS, HerConfig(algorithm="tqc", hidden=8, layers=2, policy_delay=2))
    before, alpha = agent.actor_layers.values.copy(), agent.alpha
    stats = agent.step(_batch(32))  # the critics' update alone: the actor's comes every second
    assert np.array_equal(agent.actor_layers.values, before) and agent.alpha == alpha and np.isnan(stats.actor_loss)
    stats = agent.step(_batch(32, seed=1))
    assert np.isfinite(stats.actor_loss) and not np.array_equal(agent.actor_layers.values, before)
    assert agent.alpha != alpha


def test_a_resumed_tqc_run_continues_exactly_and_refuses_another_learners_state(tmp_path):
    config = HerConfig(algorithm="tqc", epochs=3, cycles=2, batches=5, num_envs=1, episodes_per_cycle=1,
                       test_episodes=3, buffer_episodes=50, seed=3, random_eps=0.0)
    straight, straight_history = train(TrainOptions("test/PointReach-v0", config, env_module="point_env"))
    train(TrainOptions("test/PointReach-v0", replace(config, epochs=1), env_module="point_env",
                       state_dir=tmp_path / "state"))
    resumed, resumed_history = train(TrainOptions("test/PointReach-v0", config, env_module="point_env",
                                                  state_dir=tmp_path / "state", resume=True))
    assert [h["mean_q"] for h in resumed_history] == pytest.approx([h["mean_q"] for h in straight_history], abs=1e-6)
    for a, b in zip(straight.actor.parameters(), resumed.actor.parameters()):
        assert torch.allclose(a, b, atol=1e-6)
    with pytest.raises(InvalidValue, match="tqc's, not ddpg's"):
        train(TrainOptions("test/PointReach-v0", replace(config, algorithm="ddpg"), env_module="point_env",
                           state_dir=tmp_path / "state", resume=True))
    train(TrainOptions("test/PointReach-v0", replace(config, algorithm="ddpg", epochs=1), env_module="point_env",
                       state_dir=tmp_path / "ddpg"))
    with pytest.raises(InvalidValue, match="ddpg's, not tqc's"):
        train(TrainOptions("test/PointReach-v0", config, env_module="point_env", state_dir=tmp_path / "ddpg",
                           resume=True))
    with pytest.raises(InvalidValue, match="another network"):
        train(TrainOptions("test/PointReach-v0", replace(config, hidden=32), env_module="point_env",
                           state_dir=tmp_path / "state", resume=True))


@pytest.mark.parametrize("fields, message", [
    ({"algorithm": "crossq"}, "algorithm must be one of ddpg, tqc"),
    ({"quantiles": 5, "drop_quantiles": 5}, "drop_quantiles must be from 0 to quantiles - 1"),
    ({"critics": 0}, "critics must be at least 1"),
    ({"critic_hidden": -1}, "critic_hidden must be a whole number >= 0"),
])
def test_bad_tqc_settings_are_refused_naming_them(fields, message):
    with pytest.raises(InvalidValue, match=message):
        HerConfig(**fields)


def test_tqc_refuses_ddpgs_imitation_of_demonstrations():
    with pytest.raises(InvalidValue, match="set bc_weight = 0"):
        TQC(DIMS, HerConfig(algorithm="tqc", demo_episodes=5, bc_weight=1.0))
    TQC(DIMS, HerConfig(algorithm="tqc", demo_episodes=5, bc_weight=0.0))


def test_bench_agent_sets_tqc_against_sb3_contribs_tqc_with_the_same_critics():
    from mimir.bench.agent import benchmark

    config = HerConfig(algorithm="tqc", epochs=3, cycles=10, batches=30, batch_size=64, num_envs=1,
                       episodes_per_cycle=2, test_episodes=10, random_eps=0.0, target_updates=10, seed=4,
                       critics=3, quantiles=7, drop_quantiles=1)
    figures = benchmark("test/PointReach-v0", {}, "point_env", config, target=0.6)
    for who in ("mimir", "sb3"):  # both learn the point env within three epochs
        assert figures[who]["reached"] and figures[who]["history"][0]["env_steps"] == 10 * 2 * 15


def test_sb3_contribs_tqc_is_given_our_critics():
    from stable_baselines3 import HerReplayBuffer

    from mimir.bench.agent import _factory, _sb3_tqc

    config = HerConfig(algorithm="tqc", hidden=16, critic_hidden=24, layers=2, critics=3, quantiles=7,
                       drop_quantiles=1, batches=30, target_updates=10)
    env = _factory("test/PointReach-v0", {}, "point_env")()
    model = _sb3_tqc(env, config, {"replay_buffer_class": HerReplayBuffer, "device": "cpu"})
    critics = [getattr(model.critic, f"qf{i}") for i in range(3)]
    assert not hasattr(model.critic, "qf3") and critics[0][-1].out_features == 7  # three critics of 7 quantiles
    assert critics[0][0].out_features == 24 and model.actor.latent_pi[0].out_features == 16
    assert model.top_quantiles_to_drop_per_net == 1 and model.target_update_interval == 3


def test_the_tqc_recipe_is_the_shipped_one_with_tqc_demonstrations_and_more_updates(shipped_recipe):
    from dataclasses import asdict

    shipped, tqc = shipped_recipe("lever_pull.toml"), shipped_recipe("lever_pull_tqc.toml")
    assert tqc.env_kwargs == shipped.env_kwargs and tqc.env == shipped.env
    differences = {k: v for k, v in asdict(tqc.her).items() if asdict(shipped.her)[k] != v}
    assert differences == {"algorithm": "tqc", "batches": 600, "target_updates": 60, "batch_size": 64,
                           "random_eps": 0.0, "demo_episodes": 100, "demo_batch_size": 64, "bc_weight": 0.0}
    TQC({"observation": 10, "goal": 1, "action": 4}, tqc.her)  # a learner it makes


def test_bench_agent_gives_no_env_step_bound_when_sb3_stopped_on_its_clock_first():
    from mimir.bench.agent import format_table

    run = lambda reached, steps, wall: {"reached": reached, "epochs": 2, "env_steps": steps, "wall_s": wall,  # noqa: E731
                                        "best_success": 0.5, "history": []}
    figures = {"target": 0.9, "epochs_budget": 300, "budget_s": 420.0, "mimir": run(True, 240_000, 407.0),
               "sb3": run(False, 40_000, 478.0), "ratio_is_lower_bound": True,
               "sb3_over_mimir": {"wall_s": 478.0 / 407.0, "env_steps": 40_000 / 240_000}}
    line = format_table(figures).splitlines()[-1]
    assert "wall-clock 1.17x (at least" in line and "env steps unbounded (SB3 stopped after 40,000" in line
    figures["sb3"] = run(False, 480_000, 900.0)
    figures["sb3_over_mimir"] = {"wall_s": 900.0 / 407.0, "env_steps": 2.0}
    assert "env steps 2.00x (at least" in format_table(figures)
