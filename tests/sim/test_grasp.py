import numpy as np

from models import omx
from models.lever import CLAMPED_FINGERS, handle_point
from sim.arm import SimArm
from sim.grasp import CLEARANCE, HELD_HANDLE_CLEARANCE, GraspPlanner, tool_target


def test_a_held_handle_may_come_nearer_the_wrist_than_the_scene_may():
    """Lever at -1.2 rad, gripper at pitch 0.35: the pads hold the handle and the wrist is 13.3 mm from
    it, inside CLEARANCE but outside HELD_HANDLE_CLEARANCE."""
    arm = SimArm(lever_base_x=0.24)
    planner = GraspPlanner(arm.model)
    angle, pitch = -1.2, 0.35
    q = omx.inverse_kinematics(tool_target(handle_point(arm.lever_base, angle), pitch), pitch)
    assert not planner.is_clear(q, CLAMPED_FINGERS, angle)
    assert planner.is_clear(q, CLAMPED_FINGERS, angle, HELD_HANDLE_CLEARANCE)
    assert not planner.is_clear(q, CLAMPED_FINGERS, angle, 0.0134)
    assert HELD_HANDLE_CLEARANCE < CLEARANCE
    found = planner.configuration(angle, pitch, fingers=CLAMPED_FINGERS, handle_clearance=HELD_HANDLE_CLEARANCE)
    assert found is not None and np.allclose(found[0], q) and found[1] == pitch
    arm.close()
