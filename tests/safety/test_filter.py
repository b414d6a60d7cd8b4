import gc
import math
from dataclasses import replace

import numpy as np
import osqp
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hmi.operator import FASTEST, OperatorRates, operator_command
from models import ArmState, Command, CommandSource, LeverReading, LeverSource, lever, omx, task
from safety import SafetyConfig, SafetyFilter
from safety.filter import QP_SOLVERS, SOLVER_SLACK, agent_filter

PERIOD = 0.05


@pytest.fixture(scope="module", params=QP_SOLVERS)
def guard(request):
    return SafetyFilter(SafetyConfig(solver=request.param), lever_base_x=0.25)


def at(q, dq=None):
    return ArmState(q=np.asarray(q, dtype=float), dq=np.zeros(4) if dq is None else np.asarray(dq), gripper=0.019,
                    timestamp=0.0)


def reading(angle, uncertainty=0.0):
    return LeverReading(angle, np.array([0.25, 0.0, 0.04]), LeverSource.MEASURED, 0.0, uncertainty)


def step(dq, source=CommandSource.AGENT):
    return Command(dq=np.asarray(dq, dtype=float), gripper=0.019, source=source, duration=PERIOD)


def test_a_safe_command_passes_unchanged(guard):
    guard.reset()
    nominal = np.array([0.0, 0.01, -0.01, 0.005])
    safe, report = guard.filter(at(omx.HOME), step(nominal))
    assert np.linalg.norm(safe.dq - nominal) <= 1e-6
    assert not report.intervened and not report.backup_used
    np.testing.assert_allclose(safe.setpoint, omx.HOME + safe.dq)  # what the arm is to be sent


def test_driving_into_the_floor_stops_at_d_safe(guard):
    guard.reset()
    q = omx.HOME.copy()
    for _ in range(80):
        safe, report = guard.filter(at(q), step([0.0, 0.2, 0.1, 0.1]))
        q = q + safe.dq
    clearances = guard.model.clearances(q)
    assert clearances.distance.min() >= guard.config.d_safe - 1e-3
    assert report.intervened
    assert omx.within_limits(q, guard.config.limit_margin - 1e-3)  # a solver may miss a row by its slack


def test_at_a_joint_limit_only_motion_back_is_allowed(guard):
    guard.reset()
    q = omx.HOME.copy()
    q[3] = omx.UPPER[3] - guard.config.limit_margin
    forward, _ = guard.filter(at(q), step([0.0, 0.0, 0.0, 0.1]))
    assert forward.dq[3] <= 1e-9
    guard.reset()
    back, report = guard.filter(at(q), step([0.0, 0.0, 0.0, -0.02]))
    assert back.dq[3] == pytest.approx(-0.02, abs=1e-6) and not report.intervened


def test_a_joint_pushed_off_its_set_point_is_kept_off_its_end_stop(guard):
    """A load (the arm leaning on the lever) holds joint 4 0.04 rad past its set point, toward the
    lower limit: driven at the limit, the set point stops so that the joint itself keeps the margin."""
    push = 0.04
    setpoint = omx.HOME.copy()
    setpoint[3] = omx.LOWER[3] + 0.3
    guard.reset(setpoint=setpoint)
    for _ in range(60):
        measured = setpoint - np.array([0.0, 0.0, 0.0, push])
        safe, _ = guard.filter(at(measured), step([0.0, 0.0, 0.0, -0.1]))
        setpoint = guard.setpoint
    assert setpoint[3] - push >= omx.LOWER[3] + guard.config.limit_margin - SOLVER_SLACK
    assert setpoint[3] - push <= omx.LOWER[3] + guard.config.limit_margin + 0.01  # it did get there


def test_while_a_load_holds_a_joint_at_its_end_stop_the_other_joints_yield(guard):
    """Joint 2's set point leads the arm by 0.05 rad (it leans on something) and that load holds joint 4
    on its end stop: pushing on, joint 2's set point goes back toward the arm, joint 4's away from the stop."""
    setpoint = omx.HOME.copy()
    setpoint[3] = omx.LOWER[3] + guard.config.limit_margin
    measured = setpoint + np.array([0.0, -0.05, 0.0, -guard.config.limit_margin])
    guard.reset(setpoint=setpoint)
    safe, report = guard.filter(at(measured), step([0.0, 0.1, 0.0, -0.1]))
    assert safe.dq[1] < 0 and safe.dq[3] > 0
    assert report.intervened


def test_commanded_away_from_a_near_obstacle_the_arm_moves_away(guard):
    guard.reset()
    q = omx.HOME.copy()
    for _ in range(80):  # down to the floor and held there
        safe, _ = guard.filter(at(q), step([0.0, 0.2, 0.1, 0.1]))
        q = q + safe.dq
    guard.reset(q)
    away = np.array([0.0, -0.02, -0.01, -0.01])
    safe, report = guard.filter(at(q), step(away))
    np.testing.assert_allclose(safe.dq, away, atol=1e-6)
    assert not report.intervened


@pytest.mark.parametrize("solver", QP_SOLVERS)
def test_an_infeasible_step_uses_the_backup_plan(solver):
    guard = SafetyFilter(SafetyConfig(solver=solver), lever_base_x=0.25)
    q = omx.HOME.copy()
    first, _ = guard.filter(at(q), step([0.0, 0.05, 0.0, 0.0]))
    plan = guard._plan.copy()
    # the measured arm now moves at a speed no plan can stop from: the QP has no solution
    runaway = at(q + first.dq, dq=[0.0, 0.0, 0.0, 400.0])
    safe, report = guard.filter(runaway, step([0.0, 0.05, 0.0, 0.0]))
    assert report.backup_used and report.infeasible
    np.testing.assert_allclose(safe.dq, plan[1])


def test_operator_and_agent_requests_pass_the_same_filter(guard):
    guard.reset()
    q = omx.HOME.copy()
    agent = task.action_to_command(np.array([0.0, 1.0, 1.0, 1.0]), 0.019, 0.2, PERIOD)
    operator = operator_command(q, OperatorRates(radius=FASTEST.radius, height=-FASTEST.height), 0.019, PERIOD)
    assert agent.source is CommandSource.AGENT and operator.source is CommandSource.OPERATOR
    for command in (agent, operator):
        guard.reset()
        position = q.copy()
        for _ in range(60):
            safe, _ = guard.filter(at(position), command)
            position = position + safe.dq
        assert guard.model.clearances(position).distance.min() >= guard.config.d_safe - 1e-3


def test_bad_commands_and_settings_are_refused(guard):
    with pytest.raises(ValueError, match="4 finite"):
        guard.filter(at(omx.HOME), step([0.0, np.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="horizon"):
        SafetyConfig(horizon=1)
    with pytest.raises(ValueError, match="influence"):
        SafetyConfig(influence=0.005, d_safe=0.008)
    with pytest.raises(ValueError, match="recovery"):
        SafetyConfig(recovery=1.0)


reachable = st.tuples(*(st.floats(float(lo) + 0.05, float(hi) - 0.05) for lo, hi in zip(omx.LOWER, omx.UPPER)))
increments = st.tuples(*(st.floats(-0.24, 0.24) for _ in range(4)))


@settings(max_examples=60, deadline=None)
@given(q=reachable, dq=increments)
def test_every_output_satisfies_the_constraints_of_the_model(guard, q, dq):
    q = np.array(q)
    guard.reset()
    before = guard.model.clearances(q)
    safe, report = guard.filter(at(q), step(dq))
    cfg = guard.config
    out = q + safe.dq
    slack = SOLVER_SLACK  # what the filter accepts of a solver's solution
    assert np.all(np.abs(safe.dq) <= cfg.velocity_limit * PERIOD + slack)
    assert np.all(out >= np.minimum(omx.LOWER + cfg.limit_margin, q) - slack)
    assert np.all(out <= np.maximum(omx.UPPER - cfg.limit_margin, q) + slack)
    # the linearised clearance of every constrained pair: at least d_safe, or no worse than before
    predicted = before.distance + before.gradient @ safe.dq
    order = np.argsort(before.distance)[:cfg.max_pairs]
    floor = np.minimum(cfg.d_safe, before.distance[order])
    assert np.all(predicted[order] >= floor - slack)


@pytest.fixture(scope="module")
def daqp_guard():
    return SafetyFilter(SafetyConfig(solver="daqp"), lever_base_x=0.25)


@settings(max_examples=40, deadline=None)
@given(q=reachable, dq=increments)
def test_daqp_returns_the_optimum_of_the_qp(daqp_guard, q, dq):
    guard, q, dq = daqp_guard, np.array(q), np.array(dq)
    guard.reset()
    guard.model.set_arm(q, 0.019)
    problem = guard._constraints(q, q, PERIOD)
    layout = guard._layout
    solution, solved = guard._solve(problem, dq)
    exact = osqp.OSQP()  # the same QP, solved to a tolerance far below the filter's
    linear = layout.linear_cost(dq)
    exact.setup(layout.P, linear, layout.sparse(problem.A), problem.lower, problem.upper, verbose=False,
                eps_abs=1e-7, eps_rel=1e-7, max_iter=20_000, polishing=True)
    reference = exact.solve(raise_error=False)
    status = reference.info.status_val
    if status == osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE:
        assert not solved
    if status == osqp.SolverStatus.OSQP_SOLVED:
        assert solved
        objective = lambda x: 0.5 * x @ layout.H @ x + linear @ x  # noqa: E731
        assert objective(solution) <= objective(np.asarray(reference.x)) + 1e-5
    if solved:
        assert problem.satisfied(solution, 1e-5)  # DAQP stops at a primal tolerance of 1e-6


def test_an_unknown_solver_is_refused_by_name():
    with pytest.raises(ValueError, match="daqp, osqp"):
        SafetyConfig(solver="quadprog")


def test_a_command_of_the_wrong_shape_is_refused_by_name(guard):
    with pytest.raises(ValueError, match="4 finite joint increments"):
        guard.filter(at(omx.HOME), step([0.0, 0.1, 0.0]))


def test_no_garbage_collection_runs_inside_a_filter_call(guard, monkeypatch):
    collections, seen_mid_call = [], []
    clearances = guard.model.clearances

    def clearances_noting_collections(*args, **kwargs):
        seen_mid_call.append(len(collections))
        return clearances(*args, **kwargs)

    monkeypatch.setattr(guard.model, "clearances", clearances_noting_collections)
    guard.reset()
    state, command = at(omx.HOME), step([0.0, 0.2, 0.1, 0.1])
    threshold = gc.get_threshold()
    gc.callbacks.append(lambda phase, info: collections.append(phase))
    gc.set_threshold(1)  # without the hold, a collection at nearly every allocation
    try:
        before = len(collections)
        guard.filter(state, command)
        gc.disable()
        guard.filter(state, command)
        assert not gc.isenabled()  # a caller's own choice is kept
    finally:
        gc.enable()
        gc.set_threshold(*threshold)
        gc.callbacks.pop()
    assert seen_mid_call[0] == before and gc.isenabled()


FOREARM_NEAR_THE_HANDLE_TIP = (np.array([0.0, 0.549, -0.352, -1.168]), 0.747, "link4_forearm")  # 27 mm off
CAMERA_NEAR_THE_HANDLE_FOOT = (np.array([0.586, 0.031, 0.603, 0.63]), -0.485, "ee_camera_body")  # 29 mm off, 17 mm up


def handle_clearance_after_driving_into_it(guard, uncertainty, start_pose=FOREARM_NEAR_THE_HANDLE_TIP):
    """An arm geometry near the lever handle, driven straight at it: (the clearance at the start, the
    least reached, and the distance from the hinge axis of the handle's point nearest the arm then)."""
    q, angle, geometry = start_pose
    guard.reset()
    guard.set_lever(reading(angle, uncertainty))
    start = guard.model.clearances(q)
    row = start.pairs.index((geometry, "lever_handle"))
    toward = -start.gradient[row] / np.linalg.norm(start.gradient[row]) * 0.01
    closest, radius = start.distance[row], math.nan
    for _ in range(40):
        safe, _ = guard.filter(at(q), step(toward))
        q = q + safe.dq
        now = guard.model.clearances(q)
        for pair, distance, point in zip(now.pairs, now.distance, now.faced_points):
            if pair[1] == "lever_handle" and distance < closest:
                closest, radius = distance, math.hypot(point[0], point[2])
    return start.distance[row], closest, radius


def test_an_uncertain_lever_reading_keeps_the_arm_farther_from_the_handle_by_how_far_its_nearest_point_may_turn(guard):
    start, certain, _ = handle_clearance_after_driving_into_it(guard, 0.0)
    assert certain < start - 0.005  # it did drive in
    assert certain >= guard.config.d_safe - 1e-3
    _, uncertain, radius = handle_clearance_after_driving_into_it(guard, 0.15)
    assert radius > 0.8 * lever.HANDLE_LENGTH  # the forearm meets the handle near its tip, which turns farthest
    assert uncertain >= guard.config.d_safe + 0.15 * radius - 1e-3
    start, near_foot, radius = handle_clearance_after_driving_into_it(guard, 0.15, CAMERA_NEAR_THE_HANDLE_FOOT)
    assert radius < 0.5 * lever.HANDLE_LENGTH  # a point low on the handle turns less than its tip
    assert guard.config.d_safe + 0.15 * radius - 1e-3 <= near_foot < guard.config.d_safe + 0.15 * lever.HANDLE_LENGTH - 5e-3
    with pytest.raises(ValueError, match="uncertainty"):
        guard.set_lever(reading(0.0, -0.1))


def clearance_pushing_past_the_lever(recovery):
    """Joint 2 driven on at full speed with the wrist 11 mm from a lever leaning toward the arm (the
    state of `mimir bench safety`'s joint2_limit_high, seed 29, step 30): the smallest clearance of
    the set points over 100 steps."""
    guard = agent_filter(lever_base_x=0.2325, action_scale=0.2, period=PERIOD)
    guard = SafetyFilter(replace(guard.config, recovery=recovery), lever_base_x=0.2325, movable=guard.movable)
    guard.set_lever(reading(-0.762))
    q = np.array([0.0, 0.775, 0.155, -1.692])
    guard.reset(setpoint=q)
    closest = np.inf
    for _ in range(100):
        guard.filter(at(q), task.action_to_command(np.array([0.0, 1.0, 0.0, 0.0]), 0.019, 0.2, PERIOD))
        q = guard.setpoint
        closest = min(closest, guard.model.clearances(q).distance.min())
    return closest


def test_a_pair_inside_d_safe_does_not_creep_closer():
    """"No closer than now", linearised, lets the arm slide along the handle and in, a fraction of a mm
    a step; the share of its shortfall a pair inside d_safe must regain keeps it out."""
    d_safe = SafetyConfig().d_safe
    assert clearance_pushing_past_the_lever(SafetyConfig().recovery) >= d_safe - 0.002
    assert clearance_pushing_past_the_lever(0.0) < d_safe - 0.004  # the creep it prevents


def test_a_pair_inside_d_safe_is_pushed_back_out(guard):
    guard.reset()
    q = omx.HOME.copy()
    for _ in range(80):  # down to the floor
        safe, _ = guard.filter(at(q), step([0.0, 0.2, 0.1, 0.1]))
        q = q + safe.dq
    cfg = guard.config
    inside = SafetyFilter(SafetyConfig(solver=cfg.solver, d_safe=cfg.d_safe + 0.004), lever_base_x=0.25)
    before = inside.model.clearances(q).distance.min()
    safe, report = inside.filter(at(q), step(np.zeros(4)))  # asked to hold still 4 mm inside its d_safe
    after = inside.model.clearances(q + safe.dq).distance.min()
    assert report.intervened and after > before + 0.5 * cfg.recovery * (inside.config.d_safe - before)


@pytest.mark.parametrize("field, state, command", [
    ("state.q", dict(q=[0.0, np.nan, 0.0, 0.0]), {}),
    ("state.dq", dict(dq=[np.inf, 0.0, 0.0, 0.0]), {}),
    ("state.gripper", dict(gripper=np.nan), {}),
    ("state.q", dict(q=[0.0, 0.0, 0.0]), {}),
    ("command.dq", {}, dict(dq=[0.0, 0.0, np.nan, 0.0])),
    ("command.gripper", {}, dict(gripper=np.inf)),
    ("command.duration", {}, dict(duration=np.nan)),
    ("command.duration", {}, dict(duration=0.0)),
    ("command.duration", {}, dict(duration=3e153)),  # was a NaN set point, then Drake's SystemExit for good
    ("command.duration", {}, dict(duration=31.0)),
])
def test_bad_input_is_one_value_error_naming_the_field_and_the_filter_goes_on(guard, field, state, command):
    good_state, good_command = at(omx.HOME), step([0.0, 0.01, 0.0, 0.0])
    bad_state = replace(good_state, **{k: np.asarray(v, dtype=float) for k, v in state.items()})
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        guard.filter(bad_state, replace(good_command, **command))
    safe, report = guard.filter(good_state, good_command)  # usable after: no stuck state, no SystemExit
    assert np.isfinite(safe.dq).all() and np.isfinite(safe.setpoint).all() and not report.outside_limits
    with pytest.raises(ValueError, match="angle"):
        guard.set_lever(reading(np.nan))


@pytest.mark.parametrize("setpoint", [[np.nan, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0], ["a", "b", "c", "d"]])
def test_a_set_point_that_is_not_four_finite_angles_is_refused_and_the_filter_goes_on(guard, setpoint):
    with pytest.raises(ValueError, match="set point must be 4 finite joint angles"):
        guard.reset(setpoint=setpoint)
    safe, _ = guard.filter(at(omx.HOME), step([0.0, 0.01, 0.0, 0.0]))
    assert np.isfinite(safe.setpoint).all()


def test_gripper_commands_leave_the_filter_within_the_gripper_range(guard):
    guard.reset()
    for asked, sent in ((5.0, omx.GRIPPER_RANGE[1]), (-1.0, omx.GRIPPER_RANGE[0]), (0.005, 0.005)):
        safe, _ = guard.filter(at(omx.HOME), replace(step([0.0] * 4), gripper=asked))
        assert safe.gripper == sent


@pytest.mark.parametrize("q", [[0.0, 2.2, 0.0, 0.0], [0.0, 0.0, 999999.95, 0.0], [-4.0, 0.0, 0.0, 0.0]])
def test_from_outside_the_limits_the_set_point_goes_back_inside_and_says_so(guard, q):
    guard.reset()
    safe, report = guard.filter(at(q), step([0.0, 0.05, 0.05, 0.0]))
    assert omx.within_limits(safe.setpoint, guard.config.limit_margin - 1e-9)
    assert report.outside_limits and report.intervened
    np.testing.assert_allclose(safe.setpoint, np.asarray(q) + safe.dq)
    speed = np.abs(safe.dq).max() / safe.duration
    assert speed <= guard.config.velocity_limit + 1e-9 or safe.duration == pytest.approx(30.0)
    inside, report = guard.filter(at(safe.setpoint), step([0.0, 0.01, 0.0, 0.0]))  # back inside: planning again
    assert not report.outside_limits and np.isfinite(inside.setpoint).all() and report.outside_note is None


def test_an_arm_switched_on_past_a_limit_is_told_which_joint_is_out_and_which_way_it_comes_back(guard):
    guard.reset()
    q = np.array([0.0, omx.UPPER[1] + math.radians(10.0), omx.LOWER[2] - math.radians(5.0), 0.0])
    safe, report = guard.filter(at(q), step([0.0, 0.05, -0.05, 0.0]))  # the operator pushes it farther out
    assert report.outside_note == ("joint 2 is 10 deg past its upper limit, coming back down; joint 3 is 5 deg past "
                                   "its lower limit, coming back up: only the way back inside is commanded")
    assert safe.dq[1] < 0 < safe.dq[2]  # inward, whatever was asked


def test_whole_numbers_in_the_settings_and_the_command_filter_as_the_same_floats():
    state = ArmState(np.array([0.0, 0.9, 0.3, 0.2]), np.zeros(4), 0.019, 0.0)
    down = Command(np.array([0.0, 0.1, 0.1, 0.1]), 0.019, CommandSource.OPERATOR, 1)
    whole = SafetyFilter(SafetyConfig(max_lag=1, acceleration_limit=20, recovery=0), lever_base_x=0.25)
    floats = SafetyFilter(SafetyConfig(max_lag=1.0, acceleration_limit=20.0, recovery=0.0), lever_base_x=0.25)
    assert isinstance(whole.config.max_lag, float)
    a, _ = whole.filter(state, down)
    b, _ = floats.filter(state, replace(down, duration=1.0))
    np.testing.assert_array_equal(a.dq, b.dq)


def test_the_tool_rows_follow_the_arms_own_kinematics():
    """The filter's compiled tool point (its workspace rows) against models.omx's closed form."""
    from safety.filter import _tool_constraints

    config = SafetyConfig()
    for q in np.random.default_rng(5).uniform(omx.LOWER, omx.UPPER, (200, 4)):
        (x, y, z), jac = omx.tool_point_jacobian(q)
        radial = np.array([x - omx.BASE_X, y])
        r = np.hypot(*radial)
        dr = radial @ jac[:2] / r
        margins, gradients = _tool_constraints(q, config)
        np.testing.assert_allclose(margins, [config.ceiling - z, r - config.inner_radius, config.outer_radius - r],
                                   atol=1e-12)
        np.testing.assert_allclose(gradients, np.vstack([-jac[2], dr, -dr]), atol=1e-12)
