"""Rollout workers as Ray actors: training that outgrows one machine (the optional extra `ray`).

Each worker holds its own environment (with the safety filter when the env's options ask for it).
Every cycle the learner puts the latest policy (the actor's weights and the normalizers, about half
a megabyte) in Ray's object store once and every worker runs its share of the cycle's episodes with
it; the learner updates while no rollout runs, as the local trainer does. A worker that dies (its
process killed, its node lost) is restarted by Ray and its episodes are asked for again with the
same seed, so the run goes on and gets the episodes it would have had.
"""

from __future__ import annotations

import os

import numpy as np
import ray

from agent.episodes import import_env_module, make_env, run_episodes
from agent.policy import Policy
from models.errors import InvalidValue


def join_ray(address: str | None) -> None:
    """Join the Ray cluster at `address` (None: a new local one), unless this process has already."""
    if ray.is_initialized():
        return
    try:
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    except (ConnectionError, ValueError, RuntimeError) as error:
        raise InvalidValue(f"cannot join the Ray cluster at {address or 'a new local one'} ({error}); "
                           f"start one with `ray start --head` and give its address to --ray") from None


class RolloutWorker:
    """One Ray actor: an environment, episodes on request."""

    def __init__(self, env_id: str, env_kwargs: dict, env_module: str | None):
        import torch

        torch.set_num_threads(1)
        import_env_module(env_module)
        self.env = make_env(env_id, env_kwargs)

    def pid(self) -> int:
        return os.getpid()

    def episodes(self, policy: Policy, count: int, noise: float, random_eps: float, seed: int) -> list[dict]:
        return run_episodes(self.env, policy, count, noise, random_eps, seed)


class RayRollouts:
    """`workers` rollout workers on the Ray cluster at `address` (None: the one this process has
    joined already, or a new local one)."""

    def __init__(self, env_id: str, env_kwargs: dict, env_module: str | None, workers: int,
                 address: str | None = None):
        if workers < 1:
            raise InvalidValue(f"--workers must be at least 1, got {workers}")
        join_ray(address)
        actor = ray.remote(max_restarts=-1, max_task_retries=-1)(RolloutWorker)
        self.workers = [actor.remote(env_id, env_kwargs, env_module) for _ in range(workers)]
        ray.get([worker.pid.remote() for worker in self.workers])  # every env made before the first cycle

    def episodes(self, policy: Policy, count: int, noise: float, random_eps: float,
                 rng: np.random.Generator) -> list[dict]:
        """`count` episodes (a multiple of the workers), shared out evenly, in the workers' order."""
        shared = ray.put(policy)
        each = count // len(self.workers)
        jobs = [worker.episodes.remote(shared, each, noise, random_eps, int(rng.integers(2 ** 31)))
                for worker in self.workers]
        return [episode for batch in ray.get(jobs) for episode in batch]

    def close(self) -> None:
        for worker in self.workers:
            ray.kill(worker)
        self.workers = []
