"""The SAC family with HER: a squashed-Gaussian actor whose entropy temperature tunes itself (Haarnoja
et al. 2018), trained on the same replay of whole episodes as agent.her's DDPG, with one of two critics:

- "tqc": Truncated Quantile Critics (Kuznetsov et al. 2020): `critics` networks each giving `quantiles`
  values of the return's distribution; the target drops the `drop_quantiles` highest atoms of each
  network from the pooled set, which curbs the overestimation of a max over noisy values.
- "crossq": CrossQ (Bhatt et al. 2024): no target networks; the critics normalise their layers
  with batch renormalisation, and the current and next state-actions pass through them as one
  batch, so both are normalised with the same statistics.

The critics of a learner are one ensemble (their weights stacked, each layer one batched product):
for networks this small a layer's call costs about as much as its arithmetic. What a policy saves is
the actor's mean (agent.her.Actor: its tanh is the deterministic action), so a policy file reads the
same whichever learner made it; exploring episodes sample from the whole actor (Policy.sample).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from agent.config import HerConfig
from agent.her import LOG_STD_RANGE, Actor, Normalizer, UpdateStats, mlp
from models.errors import InvalidValue

HUBER_KAPPA = 1.0  # TQC's quantile Huber loss: quadratic within this of the target
RENORM_MOMENTUM = 0.01  # batch renormalisation's running statistics (CrossQ's)
RENORM_LIMITS = (3.0, 5.0)  # its r_max and d_max
RENORM_WARMUP = 10_000  # updates of plain batch normalisation before r and d are used
ADAM_BETA1 = {"tqc": 0.9, "crossq": 0.5}  # CrossQ trains with a short first moment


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


def squashed_sample(outputs: torch.Tensor, actions: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """An action drawn from the actor's outputs (mean, log std) through tanh, and its log-probability."""
    mean, log_std = outputs[:, :actions], outputs[:, actions:].clamp(*LOG_STD_RANGE)
    noise = torch.randn(mean.shape, generator=generator)
    raw = mean + noise * log_std.exp()
    # log N(raw) - log |d tanh / d raw|, the latter as 2 (log 2 - raw - softplus(-2 raw)) for stability
    log_prob = (-0.5 * noise ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(dim=1)
    log_prob = log_prob - (2.0 * (math.log(2.0) - raw - nn.functional.softplus(-2.0 * raw))).sum(dim=1)
    return torch.tanh(raw), log_prob


class SAC:
    """The SAC-family learner (`config.algorithm` "tqc" or "crossq"): the same interface to training
    as agent.her.DDPG (act, arrays, step, update_targets, the training state, and `actor`: the
    policy's network)."""

    def __init__(self, dims: dict[str, int], config: HerConfig):
        if config.demo_episodes and config.bc_weight:
            raise InvalidValue(f"bc_weight is DDPG's imitation of demonstrations; {config.algorithm} learns from "
                               f"them as a share of each batch alone: set bc_weight = 0")
        self.config = config
        torch.manual_seed(config.seed)
        self.generator = torch.Generator().manual_seed(config.seed)  # the actor's samples in updates
        self.actions = dims["action"]
        inputs = dims["observation"] + dims["goal"]
        self.crossq = config.algorithm == "crossq"
        self.critic_width = config.critic_hidden or config.hidden
        members, outputs = (config.critics, 1) if self.crossq else (config.critics, config.quantiles)
        self.policy_net = mlp(inputs, 2 * self.actions, config.hidden, config.layers)
        self.critics = Critics(members, inputs + self.actions, outputs, self.critic_width, config.layers,
                               renorm=self.crossq)
        self.critics_target = None if self.crossq else Critics(members, inputs + self.actions, outputs,
                                                               self.critic_width, config.layers, renorm=False)
        if self.critics_target is not None:
            self.critics_target.load_state_dict(self.critics.state_dict())
            self.critics_target.requires_grad_(False)
        self.log_alpha = torch.zeros(1, requires_grad=True)
        self.target_entropy = -float(self.actions)
        betas = (ADAM_BETA1[config.algorithm], 0.999)
        adam = lambda parameters, lr: torch.optim.Adam(parameters, lr, betas=betas, fused=True)  # noqa: E731
        self.optimisers = {"actor": adam(self.policy_net.parameters(), config.lr_actor),
                           "critic": adam(self.critics.parameters(), config.lr_critic),
                           "alpha": adam([self.log_alpha], config.lr_actor)}
        total = config.critics * config.quantiles
        self.kept_atoms = total - config.critics * config.drop_quantiles  # TQC's target keeps the lowest
        self.taus = ((torch.arange(config.quantiles, dtype=torch.float32) + 0.5) / config.quantiles).view(1, 1, -1, 1)
        self.updates = 0
        norm = (config.clip_obs, config.clip_range, config.std_floor)
        self.obs_norm = Normalizer(dims["observation"], *norm)
        self.goal_norm = Normalizer(dims["goal"], *norm)

    @property
    def actor(self) -> Actor:
        """The policy: the actor's layers with the mean's rows of its last (tanh of it: the deterministic action)."""
        linears = [m for m in self.policy_net if isinstance(m, nn.Linear)]
        actor = Actor(linears[0].in_features, self.actions, self.config.hidden, self.config.layers)
        theirs = [m for m in actor.net if isinstance(m, nn.Linear)]
        with torch.no_grad():
            for mine, copy_to in zip(linears, theirs):
                rows = slice(0, copy_to.out_features)
                copy_to.weight.copy_(mine.weight[rows])
                copy_to.bias.copy_(mine.bias[rows])
        return actor

    def sampling_weights(self) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]]:
        """The whole actor's weights and biases (its outputs: mean and log std), as a Policy samples with them."""
        linears = [m for m in self.policy_net if isinstance(m, nn.Linear)]
        return (tuple(m.weight.detach().numpy().astype(np.float64) for m in linears),
                tuple(m.bias.detach().numpy().astype(np.float64) for m in linears))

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

    def step(self, batch: dict[str, np.ndarray], demos: int = 0) -> UpdateStats:
        """One critic update on the batch (its demonstrations are rows like any other), and every
        `policy_delay` updates one of the actor and the temperature."""
        x, x_next, action = (torch.from_numpy(batch[key]) for key in ("x", "x_next", "action"))
        returns, discount = torch.from_numpy(batch["return"]), torch.from_numpy(batch["discount"])
        alpha = self.log_alpha.detach().exp()
        critic_loss, mean_q = (self._crossq_loss if self.crossq else self._tqc_loss)(x, x_next, action, returns,
                                                                                  discount, alpha)
        self._descend("critic", critic_loss)
        self.updates += 1
        actor_loss = float("nan")
        if self.updates % self.config.policy_delay == 0:
            actor_loss = self._actor_step(x, alpha)
        return UpdateStats(float(critic_loss.detach()), actor_loss, mean_q, 0.0)

    @torch.no_grad()
    def tqc_target(self, x_next, returns, discount, alpha) -> torch.Tensor:
        """TQC's target atoms (rows, kept): the target critics' atoms at the next state and a sampled
        action, pooled, the highest dropped, each a soft return."""
        next_action, next_log_prob = squashed_sample(self.policy_net(x_next), self.actions, self.generator)
        atoms = self.critics_target(torch.cat([x_next, next_action], dim=1))  # (members, rows, quantiles)
        pooled = atoms.permute(1, 0, 2).reshape(len(x_next), -1).sort(dim=1).values[:, :self.kept_atoms]
        return returns + discount * (pooled - alpha * next_log_prob[:, None])

    def _tqc_loss(self, x, x_next, action, returns, discount, alpha):
        target = self.tqc_target(x_next, returns, discount, alpha)
        quantiles = self.critics(torch.cat([x, action], dim=1))  # (members, rows, quantiles)
        error = target[None, :, None, :] - quantiles[..., None]  # (members, rows, quantiles, kept)
        size = error.abs()
        huber = torch.where(size <= HUBER_KAPPA, 0.5 * error ** 2, HUBER_KAPPA * (size - 0.5 * HUBER_KAPPA))
        weight = (self.taus - (error.detach() < 0).float()).abs()
        loss = (weight * huber).mean(dim=(1, 3)).sum()  # each member's mean over rows and targets, summed
        return loss, float(quantiles.detach().mean())

    def _crossq_loss(self, x, x_next, action, returns, discount, alpha):
        with torch.no_grad():
            next_action, next_log_prob = squashed_sample(self.policy_net(x_next), self.actions, self.generator)
        both = torch.cat([torch.cat([x, action], dim=1), torch.cat([x_next, next_action], dim=1)])
        values = self.critics(both)[..., 0]  # (members, 2 rows)
        q, next_q = values[:, :len(x)], values[:, len(x):].detach()
        target = returns[:, 0] + discount[:, 0] * (next_q.min(dim=0).values - alpha * next_log_prob)
        return ((q - target) ** 2).mean(dim=1).sum(), float(q.detach().mean())

    def _actor_step(self, x, alpha) -> float:
        action, log_prob = squashed_sample(self.policy_net(x), self.actions, self.generator)
        self.critics.eval()  # CrossQ rates the actor's actions with the running statistics
        values = self.critics(torch.cat([x, action], dim=1))
        self.critics.train()
        rated = values.min(dim=0).values[:, 0] if self.crossq else values.mean(dim=(0, 2))
        actor_loss = (alpha * log_prob - rated).mean()
        self.critics.zero_grad(set_to_none=True)  # the actor's loss reaches the critics' weights: not theirs to keep
        self._descend("actor", actor_loss)
        alpha_loss = -(self.log_alpha * (log_prob.detach() + self.target_entropy)).mean()
        self._descend("alpha", alpha_loss)
        return float(actor_loss.detach())

    def _descend(self, name: str, loss: torch.Tensor) -> None:
        optimiser = self.optimisers[name]
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()

    def update_targets(self) -> None:
        """TQC's target critics move toward the critics (CrossQ has none)."""
        if self.critics_target is None:
            return
        with torch.no_grad():
            for target, source in zip(self.critics_target.parameters(), self.critics.parameters()):
                target.lerp_(source, 1.0 - self.config.polyak)

    def training_state(self) -> dict:
        """Everything a resumed run needs: the networks, the temperature, the optimisers, the normalizers' sums."""
        nets = {"policy_net": self.policy_net.state_dict(), "critics": self.critics.state_dict()}
        if self.critics_target is not None:
            nets["critics_target"] = self.critics_target.state_dict()
        sums = {f"{norm}.{k}": torch.as_tensor(v) for norm in ("obs_norm", "goal_norm")
                for k, v in getattr(self, norm).sums().items()}
        return {**nets, "log_alpha": self.log_alpha.detach().clone(), "updates": torch.tensor(self.updates),
                "generator": self.generator.get_state(),
                "optimisers": {name: o.state_dict() for name, o in self.optimisers.items()}, "normalizers": sums}

    def load_training_state(self, state: dict) -> None:
        if "policy_net" not in state:
            raise InvalidValue(f"this training state is another learner's, not {self.config.algorithm}'s: resume "
                               f"with the algorithm it was trained with, or train anew into another --out")
        for name in ("policy_net", "critics", "critics_target"):
            net = getattr(self, name)
            if net is None:
                continue
            theirs = {k: tuple(v.shape) for k, v in state[name].items()}
            ours = {k: tuple(v.shape) for k, v in net.state_dict().items()}
            if theirs != ours:
                raise InvalidValue(f"this training state's {name} is another network than the one asked for: "
                                   f"resume with the sizes it was trained with, or train anew into another --out")
            net.load_state_dict(state[name])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.updates = int(state["updates"])
        self.generator.set_state(state["generator"])
        for name, optimiser in self.optimisers.items():
            optimiser.load_state_dict(state["optimisers"][name])
        for norm in ("obs_norm", "goal_norm"):
            getattr(self, norm).load_sums({k: state["normalizers"][f"{norm}.{k}"].numpy()
                                           for k in ("total", "total_sq", "count")})
