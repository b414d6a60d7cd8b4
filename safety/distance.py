"""Signed distances between the rig's collision shapes, compiled with numba.

Drake's pairwise query cost a filter call more to read into arrays (pybind, ~10 us a pair) than to
run, and it put some box pairs of the arm up to 27 mm farther apart than they are. Here GJK
(Gilbert, Johnson and Keerthi 1988) runs on each pair's cores, a box, a capsule's or a sphere's
segment or point, or a cylinder's segment swept by a disc, and the round shapes' radii come off
after, as they do in Drake. A shape is its half sizes in its own frame (a box's three, the others'
(0, 0, half their length)), its radius apart and its disc's radius (a cylinder's; 0 for the rest).
Pairs whose cores overlap get no answer here: the safety model asks Drake for those.
"""

from __future__ import annotations

import numpy as np

from models.compiled_cache import drop_unreadable
from safety.kernels import compiled, pose_product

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
        poses[g] = pose_product(body_poses[body_of[g]], in_body[g])
    return poses


@compiled
def pair_distances(poses, half, radius, disc, first, second, influence):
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
    bound = np.empty(half.shape[0])  # the radius of a sphere about each geometry's centre holding it
    for g in range(half.shape[0]):
        bound[g] = np.sqrt(half[g, 0] ** 2 + half[g, 1] ** 2 + half[g, 2] ** 2) + radius[g] + disc[g]
    scratch, weights = np.empty((SCRATCH_ROWS, 3)), np.empty(4)
    on_a, on_b, normal = scratch[ON_A], scratch[ON_B], scratch[NORMAL]
    found = 0
    for p in range(count):
        a, b = first[p], second[p]
        reach = bound[a] + bound[b] + influence
        if ((poses[a, 0, 3] - poses[b, 0, 3]) ** 2 + (poses[a, 1, 3] - poses[b, 1, 3]) ** 2
                + (poses[a, 2, 3] - poses[b, 2, 3]) ** 2 > reach * reach):
            continue
        separate = _core_closest_points(poses[a], half[a], disc[a], poses[b], half[b], disc[b], scratch, weights)
        core = np.sqrt((on_a[0] - on_b[0]) ** 2 + (on_a[1] - on_b[1]) ** 2 + (on_a[2] - on_b[2]) ** 2) if separate else 0.0
        if core < CORES_TOUCH:  # overlapping, or a round core GJK left touching the other: no normal to give
            kept[found], distance[found], overlap[found] = p, -np.inf, True
            found += 1
            continue
        signed = core - radius[a] - radius[b]
        if signed > influence:
            continue
        for i in range(3):
            normal[i] = (on_a[i] - on_b[i]) / core
            on_a[i] -= radius[a] * normal[i]
            on_b[i] += radius[b] * normal[i]
        kept[found], distance[found] = p, signed
        _to_frame(poses[a], on_a, witnesses[found, 0])
        _to_frame(poses[b], on_b, witnesses[found, 1])
        witnesses[found, 2] = normal
        found += 1
    return kept[:found], distance[:found], witnesses[:found], overlap[:found]


# rows of the scratch array: the two closest points, the normal, the point of the simplex nearest the
# origin, the two new support points, and the simplex's four vertices with the points of A and of B
# they come from
ON_A, ON_B, NORMAL, CLOSEST, POINT_A, POINT_B, SIMPLEX, FROM_A, FROM_B = 0, 1, 2, 3, 4, 5, 6, 10, 14
SCRATCH_ROWS = 18


@compiled
def _core_closest_points(pose_a, half_a, disc_a, pose_b, half_b, disc_b, scratch, weights):
    """GJK on two cores (a box, a segment or a point: `half` sizes about each pose, swept by a disc of
    radius `disc` in its xy plane): their closest points in the world into scratch[ON_A],
    scratch[ON_B]; False when they overlap. `weights` (4,) holds the nearest point's barycentric
    weights on the simplex."""
    simplex, from_a, from_b = scratch[SIMPLEX:SIMPLEX + 4], scratch[FROM_A:FROM_A + 4], scratch[FROM_B:FROM_B + 4]
    closest, point_a, point_b = scratch[CLOSEST], scratch[POINT_A], scratch[POINT_B]
    for i in range(3):
        closest[i] = pose_a[i, 3] - pose_b[i, 3]  # B towards A: A's nearest side faces the other way
    _support(pose_a, half_a, disc_a, closest, -1.0, from_a[0])
    _support(pose_b, half_b, disc_b, closest, 1.0, from_b[0])
    for i in range(3):
        simplex[0, i] = from_a[0, i] - from_b[0, i]
        closest[i] = simplex[0, i]
    weights[0] = 1.0
    vertices = 1
    for _ in range(MAX_ITERATIONS):
        squared = _dot(closest, closest)
        if squared < CORES_TOUCH * CORES_TOUCH:
            return False
        _support(pose_a, half_a, disc_a, closest, -1.0, point_a)
        _support(pose_b, half_b, disc_b, closest, 1.0, point_b)
        gain = squared
        for i in range(3):
            gain -= closest[i] * (point_a[i] - point_b[i])
        if gain <= CONVERGED * squared or _in_simplex(simplex, vertices, point_a, point_b):
            break
        for i in range(3):
            simplex[vertices, i] = point_a[i] - point_b[i]
            from_a[vertices, i], from_b[vertices, i] = point_a[i], point_b[i]
        vertices += 1
        if not _nearest_on_simplex(simplex, vertices, weights):
            return False  # the origin is inside: the cores overlap
        vertices = _keep_weighted(simplex, from_a, from_b, weights, vertices)
        for i in range(3):
            closest[i] = 0.0
            for v in range(vertices):
                closest[i] += weights[v] * simplex[v, i]
    for i in range(3):
        scratch[ON_A, i], scratch[ON_B, i] = 0.0, 0.0
        for v in range(vertices):
            scratch[ON_A, i] += weights[v] * from_a[v, i]
            scratch[ON_B, i] += weights[v] * from_b[v, i]
    return True


@compiled
def _support(pose, half, disc, direction, sign, out):
    """The core's point farthest along sign x `direction` (world), in the world: the box's corner,
    and the disc's rim point farthest along the direction's part in the core's xy plane."""
    for i in range(3):
        out[i] = pose[i, 3]
    along_x, along_y = 0.0, 0.0
    for k in range(3):
        along = sign * (pose[0, k] * direction[0] + pose[1, k] * direction[1] + pose[2, k] * direction[2])
        corner = half[k] if along >= 0.0 else -half[k]
        for i in range(3):
            out[i] += pose[i, k] * corner
        if k == 0:
            along_x = along
        elif k == 1:
            along_y = along
    in_plane = np.sqrt(along_x * along_x + along_y * along_y)
    if disc > 0.0 and in_plane > 0.0:
        for i in range(3):
            out[i] += disc * (pose[i, 0] * along_x + pose[i, 1] * along_y) / in_plane


@compiled
def _to_frame(pose, point, out):
    """A world point in the frame `pose` places."""
    for k in range(3):
        out[k] = 0.0
        for i in range(3):
            out[k] += pose[i, k] * (point[i] - pose[i, 3])


@compiled
def _in_simplex(simplex, vertices, point_a, point_b):
    """Whether point_a - point_b is a vertex already (support points come out bit for bit the same)."""
    for v in range(vertices):
        if (simplex[v, 0] == point_a[0] - point_b[0] and simplex[v, 1] == point_a[1] - point_b[1]
                and simplex[v, 2] == point_a[2] - point_b[2]):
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
        weights[0], weights[1] = _on_segment(simplex, 0, 1)
    elif vertices == 3:
        weights[0], weights[1], weights[2] = _on_triangle(simplex, 0, 1, 2)
    else:
        return _on_tetrahedron(simplex, weights)
    return True


@compiled
def _on_segment(simplex, i, j):
    """Weights of the point of segment ij of the simplex nearest the origin."""
    aa, ab, bb = _dot(simplex[i], simplex[i]), _dot(simplex[i], simplex[j]), _dot(simplex[j], simplex[j])
    length = aa - 2.0 * ab + bb
    t = (aa - ab) / length if length > 0.0 else 0.0
    if t <= 0.0:
        return 1.0, 0.0
    if t >= 1.0:
        return 0.0, 1.0
    return 1.0 - t, t


@compiled
def _on_triangle(simplex, i, j, k):
    """Weights of the point of triangle ijk (a, b, c) of the simplex nearest the origin, by its Voronoi
    regions (Ericson, Real-Time Collision Detection, 5.1.5), from the vertices' dot products."""
    a, b, c = simplex[i], simplex[j], simplex[k]
    aa, ab, ac, bb, bc = _dot(a, a), _dot(a, b), _dot(a, c), _dot(b, b), _dot(b, c)
    d1, d2 = aa - ab, aa - ac  # (b - a) . (0 - a), (c - a) . (0 - a)
    if d1 <= 0.0 and d2 <= 0.0:
        return 1.0, 0.0, 0.0
    d3, d4 = ab - bb, ab - bc  # the same from b
    if d3 >= 0.0 and d4 <= d3:
        return 0.0, 1.0, 0.0
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        t = d1 / (d1 - d3) if d1 - d3 > 0.0 else 0.0  # a and b the same point: a
        return 1.0 - t, t, 0.0
    d5, d6 = ac - bc, ac - _dot(c, c)  # and from c
    if d6 >= 0.0 and d5 <= d6:
        return 0.0, 0.0, 1.0
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        t = d2 / (d2 - d6) if d2 - d6 > 0.0 else 0.0
        return 1.0 - t, 0.0, t
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and d4 - d3 >= 0.0 and d5 - d6 >= 0.0:
        span = (d4 - d3) + (d5 - d6)
        t = (d4 - d3) / span if span > 0.0 else 0.0
        return 0.0, 1.0 - t, t
    area = va + vb + vc
    if area <= 0.0:  # a degenerate triangle: its nearest edge
        return _on_edges(simplex, i, j, k)
    v, w = vb / area, vc / area
    return 1.0 - v - w, v, w


@compiled
def _on_edges(simplex, i, j, k):
    best, weights = np.inf, (1.0, 0.0, 0.0)
    for edge in range(3):
        p, q = (i, j) if edge == 0 else (i, k) if edge == 1 else (j, k)
        s, t = _on_segment(simplex, p, q)
        squared = _squared_norm(simplex, p, q, -1, s, t, 0.0)
        if squared < best:
            best = squared
            weights = (s, t, 0.0) if edge == 0 else (s, 0.0, t) if edge == 1 else (0.0, s, t)
    return weights


@compiled
def _on_tetrahedron(simplex, weights):
    """The nearest point on the faces the origin lies outside of; False if it lies outside none
    (inside). A face of a flat tetrahedron counts as one the origin lies outside of."""
    best = np.inf
    for f in range(4):
        i, j, k, opposite = FACES[f, 0], FACES[f, 1], FACES[f, 2], FACES[f, 3]
        u0, u1, u2 = simplex[j, 0] - simplex[i, 0], simplex[j, 1] - simplex[i, 1], simplex[j, 2] - simplex[i, 2]
        w0, w1, w2 = simplex[k, 0] - simplex[i, 0], simplex[k, 1] - simplex[i, 1], simplex[k, 2] - simplex[i, 2]
        n0, n1, n2 = u1 * w2 - u2 * w1, u2 * w0 - u0 * w2, u0 * w1 - u1 * w0  # the face's normal
        o0, o1, o2 = (simplex[opposite, 0] - simplex[i, 0], simplex[opposite, 1] - simplex[i, 1],
                      simplex[opposite, 2] - simplex[i, 2])
        origin_side = -(simplex[i, 0] * n0 + simplex[i, 1] * n1 + simplex[i, 2] * n2)
        opposite_side = o0 * n0 + o1 * n1 + o2 * n2
        flat = opposite_side ** 2 <= 1e-24 * (n0 * n0 + n1 * n1 + n2 * n2) * (o0 * o0 + o1 * o1 + o2 * o2)
        if not flat and origin_side * opposite_side >= 0.0:
            continue
        s, t, u = _on_triangle(simplex, i, j, k)
        squared = _squared_norm(simplex, i, j, k, s, t, u)
        if squared < best:
            best = squared
            weights[:] = 0.0
            weights[i], weights[j], weights[k] = s, t, u
    return best < np.inf


@compiled
def _squared_norm(simplex, i, j, k, s, t, u):
    """|s v_i + t v_j + u v_k|^2 (k = -1: without the third)."""
    total = 0.0
    for c in range(3):
        value = s * simplex[i, c] + t * simplex[j, c] + (u * simplex[k, c] if k >= 0 else 0.0)
        total += value * value
    return total


@compiled
def _keep_weighted(simplex, from_a, from_b, weights, vertices):
    """Drop the vertices of weight 0 (the nearest point lies on the others); the count kept."""
    kept = 0
    for v in range(vertices):
        if weights[v] > 0.0:
            for i in range(3):
                simplex[kept, i], from_a[kept, i], from_b[kept, i] = simplex[v, i], from_a[v, i], from_b[v, i]
            weights[kept] = weights[v]
            kept += 1
    return kept


@compiled
def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


drop_unreadable(globals())  # a damaged cache of the functions above is compiled again, not a failure
