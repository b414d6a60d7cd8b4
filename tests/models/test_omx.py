import mujoco
import numpy as np
import pytest

from models import omx, scene


@pytest.fixture(scope="module")
def mujoco_rig():
    model = mujoco.MjModel.from_xml_path(str(scene.RIG_XML))
    return model, mujoco.MjData(model)


def random_configurations(n, seed=0):
    return np.random.default_rng(seed).uniform(omx.LOWER, omx.UPPER, size=(n, 4))


def test_tool_point_at_zero_is_the_documented_check_value():
    np.testing.assert_allclose(omx.forward_kinematics(np.zeros(4))[:3, 3], [0.286, 0.0, 0.2045], atol=1e-12)


def test_dh_forward_kinematics_equals_mujoco_tool_site(mujoco_rig):
    model, data = mujoco_rig
    tool = model.site(scene.TOOL_SITE).id
    worst_position, worst_rotation = 0.0, 0.0
    for q in random_configurations(1000):
        data.qpos[:4] = q
        mujoco.mj_kinematics(model, data)
        frame = omx.forward_kinematics(q)
        worst_position = max(worst_position, np.linalg.norm(frame[:3, 3] - data.site_xpos[tool]))
        worst_rotation = max(worst_rotation, np.abs(frame[:3, :3] - data.site_xmat[tool].reshape(3, 3)).max())
    assert worst_position < 1e-4  # the bound; in practice it agrees to rounding
    assert worst_rotation < 1e-9


def test_jacobian_matches_finite_differences():
    eps = 1e-6
    for q in random_configurations(20, seed=1):
        jac = omx.jacobian(q)
        for i in range(4):
            dq = np.zeros(4)
            dq[i] = eps
            ahead, behind = omx.forward_kinematics(q + dq), omx.forward_kinematics(q - dq)
            np.testing.assert_allclose(jac[:3, i], (ahead[:3, 3] - behind[:3, 3]) / (2 * eps), atol=1e-8)
            # angular part: the skew of dR R^T
            skew = (ahead[:3, :3] - behind[:3, :3]) / (2 * eps) @ omx.forward_kinematics(q)[:3, :3].T
            np.testing.assert_allclose(jac[3:, i], [skew[2, 1], skew[0, 2], skew[1, 0]], atol=1e-8)


def test_the_closed_form_tool_point_and_jacobian_match_the_dh_chain():
    for q in random_configurations(50, seed=2):
        point, jac = omx.tool_point_jacobian(q)
        np.testing.assert_allclose(point, omx.forward_kinematics(q)[:3, 3], atol=1e-12)
        np.testing.assert_allclose(jac, omx.jacobian(q)[:3], atol=1e-12)


def test_inverse_kinematics_round_trip_over_the_workspace():
    worst = 0.0
    for q in random_configurations(1000, seed=2):
        frame = omx.forward_kinematics(q)
        solved = omx.inverse_kinematics(frame[:3, 3], omx.tool_pitch(q))
        assert omx.within_limits(solved)
        worst = max(worst, np.linalg.norm(omx.forward_kinematics(solved)[:3, 3] - frame[:3, 3]))
        assert omx.tool_pitch(solved) == pytest.approx(omx.tool_pitch(q), abs=1e-9)
    assert worst < 1e-3


def test_inverse_kinematics_prefers_the_solution_nearest_the_seed():
    q = np.array([0.3, 0.2, 0.4, -0.1])
    frame = omx.forward_kinematics(q)
    np.testing.assert_allclose(omx.inverse_kinematics(frame[:3, 3], omx.tool_pitch(q), seed=q), q, atol=1e-4)


def test_target_out_of_reach_is_refused():
    with pytest.raises(omx.UnreachableError, match="out of reach"):
        omx.inverse_kinematics(np.array([0.5, 0.0, 0.1]), 0.0)


def test_target_needing_angles_beyond_the_limits_is_refused():
    # straight down through the platform, wrist folded back on itself: geometry allows, limits do not
    with pytest.raises(omx.UnreachableError, match="outside the limits"):
        omx.inverse_kinematics(np.array([0.05, 0.0, 0.25]), -2.5)


def test_limits_come_from_the_model_file():
    np.testing.assert_allclose(omx.LOWER, [-2.82743, -1.79071, -0.942478, -1.79071])
    np.testing.assert_allclose(omx.UPPER, [2.82743, 1.5708, 1.3823, 2.04204])
    assert omx.GRIPPER_RANGE == (-0.010, 0.019)
