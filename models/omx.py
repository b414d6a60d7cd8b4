"""Kinematics of the OpenManipulator-X: limits, DH forward kinematics, Jacobian, FABRIK IK.

Forward kinematics follows the DH table of the thesis (Table 3.2) with the exact values of the
chain in models/rig.xml: d1 = 0.017 + 0.0595, a2 = |(0.024, 0.128)| at the offset
atan2(0.024, 0.128), a3 = 0.124, a4 = 0.126, and joint 1's axis 0.012 m ahead of the base origin.
The DH z axes of joints 2-4 point along -Y of the ROBOTIS frames, so those joint angles enter the
table negated; the last alpha = -pi/2 turns the tool frame back to ROBOTIS's axes:
x along the gripper, y along the joints' axis, z "up" on the gripper.

Inverse kinematics: beta = joint 1 from the target's bearing, then FABRIK (thesis Algorithm 1)
on the planar chain joint 2 -> joint 3 -> joint 4 with the last link fixed by the pitch.
Pitch is the tool's angle below the horizontal: pitch = q2 + q3 + q4.
"""

from __future__ import annotations

import math

import numpy as np

from models import scene
from models.errors import InvalidValue


class UnreachableError(InvalidValue):
    """The asked-for tool pose cannot be reached within the joint limits."""


def _chain() -> tuple[float, float, float, float, float, float]:
    j1, j2, j3, j4 = (scene.joint_spec(name) for name in scene.ARM_JOINTS)
    _, tool = scene.site_offset(scene.TOOL_SITE)
    base_x = float(j1.origin[0])
    d1 = float(j1.origin[2] + j2.origin[2])
    upper_arm = j3.origin[[0, 2]]
    a2 = float(np.hypot(*upper_arm))
    offset = float(math.atan2(upper_arm[0], upper_arm[1]))  # upper arm's lean forward from vertical
    return base_x, d1, a2, offset, float(j4.origin[0]), float(tool[0])


BASE_X, D1, A2, UPPER_ARM_OFFSET, A3, A4 = _chain()
LOWER = np.array([scene.joint_spec(n).lower for n in scene.ARM_JOINTS])
UPPER = np.array([scene.joint_spec(n).upper for n in scene.ARM_JOINTS])
GRIPPER_RANGE = (scene.joint_spec("gripper_left").lower, scene.joint_spec("gripper_left").upper)
HOME = np.array([0.0, -1.05, 0.35, 0.70])  # ROBOTIS teleop "home"; the thesis's second initial pose
SERVO_SPEED = 4.8  # rad/s, the XM430's no-load speed in the ROBOTIS URDF (the filter's velocity limit too)

# the original's workspace for the tool point (FACTS §7): below a ceiling, between two cylinders about
# joint 1's axis; the safety filter keeps every command inside it
WORKSPACE_CEILING = 0.456  # m
WORKSPACE_INNER_RADIUS = 0.06  # m
WORKSPACE_OUTER_RADIUS = 0.386  # m

_REACH_TOL = 1e-6  # m, FABRIK's stopping tolerance
_VERIFY_TOL = 1e-5  # m, how far the solved pose may miss the target before it is refused


def within_limits(q: np.ndarray, margin: float = 0.0) -> bool:
    q = np.asarray(q, dtype=float)
    return bool(np.all(q >= LOWER + margin) and np.all(q <= UPPER - margin))


def tool_radius_and_ahead(q: np.ndarray) -> tuple[float, float, float]:
    """(distance of the tool point from joint 1's axis, how far it lies ahead of the axis in the direction
    joint 1 faces (negative behind it), its height), m."""
    x, y, z = tool_point_jacobian(q)[0]
    ahead = (x - BASE_X) * math.cos(float(q[0])) + y * math.sin(float(q[0]))
    return math.hypot(x - BASE_X, y), ahead, z


def tool_in_workspace(q: np.ndarray, margin: float = 0.0) -> bool:
    """The tool point at q inside the workspace by `margin` (m), and in front of joint 1's axis (an arm
    leaning back over its base has its tool behind the axis: the way back out crosses the inner cylinder)."""
    r, ahead, z = tool_radius_and_ahead(q)
    return (z <= WORKSPACE_CEILING - margin and WORKSPACE_INNER_RADIUS + margin <= r <= WORKSPACE_OUTER_RADIUS - margin
            and ahead > 0)


def _dh(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    return np.array([
        [ct, -st * ca, st * sa, a * ct],
        [st, ct * ca, -ct * sa, a * st],
        [0.0, sa, ca, d],
        [0.0, 0.0, 0.0, 1.0],
    ])


def _dh_rows(q: np.ndarray) -> list[tuple[float, float, float, float]]:
    q1, q2, q3, q4 = q
    half_pi = math.pi / 2
    return [
        (q1, D1, 0.0, half_pi),
        (half_pi - UPPER_ARM_OFFSET - q2, 0.0, A2, 0.0),
        (-(half_pi - UPPER_ARM_OFFSET) - q3, 0.0, A3, 0.0),
        (-q4, 0.0, A4, -half_pi),
    ]


def joint_frames(q: np.ndarray) -> list[np.ndarray]:
    """World transforms of the DH frames 0 (joint 1) ... 4 (tool)."""
    frame = np.eye(4)
    frame[0, 3] = BASE_X
    frames = [frame]
    for row in _dh_rows(np.asarray(q, dtype=float)):
        frame = frame @ _dh(*row)
        frames.append(frame)
    return frames


def forward_kinematics(q: np.ndarray) -> np.ndarray:
    """4x4 transform of the tool frame (0.126 m past joint 4) in the world frame."""
    return joint_frames(q)[-1]


def tool_pitch(q: np.ndarray) -> float:
    return float(q[1] + q[2] + q[3])


def jacobian(q: np.ndarray) -> np.ndarray:
    """Geometric Jacobian (6x4) of the tool frame origin: rows vx vy vz wx wy wz, world frame."""
    frames = joint_frames(q)
    signs = np.array([1.0, -1.0, -1.0, -1.0])[:, None]  # DH angle = sign * q (see _dh_rows)
    axes = signs * np.array([frame[:3, 2] for frame in frames[:4]])
    arms = frames[-1][:3, 3] - np.array([frame[:3, 3] for frame in frames[:4]])
    return np.vstack([cross_rows(axes, arms).T, axes.T])


def tool_point_jacobian(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The tool point (world, m) and its translational Jacobian (3x4), in closed form: joints 2-4
    move it in the vertical plane joint 1 turns, by the link angles of _dh_rows (elevations
    pi/2 - offset - q2, -(q2 + q3) and -(q2 + q3 + q4)). The safety filter's hot path."""
    q1, q2, q3, q4 = (float(v) for v in q)
    elevations = (math.pi / 2 - UPPER_ARM_OFFSET - q2, -(q2 + q3), -(q2 + q3 + q4))
    links = (A2, A3, A4)
    out = [a * math.cos(e) for a, e in zip(links, elevations)]  # each link's reach out from joint 1's axis
    up = [a * math.sin(e) for a, e in zip(links, elevations)]
    reach, c1, s1 = sum(out), math.cos(q1), math.sin(q1)
    point = np.array([BASE_X + reach * c1, reach * s1, D1 + sum(up)])
    jac = np.zeros((3, 4))
    jac[:, 0] = (-reach * s1, reach * c1, 0.0)
    for joint in (1, 2, 3):  # joint j turns link j and every link after it; its angle enters with a minus
        d_reach, d_up = sum(up[joint - 1:]), -sum(out[joint - 1:])
        jac[:, joint] = (d_reach * c1, d_reach * s1, d_up)
    return point, jac


def cross_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross products of (P, 3) arrays (numpy's np.cross is slow on small inputs): with the
    columns repeated, component i of a x b is a[i+1] b[i+2] - a[i+2] b[i+1] in four slices."""
    a, b = np.concatenate([a, a], axis=1), np.concatenate([b, b], axis=1)
    return a[:, 1:4] * b[:, 2:5] - a[:, 2:5] * b[:, 1:4]


def inverse_kinematics(position: np.ndarray, pitch: float, seed: np.ndarray | None = None) -> np.ndarray:
    """Joint angles that put the tool point at `position` (world, m) with `pitch` (rad, down positive).

    Raises UnreachableError if the target is out of reach or every solution breaks a joint limit.
    Of the elbow-up and elbow-down solutions the one nearest `seed` (default: home) is returned.
    """
    x, y, z = np.asarray(position, dtype=float)
    seed = HOME if seed is None else np.asarray(seed, dtype=float)
    radial = math.hypot(x - BASE_X, y)
    bearing = math.atan2(y, x - BASE_X) if radial > 1e-9 else float(seed[0])
    shoulder = np.array([0.0, D1])
    candidates, reaches = [], []
    # facing the target, or turned half round and leaning back over the base
    for beta, r in ((bearing, radial), (_wrap(bearing + math.pi), -radial)):
        wrist = np.array([r - A4 * math.cos(pitch), z + A4 * math.sin(pitch)])
        reach = float(np.linalg.norm(wrist - shoulder))
        reaches.append(reach)
        if reach > A2 + A3 or reach < abs(A2 - A3):
            continue
        elbow = _fabrik_elbow(shoulder, wrist)
        for elbow_point in (elbow, _mirror(elbow, shoulder, wrist)):
            q = _planar_angles(beta, shoulder, elbow_point, wrist, pitch)
            if within_limits(q):
                candidates.append(q)
    if not candidates and all(r > A2 + A3 or r < abs(A2 - A3) for r in reaches):
        raise UnreachableError(
            f"tool target {np.round(position, 4).tolist()} at pitch {pitch:.3f} rad is out of reach "
            f"(wrist {min(reaches):.4f} m from the shoulder; the arm spans {abs(A2 - A3):.4f}-{A2 + A3:.4f} m)")
    if not candidates:
        raise UnreachableError(
            f"tool target {np.round(position, 4).tolist()} at pitch {pitch:.3f} rad needs joint angles "
            f"outside the limits {LOWER.round(3).tolist()} .. {UPPER.round(3).tolist()}")
    best = min(candidates, key=lambda q: float(np.sum((q - seed) ** 2)))
    _verify(best, position, pitch)
    return best


def _fabrik_elbow(shoulder: np.ndarray, wrist: np.ndarray, iterations: int = 100) -> np.ndarray:
    """FABRIK (thesis Algorithm 1) on the chain shoulder -> elbow -> wrist; returns the elbow.
    In plain floats: on 2-vectors numpy's per-call overhead made this the scripted expert's cost."""
    (sx, sz), (wx, wz) = (float(v) for v in shoulder), (float(v) for v in wrist)
    # start elbow-up: the upper arm raised, as the OMX stands
    ex, ez = sx, sz + A2
    length = math.hypot(wx - ex, wz - ez)
    tx, tz = ex + A3 * (wx - ex) / length, ez + A3 * (wz - ez) / length
    for _ in range(iterations):
        if math.hypot(tx - wx, tz - wz) <= _REACH_TOL:
            break
        tx, tz = wx, wz  # forward reaching: end effector to the target
        lam = A3 / math.hypot(tx - ex, tz - ez)
        ex, ez = (1 - lam) * tx + lam * ex, (1 - lam) * tz + lam * ez
        # (the root would move next; backward reaching puts it straight back in place)
        lam = A2 / math.hypot(ex - sx, ez - sz)
        ex, ez = (1 - lam) * sx + lam * ex, (1 - lam) * sz + lam * ez
        lam = A3 / math.hypot(tx - ex, tz - ez)
        tx, tz = (1 - lam) * ex + lam * tx, (1 - lam) * ez + lam * tz
    return np.array([ex, ez])


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _mirror(point: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Reflect `point` across the line through a and b (the other elbow solution)."""
    direction = _unit(b - a)
    foot = a + direction * float(np.dot(point - a, direction))
    return 2 * foot - point


def _planar_angles(beta: float, shoulder: np.ndarray, elbow: np.ndarray, wrist: np.ndarray,
                   pitch: float) -> np.ndarray:
    upper = math.atan2(*(elbow - shoulder)[::-1])  # angle above the horizontal
    fore = math.atan2(*(wrist - elbow)[::-1])
    q2 = _wrap((math.pi / 2 - UPPER_ARM_OFFSET) - upper)
    q3 = _wrap(upper - fore - (math.pi / 2 - UPPER_ARM_OFFSET))
    q4 = pitch - q2 - q3
    return np.array([beta, q2, q3, q4])


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def _verify(q: np.ndarray, position: np.ndarray, pitch: float) -> None:
    reached = forward_kinematics(q)[:3, 3]
    miss = float(np.linalg.norm(reached - position))
    if miss > _VERIFY_TOL or abs(tool_pitch(q) - pitch) > 1e-6:
        raise UnreachableError(
            f"inverse kinematics missed the target {np.round(position, 4).tolist()} by {miss * 1000:.3f} mm")
