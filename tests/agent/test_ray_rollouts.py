"""Training with its episodes on Ray workers, on a local Ray cluster the test starts itself."""

import os
import signal
from pathlib import Path

import numpy as np
import pytest

from agent.her import HerConfig
from agent.train import TrainOptions, train

TINY = HerConfig(epochs=1, cycles=3, batches=2, batch_size=16, test_episodes=2, hidden=16, layers=1, seed=3)
ENV_KWARGS = {"max_episode_steps": 10}


@pytest.fixture(scope="module")
def local_ray():
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def rollout_worker_pids() -> list[int]:
    """The processes Ray runs the rollout workers in (it names them after the actor class)."""
    pids = []
    for entry in Path("/proc").iterdir():
        try:
            if entry.name.isdigit() and b"RolloutWorker" in (entry / "cmdline").read_bytes():
                pids.append(int(entry.name))
        except OSError:  # a process that ended while we looked
            continue
    return pids


def test_training_on_ray_workers_goes_on_when_one_is_killed(local_ray):
    killed, workers_at_the_end = [], []

    def progress(record: dict) -> None:
        if record.get("cycle") == 1 and not killed:  # after the first cycle: kill a worker, mid-run
            victim = rollout_worker_pids()[0]
            os.kill(victim, signal.SIGKILL)
            killed.append(victim)
        if record.get("cycle") == TINY.cycles:
            workers_at_the_end.extend(rollout_worker_pids())

    import mimir.envs  # noqa: F401  registers the env in this process; the workers import it themselves

    policy, history = train(TrainOptions("mimir/LeverPull-v0", TINY, ENV_KWARGS, "mimir.envs", ray_workers=2), progress=progress)
    assert killed and len(history) == 1
    assert history[0]["env_steps"] == TINY.cycles * TINY.episodes_per_cycle * ENV_KWARGS["max_episode_steps"]
    assert 0.0 <= history[0]["test_success"] <= 1.0 and np.isfinite(history[0]["mean_q"])
    assert killed[0] not in workers_at_the_end and len(workers_at_the_end) >= 2  # Ray started another in its place
    assert policy.act({"observation": np.zeros(10), "desired_goal": np.zeros(1)}).shape == (4,)


def test_episodes_that_the_workers_cannot_share_evenly_are_refused():
    import mimir.envs  # noqa: F401
    from models.errors import InvalidValue

    odd = HerConfig(epochs=1, cycles=1, episodes_per_cycle=3, num_envs=1, batches=1, test_episodes=2, hidden=8,
                    layers=1)
    with pytest.raises(InvalidValue, match="multiples of --workers"):
        train(TrainOptions("mimir/LeverPull-v0", odd, ENV_KWARGS, "mimir.envs", ray_workers=2))


def test_a_sweep_trains_every_trial_on_ray_and_a_second_run_reads_the_done_ones_back(local_ray, tmp_path):
    from mimir.cli import main

    sweep = tmp_path / "sweep.toml"
    sweep.write_text("""seeds = [1, 2]
[[settings]]
name = "tiny"
[settings.lever_pull]
max_episode_steps = 5
[settings.her]
epochs = 1
cycles = 1
batches = 1
batch_size = 8
test_episodes = 1
num_envs = 1
episodes_per_cycle = 1
hidden = 8
layers = 1
""")
    out = tmp_path / "out"
    assert main(["sweep", str(sweep), "--ray", "--out", str(out)]) == 0
    for seed in (1, 2):
        for suffix in (".pt", ".json", ".png"):
            assert (out / f"tiny-s{seed}{suffix}").exists()
    import json

    summary = json.loads((out / "summary.json").read_text())
    assert [r["trial"] for r in summary] == ["tiny-s1", "tiny-s2"] and all(r["epochs"] == 1 for r in summary)
    stamp = (out / "tiny-s1.pt").stat().st_mtime_ns
    assert main(["sweep", str(sweep), "--ray", "--out", str(out)]) == 0
    assert (out / "tiny-s1.pt").stat().st_mtime_ns == stamp  # done: read back, not trained again


@pytest.mark.parametrize("text, message", [
    ('seeds = [1, -2]\n', "seeds must be a list of whole numbers"),
    ('seeds = [1]\n[[settings]]\nname = "a"\n[[settings]]\nname = "a"\n', "setting names must differ"),
    ('seeds = [3, 1, 3]\n', "seeds must differ"),
    ('seeds = [true]\n', "seeds must be a list of whole numbers"),
    ('[[settings]]\nname = "../../escaped"\n', "is not a file name's part"),
    ('[[settings]]\nname = "/tmp/x"\n', "is not a file name's part"),
    ('[[settings]]\nname = ""\n', "is not a file name's part"),
])
def test_a_bad_sweep_file_is_one_clear_error(tmp_path, text, message):  # trials sharing files, outside --out too
    from mimir.sweep import read_sweep
    from models.errors import InvalidValue as Invalid

    sweep = tmp_path / "sweep.toml"
    sweep.write_text(text)
    with pytest.raises(Invalid, match=message):
        read_sweep(sweep)
