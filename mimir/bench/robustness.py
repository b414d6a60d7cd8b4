"""`mimir bench robustness`: a policy on rigs that differ from the model (sim.variation).

The same episode seeds on the nominal rig, with each factor alone at each end of its range, and
with all factors drawn together; per condition success (with its Wilson interval), collision
episodes, the arm's closest approach to anything it may not touch, and the filter's interventions.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from agent.episodes import import_env_module, in_processes
from agent.evaluation import policy_env
from agent.policy import Policy, wilson_interval
from mimir.bench.safety import measure_episode
from mimir.recipe import ENV_MODULE
from sim.variation import WIDE, DrawnRig, RigVariation

NOMINAL = "nominal"
ALL_DRAWN = "all drawn together"


def conditions(variation: RigVariation = WIDE) -> list[tuple[str, DrawnRig | None]]:
    """(name, rig) for each condition; rig None: drawn per episode from `variation`."""
    return [(NOMINAL, DrawnRig.nominal()), *variation.ends(), (ALL_DRAWN, None)]


def benchmark(policy_path: Path, episodes: int = 50, seed: int = 0, workers: int = 2, variation: RigVariation = WIDE,
              progress: Callable[[str], None] | None = None) -> dict:
    import_env_module(ENV_MODULE)
    policy = Policy.load(policy_path)
    results = {}
    for name, rig in conditions(variation):
        if progress:
            progress(f"{name} ({len(results) + 1}/{len(conditions(variation))})")
        overrides = {"variation": variation} if rig is None else {}
        parts = [range(seed + w, seed + episodes, workers) for w in range(min(workers, episodes))]
        records = [r for part in in_processes(_episodes, [(policy, overrides, rig, p) for p in parts]) for r in part]
        results[name] = summarise(records)
    return {"policy": str(policy_path), "episodes": episodes, "seed": seed, "variation": _plain(variation),
            "conditions": results}


def summarise(records: list[dict]) -> dict:
    successes = sum(r["success"] for r in records)
    low, high = wilson_interval(successes, len(records))
    return {"episodes": len(records), "successes": successes, "success_rate": successes / len(records),
            "ci95": [low, high], "collision_episodes": sum(r["collision_steps"] > 0 for r in records),
            "min_clearance_m": min(r["min_clearance"] for r in records),
            "interventions_per_episode": float(np.mean([r["interventions"] for r in records]))}


def _episodes(policy: Policy, overrides: dict, rig: DrawnRig | None, seeds: range) -> list[dict]:
    """Each episode of these seeds on `rig` (None: the env draws one), in a process of its own."""
    env = policy_env(policy, overrides)
    try:
        return [measure_episode(env, lambda _: policy, seed, True, rig) for seed in seeds]
    finally:
        env.close()


def _plain(variation: RigVariation) -> dict:
    return {name: list(value) if isinstance(value, tuple) else value for name, value in vars(variation).items()}


def format_table(figures: dict) -> str:
    lines = [f"{'condition':<28} {'success':>8} {'95% interval':>15} {'collisions':>10} {'closest':>9} "
             f"{'interventions':>13}"]
    for name, m in figures["conditions"].items():
        low, high = m["ci95"]
        lines.append(f"{name:<28} {m['success_rate']:>8.2f} {f'{low:.2f}-{high:.2f}':>15} {m['collision_episodes']:>10} "
                     f"{m['min_clearance_m'] * 1000:>7.1f}mm {m['interventions_per_episode']:>13.1f}")
    lines.append(f"{figures['episodes']} episodes a condition from seed {figures['seed']}, policy {figures['policy']}")
    return "\n".join(lines)


def plot(figures: dict, path: Path) -> None:
    """Success by condition, with its 95 % interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(figures["conditions"])
    rates = np.array([figures["conditions"][n]["success_rate"] for n in names])
    bounds = np.array([figures["conditions"][n]["ci95"] for n in names])
    fig, ax = plt.subplots(figsize=(10, 0.32 * len(names) + 1.2))
    y = np.arange(len(names))
    ax.errorbar(rates, y, xerr=[rates - bounds[:, 0], bounds[:, 1] - rates], fmt="o", capsize=3)
    ax.set_yticks(y, names)
    ax.invert_yaxis()
    ax.set_xlabel("success rate (95 % Wilson interval)")
    ax.set_xlim(0, 1.02)
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
