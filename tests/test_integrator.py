"""RK4 with forward sensitivities against finite differences of the RK4 map and solve_ivp."""
import importlib

import numpy as np
import pytest
from scipy.integrate import solve_ivp

import rti_qih
from rti_qih.integrator import IntervalLinearisation
from rti_qih.model import OutputKind
from rti_qih.models import robot_arm_cart
from rti_qih.validation import substeps
from tests.conftest import central_difference


def _rk4_map(model, dt, steps):
    return lambda x, u: rti_qih.integrate(model, x, u, dt, steps)[0]


@pytest.mark.parametrize("dt, steps", [(0.2, 10), (0.1, 20)])
def test_sensitivities_match_finite_differences_of_the_rk4_map(any_model, dt, steps):
    rng = np.random.default_rng(10)
    phi = _rk4_map(any_model, dt, steps)
    for _ in range(5):
        x = rng.uniform(-0.5, 0.5, any_model.nx)
        u = rng.uniform(any_model.u_min, any_model.u_max) * 0.5
        _, A, B = rti_qih.integrate(any_model, x, u, dt, steps)
        A_fd = central_difference(lambda z: phi(z, u), x, eps=1e-5)
        B_fd = central_difference(lambda z: phi(x, z), u, eps=1e-5)
        np.testing.assert_allclose(A, A_fd, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(B, B_fd, rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("kind", list(OutputKind))
def test_quadrature_gradient_and_substep_sensitivities_match_finite_differences(robot, kind):
    M, h = 10, 0.02
    W = np.diag([1.0, 0.5, 1.0, 0.5, 0.1, 0.1])
    lin = IntervalLinearisation(robot, 1, M, kind, W)
    rng = np.random.default_rng(11)
    x, u = rng.uniform(-0.5, 0.5, 4), rng.uniform(-5, 5, 2)

    def run(w):
        lin.evaluate(np.stack([w[:4], w[:4]]), np.ascontiguousarray(w[None, 4:]), h)
        return lin.q[0], lin.xsub[0].copy(), lin.hsub[0].copy()

    w0 = np.concatenate([x, u])
    run(w0)
    g, S, Jh = lin.g[0].copy(), lin.Ssub[0].copy(), lin.Jhsub[0].copy()
    np.testing.assert_allclose(g, central_difference(lambda w: np.array([run(w)[0]]), w0, eps=1e-5)[0],
                               rtol=1e-7, atol=1e-9)
    S_fd = central_difference(lambda w: run(w)[1], w0, eps=1e-5)
    np.testing.assert_allclose(S, S_fd, rtol=1e-7, atol=1e-9)
    Jh_fd = central_difference(lambda w: run(w)[2], w0, eps=1e-5)
    np.testing.assert_allclose(Jh, Jh_fd, rtol=1e-7, atol=1e-9)


def test_quadrature_is_the_rk4_integral_of_the_stage_cost(robot):
    """The quadrature state approximates the integral of F along the trajectory (solve_ivp reference)."""
    W = np.diag([1.0, 0.5, 1.0, 0.5, 0.1, 0.1])
    lin = IntervalLinearisation(robot, 1, 20, OutputKind.QUADRATIC, W)
    x, u = robot_arm_cart.table1_states()[2], np.array([-3.0, -2.0])
    lin.evaluate(np.stack([x, x]), u[None, :].copy(), 0.005)

    def aug(t, z):
        y = np.concatenate([z[:4], u])
        return np.concatenate([robot.f(z[:4], u), [y @ W @ y]])

    ref = solve_ivp(aug, (0, 0.1), np.concatenate([x, [0.0]]), rtol=1e-12, atol=1e-12, method="DOP853")
    assert abs(lin.q[0] - ref.y[4, -1]) < 1e-9 * max(1.0, ref.y[4, -1])


def test_rk4_matches_solve_ivp_with_fourth_order_convergence(robot):
    x0, u, dt = robot_arm_cart.table1_states()[2], np.array([5.0, -3.0]), 0.2
    ref = solve_ivp(lambda t, z: robot.f(z, u), (0, dt), x0, rtol=1e-11, atol=1e-12, method="DOP853").y[:, -1]
    errs = [np.linalg.norm(rti_qih.integrate(robot, x0, u, dt, m)[0] - ref) for m in (4, 8, 16)]
    ratios = [errs[0] / errs[1], errs[1] / errs[2]]
    assert all(13.0 < r < 19.0 for r in ratios), ratios
    assert errs[2] < 1e-7


@pytest.mark.parametrize("delta, h, ok", [(0.2, 0.02, True), (0.1, 0.005, True), (0.1, 0.03, False),
                                          (0.0, 0.01, False), (-0.1, 0.01, False), (0.1, 0.2, False)])
def test_substeps_requires_h_to_divide_delta(delta, h, ok):
    if ok:
        assert substeps(delta, h) * h == pytest.approx(delta)
    else:
        with pytest.raises(ValueError, match="delta|h"):
            substeps(delta, h)


@pytest.mark.parametrize("args, match", [((np.zeros(4), np.zeros(2), 0.0, 10), "dt"),
                                         ((np.zeros(4), np.zeros(2), 0.1, 0), "steps"),
                                         ((np.zeros(5), np.zeros(2), 0.1, 10), "x: expected shape"),
                                         ((np.zeros(4), [np.nan, 0.0], 0.1, 10), "u: expected finite")])
def test_integrate_rejects_bad_input(robot, args, match):
    with pytest.raises((ValueError, TypeError), match=match):
        rti_qih.integrate(robot, *args)


def _dense_linearisation(kern, p, xs, us, h, M, kind, W):
    """The all-intervals linearisation computed independently in NumPy from the model's dense
    Jacobians (f_jac, stage_output_jac, path_jac): RK4 with forward sensitivities D, the gradient
    sum_stages 2c dy' W y with the full output sensitivity dy = y_x D + y_u [0 I] at every stage,
    the rectangle-rule Gauss-Newton Hessian sum_j 2h dy_j' W dy_j, path rows at grid points 1..M."""
    nx, nu, nh = kern.NX, kern.NU, kern.NH
    nw = nx + nu
    E = np.hstack([np.zeros((nu, nx)), np.eye(nu)])

    def jac(fun, n_out, x, u=None):
        out, dx = np.empty((1, n_out)), np.empty((1, n_out, nx))
        if u is None:
            fun(x[None], p, out, dx)
            return out[0], dx[0], None
        du = np.empty((1, n_out, nu))
        fun(*((kind,) if fun is kern.stage_output_jac_batch else ()), x[None], u[None], p, out, dx, du)
        return out[0], dx[0], du[0]

    res = {"q": [], "g": [], "H": [], "A": [], "B": [], "defects": [], "h": [], "Jh": []}
    for k in range(us.shape[0]):
        x, S, u = xs[k].copy(), np.hstack([np.eye(nx), np.zeros((nx, nu))]), us[k]
        q, g, H, hs, Jh = 0.0, np.zeros(nw), np.zeros((nw, nw)), [], []
        for _ in range(M):
            ks, dks = [], []
            for st in range(4):
                cst = (0.0, 0.5 * h, 0.5 * h, h)[st]
                X = x + cst * ks[-1] if st else x
                D = S + cst * dks[-1] if st else S
                fv, fx, fu = jac(kern.f_jac_batch, nx, X, u)
                ks.append(fv)
                dks.append(fx @ D + fu @ E)
                y, yx, yu = jac(kern.stage_output_jac_batch, nw, X, u)
                dy = yx @ D + yu @ E
                c = (h / 6, h / 3, h / 3, h / 6)[st]
                q += c * y @ W @ y
                g += 2 * c * dy.T @ W @ y
                if st == 0:
                    H += 2 * h * dy.T @ W @ dy
            x = x + h / 6 * (ks[0] + 2 * ks[1] + 2 * ks[2] + ks[3])
            S = S + h / 6 * (dks[0] + 2 * dks[1] + 2 * dks[2] + dks[3])
            hv, hx, _ = jac(kern.path_jac_batch, nh, x) if nh else (np.zeros(0), np.zeros((0, nx)), None)
            hs.append(hv)
            Jh.append(hx @ S)
        for key, val in (("q", q), ("g", g), ("H", H), ("A", S[:, :nx]), ("B", S[:, nx:]),
                         ("defects", x - xs[k + 1]), ("h", np.array(hs)), ("Jh", np.array(Jh))):
            res[key].append(val)
    return {key: np.array(val) for key, val in res.items()}


@pytest.mark.parametrize("name, kind", [("robot_arm_cart", 0), ("robot_arm_cart", 1), ("cart_pendulum", 0),
                                        ("chen_allgower", 0)])
@pytest.mark.parametrize("w_diag", [True, False])
def test_linearisation_matches_the_dense_stagewise_formula(name, kind, w_diag):
    """Every QP value of the generated linearisation (stage kernels with vector-Jacobian products,
    output sensitivity at the grid points only) agrees to rounding (1e-12 relative) with the
    stagewise formula with full output sensitivities, for diagonal and full weights."""
    module = importlib.import_module(f"rti_qih.models.{name}")
    model = module.model()
    kern = model.kernels
    nx, nu, nw = model.nx, model.nu, model.nx + model.nu
    N, M, h = 3, 4, 0.025
    rng = np.random.default_rng(12)
    xs = rng.uniform(-0.5, 0.5, (N + 1, nx))
    us = rng.uniform(model.u_min, model.u_max, (N, nu)) * 0.5
    B = rng.normal(size=(nw, nw))
    W = np.diag(rng.uniform(0.1, 1.0, nw)) if w_diag else B @ B.T + np.eye(nw)
    lin = IntervalLinearisation(model, N, M, kind, W)
    assert lin.w_diag == w_diag
    total = lin.evaluate(xs, us, h)
    ref = _dense_linearisation(kern, model.p, xs, us, h, M, kind, W)
    got = {"q": lin.q, "g": lin.g, "H": lin.H, "A": np.array([lin.A(k) for k in range(N)]),
           "B": np.array([lin.B(k) for k in range(N)]), "defects": lin.defects, "h": lin.hsub, "Jh": lin.Jhsub}
    for key, val in got.items():
        assert val.shape == ref[key].shape, key
        if val.size:
            err = np.abs(val - ref[key]).max() / np.abs(ref[key]).max()
            assert err <= 1e-12, (key, err)
    assert abs(total - ref["q"].sum()) <= 1e-12 * abs(ref["q"].sum())
    np.testing.assert_array_equal(lin.H, np.transpose(lin.H, (0, 2, 1)))


@pytest.mark.parametrize("name, kind", [("robot_arm_cart", 1), ("cart_pendulum", 0), ("chen_allgower", 0)])
def test_real_time_form_writes_the_interval_ends_only_and_the_same_values(name, kind):
    """linearize_all_work (the compiled phases' form, scratch from the caller): the QP values agree
    with the dense stagewise formula and bit for bit with linearize_all's (the Python path's); of
    the grid states only the interval ends are written, the points between keep what was there."""
    model = importlib.import_module(f"rti_qih.models.{name}").model()
    kern = model.kernels
    nx, nu, nh, nw = model.nx, model.nu, model.nh, model.nx + model.nu
    N, M, h = 3, 4, 0.025
    rng = np.random.default_rng(5)
    xs = rng.uniform(-0.5, 0.5, (N + 1, nx))
    us = rng.uniform(model.u_min, model.u_max, (N, nu)) * 0.5
    W = np.diag(rng.uniform(0.1, 1.0, nw))
    full = IntervalLinearisation(model, N, M, kind, W)
    full.evaluate(xs, us, h)
    out = [np.full((N, M + 1, nx), np.nan), np.full((N, M + 1, nx, nw), np.nan), np.zeros(N), np.zeros((N, nw)),
           np.zeros((N, nw, nw)), np.zeros((N, M, nh)), np.zeros((N, M, nh, nw)), np.zeros((N, nx))]
    kern.linearize_all_work(xs, us, model.p, h, M, kind, W, True, *out, np.full(kern.WORK, np.nan))
    xsub, Ssub, q, g, H, hsub, Jhsub, defects = out
    assert np.isnan(xsub[:, :M]).all() and np.isnan(Ssub[:, :M]).all()
    np.testing.assert_array_equal(xsub[:, M], full.xsub[:, M])
    np.testing.assert_array_equal(Ssub[:, M], full.Ssub[:, M])
    for got, want in ((q, full.q), (g, full.g), (H, full.H), (hsub, full.hsub), (Jhsub, full.Jhsub),
                      (defects, full.defects)):
        np.testing.assert_array_equal(got, want)
    ref = _dense_linearisation(kern, model.p, xs, us, h, M, kind, W)
    for key, val in (("A", Ssub[:, M, :, :nx]), ("B", Ssub[:, M, :, nx:]), ("g", g), ("H", H), ("q", q),
                     ("defects", defects)):
        assert np.abs(val - ref[key]).max() <= 1e-12 * np.abs(ref[key]).max(), key
