"""The SAC family with HER: a squashed-Gaussian actor whose entropy temperature tunes itself (Haarnoja
et al. 2018), trained on the same replay of whole episodes as agent.her's DDPG, with one of two critics:

- TQC, Truncated Quantile Critics (Kuznetsov et al. 2020): `critics` networks each giving `quantiles`
  values of the return's distribution; the target drops the `drop_quantiles` highest atoms of each
  network from the pooled set, which curbs the overestimation of a max over noisy values. Its
  update is compiled (agent.arrays.tqc_step), as DDPG's is.
- CrossQ (Bhatt et al. 2024): no target networks; the critics normalise their layers with batch
  renormalisation, and the current and next state-actions pass through them as one batch, so both
  are normalised with the same statistics. In torch, its critics one ensemble (their weights
  stacked, each layer one batched product).

What a policy saves is the actor's mean (agent.her.Actor: its tanh is the deterministic action), so a
policy file reads the same whichever learner made it; exploring episodes sample from the whole actor
(Policy.sample).
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import torch
from torch import nn

from agent.arrays import Adam, Layers, tqc_step
from agent.config import LOG_STD_RANGE, HerConfig
from agent.her import Actor, Normalizer, UpdateStats, mlp
from models.errors import InvalidValue

HUBER_KAPPA = 1.0  # TQC's quantile Huber loss: quadratic within this of the target
RENORM_MOMENTUM = 0.01  # batch renormalisation's running statistics (CrossQ's)
RENORM_LIMITS = (3.0, 5.0)  # its r_max and d_max
RENORM_WARMUP = 10_000  # updates of plain batch normalisation before r and d are used
CROSSQ_BETAS = (0.5, 0.999)  # CrossQ trains with a short first moment


def sac_learner(dims: dict[str, int], config: HerConfig) -> "TQC | CrossQ":
    """The SAC-family learner config.algorithm names."""
    return TQC(dims, config) if config.algorithm == "tqc" else CrossQ(dims, config)


class EnsembleLinear(nn.Module):
    """`members` linear layers applied at once to their own rows: input (members, rows, inputs)."""

    def __init__(self, members: int, inputs: int, outputs: int):
        super().__init__()
        bound = 1.0 / math.sqrt(inputs)  # nn.Linear's initialisation
        self.weight = nn.Parameter(torch.empty(members, inputs, outputs).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(members, 1, outputs).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class BatchRenorm(nn.Module):
    """Batch renormalisation (Ioffe 2017) over the rows of each member: in training the batch's own
    statistics, corrected toward the running ones by r and d (clipped to RENORM_LIMITS) once
    RENORM_WARMUP updates have gathered them; in evaluation the running statistics alone."""

    def __init__(self, members: int, features: int, eps: float = 1e-3):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(members, 1, features))
        self.bias = nn.Parameter(torch.zeros(members, 1, features))
        self.register_buffer("running_mean", torch.zeros(members, 1, features))
        self.register_buffer("running_var", torch.ones(members, 1, features))
        self.register_buffer("steps", torch.zeros((), dtype=torch.long))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        running_std = torch.sqrt(self.running_var + self.eps)
        if not self.training:
            return (x - self.running_mean) / running_std * self.weight + self.bias
        mean = x.mean(dim=1, keepdim=True)
        var = (x - mean).square().mean(dim=1, keepdim=True)
        std = torch.sqrt(var + self.eps)
        normalised = (x - mean) / std
        if self.steps >= RENORM_WARMUP:
            r_max, d_max = RENORM_LIMITS
            r = (std.detach() / running_std).clamp(1.0 / r_max, r_max)
            d = ((mean.detach() - self.running_mean) / running_std).clamp(-d_max, d_max)
            normalised = normalised * r + d
        with torch.no_grad():
            self.running_mean.lerp_(mean, RENORM_MOMENTUM)
            self.running_var.lerp_(var, RENORM_MOMENTUM)
            self.steps += 1
        return normalised * self.weight + self.bias


class Critics(nn.Module):
    """`members` critics of (input, action), each giving `outputs` values: (members, rows, outputs)."""

    def __init__(self, members: int, inputs: int, outputs: int, hidden: int, layers: int, renorm: bool):
        super().__init__()
        self.members = members
        modules: list[nn.Module] = []
        width = inputs
        for _ in range(layers):
            modules.append(EnsembleLinear(members, width, hidden))
            if renorm:
                modules.append(BatchRenorm(members, hidden))
            modules.append(nn.ReLU())
            width = hidden
        modules.append(EnsembleLinear(members, width, outputs))
        self.net = nn.Sequential(*modules)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x.expand(self.members, *x.shape))


def squashed_sample(outputs: torch.Tensor, noise: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """An action drawn through tanh from the actor's outputs (each action's mean, then its log std)
    with the standard normal `noise`, and its log-probability."""
    actions = noise.shape[1]
    mean, log_std = outputs[:, :actions], outputs[:, actions:].clamp(*LOG_STD_RANGE)
    raw = mean + noise * log_std.exp()
    # log N(raw) - log |d tanh / d raw|, the latter as 2 (log 2 - raw - softplus(-2 raw)) for stability
    log_prob = (-0.5 * noise ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(dim=1)
    log_prob = log_prob - (2.0 * (math.log(2.0) - raw - nn.functional.softplus(-2.0 * raw))).sum(dim=1)
    return torch.tanh(raw), log_prob


class _GaussianActor:
    """What both learners share: the actor (outputs: each action's mean, then its log std), the
    normalisers, the entropy temperature's target, and the interface training uses (act, arrays,
    `actor`: the policy's network)."""

    def __init__(self, dims: dict[str, int], config: HerConfig):
        if config.demo_episodes and config.bc_weight:
            raise InvalidValue(f"bc_weight is DDPG's imitation of demonstrations; {config.algorithm} learns from "
                               f"them as a share of each batch alone: set bc_weight = 0")
        self.config = config
        torch.manual_seed(config.seed)
        self.actions = dims["action"]
        self.input_size = dims["observation"] + dims["goal"]
        self.critic_width = config.critic_hidden or config.hidden
        self.target_entropy = -float(self.actions)
        self.policy_net = mlp(self.input_size, 2 * self.actions, config.hidden, config.layers)
        self.generator = torch.Generator().manual_seed(config.seed)  # the actor's samples in updates
        self.updates = 0
        norm = (config.clip_obs, config.clip_range, config.std_floor)
        self.obs_norm = Normalizer(dims["observation"], *norm)
        self.goal_norm = Normalizer(dims["goal"], *norm)

    @property
    def actor(self) -> Actor:
        """The policy: the actor's layers with the mean's rows of its last (tanh of it: the deterministic action)."""
        actor = Actor(self.input_size, self.actions, self.config.hidden, self.config.layers)
        theirs = [m for m in actor.net if isinstance(m, nn.Linear)]
        with torch.no_grad():
            for mine, copy_to in zip(self._linears(), theirs):
                rows = slice(0, copy_to.out_features)
                copy_to.weight.copy_(mine.weight[rows])
                copy_to.bias.copy_(mine.bias[rows])
        return actor

    def sampling_weights(self) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]]:
        """The whole actor's weights and biases (its outputs: mean and log std), as a Policy samples with them."""
        linears = self._linears()
        return (tuple(m.weight.detach().numpy().astype(np.float64) for m in linears),
                tuple(m.bias.detach().numpy().astype(np.float64) for m in linears))

    def _linears(self) -> list[nn.Linear]:
        return [m for m in self.policy_net if isinstance(m, nn.Linear)]

    def inputs(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return np.concatenate([self.obs_norm(obs), self.goal_norm(goal)], axis=-1).astype(np.float32)

    @torch.no_grad()
    def act(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        outputs = self.policy_net(torch.from_numpy(self.inputs(obs, goal)))
        return torch.tanh(outputs[:, :self.actions]).numpy()

    def arrays(self, batch: dict) -> dict[str, np.ndarray]:
        """A sampled batch as `step` takes it (as DDPG.arrays)."""
        return {"x": self.inputs(batch["obs"], batch["goal"]), "x_next": self.inputs(batch["next_obs"], batch["goal"]),
                "action": np.asarray(batch["action"], dtype=np.float32),
                "return": np.asarray(batch["return"], dtype=np.float32).reshape(-1, 1),
                "discount": np.asarray(batch["discount"], dtype=np.float32).reshape(-1, 1)}

    def _noise(self, *shape: int) -> torch.Tensor:
        """Standard normal draws for the actor's samples in updates, of `shape` by action."""
        return torch.randn((*shape, self.actions), generator=self.generator)

    def _actor_due(self) -> bool:
        """Count an update; whether the actor and the temperature take one too (every policy_delay)."""
        self.updates += 1
        return self.updates % self.config.policy_delay == 0

    def _common_state(self) -> dict:
        """What `_load_common` reads back, but the networks."""
        sums = {f"{norm}.{k}": torch.as_tensor(v) for norm in ("obs_norm", "goal_norm")
                for k, v in getattr(self, norm).sums().items()}
        return {"algorithm": self.config.algorithm, "updates": torch.tensor(self.updates),
                "generator": self.generator.get_state(), "normalizers": sums}

    def _load_common(self, state: dict, nets: dict[str, nn.Module]) -> None:
        """The networks `nets` (checked to be the shapes asked for), the update count, the normalisers."""
        if state.get("algorithm") != self.config.algorithm:
            raise InvalidValue(f"this training state is {state.get('algorithm', 'ddpg')}'s, not "
                               f"{self.config.algorithm}'s: resume with the algorithm it was trained with, or train "
                               f"anew into another --out")
        for name, net in nets.items():
            theirs = {k: tuple(v.shape) for k, v in state[name].items()}
            ours = {k: tuple(v.shape) for k, v in net.state_dict().items()}
            if theirs != ours:
                raise InvalidValue(f"this training state's {name} is another network than the one asked for: "
                                   f"resume with the sizes it was trained with, or train anew into another --out")
        for name, net in nets.items():
            net.load_state_dict(state[name])
        self.updates = int(state["updates"])
        self.generator.set_state(state["generator"])
        for norm in ("obs_norm", "goal_norm"):
            getattr(self, norm).load_sums({k: state["normalizers"][f"{norm}.{k}"].numpy()
                                           for k in ("total", "total_sq", "count")})


class TQC(_GaussianActor):
    """TQC on the compiled arithmetic: plain MLP critics, each with its target, trained as DDPG's
    networks are (agent.arrays: Layers, Adam), the temperature by the same Adam on one number."""

    def __init__(self, dims: dict[str, int], config: HerConfig):
        super().__init__(dims, config)
        inputs = self.input_size + self.actions
        make = lambda: mlp(inputs, config.quantiles, self.critic_width, config.layers)  # noqa: E731
        self.critic_nets = [make() for _ in range(config.critics)]
        self.target_nets = [make() for _ in range(config.critics)]
        for target, critic in zip(self.target_nets, self.critic_nets):
            target.load_state_dict(critic.state_dict())
        self.actor_layers = Layers(self.policy_net)
        self.critic_layers = [Layers(net) for net in self.critic_nets]
        self.target_layers = [Layers(net) for net in self.target_nets]
        self.log_alpha = SimpleNamespace(values=np.zeros(1, dtype=np.float32), grads=np.zeros(1, dtype=np.float32))
        self.adam = {"actor": Adam(self.actor_layers, config.lr_actor), "alpha": Adam(self.log_alpha, config.lr_actor),
                     "critics": [Adam(layers, config.lr_critic) for layers in self.critic_layers]}
        self.kept_atoms = config.critics * (config.quantiles - config.drop_quantiles)  # the target keeps the lowest

    @property
    def alpha(self) -> float:
        return float(np.exp(self.log_alpha.values[0]))

    def step(self, batch: dict[str, np.ndarray], demos: int = 0) -> UpdateStats:
        """One update of the critics on the batch (its demonstrations are rows like any other), and
        every `policy_delay` updates one of the actor and the temperature."""
        update_actor = self._actor_due()
        noise = self._noise(2, len(batch["x"])).numpy()  # the next actions', the actor's
        critic_loss, actor_loss, mean_q, log_prob = tqc_step(
            self.actor_layers, self.critic_layers, self.target_layers, (self.adam["actor"], self.adam["critics"]),
            batch, noise, self.alpha, self.kept_atoms, HUBER_KAPPA, update_actor)
        if update_actor:  # the temperature's loss -log_alpha (log_prob + target entropy), its gradient
            self.log_alpha.grads[0] = -(log_prob + self.target_entropy)
            self.adam["alpha"].step()
        return UpdateStats(critic_loss, actor_loss, mean_q, 0.0)

    def update_targets(self) -> None:
        for target, critic in zip(self.target_layers, self.critic_layers):
            target.follow(critic, self.config.polyak)

    def _nets(self) -> dict[str, nn.Module]:
        nets = {"policy_net": self.policy_net}
        nets.update({f"critic{i}": net for i, net in enumerate(self.critic_nets)})
        nets.update({f"critic{i}_target": net for i, net in enumerate(self.target_nets)})
        return nets

    def training_state(self) -> dict:
        """Everything a resumed run needs: the networks, the temperature, the optimisers, the normalizers' sums."""
        adams = {"actor": self.adam["actor"].state(), "alpha": self.adam["alpha"].state(),
                 **{f"critic{i}": adam.state() for i, adam in enumerate(self.adam["critics"])}}
        return {**{name: net.state_dict() for name, net in self._nets().items()},
                "log_alpha": torch.from_numpy(self.log_alpha.values.copy()), "adam": adams, **self._common_state()}

    def load_training_state(self, state: dict) -> None:
        self._load_common(state, self._nets())  # into the modules, whose parameters the Layers' arrays are
        self.log_alpha.values[:] = state["log_alpha"].numpy()
        self.adam["actor"].load(state["adam"]["actor"])
        self.adam["alpha"].load(state["adam"]["alpha"])
        for i, adam in enumerate(self.adam["critics"]):
            adam.load(state["adam"][f"critic{i}"])


class CrossQ(_GaussianActor):
    """CrossQ in torch: an ensemble of batch-renormalised critics, no targets."""

    def __init__(self, dims: dict[str, int], config: HerConfig):
        super().__init__(dims, config)
        self.critics = Critics(config.critics, self.input_size + self.actions, 1, self.critic_width, config.layers,
                               renorm=True)
        self.log_alpha = torch.zeros(1, requires_grad=True)
        adam = lambda parameters, lr: torch.optim.Adam(parameters, lr, betas=CROSSQ_BETAS, fused=True)  # noqa: E731
        self.optimisers = {"actor": adam(self.policy_net.parameters(), config.lr_actor),
                           "critic": adam(self.critics.parameters(), config.lr_critic),
                           "alpha": adam([self.log_alpha], config.lr_actor)}

    def step(self, batch: dict[str, np.ndarray], demos: int = 0) -> UpdateStats:
        """As TQC.step."""
        x, x_next, action = (torch.from_numpy(batch[key]) for key in ("x", "x_next", "action"))
        returns, discount = torch.from_numpy(batch["return"]), torch.from_numpy(batch["discount"])
        alpha = self.log_alpha.detach().exp()
        with torch.no_grad():
            next_action, next_log_prob = squashed_sample(self.policy_net(x_next), self._noise(len(x)))
        both = torch.cat([torch.cat([x, action], dim=1), torch.cat([x_next, next_action], dim=1)])
        values = self.critics(both)[..., 0]  # (members, 2 rows): both halves normalised together
        q, next_q = values[:, :len(x)], values[:, len(x):].detach()
        target = returns[:, 0] + discount[:, 0] * (next_q.min(dim=0).values - alpha * next_log_prob)
        critic_loss = ((q - target) ** 2).mean(dim=1).sum()
        self._descend("critic", critic_loss)
        actor_loss = float("nan")
        if self._actor_due():
            actor_loss = self._actor_step(x, alpha)
        return UpdateStats(float(critic_loss.detach()), actor_loss, float(q.detach().mean()), 0.0)

    def _actor_step(self, x, alpha) -> float:
        action, log_prob = squashed_sample(self.policy_net(x), self._noise(len(x)))
        self.critics.eval()  # the actor's actions rated with the running statistics
        rated = self.critics(torch.cat([x, action], dim=1)).min(dim=0).values[:, 0]
        self.critics.train()
        actor_loss = (alpha * log_prob - rated).mean()
        self._descend("actor", actor_loss)
        self.critics.zero_grad(set_to_none=True)  # the actor's loss reached the critics' weights: not theirs to keep
        self._descend("alpha", -(self.log_alpha * (log_prob.detach() + self.target_entropy)).mean())
        return float(actor_loss.detach())

    def _descend(self, name: str, loss: torch.Tensor) -> None:
        optimiser = self.optimisers[name]
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()

    def update_targets(self) -> None:
        """CrossQ has no target networks."""

    def training_state(self) -> dict:
        return {"policy_net": self.policy_net.state_dict(), "critics": self.critics.state_dict(),
                "log_alpha": self.log_alpha.detach().clone(),
                "optimisers": {name: o.state_dict() for name, o in self.optimisers.items()}, **self._common_state()}

    def load_training_state(self, state: dict) -> None:
        self._load_common(state, {"policy_net": self.policy_net, "critics": self.critics})
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        for name, optimiser in self.optimisers.items():
            optimiser.load_state_dict(state["optimisers"][name])

