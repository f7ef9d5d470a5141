"""The latency profile (rti_qih/profiling.py) and the CLI verb ``profile``: JSON keys, breakdown
consistency, active-constraint flags and the PNGs.  No timing assertions."""
import contextlib
import io
import json

import numpy as np
import pytest

from rti_qih import cli
from rti_qih.models import robot_arm_cart
from rti_qih.profiling import histogram_figure, profile_closed_loops, timeseries_figure
from rti_qih.robot_example import robot_problem
from rti_qih.rti import RTIController

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
#: The keys documented in `rti-qih profile --help` (and the README).
PROFILE_KEYS = {"latency_us", "breakdown_us", "osqp_iterations", "status_counts", "active_constraint_steps",
                "steps", "loops", "instrumentation_us", "controller", "config", "N", "M", "delta", "plots", "note",
                "terminal", "facets"}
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
    assert js["plots"] == {"histogram": str(hist), "timeseries": str(ts)}
    assert hist.read_bytes()[:8] == PNG_MAGIC and ts.read_bytes()[:8] == PNG_MAGIC


def test_breakdown_pieces_do_not_double_count(profile_json):
    """python_overhead is what the timed pieces leave of the step: a piece timed twice (e.g. the
    linearisation kernel inside the QP data update) or an instrumentation cost subtracted too
    often would make it negative.  Every piece is positive, and the timed pieces together stay
    below the step total."""
    b = profile_json[0]["breakdown_us"]
    timed = BREAKDOWN_KEYS - {"total", "python_overhead"}
    assert all(b[k]["mean"] > 0 for k in timed)
    assert b["python_overhead"]["mean"] > 0
    assert sum(b[k]["mean"] for k in timed) < b["total"]["mean"]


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
