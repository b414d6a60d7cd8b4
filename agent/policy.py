"""A trained policy on disk and in use.

Two files that cannot run code when loaded: `NAME.pt` (tensors only, read with
`torch.load(weights_only=True)`: the actor's weights and the normalizers' statistics) and
`NAME.json` (the environment's id, module and options, the observation layout, the network's
shape, how it was trained).
"""

from __future__ import annotations

import copy
import io
import json
import math
import warnings
from pathlib import Path

import numpy as np
import torch

from agent.arrays import act, outputs
from agent.config import LOG_STD_RANGE, MAX_HIDDEN, MAX_LAYERS
from agent.her import Actor
from models.errors import InvalidValue
from models.files import write_together

SHIPPED = Path(__file__).resolve().parent.parent / "models" / "policies" / "lever_pull"  # LeverPull's policy
MAX_LAYOUT = 4096  # an observation, goal or action wider than this is not a policy's


def observation_layout(env) -> dict:
    """Sizes of the dict observation and the action, and the observation's names where the env has them."""
    space = env.observation_space
    layout = {key: int(np.prod(space[key].shape)) for key in ("observation", "achieved_goal", "desired_goal")}
    layout["action"] = int(np.prod(env.action_space.shape))
    names = getattr(env.unwrapped, "observation_names", None)
    if names is not None:
        layout["observation_names"] = list(names)
    return layout


def policy_files(path: str | Path) -> tuple[Path, Path]:
    """NAME, NAME.pt or NAME.json -> (NAME.pt, NAME.json); a NAME with dots of its own (OUT.e12) keeps them."""
    path = Path(path)
    if not path.name or path.name == "..":
        raise InvalidValue(f"{str(path)!r} names a folder, not a policy: give its path as NAME, NAME.pt or NAME.json")
    stem = path.with_suffix("") if path.suffix in (".pt", ".json") else path
    return stem.parent / f"{stem.name}.pt", stem.parent / f"{stem.name}.json"


class Policy:
    """A saved actor and its normalizers. `sampling` (TQC's whole actor: weights and biases by layer,
    its outputs each action's mean and log std) makes a policy that explores by sampling (`sample`);
    it is the learner's, never saved."""

    def __init__(self, actor: Actor, normalizers: dict[str, np.ndarray], meta: dict,
                 sampling: tuple[tuple, tuple] | None = None):
        self.actor = actor.eval()
        self.meta = meta
        self.sampling = sampling
        self._obs_mean, self._obs_std = normalizers["obs_mean"], normalizers["obs_std"]
        self._goal_mean, self._goal_std = normalizers["goal_mean"], normalizers["goal_std"]
        self._clip_obs, self._clip_range = meta["clip_obs"], meta["clip_range"]
        # the actor's weights for agent.arrays.act: one small forward pass costs microseconds, not
        # torch's overhead
        self._weights, self._biases = layer_arrays(actor.net)

    @property
    def env_id(self) -> str:
        return self.meta["env_id"]

    def act(self, observation: dict) -> np.ndarray:
        """The action for a dict observation (or a vector env's batch of them), deterministic, no gradients."""
        rows, inputs = self._inputs(observation)
        return act(self._weights, self._biases, *inputs).reshape(*rows, -1)

    def sample(self, observation: dict, rng: np.random.Generator) -> np.ndarray:
        """An action drawn for each observation from the squashed Gaussian of the `sampling` actor."""
        rows, inputs = self._inputs(observation)
        raw = outputs(*self.sampling, *inputs)
        actions = raw.shape[1] // 2
        std = np.exp(np.clip(raw[:, actions:], *LOG_STD_RANGE))
        drawn = np.tanh(raw[:, :actions] + std * rng.standard_normal((len(raw), actions)))
        return drawn.reshape(*rows, actions)

    def _inputs(self, observation: dict) -> tuple[tuple, tuple]:
        """The observation's leading shape, and what agent.arrays' act and outputs take after the
        actor's weights: its rows of observations and goals, the normalisers' statistics and clips."""
        obs = np.asarray(observation["observation"], dtype=np.float64)
        goal = np.asarray(observation["desired_goal"], dtype=np.float64)
        return obs.shape[:-1], (obs.reshape(-1, obs.shape[-1]), goal.reshape(-1, goal.shape[-1]), self._obs_mean,
                                self._obs_std, self._goal_mean, self._goal_std, self._clip_obs, self._clip_range)

    def reset(self, observation: dict) -> None:
        """A policy keeps nothing between steps (models.Agent)."""

    def applied(self, action: np.ndarray) -> None:
        """A policy keeps no joint targets of its own: what a filter let through changes nothing in it."""

    def check_env(self, env) -> None:
        """Refuse an environment whose observation layout is not the one the policy was trained on."""
        theirs, ours = observation_layout(env), self.meta["layout"]
        differences = [f"{key}: policy {ours.get(key)}, environment {theirs.get(key)}"
                       for key in sorted(set(ours) | set(theirs)) if ours.get(key) != theirs.get(key)]
        if differences:
            raise InvalidValue("this policy does not fit the environment's observations: " + "; ".join(differences))

    def save(self, path: str | Path) -> tuple[Path, Path]:
        """Both files, written whole or not at all (models.files): a policy saved over stays loadable."""
        weights, meta = policy_files(path)
        tensors = {f"actor.{k}": v for k, v in self.actor.state_dict().items()}
        for name, value in (("obs_mean", self._obs_mean), ("obs_std", self._obs_std),
                            ("goal_mean", self._goal_mean), ("goal_std", self._goal_std)):
            tensors[name] = torch.as_tensor(value)
        text = json.dumps(self.meta, indent=2) + "\n"
        write_together({weights: lambda to: to.write_bytes(tensor_bytes(tensors)), meta: lambda to: to.write_text(text)},
                       f"the policy {weights.with_suffix('')}")
        return weights, meta

    @classmethod
    def load(cls, path: str | Path) -> "Policy":
        """A saved policy; a missing, malformed or foreign file is one InvalidValue naming it (the
        weights are read as tensors only: a pickle never runs)."""
        weights, meta_path = policy_files(path)
        for file in (weights, meta_path):
            if not file.exists():
                raise InvalidValue(f"no policy file {file}: give the path of a saved policy (NAME, NAME.pt or NAME.json)")
        meta = _read_meta(meta_path)
        layout = meta["layout"]
        shape = (layout["observation"] + layout["desired_goal"], layout["action"], meta["hidden"], meta["layers"])
        with torch.device("meta"):  # the shapes the JSON describes, with no memory taken
            expected = {f"actor.{k}": v.shape for k, v in Actor(*shape).state_dict().items()}
        most = sum(math.prod(s) for s in expected.values()) * 8 + (1 << 20)
        if weights.stat().st_size > most:
            raise InvalidValue(f"{weights} is {weights.stat().st_size:,} bytes, more than the network {meta_path} "
                               f"describes can take ({most:,}); it was not loaded")
        try:
            with warnings.catch_warnings():  # torch warns about a file it will refuse anyway
                warnings.simplefilter("ignore")
                tensors = torch.load(weights, weights_only=True)
        except Exception:  # torch raises pickle's, zip's and its own errors here; none is ours to show
            raise InvalidValue(f"{weights} is not a policy's weights (a file of tensors that `mimir train` "
                               f"writes); it was not loaded") from None
        found = {k: tuple(v.shape) for k, v in tensors.items() if k.startswith("actor.")} \
            if isinstance(tensors, dict) and all(isinstance(v, torch.Tensor) for v in tensors.values()) else None
        if found != {k: tuple(v) for k, v in expected.items()}:
            raise InvalidValue(f"{weights} does not hold the actor {meta_path} describes ({meta['layers']} layers "
                               f"of {meta['hidden']}); it was not loaded")
        actor = Actor(*shape)
        try:
            actor.load_state_dict({k[len("actor."):]: v for k, v in tensors.items() if k.startswith("actor.")})
            normalizers = {k: tensors[k].numpy() for k in ("obs_mean", "obs_std", "goal_mean", "goal_std")}
        except (AttributeError, KeyError, RuntimeError, TypeError):
            raise InvalidValue(f"{weights} does not hold the actor and normalizers {meta_path} describes") from None
        return cls(actor, normalizers, meta)


def layer_arrays(net: torch.nn.Module) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]]:
    """An MLP's linear layers' weights and biases, each a float64 copy, as agent.arrays' passes take them."""
    linears = [m for m in net if isinstance(m, torch.nn.Linear)]
    return (tuple(m.weight.detach().numpy().astype(np.float64) for m in linears),
            tuple(m.bias.detach().numpy().astype(np.float64) for m in linears))


def tensor_bytes(tensors) -> bytes:
    """What torch.save writes, as bytes: written as a file by Python, a full disk is an OSError, not
    torch's RuntimeError from inside its zip writer."""
    buffer = io.BytesIO()
    torch.save(tensors, buffer)
    return buffer.getvalue()


def _read_meta(path: Path) -> dict:
    """A policy's JSON, checked for the fields loading it needs."""
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise InvalidValue(f"{path} is not a policy's JSON ({error})") from None
    layout = meta.get("layout") if isinstance(meta, dict) else None
    sizes = ("observation", "desired_goal", "action")
    if not isinstance(layout, dict) or not all(_whole(layout.get(key), MAX_LAYOUT) for key in sizes):
        raise InvalidValue(f"{path} is not a policy's JSON: it needs a layout with whole-number sizes of "
                           f"{', '.join(sizes)}, each 1 to {MAX_LAYOUT}")
    for key, most in (("hidden", MAX_HIDDEN), ("layers", MAX_LAYERS)):
        if not _whole(meta.get(key), most):
            raise InvalidValue(f"{path}: {key} must be a whole number from 1 to {most}, got {meta.get(key)!r}")
    for key in ("clip_obs", "clip_range"):
        if not (isinstance(meta.get(key), (int, float)) and math.isfinite(meta[key]) and meta[key] > 0):
            raise InvalidValue(f"{path}: {key} must be a finite number > 0, got {meta.get(key)!r}")
    if not isinstance(meta.get("env_id"), str) or not isinstance(meta.get("env_kwargs", {}), dict):
        raise InvalidValue(f"{path}: env_id must be text and env_kwargs a table")
    return meta


def _whole(value, most: int) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and 1 <= value <= most


def average(policies: list[Policy]) -> Policy:
    """One policy whose actor weights are the mean of these (the same run's actor after several
    epochs: averaged, its weights sit nearer the middle of the flat region the updates wander in,
    as in stochastic weight averaging); the normalizer statistics are the last one's."""
    if not policies:
        raise InvalidValue("average needs at least one policy")
    first, last = policies[0], policies[-1]
    for other in policies[1:]:
        same = ("env_id", "layout", "hidden", "layers")
        if any(other.meta.get(k) != first.meta.get(k) for k in same):
            raise InvalidValue(f"only policies of one environment and network shape average; they differ in "
                             f"{[k for k in same if other.meta.get(k) != first.meta.get(k)]}")
    states = [p.actor.state_dict() for p in policies]
    actor = copy.deepcopy(last.actor)
    actor.load_state_dict({k: sum(s[k] for s in states) / len(states) for k in states[0]})
    normalizers = {"obs_mean": last._obs_mean, "obs_std": last._obs_std,
                   "goal_mean": last._goal_mean, "goal_std": last._goal_std}
    return Policy(actor, normalizers, {**last.meta, "averaged": len(policies)})


def wilson_interval(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
    """The 95 % Wilson score interval of a success rate."""
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    centre = (p + z * z / (2 * trials)) / (1 + z * z / trials)
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / (1 + z * z / trials)
    return max(0.0, centre - half), min(1.0, centre + half)
