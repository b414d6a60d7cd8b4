import os

import mimir  # noqa: F401  # isort: skip - first: it gives numpy's BLAS one thread, read when numpy loads
import numpy as np
import pytest

# the panel's tests run Qt without a screen; the simulator renders headless
os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture
def shipped_recipe():
    """(NAME, *flags) -> the settings `mimir train --config models/policies/NAME` trains with."""
    import argparse
    from pathlib import Path

    from mimir.cli.learn import add_training_options, resolve

    parser = argparse.ArgumentParser()
    add_training_options(parser)
    folder = Path(__file__).resolve().parent.parent / "models" / "policies"
    return lambda name, *flags: resolve(parser.parse_args(["--config", str(folder / name), *flags]))


@pytest.fixture
def untrained_policy(tmp_path):
    """save(name, env_kwargs) -> path of an untrained policy with LeverPull's layout."""
    from agent.her import Actor
    from agent.policy import Policy, observation_layout
    from sim.lever_pull import LeverPullEnv

    env = LeverPullEnv()
    layout = observation_layout(env)
    env.close()
    norms = {"obs_mean": np.zeros(10), "obs_std": np.ones(10), "goal_mean": np.zeros(1), "goal_std": np.ones(1)}

    def save(name: str, env_kwargs: dict):
        meta = {"env_id": "mimir/LeverPull-v0", "env_module": "mimir.envs", "env_kwargs": env_kwargs, "layout": layout,
                "hidden": 8, "layers": 1, "clip_obs": 200.0, "clip_range": 5.0}
        Policy(Actor(11, 4, 8, 1), norms, meta).save(tmp_path / name)
        return tmp_path / name
    return save
