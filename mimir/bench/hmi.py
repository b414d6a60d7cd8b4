"""`mimir bench hmi`: per-frame latency from a 640x480 image to the filtered `Command`.

Each frame of the demo's cooperation challenge is timed in its parts: MediaPipe Hands on a
640x480 image, the hand model (finger angles, gesture, zone), and the rest of the loop's tick
(state machine, operator controller or AI control with the agent, safety filter), with the
simulator's own time step left out. This machine has no camera and no photos of hands, so
MediaPipe runs on camera-like noise images (its palm detector runs every frame, as it does when a
hand is lost) while the hand poses come from the scripted operator; a frame with a tracked hand
runs the landmark model instead of the detector, which MediaPipe documents as the cheaper of the two.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from hmi.hand import DEFAULT_THRESHOLDS, Gesture, Hand, classify, finger_states
from hmi.scripted_operator import CAMERA_SIZE
from hmi.tracking import HandTracker
from hmi.zones import zone_of
from mimir.session import Session, SessionOptions, default_run_dir
from models import omx, scene, task
from models.errors import InvalidValue

# the signs of the real-hands landmark files (shared/testdata/real_hands/README.md): each finger's state,
# thumb to pinky, True extended; None where the sign leaves it open; `none` hands show no sign
SIGN_FINGERS = {"call": (True, False, False, False, True), "four": (False, True, True, True, True),
                "rock": (None, True, False, False, True)}
NO_SIGN = "none"
FINGER_NAMES = ("thumb", "index", "middle", "ring", "pinky")


def read_landmark_records(path: Path) -> list[tuple[str, Hand | None]]:
    """(label, hand or None when none was found) of each record of a landmark file: a JSON list of
    {label, found, landmarks, world_landmarks, handedness, score}, as shared/testdata/real_hands/landmarks.json."""
    try:
        records = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise InvalidValue(f"landmark file {path} does not exist") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise InvalidValue(f"cannot read the landmark file {path} ({error}); give a JSON list of records") from None
    if not isinstance(records, list) or not all(isinstance(r, dict) for r in records):
        raise InvalidValue(f"landmark file {path} must be a JSON list of records (label, found, landmarks, ...)")
    return [_landmark_record(record, f"landmark file {path}, record {i}") for i, record in enumerate(records)]


def _landmark_record(record: dict, where: str) -> tuple[str, Hand | None]:
    label = record.get("label")
    if label not in SIGN_FINGERS and label != NO_SIGN:
        raise InvalidValue(f"{where}: label {label!r} is not one of {', '.join([*SIGN_FINGERS, NO_SIGN])}")
    if not isinstance(record.get("found"), bool):
        raise InvalidValue(f"{where}: 'found' must be true or false")
    if not record["found"]:
        return label, None
    if record.get("landmarks") is None:
        raise InvalidValue(f"{where}: a found hand needs its landmarks (21 points of x, y, z)")
    try:
        points = np.asarray(record.get("landmarks"), dtype=float)
        world = None if record.get("world_landmarks") is None else np.asarray(record["world_landmarks"], dtype=float)
        score = float(record.get("score", 1.0))
    except (TypeError, ValueError):
        raise InvalidValue(f"{where}: landmarks and world_landmarks must be 21 points of 3 numbers, score a number") from None
    if not (np.isfinite(points).all() and (world is None or np.isfinite(world).all())):
        raise InvalidValue(f"{where}: landmarks must be finite numbers")
    try:
        return label, Hand.from_arrays(points, world, record.get("handedness"), score)
    except InvalidValue as error:
        raise InvalidValue(f"{where}: {error}") from None


def landmark_accuracy(records: list[tuple[str, Hand | None]], thresholds=None) -> dict:
    """On landmark records: how many hands were found, per finger how often its state is right (over the
    signs that fix it), per sign how often all five are right, and how often a `none` hand reads
    FLIP_HAND (which hands the arm to the agent)."""
    thresholds = thresholds or DEFAULT_THRESHOLDS
    right = {name: [0, 0] for name in FINGER_NAMES}  # right, judged
    signs = {label: [0, 0] for label in SIGN_FINGERS}
    flips, nones = 0, 0
    found = [(label, hand) for label, hand in records if hand is not None]
    for label, hand in found:
        states = finger_states(hand, thresholds)
        if label == NO_SIGN:
            nones += 1
            flips += classify(hand, thresholds) is Gesture.FLIP_HAND
            continue
        expected = SIGN_FINGERS[label]
        for name, want, got in zip(FINGER_NAMES, expected, states):
            if want is not None:
                right[name][0] += want == got
                right[name][1] += 1
        signs[label][0] += all(want is None or want == got for want, got in zip(expected, states))
        signs[label][1] += 1
    all_right = sum(r for r, _ in signs.values())
    judged = sum(n for _, n in signs.values())
    return {"records": len(records), "found": len(found), "found_rate": len(found) / max(len(records), 1),
            "rule": thresholds.rule,
            "finger_accuracy": {name: r / n if n else None for name, (r, n) in right.items()},
            "sign_accuracy": {label: r / n if n else None for label, (r, n) in signs.items()},
            "all_five_right": all_right / judged if judged else None, "signs_judged": judged,
            "none_hands": nones, "false_flip_hand": flips / nones if nones else None}


def format_landmark_table(figures: dict) -> str:
    lines = [f"{figures['found']}/{figures['records']} hands found ({100 * figures['found_rate']:.0f} %)"]
    share = lambda v: "-" if v is None else f"{100 * v:.0f} %"  # noqa: E731
    for result in figures["rules"]:
        lines.append(f"rule {result['rule']}: all five fingers right on {share(result['all_five_right'])} of "
                     f"{result['signs_judged']} signed hands; false FLIP_HAND on {share(result['false_flip_hand'])} "
                     f"of {result['none_hands']} 'none' hands")
        lines.append("  per finger: " + ", ".join(f"{k} {share(v)}" for k, v in result["finger_accuracy"].items()))
        lines.append("  per sign:   " + ", ".join(f"{k} {share(v)}" for k, v in result["sign_accuracy"].items()))
    return "\n".join(lines)


def photo_tracking(folder: Path) -> dict:
    """Hands found in a folder of photos (JPEG or PNG, in name order): each as a still, and the folder
    as one video stream (every photo a new scene: the worst case for tracking between frames)."""
    import cv2

    paths = sorted(p for p in Path(folder).glob("*") if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    if not paths:
        raise InvalidValue(f"no JPEG or PNG photos in {folder}")
    images = []
    for path in paths:
        image = cv2.imread(str(path))
        if image is None:
            raise InvalidValue(f"cannot read the photo {path}")
        images.append(cv2.cvtColor(image, cv2.COLOR_BGR2RGB))
    found = {}
    for mode, video in (("still", False), ("video", True)):
        with HandTracker(video=video) as tracker:
            found[mode] = sum(tracker.track(image) is not None for image in images)
    return {"photos": len(images), "found_still": found["still"], "found_video": found["video"]}


def benchmark(frames: int = 300, seed: int = 0, agent: str = "auto", run_dir: Path | None = None) -> dict:
    rng = np.random.default_rng(seed)
    with HandTracker(video=True) as tracker, \
            Session(SessionOptions(agent=agent, seed=seed, run_dir=run_dir), "bench-hmi") as session:
        return _time_frames(session, tracker, frames, rng)


def _time_frames(session: Session, tracker: HandTracker, frames: int, rng: np.random.Generator) -> dict:
    loop = session.loop
    advance = loop.wait
    stepped = {"time": 0.0}

    def timed_wait(seconds: float) -> None:
        began = time.perf_counter()
        advance(seconds)
        stepped["time"] += time.perf_counter() - began

    loop.wait = timed_wait
    parts = {"mediapipe": [], "hand_model": [], "loop": [], "filter": []}
    base = rng.integers(40, 200, size=(CAMERA_SIZE[1], CAMERA_SIZE[0], 3), dtype=np.uint8)
    for i, frame in enumerate(session.scripted_frames()):
        if i >= frames:
            break
        image = np.roll(base, i, axis=1)
        began = time.perf_counter()
        tracker.track(image)
        parts["mediapipe"].append(time.perf_counter() - began)
        began = time.perf_counter()
        classify(frame.hand)
        if frame.hand is not None:
            zone_of(frame.hand.palm(), frame.width, frame.height)
        parts["hand_model"].append(time.perf_counter() - began)
        stepped["time"] = 0.0
        began = time.perf_counter()
        tick = loop.tick(frame)  # classifies again inside: the hand model is counted in both
        parts["loop"].append(time.perf_counter() - began - stepped["time"])
        parts["filter"].append(tick.report.solve_time)
        session.record(tick)
    ms = {k: np.array(v) * 1e3 for k, v in parts.items()}
    total = ms["mediapipe"] + ms["loop"]
    return {
        "frames": len(total),
        "image_size": list(CAMERA_SIZE),
        "agent": session.agent_name,
        "run_log": str(session.log_path),
        "total_ms": {"p50": float(np.percentile(total, 50)), "p95": float(np.percentile(total, 95))},
        **{f"{k}_ms": {"p50": float(np.percentile(v, 50)), "p95": float(np.percentile(v, 95))} for k, v in ms.items()},
        "mediapipe_share": float(ms["mediapipe"].sum() / total.sum()),
    }


def format_table(figures: dict) -> str:
    rows = [("image -> filtered Command", figures["total_ms"]), ("  MediaPipe Hands", figures["mediapipe_ms"]),
            ("  loop tick (hand model, FSM, controller/agent, filter)", figures["loop_ms"]),
            ("    of which hand model", figures["hand_model_ms"]), ("    of which safety filter", figures["filter_ms"])]
    lines = [f"{figures['frames']} frames at {figures['image_size'][0]}x{figures['image_size'][1]}, "
             f"agent: {figures['agent']}", f"{'part':56s} {'p50 ms':>8s} {'p95 ms':>8s}"]
    lines += [f"{name:56s} {v['p50']:8.2f} {v['p95']:8.2f}" for name, v in rows]
    lines.append(f"MediaPipe's share of the total: {figures['mediapipe_share']:.0%}")
    return "\n".join(lines)


OPERATOR_PITCH = np.pi / 2  # rad: the tool tilted at most straight up or down


def handover(poses: int = 20, seed: int = 0, agent: str = "auto", goal_range: tuple[float, float] = (-1.0, 1.0),
             run_dir: Path | None = None, policy: Path | None = None, scenes: bool = False,
             scene: Path | None = None, variation: bool = False) -> dict:
    """AI control from poses an operator may leave the arm in: random joints within the limits
    with the tool clear of the floor and the lever, pointing no further back than straight up or
    down (|pitch| <= 90 deg: the operator's tilt gestures, not a gripper folded back over the
    shoulder), and inside the filter's workspace ahead of joint 1's axis (from home, the operator
    cannot take the tool behind the axis through the filter: that crosses its inner cylinder);
    random goals; FLIP_HAND until done. With `scenes`, each pose among the obstacles of a random
    cluttered scene (sim.scenes.random_scene) in which the lever is reachable: the scripted expert
    pulls it to a goal through the agent's filter there (written as pose-N/scene.toml); a failure
    says how long after the filter first held the agent back AI control handed back. With
    `variation`, each pose on a simulated rig of its own unlike the model (sim.variation.WIDE)."""
    from hmi.fsm import State
    from hmi.loop import HandFrame
    from hmi.synthetic import POSES, landmarks
    from hmi.zones import Zone, zone_centre
    from models import omx, task
    from safety.model import SafetyModel
    from sim.arm import RESET_REST

    rng = np.random.default_rng(seed)
    run_dir = run_dir or default_run_dir("bench-handover")
    width, height = CAMERA_SIZE
    flip = landmarks(POSES[Gesture.FLIP_HAND], tuple(zone_centre(Zone.MISC, width, height)), 0.6, width, height)
    clearance = SafetyModel()
    results = []
    while len(results) < poses:
        q = rng.uniform(omx.LOWER + 0.1, omx.UPPER - 0.1)
        clearance.set_configuration(q, omx.GRIPPER_RANGE[1], 0.0)
        tool = omx.forward_kinematics(q)[:3, 3]
        if (tool[2] < 0.05 or abs(omx.tool_pitch(q)) > OPERATOR_PITCH or not omx.tool_in_workspace(q, task.START_MARGIN)
                or clearance.clearances().closest()[0] < 0.03):
            continue
        goal = float(rng.uniform(*goal_range))
        folder = run_dir / f"pose-{len(results):03d}"
        scene_file = _reachable_scene(rng, folder, len(results)) if scenes else scene
        if scene_file is not None and not _clear_at(scene_file, q):
            continue
        options = SessionOptions(agent=agent, policy=policy, goal_deg=float(np.degrees(goal)), run_dir=folder,
                                 scene=scene_file, variation=variation, seed=seed * 1000 + len(results))
        with Session(options, "bench-handover") as session:
            arm, loop = session.rig.arm, session.loop
            agent_name = session.agent_name
            arm.reset(q, omx.GRIPPER_RANGE[1], 0.0)
            arm.advance(RESET_REST)
            loop.set_goal(goal)
            collisions = 0
            for _ in range(int(60 / loop.settings.period)):
                tick = session.tick(HandFrame(flip, arm.time, width, height))
                collisions += tick.collisions > 0
                if tick.state is State.AI_CONTROL and loop.ai.phase.value in ("done", "timed_out"):
                    break
        results.append({"q": q.round(3).tolist(), "goal": goal, "success": session.outcome["success"],
                        "final_error_deg": abs(float(np.degrees(session.outcome["final_angle"] - goal))),
                        "collision_ticks": collisions, "phase": loop.ai.phase.value,
                        "handed_back_after_s": loop.ai.blocked_after, "message": loop.ai.message})
    return {"poses": poses, "agent": agent_name, "run_logs": str(run_dir), "successes": int(sum(r["success"] for r in results)),
            "collision_ticks": int(sum(r["collision_ticks"] for r in results)), "results": results}


def _reachable_scene(rng: np.random.Generator, folder: Path, index: int) -> Path:
    """A random cluttered scene in which the scripted expert, through the agent's filter, pulls the
    lever to a goal from home; written to folder/scene.toml."""
    from models.workspace import scene_toml
    from sim.scenes import random_rig_scene

    while True:
        workspace = random_rig_scene(rng, index, across=0)
        if _expert_reaches(workspace, int(rng.integers(2 ** 31))):
            folder.mkdir(parents=True, exist_ok=True)
            path = folder / "scene.toml"
            path.write_text(scene_toml(workspace))
            return path


def _expert_reaches(workspace, seed: int) -> bool:
    """Whether the scripted expert, through the agent's filter, succeeds from home there."""
    from mimir.envs import make_lever_pull
    from sim.expert import run_episode

    env = make_lever_pull(safety_filter=True, workspace=workspace, grip_chance=0.0)
    try:
        return bool(run_episode(env, seed=seed)["success"])
    finally:
        env.close()


def _clear_at(scene_file: Path, q: np.ndarray) -> bool:
    """Whether the arm at q keeps d_safe from every obstacle of the scene (a pose an operator can
    leave through the filter)."""
    from models.workspace import read_scene
    from safety.filter import SafetyConfig
    from safety.model import SafetyModel

    workspace = read_scene(scene_file)
    model = SafetyModel(workspace.lever_x, workspace=workspace)
    model.set_configuration(q, 0.019, 0.0)
    clearances = model.clearances()
    return all(d >= SafetyConfig().d_safe for d, (_, faced) in zip(clearances.distance, clearances.pairs)
               if faced.startswith("obstacle_"))


def command_intervals(seconds: float = 5.0, slow_ms: float = 0.0, run_dir: Path | None = None) -> dict:
    """The wall-clock interval between the arm's commands in a session on the simulated rig kept to
    the wall clock, with both cameras on: the operator camera's frames through MediaPipe (a frame
    without a hand, so its palm detector runs on every one), slowed by `slow_ms` a frame at will, and
    the lever camera the real rig's (mimir.rig_vision), a recording of the simulator's frames searched
    for marker 5. Each read in the tick, as before, and each in a thread of its own, as the real rig's
    are now. p50, p99 and max of each, in ms, against the control period."""
    from hmi.camera import Frame
    from hmi.latest import LatestFrame
    from hmi.tracking import hand_frame
    from mimir.rigs import Pacer

    figures = {"seconds": seconds, "slow_ms": slow_ms}
    folder = run_dir or default_run_dir("bench-intervals")
    recording = _lever_camera_recording(folder / "lever-camera", int(seconds / task.CONTROL_PERIOD) + 40)
    empty = np.full((CAMERA_SIZE[1], CAMERA_SIZE[0], 3), 90, np.uint8)
    for way in ("in the tick", "in a thread"):
        with Session(SessionOptions(agent="expert", run_dir=folder / way.replace(" ", "-")), "bench-intervals") as session, \
                HandTracker() as tracker:
            period = session.loop.settings.period

            def camera():
                frame = hand_frame(Frame(empty, session.rig.clock()), tracker)
                time.sleep(slow_ms / 1000.0)  # MediaPipe slowed
                return frame
            threaded = way == "in a thread"
            source = LatestFrame(camera) if threaded else camera
            lever_camera = _lever_camera(recording, threaded)
            session.loop.read_lever = lever_camera.read_lever
            pace, stamps = Pacer(), []
            try:
                began = time.monotonic()
                while time.monotonic() - began < seconds:
                    session.tick(source())
                    stamps.append(time.perf_counter())
                    pace(period)
            finally:
                lever_camera.close()
                if isinstance(source, LatestFrame):
                    source.close()
        intervals = np.diff(stamps) * 1e3
        figures[way] = {"ticks": len(stamps), "p50": float(np.percentile(intervals, 50)),
                        "p99": float(np.percentile(intervals, 99)), "max": float(intervals.max())}
    figures["period_ms"] = period * 1e3
    return figures


def _lever_camera_recording(folder: Path, frames: int) -> Path:
    """`frames` lever camera frames rendered by the simulator, the lever turning, as PNGs in `folder`."""
    import cv2

    from sim.arm import SimArm

    folder.mkdir(parents=True, exist_ok=True)
    arm = SimArm()
    for i, angle in enumerate(np.linspace(-0.8, 0.8, frames)):
        arm.reset(omx.HOME, omx.GRIPPER_RANGE[1], float(angle))
        cv2.imwrite(str(folder / f"{i:05d}.png"), cv2.cvtColor(arm.render(scene.LEVER_CAMERA, 640, 480), cv2.COLOR_RGB2BGR))
    arm.close()
    return folder


def _lever_camera(recording: Path, threaded: bool):
    """The real rig's lever camera on a recording: in its thread (mimir.rig_vision.LeverCamera), or a
    stand-in reading and searching a frame in the tick, as a camera without a thread of its own would."""
    from hmi.camera import ImageFolder
    from mimir.rig_vision import LeverCamera, LeverCameraSetup
    from vision.estimator import Intrinsics
    from vision.lever_camera import LeverCameraEstimator, model_camera_pose

    intrinsics = Intrinsics.simulated(camera=scene.LEVER_CAMERA)
    if threaded:
        return LeverCamera(LeverCameraSetup(str(recording), intrinsics, model_camera_pose()))
    return _LeverCameraInTheTick(ImageFolder(recording), LeverCameraEstimator(intrinsics=intrinsics))


class _LeverCameraInTheTick:
    def __init__(self, frames, estimator):
        self.frames, self.estimator = frames, estimator

    def read_lever(self):
        frame = self.frames.read()
        return self.estimator.estimate(frame.rgb, frame.timestamp)

    def close(self) -> None:
        self.frames.close()


def format_intervals(figures: dict) -> str:
    lines = [f"interval between arm commands, both cameras on, MediaPipe slowed by {figures['slow_ms']:g} ms a frame "
             f"(period {figures['period_ms']:g} ms):"]
    for way in ("in the tick", "in a thread"):
        m = figures[way]
        lines.append(f"  cameras {way:<12} p50 {m['p50']:6.1f} ms  p99 {m['p99']:6.1f} ms  max {m['max']:6.1f} ms  "
                     f"({m['ticks']} ticks)")
    return "\n".join(lines)
