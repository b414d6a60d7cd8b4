"""Signed distances between the rig's collision shapes, boxes and capsules, compiled with numba.

Drake's pairwise query cost a filter call more to read into arrays (pybind, ~10 us a pair) than to
run. Here GJK (Gilbert, Johnson and Keerthi 1988) runs on each pair's cores, a box or a capsule's
segment, and the capsules' radii come off after, as they do in Drake. A shape is its half sizes in
its own frame: a box's three, a capsule's (0, 0, half its length) with its radius apart. Pairs whose
cores overlap get no answer here: the safety model asks Drake for those.
"""

from __future__ import annotations

import numba
import numpy as np

compiled = numba.njit(cache=True)
MAX_ITERATIONS = 64  # GJK ends in far fewer on boxes and segments (it is exact on polytopes)
CONVERGED = 1e-12  # relative: the closest point found is within this share of the distance
CORES_TOUCH = 1e-9  # m: cores closer than this overlap, for all the normal they give
# per face of a tetrahedron, its three vertices and the vertex opposite
FACES = np.array([[0, 1, 2, 3], [0, 1, 3, 2], [0, 2, 3, 1], [1, 2, 3, 0]])


@compiled
def geometry_poses(body_poses, body_of, in_body):
    """World poses (G, 4, 4) of the geometries, each on its body (`body_of`; -1: the world)."""
    poses = np.empty_like(in_body)
    for g in range(in_body.shape[0]):
        if body_of[g] < 0:
            poses[g] = in_body[g]
            continue
        body = body_poses[body_of[g]]
        for i in range(4):
            for j in range(4):
                poses[g, i, j] = (body[i, 0] * in_body[g, 0, j] + body[i, 1] * in_body[g, 1, j]
                                  + body[i, 2] * in_body[g, 2, j] + body[i, 3] * in_body[g, 3, j])
    return poses


@compiled
def pair_distances(poses, half, radius, first, second, influence):
    """The candidate pairs (first[p], second[p], rows of `poses`, `half`, `radius`) within `influence`
    (m): their indices into the candidates, signed distances, and per pair as Drake gives them the
    closest point of its first geometry in that geometry's frame, of its second in its own, and the
    unit normal from the second to the first in the world (K, 3, 3); and whether the cores overlap
    (then the distance and points are not worked out)."""
    count = first.shape[0]
    kept = np.empty(count, dtype=np.int64)
    distance = np.empty(count)
    witnesses = np.empty((count, 3, 3))
    overlap = np.zeros(count, dtype=np.bool_)
    on_a, on_b = np.empty(3), np.empty(3)
    found = 0
    for p in range(count):
        a, b = first[p], second[p]
        reach = _bounding_radius(half[a], radius[a]) + _bounding_radius(half[b], radius[b]) + influence
        centres = poses[a, :3, 3] - poses[b, :3, 3]
        if _dot(centres, centres) > reach * reach:
            continue
        if not core_closest_points(poses[a], half[a], poses[b], half[b], on_a, on_b):
            kept[found], distance[found], overlap[found] = p, -np.inf, True
            found += 1
            continue
        gap = on_a - on_b
        core = np.sqrt(_dot(gap, gap))
        signed = core - radius[a] - radius[b]
        if signed > influence:
            continue
        normal = gap / core
        kept[found], distance[found] = p, signed
        _to_frame(poses[a], on_a - radius[a] * normal, witnesses[found, 0])
        _to_frame(poses[b], on_b + radius[b] * normal, witnesses[found, 1])
        witnesses[found, 2] = normal
        found += 1
    return kept[:found], distance[:found], witnesses[:found], overlap[:found]


@compiled
def core_closest_points(pose_a, half_a, pose_b, half_b, on_a, on_b):
    """GJK on two cores (a box, a segment or a point: `half` sizes about each pose): their closest
    points in the world into `on_a`, `on_b`; False when they overlap."""
    simplex, from_a, from_b = np.empty((4, 3)), np.empty((4, 3)), np.empty((4, 3))
    weights = np.empty(4)
    direction = pose_a[:3, 3] - pose_b[:3, 3]  # B towards A: A's nearest side faces the other way
    _support(pose_a, half_a, -direction, from_a[0])
    _support(pose_b, half_b, direction, from_b[0])
    simplex[0] = from_a[0] - from_b[0]
    weights[0] = 1.0
    vertices = 1
    closest = simplex[0].copy()
    point_a, point_b = np.empty(3), np.empty(3)
    for _ in range(MAX_ITERATIONS):
        squared = _dot(closest, closest)
        if squared < CORES_TOUCH * CORES_TOUCH:
            return False
        _support(pose_a, half_a, -closest, point_a)
        _support(pose_b, half_b, closest, point_b)
        new = point_a - point_b
        if squared - _dot(closest, new) <= CONVERGED * squared or _in_simplex(simplex, vertices, new):
            break
        simplex[vertices], from_a[vertices], from_b[vertices] = new, point_a, point_b
        vertices += 1
        if not _nearest_on_simplex(simplex, vertices, weights):
            return False  # the origin is inside: the cores overlap
        vertices = _keep_weighted(simplex, from_a, from_b, weights, vertices)
        closest[:] = 0.0
        for i in range(vertices):
            closest += weights[i] * simplex[i]
    on_a[:] = 0.0
    on_b[:] = 0.0
    for i in range(vertices):
        on_a += weights[i] * from_a[i]
        on_b += weights[i] * from_b[i]
    return True


@compiled
def _bounding_radius(half, radius):
    return np.sqrt(_dot(half, half)) + radius


@compiled
def _support(pose, half, direction, out):
    """The core's point farthest along `direction` (world), in the world."""
    for i in range(3):
        out[i] = pose[i, 3]
    for k in range(3):
        along = pose[0, k] * direction[0] + pose[1, k] * direction[1] + pose[2, k] * direction[2]
        corner = half[k] if along >= 0.0 else -half[k]
        for i in range(3):
            out[i] += pose[i, k] * corner


@compiled
def _to_frame(pose, point, out):
    """A world point in the frame `pose` places."""
    for k in range(3):
        out[k] = 0.0
        for i in range(3):
            out[k] += pose[i, k] * (point[i] - pose[i, 3])


@compiled
def _in_simplex(simplex, vertices, point):
    for i in range(vertices):
        if (simplex[i, 0] == point[0] and simplex[i, 1] == point[1]
                and simplex[i, 2] == point[2]):
            return True
    return False


@compiled
def _nearest_on_simplex(simplex, vertices, weights):
    """Barycentric weights (into `weights`) of the simplex's point nearest the origin; False when the
    origin lies inside a tetrahedron."""
    weights[:] = 0.0
    if vertices == 1:
        weights[0] = 1.0
    elif vertices == 2:
        weights[0], weights[1] = _on_segment(simplex[0], simplex[1])
    elif vertices == 3:
        weights[0], weights[1], weights[2] = _on_triangle(simplex[0], simplex[1], simplex[2])
    else:
        return _on_tetrahedron(simplex, weights)
    return True


@compiled
def _on_segment(a, b):
    ab = b - a
    length = _dot(ab, ab)
    t = -_dot(a, ab) / length if length > 0.0 else 0.0
    if t <= 0.0:
        return 1.0, 0.0
    if t >= 1.0:
        return 0.0, 1.0
    return 1.0 - t, t


@compiled
def _on_triangle(a, b, c):
    """Weights of the point of triangle abc nearest the origin, by its Voronoi regions (Ericson,
    Real-Time Collision Detection, 5.1.5)."""
    ab, ac = b - a, c - a
    d1, d2 = -_dot(ab, a), -_dot(ac, a)
    if d1 <= 0.0 and d2 <= 0.0:
        return 1.0, 0.0, 0.0
    d3, d4 = -_dot(ab, b), -_dot(ac, b)
    if d3 >= 0.0 and d4 <= d3:
        return 0.0, 1.0, 0.0
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        t = d1 / (d1 - d3)
        return 1.0 - t, t, 0.0
    d5, d6 = -_dot(ab, c), -_dot(ac, c)
    if d6 >= 0.0 and d5 <= d6:
        return 0.0, 0.0, 1.0
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        t = d2 / (d2 - d6)
        return 1.0 - t, 0.0, t
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and d4 - d3 >= 0.0 and d5 - d6 >= 0.0:
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return 0.0, 1.0 - t, t
    area = va + vb + vc
    if area <= 0.0:  # a degenerate triangle: its nearest edge
        return _on_edges(a, b, c)
    v, w = vb / area, vc / area
    return 1.0 - v - w, v, w


@compiled
def _on_edges(a, b, c):
    best, weights = np.inf, (1.0, 0.0, 0.0)
    for edge in range(3):
        p, q = (a, b) if edge == 0 else (a, c) if edge == 1 else (b, c)
        s, t = _on_segment(p, q)
        point = s * p + t * q
        if _dot(point, point) < best:
            best = _dot(point, point)
            weights = (s, t, 0.0) if edge == 0 else (s, 0.0, t) if edge == 1 else (0.0, s, t)
    return weights


@compiled
def _on_tetrahedron(simplex, weights):
    """The nearest point on the faces the origin lies outside of; False if it lies outside none
    (inside). A face of a flat tetrahedron counts as one the origin lies outside of."""
    best = np.inf
    for f in range(4):
        i, j, k, opposite = FACES[f, 0], FACES[f, 1], FACES[f, 2], FACES[f, 3]
        normal = _cross(simplex[j] - simplex[i], simplex[k] - simplex[i])
        origin_side = -_dot(simplex[i], normal)
        other = simplex[opposite] - simplex[i]
        opposite_side = _dot(other, normal)
        flat = abs(opposite_side) <= 1e-12 * np.sqrt(_dot(normal, normal) * _dot(other, other))
        if not flat and origin_side * opposite_side >= 0.0:
            continue
        s, t, u = _on_triangle(simplex[i], simplex[j], simplex[k])
        point = s * simplex[i] + t * simplex[j] + u * simplex[k]
        if _dot(point, point) < best:
            best = _dot(point, point)
            weights[:] = 0.0
            weights[i], weights[j], weights[k] = s, t, u
    return best < np.inf


@compiled
def _keep_weighted(simplex, from_a, from_b, weights, vertices):
    """Drop the vertices of weight 0 (the nearest point lies on the others); the count kept."""
    kept = 0
    for i in range(vertices):
        if weights[i] > 0.0:
            simplex[kept] = simplex[i]
            from_a[kept] = from_a[i]
            from_b[kept] = from_b[i]
            weights[kept] = weights[i]
            kept += 1
    return kept


@compiled
def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@compiled
def _cross(a, b):
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])
