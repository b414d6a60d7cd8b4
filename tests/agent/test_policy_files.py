"""A policy's files are data: a malformed or hostile one is one line, and loading runs nothing it names."""

import json
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from agent.policy import Policy
from models.errors import InvalidValue

SHIPPED = Path(__file__).resolve().parents[2] / "models" / "policies" / "lever_pull"


class Shout:
    def __reduce__(self):
        return print, ("a pickle ran",)


@pytest.fixture
def copy(tmp_path):
    shutil.copy(SHIPPED.with_suffix(".pt"), tmp_path / "p.pt")
    meta = json.loads(SHIPPED.with_suffix(".json").read_text())

    def write(**changes) -> Path:
        (tmp_path / "p.json").write_text(json.dumps({**meta, **changes}))
        return tmp_path / "p"
    return write


def mimir(*argv) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mimir", *argv], capture_output=True, text=True, timeout=300)


def test_eval_imports_no_module_the_policy_names(copy):
    path = copy(env_module="this", env_id="this:Zen-v0")
    result = mimir("eval", "--policy", str(path), "--episodes", "1")
    assert result.returncode == 2 and "Beautiful is better" not in result.stdout + result.stderr
    assert result.stderr.count("\n") == 1 and "names a module" in result.stderr


def test_a_pickle_posing_as_weights_never_runs_and_is_one_line(copy, tmp_path):
    path = copy()
    (tmp_path / "p.pt").write_bytes(pickle.dumps({"actor.net.0.weight": Shout()}))
    result = mimir("eval", "--policy", str(path), "--episodes", "1")
    assert result.returncode == 2 and "a pickle ran" not in result.stdout + result.stderr
    assert result.stderr.count("\n") == 1 and "weights_only" not in result.stderr


@pytest.mark.parametrize("changes, message", [
    (dict(layout=None), "layout"),
    (dict(layout={"observation": "10", "desired_goal": 1, "action": 4}), "layout"),
    (dict(hidden=[256]), "hidden"),
    (dict(clip_obs=float("inf")), "clip_obs"),
])
def test_a_malformed_policy_json_is_refused_by_name(copy, changes, message):
    with pytest.raises(InvalidValue, match=message):
        Policy.load(copy(**changes))


def test_a_json_that_is_a_list_or_not_json_is_refused(copy, tmp_path):
    path = copy()
    for text in ("[1, 2, 3]", "{not json"):
        (tmp_path / "p.json").write_text(text)
        with pytest.raises(InvalidValue, match="policy's JSON"):
            Policy.load(path)


@pytest.mark.parametrize("changes, message", [
    (dict(hidden=1_000_000), "hidden must be a whole number from 1 to 4096"),
    (dict(layers=10_000), "layers must be a whole number from 1 to 16"),
    (dict(layout={"observation": 10 ** 9, "desired_goal": 1, "action": 4}), "each 1 to 4096"),
])
def test_a_policy_json_with_absurd_sizes_is_refused_before_a_network_is_built(copy, changes, message):
    with pytest.raises(InvalidValue, match=message):
        Policy.load(copy(**changes))


def test_a_policy_json_whose_sizes_the_weights_do_not_have_is_refused_before_memory_is_taken(copy, monkeypatch):
    import torch

    import agent.policy
    real_actor, devices = agent.policy.Actor, []

    def recording_actor(*shape):
        devices.append(torch.empty(0).device.type)  # "meta": shapes only, no memory
        return real_actor(*shape)
    monkeypatch.setattr(agent.policy, "Actor", recording_actor)
    with pytest.raises(InvalidValue, match="does not hold the actor"):
        Policy.load(copy(hidden=4000))  # the weights file holds a narrower network
    assert devices == ["meta"]
