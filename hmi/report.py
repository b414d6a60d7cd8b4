"""`mimir report LOG --out DIR`: the thesis's chapter-5 figures (Figs. 5.5-5.8) and the safety
filter's record, drawn from a run log, with one HTML page that shows them and the run's summary.

`summary(log)` is the one run summary: `mimir demo` prints it for the log it has just written, and
`mimir report` shows it for any log, so the two never disagree. Success is the run log's `/outcome`
record (the task's rule on the lever as the run ended); a log cut short before it has none and is
judged by the same rule on its last lever reading."""

from __future__ import annotations

import html
import json
import math
from pathlib import Path

import numpy as np

from hmi.loop import state_name, visited
from hmi.runlog import OUTCOME_TOPIC, RIG_TOPIC, SCENE_TOPIC, TOPICS, read_log
from models import omx, task
from models.errors import InvalidValue
from models.workspace import EMPTY, Obstacle, Workspace, scene_from_table

FIGURES = {
    "path_3d.png": "End-effector path and the lever tip's path in 3D, coloured by time (Fig. 5.5)",
    "polar.png": "End-effector path in the XY plane and the lever in the XZ plane, polar, with the goal threshold (Fig. 5.6)",
    "pose_state.png": "End-effector pose and the state machine's state over time (Fig. 5.7)",
    "lever.png": "Lever angle and position, measured and estimated; cumulative reward and the let-go (Fig. 5.8)",
    "safety.png": "The safety filter: clearance, interventions and backup plans over time",
}


def _series(messages: list[dict], key: str, width: int | None = None) -> np.ndarray:
    values = [m.get(key) for m in messages]
    if width is None:
        return np.array([np.nan if v is None else float(v) for v in values])
    return np.array([[np.nan] * width if v is None else v for v in values], dtype=float)


def load(path: Path) -> dict:
    """The log's topics cut to the ticks every topic has (a killed run may have torn its last one)."""
    log = read_log(path)
    ticks = min(len(log.get(topic, [])) for topic in TOPICS)
    if ticks == 0:
        raise InvalidValue(f"{path} holds no complete tick; is it a run log written by mimir?")
    for topic, fields in TOPICS.items():
        for message in log[topic][:ticks]:
            if not isinstance(message, dict) or set(fields) - set(message):
                raise InvalidValue(f"{path} is not a mimir run log: a {topic} message lacks "
                                   f"{', '.join(sorted(set(fields) - set(message or {})))}")
    outcome = log.get(OUTCOME_TOPIC, [])
    if outcome and not (isinstance(outcome[-1], dict) and set(OUTCOME_FIELDS) <= set(outcome[-1])):
        raise InvalidValue(f"{path} is not a mimir run log: its {OUTCOME_TOPIC} record lacks {', '.join(OUTCOME_FIELDS)}")
    rig = log.get(RIG_TOPIC, [])  # a log written before rigs varied has none
    return {**{topic: log[topic][:ticks] for topic in TOPICS}, OUTCOME_TOPIC: outcome[-1:],
            SCENE_TOPIC: _workspace(log.get(SCENE_TOPIC, []), path),
            RIG_TOPIC: rig[0].get("variation") if rig and isinstance(rig[0], dict) else None}


def _workspace(records: list, path: Path) -> Workspace:
    """The obstacles a log's /scene record names (a log written before there were scenes has none)."""
    if not records:
        return EMPTY
    if not isinstance(records[0], dict):
        raise InvalidValue(f"{path} is not a mimir run log: its {SCENE_TOPIC} record is not a table")
    return scene_from_table(records[0], f"{path} {SCENE_TOPIC}")


OUTCOME_FIELDS = ("final_angle", "judged_on", "goal", "success")


def outcome(log: dict) -> dict:
    """The run's verdict: its /outcome record, or for a log cut short before one, the task's rule on
    its last lever reading."""
    if log[OUTCOME_TOPIC]:
        return log[OUTCOME_TOPIC][0]
    readings = [m["angle_measured"] for m in log["/lever"] if m["angle_measured"] is not None]
    final, goal = (readings[-1] if readings else math.nan), log["/tick"][-1]["goal"]
    return {"final_angle": final, "judged_on": "the last lever reading (the run was cut short)", "goal": goal,
            "success": bool(task.is_success(final, goal)), "agent": None}


def summary(log: dict) -> dict:
    ticks, safety = log["/tick"], log["/safety"]
    verdict = outcome(log)
    final = verdict["final_angle"]
    clearance = _series(safety, "min_clearance")
    solve_ms = _series(safety, "solve_time") * 1e3
    return {
        "success": bool(verdict["success"]),
        "goal_deg": round(math.degrees(verdict["goal"]), 2),
        "final_angle_deg": round(math.degrees(final), 2) if final is not None and math.isfinite(final) else None,
        "judged_on": verdict["judged_on"],
        "agent": verdict.get("agent"),
        "states_visited": visited(state_name(t["state"], t["ai_phase"]) for t in ticks),
        "let_go": bool(any(t["let_go"] for t in ticks)),
        "bulb_lit": bool(any(t["bulb"] for t in ticks)),
        "collision_ticks": int(sum(t["collisions"] > 0 for t in ticks)),
        "interventions": int(sum(s["intervened"] for s in safety)),
        "backup_used": int(sum(s["backup_used"] for s in safety)),
        "min_clearance_m": round(float(np.nanmin(clearance)), 4) if np.any(np.isfinite(clearance)) else None,
        "obstacles": [o.name for o in log[SCENE_TOPIC].obstacles],
        "rig_variation": log[RIG_TOPIC],
        "ticks": len(ticks),
        "duration_s": round(ticks[-1]["time"] - ticks[0]["time"] + task.CONTROL_PERIOD, 2),
        "filter_ms_p50": round(float(np.nanpercentile(solve_ms, 50)), 3),
        "filter_ms_p99": round(float(np.nanpercentile(solve_ms, 99)), 3),
    }


def outline(obstacle: Obstacle) -> list[np.ndarray]:
    """Polylines (each (N, 3), world) that draw an obstacle: a box's edges; a cylinder's or a
    capsule's end circles and four sides; a sphere's three great circles."""
    pose, half = obstacle.pose(), np.array(obstacle.half)
    to_world = lambda points: points @ pose[:3, :3].T + pose[:3, 3]  # noqa: E731
    turn = np.linspace(0.0, 2.0 * np.pi, 33)
    circle = np.column_stack([np.cos(turn), np.sin(turn), np.zeros_like(turn)])
    if obstacle.shape == "box":
        corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * half
        edges = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]
        return [to_world(corners[[a, b]]) for a, b in edges]
    if obstacle.shape == "sphere":
        return [to_world(obstacle.radius * circle[:, axes]) for axes in ([0, 1, 2], [0, 2, 1], [2, 0, 1])]
    r, h = obstacle.radius, half[2]
    ends = [to_world(r * circle + [0.0, 0.0, z]) for z in (-h, h)]
    sides = [to_world(np.array([[r * np.cos(a), r * np.sin(a), -h], [r * np.cos(a), r * np.sin(a), h]]))
             for a in np.linspace(0.0, 1.5 * np.pi, 4)]
    return ends + sides


def draw(log: dict, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    t = _series(log["/tick"], "time")
    t = t - t[0]
    tool = _series(log["/arm"], "tool", 3)
    q = _series(log["/arm"], "q", 4)
    tip = _series(log["/lever"], "tip", 3)
    hinge = _series(log["/lever"], "position_measured", 3)
    measured = _series(log["/lever"], "angle_measured")
    estimated = _series(log["/lever"], "angle_estimated")
    estimated_position = _series(log["/lever"], "position_estimated", 3)
    goal = _series(log["/tick"], "goal")
    written = []

    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    path = ax.scatter(tool[:, 0], tool[:, 1], tool[:, 2], c=t, cmap="viridis", s=4, label="end effector")
    ax.scatter(tip[:, 0], tip[:, 1], tip[:, 2], c=t, cmap="autumn", s=4, label="lever tip")
    for obstacle in log[SCENE_TOPIC].obstacles:
        for line in outline(obstacle):
            ax.plot(*line.T, color="tab:gray", linewidth=0.8)
        ax.text(*obstacle.center, obstacle.name, fontsize=7, color="dimgray")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.legend(loc="upper left")
    fig.colorbar(path, ax=ax, shrink=0.6, label="time (s)")
    written.append(_save(fig, out / "path_3d.png"))

    fig = plt.figure(figsize=(10, 4.5))
    top = fig.add_subplot(1, 2, 1, projection="polar")
    top.scatter(np.arctan2(tool[:, 1], tool[:, 0] - omx.BASE_X), np.hypot(tool[:, 0] - omx.BASE_X, tool[:, 1]),
                c=t, cmap="viridis", s=4)
    top.set_title("end effector, XY plane (bearing, radius m)")
    side = fig.add_subplot(1, 2, 2, projection="polar")
    side.set_theta_zero_location("N")
    side.scatter(measured, np.full_like(measured, 1.0), c=t, cmap="autumn", s=6, label="lever (measured)")
    final_goal = goal[-1]
    side.fill_between(np.linspace(final_goal - task.SUCCESS_THRESHOLD, final_goal + task.SUCCESS_THRESHOLD, 20),
                      0, 1.1, color="tab:green", alpha=0.3, label="goal threshold")
    side.set_ylim(0, 1.15)
    side.set_yticklabels([])
    side.set_title("lever, XZ plane (the arm is to the left)")
    side.legend(loc="lower left", fontsize=8)
    written.append(_save(fig, out / "polar.png"))

    states = [m["state"] for m in log["/tick"]]
    names = list(dict.fromkeys(states))
    fig, (pose, fsm) = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    for i, axis in enumerate("xyz"):
        pose.plot(t, tool[:, i], label=f"{axis} (m)")
    pose.plot(t, [omx.tool_pitch(row) for row in q], label="pitch (rad)")
    pose.legend(ncol=4, fontsize=8)
    pose.set_ylabel("end-effector pose")
    fsm.step(t, [names.index(s) for s in states], where="post")
    fsm.set_yticks(range(len(names)), names)
    fsm.set_xlabel("time (s)")
    written.append(_save(fig, out / "pose_state.png"))

    reward = _series(log["/tick"], "reward")
    let_go = np.array([m["let_go"] for m in log["/tick"]], dtype=float)
    fig, axes = plt.subplots(2, 2, figsize=(11, 6), sharex=True)
    axes[0, 0].plot(t, np.degrees(measured), label="measured")
    axes[0, 0].plot(t, np.degrees(estimated), label="estimated")
    axes[0, 0].plot(t, np.degrees(goal), "--", label="goal")
    axes[0, 0].set_ylabel("lever angle (deg)")
    axes[0, 0].legend(fontsize=8)
    for i, axis in ((0, "x"), (2, "z")):
        axes[0, 1].plot(t, hinge[:, i], label=f"{axis} measured")
        axes[0, 1].plot(t, estimated_position[:, i], label=f"{axis} estimated")
    axes[0, 1].set_ylabel("lever position (m)")
    axes[0, 1].legend(fontsize=8)
    axes[1, 0].plot(t, np.nancumsum(reward))
    axes[1, 0].set_ylabel("cumulative reward")
    axes[1, 1].step(t, let_go, where="post")
    axes[1, 1].set_ylabel("let go at the goal")
    for axis in axes[1]:
        axis.set_xlabel("time (s)")
    if np.all(np.isnan(estimated)):
        axes[0, 0].set_title("no estimated lever source in this run", fontsize=9)
    written.append(_save(fig, out / "lever.png"))

    safety = log["/safety"]
    clearance = _series(safety, "min_clearance")
    intervened = np.array([s["intervened"] for s in safety])
    backup = np.array([s["backup_used"] for s in safety])
    fig, (top_axis, bottom) = plt.subplots(2, 1, figsize=(10, 5), sharex=True)
    top_axis.plot(t, clearance * 1e3)
    top_axis.set_ylabel("closest constrained pair (mm)")
    bottom.plot(t, _series(safety, "delta_norm"), label="|safe - nominal| (rad)")
    bottom.scatter(t[intervened], np.zeros(intervened.sum()), marker="|", color="tab:red", label="intervened")
    bottom.scatter(t[backup], np.zeros(backup.sum()), marker="x", color="black", label="backup plan")
    bottom.set_xlabel("time (s)")
    bottom.legend(fontsize=8)
    written.append(_save(fig, out / "safety.png"))
    return written


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def report(log_path: Path, out: Path) -> Path:
    log = load(Path(log_path))
    figures = draw(log, Path(out))
    facts = summary(log)
    rows = "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(json.dumps(v))}</td></tr>" for k, v in facts.items())
    images = "".join(f"<h2>{html.escape(FIGURES[p.name])}</h2><img src='{p.name}' style='max-width:100%'>"
                     for p in figures)
    page = Path(out) / "index.html"
    page.write_text(f"<!doctype html><html><head><meta charset='utf-8'><title>Mimir run {html.escape(str(log_path))}"
                    f"</title></head><body><h1>Mimir run</h1><p>log: {html.escape(str(log_path))}</p>"
                    f"<table>{rows}</table>{images}</body></html>\n")
    (Path(out) / "summary.json").write_text(json.dumps(facts, indent=2) + "\n")
    return page
