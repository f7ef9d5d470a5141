"""Closed-loop guards: the controller reproduces recorded runs bit for bit.

tests/guards/closed_loops.npz holds the inputs, statuses and OSQP iterations of fixed closed loops
(tests/guards/record.py lists the cases: the Table 1 loops of A-realtime with and without presolve,
A-paper and B-paper, the cart-pendulum, the Chen-Allgower model, recovery, restart and fallbacks),
recorded with the implementation named in the file.  A change of the controller's internals that is
meant to keep its arithmetic (a refactoring, a new layout) must keep these equal; a change meant to
alter the numbers re-records them (``python tests/guards/record.py tests/guards/closed_loops.npz``)
and says why in its commit."""
from pathlib import Path

import numpy as np
import pytest

from tests.guards import record

DATA = Path(__file__).parent / "guards" / "closed_loops.npz"


@pytest.fixture(scope="module")
def recorded():
    return np.load(DATA)


def test_every_case_is_recorded(recorded):
    assert {k.split("/")[0] for k in recorded.files if "/" in k} == set(record.cases())


@pytest.mark.parametrize("name", list(record.cases()))
def test_closed_loop_is_reproduced_bit_for_bit(recorded, name):
    u, status, iterations = record.run(name)
    np.testing.assert_array_equal(status, recorded[f"{name}/status"])
    np.testing.assert_array_equal(iterations, recorded[f"{name}/iterations"])
    np.testing.assert_array_equal(u, recorded[f"{name}/u"])
