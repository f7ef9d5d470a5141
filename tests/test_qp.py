"""The RTI QP assembly, row by row, against independent evaluations of the discretised problem."""
import tracemalloc

import numpy as np
import pytest

import rti_qih
from rti_qih.models import robot_arm_cart
from rti_qih.robot_example import robot_problem, terminal_polytope
from rti_qih.rti import RTIController


def _random_trajectory(ctrl, seed):
    rng = np.random.default_rng(seed)
    ctrl.xs[:] = rng.uniform(-0.6, 0.6, ctrl.xs.shape)
    ctrl.us[:] = rng.uniform(-8.0, 8.0, ctrl.us.shape)


def _unscaled(ctrl):
    """Dense (P full symmetric, q, A, l, u) of the unscaled QP as the controller last wrote it."""
    P, A = ctrl.layout.matrices()
    P.data[:] = ctrl.Px
    A.data[:] = ctrl.Ax
    Pd = P.toarray()
    return Pd + np.triu(Pd, 1).T, ctrl.q.copy(), A.toarray(), ctrl.l.copy(), ctrl.u.copy()


def _rk4_node_map(model, h, M):
    """x_{k+1} as a function of (x_k, u_k) through the plain RK4 kernel (no sensitivities)."""
    def phi(w):
        out = np.empty(model.nx)
        model.kernels.rk4_simulate(w[:model.nx], w[model.nx:], model.p, h, M, out)
        return out
    return phi


@pytest.mark.parametrize("controller, config, polytope, path_rows", [
    ("A", "realtime", False, "critical"), ("A", "realtime", True, "all"), ("B", "paper", False, "critical")])
def test_qp_rows_reproduce_the_linearisation_computed_independently(controller, config, polytope, path_rows):
    """Every block of A, l, u, q at a random trajectory against independent evaluations:
    dynamics rows against `integrate` (to 1e-12) and against central differences of the plain RK4
    map (1e-7, the accuracy of differences with step 1e-6); defects against the RK4 map (1e-12);
    input bounds exactly; path rows against differences of the path at every grid point; terminal
    rows against the polytope / the gradient of E; q against differences of the objective (3).
    With path_rows="critical" each interval's path row is the grid point of smallest margin."""
    ocp = robot_problem(controller, config)
    poly = terminal_polytope(controller) if polytope else None
    ctrl = RTIController(ocp, terminal=poly, path_rows=path_rows)
    _random_trajectory(ctrl, 3)
    ctrl._linearise()
    P, q, A, l, u = _unscaled(ctrl)
    lay, model, nx, nu = ctrl.layout, ocp.model, ocp.model.nx, ocp.model.nu
    phi = _rk4_node_map(model, ocp.h, ocp.M)
    for k in range(ocp.N):
        rows = slice(lay.row_dyn + k * nx, lay.row_dyn + (k + 1) * nx)
        x_next, Ak, Bk = rti_qih.integrate(model, ctrl.xs[k], ctrl.us[k], ocp.delta, ocp.M)
        np.testing.assert_allclose(-A[rows, lay.col_x(k):lay.col_x(k) + nx], Ak, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(-A[rows, lay.col_u(k):lay.col_u(k) + nu], Bk, rtol=1e-12, atol=1e-14)
        np.testing.assert_array_equal(A[rows, lay.col_x(k + 1):lay.col_x(k + 1) + nx], np.eye(nx))
        w = np.concatenate([ctrl.xs[k], ctrl.us[k]])
        fd = np.stack([(phi(w + e) - phi(w - e)) / 2e-6 for e in 1e-6 * np.eye(nx + nu)], axis=1)
        np.testing.assert_allclose(np.hstack([Ak, Bk]), fd, rtol=1e-7, atol=1e-8)
        np.testing.assert_allclose(l[rows], phi(w) - ctrl.xs[k + 1], rtol=1e-12, atol=1e-13)
        np.testing.assert_array_equal(l[rows], u[rows])
        rin = slice(lay.row_in + k * nu, lay.row_in + (k + 1) * nu)
        np.testing.assert_array_equal(l[rin], ocp.u_min - ctrl.us[k])
        np.testing.assert_array_equal(u[rin], ocp.u_max - ctrl.us[k])
    # path rows: h at grid point j of interval k and its derivative w.r.t. (x_k, u_k)
    for k in (0, ocp.N - 1):
        w = np.concatenate([ctrl.xs[k], ctrl.us[k]])
        values = np.array([model.path(_rk4_node_map(model, ocp.h, int(j))(w))[0] for j in lay.grid])
        margins = np.minimum(values - ocp.h_min[0], ocp.h_max[0] - values)
        points = [int(lay.grid[np.argmin(margins)])] if path_rows == "critical" else [int(j) for j in lay.grid]
        assert lay.G == len(points)
        for gi, j in enumerate(points):
            row = lay.row_path + k * lay.G + gi
            hj = _rk4_node_map(model, ocp.h, j)
            value = model.path(hj(w))[0]
            assert l[row] == pytest.approx(ocp.h_min[0] - value, abs=1e-12)
            grad = np.array([(model.path(hj(w + e))[0] - model.path(hj(w - e))[0]) / 2e-6
                             for e in 1e-6 * np.eye(nx + nu)])
            np.testing.assert_allclose(A[row, lay.col_x(k):lay.col_x(k) + nx + nu], grad, rtol=1e-6, atol=1e-8)
    rows = slice(lay.row_term, lay.row_slack)
    xN = ctrl.xs[-1]
    if polytope:
        np.testing.assert_array_equal(A[rows, lay.col_x(ocp.N):lay.col_x(ocp.N) + nx], poly.H)
        np.testing.assert_allclose(u[rows], poly.h - poly.H @ xN, rtol=1e-12, atol=1e-13)
    else:
        E = ocp.terminal.level(model, xN)
        gradE = np.array([(ocp.terminal.level(model, xN + e) - ocp.terminal.level(model, xN - e)) / 2e-6
                          for e in 1e-6 * np.eye(nx)])
        row = A[lay.row_term, lay.col_x(ocp.N):lay.col_x(ocp.N) + nx]
        scale = np.linalg.norm(gradE)
        np.testing.assert_allclose(row * scale, gradE, rtol=1e-6, atol=1e-9)
        assert u[lay.row_term] * scale == pytest.approx(ocp.terminal.alpha - E, rel=1e-6)

    def objective(z):
        xs = np.array([z[lay.col_x(k):lay.col_x(k) + nx] for k in range(ocp.N + 1)])
        us = np.array([z[lay.col_u(k):lay.col_u(k) + nu] for k in range(ocp.N)])
        lin = rti_qih.IntervalLinearisation(model, ocp.N, ocp.M, ocp.terminal.kind, ocp.W)
        return lin.evaluate(xs, us, ocp.h) + ocp.terminal.level(model, xs[-1])

    z0 = np.zeros(lay.n)
    for k in range(ocp.N):
        z0[lay.col_x(k):lay.col_x(k) + nx], z0[lay.col_u(k):lay.col_u(k) + nu] = ctrl.xs[k], ctrl.us[k]
    z0[lay.col_x(ocp.N):lay.col_x(ocp.N) + nx] = ctrl.xs[-1]
    idx = np.r_[0:nx + nu, lay.n_traj - nx:lay.n_traj]
    fd = np.array([(objective(z0 + e) - objective(z0 - e)) / 2e-6 for e in 1e-6 * np.eye(lay.n)[idx]])
    np.testing.assert_allclose(q[idx], fd, rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(q[lay.n_traj:], 1.0)
    assert np.linalg.eigvalsh(P).min() > -1e-10  # the Gauss-Newton Hessian is positive semidefinite


def _independent_A(ctrl, path_l1, term_l1):
    """Dense constraint matrix (m, n) of the QP at the controller's trajectory, assembled without
    the layout's positions or the QP kernels: dynamics rows from `integrate` per interval, path
    rows from central differences of h along the plain RK4 substeps (the critical grid point per
    interval, or every grid point; its slack coefficient sigma / l1 softens the nearer bound),
    the terminal row from central differences of E (a unit normal dE / |dE|, slack coefficient
    -1 / l1), identities elsewhere.
    Row and column offsets follow the variable and row order documented in rti_qih.qp."""
    ocp, lay, model = ctrl.ocp, ctrl.layout, ctrl.model
    nx, nu, nh, N, M = model.nx, model.nu, model.nh, ocp.N, ocp.M
    nw = nx + nu
    A = np.zeros((lay.m, lay.n))
    A[:nx, :nx] = np.eye(nx)
    row_dyn, row_in = nx, nx + N * nx
    row_path = row_in + N * nu
    G = lay.G
    row_term = row_path + N * G * nh
    col_s0 = N * nw + nx
    for k in range(N):
        cx, cu = k * nw, k * nw + nx
        _, Ak, Bk = rti_qih.integrate(model, ctrl.xs[k], ctrl.us[k], ocp.delta, M)
        r = row_dyn + k * nx
        A[r:r + nx, cx:cx + nx], A[r:r + nx, cu:cu + nu] = -Ak, -Bk
        A[r:r + nx, cx + nw:cx + nw + nx] = np.eye(nx)
        A[row_in + k * nu:row_in + (k + 1) * nu, cu:cu + nu] = np.eye(nu)
        w0 = np.concatenate([ctrl.xs[k], ctrl.us[k]])
        points = [w0] + [w0 + e for e in 1e-6 * np.eye(nw)] + [w0 - e for e in 1e-6 * np.eye(nw)]
        hs = np.empty((len(points), M, nh))  # h at grid points 1..M of each perturbed start
        for p, w in enumerate(points):
            x = w[:nx].copy()
            for j in range(M):
                nxt = np.empty(nx)
                model.kernels.rk4_simulate(x, w[nx:], model.p, ocp.h, 1, nxt)
                x = nxt
                hs[p, j] = model.path(x)
        grad = (hs[1:nw + 1] - hs[nw + 1:]) / 2e-6  # (nw, M, nh)
        for i in range(nh):
            values = hs[0, :, i]
            margins = np.minimum(values - ocp.h_min[i], ocp.h_max[i] - values)
            chosen = [int(np.argmin(margins))] if G == 1 else range(M)
            for gi, j in enumerate(chosen):
                r = row_path + (k * G + gi) * nh + i
                A[r, cx:cx + nw] = grad[:, j, i]
                sigma = 1.0 if values[j] - ocp.h_min[i] <= ocp.h_max[i] - values[j] else -1.0
                A[r, col_s0 + k] = sigma / path_l1
    xN = ctrl.xs[-1]
    gradE = np.array([(ocp.terminal.level(model, xN + e) - ocp.terminal.level(model, xN - e)) / 2e-6
                      for e in 1e-6 * np.eye(nx)])
    norm = np.linalg.norm(gradE)
    A[row_term, N * nw:N * nw + nx] = gradE / norm
    A[row_term, col_s0 + N] = -1.0 / term_l1
    A[row_term + 1:, col_s0:] = np.eye(N + 1)
    return A


@pytest.mark.parametrize("path_rows", ["critical", "all"])
def test_sparsity_pattern_is_fixed_and_covers_every_nonzero_over_a_closed_loop(path_rows):
    """At every step of closed loops from the four Table 1 states and from phi = 280 deg (beyond
    the bound: recovery weights), A-realtime, the QP handed to OSQP keeps the pattern it was set up
    with, and an independent dense assembly (:func:`_independent_A`) of the step's linearisation
    has every nonzero inside that pattern and the values the assembly wrote (dynamics and
    identities to 1e-12, difference-based rows to 1e-6).  path_rows="all": the state-2 loop."""
    ocp = robot_problem("A", "realtime")
    ctrl = RTIController(ocp, terminal=None, path_rows=path_rows)
    lay = ctrl.layout
    indices, indptr = lay.A_indices.copy(), lay.A_indptr.copy()
    pattern = np.zeros((lay.m, lay.n), dtype=bool)
    for c in range(lay.n):
        pattern[indices[indptr[c]:indptr[c + 1]], c] = True
    fd_rows = np.zeros(lay.m, dtype=bool)
    fd_rows[lay.row_path:lay.row_slack] = True  # rows from differences
    states = robot_arm_cart.table1_states()
    runs = [(x0, 20) for x0 in states] + [(robot_arm_cart.to_deviation([280.0, 0.0, 0.635, 0.0]), 15)]
    if path_rows == "all":
        runs = [(states[1], 20)]
    steps, recovery_steps = 0, 0
    for x0, K in runs:
        ctrl.reset(x0)
        x = x0.copy()
        for _ in range(K):
            ctrl.prepare()
            path_l1, term_l1 = ctrl._weights
            recovery_steps += path_l1 < ocp.slack_l1
            _, _, A, _, _ = _unscaled(ctrl)
            ref = _independent_A(ctrl, path_l1, term_l1)
            outside = (ref != 0) & ~pattern
            assert not outside.any(), f"nonzeros outside the pattern at {np.argwhere(outside)[:3].tolist()}"
            np.testing.assert_allclose(A[~fd_rows], ref[~fd_rows], rtol=1e-12, atol=1e-14)
            np.testing.assert_allclose(A[fd_rows], ref[fd_rows], rtol=1e-6, atol=1e-8)
            u = ctrl.feedback(x)
            nxt = np.empty(4)
            ocp.model.kernels.rk4_simulate(x, u, ocp.model.p, ocp.h, ocp.M, nxt)
            x = nxt
            steps += 1
    assert steps == sum(K for _, K in runs)
    assert path_rows == "all" or recovery_steps >= 1
    np.testing.assert_array_equal(lay.A_indices, indices)
    np.testing.assert_array_equal(lay.A_indptr, indptr)


def test_per_step_python_allocation_does_not_grow():
    """tracemalloc over 1000 RTI steps: the memory held after the steps does not grow with the
    number of steps (records are a preallocated ring buffer; no per-step lists)."""
    ocp = robot_problem("A", "realtime")
    ctrl = RTIController(ocp, terminal=None, record_capacity=2000)
    x = robot_arm_cart.table1_states()[0]
    ctrl.reset(x)
    for _ in range(50):
        ctrl.step(x)
    tracemalloc.start()
    snap0 = tracemalloc.take_snapshot()
    for _ in range(1000):
        ctrl.step(x)
    snap1 = tracemalloc.take_snapshot()
    tracemalloc.stop()
    growth = sum(s.size_diff for s in snap1.compare_to(snap0, "filename"))
    assert growth < 20_000, f"{growth} bytes retained over 1000 steps"
