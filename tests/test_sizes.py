"""Bad sizes: a one-line error stating the limit before anything large is allocated (checked
with tracemalloc), or a streamed closed loop whose memory does not grow with the plant's grid."""
import tracemalloc

import numpy as np
import pytest

from rti_qih import cli
from rti_qih.closed_loop import MAX_RECORD_BYTES, max_samples, simulate
from rti_qih.ocp import make_ocp
from rti_qih.polytope import inner_polytope, max_facets
from rti_qih.realtime_loop import run_loop
from rti_qih.rti import RTIController, StepRecords
from tests.conftest import chen_allgower_ocp


@pytest.fixture(scope="module")
def ocp():
    return chen_allgower_ocp(10)


def _peak_bytes(fn):
    tracemalloc.start()
    try:
        fn()
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    return peak


@pytest.mark.parametrize("argv, limit", [
    (["terminal", "--facets", "100000"], "carried: at most 64 facets per QP"),
    (["closed-loop", "--x0", "0,0,0.3,0", "--duration", "1e9"], "--duration: at most 4793.4 s (23967 samples"),
    (["profile", "--duration", "1e9"], "--duration: at most 4793.4 s"),
    (["demo", "--duration", "1e9"], "--duration: at most 4793.4 s"),
    (["loop", "--duration", "1e9"], "--duration: at most 2e+06 s (10000000 samples"),
    (["loop", "--terminal", "polytope", "--facets", "10000000"], "carried: at most 64 facets per QP"),
])
def test_cli_bad_sizes_are_one_line_errors_before_allocating(argv, limit, capsys):
    peak = _peak_bytes(lambda: cli.main(argv))
    err = capsys.readouterr().err
    assert err.startswith("rti-qih: error:") and err.count("\n") == 1 and limit in err, err
    assert peak < 64 << 20, f"{peak / 2**20:.0f} MiB allocated before the error"


def test_simulate_checks_the_duration_before_the_controller_starts(ocp):
    class NeverStarted:
        def reset(self, x0):
            raise AssertionError("reset called: the duration was not checked first")

    limit = max_samples(ocp.model)
    # 2 (nx + nu) + ny (1 + nx + nu) + nh + 1 = 6 + 12 + 0 + 1 = 19 doubles per fine point, 200 per sample
    assert limit == MAX_RECORD_BYTES // (19 * 8 * 200)
    with pytest.raises(ValueError, match=rf"duration: at most {limit * 0.1:.6g} s \({limit} samples"):
        simulate(NeverStarted(), ocp, [0.1, 0.1], (limit + 1) * ocp.delta)
    with pytest.raises(ValueError, match="duration: at most 1e\\+06 s"):
        simulate(NeverStarted(), ocp, [0.1, 0.1], 1e9, fine_grid=False)
    with pytest.raises(ValueError, match="duration: at most"):
        run_loop(RTIController(ocp), ocp, [0.1, 0.1], 1e9)
    for call in (lambda: run_loop(RTIController(ocp), ocp, [0.1, 0.1], 1.0, plant_substeps=0),
                 lambda: simulate(NeverStarted(), ocp, [0.1, 0.1], 1.0, plant_substeps=0)):
        with pytest.raises(ValueError, match="plant_substeps: expected a positive integer, got 0"):
            call()


def test_streamed_closed_loop_equals_the_recorded_one_in_bounded_memory(ocp):
    from rti_qih.models import robot_arm_cart
    from rti_qih.robot_example import robot_problem

    robot = robot_problem("A", "realtime")  # Table 1 state 2 starts on the path bound: margins matter
    x_robot = robot_arm_cart.table1_states()[1]
    full = simulate(RTIController(robot), robot, x_robot, 2.0)
    streamed = simulate(RTIController(robot), robot, x_robot, 2.0, fine_grid=False)
    assert streamed.x_fine is None and full.x_fine.shape == (10 * 200 + 1, 4)
    for name in ("cost", "max_input_violation", "max_state_violation", "max_abs_path", "terminal_time"):
        assert getattr(streamed, name) == getattr(full, name), name
    hv = robot.model.path(full.x_fine)  # the extremes from the recorded fine grid
    np.testing.assert_array_equal(streamed.path_min, hv.min(axis=0))
    np.testing.assert_array_equal(streamed.path_max, hv.max(axis=0))
    assert full.max_abs_path == np.abs(hv).max() > 0.99 * robot_arm_cart.X1_MAX
    np.testing.assert_array_equal(streamed.x, full.x)
    x0 = np.array([-0.683, -0.864])
    duration = 100.0  # 1000 samples: a fine-grid record of 1000 * 200 * 19 doubles = 29 MiB
    ctrl = RTIController(ocp, record_capacity=1000)
    simulate(ctrl, ocp, x0, 1.0, fine_grid=False)  # compiled and warm
    ctrl = RTIController(ocp, record_capacity=1000)
    peak = _peak_bytes(lambda: simulate(ctrl, ocp, x0, duration, fine_grid=False))
    assert peak < 4 << 20, f"streamed loop peaked at {peak / 2**20:.1f} MiB"


def test_record_capacity_facets_and_grid_limits(ocp):
    with pytest.raises(ValueError, match="record_capacity: at most 10000000 steps"):
        StepRecords(10 ** 9, 4)
    with pytest.raises(ValueError, match="record_capacity: at most"):
        RTIController(ocp, record_capacity=10 ** 10)
    with pytest.raises(ValueError, match=f"facets: at most {max_facets(2)} in 2 dimensions"):
        inner_polytope(np.eye(2), 1.0, facets=max_facets(2) + 1)
    with pytest.raises(ValueError, match="N, h: at most 100000 RK4 steps"):
        make_ocp(ocp.model, ocp.terminal, 0.1, 0.001, 1001)
    make_ocp(ocp.model, ocp.terminal, 0.1, 0.001, 1000)  # exactly at the limit
