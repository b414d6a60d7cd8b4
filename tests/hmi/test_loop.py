import math

import numpy as np
import pytest

from hmi.ai import AiControl, Phase
from hmi.fsm import State
from hmi.hand import Gesture
from hmi.loop import CooperationLoop, HandFrame
from hmi.synthetic import POSES, landmarks
from hmi.zones import Zone, zone_centre
from mimir.session import SessionOptions, run_demo
from models import ArmState, LeverReading, LeverSource, omx, task
from safety.filter import SafetyFilter
from sim.arm import SimArm


class Recorder:
    """An agent that pushes joint 2 forward and remembers what it was asked and told."""

    def __init__(self):
        self.acted, self.applied_actions = 0, []

    def act(self, obs):
        self.acted += 1
        return np.array([0.0, 0.5, 0.0, 0.0])

    def reset(self, obs):
        pass

    def applied(self, action):
        self.applied_actions.append(action)


def make_loop(agent):
    arm = SimArm()
    arm.reset(omx.HOME, omx.GRIPPER_RANGE[1], 0.0)
    arm.advance(0.3)
    x = float(arm.lever_base[0])
    safety = SafetyFilter(lever_base_x=x)
    agent_safety = SafetyFilter(lever_base_x=x, movable=(False, True, True, True))
    loop = CooperationLoop(arm, lambda: arm.lever_reading(LeverSource.MEASURED), AiControl(agent), safety,
                           agent_safety, clock=lambda: arm.time, wait=arm.advance, goal=math.radians(-45),
                           collisions=lambda: len(arm.collisions()))
    return arm, loop


def frame(arm, gesture, zone=Zone.MISC):
    hand = None if gesture is None else landmarks(POSES[gesture], zone_centre(zone, 640, 480), 0.6, 640, 480)
    return HandFrame(hand, arm.time, 640, 480)


def test_the_cooperation_challenge_succeeds_with_the_scripted_expert(tmp_path):
    summary = run_demo(SessionOptions(agent="expert", run_dir=tmp_path))
    assert summary["success"] and summary["bulb_lit"]
    assert abs(summary["final_angle_deg"] - summary["goal_deg"]) < 1.5
    assert summary["collision_ticks"] == 0
    visited = summary["states_visited"]
    for state in ("tilt_down", "move_height", "turn_right", "ai_control:align", "ai_control:run",
                  "ai_control:retract", "ai_control:done"):
        assert state in visited
    assert visited.index("ai_control:align") < visited.index("ai_control:run") < visited.index("ai_control:done")


def test_changing_the_gesture_takes_control_back_within_one_frame():
    agent = Recorder()
    arm, loop = make_loop(agent)
    ticks = [loop.tick(frame(arm, Gesture.FLIP_HAND)) for _ in range(40)]
    assert ticks[-1].state is State.AI_CONTROL and ticks[-1].ai_phase is Phase.RUN
    acted = agent.acted
    assert acted > 0 and len(agent.applied_actions) == acted  # every action came back filtered
    for gesture in (Gesture.STOP, None):
        tick = loop.tick(frame(arm, gesture))
        assert tick.state is State.STOP and np.all(tick.nominal.dq == 0)
    assert agent.acted == acted
    arm.close()


def test_a_stale_lever_reading_pauses_the_agent():
    agent = Recorder()
    control = AiControl(agent)
    state = ArmState(q=omx.HOME.copy(), dq=np.zeros(4), gripper=omx.GRIPPER_RANGE[1], timestamp=10.0)
    fresh = LeverReading(0.0, np.array([0.245, 0.0, 0.04]), LeverSource.MEASURED, timestamp=10.0)
    for _ in range(3):
        control.command(state, fresh, -0.5, 10.0)
    assert control.phase is Phase.RUN and agent.acted > 0
    acted = agent.acted
    stale = LeverReading(0.0, fresh.position, LeverSource.MEASURED, timestamp=9.4)
    command = control.command(state, stale, -0.5, 10.0)
    assert control.phase is Phase.PAUSED and np.all(command.dq == 0) and agent.acted == acted
    control.command(state, fresh, -0.5, 10.0)
    assert control.phase is Phase.RUN and agent.acted == acted + 1


def test_a_lever_still_turning_through_its_goal_is_not_yet_a_success():
    """Within the threshold for longer than settle_time but turning (let go now, it would run on past
    the goal): the agent keeps control; once the lever rests there, success."""
    control, goal = AiControl(Recorder()), -0.5
    position = np.array([0.245, 0.0, 0.04])
    rate = 1.2 * task.SETTLED_RATE
    now, angle = 0.0, goal - 0.9 * task.SUCCESS_THRESHOLD
    while angle < goal + 0.9 * task.SUCCESS_THRESHOLD:  # across the threshold's band, a little too fast to count
        state = ArmState(q=omx.HOME.copy(), dq=np.zeros(4), gripper=omx.GRIPPER_RANGE[1], timestamp=now)
        control.command(state, LeverReading(angle, position, LeverSource.MEASURED, timestamp=now), goal, now)
        now, angle = now + control.period, angle + rate * control.period
    assert now > 1.5 * control.config.settle_time
    assert control.phase is Phase.RUN and not control.let_go
    for _ in range(20):  # 1 s at rest, near the threshold's edge
        state = ArmState(q=omx.HOME.copy(), dq=np.zeros(4), gripper=omx.GRIPPER_RANGE[1], timestamp=now)
        control.command(state, LeverReading(angle, position, LeverSource.MEASURED, timestamp=now), goal, now)
        now += control.period
    assert control.let_go


def test_no_lever_reading_holds_ai_control_before_it_starts():
    control = AiControl(Recorder())
    state = ArmState(q=np.array([0.3, 0.2, -0.5, 1.2]), dq=np.zeros(4), gripper=omx.GRIPPER_RANGE[1], timestamp=1.0)
    command = control.command(state, None, -0.5, 1.0)
    assert control.phase is Phase.PAUSED and np.all(command.dq == 0) and not control.policy_acting
    reading = LeverReading(0.0, np.array([0.245, 0.0, 0.04]), LeverSource.MEASURED, timestamp=1.0)
    assert np.any(control.command(state, reading, -0.5, 1.0).dq != 0)
    assert control.phase is Phase.TO_START  # resumed where it was


def test_a_hand_over_from_an_untrained_pose_first_moves_to_a_trained_start():
    control = AiControl(Recorder())
    lever = np.array([0.245, 0.0, 0.04])
    far = np.array([0.3, 0.2, -0.6, 1.5])
    start = control.trained_start(far, lever)
    spread = control.config.home_noise  # one sigma of the training noise
    assert start[0] == pytest.approx(0.0)
    assert np.all(np.abs(start[1:] - omx.HOME[1:]) <= spread + 1e-12)
    state = ArmState(q=far, dq=np.zeros(4), gripper=omx.GRIPPER_RANGE[1], timestamp=0.0)
    reading = LeverReading(0.0, lever, LeverSource.MEASURED, timestamp=0.0)
    control.phase = Phase.TO_START
    command = control.command(state, reading, -0.5, 0.0)
    assert control.phase is Phase.TO_START
    assert np.all(np.sign(command.dq[1:]) == np.sign(start[1:] - far[1:]))


def test_the_policy_takes_over_only_with_joint_1_on_the_levers_bearing_as_in_training():
    """The tool 4 mm off the lever's plane (inside the thesis's 5 mm) but joint 1 0.03 rad off the
    bearing would put the fingers 7 mm beside the handle at the lever; LeverPull always starts the
    policy with joint 1 exactly on it."""
    control = AiControl(Recorder())
    lever = np.array([0.245, 0.0, 0.04])
    q = omx.HOME.copy()
    q[0] = -0.03
    assert abs(omx.forward_kinematics(q)[1, 3]) < 0.005
    control.phase = Phase.ALIGN
    for tick in range(100):
        state = ArmState(q=q.copy(), dq=np.zeros(4), gripper=omx.GRIPPER_RANGE[1], timestamp=tick * control.period)
        command = control.command(state, LeverReading(0.0, lever, LeverSource.MEASURED, timestamp=state.timestamp),
                                  -0.5, state.timestamp)
        if control.phase is Phase.RUN:
            break
        q[0] += command.dq[0]
    assert control.phase is Phase.RUN and tick > 0
    assert abs(q[0]) * lever[0] < 0.002  # the fingers within 2 mm of the handle's plane at the lever


def test_a_joint_1_servo_that_stops_short_of_the_bearing_hands_over_once_it_has_settled():
    """A following error of 5 ticks (0.0077 rad) never closes: AI control waits ALIGN_SETTLE for it,
    then hands over as the arm stands, rather than aligning for ever."""
    from hmi.ai import ALIGN_SETTLE
    from rig.dynamixel import RAD_PER_TICK

    control = AiControl(Recorder())
    lever = np.array([0.245, 0.0, 0.04])
    short = 5 * RAD_PER_TICK
    setpoint = omx.HOME.copy()
    setpoint[0] = -0.03
    control.phase, now = Phase.ALIGN, 0.0
    reached = None
    while control.phase is Phase.ALIGN and now < 10.0:
        q = setpoint.copy()
        q[0] = min(setpoint[0], -short)  # the servo follows the set point but never gets nearer than `short`
        state = ArmState(q=q, dq=np.zeros(4), gripper=omx.GRIPPER_RANGE[1], timestamp=now)
        command = control.command(state, LeverReading(0.0, lever, LeverSource.MEASURED, timestamp=now), -0.5, now,
                                  setpoint=setpoint.copy())
        setpoint = setpoint + command.dq
        if reached is None and abs(setpoint[0]) < 1e-9:
            reached = now
        now += control.period
    assert control.phase is Phase.RUN
    assert reached is not None and now - reached >= ALIGN_SETTLE


def test_a_trained_start_keeps_the_tool_in_the_workspace_as_the_envs_starts_do():
    control = AiControl(Recorder())
    lever = np.array([0.245, 0.0, 0.04])
    leaning_back = np.array([0.0, -1.5, 0.2, 0.7])  # clipped to one sigma: joint 2 at -1.25, the tool near the axis
    clipped = leaning_back.copy()
    clipped[1:] = np.clip(clipped[1:], omx.HOME[1:] - 0.2, omx.HOME[1:] + 0.2)
    assert not omx.tool_in_workspace(clipped, task.START_MARGIN)
    start = control.trained_start(leaning_back, lever)
    assert omx.tool_in_workspace(start, task.START_MARGIN)
    assert np.all(np.abs(start[1:] - omx.HOME[1:]) <= control.config.home_noise + 1e-12)


def test_a_tool_behind_joint_1s_axis_is_refused_until_the_operator_brings_it_ahead():
    from hmi.ai import BEHIND_AXIS

    control = AiControl(Recorder())
    lever = LeverReading(0.0, np.array([0.245, 0.0, 0.04]), LeverSource.MEASURED, timestamp=0.0)
    behind = np.array([0.5, -1.5, -0.8, 1.0])  # leaning back over the base
    assert omx.tool_radius_and_ahead(behind)[1] < 0
    state = ArmState(q=behind, dq=np.zeros(4), gripper=omx.GRIPPER_RANGE[1], timestamp=0.0)
    for now in (0.0, 0.05):
        command = control.command(state, lever, -0.5, now)
        assert control.phase is Phase.REFUSED and control.message == BEHIND_AXIS
        assert np.all(command.dq == 0.0)
    ahead = ArmState(q=omx.HOME.copy(), dq=np.zeros(4), gripper=omx.GRIPPER_RANGE[1], timestamp=0.1)
    control.command(ahead, lever, -0.5, 0.1)
    assert control.phase is not Phase.REFUSED and control.message is None


def test_a_goal_outside_the_levers_range_is_refused():
    arm, loop = make_loop(Recorder())
    with pytest.raises(ValueError, match="outside the lever's range"):
        loop.set_goal(math.radians(120))
    arm.close()


def test_handover_bench_reports_each_pose(tmp_path):
    from mimir.bench.hmi import handover

    figures = handover(poses=2, seed=3, agent="expert", run_dir=tmp_path)
    assert figures["poses"] == 2 and len(figures["results"]) == 2
    for result in figures["results"]:
        assert result["phase"] in {p.value for p in Phase}
        assert result["success"] == (result["phase"] == "done")


def test_auto_takes_only_a_policy_trained_through_the_safety_filter(untrained_policy):
    from mimir.session import make_agent
    from sim.arm import rig_model

    asked = []

    def model():
        asked.append(True)
        return rig_model()

    plain, filtered = untrained_policy("plain", {}), untrained_policy("filtered", {"safety_filter": True})
    assert make_agent(model, "auto", filtered)[1].startswith("policy")
    assert make_agent(model, "policy", plain)[1].startswith("policy")
    assert not asked  # a policy needs no model of the rig: the real rig builds none
    assert make_agent(model, "auto", plain)[1] == "scripted expert"
    assert make_agent(model, "expert", filtered)[1] == "scripted expert"
    assert len(asked) == 2


def test_an_agent_the_filter_holds_back_from_its_goal_hands_back_naming_the_obstacle(tmp_path):
    """A plate over the lever, 2 cm above its handle's tip: no way down to the handle keeps d_safe.
    AI control stops within BLOCKED_TIME of being held back, says what blocks it and holds."""
    from hmi.ai import BLOCKED_TIME
    from hmi.fsm import State
    from hmi.synthetic import POSES, landmarks
    from hmi.zones import Zone, zone_centre
    from mimir.session import Session, SessionOptions

    scene = tmp_path / "plate.toml"
    scene.write_text('lever_x = 0.25\n[[obstacle]]\nname = "plate"\nshape = "box"\ncenter = [0.26, 0.0, 0.185]\n'
                     'size = [0.18, 0.2, 0.01]\n')
    flip = landmarks(POSES[Gesture.FLIP_HAND], tuple(zone_centre(Zone.MISC, 640, 480)), 0.6, 640, 480)
    with Session(SessionOptions(agent="expert", scene=scene, run_dir=tmp_path / "run", goal_deg=-40.0)) as session:
        arm, loop = session.rig.arm, session.loop
        ticks = [session.tick(HandFrame(flip, arm.time, 640, 480)) for _ in range(int(25 / loop.settings.period))]
    phases = [t.ai_phase for t in ticks if t.state is State.AI_CONTROL]
    assert Phase.BLOCKED in phases and Phase.TIMED_OUT not in phases
    assert "plate" in loop.ai.message and "handed back" in loop.ai.message
    assert BLOCKED_TIME - 0.1 <= loop.ai.blocked_after <= BLOCKED_TIME + 0.5
    assert sum(t.collisions for t in ticks) == 0
    after = [t for t in ticks if t.ai_phase is Phase.BLOCKED]
    assert all(np.abs(t.safe.dq).max() < 1e-6 for t in after[1:])  # held


def phase_after_being_held_back(tool_x) -> Phase:
    """AI control held back by the filter on every tick for 3 s, the lever never nearer its goal, the
    arm's tool at x = tool_x(t) (m, 0.1 m up, square to the lever): the phase it ends in."""
    from models import Command, CommandSource
    from safety.filter import SafetyReport

    control, goal = AiControl(Recorder()), -0.5
    reading = lambda now: LeverReading(0.0, np.array([0.245, 0.0, 0.04]), LeverSource.MEASURED, timestamp=now)  # noqa: E731
    held = SafetyReport(intervened=True, delta_norm=0.1, min_clearance=0.012, closest_pair=("link5_palm", "obstacle_box"),
                        solve_time=0.0, backup_used=False, infeasible=False)
    home = ArmState(q=omx.HOME.copy(), dq=np.zeros(4), gripper=omx.GRIPPER_RANGE[1], timestamp=0.0)
    for _ in range(3):  # from home, the policy acts at once
        control.command(home, reading(0.0), goal, 0.0)
    assert control.phase is Phase.RUN
    now = 0.0
    while now < 3.0:
        q = omx.inverse_kinematics(np.array([tool_x(now), 0.0, 0.1]), 0.0)
        state = ArmState(q=q, dq=np.zeros(4), gripper=omx.GRIPPER_RANGE[1], timestamp=now)
        command = control.command(state, reading(now), goal, now)
        control.applied(Command(np.zeros(4), command.gripper, CommandSource.AGENT, control.period, q), held, now)
        now += control.period
    return control.phase


def test_an_agent_casting_about_in_front_of_an_obstacle_is_handed_back_and_one_on_its_way_is_not():
    """Held back with no progress for BLOCKED_TIME: handed back whether the arm stands still or moves to
    and fro; an arm whose finger pads come nearer the handle is on its way there, and keeps control."""
    assert phase_after_being_held_back(lambda t: 0.20) is Phase.BLOCKED  # standing still
    assert phase_after_being_held_back(lambda t: 0.20 + 0.02 * np.sin(2 * np.pi * t)) is Phase.BLOCKED
    assert phase_after_being_held_back(lambda t: 0.18 + 0.012 * t) is Phase.RUN  # 1.2 cm a second toward the handle
