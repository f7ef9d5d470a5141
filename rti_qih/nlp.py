"""Reference full-NLP solver of the discretised Problem 1 (3), (5)-(7), independent of the QP/OSQP path.

The problem (docs/design.md §1): inputs piecewise constant on the sampling grid delta, N intervals, M RK4
steps of size h per interval; the objective (3) is the RK4-integrated stage cost F = y' W y plus the
terminal cost E(x_N) = y_N(x_N)' P y_N(x_N) (22b); input bounds (6b); the path constraints (6c)
``h_min <= h(x) <= h_max`` at every integration grid point (or only at the shooting nodes when
``ocp.path_on_grid`` is False); the **exact ellipsoidal** terminal constraint (6d) ``E(x_N) <= alpha``.

Formulation: single shooting, solved by SciPy's SLSQP with exact gradients.
  * The decision variables are the N nu inputs only (20 for A-paper, 40 for B-paper); the states
    are eliminated by the RK4 recursion.  SLSQP is a dense SQP with a BFGS Hessian, so its cost and
    its iteration count grow with the number of variables: multiple shooting would add N nx node
    variables and N nx defect equalities (60 variables / 40 equalities for A-paper) for no gain on
    this short, well-conditioned horizon (the robot is a chain of integrators, no unstable modes).
  * The bounds U are simple variable bounds, which SLSQP keeps satisfied at every iterate.
  * Gradients are exact: the RK4 rollout (``rk4_simulate``, the map of ``integrator.rollout``)
    gives the nodes, ``IntervalLinearisation`` evaluates every interval at those nodes with
    forward sensitivities d(x, q, h)/d(x_k, u_k) (its defects are zero to round-off), and the chain
    rule over the intervals (``_chain``, a model-independent Numba kernel) turns them into
    derivatives with respect to all inputs.  Only the exact gradients are used, not the kernel's
    Gauss-Newton Hessian: SLSQP builds its own BFGS approximation.  One evaluation fills cost,
    gradient, constraints and their Jacobian at once and is cached, because SLSQP asks for f/c
    and for their derivatives in separate calls at the same point.
  * The inputs are scaled to z = u / s with s the largest magnitude of the input bounds, so that
    SLSQP's initial identity Hessian is of the right order.

Path constraint at t = 0.  The constraints are imposed at the grid points after t = 0 only
(t = h, 2h, ..., N delta): x(0) is data, no input can change it, so a constraint there is either
trivially met or makes every problem from that state infeasible regardless of the controller.
Two Table 1 states lie exactly on |x1| = 135 deg with zero velocity; they are feasible (the first
input moves x1 inwards).  A state outside the bound (e.g. phi = 280 deg at rest) is reported
infeasible unless the motion brings it back inside by the first grid point t = h: from rest the
input moves x1 by less than 1e-4 rad in 5 ms, so the report is "path: h[0] at t = 0.005 s".

Infeasibility.  When the initial plan is infeasible, or SLSQP stalls at an infeasible point, a
phase-1 problem minimises the violation: ``min s_path + s_term`` over (u, s) subject to
``c_path / scale + s_path >= 0`` and ``(alpha - E) / alpha + s_term >= 0``, s >= 0 (one slack per
constraint family, so the L1 objective drives the family that *can* be met to zero and leaves the
violation where it belongs); it halts as soon as the plan is feasible.  A phase-1 stationary
point with a positive violation is reported as ``"infeasible"`` with the most violated constraint
(name, time and amount) -- infeasible for this local solver; otherwise phase 2 (SLSQP on (3))
starts from the feasible plan, and only if it stalls twice is the status ``"failed"`` (with the
last feasible plan).

Tolerance.  ``tol`` is relative on the objective (SLSQP's absolute ``acc`` is rescaled by the
objective at the start) and absolute on the constraints; see :func:`solve_nlp`.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numba as nb
import numpy as np
from scipy.optimize import minimize

from rti_qih.integrator import IntervalLinearisation
from rti_qih.ocp import OCP
from rti_qih.validation import as_finite_array, positive_float, positive_int

#: SLSQP exit modes: iteration limit; no descent direction for the line search (a stationary
#: point to the attainable accuracy).
_ITERATION_LIMIT = 9
_NO_DESCENT = 8
#: Objective scale below which the optimality tolerance becomes absolute (tol * 1e-6).
_COST_FLOOR = 1e-6
#: Smallest feasibility tolerance: constraint values are O(1) and accurate to ~1e-14, but SLSQP
#: meets its summed-violation test reliably only down to about this level.
_FEAS_FLOOR = 1e-10


@dataclass
class NLPResult:
    """Outcome of :func:`solve_nlp`.

    status: "optimal", "infeasible", "iteration_limit" or "failed" ("feasible" from
    :func:`find_feasible`).
    feasible: every constraint holds within the feasibility tolerance max(tol, 1e-10).
    cost: objective (3), stage-cost integral + terminal cost E(x_N), of the returned plan.
    u (N, nu): the plan (inputs of the intervals); x (N+1, nx): its RK4 nodes (deviation
    coordinates, x[0] = x0).  For "infeasible" the plan of least violation (phase-1 solution).
    iterations: SLSQP iterations (all phases).  evaluations: trajectory evaluations (all phases).
    solve_time_s: wall time [s].  max_violation: largest constraint violation (>= 0).
    violated_constraint: name, time and amount of the most violated constraint, None when feasible.
    terminal_level: E(x_N) (compare with alpha).  message: SLSQP's or the phase-1 verdict.
    """

    status: str
    feasible: bool
    cost: float
    u: np.ndarray
    x: np.ndarray
    iterations: int
    evaluations: int
    solve_time_s: float
    max_violation: float
    violated_constraint: str | None
    terminal_level: float
    message: str


# ----------------------------------------------------------------------------------------------
# Single-shooting chain rule (model independent: arrays only).
# ----------------------------------------------------------------------------------------------


@nb.njit(cache=True)
def _chain(Ssub, g, Jhsub, sel, nu, dE, Phi, grad, Jh, dEdU):
    """Chain the per-interval sensitivities of a single-shooting trajectory.

    Ssub (N, M+1, nx, nw): grid-state sensitivities to w_k = (x_k, u_k); g (N, nw) stage-cost
    gradients; Jhsub (N, M, nh, nw) path sensitivities at grid points 1..M; sel (nS,) the grid
    indices (0..M-1) that carry path rows; dE (nx,) the terminal-cost gradient at x_N.
    Outputs: Phi (nx, N nu) = d x_N / dU; grad (N nu,) = d(sum q_k) / dU; Jh (N nS nh, N nu) the
    path Jacobian, row (k nS + s) nh + l (entries right of interval k's block are never written:
    preallocate with zeros); dEdU (N nu,) = d E(x_N) / dU.
    """
    N = Ssub.shape[0]
    M = Ssub.shape[1] - 1
    nx = Ssub.shape[2]
    nh = Jhsub.shape[2]
    nS = sel.shape[0]
    tmp = np.empty((nx, N * nu))
    row = np.empty(N * nu)
    for i in range(nx):
        for c in range(N * nu):
            Phi[i, c] = 0.0
    for c in range(N * nu):
        grad[c] = 0.0
    for k in range(N):
        c0 = k * nu
        _through_inputs(g[k], nx, nu, Phi, c0, row)
        for c in range(c0 + nu):
            grad[c] += row[c]
        for s in range(nS):
            for l in range(nh):
                _through_inputs(Jhsub[k, sel[s], l], nx, nu, Phi, c0, Jh[(k * nS + s) * nh + l])
        for i in range(nx):
            _through_inputs(Ssub[k, M, i], nx, nu, Phi, c0, tmp[i])
        for i in range(nx):
            for c in range(c0 + nu):
                Phi[i, c] = tmp[i, c]
    for c in range(N * nu):
        acc = 0.0
        for i in range(nx):
            acc += dE[i] * Phi[i, c]
        dEdU[c] = acc


@nb.njit(cache=True, inline='always')
def _through_inputs(w, nx, nu, Phi, c0, out):
    """A derivative w (nw,) with respect to (x_k, u_k) as one with respect to the inputs u_0..u_k:
    out[:c0] = w[:nx] Phi[:, :c0] (x_k = x_k(u_0..u_{k-1})), out[c0:c0+nu] = w[nx:]."""
    for c in range(c0):
        acc = 0.0
        for i in range(nx):
            acc += w[i] * Phi[i, c]
        out[c] = acc
    for j in range(nu):
        out[c0 + j] = w[nx + j]


class ShootingProblem:
    """The discretised Problem 1 at a fixed initial state, as a function of the inputs only.

    :meth:`evaluate` integrates the RK4 trajectory from x0 under u (N, nu) and fills, for that u:
    ``cost`` (3), ``grad`` (N nu,) its gradient with respect to u (row-major flattening of u),
    ``cons`` (m,) the inequality constraints in the form c >= 0 and ``jac`` (m, N nu) their
    Jacobian, ``x`` (N+1, nx) the nodes, ``E`` the terminal level.  Row order of ``cons``: the path
    rows ``h - h_min`` (finite lower bounds), then ``h_max - h`` (finite upper bounds), each over
    the constrained grid points in time order, then the terminal row ``alpha - E(x_N)``.
    The last point is cached: a repeated call at the same u costs nothing.
    """

    def __init__(self, ocp: OCP, x0):
        if not isinstance(ocp, OCP):
            raise TypeError(f"ocp: expected a rti_qih.ocp.OCP, got {type(ocp).__name__}")
        model = ocp.model
        self.ocp = ocp
        self.x0 = as_finite_array(x0, "x0", (model.nx,)).copy()
        N, M, nx, nu, nh = ocp.N, ocp.M, model.nx, model.nu, model.nh
        self.n = N * nu
        self._kern = model.kernels
        self._p = np.ascontiguousarray(model.p)
        self._kind = int(ocp.terminal.kind)
        self._P = np.ascontiguousarray(ocp.terminal.P, dtype=float)
        self.alpha = float(ocp.terminal.alpha)
        self.lin = IntervalLinearisation(model, N, M, ocp.terminal.kind, ocp.W)
        self._dE = np.zeros(nx)
        self._HE = np.zeros((nx, nx))
        self._Phi = np.zeros((nx, self.n))
        self._gq = np.zeros(self.n)
        self._dEdU = np.zeros(self.n)
        self._sel = np.arange(M, dtype=np.int64) if ocp.path_on_grid else np.array([M - 1], dtype=np.int64)
        nS = self._sel.size
        self._Jh = np.zeros((N * nS * nh, self.n))
        # constrained grid points: interval k, grid index sel[s] + 1 -> time (k M + sel[s] + 1) h
        steps = (np.arange(N)[:, None] * M + self._sel[None, :] + 1).reshape(-1)
        times = np.repeat(steps * ocp.h, nh)
        funcs = np.tile(np.arange(nh), N * nS)
        lo = np.flatnonzero(np.isfinite(ocp.h_min[funcs]))
        hi = np.flatnonzero(np.isfinite(ocp.h_max[funcs]))
        self._lo, self._hi = lo, hi
        self._hmin = ocp.h_min[funcs[lo]]
        self._hmax = ocp.h_max[funcs[hi]]
        self.n_path = lo.size + hi.size
        self.m = self.n_path + 1
        self.row_time = np.concatenate([times[lo], times[hi], [N * ocp.delta]])
        self.row_func = np.concatenate([funcs[lo], funcs[hi], [-1]])
        self.row_side = np.concatenate([np.zeros(lo.size, int), np.ones(hi.size, int), [2]])
        self.cons = np.zeros(self.m)
        self.jac = np.zeros((self.m, self.n))
        self.x = np.zeros((N + 1, nx))
        self.cost = math.nan
        self.grad = np.zeros(self.n)
        self.E = math.nan
        self.evaluations = 0
        self._key = None
        self._us = np.zeros((N, nu))

    def evaluate(self, u) -> None:
        """Evaluate at u (N, nu) or its flattening (N nu,) [input units]; results in attributes."""
        u = np.asarray(u, dtype=float)
        key = u.tobytes()
        if key == self._key:
            return
        ocp, kern, p = self.ocp, self._kern, self._p
        N, M = ocp.N, ocp.M
        us = self._us
        us.reshape(-1)[:] = u.reshape(-1)
        x = self.x
        x[0] = self.x0
        for k in range(N):
            kern.rk4_simulate(x[k], us[k], p, ocp.h, M, x[k + 1])
        lin = self.lin
        stage = lin.evaluate(x, us, ocp.h)  # defects are 0 to round-off: x is the RK4 rollout
        self.E = kern.terminal_cost(self._kind, x[N], self._P, p, self._dE, self._HE)
        _chain(lin.Ssub, lin.g, lin.Jhsub, self._sel, ocp.model.nu, self._dE, self._Phi, self._gq,
               self._Jh, self._dEdU)
        self.cost = float(stage + self.E)
        np.add(self._gq, self._dEdU, out=self.grad)
        hflat = lin.hsub[:, self._sel, :].reshape(-1)
        nlo = self._lo.size
        c, J = self.cons, self.jac
        np.subtract(hflat[self._lo], self._hmin, out=c[:nlo])
        np.subtract(self._hmax, hflat[self._hi], out=c[nlo:self.n_path])
        c[-1] = self.alpha - self.E
        J[:nlo] = self._Jh[self._lo]
        np.negative(self._Jh[self._hi], out=J[nlo:self.n_path])
        np.negative(self._dEdU, out=J[-1])
        self.evaluations += 1
        self._key = key

    def violation(self) -> tuple[float, int]:
        """(largest violation max(0, -c_i), its row) at the last evaluated point."""
        i = int(np.argmin(self.cons))
        return max(0.0, -float(self.cons[i])), i

    def describe(self, row: int) -> str:
        """Name, time and amount of constraint row ``row`` at the last evaluated point."""
        amount = -float(self.cons[row])
        if self.row_side[row] == 2:
            return f"terminal: E(x_N) - alpha = {amount:.4g}"
        side = "h_min - h" if self.row_side[row] == 0 else "h - h_max"
        return f"path: h[{self.row_func[row]}] at t = {self.row_time[row]:.4g} s: {side} = {amount:.4g}"


def _initial_guess(ocp: OCP, x0: np.ndarray) -> np.ndarray:
    """The terminal law k(x) clipped to U along its own RK4 rollout (N, nu): the cold start."""
    model = ocp.model
    us = np.empty((ocp.N, model.nu))
    x, nxt = x0.copy(), np.empty(model.nx)
    for k in range(ocp.N):
        us[k] = np.clip(ocp.terminal.law(model, x), ocp.u_min, ocp.u_max)
        model.kernels.rk4_simulate(x, us[k], model.p, ocp.h, ocp.M, nxt)
        x[:] = nxt
    return us


class _Run:
    """One solve: the problem, the scaled box of z = u / scale, tolerances and the iteration count.

    tol: relative optimality tolerance; feas: absolute feasibility tolerance max(tol, _FEAS_FLOOR).
    """

    def __init__(self, ocp: OCP, x0, tol, max_iter, warm_start):
        self.t_start = time.perf_counter()
        if not isinstance(ocp, OCP):
            raise TypeError(f"ocp: expected a rti_qih.ocp.OCP, got {type(ocp).__name__}")
        self.tol = positive_float(tol, "tol")
        self.feas = max(self.tol, _FEAS_FLOOR)
        self.max_iter = positive_int(max_iter, "max_iter")
        self.prob = ShootingProblem(ocp, x0)
        if isinstance(warm_start, NLPResult):
            warm_start = warm_start.u
        if warm_start is None:
            u0 = _initial_guess(ocp, self.prob.x0)
        else:
            u0 = as_finite_array(warm_start, "warm_start", (ocp.N, ocp.model.nu))
        s = np.maximum(np.abs(ocp.u_min), np.abs(ocp.u_max))
        self.scale = np.tile(np.where(s > 0, s, 1.0), ocp.N)
        self.lo, self.hi = np.tile(ocp.u_min, ocp.N) / self.scale, np.tile(ocp.u_max, ocp.N) / self.scale
        self.bounds = list(zip(self.lo, self.hi))
        self.z0 = np.clip(u0.reshape(-1) / self.scale, self.lo, self.hi)
        self.iterations = 0

    def violation(self, z) -> float:
        self.prob.evaluate(z * self.scale)
        return self.prob.violation()[0]

    def optimise(self, z0):
        """Phase 2 from z0: (SLSQP result, clipped end point).

        SLSQP's accuracy ``acc`` is absolute, both on the change of the objective and on the summed
        constraint violation.  With acc = tol J_ref (J_ref the objective at the start, at least
        _COST_FLOOR) and the constraints multiplied by acc / feas, the objective is accurate to tol
        relative and the constraints to feas absolute; the QP subproblems do not depend on scaling.
        """
        prob, scale = self.prob, self.scale
        prob.evaluate(z0 * scale)
        acc = self.tol * max(prob.cost, _COST_FLOOR)
        cs = acc / self.feas

        def fun(z):
            prob.evaluate(z * scale)
            return prob.cost

        def jac(z):
            prob.evaluate(z * scale)
            return prob.grad * scale

        def cfun(z):
            prob.evaluate(z * scale)
            return prob.cons * cs

        def cjac(z):
            prob.evaluate(z * scale)
            return prob.jac * (cs * scale)

        res = minimize(fun, z0, jac=jac, method="SLSQP", bounds=self.bounds,
                       constraints=[{"type": "ineq", "fun": cfun, "jac": cjac}],
                       options={"ftol": acc, "maxiter": self.max_iter})
        self.iterations += int(res.nit)
        return res, np.clip(res.x, self.lo, self.hi)

    def restore(self, z0):
        """Phase 1 from z0: ``min s_path + s_term`` (module docstring), halted once feasible.

        Returns (z, verdict, message): verdict None when z is feasible, else "infeasible" (SLSQP
        stopped at a stationary point of the violation) or "failed"; z the least-violation plan.
        """
        prob, scale, n, npath = self.prob, self.scale, self.prob.n, self.prob.n_path
        ocp = prob.ocp
        bound = np.fmax(np.abs(np.where(np.isfinite(ocp.h_min), ocp.h_min, 0.0)),
                        np.abs(np.where(np.isfinite(ocp.h_max), ocp.h_max, 0.0)))
        per_row = bound[prob.row_func[:npath]]
        row_scale = np.concatenate([np.where(per_row > 0, per_row, 1.0), [prob.alpha]])
        grad = np.zeros(n + 2)
        grad[n:] = 1.0
        jac_s = np.zeros((prob.m, 2))
        jac_s[:npath, 0] = 1.0
        jac_s[npath, 1] = 1.0

        def cfun(zs):
            prob.evaluate(zs[:n] * scale)
            return prob.cons / row_scale + jac_s @ zs[n:]

        def cjac(zs):
            prob.evaluate(zs[:n] * scale)
            return np.hstack([prob.jac * (scale / row_scale[:, None]), jac_s])

        def halt_when_feasible(intermediate_result):
            if self.violation(intermediate_result.x[:n]) <= 0.1 * self.feas:
                raise StopIteration

        prob.evaluate(z0 * scale)
        r = prob.cons / row_scale
        s0 = [max(0.0, -float(r[:npath].min(initial=0.0))), max(0.0, -float(r[npath]))]
        res = minimize(lambda zs: zs[n] + zs[n + 1], np.concatenate([z0, s0]), jac=lambda zs: grad,
                       method="SLSQP", bounds=self.bounds + [(0.0, None), (0.0, None)],
                       constraints=[{"type": "ineq", "fun": cfun, "jac": cjac}],
                       options={"ftol": 0.1 * self.feas, "maxiter": self.max_iter}, callback=halt_when_feasible)
        self.iterations += int(res.nit)
        z = np.clip(res.x[:n], self.lo, self.hi)
        if self.violation(z) <= self.feas:
            return z, None, ""
        verdict = "infeasible" if res.status in (0, _NO_DESCENT) else "failed"
        return z, verdict, f"phase 1 (least violation): {res.message}"

    def result(self, z, status: str, message: str) -> NLPResult:
        prob = self.prob
        viol = self.violation(z)
        row = prob.violation()[1]
        feasible = viol <= self.feas
        return NLPResult(status=status, feasible=bool(feasible), cost=prob.cost,
                         u=(z * self.scale).reshape(prob.ocp.N, -1), x=prob.x.copy(), iterations=self.iterations,
                         evaluations=prob.evaluations, solve_time_s=time.perf_counter() - self.t_start,
                         max_violation=viol, violated_constraint=None if feasible else prob.describe(row),
                         terminal_level=float(prob.E), message=message)


def solve_nlp(ocp: OCP, x0, *, tol: float = 1e-8, max_iter: int = 500, warm_start=None) -> NLPResult:
    """Solve the discretised Problem 1 of ``ocp`` from x0 (nx,) [deviation coordinates] to convergence.

    tol: relative optimality tolerance: SLSQP stops when an iteration changes the objective by less
    than tol max(J_start, 1e-6); the inputs are then accurate to about sqrt(tol) of their range
    (docs/benchmarks.md, The reference NLP).  A plan is ``feasible``
    when no constraint is violated by more than max(tol, 1e-10).  1e-8 for validation, 1e-4 like
    the paper.  max_iter: SLSQP iterations per phase.  warm_start: an initial plan u (N, nu), or a
    previous :class:`NLPResult` (clipped to U); default: the terminal law along its own rollout.
    Starts with phase 1 when the initial plan is infeasible (module docstring).
    Returns an :class:`NLPResult`; numerical failures are reported in ``status``, never raised.
    """
    run = _Run(ocp, x0, tol, max_iter, warm_start)
    z, status, message = run.z0, None, ""
    if run.violation(z) > run.feas:
        z, status, message = run.restore(z)
    for attempt in range(2 if status is None else 0):
        res, z_new = run.optimise(z)
        message = f"SLSQP: {res.message}" + (" (after a restart)" if attempt else "")
        if run.violation(z_new) <= run.feas:
            if res.status in (0, _ITERATION_LIMIT):
                z, status = z_new, ("optimal" if res.status == 0 else "iteration_limit")
                break
            z = z_new  # stalled at a feasible point: restart there with a fresh BFGS Hessian
        else:  # stalled at an infeasible point: restart from a feasible point of the violation problem
            z_back, verdict, _ = run.restore(z_new)
            if verdict is None:
                z = z_back
    if status is None:
        status = "failed"
        message += "; returning the last feasible plan"
    return run.result(z, status, message)


def find_feasible(ocp: OCP, x0, *, tol: float = 1e-6, max_iter: int = 500, warm_start=None) -> NLPResult:
    """Phase 1 only: a plan meeting every constraint of Problem 1 within tol, without optimising.

    Arguments as :func:`solve_nlp`.  ``status`` is "feasible" (``cost`` is then (3) of that plan,
    not the optimum), "infeasible" (a stationary point of the violation; ``violated_constraint``
    names the worst row) or "failed" (phase 1 stopped elsewhere, e.g. at its iteration limit).
    """
    run = _Run(ocp, x0, tol, max_iter, warm_start)
    z, status, message = run.z0, "feasible", "the initial plan is feasible"
    if run.violation(z) > run.feas:
        z, verdict, message = run.restore(z)
        status, message = verdict or "feasible", message or "phase 1 reached a feasible plan"
    return run.result(z, status, message)


class NLPController:
    """The exact NMPC as a closed-loop controller: one converged NLP per sampling instant.

    ``reset(x0)`` forgets the previous plan; ``step(x)`` solves Problem 1 at the measured state
    x (nx,) [deviation coordinates], warm-started from the previous plan shifted by one interval
    with the appended input k(x_N) (the terminal law at the previous predicted end state, clipped
    to U) as in (10), and returns the first input u (nu,), always finite and inside U.
    When the solve does not return a feasible plan, the controller applies the shifted previous
    plan (the candidate of (10)), else the terminal law clipped to U.
    ``records``: one dict per step {"status", "iterations", "solve_time_s", "cost", "terminal_level"}
    ("status" is the NLP's, or "fallback_shifted" / "fallback_terminal_law" when the fallback was
    applied; "terminal_level" E(x_N) of the plan applied, NaN without one);
    ``last``: the last :class:`NLPResult`.
    """

    def __init__(self, ocp: OCP, tol: float = 1e-4, max_iter: int = 500):
        if not isinstance(ocp, OCP):
            raise TypeError(f"ocp: expected a rti_qih.ocp.OCP, got {type(ocp).__name__}")
        self.ocp = ocp
        self.tol = positive_float(tol, "tol")
        self.max_iter = positive_int(max_iter, "max_iter")
        self.records: list[dict] = []
        self.last: NLPResult | None = None
        self._plan: np.ndarray | None = None
        self._x_end: np.ndarray | None = None

    def reset(self, x0=None) -> None:
        """Forget the plan and the records; x0 (nx,), if given, is only validated."""
        if x0 is not None:
            as_finite_array(x0, "x0", (self.ocp.model.nx,))
        self.records, self.last, self._plan, self._x_end = [], None, None, None

    def terminal_levels(self) -> np.ndarray:
        """E(x_N) of every step's plan (steps,), NaN for a step without a plan (as the RTI's)."""
        return np.array([r["terminal_level"] for r in self.records])

    def _shifted(self) -> np.ndarray | None:
        if self._plan is None:
            return None
        ocp = self.ocp
        tail = np.clip(ocp.terminal.law(ocp.model, self._x_end), ocp.u_min, ocp.u_max)
        return np.vstack([self._plan[1:], tail[None, :]])

    def step(self, x) -> np.ndarray:
        """Solve at x (nx,) and return the first input (nu,) [input units]."""
        ocp = self.ocp
        x = as_finite_array(x, "x", (ocp.model.nx,))
        guess = self._shifted()
        res = solve_nlp(ocp, x, tol=self.tol, max_iter=self.max_iter, warm_start=guess)
        self.last = res
        status = res.status
        if res.feasible:
            self._plan, self._x_end = res.u, res.x[-1]
        elif guess is not None:
            status = "fallback_shifted"
            self._plan = guess
            xs = np.empty((ocp.N + 1, ocp.model.nx))
            xs[0] = x
            for k in range(ocp.N):
                ocp.model.kernels.rk4_simulate(xs[k], guess[k], ocp.model.p, ocp.h, ocp.M, xs[k + 1])
            self._x_end = xs[-1]
        else:
            status = "fallback_terminal_law"
            self._plan = None
        level = math.nan if self._plan is None else float(ocp.terminal.level(ocp.model, self._x_end))
        self.records.append({"status": status, "iterations": res.iterations, "solve_time_s": res.solve_time_s,
                             "cost": res.cost, "terminal_level": level})
        if self._plan is not None:
            u = self._plan[0]
        else:
            u = ocp.terminal.law(ocp.model, x)
        u = np.clip(u, ocp.u_min, ocp.u_max)
        if not np.all(np.isfinite(u)):
            u = np.clip(np.zeros(ocp.model.nu), ocp.u_min, ocp.u_max)
        return u.copy()
