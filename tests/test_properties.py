"""Property-based tests of the RTI controller (hypothesis, derandomised: the same examples every run).

1. For random states in X with bounded velocities, every input the RTI returns is finite,
   inside U and the first input of the plan it comes from -- over the first steps of a closed
   loop (solved wherever Problem 1 is feasible at t = 0), and when the solver is forced to fail
   (the fallback input).  Each conditional check counts the examples it ran on and asserts a
   minimum, so a check that stops running fails instead of passing vacuously.
2. For random states from which Problem 1 is feasible at t = 0 (phase 1 of the reference NLP
   finds a feasible plan), the RTI closed loop (controller A, realtime configuration, 10 s)
   solves every QP, enters Omega and converges to a neighbourhood of the origin.

The polytope-inside-its-ellipsoid property for random positive-definite P and alpha is
tests/test_polytope.py::test_random_ellipsoids_polytope_inside (not repeated here).
"""
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st

from rti_qih.closed_loop import simulate
from rti_qih.models import robot_arm_cart
from rti_qih.nlp import find_feasible
from rti_qih.osqp_solver import REALTIME_SETTINGS
from rti_qih.robot_example import robot_problem
from rti_qih.rti import RTIController

X1_MAX = robot_arm_cart.X1_MAX
SETTINGS = dict(derandomize=True, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@pytest.fixture(scope="module")
def ocp():
    return robot_problem("A", "realtime")


@pytest.fixture(scope="module")
def ctrl(ocp):
    return RTIController(ocp, terminal=None)


def states(max_speed: float):
    """x in X (|x1| <= 135 deg) with |x2|, |x4| <= max_speed and r = x3 + r_s in [0.2, 1.2] m."""
    return st.tuples(st.floats(-X1_MAX, X1_MAX), st.floats(-max_speed, max_speed),
                     st.floats(0.2 - 0.635, 1.2 - 0.635), st.floats(-max_speed, max_speed)).map(np.array)


def inside_U(u, ocp) -> bool:
    return bool(np.all(np.isfinite(u)) and np.all(u >= ocp.u_min) and np.all(u <= ocp.u_max))


def test_rti_input_is_finite_and_inside_U_for_states_in_X(ocp, ctrl):
    """Start-up plus 5 closed-loop steps on the nominal plant from 150 states in X: every input is
    finite, inside U and exactly the first input of the step's plan clipped to U -- the solved QP's
    (its projection into U recorded, within OSQP's primal tolerance eps_abs + eps_rel |A z|_inf of the
    scaled QP, divided by the input rows' scaling E_in) or, for a fallback to the shifted plan, the
    previous plan's second input (the start-up plan's first at the first step); from states where Problem 1 is feasible at t = 0
    (phase 1 of the reference NLP) every step is solved.  At least 100 examples are feasible."""
    E_in = ctrl.scaling.E[ctrl.layout.row_in:ctrl.layout.row_path]
    _, A_scaled = ctrl.layout.matrices()
    feasible_examples = []

    def primal_tolerance():
        A_scaled.data[:] = ctrl.Ax_s
        Az = np.abs(A_scaled @ ctrl.solver.solution()[0]).max()
        return (REALTIME_SETTINGS["eps_abs"] + REALTIME_SETTINGS["eps_rel"] * Az) / E_in.min()

    @settings(max_examples=150, **SETTINGS)
    @given(x0=states(max_speed=3.0))
    def run(x0):
        feasible = find_feasible(ocp, x0).status == "feasible"
        event("feasible at t = 0" if feasible else "not feasible at t = 0")
        feasible_examples.append(feasible)
        ctrl.reset(x0)
        x = x0.copy()
        for k in range(5):
            planned = ctrl.us[1 if k else 0].copy()  # becomes the first input once the step shifts the plan
            u = ctrl.step(x)
            assert inside_U(u, ocp), (x0, u)
            status = ctrl.records.status_names()[-1]
            if status == "solved":
                np.testing.assert_array_equal(u, np.clip(ctrl.us[0], ocp.u_min, ocp.u_max))
                projection = ctrl.records.view("projection")[-1]
                assert projection == np.abs(u - ctrl.us[0]).max() and projection <= primal_tolerance()
            else:
                assert not feasible, (x0, status)
                if status == "fallback_shifted_plan":
                    np.testing.assert_array_equal(u, np.clip(planned, ocp.u_min, ocp.u_max))
            x = _plant_step(ocp, x, u)

    run()
    assert sum(feasible_examples) >= 100  # measured 133 of 150


def _plant_step(ocp, x, u):
    nxt = np.empty(ocp.model.nx)
    ocp.model.kernels.rk4_simulate(x, u, ocp.model.p, ocp.h, ocp.M, nxt)
    return nxt


def test_fallback_input_is_finite_and_inside_U(ocp):
    """OSQP stopped after 1-4 iterations: the fallback input is the shifted plan clipped to U.
    The comparison runs only where the previous step was solved and this one fell back to the
    shifted plan; it must run in at least 40 of the 60 examples.  No start-up rehearsal (its first
    steps are prepared on its plans, its warm starts pass OSQP's test within a few iterations)."""
    ctrl = RTIController(ocp, terminal=None, rehearsal_steps=0)
    compared = []

    @settings(max_examples=60, **SETTINGS)
    @given(x0=states(max_speed=3.0), max_iter=st.integers(1, 4))
    def run(x0, max_iter):
        ctrl.reset(x0)
        ctrl.step(x0)
        shifted_first = np.clip(ctrl.plan[1][1], ocp.u_min, ocp.u_max)
        solved = ctrl.records.status_names()[-1] == "solved"
        ctrl.solver.update_settings(max_iter=max_iter)
        try:
            u = ctrl.step(x0)
        finally:
            ctrl.solver.update_settings(max_iter=4000)
        assert inside_U(u, ocp)
        if ctrl.records.status_names()[-1] == "fallback_shifted_plan" and solved:
            event("shifted-plan fallback compared")
            compared.append(True)
            np.testing.assert_allclose(u, shifted_first, rtol=0, atol=1e-12)

    run()
    assert len(compared) >= 40  # measured 50 of 60


@settings(max_examples=30, **SETTINGS)
@given(x0=states(max_speed=2.5))
def test_feasible_states_enter_omega_and_converge(ocp, x0):
    """Problem 1 feasible at t = 0 => the RTI closed loop (A-realtime, 10 s) solves every QP, keeps
    U, keeps X up to the RTI's first-order accuracy, enters Omega and ends near the origin."""
    assume(find_feasible(ocp, x0).status == "feasible")
    ctrl = RTIController(ocp, terminal=None)
    res = simulate(ctrl, ocp, x0, 10.0, plant_substeps=40)
    assert set(ctrl.records.status_names()) == {"solved"}
    assert res.max_input_violation == 0.0
    assert res.max_state_violation <= 1e-2
    assert res.terminal_reached and res.terminal_time < 10.0
    assert np.linalg.norm(res.x[-1]) < 0.1
    levels = ocp.terminal.level(ocp.model, res.x)
    k_in = int(np.flatnonzero(levels <= ocp.terminal.alpha)[0])
    assert levels[-1] <= levels[k_in] + 1e-6  # no growth after entering Omega (to the QP tolerance)
    assert math.isfinite(res.cost)
