"""Rollout workers: processes that each run whole episodes with the cycle's policy."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))  # point_env, the tests' own goal environment

import point_env  # noqa: E402, F401 - registers test/PointReach-v0

from agent.episodes import ProcessRollouts, make_env, rollout, run_episodes  # noqa: E402
from agent.her import HerConfig  # noqa: E402
from agent.train import TrainOptions, train  # noqa: E402
from models.errors import InvalidValue  # noqa: E402


@pytest.fixture(scope="module")
def point_policy():
    config = HerConfig(epochs=1, cycles=1, batches=1, num_envs=1, test_episodes=1, buffer_episodes=10, seed=2)
    policy, _ = train(TrainOptions("test/PointReach-v0", config, env_module="point_env"))
    return policy


def test_the_workers_run_the_episodes_the_learner_would_have_run_itself(point_policy):
    """Three episodes on two workers: two on the first, one on the second, each worker's drawn from
    a seed of the learner's generator, the same as run in this process."""
    workers = ProcessRollouts("test/PointReach-v0", {}, "point_env", 2)
    try:
        episodes = workers.episodes(point_policy, 3, 0.3, 0.2, np.random.default_rng(5))
    finally:
        workers.close()
    seeds = np.random.default_rng(5).integers(2 ** 31, size=2)
    env = make_env("test/PointReach-v0", {})
    expected = (run_episodes(env, point_policy, 2, 0.3, 0.2, int(seeds[0]))
                + run_episodes(env, point_policy, 1, 0.3, 0.2, int(seeds[1])))
    env.close()
    assert len(episodes) == 3
    for got, wanted in zip(episodes, expected):
        for key in ("obs", "goal", "action"):
            np.testing.assert_array_equal(got[key], wanted[key])
    assert not np.array_equal(episodes[0]["action"], episodes[1]["action"])  # two episodes, not one twice


def test_an_exchange_receives_and_starts_the_episodes_a_receive_then_a_send_would(point_policy):
    """Whichever worker answers first, the episodes come back in the workers' order and the next ones
    are drawn from the same seeds as by `receive` and then `send`."""
    cycles = {}
    for way in ("receive then send", "exchange"):
        rng = np.random.default_rng(8)
        workers = ProcessRollouts("test/PointReach-v0", {}, "point_env", 2)
        try:
            workers.send(point_policy, 3, 0.3, 0.2, rng)
            if way == "exchange":
                first = workers.exchange(point_policy, 3, 0.3, 0.2, rng)
            else:
                first = workers.receive()
                workers.send(point_policy, 3, 0.3, 0.2, rng)
            cycles[way] = first + workers.receive()
        finally:
            workers.close()
    assert len(cycles["exchange"]) == 6
    for got, wanted in zip(cycles["exchange"], cycles["receive then send"]):
        np.testing.assert_array_equal(got["action"], wanted["action"])
    assert not np.array_equal(cycles["exchange"][0]["action"], cycles["exchange"][3]["action"])


def test_an_episode_is_recorded_as_a_batch_of_one_with_the_steps_numbers():
    """The point env ends after its 15 steps: every step's observation, goal and action in arrays
    of a leading axis of one, the info's numbers kept, and success as of the last step."""
    env = make_env("test/PointReach-v0", {})
    steps_seen = []
    try:
        episode = rollout(env, lambda obs: np.clip((obs["desired_goal"] - obs["observation"]) / 0.2, -1, 1),
                          seed=3, on_step=steps_seen.append)
    finally:
        env.close()
    assert episode["obs"].shape == (1, point_env.STEPS + 1, 2) and episode["action"].shape == (1, point_env.STEPS, 2)
    assert episode["goal"].shape == (1, point_env.STEPS, 2) and episode["achieved"].shape == (1, point_env.STEPS + 1, 2)
    np.testing.assert_array_equal(episode["obs"][0, 0], [0.0, 0.0])  # the reset's observation first
    assert len(steps_seen) == point_env.STEPS
    assert list(episode["info"]) == ["is_success"]
    np.testing.assert_array_equal(episode["info"]["is_success"][0], [float(i["is_success"]) for i in steps_seen])
    assert episode["success"].tolist() == [float(steps_seen[-1]["is_success"])] == [1.0]


def test_a_worker_that_cannot_make_its_env_is_one_clear_error_in_the_learner():
    with pytest.raises(InvalidValue, match="max_episode_steps must be a whole number") as raised:
        ProcessRollouts("test/PointReach-v0", {"max_episode_steps": 0}, "point_env", 2)
    assert any("in a rollout worker" in note for note in raised.value.__notes__)


def _training_events(monkeypatch, overlap: bool) -> list[str]:
    """What the learner does, in order, over one epoch of three cycles on two workers: 'send' and
    'receive' of episodes, 'exchange' (both at once), and 'update' (each cycle's updates once)."""
    from agent.her import DDPG

    events = []
    for owner, attribute, event in ((ProcessRollouts, "send", "send"), (ProcessRollouts, "receive", "receive"),
                                    (ProcessRollouts, "exchange", "exchange"), (DDPG, "update_targets", "update")):
        def logged(*args, event=event, method=getattr(owner, attribute), **kwargs):
            events.append(event)
            return method(*args, **kwargs)
        monkeypatch.setattr(owner, attribute, logged)
    config = HerConfig(epochs=1, cycles=3, batches=2, batch_size=16, num_envs=2, episodes_per_cycle=2,
                       test_episodes=2, buffer_episodes=20, seed=1, overlap_rollouts=overlap)
    train(TrainOptions("test/PointReach-v0", config, env_module="point_env"))
    return events


def test_overlapped_rollouts_run_the_next_cycle_while_the_learner_updates(monkeypatch):
    assert _training_events(monkeypatch, overlap=False) == ["send", "receive", "update"] * 3 + ["send", "receive"]
    assert _training_events(monkeypatch, overlap=True) == [
        "send", "receive", "send", "update",  # the first cycle's episodes, then the second's start
        "exchange", "update",  # the second's episodes in, the third's started
        "receive", "update",  # the epoch's last cycle: nothing runs on into the test episodes
        "send", "receive"]
    with pytest.raises(InvalidValue, match="overlap_rollouts needs rollout workers"):
        HerConfig(num_envs=1, overlap_rollouts=True)


def test_training_with_overlapped_rollouts_still_learns():
    config = HerConfig(epochs=5, cycles=10, batches=30, batch_size=64, num_envs=2, episodes_per_cycle=2,
                       test_episodes=20, buffer_episodes=500, seed=5, overlap_rollouts=True)
    _, history = train(TrainOptions("test/PointReach-v0", config, env_module="point_env"))
    assert history[-1]["test_success"] >= 0.7


def test_the_rollout_workers_run_at_a_lower_priority_than_the_learner():
    import os

    from agent.episodes import WORKER_NICENESS

    workers = ProcessRollouts("test/PointReach-v0", {}, "point_env", 2)
    try:
        niceness = [os.getpriority(os.PRIO_PROCESS, process.pid) for process in workers._processes]
    finally:
        workers.close()
    assert niceness == [os.getpriority(os.PRIO_PROCESS, 0) + WORKER_NICENESS] * 2
