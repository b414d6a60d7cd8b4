"""The LeverPull task contract: what every side of it (env, AI control, filter, expert) relies on."""

import numpy as np
import pytest

from models import ArmState, CommandSource, omx, task


def test_the_observation_has_the_named_layout():
    state = ArmState(q=np.array([0.0, 0.1, -0.2, 0.3]), dq=np.zeros(4), gripper=0.01, timestamp=0.0)
    obs = task.observe(state, -0.4, np.array([0.25, 0.0, 0.04]), np.array([0.2, 0.0, 0.1]), 0.3,
                       np.array([0.0, 0.15, -0.2, 0.2]))
    named = dict(zip(task.OBSERVATION_NAMES, obs["observation"]))
    assert len(obs["observation"]) == len(task.OBSERVATION_NAMES)
    assert named["gripper"] == 0.01 and named["joint3"] == -0.2 and named["lever_angle"] == -0.4
    assert named["lever_dx"] == pytest.approx(0.05) and named["lever_dz"] == pytest.approx(-0.06)
    assert named["joint2_lead"] == pytest.approx(0.05) and named["joint4_lead"] == pytest.approx(-0.1)
    assert obs["achieved_goal"][0] == named["lever_angle"] and obs["desired_goal"][0] == 0.3


def test_an_action_and_its_command_map_both_ways_with_joint_one_held():
    command = task.action_to_command(np.array([0.5, 1.0, -0.5, 2.0]), 0.01)
    np.testing.assert_allclose(command.dq, [0.0, task.ACTION_SCALE, -0.5 * task.ACTION_SCALE, task.ACTION_SCALE])
    assert command.source is CommandSource.AGENT and command.duration == task.CONTROL_PERIOD
    np.testing.assert_allclose(task.command_to_action(command, 0.5), [0.5, 1.0, -0.5, 1.0])  # clipped at 1
    assert task.gripper_step() == pytest.approx(0.2 * (omx.GRIPPER_RANGE[1] - omx.GRIPPER_RANGE[0]))


def test_success_and_the_rewards_follow_the_threshold():
    goal = 0.3
    near, far = goal + 0.9 * task.SUCCESS_THRESHOLD, goal + 1.1 * task.SUCCESS_THRESHOLD
    assert task.is_success(near, goal) and not task.is_success(far, goal)
    np.testing.assert_array_equal(task.is_success(np.array([near, far]), goal), [True, False])
    np.testing.assert_array_equal(task.reward("sparse", [[near], [far]], [[goal], [goal]]), [0.0, -1.0])
    dense = task.reward("dense", [[far]], [[goal]], [0.1])
    assert dense[0] == pytest.approx(-1.0 - 1.1 * task.SUCCESS_THRESHOLD - 0.1)
    with pytest.raises(ValueError, match="distance"):
        task.reward("dense", [[far]], [[goal]])
    with pytest.raises(ValueError, match="shaped"):
        task.reward("shaped", [[far]], [[goal]])


@pytest.mark.parametrize("kind", ["sparse", "dense"])
def test_one_steps_reward_and_success_in_floats_are_the_vectorised_rules(kind):
    """The env's every step takes the floats' path; HER's relabelling the arrays'. Both are one rule."""
    rng = np.random.default_rng(0)
    goals = rng.uniform(-0.5, 0.5, 200)
    angles = goals + rng.uniform(-2.0, 2.0, 200) * task.SUCCESS_THRESHOLD
    distances = rng.uniform(0.0, 0.3, 200)
    vectorised = task.reward(kind, angles[:, None], goals[:, None], distances)
    for angle, goal, distance, expected in zip(angles.tolist(), goals.tolist(), distances.tolist(), vectorised):
        assert type(task.reward(kind, angle, goal, distance)) is float
        assert task.reward(kind, angle, goal, distance) == expected
    assert [task.is_success(a, g) for a, g in zip(angles.tolist(), goals.tolist())] == \
        task.is_success(angles, goals).tolist()
    with pytest.raises(ValueError, match="shaped"):
        task.reward("shaped", 0.1, 0.2, 0.0)
