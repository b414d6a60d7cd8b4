"""The safety filter's picture of the rig: Drake's MultibodyPlant + SceneGraph from models/rig.xml.

The plant is built once per process and workspace (Drake's way: one diagram, a context per user);
the workspace's obstacles (models.workspace) stand welded to the world in it, kept clear of every
part of the arm as the floor is. The lever
base, welded to the world in the MJCF file, stands on a prismatic joint along X here, so moving the
lever to another position on the rig sets a position in the context, not a new plant. `clearances(q)` gives the
signed distance of every arm geometry pair within the influence distance and its gradient with
respect to the four arm joints, d' = n_BA . (J_A - J_B), from the closest points and the
arm's joint axes (a revolute joint's Jacobian column at p is w x (p - o)). Pairs Drake filters by
default (adjacent bodies, bodies welded together), the gripper on the lever handle (that is the
task), pairs with no arm geometry in them, and pairs the joint limits keep far apart
(KEPT_APART_BY_LIMITS) are left out.

Drake's collision filter picks the pairs once; each call then places the geometries from the
joints and measures the pairs itself (safety.distance), asking Drake only for pairs whose shapes'
cores overlap.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from pydrake.geometry import Box, Capsule, CollisionFilterDeclaration, Cylinder, GeometrySet, Role, Sphere
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph, CoulombFriction
from pydrake.multibody.tree import FixedOffsetFrame, JacobianWrtVariable, PrismaticJoint
from pydrake.systems.framework import DiagramBuilder

from models import omx, scene
from models.workspace import EMPTY, OBSTACLE_PREFIX, Obstacle, Workspace
from safety import distance, kernels


@dataclass(frozen=True)
class Clearances:
    """Signed distances (m) of the arm's geometry pairs and their gradients for joints 1-4; each pair
    by its geometries' rows in `names`, the arm's geometry first."""

    arm_rows: np.ndarray  # (P,)
    faced_rows: np.ndarray  # (P,): what each faces
    distance: np.ndarray  # (P,)
    gradient: np.ndarray  # (P, 4): d distance / d q
    names: list[str]
    # per pair the closest points on its first and on its second geometry, each in that geometry's
    # frame, and the normal (P, 3, 3); which of the two is the arm's; the geometries' poses in their bodies
    witnesses: np.ndarray
    arm_first: np.ndarray
    geometry_in_body: np.ndarray
    geometry_in_world: np.ndarray  # (G, 4, 4): every geometry's pose as the pairs were measured
    facing_obstacle: np.ndarray  # (P,) the pairs whose other geometry is one of the workspace's obstacles

    def closest_points(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The closest pair's closest points (world, m): on the arm's geometry, then on what it faces."""
        if not len(self.distance):
            return None
        i = int(np.argmin(self.distance))
        first, second = ((self.arm_rows[i], self.faced_rows[i]) if self.arm_first[i]
                         else (self.faced_rows[i], self.arm_rows[i]))
        on_first = self.geometry_in_world[first] @ np.append(self.witnesses[i, 0], 1.0)
        on_second = self.geometry_in_world[second] @ np.append(self.witnesses[i, 1], 1.0)
        return (on_first[:3], on_second[:3]) if self.arm_first[i] else (on_second[:3], on_first[:3])

    @functools.cached_property
    def faced_points(self) -> np.ndarray:
        """(P, 3) each pair's closest point on what the arm faces, in that geometry's body's frame (made
        only when asked for: most filter calls need none)."""
        on_faced = np.where(self.arm_first[:, None], self.witnesses[:, 1], self.witnesses[:, 0])
        pose = self.geometry_in_body[self.faced_rows]
        return np.einsum("pij,pj->pi", pose[:, :3, :3], on_faced) + pose[:, :3, 3]

    @functools.cached_property
    def pairs(self) -> list[tuple[str, str]]:
        """(arm geometry, what it faces) by name."""
        return [(self.names[i], self.names[j]) for i, j in zip(self.arm_rows, self.faced_rows)]

    def facing(self, name: str) -> np.ndarray:
        """Which pairs face the geometry `name`."""
        return self.faced_rows == self.names.index(name)

    def closest(self) -> tuple[float, tuple[str, str] | None]:
        if not len(self.distance):
            return float("inf"), None
        i = int(np.argmin(self.distance))
        return float(self.distance[i]), (self.names[self.arm_rows[i]], self.names[self.faced_rows[i]])


# arm pairs whose relative pose only the joints of a short chain set, and which those joints' limits
# keep at least KEPT_APART_BY (m) apart (tests/safety/test_model.py checks it over the limits): they
# need not be measured on every call (they were a third of the pairs within the influence distance)
KEPT_APART_BY_LIMITS = (("link1_base", "link3_upper_arm"), ("link3_upper_arm", "platform"),
                        ("finger_left", "link4_forearm"), ("finger_right", "link4_forearm"))
KEPT_APART_BY = 0.025
LEVER_BASE_JOINT = "lever_base_x"  # the prismatic joint the lever base stands on here


@lru_cache(maxsize=2)  # a benchmark over random scenes builds one after another: keep few
def _rig_diagram(workspace: Workspace = EMPTY):
    """(diagram, plant, scene graph) of models/rig.xml with the workspace's obstacles, the lever base
    free to slide along X from where the file puts it; built once per process and workspace."""
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, 0.0)
    with scene.quiet_drake_parser():
        Parser(plant).AddModels(str(scene.RIG_XML))
    for obstacle in workspace.obstacles:
        plant.RegisterCollisionGeometry(plant.world_body(), RigidTransform(RotationMatrix(obstacle.rotation()),
                                                                           np.array(obstacle.center)),
                                        _drake_shape(obstacle), obstacle.geom_name, CoulombFriction(1.0, 1.0))
    base = plant.GetBodyByName(scene.LEVER_BASE_BODY)
    weld = next(plant.get_joint(index) for index in plant.GetJointIndices()
                if plant.get_joint(index).child_body().index() == base.index())
    placed = weld.frame_on_parent().GetFixedPoseInBodyFrame() @ weld.X_FM()  # the base in the world
    rail = RigidTransform(placed.rotation(), placed.translation() * [0.0, 1.0, 1.0])  # x = 0 on the rail
    plant.RemoveJoint(weld)
    rail_frame = plant.AddFrame(FixedOffsetFrame("lever_rail", plant.world_frame(), rail))
    plant.AddJoint(PrismaticJoint(LEVER_BASE_JOINT, rail_frame, base.body_frame(),
                                  placed.rotation().inverse() @ np.array([1.0, 0.0, 0.0])))
    plant.Finalize()
    return builder.Build(), plant, scene_graph


def _short(name: str) -> str:
    return name.split("::")[-1]


def _drake_shape(obstacle: Obstacle):
    rx, ry, hz = obstacle.half
    if obstacle.shape == "box":
        return Box(2 * rx, 2 * ry, 2 * hz)
    if obstacle.shape == "sphere":
        return Sphere(rx)
    return (Cylinder if obstacle.shape == "cylinder" else Capsule)(rx, 2 * hz)


class SafetyModel:
    def __init__(self, lever_base_x: float | None = None, influence: float = 0.12, workspace: Workspace = EMPTY):
        self.influence = influence
        self.workspace = workspace
        self.diagram, self.plant, self.scene_graph = _rig_diagram(workspace)
        self.context = self.diagram.CreateDefaultContext()
        self.plant_context = self.plant.GetMyContextFromRoot(self.context)
        self._arm_index = [self.plant.GetJointByName(n).position_start() for n in scene.ARM_JOINTS]
        self._finger_index = [self.plant.GetJointByName(n).position_start() for n in scene.FINGER_JOINTS]
        self._lever_index = self.plant.GetJointByName(scene.LEVER_JOINT).position_start()
        self._base_index = self.plant.GetJointByName(LEVER_BASE_JOINT).position_start()
        self._positions = np.zeros(self.plant.num_positions())
        self._query_port = self.plant.get_geometry_query_input_port()
        self._stale = True
        self._classify_geometry()
        self.set_lever_base_x(scene.lever_base_position()[0] if lever_base_x is None else lever_base_x)
        self.set_configuration(omx.HOME, omx.GRIPPER_RANGE[1], 0.0)
        self.clearances()  # the first call loads the compiled kernels: not in a control step

    def _classify_geometry(self) -> None:
        inspector = self.scene_graph.model_inspector()
        self._arm_bodies = [self.plant.GetBodyByName(n) for n in scene.ARM_BODIES]
        slot_of_body = {body.index(): slot for slot, body in enumerate(self._arm_bodies)}
        self._locate_joints(slot_of_body)
        ids = inspector.GetAllGeometryIds(Role.kProximity)
        # the proximity geometries as rows: by Drake id, their id, name, arm body slot (-1 for the
        # scene) and pose in that body's frame
        self._row_of_id = {geometry.get_value(): row for row, geometry in enumerate(ids)}
        self._ids = list(ids)
        self._names = [_short(inspector.GetName(geometry)) for geometry in ids]
        bodies = [self.plant.GetBodyFromFrameId(inspector.GetFrameId(geometry)) for geometry in ids]
        self._slot = np.array([slot_of_body.get(body.index(), -1) for body in bodies])
        poses = [inspector.GetPoseInFrame(geometry) for geometry in ids]
        self._in_body = np.array([pose.GetAsMatrix4() for pose in poses])  # (geometries, 4, 4)
        self._half, self._radius, self._disc = _shapes([inspector.GetShape(geometry) for geometry in ids], self._names)
        self._place_bodies(bodies, slot_of_body)
        by_name = dict(zip(self._names, ids))
        gripper = [by_name[n] for n in scene.GRIPPER_GEOMS]
        self._obstacle = np.array([name.startswith(OBSTACLE_PREFIX) for name in self._names])
        # the gripper against the lever handle: the task's contact, never kept clear, but measured apart
        self._gripper_rows = np.array([self._row_of_id[geometry.get_value()] for geometry in gripper])
        self._handle_rows = np.full(len(gripper), self._names.index("lever_handle"))
        # link2 only turns about the vertical, so its distance to the ground never changes; the two
        # fingers move only with each other; link1 and the lever base are both fixed to the world
        # (the base's rail joint only places it)
        lever_base = self.plant.GetBodyByName(scene.LEVER_BASE_BODY).index()
        base_geometry = [geometry for geometry, body in zip(ids, bodies) if body.index() == lever_base]
        filters = [(gripper, [by_name["lever_handle"]]),
                   ([by_name["link2_servo"]], [by_name["floor"], by_name["platform"]]),
                   ([by_name["finger_left"]], [by_name["finger_right"]]),
                   ([by_name["link1_base"]], base_geometry)]
        filters += [([by_name[a]], [by_name[b]]) for a, b in KEPT_APART_BY_LIMITS]
        context = self.scene_graph.GetMyMutableContextFromRoot(self.context)
        declaration = CollisionFilterDeclaration()
        for group_a, group_b in filters:
            declaration.ExcludeBetween(GeometrySet(group_a), GeometrySet(group_b))
        # the lever against its housing is none of the filter's business: only arm pairs are queried
        declaration.ExcludeWithin(GeometrySet([ids[row] for row in np.flatnonzero(self._slot < 0)]))
        self.scene_graph.collision_filter_manager(context).Apply(declaration)
        # the pairs the filters leave, each as Drake orders it, found once (all of them, however far)
        every = self._query_port.Eval(self._context()).ComputeSignedDistancePairwiseClosestPoints()
        self._first = np.array([self._row_of_id[pair.id_A.get_value()] for pair in every])
        self._second = np.array([self._row_of_id[pair.id_B.get_value()] for pair in every])

    def _place_bodies(self, bodies: list, slot_of_body: dict) -> None:
        """The bodies placed from the joints on each call, the arm's and then those of the scene that
        move (the lever's, its base before its handle), and each geometry's among them (-1: the world's)."""
        world = self.plant.world_body().index()
        others = {int(body.index()): body for body in bodies if body.index() not in slot_of_body and body.index() != world}
        self._posed_bodies = self._arm_bodies + [others[index] for index in sorted(others)]
        posed_slot = {body.index(): slot for slot, body in enumerate(self._posed_bodies)}
        self._chain = self._chain_of(posed_slot)
        self._posed_by = np.array([posed_slot.get(body.index(), -1) for body in bodies])

    def _locate_joints(self, slot_of_body: dict) -> None:
        """Each arm joint's child body, origin and axis in that body's frame (a revolute axis is the same
        in F and M), and which arm bodies each joint moves (their angular velocity column is its axis)."""
        joints = [self.plant.GetJointByName(n) for n in scene.ARM_JOINTS]
        self._joint_child = np.array([slot_of_body[joint.child_body().index()] for joint in joints])
        on_child = [joint.frame_on_child().GetFixedPoseInBodyFrame() for joint in joints]
        # per joint, homogeneous columns in its child's frame: its origin (w = 1) and its axis (w = 0)
        self._joint_origin_axis = np.array([[[*pose.translation(), 1.0], [*pose.rotation().matrix() @ joint.revolute_axis(), 0.0]]
                                            for pose, joint in zip(on_child, joints)]).transpose(0, 2, 1)
        world = self.plant.world_frame()
        moved = [np.abs(self.plant.CalcJacobianSpatialVelocity(
            self.plant_context, JacobianWrtVariable.kQDot, body.body_frame(), np.zeros(3), world, world
        )[:3, self._arm_index]).sum(axis=0) > 0.5 for body in self._arm_bodies]
        self._moved_by = np.array(moved, dtype=float)  # (bodies, 4)

    def _chain_of(self, slot_of_body: dict) -> tuple:
        """Each posed body's inboard joint, for kernels.body_poses: (parent slot, -1 the world; kind;
        position index; parent-to-joint pose; child-to-joint pose; axis in the joint's frame)."""
        parents, kinds, indices, on_parent, on_child, axes = [], [], [], [], [], []
        for slot, body in enumerate(self._posed_bodies):
            joint = next(self.plant.get_joint(i) for i in self.plant.GetJointIndices()
                         if self.plant.get_joint(i).child_body().index() == body.index())
            parent = slot_of_body.get(joint.parent_body().index(), -1)
            if parent >= slot:
                raise AssertionError(f"body {body.name()} comes before its parent (scene.ARM_BODIES, body indices)")
            kind = {"weld": kernels.WELD, "revolute": kernels.REVOLUTE, "prismatic": kernels.PRISMATIC}[joint.type_name()]
            pose = joint.frame_on_parent().GetFixedPoseInBodyFrame()
            if kind == kernels.WELD:
                pose = pose @ joint.X_FM()
            axis = (joint.revolute_axis() if kind == kernels.REVOLUTE else
                    joint.translation_axis() if kind == kernels.PRISMATIC else np.zeros(3))
            parents.append(parent)
            kinds.append(kind)
            indices.append(joint.position_start() if joint.num_positions() else -1)
            on_parent.append(pose.GetAsMatrix4())
            on_child.append(joint.frame_on_child().GetFixedPoseInBodyFrame().GetAsMatrix4())
            axes.append(axis)
        return (np.array(parents), np.array(kinds), np.array(indices), np.array(on_parent), np.array(on_child),
                np.array(axes, dtype=float))

    def set_lever_base_x(self, x: float) -> None:
        """Stand the lever base at `x` (m, world) on the rig's rail."""
        self.lever_base_x = scene.check_lever_base_x(float(x))
        self._set(self._base_index, self.lever_base_x)

    def set_configuration(self, q: np.ndarray, gripper: float, lever_angle: float) -> None:
        self._set(self._arm_index, q)
        self._set(self._finger_index, gripper)
        self._set(self._lever_index, lever_angle)

    def set_lever_angle(self, angle: float) -> None:
        self._set(self._lever_index, angle)

    def set_arm(self, q: np.ndarray, gripper: float | None = None) -> None:
        self._set(self._arm_index, q)
        if gripper is not None:
            self._set(self._finger_index, gripper)

    def _set(self, index, value) -> None:
        """Positions go to Drake's context only when a query of Drake's needs them (overlapping cores,
        a touching pair's gradient): a SetPositions costs more than measuring every pair."""
        self._positions[index] = value
        self._stale = True

    def _context(self):
        if self._stale:
            self.plant.SetPositions(self.plant_context, self._positions)
            self._stale = False
        return self.plant_context

    def clearances(self, q: np.ndarray | None = None, nearest: int | None = None) -> Clearances:
        """Every arm pair within the influence distance at q (default: the configuration set last), or
        only the `nearest` closest of them, closest first."""
        if q is not None:
            self.set_arm(q)
        body_poses = self._body_poses()
        poses = distance.geometry_poses(body_poses, self._posed_by, self._in_body)
        kept, distances, witnesses, overlap = distance.pair_distances(poses, self._half, self._radius, self._disc,
                                                                      self._first, self._second, self.influence)
        a, b = self._first[kept], self._second[kept]
        for row in np.flatnonzero(overlap):
            distances[row], witnesses[row] = self._drake_pair(a[row], b[row])
        if nearest is not None:
            order = np.argsort(distances, kind="stable")[:nearest]
            a, b, distances, witnesses = a[order], b[order], distances[order], witnesses[order]
        gradient = kernels.pair_gradients(witnesses, np.concatenate((a, b)), self._slot, self._in_body, body_poses,
                                          self._joint_child, self._joint_origin_axis, self._moved_by)
        if not kernels.all_finite(gradient):
            for row in np.flatnonzero(~np.isfinite(gradient).all(axis=1)):
                gradient[row] = self._numeric_gradient(self._ids[a[row]], self._ids[b[row]])  # touching: no normal
        flip = self._slot[a] < 0  # name the arm geometry first
        faced = np.where(flip, a, b)
        return Clearances(np.where(flip, b, a), faced, distances, gradient, self._names, witnesses,
                          ~flip, self._in_body, poses, self._obstacle[faced])

    def handle_gap(self, q: np.ndarray) -> float:
        """m from the gripper to the lever handle with the arm at `q` and the rest as set last (0 when
        they overlap, inf beyond the influence distance): the filter's pairs leave this contact out."""
        positions = self._positions.copy()
        positions[self._arm_index] = q
        poses = distance.geometry_poses(kernels.body_poses(positions, *self._chain), self._posed_by, self._in_body)
        kept, distances, _, _ = distance.pair_distances(poses, self._half, self._radius, self._disc, self._gripper_rows,
                                                        self._handle_rows, self.influence)
        return max(float(distances.min()), 0.0) if len(kept) else math.inf

    def _drake_pair(self, a: int, b: int) -> tuple[float, np.ndarray]:
        """Drake's signed distance and witnesses (as pair_distances gives them) of geometry rows a, b."""
        query = self._query_port.Eval(self._context())
        pair = query.ComputeSignedDistancePairClosestPoints(self._ids[a], self._ids[b])
        if pair.id_A == self._ids[a]:
            return pair.distance, np.array([pair.p_ACa, pair.p_BCb, pair.nhat_BA_W])
        return pair.distance, np.array([pair.p_BCb, pair.p_ACa, -pair.nhat_BA_W])

    def _body_poses(self) -> np.ndarray:
        """World poses (bodies, 4, 4) of the arm's bodies and then the lever's, from the joints (Drake's
        own cost 40 us a call in conversions to Python)."""
        return kernels.body_poses(self._positions, *self._chain)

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


def _shapes(shapes: list, names: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Half sizes (G, 3), radii (G,) and disc radii (G,) of the geometries for safety.distance: a box's
    half width, depth and height; a capsule's (0, 0, half its length) about its Z axis, and its radius;
    a sphere's (0, 0, 0) and its radius; a cylinder's (0, 0, half its length) and its radius as a disc."""
    half, radius, disc = np.zeros((len(shapes), 3)), np.zeros(len(shapes)), np.zeros(len(shapes))
    for row, (shape, name) in enumerate(zip(shapes, names)):
        if isinstance(shape, Box):
            half[row] = np.array([shape.width(), shape.depth(), shape.height()]) / 2
        elif isinstance(shape, Capsule):
            half[row, 2], radius[row] = shape.length() / 2, shape.radius()
        elif isinstance(shape, Sphere):
            radius[row] = shape.radius()
        elif isinstance(shape, Cylinder):
            half[row, 2], disc[row] = shape.length() / 2, shape.radius()
        else:
            raise ValueError(f"collision geometry {name} is a {type(shape).__name__}: the safety model measures "
                             f"boxes, capsules, spheres and cylinders; make it one of those")
    return half, radius, disc
