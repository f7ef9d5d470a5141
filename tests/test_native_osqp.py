"""The compiled RTI phases over OSQP's C API (rti_qih.rti_phases, rti_qih.osqp_native) against the
Python implementation over OSQP's Python API; the ABI check and its fallback; no per-step allocation."""
import tracemalloc

import numpy as np
import osqp
import pytest
from numba.core.runtime import _nrt_python as nrt

from rti_qih import osqp_native
from rti_qih.models import cart_pendulum, chen_allgower, robot_arm_cart
from rti_qih.ocp import make_ocp
from rti_qih.robot_example import robot_problem, terminal_polytope
from rti_qih.rti import RTIController
from rti_qih import terminal as T

STATES = robot_arm_cart.table1_states()
RECORDS = ("status", "osqp_status", "iterations", "slack", "projection", "plan_xN", "slack_l1", "presolve_iterations",
           "predicted")
native = pytest.mark.skipif(osqp_native.abi_problem() is not None,
                            reason=f"OSQP's C API not usable here: {osqp_native.abi_problem()}")


def _plant(ocp, x, u):
    out = np.empty_like(x)
    ocp.model.kernels.rk4_simulate(x, u, ocp.model.p, ocp.delta / 40, 40, out)
    return out


def _lockstep(ocp, x0s, steps, presolve=False, events=None, split=False, polytope=None):
    """Both implementations, fed the same state each step (the plant driven by the compiled one's input),
    from a start-up at each x0; events(k, ctrl, x) -> x runs before step k on both.  Asserts the inputs
    are the same bit for bit; returns the two controllers (records of the last start)."""
    c = RTIController(ocp, polytope, presolve=presolve, compiled=True)
    p = RTIController(ocp, polytope, presolve=presolve, compiled=False)
    assert c.compiled and not p.compiled
    for x0 in x0s:
        x = np.array(x0, dtype=float)
        rc, rp = c.reset(x), p.reset(x)
        assert (rc.iterations, rc.qp_iterations, rc.step_norm) == (rp.iterations, rp.qp_iterations, rp.step_norm)
        if split:
            c.prepare(), p.prepare()
        for k in range(steps):
            if events is not None:
                x = events(k, c, x)
                events(k, p, x)
            if split:
                uc, up = c.feedback(x), p.feedback(x)
                c.prepare(), p.prepare()
            else:
                uc, up = c.step(x), p.step(x)
            np.testing.assert_array_equal(uc, up, err_msg=f"input at step {k} from {x0}")
            np.testing.assert_array_equal(c.facet_ids, p.facet_ids, err_msg=f"carried facets at step {k}")
            np.testing.assert_array_equal(c._y_facet_ids, p._y_facet_ids, err_msg=f"facets of the duals, step {k}")
            x = _plant(ocp, x, uc)
        for name in RECORDS:
            np.testing.assert_array_equal(c.records.view(name), p.records.view(name), err_msg=name)
        assert c.warm_state()["rho"] == p.warm_state()["rho"]
        assert (c._mu, c._reselections, c._same_facets) == (p._mu, p._reselections, p._same_facets)
    return c, p


@native
@pytest.mark.parametrize("controller, config, steps", [("A", "realtime", 30), ("A", "paper", 40), ("B", "paper", 40)])
@pytest.mark.parametrize("presolve", [False, True])
def test_table1_loops_identical(controller, config, steps, presolve):
    """The four Table 1 closed loops in sequence on one controller pair (rho carried across the
    start-ups): the same inputs, statuses, ADMM and presolve iterations, slacks and plans, bit for bit."""
    c, _ = _lockstep(robot_problem(controller, config), STATES, steps, presolve=presolve, split=presolve)
    assert np.all(c.records.view("status") == 1)
    if presolve:  # the identity covers the tangential predictor's path (rti_qih.predictor) and its fallback
        assert c.records.view("predicted").mean() > 0.5


@native
@pytest.mark.parametrize("controller, config, states, steps, presolve", [
    ("A", "realtime", STATES, 30, False), ("A", "realtime", STATES, 30, True), ("B", "paper", STATES[:1], 40, False)])
def test_fine_polytope_loops_identical(controller, config, states, steps, presolve):
    """The default terminal set (the fine polytope: facet selection, solution check and reselection,
    projection, facet-wise dual carry) compiled against Python on the Table 1 loops: the same inputs,
    statuses, iterations, carried facets and plans, bit for bit; A-realtime reselects within steps."""
    c, p = _lockstep(robot_problem(controller, config), states, steps, presolve=presolve, split=presolve,
                     polytope="polytope")
    assert c.fine is not None and np.all(c.records.view("status") == 1)
    assert c._reselections > 0 or controller != "A"
    assert not presolve or 0.5 < c.records.view("predicted").mean() < 1.0


def test_default_controller_is_compiled():
    assert RTIController(robot_problem("A", "realtime")).compiled == (osqp_native.abi_problem() is None)


@native
def test_polytope_terminal_set_identical():
    c, _ = _lockstep(robot_problem("A", "realtime"), STATES[2:], 20, polytope=terminal_polytope("A"))
    assert np.all(c.records.view("status") == 1)


@native
def test_model_without_path_constraints_identical():
    """nh = 0 (Chen and Allgower's example): zero-size path arrays in the workspace."""
    model = chen_allgower.model()
    ocp = make_ocp(model, T.design_B(model, chen_allgower.Q, chen_allgower.R, chen_allgower.KAPPA), 0.1, 0.02, 15)
    assert model.nh == 0
    for presolve, terminal in ((False, None), (True, None), (False, "polytope"), (True, "polytope")):
        c, _ = _lockstep(ocp, [np.array([0.4, -0.5])], 20, presolve=presolve, polytope=terminal)
        assert np.all(c.records.view("status") == 1)


@native
def test_pendulum_identical():
    model = cart_pendulum.model()
    A, B = model.jacobians(np.zeros(4), np.zeros(1))
    K, _ = T.lqr_gain(A, B, np.eye(4), np.eye(1))
    design = T.design_B(model, np.eye(4), np.eye(1), -0.5 * np.max(np.linalg.eigvals(A + B @ K).real))
    ocp = make_ocp(model, design, delta=0.1, h=0.02, N=10)
    for presolve, terminal in ((False, None), (True, None), (False, "polytope"), (True, "polytope")):
        c, _ = _lockstep(ocp, [np.array([0.1, 0.15, 0.0, 0.0])], 30, presolve=presolve, polytope=terminal)
        assert np.all(c.records.view("status") == 1)


@native
@pytest.mark.parametrize("terminal", [None, "polytope"])
@pytest.mark.parametrize("presolve", [False, True])
def test_recovery_and_restart_identical(presolve, terminal):
    """A start beyond the phi bound (recovery weights, then back to the exact ones) and a state pushed
    beyond it mid-run (A-realtime: the restart from the terminal law)."""
    ocp = robot_problem("A", "realtime")
    beyond = robot_arm_cart.to_deviation(np.array([280.0, 0.0, 0.635, 0.0]))
    c, _ = _lockstep(ocp, [beyond], 15, presolve=presolve, polytope=terminal)
    w = c.records.view("slack_l1")
    assert w[0] == ocp.recovery_slack_l1 and w[-1] == ocp.slack_l1

    def kick(k, ctrl, x):
        return robot_arm_cart.to_deviation(np.array([290.0, 0.0, 0.635, 0.0])) if k == 5 else x

    c, _ = _lockstep(ocp, [STATES[0]], 15, presolve=presolve, events=kick, polytope=terminal)
    assert c.records.status_names()[5] == "fallback_terminal_law"  # the kicked step restarts the plan
    assert c.records.view("slack_l1")[5] == ocp.recovery_slack_l1  # at the recovery weights


@native
@pytest.mark.parametrize("setting", [{"max_iter": 2}, {"time_limit": 1e-9}])
def test_forced_fallbacks_identical(setting):
    """Steps 3-5 with an iteration cap (max_iter_reached: the recovery weights follow) or a time limit
    (kept weights): the same fallbacks, then the same recovery."""
    ocp = robot_problem("A", "realtime")
    good = {"max_iter": 4000, "time_limit": 1e10}

    def fail(k, ctrl, x):
        if k in (3, 6):
            ctrl.solver.update_settings(**(setting if k == 3 else {key: good[key] for key in setting}))
        return x

    c, _ = _lockstep(ocp, [STATES[2]], 12, events=fail)
    names = c.records.status_names()
    assert names[3:6] == ["fallback_shifted_plan"] * 3 and names[6:] == ["solved"] * 6


@native
def test_nan_and_bad_state_rejected_on_the_compiled_path():
    ctrl = RTIController(robot_problem("A", "realtime"))
    ctrl.reset(STATES[0])
    for bad, match in ((np.array([np.nan, 0, 0, 0]), "finite"), (np.zeros(3), "shape"), ("x", "x")):
        with pytest.raises((ValueError, TypeError), match=match):
            ctrl.step(bad)
    u = ctrl.step([float(v) for v in STATES[0]])  # a list goes through the slow path
    assert u.shape == (2,) and ctrl.records.count == 1


# -- the ABI check ------------------------------------------------------------------------------
@native
def test_abi_check_detects_layout_mismatches(monkeypatch):
    header = osqp_native.read_header()
    assert osqp_native.abi_problem(header) is None
    swapped = header.replace("  OSQPFloat sigma;", "  OSQPFloat @;").replace("  OSQPFloat alpha;", "  OSQPFloat sigma;")
    assert "OSQPSettings.alpha" in osqp_native.abi_problem(swapped.replace("@", "alpha"))
    shorter = header.replace("  OSQPInt   polish_refine_iter;", "")
    assert "past the end of OSQPSettings" in osqp_native.abi_problem(shorter)
    assert "OSQPInfo" in osqp_native.abi_problem(header.replace("OSQPInt   iter;", "OSQPFloat iter;"))
    monkeypatch.setattr(osqp.ext_builtin, "OSQP_USE_LONG", 1)
    assert "OSQP_USE_LONG=1" in osqp_native.abi_problem(header)


def test_abi_mismatch_falls_back_to_the_python_api_with_a_warning(monkeypatch):
    monkeypatch.setattr(osqp_native, "abi_problem", lambda header=None: "OSQPSettings.rho: simulated mismatch")
    ocp = robot_problem("A", "realtime")
    with pytest.warns(RuntimeWarning, match=r"OSQP's C API not usable \(OSQPSettings.rho: simulated mismatch\)"):
        ctrl = RTIController(ocp)
    assert not ctrl.compiled
    ctrl.reset(STATES[0])
    u = ctrl.step(STATES[0])
    assert ctrl.records.status_names() == ["solved"] and np.all((u >= ocp.u_min) & (u <= ocp.u_max))
    with pytest.raises(RuntimeError, match="simulated mismatch"):
        RTIController(ocp, compiled=True)


# -- allocation ---------------------------------------------------------------------------------
@native
@pytest.mark.parametrize("terminal, presolve", [("ellipsoid", False), ("polytope", False), ("polytope", True)])
def test_no_per_step_allocation_and_complete_records(terminal, presolve):
    """1000 steps (A-realtime, the four Table 1 states in turn, 250 steps each, split into prepare and
    feedback; the ellipsoid row and the fine polytope, the latter also with presolve and its predictor): no allocation in the compiled phases (Numba's NRT statistics, model kernels included),
    no Python memory kept per step (tracemalloc: growth over the last 800 steps below one byte per
    step), and every step recorded."""
    ocp = robot_problem("A", "realtime")
    ctrl = RTIController(ocp, terminal, record_capacity=1000, presolve=presolve)
    assert ctrl.compiled
    ctrl.reset(STATES[0])
    ctrl.step(STATES[0])
    ctrl.records.clear()
    x = STATES[0].copy()
    allocations = 0
    tracemalloc.start()
    for k in range(1000):
        if k % 250 == 0:
            x = STATES[k // 250].copy()
        if k == 200:
            kept, _ = tracemalloc.get_traced_memory()
        allocations += _nrt_allocations(ctrl.prepare)
        allocations += _nrt_allocations(lambda: ctrl.feedback(x))
        x = _plant(ocp, x, ctrl.u_apply)
    growth = tracemalloc.get_traced_memory()[0] - kept
    tracemalloc.stop()
    assert allocations == 0
    assert growth < 800  # bytes
    rec = ctrl.records
    assert rec.count == 1000
    admm = rec.view("predicted") == 0  # the predictor's steps run no ADMM (presolve)
    assert admm.all() or (presolve and 0.5 < 1.0 - admm.mean() < 1.0)
    for name in ("prepare_ns", "feedback_ns"):
        assert np.all(rec.view(name) > 0), name
    for name in ("osqp_solve_ns", "iterations"):
        assert np.all(rec.view(name)[admm] > 0) and np.all(rec.view(name)[~admm] == 0), name
    status = rec.view("status")
    unsolved = np.nonzero(status != 1)[0]  # the fine polytope: the shifted plan just after a jump to a new state
    assert np.all(unsolved % 250 <= 2) and np.all(status[unsolved] == -1) and len(unsolved) <= (0 if terminal ==
                                                                                              "ellipsoid" else 4)
    assert np.all(np.isfinite(rec.view("plan_xN")))
    np.testing.assert_array_equal(rec.view("plan_xN")[-1], ctrl.xs[-1])


def _nrt_allocations(fn) -> int:
    """NRT allocations made while fn() runs (statistics switched on for the call)."""
    enabled = nrt.memsys_stats_enabled()
    nrt.memsys_enable_stats()
    before = nrt.memsys_get_stats_alloc()
    fn()
    n = nrt.memsys_get_stats_alloc() - before
    if not enabled:
        nrt.memsys_disable_stats()
    return n
