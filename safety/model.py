"""The safety filter's picture of the rig: Drake's MultibodyPlant + SceneGraph from models/rig.xml.

Built once per lever position, one context kept and queried in the loop. `clearances(q)` gives the
signed distance of every arm geometry pair within the influence distance and its gradient with
respect to the four arm joints, d' = n_BA . (J_A - J_B), from Drake's closest points and the
translational Jacobians of the arm bodies at them. Pairs Drake filters by default (adjacent bodies, bodies welded
together) and the gripper on the lever handle (that is the task) are left out.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
from pydrake.geometry import CollisionFilterDeclaration, GeometrySet, Role
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.multibody.tree import JacobianWrtVariable
from pydrake.systems.framework import DiagramBuilder

from models import omx, scene


@dataclass(frozen=True)
class _Geometry:
    name: str
    slot: int  # which arm body carries it, -1 for the scene
    rotation: np.ndarray  # its pose in that body's frame
    translation: np.ndarray


@dataclass(frozen=True)
class Clearances:
    """Signed distances (m) of the arm's geometry pairs and their gradients for joints 1-4."""

    pairs: list[tuple[str, str]]  # (arm geometry, what it faces)
    distance: np.ndarray  # (P,)
    gradient: np.ndarray  # (P, 4): d distance / d q

    def closest(self) -> tuple[float, tuple[str, str] | None]:
        if not self.pairs:
            return float("inf"), None
        i = int(np.argmin(self.distance))
        return float(self.distance[i]), self.pairs[i]


def _rig_xml(lever_base_x: float) -> str:
    text = scene.RIG_XML.read_text()
    base = scene.lever_base_position()
    base[0] = scene.check_lever_base_x(lever_base_x)
    placed, count = re.subn(r'(<body name="lever_base" pos=")[^"]*(")',
                            lambda m: f"{m.group(1)}{base[0]:.6f} {base[1]:.6f} {base[2]:.6f}{m.group(2)}", text)
    assert count == 1, "models/rig.xml has no lever_base body to place"
    # Drake reads the string with no directory of its own: point it at the real asset folder
    return placed.replace('texturedir="assets"', f'texturedir="{scene.RIG_XML.parent / "assets"}"')


def _short(name: str) -> str:
    return name.split("::")[-1]


class SafetyModel:
    def __init__(self, lever_base_x: float | None = None, influence: float = 0.12):
        self.influence = influence
        self.lever_base_x = float(scene.lever_base_position()[0] if lever_base_x is None else lever_base_x)
        builder = DiagramBuilder()
        self.plant, self.scene_graph = AddMultibodyPlantSceneGraph(builder, 0.0)
        with scene.quiet_drake_parser():
            Parser(self.plant).AddModelsFromString(_rig_xml(self.lever_base_x), "xml")
        self.plant.Finalize()
        self.diagram = builder.Build()
        self.context = self.diagram.CreateDefaultContext()
        self.plant_context = self.plant.GetMyContextFromRoot(self.context)
        self._arm_index = [self.plant.GetJointByName(n).position_start() for n in scene.ARM_JOINTS]
        self._finger_index = [self.plant.GetJointByName(n).position_start() for n in scene.FINGER_JOINTS]
        self._lever_index = self.plant.GetJointByName(scene.LEVER_JOINT).position_start()
        self._positions = np.zeros(self.plant.num_positions())
        self._classify_geometry()
        self.set_configuration(omx.HOME, omx.GRIPPER_RANGE[1], 0.0)

    def _classify_geometry(self) -> None:
        inspector = self.scene_graph.model_inspector()
        self._arm_bodies = [self.plant.GetBodyByName(n) for n in scene.ARM_BODIES]
        slot_of_body = {body.index(): slot for slot, body in enumerate(self._arm_bodies)}
        self._geometry: dict[int, _Geometry] = {}  # by geometry id value
        by_name = {}
        for geometry in inspector.GetAllGeometryIds(Role.kProximity):
            name = _short(inspector.GetName(geometry))
            by_name[name] = geometry
            body = self.plant.GetBodyFromFrameId(inspector.GetFrameId(geometry))
            pose = inspector.GetPoseInFrame(geometry)
            self._geometry[geometry.get_value()] = _Geometry(
                name, slot_of_body.get(body.index(), -1), pose.rotation().matrix(), pose.translation())
        gripper = [by_name[n] for n in scene.GRIPPER_GEOMS]
        # link2 only turns about the vertical, so its distance to the ground never changes; the two
        # fingers move only with each other
        filters = [(gripper, [by_name["lever_handle"]]),
                   ([by_name["link2_servo"]], [by_name["floor"], by_name["platform"]]),
                   ([by_name["finger_left"]], [by_name["finger_right"]])]
        context = self.scene_graph.GetMyMutableContextFromRoot(self.context)
        declaration = CollisionFilterDeclaration()
        for group_a, group_b in filters:
            declaration.ExcludeBetween(GeometrySet(group_a), GeometrySet(group_b))
        self.scene_graph.collision_filter_manager(context).Apply(declaration)

    def set_configuration(self, q: np.ndarray, gripper: float, lever_angle: float) -> None:
        self._positions[self._arm_index] = q
        self._positions[self._finger_index] = gripper
        self._positions[self._lever_index] = lever_angle
        self.plant.SetPositions(self.plant_context, self._positions)

    def set_lever_angle(self, angle: float) -> None:
        self._positions[self._lever_index] = angle
        self.plant.SetPositions(self.plant_context, self._positions)

    def set_arm(self, q: np.ndarray, gripper: float | None = None) -> None:
        self._positions[self._arm_index] = q
        if gripper is not None:
            self._positions[self._finger_index] = gripper
        self.plant.SetPositions(self.plant_context, self._positions)

    def clearances(self, q: np.ndarray | None = None) -> Clearances:
        """Every arm pair within the influence distance at q (default: the configuration set last)."""
        if q is not None:
            self.set_arm(q)
        query = self.plant.get_geometry_query_input_port().Eval(self.plant_context)
        names, distances, normals, ids = [], [], [], []
        touches: dict[int, list[tuple[int, np.ndarray, float]]] = {}  # arm body slot -> (pair, point on it, sign)
        for pair in query.ComputeSignedDistancePairwiseClosestPoints(self.influence):
            a, b = self._geometry[pair.id_A.get_value()], self._geometry[pair.id_B.get_value()]
            if a.slot < 0 and b.slot < 0:
                continue  # scene against scene
            p_a, p_b, normal, id_a, id_b = pair.p_ACa, pair.p_BCb, pair.nhat_BA_W, pair.id_A, pair.id_B
            if a.slot < 0:
                a, b, p_a, p_b, normal, id_a, id_b = b, a, p_b, p_a, -normal, id_b, id_a
            row = len(names)
            names.append((a.name, b.name))
            distances.append(pair.distance)
            normals.append(normal)
            ids.append((id_a, id_b))
            touches.setdefault(a.slot, []).append((row, a.rotation @ p_a + a.translation, 1.0))
            if b.slot >= 0:
                touches.setdefault(b.slot, []).append((row, b.rotation @ p_b + b.translation, -1.0))
        if not names:
            return Clearances([], np.zeros(0), np.zeros((0, 4)))
        gradient = self._gradients(np.array(normals), touches)
        for row in np.flatnonzero(~np.all(np.isfinite(gradient), axis=1)):
            gradient[row] = self._numeric_gradient(*ids[row])  # touching: Drake has no normal to give
        return Clearances(names, np.array(distances), gradient)

    def _gradients(self, normals: np.ndarray, touches: dict) -> np.ndarray:
        """n . (J_A(p_A) - J_B(p_B)) for every pair: one translational Jacobian per arm body, at all
        the closest points on it."""
        gradient = np.zeros((len(normals), 4))
        world = self.plant.world_frame()
        for slot, found in touches.items():
            rows = np.array([row for row, _, _ in found])
            points = np.array([point for _, point, _ in found]).T  # 3 x k, in the body's frame
            signs = np.array([sign for _, _, sign in found])
            jac = self.plant.CalcJacobianTranslationalVelocity(
                self.plant_context, JacobianWrtVariable.kQDot, self._arm_bodies[slot].body_frame(), points,
                world, world)[:, self._arm_index].reshape(len(rows), 3, 4)
            np.add.at(gradient, rows, signs[:, None] * np.einsum("pi,pij->pj", normals[rows], jac))
        return gradient

    def _numeric_gradient(self, a, b, step: float = 1e-5) -> np.ndarray:
        """Central differences of one pair's signed distance over the arm joints."""
        base = self._positions.copy()
        gradient = np.zeros(len(self._arm_index))
        for j, index in enumerate(self._arm_index):
            values = []
            for sign in (1.0, -1.0):
                self._positions[:] = base
                self._positions[index] += sign * step
                self.plant.SetPositions(self.plant_context, self._positions)
                query = self.plant.get_geometry_query_input_port().Eval(self.plant_context)
                values.append(query.ComputeSignedDistancePairClosestPoints(a, b).distance)
            gradient[j] = (values[0] - values[1]) / (2 * step)
        self._positions[:] = base
        self.plant.SetPositions(self.plant_context, self._positions)
        return np.nan_to_num(gradient)
