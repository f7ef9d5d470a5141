"""The default terminal set for any state dimension (nx = 1 ... 30) and the terminal guarantee of every plan.

References are independent of the code under test: the tangent half-space of the ball written out with
NumPy, the exact zero-order hold of the linearised terminal law (scipy.linalg.expm) for the held law's
growth of E, and the reference NLP (rti_qih.nlp, exact terminal ellipsoid) for the closed-loop costs.
The closed loops of the shipped user-style models (rti_qih/problems: a 12-state quadrotor, an 18-state
chain of masses) compile a model each (minutes on a cold cache) and are marked slow.
"""
import dataclasses
import importlib.util
import math
import time
import tracemalloc
import warnings
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla

from rti_qih import Model
from rti_qih.closed_loop import simulate
from rti_qih.fine_polytope import (DEFAULT_CARRIED, DEFAULT_LEVEL, MAX_CANDIDATES, check_solution,
                                   covering_cosine, default_terminal_set, fine_polytope, select_facets)
from rti_qih.c_harness import CController, compiler, lockstep
from rti_qih.models import cart_pendulum, robot_arm_cart
from rti_qih.nlp import NLPController
from rti_qih.ocp import make_ocp
from rti_qih.robot_example import robot_problem
from rti_qih.options import RTIOptions
from rti_qih.rti import RTIController, _terminal_set
from rti_qih.terminal import design_B, lqr_gain

PROBLEMS = Path(__file__).resolve().parent.parent / "rti_qih" / "problems"
LEVEL_TARGET = 1 + 1e-6  # the largest E(x_N) / alpha of any plan
COST_TARGET = 0.01  # closed-loop cost within 1 % of the exact NMPC


def _spd(n: int, seed: int = 0, cond: float = 1e3) -> np.ndarray:
    """A random symmetric positive definite matrix (n, n) of condition number cond."""
    rng = np.random.default_rng(seed)
    V, _ = np.linalg.qr(rng.standard_normal((n, n)))
    return (V * np.geomspace(1.0, cond, n)) @ V.T


# -- the set per dimension ----------------------------------------------------------------------------
@pytest.mark.parametrize("n", list(range(2, 31)))
def test_the_default_set_exists_for_every_dimension_bounded_in_time_and_memory(n):
    """Every n: a set reaching DEFAULT_LEVEL in every direction, built in bounded time and memory.  Where
    the grid is used its 2 n G^(n - 1) facet ids fit int64 (checked here in exact integers), it carries
    at least n facets and its candidate block is bounded; elsewhere the reason is one line."""
    P = _spd(n, seed=n)
    covering_cosine.cache_clear()
    t0 = time.perf_counter()
    fp, why = default_terminal_set(P, 2.5)
    seconds = time.perf_counter() - t0
    covering_cosine.cache_clear()
    tracemalloc.start()
    default_terminal_set(P, 2.5)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert seconds < 60.0 and peak < 200e6  # n = 4's exact certificate: ~3 s, 60 MB; the others < 1 s, < 1 MB
    assert fp.n == n and fp.level >= DEFAULT_LEVEL * (1 - 1e-9)
    np.testing.assert_allclose(fp.S @ fp.S, P / 2.5, rtol=1e-9, atol=1e-12)
    if fp.cells:
        assert why is None
        assert 2 * n * fp.cells ** (n - 1) < 2 ** 63
        assert fp.carried >= n and fp.carried >= DEFAULT_CARRIED
        assert (2 * fp.reach + 1) ** (n - 1) <= MAX_CANDIDATES
    else:
        assert why is not None and "\n" not in why and f"n = {n}" in why
        assert fp.carried == 1
    assert (fp.cells > 0) == (n <= 8)


def test_each_bound_of_the_grid_alone_sends_the_default_to_the_grid_free_set():
    """n = 9 at level 0.9: its grid's ids fit int64 (checked here), but the candidate block, 3^8 cells,
    exceeds the selection's budget; n = 8 at level 0.99999: the block (3^7) is within it, the ids are not."""
    fp, why = default_terminal_set(_spd(9), 1.0, level=0.9)
    G = fine_polytope(_spd(9), 1.0, level=0.9, carried=9).cells
    assert 2 * 9 * G ** 8 < 2 ** 62 and 3 ** 8 > MAX_CANDIDATES
    assert fp.cells == 0 and "candidate search" in why
    fp, why = default_terminal_set(_spd(8), 1.0, level=0.99999)
    assert fp.cells == 0 and "int64" in why
    assert default_terminal_set(_spd(8), 1.0)[0].cells > 0


def test_explicit_grids_that_cannot_be_represented_are_refused_with_the_way_out():
    with pytest.raises(ValueError, match="int64.*cells=0"):
        fine_polytope(_spd(12), 1.0, carried=12)
    with pytest.raises(ValueError, match="int64"):
        fine_polytope(_spd(8), 1.0, cells=600)
    with pytest.raises(ValueError, match="carried"):
        fine_polytope(_spd(12), 1.0, cells=0, carried=12)
    # the options' own count for a dimension the grid does not reach: the grid-free set, and it says so
    fp, why = default_terminal_set(_spd(12), 1.0, carried=16)
    assert fp.cells == 0 and "carried=16 does not apply" in why


def _grid_free_row(fp, y, J, x):
    n = fp.n
    ids, H, h = np.zeros(1, np.int64), np.zeros((1, x.size)), np.zeros(1)
    lost = select_facets(y, J, x, fp.geometry, fp.igeometry, -np.ones(1, np.int64), ids, H, h, np.full(1, 0.7), 0,
                         np.zeros(n + 2), np.zeros(2 * n, np.int64))
    return lost, ids, H[0], h[0]


@pytest.mark.parametrize("n", [9, 12, 30])
def test_the_grid_free_row_is_the_tangent_half_space_of_the_linearisation_points_own_direction(n):
    """The one row at (y, J, x): {x' : w^' S (y + J (x' - x)) <= c} with w^ = S y / |S y| (NumPy), a unit
    normal; a fixed point (x' = x) satisfies it exactly when |S y| <= c, i.e. it lies in Omega."""
    rng = np.random.default_rng(n)
    fp, _ = default_terminal_set(_spd(n, n), 0.3)
    J = np.eye(n) + 0.3 * rng.standard_normal((n, n))
    x = rng.standard_normal(n)
    direction = rng.standard_normal(n)
    for radius in (0.5, 0.999 * fp.offset, 1.001 * fp.offset, 3.0):
        w = radius * direction / np.linalg.norm(direction)
        y = np.linalg.solve(fp.S, w)
        lost, ids, H, h = _grid_free_row(fp, y, J, x)
        normal = J.T @ fp.S @ (w / radius)
        np.testing.assert_allclose(H, normal / np.linalg.norm(normal), rtol=1e-10, atol=1e-13)
        for step in rng.standard_normal((5, n)):  # the same half-space: equal signed distances
            xp = x + step
            ref = ((w / radius) @ fp.S @ (y + J @ step) - fp.offset) / np.linalg.norm(normal)
            assert H @ xp - h == pytest.approx(ref, abs=1e-10)
        assert (H @ x - h <= 0) == (radius <= fp.offset)
        assert lost == 0 and ids[0] == -1


def _check(fp, xbar, w_node):
    n = fp.n
    zhat = np.linalg.solve(fp.S, w_node) - xbar
    carried = np.array([-1], np.int64)
    code = check_solution(zhat, np.ones(n), 0, xbar, xbar.copy(), np.eye(n), fp.geometry, fp.igeometry, carried,
                          np.zeros(n), np.zeros(n), np.zeros((1, n)), np.zeros(1), np.zeros(1, np.int64),
                          np.zeros(n + 3), np.zeros(2 * n, np.int64))
    return code, xbar + zhat


@pytest.mark.parametrize("n", [12, 18])
def test_the_grid_free_check_solves_again_far_outside_and_projects_just_outside(n):
    """A node beyond ADMM's tolerance (E / alpha = 1.05) asks for the row at its own direction (1); one
    just outside (1.005) is projected into the ellipsoid, E / alpha <= 1 + 1e-9 (0); inside: untouched."""
    fp, _ = default_terminal_set(_spd(n, n, cond=10.0), 0.7)
    rng = np.random.default_rng(1)
    u = rng.standard_normal(n)
    u /= np.linalg.norm(u)
    xbar = np.linalg.solve(fp.S, 0.9 * u)
    v = u + 0.05 * rng.standard_normal(n)
    v /= np.linalg.norm(v)
    code, _ = _check(fp, xbar, math.sqrt(1.05) * v)
    assert code == 1
    code, x = _check(fp, xbar, math.sqrt(1.005) * v)
    assert code == 0 and np.sum((fp.S @ x) ** 2) <= 1 + 1e-9
    code, x = _check(fp, xbar, 0.7 * v)
    assert code == 0 and np.allclose(fp.S @ x, 0.7 * v, atol=1e-14)


# -- the grid-free set on the robot: the same guarantee, any scale of alpha, the C export --------------
def _scaled(ocp, s):
    """The same OCP with every cost term (Q, R, P, the slacks' penalties) and alpha scaled by s: the same
    optimal control problem (the cost times s, the terminal region {x' P x <= alpha} unchanged)."""
    d = ocp.terminal
    design = dataclasses.replace(d, Q=s * d.Q, R=s * d.R, P=s * d.P, alpha=s * d.alpha)
    return make_ocp(ocp.model, design, ocp.delta, ocp.h, ocp.N, slack_l1=s * ocp.slack_l1, slack_l2=s * ocp.slack_l2,
                    terminal_slack_l1=s * ocp.terminal_slack_l1, terminal_slack_l2=s * ocp.terminal_slack_l2,
                    recovery_slack_l1=s * ocp.recovery_slack_l1)


@pytest.mark.parametrize("cells", [None, 0], ids=["grid", "grid-free"])
def test_the_set_built_at_any_scale_of_alpha_gives_the_same_inputs(cells):
    """A-realtime, Table 1 state 4 (the terminal constraint binds), 3 s: the terminal set built from
    (1e-6 P, 1e-6 alpha) and from (1e6 P, 1e6 alpha) -- the same ellipsoid -- gives the inputs of the set
    built from (P, alpha) to round-off, every plan's terminal node in Omega."""
    ocp = robot_problem("A", "realtime")
    x0 = robot_arm_cart.table1_states()[3]
    P, alpha = ocp.terminal.P, ocp.terminal.alpha
    inputs = {}
    for s in (1.0, 1e-6, 1e6):
        ctrl = RTIController(ocp, terminal=fine_polytope(s * P, s * alpha, cells=cells))
        inputs[s] = simulate(ctrl, ocp, x0, 3.0).u
        assert ctrl.startup.converged  # the grid-free start-up keeps its curvature (a flat row would cycle)
        assert all(st == "solved" for st in ctrl.records.status_names())
        assert np.max(ctrl.terminal_levels()) / alpha <= LEVEL_TARGET
    span = ocp.u_max - ocp.u_min
    for s in (1e-6, 1e6):
        assert np.max(np.abs(inputs[s] - inputs[1.0]) / span) <= 1e-9


@pytest.mark.parametrize("cells", [None, 0], ids=["grid", "grid-free"])
def test_the_guarantee_holds_with_the_whole_problem_at_any_scale_of_alpha(cells):
    """The same closed loop with the cost (Q, R, P, the slacks' penalties) and alpha scaled by 1e-6 and by
    1e6: every QP solved, every plan's terminal node in Omega.  (The inputs are not the same: the QP's
    frozen cost scaling, rti_qih.qp.QPScaling, is set by the slacks' unit cost coefficient, which does not
    scale, so ADMM's tolerance weighs the trajectory's cost differently: up to 4 % of U apart.)"""
    base = robot_problem("A", "realtime")
    x0 = robot_arm_cart.table1_states()[3]
    for s in (1e-6, 1e6):
        ocp = _scaled(base, s)
        terminal = "polytope" if cells is None else fine_polytope(ocp.terminal.P, ocp.terminal.alpha, cells=0)
        ctrl = RTIController(ocp, terminal=terminal)
        simulate(ctrl, ocp, x0, 3.0)
        assert all(st == "solved" for st in ctrl.records.status_names())
        assert np.max(ctrl.terminal_levels()) / ocp.terminal.alpha <= LEVEL_TARGET


@pytest.mark.skipif(compiler() is None, reason="no C compiler")
def test_the_grid_free_set_in_the_c_export_matches_the_python_controller():
    """The grid-free set (the default above nx = 8) exported on the robot, A-realtime state 4, 4 s: inputs,
    statuses and ADMM iterations bit for bit, every plan's terminal node in Omega."""
    ocp = robot_problem("A", "realtime")
    fp = fine_polytope(ocp.terminal.P, ocp.terminal.alpha, cells=0)
    python = RTIController(ocp, terminal=fp)
    c = CController(RTIController(ocp, terminal=fp))
    assert c.reference.fine is fp and c.reference.layout.nf == 1
    run = lockstep(python, c, robot_arm_cart.table1_states()[3], 4.0)
    assert run["max_rel_input_error"] == 0.0
    np.testing.assert_array_equal(run["status_c"], run["status_py"])
    np.testing.assert_array_equal(run["iter_c"], run["iter_py"])
    assert np.all(run["status_py"] == 1)
    assert np.max(python.terminal_levels()) / ocp.terminal.alpha <= LEVEL_TARGET


# -- the held terminal law ---------------------------------------------------------------------------
def _exact_hold_growth(ocp) -> float:
    """The growth of E = x' P x over one interval of u = K x(t_k) held over delta, for the model's
    linearisation at 0 (controller B: Phi = x), from the exact discretisation by the matrix exponential."""
    model, d, n = ocp.model, ocp.terminal, ocp.model.nx
    A, B = model.jacobians(np.zeros(n), np.zeros(model.nu))
    M = np.zeros((n + model.nu, n + model.nu))
    M[:n, :n], M[:n, n:] = A, B
    E = sla.expm(M * ocp.delta)
    F = E[:n, :n] + E[:n, n:] @ d.K
    return float(sla.eigh(F.T @ d.P @ F, d.P, eigvals_only=True)[-1])


def test_a_terminal_law_that_the_hold_destabilises_is_reported_at_construction():
    """The pendulum's terminal law B: held over 0.1 s E shrinks, over a long hold it grows.  The
    controller's growth (RK4 as the shift integrates) matches the exact hold, and the warning (one line)
    appears exactly when it is >= 1."""
    model = cart_pendulum.model()
    Q, R = np.eye(4), np.eye(1)
    d = design_B(model, Q, R, 0.5, alpha=0.5)
    seen = {}
    for delta, h in ((0.1, 0.01), (1.0, 0.01)):
        ocp = make_ocp(model, d, delta, h, 10)
        exact = _exact_hold_growth(ocp)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            _terminal_set(ocp, RTIOptions(terminal="ellipsoid"))
        held = [str(w.message) for w in caught if "held over delta" in str(w.message)]
        assert bool(held) == (exact >= 1.0)
        seen[delta] = exact
        if held:
            assert len(held) == 1 and "\n" not in held[0]
            growth = float(held[0].split("increases E by ")[1].split("x")[0])
            assert growth == pytest.approx(exact, rel=1e-2)
    assert seen[0.1] < 1.0 <= seen[1.0]


# -- closed loops of the shipped user-style models (slow: a model compile each) ----------------------
def _user_problem(name, cache):
    """The shipped spec file's model, its weights and initial state (Q_DIAG, R_DIAG, X0), controller B
    with kappa half the LQR loop's decay rate, delta = 0.1 s, h = 0.02 s, N = 10."""
    path = PROBLEMS / f"{name}.py"
    loader = importlib.util.spec_from_file_location(f"problem_{name}", path)
    constants = importlib.util.module_from_spec(loader)
    loader.loader.exec_module(constants)
    model = Model.from_spec(path, cache_dir=cache)
    Q, R = np.diag(constants.Q_DIAG), np.diag(constants.R_DIAG)
    A, B = model.jacobians(np.zeros(model.nx), np.zeros(model.nu))
    K, _ = lqr_gain(A, B, Q, R)
    d = design_B(model, Q, R, -0.5 * float(np.max(np.linalg.eigvals(A + B @ K).real)))
    return make_ocp(model, d, 0.1, 0.02, 10), np.array(constants.X0, dtype=float)


@pytest.fixture(scope="module")
def kernel_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("kernel_cache")


@pytest.mark.slow
@pytest.mark.parametrize("name", ["quadrotor", pytest.param("mass_chain", marks=pytest.mark.xfail(
    strict=True, reason="from the spec's X0: 6 of 50 QPs unsolved, plans up to 66 alpha, cost +383 % against the "
    "feasible NLP (not diagnosed yet)"))])
def test_user_model_closed_loop_against_the_nlp(name, kernel_cache):
    """RTIController(ocp) with no arguments: every QP solved, every input in U, every plan's terminal node
    in Omega (E / alpha <= 1 + 1e-6), closed-loop cost within 1 % of the exact NMPC's."""
    ocp, x0 = _user_problem(name, kernel_cache)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ctrl = RTIController(ocp)
    notes = [str(w.message) for w in caught if str(w.message).startswith("rti_qih:")]
    assert notes == [n for n in notes if "grid-free" in n] and len(notes) == 1  # the fallback, said once
    res = simulate(ctrl, ocp, x0, 5.0)
    ref = simulate(NLPController(ocp, tol=1e-6), ocp, x0, 5.0)
    assert all(s == "solved" for s in ctrl.records.status_names())
    assert np.all(res.u >= ocp.u_min) and np.all(res.u <= ocp.u_max)
    assert np.max(ctrl.terminal_levels()) / ocp.terminal.alpha <= LEVEL_TARGET
    assert abs(res.cost / ref.cost - 1.0) <= COST_TARGET
    if compiler() is not None:  # the C export of the same controller, in lockstep with it (2 s)
        python = RTIController(ocp)
        run = lockstep(python, CController(RTIController(ocp)), x0, 2.0)
        assert run["max_rel_input_error"] == 0.0
        np.testing.assert_array_equal(run["iter_c"], run["iter_py"])


@pytest.mark.slow
@pytest.mark.parametrize("nx", [1, 9, 30])
def test_the_default_controller_runs_for_any_dimension(nx, kernel_cache):
    """RTIController(ocp) with no arguments on integrator chains of nx = 1, 9 and 30 states (controller B,
    tests/model_shapes.py): no error, the grid-free note exactly where the grid does not scale, every QP
    of a 1 s closed loop solved and every plan's terminal node in Omega."""
    from model_shapes import chain_spec

    nu = max(1, nx // 6)
    model = Model.from_spec(chain_spec(nx, nu, 0, False), cache_dir=kernel_cache)
    Q, R = np.eye(nx), np.eye(nu)
    A, B = model.jacobians(np.zeros(nx), np.zeros(nu))
    K, _ = lqr_gain(A, B, Q, R)
    ocp = make_ocp(model, design_B(model, Q, R, -0.5 * float(np.max(np.linalg.eigvals(A + B @ K).real))),
                   0.1, 0.02, 10)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ctrl = RTIController(ocp)
    notes = [str(w.message) for w in caught if str(w.message).startswith("rti_qih:")]
    assert notes == ([] if nx <= 8 else [notes[0]]) and all("grid-free" in n for n in notes)
    simulate(ctrl, ocp, np.full(nx, 0.05), 1.0)
    assert all(s == "solved" for s in ctrl.records.status_names())
    assert np.max(ctrl.terminal_levels()) / ocp.terminal.alpha <= LEVEL_TARGET
