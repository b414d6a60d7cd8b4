import numpy as np

from sim.expert import HELD_WAIT, Phase, ScriptedExpert, run_episode
from sim.lever_pull import LeverPullEnv


def test_expert_pulls_the_lever_to_the_goal_from_both_starts():
    env = LeverPullEnv(max_episode_steps=250)
    results = [run_episode(env, seed=seed, options={"start_on_lever": seed % 2 == 0}) for seed in range(4)]
    assert all(r["success"] for r in results), results
    assert all(abs(r["final_angle"] - r["goal"]) <= 0.025 for r in results)
    assert all(r["phase"] == "done" for r in results)  # it let go and backed off


def test_expert_reaches_the_ends_of_the_goal_range():
    env = LeverPullEnv(max_episode_steps=300)
    low, high = env.config.goal_range
    for goal, start in ((low, 0.3), (high, -0.3)):
        result = run_episode(env, seed=11, options={"goal": goal, "lever_angle": start, "start_on_lever": False})
        assert result["success"], result
        assert np.sign(result["final_angle"]) == np.sign(goal)


def test_held_back_by_a_filter_the_turn_waits_for_the_arm_then_steers_on():
    """A filter that stops every action (as one holding the arm at d_safe would): the commanded handle
    angle waits HELD_WAIT steps instead of winding up toward the goal, then moves on."""
    env = LeverPullEnv()
    obs, _ = env.reset(seed=3, options={"start_on_lever": True, "lever_angle": 0.3, "goal": -0.6})
    expert = ScriptedExpert(env)
    expert.reset(obs)
    assert expert.phase is Phase.TURN
    commands = []
    for _ in range(HELD_WAIT + 3):
        action = expert.act(obs)
        held = np.array([action[0], 0.0, 0.0, 0.0], dtype=np.float32)
        expert.applied(held)
        obs, *_ = env.step(held)
        commands.append(expert.turn_command)
    assert commands[0] < 0.3  # the first command steered toward the goal
    assert len(set(commands[1:HELD_WAIT + 1])) == 1  # then it waited for the arm
    assert commands[-1] < commands[HELD_WAIT]  # and steered on
