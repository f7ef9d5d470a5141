"""The latency profile (rti_qih/profiling.py) and the CLI verb ``profile``: JSON keys, breakdown
consistency, active-constraint flags and the PNGs.  No timing assertions."""
import contextlib
import io
import json
import types

import numpy as np
import pytest

from rti_qih import cli
from rti_qih.models import robot_arm_cart
from rti_qih.profiling import PIECES, _Instrumented, histogram_figure, profile_closed_loops, timeseries_figure
from rti_qih.robot_example import robot_problem
from rti_qih.rti import RTIController, StepRecords

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
#: The keys documented in `rti-qih profile --help` (and docs/user-guide.md).
PROFILE_KEYS = {"latency_us", "breakdown_us", "osqp_iterations", "status_counts", "active_constraint_steps",
                "steps", "loops", "instrumentation_us", "controller", "config", "N", "M", "delta", "plots", "note",
                "terminal", "facets", "terminal_rows"}
BREAKDOWN_KEYS = {"linearisation_kernel", "qp_data_update", "osqp_update_matrices", "osqp_update_bounds",
                  "osqp_solve", "osqp_solve_call", "python_overhead", "total"}
STAT_KEYS = {"p50", "p90", "p99", "max"}
ACTIVE_KEYS = {"input_u1", "input_u2", "path_1", "terminal", "fallback"}


def run_cli(*argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(list(argv))
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def profile_json(tmp_path_factory):
    d = tmp_path_factory.mktemp("profile")
    hist, ts = d / "hist.png", d / "ts.png"
    code, out, err = run_cli("profile", "--duration", "2", "--histogram", str(hist), "--timeseries", str(ts),
                             "--json")
    assert code == 0, err
    return json.loads(out), hist, ts


def test_profile_json_has_every_documented_key(profile_json):
    js, hist, ts = profile_json
    assert set(js) == PROFILE_KEYS
    assert set(js["latency_us"]) == {"prepare", "feedback", "total"}
    assert all(set(v) == STAT_KEYS for v in js["latency_us"].values())
    assert set(js["breakdown_us"]) == BREAKDOWN_KEYS
    assert all(set(v) == STAT_KEYS | {"mean"} for v in js["breakdown_us"].values())
    assert set(js["active_constraint_steps"]) == ACTIVE_KEYS
    assert set(js["osqp_iterations"]) == {"p50", "p90", "max"}
    assert js["steps"] == 40 and len(js["loops"]) == 4 and sum(js["status_counts"].values()) == 40
    assert (js["controller"], js["config"], js["N"], js["M"]) == ("A", "realtime", 5, 10)
    assert (js["terminal"], js["terminal_rows"]) == ("polytope", 8)  # the fine polytope's facets carried
    assert js["plots"] == {"histogram": str(hist), "timeseries": str(ts)}
    assert hist.read_bytes()[:8] == PNG_MAGIC and ts.read_bytes()[:8] == PNG_MAGIC


class _FakeClock:
    """A clock [ns] that advances only when told to, and by ``read_cost`` at each read (the
    instrumentation's own cost: inside a wrapper's window once, outside once more)."""

    def __init__(self, read_cost):
        self.t, self.read_cost = 0, read_cost

    def __call__(self):
        t = self.t
        self.t += self.read_cost
        return t


#: Known durations of the pieces of one fake step [ns].
DUR = {"evaluate": 1000, "write": 200, "update_matrices": 300, "update_bounds": 50, "warm_start": 20,
       "solve": 400, "osqp_own": 250, "python": 77}


class _FakeController:
    """The parts of an RTIController the instrumentation wraps, each advancing the fake clock by
    its known duration; step() runs them as the controller does (linearise holding evaluate,
    OSQP's updates, a solve) and records its own total in the controller's records."""

    compiled = False  # the pieces are separate calls, as in the Python phases

    def __init__(self, clock, solves):
        self.clock, self.solves = clock, solves
        self.records = StepRecords(4, 1)
        c = clock

        class Lin:
            def evaluate(self):
                c.t += DUR["evaluate"]

        class Solver:
            def update_matrices(self):
                c.t += DUR["update_matrices"]

            def update_bounds(self):
                c.t += DUR["update_bounds"]

            def warm_start(self):
                c.t += DUR["warm_start"]

            def solve(self):
                c.t += DUR["solve"]
                return types.SimpleNamespace(solve_time_s=DUR["osqp_own"] * 1e-9)

        self.lin, self.solver = Lin(), Solver()

    def _linearise(self):
        self.clock.t += DUR["write"]
        self.lin.evaluate()

    def step(self, x):
        t0 = self.clock.t
        self._linearise()
        self.solver.update_matrices()
        for _ in range(self.solves):
            self.solver.update_bounds()
            self.solver.warm_start()
            self.solver.solve()
        self.clock.t += DUR["python"]
        self.records.append(self.clock.t - t0, 0, 1, 1, 1, 0, 0.0, 0.0, np.zeros(1), 1.0, 0)
        return np.zeros(1)


@pytest.mark.parametrize("read_cost, solves", [(0, 1), (7, 1), (7, 2)])
def test_breakdown_is_exact_with_a_fake_clock(read_cost, solves):
    """The breakdown of a step whose pieces take known times on an injected clock, with a known
    cost per clock read (wrapper cost 2 reads per call, 1 of them inside the wrapper's window) and
    one or two solves per step (the presolve's): every piece exactly, nothing double-counted (the
    linearisation kernel runs inside the QP data update), the instrumentation removed."""
    clock = _FakeClock(read_cost)
    ctrl = _FakeController(clock, solves)
    inst = _Instrumented(ctrl, 2, wrap_total=2 * read_cost, wrap_inside=read_cost, clock=clock)
    for k in range(2):
        inst.step(None)
    expected = {"linearisation_kernel": DUR["evaluate"], "qp_data_update": DUR["write"],
                "osqp_update_matrices": DUR["update_matrices"],
                "osqp_update_bounds": solves * (DUR["update_bounds"] + DUR["warm_start"]),
                "osqp_solve": solves * DUR["osqp_own"], "osqp_solve_call": solves * (DUR["solve"] - DUR["osqp_own"]),
                "python_overhead": DUR["python"]}
    expected["total"] = sum(expected.values())
    for row in inst.rows:
        assert dict(zip(PIECES, row)) == pytest.approx(expected, rel=0, abs=1e-9)  # OSQP reports seconds


def test_active_flags_and_figures():
    ocp = robot_problem("A", "realtime")
    states = robot_arm_cart.table1_states()[:2]  # both start on the state bound |x1| = 135 deg

    def make(compiled=None):
        return RTIController(ocp, record_capacity=100, compiled=compiled)

    prof = profile_closed_loops(ocp, make, states, ["a", "b"], duration=1.0)
    for lp in prof.loops:
        assert lp.active.shape == (5, 5) and lp.breakdown_ns.shape == (5, 8)
        assert lp.active[0, 2]  # phi on its bound in the first sample
        assert not lp.active[:, 4].any()  # no fallback
    assert len(histogram_figure(prof).axes) == 3
    assert len(timeseries_figure(prof).axes) == 4  # two loops, each with its iteration twin axis


@pytest.mark.parametrize("argv", [["--histogram", "/nonexistent-dir/h.png"], ["--timeseries", "/nonexistent-dir/t.png"],
                                  ["--controller", "C"], ["--config", "fast"], ["--duration", "-1"],
                                  ["--x0", "0,0,0,0"]])
def test_cli_profile_errors_exit_2(argv):
    code, out, err = run_cli("profile", "--duration", "0.4", *argv)
    assert code == 2
    assert err.startswith("rti-qih: error:") and err.count("\n") == 1


def test_instrumentation_refuses_the_compiled_phases():
    """The pieces can be timed one by one only where they are separate calls (the Python phases)."""
    ctrl = RTIController(robot_problem("A", "realtime"), record_capacity=10)
    assert ctrl.compiled
    with pytest.raises(ValueError, match="ctrl: expected a controller with the Python phases"):
        _Instrumented(ctrl, 2, 0.0, 0.0)
