"""DDPG + HER's settings: the one home of their numbers (the command line is made from them)."""

from __future__ import annotations

from dataclasses import dataclass

from models.errors import InvalidValue, check_fields

MAX_HIDDEN, MAX_LAYERS = 4096, 16  # a network wider or deeper than this is a typo, not a setting
MAX_COUNTS = {"batch_size": 1 << 16, "buffer_episodes": 1_000_000, "batches": 100_000, "cycles": 100_000,
              "epochs": 1_000_000, "episodes_per_cycle": 10_000, "test_episodes": 100_000, "n_step": 1_000,
              "num_envs": 256, "demo_batch_size": 1 << 16, "demo_episodes": 1_000_000, "hidden": MAX_HIDDEN,
              "layers": MAX_LAYERS, "critics": 64, "quantiles": 1024, "critic_hidden": MAX_HIDDEN,
              "policy_delay": 1_000}


LOG_STD_RANGE = (-5.0, 2.0)  # TQC's Gaussian actor's log standard deviation is clamped to this
ALGORITHMS = ("ddpg", "tqc")  # agent.her.DDPG, agent.tqc.TQC


@dataclass(frozen=True)
class HerConfig:
    # the learner: the thesis's DDPG, or the SAC family's TQC (agent.tqc), each with HER
    algorithm: str = "ddpg"
    epochs: int = 50
    cycles: int = 50
    episodes_per_cycle: int = 2  # "rollouts per mpi": one episode on each rollout worker when num_envs = 2
    batches: int = 40
    batch_size: int = 128
    buffer_episodes: int = 1_000_000 // 400  # 1e6 transitions of 400-step episodes
    gamma: float = 0.98
    polyak: float = 0.95
    # the target networks' polyak updates a cycle, spread evenly over its batches (the thesis: 1,
    # after the last; with more batches a cycle than its 40, more keep the targets as close behind)
    target_updates: int = 1
    lr_actor: float = 1e-3
    lr_critic: float = 1e-3
    hidden: int = 256
    layers: int = 3
    clip_obs: float = 200.0
    clip_range: float = 5.0
    std_floor: float = 0.01
    clip_return: float = 50.0
    action_l2: float = 1.0
    random_eps: float = 0.18
    noise_eps: float = 0.2  # divided by the epoch number (thesis eq. 3.1)
    replay_k: int = 4  # "future" relabelling: k / (k + 1) of the goals are replaced
    # the critic's target sums this many rewards before it bootstraps (n-step returns, not in the
    # thesis; 1 is its one-step target)
    n_step: int = 1
    test_episodes: int = 30
    num_envs: int = 2  # rollout worker processes, an env each (agent.episodes); 1: the env in the learner's process
    # the workers run the next cycle's episodes while the learner updates on this cycle's, with the
    # policy from before those updates (one cycle stale; not in the thesis)
    overlap_rollouts: bool = False
    seed: int = 0
    # the policy tested each epoch and saved: the actor's mean weights over the ends of the last this
    # many epochs (stochastic weight averaging, as `mimir average` after a run; not in the thesis);
    # 0: the actor as it stands
    average_epochs: int = 0
    # demonstrations (Nair et al. 2018, not in the thesis): episodes of an expert kept in their own
    # buffer; each update adds demo_batch_size of them to the batch, and the actor is pulled toward
    # the expert's action where the critic rates it above the actor's own (the Q-filter)
    demo_episodes: int = 0
    demo_batch_size: int = 128
    bc_weight: float = 8.0
    # TQC's (agent.tqc): its critics, the quantiles each gives and the highest it drops from each in
    # the target, the critics' width (0: hidden), and critic updates per actor update. Its exploring
    # episodes sample from its actor: noise_eps is not added to them (random_eps is)
    critics: int = 2
    quantiles: int = 25
    drop_quantiles: int = 2
    critic_hidden: int = 0
    policy_delay: int = 1

    def __post_init__(self) -> None:
        check_fields(self, "HER setting")
        if self.algorithm not in ALGORITHMS:
            raise InvalidValue(f"HER setting algorithm must be one of {', '.join(ALGORITHMS)}, got {self.algorithm!r}")
        for name in ("epochs", "cycles", "episodes_per_cycle", "batches", "batch_size", "buffer_episodes",
                     "hidden", "layers", "test_episodes", "n_step", "num_envs", "demo_batch_size", "target_updates",
                     "critics", "quantiles", "policy_delay"):
            if getattr(self, name) < 1:
                raise InvalidValue(f"HER setting {name} must be at least 1, got {getattr(self, name)}")
        for name, most in MAX_COUNTS.items():
            if getattr(self, name) > most:
                raise InvalidValue(f"HER setting {name} must be at most {most:,}, got {getattr(self, name):,}")
        for name in ("clip_obs", "clip_range", "std_floor", "clip_return"):
            if not getattr(self, name) > 0:
                raise InvalidValue(f"HER setting {name} must be a number > 0, got {getattr(self, name)}")
        for name in ("lr_actor", "lr_critic", "action_l2", "noise_eps", "replay_k"):  # a rate of 0 holds a network
            if getattr(self, name) < 0:
                raise InvalidValue(f"HER setting {name} must not be negative, got {getattr(self, name)}")
        if not 0 <= self.random_eps <= 1:
            raise InvalidValue(f"HER setting random_eps must be in [0, 1], got {self.random_eps}")
        if self.target_updates > self.batches:
            raise InvalidValue(f"HER setting target_updates ({self.target_updates}) must not exceed batches "
                               f"({self.batches}): the targets move after an update")
        if self.critic_hidden < 0:
            raise InvalidValue(f"HER setting critic_hidden must be a whole number >= 0 (0: hidden), got {self.critic_hidden}")
        if not 0 <= self.drop_quantiles < self.quantiles:
            raise InvalidValue(f"HER setting drop_quantiles must be from 0 to quantiles - 1 ({self.quantiles - 1}), "
                               f"got {self.drop_quantiles}")
        if self.seed < 0:
            raise InvalidValue(f"HER setting seed must be a whole number >= 0, got {self.seed}")
        if self.average_epochs < 0:
            raise InvalidValue(f"HER setting average_epochs must be a whole number >= 0, got {self.average_epochs}")
        if self.demo_episodes < 0 or self.bc_weight < 0:
            raise InvalidValue("demo_episodes and bc_weight must not be negative")
        if not 0 < self.gamma < 1 or not 0 <= self.polyak < 1:
            raise InvalidValue("gamma must be in (0, 1) and polyak in [0, 1)")
        if self.overlap_rollouts and self.num_envs < 2:
            raise InvalidValue("overlap_rollouts needs rollout workers: set num_envs to 2 or more")
        if self.episodes_per_cycle % self.num_envs:
            raise InvalidValue(f"episodes_per_cycle ({self.episodes_per_cycle}) must be a multiple of "
                             f"num_envs ({self.num_envs})")
