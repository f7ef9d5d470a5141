"""An exact solution of the start-up's QP from OSQP's approximate one (primal-dual active set).

The QP is OSQP's:  minimise 1/2 z'P z + q'z  subject to  l <= A z <= u,  with the dual y of
A z (y_i > 0 where the upper bound is active, y_i < 0 where the lower one is, OSQP's convention).

Why: with the fine polytope the start-up SQP ends on a vertex of P_fine where several nearly
parallel facets are nearly active.  There OSQP's own polish fails (its guess of the active set holds
more facets than the vertex has, so the reduced KKT system is inconsistent and the polished point is
rejected), and ADMM alone solves the QP only to its tolerance (1e-3): the SQP then stops on a point
whose QP step is still about 1e-3 in the inputs, with duals of that accuracy, and the first real-time
QP starts from there (9-75 ADMM iterations instead of 3).  :func:`polish` starts from ADMM's guess
and repeats: solve the KKT system of the working set (least squares, which takes the minimum-norm
duals of dependent rows); if that point has a dual of the wrong sign, that row leaves the working
set; if it cannot meet all its working rows, the working row of the smallest dual leaves; else the
most violated row joins.  A change back to a working set visited before (degenerate vertices make
these steps cycle) is replaced by the best unvisited working set one change away; when that search
fails, it runs again from the start taking the best unvisited neighbour at every step.  It stops at a point that satisfies every row and
every sign to round-off, or gives up (None) after MAX_CHANGES changes or when no unvisited set is
left; a result is then always the QP's solution, never a guess.

Dense linear algebra: for the start-up's QPs (tens of variables and rows), not for the real-time steps.
"""
from __future__ import annotations

import numpy as np
import scipy.linalg
import scipy.sparse as sp

#: Working-set changes before giving up.
MAX_CHANGES = 40
#: Feasibility and dual-sign tolerance, relative to the size of the data (scaled QP, entries O(1)).
TOLERANCE = 1e-9


def kkt_residual(P_full: np.ndarray, q: np.ndarray, A: np.ndarray, l: np.ndarray, u: np.ndarray,
                 z: np.ndarray, y: np.ndarray) -> float:
    """Largest violation of the QP's optimality conditions at (z (n,), y (m,)): stationarity
    |P z + q + A'y|, primal feasibility of l <= A z <= u and complementarity (y_i > 0 only where
    A_i z = u_i, y_i < 0 only where A_i z = l_i, each as |y_i| times the bound's gap)."""
    Az = A @ z
    stationarity = np.abs(P_full @ z + q + A.T @ y).max(initial=0.0)
    feasibility = np.maximum(Az - u, l - Az).max(initial=0.0)
    gap_u = np.where(u < 1e29, u - Az, np.inf)
    gap_l = np.where(l > -1e29, Az - l, np.inf)
    comp = np.where(y > 0, y * np.minimum(gap_u, 1e30), -y * np.minimum(gap_l, 1e30))
    return float(max(stationarity, feasibility, comp.max(initial=0.0)))


def polish(P: sp.spmatrix, q: np.ndarray, A: sp.spmatrix, l: np.ndarray, u: np.ndarray, z: np.ndarray,
           y: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The QP's solution (z (n,), y (m,)) from an approximate one, or None (module docstring).

    P (n, n): the upper triangle; A (m, n); q (n,); l, u (m,) with +-1e30 for no bound.
    """
    P = sp.csc_matrix(P)
    P_full = (P + sp.triu(P, 1).T).toarray()
    A = sp.csc_matrix(A).toarray()
    equality = l == u
    Az = A @ z
    upper = ~equality & (u - Az < y)  # OSQP's own guess (its polish)
    lower = ~equality & (Az - l < -y)
    tol = TOLERANCE * max(1.0, float(np.abs(q).max(initial=0.0)))
    for exhaustive in (False, True):
        result = _search(P_full, q, A, l, u, equality, upper, lower, tol, exhaustive)
        if result is not None:
            return result
    return None


def _search(P_full, q, A, l, u, equality, upper, lower, tol, exhaustive):
    """The working-set iteration of :func:`polish` from the working set (upper, lower); exhaustive:
    move to the best unvisited neighbour at every step, not only on a cycle.  (z, y) or None."""
    visited = set()
    for _ in range(MAX_CHANGES):
        visited.add((upper.tobytes(), lower.tobytes()))
        error, z, y, violation, wrong, off_bound = _working_set_solution(P_full, q, A, l, u, equality, upper, lower)
        if error <= tol:
            return z, y
        step = None if exhaustive else _change(upper, lower, y, z, A, u, violation, wrong, off_bound, tol)
        if step is None or (step[0].tobytes(), step[1].tobytes()) in visited:
            step = _best_neighbour(P_full, q, A, l, u, equality, upper, lower, z, violation, visited, tol)
            if step is None:
                return None
        upper, lower = step
    return None


def _change(upper, lower, y, z, A, u, violation, wrong, off_bound, tol):
    """The next working set: drop the row whose dual's sign says most clearly that it is inactive; else,
    for a working set no point can meet, the working row of the smallest dual; else add the most
    violated row."""
    upper, lower = upper.copy(), lower.copy()
    if wrong.max(initial=0.0) > tol:
        r = int(np.argmax(wrong))
        upper[r] = lower[r] = False
    elif off_bound > tol:
        candidates = np.flatnonzero(upper | lower)
        if candidates.size == 0:  # only equality rows, and they cannot be met: no change of this kind
            return None
        r = int(candidates[np.argmin(np.abs(y[candidates]))])
        upper[r] = lower[r] = False
    else:
        r = int(np.argmax(violation))
        (upper if A[r] @ z > u[r] else lower)[r] = True
    return upper, lower


def _best_neighbour(P_full, q, A, l, u, equality, upper, lower, z, violation, visited, tol):
    """Of the working sets one change away (each working row dropped, the most violated row added) not
    visited before, the one whose KKT point is nearest to the QP's solution; None when all were."""
    candidates = []
    for r in np.flatnonzero(upper | lower):
        cu, cl = upper.copy(), lower.copy()
        cu[r] = cl[r] = False
        candidates.append((cu, cl))
    r = int(np.argmax(violation))
    if violation[r] > tol:
        cu, cl = upper.copy(), lower.copy()
        (cu if A[r] @ z > u[r] else cl)[r] = True
        candidates.append((cu, cl))
    best = None
    for cu, cl in candidates:
        if (cu.tobytes(), cl.tobytes()) in visited:
            continue
        e = _working_set_solution(P_full, q, A, l, u, equality, cu, cl)[0]
        if best is None or e < best[0]:
            best = (e, cu, cl)
    return None if best is None else (best[1], best[2])


def _working_set_solution(P_full, q, A, l, u, equality, upper, lower):
    """The KKT point of the working set (equality rows, upper-active and lower-active rows held at
    their bounds; least squares, minimum-norm duals of dependent rows) and how far it is from the
    QP's solution: (the largest of the rows' violations, the wrong-signed duals and the working
    rows' distance from their bounds and the stationarity residual, z, y, the violations (m,), the
    wrong signs (m,), the distance from the bounds)."""
    n, m = P_full.shape[0], A.shape[0]
    rows = np.flatnonzero(equality | upper | lower)
    target = np.where(lower, l, u)[rows]
    Aa = A[rows]
    kkt = np.block([[P_full, Aa.T], [Aa, np.zeros((rows.size, rows.size))]])
    solution = scipy.linalg.lstsq(kkt, np.concatenate([-q, target]), lapack_driver="gelsy", check_finite=False)[0]
    z = solution[:n]
    y = np.zeros(m)
    y[rows] = solution[n:]
    Az = A @ z
    violation = np.maximum(np.maximum(Az - u, l - Az), 0.0)
    violation[rows] = 0.0
    wrong = np.where(upper, -y, 0.0) + np.where(lower, y, 0.0)  # > 0: the dual's sign says inactive
    off_bound = np.abs(Aa @ z - target).max(initial=0.0)
    # least squares may leave a residual in stationarity (P only semidefinite on the working rows'
    # null space): such a point is not the QP's solution either
    stationarity = np.abs(P_full @ z + q + Aa.T @ solution[n:]).max(initial=0.0)
    error = max(violation.max(initial=0.0), wrong.max(initial=0.0), off_bound, stationarity)
    return error, z, y, violation, wrong, off_bound
