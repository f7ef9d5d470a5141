"""Shortest feasible horizon of Problem 1 at t = 0 (rti_qih.horizon), paper configuration."""
import numpy as np
import pytest
from scipy.optimize import minimize

from reference_values import TABLE1_MIN_HORIZON_S
from rti_qih.horizon import feasible_at, minimal_horizon
from rti_qih.models import robot_arm_cart
from rti_qih.nlp import ShootingProblem
from rti_qih.ocp import make_ocp
from rti_qih.terminal import design_A, design_B

STATES = robot_arm_cart.table1_states()
DELTA, H = 0.1, 0.005


@pytest.fixture(scope="module")
def designs(robot):
    return {"A": design_A(robot, robot_arm_cart.Q, robot_arm_cart.R),
            "B": design_B(robot, robot_arm_cart.Q, robot_arm_cart.R, 0.48)}


def test_minimal_horizon_of_one_state(robot, designs):
    """A from (270 deg, 0, 1 m, 0): infeasible at 0.8 s (Omega out of reach), feasible at 0.9 s
    (TABLE1_MIN_HORIZON_S, certified by :func:`test_table1_minimal_horizons_by_bisection`)."""
    T = TABLE1_MIN_HORIZON_S["A"][1]
    assert minimal_horizon(robot, designs["A"], STATES[1], DELTA, H, min_N=8) == (round(T / DELTA), T)
    short = feasible_at(robot, designs["A"], STATES[1], DELTA, H, 8)
    assert short.status == "infeasible" and short.violated_constraint.startswith("terminal")
    assert feasible_at(robot, designs["A"], STATES[1], DELTA, H, 9, previous=short).feasible


def _rk4_rollout(model, x0, us, h, M):
    """Grid states (N M + 1, nx) under the piecewise-constant inputs us (N, nu): classical RK4 on
    model.f written out here (not the generated kernels)."""
    xs = [np.asarray(x0, float)]
    for u in us:
        for _ in range(M):
            x = xs[-1]
            k1 = model.f(x, u)
            k2 = model.f(x + 0.5 * h * k1, u)
            k3 = model.f(x + 0.5 * h * k2, u)
            k4 = model.f(x + h * k3, u)
            xs.append(x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4))
    return np.array(xs)


def _least_terminal_level(ocp, x0, starts):
    """min E(x_N) over the inputs in U subject to the path constraints at every grid point
    (SLSQP on the single-shooting problem, from each start; the smallest local minimum).  Above
    alpha: Omega cannot be reached within the horizon (a different formulation from phase 1's
    least violation)."""
    prob = ShootingProblem(ocp, x0)
    s = np.tile(np.maximum(np.abs(ocp.u_min), np.abs(ocp.u_max)), ocp.N)
    box = list(zip(np.tile(ocp.u_min, ocp.N) / s, np.tile(ocp.u_max, ocp.N) / s))
    npath = prob.n_path

    def ev(z):
        prob.evaluate(z * s)

    best = np.inf
    for u0 in starts:
        res = minimize(lambda z: (ev(z), prob.E)[1], np.asarray(u0).reshape(-1) / s,
                       jac=lambda z: (ev(z), -prob.jac[-1] * s)[1], method="SLSQP", bounds=box,
                       constraints=[{"type": "ineq", "fun": lambda z: (ev(z), prob.cons[:npath].copy())[1],
                                     "jac": lambda z: (ev(z), prob.jac[:npath] * s)[1]}],
                       options={"ftol": 1e-9, "maxiter": 300})
        ev(res.x)
        if prob.cons[:npath].min() >= -1e-8:
            best = min(best, prob.E)
    return best


@pytest.mark.parametrize("index", range(4))
@pytest.mark.parametrize("controller", ["A", "B"])
def test_table1_minimal_horizons_by_bisection(robot, designs, controller, index):
    """TABLE1_MIN_HORIZON_S around its value (the CI form of the slow study below, which searches
    every N with phase 1 from several starts): at T_p phase 1 finds a plan, certified on its own
    RK4 rollout of model.f (inputs in U, |x1| <= 135 deg at every grid point to 1e-6 rad,
    E(x_N) <= alpha (1 + 1e-6)); at T_p - delta the least terminal level reachable under U and X
    (:func:`_least_terminal_level` from that plan's first N - 1 inputs) exceeds alpha by more
    than 1 % (measured 1.05 .. 2.09 alpha): Omega is out of reach, for this local solver."""
    T = TABLE1_MIN_HORIZON_S[controller][index]
    d, x0 = designs[controller], STATES[index]
    N, M = round(T / DELTA), round(DELTA / H)
    res = feasible_at(robot, d, x0, DELTA, H, N)
    assert res.feasible
    u = np.asarray(res.u)
    assert np.all(u >= robot.u_min) and np.all(u <= robot.u_max)
    xs = _rk4_rollout(robot, x0, u, H, M)
    assert np.abs(xs[1:, 0]).max() <= robot_arm_cart.X1_MAX + 1e-6
    assert d.level(robot, xs[-1]) <= d.alpha * (1 + 1e-6)
    least = _least_terminal_level(make_ocp(robot, d, DELTA, H, N - 1), x0, [u[:N - 1]])
    print(f"\n[horizon] {controller} state {index}: T_p {T} s feasible; least E at {T - DELTA:.1f} s "
          f"= {least / d.alpha:.4f} alpha")
    assert least > 1.01 * d.alpha


def test_no_feasible_horizon_up_to_max_N(robot, designs):
    assert minimal_horizon(robot, designs["A"], STATES[0], DELTA, H, max_N=2) == (None, None)


@pytest.mark.parametrize("kwargs, error", [({"max_N": 3, "min_N": 5}, ValueError), ({"min_N": 0}, ValueError),
                                           ({"max_N": 2.5}, TypeError), ({"x0": np.zeros(3)}, ValueError)])
def test_bad_arguments(robot, designs, kwargs, error):
    x0 = kwargs.pop("x0", STATES[0])
    with pytest.raises(error):
        minimal_horizon(robot, designs["A"], x0, DELTA, H, **kwargs)


@pytest.mark.slow
def test_minimal_horizon_table(robot, designs):
    """The Table 1 study (15-45 s on a shared 2-core machine).  Measured with alpha_A = 2.9716, alpha_B = 2.1901:
    A: 0.9, 0.9, 1.0, 1.0 s -- the paper's T_p = 1 s is the largest, i.e. exactly the shortest
    horizon feasible for every state; B: 1.6, 1.6, 1.8, 1.8 s -- the paper's 2 s is feasible for
    every state but 0.2 s longer than needed on the delta grid (the same 1.8 s with the printed
    alpha_B = 2.1: the paper seems to have searched a coarser grid of horizons)."""
    table = {c: [minimal_horizon(robot, designs[c], x0, DELTA, H)[1] for x0 in STATES] for c in "AB"}
    assert table == {c: list(v) for c, v in TABLE1_MIN_HORIZON_S.items()}
    assert max(table["A"]) == 1.0 and max(table["B"]) <= 2.0
