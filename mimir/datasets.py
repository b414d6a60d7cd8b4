"""LeRobot datasets (v3.0) of LeverPull episodes: `mimir record`.

The layout LeRobot's own reader takes: every frame of every episode in data/chunk-000/file-000.parquet
(a row a frame: `observation.state`, `action`, `timestamp`, `frame_index`, `episode_index`, `index`,
`task_index`, `next.done`, and the goal, the lever angle, the reward); meta/info.json (codebase
version "v3.0", fps, each feature's dtype, shape and names, the path templates); meta/stats.json
(each numeric feature's mean, std, min, max, count); meta/tasks.parquet; and meta/episodes/chunk-000/
file-000.parquet (a row an episode: its length, tasks, and where its frames are). The action is the
one the arm got: as the safety filter let it through. With a camera (`--video`), its frames as one
MPEG-4 video of every episode one after another, videos/observation.images.lever_camera/chunk-000/
file-000.mp4, each episode's stretch of it in its row of the episodes table.
"""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import numpy as np

from models import task
from models.errors import InvalidValue

CODEBASE_VERSION = "v3.0"
TASK = "pull the lever to the goal angle"
DATA_FILE = Path("data/chunk-000/file-000.parquet")
EPISODES_FILE = Path("meta/episodes/chunk-000/file-000.parquet")
ACTION_NAMES = ("gripper", "joint2", "joint3", "joint4")  # models.task's action: finger and joint increments
VECTORS = {  # feature: names of its entries, for LeverPull's episodes
    "observation.state": task.OBSERVATION_NAMES,
    "observation.goal": ("lever_goal",),
    "observation.lever_angle": ("lever_angle",),
    "action": ACTION_NAMES,
    "next.reward": ("reward",),
}
# for a session's run log (hmi.runlog): the arm as it stood, the lever as read, the filtered command
LOG_VECTORS = {
    "observation.state": ("joint1", "joint2", "joint3", "joint4", "gripper", "lever_angle", "tool_x", "tool_y", "tool_z"),
    "observation.goal": ("lever_goal",),
    "observation.lever_angle": ("lever_angle",),
    "action": ("joint1_step", "joint2_step", "joint3_step", "joint4_step", "gripper_target"),
    "next.reward": ("reward",),
}
VIDEO_KEY = "observation.images.lever_camera"
VIDEO_FILE = Path("videos") / VIDEO_KEY / "chunk-000" / "file-000.mp4"
VIDEO_SIZE = (640, 480)  # px, the lever camera's frames
SCALARS = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64", "index": "int64",
           "task_index": "int64", "next.done": "bool"}


class LeRobotDataset:
    """Episodes added one by one (`add`), the dataset written as a whole by `write`."""

    def __init__(self, folder: Path, fps: float, vectors: dict[str, tuple[str, ...]] = VECTORS, video: bool = False):
        """`vectors`: each vector feature and the names of its entries; `video`: each frame has an image."""
        self.folder, self.fps, self.vectors = Path(folder), fps, vectors
        self.frames: dict[str, list] = {name: [] for name in (*vectors, *SCALARS)}
        self.episodes: list[dict] = []
        self._video = None
        if video:
            import cv2

            (self.folder / VIDEO_FILE).parent.mkdir(parents=True, exist_ok=True)
            self._video = cv2.VideoWriter(str(self.folder / VIDEO_FILE), cv2.VideoWriter_fourcc(*"mp4v"), fps, VIDEO_SIZE)
            if not self._video.isOpened():
                raise InvalidValue(f"cannot write the video {self.folder / VIDEO_FILE} (OpenCV's MPEG-4 writer)")
            self._cv2 = cv2

    def add(self, frames: list[dict], success: bool, timestamps: list[float] | None = None,
            images: list[np.ndarray] | None = None) -> None:
        """One episode: a frame a step, each the vector features' values (the observation before the
        action, the action applied, the reward after it); `timestamps` (s from its start) if not
        one step a 1/fps; with a video, `images`, the camera's RGB frame at each step's observation."""
        if not frames or any(set(frame) != set(self.vectors) for frame in frames):
            raise ValueError(f"an episode is at least one frame, each of {sorted(self.vectors)}")
        if (self._video is not None) != (images is not None) or (images is not None and len(images) != len(frames)):
            raise ValueError("a dataset with a video takes an image a frame, one without takes none")
        start, episode = len(self.frames["index"]), len(self.episodes)
        for step, frame in enumerate(frames):
            for name, value in frame.items():
                self.frames[name].append(np.asarray(value, dtype=np.float32).reshape(-1).tolist())
            scalars = {"timestamp": step / self.fps if timestamps is None else timestamps[step], "frame_index": step,
                       "episode_index": episode, "index": start + step, "task_index": 0,
                       "next.done": step == len(frames) - 1}
            for name, value in scalars.items():
                self.frames[name].append(value)
        row = {"episode_index": episode, "length": len(frames), "tasks": [TASK], "data/chunk_index": 0,
               "data/file_index": 0, "dataset_from_index": start, "dataset_to_index": start + len(frames),
               "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0, "success": success}
        if images is not None:  # the video holds every episode's frames, one after another, at fps
            for image in images:
                self._video.write(self._cv2.cvtColor(image, self._cv2.COLOR_RGB2BGR))
            row.update({f"videos/{VIDEO_KEY}/chunk_index": 0, f"videos/{VIDEO_KEY}/file_index": 0,
                        f"videos/{VIDEO_KEY}/from_timestamp": start / self.fps,
                        f"videos/{VIDEO_KEY}/to_timestamp": (start + len(frames)) / self.fps})
        self.episodes.append(row)

    def write(self) -> Path:
        import pyarrow as pa
        import pyarrow.parquet as pq

        if not self.episodes:
            raise InvalidValue("no episode to write: record at least one")
        if self._video is not None:
            self._video.release()
        for relative in (DATA_FILE, EPISODES_FILE):
            (self.folder / relative).parent.mkdir(parents=True, exist_ok=True)
        arrow_types = {"float32": pa.float32(), "int64": pa.int64(), "bool": pa.bool_()}
        columns = {name: pa.array(values, type=pa.list_(pa.float32(), len(self.vectors[name]))) if name in self.vectors
                   else pa.array(values, type=arrow_types[SCALARS[name]]) for name, values in self.frames.items()}
        pq.write_table(pa.table(columns), self.folder / DATA_FILE)
        pq.write_table(pa.Table.from_pylist(self.episodes), self.folder / EPISODES_FILE)
        pq.write_table(pa.table({"task": [TASK], "task_index": pa.array([0], pa.int64())}),
                       self.folder / "meta" / "tasks.parquet")
        (self.folder / "meta" / "info.json").write_text(json.dumps(self.info(), indent=2) + "\n")
        (self.folder / "meta" / "stats.json").write_text(json.dumps(self.stats(), indent=2) + "\n")
        return self.folder

    def info(self) -> dict:
        features = {name: {"dtype": "float32", "shape": [len(names)], "names": list(names)}
                    for name, names in self.vectors.items()}
        features.update({name: {"dtype": dtype, "shape": [1], "names": None} for name, dtype in SCALARS.items()})
        if self._video is not None:
            features[VIDEO_KEY] = {"dtype": "video", "shape": [VIDEO_SIZE[1], VIDEO_SIZE[0], 3],
                                   "names": ["height", "width", "channels"],
                                   "info": {"video.height": VIDEO_SIZE[1], "video.width": VIDEO_SIZE[0],
                                            "video.codec": "mpeg4", "video.pix_fmt": "yuv420p",
                                            "video.is_depth_map": False, "video.fps": self.fps, "video.channels": 3,
                                            "has_audio": False}}
        frames = len(self.frames["index"])
        return {"codebase_version": CODEBASE_VERSION, "robot_type": "openmanipulator_x", "total_episodes": len(self.episodes),
                "total_frames": frames, "total_tasks": 1, "chunks_size": 1000, "data_files_size_in_mb": 100,
                "video_files_size_in_mb": 200, "fps": self.fps, "splits": {"train": f"0:{len(self.episodes)}"},
                "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                "video_path": None if self._video is None else
                "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
                "features": features}

    def stats(self) -> dict:
        """Each numeric feature's mean, std, min and max per entry, and its count of frames."""
        found = {}
        for name, values in self.frames.items():
            if name == "next.done":
                continue
            array = np.asarray(values, dtype=float).reshape(len(values), -1)
            with np.errstate(invalid="ignore"), warnings.catch_warnings():  # an entry never read (NaN) has no stats
                warnings.simplefilter("ignore", RuntimeWarning)
                stats = {"mean": np.nanmean(array, 0), "std": np.nanstd(array, 0), "min": np.nanmin(array, 0),
                         "max": np.nanmax(array, 0)}
            found[name] = {**{k: [None if math.isnan(v) else float(v) for v in column] for k, column in stats.items()},
                           "count": [len(values)]}
        return found


def record(out: Path, episodes: int, agent: str = "expert", policy: Path | None = None, seed: int = 0,
           env_kwargs: dict | None = None, progress=None, video: bool = False) -> dict:
    """`episodes` LeverPull episodes through the agent's safety filter, episode i from seed + i, by
    the scripted expert or a saved policy, as a LeRobot dataset in `out` (with `video`, the lever
    camera's frames too); what was written."""
    from models import scene
    from safety.wrapper import SafetyFilterWrapper
    from sim.expert import ScriptedExpert
    from sim.lever_pull import LeverPullEnv

    env = SafetyFilterWrapper(LeverPullEnv(**(env_kwargs or {})))
    if agent == "policy":
        from agent.policy import SHIPPED, Policy

        actor = Policy.load(policy or SHIPPED)
        actor.check_env(env)
    else:
        actor = ScriptedExpert(env.unwrapped)
    dataset = LeRobotDataset(out, round(1.0 / env.unwrapped.config.control_period), video=video)
    arm, successes = env.unwrapped.arm, 0
    try:
        for episode in range(episodes):
            obs, info = env.reset(seed=seed + episode)
            actor.reset(obs)
            frames, images, done = [], [] if video else None, False
            while not done:
                before = obs
                if video:
                    images.append(arm.render(scene.LEVER_CAMERA, *VIDEO_SIZE))
                obs, reward, terminated, truncated, info = env.step(np.asarray(actor.act(obs), dtype=np.float32))
                actor.applied(env.applied)
                frames.append({"observation.state": before["observation"], "observation.goal": before["desired_goal"],
                               "observation.lever_angle": before["achieved_goal"], "action": env.applied.copy(),
                               "next.reward": reward})
                done = terminated or truncated
            successes += bool(info["is_success"])
            dataset.add(frames, bool(info["is_success"]), images=images)
            if progress:
                progress(episode + 1)
    except KeyboardInterrupt:  # Ctrl-C: the whole episodes recorded so far are kept
        if dataset.episodes:
            dataset.write()
        raise
    finally:
        env.close()
    dataset.write()
    return {"out": str(out), "episodes": episodes, "frames": len(dataset.frames["index"]), "successes": successes,
            "agent": agent, "video": str(Path(out) / VIDEO_FILE) if video else None}


def export_logs(logs: list[Path], out: Path) -> dict:
    """Run logs (hmi.runlog) as a LeRobot dataset in `out`, a log an episode (LOG_VECTORS): each tick
    the arm and the lever as they stood, the filtered command the arm got, the goal, the reward."""
    from hmi.runlog import OUTCOME_TOPIC, read_log

    dataset = LeRobotDataset(out, round(1.0 / task.CONTROL_PERIOD), LOG_VECTORS)
    for path in logs:
        log = read_log(path)
        ticks = list(zip(log["/tick"], log["/arm"], log["/lever"], log["/command/filtered"]))
        if not ticks:
            raise InvalidValue(f"{path} holds no tick: give run logs (run.mcap) of sessions that ran")
        frames = [{"observation.state": [*arm["q"], arm["gripper"], _or_nan(lever["angle_measured"]), *arm["tool"]],
                   "observation.goal": [tick["goal"]], "observation.lever_angle": [_or_nan(lever["angle_measured"])],
                   "action": [*command["dq"], command["gripper"]], "next.reward": [_or_nan(tick["reward"])]}
                  for tick, arm, lever, command in ticks]
        began = ticks[0][0]["time"]
        outcome = log.get(OUTCOME_TOPIC) or [{}]
        dataset.add(frames, bool(outcome[-1].get("success", False)), [t["time"] - began for t, *_ in ticks])
    dataset.write()
    return {"out": str(out), "episodes": len(logs), "frames": len(dataset.frames["index"])}


DATASET_LIMIT = 1 << 30  # bytes of a dataset's frames read as demonstrations: far past any recording here


def read_demonstrations(folder: Path) -> tuple[list[dict], int]:
    """The successful episodes of a dataset `mimir record` wrote, as agent.train takes demonstrations
    (the arrays agent.episodes.rollout records, a batch of one): each frame's observation and lever
    angle, and the action and goal of every frame but the last, whose next observation the dataset
    does not hold. Only episodes of the commonest length are kept (a buffer holds one length); the
    step infos are not in a dataset, so a reward that needs them cannot be relabelled. (episodes,
    episodes left out)."""
    import pyarrow.parquet as pq

    folder = Path(folder)
    info = _dataset_info(folder)
    data = folder / DATA_FILE
    if not data.is_file() or not (folder / EPISODES_FILE).is_file():
        raise InvalidValue(f"{folder} has no {DATA_FILE} and {EPISODES_FILE}: give a dataset `mimir record` wrote")
    if data.stat().st_size > DATASET_LIMIT:
        raise InvalidValue(f"{data} is {data.stat().st_size / 2**20:.0f} MiB, more than the "
                           f"{DATASET_LIMIT / 2**20:.0f} MiB read as demonstrations: record fewer episodes")
    columns = ["observation.state", "observation.goal", "observation.lever_angle", "action", "episode_index"]
    try:
        frames = pq.read_table(data, columns=columns).to_pydict()
        episodes = pq.read_table(folder / EPISODES_FILE, columns=["episode_index", "length", "success",
                                                                  "dataset_from_index", "dataset_to_index"]).to_pylist()
    except Exception as error:  # pyarrow's errors have no common base: a damaged or foreign file
        raise InvalidValue(f"{folder}'s parquet files do not read as `mimir record` writes them ({error})") from None
    if len(frames["episode_index"]) != info["total_frames"]:
        raise InvalidValue(f"{data} holds {len(frames['episode_index'])} frames, meta/info.json says "
                           f"{info['total_frames']}: the dataset is damaged")
    return _episodes_as_demonstrations(frames, episodes)


def _dataset_info(folder: Path) -> dict:
    """meta/info.json, checked to be a v3.0 dataset of LeverPull's observation and action."""
    path = folder / "meta" / "info.json"
    try:
        if path.stat().st_size > 1 << 20:
            raise InvalidValue(f"{path} is {path.stat().st_size} bytes, not a dataset's info")
        info = json.loads(path.read_text())
    except FileNotFoundError:
        raise InvalidValue(f"no {path}: give the folder of a LeRobot dataset `mimir record` wrote") from None
    except (OSError, ValueError) as error:
        raise InvalidValue(f"{path} is not a dataset's info ({error})") from None
    features = info.get("features", {}) if isinstance(info, dict) else {}
    if info.get("codebase_version") != CODEBASE_VERSION or not isinstance(info.get("total_frames"), int):
        raise InvalidValue(f"{folder} is not a LeRobot {CODEBASE_VERSION} dataset")
    for name, names in VECTORS.items():
        if name != "next.reward" and (features.get(name) or {}).get("names") != list(names):
            raise InvalidValue(f"{folder}'s {name} is not LeverPull's ({', '.join(names)}): demonstrations come from "
                               f"`mimir record`, not from run logs (their state and action are the arm's)")
    return info


def _episodes_as_demonstrations(frames: dict, episodes: list[dict]) -> tuple[list[dict], int]:
    lengths = [e["length"] for e in episodes if e["success"] and e["length"] >= 2]
    if not lengths:
        raise InvalidValue("the dataset has no successful episode of two frames or more to learn from")
    length = max(set(lengths), key=lengths.count)
    by_episode = np.asarray(frames["episode_index"])
    arrays = {name: np.asarray(frames[name], dtype=np.float64) for name in frames if name != "episode_index"}
    found = []
    for episode in episodes:
        if not episode["success"] or episode["length"] != length:
            continue
        rows = slice(episode["dataset_from_index"], episode["dataset_to_index"])
        if not np.array_equal(by_episode[rows], np.full(length, episode["episode_index"])):
            raise InvalidValue(f"episode {episode['episode_index']}'s {length} frames are not at rows "
                               f"{rows.start}-{rows.stop} as the episodes table says: the dataset is damaged")
        take = lambda name, upto=None: arrays[name][rows][:upto][None]  # noqa: E731
        found.append({"obs": take("observation.state"), "achieved": take("observation.lever_angle"),
                      "goal": take("observation.goal", -1), "action": take("action", -1), "info": {},
                      "success": np.array([1.0])})
    return found, len(episodes) - len(found)


def _or_nan(value) -> float:
    return math.nan if value is None else float(value)
