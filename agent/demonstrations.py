"""Demonstrations: successful episodes of an expert (LeverPull's scripted expert, or any MODULE:NAME),
recorded as the rollouts record them, for training from demonstrations (agent.train)."""

from __future__ import annotations

import importlib
from typing import Callable

import numpy as np

from agent.episodes import import_env_module, in_processes, make_env, rollout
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
    found = in_processes(_record_demonstrations, jobs)
    kept = [episode for worker in found for episode in worker[0]]
    if len(kept) < episodes:
        tried = sum(worker[1] for worker in found)
        raise InvalidValue(f"the expert succeeded in {len(kept)} of {tried} episodes, fewer than the "
                           f"{episodes} demonstrations asked for; ask for fewer or use a better expert")
    return kept


def _record_demonstrations(env_id: str, env_kwargs: dict, env_module: str | None, expert: str, quota: int,
                           first_seed: int, seed_step: int) -> tuple[list[dict], int]:
    """(up to `quota` successful episodes, attempts made) of one worker. An expert is told the action
    a safety filter let through (info["safety_applied"]), so its idea of the joint targets stays true."""
    import_env_module(env_module)
    env = make_env(env_id, env_kwargs)
    demonstrator = load_expert(expert)(env)
    single = lambda obs: {k: v[0] for k, v in obs.items()}  # noqa: E731

    def applied(info: dict) -> None:
        if "safety_applied" in info:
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
