"""Terminal ingredients (Section 4, Steps 1-4; reference [6]): P, K, the level alpha, its certificate,
condition (4), the bounds overrides, bad input, and the `terminal` report."""
import dataclasses
import types

import numpy as np
import pytest
from scipy.optimize import brentq, minimize

from rti_qih import terminal as T
from rti_qih.cli_terminal import KAPPA_B, format_terminal_report, terminal_report
from rti_qih.model import Model
from rti_qih.models import robot_arm_cart as rac
from rti_qih.models import robot_arm_cart_kernels

# docs/design.md §1: (28a) with the (1,2) misprint corrected (3.1613 -> 2.1613), and (29a) as printed.
P_A_PAPER = np.array([[2.1960, 2.1613, 0, 0], [2.1613, 4.7463, 0, 0],
                      [0, 0, 1.0642, 0.3162], [0, 0, 0.3162, 0.3365]])
P_B_PAPER = np.array([[44.9619, 48.8059, 0, 0], [48.8059, 96.0076, 0, 0],
                      [0, 0, 2.0011, 0.6200], [0, 0, 0.6200, 0.4978]])



def closed_form_level(bound, k, P):
    """The largest level of {x'Px <= alpha} on which the linear condition |k'x| <= bound holds:
    bound^2 / (k' P^-1 k) (the maximum of k'x over the ellipsoid is sqrt(alpha k'P^-1 k))."""
    return bound ** 2 / float(k @ np.linalg.solve(P, k))


def ray_level(g, P, n_dirs=2000, n_s=400, seed=0):
    """(alpha, x*) for a condition g(x) <= 0 (g batch (n, nx) -> (n,)) on ellipsoids x'Px <= alpha.

    A different algorithm from the library's (dense sampling, then SLSQP on min E s.t. the
    condition reaches its bound): along each ray x = s d (d'Pd = 1) the first crossing of g = 0
    by a scan of s in (0, 4] and Brent's root finder, so the ray's level is s^2; the smallest
    level over the rays by Nelder-Mead on the direction from the best of n_dirs random rays."""
    s = np.linspace(0.0, 4.0, n_s + 1)[1:]

    def unit(v):
        return v / np.sqrt(v @ P @ v)

    def level(v):
        d = unit(v)
        hit = np.flatnonzero(g(s[:, None] * d) > 0)
        if hit.size == 0:
            return np.inf
        i = hit[0]
        root = brentq(lambda t: g((t * d)[None])[0], s[i - 1] if i else 0.0, s[i], xtol=1e-15, rtol=1e-15)
        return root * root

    V = np.random.default_rng(seed).standard_normal((n_dirs, P.shape[0]))
    D = V / np.sqrt(np.einsum("ni,ij,nj->n", V, P, V))[:, None]
    crossed = g((s[None, :, None] * D[:, None, :]).reshape(-1, P.shape[0])).reshape(n_dirs, n_s) > 0
    coarse = np.where(crossed.any(axis=1), s[np.argmax(crossed, axis=1)], np.inf)
    res = minimize(level, V[np.argmin(coarse)], method="Nelder-Mead",
                   options={"xatol": 1e-9, "fatol": 1e-13, "maxiter": 1500})
    return float(res.fun), np.sqrt(res.fun) * unit(res.x)


def decrease_margin(model, design):
    """g(x) = x'P phi(x) - kappa x'Px, phi(x) = f(x, Kx) - (A + BK) x: the decrease condition of
    controller B (reference [6]) written out from f and its Jacobians at the origin."""
    A, B = model.jacobians(np.zeros(model.nx), np.zeros(model.nu))
    AK = A + B @ design.K

    def g(X):
        phi = model.f(X, X @ design.K.T) - X @ AK.T
        return np.einsum("ni,ij,nj->n", X, design.P, phi - design.kappa * X)
    return g


@pytest.fixture(scope="module")
def dA(robot):
    return T.design_A(robot, rac.Q, rac.R)


@pytest.fixture(scope="module")
def dB(robot):
    return T.design_B(robot, rac.Q, rac.R, KAPPA_B)


@pytest.fixture(scope="module")
def alpha_A(dA):
    """alpha_A from the closed form of the binding |u2| <= 10 (docstring of the next test)."""
    return closed_form_level(10.0, dA.K[1], dA.P)


@pytest.fixture(scope="module")
def alpha_B(robot, dB):
    """(alpha_B, x*) of the decrease condition by :func:`ray_level` (independent of the library)."""
    return ray_level(decrease_margin(robot, dB), dB.P)


def in_region(model, design, n, seed, alpha=None):
    """n points uniform in {E <= alpha} (E quadratic for both robot designs)."""
    alpha = design.alpha if alpha is None else alpha
    rng = np.random.default_rng(seed)
    w = rng.standard_normal((n, model.nx))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    w *= rng.uniform(0, 1, (n, 1)) ** (1 / model.nx)
    return np.sqrt(alpha) * np.linalg.solve(np.linalg.cholesky(design.P).T, w.T).T


# -- P and K ----------------------------------------------------------------------------
def test_P_A_is_the_riccati_solution_and_matches_28a_corrected(robot, dA):
    A, B = robot.linear_z_system()
    K, X = T.lqr_gain(A, B, rac.Q, rac.R)
    np.testing.assert_allclose(dA.P, X, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(dA.K, K, rtol=1e-12, atol=1e-12)
    # 4 decimals: the print truncates some entries (2.19605 -> 2.1960, 4.74638 -> 4.7463), rounds others
    np.testing.assert_allclose(dA.P, P_A_PAPER, rtol=0, atol=1e-4)
    assert abs(dA.P[0, 1] - 3.1613) > 0.9  # the printed 3.1613 is a misprint
    assert dA.P[0, 1] == pytest.approx(np.sqrt(0.1) * 6.8347, abs=5e-5)


def test_P_B_matches_29a(dB):
    nz = P_B_PAPER != 0
    np.testing.assert_allclose(dB.P[nz], P_B_PAPER[nz], rtol=2e-4)
    assert np.max(np.abs(dB.P[~nz])) < 1e-12


def test_P_B_solves_the_shifted_lyapunov_equation(robot, dB):
    A, B = robot.jacobians(np.zeros(4), np.zeros(2))
    S = A + B @ dB.K + dB.kappa * np.eye(4)
    lhs = S.T @ dB.P + dB.P @ S
    np.testing.assert_allclose(lhs, -(dB.Q + dB.K.T @ dB.R @ dB.K), atol=1e-10)


# -- the levels -------------------------------------------------------------------------
def test_alpha_A_just_below_3_with_u2_binding(robot, dA, alpha_A):
    """alpha_A = 2.97159364689 (paper: 3.0), binding |u2| <= 10 on both sides equally.

    References, independent of the library's search: the linear conditions h1 = x1 in +-135 deg by
    the closed form bound^2 / (e1' P^-1 e1); u2 by the closed form 10^2 / (k2' P^-1 k2) of u2 = k2 x
    (the argmin has x1 = x2 = 0, where the nonlinear term -rho m x2^2 r of (27b) vanishes; that term
    only grows the level away from x2 = 0), and each input condition of the nonlinear law (19) by
    :func:`ray_level` (a different algorithm).  Next conditions: |u1| <= 20 at 5.1363, |x1| <= 135
    deg at 6.7279.  The dense sampling the library reports is an upper bound within 5 %.
    """
    h1 = closed_form_level(np.radians(135), np.eye(4)[0], dA.P)
    law = [lambda X, i=i, sg=sg, b=b: sg * dA.law(robot, X)[:, i] - b
           for i, sg, b in ((0, 1, 20.0), (0, -1, 20.0), (1, 1, 10.0), (1, -1, 10.0))]
    rays = [ray_level(g, dA.P)[0] for g in law]
    ref = {"u1 <= 20": rays[0], "u1 >= -20": rays[1], "u2 <= 10": rays[2], "u2 >= -10": rays[3],
           "h1 <= 2.35619": h1, "h1 >= -2.35619": h1}
    by = dA.extra["alpha_by_condition"]
    assert set(by) == set(ref)
    for name, value in ref.items():
        assert by[name] == pytest.approx(value, rel=1e-9), name
        assert value <= dA.extra["alpha_sampled"][name] <= 1.05 * value, name
    assert rays[2] == pytest.approx(alpha_A, rel=1e-9) and rays[3] == pytest.approx(alpha_A, rel=1e-9)
    assert dA.alpha == pytest.approx(alpha_A, rel=1e-9)
    assert 2.9 < dA.alpha < 3.0
    assert dA.binding_constraint == "|u2| <= 10"
    x = dA.argmin
    assert dA.level(robot, x) == pytest.approx(dA.alpha, rel=1e-9)
    assert abs(dA.law(robot, x)[1]) == pytest.approx(10.0, abs=1e-7)
    assert np.abs(x[:2]).max() < 1e-6  # where the closed form is exact


def test_alpha_B_close_to_2_1_with_decrease_binding(robot, dB, alpha_B):
    """alpha_B = 2.1901220279 (paper: 2.1), binding the decrease condition x'P phi(x) <= kappa x'P x
    at x* = +-(0.08844, -0.15611, 0.70908, -1.56033) up to the sign of (x1, x2); alpha_1 = 4.2352273849,
    the closed form of |u2| <= 10 for u = K x (|u1| <= 20 and |x1| <= 135 deg are far beyond).
    Reference: :func:`ray_level` on the decrease condition written out from f (:func:`decrease_margin`).
    """
    level, x_ref = alpha_B
    assert dB.alpha == pytest.approx(level, rel=1e-9)
    assert abs(dB.alpha - 2.1) / 2.1 < 0.05
    assert dB.binding_constraint == T.DECREASE
    linear = [closed_form_level(b, k, dB.P) for b, k in ((20.0, dB.K[0]), (10.0, dB.K[1]),
                                                         (np.radians(135), np.eye(4)[0]))]
    assert dB.extra["alpha_1"] == pytest.approx(min(linear), rel=1e-9)
    assert min(linear) == pytest.approx(linear[1], rel=0) and dB.alpha < min(linear)
    x = dB.argmin
    assert dB.level(robot, x) == pytest.approx(dB.alpha, rel=1e-9)
    flips = [s * x_ref for s in (np.ones(4), -np.ones(4), np.array([-1, -1, 1, 1.0]), np.array([1, 1, -1, -1.0]))]
    assert min(np.abs(x - f).max() for f in flips) < 1e-5
    assert decrease_margin(robot, dB)(x[None])[0] == pytest.approx(0.0, abs=1e-9)


def test_levels_are_deterministic(robot, dA):
    again = T.design_A(robot, rac.Q, rac.R)
    assert again.alpha == dA.alpha
    np.testing.assert_array_equal(again.argmin, dA.argmin)


def test_given_alpha_is_kept(robot):
    d = T.design_A(robot, rac.Q, rac.R, 1.5)
    assert d.alpha == 1.5 and d.binding_constraint is None and d.argmin is None
    d = T.design_B(robot, rac.Q, rac.R, KAPPA_B, 2.0)
    assert d.alpha == 2.0 and d.kappa == KAPPA_B


# -- certification ----------------------------------------------------------------------
@pytest.mark.parametrize("which, violated", [("A", "u2"), ("B", T.DECREASE)])
def test_levels_certified_by_sampling(robot, dA, dB, which, violated):
    d = dA if which == "A" else dB
    cert = T.certify_level(robot, d, samples=200_000)
    assert cert["satisfied"], cert["margins"]
    assert cert["alpha"] == d.alpha and cert["samples"] == 200_000
    assert set(cert["margins"]) == {"u1 <= 20", "u1 >= -20", "u2 <= 10", "u2 >= -10",
                                    "h1 <= 2.35619", "h1 >= -2.35619", T.DECREASE}
    above = T.certify_level(robot, d, alpha=1.01 * d.alpha, samples=200_000)
    assert not above["satisfied"]
    assert above["worst_condition"].startswith(violated)
    x = above["worst_points"][above["worst_condition"]]
    assert d.level(robot, x) <= 1.01 * d.alpha * (1 + 1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("which", ["A", "B"])
def test_levels_certified_by_a_million_samples(robot, dA, dB, which):
    """10^6 samples (half on the boundary), seed 1 (the CI form: test_levels_certified_by_sampling
    with 2e5 samples and the closed forms of test_alpha_A_... / test_alpha_B_...): the worst margins at alpha are 0.00088 N for
    u2 >= -10 (A; (4) at -1.7e-15, round-off) and 2.6e-4 for the decrease condition (B); at
    1.01 alpha they are -0.049 N (A, u2 >= -10) and -0.0058 (B, decrease)."""
    d = dA if which == "A" else dB
    assert T.certify_level(robot, d, samples=10 ** 6, seed=1)["satisfied"]
    assert not T.certify_level(robot, d, alpha=1.01 * d.alpha, samples=10 ** 6, seed=1)["satisfied"]


def test_certify_uses_the_design_bounds(robot):
    d = T.design_A(robot, rac.Q, rac.R, 2.0)
    assert T.certify_level(robot, d, samples=20_000)["satisfied"]
    tight = T.certify_level(robot, d, samples=20_000, u_min=[-20, -5], u_max=[20, 5])
    assert not tight["satisfied"] and tight["worst_condition"].startswith("u2")


# -- condition (4) ----------------------------------------------------------------------
def test_condition_4_holds_with_equality_for_A(robot, dA):
    x = in_region(robot, dA, 20_000, seed=3)
    res = T.decrease_residual(robot, dA, x)
    E = dA.level(robot, x)
    assert np.max(np.abs(res) / np.maximum(E, 1e-3)) < 1e-12
    wrong = dataclasses.replace(dA, P=1.1 * dA.P)
    assert np.max(np.abs(T.decrease_residual(robot, wrong, x))) > 1e-2


def test_condition_4_for_B_nonpositive_on_omega_B_and_violated_beyond(robot, dB):
    x = in_region(robot, dB, 50_000, seed=4)
    assert np.max(T.decrease_residual(robot, dB, x)) <= 0.0
    beyond = 1.05 * dB.argmin
    assert T.decrease_residual(robot, dB, beyond) > 0


def test_decrease_residual_is_the_derivative_along_the_flow(robot, dA, dB):
    rng = np.random.default_rng(5)
    for d in (dA, dB):
        for x in rng.uniform(-0.5, 0.5, (5, 4)):
            u = d.law(robot, x)
            xdot = robot.f(x, u)
            eps = 1e-6
            dE = (d.level(robot, x + eps * xdot) - d.level(robot, x - eps * xdot)) / (2 * eps)
            y, _, _ = robot.stage_output(x, u, d.kind)
            assert T.decrease_residual(robot, d, x) == pytest.approx(dE + y @ d.W @ y, abs=1e-7)


# -- bounds overrides and other models ---------------------------------------------------
def test_bounds_overrides(robot, alpha_B):
    d = T.design_A(robot, rac.Q, rac.R, u_min=[-20, -5], u_max=[20, 5])
    assert d.alpha == pytest.approx(closed_form_level(5.0, d.K[1], d.P), rel=1e-9)
    assert d.binding_constraint == "|u2| <= 5"
    d = T.design_A(robot, rac.Q, rac.R, h_max=[0.5])
    assert d.binding_constraint == "h1 <= 0.5"
    assert d.alpha == pytest.approx(0.25 / np.linalg.inv(d.P)[0, 0], rel=1e-9)
    d = T.design_B(robot, rac.Q, rac.R, KAPPA_B, u_min=[-np.inf, -np.inf], u_max=[np.inf, np.inf])
    assert d.alpha == pytest.approx(alpha_B[0], rel=1e-9)  # the decrease condition alone binds
    assert "alpha_1" in d.extra


def test_bounds_must_contain_the_origin(robot):
    with pytest.raises(ValueError, match="origin strictly inside"):
        T.design_A(robot, rac.Q, rac.R, h_min=[0.1], h_max=[1.0])
    with pytest.raises(ValueError, match="u_max"):
        T.design_A(robot, rac.Q, rac.R, u_max=[20.0])
    with pytest.raises(ValueError, match="u_min < u_max"):
        T.design_B(robot, rac.Q, rac.R, KAPPA_B, u_min=[30.0, -10.0])


def test_design_B_on_another_model(pendulum):
    Q, R = np.eye(4), np.eye(1)
    A, B = pendulum.jacobians(np.zeros(4), np.zeros(1))
    K, _ = T.lqr_gain(A, B, Q, R)
    kappa = -0.5 * np.max(np.linalg.eigvals(A + B @ K).real)
    d = T.design_B(pendulum, Q, R, kappa)
    assert 0 < d.alpha < np.inf and d.binding_constraint is not None
    assert T.certify_level(pendulum, d, samples=50_000)["satisfied"]
    assert not T.certify_level(pendulum, d, alpha=1.01 * d.alpha, samples=50_000)["satisfied"]
    with pytest.raises(ValueError, match="feedback-linearising"):
        T.design_A(pendulum, Q, R)


def test_kappa_bound_is_where_the_shifted_lyapunov_equation_loses_its_positive_solution(pendulum):
    """kappa_bound against its meaning: (A_K + kappa I)' P + P (A_K + kappa I) = -(Q + K'RK) has a
    positive definite solution exactly while A_K + kappa I is stable (Lyapunov's theorem)."""
    import scipy.linalg as sla

    Q, R = np.eye(4), np.eye(1)
    A, B = pendulum.jacobians(np.zeros(4), np.zeros(1))
    K, _ = T.lqr_gain(A, B, Q, R)
    AK = A + B @ K

    def positive_solution(kappa):
        P = sla.solve_continuous_lyapunov((AK + kappa * np.eye(4)).T, -(Q + K.T @ R @ K))
        return bool(np.all(np.linalg.eigvalsh(0.5 * (P + P.T)) > 0))

    bound = T.kappa_bound(pendulum, Q, R)
    assert positive_solution(0.99 * bound) and not positive_solution(1.01 * bound)
    with pytest.raises(ValueError, match="kappa: expected kappa < "):
        T.design_B(pendulum, Q, R, 1.01 * bound)


# -- bad input --------------------------------------------------------------------------
def test_bad_weights(robot):
    Qn = rac.Q.copy()
    Qn[0, 1] = 0.3
    with pytest.raises(ValueError, match="Q: expected a symmetric"):
        T.design_A(robot, Qn, rac.R)
    with pytest.raises(ValueError, match="R: expected a positive definite"):
        T.design_B(robot, rac.Q, np.diag([0.1, 0.0]), KAPPA_B)
    with pytest.raises(ValueError, match="Q: expected a positive definite"):
        T.design_A(robot, -rac.Q, rac.R)


def test_not_stabilisable():
    A = np.eye(2)
    B = np.array([[1.0], [0.0]])  # the second unstable mode is uncontrollable
    with pytest.raises(ValueError, match=r"\(A, B\).*stabilisable"):
        T.lqr_gain(A, B, np.eye(2), np.eye(1))


def test_bad_kappa_and_gain(robot):
    with pytest.raises(ValueError, match="kappa: expected kappa <"):
        T.design_B(robot, rac.Q, rac.R, 0.6)
    with pytest.raises(ValueError, match="kappa"):
        T.design_B(robot, rac.Q, rac.R, -0.1)
    with pytest.raises(ValueError, match="K: expected a stabilising gain"):
        T.design_A(robot, rac.Q, rac.R, K=np.zeros((2, 4)))


def test_bad_alpha(robot, dA):
    for bad in (0.0, -1.0, np.inf):
        with pytest.raises(ValueError, match="alpha"):
            T.design_A(robot, rac.Q, rac.R, bad)
        with pytest.raises(ValueError, match="alpha"):
            T.design_B(robot, rac.Q, rac.R, KAPPA_B, bad)
        with pytest.raises(ValueError, match="alpha"):
            T.certify_level(robot, dA, alpha=bad, samples=10)


def test_origin_not_an_equilibrium():
    fake = types.ModuleType("fake_kernels")
    fake.__dict__.update(vars(robot_arm_cart_kernels))

    def f_batch(X, U, p, out):
        robot_arm_cart_kernels.f_batch(X, U, p, out)
        out[:, 3] += 0.1

    fake.f_batch = f_batch
    with pytest.raises(ValueError, match="not an equilibrium"):
        Model(fake)


# -- the `terminal` report --------------------------------------------------------------
@pytest.mark.parametrize("controller", ["A", "B"])
def test_terminal_report(controller, alpha_A, alpha_B):
    d = terminal_report(controller, 12)
    assert set(d) == {"controller", "P", "K", "alpha", "kappa", "polytope", "binding_constraint", "alpha_seconds"}
    assert set(d["polytope"]) == {"facets", "volume_ratio", "level", "carried", "cells"}
    poly = d["polytope"]  # the fine polytope, 12 facets carried per QP
    assert d["controller"] == controller and poly["carried"] == 12 and poly["facets"] == 8 * poly["cells"] ** 3
    assert 0.9999 <= poly["level"] < 1 and poly["volume_ratio"] == pytest.approx(poly["level"] ** 2, rel=1e-12)
    assert d["alpha"] == pytest.approx(alpha_A if controller == "A" else alpha_B[0], rel=1e-9)
    assert d["kappa"] == (None if controller == "A" else KAPPA_B)
    assert np.array(d["P"]).shape == (4, 4) and np.array(d["K"]).shape == (2, 4)
    text = format_terminal_report(d)
    assert f"controller {controller}" in text and f"{d['alpha']:.6f}" in text and "12 carried per QP" in text


def test_terminal_report_rejects_unknown_controller():
    with pytest.raises(ValueError, match="controller"):
        terminal_report("C", None)
