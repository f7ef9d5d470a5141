"""Every CLI verb on a problem file of a model with nx = 2, nu = 1, nh = 0 (the damped pendulum of
tests/problem_files, from its spec file, controller B, input bounds of its own), and bad problem files
through the CLI: exit status 2 and one line naming the key."""
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla

from reference_values import LOOP_KEYS, LOOP_STATE_KEYS
from rti_qih.horizon import shortest_feasible
from rti_qih.problem import Problem
from rti_qih.rti import RTIController
from tests.conftest import run_main

FILES = Path(__file__).resolve().parent / "problem_files"
PENDULUM = str(FILES / "damped_pendulum.toml")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
#: The file's input bound (the spec's is 2).
U_MAX = 1.5
#: The file's named states and its duration [s], delta [s].
STATES = {"left": [0.8, 0.0], "swing": [-0.5, 1.0]}
DURATION, DELTA = 2.0, 0.1
STEPS = round(DURATION / DELTA)

DEMO_KEYS = {"controller", "config", "solver", "terminal", "facets", "duration_s", "delta", "N", "states",
             "latency_us", "qp_status_counts", "steps", "warmup_s", "wall_time_s", "plot", "latency_note"}
#: A demo state's keys for a model other than the robot: the robot's x1 and T1, T2 columns become
#: max_abs_u, input_margin and state_margin.
DEMO_STATE_KEYS = {"x0_physical", "x0", "cost", "max_abs_u", "input_margin", "state_margin", "max_input_violation",
                   "max_state_violation", "terminal_reached", "terminal_time", "final_state_norm", "qp_status_counts",
                   "latency_us", "startup", "cpu_time_s", "max_terminal_level_over_alpha"}
PROFILE_KEYS = {"latency_us", "breakdown_us", "osqp_iterations", "status_counts", "active_constraint_steps",
                "steps", "loops", "instrumentation_us", "controller", "config", "N", "M", "delta", "plots", "note",
                "terminal", "terminal_rows", "facets"}
REGION_KEYS = {"controller", "config", "axes", "x0", "min_horizon_s", "max_horizon_s", "feasible_fraction", "points",
               "wall_time_s", "workers", "engine", "scheduler"}


@pytest.fixture(scope="module", autouse=True)
def kernel_cache(tmp_path_factory):
    """The spec file's kernels in a folder of this test session (not the user's cache)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RTI_QIH_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "problem_kernels"))  # shared by both modules
        yield


def run_json(argv):
    rc, out, err = run_main(argv + ["--json"])
    assert rc == 0, err
    assert out.count("\n") == 1, "one JSON object on one line"
    return json.loads(out)


def run_error(argv) -> str:
    rc, out, err = run_main(argv)
    assert rc == 2 and out == "", (rc, out, err)
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("rti-qih: error: "), err
    assert "Traceback" not in err
    return lines[0]


def check_inputs(u):
    u = np.asarray(u)
    assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= U_MAX + 1e-9)


@pytest.fixture(scope="module")
def problem():
    return Problem.load(PENDULUM)


# -- closed loops and the NLP ----------------------------------------------------------------
@pytest.fixture(scope="module")
def rti_loop():
    return run_json(["closed-loop", "--problem", PENDULUM, "--x0", "left"])


def test_closed_loop_from_a_named_state(rti_loop, problem):
    d = rti_loop
    x, u = np.array(d["x"]), np.array(d["u"])
    assert x.shape == (STEPS + 1, 2) and u.shape == (STEPS, 1)  # the file's duration and delta
    np.testing.assert_array_equal(x[0], STATES["left"])
    check_inputs(u)
    assert np.abs(u).max() == pytest.approx(U_MAX)  # the file's bound is active (the spec's 2 would not be)
    assert (d["controller"], d["config"], d["solver"], d["terminal"], d["facets"]) == ("B", "pendulum", "rti",
                                                                                        "polytope", 4)
    assert d["qp_status_counts"] == {"solved": STEPS} and d["terminal_reached"] is True
    E = problem.ocp.terminal.level(problem.model, np.stack([x[0], x[-1]]))
    assert E[1] < 0.05 * E[0]
    assert d["alpha"] == problem.ocp.terminal.alpha
    assert np.all(np.array(d["terminal_levels"]) <= d["alpha"] * (1 + 1e-6))


def test_closed_loop_rti_against_the_nlp(rti_loop):
    """The same state in the model's coordinates (numbers, not the name): the NLP's closed loop
    costs about what the RTI's does."""
    nlp = run_json(["closed-loop", "--problem", PENDULUM, "--x0", "0.8,0", "--solver", "nlp"])
    np.testing.assert_array_equal(nlp["x"][0], STATES["left"])
    check_inputs(nlp["u"])
    assert nlp["startup"] is None and nlp["solver"] == "nlp"
    assert rti_loop["cost"] == pytest.approx(nlp["cost"], rel=0.02)


def test_nlp_verb(problem):
    d = run_json(["nlp", "--problem", PENDULUM, "--x0=-0.5,1"])
    x, u = np.array(d["x"]), np.array(d["u"])
    assert d["feasible"] is True and x.shape == (11, 2) and u.shape == (10, 1)
    np.testing.assert_array_equal(x[0], STATES["swing"])
    check_inputs(u)
    assert d["terminal_level"] <= d["alpha"] * (1 + 1e-6)
    assert (d["controller"], d["config"]) == ("B", "pendulum")
    # the plan is the model's: x[1] is one RK4 interval of the pendulum (c = 0.2 from the file) from x[0]
    out = np.empty(2)
    problem.model.kernels.rk4_simulate(x[0], u[0], problem.model.p, DELTA / 50, 50, out)
    np.testing.assert_allclose(x[1], out, atol=1e-6)
    assert problem.model.params["c"] == 0.2


# -- terminal ingredients ----------------------------------------------------------------------
def test_terminal_verb_against_an_independent_design_B():
    d = run_json(["terminal", "--problem", PENDULUM])
    Q, R = np.diag([1.0, 0.5]), np.array([[0.1]])
    A, B = np.array([[0.0, 1.0], [-1.0, -0.2]]), np.array([[0.0], [1.0]])  # the Jacobians at 0, by hand
    K = -np.linalg.solve(R, B.T @ sla.solve_continuous_are(A, B, Q, R))
    P = sla.solve_continuous_lyapunov((A + B @ K + 0.3 * np.eye(2)).T, -(Q + K.T @ R @ K))
    np.testing.assert_allclose(d["K"], K, rtol=1e-9)
    np.testing.assert_allclose(d["P"], P, rtol=1e-9)
    assert (d["controller"], d["kappa"]) == ("B", 0.3) and d["polytope"]["carried"] == 4  # the file's [rti]
    assert run_json(["terminal", "--problem", PENDULUM, "--facets", "6"])["polytope"]["carried"] == 6


# -- demo, profile, loop -----------------------------------------------------------------------
def test_demo_runs_every_named_state(tmp_path):
    d = run_json(["demo", "--problem", PENDULUM, "--out", str(tmp_path)])
    assert set(d) == DEMO_KEYS and (d["controller"], d["config"], d["N"], d["delta"]) == ("B", "pendulum", 10, DELTA)
    assert d["steps"] == 2 * STEPS and d["duration_s"] == DURATION
    assert [e["x0"] for e in d["states"]] == list(STATES.values())
    for e in d["states"]:
        assert set(e) == DEMO_STATE_KEYS
        assert e["x0_physical"] == e["x0"]  # no display transform: shown as the model's coordinates
        assert e["input_margin"] == [pytest.approx(U_MAX - e["max_abs_u"][0])] and e["input_margin"][0] >= -1e-9
        assert e["state_margin"] is None  # nh = 0
        assert e["terminal_reached"] is True
    assert Path(d["plot"]).read_bytes()[:8] == PNG_MAGIC
    rc, out, _ = run_main(["demo", "--problem", PENDULUM, "--x0", "swing", "--duration", "0.5", "--no-plot"])
    assert rc == 0 and "initial state (x1, x2)" in out and "(-0.5, 1)" in out and "(0.8, 0)" not in out


def test_profile_verb(tmp_path):
    d = run_json(["profile", "--problem", PENDULUM, "--out", str(tmp_path)])
    assert set(d) == PROFILE_KEYS
    assert (d["controller"], d["config"], d["steps"]) == ("B", "pendulum", 2 * STEPS)
    assert [(loop["label"], loop["steps"]) for loop in d["loops"]] == [("(0.8, 0)", STEPS), ("(-0.5, 1)", STEPS)]
    # the file's [rti] carried = 4: the controller's QP carries 4 terminal rows
    assert (d["terminal"], d["facets"], d["terminal_rows"]) == ("polytope", 4, 4)
    for path in d["plots"].values():
        assert Path(path).read_bytes()[:8] == PNG_MAGIC


def test_loop_verb():
    d = run_json(["loop", "--problem", PENDULUM, "--x0", "swing", "--duration", "1"])
    assert set(d) == LOOP_KEYS and d["samples"] == 10 and len(d["states"]) == 1
    e = d["states"][0]
    assert set(e) == LOOP_STATE_KEYS and e["x0"] == STATES["swing"] and e["inputs_finite"] is True
    assert e["state_margin"] is None and e["input_margin"][0] >= -1e-9 and e["max_input_violation"] == 0.0


# -- region -------------------------------------------------------------------------------------
REGION = ["region", "--problem", PENDULUM, "--axis", "x1:-0.4:0:0.4", "--axis", "x2:0:0.5:0.5", "--max-horizon", "0.5"]


@pytest.fixture(scope="module")
def region_map():
    return run_json(REGION + ["--workers", "1"])


def test_region_over_two_state_axes(region_map, problem):
    d = region_map
    assert set(d) == REGION_KEYS and d["points"] == 4
    assert [(a["state"], a["index"], a["unit"], a["values"]) for a in d["axes"]] == [
        ("x1", 0, "rad", [-0.4, 0.0]), ("x2", 1, "rad/s", [0.0, 0.5])]
    assert d["x0"] == [0.0, 0.0] and d["max_horizon_s"] == 0.5
    # every point is the file's problem at that state: its shortest horizon found point by point
    ocps = {N: problem.with_horizon(N * DELTA) for N in range(1, 6)}
    for i, a in enumerate(d["axes"][0]["values"]):
        for j, b in enumerate(d["axes"][1]["values"]):
            N = shortest_feasible(ocps.get, np.array([a, b]), range(1, 6), tol=1e-6)
            assert d["min_horizon_s"][i][j] == (None if N is None else pytest.approx(N * DELTA)), (a, b)
    # the origin lies in the terminal region: feasible with one interval; (-0.4, 0) lies outside it
    assert d["min_horizon_s"][1][0] == 0.1
    assert problem.ocp.terminal.level(problem.model, np.array([-0.4, 0.0])) > problem.ocp.terminal.alpha
    assert d["min_horizon_s"][0][0] > 0.1


def test_region_on_dask_and_resumed(region_map, tmp_path):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False, protocol="tcp://",
                                  host="127.0.0.1", dashboard_address=None) as cluster:
        d = run_json(REGION + ["--scheduler", cluster.scheduler_address])
    assert (d["engine"], d["workers"]) == ("dask", 2)
    assert d["min_horizon_s"] == region_map["min_horizon_s"]
    log = tmp_path / "map.jsonl"
    first = run_json(REGION + ["--workers", "1", "--resume", str(log)])
    assert first["min_horizon_s"] == region_map["min_horizon_s"]
    lines = log.read_text().splitlines()
    assert len(lines) == 1 + 4  # the header and one line per point
    again = run_json(REGION + ["--workers", "1", "--resume", str(log)])
    assert again["min_horizon_s"] == region_map["min_horizon_s"] and log.read_text().splitlines() == lines
    other = REGION[:4] + ["x1:-0.4:0:0.2"] + REGION[5:]  # another grid: refused, the file untouched
    assert "holds a different grid or problem" in run_error(other + ["--workers", "1", "--resume", str(log)])
    assert log.read_text().splitlines() == lines


def test_region_plot(region_map, tmp_path):
    plot = tmp_path / "map.png"
    rc, out, err = run_main(REGION + ["--workers", "1", "--plot", str(plot)])
    assert rc == 0, err
    assert plot.read_bytes()[:8] == PNG_MAGIC and "x1  x2" in out


# -- the C export ------------------------------------------------------------------------------------
def test_c_export_of_a_problem_file(tmp_path, problem):
    """The exported data are those of RTIController(problem.ocp, problem.options) reset at the file's
    first state (presolve from the file's [rti])."""
    from codegen.c_export import data_source, main

    out = tmp_path / "c"
    assert main([str(out), "--problem", PENDULUM]) == 0
    ctrl = RTIController(problem.ocp, problem.options)
    ctrl.reset(problem.states["left"])
    header, source = data_source(ctrl)
    assert (out / "rti_data.h").read_text() == header and (out / "rti_data.c").read_text() == source
    assert "#define RTI_PRESOLVE 1" in header and "#define RTI_NX 2" in header and "#define RTI_NH 0" in header
    with pytest.raises(SystemExit) as exc:
        main([str(tmp_path / "d"), "--problem", PENDULUM, "--controller", "B"])
    assert exc.value.code == 2


# -- states and options on the command line ---------------------------------------------------------
@pytest.mark.parametrize("argv, fragment", [
    (["closed-loop", "--problem", PENDULUM, "--x0", "right"],
     "closed-loop: argument --x0: expected a state name of damped_pendulum.toml (left, swing)"),
    (["nlp", "--problem", PENDULUM, "--x0", "1,2,3"], "nlp: argument --x0: expected 2 comma-separated finite numbers"),
    (["closed-loop", "--problem", PENDULUM, "--x0", "left", "--controller", "A"], "--controller: names one of the robot's"),
    (["demo", "--problem", PENDULUM, "--config", "paper"], "--config: names one of the robot's"),
    (["terminal", "--problem", str(FILES / "none.toml")], "--problem: expected an existing TOML problem file"),
    (REGION[:-4], "--axis: expected two state axes"),
    (REGION[:4] + ["x3:0:1:1"] + REGION[5:], "--axis: expected NAME:START:STOP:STEP with NAME a state of the model (x1, x2)"),
    (REGION[:4] + ["x2:0:1:1"] + REGION[5:], "--axis: expected two different states"),
    (REGION + ["--phi", "0:270:90"], "--phi: the robot's map"),
    (["region", "--axis", "x1:0:1:1", "--axis", "x2:0:1:1"], "--axis: with --problem FILE"),
    (["region", "--r", "0.5:1:0.5"], "required: --phi"),
])
def test_command_line_errors(argv, fragment):
    assert fragment in run_error(argv)


def test_the_files_rti_options_reach_the_controller(pendulum_copy):
    """An [rti] option of the file is the CLI controller's: a start-up SQP of one iteration."""
    path, text = pendulum_copy
    path.write_text(text.replace("presolve = true", "presolve = true\nstartup_max_iterations = 1"))
    d = run_json(["closed-loop", "--problem", str(path), "--x0", "left", "--duration", "0.5"])
    assert d["startup"]["iterations"] == 1 and d["startup"]["converged"] is False
    full = run_json(["closed-loop", "--problem", PENDULUM, "--x0", "left", "--duration", "0.5"])
    assert full["startup"]["iterations"] > 1 and full["startup"]["converged"] is True


# -- bad problem files ------------------------------------------------------------------------------
@pytest.fixture()
def pendulum_copy(tmp_path):
    """The pendulum's problem file and spec in a folder of the test (edited there)."""
    shutil.copy(FILES / "damped_pendulum.py", tmp_path)
    return tmp_path / "bad.toml", (FILES / "damped_pendulum.toml").read_text()


@pytest.mark.parametrize("old, new, fragment", [
    ("[design]\ncontroller", "[design]\n#controller", "bad.toml: design.controller: expected a string (missing key)"),
    ("kappa = 0.3", 'kappa = "0.3"', "bad.toml: design.kappa: expected a finite number, got '0.3'"),
    ('spec = "damped_pendulum.py"', 'spec = "no_such_model.py"', "bad.toml: model.spec: expected an existing .py file"),
    ("Q = [1.0, 0.5]", "Q = [1.0, 0.5, 0.5]", "bad.toml: design.Q: expected 2 diagonal weights or a 2x2 matrix"),
    ("horizon = 1.0", "horizon = 0.95", "bad.toml: ocp.horizon: expected a positive multiple of ocp.delta = 0.1 s"),
    ("duration = 2.0", "duraton = 2.0", "bad.toml: simulation.duraton: expected one of the keys ['duration']"),
])
@pytest.mark.parametrize("verb", ["closed-loop", "demo", "nlp", "terminal", "profile", "loop", "region"])
def test_bad_problem_files_exit_2_naming_the_key(pendulum_copy, old, new, fragment, verb):
    path, text = pendulum_copy
    assert old in text
    path.write_text(text.replace(old, new))
    extra = {"closed-loop": ["--x0", "left"], "nlp": ["--x0", "left"],
             "region": ["--axis", "x1:0:1:1", "--axis", "x2:0:1:1"]}.get(verb, [])
    assert run_error([verb, "--problem", str(path), *extra]).startswith(f"rti-qih: error: {fragment}")
