"""`mimir record`: LeverPull episodes as a LeRobot v3.0 dataset, read back with pyarrow against the layout."""

import json

import numpy as np
import pyarrow.parquet as pq

from mimir.cli import main
from mimir.datasets import DATA_FILE, EPISODES_FILE, TASK, record
from models import task
from sim.lever_pull import LeverPullEnv


def test_a_recorded_dataset_has_lerobot_s_layout_and_every_frame_in_order(tmp_path):
    out = tmp_path / "dataset"
    figures = record(out, 2, "expert", seed=5, env_kwargs={"max_episode_steps": 20})
    assert figures["frames"] == 40 and figures["episodes"] == 2
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_frames"] == 40 and info["total_episodes"] == 2
    assert info["fps"] == 20 and info["data_path"].format(chunk_index=0, file_index=0) == str(DATA_FILE)
    frames = pq.read_table(out / DATA_FILE).to_pydict()
    assert set(frames) == set(info["features"])
    for name, feature in info["features"].items():  # every column as its feature says
        width = feature["shape"][0]
        assert all((len(v) if isinstance(v, list) else 1) == width for v in frames[name]), name
    assert frames["index"] == list(range(40)) and frames["frame_index"] == list(range(20)) * 2
    assert frames["episode_index"] == [0] * 20 + [1] * 20 and set(frames["task_index"]) == {0}
    assert [i for i, done in enumerate(frames["next.done"]) if done] == [19, 39]
    assert np.allclose(frames["timestamp"], np.array(frames["frame_index"]) / 20.0)
    assert np.abs(np.array(frames["action"])).max() <= 1.0
    first = LeverPullEnv(max_episode_steps=20).reset(seed=5)[0]  # episode 0 starts from seed 5
    assert np.allclose(frames["observation.state"][0], first["observation"].astype(np.float32))
    episodes = pq.read_table(out / EPISODES_FILE).to_pylist()
    assert [(e["dataset_from_index"], e["dataset_to_index"], e["length"]) for e in episodes] == [(0, 20, 20), (20, 40, 20)]
    assert all(e["tasks"] == [TASK] for e in episodes)
    assert pq.read_table(out / "meta" / "tasks.parquet").to_pylist() == [{"task": TASK, "task_index": 0}]
    stats = json.loads((out / "meta" / "stats.json").read_text())
    for name, s in stats.items():
        assert s["count"] == [40] and np.all(np.array(s["min"]) <= np.array(s["mean"]) + 1e-9), name
        assert np.all(np.array(s["mean"]) <= np.array(s["max"]) + 1e-9), name


def test_with_video_the_lever_camera_s_frames_are_one_mpeg4_video_each_episode_its_stretch(tmp_path):
    import cv2

    from mimir.datasets import VIDEO_FILE, VIDEO_KEY
    from models import scene

    out = tmp_path / "dataset"
    record(out, 2, "expert", seed=5, env_kwargs={"max_episode_steps": 12}, video=True)
    info = json.loads((out / "meta" / "info.json").read_text())
    feature = info["features"][VIDEO_KEY]
    assert feature["dtype"] == "video" and feature["shape"] == [480, 640, 3] and feature["info"]["video.fps"] == 20
    assert info["video_path"].format(video_key=VIDEO_KEY, chunk_index=0, file_index=0) == str(VIDEO_FILE)
    episodes = pq.read_table(out / EPISODES_FILE).to_pylist()
    video = cv2.VideoCapture(str(out / VIDEO_FILE))
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == info["total_frames"]
    assert episodes[1][f"videos/{VIDEO_KEY}/from_timestamp"] == episodes[0][f"videos/{VIDEO_KEY}/to_timestamp"] \
        == episodes[0]["length"] / 20
    arm = LeverPullEnv(max_episode_steps=12)
    arm.reset(seed=5)  # episode 0's first frame is the lever camera's view of its first observation
    expected = arm.unwrapped.arm.render(scene.LEVER_CAMERA, 640, 480)
    arm.close()
    ok, first = video.read()
    assert ok and np.abs(cv2.cvtColor(first, cv2.COLOR_BGR2RGB).astype(float) - expected).mean() < 6.0  # MPEG-4's loss


def test_record_refuses_a_folder_that_holds_something(tmp_path, capsys):
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "file").write_text("x")
    assert main(["record", "--episodes", "1", "--out", str(tmp_path / "old")]) == 2
    assert "is not empty" in capsys.readouterr().err


def test_run_logs_export_as_a_dataset_a_log_an_episode(tmp_path):
    from hmi.runlog import read_log
    from mimir.datasets import LOG_VECTORS
    from mimir.session import SessionOptions, run_demo

    logs = []
    for seed in (0, 1):
        run_demo(SessionOptions(agent="expert", seed=seed, run_dir=tmp_path / f"run{seed}"))
        logs.append(tmp_path / f"run{seed}" / "run.mcap")
    assert main(["export", "lerobot", *map(str, logs), "--out", str(tmp_path / "dataset")]) == 0
    out = tmp_path / "dataset"
    info = json.loads((out / "meta" / "info.json").read_text())
    ticks = [len(read_log(log)["/tick"]) for log in logs]
    assert info["total_episodes"] == 2 and info["total_frames"] == sum(ticks)
    assert info["features"]["observation.state"]["names"] == list(LOG_VECTORS["observation.state"])
    frames = pq.read_table(out / DATA_FILE).to_pydict()
    first = read_log(logs[0])
    assert np.allclose(frames["observation.state"][0][:4], first["/arm"][0]["q"], atol=1e-6)
    assert np.allclose(frames["action"][5][:4], first["/command/filtered"][5]["dq"], atol=1e-6)
    assert [e["success"] for e in pq.read_table(out / EPISODES_FILE).to_pylist()] == [True, True]
    assert json.loads((out / "meta" / "stats.json").read_text())["observation.state"]["count"] == [sum(ticks)]


def test_a_recording_interrupted_keeps_the_episodes_it_finished(tmp_path, monkeypatch):
    import pytest

    import mimir.datasets

    added = mimir.datasets.LeRobotDataset.add

    def add_then_stop(self, frames, success, timestamps=None, images=None):
        added(self, frames, success, timestamps, images)
        if len(self.episodes) == 2:
            raise KeyboardInterrupt  # Ctrl-C as the third episode begins
    monkeypatch.setattr(mimir.datasets.LeRobotDataset, "add", add_then_stop)
    with pytest.raises(KeyboardInterrupt):
        record(tmp_path / "dataset", 5, "expert", env_kwargs={"max_episode_steps": 10})
    info = json.loads((tmp_path / "dataset" / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 2 and info["total_frames"] == 20


def test_mimir_train_takes_a_recorded_dataset_s_successful_episodes_as_its_demonstrations(tmp_path, capsys):
    from agent.policy import Policy
    from mimir.datasets import read_demonstrations

    dataset = tmp_path / "expert"
    figures = record(dataset, 3, "expert", seed=1)
    demos, left_out = read_demonstrations(dataset)
    assert len(demos) + left_out == 3 and len(demos) == figures["successes"] >= 2
    frames = pq.read_table(dataset / DATA_FILE).to_pydict()
    first = demos[0]
    steps = first["action"].shape[1]
    assert first["obs"].shape == (1, steps + 1, len(task.OBSERVATION_NAMES)) and first["goal"].shape == (1, steps, 1)
    start = next(e for e in pq.read_table(dataset / EPISODES_FILE).to_pylist() if e["success"])["dataset_from_index"]
    assert np.allclose(first["obs"][0, 0], frames["observation.state"][start])  # its frames, in order
    assert np.allclose(first["action"][0, -1], frames["action"][start + steps - 1])
    out = tmp_path / "policy"
    assert main(["train", "--demos", str(dataset), "--epochs", "1", "--cycles", "1", "--batches", "2",
                 "--batch-size", "16", "--num-envs", "1", "--episodes-per-cycle", "1", "--test-episodes", "1",
                 "--out", str(out)]) == 0
    assert f"{len(demos)} demonstrations from {dataset}" in capsys.readouterr().err
    policy = Policy.load(out)
    assert policy.meta["recipe"]["demos"] == str(dataset) and policy.meta["history"][-1]["demo_kept"] >= 0


def test_train_refuses_a_dataset_it_cannot_learn_from(tmp_path, capsys):
    short = tmp_path / "short"
    record(short, 1, "expert", env_kwargs={"max_episode_steps": 5})  # too short to reach a goal
    assert main(["train", "--demos", str(short), "--epochs", "1", "--out", str(tmp_path / "p")]) == 2
    assert "no successful episode" in capsys.readouterr().err
    assert main(["train", "--demos", str(tmp_path / "nowhere"), "--epochs", "1", "--out", str(tmp_path / "p")]) == 2
    assert "no " in capsys.readouterr().err
