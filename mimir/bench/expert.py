"""`mimir bench expert`: the scripted expert on LeverPull episodes, each described as it ends."""

from __future__ import annotations

import math

from mimir.envs import make_lever_pull
from sim.expert import run_episode
from sim.lever_pull import LeverPullConfig


def benchmark(episodes: int, seed: int = 0, config: LeverPullConfig | None = None, goal: float | None = None,
              lever_x: float | None = None, progress=print, safety_filter: bool = False) -> dict:
    env = make_lever_pull(config, safety_filter=safety_filter)
    options = {}
    if goal is not None:
        options["goal"] = goal
    if lever_x is not None:
        options["lever_base_x"] = lever_x
    successes = 0
    try:
        for episode in range(episodes):
            result = run_episode(env, seed=seed + episode, options=options or None)
            successes += result["success"]
            progress(describe(episode, result))
    finally:
        env.close()
    return {"episodes": episodes, "successes": successes, "success_rate": successes / episodes}


def describe(episode: int, result: dict) -> str:
    start = "on the lever" if result["start_on_lever"] else "from home"
    collisions = ", ".join(f"{part} on {what}" for part, what in result["collisions"]) or "none"
    return (f"episode {episode}: goal {math.degrees(result['goal']):+.1f} deg, start {start} at "
            f"{math.degrees(result['start_angle']):+.1f} deg, final {math.degrees(result['final_angle']):+.1f} deg, "
            f"{'SUCCESS' if result['success'] else 'FAILED'} after {result['steps']} steps "
            f"(expert phase {result['phase']}), collisions: {collisions}")
