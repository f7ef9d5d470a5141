"""OSQP 1.x wrapper for the per-step update/solve of the RTI QP, over OSQP's Python API.

This is the solver of ``RTIController(compiled=False)`` and the fallback when OSQP's C API cannot
be driven directly (rti_qih.osqp_native's ABI check).  The compiled phases (rti_qih.rti_phases)
reach it through a callback (backend :data:`PYTHON`): :attr:`QPSolver.handle` holds the address
of a ctypes callback into :meth:`QPSolver._call`, which the compiled code calls by address with
the operation and the data's addresses (an address is data, not a constant: the compiled code
stays cached; rti_qih.osqp_native's compiled calls), and the solution, status, iterations and
settings the phases read are arrays of this object, as the C backends' views are.

``setup`` runs once with representative data; each step then calls one matrix-and-vector
update (preparation phase: re-scaling and refactorisation happen here), one vector update
(feedback phase: the initial-state rows), one warm start and one solve.

The per-step calls go to the solver object of the ``osqp`` extension that ``osqp.OSQP.setup``
creates (``OSQP._solver``, OSQP 1.x): the documented Python methods wrap the same calls but
add array clamping, result namespaces and derivative caches on every call (their cost at this
problem size: docs/benchmarks.md).  Bounds are passed already clamped to
``OSQP_INFTY`` by the QP assembly; shapes are fixed at setup.

Real-time settings (each overridable):
  check_termination=3   test convergence every 3rd iteration: a shifted warm start needs about
                        8-13 iterations; the default 25 would force 25, while a test at every
                        iteration costs as much as the iteration itself.
  eps_abs=eps_rel=1e-3  a real-time iteration is itself one SQP step: the closed-loop costs of
                        the Table 1 loops move by at most 6e-4 relative against 1e-4 (against
                        RTI-vs-exact-NMPC gaps of 0.2-1 %), and the applied inputs by at most
                        4e-7 of the bound range, for about half the feedback time
                        (docs/benchmarks.md, Design choices).
  polishing=False       polishing refactorises a reduced KKT system each solve.
  adaptive_rho=True     with the default interval; a rho update refactorises, rare when warm.
  scaling=0             the QP arrives equilibrated (qp.QPScaling, frozen); OSQP's own Ruiz
                        pass would re-run at every matrix update (docs/design.md §7).
  max_iter=4000         not capped to buy latency (docs/design.md §6); use time_limit for a budget.
"""
from __future__ import annotations

import ctypes
from typing import NamedTuple

import numpy as np
import osqp
import scipy.sparse as sp

REALTIME_SETTINGS = {
    "verbose": False,
    "warm_starting": True,
    "polishing": False,
    "check_termination": 3,
    "eps_abs": 1e-3,
    "eps_rel": 1e-3,
    "eps_prim_inf": 1e-6,
    "eps_dual_inf": 1e-6,
    "adaptive_rho": True,
    "scaling": 0,
    "max_iter": 4000,
}

#: OSQP status value -> short name used in the controller's per-step records.
STATUS_NAMES = {int(s): s.name.replace("OSQP_", "").lower() for s in osqp.SolverStatus}
SOLVED = int(osqp.SolverStatus.OSQP_SOLVED)
TIME_LIMIT_REACHED = int(osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED)
#: The backend of a QPSolver's handle (address, backend) (rti_qih.osqp_native has WHEEL and NATIVE).
PYTHON = 2
#: The callback the compiled calls reach a QPSolver through: int call(int op, intp a, b, c, d, e),
#: the operations below with the addresses of their float64 arrays (unused ones 0); 0 on success.
CALLBACK = ctypes.CFUNCTYPE(ctypes.c_int32, ctypes.c_int32, *([ctypes.c_ssize_t] * 5))
#: The callback's operations: update_matrices(Px, Ax, q, l, u), update_bounds(l, u),
#: warm_start(x, y), solve().
OP_UPDATE_MATRICES, OP_UPDATE_BOUNDS, OP_WARM_START, OP_SOLVE = range(4)


#: Numeric OSQP settings and the open interval / lower bound they must lie in.
_POSITIVE = ("rho", "sigma", "eps_prim_inf", "eps_dual_inf", "time_limit", "adaptive_rho_tolerance")
_NON_NEGATIVE = ("eps_abs", "eps_rel", "check_termination", "scaling", "adaptive_rho_interval", "polish_refine_iter")


def check_settings(settings: dict) -> None:
    """ValueError naming the setting for values OSQP would reject (or misread) at setup."""
    for key in _POSITIVE:
        if key in settings and not (isinstance(settings[key], (int, float)) and settings[key] > 0):
            raise ValueError(f"settings: {key} must be a positive number, got {settings[key]!r}")
    for key in _NON_NEGATIVE:
        if key in settings and not (isinstance(settings[key], (int, float)) and settings[key] >= 0):
            raise ValueError(f"settings: {key} must be a non-negative number, got {settings[key]!r}")
    if "max_iter" in settings and not (isinstance(settings["max_iter"], int) and settings["max_iter"] >= 1):
        raise ValueError(f"settings: max_iter must be an integer >= 1, got {settings['max_iter']!r}")
    if "alpha" in settings and not (isinstance(settings["alpha"], (int, float)) and 0 < settings["alpha"] < 2):
        raise ValueError(f"settings: alpha must lie in (0, 2), got {settings['alpha']!r}")


class SolveInfo(NamedTuple):
    """What one solve returned: OSQP's status value, iterations and its own solve time [s]."""

    status_val: int
    iterations: int
    solve_time_s: float

    @property
    def status(self) -> str:
        return STATUS_NAMES.get(self.status_val, "unknown")


class QPSolver:
    """A warm-started OSQP problem of fixed sparsity.

    P (n, n) upper-triangular CSC and A (m, n) CSC give the pattern (explicit zeros kept);
    settings override :data:`REALTIME_SETTINGS`.
    """

    backend = "python"

    def __init__(self, P: sp.csc_matrix, q, A: sp.csc_matrix, l, u, settings: dict | None = None):
        self.settings = {**REALTIME_SETTINGS, **(settings or {})}
        check_settings(self.settings)
        self._problem = osqp.OSQP()
        try:
            self._problem.setup(P, np.asarray(q, float), A, np.asarray(l, float), np.asarray(u, float),
                                **self.settings)
        except (ValueError, TypeError, osqp.OSQPException) as exc:
            raise ValueError(f"settings: OSQP rejected {settings}: {exc}") from None
        self._solver = self._problem._solver
        self.n, self.m = P.shape[0], A.shape[0]
        self.nnz_P, self.nnz_A = P.nnz, A.nnz
        # what the compiled phases read and write (as the C backends' views of OSQP's structures): the
        # last compiled solve's solution x (n,), y (m,), status_val, iterations (1,) int32, solve_time
        # (1,) [s]; the settings check_termination (1,) int32 (the authority: the solver follows it
        # before each solve), eps_abs and eps_rel (1,) (kept equal to the settings)
        self.x, self.y = np.zeros(self.n), np.zeros(self.m)
        self.status_val, self.iterations = np.zeros(1, dtype=np.int32), np.zeros(1, dtype=np.int32)
        self.solve_time = np.zeros(1)
        self.check_termination = np.array([self.settings["check_termination"]], dtype=np.int32)
        self.eps_abs = np.array([float(self.settings["eps_abs"])])
        self.eps_rel = np.array([float(self.settings["eps_rel"])])
        self.error: BaseException | None = None  # an exception raised inside a callback, kept for the caller
        self._views: dict = {}
        self._callback = CALLBACK(self._call)  # alive as long as this solver: compiled code holds its address
        self.handle = (ctypes.cast(self._callback, ctypes.c_void_p).value, PYTHON)

    def current_settings(self, keys) -> dict:
        """The values OSQP currently uses for the named settings."""
        self._follow_check_termination()
        return {k: getattr(self._problem.settings, k) for k in keys}

    def update_settings(self, **settings) -> None:
        """Change settings (e.g. time_limit [s], max_iter) between solves."""
        self._follow_check_termination()
        self._problem.update_settings(**settings)
        self.settings.update(settings)
        self._mirror_settings()

    def _mirror_settings(self) -> None:
        """The arrays the compiled phases read (check_termination, eps_abs, eps_rel) from the settings."""
        self.check_termination[0] = self.settings["check_termination"]
        self.eps_abs[0], self.eps_rel[0] = self.settings["eps_abs"], self.settings["eps_rel"]

    def _follow_check_termination(self) -> None:
        """OSQP's check_termination set to the array's (the compiled feedback sets it around a solve)."""
        interval = int(self.check_termination[0])
        if interval != self.settings["check_termination"]:
            self._set_one("check_termination", interval)

    def update_matrices(self, Px: np.ndarray, Ax: np.ndarray, q: np.ndarray, l: np.ndarray, u: np.ndarray) -> None:
        """New values of P, A (same pattern) and of q, l, u: OSQP re-scales and refactorises."""
        self._solver.update_data_vec(q=q, l=l, u=u)
        self._solver.update_data_mat(P_x=Px, P_i=None, A_x=Ax, A_i=None)

    def set_time_limit(self, seconds: float) -> None:
        """OSQP's time limit for the next solves [s] (hot path, :meth:`_set_one`)."""
        self._set_one("time_limit", seconds)

    def set_check_termination(self, interval: int) -> None:
        """OSQP's termination-check interval for the next solves (hot path, :meth:`_set_one`)."""
        self._set_one("check_termination", interval)

    def _set_one(self, key: str, value) -> None:
        """One setting, unchecked: the hot-path form of update_settings (a tenth of its time: no
        keyword handling in the wrapper)."""
        settings = self._problem.settings
        setattr(settings, key, value)
        self._solver.update_settings(settings)
        self.settings[key] = value
        if key == "check_termination":
            self.check_termination[0] = value

    @property
    def rho(self) -> float:
        """The rho OSQP uses now (adaptive rho moves it away from the configured value)."""
        return float(self._solver.get_settings().rho)

    def reset_rho(self) -> None:
        """Back to the configured rho (adaptive rho changes it during solves)."""
        self._solver.update_rho(self.settings.get("rho", 0.1))

    def update_bounds(self, l: np.ndarray, u: np.ndarray) -> None:
        """New bounds only (the feedback phase): no refactorisation."""
        self._solver.update_data_vec(q=None, l=l, u=u)

    def warm_start(self, x: np.ndarray, y: np.ndarray) -> None:
        """Primal (n,) and dual (m,) starting point of the next solve."""
        self._solver.warm_start(x, y)

    def solve(self) -> SolveInfo:
        """Run ADMM from the warm start; the solution is read with :meth:`solution`."""
        self._follow_check_termination()
        self._solver.solve()
        info = self._solver.info
        return SolveInfo(info.status_val, info.iter, info.solve_time)

    def solution(self) -> tuple[np.ndarray, np.ndarray]:
        """(x (n,), y (m,)) of the last solve (copies)."""
        sol = self._solver.solution
        return sol.x, sol.y

    def _vector(self, address: int, count: int) -> np.ndarray:
        """The float64 array of ``count`` entries at ``address`` (the compiled caller's, alive during the call)."""
        view = self._views.get((address, count))
        if view is None:
            view = self._views[address, count] = np.ctypeslib.as_array((ctypes.c_double * count).from_address(address))
        return view

    def _call(self, op: int, a: int, b: int, c: int, d: int, e: int) -> int:
        """The callback of :attr:`handle` (:data:`CALLBACK`): one operation of the compiled phases on
        the arrays at the given addresses; after a solve its solution, status, iterations and time
        in the arrays the phases read.  An exception is kept in :attr:`error` (a ctypes callback
        cannot raise into its caller), the status then OSQP's "unsolved"; returns -1."""
        try:
            n, m = self.n, self.m
            if op == OP_SOLVE:
                info = self.solve()
                x, y = self.solution()
                self.x[:], self.y[:] = x, y
                self.status_val[0], self.iterations[0], self.solve_time[0] = info
            elif op == OP_WARM_START:
                self.warm_start(self._vector(a, n), self._vector(b, m))
            elif op == OP_UPDATE_BOUNDS:
                self.update_bounds(self._vector(a, m), self._vector(b, m))
            elif op == OP_UPDATE_MATRICES:
                self.update_matrices(self._vector(a, self.nnz_P), self._vector(b, self.nnz_A), self._vector(c, n),
                                     self._vector(d, m), self._vector(e, m))
            else:
                raise ValueError(f"op: expected one of 0-3, got {op}")
            return 0
        except BaseException as exc:  # kept for the caller: nothing may propagate through C
            self.error = exc
            self.status_val[0] = int(osqp.SolverStatus.OSQP_UNSOLVED)
            return -1
