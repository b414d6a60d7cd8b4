"""Where the gripper holds the lever handle, as joint angles: used by the scripted expert and to
start episodes with the lever already in hand.

The fingers clamp the handle's sides (models.lever), so any pitch whose finger pads straddle the
handle holds it; pitches perpendicular to the handle are preferred and the rest tried nearest first.
"""

from __future__ import annotations

import copy
import math

import mujoco
import numpy as np

from models import omx, scene
from models.lever import PAD_CENTRE, handle_point

PITCH_WINDOW = (-0.5, 1.6)  # rad, pitches worth trying
PITCH_STEP = 0.05
LIMIT_MARGIN = 0.035  # rad kept from the joint limits, so a safety filter's limit margin never blocks a grasp
CLEARANCE = 0.016  # m kept from everything but the handle: more than the safety filter's d_safe
# m kept from a handle held in the hand by what is not a pad: just over the safety filter's d_safe
# (turning the handle brings the wrist near it; CLEARANCE there stalls a turn short of its goal)
HELD_HANDLE_CLEARANCE = 0.013


def tool_target(grip_point: np.ndarray, pitch: float, back_off: float = 0.0) -> np.ndarray:
    """The tool point that puts `grip_point` between the pads, `back_off` metres short of it."""
    along = np.array([math.cos(pitch), 0.0, -math.sin(pitch)])
    return grip_point + (omx.A4 - PAD_CENTRE - back_off) * along


def perpendicular_pitch(angle: float) -> float:
    """The pitch at which the gripper meets the handle square on, from the arm's side."""
    return -angle


def candidate_pitches(preferred: float) -> list[float]:
    low, high = PITCH_WINDOW
    grid = np.arange(low, high + 1e-9, PITCH_STEP)
    return sorted(np.append(grid, np.clip(preferred, low, high)), key=lambda p: abs(p - preferred))


class GraspPlanner:
    """Finds collision-free grasp configurations on a scratch copy of the simulator's state."""

    def __init__(self, model: mujoco.MjModel):
        self.rig = model  # the simulator's model: where the lever stands this episode
        model = copy.deepcopy(model)  # a scratch copy whose contacts start CLEARANCE early
        self.model = model
        self.data = mujoco.MjData(model)
        self._arm_qpos = [model.joint(n).qposadr[0] for n in scene.ARM_JOINTS]
        self._finger_qpos = [model.joint(n).qposadr[0] for n in scene.FINGER_JOINTS]
        self._lever_qpos = model.joint(scene.LEVER_JOINT).qposadr[0]
        arm_bodies = {model.body(n).id for n in scene.ARM_BODIES}
        self._arm_geoms = {g for g in range(model.ngeom) if model.geom_bodyid[g] in arm_bodies}
        self._allowed = {model.geom(n).id for n in scene.GRIPPER_GEOMS}
        self._handle = model.geom("lever_handle").id
        self._lever_body = model.body(scene.LEVER_BASE_BODY).id
        for g in self._arm_geoms:
            model.geom_margin[g] = CLEARANCE

    def configuration(self, lever_angle: float, preferred_pitch: float, back_off: float = 0.0,
                      fingers: float = omx.GRIPPER_RANGE[1], seed: np.ndarray | None = None,
                      handle_clearance: float = CLEARANCE) -> tuple[np.ndarray, float] | None:
        """(q, pitch) of the first pitch, nearest the preferred, that reaches the handle without
        touching anything (the pads may touch the handle); None if there is none."""
        grip_point = handle_point(self._lever_base(), lever_angle)
        for pitch in candidate_pitches(preferred_pitch):
            try:
                q = omx.inverse_kinematics(tool_target(grip_point, pitch, back_off), pitch, seed=seed)
            except omx.UnreachableError:
                continue
            if omx.within_limits(q, LIMIT_MARGIN) and self.is_clear(q, fingers, lever_angle, handle_clearance):
                return q, float(pitch)
        return None

    def _lever_base(self) -> np.ndarray:
        return self.rig.body_pos[self._lever_body].copy()

    def is_clear(self, q: np.ndarray, fingers: float, lever_angle: float,
                 handle_clearance: float = CLEARANCE) -> bool:
        """True when no arm geometry comes within CLEARANCE of anything, nor within `handle_clearance`
        of the handle (whose pads may touch it)."""
        self.model.body_pos[self._lever_body] = self.rig.body_pos[self._lever_body]
        self.data.qpos[self._arm_qpos] = q
        self.data.qpos[self._finger_qpos] = fingers
        self.data.qpos[self._lever_qpos] = lever_angle
        mujoco.mj_forward(self.model, self.data)
        for i in range(self.data.ncon):
            contact = self.data.contact[i]
            pair = {contact.geom1, contact.geom2}
            if not pair & self._arm_geoms or (pair <= self._arm_geoms and contact.dist >= 0.0):
                continue  # the margin is for the scene; arm parts may pass near each other
            if self._handle in pair and (pair & self._allowed or contact.dist >= handle_clearance):
                continue
            return False
        return True

