"""Minimal-horizon maps (rti_qih.region, rti-qih region): grid semantics, agreement with Table 1's
minimal horizons, the same map from every engine, resume after a kill, bad grids, A's feasible set
containing B's.

References: the Table 1 horizons come from rti_qih.reproduction.min_horizons and the other grid
points from rti_qih.horizon.minimal_horizon (the existing path, called point by point here); the
engines are compared with the in-process map.  Realtime configuration in CI (paper configuration
behind the slow marker).
"""
import functools
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from rti_qih.grid import parse_axis
from rti_qih.horizon import minimal_horizon
from rti_qih.models import cart_pendulum, robot_arm_cart
from rti_qih.ocp import configuration, make_ocp
from rti_qih.reproduction import min_horizons
from rti_qih.region import RobotProblem, minimal_horizon_map
from rti_qih.resume_log import ResumeLog
from rti_qih.robot_example import terminal_design
from rti_qih import terminal as T
from tests.conftest import run_main

REPO = Path(__file__).resolve().parents[1]
REGION_KEYS = {"controller", "config", "phi_deg", "r", "dphi", "dr", "min_horizon_s", "max_horizon_s",
               "feasible_fraction", "points", "wall_time_s", "workers", "engine", "scheduler"}
#: The comparison grid: phi {0, 45, ..., 270} deg x r {0.3, 0.65, 1.0} m at rest, T_p up to 1 s.
GRID = ["--phi", "0:270:45", "--r", "0.3:1:0.35", "--max-horizon", "1"]
GRID_PHI, GRID_R = np.arange(0.0, 271.0, 45.0), np.array([0.3, 0.65, 1.0])


@pytest.fixture(scope="module", autouse=True)
def single_threaded_blas():
    """The references (minimal_horizon in this process) with single-threaded BLAS, as the map
    computes (rti_qih.region, "BLAS threads"): the same arithmetic, and 10x faster on a loaded machine."""
    with threadpool_limits(limits=1, user_api="blas"):
        yield


def region_json(argv):
    rc, out, err = run_main(["region", *argv, "--json"])
    assert rc == 0, err
    assert out.count("\n") == 1 and err == "", "one JSON line on stdout, nothing on stderr"
    d = json.loads(out)
    assert set(d) == REGION_KEYS
    return d


@pytest.fixture(scope="module")
def maps():
    """Both controllers' maps on GRID, in this process (the reference of the engine comparisons)."""
    return {c: region_json(["--controller", c, *GRID, "--workers", "1"]) for c in "AB"}


# -- grids ---------------------------------------------------------------------------------
@pytest.mark.parametrize("text, expected", [("0:270:270", [0.0, 270.0]), ("0:270:100", [0.0, 100.0, 200.0]),
                                            ("0.3:1:0.1", [0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0]),
                                            ("5:5:1", [5.0]), (" 0 : 1 : 0.5 ", [0.0, 0.5, 1.0])])
def test_grid_includes_stop_when_on_the_grid(text, expected):
    assert parse_axis(text, "--phi").values.tolist() == expected


@pytest.mark.parametrize("argv, message", [
    (["--phi=", "--r", "0.3:1:0.1"], "argument --phi: empty grid"),
    (["--phi", "270:0:10", "--r", "0.3:1:0.1"], "argument --phi: reversed grid, STOP 0 < START 270"),
    (["--phi", "0:270:0", "--r", "0.3:1:0.1"], "argument --phi: STEP must be positive, got 0"),
    (["--phi", "0:270:10", "--r", "0.3:one:0.1"], "argument --r: expected numbers in START:STOP:STEP"),
    (["--phi", "0:270:10", "--r", "0.3:1"], "argument --r: expected START:STOP:STEP"),
    (["--phi", "0:270:1", "--r", "0.3:1:0.1"], "--phi, --r: 271 x 8 = 2168 points, more than 2000 without --resume"),
    (["--phi", "0:270:10", "--r", "0:1:0.1"], "--r: expected arm radii > 0 m"),
    (["--phi", "0:270:10", "--r", "0.3:1:0.1", "--max-horizon", "0.5"], "--max-horizon: expected a multiple of delta"),
    (["--phi", "0:270:10", "--r", "0.3:1:0.1", "--dphi", "nan"], "argument --dphi: expected a finite number, got 'nan'"),
    (["--phi", "0:270:10", "--r", "0.3:1:0.1", "--dr", "fast"], "argument --dr: expected a real number, got 'fast'"),
])
def test_bad_grid_one_line_error(argv, message):
    rc, out, err = run_main(["region", *argv])
    assert rc == 2 and out == ""
    assert err.count("\n") == 1 and err.startswith("rti-qih: error: ") and message in err, err


def test_resume_lifts_the_point_limit_and_refuses_another_problem(tmp_path):
    """A one-point map written with --resume; the same file with another grid, controller or
    configuration is refused by name (checked before any computation: the 2168-point grid would
    take minutes)."""
    f = tmp_path / "map.jsonl"
    d = region_json(["--phi", "135:135:1", "--r", "0.635:0.635:1", "--max-horizon", "0.2", "--resume", str(f)])
    assert d["min_horizon_s"] == [[0.2]]  # the steady state is in Omega: N = 1 is feasible
    lines = f.read_text().splitlines()
    assert len(lines) == 2 and json.loads(lines[1]) == {"i": 0, "N": 1, "min_horizon_s": 0.2}
    for argv, named in ((["--phi", "0:270:1", "--r", "0.3:1:0.1"], "points 1 in the file, 2168 here"),
                        (["--phi", "135:135:1", "--r", "0.7:0.7:1"], "r [0.635] in the file, [0.7] here"),
                        (["--phi", "135:135:1", "--r", "0.635:0.635:1", "--controller", "B"],
                         "controller 'A' in the file, 'B' here"),
                        (["--phi", "135:135:1", "--r", "0.635:0.635:1", "--config", "paper"],
                         "config 'realtime' in the file, 'paper' here")):
        rc, out, err = run_main(["region", *argv, "--max-horizon", "0.2", "--resume", str(f)])
        assert rc == 2 and err.count("\n") == 1 and "holds a different grid or problem" in err and named in err, err
    assert f.read_text().splitlines() == lines, "a refused file is left untouched"


# -- agreement with Table 1 and with the minimal-horizon code ------------------------------
@pytest.mark.parametrize("config", ["realtime", pytest.param("paper", marks=pytest.mark.slow)])
def test_map_at_table1_states_agrees_with_table1(config):
    """Grid phi {0, 270} x r {0.3, 1}: Table 1 states 1 and 2 at [0][0] and [1][1]; the two other
    corners against minimal_horizon point by point."""
    cfg = configuration(config)
    expected = min_horizons([0, 1], config=config, max_horizon_s=2.0)
    model = robot_arm_cart.model()
    for c in "AB":
        d = region_json(["--controller", c, "--config", config, "--phi", "0:270:270", "--r", "0.3:1:0.7",
                         "--max-horizon", "2", "--workers", "1"])
        assert d["phi_deg"] == [0.0, 270.0] and d["r"] == [0.3, 1.0] and d["points"] == 4
        m = d["min_horizon_s"]
        assert [m[0][0], m[1][1]] == expected[c] and None not in expected[c]
        for i, j in ((0, 1), (1, 0)):
            x0 = robot_arm_cart.to_deviation([d["phi_deg"][i], 0.0, d["r"][j], 0.0])
            assert m[i][j] == minimal_horizon(model, terminal_design(c), x0, cfg["delta"], cfg["h"],
                                              max_N=round(2.0 / cfg["delta"]))[1]
    if config == "paper":  # the values measured for Table 1 (tests/test_horizon.py)
        assert expected == {"A": [0.9, 0.9], "B": [1.6, 1.6]}


def test_map_json_and_feasible_fraction(maps):
    for c, d in maps.items():
        assert d["phi_deg"] == GRID_PHI.tolist() and d["r"] == GRID_R.tolist() and d["points"] == 21
        assert (d["engine"], d["workers"], d["scheduler"], d["max_horizon_s"]) == ("local", 1, None, 1.0)
        values = [v for row in d["min_horizon_s"] for v in row]
        assert len(d["min_horizon_s"]) == 7 and all(len(row) == 3 for row in d["min_horizon_s"])
        assert set(d["feasible_fraction"]) == {"0.2", "0.4", "0.6", "0.8", "1"}
        for key, frac in d["feasible_fraction"].items():
            assert frac == sum(v is not None and v <= float(key) for v in values) / 21
    # the steady state's neighbours are in Omega (N = 1), phi = 0 needs more than 1 s with B (Table 1: 1.6 s)
    assert maps["A"]["min_horizon_s"][3] == [0.2, 0.2, 0.2] and maps["B"]["min_horizon_s"][0] == [None] * 3


def test_A_feasible_set_contains_B(maps):
    """The paper's claim at T_p = 1 s: every state from which B starts feasible is one of A's, and
    A's set is larger."""
    feasible = {c: np.array([[v is not None and v <= 1.0 for v in row] for row in d["min_horizon_s"]])
                for c, d in maps.items()}
    only_B = [(GRID_PHI[i], GRID_R[j]) for i, j in np.argwhere(feasible["B"] & ~feasible["A"])]
    assert only_B == [], f"B feasible and A not at (phi, r) = {only_B}"
    assert 0 < feasible["B"].sum() < feasible["A"].sum()


# -- engines ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def dask_client():
    """A LocalCluster of two in-process workers on loopback TCP (no other network), shut down afterwards."""
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False, protocol="tcp://",
                                  host="127.0.0.1", dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        yield client


def test_local_processes_and_dask_give_the_serial_map(maps, dask_client):
    """Both controllers on GRID: in-process (fixture) against 2 local processes (1-point tasks) and
    the Dask cluster (3-point tasks) through a Client; A also through the CLI's --scheduler address."""
    phys = np.array([[p, 0.0, r, 0.0] for p in GRID_PHI for r in GRID_R])
    states = robot_arm_cart.to_deviation(phys)
    for c in "AB":
        serial = np.array([[np.nan if v is None else v for v in row] for row in maps[c]["min_horizon_s"]]).ravel()
        local = minimal_horizon_map(RobotProblem(c, "realtime"), states, 1.0, workers=2, chunk_size=1)
        dask = minimal_horizon_map(RobotProblem(c, "realtime"), states, 1.0, scheduler=dask_client, chunk_size=3)
        for m in (local, dask):
            np.testing.assert_array_equal(m.min_horizon_s, serial)
        assert (local.engine, local.workers, local.scheduler) == ("local", 2, None)
        assert (dask.engine, dask.workers, dask.scheduler) == ("dask", 2, dask_client.scheduler.address)
    # decisive grids: A varies along r (0.2 / 0.4 at phi = 45 deg), B has states infeasible up to 1 s
    assert maps["A"]["min_horizon_s"][1] == [0.2, 0.2, 0.4] and None in maps["B"]["min_horizon_s"][1]
    address = dask_client.scheduler.address
    assert address.startswith("tcp://127.0.0.1:")
    d = region_json(["--controller", "A", *GRID, "--scheduler", address])
    assert (d["engine"], d["scheduler"], d["workers"]) == ("dask", address, 2)
    assert d["min_horizon_s"] == maps["A"]["min_horizon_s"]


def _pendulum_ocp(design, delta, h, horizon_s):
    return make_ocp(cart_pendulum.model(), design, delta, h, round(horizon_s / delta))


def test_any_model_through_a_picklable_factory():
    """The cart-pendulum (design B) by a functools.partial of a module-level function, in 2
    processes, against minimal_horizon state by state; a lambda is refused for processes."""
    model = cart_pendulum.model()
    Q, R = np.eye(4), np.eye(1)
    A, B = model.jacobians(np.zeros(4), np.zeros(1))
    K, _ = T.lqr_gain(A, B, Q, R)
    design = T.design_B(model, Q, R, -0.5 * np.max(np.linalg.eigvals(A + B @ K).real))
    states = np.array([[0.0, 0.3, 0.0, 0.0], [0.3, 0.0, 0.0, 0.0], [0.9, 0.0, 0.0, 0.0]])
    factory = functools.partial(_pendulum_ocp, design, 0.1, 0.02)
    m = minimal_horizon_map(factory, states, 1.0, workers=2, chunk_size=1)
    expected = [minimal_horizon(model, design, x0, 0.1, 0.02, max_N=10)[1] for x0 in states]
    assert m.min_horizon_s.tolist() == expected and None not in expected
    with pytest.raises(TypeError, match="factory: must be picklable"):
        minimal_horizon_map(lambda T_p: factory(T_p), states, 1.0, workers=2)


# -- resume ----------------------------------------------------------------------------------
def _records(path: Path) -> list[str]:
    text = path.read_text() if path.exists() else ""
    return text[: text.rfind("\n") + 1].splitlines()[1:]


def test_resume_after_a_kill_loses_nothing_and_recomputes_nothing(maps, tmp_path):
    """`rti-qih region` as a real process, killed with SIGKILL after its first points; the same
    command resumed: the recorded lines stay as they were, every point is in the file once, and
    the map is the uninterrupted one."""
    f = tmp_path / "B.jsonl"
    argv = ["region", "--controller", "B", *GRID, "--workers", "1", "--resume", str(f), "--json"]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "rti_qih.cli", *argv], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 240
        while len(_records(f)) < 3 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL, "the run finished before it was killed"
    before = f.read_text().splitlines()
    assert 3 <= len(_records(f)) < 21
    d = region_json(argv[1:-1])
    after = f.read_text().splitlines()
    assert after[: len(before)] == before, "append-only: the recorded lines are kept as they were"
    indices = [json.loads(line)["i"] for line in after[1:]]
    assert sorted(indices) == list(range(21)), "every point once: none lost, none computed again"
    assert d["min_horizon_s"] == maps["B"]["min_horizon_s"]


def test_resume_fills_the_gaps_that_out_of_order_chunks_leave(tmp_path):
    """A record file as processes (workers > 1) leave it when killed: points 0, 1 and 4 of five
    recorded, out of order, the points 2 and 3 in the middle missing.  The resumed map computes
    exactly those two, appends them after the kept lines, and equals the uninterrupted map (which
    needs 0.4 s at point 2: the gap is not a copy of its neighbours)."""
    phys = np.array([[45.0, 0.0, r, 0.0] for r in (0.3, 0.65, 1.0)] + [[135.0, 0.0, r, 0.0] for r in (0.3, 1.0)])
    states = robot_arm_cart.to_deviation(phys)
    problem = RobotProblem("A", "realtime")
    full = tmp_path / "full.jsonl"
    whole = minimal_horizon_map(problem, states, 0.4, workers=1, resume=full)
    assert whole.computed == 5 and whole.min_horizon_s[2] == 0.4
    header, *records = full.read_text().splitlines()
    by_index = {json.loads(line)["i"]: line for line in records}
    f = tmp_path / "gaps.jsonl"
    kept = [header, by_index[4], by_index[0], by_index[1]]
    f.write_text("\n".join(kept) + "\n")
    resumed = minimal_horizon_map(problem, states, 0.4, workers=1, resume=f)
    assert resumed.computed == 2, "the two points of the gap, and only those, computed"
    np.testing.assert_array_equal(resumed.min_horizon_s, whole.min_horizon_s)
    after = f.read_text().splitlines()
    assert after[:4] == kept and sorted(json.loads(line)["i"] for line in after[4:]) == [2, 3]


def test_torn_last_record_is_dropped(tmp_path):
    f = tmp_path / "log.jsonl"
    header = {"format": "test/1", "points": 3}
    f.write_text(json.dumps(header) + '\n{"i": 0, "v": 1}\n{"i": 2, "v"')
    with ResumeLog(f, header) as log:
        assert log.done == {0: {"i": 0, "v": 1}}
        log.record({"i": 2, "v": 3})
    assert f.read_text().splitlines() == [json.dumps(header), '{"i": 0, "v": 1}', '{"i": 2, "v": 3}']
    with pytest.raises(ValueError, match="different grid or problem .*points 3 in the file, 4 here"):
        ResumeLog(f, {"format": "test/1", "points": 4})


# -- progress --------------------------------------------------------------------------------
class _Terminal(io.StringIO):
    def isatty(self):
        return True


@pytest.mark.parametrize("json_flag", [False, True])
def test_progress_bar_on_a_terminal_silent_with_json(json_flag):
    rc, out, err = run_main(["region", "--phi", "135:180:45", "--r", "0.635:0.635:1", "--max-horizon", "0.2",
                             "--workers", "1"] + (["--json"] if json_flag else []), stderr=_Terminal())
    assert rc == 0
    assert (err == "") if json_flag else ("minimal horizons" in err and "2/2" in err), err
