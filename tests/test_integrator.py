"""RK4 with forward sensitivities against finite differences of the RK4 map and solve_ivp."""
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
