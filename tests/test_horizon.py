"""Shortest feasible horizon of Problem 1 at t = 0 (rti_qih.horizon), paper configuration."""
import numpy as np
import pytest

from rti_qih.horizon import feasible_at, minimal_horizon
from rti_qih.models import robot_arm_cart
from rti_qih.terminal import design_A, design_B

STATES = robot_arm_cart.table1_states()
DELTA, H = 0.1, 0.005


@pytest.fixture(scope="module")
def designs(robot):
    return {"A": design_A(robot, robot_arm_cart.Q, robot_arm_cart.R),
            "B": design_B(robot, robot_arm_cart.Q, robot_arm_cart.R, 0.48)}


def test_minimal_horizon_of_one_state(robot, designs):
    """A from (270 deg, 0, 1 m, 0): infeasible at 0.8 s (Omega out of reach), feasible at 0.9 s."""
    assert minimal_horizon(robot, designs["A"], STATES[1], DELTA, H, min_N=8) == (9, 0.9)
    short = feasible_at(robot, designs["A"], STATES[1], DELTA, H, 8)
    assert short.status == "infeasible" and short.violated_constraint.startswith("terminal")
    assert feasible_at(robot, designs["A"], STATES[1], DELTA, H, 9, previous=short).feasible


def test_no_feasible_horizon_up_to_max_N(robot, designs):
    assert minimal_horizon(robot, designs["A"], STATES[0], DELTA, H, max_N=2) == (None, None)


@pytest.mark.parametrize("kwargs, error", [({"max_N": 3, "min_N": 5}, ValueError), ({"min_N": 0}, ValueError),
                                           ({"max_N": 2.5}, TypeError), ({"x0": np.zeros(3)}, ValueError)])
def test_bad_arguments(robot, designs, kwargs, error):
    x0 = kwargs.pop("x0", STATES[0])
    with pytest.raises(error):
        minimal_horizon(robot, designs["A"], x0, DELTA, H, **kwargs)


@pytest.mark.slow
def test_minimal_horizon_table(robot, designs):
    """The Table 1 study (15-45 s on a shared 2-core machine).  Measured with alpha_A = 2.9716, alpha_B = 2.1901:
    A: 0.9, 0.9, 1.0, 1.0 s -- the paper's T_p = 1 s is the largest, i.e. exactly the shortest
    horizon feasible for every state; B: 1.6, 1.6, 1.8, 1.8 s -- the paper's 2 s is feasible for
    every state but 0.2 s longer than needed on the delta grid (the same 1.8 s with the printed
    alpha_B = 2.1: the paper seems to have searched a coarser grid of horizons)."""
    table = {c: [minimal_horizon(robot, designs[c], x0, DELTA, H)[1] for x0 in STATES] for c in "AB"}
    assert table == {"A": [0.9, 0.9, 1.0, 1.0], "B": [1.6, 1.6, 1.8, 1.8]}
    assert max(table["A"]) == 1.0 and max(table["B"]) <= 2.0
