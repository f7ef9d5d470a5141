"""The RTI controller in closed loop, its start-up SQP, fallbacks and argument checks."""
import numpy as np
import pytest

from rti_qih.closed_loop import simulate
from rti_qih.models import robot_arm_cart
from rti_qih.osqp_solver import REALTIME_SETTINGS, SOLVED
from rti_qih.robot_example import robot_problem, terminal_polytope
from rti_qih.qp import OSQP_INFTY
from rti_qih.rti import RTIController, StepRecords

STATES = robot_arm_cart.table1_states()

#: The slowest closed-loop mode of controller A's terminal law: v = K z on the double integrator
#: of the arm, zdd = (K1 z + K2 zd) / (J + m r_s^2) has roots -0.508 +- 0.45j, so |x| decays like
#: exp(-0.508 t) and is ~1.5e-2 at 10 s from ~1 at 1.5 s.  The exact NMPC (reference NLP) ends at
#: the same size; |x(10 s)| < 1e-2 is not reachable with the paper's weights (25).  B's closed
#: loop is faster (its P_B penalises the arm 20x more).
FINAL_STATE_BOUND = {"A": 2.5e-2, "B": 1e-2}


@pytest.fixture(scope="module", params=[("A", "realtime"), ("A", "paper"), ("B", "paper"), ("B", "realtime")],
                ids=lambda p: "-".join(p))
def closed_loops(request):
    controller, config = request.param
    ocp = robot_problem(controller, config)
    ctrl = RTIController(ocp, terminal=None)
    runs = []
    for x0 in STATES:
        result = simulate(ctrl, ocp, x0, 10.0)
        runs.append((result, ctrl.startup, ctrl.records.view("status").copy(),
                     ctrl.records.view("projection").copy()))
    return controller, ocp, runs


def test_closed_loop_respects_constraints_and_converges(closed_loops):
    """Every Table 1 state, 10 s: inputs inside U by construction (no fallback; the projection
    into U moves the QP's input by at most OSQP's primal tolerance in input units, (eps_abs +
    eps_rel max(|A z|, |z|)) / E_in with the input rows' scaling E_in = 1: ADMM meets the bound rows
    to that tolerance, and max(|A z|, |z|) reaches 19.6 on the A-paper loops; asserted: three times
    the absolute part, 3e-3 N m; measured at most 2.27e-3, B-paper, in a step of the start-up rehearsal
    whose warm start lets ADMM stop at its first check inside the tolerance), the plant's x1
    inside its bound on the fine grid up to 1e-3 rad, Omega entered before 10 s, |x(10 s)| below FINAL_STATE_BOUND, OSQP solved every
    step, start-up converged."""
    controller, ocp, runs = closed_loops
    ref = RTIController(ocp, terminal=None)
    E_in = ref.scaling.E[ref.layout.row_in:ref.layout.row_path]
    for result, startup, status, projection in runs:
        assert startup.converged
        assert np.all(status == SOLVED)
        assert result.max_input_violation == 0.0
        assert projection.max() <= 3 * REALTIME_SETTINGS["eps_abs"] / E_in.min()
        assert np.all(np.isfinite(result.u))
        assert result.max_state_violation <= 1e-3
        assert result.terminal_reached and result.terminal_time < 10.0
        assert np.abs(result.x[-1]).max() < FINAL_STATE_BOUND[controller]


def test_final_state_decays_as_the_terminal_law_predicts():
    """A-realtime from each Table 1 state: inside Omega the exact NMPC of controller A is the
    continuous-time law v = K z of (19) up to the piecewise-constant inputs, so x(10 s) is close to
    expm((A + B K) 4 s) x(6 s) of the linear system (26).  Measured: +0.26 .. +0.31 % in norm (the
    zero-order hold of the same law, a discrete-time prediction, is 14 % below: the NMPC is not
    the held law); asserted within 2 %.  A first-principles check of FINAL_STATE_BOUND."""
    from scipy.linalg import expm

    ocp = robot_problem("A", "realtime")
    A, B = ocp.model.linear_z_system()
    i6, i10 = int(round(6.0 / ocp.delta)), int(round(10.0 / ocp.delta))
    for x0 in STATES:
        result = simulate(RTIController(ocp, terminal=None), ocp, x0, 10.0)
        predicted = expm((A + B @ ocp.terminal.K) * 4.0) @ result.x[i6]
        assert np.linalg.norm(result.x[i10]) == pytest.approx(np.linalg.norm(predicted), rel=0.02)
        assert np.linalg.norm(result.x[i10]) > 1e-2  # a bound of 1e-2 (a faster controller's) is out of reach


def test_sqp_at_a_fixed_state_converges_and_is_a_fixed_point():
    """reset() iterates prepare/feedback at x0 (SQP on the QP path).  Converged to tol 1e-12: the
    plan satisfies the RK4 dynamics (defects against the plain RK4 kernel <= 1e-12; measured 9e-16)
    and a further iteration at the same state moves it by less than 1e-9 (measured 4e-11, the
    real-time OSQP's accuracy from a warm start at the solution).  Stopped after 3 SQP iterations
    the same further iteration moves the plan by more than 1e-3 (the check can fail)."""
    ocp = robot_problem("A", "paper")
    x0 = STATES[2]

    def further_move(**startup_options):
        ctrl = RTIController(ocp, terminal=None, **startup_options)
        report = ctrl.reset(x0)
        xs0, us0 = ctrl.plan
        ctrl.prepare()
        ctrl.feedback(x0)  # one more QP at the same state (the SQP's next iteration)
        xs1, us1 = ctrl.plan
        return report, xs0, us0, max(np.abs(us1 - us0).max(), np.abs(xs1 - xs0).max())

    report, xs, us, move = further_move(startup_tol=1e-12)
    assert report.converged and report.iterations < 100
    nxt = np.empty(ocp.model.nx)
    for k in range(ocp.N):
        ocp.model.kernels.rk4_simulate(xs[k], us[k], ocp.model.p, ocp.h, ocp.M, nxt)
        np.testing.assert_allclose(nxt, xs[k + 1], rtol=0, atol=1e-12)
    assert move < 1e-9
    report, _, _, move = further_move(startup_max_iterations=3)
    assert not report.converged and move > 1e-3


def test_polytopic_terminal_set_keeps_the_prediction_inside_the_polytope():
    """With the polytope (A-realtime, horizon 1.2 s, where it is feasible from every Table 1
    state), each converged start-up plan ends inside the polytope, hence inside Omega."""
    ocp = robot_problem("A", "realtime", horizon=1.2)
    poly = terminal_polytope("A")
    ctrl = RTIController(ocp, terminal=poly)
    for x0 in STATES:
        assert ctrl.reset(x0).converged
        xN = ctrl.plan[0][-1]
        assert np.all(poly.H @ xN <= poly.h + 1e-6)
        assert ocp.terminal.level(ocp.model, xN) <= ocp.terminal.alpha


def test_solver_failure_falls_back_to_the_shifted_plan_and_recovers():
    """max_iter=1 makes OSQP stop unconverged: the step applies the shifted previous plan (finite,
    inside U), records the fallback, and the next step with normal settings is solved.  No start-up
    rehearsal (its first steps are prepared on its plans, its warm starts pass OSQP's test in one
    iteration)."""
    ocp = robot_problem("A", "realtime")
    ctrl = RTIController(ocp, terminal=None, rehearsal_steps=0)
    x = STATES[1]
    ctrl.reset(x)
    ctrl.step(x)
    expected = np.clip(ctrl.plan[1][1], ocp.u_min, ocp.u_max)
    ctrl.solver.update_settings(max_iter=1)
    u = ctrl.step(x)
    assert ctrl.records.status_names()[-1] == "fallback_shifted_plan"
    np.testing.assert_allclose(u, expected, rtol=0, atol=1e-12)
    assert np.all(np.isfinite(u)) and np.all(u >= ocp.u_min) and np.all(u <= ocp.u_max)
    ctrl.solver.update_settings(max_iter=4000)
    ctrl.step(x)
    assert ctrl.records.status_names()[-1] == "solved"


def test_failure_without_a_plan_falls_back_to_the_clipped_terminal_law():
    ocp = robot_problem("A", "realtime")
    ctrl = RTIController(ocp, terminal=None, osqp_settings={"max_iter": 1})
    x = STATES[2]
    ctrl.prepare()
    u = ctrl.feedback(x)
    assert ctrl.records.status_names()[-1] == "fallback_terminal_law"
    np.testing.assert_allclose(u, np.clip(ocp.terminal.law(ocp.model, x), ocp.u_min, ocp.u_max))


@pytest.mark.parametrize("x", [[np.nan, 0, 0, 0], [0, np.inf, 0, 0], [0, 0, 0], "abcd"])
def test_bad_measured_state_is_rejected(x):
    ocp = robot_problem("A", "realtime")
    ctrl = RTIController(ocp, terminal=None)
    ctrl.reset(STATES[0])
    ctrl.prepare()
    with pytest.raises((ValueError, TypeError), match="x"):
        ctrl.feedback(x)
    with pytest.raises((ValueError, TypeError), match="x0"):
        ctrl.reset(x)


@pytest.mark.parametrize("config, path_rows", [("realtime", "critical"), ("paper", "critical"), ("realtime", "all")])
def test_startup_matches_the_nlp_where_the_state_bound_is_active(config, path_rows):
    """From (phi, phi', r, r') = (255 deg, 1.2, 0.635, 0) the arm runs into phi = 270 deg; with
    T_p = 2 s the optimal plan rides the bound at interior grid points.  The converged start-up with
    one path row per interval at its critical grid point, or with a row per grid point
    (path_rows="all"), reaches the reference NLP optimum (which constrains every grid point): cost to 1e-8 relative, inputs to 1e-5 of the bound range, and the
    largest |x1| on the grid equals 135 deg to 1e-6 rad (the bound is active, not merely respected)."""
    from rti_qih.nlp import solve_nlp

    ocp = robot_problem("A", config, horizon=2.0)
    x0 = robot_arm_cart.to_deviation([255.0, 1.2, 0.635, 0.0])
    ref = solve_nlp(ocp, x0, tol=1e-12)
    assert ref.status == "optimal"
    ctrl = RTIController(ocp, terminal=None, path_rows=path_rows)
    assert ctrl.reset(x0).converged
    xs, us = ctrl.plan
    cost = ctrl.lin.evaluate(xs, us, ocp.h) + ocp.terminal.level(ocp.model, xs[-1])
    assert abs(cost - ref.cost) <= 1e-8 * ref.cost
    assert np.abs(us - ref.u).max() <= 1e-5 * 40.0
    assert abs(np.abs(ctrl.lin.hsub).max() - robot_arm_cart.X1_MAX) < 1e-6


def test_startup_retries_a_qp_that_adaptive_rho_does_not_solve():
    """Start-up QP settings with a fixed rho = 1e-4 (far below what these QPs need) and 1000
    iterations: OSQP does not solve some of the start-up QPs (A-paper, Table 1 state 1); each is
    retried with the fixed rho values of RTIOptions.startup_retry_rho, the report counts the retries, and
    the start-up converges to the optimum of the default start-up.  Without the retry the same
    start-up stops unconverged at its first unsolved QP."""
    ocp = robot_problem("A", "paper")
    ctrl = RTIController(ocp, terminal=None,
                         startup_osqp_settings={"adaptive_rho": False, "rho": 1e-4, "max_iter": 1000})
    report = ctrl.reset(STATES[0])
    assert report.qp_retries >= 1
    assert report.converged
    reference = RTIController(ocp, terminal=None)
    assert reference.reset(STATES[0]).converged
    np.testing.assert_allclose(ctrl.plan[1], reference.plan[1], rtol=0, atol=1e-5 * 40.0)
    assert ctrl.solver.current_settings(["adaptive_rho"])["adaptive_rho"] == 1  # restored after the retry


def test_presolve_feedback_takes_a_few_iterations_and_the_same_closed_loop():
    """presolve=True (A-realtime, the four Table 1 states, 10 s): every step solved, a presolve in
    every prepare, the feedback at most 3 ADMM iterations (it continues from the presolve's
    iterates, a check at every iteration), and the closed-loop cost of the default controller to
    1e-3 relative (OSQP's tolerance)."""
    ocp = robot_problem("A", "realtime")
    for x0 in STATES:  # the linearised ellipsoid: the fine polytope's vertices take up to 16 (docs/polytope.md)
        ref = simulate(RTIController(ocp, terminal="ellipsoid"), ocp, x0, 10.0)
        ctrl = RTIController(ocp, terminal="ellipsoid", presolve=True)
        res = simulate(ctrl, ocp, x0, 10.0)
        assert np.all(ctrl.records.view("status") == SOLVED)
        assert np.all(ctrl.records.view("presolve_iterations") > 0)
        assert ctrl.records.view("iterations").max() <= 3
        assert abs(res.cost - ref.cost) <= 1e-3 * ref.cost
        assert res.max_input_violation == 0.0 and res.max_state_violation <= 1e-3


def test_path_rows_all_closed_loop_matches_the_critical_rows():
    """path_rows="all" (a path row at every grid point) through reset and 10 s closed loops from
    the Table 1 states, A-realtime: every step solved, U kept, X to 1e-3 rad, Omega entered, and
    the closed loop of the default critical rows reproduced (the same constraint (6c) at the
    fixed point): cost to 1e-4 relative, inputs to 2.5e-4 of the bound range, 1e-2 N m (measured
    1.9e-6 and 1.1e-4: the first shifted step, where each QP is solved to OSQP's primal tolerance
    eps_abs + eps_rel max(|A z|, |z|), about 1e-2 there, and the two QPs differ in their rows)."""
    ocp = robot_problem("A", "realtime")
    for x0 in STATES:
        ctrl = RTIController(ocp, terminal=None, path_rows="all")
        res = simulate(ctrl, ocp, x0, 10.0)
        ref = simulate(RTIController(ocp, terminal=None), ocp, x0, 10.0)
        assert ctrl.startup.converged and ctrl.layout.G == ocp.M
        assert set(ctrl.records.status_names()) == {"solved"}
        assert res.max_input_violation == 0.0 and res.max_state_violation <= 1e-3
        assert res.terminal_reached
        assert abs(res.cost - ref.cost) <= 1e-4 * ref.cost
        assert np.abs(res.u - ref.u).max() <= 2.5e-4 * 40.0


def test_records_ring_buffer_keeps_the_last_steps_in_order():
    """StepRecords of capacity 7 over a 12-step loop hold exactly the last 7 steps of a controller
    with room for all (same loop, deterministic), in step order; terminal_levels() follows."""
    ocp = robot_problem("A", "realtime")
    small, big = RTIController(ocp, terminal=None, record_capacity=7), RTIController(ocp, terminal=None)
    simulate(small, ocp, STATES[2], 12 * ocp.delta)
    simulate(big, ocp, STATES[2], 12 * ocp.delta)
    assert small.records.count == big.records.count == 12
    for name in ("status", "iterations", "slack", "plan_xN", "projection", "slack_l1"):
        np.testing.assert_array_equal(small.records.view(name), big.records.view(name)[-7:], err_msg=name)
    assert small.records.status_names() == big.records.status_names()[-7:]
    np.testing.assert_array_equal(small.terminal_levels(), big.terminal_levels()[-7:])
    # the ring itself: 5 appends into 3 slots
    rec = StepRecords(3, 1)
    for k in range(5):
        rec.append(k, 10 * k, -1 if k % 2 else 1, 1, k, 0, 0.0, 0.0, np.array([float(k)]), 1.0, 0)
    np.testing.assert_array_equal(rec.view("iterations"), [2, 3, 4])
    np.testing.assert_array_equal(rec.view("plan_xN")[:, 0], [2.0, 3.0, 4.0])
    assert rec.status_names() == ["solved", "fallback_shifted_plan", "solved"]


def test_presolve_recovers_a_state_beyond_the_bound():
    """presolve=True from phi = 280 deg at rest (10 deg beyond X): as without the presolve
    (tests/test_reliability.py), every step solved, the recovery weight first and the exact one
    restored, back inside X within 1 s, and the feedback of the presolved steps at most 3 ADMM
    iterations once the weights are exact."""
    ocp = robot_problem("A", "realtime")
    x0 = robot_arm_cart.to_deviation([280.0, 0.0, 0.635, 0.0])
    ctrl = RTIController(ocp, presolve=True)
    res = simulate(ctrl, ocp, x0, 6.0, plant_substeps=40)
    rec = ctrl.records
    assert set(rec.status_names()) == {"solved"}
    assert res.max_input_violation == 0.0 and res.max_state_violation <= abs(x0[0]) - robot_arm_cart.X1_MAX + 1e-6
    weights = rec.view("slack_l1")
    assert weights[0] == ocp.recovery_slack_l1 and np.all(weights[-10:] == ocp.slack_l1)
    k_back = int(np.flatnonzero(np.abs(res.x[:, 0]) <= robot_arm_cart.X1_MAX)[0])
    assert k_back <= 5
    exact = weights == ocp.slack_l1
    assert np.all(rec.view("presolve_iterations")[1:] > 0)
    assert rec.view("iterations")[exact].max() <= 3
    assert res.terminal_reached


def test_a_failed_presolve_leaves_the_feedback_as_without_presolve():
    """The presolve stopped after one ADMM iteration (unsolved): the feedback solves from the
    usual warm start, the step is solved and its input is the one of a controller without the
    presolve at the same plan and state (the same QP from the same warm start).  No start-up
    rehearsal: its warm starts pass OSQP's test within one iteration."""
    ocp = robot_problem("A", "realtime")
    x = STATES[1]
    pre = RTIController(ocp, terminal="ellipsoid", presolve=True, rehearsal_steps=0)
    plain = RTIController(ocp, terminal="ellipsoid", rehearsal_steps=0)
    for c in (pre, plain):
        c.reset(x)
        c.step(x)
    nxt = np.empty(4)
    ocp.model.kernels.rk4_simulate(x, plain.u_apply, ocp.model.p, ocp.h, ocp.M, nxt)
    pre.solver.update_settings(max_iter=1)
    pre.prepare()
    pre.solver.update_settings(max_iter=REALTIME_SETTINGS["max_iter"])
    assert pre.records.count == 1 and not pre._presolved
    u = pre.feedback(nxt)
    assert pre.records.view("presolve_iterations")[-1] == 1
    assert pre.records.status_names()[-1] == "solved"
    np.testing.assert_allclose(u, plain.step(nxt), rtol=0, atol=1e-9)


@pytest.mark.parametrize("compiled", [False, True])
@pytest.mark.parametrize("terminal", ["polytope", "ellipsoid"])
def test_shift_warm_start_of_the_appended_interval_is_stationary_at_the_plan(terminal, compiled):
    """After a shift the dual warm start has zero terminal duals and satisfies the QP's stationarity
    P 0 + q + A'y = 0 in the columns of dx_N and dx_{N-1} (checked with SciPy's product of the scaled
    QP handed to OSQP); the shift's plain copy does not (measured residual O(1)).  No start-up
    rehearsal: its steps are warm-started from the rehearsal instead of the shift."""
    ocp = robot_problem("A", "realtime")
    ctrl = RTIController(ocp, terminal=terminal, compiled=compiled, rehearsal_steps=0)
    x = STATES[2]
    ctrl.reset(x)
    ctrl.step(x)
    ctrl.prepare()  # the shifted plan's QP, its warm start in y_ws
    lay = ctrl.layout
    _, A = lay.matrices()
    A.data[:] = ctrl.Ax_s
    stationarity = ctrl.q_s + A.T @ ctrl.y_ws
    N, nx = ocp.N, lay.nx
    cols = np.r_[lay.col_x(N - 1):lay.col_x(N - 1) + nx, lay.col_x(N):lay.col_x(N) + nx]
    assert np.abs(stationarity[cols]).max() <= 1e-12 * max(1.0, np.abs(ctrl.q_s).max())
    copied = ctrl.y[lay.dual_shift] * ctrl.dual_shift_ratio  # the shift's copy alone
    assert np.abs((ctrl.q_s + A.T @ copied)[cols]).max() > 1e-3


def _rows_by_meaning(nx, nu, nh, N, G, nf):
    """(kind, interval, index) of every row of the RTI QP in the documented order (rti_qih.qp):
    nx initial-state rows, N dynamics blocks of nx, N input blocks of nu, N path blocks of G nh,
    nf terminal rows, N + 1 slack rows (the terminal slack's last), from the counts alone."""
    rows = [("x0", 0, i) for i in range(nx)]
    rows += [("dyn", k, i) for k in range(N) for i in range(nx)]
    rows += [("input", k, i) for k in range(N) for i in range(nu)]
    rows += [("path", k, i) for k in range(N) for i in range(G * nh)]
    rows += [("term", 0, f) for f in range(nf)]
    rows += [("slack", k, 0) for k in range(N)] + [("slack_T", 0, 0)]
    return rows


def _shift_sources(rows, N):
    """The row of the previous QP whose dual warm-starts each row after a shift by one interval:
    interval k of the new plan is interval k + 1 of the old one (the last interval, appended,
    starts from the old last interval's); dx_0 = x is what dx_1 was, so the initial-state rows take
    the duals of the old interval 0's dynamics (which carried dx_1); the terminal rows and the
    terminal slack keep their own."""
    where = {meaning: r for r, meaning in enumerate(rows)}
    src = []
    for kind, k, i in rows:
        if kind == "x0":
            src.append(where["dyn", 0, i])
        elif kind in ("dyn", "input", "path", "slack"):
            src.append(where[kind, min(k + 1, N - 1), i])
        else:
            src.append(where[kind, k, i])
    return np.array(src)


@pytest.mark.parametrize("controller, config, terminal", [("A", "realtime", "polytope"), ("A", "realtime", "ellipsoid"),
                                                          ("B", "paper", "polytope")])
def test_dual_shift_map_moves_every_row_one_interval_forward(controller, config, terminal):
    """QPLayout.dual_shift against the map built from the rows' meaning (_shift_sources)."""
    ocp = robot_problem(controller, config)
    lay = RTIController(ocp, terminal=terminal, compiled=False).layout
    rows = _rows_by_meaning(lay.nx, lay.nu, lay.nh, ocp.N, lay.G, lay.nf)
    assert len(rows) == lay.m
    np.testing.assert_array_equal(lay.dual_shift, _shift_sources(rows, ocp.N))


@pytest.mark.parametrize("compiled", [False, True])
@pytest.mark.parametrize("terminal", ["polytope", "ellipsoid"])
def test_dual_warm_start_after_a_shift_is_the_previous_duals_one_interval_on(terminal, compiled):
    """After a step and the shifted preparation (no start-up rehearsal: the shift's warm start),
    the workspace's dual warm start y_ws is, in constraint units (the scaled duals times the row
    scaling E; OSQP's cost factor is common), the solved step's dual of the same row one interval
    later (_shift_sources) in every row outside the appended end (the terminal rows, zero, and the
    costates of its last two nodes, tested by stationarity in
    test_shift_warm_start_of_the_appended_interval_is_stationary_at_the_plan)."""
    ocp = robot_problem("A", "realtime")
    ctrl = RTIController(ocp, terminal=terminal, compiled=compiled, rehearsal_steps=0)
    x = STATES[2]
    ctrl.reset(x)
    ctrl.step(x)
    lay, E = ctrl.layout, ctrl.scaling.E
    y_before = ctrl.y.copy()
    ctrl.prepare()
    src = _shift_sources(_rows_by_meaning(lay.nx, lay.nu, lay.nh, ocp.N, lay.G, lay.nf), ocp.N)
    appended = np.zeros(lay.m, dtype=bool)
    appended[lay.row_term:lay.row_term + lay.nf] = True
    appended[lay.costate_row] = True
    expected = (E * y_before)[src]
    np.testing.assert_allclose((E * ctrl.y_ws)[~appended], expected[~appended], rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(ctrl.y_ws[lay.row_term:lay.row_term + lay.nf], 0.0)
    assert np.abs(expected[~appended]).max() > 1e-3, "coverage: the compared duals are not all zero"


@pytest.mark.parametrize("compiled", [False, True])
def test_reselected_terminal_rows_are_scaled_like_every_row(compiled):
    """The fine polytope's rows rewritten by a reselection within a step (A-realtime from the Table 1
    states, no start-up rehearsal: steps that reselect) reach OSQP in the frozen scaling of the QP
    (rti_qih.qp, "Scaling"): after each feedback, every entry of the terminal rows is
    Ahat = E A D and every finite bound uhat = E u of the rewritten unscaled row, the scaling's own D
    and E (rows without a facet keep OSQP's infinity)."""
    ocp = robot_problem("A", "realtime")
    ctrl = RTIController(ocp, terminal="polytope", compiled=compiled, rehearsal_steps=0)
    lay, D, E = ctrl.layout, ctrl.scaling.D, ctrl.scaling.E
    terminal = np.arange(lay.row_term, lay.row_term + lay.nf)
    cols = np.repeat(np.arange(lay.n), np.diff(lay.A_indptr))
    entries = np.isin(lay.A_indices, terminal)
    reselecting_steps = 0
    for x0 in STATES:
        x = x0.copy()
        ctrl.reset(x)
        for k in range(12):
            before = ctrl._reselections
            ctrl.prepare()
            u = ctrl.feedback(x)
            reselecting_steps += ctrl._reselections > before
            np.testing.assert_allclose(ctrl.Ax_s[entries], (E[lay.A_indices] * ctrl.Ax * D[cols])[entries],
                                       rtol=1e-14, atol=0, err_msg=f"terminal rows of A at step {k} from {x0}")
            bound = terminal[ctrl.u[terminal] < OSQP_INFTY]  # the others: unused rows, infinite in both
            assert bound.size >= 1 and np.all(ctrl.u_s[np.setdiff1d(terminal, bound)] >= OSQP_INFTY)
            np.testing.assert_allclose(ctrl.u_s[bound], E[bound] * ctrl.u[bound], rtol=1e-14, atol=0,
                                       err_msg=f"terminal bounds at step {k} from {x0}")
            x = _model_step(ocp, x, u)
    assert reselecting_steps >= 2, "coverage: steps that reselected facets (the rows under test) ran"


def _model_step(ocp, x, u):
    """The controller's own integrator over delta (the start-up rehearsal's plant)."""
    out = np.empty_like(x)
    ocp.model.kernels.rk4_simulate(x, u, ocp.model.p, ocp.h, ocp.M, out)
    return out


@pytest.mark.parametrize("controller, config, terminal", [("A", "realtime", "polytope"), ("A", "realtime", "ellipsoid"),
                                                          pytest.param("B", "paper", "polytope", marks=pytest.mark.slow)])
def test_startup_rehearsal_holds_the_loops_steps_on_the_model_and_restores_the_start(controller, config, terminal):
    """reset's rehearsal (no converged steps) against an unrehearsed controller run by hand on the model
    for N + 1 steps: entry k - 1 holds step k's plan, scaled duals and primal and the facets of its
    duals, bit for bit; after reset the controller's state is the unrehearsed start-up's (warm_state,
    weights, rho)."""
    ocp = robot_problem(controller, config)
    ctrl = RTIController(ocp, terminal=terminal, converged_steps=0)
    ref = RTIController(ocp, terminal=terminal, rehearsal_steps=0)
    x = STATES[3].copy()
    ctrl.reset(x), ref.reset(x)
    N = ocp.N
    assert ctrl.rehearsal_steps == N and ctrl._rehearsed == N and ref._rehearsed == 0
    a, b = ctrl.warm_state(), ref.warm_state()
    for key in ("xs", "us", "y", "slacks", "x_last", "u_last", "facet_ids"):
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert (a["mu"], a["rho"], a["weights"], a["has_plan"], a["shift_pending"], a["steps"]) == \
           (b["mu"], b["rho"], b["weights"], b["has_plan"], b["shift_pending"], b["steps"])
    assert ctrl.records.count == 0
    u = ref.step(x)
    for k in range(N):
        x = _model_step(ocp, x, u)
        u = ref.step(x)
        for name, held in (("xs", ref.xs), ("us", ref.us), ("y", ref.y), ("z", ref.z_ws), ("ids", ref._y_facet_ids)):
            np.testing.assert_array_equal(getattr(ctrl, "_reh_" + name)[k], held, err_msg=f"{name} of step {k + 1}")


@pytest.mark.parametrize("converged", [None, 0])
def test_startup_rehearsal_cuts_the_first_steps_iterations(converged):
    """A-realtime, Table 1 (plant: the model at 40 steps per sample, not the controller's 10): the
    largest ADMM iteration count of steps 1 .. N after the start-up is at most 0.4 of the unrehearsed
    one from every state (measured 6 / 6 / 6 / 6 with the default converged steps, 6 / 9 / 12 / 9
    without, against 24 / 27 / 63 / 75); without converged steps (the same QPs, other warm starts)
    the inputs differ by OSQP's tolerance only (measured 4.1e-3 of the bound range; asserted 1e-2)."""
    ocp = robot_problem("A", "realtime")
    runs = {}
    for steps in (None, 0):
        ctrl = RTIController(ocp, rehearsal_steps=steps, converged_steps=converged if steps is None else None)
        runs[steps] = []
        for x0 in STATES:
            ctrl.reset(x0)
            x, us = x0.copy(), []
            for k in range(ocp.N + 2):
                us.append(ctrl.step(x))
                out = np.empty_like(x)
                ocp.model.kernels.rk4_simulate(x, us[-1], ocp.model.p, ocp.delta / 40, 40, out)
                x = out
            assert np.all(ctrl.records.view("status") == SOLVED)
            runs[steps].append((np.array(us), ctrl.records.view("iterations")[1:ocp.N + 1].max()))
    for (u_with, its_with), (u_without, its_without) in zip(runs[None], runs[0]):
        assert its_with <= 0.4 * its_without
        assert converged is None or np.max(np.abs(u_with - u_without) / (ocp.u_max - ocp.u_min)) <= 1e-2


@pytest.mark.parametrize("controller, config", [("A", "realtime"), pytest.param("A", "paper", marks=pytest.mark.slow)])
def test_converged_rehearsal_steps_hold_the_nmpc_plans_at_the_predicted_states(controller, config):
    """The first converged_steps entries of the rehearsal are the converged start-up SQP's plans at
    the states the model predicts (an independent reset at that state gives the same plan to 1e-6),
    and the real-time steps they belong to are prepared on them (the linearisation point of step k
    is entry k - 1's plan when the plant is the model)."""
    ocp = robot_problem(controller, config)
    ctrl = RTIController(ocp)
    ref = RTIController(ocp, rehearsal_steps=0)
    x = STATES[3].copy()
    ctrl.reset(x)
    assert ctrl.converged_steps == 2 and ctrl._converged == 2 and ctrl._rehearsed == ocp.N
    for e in range(2):
        ref.reset(ctrl._reh_xs[e, 0])
        assert ref.startup.converged
        np.testing.assert_allclose(ctrl._reh_xs[e], ref.xs, rtol=0, atol=1e-6)
        np.testing.assert_allclose(ctrl._reh_us[e], ref.us, rtol=0, atol=1e-6)
    u = ctrl.step(x)
    for e in range(2):
        x = _model_step(ocp, x, u)
        ctrl.prepare()
        np.testing.assert_array_equal(ctrl.xs, ctrl._reh_xs[e])
        np.testing.assert_array_equal(ctrl.us, ctrl._reh_us[e])
        u = ctrl.feedback(x)


@pytest.mark.parametrize("bad", [-1, 1.5, True, "3"])
def test_rehearsal_steps_is_checked(bad):
    with pytest.raises(ValueError, match="rehearsal_steps"):
        RTIController(robot_problem("A", "realtime"), terminal="ellipsoid", rehearsal_steps=bad)
    with pytest.raises(ValueError, match="converged_steps"):
        RTIController(robot_problem("A", "realtime"), terminal="ellipsoid", converged_steps=bad)
    with pytest.raises(ValueError, match="converged_steps"):
        RTIController(robot_problem("A", "realtime"), terminal="ellipsoid", rehearsal_steps=1, converged_steps=2)
