"""The model-predictive safety filter: every command, operator's or agent's, passes here.

Each control step: decision variables are the set points q_1..q_N of an N-step plan from the
present set point q_0, with increments d_k = q_k - q_{k-1}. Minimise sum_k w_k |d_k - d_nominal|^2
with w_1 largest, subject to
  - joint position limits shrunk by a margin, and by how far a load holds a joint past its set point,
  - joint velocity |d_k| <= v_max dt and acceleration |d_k - d_{k-1}| <= a_max dt^2, where d_0 is
    the arm's measured velocity times dt (the arm's real motion is what the limits are about; an
    arm held back by contact is not moving, whatever was commanded),
  - d_N = 0: the plan ends stopped, so a safe stop always exists,
  - |q_1 - q_m| <= max_lag: the next set point may not run away from the measured joints q_m
    (an arm held back by contact would otherwise take a path the linearisation never saw); while
    a load holds a joint near its end stop, the other joints' set points lead no further and their
    nominal goes back toward q_m, and the pushed joint's nominal backs off its stop,
  - for every geometry pair within the influence distance, d + grad d . (q_k - q_0) >= d_safe,
    linearised at q_0 from signed distances and Jacobians (safety.model); a pair already closer than d_safe
    must regain a fraction of its shortfall (a discrete-time barrier: merely "no closer" lets the arm
    creep in, sliding along a curved surface or after a jittering lever reading), or, when no plan
    can, may at least get no closer; facing the lever handle, d_safe plus how far the handle may be
    from where the lever reading has it,
  - while the gripper touches the handle (that is the task) with an obstacle near, no set point
    leading its joint by more than `touching_lag`: a bound on how hard the arm pushes the lever,
  - the tool point inside the original's workspace: below the ceiling, outside the inner and
    inside the outer cylinder about joint 1's axis, linearised the same way.
If the nominal step followed by the quickest stop the limits allow already satisfies all of this,
the nominal passes unchanged; if the nominal held to the velocity and acceleration limits does, that
passes (it is then the QP's own optimum). Otherwise the QP is solved, by default with DAQP's dual
active set from cold (exact; a handful of iterations and about 0.05 ms at this size), or with a
persistent, warm-started OSQP (`SafetyConfig(solver="osqp")`, whose ADMM takes 100-500 iterations,
milliseconds, whenever the active set changes). The solution is checked against the constraints
before it is trusted. If the QP is infeasible or the solver
fails, the filter applies the next step of the last certified plan (or holds still): it never
passes an uncertified command.

A step's arithmetic on these few-element arrays runs compiled (safety.kernels), and so does the
distance of each pair (safety.distance): in NumPy calls and Drake's query, read pair by pair through
its Python bindings, they cost several times what they do now.

The filter certifies set points, the positions the servos are told to go to: it tracks the set
point it last let through and falls back to the measured joints when the two disagree by more than
`resync_tolerance` (after a reset, or when something held the arm).
"""

from __future__ import annotations

import copy
import functools
import gc
import math
import time
from dataclasses import dataclass, fields, replace

import daqp
import numpy as np
import osqp
import scipy.sparse as sparse

from models import ArmState, Command, LeverReading, omx, scene, task
from models.errors import InvalidValue, check_fields
from models.workspace import EMPTY, Workspace
from safety import kernels
from safety.model import Clearances, SafetyModel

JOINTS = 4
SOLVER_SLACK = 5e-4  # m or rad a solver's solution may miss a row by and still be trusted (d_safe covers it)
QP_SOLVERS = ("daqp", "osqp")
DAQP_INFINITY = 1e30  # what DAQP takes for an unbounded side
DAQP_OPTIMAL = 1  # its exit flag for an optimal solution
UNREACHABLE_MARGIN = 1e-9  # m or rad: a row this close to reachable is kept
# rad a joint may be past its limit and still count as at it (a loaded joint sinks a little into a soft
# limit); farther is outside, and the filter sends it back
LIMIT_TOLERANCE = 0.01
LONGEST_MOVE = 30.0  # s: the servos' longest profiled move; a command lasts no longer, nor the move back inside the limits
ARM_CHAIN = np.array([omx.BASE_X, omx.D1, omx.A2, omx.UPPER_ARM_OFFSET, omx.A3, omx.A4])  # as kernels.tool_rows takes it
HANDLE = scene.Touches.LEVER_HANDLE.value  # the geometry that may be nearer by the lever reading's uncertainty
TOUCHING = 0.004  # m: the gripper this near the handle touches it (with a lever reading's error to spare)


@dataclass(frozen=True)
class SafetyConfig:
    horizon: int = 10
    # m kept between the set points' arm and anything it may not touch; it also covers the servos'
    # following error (the ROBOTIS servo fit gives way ~6 mm when the arm leans on the lever)
    d_safe: float = 0.012
    influence: float = 0.08  # m: pairs farther than this are not constrained this step
    limit_margin: float = 0.03  # rad inside each joint limit
    velocity_limit: float = omx.SERVO_SPEED  # rad/s
    # rad/s^2: the XM430 reaches full speed within ~0.1 s; this leaves a stop from full speed
    # inside the default horizon at the 20 Hz agent rate and inside 0.25 s at 100 Hz
    acceleration_limit: float = 20.0
    first_step_weight: float = 10.0  # higher makes OSQP's ADMM converge markedly slower
    max_pairs: int = 16  # distance rows reserved per horizon step (the closest pairs win)
    recovery: float = 0.2  # of its shortfall below d_safe a pair must regain each step
    ceiling: float = omx.WORKSPACE_CEILING  # m, tool point below this
    inner_radius: float = omx.WORKSPACE_INNER_RADIUS  # m, tool point outside this cylinder about joint 1's axis
    outer_radius: float = omx.WORKSPACE_OUTER_RADIUS  # m, and inside this one
    max_lag: float = 0.1  # rad the next set point may lead the measured joints by (a following error)
    # rad a set point may lead its joint by while the gripper touches the handle with an obstacle within
    # `near_obstacle` of the arm: how hard the arm may push on the lever there. A lever pushed harder
    # shoves the arm off its set point by more than d_safe, onto the obstacle
    touching_lag: float = 0.02
    near_obstacle: float = 0.03  # m
    resync_tolerance: float = 0.4  # rad
    tolerance: float = 1e-5  # constraint slack accepted when checking a plan
    solver: str = "daqp"  # or "osqp"

    def __post_init__(self) -> None:
        check_fields(self, "safety setting")
        for setting in fields(self):  # floats, as the compiled kernels take them (an int compiles them anew)
            if setting.type == "float":
                object.__setattr__(self, setting.name, float(getattr(self, setting.name)))
        if self.horizon < 2:
            raise InvalidValue(f"horizon must be at least 2 steps, got {self.horizon}")
        for name in ("d_safe", "influence", "velocity_limit", "acceleration_limit", "first_step_weight",
                     "touching_lag", "near_obstacle"):
            if getattr(self, name) <= 0:
                raise InvalidValue(f"safety setting {name} must be positive, got {getattr(self, name)}")
        if self.solver not in QP_SOLVERS:
            raise InvalidValue(f"safety solver must be one of {', '.join(QP_SOLVERS)}, got {self.solver!r}")
        if not 0.0 <= self.recovery < 1.0:
            raise InvalidValue(f"safety setting recovery must be in [0, 1), got {self.recovery}")
        if self.influence <= self.d_safe:
            raise InvalidValue(f"influence ({self.influence} m) must exceed d_safe ({self.d_safe} m)")


@dataclass(frozen=True)
class SafetyReport:
    intervened: bool
    delta_norm: float  # rad, |safe - nominal|
    min_clearance: float  # m, the closest constrained pair now (inf when none is near)
    closest_pair: tuple[str, str] | None
    solve_time: float  # s, the whole filter call
    backup_used: bool
    infeasible: bool
    # the arm was found outside its joint limits: the set point goes straight back inside them, at no
    # more than the velocity limit (the command's duration stretched to suit), and the plan restarts
    outside_limits: bool = False
    outside_note: str | None = None  # which joints are out, by how much, and which way they come back
    closest_points: tuple[np.ndarray, np.ndarray] | None = None  # the closest pair's points (world, m): arm's first


class SafetyFilter:
    def __init__(self, config: SafetyConfig | None = None, lever_base_x: float | None = None,
                 movable: tuple[bool, bool, bool, bool] = (True, True, True, True), workspace: Workspace = EMPTY):
        """`workspace`: the obstacles every part of the arm keeps d_safe from, as from the floor."""
        self.config = config or SafetyConfig()
        self.model = SafetyModel(lever_base_x, influence=self.config.influence, workspace=workspace)
        self.movable = np.array(movable, dtype=bool)
        self.active = np.flatnonzero(self.movable)  # the QP's variables are these joints only
        self._speed = np.where(self.movable, self.config.velocity_limit, 0.0)  # rad/s, held joints 0
        self._d_safe_floor = np.full(self.config.max_pairs, self.config.d_safe)  # m each pair keeps
        self._d_safe_floor.flags.writeable = False
        self._layout = _Layout(self.config, len(self.active))
        self._solver: osqp.OSQP | None = None
        self._angle_uncertainty = 0.0  # rad the lever reading may be off by
        self.reset()

    # --- state ---------------------------------------------------------------------------
    def reset(self, setpoint: np.ndarray | None = None) -> None:
        """Forget the plan; the next call starts from `setpoint` (default: the measured joints)."""
        if setpoint is not None:
            given = np.asarray(setpoint)
            if given.dtype.kind not in "biuf" or given.shape != (JOINTS,) or not np.isfinite(given).all():
                raise InvalidValue(f"the safety filter's set point must be {JOINTS} finite joint angles (rad), "
                                   f"got {setpoint!r}")
        self._setpoint = None if setpoint is None else np.asarray(setpoint, dtype=float).copy()
        self._last_step = np.zeros(JOINTS)
        self._plan: np.ndarray | None = None

    @property
    def setpoint(self) -> np.ndarray | None:
        """The set point the last filtered command leads to (None before the first)."""
        return None if self._setpoint is None else self._setpoint.copy()

    def set_lever(self, reading: LeverReading) -> None:
        """Place the lever handle as the latest lever reading has it; the arm keeps d_safe from
        wherever within the reading's uncertainty the handle may be."""
        if not math.isfinite(reading.angle):
            raise InvalidValue(f"a lever reading's angle must be a finite number of radians, got {reading.angle}")
        if not (math.isfinite(reading.uncertainty) and reading.uncertainty >= 0):
            raise InvalidValue(f"a lever reading's uncertainty must be >= 0 rad, got {reading.uncertainty}")
        self.model.set_lever_angle(reading.angle)
        self._angle_uncertainty = min(reading.uncertainty, np.pi)

    def set_lever_base_x(self, x: float) -> None:
        """The lever stands at `x` (m) on the rig's rail now (a new episode, a re-built rig)."""
        self.model.set_lever_base_x(x)

    # --- the filter --------------------------------------------------------------------------
    def filter(self, state: ArmState, command: Command) -> tuple[Command, SafetyReport]:
        collecting = gc.isenabled()
        gc.disable()  # Python's collector (a full pass took 85 ms in the bench's process) runs after, not in, a step
        try:
            return self._filter(state, command)
        finally:
            if collecting:
                gc.enable()

    def _filter(self, state: ArmState, command: Command) -> tuple[Command, SafetyReport]:
        began = time.perf_counter()
        _check(state, command)
        gripper = _in_gripper_range(command.gripper)
        measured = np.asarray(state.q, dtype=float)
        if kernels.outside_bounds(measured, omx.LOWER, omx.UPPER, LIMIT_TOLERANCE):
            return self._back_inside(state, replace(command, gripper=gripper), began)
        q0 = self._start(measured)
        cfg = self.config
        requested, nominal, self._last_step, max_lag = kernels.step_start(
            q0, measured, np.asarray(command.dq, dtype=float), np.asarray(state.dq, dtype=float), float(command.duration),
            self.movable, omx.LOWER, omx.UPPER, cfg.limit_margin, cfg.max_lag, cfg.velocity_limit * command.duration,
            SOLVER_SLACK)
        self.model.set_arm(q0, _in_gripper_range(state.gripper))
        problem = self._constraints(q0, measured, command.duration, max_lag)
        plan, backup, infeasible = self._certified_plan(problem, nominal, command.duration)
        step = plan[0]
        self._plan = plan
        self._setpoint = q0 + step
        delta = math.hypot(*(step - requested))
        closest, pair = problem.closest
        report = SafetyReport(
            intervened=delta > 1e-6, delta_norm=delta, min_clearance=closest, closest_pair=pair,
            solve_time=time.perf_counter() - began, backup_used=backup, infeasible=infeasible,
            closest_points=problem.closest_points)
        return Command(step, gripper, command.source, command.duration, self._setpoint.copy()), report

    def _back_inside(self, state: ArmState, command: Command, began: float) -> tuple[Command, SafetyReport]:
        """The arm is outside its joint limits (a load forced it, or a reading is wrong): send it
        straight back inside, to the margin, no faster than the velocity limit; plan afresh after."""
        q = np.asarray(state.q, dtype=float)
        margin = self.config.limit_margin
        inside = np.clip(q, omx.LOWER + margin, omx.UPPER - margin)
        duration = max(command.duration, min(np.abs(inside - q).max() / self.config.velocity_limit, LONGEST_MOVE))
        self._setpoint, self._plan, self._last_step = inside.copy(), None, np.zeros(JOINTS)
        report = SafetyReport(intervened=True, delta_norm=float(np.linalg.norm(inside - q - command.dq)),
                              min_clearance=math.inf, closest_pair=None, solve_time=time.perf_counter() - began,
                              backup_used=False, infeasible=False, outside_limits=True, outside_note=_outside_note(q))
        return replace(command, dq=inside - q, duration=duration, setpoint=inside), report

    def _start(self, measured: np.ndarray) -> np.ndarray:
        # outside [measured, measured] by more than the tolerance: the set point is that far off the arm
        if self._setpoint is None or kernels.outside_bounds(self._setpoint, measured, measured, self.config.resync_tolerance):
            self._setpoint = measured.copy()
            self._plan = None
        return self._setpoint

    def _certified_plan(self, problem: "_Problem", nominal: np.ndarray, dt: float
                        ) -> tuple[np.ndarray, bool, bool]:
        """(plan of increments, N x 4; backup used; QP infeasible)."""
        quick, passes = kernels.quick_plan(nominal, self._last_step, self._speed * dt, problem.change_bound, self.config.horizon,
                                           self.active, *problem.rows, self.config.tolerance)
        if passes:
            return quick, False, False
        solution, solved = self._solve(problem, nominal)
        if not solved and problem.demands_recovery:
            problem = problem.relaxed()
            solution, solved = self._solve(problem, nominal)
        if solved and problem.satisfied(solution, SOLVER_SLACK):
            return self.increments(solution), False, False
        return self._backup(), True, not solved

    def increments(self, offsets: np.ndarray) -> np.ndarray:
        """The plan's joint increments (N x 4) from the QP's stacked offsets of the active joints."""
        return kernels.plan_increments(offsets, self.active, JOINTS)

    def _backup(self) -> np.ndarray:
        if self._plan is None:
            return np.zeros((self.config.horizon, JOINTS))
        return np.vstack([self._plan[1:], np.zeros((1, JOINTS))])

    def _acceleration_bound(self, dt: float) -> float:
        """Per-step change of the increment; at least enough to stop from the present speed."""
        cfg = self.config
        needed = max(map(abs, self._last_step.tolist())) / (cfg.horizon - 1)
        return max(cfg.acceleration_limit * dt * dt, needed)

    # --- the QP ---------------------------------------------------------------------------------
    def _constraints(self, q0: np.ndarray, measured: np.ndarray, dt: float,
                     max_lag: np.ndarray | None = None) -> "_Problem":
        cfg = self.config
        max_lag = np.full(JOINTS, cfg.max_lag) if max_lag is None else max_lag
        clearances = self.model.clearances(nearest=cfg.max_pairs)
        floor = self._d_safe_floor[:len(clearances.distance)]
        if self._angle_uncertainty:  # most calls: no closest points on the handle needed
            floor = floor + self._angle_uncertainty * _handle_radius(clearances)
        # an arm held off its set point (by the lever it grips, a load) stands where the set point is not:
        # each pair keeps d_safe plus how much nearer the lag puts it, to first order, so the arm keeps it too
        floor = floor + np.maximum(clearances.gradient @ (q0 - measured), 0.0)
        if self._pushing_the_lever_by_an_obstacle(clearances, measured):
            max_lag = np.minimum(max_lag, cfg.touching_lag)
        return _Problem(self._layout, self.active, q0, measured, max_lag, cfg.velocity_limit * dt,
                        self._acceleration_bound(dt), self._last_step, clearances.distance, floor,
                        clearances.gradient, _tool_constraints(q0, cfg), clearances.closest(),
                        clearances.closest_points())

    def _pushing_the_lever_by_an_obstacle(self, clearances: Clearances, measured: np.ndarray) -> bool:
        """An obstacle is within near_obstacle, and the arm as measured touches the lever handle (most
        calls stop at the first test)."""
        return bool(kernels.any_below(clearances.distance, clearances.facing_obstacle, self.config.near_obstacle)
                    and self.model.handle_gap(measured) < TOUCHING)

    def _solve(self, problem: "_Problem", nominal: np.ndarray) -> tuple[np.ndarray, bool]:
        """(the QP's offsets, solved)."""
        if self.config.solver == "daqp":
            return _solve_daqp(self._layout, problem, nominal[self.active])
        return self._solve_osqp(problem, self._layout.linear_cost(nominal[self.active]))

    def _solve_osqp(self, problem: "_Problem", q: np.ndarray) -> tuple[np.ndarray, bool]:
        layout = self._layout
        if self._solver is None:
            self._solver = osqp.OSQP()
            self._solver.setup(layout.P, q, layout.sparse(problem.A), problem.lower, problem.upper,
                               verbose=False, warm_starting=True, polishing=True, eps_abs=1e-4, eps_rel=1e-4,
                               rho=0.1, check_termination=5, max_iter=1000)
        else:
            self._solver.update(q=q, Ax=layout.values(problem.A), l=problem.lower, u=problem.upper)
        result = self._solver.solve(raise_error=False)
        solved = result.info.status_val in (osqp.SolverStatus.OSQP_SOLVED,
                                            osqp.SolverStatus.OSQP_SOLVED_INACCURATE)
        return (np.asarray(result.x) if solved else np.zeros(layout.n)), solved


def _outside_note(q: np.ndarray) -> str:
    """Which joints stand past their limits and which way the filter brings them back, in words."""
    notes = []
    for joint, (angle, low, high) in enumerate(zip(q, omx.LOWER, omx.UPPER), start=1):
        if angle > high + LIMIT_TOLERANCE:
            notes.append(f"joint {joint} is {math.degrees(angle - high):.0f} deg past its upper limit, coming back down")
        elif angle < low - LIMIT_TOLERANCE:
            notes.append(f"joint {joint} is {math.degrees(low - angle):.0f} deg past its lower limit, coming back up")
    return "; ".join(notes) + ": only the way back inside is commanded"


def _handle_radius(clearances: Clearances) -> np.ndarray:
    """m from the hinge axis to each pair's closest point on the lever handle (0 for other pairs): how
    far a turn of one radian moves that point, so an angle uncertain by u may bring the handle u times
    this nearer, to first order. The handle's body frame has its origin on the hinge and Y along it."""
    points = clearances.faced_points
    return np.hypot(points[:, 0], points[:, 2]) * clearances.facing(HANDLE)


def _solve_daqp(layout: "_Layout", problem: "_Problem", nominal: np.ndarray) -> tuple[np.ndarray, bool]:
    """The QP by DAQP, in the scaled increments z (offsets e = C z, see _Layout), where the cost is
    |z|^2 / 2 + (C'q) z: the increment rows are DAQP's simple bounds, and its set-up (a Cholesky
    factor R of the Hessian, then A R^-1) is trivial on the identity: 13 us a call here, against 44 us
    on H. Rows that no plan within the increment limits can bring to their bound are left out (they
    cannot bind, and DAQP's time grows with its rows; rows of empty pair slots go with them)."""
    A, upper, lower = kernels.daqp_problem(*problem.rows, layout.increment_scale, layout.cfg.horizon,
                                           UNREACHABLE_MARGIN, DAQP_INFINITY)
    z, _, exitflag, _ = daqp.solve(layout.identity, layout.scaled_cost_of_nominal @ nominal, A, upper, lower)
    solved = exitflag == DAQP_OPTIMAL
    return (layout.C @ z if solved else np.zeros(layout.n)), solved


def agent_filter(lever_base_x: float, action_scale: float = task.ACTION_SCALE, period: float = task.CONTROL_PERIOD,
                 solver: str = SafetyConfig.solver, workspace: Workspace = EMPTY) -> SafetyFilter:
    """The filter for LeverPull's agent: joint 1 held, and no faster than the env moves its joint
    targets (action_scale a step), so the env's targets stay the set points the filter certified."""
    config = SafetyConfig(velocity_limit=min(omx.SERVO_SPEED, action_scale / period), solver=solver)
    return SafetyFilter(config, lever_base_x=lever_base_x, movable=(False, True, True, True), workspace=workspace)


def filter_agent_action(guard: SafetyFilter, state: ArmState, action: np.ndarray, reading: LeverReading,
                        action_scale: float, period: float) -> tuple[np.ndarray, SafetyReport]:
    """A LeverPull action through `guard`, with the lever handle where the agent sees it (`reading`,
    give or take its uncertainty): the one path by which an agent's action is filtered."""
    guard.set_lever(reading)
    safe, report = guard.filter(state, task.action_to_command(action, state.gripper, action_scale, period))
    return task.command_to_action(safe, float(np.clip(action[0], -1.0, 1.0)), action_scale), report


def _check(state: ArmState, command: Command) -> None:
    """Shapes and finiteness of what the filter is given, each field named (Drake would otherwise
    stop the process on a NaN)."""
    if _plainly_valid(state, command):
        return
    for name, values, size, what in (("state.q", state.q, JOINTS, "joint angles (rad)"),
                                     ("state.dq", state.dq, JOINTS, "joint velocities (rad/s)"),
                                     ("state.gripper", state.gripper, 0, "finger position (m)"),
                                     ("command.dq", command.dq, JOINTS, "joint increments (rad)"),
                                     ("command.gripper", command.gripper, 0, "finger position (m)"),
                                     ("command.duration", command.duration, 0, "duration (s)")):
        array = np.asarray(values)
        if array.dtype.kind not in "biuf" or array.shape != ((size,) if size else ()) or \
                not np.isfinite(array.astype(float)).all():
            raise InvalidValue(f"the safety filter needs {name} as {size or 'a'} finite {what}, got {values!r}")
    if not 0 < command.duration <= LONGEST_MOVE:
        raise InvalidValue(f"the safety filter needs command.duration in (0, {LONGEST_MOVE:g}] s (the servos' "
                           f"longest move), got {command.duration}")


def _in_gripper_range(finger: float) -> float:
    return min(max(float(finger), omx.GRIPPER_RANGE[0]), omx.GRIPPER_RANGE[1])


def _plainly_valid(state: ArmState, command: Command) -> bool:
    """The usual case, checked quickly: float arrays of 4 joints and floats, every one finite (their sum
    is), a positive duration. False sends them to the full check, which names what is wrong."""
    arrays, numbers = (state.q, state.dq, command.dq), (state.gripper, command.gripper, command.duration)
    if not (all(type(a) is np.ndarray and a.dtype == np.float64 and a.shape == (JOINTS,) for a in arrays)
            and all(type(x) is float for x in numbers)):
        return False
    # in plain Python: a NumPy call on four numbers costs more than the arithmetic
    return math.isfinite(sum(state.q.tolist() + state.dq.tolist() + command.dq.tolist()) + sum(numbers)) \
        and 0 < command.duration <= LONGEST_MOVE


def required_clearance(distance: np.ndarray, floor: np.ndarray | float, recovery: float) -> np.ndarray:
    """The distance each pair must keep at every step of the plan: its floor (d_safe), or, for a pair
    already inside it, where it is plus `recovery` of its shortfall."""
    distance = np.asarray(distance, dtype=float)
    return kernels.required_clearance(distance, np.broadcast_to(np.asarray(floor, dtype=float), distance.shape).copy(),
                                      recovery)


def _tool_constraints(q0: np.ndarray, cfg: SafetyConfig) -> tuple[np.ndarray, np.ndarray]:
    """(margins h(q0) >= 0 wanted, gradients dh/dq) for ceiling, inner and outer cylinder."""
    return kernels.tool_rows(np.asarray(q0, dtype=float), ARM_CHAIN, cfg.ceiling, cfg.inner_radius, cfg.outer_radius)


TOOL_ROWS = 3


class _Layout:
    """The QP's fixed parts: variables e = (q_1 - q_0, ..., q_N - q_0); rows, in order: positions,
    increments, changes of increment, pair distances (max_pairs a step), tool point (3 a step).
    The sparsity pattern never changes, so OSQP is set up once and only updated."""

    def __init__(self, cfg: SafetyConfig, joints: int):
        self.cfg, self.joints = cfg, joints
        steps = cfg.horizon
        self.n = steps * joints
        eye = np.eye(joints)
        difference = np.kron(np.eye(steps) - np.eye(steps, k=-1), eye)  # d_k = e_k - e_{k-1}
        second = np.kron(np.eye(steps) - 2 * np.eye(steps, k=-1) + np.eye(steps, k=-2), eye)
        weights = np.ones(steps)
        weights[0] = cfg.first_step_weight
        self._weights = np.repeat(weights, joints)
        self._difference = difference
        self.H = 2.0 * difference.T @ (self._weights[:, None] * difference)  # the cost's Hessian
        self.P = sparse.csc_matrix(self.H)
        # the cost's linear term, -2 D' W (nominal at every step), as one matrix on the nominal
        self._cost_of_nominal = -2.0 * difference.T @ (self._weights[:, None] * np.tile(eye, (steps, 1)))
        # H = R'R with R = diag(s) D, s = sqrt(2 w): in z = R e (increments scaled by s) the cost's
        # Hessian is the identity; e = C z, C = D^-1 diag(1/s) (D^-1 sums the increments up)
        self.increment_scale = np.sqrt(2.0 * self._weights)
        self.C = np.kron(np.tril(np.ones((steps, steps))), eye) / self.increment_scale
        self.scaled_cost_of_nominal = self.C.T @ self._cost_of_nominal  # the linear term in z
        self.identity = np.eye(self.n)
        self.pair_rows = slice(3 * self.n, 3 * self.n + steps * cfg.max_pairs)
        self.tool_rows = slice(self.pair_rows.stop, self.pair_rows.stop + steps * TOOL_ROWS)
        self.template = np.vstack([np.eye(self.n), difference, second,
                                   np.zeros((steps * (cfg.max_pairs + TOOL_ROWS), self.n))])
        pattern = self.template != 0
        for k in range(steps):
            pattern[self.pair_rows.start + k * cfg.max_pairs:self.pair_rows.start + (k + 1) * cfg.max_pairs,
                    k * joints:(k + 1) * joints] = True
            pattern[self.tool_rows.start + k * TOOL_ROWS:self.tool_rows.start + (k + 1) * TOOL_ROWS,
                    k * joints:(k + 1) * joints] = True
        csc = sparse.csc_matrix(pattern.astype(float))
        csc.sort_indices()
        self._rows = csc.indices.copy()
        self._cols = np.repeat(np.arange(self.n), np.diff(csc.indptr))
        self._indptr = csc.indptr.copy()
        self.shape = pattern.shape

    def linear_cost(self, nominal: np.ndarray) -> np.ndarray:
        return self._cost_of_nominal @ nominal

    def values(self, dense: np.ndarray) -> np.ndarray:
        return dense[self._rows, self._cols]

    def sparse(self, dense: np.ndarray) -> sparse.csc_matrix:
        return sparse.csc_matrix((self.values(dense), self._rows.copy(), self._indptr.copy()), shape=self.shape)


class _Problem:
    """This step's rows l <= A e <= u, over the active joints (it is given vectors and gradients of
    all joints, and keeps those of the active ones). A is assembled only for a solver: a plan is
    checked against the rows' structure (positions, increments, their changes, and per step the pair
    and tool rows on q_k alone), which costs a tenth as much."""

    def __init__(self, layout: _Layout, active, q0, measured, max_lag, step_bound, accel_bound, last_step, distance,
                 floor, gradient, tool, closest, closest_points=None):
        cfg = layout.cfg
        self._layout = layout
        self.closest, self.closest_points = closest, closest_points  # the closest pair, and its points (world)
        self.change_bound = accel_bound
        self.lower, self.upper, self._pairs, self._tool_gradient, self.demands_recovery = kernels.plan_bounds(
            cfg.horizon, active, q0, measured, omx.LOWER, omx.UPPER, cfg.limit_margin, max_lag, step_bound, accel_bound,
            last_step, distance, floor, cfg.recovery, gradient, cfg.max_pairs, *tool)

    @functools.cached_property
    def A(self) -> np.ndarray:
        return kernels.plan_matrix(self._layout.template, self._layout.cfg.horizon, self._pairs, self._tool_gradient)

    def relaxed(self) -> "_Problem":
        """This problem with pairs closer than d_safe asked only to get no closer."""
        relaxed = copy.copy(self)
        relaxed.lower = self.lower.copy()
        rows = self._layout.pair_rows
        relaxed.lower[rows] = np.minimum(relaxed.lower[rows], 0.0)
        relaxed.demands_recovery = False
        return relaxed

    @property
    def rows(self) -> tuple:
        """(pair gradients, tool gradients, lower, upper): what a plan is checked against."""
        return self._pairs, self._tool_gradient, self.lower, self.upper

    def values(self, offsets: np.ndarray) -> np.ndarray:
        """A @ offsets, row by row as A has them, from the rows' structure."""
        return kernels.plan_values(offsets, self._layout.cfg.horizon, self._pairs, self._tool_gradient)

    def satisfied(self, offsets: np.ndarray, tolerance: float) -> bool:
        return kernels.plan_satisfied(offsets, self._layout.cfg.horizon, self._pairs, self._tool_gradient,
                                      self.lower, self.upper, tolerance)
