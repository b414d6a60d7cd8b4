"""A CasADi / IPOPT reference of the safety filter's MPC with the nonlinear distances, to measure
what linearising costs. Not in the real-time path: `mimir bench safety` runs it on sampled states.

Same variables, cost and linear rows as the QP (positions, velocities, accelerations, stopped end,
following error). The pair and tool-point rows are replaced by the true functions of q_k: each pair
the QP constrains is re-queried in Drake at every horizon step (its exact signed distance and
gradient), the tool point comes from the DH kinematics. IPOPT sees them through CasADi callbacks.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi
import numpy as np

from models import ArmState, Command, CommandSource, omx
from safety.filter import JOINTS, SafetyFilter, _tool_constraints, required_clearance


@dataclass(frozen=True)
class Gap:
    """How far the QP's first step is from the nonlinear optimum, and how the QP plan fares on the
    true constraints."""

    qp_cost: float
    nlp_cost: float
    first_step_difference: float  # rad, |d_1(QP) - d_1(NLP)|
    qp_worst_true_violation: float  # m or rad the QP plan misses a true constraint by (0 = none)
    qp_first_step_true_violation: float  # the same for the step that is applied
    nlp_worst_true_violation: float
    nlp_status: str


class _Rows(casadi.Callback):
    """g(e) of the nonlinear rows with its Jacobian, both computed in numpy / Drake."""

    def __init__(self, name: str, values, jacobian, n_in: int, n_out: int):
        casadi.Callback.__init__(self)
        self._values, self._jacobian, self._n_in, self._n_out = values, jacobian, n_in, n_out
        self.construct(name, {"enable_fd": False})

    def get_n_in(self):
        return 1

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return casadi.Sparsity.dense(self._n_in, 1)

    def get_sparsity_out(self, i):
        return casadi.Sparsity.dense(self._n_out, 1)

    def eval(self, arg):
        return [casadi.DM(self._values(np.array(arg[0]).ravel()))]

    def has_jacobian(self):
        return True

    def get_jacobian(self, name, inames, onames, opts):
        self._jac = _Jacobian(name, self._jacobian, self._n_in, self._n_out, opts)
        return self._jac


class _Jacobian(casadi.Callback):
    def __init__(self, name, jacobian, n_in, n_out, opts):
        casadi.Callback.__init__(self)
        self._jacobian, self._n_in, self._n_out = jacobian, n_in, n_out
        self.construct(name, opts)

    def get_n_in(self):
        return 2  # the input and the nominal output

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return casadi.Sparsity.dense(self._n_in if i == 0 else self._n_out, 1)

    def get_sparsity_out(self, i):
        return casadi.Sparsity.dense(self._n_out, self._n_in)

    def eval(self, arg):
        return [casadi.DM(self._jacobian(np.array(arg[0]).ravel()))]


class ReferenceMPC:
    """The nonlinear twin of a SafetyFilter (same model, same settings)."""

    def __init__(self, guard: SafetyFilter):
        self.guard = guard
        self.cfg = guard.config

    def compare(self, state: ArmState, command: Command) -> Gap:
        guard, cfg = self.guard, self.cfg
        guard.reset()
        q0 = np.asarray(state.q, dtype=float)
        guard.model.set_arm(q0, state.gripper)
        guard._last_step = np.asarray(state.dq, dtype=float) * command.duration
        problem = guard._constraints(q0, q0, command.duration)
        layout = guard._layout
        active = guard.active
        nominal = np.asarray(command.dq, dtype=float)[active]  # the QP's variables: the movable joints
        qp_plan, solved = guard._solve(problem, np.where(guard.movable, command.dq, 0.0))
        if not solved:
            qp_plan = np.zeros(layout.n)
        base = guard.model.clearances(q0, nearest=cfg.max_pairs)  # the pairs the QP has rows for
        pairs = base.pairs
        pair_floor = required_clearance(base.distance, cfg.d_safe, cfg.recovery)
        tool_floor = np.minimum(0.0, _tool_constraints(q0, cfg)[0])
        linear_rows = slice(0, layout.pair_rows.start)

        def offsets(e: np.ndarray) -> np.ndarray:
            full = np.zeros((len(e) // len(active), JOINTS))
            full[:, active] = e.reshape(-1, len(active))
            return full

        def true_rows(e: np.ndarray) -> np.ndarray:
            return np.concatenate([self._true_margins(q0 + step, pairs, pair_floor, tool_floor)[0]
                                   for step in offsets(e)])

        def true_jacobian(e: np.ndarray) -> np.ndarray:
            blocks = [self._true_margins(q0 + step, pairs, pair_floor, tool_floor)[1][:, active]
                      for step in offsets(e)]
            rows = sum(b.shape[0] for b in blocks)
            jac = np.zeros((rows, layout.n))
            r, m = 0, len(active)
            for k, block in enumerate(blocks):
                jac[r:r + block.shape[0], k * m:(k + 1) * m] = block
                r += block.shape[0]
            return jac

        n_true = cfg.horizon * (len(pairs) + 3)
        rows = _Rows("true_rows", true_rows, true_jacobian, layout.n, n_true)
        e = casadi.MX.sym("e", layout.n)
        A_linear = problem.A[linear_rows]
        P = layout.P.toarray()
        cost = 0.5 * casadi.mtimes([e.T, casadi.DM(P), e]) + casadi.dot(casadi.DM(layout.linear_cost(nominal)), e)
        constraints = casadi.vertcat(casadi.mtimes(casadi.DM(A_linear), e), rows(e))
        nlp = {"x": e, "f": cost, "g": constraints}
        options = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                   "ipopt.hessian_approximation": "limited-memory", "ipopt.max_iter": 300, "ipopt.tol": 1e-8}
        solver = casadi.nlpsol("reference", "ipopt", nlp, options)
        lbg = np.concatenate([problem.lower[linear_rows], np.zeros(n_true)])
        ubg = np.concatenate([problem.upper[linear_rows], np.full(n_true, np.inf)])
        result = solver(x0=qp_plan, lbg=lbg, ubg=ubg)
        nlp_plan = np.array(result["x"]).ravel()

        def cost_of(x):
            return float(0.5 * x @ P @ x + layout.linear_cost(nominal) @ x)

        return Gap(
            qp_cost=cost_of(qp_plan), nlp_cost=cost_of(nlp_plan),
            first_step_difference=float(np.linalg.norm(qp_plan[:len(active)] - nlp_plan[:len(active)])),
            qp_worst_true_violation=float(max(0.0, -true_rows(qp_plan).min())),
            qp_first_step_true_violation=float(max(0.0, -true_rows(qp_plan[:len(active)]).min())),
            nlp_worst_true_violation=float(max(0.0, -true_rows(nlp_plan).min())),
            nlp_status=str(solver.stats()["return_status"]))

    def _true_margins(self, q, pairs, pair_floor, tool_floor) -> tuple[np.ndarray, np.ndarray]:
        """Margins (>= 0 wanted) of the pairs and the tool rows at q, and their gradients."""
        clearances = self.guard.model.clearances(q)
        found = {pair: i for i, pair in enumerate(clearances.pairs)}
        margins, gradients = [], []
        for pair, floor in zip(pairs, pair_floor):
            if pair in found:  # farther than the influence distance: satisfied, flat
                i = found[pair]
                margins.append(clearances.distance[i] - floor)
                gradients.append(clearances.gradient[i])
            else:
                margins.append(self.guard.model.influence - floor)
                gradients.append(np.zeros(JOINTS))
        tool_margin, tool_gradient = _tool_constraints(np.asarray(q), self.cfg)
        margins = np.concatenate([margins, tool_margin - tool_floor])
        gradients = np.vstack([np.reshape(gradients, (-1, JOINTS)), tool_gradient])
        return margins, gradients


def linearisation_gap(samples: int = 20, seed: int = 0) -> dict:
    """The reference against the QP on random states near the floor and the lever."""
    guard = SafetyFilter(lever_base_x=0.25, movable=(False, True, True, True))  # as on LeverPull
    reference = ReferenceMPC(guard)
    rng = np.random.default_rng(seed)
    gaps = []
    while len(gaps) < samples:
        q = np.array([0.0, *rng.uniform([-0.3, -0.5, -0.5], [1.3, 1.2, 1.8])])
        if not omx.within_limits(q, guard.config.limit_margin + 0.01):
            continue
        if not 0.0 < guard.model.clearances(q).closest()[0] < 0.04:
            continue  # only states where some pair is near: elsewhere the two agree trivially
        dq = rng.uniform(-0.2, 0.2, 4)
        dq[0] = 0.0
        state = ArmState(q=q, dq=np.zeros(4), gripper=omx.GRIPPER_RANGE[1], timestamp=0.0)
        command = Command(dq=dq, gripper=omx.GRIPPER_RANGE[1], source=CommandSource.AGENT, duration=0.05)
        gaps.append(reference.compare(state, command))
    cost_gap = np.array([g.qp_cost - g.nlp_cost for g in gaps])
    return {
        "samples": samples,
        "cost_gap_median": float(np.median(cost_gap)), "cost_gap_max": float(np.max(np.abs(cost_gap))),
        "first_step_difference_median_rad": float(np.median([g.first_step_difference for g in gaps])),
        "first_step_difference_max_rad": float(np.max([g.first_step_difference for g in gaps])),
        "qp_true_violation_max_m": float(np.max([g.qp_worst_true_violation for g in gaps])),
        "qp_first_step_true_violation_max_m": float(np.max([g.qp_first_step_true_violation for g in gaps])),
        "nlp_true_violation_max_m": float(np.max([g.nlp_worst_true_violation for g in gaps])),
        "nlp_solved": int(sum(g.nlp_status in ("Solve_Succeeded", "Solved_To_Acceptable_Level") for g in gaps)),
    }
