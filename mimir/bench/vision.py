"""`mimir bench vision`: each camera's estimator against the simulator's ground truth.

The lever camera: random lever angles over the hinge's whole range and random lever positions,
with the arm at home and (as many frames again) with the gripper holding the handle, full frames
rendered by MuJoCo at 640x480 with shadows and variations (light strength, sensor noise, blur),
each through `LeverCameraEstimator`. The end-effector camera: random arm poses, lever angles and
positions from which all three of its markers are in view and face it, the same variations,
through `LeverEstimator`. Both report detection rate, angle and position errors and time per
frame; the `estimated` noise model of LeverPull is fitted to the lever camera's errors. In the
loop: the scripted expert, or a saved policy, on each camera's lever source.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import cv2
import numpy as np

from mimir.sim_vision import HEIGHT, WIDTH, LeverCameraLever, VisionLever, place_in_view
from models import lever, omx, scene, task
from models.errors import InvalidValue
from sim.arm import SimArm
from vision.estimator import LeverEstimator
from vision.lever_camera import LeverCameraEstimator


def vary(image: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    """Sensor noise and blur on a rendered frame."""
    noise = float(rng.uniform(0.0, 6.0))
    blur = int(rng.choice([0, 3, 5]))
    out = image.astype(np.float32) + rng.normal(0.0, noise, image.shape)
    out = np.clip(out, 0, 255).astype(np.uint8)
    if blur:
        out = cv2.GaussianBlur(out, (blur, blur), 0)
    return out, {"noise": noise, "blur": blur}


def benchmark(frames: int = 300, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    arm = SimArm()
    estimator = LeverEstimator()
    matrix = estimator.intrinsics.matrix()
    base_light = arm.model.light_diffuse.copy()
    records = []
    while len(records) < frames:
        angle = float(rng.uniform(*lever.GOAL_RANGE))
        distance = place_in_view(arm, rng, matrix, angle, float(rng.uniform(*scene.LEVER_BASE_X_RANGE)), tries=200)
        if distance is None:
            continue
        light = float(rng.uniform(0.4, 1.2))
        arm.model.light_diffuse[:] = base_light * light
        image, variation = vary(arm.render(scene.EE_CAMERA, WIDTH, HEIGHT), rng)
        estimator.last = None
        began = time.perf_counter()
        reading = estimator.estimate(image, arm.state())
        elapsed = time.perf_counter() - began
        record = {"lever_angle": angle, "distance": distance, "light": light, **variation, "ms": elapsed * 1e3,
                  "detected": reading is not None}
        if reading is not None:
            record["angle_err"] = reading.angle - arm.lever_angle()
            record["position_err"] = (reading.position - arm.lever_base).tolist()
            record["markers"] = len(estimator.last_detection.ids)
        records.append(record)
    arm.model.light_diffuse[:] = base_light
    arm.close()
    return summarise(records)


def lever_camera_benchmark(frames: int = 300, seed: int = 0) -> dict:
    """The lever camera on `frames` frames with the arm at home and as many with the gripper holding
    the handle (LeverPull's grip starts at random angles within its goal range)."""
    from sim.lever_pull import LeverPullEnv

    rng = np.random.default_rng(seed)
    env = LeverPullEnv()
    arm, estimator = env.unwrapped.arm, LeverCameraEstimator()
    base_light = arm.model.light_diffuse.copy()
    records = []
    while len(records) < 2 * frames:
        gripping = len(records) >= frames
        if gripping:
            _, info = env.reset(seed=int(rng.integers(2**31)), options={"start_on_lever": True})
            if not info["start_on_lever"]:
                continue
        else:
            arm.reset(omx.HOME, omx.GRIPPER_RANGE[1], float(rng.uniform(-lever.LEVER_RANGE, lever.LEVER_RANGE)),
                      lever_base_x=float(rng.uniform(*scene.LEVER_BASE_X_RANGE)))
        light = float(rng.uniform(0.4, 1.2))
        arm.model.light_diffuse[:] = base_light * light
        image, variation = vary(arm.render(scene.LEVER_CAMERA, WIDTH, HEIGHT), rng)
        estimator.last = None
        estimator.forget_marker()  # every frame searched from cold: nothing to follow
        began = time.perf_counter()
        reading = estimator.estimate(image, 0.0)
        elapsed = time.perf_counter() - began
        record = {"lever_angle": arm.lever_angle(), "gripping": gripping, "light": light, **variation,
                  "ms": elapsed * 1e3, "detected": reading is not None,
                  "distance": float(np.linalg.norm(estimator.camera_pose[:3, 3] - arm.lever_base))}
        if reading is not None:
            record["angle_err"] = reading.angle - arm.lever_angle()
            record["position_err"] = (reading.position - arm.lever_base).tolist()
        records.append(record)
    arm.model.light_diffuse[:] = base_light
    env.close()
    figures = summarise(records)
    figures["during_grip"] = {"frames": frames, "detection_rate": float(np.mean([r["detected"] for r in records
                                                                                 if r["gripping"]]))}
    return figures


TRACK_FRAMES = 20  # frames in a followed sequence, at the control rate
TRACK_SPEED = (0.3, 1.5)  # rad/s the lever turns at in a sequence (either way)
SEARCHES = ("followed", "cold", "whole_frame")


def tracking_benchmark(frames: int = 300, seed: int = 0) -> dict:
    """The lever camera's estimate per full frame while it follows marker 5 from frame to frame (the
    lever turning at 0.3-1.5 rad/s, 20 frames a second, sequences of TRACK_FRAMES at random lever
    positions, lights, noise and blur), against the same frames each searched from cold (the frame at
    COARSE_SCALE, then near what it shows) and each searched whole (as every frame was before)."""
    rng = np.random.default_rng(seed)
    arm = SimArm()
    base_light = arm.model.light_diffuse.copy()
    estimators = {search: LeverCameraEstimator() for search in SEARCHES}
    records, followed_cold = {search: [] for search in SEARCHES}, 0
    while len(records["cold"]) < frames:
        x = float(rng.uniform(*scene.LEVER_BASE_X_RANGE))
        angle = float(rng.uniform(-lever.LEVER_RANGE, lever.LEVER_RANGE))
        speed = float(rng.uniform(*TRACK_SPEED) * rng.choice([-1.0, 1.0]))
        arm.model.light_diffuse[:] = base_light * float(rng.uniform(0.4, 1.2))
        estimators["followed"].forget_marker()
        for _ in range(TRACK_FRAMES):
            angle = float(np.clip(angle + speed * task.CONTROL_PERIOD, -lever.LEVER_RANGE, lever.LEVER_RANGE))
            arm.reset(omx.HOME, omx.GRIPPER_RANGE[1], angle, lever_base_x=x)
            image, _ = vary(arm.render(scene.LEVER_CAMERA, WIDTH, HEIGHT), rng)
            for search, estimator in estimators.items():
                estimator.last = None
                if search == "cold":
                    estimator.forget_marker()
                searches = estimator.cold_searches
                began = time.perf_counter()
                if search == "whole_frame":
                    pixels = estimator.find_marker(image)
                    reading = None if pixels is None else estimator.reading_from_corners(pixels, 0.0)
                else:
                    reading = estimator.estimate(image, 0.0)
                records[search].append(_tracked_record(reading, time.perf_counter() - began, arm))
                if search == "followed" and estimator.cold_searches > searches:
                    records[search].pop()  # a sequence's first frame, or one the window lost: a cold search
                    followed_cold += 1
    arm.close()
    figures = {search: _tracking_summary(found) for search, found in records.items()}
    figures["followed_frames_searched_cold"] = followed_cold  # each sequence's first, and any the window lost
    return figures


def _tracked_record(reading, seconds: float, arm: SimArm) -> dict:
    return {"ms": seconds * 1e3, "detected": reading is not None,
            "angle_err": None if reading is None else reading.angle - arm.lever_angle()}


def _tracking_summary(records: list[dict]) -> dict:
    ms = np.array([r["ms"] for r in records])
    errors = np.degrees(np.abs([r["angle_err"] for r in records if r["detected"]]))
    return {"frames": len(records), "detection_rate": float(np.mean([r["detected"] for r in records])),
            "ms": {"median": float(np.median(ms)), "p95": float(np.percentile(ms, 95)), "max": float(ms.max())},
            "angle_err_deg": {"median": float(np.median(errors)), "p95": float(np.percentile(errors, 95)),
                              "max": float(errors.max())} if errors.size else None}


def format_tracking(figures: dict) -> str:
    whole = figures["whole_frame"]["ms"]["median"]
    lines = [f"the lever camera following marker 5: {figures['cold']['frames']} frames at {WIDTH}x{HEIGHT}, "
             f"the lever turning {TRACK_SPEED[0]}-{TRACK_SPEED[1]} rad/s; each frame searched three ways"]
    for search in SEARCHES:
        f = figures[search]
        a = f["angle_err_deg"] or {"median": math.nan, "p95": math.nan, "max": math.nan}
        lines.append(f"  {search:<12} ms median {f['ms']['median']:6.2f}  p95 {f['ms']['p95']:6.2f}  max "
                     f"{f['ms']['max']:6.2f}  ({f['ms']['median'] / whole:.2f}x whole)  detection "
                     f"{f['detection_rate']:.1%}  angle error deg median {a['median']:.2f} p95 {a['p95']:.2f} "
                     f"max {a['max']:.2f}")
    lines.append(f"  frames the follower searched cold (each sequence's first, any the window lost; not in its row): "
                 f"{figures['followed_frames_searched_cold']}")
    return "\n".join(lines)


def _sensor(source: str):
    return LeverCameraLever() if source == "vision" else VisionLever()


def _camera_and_grip_counts(sensor) -> tuple[int, int]:
    """(readings from a camera frame, readings from the held handle's kinematics) so far this episode."""
    if isinstance(sensor, LeverCameraLever):
        return sensor.seen_frames, 0
    return sensor.tracker.seen_frames, sensor.tracker.held_frames


def in_loop(episodes: int, seed: int = 0, source: str = "vision", policy: Path | None = None) -> dict:
    """The scripted expert, or a saved `policy` in the env it was trained in (through the safety
    filter if it was), on LeverPull with a camera's lever source (`vision`: the lever camera,
    `ee_vision`: the end-effector camera alone): what the agent's lever angle is worth step by
    step, by where it came from (the camera this step, the held handle's kinematics, or an older
    reading), how often the agent still succeeds, and what an env step costs. A policy goes where
    the expert does not (a palm low by the hinge), so it finds what hides a marker there."""
    env, actor = _agent_on(source, policy)
    try:
        errors, successes, unseen, step_seconds = _episodes_in_loop(env, actor, episodes, seed)
    finally:
        env.close()
    steps = sum(len(e) for e in errors.values())
    by_source = {name: {"share": len(e) / max(steps, 1),
                        "angle_err_deg_median": float(np.degrees(np.median(np.abs(e)))) if e else None,
                        "angle_err_deg_p95": float(np.degrees(np.percentile(np.abs(e), 95))) if e else None}
                 for name, e in errors.items()}
    every = np.concatenate([np.asarray(e) for e in errors.values()]) if steps else np.zeros(1)
    return {"source": source, "episodes": episodes, "agent": "scripted expert" if policy is None else str(policy),
            "success_rate": successes / episodes,
            "started_unseen": unseen / episodes, "by_source": by_source,
            "angle_err_deg_median": float(np.degrees(np.median(np.abs(every)))),
            "angle_err_deg_p95": float(np.degrees(np.percentile(np.abs(every), 95))),
            "ms_per_env_step": 1e3 * step_seconds / max(steps, 1), "ms_per_env_step_measured": _measured_step_ms(seed)}


def _episodes_in_loop(env, actor, episodes: int, seed: int) -> tuple[dict, int, int, float]:
    """(each step's lever angle error by where the reading came from, successes, episodes that
    started with no camera reading, seconds in env steps)."""
    sensor = env.unwrapped.sensor
    errors: dict[str, list[float]] = {"camera": [], "grip": [], "stale": []}
    successes = unseen = 0
    step_seconds = 0.0
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        unseen += _camera_and_grip_counts(sensor)[0] == 0
        act = actor(obs)
        done = False
        while not done:
            seen, held = _camera_and_grip_counts(sensor)
            began = time.perf_counter()
            obs, _, _, done, info = env.step(act(obs))
            step_seconds += time.perf_counter() - began
            now_seen, now_held = _camera_and_grip_counts(sensor)
            source_of = "camera" if now_seen > seen else "grip" if now_held > held else "stale"
            errors[source_of].append(float(obs["achieved_goal"][0] - info["lever_angle"]))
        successes += info["is_success"]
    return errors, successes, unseen, step_seconds


def _agent_on(source: str, policy):
    """(env, actor): `actor(obs)` after each reset gives that episode's `act(obs)`."""
    if policy is None:
        from sim.expert import ScriptedExpert
        from sim.lever_pull import LeverPullEnv

        env = LeverPullEnv(lever_source=source, sensor=_sensor(source))

        def expert_for(obs):
            expert = ScriptedExpert(env)
            expert.reset(obs)
            return expert.act
        return env, expert_for
    from agent.evaluation import policy_env
    from agent.policy import Policy
    from mimir.envs import ENV_ID  # registers LeverPull

    loaded = Policy.load(policy)
    if loaded.env_id != ENV_ID:
        raise InvalidValue(f"{policy} was trained on {loaded.env_id}; the in-loop bench runs {ENV_ID} policies")
    return policy_env(loaded, {"lever_source": source}), lambda obs: loaded.act


def _measured_step_ms(seed: int, steps: int = 200) -> float:
    """An env step on the potentiometer, in the same run: what the camera's step is compared with."""
    from sim.lever_pull import LeverPullEnv

    env, rng = LeverPullEnv(), np.random.default_rng(seed)
    env.reset(seed=seed)
    began = time.perf_counter()
    for _ in range(steps):
        env.step(rng.uniform(-1.0, 1.0, 4))
    elapsed = time.perf_counter() - began
    env.close()
    return 1e3 * elapsed / steps


def format_in_loop(figures: dict) -> str:
    lines = [f"in the loop on `{figures['source']}`, {figures['episodes']} episodes of {figures['agent']}: success "
             f"{figures['success_rate']:.0%}, {figures['started_unseen']:.0%} started with the markers unseen; "
             f"an env step {figures['ms_per_env_step']:.1f} ms "
             f"({figures['ms_per_env_step'] / figures['ms_per_env_step_measured']:.1f}x "
             f"one on the potentiometer, {figures['ms_per_env_step_measured']:.2f} ms)",
             f"  lever angle error, all steps: median {figures['angle_err_deg_median']:.2f}, "
             f"p95 {figures['angle_err_deg_p95']:.2f} deg"]
    for name, f in figures["by_source"].items():
        if f["angle_err_deg_median"] is not None:
            lines.append(f"  from the {name:<6} {f['share']:6.1%} of steps: median {f['angle_err_deg_median']:.2f}, "
                         f"p95 {f['angle_err_deg_p95']:.2f} deg")
    return "\n".join(lines)


def summarise(records: list[dict]) -> dict:
    found = [r for r in records if r["detected"]]
    angle = np.degrees(np.abs([r["angle_err"] for r in found])) if found else np.array([np.nan])
    position = np.array([r["position_err"] for r in found]) if found else np.full((1, 3), np.nan)
    distance_mm = np.linalg.norm(position, axis=1) * 1e3
    ms = np.array([r["ms"] for r in records])
    return {
        "frames": len(records),
        "detection_rate": len(found) / len(records),
        "angle_err_deg": {"median": float(np.median(angle)), "p95": float(np.percentile(angle, 95)),
                          "max": float(np.max(angle))},
        "position_err_mm": {"median": float(np.median(distance_mm)), "p95": float(np.percentile(distance_mm, 95))},
        "ms_per_frame": float(np.median(ms)),
        "ms_per_frame_p95": float(np.percentile(ms, 95)),
        "lever_angle_deg": [float(np.degrees(min(r["lever_angle"] for r in records))),
                            float(np.degrees(max(r["lever_angle"] for r in records)))],
        "camera_distance_m": [float(min(r["distance"] for r in records)), float(max(r["distance"] for r in records))],
        "estimate_noise_fit": fit_noise(found, len(records)),
        "records": records,
    }


def fit_noise(found: list[dict], frames: int) -> dict:
    """LeverPull's `estimated` source fitted to these errors: spread per reading, the mean as bias,
    the missed frames as dropout (a recipe's [lever_pull.estimate] table)."""
    if not found:
        return {}
    angle = np.array([r["angle_err"] for r in found])
    position = np.array([r["position_err"] for r in found])
    return {"angle_sigma": float(np.std(angle)), "angle_bias_sigma": float(abs(np.mean(angle))),
            "position_sigma": float(np.std(position, axis=0).mean()),
            "position_bias_sigma": float(np.abs(position.mean(axis=0)).mean()),
            "dropout": float(1.0 - len(found) / frames)}


def plot(figures: dict, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    found = [r for r in figures["records"] if r["detected"]]
    lever = np.degrees([r["lever_angle"] for r in found])
    distance = np.array([r["distance"] for r in found])
    angle = np.degrees(np.abs([r["angle_err"] for r in found]))
    position = np.linalg.norm([r["position_err"] for r in found], axis=1) * 1e3
    fig, axes = plt.subplots(2, 2, figsize=(10, 7))
    for row, (values, label) in enumerate(((angle, "|angle error| (deg)"), (position, "position error (mm)"))):
        axes[row, 0].scatter(lever, values, s=6)
        axes[row, 0].set_xlabel("lever angle (deg)")
        axes[row, 1].scatter(distance, values, s=6, color="tab:orange")
        axes[row, 1].set_xlabel("camera to hinge (m)")
        for axis in axes[row]:
            axis.set_ylabel(label)
    fig.suptitle(f"{figures['frames']} rendered frames, detection {figures['detection_rate']:.1%}")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def format_table(figures: dict, camera: str = "ee") -> str:
    a, p = figures["angle_err_deg"], figures["position_err_mm"]
    if camera == "lever":
        heading = (f"the lever camera: {figures['frames']} frames at {WIDTH}x{HEIGHT}, half with the gripper holding "
                   f"the handle, lever {figures['lever_angle_deg'][0]:+.0f} to {figures['lever_angle_deg'][1]:+.0f} deg")
    else:
        heading = (f"the end-effector camera: {figures['frames']} frames at {WIDTH}x{HEIGHT}, all markers in view, "
                   f"camera {figures['camera_distance_m'][0]:.2f}-{figures['camera_distance_m'][1]:.2f} m from the "
                   f"hinge, lever {figures['lever_angle_deg'][0]:+.0f} to {figures['lever_angle_deg'][1]:+.0f} deg")
    lines = [
        heading,
        f"  detection rate          {figures['detection_rate']:.1%}"
        + (f" (during a grip {figures['during_grip']['detection_rate']:.1%})" if "during_grip" in figures else ""),
        f"  angle error (deg)       median {a['median']:.2f}  p95 {a['p95']:.2f}  max {a['max']:.2f}",
        f"  position error (mm)     median {p['median']:.2f}  p95 {p['p95']:.2f}",
        f"  time per frame (ms)     median {figures['ms_per_frame']:.2f}  p95 {figures['ms_per_frame_p95']:.2f}",
        "  fitted [lever_pull.estimate]: " + ", ".join(f"{k} = {v:.4f}" for k, v in figures["estimate_noise_fit"].items()),
    ]
    return "\n".join(lines)
