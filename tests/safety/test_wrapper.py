"""The gymnasium wrapper that sends every action of a LeverPull env through the agent's filter."""

import numpy as np

from models import LeverSource
from safety.wrapper import SafetyFilterWrapper
from sim.lever_pull import LeverPullEnv


def test_one_filter_follows_each_episode_lever_and_reading():
    env = SafetyFilterWrapper(LeverPullEnv(lever_source="estimated", max_episode_steps=30))
    guard = env.guard
    for x in (0.23, 0.275):
        env.reset(seed=1, options={"lever_base_x": x, "start_on_lever": False})
        assert env.guard is guard and guard.model.lever_base_x == x
        np.testing.assert_allclose(guard.setpoint, env.unwrapped.joint_targets)
    reading = env.unwrapped.lever_reading
    assert reading.source is LeverSource.ESTIMATED and reading.uncertainty > 0
    env.close()


def test_the_env_moves_by_the_filtered_action_not_the_asked_one():
    env = SafetyFilterWrapper(LeverPullEnv(max_episode_steps=40))
    env.reset(seed=2, options={"start_on_lever": False})
    cut = 0
    for _ in range(40):
        before = env.unwrapped.joint_targets
        asked = np.array([0.0, 1.0, 1.0, -1.0], dtype=np.float32)  # down into the floor at full speed
        env.step(asked)
        moved = env.unwrapped.joint_targets - before
        np.testing.assert_allclose(moved[1:], env.applied[1:] * env.unwrapped.config.action_scale, atol=1e-9)
        cut += env.report.intervened
    assert cut > 0 and not env.unwrapped.arm.collisions()
    env.close()
