"""The exported C controller (codegen/c_export.py) against the Python RTI, step by step."""
import ctypes
import json
import math
import os
import re
import subprocess
import time
import tracemalloc

import numpy as np
import pytest

from rti_qih import c_harness
from rti_qih.c_harness import CController, build, compiler, lockstep
from rti_qih.closed_loop import simulate
from rti_qih.models import robot_arm_cart
from rti_qih.robot_example import robot_problem, terminal_polytope
from rti_qih.rti import FALLBACK_SHIFTED_PLAN, FALLBACK_TERMINAL_LAW, RTIController
from tests.conftest import plant_after


@pytest.fixture(autouse=True, scope="module")
def _c_compiler():
    """Without a compiler the C export cannot be checked: skipped on a developer's machine, a
    failure in CI (CI set, as CI services do), where the suite must check it."""
    if compiler() is None:
        message = "no C compiler (gcc or $CC) and make on this machine"
        if os.environ.get("CI", "").strip().lower() not in ("", "0", "false"):
            pytest.fail(f"{message}: CI must run the C export's tests")
        pytest.skip(message)


STATES = robot_arm_cart.table1_states()
TOL = 1e-6  # inputs, relative to the bound range


def _pair(controller, config, polytope=None, settings=None, presolve=False, rehearsal_steps=None):
    ocp = robot_problem(controller, config)
    poly = terminal_polytope(controller) if polytope else None
    options = {"osqp_settings": settings, "presolve": presolve, "rehearsal_steps": rehearsal_steps}
    python = RTIController(ocp, terminal=poly, **options)
    c = CController(RTIController(ocp, terminal=poly, **options))
    return ocp, python, c


@pytest.fixture(scope="module", params=[("A", "realtime"), ("B", "paper")], ids=lambda p: "-".join(p))
def pair(request):
    return _pair(*request.param)


def test_table1_closed_loops_match_the_python_controller(pair):
    """Four Table 1 closed loops, 10 s, both controllers fed the same plant state every step from
    the same start-up plan: inputs within 1e-6 of the bound range, identical statuses (every step
    solved) and ADMM iteration counts."""
    ocp, python, c = pair
    for x0 in STATES:
        run = lockstep(python, c, x0, 10.0)
        assert run["max_rel_input_error"] <= TOL
        np.testing.assert_array_equal(run["status_c"], run["status_py"])
        np.testing.assert_array_equal(run["iter_c"], run["iter_py"])
        assert np.all(run["status_c"] == 1)
        xs_py, us_py = python.plan
        xs_c, us_c = c.plan
        np.testing.assert_allclose(us_c, us_py, rtol=0, atol=1e-9 * 40.0)
        np.testing.assert_allclose(xs_c, xs_py, rtol=0, atol=1e-9)


@pytest.mark.parametrize("controller, config", [("A", "realtime"), ("B", "paper")])
def test_presolve_matches(controller, config):
    """Exported from RTIController(presolve=True): the four Table 1 closed loops (4 s) give the same
    inputs (bit for bit), statuses, feedback and presolve iteration counts as the Python controller."""
    ocp, python, c = _pair(controller, config, presolve=True)
    for x0 in STATES:
        run = lockstep(python, c, x0, 4.0)
        assert run["max_rel_input_error"] == 0.0
        np.testing.assert_array_equal(run["status_c"], run["status_py"])
        np.testing.assert_array_equal(run["iter_c"], run["iter_py"])
        np.testing.assert_array_equal(c.records.view("presolve_iterations"), python.records.view("presolve_iterations"))
        np.testing.assert_array_equal(c.records.view("predicted"), python.records.view("predicted"))
        assert run["iter_py"].max() <= 10 and np.all(python.records.view("presolve_iterations") > 0)
        assert python.records.view("predicted").mean() > 0.5  # the C predictor's path is covered


def test_simulate_runs_the_c_controller(pair):
    """closed_loop.simulate drives the C controller through reset/step; the same closed loop as
    with the Python controller (the C controller starts from the Python start-up plan)."""
    ocp, python, c = pair
    ref = simulate(python, ocp, STATES[2], 2.0)
    run = simulate(c, ocp, STATES[2], 2.0)
    assert np.max(np.abs(run.u - ref.u) / (ocp.u_max - ocp.u_min)) <= TOL
    assert run.max_input_violation == 0.0
    assert c.startup.converged


def test_polytope_terminal_set_matches():
    """A fixed polytopic terminal set (A-realtime, Table 1 state 3, 4 s)."""
    ocp, python, c = _pair("A", "realtime", polytope=True)
    run = lockstep(python, c, STATES[2], 4.0)
    assert run["max_rel_input_error"] <= TOL
    np.testing.assert_array_equal(run["status_c"], run["status_py"])


@pytest.mark.parametrize("controller,config,index,presolve,rehearsal", [
    ("A", "realtime", 3, False, 0), ("A", "realtime", 3, False, None), ("B", "paper", 2, False, None),
    ("A", "paper", 2, True, None)])
def test_fine_polytope_terminal_set_matches(controller, config, index, presolve, rehearsal):
    """The default terminal set, the fine polytope (4 s): the facets selected per step (at the start-up
    rehearsal's terminal node in its steps), the second solves after a cap escape (A-realtime state 4
    without the rehearsal) and the projection of the terminal node give the Python controller's
    inputs, statuses and ADMM iterations bit for bit, with the presolve too."""
    ocp = robot_problem(controller, config)
    python = RTIController(ocp, presolve=presolve, rehearsal_steps=rehearsal)
    c = CController(RTIController(ocp, presolve=presolve, rehearsal_steps=rehearsal))
    assert c.reference.fine is not None and c.reference.layout.nf == 8
    run = lockstep(python, c, STATES[index], 4.0)
    assert python._rehearsed == (ocp.N if rehearsal is None else 0)
    assert run["max_rel_input_error"] == 0.0
    np.testing.assert_array_equal(run["status_c"], run["status_py"])
    np.testing.assert_array_equal(run["iter_c"], run["iter_py"])
    np.testing.assert_array_equal(c.records.view("predicted"), python.records.view("predicted"))
    assert not presolve or python.records.view("predicted").mean() > 0.5
    assert python._reselections > 0 or controller != "A" or config != "realtime" or rehearsal != 0


def test_fallback_decisions_match():
    """With max_iter = 4 most QPs stop unsolved: the C controller falls back exactly when the
    Python one does, to the shifted plan (after a start-up plan) or to the terminal law (no plan
    yet: start-up with zero SQP iterations), with the same inputs."""
    ocp, python, c = _pair("A", "realtime", settings={"max_iter": 4})
    run = lockstep(python, c, STATES[0], 2.0)
    assert FALLBACK_SHIFTED_PLAN in python.records.status_names()
    np.testing.assert_array_equal(run["status_c"], run["status_py"])
    assert run["max_rel_input_error"] <= TOL
    python = RTIController(ocp, python.options.replace(startup_max_iterations=0))
    python.reset(STATES[3])  # no plan: the first fallback is the terminal law
    c.load_plan(python)
    x = STATES[3]
    for _ in range(3):
        u_py, u_c = python.step(x), c.step(x)
        assert np.max(np.abs(u_py - u_c) / (ocp.u_max - ocp.u_min)) <= TOL
    assert python.records.status_names()[0] == FALLBACK_TERMINAL_LAW
    np.testing.assert_array_equal(c.records.view("status"), python.records.view("status"))


def test_recovery_weights_and_restart_match(pair):
    """A start beyond the phi bound (the start-up ends at the recovery weights, loaded with its slack
    warm start) and a state pushed beyond the bound mid-run (the fallback restarts the plan from the
    state): the same statuses, iterations, weights in use and inputs as the Python controller."""
    ocp, python, c = pair
    x_beyond = robot_arm_cart.to_deviation(np.array([280.0, 0.0, 0.635, 0.0]))
    run = lockstep(python, c, x_beyond, 3.0)
    assert run["max_rel_input_error"] <= TOL
    np.testing.assert_array_equal(run["status_c"], run["status_py"])
    np.testing.assert_array_equal(run["iter_c"], run["iter_py"])
    np.testing.assert_array_equal(c.records.view("slack_l1"), python.records.view("slack_l1"))
    assert python.records.view("slack_l1")[0] == ocp.recovery_slack_l1
    python.reset(STATES[0])
    c.load_plan(python)
    x = STATES[0].copy()
    for k in range(20):
        if k == 5:
            x = x_beyond.copy()
        u_py, u_c = python.step(x), c.step(x)
        assert np.max(np.abs(u_py - u_c) / (ocp.u_max - ocp.u_min)) <= TOL
        ocp.model.kernels.rk4_simulate(x.copy(), u_py, ocp.model.p, ocp.delta / 40, 40, x)
    np.testing.assert_array_equal(c.records.view("status"), python.records.view("status"))
    np.testing.assert_array_equal(c.records.view("slack_l1"), python.records.view("slack_l1"))
    assert ocp.recovery_slack_l1 in python.records.view("slack_l1")
    if ocp.delta == 0.2:  # A-realtime: OSQP does not solve the QP along the stale plan: a restart
        assert python.records.status_names()[5] == FALLBACK_TERMINAL_LAW


def test_time_limit(pair):
    """rti_set_time_limit: a limit no step reaches gives the unlimited steps exactly (ADMM in
    chunks that continue from the last iterates); a 1 ns limit stops every step after its first
    chunk unless it converged in it: OSQP_TIME_LIMIT_REACHED, the shifted plan, the exact
    weights kept (a time limit says nothing about the QP); negative or NaN limits are rejected."""
    ocp, python, c = pair
    run = lockstep(python, c, STATES[0], 4.0)
    c.set_time_limit(10.0)
    limited = lockstep(python, c, STATES[0], 4.0)
    assert np.max(python.records.view("iterations")) < 50  # below the rho adaptation interval
    np.testing.assert_array_equal(limited["u_c"], run["u_c"])
    np.testing.assert_array_equal(limited["iter_c"], run["iter_c"])
    c.set_time_limit(1e-9)
    python.reset(STATES[2])
    c.load_plan(python)
    chunk = 2 * 3  # check_termination = 3 (osqp_solver.REALTIME_SETTINGS); 2 * 1 after a solved presolve
    x = STATES[2].copy()
    for _ in range(10):
        u = c.step(x)
        assert np.all(u >= ocp.u_min) and np.all(u <= ocp.u_max)
        ocp.model.kernels.rk4_simulate(x.copy(), u, ocp.model.p, ocp.delta / 40, 40, x)
    names = c.records.status_names()
    its = c.records.view("iterations")
    osqp = c.records.view("osqp_status")
    for name, k, s in zip(names, its, osqp):
        assert (name == "solved" and k <= chunk) or (name == FALLBACK_SHIFTED_PLAN and k in (2, chunk) and s == 8)
    assert FALLBACK_SHIFTED_PLAN in names and np.all(c.records.view("slack_l1") == ocp.slack_l1)
    c.set_time_limit(0.0)
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="seconds"):
            c.set_time_limit(bad)


def test_rollout_start_matches_an_uniterated_python_start():
    """rti_set_rollout (pure-C start: terminal law rolled out, no SQP) against the Python
    controller started with zero SQP iterations and no start-up rehearsal: the same inputs and statuses."""
    ocp, python, c = _pair("A", "realtime", rehearsal_steps=0)
    python = RTIController(ocp, python.options.replace(startup_max_iterations=0))
    x = STATES[0]
    python.reset(x)
    c.reset_rollout(x)
    for _ in range(5):
        u_py, u_c = python.step(x), c.step(x)
        assert np.max(np.abs(u_py - u_c) / (ocp.u_max - ocp.u_min)) <= TOL
    np.testing.assert_array_equal(c.records.view("status"), python.records.view("status"))


def test_pure_c_start_closed_loops(pair):
    """Without any Python start-up (rti_set_rollout, then the RTI steps): the four Table 1 closed
    loops solve every QP, respect X and U on the plant and enter Omega (measured: closed-loop
    costs 0 to 19 % below those started from the converged start-up plan, docs/embedded.md)."""
    ocp, python, c = pair

    class RolloutStart:
        def reset(self, x0):
            c.reset_rollout(x0)

        def step(self, x):
            return c.step(x)

    for x0 in STATES:
        res = simulate(RolloutStart(), ocp, x0, 6.0 if ocp.delta == 0.2 else 5.0, plant_substeps=40)
        assert set(c.records.status_names()) == {"solved"}
        assert res.max_state_violation == 0.0 and res.max_input_violation == 0.0
        assert res.terminal_reached


def test_bad_state_is_rejected_and_the_input_stays_in_U(pair):
    """A non-finite state: the harness raises ValueError (as the Python controller); the C API
    returns RTI_BAD_STATE with a finite input inside U and can continue."""
    ocp, python, c = pair
    c.reset(STATES[0])
    c.prepare()
    with pytest.raises(ValueError, match="finite"):
        c.feedback(np.array([np.nan, 0.0, 0.0, 0.0]))
    x = np.array([math.inf, 0.0, 0.0, 0.0])
    u = np.zeros(2)
    double_p = ctypes.POINTER(ctypes.c_double)
    code = c.lib.rti_feedback(x.ctypes.data_as(double_p), u.ctypes.data_as(double_p))
    assert code == -3
    assert np.all(np.isfinite(u)) and np.all(u >= ocp.u_min) and np.all(u <= ocp.u_max)
    assert np.all(np.isfinite(c.feedback(STATES[0])))


def test_rk4_model_matches_the_numba_kernels(pair):
    """rti_simulate (generated C model, RK4) against the Numba kernel at random points."""
    ocp, python, c = pair
    rng = np.random.default_rng(3)
    for _ in range(20):
        x = rng.uniform(-1.0, 1.0, 4)
        u = rng.uniform(ocp.u_min, ocp.u_max)
        ref = np.empty(4)
        ocp.model.kernels.rk4_simulate(x, u, ocp.model.p, ocp.h, ocp.M, ref)
        np.testing.assert_allclose(c.simulate(x, u, ocp.h, ocp.M), ref, rtol=1e-13, atol=1e-14)


def test_own_sources_compile_without_warnings(pair):
    """-Wall -Wextra (and -Wpedantic -Wshadow) on the controller's own sources: no warning.
    OSQP's generated sources are built with their own flags (reported by scripts/bench_c.py)."""
    ocp, python, c = pair
    log = build(c.folder, targets=("all",), make_args=("WARN=-Wall -Wextra -Wpedantic -Wshadow",), clean=True)
    own = [line for line in log.splitlines() if "warning" in line and re.search(r"\brti\w*\.[ch]\b", line)]
    assert own == []


def test_static_workspace_and_bench_main(pair):
    """No dynamic allocation in the library (no malloc/calloc/realloc/free symbol referenced), and
    the timing main runs a closed loop from the baked start-up plan with every QP solved."""
    ocp, python, c = pair
    build(c.folder, targets=("all",))
    symbols = subprocess.run(["nm", "-u", str(c.folder / "librti.a")], capture_output=True, text=True).stdout
    assert not re.search(r"\b(malloc|calloc|realloc|free)\b", symbols)
    out = subprocess.run([str(c.folder / "rti_bench"), "10", "20"], capture_output=True, text=True, check=True)
    result = json.loads(out.stdout)
    assert result["steps"] == 10 and all(s == 1 for s in result["status"])


def test_harness_calls_are_compiled_timed_and_allocate_nothing(pair):
    """CController's prepare and feedback are one compiled call each (c_harness._prepare_at,
    _feedback_at): no NumPy data allocated inside feedback() (tracemalloc's NumPy domain; the output
    is allocated by the preparation), every returned input its own array, each step recorded with
    both phases' times, at most the time measured around the calls, and a strided state gives the
    same input as its contiguous copy."""
    ocp, python, c = pair
    pc = time.perf_counter_ns
    numpy_data = tracemalloc.DomainFilter(True, np.lib.tracemalloc_domain)
    c.reset(STATES[2])
    x = STATES[2].copy()
    outer, returned = [], []
    tracemalloc.start()
    for k in range(30):
        t0 = pc()
        c.prepare()
        t1 = pc()
        before = tracemalloc.take_snapshot().filter_traces([numpy_data])
        t2 = pc()
        u = c.feedback(x)
        t3 = pc()
        after = tracemalloc.take_snapshot().filter_traces([numpy_data])
        assert not [d for d in after.compare_to(before, "traceback") if d.count_diff > 0], f"step {k}"
        outer.append((t1 - t0, t3 - t2))
        returned.append(u)
        x = plant_after(ocp, x, u)
    tracemalloc.stop()
    rec = c.records
    assert rec.count == 30
    prepare_ns, feedback_ns = rec.view("prepare_ns"), rec.view("feedback_ns")
    assert np.all(prepare_ns > 0) and np.all(feedback_ns > 0)
    assert np.all(prepare_ns <= np.array(outer)[:, 0]) and np.all(feedback_ns <= np.array(outer)[:, 1])
    assert len({id(u) for u in returned}) == len(returned)
    np.testing.assert_array_equal(rec.view("plan_xN")[-1], c.plan[0][-1])
    inputs = []
    for state in (np.ascontiguousarray(STATES[3]), np.repeat(STATES[3], 2)[::2]):  # contiguous, strided
        c.reset(STATES[3])
        inputs.append(c.step(state))
    np.testing.assert_array_equal(inputs[0], inputs[1])


def test_harness_without_the_c_clock(monkeypatch):
    """Where perf_counter is not the C library's clock (rti_phases.ENTRY_CLOCK false), the harness's
    entries are compiled with t0 None and CController times the phases itself: the same inputs as
    the timed harness, every phase timed."""
    ocp = robot_problem("A", "realtime")
    timed = CController(RTIController(ocp))
    monkeypatch.setattr(c_harness, "ENTRY_CLOCK", False)
    untimed = CController(RTIController(ocp))
    assert not untimed._entry_clock
    for c in (timed, untimed):
        c.reset(STATES[1])
    x = STATES[1].copy()
    for k in range(10):
        u = timed.step(x)
        np.testing.assert_array_equal(u, untimed.step(x))
        x = plant_after(ocp, x, u)
    assert untimed.records.count == 10
    for name in ("prepare_ns", "feedback_ns"):
        assert np.all(untimed.records.view(name) > 0), name


def test_export_command_line(tmp_path):
    """python -m codegen.c_export ... --presolve OUT writes a folder that builds, with the presolve
    compiled in; bad arguments exit with status 2."""
    from codegen import c_export

    out = tmp_path / "A_realtime"
    assert c_export.main(["--controller", "A", "--config", "realtime", "--presolve", str(out)]) == 0
    assert "#define RTI_PRESOLVE 1" in (out / "rti_data.h").read_text()
    build(out)
    assert (out / "librti.so").exists()
    with pytest.raises(SystemExit) as exc:
        c_export.main(["--controller", "Z", str(out)])
    assert exc.value.code == 2
