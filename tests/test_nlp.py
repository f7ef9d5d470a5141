"""Reference full NLP (rti_qih.nlp): gradients, optimality, feasibility, infeasibility, warm start, controller."""
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import minimize, nnls

from conftest import central_difference
from rti_qih.integrator import IntervalLinearisation, rollout
from rti_qih.models import robot_arm_cart
from rti_qih.nlp import NLPController, NLPResult, ShootingProblem, find_feasible, solve_nlp
from rti_qih.ocp import make_ocp
from rti_qih.terminal import design_A, design_B

STATES = robot_arm_cart.table1_states()


@pytest.fixture(scope="module")
def designs(robot):
    return {"A": design_A(robot, robot_arm_cart.Q, robot_arm_cart.R),
            "B": design_B(robot, robot_arm_cart.Q, robot_arm_cart.R, 0.48)}


@pytest.fixture(scope="module")
def a_paper(robot, designs):
    return make_ocp(robot, designs["A"], delta=0.1, h=0.005, N=10)


@pytest.fixture(scope="module")
def a_realtime(robot, designs):
    return make_ocp(robot, designs["A"], delta=0.2, h=0.02, N=5)


@pytest.fixture(scope="module")
def optima_a_paper(a_paper):
    """solve_nlp at tol 1e-8 from the four Table 1 states (A, paper configuration)."""
    return [solve_nlp(a_paper, x0, tol=1e-8) for x0 in STATES]


# -- the evaluator -------------------------------------------------------------------------------
@pytest.mark.parametrize("controller, path_on_grid", [("A", True), ("B", True), ("A", False)])
def test_gradients_are_exact(robot, designs, controller, path_on_grid):
    """Cost gradient and constraint Jacobian of the single-shooting chain rule equal central
    differences of the values (both controllers; path rows on the grid and only at the nodes)."""
    ocp = make_ocp(robot, designs[controller], delta=0.2, h=0.02, N=4, path_on_grid=path_on_grid)
    prob = ShootingProblem(ocp, STATES[2])
    u = np.random.default_rng(1).uniform(ocp.u_min, ocp.u_max, size=(ocp.N, 2)) * 0.5

    def values(flat):
        prob.evaluate(flat)
        return np.concatenate([[prob.cost], prob.cons])

    fd = central_difference(values, u.reshape(-1), eps=1e-6)
    prob.evaluate(u)
    assert prob.m == (ocp.N * (ocp.M if path_on_grid else 1) * 2 + 1)
    np.testing.assert_allclose(prob.grad, fd[0], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(prob.jac, fd[1:], rtol=1e-6, atol=1e-7)


def test_rows_are_the_grid_points_after_t0_and_the_terminal_level(robot, a_realtime):
    """Row layout: h - h_min, then h_max - h at t = h, 2h, ..., N delta; then alpha - E(x_N)."""
    prob = ShootingProblem(a_realtime, STATES[1])
    u = np.tile([-5.0, 1.0], (a_realtime.N, 1))
    prob.evaluate(u)
    ocp, M = a_realtime, a_realtime.M
    grid = np.vstack([rollout(robot, x, np.tile(uk, (M, 1)), ocp.h, 1)[1:]
                      for x, uk in zip(prob.x[:-1], u)])
    n = ocp.N * M
    np.testing.assert_allclose(prob.cons[:n], grid[:, 0] - ocp.h_min[0], atol=1e-12)
    np.testing.assert_allclose(prob.cons[n:2 * n], ocp.h_max[0] - grid[:, 0], atol=1e-12)
    assert prob.cons[-1] == pytest.approx(ocp.terminal.alpha - ocp.terminal.level(robot, prob.x[-1]), abs=1e-12)
    np.testing.assert_allclose(prob.x, rollout(robot, STATES[1], u, ocp.h, M), atol=1e-13)
    assert "terminal: E(x_N) - alpha" in prob.describe(prob.m - 1)
    assert "at t = 0.02 s" in prob.describe(0)


# -- the optimum -----------------------------------------------------------------------------------
@pytest.mark.parametrize("i", range(4))
def test_optimum_is_feasible_when_resimulated_independently(robot, a_paper, optima_a_paper, i):
    """The plan satisfies U, the path bound between and at the grid points and the ellipsoid when
    re-simulated by an adaptive DOP853 integrator (rtol 1e-11), and its cost (3) matches that
    quadrature to 1e-8 relative (RK4 with h = 5 ms is accurate to ~1e-11 here)."""
    res, ocp, x0 = optima_a_paper[i], a_paper, STATES[i]
    assert res.status == "optimal" and res.feasible and res.violated_constraint is None
    assert np.all(res.u >= ocp.u_min) and np.all(res.u <= ocp.u_max)
    np.testing.assert_allclose(res.x, rollout(robot, x0, res.u, ocp.h, ocp.M), atol=1e-12)
    W, kind = ocp.W, ocp.terminal.kind

    def rhs(t, z, u):
        y, _, _ = robot.stage_output(z[:4], u, kind)
        return np.concatenate([robot.f(z[:4], u), [y @ W @ y]])

    z, x1_max = np.concatenate([x0, [0.0]]), 0.0
    for k in range(ocp.N):
        sol = solve_ivp(rhs, (0.0, ocp.delta), z, args=(res.u[k],), method="DOP853", rtol=1e-11, atol=1e-12,
                        dense_output=True)
        x1_max = max(x1_max, np.abs(sol.sol(np.linspace(0.0, ocp.delta, 201))[0]).max())
        z = sol.y[:, -1]
    level = ocp.terminal.level(robot, z[:4])
    assert x1_max <= robot_arm_cart.X1_MAX + 1e-9
    assert level <= ocp.terminal.alpha + 1e-8
    assert z[4] + level == pytest.approx(res.cost, rel=1e-8)
    assert res.terminal_level == pytest.approx(level, abs=1e-8)


@pytest.mark.parametrize("i", range(4))
def test_optimum_satisfies_kkt(a_paper, i):
    """First-order optimality: the cost gradient is a non-negative combination of the gradients of
    the active constraints and active input bounds (NNLS), to 1e-4 relative at tol 1e-12.  SLSQP's
    stopping test is on the objective, so the gradient residual is not monotone in tol: with SciPy
    1.17's SLSQP it is 9.4e-8, 8.6e-9, 1.2e-6 and 2.6e-5 of |grad| at the four states (a point off the
    optimum, or a wrong gradient, leaves a residual of order one)."""
    ocp = a_paper
    res = solve_nlp(ocp, STATES[i], tol=1e-12)
    assert res.status == "optimal"
    prob = ShootingProblem(ocp, STATES[i])
    prob.evaluate(res.u)
    active = prob.jac[prob.cons <= 1e-6]
    u = res.u.reshape(-1)
    lo, hi = np.tile(ocp.u_min, ocp.N), np.tile(ocp.u_max, ocp.N)
    eye = np.eye(u.size)
    normals = np.vstack([active, eye[u <= lo + 1e-9], -eye[u >= hi - 1e-9]])
    lam, residual = nnls(normals.T, prob.grad)
    assert residual <= 1e-4 * np.linalg.norm(prob.grad)
    assert prob.cons[-1] <= 1e-6, "the terminal constraint is expected active from the Table 1 states"


def _multiple_shooting_slsqp(ocp, x0):
    """A second formulation: multiple shooting (nodes x_1..x_N and inputs as variables, defect
    equalities) on the all-intervals kernel of IntervalLinearisation, path rows at the grid points."""
    model, N, M = ocp.model, ocp.N, ocp.M
    nx, nu = model.nx, model.nu
    lin = IntervalLinearisation(model, N, M, ocp.terminal.kind, ocp.W)
    P, alpha = ocp.terminal.P, ocp.terminal.alpha
    nX = N * nx
    xs = np.empty((N + 1, nx))

    def unpack(w):
        xs[0], xs[1:] = x0, w[:nX].reshape(N, nx)
        return xs, np.ascontiguousarray(w[nX:].reshape(N, nu))

    def terminal(x):
        y, J = model.terminal_output(x, ocp.terminal.kind)
        return y @ P @ y, 2.0 * J.T @ P @ y

    def place(k, d_w, out_row):
        """Scatter a (.., nw) derivative of interval k into the variable layout."""
        if k > 0:
            out_row[..., (k - 1) * nx:k * nx] = d_w[..., :nx]
        out_row[..., nX + k * nu:nX + (k + 1) * nu] = d_w[..., nx:]

    def fun(w):
        X, U = unpack(w)
        return lin.evaluate(X, U, ocp.h) + terminal(X[-1])[0]

    def grad(w):
        X, U = unpack(w)
        lin.evaluate(X, U, ocp.h)
        out = np.zeros_like(w)
        for k in range(N):
            row = np.zeros_like(w)
            place(k, lin.g[k], row)
            out += row
        out[(N - 1) * nx:nX] += terminal(X[-1])[1]
        return out

    def eq(w):
        X, U = unpack(w)
        lin.evaluate(X, U, ocp.h)
        return lin.defects.reshape(-1).copy()

    def eq_jac(w):
        X, U = unpack(w)
        lin.evaluate(X, U, ocp.h)
        J = np.zeros((N * nx, w.size))
        for k in range(N):
            place(k, lin.Ssub[k, M], J[k * nx:(k + 1) * nx])
            J[k * nx:(k + 1) * nx, k * nx:(k + 1) * nx] -= np.eye(nx)
        return J

    def ineq(w):
        X, U = unpack(w)
        lin.evaluate(X, U, ocp.h)
        h = lin.hsub[:, :, 0].reshape(-1)
        return np.concatenate([h - ocp.h_min[0], ocp.h_max[0] - h, [alpha - terminal(X[-1])[0]]])

    def ineq_jac(w):
        X, U = unpack(w)
        lin.evaluate(X, U, ocp.h)
        Jh = np.zeros((N * M, w.size))
        for k in range(N):
            place(k, lin.Jhsub[k, :, 0, :], Jh[k * M:(k + 1) * M])
        JE = np.zeros((1, w.size))
        JE[0, (N - 1) * nx:nX] = -terminal(X[-1])[1]
        return np.vstack([Jh, -Jh, JE])

    guess = solve_nlp(ocp, x0, tol=1e-2)  # a start from the same basin, then a fresh solve
    w0 = np.concatenate([guess.x[1:].reshape(-1), guess.u.reshape(-1)])
    bounds = [(None, None)] * nX + list(zip(np.tile(ocp.u_min, N), np.tile(ocp.u_max, N)))
    res = minimize(fun, w0, jac=grad, method="SLSQP", bounds=bounds, options={"ftol": 1e-12, "maxiter": 500},
                   constraints=[{"type": "eq", "fun": eq, "jac": eq_jac},
                                {"type": "ineq", "fun": ineq, "jac": ineq_jac}])
    return res, unpack(res.x)


@pytest.mark.parametrize("controller, N", [("A", 5), ("B", 10)])
@pytest.mark.parametrize("i", [1, 3])
def test_multiple_shooting_reaches_the_same_optimum(robot, designs, controller, N, i):
    """A different formulation (multiple shooting, defect equalities, the all-intervals kernel)
    solved from a coarse start reaches the single-shooting optimum (tol 1e-10) to 1e-6 relative
    cost (measured 1e-11) and 1e-4 in the inputs (measured 5e-5); realtime configuration."""
    ocp = make_ocp(robot, designs[controller], delta=0.2, h=0.02, N=N)
    ref = solve_nlp(ocp, STATES[i], tol=1e-10)
    res, (X, U) = _multiple_shooting_slsqp(ocp, STATES[i])
    assert ref.status == "optimal" and res.status == 0, res.message
    assert res.fun == pytest.approx(ref.cost, rel=1e-6)
    np.testing.assert_allclose(U, ref.u, atol=1e-4)
    np.testing.assert_allclose(X, ref.x, atol=1e-4)


def test_tolerance_controls_accuracy(a_paper, optima_a_paper):
    """tol 1e-4 (the paper's) gives a cost within 1e-4 relative of the tol-1e-8 optimum, never below it
    by more than the feasibility slack."""
    loose = solve_nlp(a_paper, STATES[2], tol=1e-4)
    assert loose.status == "optimal" and loose.feasible
    assert loose.cost == pytest.approx(optima_a_paper[2].cost, rel=1e-4)
    assert loose.max_violation <= 1e-4


def test_state_on_the_bound_is_feasible(a_paper, optima_a_paper):
    """Table 1 states 1 and 2 lie exactly on |x1| = 135 deg: t = 0 carries no path row, and the plan
    keeps every later grid point inside."""
    for i in (0, 1):
        assert abs(abs(STATES[i][0]) - robot_arm_cart.X1_MAX) < 1e-15
        assert optima_a_paper[i].feasible


# -- warm start ------------------------------------------------------------------------------------
def test_warm_start_reduces_iterations(robot, a_paper, optima_a_paper):
    """At the next sampling instant, the shifted plan (appended k(x_N)) converges in fewer iterations
    than the cold start, to the same optimum; an NLPResult is accepted as warm start."""
    first = optima_a_paper[1]
    ocp = a_paper
    x1 = rollout(robot, STATES[1], first.u[:1], ocp.h, ocp.M)[1]
    tail = np.clip(ocp.terminal.law(robot, first.x[-1]), ocp.u_min, ocp.u_max)
    cold = solve_nlp(ocp, x1, tol=1e-8)
    warm = solve_nlp(ocp, x1, tol=1e-8, warm_start=np.vstack([first.u[1:], tail]))
    again = solve_nlp(ocp, x1, tol=1e-8, warm_start=warm)
    assert cold.status == warm.status == again.status == "optimal"
    assert warm.iterations < cold.iterations
    assert again.iterations <= 3
    assert warm.cost == pytest.approx(cold.cost, rel=1e-7)
    # Lemma 1 / (10): the shifted plan is feasible, so the optimum costs at most the shifted plan
    assert warm.cost <= first.cost


# -- infeasibility ---------------------------------------------------------------------------------
def test_short_horizon_is_infeasible_with_the_terminal_constraint_named(robot, designs):
    """N = 1 from phi = 0: Omega cannot be reached in 0.1 s; reported with E(x_N) - alpha."""
    ocp = make_ocp(robot, designs["A"], delta=0.1, h=0.005, N=1)
    res = solve_nlp(ocp, STATES[0])
    assert res.status == "infeasible" and not res.feasible
    assert res.violated_constraint.startswith("terminal: E(x_N) - alpha = ")
    amount = float(res.violated_constraint.split("=")[-1])
    assert amount == pytest.approx(res.terminal_level - ocp.terminal.alpha, rel=1e-3)
    assert res.max_violation == pytest.approx(amount, rel=1e-3) and amount > 1.0
    assert np.all(np.isfinite(res.u)) and np.all(np.abs(res.u) <= ocp.u_max)
    assert find_feasible(ocp, STATES[0]).status == "infeasible"


def test_state_beyond_the_path_bound_is_infeasible_at_the_first_grid_point(a_paper):
    """phi = 280 deg (10 deg beyond the bound): no input brings x1 back within 5 ms."""
    x0 = robot_arm_cart.to_deviation([280.0, 0.0, 0.635, 0.0])
    res = solve_nlp(a_paper, x0)
    assert res.status == "infeasible"
    assert res.violated_constraint.startswith("path: h[0] at t = 0.005 s: h - h_max = ")
    assert res.max_violation == pytest.approx(np.radians(10.0), rel=1e-3)


def test_find_feasible_returns_a_feasible_plan(robot, a_paper):
    res = find_feasible(a_paper, STATES[3])
    assert res.status == "feasible" and res.feasible
    prob = ShootingProblem(a_paper, STATES[3])
    prob.evaluate(res.u)
    assert prob.cons.min() >= -1e-6


# -- argument checks -------------------------------------------------------------------------------
@pytest.mark.parametrize("kwargs, match", [
    ({"x0": np.zeros(3)}, "x0: expected shape"),
    ({"x0": [np.nan, 0, 0, 0]}, "x0: expected finite"),
    ({"tol": 0.0}, "tol"),
    ({"max_iter": 0}, "max_iter"),
    ({"warm_start": np.zeros((9, 2))}, "warm_start: expected shape"),
    ({"warm_start": np.full((10, 2), np.inf)}, "warm_start: expected finite"),
])
def test_bad_arguments_raise(a_paper, kwargs, match):
    args = {"x0": STATES[0], **kwargs}
    x0 = args.pop("x0")
    with pytest.raises(ValueError, match=match):
        solve_nlp(a_paper, x0, **args)


def test_bad_ocp_raises():
    with pytest.raises(TypeError, match="ocp"):
        solve_nlp("paper", np.zeros(4))
    with pytest.raises(TypeError, match="ocp"):
        NLPController(None)


# -- controller ------------------------------------------------------------------------------------
def _closed_loop(robot, ctrl, x0, steps):
    ocp = ctrl.ocp
    ctrl.reset(x0)
    xs, us = [np.asarray(x0, float)], []
    for _ in range(steps):
        us.append(ctrl.step(xs[-1]))
        xs.append(rollout(robot, xs[-1], us[-1][None, :], ocp.h, ocp.M)[1])
    return np.array(xs), np.array(us)


def test_controller_closed_loop_converges(robot, a_paper):
    """10 s of controller A (paper configuration, tol 1e-4) from (270 deg, 0, 1 m, 0): every step
    optimal, U and the state bound respected at every sample, |x(10 s)| small (the arm's slowest
    closed-loop mode decays to ~0.02)."""
    ctrl = NLPController(a_paper, tol=1e-4)
    xs, us = _closed_loop(robot, ctrl, STATES[1], 100)
    assert [r["status"] for r in ctrl.records] == ["optimal"] * 100
    assert set(ctrl.records[0]) == {"status", "iterations", "solve_time_s", "cost", "terminal_level"}
    assert np.all(ctrl.terminal_levels() <= a_paper.terminal.alpha * (1 + ctrl.tol))  # (6d) to the NLP tolerance
    assert np.all(us >= a_paper.u_min) and np.all(us <= a_paper.u_max)
    assert np.all(np.abs(xs[:, 0]) <= robot_arm_cart.X1_MAX + 1e-9)
    assert np.linalg.norm(xs[-1]) < 0.05 < 2.0 < np.linalg.norm(xs[0])
    costs = [r["cost"] for r in ctrl.records]
    assert costs[-1] < 1e-2 * costs[0]
    assert isinstance(ctrl.last, NLPResult) and ctrl.last.feasible


def test_controller_falls_back_to_the_shifted_plan_then_the_terminal_law(robot, a_paper):
    """A feasible step, then a state the NLP cannot handle (beyond the path bound): the second input
    of the previous plan is applied; after reset, a failing first step applies k(x) clipped to U."""
    ctrl = NLPController(a_paper)
    ctrl.reset(STATES[1])
    ctrl.step(STATES[1])
    plan = ctrl.last.u.copy()
    bad = robot_arm_cart.to_deviation([280.0, 0.0, 0.635, 0.0])
    u = ctrl.step(bad)
    assert ctrl.records[-1]["status"] == "fallback_shifted"
    np.testing.assert_array_equal(u, plan[1])
    ctrl.reset()
    u = ctrl.step(bad)
    assert ctrl.records == [ctrl.records[0]] and ctrl.records[0]["status"] == "fallback_terminal_law"
    expected = np.clip(a_paper.terminal.law(robot, bad), a_paper.u_min, a_paper.u_max)
    np.testing.assert_allclose(u, expected)
    assert np.all(np.isfinite(u)) and np.all(u >= a_paper.u_min) and np.all(u <= a_paper.u_max)
