"""rti_qih.active_set.polish against a brute-force reference: every working set of a small QP
whose solution lies on a degenerate vertex (more active rows than variables, nearly parallel),
checked by its KKT conditions, the one that passes is the solution."""
import itertools

import numpy as np
import scipy.sparse as sp

from rti_qih.active_set import kkt_residual, polish


def degenerate_qp(seed: int):
    """min 1/2 |z - c|^2 over n = 3 with six rows a_i'z <= 1 whose normals lie within 0.05 rad of
    e_1 + e_2 + e_3, all through the common point ``vertex`` (the rows active at the solution depend on
    the seed), c far outside along that direction, plus a box -5 <= z <= 5 (inactive) and one
    equality row."""
    rng = np.random.default_rng(seed)
    n = 3
    d = np.ones(n) / np.sqrt(n)
    normals = d + 0.05 * rng.standard_normal((6, n))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    vertex = np.array([0.4, 0.3, 0.5])
    A = np.vstack([normals, np.eye(n), [[1.0, -1.0, 0.0]]])
    u = np.concatenate([normals @ vertex, 5 * np.ones(n), [vertex[0] - vertex[1]]])
    l = np.concatenate([-1e30 * np.ones(6), -5 * np.ones(n), [vertex[0] - vertex[1]]])
    c = vertex + 3.0 * d + 0.3 * rng.standard_normal(n)
    return sp.triu(sp.eye(n)).tocsc(), -c, sp.csc_matrix(A), l, u


def brute_force(P, q, A, l, u):
    """The KKT point found by trying every working set of the inequality rows (equality rows always in)."""
    Pd, Ad = P.toarray(), A.toarray()
    Pd = Pd + np.triu(Pd, 1).T
    n, m = Pd.shape[0], Ad.shape[0]
    eq = np.flatnonzero(l == u)
    ineq = [r for r in range(m) if r not in eq]
    best = None
    for k in range(n + 1):
        for subset in itertools.combinations(ineq, k):
            for sides in itertools.product((0, 1), repeat=k):  # 0 upper, 1 lower
                rows = list(eq) + list(subset)
                target = np.concatenate([u[eq], [l[r] if s else u[r] for r, s in zip(subset, sides)]])
                if any((l[r] < -1e29 and s) or (u[r] > 1e29 and not s) for r, s in zip(subset, sides)):
                    continue
                K = np.block([[Pd, Ad[rows].T], [Ad[rows], np.zeros((len(rows), len(rows)))]])
                try:
                    sol = np.linalg.solve(K, np.concatenate([-q, target]))
                except np.linalg.LinAlgError:
                    continue
                z, y = sol[:n], np.zeros(m)
                y[rows] = sol[n:]
                res = kkt_residual(Pd, q, Ad, l, u, z, y)
                if best is None or res < best[0]:
                    best = (res, z)
    return best


def test_polish_finds_the_solution_on_a_degenerate_vertex():
    """Five seeds, each solution on or next to the vertex where the six nearly parallel rows meet."""
    for seed in range(5):
        P, q, A, l, u = degenerate_qp(seed)
        res, z_ref = brute_force(P, q, A, l, u)
        assert res < 1e-9  # the reference is a KKT point
        Ad = A.toarray()
        # an approximate start as ADMM leaves it: the solution perturbed, duals spread over the six rows
        rng = np.random.default_rng(100 + seed)
        z0 = z_ref + 1e-3 * rng.standard_normal(3)
        y0 = np.concatenate([np.full(6, 0.5), np.zeros(4)])
        out = polish(P, q, A, l, u, z0, y0)
        assert out is not None
        z, y = out
        np.testing.assert_allclose(z, z_ref, atol=1e-9)
        assert kkt_residual(P.toarray(), q, Ad, l, u, z, y) < 1e-9


def test_polish_gives_up_on_an_infeasible_qp():
    """Rows z_1 <= 0 and z_1 >= 1 cannot both hold: no working set passes, the result is None, not a guess."""
    P = sp.csc_matrix(np.eye(2))
    A = sp.csc_matrix(np.array([[1.0, 0.0], [1.0, 0.0]]))
    assert polish(P, np.zeros(2), A, np.array([-1e30, 1.0]), np.array([0.0, 1e30]), np.zeros(2), np.zeros(2)) is None


def test_polish_leaves_an_inconsistent_start_guess():
    """Three rows z_1 <= 1, z_2 <= 1, z_1 + z_2 <= 1.5 guessed active together (no point meets all three);
    min 1/2 |z - (3, 3)|^2 has its solution (0.75, 0.75) on the third row alone, multiplier 2.25."""
    P = sp.triu(sp.eye(2)).tocsc()
    A = sp.csc_matrix(np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]))
    l, u = np.full(3, -1e30), np.array([1.0, 1.0, 1.5])
    out = polish(P, np.array([-3.0, -3.0]), A, l, u, np.array([1.0, 1.0]), np.ones(3))
    assert out is not None
    np.testing.assert_allclose(out[0], [0.75, 0.75], atol=1e-12)
    np.testing.assert_allclose(out[1], [0.0, 0.0, 2.25], atol=1e-12)


def test_polish_rejects_a_point_that_is_not_stationary():
    """P only semidefinite: min z_2 + z_1^2/2 subject to -1 <= z_2 <= 1.  From a start with no active
    row the working set's KKT system is inconsistent (least squares leaves the residual 1 in the
    stationarity of z_2 at a feasible point); the solution is z = (0, -1) with y = -1 (lower bound
    active), which stationarity alone tells apart."""
    P = sp.csc_matrix(np.diag([1.0, 0.0]))
    q = np.array([0.0, 1.0])
    A = sp.csc_matrix(np.array([[0.0, 1.0]]))
    l, u = np.array([-1.0]), np.array([1.0])
    out = polish(P, q, A, l, u, np.zeros(2), np.zeros(1))
    assert out is not None
    z, y = out
    np.testing.assert_allclose(z, [0.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(y, [-1.0], atol=1e-12)
    assert kkt_residual(P.toarray(), q, A.toarray(), l, u, z, y) < 1e-12
