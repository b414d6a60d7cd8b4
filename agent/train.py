"""Training: episodes from rollout workers (both cores, agent.episodes, or Ray), the cycle's updates,
a test epoch (agent.evaluation), the training state saved after each so a run resumes where it stopped."""

from __future__ import annotations

import copy
import json
import math
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import gymnasium as gym
import numpy as np
import torch

from agent.demonstrations import demonstrations
from agent.episodes import ProcessRollouts, explore, import_env_module, make_env, rollout
from agent.evaluation import evaluate_agent
from agent.her import DDPG, EpisodeBuffer, HerConfig
from agent.policy import Policy, average, observation_layout, tensor_bytes
from agent.tqc import TQC
from models.errors import InvalidValue
from models.files import write_together


@dataclass(frozen=True)
class TrainOptions:
    """What one training run is: the env, the settings, and how it is stored, stopped and spread out."""

    env_id: str
    config: HerConfig
    env_kwargs: dict = field(default_factory=dict)
    env_module: str | None = None  # the module that registers env_id, imported first
    # the whole training state (networks, optimisers, normalizers, replay buffer, random state, history)
    # is written here after every epoch; `resume` continues from it up to config.epochs in all
    state_dir: Path | None = None
    resume: bool = False
    expert: str | None = None  # MODULE:NAME recording config.demo_episodes first (agent.demonstrations)
    # demonstrations given instead (episodes as agent.episodes.rollout records them, e.g. read from a dataset)
    demonstrations: list[dict] | None = None
    until: float | None = None  # stop after the first epoch whose test success reaches it
    budget_s: float = math.inf  # stop after the first epoch that ends past this much training time
    # stop after the first epoch that reaches this many training env steps (the test episodes not counted):
    # a budget that means the same on any machine, where minutes do not
    env_steps: int | None = None
    # the episodes (training and test) on this many Ray actors (agent.ray_rollouts) of the cluster at
    # ray_address, this process only learning; 0: this machine's rollout workers
    ray_workers: int = 0
    ray_address: str | None = None


def train(options: TrainOptions, progress: Callable[[dict], None] | None = None,
          on_epoch: Callable[[Policy, list[dict]], None] | None = None) -> tuple[Policy, list[dict]]:
    """Train the learner config.algorithm names (DDPG or TQC) with HER; `progress(record)`
    after every cycle and epoch, `on_epoch(policy, history)` after every test epoch (the CLI saves a
    checkpoint there, so a stopped run keeps its latest policy). Demonstrations are recorded again,
    identically, on resume. Each epoch's record counts the training env steps so far."""
    # these networks are small: one thread is faster than two fighting the env workers for the cores
    torch.set_num_threads(1)
    config = options.config
    import_env_module(options.env_module)
    probe = make_env(options.env_id, options.env_kwargs)
    layout = observation_layout(probe)
    dims = {"observation": layout["observation"], "goal": layout["desired_goal"], "action": layout["action"]}
    run = _Run(options, learner(dims, config), dims, layout, probe.unwrapped.compute_reward)
    recording_began = time.perf_counter()
    demo_buffer = _demonstration_buffer(run)
    recording = time.perf_counter() - recording_began  # counted in the training time
    envs = _rollout_workers(options)
    if options.resume:
        run.resume()
    began = time.perf_counter() - (run.history[-1]["elapsed"] if run.history else recording)
    try:
        for epoch in range(run.first_epoch, config.epochs):
            stats, rewards = _epoch(run, envs, demo_buffer, epoch, progress, began)
            run.kept.keep(run.agent.actor)
            success = evaluate_agent(envs, run.kept.policy(run.snapshot), config.test_episodes, run.rng)
            run.history.append({"epoch": epoch + 1, "test_success": success,
                                "mean_reward": float(np.mean(rewards)),
                                "mean_q": float(np.mean([s.mean_q for s in stats])),
                                "demo_kept": float(np.mean([s.demo_kept for s in stats])),
                                "env_steps": (epoch + 1) * config.cycles * config.episodes_per_cycle * run.buffer.horizon,
                                "elapsed": time.perf_counter() - began})
            if progress:
                progress(run.history[-1])
            if options.state_dir is not None:
                _save_state(Path(options.state_dir), run.agent, run.buffer, run.rng, run.history, run.kept)
            if on_epoch:
                on_epoch(run.kept.policy(run.snapshot), run.history)
            if _budget_spent(options, run.history[-1]):
                break
    finally:
        envs.close()
    return run.kept.policy(run.snapshot), run.history


Learner = DDPG | TQC


def learner(dims: dict[str, int], config: HerConfig) -> Learner:
    """The learner `config.algorithm` names."""
    return DDPG(dims, config) if config.algorithm == "ddpg" else TQC(dims, config)


def _budget_spent(options: TrainOptions, epoch: dict) -> bool:
    """Whether training stops after this epoch: its test success reached `until`, or it ended past
    the time or env-step budget."""
    return ((options.until is not None and epoch["test_success"] >= options.until) or epoch["elapsed"] > options.budget_s
            or (options.env_steps is not None and epoch["env_steps"] >= options.env_steps))


class _Run:
    """A training run's state as it goes: the agent, its replay buffer, random state, kept actors, history."""

    def __init__(self, options: TrainOptions, agent: Learner, dims: dict, layout: dict, compute_reward):
        self.options, self.agent, self.dims, self.layout = options, agent, dims, layout
        self.compute_reward = compute_reward
        self.rng = np.random.default_rng(options.config.seed)
        self.kept = EpochActors(options.config.average_epochs)
        self.buffer: EpisodeBuffer | None = None
        self.history: list[dict] = []
        self.first_epoch = 0

    def snapshot(self, actor: torch.nn.Module | None = None) -> Policy:
        options = self.options
        return _policy(self.agent, options.env_id, options.env_module, options.env_kwargs, self.layout, self.history,
                       options.expert, actor)

    def exploring(self) -> Policy:
        """The policy the cycle's episodes explore with: TQC's samples from its whole actor."""
        policy = self.snapshot()
        if not isinstance(self.agent, DDPG):
            policy.sampling = self.agent.sampling_weights()
        return policy

    def resume(self) -> None:
        folder = self.options.state_dir
        if folder is None or not (Path(folder) / "progress.json").exists():
            raise InvalidValue(f"nothing to resume in {folder}: train with a state folder first")
        self.buffer, self.history, self.first_epoch = _load_state(Path(folder), self.agent, self.rng,
                                                                  self.options.config, self.dims, self.kept)

    def store(self, episode: dict) -> None:
        """An episode into the replay buffer (made on the first, for its horizon) and the normalisers."""
        if self.buffer is None:
            self.buffer = EpisodeBuffer(self.options.config.buffer_episodes, episode["action"].shape[1], self.dims,
                                        list(episode["info"]))
        self.buffer.store(episode)
        goal_size = self.dims["goal"]
        self.agent.obs_norm.update(episode["obs"])
        self.agent.goal_norm.update(np.concatenate([episode["goal"].reshape(-1, goal_size),
                                                    episode["achieved"].reshape(-1, goal_size)]))


def _demonstration_buffer(run: _Run) -> EpisodeBuffer | None:
    """The expert's demonstrations in their own buffer (and in the observation normaliser), if asked for."""
    options, config = run.options, run.options.config
    if options.demonstrations is not None:
        demos = options.demonstrations
        _check_demonstrations(demos, run.dims)
    elif not config.demo_episodes:
        return None
    elif not options.expert:
        raise InvalidValue("demo_episodes needs an expert (MODULE:NAME, e.g. sim.expert:ScriptedExpert)")
    else:
        demos = demonstrations(options.env_id, options.env_kwargs, options.expert, config.demo_episodes,
                               seed=10_000_000 + 1000 * config.seed, env_module=options.env_module,
                               workers=config.num_envs)
    buffer = EpisodeBuffer(len(demos), demos[0]["action"].shape[1], run.dims, list(demos[0]["info"]))
    for episode in demos:
        buffer.store(episode)
        run.agent.obs_norm.update(episode["obs"])
    return buffer


def _check_demonstrations(demos: list[dict], dims: dict[str, int]) -> None:
    """Given demonstrations: some, all of one length, of this env's observation, goal and action sizes."""
    if not demos:
        raise InvalidValue("no demonstrations given: give at least one successful episode")
    shapes = {(d["obs"].shape, d["goal"].shape, d["action"].shape) for d in demos}
    if len(shapes) != 1:
        raise InvalidValue("the demonstrations differ in length or size: give episodes of one length, of one env")
    obs, goal, action = shapes.pop()
    wanted = (dims["observation"], dims["goal"], dims["action"])
    if (obs[-1], goal[-1], action[-1]) != wanted:
        raise InvalidValue(f"the demonstrations have {obs[-1]} observation, {goal[-1]} goal and {action[-1]} action "
                           f"values; this env {wanted[0]}, {wanted[1]} and {wanted[2]}: record them in this env")


def _rollout_workers(options: TrainOptions):
    """Where the episodes run: Ray actors, this machine's worker processes, or an env in this process."""
    config = options.config
    if options.ray_workers:
        workers = options.ray_workers
        if config.overlap_rollouts:
            raise InvalidValue("overlap_rollouts runs on this machine's rollout workers, not on Ray's: leave it off "
                               "with --ray (--no-overlap-rollouts)")
        if config.episodes_per_cycle % workers or config.test_episodes % workers:
            raise InvalidValue(f"episodes_per_cycle ({config.episodes_per_cycle}) and test_episodes "
                               f"({config.test_episodes}) must be multiples of --workers ({workers})")
        from agent.ray_rollouts import RayRollouts  # the optional extra: only this mode needs Ray

        return RayRollouts(options.env_id, options.env_kwargs, options.env_module, workers, options.ray_address)
    if config.num_envs > 1:
        return ProcessRollouts(options.env_id, options.env_kwargs, options.env_module, config.num_envs)
    return make_env(options.env_id, options.env_kwargs)


def _epoch(run: _Run, envs, demo_buffer: EpisodeBuffer | None, epoch: int, progress, began: float):
    """One epoch's cycles: episodes in, then the cycle's updates; (each update's stats, each cycle's
    mean sampled reward). With overlapped rollouts the workers run the next cycle's episodes during
    this cycle's updates, with the policy from before them (never across a test epoch)."""
    config, agent, rng = run.options.config, run.agent, run.rng
    noise = config.noise_eps / (epoch + 1)
    demo_rows = 0 if demo_buffer is None else config.demo_batch_size  # the last rows of each batch
    stats, rewards = [], []
    ahead = False  # the workers are running this cycle's episodes already
    for cycle in range(config.cycles):
        running, ahead = ahead, config.overlap_rollouts and cycle + 1 < config.cycles
        next_cycle = (run.exploring(), config.episodes_per_cycle, noise, config.random_eps, rng) if ahead else None
        if running:
            episodes = envs.exchange(*next_cycle) if ahead else envs.receive()
        else:
            episodes = list(_cycle_episodes(envs, run.exploring(), config, noise, rng))
            if ahead:
                envs.send(*next_cycle)
        for episode in episodes:
            run.store(episode)
        batches, reward = _cycle_batches(agent, run.buffer, demo_buffer, config, run.compute_reward, rng)
        rewards.append(reward)
        for update, batch in enumerate(batches):
            stats.append(agent.step(batch, demo_rows))
            if _targets_due(update, config):
                agent.update_targets()
        if progress:
            progress({**(run.history[-1] if run.history else {}), "epoch": epoch + 1, "cycle": cycle + 1,
                      "elapsed": time.perf_counter() - began})
    return stats, rewards


def _cycle_batches(agent: Learner, buffer: EpisodeBuffer, demo_buffer: EpisodeBuffer | None, config: HerConfig,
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


def _policy(agent: Learner, env_id: str, env_module: str | None, env_kwargs: dict, layout: dict,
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


def _save_state(folder: Path, agent: Learner, buffer: EpisodeBuffer, rng: np.random.Generator,
                history: list[dict], kept: EpochActors) -> None:
    state = {**agent.training_state(), "epoch_actors": [actor.state_dict() for actor in kept.actors]}
    progress = json.dumps({"epoch": history[-1]["epoch"], "history": history, "rng": rng.bit_generator.state})
    write_together({folder / "agent.pt": lambda to: to.write_bytes(tensor_bytes(state)), folder / "buffer.npz": buffer.save,
                    folder / "progress.json": lambda to: to.write_text(progress)},
                   f"the training state in {folder}", "run again with --resume to go on from the last state saved")


def _load_state(folder: Path, agent: Learner, rng: np.random.Generator, config: HerConfig, dims: dict,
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


def _cycle_episodes(envs, policy: Policy, config: HerConfig, noise: float, rng: np.random.Generator):
    """A cycle's exploring episodes with the policy as it stands: from the env in this process one at
    a time, or all at once from the rollout workers, local or on Ray."""
    if not isinstance(envs, gym.Env):
        yield from envs.episodes(policy, config.episodes_per_cycle, noise, config.random_eps, rng)
        return
    for _ in range(config.episodes_per_cycle):
        yield rollout(envs, explore(policy, rng, noise, config.random_eps), seed=int(rng.integers(2 ** 31)))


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
