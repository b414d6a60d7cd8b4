"""TQC with HER: Truncated Quantile Critics (Kuznetsov et al. 2020), of the SAC family: a squashed
Gaussian actor whose entropy temperature tunes itself (Haarnoja et al. 2018), and `critics` networks
each giving `quantiles` values of the return's distribution; the target drops the `drop_quantiles`
highest atoms of each network from the pooled set, which curbs the overestimation of a max over noisy
values. It trains on the same replay of whole episodes as agent.her's DDPG, its update compiled as
DDPG's is (agent.arrays.tqc_step).

What a policy saves is the actor's mean (agent.her.Actor: its tanh is the deterministic action), so a
policy file reads the same whichever learner made it; exploring episodes sample from the whole actor
(Policy.sample).
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import torch
from torch import nn

from agent.arrays import Adam, Layers, tqc_step
from agent.config import HerConfig
from agent.her import Actor, NormalisedInputs, UpdateStats, load_networks, mlp
from agent.policy import layer_arrays
from models.errors import InvalidValue

HUBER_KAPPA = 1.0  # the quantile Huber loss is quadratic within this of a target atom


class TQC(NormalisedInputs):
    """TQC's networks as torch modules (the actor: each action's mean, then its log std; the critics
    and their targets), trained by compiled arithmetic on their weights (agent.arrays: Layers, Adam),
    the temperature's logarithm by the same Adam on one number. The same interface to training as
    agent.her.DDPG (act, arrays, step, update_targets, the training state, and `actor`: the policy)."""

    def __init__(self, dims: dict[str, int], config: HerConfig):
        if config.demo_episodes and config.bc_weight:
            raise InvalidValue("bc_weight is DDPG's imitation of demonstrations; TQC learns from them as a share "
                               "of each batch alone: set bc_weight = 0")
        super().__init__(dims, config)
        self.config = config
        torch.manual_seed(config.seed)
        self.actions = dims["action"]
        self.input_size = dims["observation"] + dims["goal"]
        self.target_entropy = -float(self.actions)
        self.policy_net = mlp(self.input_size, 2 * self.actions, config.hidden, config.layers)
        make = lambda: mlp(self.input_size + self.actions, config.quantiles,  # noqa: E731
                           config.critic_hidden or config.hidden, config.layers)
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
        self.generator = torch.Generator().manual_seed(config.seed)  # the actor's samples in updates
        self.updates = 0

    @property
    def alpha(self) -> float:
        return float(np.exp(self.log_alpha.values[0]))

    @property
    def actor(self) -> Actor:
        """The policy: the actor's layers with the mean's rows of its last (tanh of it: the deterministic action)."""
        actor = Actor(self.input_size, self.actions, self.config.hidden, self.config.layers)
        theirs = [m for m in actor.net if isinstance(m, nn.Linear)]
        with torch.no_grad():
            for mine, copy_to in zip((m for m in self.policy_net if isinstance(m, nn.Linear)), theirs):
                rows = slice(0, copy_to.out_features)
                copy_to.weight.copy_(mine.weight[rows])
                copy_to.bias.copy_(mine.bias[rows])
        return actor

    def sampling_weights(self) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]]:
        """The whole actor's weights and biases (its outputs: mean and log std), as a Policy samples with them."""
        return layer_arrays(self.policy_net)

    @torch.no_grad()
    def act(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        outputs = self.policy_net(torch.from_numpy(self.inputs(obs, goal)))
        return torch.tanh(outputs[:, :self.actions]).numpy()

    def step(self, batch: dict[str, np.ndarray], demos: int = 0) -> UpdateStats:
        """One update of the critics on the batch (its demonstrations are rows like any other), and
        every `policy_delay` updates one of the actor and the temperature."""
        self.updates += 1
        update_actor = self.updates % self.config.policy_delay == 0
        noise = torch.randn((2, len(batch["x"]), self.actions), generator=self.generator).numpy()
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
        """Everything a resumed run needs: the networks, the temperature, the optimisers, the draws'
        generator, the normalizers' sums."""
        adams = {"actor": self.adam["actor"].state(), "alpha": self.adam["alpha"].state(),
                 **{f"critic{i}": adam.state() for i, adam in enumerate(self.adam["critics"])}}
        return {"algorithm": "tqc", **{name: net.state_dict() for name, net in self._nets().items()},
                "log_alpha": torch.from_numpy(self.log_alpha.values.copy()), "adam": adams,
                "updates": torch.tensor(self.updates), "generator": self.generator.get_state(),
                "normalizers": self.normalizer_sums()}

    def load_training_state(self, state: dict) -> None:
        if state.get("algorithm") != "tqc":
            raise InvalidValue(f"this training state is {state.get('algorithm', 'ddpg')}'s, not tqc's: resume with "
                               f"the algorithm it was trained with, or train anew into another --out")
        load_networks(self._nets(), state)
        self.log_alpha.values[:] = state["log_alpha"].numpy()
        self.adam["actor"].load(state["adam"]["actor"])
        self.adam["alpha"].load(state["adam"]["alpha"])
        for i, adam in enumerate(self.adam["critics"]):
            adam.load(state["adam"][f"critic{i}"])
        self.updates = int(state["updates"])
        self.generator.set_state(state["generator"])
        self.load_normalizer_sums(state["normalizers"])
