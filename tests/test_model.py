"""The generated model kernels against independent references (paper (23), finite differences)."""
import math

import numpy as np
import pytest

from rti_qih.model import OutputKind
from rti_qih.models import robot_arm_cart
from tests.conftest import central_difference, random_points


def test_f_matches_equation_23_in_physical_coordinates(robot):
    """Solve (23) for phi'' and r'' directly in physical coordinates, at 1000 random points."""
    rng = np.random.default_rng(0)
    m, rho, J, r_s = (robot.params[k] for k in ("m", "rho", "J", "r_s"))
    phi = rng.uniform(0.0, 1.5 * math.pi, 1000)
    dphi, r, dr = rng.uniform(-2, 2, 1000), rng.uniform(0.2, 1.2, 1000), rng.uniform(-2, 2, 1000)
    T1, T2 = rng.uniform(-20, 20, 1000), rng.uniform(-10, 10, 1000)
    phidd = (T1 - 2 * m * r * dphi * dr) / (J + m * r**2)
    rdd = (T2 + rho * m * r * dphi**2) / (rho * m)
    expected = np.stack([dphi, phidd, dr, rdd], axis=1)
    x = np.stack([phi - math.radians(135.0), dphi, r - r_s, dr], axis=1)
    got = robot.f(x, np.stack([T1, T2], axis=1))
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-13)


def test_dynamics_jacobians_match_finite_differences(any_model):
    rng = np.random.default_rng(1)
    X, U = random_points(rng, any_model, 20)
    A, B = any_model.jacobians(X, U)
    for x, u, a, b in zip(X, U, A, B):
        np.testing.assert_allclose(a, central_difference(lambda z: any_model.f(z, u), x), rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(b, central_difference(lambda z: any_model.f(x, z), u), rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("kind", list(OutputKind))
def test_output_jacobians_match_finite_differences(any_model, kind):
    if kind == OutputKind.FEEDBACK_LINEARISED and not any_model.has_feedback_linearisation:
        with pytest.raises(ValueError, match="kind"):
            any_model.stage_output(np.zeros(any_model.nx), np.zeros(any_model.nu), kind)
        return
    rng = np.random.default_rng(2)
    X, U = random_points(rng, any_model, 20)
    Y, DX, DU = any_model.stage_output(X, U, kind)
    YT, DT = any_model.terminal_output(X, kind)
    for i in range(len(X)):
        x, u = X[i], U[i]
        np.testing.assert_allclose(
            DX[i], central_difference(lambda z: any_model.stage_output(z, u, kind)[0], x), rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(
            DU[i], central_difference(lambda z: any_model.stage_output(x, z, kind)[0], u), rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(
            DT[i], central_difference(lambda z: any_model.terminal_output(z, kind)[0], x), rtol=1e-6, atol=1e-7)


def test_path_jacobian_matches_finite_differences(any_model):
    rng = np.random.default_rng(3)
    X, _ = random_points(rng, any_model, 10)
    for x, jac in zip(X, any_model.path_jacobian(X)):
        np.testing.assert_allclose(jac, central_difference(any_model.path, x), rtol=1e-6, atol=1e-8)


def test_feedback_linearisation_27_makes_the_robot_linear(robot):
    """With u = u(x, v) of (27), f(x, u) equals A x + B v of (26) (Phi = identity), and v(x, u(x, v)) = v."""
    rng = np.random.default_rng(4)
    X = rng.uniform(-1, 1, (200, 4))
    V = rng.uniform(-5, 5, (200, 2))
    A, B = robot.linear_z_system()
    inertia_s = robot.params["J"] + robot.params["m"] * robot.params["r_s"] ** 2
    np.testing.assert_allclose(B, [[0, 0], [1 / inertia_s, 0], [0, 0], [0, 1 / robot.params["rho"] / robot.params["m"]]])
    U, out = np.empty((200, 2)), np.empty(2)
    for i, (x, v) in enumerate(zip(X, V)):
        robot.kernels.fl_control(x, v, robot.p, out)
        U[i] = out
    np.testing.assert_allclose(robot.f(X, U), X @ A.T + V @ B.T, rtol=1e-12, atol=1e-12)
    Y, _, _ = robot.stage_output(X, U, OutputKind.FEEDBACK_LINEARISED)
    np.testing.assert_allclose(Y[:, 4:], V, rtol=1e-12, atol=1e-12)


def test_fl_control_jacobian_matches_finite_differences(robot):
    rng = np.random.default_rng(5)
    out, dx, dv = np.empty(2), np.empty((2, 4)), np.empty((2, 2))

    def fl(x, v):
        o = np.empty(2)
        robot.kernels.fl_control(x, v, robot.p, o)
        return o

    for _ in range(10):
        x, v = rng.uniform(-1, 1, 4), rng.uniform(-5, 5, 2)
        robot.kernels.fl_control_jac(x, v, robot.p, out, dx, dv)
        np.testing.assert_allclose(dx, central_difference(lambda z: fl(z, v), x), rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(dv, central_difference(lambda z: fl(x, z), v), rtol=1e-6, atol=1e-8)


def test_coordinate_conversion_round_trip():
    x = robot_arm_cart.table1_states()
    np.testing.assert_allclose(x[0], [-3 * math.pi / 4, 0.0, 0.3 - 0.635, 0.0])
    np.testing.assert_allclose(robot_arm_cart.to_physical(x), np.array(robot_arm_cart.TABLE1_STATES), atol=1e-12)


def test_parameters_are_overridable_and_change_the_dynamics():
    heavy = robot_arm_cart.model(m=2.0)
    assert heavy.params["m"] == 2.0
    x, u = np.array([0.1, 0.5, 0.2, -0.3]), np.array([1.0, 2.0])
    assert not np.allclose(heavy.f(x, u), robot_arm_cart.model().f(x, u))


@pytest.mark.parametrize("params, match", [({"mass": 1.0}, "unknown parameter"), ({"m": 0.0}, "m: expected a positive"),
                                           ({"J": -1.0}, "J: expected a positive"), ({"m": float("nan")}, "m: expected a finite"),
                                           ({"rho": "heavy"}, "rho: expected a real")])
def test_bad_parameters_are_rejected(params, match):
    with pytest.raises((ValueError, TypeError), match=match):
        robot_arm_cart.model(**params)


@pytest.mark.parametrize("x, u, match", [(np.zeros(3), np.zeros(2), "x: expected shape"),
                                         (np.zeros(4), np.zeros(3), "u: expected shape"),
                                         ([0, np.nan, 0, 0], np.zeros(2), "x: expected finite"),
                                         (np.zeros(4), [np.inf, 0], "u: expected finite"),
                                         ("abc", np.zeros(2), "x: expected a numeric")])
def test_bad_states_and_inputs_are_rejected(robot, x, u, match):
    with pytest.raises((ValueError, TypeError), match=match):
        robot.f(x, u)
