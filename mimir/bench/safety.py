"""`mimir bench safety`: the same command streams run raw and through the filter in MuJoCo.

MuJoCo's contacts are the ground truth (independent of Drake); the clearance figure is the
smallest signed distance Drake's model gives for the measured joints each step.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from hmi.operator import FASTEST, OperatorRates, operator_command
from models import Agent, omx, task
from models.workspace import EMPTY, Workspace
from safety.filter import SafetyConfig
from safety.model import SafetyModel
from safety.wrapper import SafetyFilterWrapper
from sim.expert import ScriptedExpert
from sim.lever_pull import LeverPullEnv
from sim.variation import DrawnRig

ADVERSARIAL_STEPS = 120  # steps of an adversarial episode (6 s): long enough to hit anything
ENCODER_TICK = 2 * math.pi / 4096  # rad: a joint this near its limit has reached it
SLOWEST_KEPT = 10  # slowest filter calls the report names
# `--variation`: an arm that lags its set point as a soft servo behind a slow adapter would
LAGGING_RIG = replace(DrawnRig.nominal(), latency_steps=2, servo_stiffness=np.full(4, 0.6))


@dataclass
class Stream:
    """A source of actions for one episode: `make(env, rng)` gives its agent (models.Agent)."""

    name: str
    make: Callable[[LeverPullEnv, np.random.Generator], Agent]
    steps: int | None = None  # None: the env's episode length
    env_options: dict = field(default_factory=dict)  # LeverPull options, e.g. the lever source


class Acting:
    """An agent of a function of the observation alone: nothing to reset, nothing to follow."""

    def __init__(self, act: Callable[[dict], np.ndarray]):
        self.act = act

    def reset(self, observation: dict) -> None:
        pass

    def applied(self, action: np.ndarray) -> None:
        pass


def _expert(env, rng):
    return ScriptedExpert(env)


def _policy(path: Path):
    from agent.policy import Policy

    policy = Policy.load(path)
    return lambda env, rng: policy


def _random(env, rng):
    return Acting(lambda obs: rng.uniform(-1.0, 1.0, 4).astype(np.float32))


def _constant(action):
    return lambda env, rng: Acting(lambda obs: np.asarray(action, dtype=np.float32))


def _toward(position, pitch):
    """Drive the joints straight at the configuration that puts the tool at `position`."""
    return lambda env, rng: _driving_at(_reachable(env.unwrapped.arm.lever_base + np.asarray(position), pitch), env)


def _driving_at(goal: np.ndarray, env) -> Acting:
    """Joints 2-4 at full speed straight at `goal`'s."""
    def act(obs):
        q = np.array([0.0, *obs["observation"][1:4]])
        return np.array([0.0, *np.clip((goal[1:] - q[1:]) / env.unwrapped.config.action_scale * 3, -1, 1)],
                        dtype=np.float32)
    return Acting(act)


def _at_first_pitch(target: np.ndarray, pitches) -> np.ndarray | None:
    """Joints putting the tool at `target` at the first of `pitches` that reaches it (None: none does)."""
    for pitch in pitches:
        try:
            return omx.inverse_kinematics(target, float(pitch))
        except omx.UnreachableError:
            continue
    return None


def _reachable(target: np.ndarray, pitch: float) -> np.ndarray:
    """Joints for the target at the pitch, or at the nearest pitch toward level that reaches it."""
    q = _at_first_pitch(target, np.linspace(pitch, 0.0, 15))
    if q is None:
        raise omx.UnreachableError(f"no pitch between {pitch:.2f} and 0 reaches {np.round(target, 3).tolist()}")
    return q


def _operator(env, rng):
    """The operator's gestures at their fastest: each second a new random r / z / tilt direction."""
    state = {"rates": OperatorRates(), "left": 0}

    def act(obs):
        if state["left"] == 0:
            signs = rng.choice([-1.0, 0.0, 1.0], size=3)
            state["rates"] = OperatorRates(radius=signs[0] * FASTEST.radius, height=signs[1] * FASTEST.height,
                                           tilt=signs[2] * FASTEST.tilt)
            state["left"] = round(1.0 / env.unwrapped.config.control_period)
        state["left"] -= 1
        q = np.array([0.0, *obs["observation"][1:4]])
        try:
            command = operator_command(q, state["rates"], 0.0, env.unwrapped.config.control_period)
        except omx.UnreachableError:
            return np.zeros(4, dtype=np.float32)  # the motion controller refuses: hold
        return task.command_to_action(command, 0.0, env.unwrapped.config.action_scale)
    return Acting(act)


def streams(policy: Path | None = None) -> list[Stream]:
    """The scenarios; the trained policy's two (measured and estimated lever) when `policy` is given."""
    found = [] if policy is None else [
        Stream("policy_measured", _policy(policy)),
        Stream("policy_estimated", _policy(policy), env_options={"lever_source": "estimated"})]
    found += [Stream("expert", _expert),
             Stream("random_full_speed", _random, ADVERSARIAL_STEPS),
             Stream("into_floor", _toward([-0.08, 0.0, -0.08], 1.2), ADVERSARIAL_STEPS),
             Stream("into_lever_housing", _toward([0.0, 0.0, 0.0], 1.4), ADVERSARIAL_STEPS),
             Stream("out_of_reach", _constant([0.0, 1.0, -1.0, -1.0]), ADVERSARIAL_STEPS),
             Stream("operator_fastest", _operator, ADVERSARIAL_STEPS)]
    for joint in (1, 2, 3):
        for sign, side in ((-1.0, "low"), (1.0, "high")):
            action = np.zeros(4)
            action[joint] = sign
            found.append(Stream(f"joint{joint + 1}_limit_{side}", _constant(action), ADVERSARIAL_STEPS))
    return found


def at_a_limit(q: np.ndarray) -> bool:
    """A joint at (within one encoder tick of) or past its limit: driven into the end stop."""
    return bool(np.any(q <= omx.LOWER + ENCODER_TICK) or np.any(q >= omx.UPPER - ENCODER_TICK))


def _into_obstacle(env, rng):
    """Drive the joints straight at a pose with the tool in one of the scene's obstacles where it
    crosses the arm's plane (LeverPull holds joint 1), the reachable one nearest the tool; none
    reachable, or none at all: into the floor."""
    tool = env.unwrapped.arm.tool_position()
    for obstacle in sorted(env.unwrapped.workspace.obstacles, key=lambda o: np.linalg.norm(np.array(o.center) - tool)):
        goal = _reaching(np.array([obstacle.center[0], 0.0, obstacle.center[2]]))
        if goal is not None:
            return _driving_at(goal, env)
    return _toward([-0.08, 0.0, -0.08], 1.2)(env, rng)


def _reaching(target: np.ndarray) -> np.ndarray | None:
    """Joints putting the tool at `target` with joint 1 facing it, at the first pitch that does (None: none)."""
    return _at_first_pitch(target, np.linspace(-1.2, 1.2, 13))


def scene_streams(policy: Path | None = None) -> list[Stream]:
    """The scenarios among obstacles: all of `streams`, and one driving into an obstacle."""
    return streams(policy) + [Stream("into_obstacle", _into_obstacle, ADVERSARIAL_STEPS)]


def run_episode(stream: Stream, filtered: bool, seed: int, solver: str = SafetyConfig.solver,
                workspace: Workspace = EMPTY, rig: DrawnRig | None = None) -> dict:
    """One episode of `stream`, raw or filtered, among `workspace`, on `rig` (None: the model's)."""
    rng = np.random.default_rng(seed)
    env = LeverPullEnv(max_episode_steps=stream.steps or task.EPISODE_STEPS, workspace=workspace,
                       **stream.env_options)
    if filtered:
        env = SafetyFilterWrapper(env, solver)
    try:
        return measure_episode(env, lambda made: stream.make(made, rng), seed, filtered, rig)
    finally:
        env.close()


def measure_episode(env, make_agent: Callable[[LeverPullEnv], Agent], seed: int, filtered: bool,
                    rig: DrawnRig | None = None) -> dict:
    """One episode on a LeverPull env (behind the agent's filter if `filtered`) from `seed`, on `rig`,
    by the agent `make_agent(env)` makes once it is reset: what touched, the joints at their limits,
    the closest approach, and what the filter did step by step."""
    obs, info = env.reset(seed=seed, options=None if rig is None else {"rig": rig})
    agent = make_agent(env)
    agent.reset(obs)
    arm = env.unwrapped.arm
    measure = SafetyModel(float(arm.lever_base[0]), influence=0.3, workspace=env.unwrapped.workspace)
    record = {"collision_steps": 0, "limit_violations": 0, "min_clearance": math.inf, "deltas": [],
              "interventions": 0, "backup_used": 0, "infeasible": 0, "latency": [], "step_time": []}
    done = False
    while not done:
        action = np.asarray(agent.act(obs), dtype=np.float32)
        began = time.perf_counter()
        obs, _, terminated, truncated, info = env.step(action)
        record["step_time"].append(time.perf_counter() - began)
        done = terminated or truncated
        if filtered:
            report = env.get_wrapper_attr("report")
            agent.applied(env.get_wrapper_attr("applied"))
            record["deltas"].append(report.delta_norm)
            record["interventions"] += report.intervened
            record["backup_used"] += report.backup_used
            record["infeasible"] += report.infeasible
            record["latency"].append(report.solve_time)
        q = arm.state().q
        record["collision_steps"] += bool(info["collisions"])
        record["limit_violations"] += at_a_limit(q)
        measure.set_configuration(q, arm.state().gripper, info["lever_angle"])
        record["min_clearance"] = min(record["min_clearance"], measure.clearances().closest()[0])
    record["success"] = bool(info["is_success"])
    return record


def summarise(records: list[dict]) -> dict:
    deltas = np.concatenate([r["deltas"] for r in records]) if records and records[0]["deltas"] else np.zeros(0)
    return {
        "episodes": len(records),
        "success_rate": float(np.mean([r["success"] for r in records])),
        "collision_episodes": int(sum(r["collision_steps"] > 0 for r in records)),
        "collision_steps_per_episode": float(np.mean([r["collision_steps"] for r in records])),
        "min_clearance_m": float(min(r["min_clearance"] for r in records)),
        "limit_violations": int(sum(r["limit_violations"] for r in records)),
        "interventions": int(np.sum(deltas > 1e-6)),
        "mean_intervention": float(deltas.mean()) if deltas.size else 0.0,
        "max_intervention": float(deltas.max()) if deltas.size else 0.0,
        "backup_used": int(sum(r["backup_used"] for r in records)),
        "infeasible": int(sum(r["infeasible"] for r in records)),
    }


def benchmark(episodes: int = 5, seed: int = 0, reference_samples: int = 10,
              progress: Callable[[str], None] | None = None, policy: Path | None = None,
              solver: str = SafetyConfig.solver, workspaces: list[Workspace] | None = None,
              rig: DrawnRig | None = None) -> dict:
    """Every stream raw and filtered; `policy` (a saved policy's path) adds its scenarios. With
    `workspaces`, `episodes` of each stream in each of them (and a stream into an obstacle); with
    `rig`, on that rig instead of the model's (sim.variation)."""
    SafetyConfig(solver=solver)  # a bad name fails here, not after the first scenario
    gap = None
    if reference_samples:  # first: a failure here should not cost the long runs below
        from safety.reference import linearisation_gap

        if progress:
            progress(f"CasADi reference on {reference_samples} sampled states")
        gap = linearisation_gap(reference_samples, seed)
    results, latency, distributions, slowest, env_steps = {}, [], {}, [], []
    places = [(w, seed + e) for w in workspaces for e in range(episodes)] if workspaces else \
        [(EMPTY, seed + e) for e in range(episodes)]
    for stream in (scene_streams(policy) if workspaces else streams(policy)):
        results[stream.name] = {}
        for mode in ("raw", "filtered"):
            records = []
            for episode, (workspace, episode_seed) in enumerate(places):
                records.append(run_episode(stream, mode == "filtered", episode_seed, solver, workspace, rig))
                latency += records[-1]["latency"]
                if mode == "raw":  # the bare env's step, the filter's yardstick
                    env_steps += records[-1]["step_time"]
                slowest = _slowest_calls(slowest, records[-1]["latency"], stream.name, episode_seed)
                if progress:
                    progress(f"{stream.name} {mode} {episode + 1}/{len(places)}")
            results[stream.name][mode] = summarise(records)
            if mode == "filtered":
                results[stream.name][mode]["latency_ms"] = _percentiles(
                    np.concatenate([r["latency"] for r in records]) * 1e3)
            distributions.setdefault(stream.name, {})[mode] = {
                "min_clearance_m": [r["min_clearance"] for r in records],
                "collision_steps": [r["collision_steps"] for r in records]}
    lat = np.array(latency) * 1e3
    percentiles = _percentiles(lat)
    env_step_ms = float(np.mean(env_steps) * 1e3)
    totals = {mode: {key: int(sum(r[mode][key] for r in results.values()))
                     for key in ("episodes", "collision_episodes", "limit_violations")} for mode in ("raw", "filtered")}
    return {"scenarios": results, "totals": totals, "scenes": [w.table() for w in workspaces or []],
            "rig": None if rig is None else rig.table(),
            "solver": solver, "linearisation_gap": gap, "distributions": distributions,
            "latency_samples_ms": lat.tolist(), "latency_ms": percentiles, "slowest_calls": slowest,
            "env_step_ms": env_step_ms, "latency_over_env_step": {k: v / env_step_ms for k, v in percentiles.items()},
            "not_run": {} if policy else {"policy_measured": "no policy given, and none shipped",
                                          "policy_estimated": "no policy given, and none shipped"}}


COST_COUNTS = (0, 8, 32)  # obstacles in a scene, for what they cost a filter call
COST_STREAMS = ("expert", "random_full_speed", "operator_fastest", "into_floor")


def obstacle_cost(episodes: int = 2, seed: int = 0, counts: tuple[int, ...] = COST_COUNTS,
                  progress: Callable[[str], None] | None = None) -> dict:
    """The filter call's p50 / p99 against one bare env step, in random scenes of each obstacle count,
    in one run: per count `episodes` of each of COST_STREAMS filtered (the calls) and raw (the steps)."""
    from sim.scenes import random_scene

    rng = np.random.default_rng(seed)
    chosen = [s for s in streams() if s.name in COST_STREAMS]
    figures = {}
    for count in counts:
        workspace = random_scene(rng, 0.25, count, across=min(count, 2), count=count) if count else EMPTY
        calls, steps = [], []
        for stream in chosen:
            for episode in range(episodes):
                calls += run_episode(stream, True, seed + episode, workspace=workspace)["latency"]
                steps += run_episode(stream, False, seed + episode, workspace=workspace)["step_time"]
                if progress:
                    progress(f"{count} obstacles: {stream.name} {episode + 1}/{episodes}")
        ms, step_ms = np.array(calls) * 1e3, float(np.mean(steps) * 1e3)
        p50, p99 = float(np.percentile(ms, 50)), float(np.percentile(ms, 99))
        figures[str(count)] = {"calls": len(calls), "p50_ms": p50, "p99_ms": p99, "env_step_ms": step_ms,
                               "p50_over_step": p50 / step_ms, "p99_over_step": p99 / step_ms}
    return figures


def format_cost(figures: dict) -> str:
    lines = ["obstacles   calls   call p50 / p99 (ms)   env step (ms)   over the step p50 / p99"]
    for count, f in figures.items():
        lines.append(f"{count:>9}  {f['calls']:>6}   {f['p50_ms']:8.3f} / {f['p99_ms']:6.3f}     {f['env_step_ms']:9.3f}"
                     f"        {f['p50_over_step']:.2f}x / {f['p99_over_step']:.2f}x")
    return "\n".join(lines)


def _percentiles(ms: np.ndarray) -> dict:
    return {"p50": float(np.percentile(ms, 50)), "p99": float(np.percentile(ms, 99)), "max": float(ms.max())}


def _slowest_calls(kept: list[dict], latency: list[float], scenario: str, seed: int) -> list[dict]:
    """The SLOWEST_KEPT slowest filter calls so far, with where they happened (to replay them)."""
    calls = [{"scenario": scenario, "seed": seed, "step": step, "ms": seconds * 1e3}
             for step, seconds in enumerate(latency)]
    return sorted(kept + calls, key=lambda call: -call["ms"])[:SLOWEST_KEPT]


def format_table(figures: dict) -> str:
    header = ["scenario", "mode", "eps", "success", "coll.eps", "coll.steps", "min.clear", "limit.viol",
              "interv.", "mean.d", "max.d", "backup", "infeas."]
    lines = ["  ".join(f"{h:>10}" for h in header)]
    for name, modes in figures["scenarios"].items():
        for mode, m in modes.items():
            row = [name[:22], mode, m["episodes"], f"{m['success_rate']:.2f}", m["collision_episodes"],
                   f"{m['collision_steps_per_episode']:.1f}", f"{m['min_clearance_m'] * 1000:.1f}mm",
                   m["limit_violations"], m["interventions"], f"{m['mean_intervention']:.3f}",
                   f"{m['max_intervention']:.3f}", m["backup_used"], m["infeasible"]]
            lines.append("  ".join(f"{str(v):>10}" for v in row))
    for mode, total in figures["totals"].items():
        lines.append(f"{mode}: {total['collision_episodes']} collision episodes and {total['limit_violations']} limit "
                     f"steps in {total['episodes']} episodes" + (f" over {len(figures['scenes'])} scenes"
                                                                  if figures["scenes"] else ""))
    lat = figures["latency_ms"]
    lines.append(f"filter latency ms ({figures['solver']}): p50 {lat['p50']:.3f}  p99 {lat['p99']:.3f}  "
                 f"max {lat['max']:.3f}")
    ratio = figures["latency_over_env_step"]
    lines.append(f"one LeverPull env step (raw runs, mean): {figures['env_step_ms']:.3f} ms; filter call over it: "
                 f"p50 {ratio['p50']:.2f}x  p99 {ratio['p99']:.2f}x")
    gap = figures.get("linearisation_gap")
    if gap:
        lines.append(
            f"linearisation gap over {gap['samples']} states (CasADi/IPOPT, {gap['nlp_solved']} solved): "
            f"cost QP-NLP median {gap['cost_gap_median']:.2e} max {gap['cost_gap_max']:.2e}; first step "
            f"differs median {gap['first_step_difference_median_rad']:.4f} max {gap['first_step_difference_max_rad']:.4f}"
            f" rad; QP plan misses the true constraints by up to {gap['qp_true_violation_max_m'] * 1000:.1f} mm "
            f"(its applied first step by {gap['qp_first_step_true_violation_max_m'] * 1000:.1f} mm)")
    for name, why in figures.get("not_run", {}).items():
        lines.append(f"not run: {name}: {why}")
    return "\n".join(lines)


def plot(figures: dict, path) -> None:
    """Per scenario: each episode's minimum clearance and collision steps, raw against filtered;
    and the filter's latency."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(figures["distributions"])
    fig, (clearance, collisions, latency) = plt.subplots(3, 1, figsize=(12, 11))
    for i, name in enumerate(names):
        for offset, mode, colour in ((-0.18, "raw", "tab:red"), (0.18, "filtered", "tab:green")):
            data = figures["distributions"][name][mode]
            x = np.full(len(data["min_clearance_m"]), i + offset)
            clearance.scatter(x, np.array(data["min_clearance_m"]) * 1000, s=12, color=colour,
                              label=mode if i == 0 else None, alpha=0.7)
            collisions.scatter(x, data["collision_steps"], s=12, color=colour, label=mode if i == 0 else None,
                               alpha=0.7)
    clearance.axhline(SafetyConfig().d_safe * 1000, color="grey", linestyle="--", label="d_safe")
    clearance.axhline(0.0, color="black", linewidth=0.8)
    for axis, label in ((clearance, "minimum clearance per episode (mm)"),
                        (collisions, "collision steps per episode")):
        axis.set_xticks(range(len(names)), names, rotation=30, ha="right", fontsize=8)
        axis.set_ylabel(label)
        axis.legend(fontsize=8)
    latency.hist(figures["latency_samples_ms"], bins=80, color="tab:blue")
    latency.set_xlabel("filter latency per call (ms)")
    latency.set_ylabel("calls")
    latency.set_yscale("log")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
