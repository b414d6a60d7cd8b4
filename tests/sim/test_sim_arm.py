import numpy as np
import pytest

from models import LeverSource, lever, omx, scene
from models.profile import trapezoid_share
from sim.arm import SimArm


@pytest.fixture()
def arm():
    rig = SimArm(lever_base_x=0.25)
    yield rig
    rig.close()


def test_trapezoid_profile_starts_and_ends_at_rest_and_is_monotonic():
    shares = [trapezoid_share(s) for s in np.linspace(0, 1, 201)]
    assert shares[0] == 0.0 and shares[-1] == 1.0
    assert all(b >= a for a, b in zip(shares, shares[1:]))
    assert trapezoid_share(0.5) == pytest.approx(0.5)
    # slow at both ends: the first and last 5 % cover much less than 5 % of the way
    assert trapezoid_share(0.05) < 0.01 and 1 - trapezoid_share(0.95) < 0.01


def test_move_arrives_over_the_duration_not_at_once(arm):
    start = arm.state().q
    goal = np.array([0.4, -0.6, 0.5, 0.3])
    arm.move(goal, duration=1.0)
    arm.advance(0.5)
    halfway = arm.state().q
    assert 0.2 < (halfway[0] - start[0]) / (goal[0] - start[0]) < 0.8
    arm.advance(1.0)
    np.testing.assert_allclose(arm.state().q, goal, atol=0.03)  # servo sag under gravity stays small
    assert np.all(np.abs(arm.state().dq) < 0.05)


def test_move_outside_the_limits_or_malformed_is_refused(arm):
    with pytest.raises(ValueError, match="outside the limits"):
        arm.move(np.array([0.0, 2.0, 0.0, 0.0]), 1.0)
    with pytest.raises(ValueError, match="4 finite"):
        arm.move(np.array([0.0, np.nan, 0.0, 0.0]), 1.0)
    with pytest.raises(ValueError, match="duration"):
        arm.move(omx.HOME, 0.0)
    with pytest.raises(ValueError, match="gripper"):
        arm.grip(0.05)


def test_stop_holds_where_the_arm_is(arm):
    arm.move(np.array([0.8, -0.5, 0.3, 0.4]), 2.0)
    arm.advance(0.6)
    arm.stop()
    held = arm.state().q
    arm.advance(1.0)
    np.testing.assert_allclose(arm.state().q, held, atol=0.02)


def test_gripper_reaches_its_width(arm):
    arm.grip(0.0)
    arm.advance(0.5)
    assert arm.state().gripper == pytest.approx(0.0, abs=1e-3)


@pytest.mark.parametrize("angle", [-1.2, -0.5, 0.6, 1.2])
def test_lever_holds_its_angle_under_gravity(arm, angle):
    arm.set_lever_angle(angle)
    arm.advance(3.0)
    assert arm.lever_angle() == pytest.approx(angle, abs=0.005)


def test_measured_lever_angle_is_the_potentiometer_count(arm):
    arm.set_lever_angle(0.3217)
    measured = arm.lever_reading(LeverSource.MEASURED)
    truth = arm.lever_reading(LeverSource.GROUND_TRUTH)
    assert measured.angle == lever.quantize(truth.angle) and measured.angle != truth.angle
    np.testing.assert_allclose(measured.position, [0.25, 0.0, 0.04], atol=1e-12)
    with pytest.raises(ValueError):
        arm.lever_reading(LeverSource.ESTIMATED)


def test_contact_report_names_the_floor_and_the_part(arm):
    assert arm.collisions() == []
    arm.reset(np.array([np.pi / 2, 1.2, 0.4, 0.6]), omx.GRIPPER_RANGE[1], 0.0)  # reach down beside the base
    arm.advance(0.05)
    touching = {(c.arm_geom, c.touches) for c in arm.collisions()}
    assert any(what is scene.Touches.FLOOR for _, what in touching), touching


def test_gripper_on_the_handle_is_a_contact_but_not_a_collision(arm):
    from models.lever import CLAMPED_FINGERS
    from sim.grasp import GraspPlanner

    q, _ = GraspPlanner(arm.model).configuration(0.0, 0.0, fingers=CLAMPED_FINGERS)
    arm.reset(q, CLAMPED_FINGERS, 0.0)
    arm.grip(omx.GRIPPER_RANGE[0])
    arm.advance(0.2)
    assert any(c.touches is scene.Touches.LEVER_HANDLE for c in arm.contacts())
    assert arm.collisions() == []


def test_cameras_render_headless(arm):
    image = arm.render(scene.EE_CAMERA, 320, 240)
    assert image.shape == (240, 320, 3) and image.dtype == np.uint8
    assert image.std() > 5  # a scene, not a blank frame
    assert arm.render(scene.OPERATOR_CAMERA, 320, 240).std() > 5
