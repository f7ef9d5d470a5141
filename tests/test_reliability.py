"""Reliability: bad input, infeasible and hard states, solver failures, disturbances and mismatch.

Each test states the failure mode and the documented behaviour (docs/reliability.md).  A behaviour
found wrong or missing gets an ``xfail(strict=True)`` test until it is fixed (none open); the
findings, reproducers and fixes are listed in docs/reliability.md.
Cases already tested elsewhere are not repeated (docs/reliability.md has the map).
"""
import math
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from rti_qih import cli
from rti_qih import terminal as T
from rti_qih.closed_loop import simulate
from rti_qih.models import cart_pendulum, robot_arm_cart
from rti_qih.nlp import solve_nlp
from rti_qih.ocp import make_ocp
from rti_qih.osqp_solver import STATUS_NAMES
from rti_qih.polytope import inner_polytope
from rti_qih.robot_example import KAPPA_B, robot_problem, terminal_design
from rti_qih.rti import RTIController

REPO = Path(__file__).resolve().parents[1]
X1_MAX = robot_arm_cart.X1_MAX
STATES = robot_arm_cart.table1_states()
FALLBACKS = {"fallback_shifted_plan", "fallback_terminal_law"}


def dev(phi_deg, dphi, r, dr):
    return robot_arm_cart.to_deviation(np.array([phi_deg, dphi, r, dr], dtype=float))


def inside_U(u, ocp) -> bool:
    u = np.asarray(u)
    return bool(np.all(np.isfinite(u)) and np.all(u >= ocp.u_min) and np.all(u <= ocp.u_max))


@pytest.fixture(scope="module")
def ocp():
    return robot_problem("A", "realtime")


@pytest.fixture(scope="module")
def robot():
    return robot_arm_cart.model()


# ==============================================================================================
# 1. Bad input: the API raises ValueError/TypeError naming the argument
# ==============================================================================================
OCP_ARGS = dict(delta=0.2, h=0.02, N=5)


@pytest.mark.parametrize("kwargs, exc, match", [
    ({"delta": 0.0}, ValueError, "delta: expected a positive"),
    ({"delta": -0.2}, ValueError, "delta: expected a positive"),
    ({"delta": math.inf}, ValueError, "delta: expected a positive finite"),
    ({"delta": "fast"}, TypeError, "delta: expected a positive number"),
    ({"h": math.nan}, ValueError, "h: expected a positive finite"),
    ({"h": 0.03}, ValueError, "h: expected a step that divides delta"),
    ({"h": 0.4}, ValueError, "h: expected a step that divides delta"),
    ({"N": 0}, ValueError, "N: expected a positive integer"),
    ({"N": -1}, ValueError, "N: expected a positive integer"),
    ({"N": 2.0}, TypeError, "N: expected a positive integer"),
    ({"u_min": [-20.0, 11.0], "u_max": [20.0, 10.0]}, ValueError, r"u_min, u_max: expected u_min <= u_max.*\[1\]"),
    ({"h_min": [1.0], "h_max": [0.5]}, ValueError, "h_min, h_max: expected h_min <= h_max"),
    ({"u_min": [-20.0, -10.0, 0.0]}, ValueError, r"u_min: expected shape \(2,\)"),
    ({"h_max": [np.nan]}, ValueError, "h_max: expected finite"),
    ({"u_max": [np.inf, 10.0]}, ValueError, "u_max: expected finite"),
    ({"u_min": [1.0, 1.0]}, ValueError, "equilibrium input 0 must lie in U"),
    ({"h_max": [-0.1]}, ValueError, "h_min, h_max"),
    ({"slack_l1": 0.0}, ValueError, "slack_l1: expected a positive"),
    ({"recovery_slack_l1": -1.0}, ValueError, "recovery_slack_l1: expected a positive"),
    ({"recovery_threshold": float("nan")}, ValueError, "recovery_threshold: expected a positive"),
    ({"slack_l2": -1.0}, ValueError, "slack_l2: expected a positive"),
])
def test_make_ocp_rejects_bad_arguments(robot, kwargs, exc, match):
    args = {**OCP_ARGS, **kwargs}
    with pytest.raises(exc, match=match):
        make_ocp(robot, terminal_design("A"), **args)


def test_make_ocp_rejects_wrong_types_and_mismatched_design(robot):
    with pytest.raises(TypeError, match="model: expected a rti_qih.Model"):
        make_ocp("robot", terminal_design("A"), **OCP_ARGS)
    with pytest.raises(TypeError, match="terminal: expected a TerminalDesign"):
        make_ocp(robot, "A", **OCP_ARGS)
    with pytest.raises(ValueError, match="terminal: P/K shapes"):
        make_ocp(cart_pendulum.model(), terminal_design("A"), **OCP_ARGS)


def test_make_ocp_rejects_a_non_bool_path_on_grid(robot):
    with pytest.raises(TypeError, match="path_on_grid"):
        make_ocp(robot, terminal_design("A"), **OCP_ARGS, path_on_grid="no")


@pytest.mark.parametrize("args, kwargs, match", [
    (("C",), {}, r"controller: expected one of \['A', 'B'\]"),
    (("A", "fast"), {}, r"config: expected one of \['paper', 'realtime'\]"),
    (("A", "realtime"), {"horizon": 0.3}, "horizon: expected a positive multiple of delta=0.2"),
    (("A", "realtime"), {"horizon": 0.0}, "horizon: expected a positive multiple"),
    (("B", "paper"), {"horizon": -1.0}, "horizon: expected a positive multiple of delta=0.1"),
])
def test_robot_problem_rejects_bad_arguments(args, kwargs, match):
    with pytest.raises(ValueError, match=match):
        robot_problem(*args, **kwargs)


@pytest.mark.parametrize("horizon", [math.nan, "x"])
def test_robot_problem_names_a_non_numeric_horizon(horizon):
    with pytest.raises((ValueError, TypeError), match="horizon"):
        robot_problem("A", "realtime", horizon=horizon)


@pytest.mark.parametrize("call, exc, match", [
    (lambda m: T.design_A(m, robot_arm_cart.Q, np.diag([0.1, -0.1])), ValueError, "R: expected a positive definite"),
    (lambda m: T.design_A(m, robot_arm_cart.Q, [[0.1, 0.05], [0.0, 0.1]]), ValueError, "R: expected a symmetric"),
    (lambda m: T.design_B(m, np.diag([1.0, 0.5, -1.0, 0.5]), robot_arm_cart.R, KAPPA_B), ValueError,
     "Q: expected a positive definite"),
    (lambda m: T.design_A(m, np.eye(3), robot_arm_cart.R), ValueError, r"Q: expected shape \(4, 4\)"),
    (lambda m: T.design_A(m, "Q", robot_arm_cart.R), TypeError, "Q: expected a numeric array"),
    (lambda m: T.design_A(m, np.full((4, 4), np.nan), robot_arm_cart.R), ValueError, "Q: expected finite"),
    (lambda m: T.design_A(m, robot_arm_cart.Q, robot_arm_cart.R, K=np.zeros((4, 2))), ValueError,
     r"K: expected shape \(2, 4\)"),
    (lambda m: T.design_A(m, robot_arm_cart.Q, robot_arm_cart.R, u_min=[30.0, -10.0]), ValueError,
     "u_min, u_max: expected u_min < u_max"),
    (lambda m: T.design_B(m, robot_arm_cart.Q, robot_arm_cart.R, KAPPA_B, h_min=[0.5], h_max=[0.1]), ValueError,
     "h_min, h_max: expected h_min < h_max"),
    (lambda m: T.design_A(m, robot_arm_cart.Q, robot_arm_cart.R, u_max=[1.0, 2.0, 3.0]), ValueError,
     "u_max: expected 2 numbers"),
    (lambda m: T.design_B(m, robot_arm_cart.Q, robot_arm_cart.R, 0.0), ValueError, "kappa: expected a positive"),
    (lambda m: T.design_B(m, robot_arm_cart.Q, robot_arm_cart.R, math.nan), ValueError, "kappa"),
    (lambda m: T.design_B(m, robot_arm_cart.Q, robot_arm_cart.R, "big"), TypeError, "kappa"),
    (lambda m: T.design_A(m, robot_arm_cart.Q, robot_arm_cart.R, math.nan), ValueError, "alpha"),
    (lambda m: T.design_A(m, robot_arm_cart.Q, robot_arm_cart.R, "x"), TypeError, "alpha"),
])
def test_terminal_design_rejects_bad_arguments(robot, call, exc, match):
    with pytest.raises(exc, match=match):
        call(robot)


def test_terminal_design_rejects_a_non_model():
    with pytest.raises(TypeError, match="model"):
        T.design_A("robot", robot_arm_cart.Q, robot_arm_cart.R)


@pytest.mark.parametrize("params, exc, match", [
    ({"m": math.inf}, ValueError, "m: expected a finite"),
    ({"m": None}, TypeError, "m: expected a real number"),
    ({"m": [1.0, 2.0]}, TypeError, "m: expected a real number"),
    ({"r_s": -1.0}, ValueError, "r_s: expected a positive"),
    ({"rho": 0.0}, ValueError, "rho: expected a positive"),
])
def test_model_parameters_rejected(params, exc, match):
    with pytest.raises(exc, match=match):
        robot_arm_cart.model(**params)


@pytest.mark.parametrize("kwargs, exc, match", [
    ({"P": "P"}, TypeError, "P: expected a numeric"),
    ({"P": np.diag([1.0, 0.0])}, ValueError, "P: expected a positive definite"),
    ({"alpha": "a"}, TypeError, "alpha: expected a positive number"),
    ({"facets": 8.0}, TypeError, "facets: expected a positive integer"),
])
def test_inner_polytope_rejects_bad_types(kwargs, exc, match):
    args = {"P": np.eye(2), "alpha": 1.0, "facets": 8, "mc_samples": 100, **kwargs}
    with pytest.raises(exc, match=match):
        inner_polytope(**args)


def test_rti_controller_rejects_bad_options(ocp):
    with pytest.raises(ValueError, match="path_rows: expected 'critical' or 'all'"):
        RTIController(ocp, path_rows="some")
    with pytest.raises(ValueError, match="bogus"):
        RTIController(ocp, osqp_settings={"bogus": 1})


def test_rti_controller_rejects_a_non_ocp():
    with pytest.raises(TypeError, match="ocp"):
        RTIController("A-realtime")


@pytest.mark.parametrize("capacity", [0, -1, 2.5])
def test_rti_controller_rejects_a_bad_record_capacity(ocp, capacity):
    with pytest.raises((ValueError, TypeError), match="record_capacity"):
        RTIController(ocp, record_capacity=capacity)


@pytest.mark.parametrize("make", [lambda: "abc", lambda: inner_polytope(np.eye(3), 1.0, facets=8, mc_samples=100)])
def test_rti_controller_rejects_a_bad_polytope(ocp, make):
    with pytest.raises((ValueError, TypeError), match="terminal"):
        RTIController(ocp, terminal=make())


def test_rti_controller_rejects_an_invalid_osqp_setting(ocp):
    with pytest.raises(ValueError, match="max_iter"):
        RTIController(ocp, osqp_settings={"max_iter": 0})


def test_rejected_state_leaves_the_controller_usable(ocp):
    """The documented choice for a NaN/inf/wrong-shape measured state: ValueError naming x, nothing
    recorded, the prepared QP untouched -- the caller may retry with a valid state."""
    ref = RTIController(ocp)
    ref.reset(STATES[2])
    u_ref = ref.step(STATES[2])
    ctrl = RTIController(ocp)
    ctrl.reset(STATES[2])
    ctrl.prepare()
    for bad in ([np.nan, 0, 0, 0], [0, 0, np.inf, 0], np.zeros(5), np.array([0, np.nan, 0, 0]), np.zeros((4, 1))):
        with pytest.raises(ValueError, match="x: expected"):
            ctrl.feedback(bad)
    assert ctrl.records.count == 0
    np.testing.assert_array_equal(ctrl.feedback(STATES[2]), u_ref)
    assert ctrl.records.status_names() == ["solved"]


@pytest.mark.parametrize("kwargs, exc, match", [
    ({"duration": 0.3}, ValueError, "duration: expected a positive multiple of delta=0.2"),
    ({"duration": -1.0}, ValueError, "duration: expected a positive"),
    ({"plant_substeps": 0}, ValueError, "plant_substeps: expected a positive integer"),
    ({"x0": [0.0, np.nan, 0.0, 0.0]}, ValueError, "x0: expected finite"),
    ({"x0": [0.0, 0.0]}, ValueError, r"x0: expected shape \(4,\)"),
])
def test_simulate_rejects_bad_arguments(ocp, kwargs, exc, match):
    args = {"x0": STATES[0], "duration": 0.4, **kwargs}
    with pytest.raises(exc, match=match):
        simulate(RTIController(ocp), ocp, args.pop("x0"), **args)


def test_measurement_hook_returning_nan_is_rejected_at_once(ocp):
    with pytest.raises(ValueError, match="measurement_noise .*expected finite"):
        simulate(RTIController(ocp), ocp, STATES[0], 0.4, measurement_noise=lambda k, x: x * np.nan)


def test_simulate_rejects_a_plant_of_other_dimensions(ocp):
    with pytest.raises(ValueError, match="plant"):
        simulate(RTIController(ocp), ocp, STATES[0], 0.4, plant=cart_pendulum.model())


def test_simulate_names_a_bad_input_disturbance_hook(ocp):
    with pytest.raises(ValueError, match="input_disturbance"):
        simulate(RTIController(ocp), ocp, STATES[0], 0.4, input_disturbance=lambda k, u: np.zeros(3))


# -- CLI (cases not in tests/test_cli.py) --------------------------------------------------------
@pytest.mark.parametrize("argv, fragment", [
    (["nlp", "--x0", "1,2,3"], "--x0: expected 4 comma-separated numbers"),
    (["nlp", "--x0", "a,0,0.3,0"], "--x0: expected 4 numbers"),
    (["nlp", "--x0", ",,,"], "--x0: expected 4 numbers"),
    (["nlp", "--x0", "nan,0,0.3,0"], "--x0: expected finite numbers"),
    (["nlp", "--x0", "0,0,-1,0"], "R (the arm radius) must be > 0"),
    (["nlp", "--x0", "0,0,0.3,0", "--controller", "C"], "--controller: invalid choice"),
    (["nlp", "--x0", "0,0,0.3,0", "--config", "fast"], "--config: invalid choice"),
    (["nlp", "--x0", "0,0,0.3,0", "--tol", "0"], "expected a positive"),
    (["nlp", "--x0", "0,0,0.3,0", "--tol", "nan"], "expected a positive finite"),
    (["closed-loop", "--x0", "0,0,0.3,0", "--duration", "inf"], "expected a positive finite"),
    (["closed-loop", "--x0", "0,0,0.3,0", "--tol", "-1"], "expected a positive"),
    (["demo", "--duration", "0"], "expected a positive"),
    (["demo", "--controller", "C"], "--controller: invalid choice"),
    (["demo", "--config", "slow"], "--config: invalid choice"),
])
def test_cli_errors_exit_2_with_one_line(capsys, argv, fragment):
    assert cli.main(argv) == 2
    cap = capsys.readouterr()
    lines = cap.err.splitlines()
    assert cap.out == "" and len(lines) == 1 and lines[0].startswith("rti-qih: error: ")
    assert fragment in lines[0] and "Traceback" not in cap.err
    option = next((a for a in argv if a in ("--tol", "--duration")), None)
    assert option is None or option in lines[0]


@pytest.mark.parametrize("argv, fragment", [
    (["nlp", "--x0", "nan,0,0.3,0", "--json"], "--x0: expected finite numbers"),
    (["closed-loop", "--x0", "0,0,0.3,0", "--solver", "ipopt"], "--solver: invalid choice"),
])
def test_cli_error_subprocess(argv, fragment):
    import os

    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""), MPLBACKEND="Agg")
    proc = subprocess.run([sys.executable, "-m", "rti_qih.cli", *argv], env=env, capture_output=True, text=True,
                          timeout=120)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and proc.stdout == ""
    assert len(lines) == 1 and lines[0].startswith("rti-qih: error: ") and fragment in lines[0]


# ==============================================================================================
# 2. Infeasible or hard states at run time
# ==============================================================================================
class CheckedInputs:
    """Controller wrapper (the protocol of simulate) asserting the documented input of every step
    (rti.py, "Fallback"), from the plan as it was before the step: solved -- the solved plan's first
    input clipped to U, the projection recorded; fallback_shifted_plan -- the previous plan's second
    input clipped to U (its first at the first step after reset: that plan starts at x0);
    fallback_terminal_law -- the terminal law at the measured state clipped to U.  Any other
    status fails."""

    def __init__(self, ctrl):
        self.ctrl, self.k = ctrl, 0

    def reset(self, x0):
        self.k = 0
        return self.ctrl.reset(x0)

    def step(self, x):
        c, o = self.ctrl, self.ctrl.ocp
        planned = c.us[1 if self.k else 0].copy()
        u = c.step(x)
        status = c.records.status_names()[-1]
        if status == "solved":
            expected = np.clip(c.us[0], o.u_min, o.u_max)
            assert c.records.view("projection")[-1] == np.abs(expected - c.us[0]).max()
        elif status == "fallback_shifted_plan":
            expected = np.clip(planned, o.u_min, o.u_max)
        elif status == "fallback_terminal_law":
            law = o.terminal.law(o.model, np.asarray(x, float))
            expected = np.clip(law if np.all(np.isfinite(law)) else np.zeros_like(law), o.u_min, o.u_max)
        else:
            raise AssertionError(f"step {self.k}: undocumented status {status!r}")
        np.testing.assert_array_equal(u, expected, err_msg=f"step {self.k} ({status})")
        self.k += 1
        return u


def checked_loop(ctrl, ocp, x0, duration, **options):
    """simulate() with every step's input checked (:class:`CheckedInputs`); the result, and the
    step status counts (one status per step)."""
    res = simulate(CheckedInputs(ctrl), ocp, x0, duration, **options)
    return res, step_counts(ctrl, res)


def step_counts(ctrl, res) -> Counter:
    """Finite states and inputs, one recorded status per step; the status counts."""
    assert np.all(np.isfinite(res.u)) and np.all(np.isfinite(res.x))
    names = ctrl.records.status_names()
    assert len(names) == res.u.shape[0]
    return Counter(names)


def test_nlp_names_the_path_row_of_a_state_beyond_the_bound(ocp):
    """phi = 280 deg at rest (10 deg beyond X): the NLP reports the path row at the first grid point
    (t = h = 0.02 s) infeasible."""
    ref = solve_nlp(ocp, dev(280.0, 0.0, 0.635, 0.0))
    assert ref.status == "infeasible" and not ref.feasible
    assert ref.violated_constraint.startswith("path: h[0] at t = 0.02 s: h - h_max = ")


@pytest.mark.parametrize("phys", [(280.0, 0.0, 0.635, 0.0), (290.0, 0.0, 0.635, 0.0), (-15.0, 0.0, 0.635, 0.0)])
def test_state_beyond_the_bound_every_step_solved_and_recovered(ocp, phys):
    """A state at rest beyond the phi bound: every step is solved at the recovery weight while the
    measured state is outside, the plant's violation never exceeds the one at t = 0, the arm is back
    inside X within 1 s and stays, and the exact weights are restored (10x per step) once inside."""
    x0 = dev(*phys)
    initial = max(abs(x0[0]) - X1_MAX, 0.0)
    ctrl = RTIController(ocp)
    res, counts = checked_loop(ctrl, ocp, x0, 6.0, plant_substeps=40)
    assert counts == {"solved": res.u.shape[0]}
    assert res.max_state_violation <= initial + 1e-6
    k_back = int(np.flatnonzero(np.abs(res.x[:, 0]) <= X1_MAX)[0])
    assert k_back <= 5 and np.all(np.abs(res.x[k_back:, 0]) <= X1_MAX + 1e-3)
    weights = ctrl.records.view("slack_l1")
    assert weights[0] == ocp.recovery_slack_l1
    assert np.all(weights[-10:] == ocp.slack_l1)
    assert res.terminal_reached and np.linalg.norm(res.x[-1]) < 0.2


def test_soft_constraints_absorb_a_state_beyond_the_bound(ocp):
    """The first step at phi = 280 deg is solved with the violation in a reported slack: at least the
    10 deg (0.1745 rad) less what the arm can move within the first integration step (at rest,
    |d2phi| <= 10 Nm / J gives 1e-3 rad in 0.02 s); the start-up says it did not solve the exact-penalty
    problem (converged False: it stopped at the recovery weight)."""
    x0 = dev(280.0, 0.0, 0.635, 0.0)
    ctrl = RTIController(ocp)
    rep = ctrl.reset(x0)
    assert rep.converged is False and math.isfinite(rep.step_norm)
    u = ctrl.step(x0)
    assert inside_U(u, ocp)
    assert ctrl.records.status_names() == ["solved"]
    assert ctrl.records.view("slack")[0] >= math.radians(10.0) - 1e-3
    assert ctrl.records.view("slack_l1")[0] == ocp.recovery_slack_l1


@pytest.mark.parametrize("kick", [(280.0, 0.0, 0.635, 0.0), (275.0, 2.0, 0.635, 0.0)])
def test_state_pushed_beyond_the_bound_mid_run_restarts_and_recovers(ocp, kick):
    """A Table 1 loop whose plant state is set beyond the bound at t = 1 s (no reset): the plan then
    does not start where the state is; that step is solved or, when OSQP does not solve the QP
    linearised along the stale plan, applies the terminal law and restarts the plan from the state.
    Every later step is solved and the loop converges with the exact weights restored."""
    ctrl = RTIController(ocp)
    x = STATES[0].copy()
    ctrl.reset(x)
    hp = ocp.delta / 40
    for k in range(40):
        if k == 5:
            x = dev(*kick)
        u = ctrl.step(x)
        assert inside_U(u, ocp)
        ocp.model.kernels.rk4_simulate(x.copy(), u, ocp.model.p, hp, 40, x)
    names = ctrl.records.status_names()
    assert names[:5] == ["solved"] * 5 and names[5] in ("solved", "fallback_terminal_law")
    assert names[6:] == ["solved"] * 34
    assert ctrl.records.view("slack_l1")[-1] == ocp.slack_l1 and np.linalg.norm(x) < 0.2


@pytest.mark.parametrize("phys", [(260.0, 3.0, 0.635, 0.0), (240.0, 5.0, 1.0, 3.0)])
def test_state_infeasible_at_the_horizon(ocp, phys):
    """Large velocity towards the bound: no plan reaches Omega within T_p = 1 s (the NLP names the
    terminal row), the arm cannot stop before 270 deg; the RTI keeps producing finite inputs in U
    and every step's status is recorded."""
    x0 = dev(*phys)
    ref = solve_nlp(ocp, x0)
    assert ref.status == "infeasible" and ref.violated_constraint.startswith("terminal: E(x_N) - alpha = ")
    assert np.all(np.isfinite(ref.u)) and inside_U(ref.u, ocp)
    ctrl = RTIController(ocp)
    res, _ = checked_loop(ctrl, ocp, x0, 4.0, plant_substeps=40)
    assert res.max_input_violation == 0.0
    assert res.max_state_violation > 0.1  # unavoidable here (stopping distance at |u1| = 20 Nm)


@pytest.mark.parametrize("x", [[0.0, 8.0, 0.0, 0.0], [0.0, 0.0, 0.0, 20.0], [0.0, 1e3, 0.0, 0.0],
                               [1e3, 0.0, 0.0, 0.0], [0.0, 0.0, -10.0, 0.0], [0.0, 1e200, 0.0, 0.0]])
def test_large_finite_states_give_finite_inputs_in_U(ocp, x):
    """Three steps at a huge state: each input is the documented one (:class:`CheckedInputs`)."""
    checked = CheckedInputs(RTIController(ocp))
    x = np.array(x)
    checked.reset(x)
    for _ in range(3):
        assert inside_U(checked.step(x), ocp)


def test_input_stays_finite_when_the_plan_is_not_finite(ocp):
    """A plan made non-finite after a step: the next step falls back, inside U (no start-up rehearsal:
    its first steps are prepared on its own plans)."""
    ctrl = RTIController(ocp, rehearsal_steps=0)
    ctrl.reset(STATES[2])
    ctrl.step(STATES[2])
    ctrl.us[1:] = np.nan  # the plan after an overflow (seen with slack_l1=1e3, max_iter=40000 from (135 deg, 20, 0.635, 10))
    u = ctrl.step(STATES[2])
    assert ctrl.records.status_names()[-1] in FALLBACKS
    assert inside_U(u, ocp), u


# ==============================================================================================
# 3. Solver failures: fallback applied, counted, next step recovers
# ==============================================================================================
class FailingSteps:
    """Controller wrapper: the steps in ``fail`` run with the OSQP settings ``bad``."""

    def __init__(self, ctrl, fail, bad, time_limit=None):
        self.ctrl, self.fail, self.bad, self.time_limit = ctrl, set(fail), bad, time_limit
        self.k, self.expected = 0, {}

    def reset(self, x0):
        self.k = 0
        return self.ctrl.reset(x0)

    def step(self, x):
        c = self.ctrl
        if self.k in self.fail:
            good = c.solver.current_settings(list(self.bad) + ["time_limit"])
            if self.time_limit is not None:
                c.solver.set_time_limit(self.time_limit)
            c.solver.update_settings(**self.bad)
            # the fallback: the previous plan's second input (captured before prepare() shifts it)
            self.expected[self.k] = np.clip(c.us[1 if self.k else 0], c.ocp.u_min, c.ocp.u_max)
            c.prepare()  # its presolve fails as well, so the feedback solves from the usual warm start
            u = c.feedback(x)
            c.solver.update_settings(**good)
        else:
            u = c.step(x)
        self.k += 1
        return u


@pytest.mark.parametrize("bad, time_limit, osqp_status", [
    ({"max_iter": 1}, None, "max_iter_reached"),
    ({"time_limit": 1e-9}, None, "time_limit_reached"),
    ({}, 1e-9, "time_limit_reached"),  # the hot-path setter
    ({"eps_prim_inf": 1e3, "eps_abs": 1e-12, "eps_rel": 1e-12}, None, "primal_infeasible"),
    ({"eps_dual_inf": 1e3, "eps_abs": 1e-12, "eps_rel": 1e-12}, None, "dual_infeasible"),
])
def test_forced_solver_failures_fall_back_are_counted_and_recover(ocp, bad, time_limit, osqp_status):
    """Steps 3-5 of a 4 s closed loop from Table 1 state 3 fail in OSQP: each applies the first input
    of the shifted previous plan clipped to U, is recorded as fallback_shifted_plan with OSQP's status,
    the next step is solved, and the loop still enters Omega.  No start-up rehearsal: its warm starts
    are solutions, which pass OSQP's test within the 1 iteration or the time limit forced here."""
    fail = (3, 4, 5)
    wrapped = FailingSteps(RTIController(ocp, rehearsal_steps=0), fail, bad, time_limit)
    res = simulate(wrapped, ocp, STATES[2], 4.0, plant_substeps=40)
    ctrl = wrapped.ctrl
    counts = step_counts(ctrl, res)
    names = ctrl.records.status_names()
    osqp = [STATUS_NAMES[int(s)] for s in ctrl.records.view("osqp_status")]
    assert counts == {"solved": 17, "fallback_shifted_plan": 3}
    for k in fail:
        assert names[k] == "fallback_shifted_plan" and osqp[k] == osqp_status
        assert math.isnan(ctrl.records.view("slack")[k])
        np.testing.assert_allclose(res.u[k], wrapped.expected[k], rtol=0, atol=1e-12)
    assert names[6] == "solved" and osqp[6] == "solved"
    assert res.terminal_reached
    weights = ctrl.records.view("slack_l1")
    if osqp_status == "time_limit_reached":  # says nothing about the QP: the exact weights stay
        assert np.all(weights == ocp.slack_l1)
    else:  # the recovery weight, then 10x per solved step back to the exact one
        r = ocp.recovery_slack_l1
        assert list(weights[3:10]) == [ocp.slack_l1, r, r, r, 10 * r, 100 * r, ocp.slack_l1]


def test_fallback_longer_than_the_horizon_stays_in_U_and_recovers(ocp):
    """2N consecutive failures (the shifted plan runs out and continues with the terminal law along its
    own prediction): inputs stay finite and in U; the first solved step afterwards resumes feedback.
    No start-up rehearsal: its warm starts pass OSQP's test within the one iteration forced here."""
    N = ocp.N
    fail = range(2, 2 + 2 * N)
    wrapped = FailingSteps(RTIController(ocp, rehearsal_steps=0), fail, {"max_iter": 1})
    res = simulate(wrapped, ocp, STATES[3], 6.0, plant_substeps=40)
    counts = step_counts(wrapped.ctrl, res)
    assert inside_U(res.u, ocp)
    assert counts["fallback_shifted_plan"] == 2 * N
    names = wrapped.ctrl.records.status_names()
    assert names[2 + 2 * N] == "solved" and res.terminal_reached


# ==============================================================================================
# 5. Disturbances and model mismatch (fast version of scripts/bench_robustness.py)
# ==============================================================================================
def uniform_hook(bound, seed):
    def hook(k, v):
        return v + np.random.default_rng([seed, k]).uniform(-bound, bound)
    return hook


@pytest.mark.parametrize("m_scale, J_scale", [(1.1, 1.1), (0.9, 1.1), (1.1, 0.9)])
def test_mismatch_and_noise_loop_bounded_and_near_the_origin(ocp, m_scale, J_scale):
    """Plant with m and J off by 10 %, input noise +-(1 Nm, 0.5 N), measurement noise +-(0.2 deg,
    0.01 rad/s, 1 mm, 0.01 m/s), 10 s from every Table 1 state: every QP solved, U and X respected
    on the plant (no margin needed for these states), Omega entered, and the last 2 s within
    |x| <= 0.25 (measured worst case 0.17, docs/reliability.md)."""
    J = robot_arm_cart.model().params["J"]
    plant = robot_arm_cart.model(m=m_scale, J=J_scale * J)
    for i, x0 in enumerate(STATES):
        ctrl = RTIController(ocp)
        res, counts = checked_loop(ctrl, ocp, x0, 10.0, plant=plant, plant_substeps=40,
                       input_disturbance=uniform_hook(np.array([1.0, 0.5]), 2 * i),
                       measurement_noise=uniform_hook(np.array([math.radians(0.2), 0.01, 0.001, 0.01]), 2 * i + 1))
        assert counts == {"solved": 50}
        assert res.max_state_violation <= 1e-3
        assert res.terminal_reached
        assert np.linalg.norm(res.x[-11:], axis=1).max() <= 0.25


def test_constraint_tightening_restores_the_state_bound_under_mismatch():
    """A plan that rides phi = 270 deg ((245 deg, 1.3 rad/s) at T_p = 2 s) on a plant with 10 % more
    mass and inertia overshoots the bound by about 0.65 deg; tightening the path bound by 1 deg
    (robot_problem(..., h_min, h_max)) keeps the plant inside the physical bound."""
    x0 = dev(245.0, 1.3, 0.635, 0.0)
    J = robot_arm_cart.model().params["J"]
    plant = robot_arm_cart.model(m=1.1, J=1.1 * J)

    def violation(ocp):
        ctrl = RTIController(ocp, terminal="ellipsoid")  # the study's figures are the linearised ellipsoid's
        res, _ = checked_loop(ctrl, ocp, x0, 6.0, plant=plant, plant_substeps=40)
        assert res.terminal_reached
        return float(np.max(np.abs(res.x_fine[:, 0])) - X1_MAX)

    nominal = violation(robot_problem("A", "realtime", horizon=2.0))
    assert nominal > math.radians(0.3)
    x1 = X1_MAX - math.radians(1.0)
    tightened = violation(robot_problem("A", "realtime", horizon=2.0, h_min=[-x1], h_max=[x1]))
    assert tightened <= 0.0
