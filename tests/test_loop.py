"""The time-budgeted loop (rti_qih/realtime_loop.py) and the CLI verb ``loop``.

No timing assertions: counts only, with budgets that are either impossible (1 us: every sample
misses) or generous (delta = 0.2 s per sample for a ~100 us step: none misses)."""
import contextlib
import io
import json

import numpy as np
import pytest

from rti_qih import cli
from rti_qih.closed_loop import simulate
from rti_qih.models import robot_arm_cart
from rti_qih.realtime_loop import (MIN_TIME_LIMIT_S, NO_TIME_LIMIT_S, BudgetedController, StatusLine,
                                   combined_summary, loop_summary, run_loop)
from rti_qih.robot_example import robot_problem
from rti_qih.rti import RTIController

from reference_values import LOOP_KEYS, LOOP_STATE_KEYS


@pytest.fixture(scope="module")
def ocp():
    ocp = robot_problem("A", "realtime")
    simulate(RTIController(ocp), ocp, robot_arm_cart.table1_states()[0], 1.0)  # compile / warm caches
    return ocp


def run_cli(*argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(list(argv))
    return code, out.getvalue(), err.getvalue()


def _open_loop_inputs(ocp, x0, K):
    """The inputs of K samples that all fall back, from the definition: the start-up plan's inputs
    (a separate controller's, the plan does not depend on the loop) clipped to U, continued past
    the horizon by the candidate (10): the terminal law along the plan's own RK4 prediction."""
    ref = RTIController(ocp)
    ref.reset(x0)
    xs, us = ref.plan
    x, out = xs[-1].copy(), []
    for k in range(K):
        if k < ocp.N:
            out.append(np.clip(us[k], ocp.u_min, ocp.u_max))
            continue
        u = np.clip(ocp.terminal.law(ocp.model, x), ocp.u_min, ocp.u_max)
        out.append(u)
        nxt = np.empty(ocp.model.nx)
        ocp.model.kernels.rk4_simulate(x, u, ocp.model.p, ocp.h, ocp.M, nxt)
        x = nxt
    return np.array(out)


@pytest.mark.parametrize("x0", robot_arm_cart.table1_states(), ids=range(4))
def test_impossible_budget_misses_every_sample_with_finite_inputs_in_U(ocp, x0):
    """A 1 us budget: OSQP's time limit is the smallest one (the reserve alone exceeds the budget),
    OSQP stops before a solution in every sample, so the loop runs open-loop on the start-up plan:
    every input is that plan's clipped input, then the terminal law along its prediction.  No start-up
    rehearsal: its warm starts are solutions, which pass OSQP's test within any time limit."""
    ctrl = RTIController(ocp, rehearsal_steps=0)
    res = run_loop(ctrl, ocp, x0, 10.0, budget_s=1e-6)
    s, u = res.steps, res.closed_loop.u
    assert s.missed.all() and s.fallback.all()
    # sample 0 may count as solved: the warm start is the start-up's solution (0 ADMM iterations),
    # too late to be sent; from then on OSQP stops at the time limit
    assert s.status[0] == "fallback_shifted_plan" or (s.late_solution[0] and s.iterations[0] == 0)
    assert set(s.status[1:]) == {"fallback_shifted_plan"} and not s.late_solution[1:].any()
    assert np.all(s.time_limit_s == MIN_TIME_LIMIT_S)
    # measured: equal up to 3.4e-7 (the shift's kernels against the rollout here, over 45 samples)
    np.testing.assert_allclose(u, _open_loop_inputs(ocp, x0, 50), rtol=0, atol=1e-6)
    summary = loop_summary(res, ocp)
    assert summary["deadline_misses"] == summary["samples"] == summary["fallbacks"] == 50
    assert summary["inputs_finite"] and summary["max_input_violation"] == 0.0
    assert ctrl.solver.settings["time_limit"] == NO_TIME_LIMIT_S  # restored after the loop


def test_missed_sample_applies_the_clipped_first_input_of_the_prepared_plan(ocp):
    """Three missed samples from a start-up: the inputs are the start-up plan's first three
    (another controller's start-up from the same state), clipped to U.  No start-up rehearsal (its
    first steps are prepared on its plans, its warm starts pass OSQP's test within any time limit)."""
    ctrl = RTIController(ocp, rehearsal_steps=0)
    loop = BudgetedController(ctrl, 1e-6, capacity=3)
    x0 = robot_arm_cart.table1_states()[1]
    expected = _open_loop_inputs(ocp, x0, 3)
    loop.reset(x0)
    for k in range(3):
        u = loop.step(x0 if k == 0 else ctrl.xs[0].copy())
        # a late solution at 0 (its QP solved from the exact warm start) moves it by 3.4e-8: the start-up
        # with the fine polytope stops at a step below FINE_STARTUP_TOL, not at the ellipsoid's 1e-8
        np.testing.assert_allclose(u, expected[k], rtol=0, atol=1e-7)
    steps = loop.steps()
    assert steps.missed.all() and steps.fallback.all() and not steps.late_solution[1:].any()
    assert np.all(steps.time_limit_s == MIN_TIME_LIMIT_S)


def test_paced_mode_and_live_status(ocp):
    calls = []
    res = run_loop(RTIController(ocp), ocp, robot_arm_cart.table1_states()[0], 1.0, period_s=2e-3,
                   on_step=lambda k, c, m: calls.append((k, c, m)))
    assert [c[0] for c in calls] == list(range(5))
    summary = loop_summary(res, ocp)
    assert {"release_late_us", "overruns"} <= summary.keys() and summary["samples"] == 5
    buf = io.StringIO()
    line = StatusLine("x0", stream=buf, interval_s=0.0)
    line(4, 12345, 2)
    assert buf.getvalue().startswith("\rx0") and "sample     5" in buf.getvalue() and "misses     2" in buf.getvalue()


def test_budgeted_controller_rejects_bad_arguments(ocp):
    with pytest.raises(ValueError):
        BudgetedController(RTIController(ocp), 0.0)
    with pytest.raises(TypeError):
        BudgetedController(object(), 1e-3)
    with pytest.raises(ValueError):
        BudgetedController(RTIController(ocp), 1e-3, period_s=-1.0)


@pytest.mark.parametrize("text, seconds", [("1ms", 1e-3), ("100us", 1e-4), ("1us", 1e-6), ("0.2s", 0.2),
                                           ("0.05", 0.05), ("delta", None)])
def test_duration_argument(text, seconds):
    assert cli._duration_s(text) == (None if seconds is None else pytest.approx(seconds))


def test_cli_loop_json(ocp):
    code, out, err = run_cli("loop", "--x0", "240,1,1,1", "--duration", "2", "--budget", "1us", "--json")
    assert code == 0, err
    js = json.loads(out)
    assert set(js) == LOOP_KEYS
    assert set(js["states"][0]) == LOOP_STATE_KEYS
    assert js["budget_s"] == pytest.approx(1e-6) and js["mode"] == "fast"
    assert js["deadline_misses"] == js["samples"] == 10
    code, out, err = run_cli("loop", "--x0", "0,0,0.3,0", "--duration", "1", "--paced", "--period", "1ms")
    assert code == 0, err
    assert "paced at 0.001 s" in out and "overruns" in out


@pytest.mark.parametrize("argv", [["--budget", "0"], ["--budget", "abc"], ["--budget", "-1ms"],
                                  ["--period", "1ms"], ["--x0", "1,2,3"], ["--controller", "C"],
                                  ["--duration", "0.3"], ["--terminal", "ellipsoid", "--facets", "8"]])
def test_cli_loop_errors_exit_2(argv):
    code, out, err = run_cli("loop", "--duration", "0.4", *argv)
    assert code == 2
    assert err.startswith("rti-qih: error:") and err.count("\n") == 1


def test_presolve_inside_the_budgeted_loop(ocp):
    """presolve=True under the budget: with delta per sample (the presolve's OSQP time limit, the
    budget less the feedback reserve, does not bind) a presolve runs in every preparation and up to
    the first fallback (normally the whole loop) the inputs are those of the unbudgeted presolve closed loop; with a 1 us budget
    the presolve and the feedback stop at the smallest time limit and the loop runs open-loop on
    the start-up plan, as without the presolve (no start-up rehearsal there: its warm starts are
    solutions, which pass OSQP's test within any time limit)."""
    x0 = robot_arm_cart.table1_states()[3]
    ctrl = RTIController(ocp, presolve=True)
    res = run_loop(ctrl, ocp, x0, 10.0)
    s = res.steps
    np.testing.assert_array_equal(s.fallback, s.missed | (np.array(s.status) != "solved"))
    ref = simulate(RTIController(ocp, presolve=True), ocp, x0, 10.0)
    first = int(np.argmax(s.fallback)) if s.fallback.any() else len(s.status)
    np.testing.assert_allclose(res.closed_loop.u[:first], ref.u[:first], rtol=0, atol=1e-6)
    assert np.all(ctrl.records.view("presolve_iterations") > 0)
    assert ctrl.solver.settings["time_limit"] == NO_TIME_LIMIT_S  # restored after the loop
    tight = run_loop(RTIController(ocp, presolve=True, rehearsal_steps=0), ocp, x0, 10.0, budget_s=1e-6)
    assert tight.steps.missed.all() and tight.steps.fallback.all()
    np.testing.assert_allclose(tight.closed_loop.u, _open_loop_inputs(ocp, x0, 50), rtol=0, atol=1e-6)


def test_budgeted_controller_capacity_overflow(ocp):
    """The loop records `capacity` samples: one more step raises ValueError naming capacity (no
    silent overwrite); steps() refuses records that do not hold the loop."""
    loop = BudgetedController(RTIController(ocp), 0.2, capacity=2)
    x0 = robot_arm_cart.table1_states()[0]
    loop.reset(x0)
    loop.step(x0)
    loop.step(x0)
    with pytest.raises(ValueError, match="capacity: 2 samples"):
        loop.step(x0)
    assert loop.count == 2 and len(loop.steps().status) == 2
    short = BudgetedController(RTIController(ocp, record_capacity=1), 0.2, capacity=3)
    short.reset(x0)
    short.step(x0)
    short.step(x0)
    with pytest.raises(ValueError, match="record_capacity"):
        short.steps()


class _TickingClock:
    """perf_counter_ns that advances by ``tick`` ns at every read (sleep is a no-op): each timed
    window of the loop (two reads) then lasts exactly one tick."""

    def __init__(self, tick):
        self.t, self.tick = 0, tick

    def perf_counter_ns(self):
        self.t += self.tick
        return self.t

    @staticmethod
    def sleep(seconds):
        return None


@pytest.mark.parametrize("budget_us, missed", [(15.0, True), (20.0, False), (25.0, False)])
def test_a_miss_is_the_preparation_plus_the_feedback_window_over_budget(ocp, monkeypatch, budget_us, missed):
    """On a fake clock where the preparation and the feedback window last 10 us each, a sample
    misses exactly when their sum, 20 us, exceeds the budget (15 us: every sample; 20 us, a compute
    exactly equal to the budget: none; 25 us: none, although each window alone fits in both)."""
    import rti_qih.realtime_loop as rl

    monkeypatch.setattr(rl, "time", _TickingClock(10_000))
    loop = BudgetedController(RTIController(ocp), budget_us * 1e-6, capacity=3)
    x0 = robot_arm_cart.table1_states()[0]
    loop.reset(x0)
    for _ in range(3):
        loop.step(x0)
    steps = loop.steps()
    np.testing.assert_array_equal(steps.compute_ns, 20_000)
    assert steps.missed.tolist() == [missed] * 3


def test_default_budget_misses_nothing_on_the_table1_states(ocp, monkeypatch):
    """Budget delta = 0.2 s, on a fake loop clock where every window lasts 1 ms (compute 2 ms per
    sample): no sample of the four Table 1 loops misses or falls back, every step is solved, and
    the inputs are those of the unbudgeted closed loop (OSQP's time limit, about 0.2 s, never stops
    its solves of about 100 us)."""
    import rti_qih.realtime_loop as rl

    monkeypatch.setattr(rl, "time", _TickingClock(1_000_000))
    for x0 in robot_arm_cart.table1_states():
        r = run_loop(RTIController(ocp), ocp, x0, 10.0)
        s = r.steps
        assert r.budget_s == ocp.delta and s.compute_ns.tolist() == [2_000_000] * 50
        assert not s.missed.any() and not s.fallback.any() and not s.late_solution.any()
        assert set(s.status) == {"solved"}
        assert np.all(s.time_limit_s > 0.9 * ocp.delta)
        ref = simulate(RTIController(ocp), ocp, x0, 10.0)
        np.testing.assert_allclose(r.closed_loop.u, ref.u, rtol=0, atol=1e-9)
        summary = loop_summary(r, ocp)
        assert summary["deadline_misses"] == summary["fallbacks"] == summary["late_solutions_replaced"] == 0


def test_recorded_windows_and_misses_on_the_real_clock(ocp):
    """On the real clock (a generous budget, delta = 0.2 s; no assertion on wall time): the loop's
    records are consistent -- a miss exactly when the recorded compute exceeds the budget, a
    fallback exactly when it missed or was not solved -- and the combined summary adds them up."""
    results = [run_loop(RTIController(ocp), ocp, x0, 10.0) for x0 in robot_arm_cart.table1_states()[:2]]
    for r in results:
        s = r.steps
        assert np.all(s.prepare_ns > 0) and np.all(s.feedback_ns > 0)
        np.testing.assert_array_equal(s.compute_ns, s.prepare_ns + s.feedback_ns)
        np.testing.assert_array_equal(s.missed, s.compute_ns > round(ocp.delta * 1e9))
        np.testing.assert_array_equal(s.fallback, s.missed | (np.array(s.status) != "solved"))
    total = combined_summary(results)
    assert total["samples"] == 100
    assert total["deadline_misses"] == sum(int(r.steps.missed.sum()) for r in results)


class _ScriptedClock:
    """perf_counter_ns advancing by the next of ``increments`` [ns] at each read (then by 0)."""

    def __init__(self, increments):
        self.t, self.increments = 0, list(increments)

    def perf_counter_ns(self):
        self.t += self.increments.pop(0) if self.increments else 0
        return self.t


def test_feedback_time_limit_is_what_the_preparation_left_of_the_budget(ocp, monkeypatch):
    """A 20 ms budget on a scripted loop clock: preparation windows of 3, 4 and 5 ms before the
    feedbacks of samples 0, 1, 2, each feedback window 3 ms.  OSQP's time limit of a feedback is the
    budget less that sample's preparation less the reserve: at sample 0 the initial reserve alone,
    20 - 3 - 0.025 = 16.975 ms; later the reserve estimate of the feedback's non-OSQP time (the 3 ms
    window less OSQP's own solve of about 0.1 ms), at least the initial reserve and at most three
    feedback windows (mean plus two deviations of observed times up to 3 ms), hence the limit
    between budget - prep - 9 ms and budget - prep - 0.025 ms."""
    import rti_qih.realtime_loop as rl

    prep_ms, feed_ms, budget = [3, 4, 5], 3, 20e-3
    reads = [0, prep_ms[0] * 1_000_000]  # reset: start and end of the first preparation
    for p in prep_ms[1:] + [1]:  # per step: feedback start, end, preparation start, end
        reads += [0, feed_ms * 1_000_000, 0, p * 1_000_000]
    monkeypatch.setattr(rl, "time", _ScriptedClock(reads))
    loop = BudgetedController(RTIController(ocp), budget, capacity=3)
    x0 = robot_arm_cart.table1_states()[0]
    loop.reset(x0)
    for _ in range(3):
        loop.step(x0)
    s = loop.steps()
    assert s.prepare_ns.tolist() == [p * 1_000_000 for p in prep_ms]
    assert s.feedback_ns.tolist() == [feed_ms * 1_000_000] * 3 and not s.missed.any()
    assert s.time_limit_s[0] == pytest.approx(budget - 3e-3 - rl.INITIAL_RESERVE_S, rel=0, abs=1e-12)
    left = budget - s.prepare_ns * 1e-9
    assert np.all(s.time_limit_s <= left - rl.INITIAL_RESERVE_S + 1e-12), s.time_limit_s
    assert np.all(s.time_limit_s >= left - 3 * feed_ms * 1e-3), s.time_limit_s


def test_a_late_solution_is_replaced_by_the_fallback(ocp, monkeypatch):
    """A feedback window that lasts 2 s on the loop's clock against a 1 s budget, while OSQP (on
    its own clock) has most of the budget and solves: the solution is late, so the loop sends the
    fallback -- the first input of the plan before the step (the previous plan's second one after a
    step) clipped to U -- and keeps the late solution as the next linearisation trajectory.  No start-up
    rehearsal (its first steps are prepared on its plans instead of the previous plan)."""
    import rti_qih.realtime_loop as rl

    # reads: reset (start, end: 1 us); per step: feedback start, end (+2 s), preparation start, end (+1 us)
    monkeypatch.setattr(rl, "time", _ScriptedClock([0, 1_000] + [0, 2_000_000_000, 0, 1_000] * 2))
    ctrl = RTIController(ocp, rehearsal_steps=0)
    loop = BudgetedController(ctrl, 1.0, capacity=2)
    x0 = robot_arm_cart.table1_states()[0]
    loop.reset(x0)
    x = x0 + np.array([0.05, 0.0, 0.0, 0.0])  # away from the start-up plan: the solution differs from it
    ref = RTIController(ocp, rehearsal_steps=0)  # the same steps without a budget: its plans are the late solutions
    ref.reset(x0)
    for k in range(2):
        expected = np.clip(ref.us[1 if k else 0], ocp.u_min, ocp.u_max)
        u = loop.step(x)
        solution = ref.step(x)
        assert ctrl.records.status_names()[-1] == "solved"
        np.testing.assert_allclose(u, expected, rtol=0, atol=1e-9)
        assert np.abs(solution - u).max() > 1e-3  # the late solution's input was not sent
    steps = loop.steps()
    assert steps.missed.all() and steps.late_solution.all() and steps.fallback.all()
