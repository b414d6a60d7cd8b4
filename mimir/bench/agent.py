"""`mimir bench agent`: this DDPG (or TQC) + HER against Stable-Baselines3's (DDPG, or SB3-contrib's
TQC, + HerReplayBuffer) on the same environment with the same hyperparameters where SB3 has them,
one after the other on this machine: wall-clock and training env steps until the test success first
reaches the target.

Both test every epoch (cycles x episodes_per_cycle training episodes) on test_episodes episodes
without noise, and both run two environments in subprocesses. What SB3's DDPG does not have and
therefore runs without: the random-action probability, the action L2 penalty, the observation
normalizer, target clipping and the noise's decay over epochs; SB3's TQC has no n-step returns
with HER. SB3 is a benchmark-only dependency (`pip install mimir[bench]`).
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from typing import Callable

import numpy as np

from agent.episodes import import_env_module, make_env
from agent.her import HerConfig
from agent.train import TrainOptions, train
from models.errors import InvalidValue

LEARNERS = ("mimir", "sb3")


def run_ours(env_id: str, env_kwargs: dict, env_module: str | None, config: HerConfig, target: float,
             expert: str | None = None, progress: Callable[[str], None] | None = None,
             budget_s: float = math.inf) -> dict:
    began = time.perf_counter()
    options = TrainOptions(env_id, config, env_kwargs, env_module, expert=expert, until=target, budget_s=budget_s)
    _, history = train(options, on_epoch=lambda _, h: progress and progress(_epoch_line("mimir", h[-1])))
    return _result(history, target, time.perf_counter() - began)


def run_sb3(env_id: str, env_kwargs: dict, env_module: str | None, config: HerConfig, target: float,
            progress: Callable[[str], None] | None = None, budget_s: float = math.inf) -> dict:
    try:
        from stable_baselines3 import DDPG, HerReplayBuffer
        from stable_baselines3.common.callbacks import BaseCallback
        from stable_baselines3.common.logger import Logger
        from stable_baselines3.common.noise import NormalActionNoise
        from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv
    except ImportError:
        raise InvalidValue("mimir bench agent needs Stable-Baselines3: pip install 'mimir[bench]'") from None
    make = _factory(env_id, env_kwargs, env_module)
    envs = (SubprocVecEnv if config.num_envs > 1 else DummyVecEnv)([make] * config.num_envs)
    test_env = make()
    episodes_per_epoch = config.cycles * config.episodes_per_cycle
    history: list[dict] = []
    began = time.perf_counter()

    class TestEveryEpoch(BaseCallback):
        def __init__(self):
            super().__init__()
            self.episodes = 0

        def _on_step(self) -> bool:
            self.episodes += int(np.sum(self.locals["dones"]))
            if self.episodes < episodes_per_epoch * (len(history) + 1):
                return True
            success = _test(self.model, test_env, config.test_episodes, seed=len(history))
            history.append({"epoch": len(history) + 1, "test_success": success, "env_steps": self.num_timesteps,
                            "elapsed": time.perf_counter() - began})
            if progress:
                progress(_epoch_line("sb3", history[-1]))
            in_time = time.perf_counter() - began <= budget_s
            return success < target and len(history) < config.epochs and in_time

    actions = envs.action_space.shape[0]
    shared = dict(learning_rate=config.lr_actor, buffer_size=1_000_000, batch_size=config.batch_size,
                  tau=1.0 - config.polyak, gamma=config.gamma,
                  # every env's episode, then the updates (SB3 counts episodes only with one env)
                  train_freq=(_episode_length(test_env), "step"), gradient_steps=config.batches,
                  replay_buffer_class=HerReplayBuffer,
                  replay_buffer_kwargs={"n_sampled_goal": config.replay_k, "goal_selection_strategy": "future"},
                  seed=config.seed, device="cpu")
    net_arch = [config.hidden] * config.layers
    if config.algorithm == "ddpg":
        model = DDPG("MultiInputPolicy", envs, policy_kwargs={"net_arch": net_arch},
                     action_noise=NormalActionNoise(np.zeros(actions), config.noise_eps * np.ones(actions)), **shared)
    else:
        model = _sb3_tqc(envs, config, shared)
    model.set_logger(Logger(folder=None, output_formats=[]))  # SB3's default writes a folder in the temp dir
    try:
        model.learn(total_timesteps=10 ** 12, callback=TestEveryEpoch())
    finally:
        envs.close()
        test_env.close()
    return _result(history, target, time.perf_counter() - began)


def _sb3_tqc(envs, config: HerConfig, shared: dict):
    """SB3-contrib's TQC with ours' critics, quantiles and drop, its targets moved as often as ours."""
    try:
        from sb3_contrib import TQC
    except ImportError:
        raise InvalidValue("the SB3 side of TQC needs SB3-contrib: pip install 'mimir[bench]'") from None
    width = config.critic_hidden or config.hidden
    return TQC("MultiInputPolicy", envs, top_quantiles_to_drop_per_net=config.drop_quantiles,
               target_update_interval=max(1, config.batches // config.target_updates),
               policy_kwargs={"net_arch": {"pi": [config.hidden] * config.layers, "qf": [width] * config.layers},
                              "n_quantiles": config.quantiles, "n_critics": config.critics}, **shared)


def _factory(env_id: str, env_kwargs: dict, env_module: str | None) -> Callable:
    """An env factory that registers the env first: SB3's subprocesses start fresh interpreters
    (forkserver), which have not imported the module that registers it."""
    def make():
        import_env_module(env_module)
        return make_env(env_id, env_kwargs)
    return make


def _episode_length(env) -> int:
    """Steps in one episode of random actions (HER needs episodes of one length)."""
    env.reset(seed=0)
    steps, done = 0, False
    while not done:
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        steps, done = steps + 1, terminated or truncated
    return steps


def _test(model, env, episodes: int, seed: int) -> float:
    successes = 0
    for episode in range(episodes):
        obs, info = env.reset(seed=1_000_000 + 1000 * seed + episode)
        done = False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
        successes += bool(info.get("is_success", False))
    return successes / episodes


def _result(history: list[dict], target: float, wall: float) -> dict:
    reached = next((h for h in history if h["test_success"] >= target), None)
    return {"reached": reached is not None, "epochs": len(history),
            "wall_s": reached["elapsed"] if reached else wall,
            "env_steps": reached["env_steps"] if reached else (history[-1]["env_steps"] if history else 0),
            "best_success": max((h["test_success"] for h in history), default=0.0),
            "history": [{k: h[k] for k in ("epoch", "test_success", "env_steps", "elapsed")} for h in history]}


def _epoch_line(who: str, record: dict) -> str:
    return (f"{who:>5} epoch {record['epoch']:>3}: test success {record['test_success']:.2f}, "
            f"{record['env_steps']:,} env steps, {record['elapsed']:.0f} s")


def benchmark(env_id: str, env_kwargs: dict, env_module: str | None, config: HerConfig, target: float = 0.9,
              expert: str | None = None, progress: Callable[[str], None] | None = None,
              budget_s: float = math.inf, learners: tuple[str, ...] = LEARNERS) -> dict:
    """The runs, and SB3's cost over ours when both ran (a lower bound when only ours reached the
    target). Each stops after the epoch that ends past `budget_s` of wall-clock, or after
    config.epochs. One learner alone is for redoing one side of a comparison."""
    unknown = set(learners) - set(LEARNERS)
    if unknown or not learners:
        raise InvalidValue(f"learners must be among {', '.join(LEARNERS)}, got {', '.join(learners) or 'none'}")
    figures = {"env_id": env_id, "target": target, "epochs_budget": config.epochs,
               "budget_s": None if math.isinf(budget_s) else budget_s, "demo_episodes": config.demo_episodes}
    if "mimir" in learners:
        figures["mimir"] = run_ours(env_id, env_kwargs, env_module, config, target, expert, progress, budget_s)
    if "sb3" in learners:
        figures["sb3"] = run_sb3(env_id, env_kwargs, env_module, replace(config, demo_episodes=0), target, progress,
                                 budget_s)
    if len(learners) == len(LEARNERS):
        ours, sb3 = figures["mimir"], figures["sb3"]
        figures.update({
            "sb3_over_mimir": {key: (sb3[key] / ours[key] if ours[key] else None) for key in ("wall_s", "env_steps")},
            "ratio_is_lower_bound": ours["reached"] and not sb3["reached"],
            "both_reached": ours["reached"] and sb3["reached"]})
    return figures


def format_table(figures: dict) -> str:
    lines = [f"{'':>6} {'reached':>8} {'epochs':>7} {'env steps':>12} {'wall s':>9} {'best':>6}"]
    for who in (who for who in LEARNERS if who in figures):
        r = figures[who]
        lines.append(f"{who:>6} {str(r['reached']):>8} {r['epochs']:>7} {r['env_steps']:>12,} "
                     f"{r['wall_s']:>9.0f} {r['best_success']:>6.2f}")
    if "sb3_over_mimir" not in figures:
        return "\n".join(lines)
    ratio = figures["sb3_over_mimir"]
    bound = f" (at least: SB3 did not reach it within {_budget(figures)})" if figures["ratio_is_lower_bound"] else ""
    if not figures["mimir"]["reached"]:
        lines.append(f"mimir did not reach {figures['target']:.0%} test success within "
                     f"{_budget(figures)}: no ratio")
    elif figures["ratio_is_lower_bound"] and ratio["env_steps"] < 1.0:  # SB3 stopped on its clock before our steps
        lines.append(f"SB3 / mimir to {figures['target']:.0%} test success: wall-clock {ratio['wall_s']:.2f}x{bound}; "
                     f"env steps unbounded (SB3 stopped after {figures['sb3']['env_steps']:,}, fewer than ours)")
    else:
        lines.append(f"SB3 / mimir to {figures['target']:.0%} test success: wall-clock {ratio['wall_s']:.2f}x, "
                     f"env steps {ratio['env_steps']:.2f}x{bound}")
    return "\n".join(lines)


def _budget(figures: dict) -> str:
    epochs = f"{figures['epochs_budget']} epochs"
    return epochs if figures["budget_s"] is None else f"{epochs} or {figures['budget_s'] / 60:.0f} min"
