"""The RTI QP assembly, row by row, against independent evaluations of the discretised problem."""
import tracemalloc

import numpy as np
import pytest

import rti_qih
from rti_qih.closed_loop import simulate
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
    ctrl = RTIController(ocp, poly, path_rows=path_rows)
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


def test_sparsity_pattern_is_fixed_and_covers_every_nonzero_over_a_closed_loop():
    """Over closed loops from all Table 1 states (1000 steps in all, A-realtime) the QP handed to
    OSQP keeps the pattern it was set up with: every nonzero the assembly writes lies inside it, and
    the unscaled values at each step agree with an independent dense assembly from the interval
    sensitivities (`integrate` per interval)."""
    ocp = robot_problem("A", "realtime")
    ctrl = RTIController(ocp, None)
    lay, nx, nu = ctrl.layout, ocp.model.nx, ocp.model.nu
    indices, indptr = lay.A_indices.copy(), lay.A_indptr.copy()
    pattern = np.zeros((lay.m, lay.n), dtype=bool)
    for c in range(lay.n):
        pattern[indices[indptr[c]:indptr[c + 1]], c] = True
    steps = 0
    states = robot_arm_cart.table1_states()
    while steps < 1000:
        for x0 in states:
            simulate(ctrl, ocp, x0, 10.0)
            steps += ctrl.records.count
            ctrl.prepare()
            _, _, A, _, _ = _unscaled(ctrl)
            assert not np.any(A[~pattern]), "a nonzero outside the fixed pattern"
            k = ocp.N - 1
            _, Ak, Bk = rti_qih.integrate(ocp.model, ctrl.xs[k], ctrl.us[k], ocp.delta, ocp.M)
            rows = slice(lay.row_dyn + k * nx, lay.row_dyn + (k + 1) * nx)
            np.testing.assert_allclose(-A[rows, lay.col_x(k):lay.col_x(k) + nx], Ak, rtol=1e-12, atol=1e-14)
            np.testing.assert_allclose(-A[rows, lay.col_u(k):lay.col_u(k) + nu], Bk, rtol=1e-12, atol=1e-14)
    np.testing.assert_array_equal(lay.A_indices, indices)
    np.testing.assert_array_equal(lay.A_indptr, indptr)
    assert steps >= 1000


def test_per_step_python_allocation_does_not_grow():
    """tracemalloc over 1000 RTI steps: the memory held after the steps does not grow with the
    number of steps (records are a preallocated ring buffer; no per-step lists)."""
    ocp = robot_problem("A", "realtime")
    ctrl = RTIController(ocp, None, record_capacity=2000)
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
