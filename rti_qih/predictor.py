"""A verified tangential predictor for the presolved QP (``RTIController(presolve=True)``).

The QP OSQP solves is the scaled one of rti_qih.qp (min 1/2 z'Pz + q'z, l <= Az <= u; P upper
triangular CSC, A CSC); between the preparation's presolve at the predicted state and the feedback
only the bounds of the nx initial-state rows change (l = u there, rti.py ``_embed_state``).

:func:`setup` (in the preparation, after a solved presolve (z*, y*)) takes the active set: every
equality row, and each inequality row whose dual exceeds ACTIVE_DUAL_TOL in magnitude, at the bound
its sign names (y > 0 upper, y < 0 lower: OSQP's y lies in the normal cone of [l, u]); and the
sensitivity of the KKT system of that set to the initial-state bounds,

    P dz + A_a' dy_a = 0,   A_a dz = db   (db nonzero only on the initial-state rows),

through P's blocks (P is block diagonal: a block per interval [dx_k, du_k], the terminal dx_N, each
slack; each factorised by Cholesky, a pivot at most PIVOT_TOL of its diagonal: no predictor) and
the Schur complement S = A_a P^-1 A_a' (dense Cholesky, same pivot test: a degenerate or
rank-deficient active set gives no predictor):  dy_a = -S^-1 db,  dz = -P^-1 A_a' dy_a.  It keeps
Z = dz/db (n, nx) and Y = dy_a/db (|a|, nx).

The set-up also forms the products the feedback's test needs as affine maps of d, the change of the
initial-state bounds (P, A and q do not change before the feedback):

    A z = A z* + (A Z) d,   P z = P z* + (P Z) d,   A'y = A_a' y*_a + (A_a' Y) d,

dense (m or n rows by nx), so that the feedback reads contiguous rows instead of the sparse P and A
with their indices (faster with cold caches, between two samples: docs/benchmarks.md, Presolve).

:func:`predict` (in the feedback) forms z = z* + Z d, y_a = y*_a + Y d, y = 0 off the active set,
and the three products from the maps, and accepts the point only when it passes OSQP's own
termination test (OSQP 1.x, src/auxil.c, unscaled criterion as with scaling=0) for the point
ztilde = the active bound on active rows, the projection of A z onto [l, u] on the others:
  - y in the normal cone of [l, u] at ztilde: an active row's dual keeps its sign (zero allowed),
    every other dual is 0;
  - ||A z - ztilde||_inf < eps_abs + eps_rel max(||A z||_inf, ||ztilde||_inf)          (primal)
  - ||P z + q + A'y||_inf < eps_abs + eps_rel max(||P z||_inf, ||A'y||_inf, ||q||_inf) (dual)
  - |z'Pz + q'z + SC(y)| < eps_abs + eps_rel max(|z'Pz|, |q'z|, |SC(y)|), SC(y) = u'max(y, 0) +
    l'min(y, 0)                                                                       (duality gap)
These are exactly the conditions under which OSQP reports "solved" (OSQP's returned y lies in the
normal cone of its z by the ADMM projection; it checks the gap when check_dualgap is set, the
default, and this test checks it always).  An accepted (z, y) is therefore a solution of the
feedback's QP to the same tolerance as one OSQP returns: the active set, the factorisations and
their rounding only decide how often the test passes, never what a passed point means.  (The maps
hold the products of P and A with the very Z, Y, z*, y*_a the point is formed from, so they are
exact whatever the accuracy of the sensitivity; they differ from the direct sparse products by
rounding, relative 1e-16 against the tolerances' 1e-3.)  A point that
fails is discarded (the feedback continues ADMM from the presolve's iterates, as without the
predictor).

All work arrays live in a :class:`Predictor` structref (no allocation per step); the compiled
phases (rti_qih.rti_phases), the Python path (rti_qih.rti) call these kernels, and the C export
(codegen/templates/c/rti.c) repeats their operations in the same order (bit-identical results).
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np
from numba import types
from numba.experimental import structref

#: An inequality row is active when its scaled dual exceeds this in magnitude (OSQP's duals are
#: O(1) in the scaled QP; a row below it is treated as inactive, its dual set to 0, which moves the
#: dual residual by at most this times the row's largest entry, against eps_abs = 1e-3).
ACTIVE_DUAL_TOL = 1e-6
#: A Cholesky pivot (of a block of P or of S) at most this fraction of its diagonal entry: no predictor.
PIVOT_TOL = 1e-10
#: Bounds at or beyond this magnitude are infinite (OSQP_INFTY * OSQP_MIN_SCALING, OSQP's test).
INFINITE_BOUND = 1e26

#: row_kind values: inactive, equality (l = u), active at the upper bound, active at the lower bound.
INACTIVE, EQUALITY, UPPER, LOWER = 0, 1, 2, 3


@structref.register
class PredictorType(types.StructRef):
    """The predictor's constants and work arrays (fields :data:`FIELDS`)."""

    def preprocess_fields(self, fields):
        return tuple((name, types.unliteral(t)) for name, t in fields)


class Predictor(structref.StructRefProxy):
    """Boxed :class:`PredictorType`; built with rti_phases.new_struct from :func:`predictor_values`."""


structref.define_boxing(PredictorType, Predictor)

#: Field names, in constructor order.
FIELDS = ("nx", "P_indptr", "P_indices", "A_indptr", "A_indices", "row_ptr", "row_col", "row_pos",
          "block_start", "col_block", "eps_abs", "eps_rel",
          "L", "n_active", "active", "row_kind", "block_rows", "block_count", "block_mark", "W", "S", "S_first", "Y", "Z",
          "z_base", "y_base", "l_base", "d", "Az_base", "AZ", "Pz_base", "PZ", "Aty_base", "AtY", "z", "y", "used")


def p_blocks(P_indptr: np.ndarray, P_indices: np.ndarray) -> np.ndarray:
    """Starts of the diagonal blocks of the upper-triangular CSC pattern (P_indptr, P_indices) (n+1,),
    the last entry n: the finest partition with no entry outside a block."""
    n = P_indptr.shape[0] - 1
    first = np.array([P_indices[P_indptr[j]:P_indptr[j + 1]].min(initial=j) for j in range(n)])
    suffix_min = np.minimum.accumulate(first[::-1])[::-1]
    return np.append(np.flatnonzero(suffix_min == np.arange(n)), n).astype(np.int64)


def predictor_values(layout, eps_abs: np.ndarray, eps_rel: np.ndarray) -> dict:
    """The fields of the predictor of a QPLayout's QP.  eps_abs, eps_rel: (1,) arrays holding OSQP's
    current tolerances (views of its settings, or arrays the caller keeps equal to them)."""
    n, m, nx = layout.n, layout.m, layout.nx
    P_indptr, P_indices = layout.P_indptr.astype(np.int64), layout.P_indices.astype(np.int64)
    A_indptr, A_indices = layout.A_indptr.astype(np.int64), layout.A_indices.astype(np.int64)
    order = np.lexsort((np.repeat(np.arange(n), np.diff(A_indptr)), A_indices))  # CSR order: row, then column
    row_ptr = np.searchsorted(A_indices[order], np.arange(m + 1)).astype(np.int64)
    row_col = np.repeat(np.arange(n), np.diff(A_indptr))[order].astype(np.int64)
    blocks = p_blocks(P_indptr, P_indices)
    nb_, bmax = blocks.size - 1, int(np.diff(blocks).max())
    col_block = np.repeat(np.arange(nb_), np.diff(blocks)).astype(np.int64)
    return {"nx": nx, "P_indptr": P_indptr, "P_indices": P_indices, "A_indptr": A_indptr, "A_indices": A_indices,
            "row_ptr": row_ptr, "row_col": row_col, "row_pos": order.astype(np.int64), "block_start": blocks,
            "col_block": col_block, "eps_abs": eps_abs, "eps_rel": eps_rel,
            "L": np.zeros((n, bmax)), "n_active": np.zeros(1, dtype=np.int64), "active": np.zeros(n, dtype=np.int64),
            "row_kind": np.zeros(m, dtype=np.int64), "block_rows": np.zeros((nb_, n), dtype=np.int64),
            "block_count": np.zeros(nb_, dtype=np.int64), "block_mark": np.zeros(nb_, dtype=np.int64),
            "W": np.zeros((n, n)), "S": np.zeros((n, n)), "S_first": np.zeros(n, dtype=np.int64),
            "Y": np.zeros((n, nx)), "Z": np.zeros((n, nx)),
            "z_base": np.zeros(n), "y_base": np.zeros(n), "l_base": np.zeros(nx), "d": np.zeros(nx),
            "Az_base": np.zeros(m), "AZ": np.zeros((m, nx)), "Pz_base": np.zeros(n), "PZ": np.zeros((n, nx)),
            "Aty_base": np.zeros(n), "AtY": np.zeros((n, nx)), "z": np.zeros(n), "y": np.zeros(m),
            "used": np.zeros(1, dtype=np.int64)}


@nb.njit(cache=True)
def _factor_p_blocks(pr, Px) -> bool:
    """Cholesky factors of P's diagonal blocks into pr.L (row i of block [s, e) holds L[i, 0:i-s+1]);
    False at a pivot <= PIVOT_TOL times its diagonal entry (P not positive definite there)."""
    L, bs, P_indptr, P_indices = pr.L, pr.block_start, pr.P_indptr, pr.P_indices
    for b in range(bs.shape[0] - 1):
        s, e = bs[b], bs[b + 1]
        for i in range(s, e):
            for j in range(e - s):
                L[i, j] = 0.0
        for c in range(s, e):  # upper entries (r, c), r <= c -> lower L[c, r - s]
            for p in range(P_indptr[c], P_indptr[c + 1]):
                L[c, P_indices[p] - s] = Px[p]
        for j in range(e - s):
            diag = L[s + j, j]
            d = diag
            for k in range(j):
                d -= L[s + j, k] * L[s + j, k]
            if not d > PIVOT_TOL * diag:
                return False
            d = math.sqrt(d)
            L[s + j, j] = d
            for i in range(j + 1, e - s):
                v = L[s + i, j]
                for k in range(j):
                    v -= L[s + i, k] * L[s + j, k]
                L[s + i, j] = v / d
    return True


@nb.njit(cache=True)
def setup(pr, z, y, Px, Ax, l, u) -> int:
    """The active set of the solution (z (n,), y (m,)) of the QP (Px, Ax, l, u) and its sensitivity
    Z, Y (module docstring); returns the number of active rows, 0 when there is no predictor (P or S
    not numerically positive definite, an active infinite bound, more active rows than variables)."""
    pr.n_active[0] = 0
    n, m, nx = z.shape[0], y.shape[0], pr.nx
    for i in range(nx):
        if l[i] != u[i]:
            return 0
    if not _factor_p_blocks(pr, Px):
        return 0
    # the active set (the initial-state rows 0..nx-1 are equalities: active entries 0..nx-1)
    row_kind, active_rows, y_base = pr.row_kind, pr.active, pr.y_base
    k = 0
    for r in range(m):
        kind = INACTIVE
        if l[r] == u[r]:
            kind = EQUALITY
        elif y[r] > ACTIVE_DUAL_TOL:
            kind = UPPER
        elif y[r] < -ACTIVE_DUAL_TOL:
            kind = LOWER
        row_kind[r] = kind
        if kind != INACTIVE:
            bound = u[r] if kind == UPPER else l[r]
            if k == n or not abs(bound) < INFINITE_BOUND:
                return 0
            active_rows[k] = r
            y_base[k] = y[r]
            k += 1
    # W = L^-1 A_a' by block: row a of W holds the solves of the blocks row a touches
    W, L, bs, S, Y, Z = pr.W, pr.L, pr.block_start, pr.S, pr.Y, pr.Z
    active, row_ptr, row_col, row_pos, col_block = pr.active, pr.row_ptr, pr.row_col, pr.row_pos, pr.col_block
    block_rows, block_count, block_mark = pr.block_rows, pr.block_count, pr.block_mark
    nblocks = bs.shape[0] - 1
    for b in range(nblocks):
        block_count[b] = 0
        block_mark[b] = -1
    for a in range(k):
        r = active[a]
        for p in range(row_ptr[r], row_ptr[r + 1]):
            b = col_block[row_col[p]]
            if block_mark[b] != a:
                block_mark[b] = a
                block_rows[b, block_count[b]] = a
                block_count[b] += 1
                for c in range(bs[b], bs[b + 1]):
                    W[a, c] = 0.0
        for p in range(row_ptr[r], row_ptr[r + 1]):
            W[a, row_col[p]] = Ax[row_pos[p]]
    for b in range(nblocks):
        s, e = bs[b], bs[b + 1]
        for t in range(block_count[b]):
            a = block_rows[b, t]
            for i in range(e - s):  # forward substitution L_b w = w
                v = W[a, s + i]
                for j in range(i):
                    v -= L[s + i, j] * W[a, s + j]
                W[a, s + i] = v / L[s + i, i]
    # S = W W' (lower triangle), block by block; row a of S (and of its Cholesky factor: an envelope
    # keeps its profile) is zero left of S_first[a], the first active row sharing a block with it
    first = pr.S_first
    for a in range(k):
        first[a] = a
    for b in range(nblocks):
        for t in range(block_count[b]):
            a = block_rows[b, t]
            first[a] = min(first[a], block_rows[b, 0])
    for a in range(k):
        for c in range(first[a], a + 1):
            S[a, c] = 0.0
    for b in range(nblocks):
        s, e = bs[b], bs[b + 1]
        for t in range(block_count[b]):
            a = block_rows[b, t]
            for t2 in range(t + 1):
                c = block_rows[b, t2]
                acc = 0.0
                for i in range(s, e):
                    acc += W[a, i] * W[c, i]
                S[a, c] += acc
    # Cholesky of S in place (lower, within the envelope)
    for j in range(k):
        diag = S[j, j]
        d = diag
        for t in range(first[j], j):
            d -= S[j, t] * S[j, t]
        if not d > PIVOT_TOL * diag:
            return 0
        d = math.sqrt(d)
        S[j, j] = d
        for i in range(j + 1, k):
            if first[i] <= j:
                v = S[i, j]
                for t in range(max(first[i], first[j]), j):
                    v -= S[i, t] * S[j, t]
                S[i, j] = v / d
    # Y[:, i] = -S^-1 e_i (db = e_i on initial-state row i, active entry i)
    for i in range(nx):
        for a in range(k):  # forward: L v = -e_i
            v = -1.0 if a == i else 0.0
            for t in range(first[a], a):
                v -= S[a, t] * Y[t, i]
            Y[a, i] = v / S[a, a]
        for a in range(k - 1, -1, -1):  # back: L' y = v
            v = Y[a, i]
            for t in range(a + 1, k):
                if first[t] <= a:
                    v -= S[t, a] * Y[t, i]
            Y[a, i] = v / S[a, a]
    # Z = -P^-1 A_a' Y = -L^-T (W' Y), block by block
    for b in range(nblocks):
        s, e = bs[b], bs[b + 1]
        for c in range(s, e):
            for i in range(nx):
                acc = 0.0
                for t in range(block_count[b]):
                    a = block_rows[b, t]
                    acc += W[a, c] * Y[a, i]
                Z[c, i] = acc
        for i in range(nx):
            for c in range(e - 1, s - 1, -1):  # back substitution L_b' x = W'Y
                v = Z[c, i]
                for j in range(c + 1, e):
                    v -= L[j, c - s] * Z[j, i]
                Z[c, i] = v / L[c, c - s]
            for c in range(s, e):
                Z[c, i] = -Z[c, i]
    for c in range(n):
        pr.z_base[c] = z[c]
    for i in range(nx):
        pr.l_base[i] = l[i]
    affine_maps(pr, k, Px, Ax)
    pr.n_active[0] = k
    return k


@nb.njit(cache=True)
def affine_maps(pr, k, Px, Ax):
    """A z, P z (P upper triangular, the symmetric product) and A'y of the prediction as affine maps of
    d (module docstring): (Az_base (m,), AZ (m, nx)), (Pz_base, PZ), (Aty_base, AtY) from z_base, Z and
    the k active rows' y_base, Y; and the prediction's duals y set to 0 (:func:`predict` writes only the
    active rows)."""
    n, m, nx = pr.z.shape[0], pr.y.shape[0], pr.nx
    z_base, Z, y_base, Y = pr.z_base, pr.Z, pr.y_base, pr.Y
    Az_base, AZ, Pz_base, PZ, Aty_base, AtY = pr.Az_base, pr.AZ, pr.Pz_base, pr.PZ, pr.Aty_base, pr.AtY
    A_indptr, A_indices, P_indptr, P_indices = pr.A_indptr, pr.A_indices, pr.P_indptr, pr.P_indices
    for r in range(m):
        Az_base[r] = 0.0
        pr.y[r] = 0.0
        for i in range(nx):
            AZ[r, i] = 0.0
    for c in range(n):
        Pz_base[c] = 0.0
        Aty_base[c] = 0.0
        for i in range(nx):
            PZ[c, i] = 0.0
            AtY[c, i] = 0.0
    for c in range(n):
        for p in range(A_indptr[c], A_indptr[c + 1]):
            r, v = A_indices[p], Ax[p]
            Az_base[r] += v * z_base[c]
            for i in range(nx):
                AZ[r, i] += v * Z[c, i]
        for p in range(P_indptr[c], P_indptr[c + 1]):
            r, v = P_indices[p], Px[p]
            Pz_base[r] += v * z_base[c]
            for i in range(nx):
                PZ[r, i] += v * Z[c, i]
            if r != c:
                Pz_base[c] += v * z_base[r]
                for i in range(nx):
                    PZ[c, i] += v * Z[r, i]
    active, row_ptr, row_col, row_pos = pr.active, pr.row_ptr, pr.row_col, pr.row_pos
    for a in range(k):
        r = active[a]
        for p in range(row_ptr[r], row_ptr[r + 1]):
            c, v = row_col[p], Ax[row_pos[p]]
            Aty_base[c] += v * y_base[a]
            for i in range(nx):
                AtY[c, i] += v * Y[a, i]


@nb.njit(cache=True, inline="always")  # into the feedback: no call passing each array's fields
def predict(pr, q, l, u) -> bool:
    """The predicted solution (pr.z (n,), pr.y (m,), formed whenever there is a predictor) of the QP
    of :func:`setup` whose initial-state bounds moved to l[:nx] = u[:nx] since (its q, l and u given;
    P and A as at the set-up); True when it passes OSQP's termination test (module docstring).
    (pr.used is the caller's: 1 when the step applied the prediction.)"""
    k = pr.n_active[0]
    if k == 0:
        return False
    nx, n, m = pr.nx, pr.z.shape[0], pr.y.shape[0]
    z, y, Z, Y, z_base, y_base, l_base, d = pr.z, pr.y, pr.Z, pr.Y, pr.z_base, pr.y_base, pr.l_base, pr.d
    row_kind, active = pr.row_kind, pr.active
    Az_base, AZ, Pz_base, PZ, Aty_base, AtY = pr.Az_base, pr.AZ, pr.Pz_base, pr.PZ, pr.Aty_base, pr.AtY
    for i in range(nx):
        d[i] = l[i] - l_base[i]
    for c in range(n):
        acc = z_base[c]
        for i in range(nx):
            acc += Z[c, i] * d[i]
        z[c] = acc
    same_set = True
    for a in range(k):
        acc = y_base[a]
        for i in range(nx):
            acc += Y[a, i] * d[i]
        r = active[a]
        kind = row_kind[r]
        if (kind == UPPER and acc < 0.0) or (kind == LOWER and acc > 0.0):
            same_set = False  # the active set changed
        y[r] = acc
    if not same_set:
        return False
    # primal residual against ztilde (A z from its map), duality-gap support term
    prim, norm_Az, norm_zt, support = 0.0, 0.0, 0.0, 0.0
    for r in range(m):
        Az = Az_base[r]
        for i in range(nx):
            Az += AZ[r, i] * d[i]
        kind = row_kind[r]
        if kind == UPPER:
            zt = u[r]
            support += u[r] * y[r]
        elif kind == INACTIVE:
            zt = min(max(Az, l[r]), u[r])
        else:  # equality (l = u) or lower-active (y <= 0): u'max(y, 0) + l'min(y, 0) = l y
            zt = l[r]
            support += l[r] * y[r]
        prim = max(prim, abs(Az - zt))
        norm_Az = max(norm_Az, abs(Az))
        norm_zt = max(norm_zt, abs(zt))
    # the dual residual (P z and A'y from their maps)
    dual, norm_q, norm_Aty, norm_Pz, zPz, qz = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    for c in range(n):
        zc, Pz, Aty = z[c], Pz_base[c], Aty_base[c]
        for i in range(nx):
            Pz += PZ[c, i] * d[i]
            Aty += AtY[c, i] * d[i]
        dual = max(dual, abs(Pz + q[c] + Aty))
        norm_q = max(norm_q, abs(q[c]))
        norm_Aty = max(norm_Aty, abs(Aty))
        norm_Pz = max(norm_Pz, abs(Pz))
        zPz += Pz * zc
        qz += q[c] * zc
    eps_abs, eps_rel = pr.eps_abs[0], pr.eps_rel[0]
    if not prim < eps_abs + eps_rel * max(norm_Az, norm_zt):
        return False
    if not dual < eps_abs + eps_rel * max(norm_q, max(norm_Aty, norm_Pz)):
        return False
    gap = zPz + qz + support
    if not abs(gap) < eps_abs + eps_rel * max(abs(zPz), max(abs(qz), abs(support))):
        return False
    return True


def c_constants(values: dict) -> tuple[dict, dict, list]:
    """The predictor's constants for the C export (codegen/c_export.py): (#defines, double scalars,
    [(C type, name, array)]) of the fields :func:`predictor_values` made."""
    defines = {"RTI_PRED_NB": values["block_start"].size - 1, "RTI_PRED_BMAX": values["L"].shape[1]}
    scalars = {"RTI_PRED_ACTIVE_DUAL_TOL": ACTIVE_DUAL_TOL, "RTI_PRED_PIVOT_TOL": PIVOT_TOL,
               "RTI_PRED_INFINITE_BOUND": INFINITE_BOUND}
    arrays = [("int", f"rti_pred_{name}", values[name]) for name in
              ("P_indptr", "P_indices", "A_indptr", "A_indices", "row_ptr", "row_col", "row_pos", "block_start",
               "col_block")]
    return defines, scalars, arrays
