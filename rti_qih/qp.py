"""The sparse multiple-shooting QP of one real-time iteration: fixed CSC layout, in-place values.

Decision variables (deviations from the linearisation trajectory xbar, ubar):
    [dx_0, du_0, dx_1, du_1, ..., dx_{N-1}, du_{N-1}, dx_N, s_0, ..., s_{N-1}, s_T]
with s_k >= 0 the slack shared by the path rows of interval k and s_T the terminal slack.
The QP variable of each slack is scaled to cost units, shat = l1 * s (l1 = slack_l1 for the path
slacks, terminal_slack_l1 for the terminal one): its cost is then ``shat + l2 / (2 l1^2) shat^2``
(the same exact L1 + small L2 penalty) while every linear cost coefficient stays O(1), so OSQP's
cost scaling is not dominated by the L1 weight and the multiplier of ``shat >= 0`` is 1 instead of
l1 when the slack is unused.

Rows of A (l <= A z <= u), in this order:
    x0       dx_0 = x - xbar_0                                     (initial-state embedding)
    dyn k    dx_{k+1} - A_k dx_k - B_k du_k = d_k                  (RK4 sensitivities, defects)
    input k  u_min - ubar_k <= du_k <= u_max - ubar_k              (6b)
    path     h_min - hbar <= J [dx_k; du_k] + sigma s_k <= h_max - hbar (6c); sigma = +1
             softens the lower bound when hbar is nearer to it, -1 the upper one, so one row per
             point suffices (the far side stays hard).  path_rows="all": a row for every
             integration grid point of the interval; path_rows="critical" (default): one row per
             interval and path function, at the grid point with the smallest margin at the
             linearisation point.  At a fixed point of the SQP the critical point satisfies the
             bound, hence every grid point does (it is the worst one): the same constraint (6c) at
             every grid point, with N instead of N M rows (OSQP's cost per iteration and per
             factorisation grows with the rows).
    term     H dx_N - s_T <= hpoly - H xbar_N                      (polytope inside (6d): a fixed one,
             or the K facets of the fine polytope carried at this linearisation, rows rewritten
             in place by rti_qih.fine_polytope.select_facets), or
             dE' dx_N / |dE| - s_T <= (alpha - E) / |dE| at xbar_N   (linearised ellipsoid, one row:
             a unit normal like a polytope facet, its slack in the same units)
    slack    s >= 0
Cost: sum_k 1/2 [dx;du]' H_k [dx;du] + g_k'[dx;du] (Gauss-Newton of the RK4 quadrature of F)
      + 1/2 dx_N' H_E dx_N + dE' dx_N (Gauss-Newton of E) + sum over slacks of l1 s + 1/2 l2 s^2.

The sparsity of P (upper triangle) and A is built once with every structural entry explicit,
so values that happen to be zero never change the pattern; :func:`write_qp_values` writes all
values in place through precomputed CSC positions.

Scaling.  OSQP's own Ruiz equilibration re-runs at every matrix update (docs/design.md §7);
instead :class:`QPScaling` equilibrates once, on a representative linearisation, and the QP
handed to OSQP (with ``scaling=0``) is  Phat = c D P D, qhat = c D q, Ahat = E A D,
lhat = E l, uhat = E u, solution z = D zhat, y = E yhat / c.  The matrices change little
between linearisations, so the frozen scaling is as good as a fresh one.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numba as nb
import numpy as np
import scipy.sparse as sp

from rti_qih.ocp import OCP

from rti_qih.fine_polytope import FinePolytope

if TYPE_CHECKING:
    from rti_qih.polytope import Polytope

OSQP_INFTY = 1e30


class QPLayout:
    """Index maps and CSC patterns of the RTI QP for an :class:`OCP` and its terminal set.

    polytope: a fixed inner polytope of the terminal ellipsoid (its rows), a FinePolytope (its
    ``carried`` rows, values written per linearisation), or None for the one-row linearised
    ellipsoid (the terminal constraint then holds exactly only at convergence of the SQP).
    """

    def __init__(self, ocp: OCP, polytope: "Polytope | FinePolytope | None", path_rows: str = "critical"):
        if path_rows not in ("critical", "all"):
            raise ValueError(f"path_rows: expected 'critical' or 'all', got {path_rows!r}")
        self.ocp, self.polytope = ocp, polytope
        self.linearised_ellipsoid = polytope is None
        self.critical_path_rows = path_rows == "critical"
        nx, nu, nh, N = ocp.model.nx, ocp.model.nu, ocp.model.nh, ocp.N
        nw = nx + nu
        self.nx, self.nu, self.nw, self.nh, self.N = nx, nu, nw, nh, N
        self.grid = np.arange(1, ocp.M + 1) if ocp.path_on_grid else np.array([ocp.M])
        self.G = 1 if self.critical_path_rows else len(self.grid)  # path rows per interval and function
        self.fine_polytope = isinstance(polytope, FinePolytope)
        if polytope is None:
            nf, self._term_rows = 1, np.ones((1, nx))
        elif self.fine_polytope:  # structural entries; the values follow the selection
            nf = polytope.carried
            self._term_rows = np.full((nf, nx), 1.0 / math.sqrt(nx))
        else:
            nf, self._term_rows = polytope.H.shape[0], polytope.H
        self.nf = nf
        # variables
        self.n_traj = N * nw + nx
        self.col_s0 = self.n_traj
        self.col_sT = self.n_traj + N
        self.n = self.n_traj + N + 1
        # rows
        self.row_x0 = 0
        self.row_dyn = nx
        self.row_in = self.row_dyn + N * nx
        self.row_path = self.row_in + N * nu
        self.row_term = self.row_path + N * self.G * nh
        self.row_slack = self.row_term + nf
        self.m = self.row_slack + N + 1
        self._build_A()
        self._build_P()
        self.dual_shift = self._dual_shift_map()
        self._costate_map()

    # column of the first entry of dx_k / du_k
    def col_x(self, k: int) -> int:
        return k * self.nw

    def col_u(self, k: int) -> int:
        return k * self.nw + self.nx

    def _build_A(self):
        nx, nu, nw, nh, N, G = self.nx, self.nu, self.nw, self.nh, self.N, self.G
        rows, cols, vals, slots = [], [], [], []  # slot: (group, index tuple) for variable entries

        def add(r, c, v):
            rows.append(r)
            cols.append(c)
            vals.append(v)
            return len(rows) - 1

        for i in range(nx):
            add(self.row_x0 + i, self.col_x(0) + i, 1.0)
        dynA = np.empty((N, nx, nx), dtype=np.int64)
        dynB = np.empty((N, nx, nu), dtype=np.int64)
        for k in range(N):
            for i in range(nx):
                r = self.row_dyn + k * nx + i
                for j in range(nx):
                    dynA[k, i, j] = add(r, self.col_x(k) + j, 0.0)
                for j in range(nu):
                    dynB[k, i, j] = add(r, self.col_u(k) + j, 0.0)
                add(r, self.col_x(k + 1) + i, 1.0)
        for k in range(N):
            for j in range(nu):
                add(self.row_in + k * nu + j, self.col_u(k) + j, 1.0)
        path = np.empty((N, G, nh, nw), dtype=np.int64)
        path_s = np.empty((N, G, nh), dtype=np.int64)
        for k in range(N):
            for gi in range(G):
                for i in range(nh):
                    r = self.row_path + (k * G + gi) * nh + i
                    for a in range(nw):
                        path[k, gi, i, a] = add(r, self.col_x(k) + a, 0.0)
                    path_s[k, gi, i] = add(r, self.col_s0 + k, 1.0 / self.ocp.slack_l1)
        Hp = self._term_rows
        term = np.empty((self.nf, nx), dtype=np.int64)
        term_s = np.empty(self.nf, dtype=np.int64)
        for f in range(self.nf):
            for j in range(nx):
                term[f, j] = add(self.row_term + f, self.col_x(N) + j, float(Hp[f, j]))
            term_s[f] = add(self.row_term + f, self.col_sT, -1.0 / self.ocp.terminal_slack_l1)
        for k in range(N + 1):
            add(self.row_slack + k, self.col_s0 + k, 1.0)
        order = np.lexsort((np.array(rows), np.array(cols)))  # CSC: by column, then row
        position = np.empty(len(rows), dtype=np.int64)
        position[order] = np.arange(len(rows))
        r_sorted, c_sorted = np.array(rows)[order], np.array(cols)[order]
        indptr = np.searchsorted(c_sorted, np.arange(self.n + 1)).astype(np.int64)
        self.A_indices, self.A_indptr = r_sorted.astype(np.int64), indptr
        self.A_data = np.array(vals)[order]
        self.pos_dynA, self.pos_dynB = position[dynA], position[dynB]
        self.pos_path, self.pos_path_s = position[path], position[path_s]
        self.pos_term, self.pos_term_s = position[term], position[term_s]

    def _build_P(self):
        nw, nx, N = self.nw, self.nx, self.N
        rows, cols = [], []
        blk = -np.ones((N, nw, nw), dtype=np.int64)
        for k in range(N):
            for a in range(nw):
                for b in range(a, nw):
                    blk[k, a, b] = len(rows)
                    rows.append(self.col_x(k) + a)
                    cols.append(self.col_x(k) + b)
        term = -np.ones((nx, nx), dtype=np.int64)
        for a in range(nx):
            for b in range(a, nx):
                term[a, b] = len(rows)
                rows.append(self.col_x(N) + a)
                cols.append(self.col_x(N) + b)
        sl = np.empty(N + 1, dtype=np.int64)
        for k in range(N + 1):
            sl[k] = len(rows)
            rows.append(self.col_s0 + k)
            cols.append(self.col_s0 + k)
        order = np.lexsort((np.array(rows), np.array(cols)))
        position = np.empty(len(rows), dtype=np.int64)
        position[order] = np.arange(len(rows))
        c_sorted = np.array(cols)[order]
        self.P_indices = np.array(rows)[order].astype(np.int64)
        self.P_indptr = np.searchsorted(c_sorted, np.arange(self.n + 1)).astype(np.int64)
        self.pos_Pblk = np.where(blk >= 0, position[np.maximum(blk, 0)], -1)
        self.pos_Pterm = np.where(term >= 0, position[np.maximum(term, 0)], -1)
        self.pos_Pslack = position[sl]
        self.P_data = np.zeros(len(rows))
        self.P_data[self.pos_Pslack[:-1]] = self.ocp.slack_l2 / self.ocp.slack_l1**2
        self.P_data[self.pos_Pslack[-1]] = self.ocp.terminal_slack_l2 / self.ocp.terminal_slack_l1**2

    def _dual_shift_map(self) -> np.ndarray:
        """src[r]: the row of the previous QP whose dual warm-starts row r after a shift (-1: none)."""
        nx, nu, nh, N, G = self.nx, self.nu, self.nh, self.N, self.G
        src = -np.ones(self.m, dtype=np.int64)
        src[self.row_x0:self.row_x0 + nx] = np.arange(self.row_dyn, self.row_dyn + nx)
        for k in range(N):
            old = min(k + 1, N - 1)
            src[self.row_dyn + k * nx:self.row_dyn + (k + 1) * nx] = self.row_dyn + old * nx + np.arange(nx)
            src[self.row_in + k * nu:self.row_in + (k + 1) * nu] = self.row_in + old * nu + np.arange(nu)
            blk = G * nh
            src[self.row_path + k * blk:self.row_path + (k + 1) * blk] = self.row_path + old * blk + np.arange(blk)
            src[self.row_slack + k] = self.row_slack + old
        src[self.row_term:self.row_term + self.nf] = np.arange(self.row_term, self.row_term + self.nf)
        src[self.row_slack + N] = self.row_slack + N
        return src

    def _costate_map(self) -> None:
        """The entries :func:`appended_stage_duals` reads: for each dual of the dynamics rows of the last
        interval, then of the one before it (N >= 2), costate_row (r,) the row, costate_col (r,) the column
        of dx_{k+1} it carries with coefficient 1 (CSC position costate_diag), and over costate_ptr
        (r + 1,) the other entries of that column, CSC positions costate_pos and rows costate_src."""
        nx, N = self.nx, self.N
        rows, cols, diag, ptr, pos, src = [], [], [], [0], [], []
        for k in [N - 1, N - 2][:min(N, 2)]:
            block = range(self.row_dyn + k * nx, self.row_dyn + (k + 1) * nx)
            for i in range(nx):
                r, c = block[i], self.col_x(k + 1) + i
                in_block = []
                for e in range(self.A_indptr[c], self.A_indptr[c + 1]):
                    if self.A_indices[e] in block:
                        in_block.append(e)
                    else:
                        pos.append(e)
                        src.append(self.A_indices[e])
                if [self.A_indices[e] for e in in_block] != [r]:  # dx_{k+1} enters its own block by the identity
                    raise RuntimeError(f"QP layout: column {c} of dx_{k + 1} has entries in rows "
                                       f"{[int(self.A_indices[e]) for e in in_block]} of its dynamics block, [{r}] expected")
                diag.append(in_block[0])
                rows.append(r)
                cols.append(c)
                ptr.append(len(pos))
        as_int = lambda v: np.array(v, dtype=np.int64)  # noqa: E731
        self.costate_row, self.costate_col, self.costate_diag = as_int(rows), as_int(cols), as_int(diag)
        self.costate_ptr, self.costate_pos, self.costate_src = as_int(ptr), as_int(pos), as_int(src)

    def matrices(self) -> tuple[sp.csc_matrix, sp.csc_matrix]:
        """(P, A) as SciPy CSC matrices sharing the current values (P upper triangular)."""
        P = sp.csc_matrix((self.P_data.copy(), self.P_indices, self.P_indptr), shape=(self.n, self.n))
        A = sp.csc_matrix((self.A_data.copy(), self.A_indices, self.A_indptr), shape=(self.m, self.n))
        return P, A


@nb.njit(cache=True)
def appended_stage_duals(Ax_s, q_s, y_ws, row_term, nf, rows, cols, diag, ptr, pos, src):
    """The dual warm start of the shifted plan's end, in place (scaled QP, after its values are written).

    The shifted plan appends an interval of the terminal law, along which E decreases from a level
    inside Omega (the feasibility argument of (10)): its terminal rows are inactive there, so their
    duals y_ws[row_term:row_term + nf] start at 0.  The costates of the last two nodes (the duals of
    the dynamics rows that carry dx_N and dx_{N-1}, QPLayout.costate_*) then follow from the QP's
    stationarity at the plan (zero step), P 0 + q + A'y = 0 in each of their columns, the last node
    first: y_r = -(q_c + sum of the column's other entries times their duals) / A_rc.  The shift's copy
    (the last interval's duals for both) carried the old terminal multiplier into both nodes."""
    for f in range(nf):
        y_ws[row_term + f] = 0.0
    for i in range(rows.shape[0]):
        acc = q_s[cols[i]]
        for e in range(ptr[i], ptr[i + 1]):
            acc += Ax_s[pos[e]] * y_ws[src[e]]
        y_ws[rows[i]] = -acc / Ax_s[diag[i]]


@nb.njit(cache=True)
def write_qp_values(E, mu, path_l1, term_l1, Ssub, g, H, hsub, Jhsub, defects, us, xbarN, dE, HE, alpha, grid,
                    critical, u_min, u_max, h_min, h_max, H_poly, h_poly, linearised_ellipsoid, path_l2, term_l2,
                    pos_dynA, pos_dynB,
                    pos_path, pos_path_s, pos_Pblk, pos_Pterm, pos_Pslack, pos_term, pos_term_s, row_dyn, row_in,
                    row_path, row_term, col_s0, Px, Ax, q, l, u, P_factor, A_factor, q_factor, E_row, Px_s, Ax_s,
                    q_s, l_s, u_s):
    """Write every value of the RTI QP in place (CSC data Px, Ax and vectors q, l, u).

    The first four arguments change between calls; the rest are arrays fixed at construction
    (their contents change, the objects do not), so a caller can bind them once.  The scaled
    copies ``*_s`` for OSQP are written at the end (:func:`scale_qp_values`).  Returns |dE|.

    Inputs are the outputs of ``linearize_all`` (Ssub, g, H, hsub, Jhsub, defects) at the
    linearisation trajectory (inputs us (N, nu), last node xbarN (nx,)), the terminal cost
    value E, gradient dE (nx,) and Gauss-Newton Hessian HE (nx, nx); the initial-state rows are
    left to the feedback phase.  With linearised_ellipsoid the terminal row is dE' dx_N <= alpha - E
    (H_poly, h_poly unused) and the terminal Hessian block is (1 + mu) HE, the Gauss-Newton
    Hessian of the Lagrangian with mu >= 0 the multiplier estimate of E <= alpha (its curvature is
    what keeps the SQP from oscillating around the ellipsoid); else the polytope rows
    H dx_N <= h - H xbar_N with H = H_poly (K, nx), h = h_poly (K,) (the fine polytope's carried
    rows, selected at xbar_N before this call), and the terminal block is again (1 + mu) HE: mu = 0
    for a fixed polytope; for the fine polytope the rows' summed multiplier over |dE| stands for the
    multiplier of the curved boundary they approximate (the curvature keeps each step inside the
    carried cap instead of sliding along the flat facets; the fixed points do not depend on it).
    """
    N, M1, nx, nw = Ssub.shape
    M = M1 - 1
    nu = nw - nx
    nh = hsub.shape[2]
    G = 1 if critical else grid.shape[0]
    inv_l1 = 1.0 / path_l1
    inv_l1_term = 1.0 / term_l1
    for k in range(N):
        for i in range(nx):
            for j in range(nx):
                Ax[pos_dynA[k, i, j]] = -Ssub[k, M, i, j]
            for j in range(nu):
                Ax[pos_dynB[k, i, j]] = -Ssub[k, M, i, nx + j]
            r = row_dyn + k * nx + i
            l[r] = defects[k, i]
            u[r] = defects[k, i]
        for j in range(nu):
            r = row_in + k * nu + j
            l[r] = u_min[j] - us[k, j]
            u[r] = u_max[j] - us[k, j]
        for gi in range(G):
            for i in range(nh):
                jj = grid[gi] - 1
                if critical:  # the grid point with the smallest margin to either bound
                    best = np.inf
                    for c in range(grid.shape[0]):
                        hc = hsub[k, grid[c] - 1, i]
                        margin = min(hc - h_min[i], h_max[i] - hc)
                        if margin < best:
                            best, jj = margin, grid[c] - 1
                hv = hsub[k, jj, i]
                for a in range(nw):
                    Ax[pos_path[k, gi, i, a]] = Jhsub[k, jj, i, a]
                # soften the nearer side (sigma = +1 lower, -1 upper); the far side stays hard
                Ax[pos_path_s[k, gi, i]] = inv_l1 if hv - h_min[i] <= h_max[i] - hv else -inv_l1
                r = row_path + (k * G + gi) * nh + i
                l[r] = h_min[i] - hv
                u[r] = h_max[i] - hv
        for a in range(nw):
            q[k * nw + a] = g[k, a]
            for b in range(a, nw):
                Px[pos_Pblk[k, a, b]] = H[k, a, b]
    c0 = N * nw
    curvature = 1.0 + mu
    for a in range(nx):
        q[c0 + a] = dE[a]
        for b in range(a, nx):
            Px[pos_Pterm[a, b]] = curvature * HE[a, b]
    nrm = 0.0
    for j in range(nx):
        nrm += dE[j] * dE[j]
    nrm = max(math.sqrt(nrm), 1e-12)
    if linearised_ellipsoid:
        # normalised like a polytope facet (unit normal), so the frozen row scaling stays valid
        for j in range(nx):
            Ax[pos_term[0, j]] = dE[j] / nrm
        l[row_term] = -1e30
        u[row_term] = (alpha - E) / nrm
    else:
        for f in range(H_poly.shape[0]):
            acc = 0.0
            for j in range(nx):
                Ax[pos_term[f, j]] = H_poly[f, j]
                acc += H_poly[f, j] * xbarN[j]
            l[row_term + f] = -1e30
            u[row_term + f] = h_poly[f] - acc
    _slack_entries(inv_l1, inv_l1_term, path_l2, term_l2, pos_term_s, pos_Pslack, Ax, Px)
    for s in range(col_s0, q.shape[0]):
        q[s] = 1.0
    scale_qp_values(Px, Ax, q, l, u, P_factor, A_factor, q_factor, E_row, Px_s, Ax_s, q_s, l_s, u_s)
    return nrm


@nb.njit(cache=True)
def write_terminal_rows(H_poly, h_poly, xbarN, pos_term, row_term, Ax, u, A_factor, E_row, Ax_s, u_s):
    """Rewrite the polytope rows H dx_N <= h - H xbar_N of a written QP in place (unscaled and
    scaled): the fine polytope's rows after a new selection within a step (rti_qih.rti, "Terminal set")."""
    for f in range(H_poly.shape[0]):
        acc = 0.0
        for j in range(H_poly.shape[1]):
            p = pos_term[f, j]
            Ax[p] = H_poly[f, j]
            Ax_s[p] = Ax[p] * A_factor[p]
            acc += H_poly[f, j] * xbarN[j]
        r = row_term + f
        u[r] = h_poly[f] - acc
        u_s[r] = u[r] * E_row[r]


@nb.njit(cache=True, inline='always')
def _slack_entries(inv_l1, inv_l1_term, path_l2, term_l2, pos_term_s, pos_Pslack, Ax, Px):
    """The terminal slack's entries of A and every slack's quadratic entry of P (unscaled), for the
    L1 weights 1 / inv_l1 (path) and 1 / inv_l1_term (terminal)."""
    for f in range(pos_term_s.shape[0]):
        Ax[pos_term_s[f]] = -inv_l1_term
    N = pos_Pslack.shape[0] - 1
    for s in range(N):
        Px[pos_Pslack[s]] = path_l2 * inv_l1 * inv_l1
    Px[pos_Pslack[N]] = term_l2 * inv_l1_term * inv_l1_term


@nb.njit(cache=True)
def write_slack_weights(path_l1, term_l1, path_l2, term_l2, pos_path_s, pos_term_s, pos_Pslack, Ax, Px, A_factor,
                        P_factor, Ax_s, Px_s):
    """Change the L1 weights of a written QP in place: the slack entries of A (the path rows keep
    their softened side, the sign) and of P, unscaled and scaled; the rest of the QP is unchanged."""
    inv_l1 = 1.0 / path_l1
    for p in pos_path_s.ravel():
        Ax[p] = inv_l1 if Ax[p] > 0.0 else -inv_l1
        Ax_s[p] = Ax[p] * A_factor[p]
    _slack_entries(inv_l1, 1.0 / term_l1, path_l2, term_l2, pos_term_s, pos_Pslack, Ax, Px)
    for p in pos_term_s:
        Ax_s[p] = Ax[p] * A_factor[p]
    for p in pos_Pslack:
        Px_s[p] = Px[p] * P_factor[p]


class QPScaling:
    """Frozen Ruiz equilibration of the KKT matrix (as OSQP's, computed once).

    D (n,) variable scaling, E (m,) row scaling, c cost scaling; P_factor (nnz_P,) and
    A_factor (nnz_A,) multiply the CSC values entrywise; q_factor = c D.

    terminal_row_weight multiplies the terminal rows' scaling on top of Ruiz for the real-time
    steps (E, A_factor); E_startup, A_factor_startup are the plain Ruiz ones the start-up SQP uses.
    A larger terminal row scale is a larger effective ADMM step for the terminal multiplier: the
    first shifted step after the start-up, where that multiplier (~400 at t = 0 for A) has to
    change, then takes far fewer OSQP iterations (docs/benchmarks.md, Design choices); the start-up
    from some states converges only with the plain scaling.
    """

    MIN_SCALING, MAX_SCALING = 1e-4, 1e4

    def __init__(self, layout: QPLayout, Px: np.ndarray, Ax: np.ndarray, q: np.ndarray, iterations: int = 10,
                 terminal_row_weight: float = 10.0):
        n, m = layout.n, layout.m
        P = sp.csc_matrix((Px.copy(), layout.P_indices, layout.P_indptr), shape=(n, n))
        P_full = (P + sp.triu(P, 1).T).tocsc()
        A = sp.csc_matrix((Ax.copy(), layout.A_indices, layout.A_indptr), shape=(m, n))
        q = q.copy()
        D, E, c = np.ones(n), np.ones(m), 1.0
        for _ in range(iterations):
            col = np.maximum(abs(P_full).max(axis=0).toarray().ravel(), abs(A).max(axis=0).toarray().ravel())
            row = abs(A).max(axis=1).toarray().ravel()
            dt = 1.0 / np.sqrt(np.clip(col, self.MIN_SCALING, self.MAX_SCALING))
            et = 1.0 / np.sqrt(np.clip(row, self.MIN_SCALING, self.MAX_SCALING))
            P_full = sp.diags(dt) @ P_full @ sp.diags(dt)
            A = sp.diags(et) @ A @ sp.diags(dt)
            q = dt * q
            D *= dt
            E *= et
            mean_col = float(np.mean(abs(P_full).max(axis=0).toarray()))
            gamma = 1.0 / np.clip(max(mean_col, float(np.abs(q).max())), self.MIN_SCALING, self.MAX_SCALING)
            P_full = P_full * gamma
            q = q * gamma
            c *= gamma
        self.D, self.c, self.E_startup = D, c, E
        self.E = E.copy()
        self.E[layout.row_term:layout.row_slack] *= terminal_row_weight
        P_rows = layout.P_indices
        P_cols = np.repeat(np.arange(n), np.diff(layout.P_indptr))
        A_cols = np.repeat(np.arange(n), np.diff(layout.A_indptr))
        self.P_factor = c * D[P_rows] * D[P_cols]
        self.A_factor = self.E[layout.A_indices] * D[A_cols]
        self.A_factor_startup = self.E_startup[layout.A_indices] * D[A_cols]
        self.q_factor = c * D


@nb.njit(cache=True, inline='always')
def scale_qp_values(Px, Ax, q, l, u, P_factor, A_factor, q_factor, E, Px_s, Ax_s, q_s, l_s, u_s):
    """Scaled copies (``*_s``) of the QP values for OSQP; infinite bounds (|v| >= 1e30) stay infinite."""
    for i in range(Px.shape[0]):
        Px_s[i] = Px[i] * P_factor[i]
    for i in range(Ax.shape[0]):
        Ax_s[i] = Ax[i] * A_factor[i]
    for i in range(q.shape[0]):
        q_s[i] = q[i] * q_factor[i]
    for i in range(l.shape[0]):
        l_s[i] = l[i] * E[i] if l[i] > -1e30 else -1e30
        u_s[i] = u[i] * E[i] if u[i] < 1e30 else 1e30
