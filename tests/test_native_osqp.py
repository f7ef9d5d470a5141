"""The compiled RTI phases over OSQP's C API (rti_qih.rti_phases, rti_qih.osqp_native) against the
Python implementation over OSQP's Python API; the native build (rti_qih.osqp_build) against the
wheel's extension; the ABI checks, the build's cache and the fallbacks; no per-step allocation."""
import os
import subprocess
import sys
import time
import tracemalloc
import warnings

import numpy as np
import osqp
import pytest
from numba.core.runtime import _nrt_python as nrt

from rti_qih import osqp_build, osqp_native, rti, rti_phases
from rti_qih.models import cart_pendulum, chen_allgower, robot_arm_cart
from rti_qih.ocp import make_ocp
from rti_qih.osqp_solver import TIME_LIMIT_REACHED
from rti_qih.robot_example import robot_problem, terminal_polytope
from rti_qih.rti import RTIController
from rti_qih import terminal as T
from tests.conftest import plant_after

STATES = robot_arm_cart.table1_states()
RECORDS = ("status", "osqp_status", "iterations", "slack", "projection", "plan_xN", "slack_l1", "presolve_iterations",
           "predicted")
native = pytest.mark.skipif(osqp_native.abi_problem() is not None,
                            reason=f"OSQP's C API not usable here: {osqp_native.abi_problem()}")
built = pytest.mark.skipif(osqp_native.native_problem() is not None,
                           reason=f"the native OSQP build is not usable here: {osqp_native.native_problem()}")



def _lockstep(ocp, x0s, steps, presolve=False, events=None, split=False, polytope=None, other=None,
              rehearsal_steps=None):
    """Both implementations, fed the same state each step (the plant driven by the compiled one's input),
    from a start-up at each x0; events(k, ctrl, x) -> x runs before step k on both.  Asserts the inputs
    are the same bit for bit; returns the two controllers (records of the last start).  other: the
    second controller's options (default compiled=False, the Python implementation); the first is the
    default compiled controller; rehearsal_steps: both controllers' (None: the default)."""
    c = RTIController(ocp, terminal=polytope, presolve=presolve, compiled=True, rehearsal_steps=rehearsal_steps)
    p = RTIController(ocp, terminal=polytope, presolve=presolve, rehearsal_steps=rehearsal_steps,
                      **(other or {"compiled": False}))
    assert c.compiled and p.compiled == (other is not None)
    for x0 in x0s:
        x = np.array(x0, dtype=float)
        rc, rp = c.reset(x), p.reset(x)
        assert (rc.iterations, rc.qp_iterations, rc.step_norm) == (rp.iterations, rp.qp_iterations, rp.step_norm)
        assert c._rehearsed == p._rehearsed
        for name in ("_reh_xs", "_reh_us", "_reh_y", "_reh_z", "_reh_ids"):  # the start-up rehearsal's solutions
            np.testing.assert_array_equal(getattr(c, name), getattr(p, name), err_msg=name)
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
            x = plant_after(ocp, x, uc)
        for name in RECORDS:
            np.testing.assert_array_equal(c.records.view(name), p.records.view(name), err_msg=name)
        assert np.all(c.records.view("osqp_solve_ns")[c.records.view("iterations") > 0] > 0)  # OSQP's timer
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
@pytest.mark.parametrize("controller, config, states, steps, presolve, rehearsal", [
    ("A", "realtime", STATES, 30, False, 0), ("A", "realtime", STATES, 30, True, 0),
    ("A", "realtime", STATES, 30, False, None), ("B", "paper", STATES[:1], 40, False, None)])
def test_fine_polytope_loops_identical(controller, config, states, steps, presolve, rehearsal):
    """The default terminal set (the fine polytope: facet selection, solution check and reselection,
    projection, facet-wise dual carry, the rehearsed steps' facets) compiled against Python on the
    Table 1 loops: the same inputs, statuses, iterations, carried facets and plans, bit for bit;
    without the start-up rehearsal A-realtime reselects within steps."""
    c, p = _lockstep(robot_problem(controller, config), states, steps, presolve=presolve, split=presolve,
                     polytope="polytope", rehearsal_steps=rehearsal)
    assert c.fine is not None and np.all(c.records.view("status") == 1)
    assert c._reselections > 0 or controller != "A" or rehearsal != 0
    assert c._rehearsed == (c.ocp.N if rehearsal is None else 0)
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
def test_curved_terminal_output_identical(tmp_path):
    """A user's model whose terminal output Phi(x) is not the state (its Jacobian not symmetric,
    tests/model_shapes.curved_output_spec): the compiled phases take Phi and its Jacobian from the
    terminal cost's scratch, the Python implementation evaluates them itself."""
    from rti_qih.model import Model
    from tests.model_shapes import curved_output_spec

    model = Model.from_spec(curved_output_spec(), cache_dir=tmp_path)
    ocp = make_ocp(model, T.design_A(model, np.eye(2), np.eye(1)), 0.1, 0.02, 3)
    x0 = np.array([0.9, -0.6])
    assert ocp.terminal.level(model, x0) > ocp.terminal.alpha  # the start is outside Omega: boundary steps
    for presolve in (False, True):
        c, _ = _lockstep(ocp, [x0], 30, presolve=presolve, polytope="polytope")
        assert np.all(c.records.view("status") == 1)
        assert np.any(c.terminal_levels() >= 0.99 * ocp.terminal.alpha)  # facets selected, not only radial rows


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
    (kept weights): the same fallbacks, then the same recovery.  No start-up rehearsal: its warm
    starts are solutions, which pass OSQP's test within the forced limits."""
    ocp = robot_problem("A", "realtime")
    good = {"max_iter": 4000, "time_limit": 1e10}

    def fail(k, ctrl, x):
        if k in (3, 6):
            ctrl.solver.update_settings(**(setting if k == 3 else {key: good[key] for key in setting}))
        return x

    c, _ = _lockstep(ocp, [STATES[2]], 12, events=fail, rehearsal_steps=0)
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


def _same_input(a, b, x_a, x_b, k):
    """Control step k of the controllers a and b at the states x_a and x_b: step() for odd k,
    prepare() then feedback() for even k.  Asserts the two inputs are the same bit for bit and
    returns a's."""
    if k % 2:
        u, v = a.step(x_a), b.step(x_b)
    else:
        for c in (a, b):
            c.prepare()
        u, v = a.feedback(x_a), b.feedback(x_b)
    assert np.array_equal(u, v), k
    return u


@native
def test_state_argument_borrowed_whatever_its_layout():
    """The compiled entry points read x in place (rti_phases.BorrowedVector): a strided view, a
    read-only array and a reversed view give the inputs a contiguous copy gives, split and as one
    step, and x itself is left unchanged; a float32 array is converted (slow path), not misread."""
    ocp = robot_problem("A", "realtime")
    plain, other = RTIController(ocp), RTIController(ocp)
    for c in (plain, other):
        c.reset(STATES[1])
    x = STATES[1].copy()
    for k in range(12):
        wide = np.zeros((4, 3))
        wide[:, 1] = x
        view = [wide[:, 1], x.copy(), x[::-1].copy()[::-1]][k % 3]
        if k % 3 == 1:
            view.setflags(write=False)
        kept = view.copy()
        u = _same_input(plain, other, x.copy(), view, k)
        assert np.array_equal(view, kept)
        x = plant_after(ocp, x, u)
    assert np.array_equal(plain.xs, other.xs) and other.records.count == 12
    x32 = x.astype(np.float32)
    plain.prepare()
    other.prepare()
    assert np.array_equal(other.feedback(x32), plain.feedback(x32.astype(np.float64)))


class _Vector(np.ndarray):
    """An ndarray subclass (its type is not np.ndarray)."""


@native
@pytest.mark.skipif(rti_phases.vector_abi() is None, reason="NumPy's array layout is not confirmed here")
def test_state_of_any_type_through_the_address_entries():
    """With the state taken by address (rti_phases.ObjectAddress, NumPy's layout confirmed), what is
    not exactly a 1-D float64 ndarray (an int64 or a big-endian or a float32 array, a subclass, a
    list, a tuple) goes through the checked path and gives the inputs its float64 copy gives, split
    and as one step; a column or a row matrix and a wrong size are rejected with the error naming x,
    a rejected step doing nothing when x is not a vector."""
    ocp = robot_problem("A", "realtime")
    raw, plain = RTIController(ocp, presolve=True), RTIController(ocp, presolve=True)
    assert raw._entries.raw
    for c in (raw, plain):
        c.reset(STATES[2])
    x = STATES[2].copy()
    for k in range(14):
        if k % 7 == 0:  # the int64 array's state: whole numbers (the arm 1 rad off, at rest)
            x = np.array([1.0, 0.0, 0.0, 0.0])
        given = [x.astype(np.int64), x.astype(">f8"), x.astype(np.float32), x.copy().view(_Vector), x.tolist(), tuple(x),
                 x.copy()][k % 7]
        u = _same_input(raw, plain, given, np.asarray(given, dtype=float), k)
        x = plant_after(ocp, x, u)
    assert np.array_equal(raw.xs, plain.xs) and raw.records.count == 14
    steps = raw.records.count
    for bad in (x.reshape(4, 1), x.reshape(1, 4), x[:3].copy(), np.append(x, 0.0)):
        with pytest.raises(ValueError, match="x: expected shape"):
            raw.feedback(bad)
        if bad.ndim == 2:  # not a vector: the step did nothing, not even its preparation
            shifted = raw._shift_pending
            with pytest.raises(ValueError, match="x: expected shape"):
                raw.step(bad)
            assert raw._shift_pending == shifted
    assert raw.records.count == steps


@native
def test_state_layout_check_and_its_fallback(monkeypatch):
    """rti_phases.layout_matches confirms NumPy's array layout (VECTOR_LAYOUT) on a 64-bit CPython and
    rejects a wrong one (two fields swapped, the dtype read from the base pointer, the type from the
    reference count); a layout not confirmed gives vector_abi None with a one-line warning, and then
    the entry points take a BorrowedVector checked in Python and give the same inputs bit for bit."""
    layout = rti_phases.VECTOR_LAYOUT
    if rti_phases._CPYTHON_64:
        assert rti_phases.layout_matches(layout)
        data, nd = layout[1], layout[2]
        for wrong in ((layout[0], nd, data, *layout[3:]), (*layout[:5], layout[5] - 8), (0, *layout[1:])):
            assert not rti_phases.layout_matches(wrong)
        with monkeypatch.context() as m:
            m.setattr(rti_phases, "layout_matches", lambda layout=layout: False)
            with pytest.warns(RuntimeWarning, match="array layout"):
                assert rti_phases.vector_abi.__wrapped__() is None
    ocp = robot_problem("A", "realtime")
    default = RTIController(ocp, presolve=True)
    monkeypatch.setattr(rti_phases, "vector_abi", lambda: None)
    checked = RTIController(ocp, presolve=True)
    assert not checked._entries.raw
    for c in (default, checked):
        c.reset(STATES[0])
    x = STATES[0].copy()
    for k in range(12):
        given = x.copy() if k % 3 else x.astype(np.float32)
        u = _same_input(default, checked, given, given, k)
        x = plant_after(ocp, x, u)
    for name in RECORDS:
        assert np.array_equal(default.records.view(name), checked.records.view(name), equal_nan=True), name


@native
@pytest.mark.skipif(not rti_phases.ENTRY_CLOCK, reason="perf_counter is not the C library's CLOCK_MONOTONIC here")
def test_step_is_one_compiled_call_with_both_phases_timed():
    """step() is one compiled call (rti_phases.step_at): each record's prepare_ns is this step's
    preparation, timed inside the call, and its feedback_ns the rest of the call, so the two add up to
    at most the call's time measured outside it; a subclass's own phases are still called by step()."""
    ocp = robot_problem("A", "realtime")
    ctrl = RTIController(ocp)
    assert ctrl._entries.step is not None
    ctrl.reset(STATES[2])
    x, outside = STATES[2].copy(), []
    for _ in range(20):
        t0 = time.perf_counter_ns()
        u = ctrl.step(x)
        outside.append(time.perf_counter_ns() - t0)
        x = plant_after(ocp, x, u)
    prep, fb = ctrl.records.view("prepare_ns"), ctrl.records.view("feedback_ns")
    assert np.all(prep > 0) and np.all(fb > 0)
    assert len(set(prep.tolist())) > 10  # measured at every step, not left over from a previous call
    assert np.all(prep + fb <= np.array(outside))
    # split: each entry times itself from the caller's perf_counter_ns reading (rti_phases.ENTRY_CLOCK)
    ctrl.records.clear()
    outside = []
    for _ in range(20):
        t0 = time.perf_counter_ns()
        ctrl.prepare()
        t1 = time.perf_counter_ns()
        u = ctrl.feedback(x)
        outside.append((t1 - t0, time.perf_counter_ns() - t1))
        x = plant_after(ocp, x, u)
    outside = np.array(outside)
    prep, fb = ctrl.records.view("prepare_ns"), ctrl.records.view("feedback_ns")
    assert np.all((prep > 0) & (prep <= outside[:, 0])) and np.all((fb > 0) & (fb <= outside[:, 1]))
    assert len(set(fb.tolist())) > 10

    class Counting(RTIController):
        calls = 0

        def prepare(self):
            Counting.calls += 1
            super().prepare()

    sub = Counting(ocp)
    assert sub._entries.step is None
    sub.reset(STATES[2])
    for _ in range(3):
        sub.step(STATES[2])
    assert Counting.calls == 3 and sub.records.count == 3


@native
def test_entry_points_without_the_c_clock(monkeypatch):
    """Where perf_counter is not the C library's clock (rti_phases.ENTRY_CLOCK false: the entry points
    are compiled with t0 None, their clock reads compiled out), step() makes two calls and the
    controller times the phases itself: the same inputs, every phase timed."""
    ocp = robot_problem("A", "realtime")
    timed = RTIController(ocp)
    monkeypatch.setattr(rti, "_ENTRY_CLOCK", False)
    untimed = RTIController(ocp)
    assert untimed._entries.step is None
    for c in (timed, untimed):
        c.reset(STATES[3])
    x = STATES[3].copy()
    for k in range(10):
        u = timed.step(x)
        assert np.array_equal(u, untimed.step(x))
        x = plant_after(ocp, x, u)
    for name in ("prepare_ns", "feedback_ns"):
        assert np.all(untimed.records.view(name) > 0), name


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
    """1000 steps (A-realtime, the four Table 1 states in turn, 250 steps each, alternately split into
    prepare and feedback and as one step(); the ellipsoid row and the fine polytope, the latter also
    with presolve and its predictor): no allocation in the compiled phases (Numba's NRT statistics,
    model kernels included), no Python memory kept per step (tracemalloc: growth over the last 800
    steps below one byte per step), no reference to the workspace kept by the entry points (it is
    passed by address), and every step recorded."""
    ocp = robot_problem("A", "realtime")
    ctrl = RTIController(ocp, terminal=terminal, record_capacity=1000, presolve=presolve)
    assert ctrl.compiled
    ctrl.reset(STATES[0])
    ctrl.step(STATES[0])
    ctrl.records.clear()
    references = ctrl._ws._meminfo.refcount
    x = STATES[0].copy()
    allocations = 0
    tracemalloc.start()
    for k in range(1000):
        if k % 250 == 0:
            x = STATES[k // 250].copy()
        if k == 200:
            kept, _ = tracemalloc.get_traced_memory()
        if k % 2:  # step(): one compiled call of both phases (rti_phases.step_at)
            allocations += _nrt_allocations(lambda: ctrl.step(x))
        else:
            allocations += _nrt_allocations(ctrl.prepare)
            allocations += _nrt_allocations(lambda: ctrl.feedback(x))
        x = plant_after(ocp, x, ctrl.u_apply)
    growth = tracemalloc.get_traced_memory()[0] - kept
    tracemalloc.stop()
    assert allocations == 0
    assert growth < 800  # bytes
    assert ctrl._ws._meminfo.refcount == references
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


@native
def test_feedback_output_allocated_before_the_state_arrives():
    """The compiled feedback writes its input into an array allocated by the preparation: no NumPy
    data is allocated inside feedback() (tracemalloc's NumPy domain), yet every returned input is its
    own array holding the input of its step (compared with a copy of u_apply taken at the step),
    also for two feedbacks without a preparation between, for step(), for a step after a
    preparation and for a feedback after a rejected state."""
    ocp = robot_problem("A", "realtime")
    ctrl = RTIController(ocp)
    assert ctrl.compiled
    x = STATES[1].copy()
    ctrl.reset(x)
    numpy_data = tracemalloc.DomainFilter(True, np.lib.tracemalloc_domain)
    returned, applied = [], []
    tracemalloc.start()
    for k in range(60):
        ctrl.prepare()
        before = tracemalloc.take_snapshot().filter_traces([numpy_data])
        u = ctrl.feedback(x)
        after = tracemalloc.take_snapshot().filter_traces([numpy_data])
        grown = [d for d in after.compare_to(before, "traceback") if d.count_diff > 0]
        assert not grown, f"step {k}: NumPy data allocated in feedback(): {grown[0]}"
        returned.append(u)
        applied.append(ctrl.u_apply.copy())
        x = plant_after(ocp, x, u)
    tracemalloc.stop()
    again = ctrl.feedback(x)  # no preparation since the last feedback
    returned.append(again)
    applied.append(ctrl.u_apply.copy())
    for k in range(5):
        returned.append(ctrl.step(x))
        applied.append(ctrl.u_apply.copy())
        x = plant_after(ocp, x, returned[-1])
    # the output a preparation prepared, taken by a step, then by nothing: a feedback after them
    # writes its own array; a rejected state leaves the prepared output to the next feedback
    ctrl.prepare()
    for call in (ctrl.step, ctrl.feedback):
        returned.append(call(x))
        applied.append(ctrl.u_apply.copy())
        x = plant_after(ocp, x, returned[-1])
    ctrl.prepare()
    with pytest.raises(ValueError, match="x: expected"):
        ctrl.feedback(np.full(4, np.nan))
    returned.append(ctrl.feedback(x))
    applied.append(ctrl.u_apply.copy())
    assert len({id(u) for u in returned}) == len(returned)
    assert not any(np.shares_memory(u, ctrl.u_apply) for u in returned)
    np.testing.assert_array_equal(np.array(returned), np.array(applied))
    assert np.ptp(np.array(applied)[:, 0]) > 0  # the inputs differ between steps


# -- the native build against the wheel's extension --------------------------------------------
@built
@pytest.mark.parametrize("presolve", [False, True])
def test_native_build_identical_to_the_wheel(presolve):
    """A-realtime's four Table 1 loops on the native build and on the wheel's extension (both
    compiled): the same inputs, statuses, ADMM and presolve iterations, plans and rho, bit for bit."""
    c, p = _lockstep(robot_problem("A", "realtime"), STATES, 25, presolve=presolve, split=presolve,
                     other={"osqp_backend": "wheel"})
    assert (c.osqp_backend, p.osqp_backend) == ("native", "wheel")
    assert np.all(c.records.view("status") == 1)


@built
def test_native_source_edits_keep_the_wheels_solutions_and_info():
    """The native build's edits of OSQP's sources (osqp_build.SOURCE_EDITS: no residuals after the
    first iteration, no second objective after a successful check) against the wheel's unedited
    build: A-realtime steps from each Table 1 state, solved to convergence, stopped by max_iter on a
    check iteration (3) and off it (4), and checked at every iteration; after each solve the same
    status, iterations, residuals, objective and duality gap, bit for bit, and the same inputs.  (A
    time-limit stop right after a check iteration, the case the second edit's status test keeps, has
    no deterministic reproduction.)  An edit whose text the sources do not hold is a build error."""
    ocp = robot_problem("A", "realtime")
    native_ctrl, wheel_ctrl = RTIController(ocp), RTIController(ocp, osqp_backend="wheel")
    assert (native_ctrl.osqp_backend, wheel_ctrl.osqp_backend) == ("native", "wheel")
    Info = osqp_native._STRUCTS["OSQPInfo"]

    def info(ctrl):
        i = Info.from_address(ctrl.solver.status_val.ctypes.data - Info.status_val.offset)
        return i.status_val, i.iter, i.prim_res, i.dual_res, i.obj_val, i.duality_gap

    seen = set()
    for x0 in STATES:
        x = x0.copy()
        for c in (native_ctrl, wheel_ctrl):
            c.reset(x)
        for k, setting in enumerate([{}, {"max_iter": 3}, {"max_iter": 4}, {"check_termination": 1}, {}] * 2):
            for c in (native_ctrl, wheel_ctrl):
                c.solver.update_settings(**{"max_iter": 4000, "check_termination": 3, **setting})
            u = native_ctrl.step(x)
            assert np.array_equal(u, wheel_ctrl.step(x)), (k, setting)
            assert info(native_ctrl) == info(wheel_ctrl), (k, setting)
            seen.add(info(native_ctrl)[0])
            x = plant_after(ocp, x, u)
    assert seen == {1, 2, 7}  # solved, solved inaccurate and max_iter_reached (OSQP's status values)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(osqp_build, "SOURCE_EDITS", (("osqp_api.c", "no such text", ""),))
        with pytest.raises(osqp_build.BuildError, match="osqp_api.c does not hold"):
            osqp_build._edited_sources()


@built
def test_native_time_limit_honoured():
    """OSQP's timer in the native build (native/osqp_timer.c): with a 1 ns limit every solve stops in
    its first iteration (the limit counts the preparation's matrix update too; 0 iterations reported:
    the first step's warm start, the start-up's converged solution, passes OSQP's approximate test,
    the next two end time_limit_reached with the fallback applied; without the start-up rehearsal,
    whose warm starts pass that test too); a 1 s limit changes nothing; the wheel's extension does the
    same."""
    ocp = robot_problem("A", "realtime")
    runs = {}
    for backend in ("native", "wheel"):
        ctrl = RTIController(ocp, terminal="ellipsoid", osqp_backend=backend, rehearsal_steps=0)
        assert ctrl.osqp_backend == backend
        ctrl.reset(STATES[1])
        x = STATES[1].copy()
        for k in range(6):
            ctrl.solver.set_time_limit(1e-9 if k < 3 else 1.0)
            x = plant_after(ocp, x, ctrl.step(x))
        rec = ctrl.records
        runs[backend] = [rec.status_names(), rec.view("iterations").tolist()]
        assert rec.view("osqp_status")[1:3].tolist() == [TIME_LIMIT_REACHED] * 2
        assert rec.view("iterations")[:3].tolist() == [0, 0, 0] and np.all(rec.view("iterations")[3:] > 0)
        assert rec.status_names() == ["solved"] + ["fallback_shifted_plan"] * 2 + ["solved"] * 3
        assert np.all(rec.view("osqp_solve_ns") > 0)
    assert runs["native"] == runs["wheel"]


@built
def test_native_workspace_cached_and_one_solver_per_controller():
    """A second controller of the same QP loads the cached workspace (no compilation, the file
    untouched) into memory of its own: run interleaved from two states, each gives the inputs of a
    controller run alone."""
    ocp = robot_problem("A", "realtime")
    a = RTIController(ocp, terminal="ellipsoid")
    files = {f: f.stat().st_mtime_ns for f in osqp_native._NATIVE.folder.glob("ws-*.so")}
    b = RTIController(ocp, terminal="ellipsoid")
    assert not b.solver.compiled_now and a.solver.address != b.solver.address
    assert {f: f.stat().st_mtime_ns for f in files} == files
    alone = RTIController(ocp, terminal="ellipsoid", osqp_backend="wheel")
    for ctrl, x0 in ((a, STATES[0]), (b, STATES[3])):
        ctrl.reset(x0)
    xa, xb = STATES[0].copy(), STATES[3].copy()
    ua, ub = [], []
    for k in range(8):
        ua.append(a.step(xa))
        ub.append(b.step(xb))
        xa, xb = plant_after(ocp, xa, ua[-1]), plant_after(ocp, xb, ub[-1])
    for x0, inputs in ((STATES[0], ua), (STATES[3], ub)):
        alone.reset(x0)
        x = x0.copy()
        for u in inputs:
            np.testing.assert_array_equal(alone.step(x), u)
            x = plant_after(ocp, x, u)


def test_cache_dir_from_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv(osqp_build.CACHE_ENV, str(tmp_path / "c"))
    assert osqp_build.cache_dir() == tmp_path / "c" and (tmp_path / "c").is_dir()
    monkeypatch.delenv(osqp_build.CACHE_ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "x"))
    assert osqp_build.cache_dir() == tmp_path / "x" / "rti_qih"


@built
def test_native_abi_check_detects_layout_mismatches():
    """The native library's compiled sizeof / offsetof table against the ctypes layout of a header."""
    header = osqp_native.read_header()
    assert osqp_native.native_problem(header) is None
    assert "sizeof OSQPInfo: 152 compiled, 160" in osqp_native.native_problem(
        header.replace("OSQPInt   iter;", "OSQPFloat iter;"))
    swapped = header.replace("  OSQPFloat sigma;", "  OSQPFloat @;").replace("  OSQPFloat alpha;", "  OSQPFloat sigma;")
    assert "OSQPSettings.sigma" in osqp_native.native_problem(swapped.replace("@", "alpha"))
    renamed = header.replace("OSQPFloat* x;", "OSQPFloat* xx;")
    assert "OSQPSolution.x: 0 compiled, None" in osqp_native.native_problem(renamed)


@native
def test_native_abi_mismatch_falls_back_to_the_wheel_with_a_warning(monkeypatch):
    monkeypatch.setattr(osqp_native, "native_problem", lambda header=None: "OSQPInfo.iter: simulated mismatch")
    with pytest.warns(RuntimeWarning, match=r"native OSQP build not usable \(OSQPInfo.iter: simulated mismatch\); "
                                            r"using the osqp wheel's extension"):
        ctrl = RTIController(robot_problem("A", "realtime"), terminal="ellipsoid")
    assert ctrl.compiled and ctrl.osqp_backend == "wheel"
    ctrl.reset(STATES[0])
    ctrl.step(STATES[0])
    assert ctrl.records.status_names() == ["solved"]


@built
def test_native_build_failure_falls_back_to_the_wheel_with_a_warning(monkeypatch):
    """A compiler error on the workspace (an unknown flag: a workspace not in the cache) falls back."""
    monkeypatch.setattr(osqp_build, "FLAGS", (*osqp_build.FLAGS, "-fno-such-option-rtiq"))
    with pytest.warns(RuntimeWarning, match=r"native OSQP build not usable \(compiling an OSQP workspace failed"):
        ctrl = RTIController(robot_problem("A", "realtime"), terminal="ellipsoid")
    assert ctrl.osqp_backend == "wheel"
    assert not list(osqp_native._NATIVE.folder.glob("*.tmp"))  # no partial file left


def test_no_compiler_is_a_build_error(monkeypatch, tmp_path):
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    monkeypatch.setenv(osqp_build.CACHE_ENV, str(tmp_path / "cache"))
    with pytest.raises(osqp_build.BuildError, match="no C compiler"):
        osqp_build.library("#define OSQP_EMBEDDED_MODE 2\n", {})


@native
def test_backend_selection(monkeypatch):
    ocp = robot_problem("A", "realtime")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # forcing the wheel is no fallback: no warning
        assert RTIController(ocp, terminal="ellipsoid", osqp_backend="wheel").osqp_backend == "wheel"
        monkeypatch.setenv(osqp_native.BACKEND_ENV, "wheel")
        assert RTIController(ocp, terminal="ellipsoid").osqp_backend == "wheel"
    assert RTIController(ocp, terminal="ellipsoid", compiled=False).osqp_backend == "python"
    with pytest.raises(ValueError, match="osqp_backend: expected one of"):
        RTIController(ocp, osqp_backend="cuda")
    monkeypatch.setenv(osqp_native.BACKEND_ENV, "fast")
    with pytest.raises(ValueError, match="RTI_QIH_OSQP_BACKEND: expected one of"):
        RTIController(ocp)


def test_an_explicit_native_request_warns_when_the_environment_turned_the_build_off():
    """RTI_QIH_OSQP_BACKEND=wheel skips the build for the whole process; a controller that asks for the
    native backend by name then gets the wheel's extension, with the one-line warning (a fresh process:
    the build is decided once per process)."""
    code = ("import warnings; from rti_qih.robot_example import robot_problem; from rti_qih.rti import RTIController\n"
            "with warnings.catch_warnings(record=True) as w:\n"
            "    warnings.simplefilter('always')\n"
            "    c = RTIController(robot_problem('A', 'realtime'), 'ellipsoid', osqp_backend='native')\n"
            "print(c.osqp_backend, sum('native OSQP build not usable' in str(x.message) for x in w))\n")
    env = {**os.environ, osqp_native.BACKEND_ENV: "wheel"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["wheel", "1"]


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
