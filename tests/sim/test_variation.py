"""Rig variation (sim.variation): LeverPull on a rig that differs from the model."""

import math
from dataclasses import replace

import numpy as np
import pytest

from models.errors import InvalidValue
from sim.lever_pull import LeverPullConfig, LeverPullEnv
from sim.variation import WIDE, DrawnRig, RigVariation

NOMINAL = DrawnRig.nominal()
START = dict(lever_base_x=0.25, lever_angle=0.3, goal=-0.3, start_on_lever=False)


def joints_after(env: LeverPullEnv, action, steps: int, rig: DrawnRig | None = None) -> list[np.ndarray]:
    """The arm's joints after each of `steps` steps of `action` from START, on `rig`."""
    env.reset(seed=0, options={**START, **({"rig": rig} if rig is not None else {})})
    joints = []
    for _ in range(steps):
        env.step(np.asarray(action, dtype=np.float32))
        joints.append(env.arm.state().q.copy())
    return joints


def test_the_default_rig_is_the_model_s_and_draws_nothing():
    plain, varied_off = LeverPullEnv(), LeverPullEnv(variation=RigVariation())
    first = plain.reset(seed=4)[0]["observation"]
    assert np.array_equal(first, varied_off.reset(seed=4)[0]["observation"]) and plain.rig is None


def test_a_softer_servo_lags_and_latency_holds_the_command_back_for_its_steps():
    env = LeverPullEnv()
    action = [0.0, 0.0, 1.0, 0.0]  # joint 3 as fast as the env lets it
    nominal = joints_after(env, action, 4)
    soft = joints_after(env, action, 4, replace(NOMINAL, servo_stiffness=np.full(4, 0.6)))
    late = joints_after(env, action, 4, replace(NOMINAL, latency_steps=2))
    travelled = [q[2] - nominal[0][2] for q in nominal]
    assert abs(soft[1][2] - nominal[1][2]) > 1e-3  # the softer servo is elsewhere on the way
    # two steps late: where the arm would be two steps earlier (the first steps of the queue hold the start)
    assert late[1][2] - late[0][2] < 0.2 * (travelled[1]) and late[3][2] - late[0][2] > 0.2 * travelled[1]


def test_a_drawn_rig_scales_the_model_s_constants_and_the_next_nominal_episode_restores_them():
    env = LeverPullEnv()
    model = env.arm.model
    kp, lever_friction = model.actuator_gainprm[env.arm._arm_ctrl, 0].copy(), model.dof_frictionloss[env.arm._lever_dof]
    rig = replace(NOMINAL, servo_stiffness=np.array([1.0, 0.6, 1.4, 0.8]), lever_friction=3.0)
    env.reset(seed=1, options={**START, "rig": rig})
    assert np.allclose(model.actuator_gainprm[env.arm._arm_ctrl, 0], kp * rig.servo_stiffness)
    assert model.dof_frictionloss[env.arm._lever_dof] == pytest.approx(3.0 * lever_friction)
    env.reset(seed=1, options=START)
    assert np.allclose(model.actuator_gainprm[env.arm._arm_ctrl, 0], kp) and env.rig is None
    assert model.dof_frictionloss[env.arm._lever_dof] == pytest.approx(lever_friction)


def test_the_lever_stands_off_where_it_is_said_to_and_the_potentiometer_reads_off():
    env = LeverPullEnv()
    rig = replace(NOMINAL, hinge_offset=0.004, pot_offset=math.radians(1.0))
    env.reset(seed=2, options={**START, "rig": rig})
    assert env.arm.lever_base[0] == pytest.approx(0.254) and env.lever_base_x == pytest.approx(0.25)
    reading = env.lever_reading
    assert reading.position[0] == pytest.approx(0.25)  # the agent and the filter are told 0.25
    assert reading.angle - env.arm.lever_angle() == pytest.approx(math.radians(1.0), abs=0.003)  # and a count


def test_draws_are_of_the_ranges_and_of_the_generator():
    rigs = [WIDE.draw(np.random.default_rng(s)) for s in range(200)]
    assert all(0.6 <= r.servo_stiffness.min() and r.servo_stiffness.max() <= 1.4 for r in rigs)
    assert {r.latency_steps for r in rigs} == {0, 1, 2}
    assert max(abs(r.hinge_offset) for r in rigs) <= 0.005 and max(abs(r.pot_offset) for r in rigs) <= math.radians(1)
    again = WIDE.draw(np.random.default_rng(5))
    assert again.table() == rigs[5].table()
    env = LeverPullEnv(variation=WIDE)
    drawn = [(env.reset(seed=seed), env.rig.table())[1] for seed in (9, 10, 9)]
    assert drawn[0] == drawn[2] != drawn[1]  # each episode's rig is drawn from its seed


@pytest.mark.parametrize("table, message", [
    ({"servo_stiffness": [0.0, 1.0]}, "servo_stiffness"),
    ({"lever_damping": [2.0, 1.0]}, "lever_damping"),
    ({"latency_steps": 3}, "latency_steps must be from 0 to 2"),
    ({"hinge_offset": 0.5}, "hinge_offset"),
    ({"spin": 1.0}, "unknown"),
])
def test_a_bad_variation_is_one_clear_error(table, message):
    with pytest.raises(InvalidValue, match=message):
        LeverPullConfig.from_table({"variation": table})


def test_each_factor_alone_at_its_ends_is_what_the_robustness_bench_runs():
    ends = dict(WIDE.ends())
    assert ends["servo_stiffness x0.6"].servo_stiffness.tolist() == [0.6] * 4
    assert ends["latency 2 steps"].latency_steps == 2 and ends["hinge_offset -5 mm"].hinge_offset == -0.005
    assert all(rig.lever_friction == 1.0 for name, rig in ends.items() if not name.startswith("lever_friction"))
