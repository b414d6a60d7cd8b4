"""The simulated rig: the OpenManipulator-X and the lever in MuJoCo, behind the `Arm` interface.

Time moves only when the caller advances it (`advance(seconds)`), so runs are reproducible and as
fast as the machine allows. `move(q, duration)` follows the servos' time-based profile: a
trapezoidal velocity profile (models.profile) that arrives after `duration`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from models import ArmState, LeverReading, LeverSource, lever, omx, scene
from models.errors import InvalidValue
from models.profile import trapezoid_share
from models.workspace import EMPTY, OBSTACLE_PREFIX, Obstacle, Workspace

SERVO_UPDATE = 0.01  # s: the profile's set point is updated at the servos' 100 Hz


@dataclass(frozen=True)
class Contact:
    """One arm geometry touching something."""

    arm_geom: str
    touches: scene.Touches
    other_geom: str
    depth: float  # m, penetration (positive when overlapping)


class _Profile:
    """Trapezoidal move from `start` to `goal` over `duration`, as a share of the way done. In Python
    floats: for four joints numpy's per-call overhead costs more than the arithmetic."""

    def __init__(self, start: np.ndarray, goal: np.ndarray, begin: float, duration: float):
        self.start = [float(x) for x in start]
        self.way = [float(g) - s for g, s in zip(goal, self.start)]
        self.begin, self.duration = begin, max(duration, 1e-9)

    def at(self, now: float) -> list[float]:
        share = trapezoid_share((now - self.begin) / self.duration)
        return [s + w * share for s, w in zip(self.start, self.way)]


RESET_REST = 0.3  # s a rig rests after it is reset, so what follows starts still


OBSTACLE_RGBA = (0.62, 0.55, 0.47, 1.0)
MUJOCO_SHAPES = {"box": mujoco.mjtGeom.mjGEOM_BOX, "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
                 "sphere": mujoco.mjtGeom.mjGEOM_SPHERE, "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE}
SWEEP_STEPS = 315  # lever angles the sweep is checked at: 0.01 rad apart, 1.2 mm at the handle's tip


def _as_slice(ids: np.ndarray) -> slice | np.ndarray:
    """Addresses in a row as the slice over them; others as they are."""
    first = int(ids[0])
    return slice(first, first + len(ids)) if np.array_equal(ids, np.arange(first, first + len(ids))) else ids


def rig_model(workspace: Workspace = EMPTY) -> mujoco.MjModel:
    """The rig's MuJoCo model (models/rig.xml) with the workspace's obstacles standing in it, for
    simulating, rendering or planning on."""
    spec = mujoco.MjSpec.from_file(str(scene.RIG_XML))
    for obstacle in workspace.obstacles:
        _add_obstacle(spec, obstacle)
    return spec.compile()


def _add_obstacle(spec: mujoco.MjSpec, obstacle: Obstacle) -> None:
    geom = spec.worldbody.add_geom()
    geom.name, geom.type = obstacle.geom_name, MUJOCO_SHAPES[obstacle.shape]
    # MuJoCo's sizes: a box's half extents; a cylinder's and a capsule's radius and half length; a sphere's radius
    geom.size = list(obstacle.half) if obstacle.shape == "box" else [obstacle.half[0], obstacle.half[2], 0.0]
    geom.pos = list(obstacle.center)
    quaternion = np.zeros(4)
    mujoco.mju_mat2Quat(quaternion, obstacle.rotation().flatten())
    geom.quat = list(quaternion)
    geom.rgba = list(OBSTACLE_RGBA)


class SimArm:
    """The arm and lever in MuJoCo. Implements `models.Arm`; adds lever, contacts and cameras."""

    def __init__(self, lever_base_x: float | None = None, workspace: Workspace = EMPTY):
        self.workspace = workspace
        self.model = rig_model(workspace)
        self.data = mujoco.MjData(self.model)
        # as slices where the addresses are in a row (they are): quicker to read and write through than arrays
        self._arm_qpos = _as_slice(np.array([self.model.joint(n).qposadr[0] for n in scene.ARM_JOINTS]))
        self._arm_dof = _as_slice(np.array([self.model.joint(n).dofadr[0] for n in scene.ARM_JOINTS]))
        self._finger_qpos = np.array([self.model.joint(n).qposadr[0] for n in scene.FINGER_JOINTS])
        self._lever_qpos = self.model.joint(scene.LEVER_JOINT).qposadr[0]
        self._lever_dof = self.model.joint(scene.LEVER_JOINT).dofadr[0]
        self._arm_ctrl = _as_slice(np.array([self.model.actuator(n).id for n in scene.ARM_JOINTS]))
        self._gripper_ctrl = self.model.actuator("gripper").id
        self._lever_body = self.model.body(scene.LEVER_BASE_BODY).id
        self._tool_site = self.model.site(scene.TOOL_SITE).id
        self._hinge_site = self.model.site("lever_hinge").id
        self._substeps_per_update = max(1, round(SERVO_UPDATE / self.model.opt.timestep))
        self._obstacle_geoms = {o.geom_name for o in workspace.obstacles}
        self._geom_kind = self._classify_geoms()
        self._obstacle_ids = [g for g, (_, touches) in self._geom_kind.items() if touches is scene.Touches.OBSTACLE]
        self._arm_geoms = [g for g, (_, touches) in self._geom_kind.items() if touches is None]
        self._profile: _Profile | None = None
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        self._camera_view = mujoco.MjvOption()
        self._camera_view.sitegroup[:] = 0  # sites mark frames for code; a camera does not see them
        self._handle_body = self.model.body(scene.LEVER_HANDLE_BODY).id
        self._nominal = self._physics()
        self.reset(omx.HOME, gripper=omx.GRIPPER_RANGE[1], lever_angle=0.0, lever_base_x=lever_base_x)

    def _physics(self) -> dict[str, np.ndarray]:
        """The constants a varied rig scales (sim.variation), as the model has them now."""
        m, arm, lever_dof, handle = self.model, self._arm_ctrl, self._lever_dof, self._handle_body
        return {"kp": m.actuator_gainprm[arm, 0].copy(), "kv": m.actuator_biasprm[arm, 2].copy(),
                "friction": m.dof_frictionloss[self._arm_dof].copy(),
                "gripper_force": m.actuator_forcerange[self._gripper_ctrl].copy(),
                "lever": np.array([m.dof_frictionloss[lever_dof], m.dof_damping[lever_dof]]),
                "mass": np.array([m.body_mass[handle]]), "inertia": m.body_inertia[handle].copy()}

    def vary(self, rig) -> None:
        """Make this rig the varied one `rig` (a sim.variation.DrawnRig), from the model's own constants."""
        m, nominal, arm = self.model, self._nominal, self._arm_ctrl
        kp = nominal["kp"] * rig.servo_stiffness
        m.actuator_gainprm[arm, 0], m.actuator_biasprm[arm, 1] = kp, -kp
        m.actuator_biasprm[arm, 2] = nominal["kv"] * rig.servo_damping
        m.dof_frictionloss[self._arm_dof] = nominal["friction"] * rig.joint_friction
        m.actuator_forcerange[self._gripper_ctrl] = nominal["gripper_force"] * rig.gripper_force
        m.dof_frictionloss[self._lever_dof] = nominal["lever"][0] * rig.lever_friction
        m.dof_damping[self._lever_dof] = nominal["lever"][1] * rig.lever_damping
        m.body_mass[self._handle_body] = nominal["mass"][0] * rig.handle_mass
        m.body_inertia[self._handle_body] = nominal["inertia"] * rig.handle_mass

    # --- setting the scene -------------------------------------------------------------
    def reset(self, q: np.ndarray, gripper: float, lever_angle: float, lever_base_x: float | None = None) -> None:
        """Put the rig in a state at rest: joints at q, fingers at `gripper`, lever at its angle."""
        mujoco.mj_resetData(self.model, self.data)
        if lever_base_x is not None:
            self.model.body_pos[self._lever_body, 0] = scene.check_lever_base_x(lever_base_x)
        self.data.qpos[self._arm_qpos] = q
        self.data.qpos[self._finger_qpos] = gripper
        self.data.qpos[self._lever_qpos] = lever_angle
        self.data.ctrl[self._arm_ctrl] = q
        self.data.ctrl[self._gripper_ctrl] = gripper
        self._profile = None
        mujoco.mj_forward(self.model, self.data)

    @property
    def time(self) -> float:
        return float(self.data.time)

    @property
    def lever_base(self) -> np.ndarray:
        return self.data.site_xpos[self._hinge_site].copy()

    # --- the Arm interface -------------------------------------------------------------
    def state(self) -> ArmState:
        qpos = self.data.qpos
        return ArmState(q=qpos[self._arm_qpos].copy(), dq=self.data.qvel[self._arm_dof].copy(),
                        gripper=float(qpos[self._finger_qpos[0]]), timestamp=float(self.data.time))

    def joint_positions(self) -> np.ndarray:
        """The four joint angles (rad), a copy: `state().q` without the rest."""
        return self.data.qpos[self._arm_qpos].copy()

    def move(self, q_target: np.ndarray, duration: float) -> None:
        q_target = np.asarray(q_target, dtype=float)
        if q_target.shape != (4,) or not np.all(np.isfinite(q_target)):
            raise InvalidValue(f"move needs 4 finite joint angles (rad), got {q_target!r}")
        if not omx.within_limits(q_target):
            raise InvalidValue(
                f"joint target {np.round(q_target, 4).tolist()} rad is outside the limits "
                f"{omx.LOWER.round(4).tolist()} .. {omx.UPPER.round(4).tolist()}; clip it or plan another pose")
        if duration <= 0.0:
            raise InvalidValue(f"move duration must be positive, got {duration} s")
        self.follow(q_target, duration)

    def follow(self, q_target: np.ndarray, duration: float) -> None:
        """`move` without its checks, for a caller whose targets are within the limits already (LeverPull
        clips each step's; the checks cost a tenth of what is not physics in its step)."""
        self._profile = _Profile(self.data.ctrl[self._arm_ctrl], q_target, float(self.data.time), duration)

    def grip(self, width: float) -> None:
        low, high = omx.GRIPPER_RANGE
        if not low <= width <= high:
            raise InvalidValue(f"gripper position {width} m is outside [{low}, {high}] m")
        self.data.ctrl[self._gripper_ctrl] = width

    def stop(self) -> None:
        self._profile = None
        self.data.ctrl[self._arm_ctrl] = self.data.qpos[self._arm_qpos]

    def close(self) -> None:
        self.stop()
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()

    # --- time --------------------------------------------------------------------------
    def advance(self, seconds: float) -> None:
        """Run the physics for `seconds`, updating the move profile at the servos' rate."""
        model, data = self.model, self.data
        timestep = model.opt.timestep
        steps = round(seconds / timestep)
        profile = self._profile
        if profile is None:
            mujoco.mj_step(model, data, nstep=steps)
            return
        ctrl, arm = data.ctrl, self._arm_ctrl
        while steps > 0:
            chunk = min(steps, self._substeps_per_update)
            ctrl[arm] = profile.at(data.time + chunk * timestep)
            mujoco.mj_step(model, data, nstep=chunk)
            steps -= chunk

    # --- the lever -----------------------------------------------------------------------
    def lever_angle(self) -> float:
        """The true lever angle (rad): negative when the handle points away from the arm."""
        return float(self.data.qpos[self._lever_qpos])

    def lever_reading(self, source: LeverSource = LeverSource.MEASURED) -> LeverReading:
        """Ground truth, or what the potentiometer reports (quantized to its ADC count)."""
        angle = self.lever_angle()
        if source is LeverSource.MEASURED:
            angle = lever.quantize(angle)
        elif source is not LeverSource.GROUND_TRUTH:
            raise InvalidValue(f"SimArm reads the lever as measured or ground_truth, not {source.value!r}")
        return LeverReading(angle=angle, position=self.lever_base, source=source, timestamp=self.time)

    def set_lever_angle(self, angle: float) -> None:
        self.data.qpos[self._lever_qpos] = angle
        self.data.qvel[self._lever_dof] = 0.0
        mujoco.mj_forward(self.model, self.data)

    # --- geometry ------------------------------------------------------------------------
    def tool_position(self) -> np.ndarray:
        return self.data.site_xpos[self._tool_site].copy()

    def _classify_geoms(self) -> dict[int, tuple[str, scene.Touches | None]]:
        arm_bodies = {self.model.body(name).id for name in scene.ARM_BODIES}
        kinds = {}
        for g in range(self.model.ngeom):
            name = self.model.geom(g).name
            if self.model.geom_bodyid[g] in arm_bodies:
                kinds[g] = (name, None)  # None: part of the arm
            elif name in scene.SCENE_GEOMS:
                kinds[g] = (name, scene.SCENE_GEOMS[name])
            elif name in self._obstacle_geoms:
                kinds[g] = (name, scene.Touches.OBSTACLE)
        return kinds

    def contacts(self) -> list[Contact]:
        """Every contact of an arm geometry, naming what it touches."""
        found = []
        for i in range(self.data.ncon):
            contact = self.data.contact[i]
            a = self._geom_kind.get(contact.geom1)
            b = self._geom_kind.get(contact.geom2)
            if a is None or b is None:
                continue
            if a[1] is not None:
                a, b = b, a
            if a[1] is not None:
                continue  # scene touching scene
            touches = scene.Touches.SELF if b[1] is None else b[1]
            found.append(Contact(a[0], touches, b[0], float(-contact.dist)))
        return found

    def obstacle_clearance(self, within: float = 0.1) -> float:
        """m between the workspace's obstacles and the nearest part of the arm as it stands (`within`
        at most: farther is not measured)."""
        fromto = np.zeros(6)
        nearest = within
        for obstacle in self._obstacle_ids:
            for part in self._arm_geoms:
                nearest = min(nearest, mujoco.mj_geomDistance(self.model, self.data, obstacle, part, within, fromto))
        return float(nearest)

    def collisions(self) -> list[Contact]:
        """Contacts that should not happen: all but the gripper on the lever handle."""
        return [c for c in self.contacts()
                if not (c.touches is scene.Touches.LEVER_HANDLE and c.arm_geom in scene.GRIPPER_GEOMS)]

    # --- cameras -------------------------------------------------------------------------
    def render(self, camera: str = scene.EE_CAMERA, width: int = 640, height: int = 480) -> np.ndarray:
        """An RGB image (height x width x 3, uint8) from a named camera; needs MUJOCO_GL=egl headless."""
        renderer = self._renderer(width, height)
        renderer.update_scene(self.data, camera=camera, scene_option=self._camera_view)
        return renderer.render()

    def _renderer(self, width: int, height: int) -> mujoco.Renderer:
        """One renderer (one GL context) per image size, made on first use."""
        key = (width, height)
        if key not in self._renderers:
            self._renderers[key] = mujoco.Renderer(self.model, height, width)
        return self._renderers[key]

    def render_window(self, camera: str, window: tuple[int, int], frame_height: int = 480,
                      shadows: bool = False) -> np.ndarray:
        """The centred window (width, height) of the camera's frame of `frame_height` rows, rendered
        alone: the same focal length in pixels with a narrower field of view. Without shadows by
        default: a software renderer spends most of a small frame on the shadow map."""
        width, height = window
        if (frame_height - height) % 2:
            raise InvalidValue(f"a centred window of {height} rows in a frame of {frame_height} needs an even difference")
        cam = self.model.cam(camera).id
        fovy = float(self.model.cam_fovy[cam])
        self.model.cam_fovy[cam] = math.degrees(2.0 * math.atan(math.tan(math.radians(fovy) / 2.0) * height / frame_height))
        try:
            renderer = self._renderer(width, height)
            renderer.update_scene(self.data, camera=camera, scene_option=self._camera_view)
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = shadows
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = shadows
            return renderer.render()
        finally:
            self.model.cam_fovy[cam] = fovy


def obstacles_in_the_way(workspace: Workspace, lever_xs: list[float], arm: SimArm | None = None) -> list[str]:
    """What each obstacle that may not stand where it does overlaps: the arm at home (its start pose,
    gripper open) or the lever's sweep (its handle and dial over the hinge's whole range) with the
    lever at each of `lever_xs`. Standing on the floor or against the lever's housing is fine. On
    `arm`, a simulated arm among these obstacles (it is left reset at home), or on one made here."""
    if not workspace.obstacles:
        return []
    own = arm is None
    arm = SimArm(workspace=workspace) if own else arm
    kinds = arm._geom_kind
    lever_body = arm.model.jnt_bodyid[arm.model.joint(scene.LEVER_JOINT).id]
    problems: dict[str, str] = {}

    def look(against_lever: bool) -> None:
        mujoco.mj_forward(arm.model, arm.data)
        for i in range(arm.data.ncon):
            contact = arm.data.contact[i]
            if contact.dist >= 0:
                continue
            for mine, other in ((contact.geom1, contact.geom2), (contact.geom2, contact.geom1)):
                name, touches = kinds.get(mine, ("", None))
                if touches is not scene.Touches.OBSTACLE or name in problems:
                    continue
                other_name, other_kind = kinds.get(other, (arm.model.geom(other).name, "?"))
                obstacle = name.removeprefix(OBSTACLE_PREFIX)
                if other_kind is None and not against_lever:
                    problems[name] = f"obstacle {obstacle!r} overlaps the arm at its start pose ({other_name})"
                elif against_lever and arm.model.geom_bodyid[other] == lever_body:
                    problems[name] = f"obstacle {obstacle!r} stands in the lever's sweep ({other_name})"

    for x in lever_xs:
        arm.reset(omx.HOME, omx.GRIPPER_RANGE[1], 0.0, lever_base_x=x)
        look(against_lever=False)
        for angle in np.linspace(-lever.LEVER_RANGE, lever.LEVER_RANGE, SWEEP_STEPS):
            arm.data.qpos[arm._lever_qpos] = angle
            look(against_lever=True)
    arm.reset(omx.HOME, omx.GRIPPER_RANGE[1], 0.0)
    if own:
        arm.close()
    return [problems[o.geom_name] for o in workspace.obstacles if o.geom_name in problems]


def check_workspace(workspace: Workspace, lever_xs: list[float], arm: SimArm | None = None) -> None:
    """Refuse a workspace with an obstacle in the way (obstacles_in_the_way), in one line."""
    problems = obstacles_in_the_way(workspace, lever_xs, arm)
    if problems:
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        raise InvalidValue(f"{workspace.source or 'scene'}: {problems[0]}{more}; move or shrink it")
