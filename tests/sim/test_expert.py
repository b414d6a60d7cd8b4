import numpy as np

from models import omx
from sim.expert import HELD_WAIT, RETREAT_STEPS, TURN_RATE, Phase, ScriptedExpert, run_episode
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


def test_from_a_lever_further_off_than_the_lead_the_turn_sets_out_from_where_it_is():
    """Lever at 1.1 rad, goal -0.9: the commanded handle angle steps from 1.1, not straight to
    goal + MAX_LEAD (a 1 rad jump the arm would make while holding the handle)."""
    env = LeverPullEnv()
    obs, _ = env.reset(seed=5, options={"start_on_lever": True, "lever_angle": 1.1, "goal": -0.9})
    expert = ScriptedExpert(env)
    expert.reset(obs)
    assert expert.phase is Phase.TURN
    start = float(obs["observation"][4])
    expert.act(obs)
    assert start - TURN_RATE - 1e-9 <= expert.turn_command < start


def test_the_retreat_pulls_straight_back_along_the_gripper():
    """From a lever leaning toward the arm, where the wrist is bent near its limit (the retreat used to
    re-plan a grasp pose further back, on the other elbow branch, and swing the tool 45 mm sideways)."""
    env = LeverPullEnv()
    obs, _ = env.reset(seed=2, options={"start_on_lever": True, "lever_angle": 0.8, "goal": 0.75})
    expert = ScriptedExpert(env)
    expert.reset(obs)
    poses, levers = [], []
    for _ in range(200):
        obs, _, _, _, info = env.step(expert.act(obs))
        if expert.phase is Phase.RETREAT:
            poses.append(expert.target.copy())  # the set points it has sent
            levers.append(info["lever_angle"])
        elif expert.phase is Phase.DONE:
            break
    assert len(poses) >= RETREAT_STEPS - 1
    let_go = omx.forward_kinematics(poses[0])  # set points are integrated a step late: still where it let go
    axis = let_go[:3, 0]
    for q in poses[1:]:
        offset = omx.forward_kinematics(q)[:3, 3] - let_go[:3, 3]
        assert offset @ axis <= 1e-3  # backwards
        assert np.linalg.norm(offset - (offset @ axis) * axis) < 1e-3  # along the gripper
    assert omx.forward_kinematics(poses[-1])[:3, 3] @ axis - let_go[:3, 3] @ axis < -0.015  # as far as the wrist bends
    assert max(levers) - min(levers) < 0.01  # the fingers left the handle where it was


def test_a_lever_that_runs_on_after_it_was_let_go_is_taken_again():
    env = LeverPullEnv()
    obs, _ = env.reset(seed=4, options={"start_on_lever": True, "lever_angle": -0.2, "goal": -0.25})
    expert = ScriptedExpert(env)
    expert.reset(obs)
    for _ in range(150):
        obs, *_ = env.step(expert.act(obs))
        if expert.phase is Phase.DONE:
            break
    assert expert.phase is Phase.DONE
    env.arm.set_lever_angle(0.1)  # knocked away once the gripper was clear
    for _ in range(240):
        obs, _, _, _, info = env.step(expert.act(obs))
    assert info["is_success"], info["lever_angle"]
    assert expert.phase is Phase.DONE
