"""The one model file loads in MuJoCo and in Drake, and both see the same arm."""

import cv2
import mujoco
import numpy as np
import pytest

from models import markers, omx, scene


@pytest.fixture(scope="module")
def drake_rig():
    from pydrake.multibody.parsing import Parser
    from pydrake.multibody.plant import MultibodyPlant

    plant = MultibodyPlant(0.0)
    Parser(plant).AddModels(str(scene.RIG_XML))
    plant.Finalize()
    return plant, plant.CreateDefaultContext()


def test_drake_and_mujoco_agree_on_the_tool_point():
    from mimir.bench.sim import kinematics_agreement

    figures = kinematics_agreement(configurations=200, seed=3)
    assert figures["drake_vs_mujoco_max_m"] < 1e-9
    assert figures["dh_vs_mujoco_max_m"] < 1e-9 and figures["ik_round_trip_max_m"] < 1e-3


def test_drake_sees_the_collision_geometry(drake_rig):
    plant, _ = drake_rig
    inspector_names = {plant.GetBodyByName(name).name() for name in scene.ARM_BODIES}
    assert inspector_names == set(scene.ARM_BODIES)
    assert plant.GetJointByName(scene.LEVER_JOINT).position_lower_limits()[0] == pytest.approx(-1.57)


def test_marker_textures_are_what_opencv_draws():
    for marker_id in markers.TEXTURE_IDS:
        stored = cv2.cvtColor(cv2.imread(str(markers.texture_path(marker_id))), cv2.COLOR_BGR2RGB)
        np.testing.assert_array_equal(stored, markers.cube_texture(marker_id))


def test_rendered_markers_are_detected_with_their_ids_and_upright_corners():
    model = mujoco.MjModel.from_xml_path(str(scene.RIG_XML))
    data = mujoco.MjData(model)
    data.qpos[:4] = omx.HOME
    mujoco.mj_forward(model, data)
    camera = mujoco.MjvCamera()
    camera.lookat[:] = scene.lever_base_position() + [0, 0, 0.05]
    camera.distance, camera.azimuth, camera.elevation = 0.2, 0.0, -10.0  # from the arm's side
    with mujoco.Renderer(model, 480, 640) as renderer:
        renderer.update_scene(data, camera)
        image = renderer.render()
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(markers.DICTIONARY))
    corners, ids, _ = detector.detectMarkers(image)
    assert ids is not None and sorted(ids.ravel()) == sorted(markers.MARKER_IDS)
    by_id = {int(i): c[0] for i, c in zip(ids.ravel(), corners)}
    for quad in by_id.values():
        top_left, top_right, bottom_right, _ = quad
        assert top_left[0] < top_right[0] and top_left[1] < bottom_right[1]
    # stacked as FACTS §4: id 0 on top, then 1, then 3
    assert by_id[0][:, 1].mean() < by_id[1][:, 1].mean() < by_id[3][:, 1].mean()


def test_end_effector_camera_has_the_d435_field_of_view_and_the_thesis_mount():
    model = mujoco.MjModel.from_xml_path(str(scene.RIG_XML))
    data = mujoco.MjData(model)
    data.qpos[:4] = [0.3, -0.4, 0.5, 0.2]
    mujoco.mj_forward(model, data)
    camera = model.cam(scene.EE_CAMERA)
    assert camera.fovy[0] == pytest.approx(42.0)
    tool = data.site(scene.TOOL_SITE)
    cam = data.cam(scene.EE_CAMERA)
    # thesis eq. 3.7: camera (OpenCV axes) in the end-effector frame
    mount_rotation = np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]])
    opencv_from_mujoco = np.diag([1, -1, -1])
    tool_rotation = tool.xmat.reshape(3, 3)
    np.testing.assert_allclose(tool_rotation.T @ cam.xmat.reshape(3, 3) @ opencv_from_mujoco, mount_rotation,
                               atol=1e-12)
    np.testing.assert_allclose(tool_rotation.T @ (cam.xpos - tool.xpos), [-0.067, -0.076, 0.0325], atol=1e-12)
