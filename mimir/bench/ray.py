"""`mimir bench ray`: training throughput with the episodes on Ray workers against the local trainer.

The same short training run (the thesis's cycle: 2 episodes, 40 updates of 128) three ways: the
local trainer (two rollout worker processes), and 1 and 2 Ray rollout workers on a local cluster
(the learner in this process). Reported: training env steps per second of each, and the parts
that bound scaling out: one cycle's updates (the learner, serial with the rollouts), the policy's
size and the time to put it in the object store (the broadcast), one worker's episode rate.
"""

from __future__ import annotations

import pickle
import time

import numpy as np

from agent.her import HerConfig
from mimir.recipe import ENV_ID, ENV_MODULE


def _throughput(config: HerConfig, env_kwargs: dict, workers: int) -> dict:
    from agent.train import TrainOptions, train

    began = time.perf_counter()
    policy, history = train(TrainOptions(ENV_ID, config, env_kwargs, ENV_MODULE, ray_workers=workers))
    record = history[-1]
    return {"workers": workers, "env_steps": record["env_steps"], "seconds": record["elapsed"],
            "env_steps_per_s": record["env_steps"] / record["elapsed"], "with_start_up_s": time.perf_counter() - began,
            "policy": policy}


def _update_seconds(config: HerConfig, policy) -> float:
    """One cycle's updates on a buffer of random transitions shaped like LeverPull's."""
    from agent.her import DDPG

    layout = policy.meta["layout"]
    dims = {"observation": layout["observation"], "goal": layout["desired_goal"], "action": layout["action"]}
    agent, rng = DDPG(dims, config), np.random.default_rng(0)
    size = config.batch_size
    batch = {"obs": rng.standard_normal((size, dims["observation"])),
             "next_obs": rng.standard_normal((size, dims["observation"])), "goal": rng.standard_normal((size, dims["goal"])),
             "action": rng.uniform(-1, 1, (size, dims["action"])),
             "reward": -rng.integers(0, 2, size).astype(float)}
    agent.update(batch)
    began = time.perf_counter()
    for _ in range(config.batches):
        agent.update(batch)
    agent.update_targets()
    return time.perf_counter() - began


def benchmark(cycles: int = 10, episode_steps: int = 100, seed: int = 0) -> dict:
    import ray
    import torch

    import mimir.envs  # noqa: F401  registers the env in this process

    config = HerConfig(epochs=1, cycles=cycles, test_episodes=2, seed=seed)
    env_kwargs = {"max_episode_steps": episode_steps}
    local = _throughput(config, env_kwargs, 0)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        runs = [_throughput(config, env_kwargs, workers) for workers in (1, 2)]
        policy = runs[-1]["policy"]
        began = time.perf_counter()
        for _ in range(20):
            ray.put(policy)
        put_ms = (time.perf_counter() - began) / 20 * 1e3
    finally:
        ray.shutdown()
    torch.set_num_threads(1)
    update_s = _update_seconds(config, local["policy"])
    cycle_steps = config.episodes_per_cycle * episode_steps
    for run in (local, *runs):
        run.pop("policy")
    return {"cycles": cycles, "episode_steps": episode_steps, "local": local, "ray": runs,
            "update_s_per_cycle": update_s, "policy_bytes": len(pickle.dumps(policy)), "put_ms": put_ms,
            "learner_bound_env_steps_per_s": cycle_steps / update_s}


def format_table(figures: dict) -> str:
    local = figures["local"]
    lines = [f"{figures['cycles']} cycles of {figures['episode_steps']}-step episodes (2 a cycle, 40 updates of 128)",
             f"  local trainer (2 workers)        {local['env_steps_per_s']:7.0f} env steps/s"]
    for run in figures["ray"]:
        name = f"Ray, {run['workers']} worker{'s' if run['workers'] > 1 else ''}"
        lines.append(f"  {name:<34}{run['env_steps_per_s']:7.0f} "
                     f"env steps/s  ({run['env_steps_per_s'] / local['env_steps_per_s']:.2f}x local; "
                     f"{run['with_start_up_s'] - run['seconds']:.0f} s to start)")
    lines += [f"  one cycle's updates               {figures['update_s_per_cycle'] * 1e3:7.0f} ms: no cluster trains "
              f"faster than {figures['learner_bound_env_steps_per_s']:.0f} env steps/s with this cycle",
              f"  the policy a cycle                {figures['policy_bytes'] / 1e3:7.0f} kB, "
              f"{figures['put_ms']:.1f} ms into the object store"]
    return "\n".join(lines)
