"""DDPG + HER (Hindsight Experience Replay): the normaliser, the networks, the replay of whole
episodes with hindsight relabelling, and the agent that updates them. The update's arithmetic is
compiled in agent.arrays; the torch modules hold the weights it works on, and are what a policy saves.

Works on any gymnasium goal environment with dict observations ("observation", "achieved_goal",
"desired_goal") and a vectorised `compute_reward(achieved_goal, desired_goal, info)`. The defaults
are the thesis's Table 3.3 (shared/FACTS.md §8). Scalar numbers in the step infos are stored with
the transitions and handed back to `compute_reward` as arrays (LeverPull's dense reward needs
"ee_lever_distance"); environments that ignore info are unaffected.
"""

from __future__ import annotations

import os
from typing import NamedTuple

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from agent.arrays import Adam, Layers, ddpg_step
from agent.config import HerConfig
from models.errors import InvalidValue

NETWORKS = ("actor", "critic", "actor_target", "critic_target")
BUFFER_SHARE = 0.5  # of the machine's memory, at most, for the replay buffer


class UpdateStats(NamedTuple):
    """What one update reports."""

    critic_loss: float
    actor_loss: float
    mean_q: float
    demo_kept: float  # share of the batch's demonstration actions the Q-filter kept (0 without demonstrations)


class Normalizer:
    """Running mean and standard deviation; clip, centre, scale, clip again."""

    def __init__(self, size: int, clip_obs: float, clip_range: float, std_floor: float):
        self.clip_obs, self.clip_range, self.std_floor = clip_obs, clip_range, std_floor
        self.total = np.zeros(size)
        self.total_sq = np.zeros(size)
        self.count = 0
        self.mean = np.zeros(size)
        self.std = np.ones(size)

    def update(self, values: np.ndarray) -> None:
        values = np.clip(values.reshape(-1, self.mean.size), -self.clip_obs, self.clip_obs)
        self.total += values.sum(axis=0)
        self.total_sq += (values ** 2).sum(axis=0)
        self.count += len(values)
        self.mean = self.total / self.count
        self.std = np.sqrt(np.maximum(self.std_floor ** 2, self.total_sq / self.count - self.mean ** 2))

    def __call__(self, values: np.ndarray) -> np.ndarray:
        values = np.clip(values, -self.clip_obs, self.clip_obs, dtype=np.float64)  # a new array, worked on in place
        values -= self.mean
        values /= self.std
        return np.clip(values, -self.clip_range, self.clip_range, out=values)

    def state(self) -> dict[str, np.ndarray]:
        return {"mean": self.mean, "std": self.std}

    def sums(self) -> dict[str, np.ndarray]:
        """What a resumed run needs to keep counting from where this one stopped."""
        return {"total": self.total, "total_sq": self.total_sq, "count": np.array(self.count)}

    def load_sums(self, sums: dict[str, np.ndarray]) -> None:
        self.total, self.total_sq, self.count = np.array(sums["total"]), np.array(sums["total_sq"]), int(sums["count"])
        self.mean = self.total / max(self.count, 1)
        self.std = np.sqrt(np.maximum(self.std_floor ** 2, self.total_sq / max(self.count, 1) - self.mean ** 2))


def _shape(shapes: dict[str, tuple]) -> str:
    """A network's layers as `layers` x `hidden`, read from its weights' shapes."""
    weights = [shape for key, shape in shapes.items() if key.endswith("weight")]
    return f"{len(weights) - 1} hidden layers of {weights[0][0]}" if weights else "no layers"


class MLP(nn.Sequential):
    """Linear layers with ReLUs between, run as plain function calls: for nets this small each
    layer's module call costs about as much as its arithmetic."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self:
            x = F.linear(x, layer.weight, layer.bias) if isinstance(layer, nn.Linear) else torch.relu(x)
        return x


def mlp(inputs: int, outputs: int, hidden: int, layers: int) -> MLP:
    modules: list[nn.Module] = []
    width = inputs
    for _ in range(layers):
        modules += [nn.Linear(width, hidden), nn.ReLU()]
        width = hidden
    modules.append(nn.Linear(width, outputs))
    return MLP(*modules)


class Actor(nn.Module):
    def __init__(self, inputs: int, actions: int, hidden: int, layers: int):
        super().__init__()
        self.net = mlp(inputs, actions, hidden, layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(x))


class Critic(nn.Module):
    def __init__(self, inputs: int, actions: int, hidden: int, layers: int):
        super().__init__()
        self.net = mlp(inputs + actions, 1, hidden, layers)

    def forward(self, x: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([x, action], dim=-1))


class EpisodeBuffer:
    """Whole episodes; sampling relabels goals with achieved goals from later in the same episode."""

    def __init__(self, capacity: int, horizon: int, dims: dict[str, int], info_keys: list[str]):
        self.check_memory(capacity, horizon, dims, len(info_keys))
        self.capacity, self.horizon, self.size, self.next = capacity, horizon, 0, 0
        self.obs = np.zeros((capacity, horizon + 1, dims["observation"]))
        self.achieved = np.zeros((capacity, horizon + 1, dims["goal"]))
        self.goal = np.zeros((capacity, horizon, dims["goal"]))
        self.action = np.zeros((capacity, horizon, dims["action"]))
        self.info = {key: np.zeros((capacity, horizon)) for key in info_keys}

    @staticmethod
    def check_memory(capacity: int, horizon: int, dims: dict[str, int], infos: int) -> None:
        """Refuse a buffer that would take more than BUFFER_SHARE of this machine's memory, before any is taken."""
        floats = capacity * ((horizon + 1) * (dims["observation"] + dims["goal"]) +
                             horizon * (dims["goal"] + dims["action"] + infos))
        needed, memory = floats * 8, os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
        if needed > BUFFER_SHARE * memory:
            raise InvalidValue(f"a replay buffer of {capacity:,} episodes of {horizon} steps would take "
                               f"{needed / 2 ** 30:,.1f} GiB, more than {BUFFER_SHARE:.0%} of this machine's "
                               f"{memory / 2 ** 30:.0f} GiB; lower buffer_episodes")

    def store(self, episode: dict) -> None:
        """episode: arrays obs (E, T+1, .), achieved (E, T+1, .), goal (E, T, .), action (E, T, .), info {k: (E, T)}."""
        for e in range(len(episode["obs"])):
            i = self.next
            self.obs[i], self.achieved[i] = episode["obs"][e], episode["achieved"][e]
            self.goal[i], self.action[i] = episode["goal"][e], episode["action"][e]
            for key in self.info:
                self.info[key][i] = episode["info"][key][e]
            self.next = (self.next + 1) % self.capacity
            self.size = min(self.size + 1, self.capacity)

    def save(self, path) -> None:
        arrays = {"obs": self.obs[:self.size], "achieved": self.achieved[:self.size], "goal": self.goal[:self.size],
                  "action": self.action[:self.size], "next": np.array(self.next)}
        arrays.update({f"info_{k}": v[:self.size] for k, v in self.info.items()})
        np.savez(path, **arrays)

    @classmethod
    def load(cls, path, capacity: int, dims: dict[str, int]) -> "EpisodeBuffer":
        with np.load(path) as saved:
            info_keys = [k[len("info_"):] for k in saved.files if k.startswith("info_")]
            size = len(saved["obs"])
            if size > capacity:
                raise InvalidValue(f"the saved replay buffer holds {size:,} episodes, more than buffer_episodes "
                                   f"{capacity:,}: resume with the buffer size it was trained with")
            buffer = cls(capacity, saved["action"].shape[1], dims, info_keys)
            buffer.obs[:size], buffer.achieved[:size] = saved["obs"], saved["achieved"]
            buffer.goal[:size], buffer.action[:size] = saved["goal"], saved["action"]
            for key in info_keys:
                buffer.info[key][:size] = saved[f"info_{key}"]
            buffer.size, buffer.next = size, int(saved["next"])
        return buffer

    def sample(self, count: int, replay_k: int, compute_reward, rng: np.random.Generator, steps: int = 1,
               gamma: float = 1.0) -> dict:
        """`count` transitions, their goals relabelled; each with the first reward ("reward") and, for
        `steps`-step targets, the discounted sum of the rewards of up to `steps` transitions from there
        ("return"), the observation it bootstraps from ("next_obs") and the discount that takes
        (gamma ** steps taken: fewer at the episode's end, where the time limit, not the task, stops it)."""
        episode = rng.integers(0, self.size, count)
        t = rng.integers(0, self.horizon, count)
        goal = self.goal[episode, t].copy()
        relabel = rng.random(count) < 1.0 - 1.0 / (1.0 + replay_k)
        future = t + 1 + (rng.random(count) * (self.horizon - t)).astype(int)  # in (t, T]
        goal[relabel] = self.achieved[episode[relabel], future[relabel]]
        taken = np.minimum(steps, self.horizon - t)
        ahead = np.arange(steps)
        at = np.minimum(t[:, None] + ahead, self.horizon - 1)  # (count, steps); past the end masked below
        rows = episode[:, None]
        info = {key: values[rows, at].reshape(-1) for key, values in self.info.items()}
        rewards = np.asarray(compute_reward(self.achieved[rows, at + 1].reshape(count * steps, -1),
                                            np.repeat(goal, steps, axis=0), info), dtype=float).reshape(count, steps)
        discounted = np.where(ahead < taken[:, None], rewards * gamma ** ahead, 0.0).sum(axis=1)
        return {"obs": self.obs[episode, t], "next_obs": self.obs[episode, t + taken], "goal": goal,
                "action": self.action[episode, t], "reward": rewards[:, 0], "return": discounted,
                "discount": gamma ** taken}


def _column(values) -> np.ndarray:
    """A batch's per-transition numbers as a float32 column, as the critic gives its values."""
    return np.asarray(values, dtype=np.float32).reshape(-1, 1)


class NormalisedInputs:
    """What a learner's networks see: the observation and the goal, each through its running
    normaliser; a sampled batch made into a step's arrays; the normalisers' sums a resumed run needs.
    The learners (DDPG, agent.tqc.TQC) share it."""

    def __init__(self, dims: dict[str, int], config: HerConfig):
        norm = (config.clip_obs, config.clip_range, config.std_floor)
        self.obs_norm = Normalizer(dims["observation"], *norm)
        self.goal_norm = Normalizer(dims["goal"], *norm)

    def inputs(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return np.concatenate([self.obs_norm(obs), self.goal_norm(goal)], axis=-1).astype(np.float32)

    def arrays(self, batch: dict) -> dict[str, np.ndarray]:
        """A sampled batch as `step` takes it: the inputs normalised, all float32. The normalisers
        stand still through a cycle's updates, so a cycle's batches can be made in one go."""
        return {"x": self.inputs(batch["obs"], batch["goal"]), "x_next": self.inputs(batch["next_obs"], batch["goal"]),
                "action": np.asarray(batch["action"], dtype=np.float32),
                "return": _column(batch["return"]), "discount": _column(batch["discount"])}

    def normalizer_sums(self) -> dict[str, torch.Tensor]:
        return {f"{norm}.{k}": torch.as_tensor(v) for norm in ("obs_norm", "goal_norm")
                for k, v in getattr(self, norm).sums().items()}

    def load_normalizer_sums(self, sums: dict[str, torch.Tensor]) -> None:
        for norm in ("obs_norm", "goal_norm"):
            getattr(self, norm).load_sums({k: sums[f"{norm}.{k}"].numpy() for k in ("total", "total_sq", "count")})


def load_networks(nets: dict[str, nn.Module], state: dict) -> None:
    """A training state's weights into these networks, each first checked to be the shape it was
    trained with (into the modules in place: the Layers' arrays that are their parameters follow)."""
    for name, net in nets.items():
        theirs = {k: tuple(v.shape) for k, v in state[name].items()}
        ours = {k: tuple(v.shape) for k, v in net.state_dict().items()}
        if theirs != ours:
            raise InvalidValue(f"this training state's {name} is another network ({_shape(theirs)}) than the "
                               f"one asked for ({_shape(ours)}): resume with the sizes it was trained with, "
                               f"or train anew into another --out")
    for name, net in nets.items():
        net.load_state_dict(state[name])


class DDPG(NormalisedInputs):
    """DDPG's networks as torch modules (what a policy is made of), trained by compiled arithmetic
    on their weights (agent.arrays)."""

    def __init__(self, dims: dict[str, int], config: HerConfig):
        super().__init__(dims, config)
        self.config = config
        torch.manual_seed(config.seed)
        inputs = dims["observation"] + dims["goal"]
        make = lambda kind: kind(inputs, dims["action"], config.hidden, config.layers)  # noqa: E731
        self.actor, self.critic = make(Actor), make(Critic)
        self.actor_target, self.critic_target = make(Actor), make(Critic)
        self.actor_target.load_state_dict(self.actor.state_dict())
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.layers = {name: Layers(getattr(self, name).net) for name in NETWORKS}
        self.adam = {"actor": Adam(self.layers["actor"], config.lr_actor),
                     "critic": Adam(self.layers["critic"], config.lr_critic)}

    @torch.no_grad()
    def act(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return self.actor(torch.from_numpy(self.inputs(obs, goal))).numpy()

    def update(self, batch: dict, demo: dict | None = None) -> UpdateStats:
        """One gradient step of critic and actor on the sampled `batch` (and the demonstration batch
        `demo`, if any)."""
        if demo is not None:
            batch = {key: np.concatenate([batch[key], demo[key]]) for key in batch}
        return self.step(self.arrays(batch), 0 if demo is None else len(demo["obs"]))

    def step(self, batch: dict[str, np.ndarray], demos: int = 0) -> UpdateStats:
        """`update` on a batch already made into arrays, its last `demos` rows demonstrations. Both
        losses see the networks as they stand; then both take their Adam step (agent.arrays)."""
        cfg, nets = self.config, self.layers
        return UpdateStats(*ddpg_step(nets["actor"], nets["critic"], nets["actor_target"], nets["critic_target"],
                                      (self.adam["actor"], self.adam["critic"]), batch, demos, cfg.clip_return,
                                      cfg.action_l2, cfg.bc_weight))

    def training_state(self) -> dict:
        """Everything a resumed run needs: the four networks, the optimisers, the normalizers' sums."""
        nets = {name: getattr(self, name).state_dict() for name in NETWORKS}
        return {**nets, "adam": {name: adam.state() for name, adam in self.adam.items()},
                "normalizers": self.normalizer_sums()}

    def load_training_state(self, state: dict) -> None:
        if "algorithm" in state:
            raise InvalidValue(f"this training state is {state['algorithm']}'s, not ddpg's: resume with the algorithm "
                               f"it was trained with, or train anew into another --out")
        if "adam" not in state:
            raise InvalidValue("this training state holds torch's optimisers (saved by an older mimir) and cannot "
                               "be resumed: train anew into another --out")
        load_networks({name: getattr(self, name) for name in NETWORKS}, state)
        for name, adam in self.adam.items():
            adam.load(state["adam"][name])
        self.load_normalizer_sums(state["normalizers"])

    def update_targets(self) -> None:
        for name in ("actor", "critic"):
            self.layers[f"{name}_target"].follow(self.layers[name], self.config.polyak)
