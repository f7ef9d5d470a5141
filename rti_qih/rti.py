"""The real-time-iteration controller: one linearised sparse QP per sampling period.

Per sample (docs/design.md §8):
  prepare()     before the new state is known: shift the trajectory (the appended interval runs
                the terminal law, as in (10)), linearise all intervals, write the scaled QP values
                in place, update OSQP (its refactorisation happens here); with presolve=True also
                solve the QP at the predicted state (docs/design.md §10).
  feedback(x)   embed the measured state in the initial-state rows, warm-start from the shifted
                solution (after a presolve: its verified tangential predictor, else ADMM from its
                iterates), solve, apply the full step; returns the first input.
  step(x)       both.

Each phase is one compiled call (rti_qih.rti_phases) on a workspace over this controller's
arrays, calling OSQP's C API (docs/design.md §9) or, with ``compiled=False`` and where OSQP's ABI
check fails, OSQP's Python API through a callback (rti_qih.osqp_solver); the start-up SQP runs on
pieces of the same compiled phases.  The controller's scalar state lives in two state vectors
(``_fstate``, ``_istate``) shared with them.

Fallback: an unsolved or non-finite QP solution applies the shifted plan's first input or the
terminal law, clipped to U (docs/design.md §8).
Recovery: the soft rows run at the recovery weights while a slack must be active (docs/design.md §11).
Start-up: :meth:`reset` runs the SQP on the QP path to convergence (docs/design.md §12).
Start-up rehearsal: :meth:`reset` ends by rehearsing the first real-time steps on the model; they are
warm-started from it, the first ones linearised at its converged plans (docs/design.md §12).
"""
from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass

import numba as nb
import numpy as np

from rti_qih import active_set, osqp_native, predictor, rti_phases
from rti_qih.fine_polytope import FinePolytope, default_terminal_set
from rti_qih.integrator import IntervalLinearisation
from rti_qih.ocp import OCP
from rti_qih.options import RTIOptions, options_from
from rti_qih.osqp_solver import SOLVED, STATUS_NAMES, QPSolver, SolveInfo
from rti_qih.rti_phases import (F_LEVEL, F_MU, F_PROJECTION, F_SLACK, F_SOLVED_L1, F_TERM_NORM, F_VIOLATION,
                                F_W_PATH, F_W_TERM, I_CONVERGED, I_HAS_PLAN, I_PREPARE_NS, I_PRESOLVE_ITERATIONS,
                                I_PRESOLVED, I_REHEARSED, I_RESELECTIONS, I_SAME_FACETS, I_SHIFT_PENDING, I_STARTUP,
                                I_PROFILE, I_STATUS, I_STEPS, N_FSTATE, N_ISTATE, N_PIECES, NOT_A_VECTOR)
from rti_qih.qp import OSQP_INFTY, QPLayout, QPScaling
from rti_qih.validation import as_finite_array, positive_int

#: The feedback's fast-path checks: the clock and the one dtype taken without conversion.
_now_ns = time.perf_counter_ns
_FLOAT64 = np.dtype(np.float64)
_NDARRAY = np.ndarray
#: The compiled entry points time themselves from the caller's perf_counter_ns (else t0 is None).
_ENTRY_CLOCK = rti_phases.ENTRY_CLOCK

#: Per-step status codes beyond OSQP's: the step used the fallback input.
FALLBACK_SHIFTED_PLAN = "fallback_shifted_plan"
FALLBACK_TERMINAL_LAW = "fallback_terminal_law"

#: The start-up rehearsal's steps linearised at its converged plans when RTIOptions.converged_steps is None
#: (docs/design.md §12): the first shifted steps' single QP is where the RTI lags the moving optimum most.
DEFAULT_CONVERGED_STEPS = 2


class StepRecords:
    """Preallocated per-step statistics (a ring buffer of ``capacity`` steps; no per-step allocation).

    Arrays (length capacity): prepare_ns, feedback_ns [ns] (the preparation's time and the
    feedback call's; for a step() the preparation timed inside the call and the rest of the call);
    status (OSQP status value, or
    -1 fallback to the shifted plan, -2 fallback to the terminal law), osqp_status (OSQP's value),
    iterations, osqp_solve_ns (OSQP's own solve time), slack (largest slack of the solution),
    plan_xN (capacity, nx) the last node of the plan after the step
    (:meth:`RTIController.terminal_levels`),
    projection (amount the applied input had to be moved into U; ADMM satisfies bounds to its
    tolerance), slack_l1 the path rows' L1 weight of the step's QP (below OCP.slack_l1 while
    recovering), presolve_iterations the ADMM iterations of the prepare's presolve (0: none),
    predicted 1 when the step used the presolve's verified tangential predictor (rti_qih.predictor;
    0 ADMM iterations), else 0.
    """

    #: The most steps a record holds (about (nx + 11) 8-byte values a step: 1.2 GB for nx = 4).
    MAX_CAPACITY = 10_000_000

    def __init__(self, capacity: int, nx: int):
        capacity = positive_int(capacity, "record_capacity")
        if capacity > self.MAX_CAPACITY:
            raise ValueError(f"record_capacity: at most {self.MAX_CAPACITY} steps, got {capacity}")
        self.capacity = capacity
        self.count_array = np.zeros(1, dtype=np.int64)  # steps recorded (written by compiled code too)
        self.prepare_ns = np.zeros(capacity, dtype=np.int64)
        self.feedback_ns = np.zeros(capacity, dtype=np.int64)
        self.status = np.zeros(capacity, dtype=np.int64)
        self.osqp_status = np.zeros(capacity, dtype=np.int64)
        self.iterations = np.zeros(capacity, dtype=np.int64)
        self.osqp_solve_ns = np.zeros(capacity, dtype=np.int64)
        self.slack = np.zeros(capacity)
        self.plan_xN = np.zeros((capacity, nx))
        self.projection = np.zeros(capacity)
        self.slack_l1 = np.zeros(capacity)
        self.presolve_iterations = np.zeros(capacity, dtype=np.int64)
        self.predicted = np.zeros(capacity, dtype=np.int64)

    @property
    def count(self) -> int:
        """Steps recorded since the last clear (the buffer holds the last ``capacity``)."""
        return int(self.count_array[0])

    def clear(self) -> None:
        self.count_array[0] = 0

    def append(self, prepare_ns: int, feedback_ns: int, status: int, osqp_status: int, iterations: int,
               osqp_solve_ns: int, slack: float, projection: float, plan_xN: np.ndarray, slack_l1: float,
               presolve_iterations: int, predicted: int = 0) -> None:
        """Record one step (overwrites the oldest once ``capacity`` steps are held)."""
        i = self.count_array[0] % self.capacity
        self.prepare_ns[i] = prepare_ns
        self.feedback_ns[i] = feedback_ns
        self.status[i] = status
        self.osqp_status[i] = osqp_status
        self.iterations[i] = iterations
        self.osqp_solve_ns[i] = osqp_solve_ns
        self.slack[i] = slack
        self.projection[i] = projection
        self.plan_xN[i] = plan_xN
        self.slack_l1[i] = slack_l1
        self.presolve_iterations[i] = presolve_iterations
        self.predicted[i] = predicted
        self.count_array[0] += 1

    def view(self, name: str) -> np.ndarray:
        """The recorded values of ``name`` in step order (the last ``capacity`` steps)."""
        arr = getattr(self, name)
        if self.count <= self.capacity:
            return arr[: self.count]
        start = self.count % self.capacity
        return np.concatenate([arr[start:], arr[:start]])

    def status_names(self) -> list[str]:
        """Status of every recorded step as names ('solved', 'fallback_shifted_plan', ...)."""
        names = {-1: FALLBACK_SHIFTED_PLAN, -2: FALLBACK_TERMINAL_LAW, **STATUS_NAMES}
        return [names.get(int(s), "unknown") for s in self.view("status")]


@dataclass
class StartupReport:
    """The start-up SQP at the initial state: iterations, final step size, wall time [s], status,
    OSQP iterations in all, and the QP solves retried with a fixed rho (RTIOptions.startup_retry_rho)."""

    iterations: int
    step_norm: float
    time_s: float
    converged: bool
    qp_iterations: int
    qp_retries: int = 0


def _terminal_set(ocp: OCP, options: RTIOptions):
    """RTIOptions.terminal as a FinePolytope, a fixed Polytope or None (the linearised ellipsoid);
    TypeError/ValueError naming ``terminal`` otherwise.  "polytope" is
    rti_qih.fine_polytope.default_terminal_set (with a one-line warning where that is the grid-free
    set); any choice warns when the terminal law held over an interval does not keep Omega
    (_sampled_law_growth)."""
    terminal = options.terminal
    growth = _sampled_law_growth(ocp)
    if growth >= 1.0:
        warnings.warn(f"rti_qih: the terminal law held over delta = {ocp.delta:g} s increases E by {growth:.3g}x per "
                      f"interval near the origin (its fast modes outrun the hold): each shifted plan's appended node "
                      f"leaves Omega; use a smaller delta or slower terminal weights (larger R)", RuntimeWarning,
                      stacklevel=3)
    if terminal is None or (isinstance(terminal, str) and terminal == "ellipsoid"):
        return None
    if isinstance(terminal, str):  # "polytope" (RTIOptions checked the name)
        if ocp.model.nx == 1:  # the ellipsoid is an interval: two facets are exact
            from rti_qih.polytope import Polytope

            r = math.sqrt(ocp.terminal.alpha / float(ocp.terminal.P[0, 0]))
            return Polytope(H=np.array([[1.0], [-1.0]]), h=np.array([r, r]), vertices=np.array([[r], [-r]]),
                            method="interval", volume_ratio=1.0, volume_ratio_se=0.0)
        polytope, why = default_terminal_set(ocp.terminal.P, ocp.terminal.alpha, level=options.polytope_level,
                                              carried=options.carried)
        if why is not None:
            warnings.warn(f"rti_qih: {why}", RuntimeWarning, stacklevel=3)
        return polytope
    if isinstance(terminal, FinePolytope):
        if terminal.n != ocp.model.nx:
            raise ValueError(f"terminal: a FinePolytope of dimension {terminal.n} for a model with nx={ocp.model.nx}")
        return terminal
    if not isinstance(getattr(terminal, "H", None), np.ndarray) or not isinstance(getattr(terminal, "h", None),
                                                                                  np.ndarray):
        raise TypeError(f"terminal: expected 'polytope', 'ellipsoid', a FinePolytope or a Polytope (H x <= h), "
                        f"got {type(terminal).__name__}")
    H, h = terminal.H, terminal.h
    if H.ndim != 2 or H.shape[1] != ocp.model.nx or h.shape != (H.shape[0],):
        raise ValueError(f"terminal: expected H of shape (facets, {ocp.model.nx}) and h of shape (facets,), "
                         f"got {H.shape} and {h.shape}")
    return terminal


def _sampled_law_growth(ocp: OCP) -> float:
    """The largest factor by which one interval of the shifted plan's appended law (the terminal law
    at the interval's start, held over delta, integrated as the shift does: the model's
    rollout_terminal_law) multiplies E near the origin: the largest generalised eigenvalue of
    (F' HE F, HE) with F the interval's map linearised at 0 (central differences) and HE = J' P J the
    terminal cost's Hessian there.  Below 1 the held law keeps the small level sets of E invariant, as
    the continuous law of (10) does; the design's decrease is a property of the continuous law, which
    a hold over delta keeps only while delta is short against its closed loop's time constants."""
    model, term = ocp.model, ocp.terminal
    nx, nu = model.nx, model.nu
    xs, us = np.zeros((2, nx)), np.zeros((1, nu))
    _, J = model.terminal_output(np.zeros(nx), term.kind)
    HE = J.T @ term.P @ J
    F = np.empty((nx, nx))
    for i in range(nx):
        step = math.sqrt(1e-10 * term.alpha / HE[i, i])  # E(step e_i) = 1e-10 alpha: inside U, nearly linear
        for sign in (1.0, -1.0):
            x0 = np.zeros(nx)
            x0[i] = sign * step
            model.kernels.rollout_terminal_law(int(term.kind), x0, term.K, model.p, ocp.h, ocp.M, ocp.u_min,
                                               ocp.u_max, xs, us)
            F[:, i] = xs[1] if sign > 0 else (F[:, i] - xs[1]) / (2.0 * step)
    import scipy.linalg as sla

    return float(sla.eigh(F.T @ HE @ F, HE, eigvals_only=True)[-1])


class _Entries:
    """The compiled phases' entry points (rti_qih.rti_phases, "entry points"; feedback_out and step None
    where they do not apply) with the workspace's address and the output the next feedback writes into
    (allocated by prepare(), before the state arrives; None when there is none).  One small object, so that the per-step
    Python work reads one cache line instead of five entries of the controller's attribute
    dictionary, which is cold between two samples."""

    __slots__ = ("address", "prepare", "feedback", "feedback_out", "step", "u", "clock", "raw")

    def __init__(self) -> None:
        self.address, self.prepare, self.feedback, self.feedback_out, self.step = 0, None, None, None, None
        self.u, self.clock = None, False
        self.raw = False  # the entries take the state as an ObjectAddress and check it themselves


class _NoSolver:
    """The solver fields of a workspace made before the solver (RTIController._workspace): arrays of
    the types a solver's views have, a handle no phase calls."""

    def __init__(self, n: int, m: int):
        self.handle = (0, osqp_native.WHEEL)
        self.x, self.y = np.zeros(n), np.zeros(m)
        self.status_val, self.iterations = np.zeros(1, dtype=np.int32), np.zeros(1, dtype=np.int32)
        self.solve_time, self.eps_abs, self.eps_rel = np.zeros(1), np.zeros(1), np.zeros(1)
        self.check_termination = np.zeros(1, dtype=np.int32)


def _raising(entry, solver: QPSolver):
    """The compiled entry ``entry`` raising, after its call, the exception the QPSolver's callback kept
    (rti_qih.osqp_solver.QPSolver._call: nothing can propagate through the compiled code)."""
    def call(*args):
        code = entry(*args)
        if solver.error is not None:
            error, solver.error = solver.error, None
            raise error
        return code

    return call


class _Slot:
    """A scalar of the controller's state held in one of its state vectors (``_fstate`` float64,
    ``_istate`` int64, shared with the compiled phases), read as ``cast``."""

    def __init__(self, vector: str, index: int, cast):
        self.vector, self.index, self.cast = vector, index, cast

    def __get__(self, obj, owner=None):
        return self if obj is None else self.cast(getattr(obj, self.vector)[self.index])

    def __set__(self, obj, value) -> None:
        getattr(obj, self.vector)[self.index] = value


class RTIController:
    """Real-time-iteration NMPC of an :class:`OCP`.

    options: an :class:`rti_qih.options.RTIOptions` (default ``RTIOptions()``); keyword ``overrides``
    replace its fields (``RTIController(ocp, terminal="ellipsoid", presolve=True)``).  The options in use
    are :attr:`options`; ``rehearsal_steps`` and ``converged_steps`` hold their resolved values.
    """

    _mu = _Slot("_fstate", F_MU, float)
    _violation = _Slot("_fstate", F_VIOLATION, float)  # of the last measured state (_embed_state)
    _solved_l1 = _Slot("_fstate", F_SOLVED_L1, float)  # the path L1 weight of the last QP solved
    _slack = _Slot("_fstate", F_SLACK, float)
    _projection = _Slot("_fstate", F_PROJECTION, float)
    _term_norm = _Slot("_fstate", F_TERM_NORM, float)
    _last_level = _Slot("_fstate", F_LEVEL, float)
    _has_plan = _Slot("_istate", I_HAS_PLAN, bool)
    _shift_pending = _Slot("_istate", I_SHIFT_PENDING, bool)
    _presolved = _Slot("_istate", I_PRESOLVED, bool)  # the prepared QP was solved at the predicted state
    _presolve_iterations = _Slot("_istate", I_PRESOLVE_ITERATIONS, int)
    _status = _Slot("_istate", I_STATUS, int)
    _prepare_ns = _Slot("_istate", I_PREPARE_NS, int)
    _same_facets = _Slot("_istate", I_SAME_FACETS, int)  # linearisations carrying the last QP's active facets
    _reselections = _Slot("_istate", I_RESELECTIONS, int)  # within-step reselections of the fine polytope's facets
    _steps = _Slot("_istate", I_STEPS, int)  # feedbacks since the last start-up
    _rehearsed = _Slot("_istate", I_REHEARSED, int)  # steps of the start-up rehearsal held
    _converged = _Slot("_istate", I_CONVERGED, int)  # of which the first are converged plans
    _in_startup = _Slot("_istate", I_STARTUP, bool)  # the start-up SQP is running

    def __init__(self, ocp: OCP, options: RTIOptions | None = None, **overrides):
        if not isinstance(ocp, OCP):
            raise TypeError(f"ocp: expected an rti_qih.ocp.OCP (make_ocp), got {type(ocp).__name__}")
        self.options = opts = options_from(options, overrides)
        osqp_native.link_symbols()  # before any compiled phase is linked, whichever backend runs
        polytope = _terminal_set(ocp, opts)
        self.rehearsal_steps = ocp.N if opts.rehearsal_steps is None else opts.rehearsal_steps
        if opts.converged_steps is None:
            self.converged_steps = min(DEFAULT_CONVERGED_STEPS, self.rehearsal_steps)
        elif opts.converged_steps > self.rehearsal_steps:
            raise ValueError(f"converged_steps: expected an integer in [0, rehearsal_steps = "
                             f"{self.rehearsal_steps}], got {opts.converged_steps}")
        else:
            self.converged_steps = opts.converged_steps
        self.presolve = opts.presolve
        compiled, settings = opts.compiled, dict(opts.osqp_settings)
        self.ocp, self.polytope = ocp, polytope
        model, term = ocp.model, ocp.terminal
        self.model = model
        self.layout = lay = QPLayout(ocp, polytope, opts.path_rows)
        self.lin = IntervalLinearisation(model, ocp.N, ocp.M, term.kind, ocp.W)
        self._h1, self._Jh1 = self.lin.hsub[0, 0], self.lin.Jhsub[0, 0]  # grid point 1 (views)
        nx, nu, N = model.nx, model.nu, ocp.N
        self.xs = np.zeros((N + 1, nx))
        self.us = np.zeros((N, nu))
        self.K = np.ascontiguousarray(term.K)
        self.P = np.ascontiguousarray(term.P)
        self.kind = int(term.kind)
        self.dE, self.HE = np.zeros(nx), np.zeros((nx, nx))
        self.Px, self.Ax = lay.P_data.copy(), lay.A_data.copy()
        self.q, self.l, self.u = np.zeros(lay.n), np.zeros(lay.m), np.zeros(lay.m)
        self.l[lay.row_term:lay.row_term + lay.nf] = -OSQP_INFTY
        self.l[lay.row_slack:] = 0.0
        self.u[lay.row_slack:] = OSQP_INFTY
        self.fine = polytope if lay.fine_polytope else None
        if polytope is None:
            self.H_poly, self.h_poly = np.zeros((1, nx)), np.zeros(1)
        elif self.fine is not None:  # written by select_facets at every linearisation
            self.H_poly, self.h_poly = np.zeros((lay.nf, nx)), np.zeros(lay.nf)
        else:
            self.H_poly = np.array(polytope.H, dtype=float, order="C")  # writable copies: the compiled phases'
            self.h_poly = np.array(polytope.h, dtype=float, order="C")  # workspace holds one array type
        # the fine polytope's carried facets: ids (nf,), those of the QP the duals y come from, and
        # the terminal output at xbar_N with its Jacobian, work arrays of the selection
        self.facet_ids = np.zeros(lay.nf, dtype=np.int64)
        self._y_facet_ids = -np.ones(lay.nf, dtype=np.int64)
        self._yN, self._JN = np.zeros(nx), np.zeros((nx, nx))
        self._sel_work = np.zeros(nx + 2 * lay.nf)
        self._sel_iwork = np.zeros(2 * nx, dtype=np.int64)
        self._sel_x, self._sel_y, self._sel_ids = np.zeros(nx), np.zeros(nx), np.zeros(lay.nf, dtype=np.int64)
        self._top_id, self._top_H, self._top_h = np.zeros(1, dtype=np.int64), np.zeros((1, nx)), np.zeros(1)
        self._check_work = np.zeros(nx + 3)
        self._check_z, self._check_y = np.zeros(lay.n), np.zeros(lay.m)  # the solution checked
        # the start-up rehearsal's solution of each rehearsed step: plan, scaled duals and primal (slacks), facets
        R = self.rehearsal_steps
        self._reh_xs, self._reh_us = np.zeros((R, N + 1, nx)), np.zeros((R, N, nu))
        self._reh_y, self._reh_z = np.zeros((R, lay.m)), np.zeros((R, lay.n))
        self._reh_ids = -np.ones((R, lay.nf), dtype=np.int64)
        # OSQP works in the scaled space: zhat = z / D, yhat = c y / E (qp.QPScaling)
        self.z_ws = np.zeros(lay.n)
        self.y = np.zeros(lay.m)
        self.y_ws = np.zeros(lay.m)
        self.u_apply = np.zeros(nu)
        self._x_shape, self._u_shape = (nx,), (nu,)
        self._x_in = np.zeros(nx)  # the measured state handed to the compiled feedback
        self.u_law = np.zeros(nu)  # scratch of the compiled fallback (the terminal law at the state)
        self.records = StepRecords(opts.record_capacity, nx)
        self.startup: StartupReport | None = None
        self._fstate, self._istate = np.zeros(N_FSTATE), np.zeros(N_ISTATE, dtype=np.int64)
        self._pieces = np.zeros(N_PIECES, dtype=np.int64)  # the phases' pieces timed [ns] (time_pieces)
        self._exact_weights = np.array([ocp.slack_l1, ocp.terminal_slack_l1], dtype=float)
        self._recovery_weights = np.minimum(ocp.recovery_slack_l1, self._exact_weights)
        self._weights = self._fstate[F_W_PATH:F_W_TERM + 1]  # L1 weights in use (start-up homotopy, recovery)
        self._weights[:] = self._exact_weights
        self._solved_l1 = ocp.slack_l1
        self._x_last, self._x_pred = np.zeros(nx), np.zeros(nx)  # last measured state, its prediction
        self._term_norm = 1.0
        self.Px_s, self.Ax_s = np.zeros_like(self.Px), np.zeros_like(self.Ax)
        self.q_s, self.l_s, self.u_s = np.zeros(lay.n), np.zeros(lay.m), np.zeros(lay.m)
        # scaling factors: identity for the first (representative) linearisation, then frozen
        self._P_factor, self._A_factor = np.ones_like(self.Px), np.ones_like(self.Ax)
        self._q_factor, self._E_row = np.ones(lay.n), np.ones(lay.m)
        kern = self._kernels()
        self._ws = self._workspace(kern, None)  # for the linearisations that set the scaling (no solver yet)
        self._linearise()
        if lay.linearised_ellipsoid or lay.fine_polytope:  # a unit normal represents the (normalised) rows
            self.Ax[lay.pos_term] = 1.0 / math.sqrt(nx)
        self.scaling = sc = QPScaling(lay, self.Px, self.Ax, self.q)
        self._P_factor[:], self._A_factor[:] = sc.P_factor, sc.A_factor
        self._q_factor[:], self._E_row[:] = sc.q_factor, sc.E
        self._linearise()
        self.dual_shift_ratio = sc.E[lay.dual_shift] / sc.E
        self.E_x0 = sc.E[:nx].copy()
        self.D_x0 = sc.D[:nx].copy()
        P, A = lay.matrices()
        P.data[:] = self.Px_s
        A.data[:] = self.Ax_s
        problem = None if compiled is False else osqp_native.abi_problem()
        if compiled and problem is not None:
            raise RuntimeError(f"compiled: OSQP's C API cannot be driven directly ({problem})")
        if problem is not None:
            warnings.warn(f"rti_qih: OSQP's C API not usable ({problem}); using OSQP's Python API (slower)",
                          RuntimeWarning, stacklevel=2)
        if compiled is False or problem is not None:  # OSQP's Python API, which the phases reach by a callback
            self.solver = QPSolver(P, self.q_s, A, self.l_s, self.u_s, settings)
        else:
            self.solver = osqp_native.make_solver(P, self.q_s, A, self.l_s, self.u_s, settings, opts.osqp_backend)
        # the presolve's tangential predictor (rti_qih.predictor): its arrays (OSQP's tolerances: the
        # solver's (1,) arrays), and the struct over them (which borrows the arrays: rti_phases.new_struct)
        self._pred_arrays = predictor.predictor_values(lay, self.solver.eps_abs, self.solver.eps_rel)
        self._pred = rti_phases.new_struct(predictor.PredictorType, predictor.FIELDS, self._pred_arrays)
        self._ws = self._workspace(kern, self.solver)
        # the phases' compiled entry points: no dispatch on every call (docs/design.md §9) and the workspace
        # by address, x borrowed, timed inside (rti_phases, "entry points")
        self._entries = e = _Entries()
        ref = rti_phases.WorkspaceAt(nb.typeof(self._ws))
        e.address = rti_phases.workspace_address(self._ws)
        e.clock = _ENTRY_CLOCK  # the compiled entry points time themselves
        t0_type = nb.types.int64 if _ENTRY_CLOCK else nb.types.none
        vector = rti_phases.BorrowedVector()
        # the state: any object by address, checked inside, where NumPy's layout is confirmed
        e.raw = rti_phases.vector_abi() is not None
        state = rti_phases.ObjectAddress() if e.raw else vector
        e.prepare = rti_phases.prepare_at.compile((ref, vector, t0_type))
        e.feedback = rti_phases.feedback_at.compile((ref, state, vector, t0_type))
        if _ENTRY_CLOCK:  # feedback()'s fast path: the output prepare() handed over
            e.feedback_out = rti_phases.feedback_out_at.compile((ref, state, nb.types.int64))
        own_phases = type(self).prepare is RTIController.prepare and type(self).feedback is RTIController.feedback
        if own_phases and _ENTRY_CLOCK:  # step() as one call (a subclass's phases are called)
            e.step = rti_phases.step_at.compile((ref, state, vector, t0_type))
        if isinstance(self.solver, QPSolver):  # an exception inside its callback is raised after the call
            for name in ("prepare", "feedback", "feedback_out", "step"):
                if getattr(e, name) is not None:
                    setattr(e, name, _raising(getattr(e, name), self.solver))
        self._feedback_ns = self.records.feedback_ns  # the feedback's own record slot (no attribute chain)

    @property
    def osqp_backend(self) -> str:
        """Which OSQP runs the QPs: "native" (OSQP's embedded sources built on this machine,
        rti_qih.osqp_build), "wheel" (the osqp wheel's extension, through its C API) or "python"
        (OSQP's Python API, reached from the compiled phases through a callback)."""
        return self.solver.backend

    @property
    def compiled(self) -> bool:
        """True when the compiled phases (rti_qih.rti_phases) call OSQP's C API (False: OSQP's Python API,
        through a callback)."""
        return not isinstance(self.solver, QPSolver)

    def _kernels(self):
        """The model's kernels as the compiled phases call them (rti_phases.make_kernels), with the
        scratch array they share (``self._work``)."""
        o, lin, m = self.ocp, self.lin, self.model
        kind, h, M = int(self.kind), float(o.h), int(o.M)
        self._work = work = np.zeros(m.kernels.WORK)
        arg_types = {
            "linearize_all_work": (self.xs, self.us, m.p, h, M, kind, lin.W, lin.w_diag, lin.xsub, lin.Ssub, lin.q,
                                   lin.g, lin.H, lin.hsub, lin.Jhsub, lin.defects, work),
            "terminal_cost_work": (kind, self.xs[0], self.P, m.p, self.dE, self.HE, work),
            "shift_trajectory_work": (kind, self.xs, self.us, self.K, m.p, h, M, o.u_min, o.u_max, work),
            "rk4_simulate_work": (self._x_last, self.u_apply, m.p, h, M, self._x_pred, work),
            "rollout_terminal_law_work": (kind, self.xs[0], self.K, m.p, h, M, o.u_min, o.u_max, self.xs, self.us,
                                          work),
            "terminal_law_work": (kind, self.xs[0], self.K, m.p, self.u_law, work),
        }
        arg_types = {name: tuple(nb.typeof(a) for a in args) for name, args in arg_types.items()}
        return rti_phases.make_kernels(m.kernels, arg_types)

    def _workspace(self, kern, s):
        """The compiled phases' workspace over this controller's arrays and state vectors, its kernels
        ``kern`` and the solver ``s``; with s None (before the solver and the scaling exist) a workspace for
        :meth:`_linearise` only, the solver's and the scaling's fields placeholders of the same types."""
        o, lay, lin, m, rec = self.ocp, self.layout, self.lin, self.model, self.records
        kind, h, M, work = int(self.kind), float(o.h), int(o.M), self._work
        if s is None:
            nx = m.nx
            s = _NoSolver(lay.n, lay.m)
            D, c, E_x0, D_x0, ratio, pred = np.ones(lay.n), 1.0, np.ones(nx), np.ones(nx), np.ones(lay.m), \
                rti_phases.new_struct(predictor.PredictorType, predictor.FIELDS,
                                      predictor.predictor_values(lay, s.eps_abs, s.eps_rel))
        else:
            sc = self.scaling
            D, c, E_x0, D_x0, ratio, pred = sc.D, float(sc.c), self.E_x0, self.D_x0, self.dual_shift_ratio, self._pred
        if self.fine is not None:
            geometry, igeometry = self.fine.geometry, self.fine.igeometry
        else:  # never read: empty arrays of the same (read-only) types
            geometry, igeometry = np.zeros(0), np.zeros(0, dtype=np.int64)
            geometry.setflags(write=False)
            igeometry.setflags(write=False)
        values = {
            "kern": kern, "solver": s.handle, "sol_x": s.x, "sol_y": s.y, "osqp_status": s.status_val,
            "osqp_iter": s.iterations, "osqp_time": s.solve_time, "check_termination": s.check_termination,
            "kind": kind, "K": self.K, "P": self.P, "p": m.p, "h": h, "M": M, "W": lin.W, "w_diag": lin.w_diag,
            "u_min": o.u_min, "u_max": o.u_max, "h_min": o.h_min, "h_max": o.h_max, "alpha": float(o.terminal.alpha),
            "slack_l2": float(o.slack_l2), "terminal_slack_l2": float(o.terminal_slack_l2),
            "recovery_threshold": float(o.recovery_threshold), "exact_weights": self._exact_weights,
            "recovery_weights": self._recovery_weights, "presolve": self.presolve,
            "startup_flat_decay": float(self.options.startup_flat_decay),
            "xsub": lin.xsub, "Ssub": lin.Ssub, "qcost": lin.q, "g": lin.g, "H": lin.H, "hsub": lin.hsub,
            "Jhsub": lin.Jhsub, "defects": lin.defects, "h1": self._h1, "Jh1": self._Jh1,
            "xs": self.xs, "us": self.us, "dE": self.dE, "HE": self.HE, "u_apply": self.u_apply, "x_in": self._x_in,
            "out_at": np.zeros(1, dtype=np.int64),
            "vector_abi": np.array(rti_phases.vector_abi() or (0, 0), dtype=np.int64),
            "x_last": self._x_last, "x_pred": self._x_pred, "u_law": self.u_law, "work": work,
            "grid": lay.grid, "critical": lay.critical_path_rows, "linearised_ellipsoid": lay.linearised_ellipsoid,
            "pos_dynA": lay.pos_dynA, "pos_dynB": lay.pos_dynB, "pos_path": lay.pos_path,
            "pos_path_s": lay.pos_path_s, "pos_Pblk": lay.pos_Pblk, "pos_Pterm": lay.pos_Pterm,
            "pos_Pslack": lay.pos_Pslack, "pos_term": lay.pos_term, "pos_term_s": lay.pos_term_s,
            "row_dyn": lay.row_dyn, "row_in": lay.row_in, "row_path": lay.row_path, "row_term": lay.row_term,
            "row_slack": lay.row_slack, "col_s0": lay.col_s0, "col_sT": lay.col_sT, "dual_shift": lay.dual_shift,
            "costate_row": lay.costate_row, "costate_col": lay.costate_col, "costate_diag": lay.costate_diag,
            "costate_ptr": lay.costate_ptr, "costate_pos": lay.costate_pos, "costate_src": lay.costate_src,
            "Px": self.Px, "Ax": self.Ax, "q": self.q, "l": self.l, "u": self.u, "P_factor": self._P_factor,
            "A_factor": self._A_factor, "q_factor": self._q_factor, "E_row": self._E_row, "Px_s": self.Px_s,
            "Ax_s": self.Ax_s, "q_s": self.q_s, "l_s": self.l_s, "u_s": self.u_s, "H_poly": self.H_poly,
            "h_poly": self.h_poly, "D": D, "c": c, "E_x0": E_x0, "D_x0": D_x0,
            "dual_shift_ratio": ratio, "z_ws": self.z_ws, "y": self.y, "y_ws": self.y_ws,
            "fstate": self._fstate, "istate": self._istate, "fine": self.fine is not None,
            "geometry": geometry, "igeometry": igeometry, "facet_ids": self.facet_ids,
            "y_facet_ids": self._y_facet_ids, "yN": self._yN, "JN": self._JN, "sel_work": self._sel_work,
            "sel_iwork": self._sel_iwork, "sel_x": self._sel_x, "sel_y": self._sel_y, "sel_ids": self._sel_ids,
            "top_id": self._top_id, "top_H": self._top_H, "top_h": self._top_h, "check_work": self._check_work,
            "chk_z": self._check_z, "chk_y": self._check_y,
            "rec_count": rec.count_array, "rec_prepare_ns": rec.prepare_ns, "rec_feedback_ns": rec.feedback_ns,
            "rec_status": rec.status,
            "rec_osqp_status": rec.osqp_status, "rec_iterations": rec.iterations,
            "rec_osqp_solve_ns": rec.osqp_solve_ns, "rec_slack": rec.slack, "rec_plan_xN": rec.plan_xN,
            "rec_projection": rec.projection, "rec_slack_l1": rec.slack_l1,
            "rec_presolve_iterations": rec.presolve_iterations, "pred": pred, "rec_predicted": rec.predicted,
            "reh_xs": self._reh_xs, "reh_us": self._reh_us, "reh_y": self._reh_y, "reh_z": self._reh_z,
            "reh_ids": self._reh_ids,
            "clock": np.array([getattr(time, "CLOCK_MONOTONIC", 0), 0, 0], dtype=np.int64), "pieces": self._pieces,
        }
        self._ws_values = values  # the workspace borrows these arrays (rti_phases.new_struct)
        return rti_phases.make_workspace(values)

    # -- phases --------------------------------------------------------------------------
    def _linearise(self) -> None:
        """Linearise at (xs, us) and write all QP values (unscaled and scaled for OSQP) except the
        initial-state rows (rti_phases.linearise: what the constructor's scaling is computed from)."""
        rti_phases.linearise(self._ws, -1)

    def prepare(self) -> None:
        """Preparation phase: shift (after an applied step), linearise, update OSQP and, with
        presolve, solve the QP at the predicted state (docs/design.md §10)."""
        e = self._entries
        if e.u is None:  # the next feedback's output, kept alive here until that feedback
            e.u = np.empty(self._u_shape)
        if e.clock:  # timed inside the call
            e.prepare(e.address, e.u, _now_ns())
        else:
            t0 = _now_ns()
            e.prepare(e.address, e.u, None)
            self._istate[I_PREPARE_NS] = _now_ns() - t0

    def feedback(self, x) -> np.ndarray:
        """Feedback phase at the measured state x (nx,): solve the prepared QP, return u (nu,).

        Raises ValueError for a wrong shape or a non-finite state (no input can be computed
        from it; the caller decides what to apply).
        """
        t0 = _now_ns()
        e = self._entries
        u = e.u
        if u is not None and e.clock and (e.raw or type(x) is _NDARRAY and x.dtype is _FLOAT64 and x.ndim == 1):
            # the fast path (a prepared output, a float64 vector): x's size and entries are checked inside,
            # with e.raw also its type
            e.u = None
            if e.feedback_out(e.address, x, t0) == 0:  # into u, timed and recorded inside
                return u
            e.u = u  # x rejected, nothing done: the checked path raises the error naming it
        return self._compiled_call(e.feedback, x, t0)

    def step(self, x) -> np.ndarray:
        """prepare() then feedback(x); with the C clock one compiled call (rti_phases.step_at), its
        record's feedback time the call's less the preparation's."""
        t0 = _now_ns()
        e = self._entries
        if e.step is None:
            self.prepare()
            return self.feedback(x)
        return self._compiled_call(e.step, x, t0)

    def _compiled_call(self, entry, x, t0: int) -> np.ndarray:
        """The compiled feedback (or step) entry at the measured state x, called at t0 [ns]; it
        records its own time where it can (rti_phases.ENTRY_CLOCK), else this records it.  Returns
        the output array prepare() allocated (a new one when none is left: a step, or two feedbacks
        without a preparation between), which the entry wrote the input into."""
        e = self._entries
        if not (e.raw or type(x) is _NDARRAY and x.dtype is _FLOAT64 and x.ndim == 1):  # size checked inside
            x = as_finite_array(x, "x", self._x_shape)  # the slow path names what is wrong, or converts
        u = e.u
        if u is None:
            u = np.empty(self._u_shape)
        code = entry(e.address, x, u, t0 if e.clock else None)  # x, u borrowed: checked
        if code == NOT_A_VECTOR:  # (e.raw) not a 1-D float64 ndarray: nothing done
            x = as_finite_array(x, "x", self._x_shape)  # names what is wrong, or converts
            code = entry(e.address, x, u, t0 if e.clock else None)
        if code < 0:
            as_finite_array(x, "x", self._x_shape)  # not finite or not nx (a step's preparation is done)
        e.u = None
        if not e.clock:
            rec = self.records
            self._feedback_ns[(rec.count_array[0] - 1) % rec.capacity] = _now_ns() - t0
        return u

    def _polished_solution(self):
        """The start-up QP's exact solution (zhat, y) from OSQP's (rti_qih.active_set.polish), or None
        (OSQP's is used): on a vertex of P_fine OSQP's own polish fails, and an ADMM-accurate step
        leaves the SQP, and the first real-time QP after it, short of the fixed point."""
        P, A = self.layout.matrices()
        P.data[:], A.data[:] = self.Px_s, self.Ax_s
        zhat, y = self.solver.solution()
        return active_set.polish(P, self.q_s, A, self.l_s, self.u_s, zhat, y)

    def _set_weights(self, weights) -> None:
        """L1 weights (path, terminal) for the next QP writes; the warm start of the slacks follows
        (rti_phases.set_weights)."""
        rti_phases.set_weights(self._ws, float(weights[0]), float(weights[1]))

    @property
    def _at_exact(self) -> bool:
        w, v = self._weights, self._exact_weights  # (path, terminal) L1 weights, compared without temporaries
        return bool(w[0] == v[0] and w[1] == v[1])

    # -- start-up ------------------------------------------------------------------------
    def reset(self, x0) -> StartupReport:
        """Start at x0: initial guess from the terminal law (clipped to U), then SQP on the QP
        path at x0 (at most RTIOptions.startup_max_iterations, until the largest step entry is below
        startup_tol, with the startup_osqp_settings), then the start-up rehearsal (docs/design.md §12; its
        converged steps with the same SQP options).  Clears the records."""
        x0 = as_finite_array(x0, "x0", (self.model.nx,))
        t0 = time.perf_counter()
        rti_phases.start_plan(self._ws, x0)  # the terminal law rolled out, clipped to U: the initial guess
        self._mu = 0.0
        self._shift_pending = False
        self._steps, self._rehearsed, self._converged = 0, 0, 0
        self._weights[:] = [1.0, 1.0]
        it, step_norm, converged, qp_iters, retries = self._sqp(x0, homotopy=True)
        self._rehearse(x0)
        self.startup = StartupReport(it, step_norm, time.perf_counter() - t0, converged, qp_iters, retries)
        self.records.clear()
        return self.startup

    def _sqp(self, x0, homotopy: bool):
        """SQP on the QP path at x0 from the plan held, in the start-up scaling (qp.QPScaling; the
        duals y enter and leave in the real-time one) until the largest step entry is below
        RTIOptions.startup_tol.
        homotopy: the L1 weights from those in use up by 10x per iteration (reset: from 1), else the
        exact ones (the recovery ones beyond a path bound) from the first iteration.  Returns
        (iterations, last step, converged, ADMM iterations, retried solves)."""
        o, sc, opts = self.ocp, self.scaling, self.options
        tol = opts.startup_tol
        self.y *= sc.E / sc.E_startup  # the duals into the start-up scaling, yhat = c y / E
        self._E_row[:], self._A_factor[:] = sc.E_startup, sc.A_factor_startup  # plain Ruiz (qp.QPScaling)
        step_norm, qp_iters, it, converged = math.inf, 0, 0, False
        startup_settings = opts.startup_settings()
        run_settings = self.solver.current_settings([*startup_settings, "adaptive_rho", "rho"])
        fixed = {"adaptive_rho": run_settings["adaptive_rho"], "rho": run_settings["rho"]}
        self.solver.update_settings(**startup_settings)
        self.solver.reset_rho()
        recovering = False
        retries = 0
        start = [float(w) for w in self._weights]
        self._same_facets = 0  # linearisations of this SQP carrying its active facets (its convergence test)
        self._in_startup = True
        for it in range(1, opts.startup_max_iterations + 1):
            # homotopy on the exact-penalty weight: a far initial guess violates the path and
            # terminal rows, and slacks active at the full weight give multipliers of that size,
            # which ADMM builds up only slowly; from weight 1 (cost units) up by 10x per iteration,
            # up to the recovery weights when x0 is beyond a path bound (the violation is unavoidable)
            target = self._recovery_weights if recovering else self._exact_weights
            self._set_weights([min(t, w * 10.0 ** (it - 1)) if homotopy else t for t, w in zip(target, start)])
            xs_old, us_old = self.xs.copy(), self.us.copy()
            self._startup_prepare()
            grad = self.q[:self.layout.n_traj].copy()
            defect_norm = float(np.abs(self.lin.defects).sum())
            info = self._startup_solve(x0)
            recovering = recovering or self._violation > o.recovery_threshold
            qp_iters += info.iterations
            if info.status_val != SOLVED:
                # adaptive rho can run away on a QP near the solution (it drove rho to ~500 on one
                # start-up); a fixed rho then converges in ~100 iterations
                for rho in opts.startup_retry_rho:
                    self.solver.update_settings(adaptive_rho=False, rho=rho)
                    info = self._startup_solve(x0)
                    qp_iters += info.iterations
                    retries += 1
                    if info.status_val == SOLVED:
                        break
                self.solver.update_settings(**fixed)
            if info.status_val != SOLVED:
                self.xs[:], self.us[:] = xs_old, us_old
                recovering = True
                break
            step_norm = self._line_search(xs_old, us_old, grad, defect_norm)
            if self._at_exact and (step_norm < tol or (self.fine is not None and step_norm < opts.startup_fine_tol
                                                       and self._same_facets >= opts.startup_fine_settled)):
                converged = True
                break
        self._in_startup = False
        self._set_weights(self._recovery_weights if recovering else self._exact_weights)
        self.solver.update_settings(**run_settings)
        self.y *= sc.E_startup / sc.E  # the duals into the real-time scaling, yhat = c y / E
        self._E_row[:], self._A_factor[:] = sc.E, sc.A_factor
        return it, step_norm, converged, qp_iters, retries

    def _startup_prepare(self) -> None:
        """The start-up SQP's linearisation at the plan held: the compiled preparation up to OSQP
        (rti_phases.prepare_qp), then OSQP's matrix update through the solver's Python interface
        (on the native backend it reaches the solver of the polished solves too)."""
        rti_phases.prepare_qp(self._ws)
        self.solver.update_matrices(self.Px_s, self.Ax_s, self.q_s, self.l_s, self.u_s)

    def _startup_solve(self, x) -> SolveInfo:
        """The start-up QP at the state x: embedded (rti_phases.startup_embed), solved with the start-up's
        settings (polishing) and, with the fine polytope, polished again by rti_qih.active_set
        (:meth:`_polished_solution`); its step applied, or the fallback (rti_phases.use_solution)."""
        ws = self._ws
        rti_phases.startup_embed(ws, x)
        self.solver.update_bounds(self.l_s, self.u_s)
        self.solver.warm_start(self.z_ws, self.y_ws)
        info = self.solver.solve()
        zhat, y = self._check_z, self._check_y  # not read unless solved
        if info.status_val == SOLVED:
            polished = self._polished_solution() if self.fine is not None else None
            zhat, y = self.solver.solution() if polished is None else polished
        rti_phases.use_solution(ws, x, info.status_val, zhat, y)
        return info

    def _rehearse(self, x0) -> None:
        """The start-up rehearsal (docs/design.md §12): the first rehearsal_steps real-time steps after
        the start-up, run on the model from x0 (the controller's integrator over delta under the inputs
        they compute) up to the first one not solved, the first converged_steps of them followed by the
        SQP at their state to convergence; each step's plan, scaled duals and primal and the facets of
        its duals are kept, then the start-up's state is restored."""
        if self.rehearsal_steps == 0:
            return
        state = (self.xs, self.us, self.y, self.y_ws, self.z_ws, self.u_apply, self.facet_ids, self._y_facet_ids,
                 self._fstate, self._istate, self._x_last, self._x_pred, self.H_poly, self.h_poly)
        saved, rho = [a.copy() for a in state], self.solver.rho
        o, kernels = self.ocp, self.model.kernels
        x, held = np.array(x0, dtype=float), 0

        def step(x):  # this class's phases: a subclass's hooks see only the loop's own steps
            RTIController.prepare(self)
            return RTIController.feedback(self, x)

        u = step(x)
        for k in range(self.rehearsal_steps):
            if self._status != SOLVED:
                break
            x_next = np.empty_like(x)
            kernels.rk4_simulate(x, u, self.model.p, o.h, o.M, x_next)
            x = x_next
            u = step(x)
            if self._status != SOLVED:
                break
            if k < self.converged_steps:  # the plan at x to convergence (the step's linearisation point)
                self._shift_pending = False  # the step's own plan is at x: the SQP starts from it unshifted
                if not self._sqp(x, homotopy=False)[2]:
                    break
                np.clip(self.us[0], o.u_min, o.u_max, out=self.u_apply)
                u = self.u_apply.copy()
                self._x_last[:] = x
                self._shift_pending = True
            self._reh_xs[k], self._reh_us[k], self._reh_y[k], self._reh_z[k] = self.xs, self.us, self.y, self.z_ws
            self._reh_ids[k] = self._y_facet_ids
            held = k + 1
        for a, v in zip(state, saved):
            a[...] = v
        if self.solver.rho != rho:
            self.solver.update_settings(rho=rho)
        self._rehearsed, self._converged = held, min(held, self.converged_steps)

    def _line_search(self, xs_old, us_old, grad, defect_norm) -> float:
        """Armijo backtracking on the L1 merit along the QP step (start-up only).

        The step is (xs - xs_old, us - us_old) as the QP solve left it; the merit is objective (3)
        plus nu |defects|_1 (nu = 2 max|multiplier of the dynamics rows| + 1, an exact penalty)
        plus the slack weights times the path and terminal violations; its directional derivative
        along the QP step is grad'step - nu |defects|_1 - the weighted violations.  Full Gauss-Newton
        steps can cycle (the neglected curvature of the dynamics); the search makes the SQP
        converge from the terminal-law guess.  Returns the accepted step's max|du|.
        """
        lay, sc = self.layout, self.scaling
        dxs, dus = self.xs - xs_old, self.us - us_old
        y_dyn = self.y[:lay.row_in] * sc.E[:lay.row_in] / sc.c
        nu = 2.0 * float(np.abs(y_dyn).max(initial=0.0)) + 1.0
        step = np.concatenate([np.concatenate([dxs[:-1], dus], axis=1).ravel(), dxs[-1]])
        merit0, violation0 = self._merit(xs_old, us_old, nu)
        slope = float(grad @ step) - nu * defect_norm - violation0
        t = 1.0
        while t > 1.0 / 64 and self._merit(xs_old + t * dxs, us_old + t * dus, nu)[0] > merit0 + 1e-4 * t * slope:
            t *= 0.5
        self.xs[:] = xs_old + t * dxs
        self.us[:] = us_old + t * dus
        return t * float(np.abs(dus).max())

    def _merit(self, xs: np.ndarray, us: np.ndarray, nu: float) -> tuple[float, float]:
        """(L1 merit, weighted path + terminal violation) of a trajectory; see :meth:`_line_search`."""
        o, lay, lin = self.ocp, self.layout, self.lin
        cost = lin.evaluate(np.ascontiguousarray(xs), np.ascontiguousarray(us), o.h)
        dE, HE = np.empty(self.model.nx), np.empty((self.model.nx, self.model.nx))
        level = self.model.kernels.terminal_cost(self.kind, xs[o.N], self.P, self.model.p, dE, HE)
        hs = lin.hsub[:, lay.grid - 1, :]
        path = float(np.maximum(np.maximum(hs - o.h_max, o.h_min - hs), 0.0).max(axis=(1, 2), initial=0.0).sum())
        if lay.linearised_ellipsoid:
            term = max(level - o.terminal.alpha, 0.0) / max(float(np.linalg.norm(dE)), 1e-12)
        elif self.fine is not None:  # the whole of P_fine (its most violated facet), not only the rows carried
            y, J = np.empty(self.model.nx), np.empty((self.model.nx, self.model.nx))
            self.model.kernels.terminal_output_jac(self.kind, xs[o.N], self.model.p, y, J)
            term = self.fine.violation(y, J, xs[o.N])
        else:
            term = max(float(np.max(self.H_poly @ xs[o.N] - self.h_poly)), 0.0)
        violation = self._weights[0] * path + self._weights[1] * term
        return cost + level + nu * float(np.abs(lin.defects).sum()) + violation, violation

    def warm_state(self) -> dict:
        """The iteration state another implementation needs to continue exactly from here (the C
        export): plan xs (N+1, nx), us (N, nu), scaled duals y (m,), terminal multiplier mu, OSQP's
        current rho, whether a plan exists, whether a shift is pending before the next linearisation,
        the L1 weights in use (path, terminal), the scaled slack warm start (N+1,), the last
        measured state and applied input (the presolve's prediction when a shift is pending), for
        the fine polytope the facets the duals belong to, the feedbacks since the start-up and the
        start-up rehearsal (its steps held, how many of the first are converged plans, their plans,
        scaled duals and primal, facets)."""
        return {"xs": self.xs.copy(), "us": self.us.copy(), "y": np.array(self.y, dtype=float), "mu": float(self._mu),
                "rho": self.solver.rho, "has_plan": bool(self._has_plan), "shift_pending": bool(self._shift_pending),
                "weights": [float(w) for w in self._weights], "slacks": self.z_ws[self.layout.col_s0:].copy(),
                "x_last": self._x_last.copy(), "u_last": self.u_apply.copy(),
                "facet_ids": self._y_facet_ids.copy(), "steps": int(self._steps), "rehearsed": int(self._rehearsed),
                "converged": int(self._converged),
                "rehearsal": {"xs": self._reh_xs.copy(), "us": self._reh_us.copy(), "y": self._reh_y.copy(),
                              "z": self._reh_z.copy(), "facet_ids": self._reh_ids.copy()}}

    def time_pieces(self, on: bool = True) -> np.ndarray:
        """Whether the compiled phases time their pieces (rti_phases.P_*: the linearisation kernel, the QP
        write, OSQP's updates and solves; a few C clock reads each, for rti_qih.profiling's breakdown).
        Returns the (rti_phases.N_PIECES,) int64 array they add to [ns] (the caller clears it)."""
        self._istate[I_PROFILE] = 1 if on else 0
        return self._pieces

    @property
    def recovery_weights(self) -> list[float]:
        """The L1 weights (path, terminal) of the recovery steps: OCP.recovery_slack_l1 capped at the exact ones."""
        return [float(w) for w in self._recovery_weights]

    def terminal_levels(self) -> np.ndarray:
        """E at the last node of each recorded step's plan: the predicted terminal level, which can
        exceed alpha while the linearised terminal row and the defects have not converged."""
        return self.ocp.terminal.level(self.model, self.records.view("plan_xN"))

    @property
    def plan(self) -> tuple[np.ndarray, np.ndarray]:
        """Current trajectory (nodes (N+1, nx), inputs (N, nu)), copies."""
        return self.xs.copy(), self.us.copy()
