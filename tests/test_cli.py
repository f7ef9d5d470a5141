"""The rti-qih CLI (docs/design.md §3), its latency statistics and its plots.

Verbs run in-process through ``rti_qih.cli.main``; the demo and one error also as a real
subprocess (``python -m rti_qih.cli``), which is what a user runs.  JSON key sets are checked
exactly: the docs/design.md §3 keys plus the documented extras.
"""
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from reference_values import LOOP_KEYS, LOOP_STATE_KEYS, TABLE1_MIN_HORIZON_S
from rti_qih import cli
from rti_qih.closed_loop import simulate
from rti_qih.latency import PERCENTILE_KEYS, format_latency, percentiles_us, phase_latency_us
from rti_qih.models import robot_arm_cart
from rti_qih.plots import profile_figure, save_profiles
from rti_qih.robot_example import robot_problem
from rti_qih.rti import RTIController
from tests.conftest import run_main

REPO = Path(__file__).resolve().parents[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
U_MAX = np.array([20.0, 10.0])
X1_MAX = robot_arm_cart.X1_MAX

CLOSED_LOOP_DOC_KEYS = {"t", "x", "u", "cost", "max_input_violation", "max_state_violation", "terminal_reached",
                           "qp_status_counts", "latency_us", "cpu_time_s"}
CLOSED_LOOP_EXTRA_KEYS = {"controller", "config", "solver", "terminal", "facets", "terminal_time", "startup",
                          "terminal_levels", "alpha"}
NLP_DOC_KEYS = {"feasible", "cost", "u", "x", "solve_time_s"}
NLP_EXTRA_KEYS = {"status", "iterations", "terminal_level", "alpha", "max_violation", "violated_constraint",
                  "controller", "config"}
TERMINAL_KEYS = {"controller", "P", "K", "alpha", "kappa", "polytope", "binding_constraint", "alpha_seconds"}
DEMO_KEYS = {"controller", "config", "solver", "terminal", "facets", "duration_s", "delta", "N", "states",
             "latency_us", "qp_status_counts", "steps", "warmup_s", "wall_time_s", "plot", "latency_note"}
DEMO_STATE_KEYS = {"x0_physical", "x0", "cost", "max_abs_x1_deg", "x1_margin_deg", "max_abs_T1", "max_abs_T2",
                   "T1_margin", "T2_margin", "max_input_violation", "max_state_violation", "terminal_reached",
                   "terminal_time", "final_state_norm", "qp_status_counts", "latency_us", "startup", "cpu_time_s",
                   "max_terminal_level_over_alpha"}
STARTUP_KEYS = {"iterations", "qp_iterations", "time_s", "converged"}


def run_json(argv):
    rc, out, err = run_main(argv + ["--json"])
    assert rc == 0, err
    assert out.count("\n") == 1, "one JSON object on one line"
    return json.loads(out)


def check_latency(lat, zero_prepare=False):
    assert set(lat) == {"prepare", "feedback", "total"}
    for phase in lat.values():
        assert set(phase) == set(PERCENTILE_KEYS)
        assert 0.0 <= phase["p50"] <= phase["p90"] <= phase["p99"] <= phase["max"]
    if zero_prepare:
        assert lat["prepare"] == {k: 0.0 for k in PERCENTILE_KEYS}
        assert lat["feedback"] == lat["total"]
    else:
        assert lat["total"]["p50"] > 0.0 and lat["total"]["max"] >= lat["feedback"]["max"]


# -- latency ---------------------------------------------------------------------------------
def test_percentiles_us_converts_ns_and_interpolates():
    ns = np.arange(1, 101) * 1000  # 1 .. 100 us
    p = percentiles_us(ns)
    assert list(p) == list(PERCENTILE_KEYS)
    assert p["p50"] == pytest.approx(50.5) and p["p90"] == pytest.approx(90.1)
    assert p["p99"] == pytest.approx(99.01) and p["max"] == 100.0
    assert percentiles_us([2500]) == {"p50": 2.5, "p90": 2.5, "p99": 2.5, "max": 2.5}


@pytest.mark.parametrize("bad, exc", [([], ValueError), ([1.0, -1.0], ValueError), ([np.nan], ValueError),
                                      (["x"], TypeError)])
def test_percentiles_us_rejects_bad_samples(bad, exc):
    with pytest.raises(exc, match="ns"):
        percentiles_us(bad)


def test_phase_latency_total_is_the_per_step_sum():
    prep, feed = np.array([10_000, 1_000, 1_000]), np.array([1_000, 10_000, 1_000])
    lat = phase_latency_us(prep, feed)
    assert lat["total"]["max"] == 11.0  # not prepare max + feedback max = 20
    assert lat["prepare"]["max"] == lat["feedback"]["max"] == 10.0
    with pytest.raises(ValueError, match="same number of steps"):
        phase_latency_us(prep, feed[:2])
    text = format_latency(lat)
    assert text.count("\n") == 2 and "total" in text and "p99" in text


# -- --x0 parsing ----------------------------------------------------------------------------
def test_parse_x0_accepts_table1_form():
    assert cli.parse_x0("23,-1,0.27,-1") == (23.0, -1.0, 0.27, -1.0)
    assert cli.parse_x0(" 280, 0, 1.0, 0 ") == (280.0, 0.0, 1.0, 0.0)  # outside 0..270 deg: allowed


# -- closed-loop -----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def closed_loop_rti():
    return run_json(["closed-loop", "--controller", "A", "--config", "realtime", "--solver", "rti",
                     "--x0", "240,1.0,1.0,1.0", "--duration", "10"])


def test_closed_loop_rti_json_keys_and_conventions(closed_loop_rti):
    d = closed_loop_rti
    assert set(d) == CLOSED_LOOP_DOC_KEYS | CLOSED_LOOP_EXTRA_KEYS
    t, x, u = np.array(d["t"]), np.array(d["x"]), np.array(d["u"])
    assert t.shape == (51,) and t[0] == 0.0 and t[-1] == pytest.approx(10.0)
    assert x.shape == (51, 4) and u.shape == (50, 2)
    # x in deviation coordinates, x[0] the given initial state
    np.testing.assert_allclose(x[0], robot_arm_cart.to_deviation([240, 1.0, 1.0, 1.0]), atol=1e-15)
    assert np.all(np.abs(u) <= U_MAX + 1e-12)
    assert np.all(np.abs(x[:, 0]) <= X1_MAX + 1e-3)
    assert d["max_input_violation"] == 0.0 and d["max_state_violation"] <= 1e-3
    assert d["terminal_reached"] is True and 0.0 < d["terminal_time"] < 10.0
    assert np.linalg.norm(x[-1]) < 5e-2  # A-realtime settles slowly: 0.026 at 10 s (the NLP loop alike)
    assert d["qp_status_counts"] == {"solved": 50}
    check_latency(d["latency_us"])
    assert set(d["startup"]) == STARTUP_KEYS and d["startup"]["converged"] is True
    assert (d["controller"], d["config"], d["solver"], d["terminal"], d["facets"]) == ("A", "realtime", "rti",
                                                                                          "polytope", None)
    # every plan's terminal node inside the exact ellipsoid (the default terminal set is inner)
    levels = np.array(d["terminal_levels"])
    assert levels.shape == (50,) and d["alpha"] == robot_problem("A", "realtime").terminal.alpha
    assert np.all(levels <= d["alpha"] * (1 + 1e-6)) and levels.max() > 0.99 * d["alpha"]


def test_closed_loop_cost_is_the_library_closed_loop_cost(closed_loop_rti):
    """The CLI reports what simulate() computes with a fresh controller (the warm-up runs on a
    throw-away one, so nothing that ran before in the process changes the result)."""
    ocp = robot_problem("A", "realtime")
    ctrl = RTIController(ocp)
    res = simulate(ctrl, ocp, robot_arm_cart.to_deviation([240, 1.0, 1.0, 1.0]), 10.0)
    assert closed_loop_rti["cost"] == pytest.approx(res.cost, rel=1e-12)
    np.testing.assert_allclose(closed_loop_rti["terminal_levels"], ctrl.terminal_levels(), rtol=1e-12, atol=0)
    np.testing.assert_allclose(closed_loop_rti["u"], res.u, rtol=0, atol=1e-12)


def test_closed_loop_nlp_json(capsys):
    assert cli.main(["closed-loop", "--solver", "nlp", "--x0", "0,0,0.3,0", "--duration", "2", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert set(d) == CLOSED_LOOP_DOC_KEYS | CLOSED_LOOP_EXTRA_KEYS
    assert np.array(d["u"]).shape == (10, 2) and np.all(np.abs(d["u"]) <= U_MAX + 1e-12)
    assert d["qp_status_counts"] == {"optimal": 10}  # the NLP's statuses
    check_latency(d["latency_us"], zero_prepare=True)
    assert d["startup"] is None and d["solver"] == "nlp" and d["terminal"] == "ellipsoid"
    levels = np.array(d["terminal_levels"])  # the exact NMPC's plans meet E(x_N) <= alpha to SLSQP's tolerance
    assert levels.shape == (10,) and np.all(levels <= d["alpha"] * (1 + 1e-4)) and levels.max() > 0.99 * d["alpha"]


def test_closed_loop_polytope_and_human_summary(capsys):
    assert cli.main(["closed-loop", "--x0", "23,-1,0.27,-1", "--terminal", "polytope", "--facets", "16",
                     "--duration", "4"]) == 0
    out = capsys.readouterr().out
    assert "terminal set polytope (16 facets)" in out and "20 steps of 0.2 s" in out
    status = next(line for line in out.splitlines() if "step status:" in line)
    assert sum(int(item.split()[-1]) for item in status.split(":", 1)[1].split(",")) == 20
    assert "excludes Numba compilation" in out
    assert [line.split()[0] for line in out.splitlines()[-3:]] == ["prepare", "feedback", "total"]


# -- nlp, terminal -----------------------------------------------------------------------------
def test_nlp_json_keys_and_shapes():
    d = run_json(["nlp", "--controller", "A", "--config", "realtime", "--x0", "0,0,0.3,0"])
    assert set(d) == NLP_DOC_KEYS | NLP_EXTRA_KEYS
    u, x = np.array(d["u"]), np.array(d["x"])
    assert u.shape == (5, 2) and x.shape == (6, 4)  # N = 5 intervals, nodes 0..N
    np.testing.assert_allclose(x[0], robot_arm_cart.to_deviation([0, 0, 0.3, 0]), atol=1e-15)
    assert d["feasible"] is True and d["status"] == "optimal" and d["violated_constraint"] is None
    assert np.all(np.abs(u) <= U_MAX + 1e-12)
    assert d["terminal_level"] <= d["alpha"] * (1 + 1e-8)
    assert d["cost"] > d["terminal_level"] > 0.0


def test_nlp_infeasible_state_is_a_result_not_an_error():
    """phi = 280 deg violates the state bound: the NLP says so (feasible false, exit 0)."""
    d = run_json(["nlp", "--x0", "280,0,0.5,0"])
    assert d["feasible"] is False and d["status"] == "infeasible"
    assert d["violated_constraint"].startswith("path")


def test_terminal_json_keys(capsys):
    assert cli.main(["terminal", "--controller", "a", "--facets", "16", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert set(d) == TERMINAL_KEYS
    assert d["controller"] == "A" and d["kappa"] is None and d["polytope"]["carried"] == 16
    poly = d["polytope"]  # the fine polytope: 2 n G^3 facets, level c^2, volume ratio >= c^4
    assert poly["facets"] == 8 * poly["cells"] ** 3 and poly["level"] >= 0.9999
    assert poly["volume_ratio"] == pytest.approx(poly["level"] ** 2, rel=1e-12)
    assert np.array(d["P"]).shape == (4, 4) and np.array(d["K"]).shape == (2, 4)
    assert 2.9 < d["alpha"] < 3.0


# -- demo ------------------------------------------------------------------------------------
def _subprocess_env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env["MPLBACKEND"] = "Agg"
    return env


def test_demo_subprocess_json_png(tmp_path):
    """The real command: four Table 1 states, 10 s each, inputs in U, margins, PNG in the cwd."""
    proc = subprocess.run([sys.executable, "-m", "rti_qih.cli", "demo", "--json"], cwd=tmp_path,
                          env=_subprocess_env(), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    d = json.loads(proc.stdout)
    assert set(d) == DEMO_KEYS
    assert (d["controller"], d["config"], d["solver"], d["terminal"], d["N"]) == ("A", "realtime", "rti",
                                                                                   "polytope", 5)
    assert d["steps"] == 200 and d["qp_status_counts"] == {"solved": 200}
    assert "excludes Numba compilation" in d["latency_note"]
    check_latency(d["latency_us"])
    assert len(d["states"]) == 4
    for e, phys in zip(d["states"], robot_arm_cart.TABLE1_STATES):
        assert set(e) == DEMO_STATE_KEYS
        assert tuple(e["x0_physical"]) == phys
        assert e["max_input_violation"] == 0.0 and e["max_state_violation"] <= 1e-3
        assert e["max_abs_T1"] <= 20.0 and e["max_abs_T2"] <= 10.0
        assert e["T1_margin"] == pytest.approx(20.0 - e["max_abs_T1"]) and e["T1_margin"] >= 0.0
        assert e["T2_margin"] >= 0.0
        # two states start on the bound |x1| = 135 deg: margin 0 (to the bound's tolerance), never negative
        assert e["max_abs_x1_deg"] <= 135.0 + math.degrees(1e-3)
        assert e["x1_margin_deg"] == pytest.approx(135.0 - e["max_abs_x1_deg"], abs=1e-9)
        assert e["terminal_reached"] and 0.0 < e["terminal_time"] < 10.0
        assert e["final_state_norm"] < 5e-2
        assert e["qp_status_counts"] == {"solved": 50}
        assert set(e["startup"]) == STARTUP_KEYS and e["startup"]["converged"]
        assert 0.99 < e["max_terminal_level_over_alpha"] <= 1 + 1e-6
        check_latency(e["latency_us"])
    png = tmp_path / "rti_qih_demo.png"
    assert d["plot"] == "rti_qih_demo.png" and png.stat().st_size > 10_000
    assert png.read_bytes()[:8] == PNG_MAGIC


def test_demo_human_table(capsys, tmp_path):
    plot = tmp_path / "demo.png"
    assert cli.main(["demo", "--duration", "2", "--terminal", "ellipsoid", "--plot", str(plot)]) == 0
    out = capsys.readouterr().out
    assert "terminal set ellipsoid" in out and "max E/a" in out
    for phys in ("(0, 0, 0.3, 0)", "(270, 0, 1, 0)", "(240, 1, 1, 1)", "(23, -1, 0.27, -1)"):
        assert phys in out
    assert "max|x1| deg (margin)" in out and "t in Omega" in out and "p99 us" in out
    assert "excludes Numba compilation" in out and f"plot: {plot}" in out
    assert plot.read_bytes()[:8] == PNG_MAGIC


# -- errors ----------------------------------------------------------------------------------
CL = ["closed-loop", "--x0"]


@pytest.mark.parametrize("argv, fragment", [
    (CL + ["a,b,c,d"], "--x0: expected 4 numbers"),
    (CL + ["a,b,c"], "--x0: expected 4 comma-separated numbers"),
    (CL + ["1,2,3"], "--x0: expected 4 comma-separated numbers"),
    (CL + ["nan,0,0.3,0"], "--x0: expected finite numbers"),
    (["nlp", "--x0", "0,0,inf,0"], "--x0: expected finite numbers"),
    (CL + ["0,0,0,0"], "--x0: R (the arm radius) must be > 0"),
    (CL + ["0,0,-0.3,0"], "--x0: R (the arm radius) must be > 0"),
    (CL + ["-10,0,0.5,0"], "--x0=-10,0,0.5,0"),
    (["closed-loop"], "required: --x0"),
    (CL + ["0,0,0.3,0", "--controller", "C"], "--controller: invalid choice"),
    (CL + ["0,0,0.3,0", "--config", "fast"], "--config: invalid choice"),
    (CL + ["0,0,0.3,0", "--solver", "ipopt"], "--solver: invalid choice"),
    (CL + ["0,0,0.3,0", "--duration", "-1"], "--duration: expected a positive"),
    (CL + ["0,0,0.3,0", "--duration", "0.3"], "duration: expected a positive multiple of delta=0.2"),
    (CL + ["0,0,0.3,0", "--solver", "nlp", "--terminal", "polytope"], "--terminal polytope"),
    (CL + ["0,0,0.3,0", "--terminal", "ellipsoid", "--facets", "8"], "--facets: only with --terminal polytope"),
    (CL + ["0,0,0.3,0", "--solver", "nlp", "--facets", "8"], "--facets: an RTI option"),
    (CL + ["0,0,0.3,0", "--solver", "nlp", "--presolve"], "--presolve: an RTI option"),
    (["terminal", "--facets", "0"], "--facets: expected a positive integer"),
    (["terminal", "--facets", "2"], "facets"),
    (["terminal", "--controller", "Z"], "--controller: invalid choice"),
    (["demo", "--plot", "/nonexistent-dir/x.png"], "--plot: directory"),
    (["demo", "--bogus"], "unrecognized arguments: --bogus"),
    (["frobnicate"], "invalid choice: 'frobnicate'"),
    ([], "required: VERB"),
])
def test_errors_exit_2_with_one_line(capsys, argv, fragment):
    assert cli.main(argv) == 2
    cap = capsys.readouterr()
    assert cap.out == ""
    lines = cap.err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("rti-qih: error: ")
    assert fragment in lines[0]
    assert "Traceback" not in cap.err


def test_error_subprocess_no_traceback():
    proc = subprocess.run([sys.executable, "-m", "rti_qih.cli", "closed-loop", "--x0", "a,b,c,d", "--json"],
                          env=_subprocess_env(), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.strip().splitlines() == [
        "rti-qih: error: closed-loop: argument --x0: expected 4 numbers PHI_DEG,DPHI,R,DR, got 'a,b,c,d' "
        "(see rti-qih closed-loop --help)"]


def test_help_exits_0(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["closed-loop", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "PHI_DEG,DPHI,R,DR" in out and "r must be > 0" in out


def test_json_output_is_strict():
    """NaN and inf never reach the JSON (they become null); numpy types become plain numbers."""
    assert cli._jsonable({"a": np.float64("nan"), "b": np.arange(2), "c": (np.int64(3), np.bool_(True))}) == \
        {"a": None, "b": [0, 1], "c": [3, True]}


# -- plots -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def two_runs():
    ocp = robot_problem("A", "realtime")
    x0 = robot_arm_cart.to_deviation([0, 0, 0.3, 0])
    a = simulate(RTIController(ocp, terminal=None), ocp, x0, 2.0)
    b = simulate(RTIController(ocp, terminal=None), ocp, x0, 1.0)
    return [("A", a, "-"), ("B", b, "-.")]


def test_profile_figure_styles_and_constraint_lines(two_runs):
    fig = profile_figure(two_runs, title="t")
    phi, r, T1, T2 = fig.axes
    styles = [line.get_linestyle() for line in phi.get_lines() if line.get_label() in ("A", "B")]
    assert styles == ["-", "-."]
    # phi in degrees on the physical scale, starting at 0 deg
    assert phi.get_lines()[0].get_ydata()[0] == pytest.approx(0.0, abs=1e-9)
    assert r.get_lines()[0].get_ydata()[0] == pytest.approx(0.3)
    hlines = {ax: sorted(ln.get_ydata()[0] for ln in ax.get_lines() if ln.get_linestyle() == ":")
              for ax in (phi, r, T1, T2)}
    assert hlines == {phi: [0.0, 270.0], r: [], T1: [-20.0, 20.0], T2: [-10.0, 10.0]}
    # inputs drawn as held steps: the first run's T1 values are its applied inputs (+ the last repeated)
    np.testing.assert_array_equal(T1.get_lines()[0].get_ydata(), np.r_[two_runs[0][1].u[:, 0], two_runs[0][1].u[-1, 0]])


def test_save_profiles_writes_png(tmp_path, two_runs):
    path = save_profiles(two_runs, tmp_path / "p.png")
    assert path.read_bytes()[:8] == PNG_MAGIC


def test_plot_input_errors(two_runs):
    with pytest.raises(ValueError, match="runs"):
        profile_figure([])
    with pytest.raises(TypeError, match=r"runs\[0\]"):
        profile_figure([("A", "not a result", "-")])
    with pytest.raises(ValueError, match="colors"):
        profile_figure(two_runs, colors=["k"])


def test_fig1_writes_the_state_figure_and_the_overview(tmp_path):
    """`rti-qih fig1 --solver rti` writes Fig. 1 for one Table 1 state and the four-state overview."""
    out = tmp_path / "fig1.png"
    status, stdout, _ = run_main(["fig1", "--solver", "rti", "--out", str(out), "--json"])
    assert status == 0
    paths = json.loads(stdout)["plots"]
    assert len(paths) == 2
    for p in paths:
        assert Path(p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("argv", [["fig1", "--state", "5"], ["fig1", "--out", "/no/such/dir/f.png"],
                                  ["fig1", "--solver", "qp"]])
def test_fig1_rejects_bad_arguments(argv):
    status, _, stderr = run_main(argv)
    assert status == 2
    assert stderr.count("\n") == 1 and "Traceback" not in stderr


@pytest.mark.slow
def test_table1_json_has_the_documented_keys():
    """`rti-qih table1 --json` (the closed loops of A and B with the NLP and the RTI, ~30 s)."""
    status, stdout, _ = run_main(["table1", "--json"])
    assert status == 0
    d = json.loads(stdout)
    assert set(d) == TABLE1_KEYS and all(set(row) == TABLE1_ROW_KEYS for row in d["rows"])
    assert len(d["rows"]) == 4
    assert d["min_horizon_s"] == {c: list(v) for c, v in TABLE1_MIN_HORIZON_S.items()}


def test_presolve_flag_gives_the_same_closed_loop(capsys):
    """closed-loop --presolve (RTIController(presolve=True)): every step solved and the closed-loop
    cost of the default controller to 1e-3 relative: the same QPs, each solved to OSQP's relative
    tolerance 1e-3 from another starting point (measured 1.3e-4 here)."""
    runs = []
    for extra in ([], ["--presolve"]):
        assert cli.main(["closed-loop", "--x0", "240,1,1,1", "--duration", "4", "--json", *extra]) == 0
        runs.append(json.loads(capsys.readouterr().out))
    assert runs[1]["qp_status_counts"] == {"solved": 20}
    assert abs(runs[1]["cost"] - runs[0]["cost"]) <= 1e-3 * runs[0]["cost"]


# -- --json verb by verb, documented keys exactly -------------------------------------------------
TABLE1_KEYS = {"duration_s", "nlp_tol", "rows", "totals", "paper_realtime_A_cpu_s", "paper_min_horizon_s",
               "cpu_time_note", "min_horizon_s", "wall_time_s"}
TABLE1_ROW_KEYS = {"index", "x0_physical", "x0", "cpu_s", "paper_cpu_s", "ratio_B_over_A", "realtime_A_cpu_s",
                   "cost", "max_state_violation", "nlp_status_counts"}
PROFILE_KEYS = {"latency_us", "breakdown_us", "osqp_iterations", "status_counts", "active_constraint_steps",
                "steps", "loops", "instrumentation_us", "controller", "config", "N", "M", "delta", "plots", "note",
                "terminal", "facets", "terminal_rows"}


def test_table1_json_keys_on_a_short_run(monkeypatch):
    """`rti-qih table1 --json` with the study cut to Table 1 state 1 and 1 s
    and the horizon search replaced by its known result (the search is tests/test_validation.py's
    table1 test and tests/test_horizon.py's; the full run is the slow test below): the documented
    keys of reproduction.table1 exactly."""
    from rti_qih import reproduction

    full = reproduction.table1
    monkeypatch.setattr(reproduction, "table1", lambda horizons=True: full([0], duration=1.0, horizons=horizons))
    monkeypatch.setattr(reproduction, "min_horizons", lambda states: {"A": [0.9], "B": [1.6]})
    d = run_json(["table1"])
    assert set(d) == TABLE1_KEYS
    (row,) = d["rows"]
    assert set(row) == TABLE1_ROW_KEYS and row["index"] == 0
    assert set(row["cpu_s"]) == {"A", "B"} and all(set(v) == {"nlp", "rti"} for v in row["cpu_s"].values())
    assert set(row["cost"]) == {"A", "B", "realtime_A"}
    assert d["duration_s"] == 1.0 and row["max_state_violation"] == 0.0


def test_fig1_json_has_only_the_plots(tmp_path):
    out = tmp_path / "f.png"
    d = run_json(["fig1", "--solver", "rti", "--state", "2", "--out", str(out)])
    assert set(d) == {"plots"} and d["plots"] == [str(out), str(tmp_path / "f_all.png")]


def test_loop_paced_json(tmp_path):
    """loop --paced --json: the documented keys with the paced extras per state, mode and period."""
    d = run_json(["loop", "--x0", "0,0,0.3,0", "--duration", "1", "--paced", "--period", "1ms"])
    assert set(d) == LOOP_KEYS and d["mode"] == "paced" and d["period_s"] == pytest.approx(1e-3)
    (state,) = d["states"]
    assert set(state) == LOOP_STATE_KEYS | {"release_late_us", "overruns"}
    assert set(state["release_late_us"]) == set(PERCENTILE_KEYS)
    assert state["samples"] == 5 and 0 <= state["overruns"] <= 5


POLY = ["--terminal", "polytope", "--facets", "16"]


@pytest.mark.parametrize("extra", [POLY, ["--terminal", "ellipsoid", "--presolve"], POLY + ["--presolve"]],
                         ids=["polytope", "presolve", "polytope-presolve"])
def test_rti_options_on_every_verb(tmp_path, extra):
    """--terminal polytope and --presolve on closed-loop, demo, loop and profile: the documented
    keys exactly, the terminal set reported, one status per step, inputs in U.  With the presolve
    the feedback continues from the presolve's iterates: at most 3 ADMM iterations (loop and
    profile report them)."""
    polytope = "polytope" in extra
    terminal, facets = ("polytope", 16) if polytope else ("ellipsoid", None)
    cl = run_json(["closed-loop", "--x0", "0,0,0.3,0", "--duration", "2", *extra])
    assert set(cl) == CLOSED_LOOP_DOC_KEYS | CLOSED_LOOP_EXTRA_KEYS
    assert (cl["terminal"], cl["facets"]) == (terminal, facets)
    assert sum(cl["qp_status_counts"].values()) == 10 and np.all(np.abs(cl["u"]) <= U_MAX)
    demo = run_json(["demo", "--duration", "0.4", "--no-plot", *extra])
    assert set(demo) == DEMO_KEYS and (demo["terminal"], demo["facets"]) == (terminal, facets)
    assert demo["steps"] == 8 and all(set(e) == DEMO_STATE_KEYS for e in demo["states"])
    loop = run_json(["loop", "--x0", "0,0,0.3,0", "--duration", "1", *extra])
    assert set(loop) == LOOP_KEYS and (loop["terminal"], loop["facets"]) == (terminal, facets)
    assert set(loop["states"][0]) == LOOP_STATE_KEYS and loop["samples"] == 5
    prof = run_json(["profile", "--x0", "0,0,0.3,0", "--duration", "1", "--no-plot", *extra])
    assert set(prof) == PROFILE_KEYS and (prof["terminal"], prof["facets"]) == (terminal, facets)
    assert prof["steps"] == 5 and prof["plots"] == {} and prof["terminal_rows"] == (16 if polytope else 1)
    if "--presolve" in extra and not polytope:  # the fine polytope's feedback can take more (docs/polytope.md)
        assert loop["states"][0]["osqp_iterations"]["max"] <= 3
        assert prof["osqp_iterations"]["max"] <= 3


def test_demo_margins_of_every_state_from_its_own_closed_loop(tmp_path, monkeypatch):
    """demo's margins of each Table 1 state against the same closed loop run here (a fresh
    controller of the demo's problem and terminal set, simulate over the same 2 s): the paper's
    bounds |T1| <= 20 Nm, |T2| <= 10 N and |x1| <= 135 deg minus the loop's largest |T1|, |T2|
    (sampled inputs) and |x1| (the plant's fine grid), each margin against its own bound."""
    from rti_qih.robot_example import terminal_set

    monkeypatch.chdir(tmp_path)
    d = run_json(["demo", "--duration", "2", "--no-plot"])
    ocp = robot_problem("A", "realtime")
    for e, phys in zip(d["states"], robot_arm_cart.TABLE1_STATES, strict=True):
        res = simulate(RTIController(ocp, terminal=terminal_set("A", "polytope")), ocp, robot_arm_cart.to_deviation(phys), 2.0)
        T1, T2 = np.abs(res.u).max(axis=0)
        x1_deg = math.degrees(np.abs(res.x_fine[:, 0]).max())
        assert (e["max_abs_T1"], e["max_abs_T2"]) == pytest.approx((T1, T2), rel=0, abs=1e-9), phys
        assert e["T1_margin"] == pytest.approx(20.0 - T1, rel=0, abs=1e-9), phys
        assert e["T2_margin"] == pytest.approx(10.0 - T2, rel=0, abs=1e-9), phys
        assert e["x1_margin_deg"] == pytest.approx(135.0 - x1_deg, rel=0, abs=1e-9), phys


def test_demo_no_plot_writes_nothing(tmp_path, monkeypatch):
    """demo --no-plot --json: plot null, no PNG in the working directory, the keys exactly."""
    monkeypatch.chdir(tmp_path)
    d = run_json(["demo", "--duration", "0.4", "--no-plot", "--terminal", "ellipsoid"])
    assert set(d) == DEMO_KEYS and d["plot"] is None
    assert list(tmp_path.iterdir()) == []
