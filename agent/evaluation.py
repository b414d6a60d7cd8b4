"""How well a policy does: its test success in training, and `evaluate` on a saved policy's own
environment (episode i from seed + i, the same figure in any number of processes)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from agent.episodes import explore, import_env_module, in_processes, make_env, rollout
from agent.policy import Policy, wilson_interval
from models.errors import InvalidValue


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
    successes = sum(in_processes(_successes, [(policy, overrides, part) for part in parts]))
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
