"""The safety filter's per-step arithmetic, compiled with numba.

Every NumPy call on the filter's few-element arrays costs microseconds of Python around
nanoseconds of arithmetic, and one filter step made several hundred of them: most of the step, far
more than Drake's distance query. Here each piece is one compiled loop. Compiled on first use and
cached beside this file (the cache is rebuilt when the code changes).
"""

from __future__ import annotations

import numba
import numpy as np

from models.compiled_cache import drop_unreadable

compiled = numba.njit(cache=True)
WELD, REVOLUTE, PRISMATIC = 0, 1, 2  # joint kinds of body_poses


@compiled
def pair_gradients(witnesses, geometry, slot, in_body, body_poses, joint_child, joint_origin_axis, moved_by):
    """n . (J_A(p_A) - J_B(p_B)) for P pairs, (P, joints). `witnesses` (P, 3, 3) is per pair the
    closest point of A and of B, each in its geometry's frame, and n_BA in the world; `geometry` (2P,)
    the rows of the pairs' A geometries, then of their B geometries, `slot` each geometry row's arm
    body (-1: the scene, moved by no joint). The column of revolute joint j (axis w through o) at a
    world point p of a body it moves is w x (p - o), so n . column = n . (w x (p - o))."""
    count = witnesses.shape[0]
    joints = joint_child.shape[0]
    origins = np.empty((joints, 3))
    axes = np.empty((joints, 3))
    for j in range(joints):
        pose = body_poses[joint_child[j]]
        for i in range(3):
            origins[j, i] = pose[i, 3]
            axes[j, i] = 0.0
            for k in range(3):
                origins[j, i] += pose[i, k] * joint_origin_axis[j, k, 0]
                axes[j, i] += pose[i, k] * joint_origin_axis[j, k, 1]
    gradient = np.zeros((count, joints))
    for row in range(2 * count):
        body = slot[geometry[row]]
        if body < 0:
            continue
        pair, side = row % count, row // count
        sign = 1.0 if side == 0 else -1.0  # B's points move the distance the other way
        n = witnesses[pair, 2] * sign
        to_world = pose_product(body_poses[body], in_body[geometry[row]])
        p = np.empty(3)
        for i in range(3):
            p[i] = to_world[i, 3]
            for k in range(3):
                p[i] += to_world[i, k] * witnesses[pair, side, k]
        for j in range(joints):
            if moved_by[body, j] == 0.0:
                continue
            r = p - origins[j]
            w = axes[j]
            gradient[pair, j] += (n[0] * (w[1] * r[2] - w[2] * r[1]) + n[1] * (w[2] * r[0] - w[0] * r[2])
                                  + n[2] * (w[0] * r[1] - w[1] * r[0]))
    return gradient


@compiled
def required_clearance(distance, floor, recovery):
    """The distance each pair must keep at every step of the plan: its floor (d_safe and more), or, for
    a pair already inside it, where it is plus `recovery` of its shortfall."""
    kept = floor.copy()
    for p in range(distance.shape[0]):
        if distance[p] < floor[p]:
            kept[p] = distance[p] + recovery * (floor[p] - distance[p])
    return kept


@compiled
def plan_bounds(steps, active, q0, measured, lower, upper, margin, max_lag, step_bound, accel_bound, last_step,
                distance, floor, recovery, gradient, max_pairs, tool_margin, tool_gradient):
    """The plan's rows l <= A e <= u in the filter's row order: positions, increments, changes of
    increment, pair distances (max_pairs a step), tool point (its rows a step), over the active joints
    (m of them). (lower, upper, the pair rows' gradients (max_pairs, m; empty slots zero), the tool
    rows' (rows, m), whether a pair must regain clearance.) Every vector and gradient given is of all
    joints; `lower`, `upper` are the joint limits, `margin` kept inside them (setpoint_limits);
    `step_bound` the most a set point moves in a step."""
    m = active.shape[0]
    n = steps * m
    tool_rows = tool_margin.shape[0]
    limit_low, limit_high = setpoint_limits(q0, measured, lower, upper, margin)
    pair_low = required_clearance(distance, floor, recovery) - distance  # grad . e_k >= this
    pairs, tool = np.zeros((max_pairs, m)), np.empty((tool_rows, m))
    for i in range(m):
        pairs[:distance.shape[0], i] = gradient[:, active[i]]
        tool[:, i] = tool_gradient[:, active[i]]
    rows = 3 * n + steps * (max_pairs + tool_rows)
    low_rows, high_rows = np.empty(rows), np.full(rows, np.inf)
    for k in range(steps):
        for i in range(m):
            j = active[i]
            low = min(limit_low[j], q0[j]) - q0[j]
            high = max(limit_high[j], q0[j]) - q0[j]
            if k == 0:  # following error: q_1 within max_lag of the measured joints, or no farther than now
                lag = q0[j] - measured[j]
                low = max(low, min(-max_lag[j] - lag, 0.0))
                high = min(high, max(max_lag[j] - lag, 0.0))
            low_rows[k * m + i], high_rows[k * m + i] = low, high
            bound = 0.0 if k == steps - 1 else step_bound  # the plan ends stopped
            low_rows[n + k * m + i], high_rows[n + k * m + i] = -bound, bound
            first = last_step[j] if k == 0 else 0.0  # d_1 - d_0, d_0 the arm's present motion
            low_rows[2 * n + k * m + i], high_rows[2 * n + k * m + i] = first - accel_bound, first + accel_bound
        start = 3 * n + k * max_pairs
        for p in range(max_pairs):
            low_rows[start + p] = pair_low[p] if p < pair_low.shape[0] else -np.inf
        start = 3 * n + steps * max_pairs + k * tool_rows
        for t in range(tool_rows):
            low_rows[start + t] = min(0.0, tool_margin[t]) - tool_margin[t]
    demands_recovery = recovery > 0 and (distance < floor).any()
    return low_rows, high_rows, pairs, tool, demands_recovery


@compiled
def all_finite(values):
    for value in values.flat:
        if not np.isfinite(value):
            return False
    return True


@compiled
def any_below(values, chosen, bound):
    """Whether any of the `chosen` values is below `bound`."""
    for i in range(values.shape[0]):
        if chosen[i] and values[i] < bound:
            return True
    return False


@compiled
def outside_bounds(values, lower, upper, tolerance):
    """Whether a value lies outside its [lower, upper] by more than `tolerance` (a joint past its
    limit, a plan's row past its bound)."""
    for i in range(values.shape[0]):
        if values[i] < lower[i] - tolerance or values[i] > upper[i] + tolerance:
            return True
    return False


@compiled
def plan_values(offsets, steps, pairs, tool_gradient):
    """A @ offsets, row by row as the plan's rows are (see plan_bounds), from their structure:
    pair and tool rows of step k act on q_k - q_0 alone."""
    m = pairs.shape[1]
    n = steps * m
    max_pairs, tool_rows = pairs.shape[0], tool_gradient.shape[0]
    values = np.empty(3 * n + steps * (max_pairs + tool_rows))
    for k in range(steps):
        for i in range(m):
            r = k * m + i
            increment = offsets[r] - (offsets[r - m] if k > 0 else 0.0)
            before = (offsets[r - m] - (offsets[r - 2 * m] if k > 1 else 0.0)) if k > 0 else 0.0
            values[r], values[n + r], values[2 * n + r] = offsets[r], increment, increment - before
        _rows_on_step(values, 3 * n + k * max_pairs, pairs, offsets[k * m:(k + 1) * m])
        _rows_on_step(values, 3 * n + steps * max_pairs + k * tool_rows, tool_gradient, offsets[k * m:(k + 1) * m])
    return values


@compiled
def _rows_on_step(values, start, gradient, offset):
    for p in range(gradient.shape[0]):
        total = 0.0
        for i in range(offset.shape[0]):
            total += gradient[p, i] * offset[i]
        values[start + p] = total


@compiled
def plan_satisfied(offsets, steps, pairs, tool_gradient, lower, upper, tolerance):
    return not outside_bounds(plan_values(offsets, steps, pairs, tool_gradient), lower, upper, tolerance)


@compiled
def plan_matrix(template, steps, pairs, tool_gradient):
    """The plan's rows as a dense matrix A: the fixed template, with each step's pair and tool rows
    acting on that step's offsets."""
    m = pairs.shape[1]
    n = steps * m
    max_pairs, tool_rows = pairs.shape[0], tool_gradient.shape[0]
    A = template.copy()
    for k in range(steps):
        for p in range(max_pairs):
            A[3 * n + k * max_pairs + p, k * m:(k + 1) * m] = pairs[p]
        for t in range(tool_rows):
            A[3 * n + steps * max_pairs + k * tool_rows + t, k * m:(k + 1) * m] = tool_gradient[t]
    return A


@compiled
def stopping_plan(first, braking, steps):
    """`first` as the plan's first increment, then braking by `braking` a step down to rest: (the plan,
    steps x joints; whether it is at rest by its last step)."""
    joints = first.shape[0]
    plan = np.empty((steps, joints))
    stopped = True
    for k in range(steps):
        for j in range(joints):
            speed = max(abs(first[j]) - k * braking, 0.0)
            plan[k, j] = speed if first[j] > 0 else -speed
            if k == steps - 1 and speed != 0.0:
                stopped = False
    return plan, stopped


@compiled
def offsets_of(plan, active):
    """The QP's stacked offsets q_k - q_0 of the active joints from a plan of increments."""
    steps = plan.shape[0]
    m = active.shape[0]
    offsets = np.empty(steps * m)
    for i in range(m):
        total = 0.0
        for k in range(steps):
            total += plan[k, active[i]]
            offsets[k * m + i] = total
    return offsets


@compiled
def daqp_problem(pairs, tool_gradient, lower, upper, increment_scale, steps, unreachable_margin, infinity):
    """The plan's QP as DAQP takes it, in the scaled increments z (e = C z, e_k = sum over i <= k of
    z_i / s_i): (the rows of A C, upper, lower), the increment rows as DAQP's simple bounds first
    (scaled), then only the rows some plan within the increment bounds can bring to their bound (the
    others cannot bind, and DAQP's time grows with its rows), in the rows' order (plan_bounds); the
    change rows are always kept. Built from the rows' structure, as plan_values reads them."""
    m = pairs.shape[1]
    n = steps * m
    max_pairs, tool_rows = pairs.shape[0], tool_gradient.shape[0]
    reach = np.empty(n)  # |e_r| <= reach[r]: the increments' bounds summed up
    for r in range(n):
        reach[r] = upper[n + r] + (reach[r - m] if r >= m else 0.0)
    rows = 3 * n + steps * (max_pairs + tool_rows)
    product = np.empty((rows - n, n))  # each row zeroed as it is kept
    bound_upper, bound_lower = np.empty(rows), np.empty(rows)
    for r in range(n):
        bound_upper[r] = min(upper[n + r] * increment_scale[r], infinity)
        bound_lower[r] = max(lower[n + r] * increment_scale[r], -infinity)
    kept = 0
    for r in range(n):  # positions: e_r
        if _may_bind(lower[r], upper[r], reach[r], unreachable_margin):
            product[kept] = 0.0
            for before in range(r % m, r + 1, m):
                product[kept, before] = 1.0 / increment_scale[before]
            kept = _keep_bounds(bound_lower, bound_upper, n, kept, lower[r], upper[r], infinity)
    for r in range(n):  # changes of increment: z_r / s_r - z_(r-m) / s_(r-m)
        product[kept] = 0.0
        product[kept, r] = 1.0 / increment_scale[r]
        if r >= m:
            product[kept, r - m] = -1.0 / increment_scale[r - m]
        kept = _keep_bounds(bound_lower, bound_upper, n, kept, lower[2 * n + r], upper[2 * n + r], infinity)
    for gradient, start in ((pairs, 3 * n), (tool_gradient, 3 * n + steps * max_pairs)):
        count = gradient.shape[0]
        for k in range(steps):
            for p in range(count):
                r = start + k * count + p
                span = 0.0
                for i in range(m):
                    span += abs(gradient[p, i]) * reach[k * m + i]
                if not _may_bind(lower[r], upper[r], span, unreachable_margin):
                    continue
                product[kept] = 0.0
                for i in range(m):
                    for before in range(i, k * m + i + 1, m):
                        product[kept, before] = gradient[p, i] / increment_scale[before]
                kept = _keep_bounds(bound_lower, bound_upper, n, kept, lower[r], upper[r], infinity)
    return product[:kept], bound_upper[:n + kept], bound_lower[:n + kept]


@compiled
def _may_bind(low, high, span, margin):
    """Whether a row whose value lies within +-span can reach its bound [low, high]."""
    return low > -span - margin or high < span + margin


@compiled
def _keep_bounds(bound_lower, bound_upper, n, kept, low, high, infinity):
    """The bounds of the kept row after `kept` others (and the n simple bounds), clipped to DAQP's
    infinity: the count of kept rows with it."""
    bound_upper[n + kept] = min(high, infinity)
    bound_lower[n + kept] = max(low, -infinity)
    return kept + 1


@compiled
def setpoint_limits(q0, measured, lower, upper, margin):
    """(lower, upper) bounds for the set points q0: the margin inside each joint limit, and further in
    by how far a load (the lever, the floor) holds a joint past its set point toward that limit, so
    the joint itself keeps the margin off its end stop."""
    low, high = np.empty(q0.shape[0]), np.empty(q0.shape[0])
    for j in range(q0.shape[0]):
        low[j] = lower[j] + margin + max(q0[j] - measured[j], 0.0)
        high[j] = upper[j] - margin - max(measured[j] - q0[j], 0.0)
    return low, high


@compiled
def step_start(q0, measured, command, motion, duration, movable, lower, upper, margin, max_lag, speed, slack):
    """What a filter step starts from, every vector of all joints: (the command's increments on the
    joints it may move, the others held; the nominal, backed off the end stops; the arm's present
    motion over the step, d_0; each joint's max_lag for q_1). `motion` is the measured joint
    velocities, `speed` the most a set point moves in a step.

    A load that pushes a joint past its set point after the set point reached its limit holds the
    joint nearer its end stop than the margin: the nominal commands that set point back (at most at
    `speed`), and the other joints yield to the load, their set points going to where they are;
    while so pushed, no other set point may lead its joint by more than it does now (max_lag 0):
    the arm pushes no harder on whatever holds it."""
    joints = q0.shape[0]
    requested, last_step = np.zeros(joints), np.zeros(joints)
    for j in range(joints):
        if movable[j]:
            requested[j], last_step[j] = command[j], motion[j] * duration
    low, high = setpoint_limits(q0, measured, lower, upper, margin)
    nominal = requested.copy()
    pushed = np.zeros(joints, dtype=np.bool_)
    for j in range(joints):
        rise, fall = low[j] - q0[j], high[j] - q0[j]  # rise > 0: the set point must rise; fall < 0: fall
        pushed[j] = movable[j] and (rise > slack or fall < -slack)
        if pushed[j]:
            nominal[j] = max(nominal[j], min(rise, speed)) if rise > slack else nominal[j]
            nominal[j] = min(nominal[j], max(fall, -speed)) if fall < -slack else nominal[j]
    lags = np.full(joints, max_lag)
    if pushed.any():
        for j in range(joints):
            if not pushed[j]:
                lags[j] = 0.0
                if movable[j]:
                    nominal[j] = min(max(measured[j] - q0[j], -speed), speed)
    return requested, nominal, last_step, lags


@compiled
def quick_plan(nominal, last_step, speed, change, steps, active, pairs, tool_gradient, lower, upper, tolerance):
    """The nominal step, or failing that the nominal held to the velocity (`speed`, per joint) and
    acceleration (`change`) limits, each followed by the quickest stop, if it meets every row: (the
    plan, steps x joints; found). When no pair or position limit binds, the held nominal is the QP's
    own first step (the limits on d_1 are a box, and every later step wants the same direction)."""
    joints = nominal.shape[0]
    limited = np.empty(joints)
    for j in range(joints):
        limited[j] = min(max(min(max(nominal[j], last_step[j] - change), last_step[j] + change), -speed[j]), speed[j])
    differs = np.abs(limited - nominal).max()
    passes = differs <= 3 * tolerance  # a nominal that breaks a limit by more (of two clips) cannot pass
    tries = 2 if 0.0 < differs and passes else 1
    plan = np.zeros((steps, joints))
    for attempt in range(tries):
        first = nominal if attempt == 0 and passes else limited
        plan, stopped = stopping_plan(first, change, steps)
        if stopped and plan_satisfied(offsets_of(plan, active), steps, pairs, tool_gradient, lower, upper, tolerance):
            return plan, True
    return plan, False


@compiled
def tool_rows(q, chain, ceiling, inner_radius, outer_radius):
    """(margins h(q) >= 0 wanted, gradients dh/dq, 3 x 4) of the tool point's workspace: below the
    ceiling, outside the inner and inside the outer cylinder about joint 1's axis. `chain` is the arm's
    (base x, shoulder height, upper arm, its angle offset, forearm, hand), as models.omx has it; the
    tool point and its Jacobian in closed form as models.omx.tool_point_jacobian gives them."""
    base_x, shoulder, upper_arm, offset, forearm, hand = chain[0], chain[1], chain[2], chain[3], chain[4], chain[5]
    links = np.array([upper_arm, forearm, hand])
    elevations = np.array([np.pi / 2 - offset - q[1], -(q[1] + q[2]), -(q[1] + q[2] + q[3])])
    out, up = links * np.cos(elevations), links * np.sin(elevations)
    reach, c1, s1 = out.sum(), np.cos(q[0]), np.sin(q[0])
    x, y, z = base_x + reach * c1, reach * s1, shoulder + up.sum()
    jac = np.zeros((3, 4))
    jac[0, 0], jac[1, 0] = -reach * s1, reach * c1
    for joint in range(1, 4):  # joint j turns link j and every link after it; its angle enters with a minus
        d_reach = up[joint - 1:].sum()
        jac[0, joint], jac[1, joint], jac[2, joint] = d_reach * c1, d_reach * s1, -out[joint - 1:].sum()
    radial_x, radial_y = x - base_x, y
    r = np.hypot(radial_x, radial_y)
    margins = np.array([ceiling - z, r - inner_radius, outer_radius - r])
    gradients = np.empty((3, 4))
    for j in range(4):
        dr = (radial_x * jac[0, j] + radial_y * jac[1, j]) / max(r, 1e-9)
        gradients[0, j], gradients[1, j], gradients[2, j] = -jac[2, j], dr, -dr
    return margins, gradients


@compiled
def plan_increments(offsets, active, joints):
    """The plan's joint increments (steps x joints) from the QP's stacked offsets q_k - q_0 of the
    active joints (the others stay put)."""
    m = active.shape[0]
    steps = offsets.shape[0] // m
    plan = np.zeros((steps, joints))
    for k in range(steps):
        for i in range(m):
            plan[k, active[i]] = offsets[k * m + i] - (offsets[(k - 1) * m + i] if k > 0 else 0.0)
    return plan


@compiled
def body_poses(positions, parent, kind, index, on_parent, on_child, axis):
    """World poses (bodies, 4, 4) of a chain of bodies, each on its inboard joint (`kind`) to its
    `parent` (an earlier body, or -1: the world): X_WC = X_WP X_PF X_FM(q) X_CM^-1, where q is
    `positions[index]`, X_PF the joint's frame on the parent (`on_parent`), X_CM its frame on the
    child (`on_child`), and X_FM a turn about or a shift along `axis` by q (nothing for a weld)."""
    bodies = parent.shape[0]
    poses = np.empty((bodies, 4, 4))
    moved, child_inverse = np.zeros((4, 4)), np.zeros((4, 4))
    for b in range(bodies):
        _joint_motion(moved, kind[b], positions[index[b]] if index[b] >= 0 else 0.0, axis[b])
        _inverse_pose(child_inverse, on_child[b])
        inboard = pose_product(np.eye(4) if parent[b] < 0 else poses[parent[b]], on_parent[b])
        poses[b] = pose_product(pose_product(inboard, moved), child_inverse)
    return poses


@compiled
def _joint_motion(out, kind, q, a):
    """X_FM of a joint: a turn about the unit axis `a` by q (Rodrigues), a shift along it, or nothing."""
    out[:] = 0.0
    for i in range(4):
        out[i, i] = 1.0
    if kind == REVOLUTE:
        c, s = np.cos(q), np.sin(q)
        for i in range(3):
            for j in range(3):
                out[i, j] = (c if i == j else 0.0) + (1.0 - c) * a[i] * a[j]
        out[0, 1] -= s * a[2]
        out[0, 2] += s * a[1]
        out[1, 0] += s * a[2]
        out[1, 2] -= s * a[0]
        out[2, 0] -= s * a[1]
        out[2, 1] += s * a[0]
    elif kind == PRISMATIC:
        for i in range(3):
            out[i, 3] = q * a[i]


@compiled
def _inverse_pose(out, pose):
    out[:] = 0.0
    out[3, 3] = 1.0
    for i in range(3):
        for j in range(3):
            out[i, j] = pose[j, i]
        out[i, 3] = -(pose[0, i] * pose[0, 3] + pose[1, i] * pose[1, 3] + pose[2, i] * pose[2, 3])


@compiled
def pose_product(a, b):
    """a @ b for two 4 x 4 poses, without NumPy's call overhead."""
    out = np.empty((4, 4))
    for i in range(4):
        for j in range(4):
            out[i, j] = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j] + a[i, 3] * b[3, j]
    return out


drop_unreadable(globals())  # a damaged cache of the functions above is compiled again, not a failure
