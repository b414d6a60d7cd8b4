"""A trained policy on disk and in use.

Two files that cannot run code when loaded: `NAME.pt` (tensors only, read with
`torch.load(weights_only=True)`: the actor's weights and the normalizers' statistics) and
`NAME.json` (the environment's id, module and options, the observation layout, the network's
shape, how it was trained).
"""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np
import torch

from agent.her import Actor
from models.errors import InvalidValue

SHIPPED = Path(__file__).resolve().parent.parent / "models" / "policies" / "lever_pull"  # LeverPull's policy


def observation_layout(env) -> dict:
    """Sizes of the dict observation and the action, and the observation's names where the env has them."""
    space = env.observation_space
    layout = {key: int(np.prod(space[key].shape)) for key in ("observation", "achieved_goal", "desired_goal")}
    layout["action"] = int(np.prod(env.action_space.shape))
    names = getattr(env.unwrapped, "observation_names", None)
    if names is not None:
        layout["observation_names"] = list(names)
    return layout


def _paths(path: str | Path) -> tuple[Path, Path]:
    """NAME, NAME.pt or NAME.json -> (NAME.pt, NAME.json); a NAME with dots of its own (OUT.e12) keeps them."""
    path = Path(path)
    stem = path.with_suffix("") if path.suffix in (".pt", ".json") else path
    return stem.parent / f"{stem.name}.pt", stem.parent / f"{stem.name}.json"


class Policy:
    def __init__(self, actor: Actor, normalizers: dict[str, np.ndarray], meta: dict):
        self.actor = actor.eval()
        self.meta = meta
        self._obs_mean, self._obs_std = normalizers["obs_mean"], normalizers["obs_std"]
        self._goal_mean, self._goal_std = normalizers["goal_mean"], normalizers["goal_std"]
        self._clip_obs, self._clip_range = meta["clip_obs"], meta["clip_range"]
        # the actor as numpy matrices: one small forward pass costs microseconds, not torch's overhead
        self._layers = [(m.weight.detach().numpy().astype(np.float64), m.bias.detach().numpy().astype(np.float64))
                        for m in actor.net if isinstance(m, torch.nn.Linear)]

    @property
    def env_id(self) -> str:
        return self.meta["env_id"]

    def _normalise(self, values, mean, std) -> np.ndarray:
        values = np.clip(np.asarray(values, dtype=np.float64), -self._clip_obs, self._clip_obs)
        return np.clip((values - mean) / std, -self._clip_range, self._clip_range)

    def act(self, observation: dict) -> np.ndarray:
        """The action for one dict observation, deterministic, no gradients."""
        x = np.concatenate([self._normalise(observation["observation"], self._obs_mean, self._obs_std),
                            self._normalise(observation["desired_goal"], self._goal_mean, self._goal_std)])
        for i, (weight, bias) in enumerate(self._layers):
            x = weight @ x + bias
            if i < len(self._layers) - 1:
                x = np.maximum(x, 0.0)
        return np.tanh(x).astype(np.float32)

    def check_env(self, env) -> None:
        """Refuse an environment whose observation layout is not the one the policy was trained on."""
        theirs, ours = observation_layout(env), self.meta["layout"]
        differences = [f"{key}: policy {ours.get(key)}, environment {theirs.get(key)}"
                       for key in sorted(set(ours) | set(theirs)) if ours.get(key) != theirs.get(key)]
        if differences:
            raise InvalidValue("this policy does not fit the environment's observations: " + "; ".join(differences))

    def save(self, path: str | Path) -> tuple[Path, Path]:
        weights, meta = _paths(path)
        weights.parent.mkdir(parents=True, exist_ok=True)
        tensors = {f"actor.{k}": v for k, v in self.actor.state_dict().items()}
        for name, value in (("obs_mean", self._obs_mean), ("obs_std", self._obs_std),
                            ("goal_mean", self._goal_mean), ("goal_std", self._goal_std)):
            tensors[name] = torch.as_tensor(value)
        torch.save(tensors, weights)
        meta.write_text(json.dumps(self.meta, indent=2) + "\n")
        return weights, meta

    @classmethod
    def load(cls, path: str | Path) -> "Policy":
        weights, meta_path = _paths(path)
        for file in (weights, meta_path):
            if not file.exists():
                raise InvalidValue(f"no policy file {file}: give the path of a saved policy (NAME, NAME.pt or NAME.json)")
        meta = json.loads(meta_path.read_text())
        tensors = torch.load(weights, weights_only=True)
        layout = meta["layout"]
        actor = Actor(layout["observation"] + layout["desired_goal"], layout["action"], meta["hidden"], meta["layers"])
        actor.load_state_dict({k[len("actor."):]: v for k, v in tensors.items() if k.startswith("actor.")})
        normalizers = {k: tensors[k].numpy() for k in ("obs_mean", "obs_std", "goal_mean", "goal_std")}
        return cls(actor, normalizers, meta)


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
