"""DDPG or TQC with HER on any gymnasium goal environment: the normaliser, the networks (torch
modules holding the weights) and replay with hindsight relabelling (her), TQC (tqc),
DDPG's and TQC's updates compiled with numba (arrays), rollout workers (episodes, ray_rollouts),
training (train), demonstrations, evaluation and `Policy`."""

from agent.her import DDPG, EpisodeBuffer, HerConfig, Normalizer
from agent.policy import Policy, wilson_interval

__all__ = ["DDPG", "EpisodeBuffer", "HerConfig", "Normalizer", "Policy", "wilson_interval"]
