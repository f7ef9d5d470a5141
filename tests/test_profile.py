"""The latency profile (rti_qih/profiling.py) and the CLI verb ``profile``: JSON keys, breakdown
consistency, active-constraint flags and the PNGs.  No timing assertions."""
import contextlib
import io
import json

import numpy as np
import pytest

from rti_qih import cli, rti_phases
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
                  "osqp_solve", "osqp_solve_call", "other", "total"}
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


#: Known pieces of one fake step [ns] (rti_phases.P_* order) and its clock reads.
PIECE_NS = {"linearisation_kernel": 1000, "qp_data_update": 200, "osqp_update_matrices": 300,
            "osqp_update_bounds": 70, "osqp_solve": 250, "osqp_solve_call": 150}
READS, OTHER_NS = 11, 77


class _FakeController:
    """The parts of an RTIController the instrumented pass reads: time_pieces() and the records; each
    step() writes known pieces, clock reads and a recorded total (the pieces, the rest, the reads)."""

    def __init__(self, read_ns):
        self.read_ns = read_ns
        self.records = StepRecords(4, 1)
        self.pieces = np.zeros(rti_phases.N_PIECES, dtype=np.int64)

    def time_pieces(self, on=True):
        return self.pieces

    def step(self, x):
        order = (rti_phases.P_LINEARISE, rti_phases.P_QP_DATA, rti_phases.P_UPDATE_MATRICES,
                 rti_phases.P_UPDATE_BOUNDS, rti_phases.P_SOLVE_OWN, rti_phases.P_SOLVE_CALL)
        for j, ns in zip(order, PIECE_NS.values()):
            self.pieces[j] += ns
        self.pieces[rti_phases.P_CLOCK_READS] += READS
        total = sum(PIECE_NS.values()) + OTHER_NS + READS * self.read_ns
        self.records.append(total - 100, 100, 1, 1, 1, 0, 0.0, 0.0, np.zeros(1), 1.0, 0)
        return np.zeros(1)


@pytest.mark.parametrize("read_ns", [0, 7])
def test_breakdown_is_exact_from_the_pieces(read_ns):
    """The breakdown of steps whose pieces, clock reads and recorded totals are known: every piece
    exactly, the rest as "other", the clock reads' cost removed from the total (the pieces are cleared
    before each step: two steps give the same row)."""
    inst = _Instrumented(_FakeController(read_ns), 2, read_ns)
    for k in range(2):
        inst.step(None)
    expected = {**PIECE_NS, "other": OTHER_NS}
    expected["total"] = sum(expected.values())
    for row in inst.rows:
        assert dict(zip(PIECES, row)) == pytest.approx(expected, rel=0, abs=1e-9)


def test_the_compiled_phases_time_their_pieces():
    """With time_pieces on, a step of the compiled phases (ellipsoid terminal row, no presolve: one
    linearisation, one matrix update, one bound update, warm start and solve) times each piece and takes
    11 clock reads; the pieces add up to less than the recorded step; with it off nothing is timed."""
    ocp = robot_problem("A", "realtime")
    ctrl = RTIController(ocp, terminal="ellipsoid", record_capacity=10)
    ctrl.reset(robot_arm_cart.table1_states()[0])
    pieces = ctrl.time_pieces(True)
    x = np.array(robot_arm_cart.table1_states()[0])
    for _ in range(3):
        pieces[:] = 0
        ctrl.step(x)
        assert pieces[rti_phases.P_CLOCK_READS] == 11
        assert np.all(pieces[:rti_phases.P_SOLVE_CALL + 1] > 0)
        rec = ctrl.records
        i = (rec.count - 1) % rec.capacity
        assert pieces[:rti_phases.P_CLOCK_READS].sum() < rec.prepare_ns[i] + rec.feedback_ns[i]
    ctrl.time_pieces(False)
    pieces[:] = 0
    ctrl.step(x)
    assert np.all(pieces == 0)


def test_active_flags_and_figures():
    ocp = robot_problem("A", "realtime")
    states = robot_arm_cart.table1_states()[:2]  # both start on the state bound |x1| = 135 deg

    def make():
        return RTIController(ocp, record_capacity=100)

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
