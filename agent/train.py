"""Training and evaluation: rollouts in worker processes (both cores, agent.episodes), updates, test epochs."""

from __future__ import annotations

import copy
import importlib
import json
import math
import multiprocessing
import time
from collections import deque
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict
from pathlib import Path
from typing import Callable

import gymnasium as gym
import numpy as np
import torch

from agent.episodes import ProcessRollouts, explore, import_env_module, make_env, rollout
from agent.her import DDPG, EpisodeBuffer, HerConfig
from agent.policy import Policy, average, observation_layout, wilson_interval
from models.errors import InvalidValue


def load_expert(spec: str) -> Callable:
    """MODULE:NAME of an expert class or factory: called with an env, it gives an object with
    `reset(observation)` and `act(observation) -> action` (sim.expert:ScriptedExpert for LeverPull)."""
    module, _, name = spec.partition(":")
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError, ValueError) as error:
        raise InvalidValue(f"cannot load the expert {spec!r} ({error}); give MODULE:NAME, "
                         f"e.g. sim.expert:ScriptedExpert") from None


def demonstrations(env_id: str, env_kwargs: dict, expert: str, episodes: int, seed: int,
                   env_module: str | None = None, workers: int = 1) -> list[dict]:
    """`episodes` successful episodes of the expert (MODULE:NAME, see load_expert), recorded as
    `rollout` records them, in `workers` processes at once; failed attempts are dropped (at most as
    many again are tried). Worker w tries the seeds seed + w, seed + w + workers, ...: the same
    demonstrations however the processes are scheduled."""
    load_expert(expert)  # a bad name is one error here, not one per worker
    quotas = [len(range(w, episodes, workers)) for w in range(workers)]
    jobs = [(env_id, env_kwargs, env_module, expert, quota, seed + w, workers) for w, quota in enumerate(quotas) if quota]
    found = _in_processes(_record_demonstrations, jobs)
    kept = [episode for worker in found for episode in worker[0]]
    if len(kept) < episodes:
        tried = sum(worker[1] for worker in found)
        raise InvalidValue(f"the expert succeeded in {len(kept)} of {tried} episodes, fewer than the "
                           f"{episodes} demonstrations asked for; ask for fewer or use a better expert")
    return kept


def _in_processes(function: Callable, jobs: list[tuple]) -> list:
    """function(*job) for each job, each in a process of its own (here when there is one job)."""
    if len(jobs) == 1:
        return [function(*jobs[0])]
    # fork: the workers inherit the imported env module, as the rollout workers do
    with ProcessPoolExecutor(len(jobs), mp_context=multiprocessing.get_context("fork")) as pool:
        return list(pool.map(function, *zip(*jobs)))


def _record_demonstrations(env_id: str, env_kwargs: dict, env_module: str | None, expert: str, quota: int,
                           first_seed: int, seed_step: int) -> tuple[list[dict], int]:
    """(up to `quota` successful episodes, attempts made) of one worker. An expert is told the action
    a safety filter let through (info["safety_applied"]), so its idea of the joint targets stays true."""
    import_env_module(env_module)
    env = make_env(env_id, env_kwargs)
    demonstrator = load_expert(expert)(env)
    single = lambda obs: {k: v[0] for k, v in obs.items()}  # noqa: E731

    def applied(info: dict) -> None:
        if "safety_applied" in info and hasattr(demonstrator, "applied"):
            demonstrator.applied(info["safety_applied"])
    kept, attempt = [], 0
    try:
        while len(kept) < quota and attempt < 2 * quota:
            episode = rollout(env, lambda obs: np.asarray(demonstrator.act(single(obs)))[None],
                              seed=first_seed + seed_step * attempt, start=lambda obs: demonstrator.reset(single(obs)),
                              on_step=applied)
            attempt += 1
            if episode["success"][0]:
                kept.append(episode)
    finally:
        env.close()
    return kept, attempt


def train(env_id: str, config: HerConfig, env_kwargs: dict | None = None, env_module: str | None = None,
          progress: Callable[[dict], None] | None = None,
          on_epoch: Callable[[Policy, list[dict]], None] | None = None,
          state_dir: Path | None = None, resume: bool = False, expert: str | None = None,
          until: float | None = None, budget_s: float = math.inf, ray_workers: int = 0,
          ray_address: str | None = None) -> tuple[Policy, list[dict]]:
    """Train DDPG + HER; `on_epoch(policy, history)` runs after every test epoch (the CLI saves a
    checkpoint there, so a stopped run keeps its latest policy). With `state_dir`, the whole
    training state (networks, optimisers, normalizers, replay buffer, random state, history) is
    written there after every epoch; `resume` continues from it up to `config.epochs` in all.
    With `config.demo_episodes`, `expert` (MODULE:NAME, see load_expert) records them first; they
    are recorded again, identically, on resume. With `until`, training stops after the first epoch
    whose test success reaches it; with `budget_s`, after the first epoch that ends
    past that much training time. Each epoch's record counts the training env steps so far. With
    `ray_workers`, the episodes (training and test) run on that many Ray actors (agent.ray_rollouts)
    on the cluster at `ray_address` and this process only learns."""
    # these networks are small: one thread is faster than two fighting the env workers for the cores
    torch.set_num_threads(1)
    env_kwargs = dict(env_kwargs or {})
    import_env_module(env_module)
    probe = make_env(env_id, env_kwargs)
    layout = observation_layout(probe)
    compute_reward = probe.unwrapped.compute_reward
    dims = {"observation": layout["observation"], "goal": layout["desired_goal"], "action": layout["action"]}
    rng = np.random.default_rng(config.seed)
    agent = DDPG(dims, config)
    demo_buffer, recording_began = None, time.perf_counter()
    if config.demo_episodes:
        if not expert:
            raise InvalidValue("demo_episodes needs an expert (MODULE:NAME, e.g. sim.expert:ScriptedExpert)")
        demos = demonstrations(env_id, env_kwargs, expert, config.demo_episodes,
                               seed=10_000_000 + 1000 * config.seed, env_module=env_module, workers=config.num_envs)
        demo_buffer = EpisodeBuffer(len(demos), demos[0]["action"].shape[1], dims, list(demos[0]["info"]))
        for episode in demos:
            demo_buffer.store(episode)
            agent.obs_norm.update(episode["obs"])
    recording = time.perf_counter() - recording_began  # counted in the training time
    demo_rows = 0 if demo_buffer is None else config.demo_batch_size  # the last rows of each batch
    if ray_workers:
        if config.overlap_rollouts:
            raise InvalidValue("overlap_rollouts runs on this machine's rollout workers, not on Ray's: leave it off "
                               "with --ray (--no-overlap-rollouts)")
        if config.episodes_per_cycle % ray_workers or config.test_episodes % ray_workers:
            raise InvalidValue(f"episodes_per_cycle ({config.episodes_per_cycle}) and test_episodes "
                               f"({config.test_episodes}) must be multiples of --workers ({ray_workers})")
        from agent.ray_rollouts import RayRollouts  # the optional extra: only this mode needs Ray

        envs = RayRollouts(env_id, env_kwargs, env_module, ray_workers, ray_address)
    elif config.num_envs > 1:
        envs = ProcessRollouts(env_id, env_kwargs, env_module, config.num_envs)
    else:
        envs = make_env(env_id, env_kwargs)
    snapshot = lambda actor=None: _policy(agent, env_id, env_module, env_kwargs, layout, history, expert, actor)  # noqa: E731
    kept = EpochActors(config.average_epochs)
    buffer = None
    history: list[dict] = []
    first_epoch = 0
    if resume:
        if state_dir is None or not (Path(state_dir) / "progress.json").exists():
            raise InvalidValue(f"nothing to resume in {state_dir}: train with a state folder first")
        buffer, history, first_epoch = _load_state(Path(state_dir), agent, rng, config, dims, kept)
    began = time.perf_counter() - (history[-1]["elapsed"] if history else recording)
    try:
        for epoch in range(first_epoch, config.epochs):
            noise = config.noise_eps / (epoch + 1)
            stats = []
            ahead = False  # the workers are running this cycle's episodes already
            for cycle in range(config.cycles):
                running, ahead = ahead, config.overlap_rollouts and cycle + 1 < config.cycles  # none across a test
                next_cycle = (snapshot(), config.episodes_per_cycle, noise, config.random_eps, rng) if ahead else None
                if running:
                    episodes = envs.exchange(*next_cycle) if ahead else envs.receive()
                else:
                    episodes = list(_cycle_episodes(envs, agent, snapshot, config, noise, rng))
                    if ahead:
                        envs.send(*next_cycle)
                for episode in episodes:
                    if buffer is None:
                        horizon = episode["action"].shape[1]
                        buffer = EpisodeBuffer(config.buffer_episodes, horizon, dims, list(episode["info"]))
                    buffer.store(episode)
                    agent.obs_norm.update(episode["obs"])
                    agent.goal_norm.update(np.concatenate([episode["goal"].reshape(-1, dims["goal"]),
                                                           episode["achieved"].reshape(-1, dims["goal"])]))
                batches, reward = _cycle_batches(agent, buffer, demo_buffer, config, compute_reward, rng)
                for update, batch in enumerate(batches):
                    stats.append(agent.step(batch, demo_rows) + (reward,))
                    if _targets_due(update, config):
                        agent.update_targets()
                if progress:
                    progress({**(history[-1] if history else {}), "epoch": epoch + 1, "cycle": cycle + 1,
                              "elapsed": time.perf_counter() - began})
            kept.keep(agent.actor)
            tested = kept.policy(snapshot)
            success = evaluate_agent(envs, tested, config.test_episodes, rng)
            history.append({"epoch": epoch + 1, "test_success": success,
                            "mean_reward": float(np.mean([s[4] for s in stats])),
                            "mean_q": float(np.mean([s[2] for s in stats])),
                            "demo_kept": float(np.mean([s[3] for s in stats])),
                            "env_steps": (epoch + 1) * config.cycles * config.episodes_per_cycle * buffer.horizon,
                            "elapsed": time.perf_counter() - began})
            if progress:
                progress(history[-1])
            if state_dir is not None:
                _save_state(Path(state_dir), agent, buffer, rng, history, kept)
            if on_epoch:
                on_epoch(kept.policy(snapshot), history)
            if (until is not None and success >= until) or history[-1]["elapsed"] > budget_s:
                break
    finally:
        envs.close()
    return kept.policy(snapshot), history


def _cycle_batches(agent: DDPG, buffer: EpisodeBuffer, demo_buffer: EpisodeBuffer | None, config: HerConfig,
                   compute_reward, rng: np.random.Generator) -> tuple[list[dict], float]:
    """The cycle's batches, drawn at once (neither the buffers nor the normalisers change through
    its updates), each with its demonstrations last; and the drawn transitions' mean reward."""
    def drawn(source: EpisodeBuffer, size: int) -> tuple[dict, float]:
        sample = source.sample(size * config.batches, config.replay_k, compute_reward, rng, config.n_step,
                               config.gamma)
        rows = [slice(i * size, (i + 1) * size) for i in range(config.batches)]
        return {key: [column[part] for part in rows] for key, column in agent.arrays(sample).items()}, \
            float(sample["reward"].mean())

    parts, reward = drawn(buffer, config.batch_size)
    batches = [{key: parts[key][i] for key in parts} for i in range(config.batches)]
    if demo_buffer is not None:
        demo_parts, _ = drawn(demo_buffer, config.demo_batch_size)
        batches = [{key: np.concatenate([batch[key], demo_parts[key][i]]) for key in batch}
                   for i, batch in enumerate(batches)]
    return batches, reward


def _targets_due(update: int, config: HerConfig) -> bool:
    """Whether the target networks move after this cycle's update number `update` (from 0): the
    cycle's `target_updates` spread evenly, the last after its last update."""
    return (update + 1) * config.target_updates // config.batches > update * config.target_updates // config.batches


class EpochActors:
    """The actor as it stood at the end of each of the last `epochs` epochs: the policy tested and
    saved has their mean weights (as `mimir average` makes after a run), or, with epochs = 0, the
    actor as it stands."""

    def __init__(self, epochs: int):
        self.epochs = epochs
        self.actors: deque = deque(maxlen=max(epochs, 1))

    def keep(self, actor: torch.nn.Module) -> None:
        if self.epochs:
            self.actors.append(copy.deepcopy(actor))

    def policy(self, snapshot: Callable[..., Policy]) -> Policy:
        """`snapshot(actor)` makes a policy of an actor (None: the agent's own)."""
        if not self.actors:
            return snapshot()
        return average([snapshot(actor) for actor in self.actors])


def _policy(agent: DDPG, env_id: str, env_module: str | None, env_kwargs: dict, layout: dict,
            history: list[dict], expert: str | None, actor: torch.nn.Module | None = None) -> Policy:
    config = agent.config
    meta = {"env_id": env_id, "env_module": env_module, "env_kwargs": env_kwargs, "layout": layout,
            "hidden": config.hidden, "layers": config.layers, "clip_obs": config.clip_obs,
            "clip_range": config.clip_range, "config": asdict(config),
            "expert": expert if config.demo_episodes else None, "history": list(history)}
    normalizers = {"obs_mean": agent.obs_norm.mean, "obs_std": agent.obs_norm.std,
                   "goal_mean": agent.goal_norm.mean, "goal_std": agent.goal_norm.std}
    # a copy of the live actor: a policy is a snapshot, and the learner's arrays change the actor in place
    return Policy(copy.deepcopy(agent.actor) if actor is None else actor, normalizers, meta)


def _save_state(folder: Path, agent: DDPG, buffer: EpisodeBuffer, rng: np.random.Generator,
                history: list[dict], kept: EpochActors) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    torch.save({**agent.training_state(), "epoch_actors": [actor.state_dict() for actor in kept.actors]},
               folder / "agent.pt.tmp")
    buffer.save(folder / "buffer.tmp.npz")
    progress = {"epoch": history[-1]["epoch"], "history": history, "rng": rng.bit_generator.state}
    (folder / "progress.json.tmp").write_text(json.dumps(progress))
    for name in ("agent.pt", "buffer.npz", "progress.json"):  # replace all three only once all are written
        tmp = folder / (name.replace(".npz", ".tmp.npz") if name.endswith(".npz") else name + ".tmp")
        tmp.replace(folder / name)


def _load_state(folder: Path, agent: DDPG, rng: np.random.Generator, config: HerConfig, dims: dict,
                kept: EpochActors):
    progress = json.loads((folder / "progress.json").read_text())
    state = torch.load(folder / "agent.pt", weights_only=True)
    agent.load_training_state(state)
    loaded = copy.deepcopy(agent.actor)  # each kept epoch's weights pass through it (keep copies them)
    for weights in state.get("epoch_actors", []):  # a state saved before actors were averaged has none
        loaded.load_state_dict(weights)
        kept.keep(loaded)
    rng.bit_generator.state = progress["rng"]
    buffer = EpisodeBuffer.load(folder / "buffer.npz", config.buffer_episodes, dims)
    return buffer, progress["history"], int(progress["epoch"])


def _cycle_episodes(envs, agent: DDPG, snapshot: Callable[[], Policy], config: HerConfig, noise: float,
                    rng: np.random.Generator):
    """A cycle's exploring episodes: from the env in this process one at a time, or all at once from
    the rollout workers, local or on Ray (with the policy as it stands)."""
    if not isinstance(envs, gym.Env):
        yield from envs.episodes(snapshot(), config.episodes_per_cycle, noise, config.random_eps, rng)
        return
    for _ in range(config.episodes_per_cycle):
        yield rollout(envs, explore(agent, rng, noise, config.random_eps), seed=int(rng.integers(2 ** 31)))


def evaluate_agent(envs, policy: Policy, episodes: int, rng: np.random.Generator) -> float:
    """The policy's test success, without exploration, in the training's envs or rollout workers."""
    if not isinstance(envs, gym.Env):
        return float(np.mean([e["success"] for e in envs.episodes(policy, episodes, 0.0, 0.0, rng)]))
    return float(np.mean([rollout(envs, explore(policy, rng), seed=int(rng.integers(2 ** 31)))["success"][0]
                          for _ in range(episodes)]))


def evaluate(policy: Policy, episodes: int, seed: int = 0, env_kwargs: dict | None = None,
             env_module: str | None = None, workers: int = 1) -> dict:
    """Success over `episodes` episodes of the policy's own environment (options may be overridden),
    episode i from seed + i, in `workers` processes at once (the same figure however many). Only
    `env_module` is imported, never a module the policy's file names: a file is data."""
    import_env_module(env_module)
    overrides = env_kwargs or {}
    parts = [range(seed + w, seed + episodes, workers) for w in range(min(workers, episodes))]
    successes = sum(_in_processes(_successes, [(policy, overrides, part) for part in parts]))
    low, high = wilson_interval(successes, episodes)
    return {"env_id": policy.env_id, "env_kwargs": policy_env_kwargs(policy, overrides), "episodes": episodes,
            "successes": successes, "success_rate": successes / episodes, "ci95": [low, high], "seed": seed}


def policy_env_kwargs(policy: Policy, overrides: dict | None = None) -> dict:
    """The options of the environment the policy was trained in, `overrides` over them."""
    return {**policy.meta.get("env_kwargs", {}), **(overrides or {})}


def policy_env(policy: Policy, overrides: dict | None = None):
    """The environment the policy was trained in (options may be overridden; its module imported),
    checked against the policy's observation layout."""
    env = make_env(policy.env_id, policy_env_kwargs(policy, overrides))
    try:
        policy.check_env(env)
    except InvalidValue:
        env.close()
        raise
    return env


def _successes(policy: Policy, overrides: dict, seeds: range) -> int:
    """How many of the episodes from these seeds the policy ends at its goal (its env module imported)."""
    env = policy_env(policy, overrides)
    successes = 0
    try:
        for seed in seeds:
            obs, info = env.reset(seed=seed)
            done = False
            while not done:
                obs, _, terminated, truncated, info = env.step(policy.act(obs))
                done = terminated or truncated
            successes += bool(info.get("is_success", False))
    finally:
        env.close()
    return successes


def plot_history(history: list[dict], path) -> None:
    """Success rate and mean reward per epoch, as the thesis's Figs. 5.2-5.4."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    epochs = [h["epoch"] for h in history]
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 3.5))
    left.plot(epochs, [h["test_success"] for h in history], marker=".")
    left.set_xlabel("epoch")
    left.set_ylabel("test success rate")
    left.set_ylim(0, 1.02)
    right.plot(epochs, [h["mean_reward"] for h in history], marker=".", color="tab:orange")
    right.set_xlabel("epoch")
    right.set_ylabel("mean reward of sampled transitions")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
