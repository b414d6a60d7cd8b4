"""LeRobot datasets (v3.0) of LeverPull episodes: `mimir record`.

The layout LeRobot's own reader takes: every frame of every episode in data/chunk-000/file-000.parquet
(a row a frame: `observation.state`, `action`, `timestamp`, `frame_index`, `episode_index`, `index`,
`task_index`, `next.done`, and the goal, the lever angle, the reward); meta/info.json (codebase
version "v3.0", fps, each feature's dtype, shape and names, the path templates); meta/stats.json
(each numeric feature's mean, std, min, max, count); meta/tasks.parquet; and meta/episodes/chunk-000/
file-000.parquet (a row an episode: its length, tasks, and where its frames are). The action is the
one the arm got: as the safety filter let it through.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from models import task
from models.errors import InvalidValue

CODEBASE_VERSION = "v3.0"
TASK = "pull the lever to the goal angle"
DATA_FILE = Path("data/chunk-000/file-000.parquet")
EPISODES_FILE = Path("meta/episodes/chunk-000/file-000.parquet")
ACTION_NAMES = ("gripper", "joint2", "joint3", "joint4")  # models.task's action: finger and joint increments
VECTORS = {  # feature: names of its entries
    "observation.state": task.OBSERVATION_NAMES,
    "observation.goal": ("lever_goal",),
    "observation.lever_angle": ("lever_angle",),
    "action": ACTION_NAMES,
    "next.reward": ("reward",),
}
SCALARS = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64", "index": "int64",
           "task_index": "int64", "next.done": "bool"}


class LeRobotDataset:
    """Episodes added one by one (`add`), the dataset written as a whole by `write`."""

    def __init__(self, folder: Path, fps: float):
        self.folder, self.fps = Path(folder), fps
        self.frames: dict[str, list] = {name: [] for name in (*VECTORS, *SCALARS)}
        self.episodes: list[dict] = []

    def add(self, observations: list[dict], actions: list[np.ndarray], rewards: list[float], success: bool) -> None:
        """One episode: the observation before each action, the action applied, the reward after it."""
        if not actions or not len(observations) == len(actions) == len(rewards):
            raise ValueError("an episode is as many observations, actions and rewards, at least one of each")
        start, episode = len(self.frames["index"]), len(self.episodes)
        for step, (obs, action, reward) in enumerate(zip(observations, actions, rewards)):
            values = {"observation.state": obs["observation"], "observation.goal": obs["desired_goal"],
                      "observation.lever_angle": obs["achieved_goal"], "action": action, "next.reward": [reward],
                      "timestamp": step / self.fps, "frame_index": step, "episode_index": episode,
                      "index": start + step, "task_index": 0, "next.done": step == len(actions) - 1}
            for name, value in values.items():
                self.frames[name].append(np.asarray(value, dtype=np.float32).tolist() if name in VECTORS else value)
        self.episodes.append({"episode_index": episode, "length": len(actions), "tasks": [TASK],
                              "data/chunk_index": 0, "data/file_index": 0, "dataset_from_index": start,
                              "dataset_to_index": start + len(actions), "meta/episodes/chunk_index": 0,
                              "meta/episodes/file_index": 0, "success": success})

    def write(self) -> Path:
        import pyarrow as pa
        import pyarrow.parquet as pq

        if not self.episodes:
            raise InvalidValue("no episode to write: record at least one")
        for relative in (DATA_FILE, EPISODES_FILE):
            (self.folder / relative).parent.mkdir(parents=True, exist_ok=True)
        arrow_types = {"float32": pa.float32(), "int64": pa.int64(), "bool": pa.bool_()}
        columns = {name: pa.array(values, type=pa.list_(pa.float32(), len(VECTORS[name]))) if name in VECTORS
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
                    for name, names in VECTORS.items()}
        features.update({name: {"dtype": dtype, "shape": [1], "names": None} for name, dtype in SCALARS.items()})
        frames = len(self.frames["index"])
        return {"codebase_version": CODEBASE_VERSION, "robot_type": "openmanipulator_x", "total_episodes": len(self.episodes),
                "total_frames": frames, "total_tasks": 1, "chunks_size": 1000, "data_files_size_in_mb": 100,
                "video_files_size_in_mb": 200, "fps": self.fps, "splits": {"train": f"0:{len(self.episodes)}"},
                "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet", "video_path": None,
                "features": features}

    def stats(self) -> dict:
        """Each numeric feature's mean, std, min and max per entry, and its count of frames."""
        found = {}
        for name, values in self.frames.items():
            if name == "next.done":
                continue
            array = np.asarray(values, dtype=float).reshape(len(values), -1)
            found[name] = {"mean": array.mean(0).tolist(), "std": array.std(0).tolist(), "min": array.min(0).tolist(),
                           "max": array.max(0).tolist(), "count": [len(values)]}
        return found


def record(out: Path, episodes: int, agent: str = "expert", policy: Path | None = None, seed: int = 0,
           env_kwargs: dict | None = None, progress=None) -> dict:
    """`episodes` LeverPull episodes through the agent's safety filter, episode i from seed + i, by
    the scripted expert or a saved policy, as a LeRobot dataset in `out`; what was written."""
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
    dataset = LeRobotDataset(out, round(1.0 / env.unwrapped.config.control_period))
    successes = 0
    try:
        for episode in range(episodes):
            obs, info = env.reset(seed=seed + episode)
            actor.reset(obs)
            observations, actions, rewards, done = [], [], [], False
            while not done:
                observations.append(obs)
                obs, reward, terminated, truncated, info = env.step(np.asarray(actor.act(obs), dtype=np.float32))
                actor.applied(env.applied)
                actions.append(env.applied.copy())
                rewards.append(float(reward))
                done = terminated or truncated
            successes += bool(info["is_success"])
            dataset.add(observations, actions, rewards, bool(info["is_success"]))
            if progress:
                progress(episode + 1)
    finally:
        env.close()
    dataset.write()
    return {"out": str(out), "episodes": episodes, "frames": len(dataset.frames["index"]), "successes": successes,
            "agent": agent}
