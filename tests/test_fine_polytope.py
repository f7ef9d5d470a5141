"""The fine terminal polytope: P_fine inside the ellipsoid (certified), the facets carried per QP, and
the closed-loop and start-up targets against the reference NLP with the exact ellipsoid.

References are independent of the code under test: Qhull's vertex enumeration and brute-force scans
over every facet of a coarse P_fine, the covering angle recomputed on random directions, and the
reference NLP (rti_qih.nlp, exact terminal ellipsoid) for the costs.
"""
import math

import numpy as np
import pytest
from scipy.spatial import HalfspaceIntersection

from rti_qih import terminal as T
from rti_qih.closed_loop import simulate
from rti_qih.fine_polytope import (DEFAULT_CARRIED, DEFAULT_LEVEL, FinePolytope, carries_rehearsal, check_solution,
                                   covering_cosine, enforced_facets, fine_polytope, inside_by_model, radial_row,
                                   relax_far_facets, select_facets)
from rti_qih.models import cart_pendulum, robot_arm_cart
from rti_qih.nlp import NLPController, ShootingProblem, solve_nlp
from rti_qih.ocp import make_ocp
from rti_qih.osqp_solver import SOLVED, SolveInfo
from rti_qih.robot_example import robot_problem, terminal_design
from rti_qih.rti import RTIController

STATES = robot_arm_cart.table1_states()
CL_NLP_TOL = 1e-6  # the reference closed loops' optimality tolerance (docs/validation.md)
LEVEL_TARGET = 1 + 1e-6  # the largest E(x_N) / alpha of any plan
COST_TARGET = 0.01  # closed-loop and start-up cost within 1 % of the exact NMPC


def all_facets(fp: FinePolytope) -> tuple[np.ndarray, np.ndarray]:
    """(ids, unit directions (F, n)) of every facet of a coarse P_fine, enumerated here from the grid."""
    ids = np.arange(fp.facets)
    n, G = fp.n, fp.cells
    D = np.zeros((fp.facets, n))
    face, rest = np.divmod(ids, G ** (n - 1))
    for f in range(2 * n):
        rows = face == f
        axis = f // 2
        D[rows, axis] = 1.0 if f % 2 == 0 else -1.0
        others = [o for o in range(n) if o != axis]
        for k, o in enumerate(others):
            D[rows, o] = fp.centres[(rest[rows] // G ** k) % G]
    return ids, D / np.linalg.norm(D, axis=1, keepdims=True)


def carried_at(fp: FinePolytope, x: np.ndarray, prev=None) -> np.ndarray:
    """The facet ids select_facets carries at x (nx,) with Phi(x) = x, J = I."""
    n, K = fp.n, fp.carried
    ids, H, h = np.zeros(K, np.int64), np.zeros((K, n)), np.zeros(K)
    select_facets(x.copy(), np.eye(n), x.copy(), fp.geometry, fp.igeometry,
                  -np.ones(K, np.int64) if prev is None else prev, ids, H, h, np.zeros(K), 0, np.zeros(n + 2 * K),
                  np.zeros(2 * n, np.int64))
    return ids, H, h


# -- the certificate ----------------------------------------------------------------------------
@pytest.mark.parametrize("n,G", [(3, 6), (4, 4)])
def test_vertices_of_a_coarse_P_fine_lie_in_the_ball_and_the_ball_of_radius_c_inside(n, G):
    """Every facet of P_fine (2 n G^(n-1) of them) enumerated and its vertices computed by Qhull: the
    farthest lies inside the unit ball and within a few percent of it (the covering cosine is the
    exact worst cell, not a loose bound); with the offset raised to the cosine of a 20 % smaller
    angle, a vertex lies outside (the certificate is what keeps P_fine inside)."""
    fp = fine_polytope(np.eye(n), 1.0, carried=n, cells=G)
    _, D = all_facets(fp)
    assert D.shape == (2 * n * G ** (n - 1), n)
    V = HalfspaceIntersection(np.hstack([D, -fp.offset * np.ones((len(D), 1))]), np.zeros(n)).intersections
    radius = np.linalg.norm(V, axis=1).max()
    assert radius <= 1.0 + 1e-12 and radius > 1.0 - 0.02
    loose = math.cos(0.8 * math.acos(fp.offset))
    V = HalfspaceIntersection(np.hstack([D, -loose * np.ones((len(D), 1))]), np.zeros(n)).intersections
    assert np.linalg.norm(V, axis=1).max() > 1.0 + 1e-6
    # the ball of radius c lies inside P_fine because every facet normal is a unit vector (d'w <= |w|)
    assert np.allclose(np.linalg.norm(D, axis=1), 1.0, rtol=0, atol=1e-12)


def test_covering_of_the_default_polytope_on_dense_samples():
    """P_A's default P_fine: 200 000 random directions each have their own cell's direction within
    the certified angle (d' w^ >= c) - the covering argument that puts P_fine inside the ellipsoid;
    it reaches the default level in every direction; the worst sample is close to the bound."""
    d = terminal_design("A")
    fp = fine_polytope(d.P, d.alpha)
    assert fp.level >= DEFAULT_LEVEL and fp.carried == DEFAULT_CARRIED
    assert fp.facets == 8 * fp.cells ** 3 > 10 ** 6
    rng = np.random.default_rng(0)
    w = rng.standard_normal((200_000, 4))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    cos = np.einsum("ij,ij->i", fp.directions(fp.own_cell(w)), w)
    assert cos.min() >= fp.offset
    assert cos.min() < fp.offset + 0.2 * (1 - fp.offset)
    # whitening: the ellipsoid is the unit ball of w = S y
    x = rng.standard_normal((1000, 4))
    np.testing.assert_allclose(np.sum(fp.whiten(x) ** 2, axis=1), d.level(robot_arm_cart.model(), x) / d.alpha,
                               rtol=1e-12)


def test_covering_bounds_hold_against_the_exact_enumeration(monkeypatch):
    """Where the exact enumeration is too large (n >= 6) the rigorous bounds take over: on grids small
    enough to enumerate (n = 4) the bound's angle is at least the exact worst cell's and within 25 %
    of it; the certified level grows with the cells; the default reaches 0.9999 in any dimension."""
    from rti_qih import fine_polytope as F

    exact = {G: math.acos(covering_cosine(G, 3)) for G in (8, 20, 40)}
    monkeypatch.setattr(F, "_EXACT_CERTIFICATE_LIMIT", 0)
    covering_cosine.cache_clear()
    try:
        for G, angle in exact.items():
            bound = math.acos(covering_cosine(G, 3))
            assert angle <= bound <= 1.25 * angle
    finally:
        covering_cosine.cache_clear()
    assert covering_cosine(16, 3) < covering_cosine(32, 3)
    for n in (2, 3, 5, 8):
        assert fine_polytope(np.eye(n), 1.0).level >= DEFAULT_LEVEL


# -- the selection ------------------------------------------------------------------------------
def test_selection_carries_the_nearest_facet_and_every_violated_one():
    """Coarse P_fine (13 824 facets) against a brute-force scan of all of them: at 2000 random points
    the first carried facet is the one with the largest d'w (the nearest direction, the most violated);
    for points just outside the ball (|w| in (1, 1 + (1/c - 1) / 2)) every violated facet is carried
    when there are at most K (further out a violated facet can lie beyond the candidate block: at
    |w| = 1.0025, c = 0.9936 one 2 cells away outranks the block's diagonal corners)."""
    fp = fine_polytope(np.eye(4), 1.0, cells=12, carried=8)
    ids_all, D = all_facets(fp)
    rng = np.random.default_rng(1)
    checked = 0
    for k in range(2000):
        w = rng.standard_normal(4)
        w *= (1.0 + rng.uniform(0.0, 0.5 * (1.0 / fp.offset - 1.0))) / np.linalg.norm(w) if k % 2 else 1.0
        ids, H, h = carried_at(fp, w)
        score = D @ w
        assert ids[0] == ids_all[np.argmax(score)]
        violated = np.flatnonzero(score > fp.offset)
        if 0 < violated.size <= fp.carried:
            assert set(violated) <= set(ids.tolist())
            checked += 1
        np.testing.assert_allclose(np.linalg.norm(H, axis=1), 1.0, rtol=1e-12)  # unit rows: the QP scaling holds
        np.testing.assert_allclose(H @ w - h, (score[ids] - fp.offset) / np.linalg.norm(D[ids], axis=1)
                                   * np.ones(fp.carried), atol=1e-12)
    assert checked > 200


def test_selection_is_deterministic():
    """Same inputs, same rows, bit for bit (two calls, and a fresh polytope built from the same P)."""
    d = terminal_design("A")
    x = np.array([0.7, -0.3, 0.9, 0.2])
    a = carried_at(fine_polytope(d.P, d.alpha), x)
    b = carried_at(fine_polytope(d.P, d.alpha), x)
    for u, v in zip(a, b):
        assert np.array_equal(u, v)


def test_a_violated_facet_is_carried_by_the_next_qp():
    """The controller (A-paper, a coarse P_fine so every facet can be scanned): after the start-up its
    plan's terminal node is moved to a point outside the ellipsoid in another direction, violating
    facets the QP did not carry; the next QP (prepare at that plan) carries every one of them, and its
    row values are the facets' own (H x_N - h = the violation)."""
    ocp = robot_problem("A", "paper")
    d = ocp.terminal
    fp = fine_polytope(d.P, d.alpha, cells=12, carried=8)
    ctrl = RTIController(ocp, terminal=fp)
    ctrl.reset(STATES[0])
    ids_all, D = all_facets(fp)
    w = -fp.whiten(ctrl.xs[-1])
    w *= 1.0005 / np.linalg.norm(w)
    xN = np.linalg.solve(fp.S, w)
    violated = np.flatnonzero(D @ w > fp.offset)
    assert 0 < violated.size <= fp.carried and not set(violated) & set(ctrl.facet_ids.tolist())
    ctrl.xs[-1] = xN
    ctrl.prepare()
    assert set(violated) <= set(ctrl.facet_ids.tolist())
    lay = ctrl.layout
    rows = ctrl.H_poly @ xN - ctrl.h_poly
    expected = (D[ctrl.facet_ids] @ w - fp.offset) / np.linalg.norm(D[ctrl.facet_ids] @ fp.S, axis=1)
    np.testing.assert_allclose(rows, expected, atol=1e-12)
    np.testing.assert_array_equal(ctrl.Ax[lay.pos_term], ctrl.H_poly)


def test_check_solution_reselects_far_and_projects_near():
    """check_solution on a crafted solution: a terminal node far outside in a direction no carried facet
    covers asks for a new selection (1); one just outside (ADMM's tolerance) is projected onto P_fine
    (0, the node written back inside the ellipsoid)."""
    d = terminal_design("A")
    fp = fine_polytope(d.P, d.alpha)
    n = 4
    xbar = np.linalg.solve(fp.S, np.array([0.6, 0.8, 0.0, 0.0]))
    ids, H, h = carried_at(fp, xbar)
    args = (np.eye(n), fp.geometry, fp.igeometry, ids, np.zeros(n), np.zeros(n), np.zeros((1, n)), np.zeros(1),
            np.zeros(1, np.int64), np.zeros(n + 3), np.zeros(2 * n, np.int64))

    def check(w):
        zhat = np.zeros(n)
        zhat[:] = np.linalg.solve(fp.S, w) - xbar
        code = check_solution(zhat, np.ones(n), 0, xbar, xbar.copy(), *args)
        return code, xbar + zhat

    code, _ = check(1.05 * np.array([0.0, 0.0, 0.6, 0.8]))
    assert code == 1
    code, x = check(1.0004 * np.array([0.6, 0.8, 0.0, 0.0]))
    assert code == 0 and np.sum(fp.whiten(x) ** 2) <= 1 + 1e-9
    code, x = check(0.5 * np.array([0.6, 0.8, 0.0, 0.0]))  # inside: untouched
    assert code == 0 and np.allclose(fp.whiten(x), 0.5 * np.array([0.6, 0.8, 0.0, 0.0]), atol=1e-15)


def test_far_from_the_boundary_only_the_radial_row_is_enforced_and_an_escape_is_solved_again():
    """Relaxed rows (rti_qih.fine_polytope.relax_far_facets): below 0.99 alpha the kernel frees the rows
    after the first and moves their dual warm start onto it; at a plan whose terminal level is far below
    alpha the QP enforces the radial row of its own direction only (no grid facet carried, the other
    K - 1 rows free, u = OSQP's infinity); at a plan on the boundary (a Table 1 start-up) K facets.  A solution
    whose terminal node leaves P_fine (crafted: 1.02 times the direction of a facet next to the own cell
    of the plan's terminal output) is not accepted: the facets are selected again at it and the QP
    solved again."""
    ocp = robot_problem("A", "realtime")
    h, y_ws = np.arange(1.0, 9.0), np.r_[7.0, np.arange(1.0, 9.0)]  # the kernel: rows from 1, K = 8
    H = np.arange(32.0).reshape(8, 4)
    H_at, h_at, y_at = H.copy(), h.copy(), y_ws.copy()
    relax_far_facets(0.99, 1.0, H_at, h_at, y_at, 1)  # at 0.99 alpha: all enforced, nothing moved
    assert enforced_facets(h_at) == 8 and np.array_equal(h_at, h) and np.array_equal(y_at, y_ws)
    assert np.array_equal(H_at, H)
    relax_far_facets(0.98, 1.0, H, h, y_ws, 1)
    assert enforced_facets(h) == 1
    np.testing.assert_array_equal(h, np.r_[1.0, np.full(7, 1e30)])  # relaxed: free rows, duals onto row 0
    np.testing.assert_array_equal(H, np.r_[np.arange(4.0), np.zeros(28)].reshape(8, 4))  # with zero normals
    np.testing.assert_array_equal(y_ws, np.r_[7.0, 36.0, np.zeros(7)])
    ctrl = RTIController(ocp, compiled=False)
    lay, fp = ctrl.layout, ctrl.fine
    K, rt = lay.nf, lay.row_term
    ctrl.reset(STATES[3])
    ctrl.prepare()
    assert np.all(ctrl.h_poly < 1e30) and np.all(ctrl.u_s[rt:rt + K] < 1e30)
    ctrl.reset(np.array([0.05, 0.0, 0.02, 0.0]))
    ctrl.prepare()
    assert ocp.terminal.level(ocp.model, ctrl.xs[-1]) < 0.5 * ocp.terminal.alpha
    assert ctrl.u_s[rt] < 1e30 and np.all(ctrl.u_s[rt + 1:rt + K] == 1e30)
    assert np.all(ctrl.facet_ids == -1)  # no facet carried
    escaped = fp.own_cell(fp.whiten(ctrl._yN)) + 1  # the neighbouring cell on the face
    assert fp.own_cell(fp.directions([escaped]))[0] == escaped
    w = 1.02 * fp.directions([escaped])[0]
    xbar = ctrl.xs[-1].copy()
    c0 = ocp.N * lay.nw
    zhat, y = np.zeros(lay.n), np.zeros(lay.m)
    zhat[c0:c0 + 4] = np.linalg.solve(ctrl._JN, np.linalg.solve(fp.S, w) - ctrl._yN) / ctrl.scaling.D[c0:c0 + 4]
    solution, calls = ctrl.solver.solution, []
    ctrl.solver.solution = lambda: (zhat, y) if not calls.append(1) and len(calls) == 1 else solution()
    before = ctrl._reselections
    ctrl._check_terminal(SolveInfo(SOLVED, 3, 0.0))
    assert ctrl._reselections > before
    assert ctrl.facet_ids[0] == escaped and np.all(ctrl.h_poly < 1e30)  # selected at the node: all enforced
    np.testing.assert_array_equal(ctrl.xs[-1], xbar)


@pytest.mark.parametrize("compiled", [False, True])
def test_a_relaxed_step_rebuilds_only_the_enforced_row(compiled):
    """The selection writes the rows of the first R facets only (H (R, nx)): with R = 1 the ids, the
    first row and the dual carry are those of the full selection and the other rows are left as they
    were.  A real-time step that relaxes the rows after the first (terminal level below 0.99 alpha)
    carries no grid facet and enforces the radial row (radial_row): the half-space of the whitened
    direction w^ of its terminal output at the covering offset, linearised (numpy, from the output and
    its Jacobian), the relaxed rows zero with both bounds at OSQP's infinity (free)."""
    d = terminal_design("A")
    fp = fine_polytope(d.P, d.alpha)
    n, K = fp.n, fp.carried
    x = np.array([0.3, -0.2, 0.1, 0.05])
    full = carried_at(fp, x)
    ids, H, h, y_ws = np.zeros(K, np.int64), np.full((K, n), np.nan), np.full(K, np.nan), np.arange(1.0, K + 1.0)
    y_full = y_ws.copy()
    select_facets(x.copy(), np.eye(n), x.copy(), fp.geometry, fp.igeometry, -np.ones(K, np.int64), ids, H[:1], h[:1],
                  y_ws, 0, np.zeros(n + 2 * K), np.zeros(2 * n, np.int64))
    select_facets(x.copy(), np.eye(n), x.copy(), fp.geometry, fp.igeometry, -np.ones(K, np.int64),
                  np.zeros(K, np.int64), np.zeros((K, n)), np.zeros(K), y_full, 0, np.zeros(n + 2 * K),
                  np.zeros(2 * n, np.int64))
    np.testing.assert_array_equal(ids, full[0])
    np.testing.assert_array_equal(H[0], full[1][0])
    assert h[0] == full[2][0] and np.isnan(H[1:]).all() and np.isnan(h[1:]).all()
    np.testing.assert_array_equal(y_ws, y_full)

    ocp = robot_problem("A", "realtime")
    ctrl = RTIController(ocp, compiled=compiled)
    x = np.array([0.05, 0.0, 0.02, 0.0])
    ctrl.reset(x)
    for _ in range(ocp.N + 3):  # past the rehearsed steps
        u = ctrl.step(x)
        x_next = np.empty(4)
        ocp.model.kernels.rk4_simulate(x, u, ocp.model.p, ocp.h, ocp.M, x_next)
        x = x_next
    ctrl.feedback(x)
    ctrl.prepare()
    assert ocp.terminal.level(ocp.model, ctrl.xs[-1]) < 0.99 * ocp.terminal.alpha
    assert np.all(ctrl.h_poly[1:] == 1e30) and np.all(ctrl.H_poly[1:] == 0.0)  # relaxed: free, zero normals
    assert np.all(ctrl.facet_ids == -1)
    w = fp.whiten(ctrl._yN)
    H1, h1 = _half_space_row(fp, w / np.linalg.norm(w), ctrl._yN, ctrl._JN, ctrl.xs[-1])
    np.testing.assert_allclose(ctrl.H_poly[0], H1, rtol=0, atol=1e-13)
    assert abs(ctrl.h_poly[0] - h1) < 1e-12 * max(1.0, abs(h1))


def _half_space_row(fp, d, y, J, xbar):
    """The half-space d' S Phi <= c of the unit direction d (n,) linearised at xbar, d' S (y + J (x - xbar))
    <= c with Phi(xbar) = y, Jacobian J, as a unit-normal row (H (nx,), h), numpy."""
    wv = fp.S @ d
    normal = J.T @ wv
    nrm = np.linalg.norm(normal)
    return normal / nrm, (fp.offset - wv @ (y - J @ xbar)) / nrm


def test_radial_row_is_the_half_space_of_its_own_direction():
    """radial_row (a relaxing step's one row), from the terminal cost E = alpha |S y|^2 and its gradient
    dE = 2 J' P y: the half-space of w^ = S y / |S y| at the covering offset linearised in x (numpy, from
    y and J), no grid facet carried (ids -1), the terminal duals left as they are (relax_far_facets moves
    them onto the first row, test above), and the count of nonzero duals of rows that held a facet; at
    random outputs, Jacobians and duals.  At a fixed point (x = xbar) the row holds exactly when |S y| <=
    c.  A gradient of length below 1e-12 gives an inert row (normal 0, offset (2 c sqrt(alpha E) - 2 E) /
    1e-12)."""
    d = terminal_design("A")
    fp = fine_polytope(d.P, d.alpha)
    n, K, P, alpha = fp.n, fp.carried, d.P, d.alpha
    rng = np.random.default_rng(7)
    for trial in range(200):
        y, J, xbar = rng.normal(size=n) * 0.5, np.eye(n) + 0.3 * rng.normal(size=(n, n)), rng.normal(size=n)
        E, dE = float(y @ P @ y), 2.0 * J.T @ P @ y
        y_ids = np.where(rng.random(K) < 0.5, -1, rng.integers(0, fp.facets, K)) if trial % 2 else np.full(K, -1)
        y_ws = np.r_[rng.normal(size=2), np.where(rng.random(K) < 0.5, 0.0, rng.normal(size=K))]
        duals = y_ws.copy()
        ids, H, h = np.zeros(K, np.int64), np.full((1, n), np.nan), np.full(1, np.nan)
        lost = radial_row(E, dE, xbar, alpha, fp.offset, y_ids, ids, H, h, y_ws, 2)
        w = fp.whiten(y)
        H1, h1 = _half_space_row(fp, w / np.linalg.norm(w), y, J, xbar)
        np.testing.assert_allclose(H[0], H1, rtol=0, atol=1e-12)
        assert h[0] == pytest.approx(h1, rel=1e-11, abs=1e-11)
        assert (H[0] @ xbar <= h[0]) == (np.linalg.norm(w) <= fp.offset)
        assert np.all(ids == -1)
        np.testing.assert_array_equal(y_ws, duals)
        assert lost == np.count_nonzero((duals[2:] != 0.0) & (y_ids >= 0))
    ids, H, h = np.zeros(K, np.int64), np.full((1, n), np.nan), np.full(1, np.nan)
    E = 1e-30
    radial_row(E, np.full(n, 1e-14), np.zeros(n), alpha, fp.offset, np.full(K, -1), ids, H, h, np.zeros(K), 0)
    np.testing.assert_allclose(H[0], 1e-2, rtol=1e-15)
    assert h[0] == pytest.approx((2 * fp.offset * math.sqrt(alpha * E) - 2 * E) / 1e-12, rel=1e-14)
    # a rehearsed step carries the rehearsal's facets only where that step carried facets
    assert not carries_rehearsal(ids)
    assert carries_rehearsal(carried_at(fp, xbar)[0])


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="carried"):
        fine_polytope(np.eye(4), 1.0, carried=3)
    with pytest.raises(ValueError, match="level"):
        fine_polytope(np.eye(4), 1.0, level=1.0)
    with pytest.raises(ValueError, match="P"):
        fine_polytope(np.ones((4, 4)), 1.0)
    with pytest.raises(ValueError, match="alpha"):
        fine_polytope(np.eye(4), -1.0)
    with pytest.raises(ValueError, match="terminal"):
        RTIController(robot_problem("A", "realtime"), terminal="circle")
    with pytest.raises(ValueError, match="terminal"):
        RTIController(robot_problem("A", "realtime"), terminal=fine_polytope(np.eye(3), 1.0))


# -- closed-loop and start-up targets -------------------------------------------------------------
def closed_loop_targets(controller, config, index, **rti_options):
    """One closed loop (10 s) of the default RTI and of the reference NLP: the RTI's every QP solved,
    every plan's terminal node inside the ellipsoid, cost within 1 % of the NLP's."""
    ocp = robot_problem(controller, config)
    ctrl = RTIController(ocp, **rti_options)
    res = simulate(ctrl, ocp, STATES[index], 10.0)
    ref = simulate(NLPController(ocp, tol=CL_NLP_TOL), ocp, STATES[index], 10.0)
    assert np.all(ctrl.records.view("status") == SOLVED)
    levels = ctrl.terminal_levels() / ocp.terminal.alpha
    gap = res.cost / ref.cost - 1.0
    print(f"\n[closed loop] {controller}-{config} state {index + 1}: RTI {res.cost:.6f} NLP {ref.cost:.6f} "
          f"gap {100 * gap:+.3f} % max E/alpha {levels.max():.8f}")
    assert levels.max() <= LEVEL_TARGET
    assert abs(gap) <= COST_TARGET
    assert res.max_input_violation == 0.0 and res.max_state_violation <= 1e-3


@pytest.mark.parametrize("index", [2, 3])
def test_closed_loop_A_realtime(index):
    """The states where the terminal constraint binds longest (3 and 4): measured gaps -0.2 %, +0.1 %
    (the fixed 32-facet polytope: +0.6 %, +4.4 %)."""
    closed_loop_targets("A", "realtime", index)


def test_closed_loop_B_paper_state_3():
    closed_loop_targets("B", "paper", 2)


def test_closed_loop_with_presolve():
    closed_loop_targets("A", "paper", 3, presolve=True)


@pytest.mark.slow
@pytest.mark.parametrize("index", range(4))
@pytest.mark.parametrize("case", ["A-realtime", "A-paper", "B-paper"])
def test_closed_loop_matrix(case, index):
    closed_loop_targets(*case.split("-"), index)


@pytest.mark.parametrize("config", ["paper", "realtime"])
def test_startup_plan_within_one_percent_of_the_ellipsoid_optimum(config):
    """Controller A at T_p = 1 s, all four Table 1 states (state 4 needs 99.3 % of alpha in its
    direction): the converged start-up plan, its inputs rolled out by RK4, costs within 1 % of the NLP
    optimum with the exact ellipsoid (tol 1e-10); no slack; its terminal node inside the ellipsoid.
    Measured: +0.01 % .. +0.04 %."""
    ocp = robot_problem("A", config)
    for i, x0 in enumerate(STATES):
        ctrl = RTIController(ocp)
        rep = ctrl.reset(x0)
        assert rep.converged
        ref = solve_nlp(ocp, x0, tol=1e-10)
        prob = ShootingProblem(ocp, x0)
        prob.evaluate(ctrl.us)
        gap = prob.cost / ref.cost - 1.0
        print(f"\n[start-up] A-{config} state {i + 1}: RTI {prob.cost:.6f} NLP {ref.cost:.6f} gap {100 * gap:+.4f} %")
        assert 0.0 <= gap <= COST_TARGET  # inner: the polytope's optimum can only cost more (up to the NLP's tol)
        assert ctrl._slack <= 1e-6
        assert ocp.terminal.level(ocp.model, ctrl.xs[-1]) <= ocp.terminal.alpha * LEVEL_TARGET


def test_first_feedback_after_reset_costs_what_the_ellipsoid_does():
    """A-realtime, all four Table 1 states: the first feedback after reset(x0), at x0, converges within
    one termination check (3 ADMM iterations, OSQP checks every 3rd) more than the linearised
    ellipsoid's, whose start-up ends on its exact fixed point (measured: 3 for both on every state;
    the polytope took 12, 9, 69, 75 while its start-up's QPs were only ADMM-accurate)."""
    ocp = robot_problem("A", "realtime")
    interval = RTIController(ocp, terminal="ellipsoid").solver.settings["check_termination"]
    first = {}
    for terminal in ("ellipsoid", "polytope"):
        ctrl = RTIController(ocp, terminal=terminal)
        first[terminal] = []
        for x0 in STATES:
            assert ctrl.reset(x0).converged
            ctrl.step(x0)
            first[terminal].append(int(ctrl.records.view("iterations")[0]))
    print(f"\n[first feedback] iterations ellipsoid {first['ellipsoid']} polytope {first['polytope']}")
    for e, p in zip(first["ellipsoid"], first["polytope"]):
        assert p <= e + interval


def test_another_model_pendulum_controller_B():
    """The same default on the cart-pendulum with controller B (design_B, kappa half the LQR's slowest
    rate, delta 0.1 s, N = 10) from a state far outside Omega (E = 162 alpha): every QP solved, every plan
    inside the ellipsoid, the start-up plan within 1 % of the exact-ellipsoid optimum, and the closed
    loop (5 s) within 1 % of the reference NLP's: measured +0.03 % with the start-up rehearsal's two
    converged steps (rti_qih.rti, "Start-up rehearsal"), +1.59 % without them (+1.60 % with no rehearsal):
    the gap was the first two shifted steps' single QP (their terminal multipliers 256 -> 85 -> 37),
    where the inner terminal set keeps the plan on the boundary and the one Gauss-Newton step falls
    short of the moving optimum."""
    m = cart_pendulum.model()
    A, B = m.jacobians(np.zeros(4), np.zeros(1))
    K, _ = T.lqr_gain(A, B, np.eye(4), np.eye(1))
    design = T.design_B(m, np.eye(4), np.eye(1), -0.5 * np.max(np.linalg.eigvals(A + B @ K).real))
    ocp = make_ocp(m, design, 0.1, 0.01, 10)
    x0 = np.array([0.5, 0.3, 0.0, 0.0])
    ctrl = RTIController(ocp)
    assert ctrl.layout.nf == DEFAULT_CARRIED
    ctrl.reset(x0)
    prob = ShootingProblem(ocp, x0)
    prob.evaluate(ctrl.us)
    ref = solve_nlp(ocp, x0, tol=1e-10)
    assert abs(prob.cost / ref.cost - 1.0) <= COST_TARGET
    res = simulate(ctrl, ocp, x0, 5.0)
    assert np.all(ctrl.records.view("status") == SOLVED)
    assert np.max(ctrl.terminal_levels()) <= design.alpha * LEVEL_TARGET
    ref = simulate(NLPController(ocp, tol=CL_NLP_TOL), ocp, x0, 5.0)
    gap = res.cost / ref.cost - 1.0
    print(f"\n[closed loop] pendulum B: RTI {res.cost:.6f} NLP {ref.cost:.6f} gap {100 * gap:+.3f} %")
    assert abs(gap) <= COST_TARGET


def test_inside_by_model_is_the_linearised_level_and_spares_only_a_check_that_would_not_act():
    """inside_by_model (the check's shortcut): at a real-time linearisation point (A-realtime, terminal
    level below alpha), for terminal steps from deep inside to well outside the ellipsoid, it holds
    exactly when the linearised level |S (ybar + J dx)|^2 (numpy) is at most 1 (away from 1 by more
    than round-off), and whenever it holds check_solution returns 0 and leaves the solution as it was."""
    ocp = robot_problem("A", "realtime")
    ctrl = RTIController(ocp, compiled=False)
    x = np.array([0.05, 0.0, 0.02, 0.0])
    ctrl.reset(x)
    ctrl.prepare()
    fp, lay, N = ctrl.fine, ctrl.layout, ocp.N
    c0, D = N * lay.nw, ctrl.scaling.D
    ybar, J, xbar = ctrl._yN.copy(), ctrl._JN.copy(), ctrl.xs[N].copy()
    rng = np.random.default_rng(3)
    held = 0
    a = fp.S @ ybar
    for trial in range(400):
        dx = rng.normal(size=4) * 10.0 ** rng.uniform(-3, 0.5)
        if trial % 2:  # a step to a level just inside or outside: |a + t b|^2 = target along dx
            b, target = fp.S @ J @ dx, rng.uniform(0.95, 1.05)
            dx *= (-a @ b + np.sqrt((a @ b) ** 2 - (b @ b) * (a @ a - target))) / (b @ b)
        zhat = rng.normal(size=lay.n)
        zhat[c0:c0 + 4] = dx / D[c0:c0 + 4]
        level = float(np.sum((fp.S @ (ybar + J @ dx)) ** 2))
        inside = inside_by_model(ctrl._last_level, ctrl.dE, ctrl.HE, ocp.terminal.alpha, zhat, D, c0)
        if abs(level - 1.0) > 1e-9:
            assert inside == (level <= 1.0), (trial, level)
        if inside:
            held += 1
            before = zhat.copy()
            assert check_solution(zhat, D, c0, xbar, ybar, J, fp.geometry, fp.igeometry, ctrl.facet_ids[:1],
                                  np.zeros(4), np.zeros(4), np.zeros((1, 4)), np.zeros(1), np.zeros(1, np.int64),
                                  np.zeros(fp.n + 3), np.zeros(2 * fp.n, np.int64)) == 0
            np.testing.assert_array_equal(zhat, before)
    assert 50 < held < 350  # both sides of the boundary were tried
