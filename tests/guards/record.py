"""Record the closed-loop guard data: inputs, statuses and OSQP iterations of fixed closed loops.

    python tests/guards/record.py tests/guards/closed_loops.npz

The guard (tests/test_guards.py) asks a redesign of the controller's internals to reproduce these
runs bit for bit: the data are a regression reference of the implementation they were recorded
with (its commit is stored in the file), not a statement of correctness; correctness is what the
RTI-vs-NLP, lockstep and property tests check.  Cases: the Table 1 closed loops of A-realtime
(default and presolve), A-paper and B-paper; the cart-pendulum with design B (default and presolve);
the Chen-Allgower model; a start beyond the phi bound and a state kicked beyond it (recovery and
restart); OSQP capped at 4 iterations (fallbacks)."""
from __future__ import annotations

import inspect
import subprocess
import sys
from pathlib import Path

import numpy as np


def _controller(ocp, **options):
    from rti_qih.rti import RTIController
    if "settings" in options and "settings" in inspect.signature(RTIController).parameters:
        pass  # the constructor of an implementation without RTIOptions
    elif "settings" in options:
        options["osqp_settings"] = options.pop("settings")
    return RTIController(ocp, **options)


def cases():
    """name -> (ocp, controller options, initial states, duration [s], measurement hook or None)."""
    from rti_qih import terminal as T
    from rti_qih.models import cart_pendulum, chen_allgower, robot_arm_cart
    from rti_qih.ocp import make_ocp
    from rti_qih.robot_example import robot_problem

    table1 = list(robot_arm_cart.table1_states())
    pend = cart_pendulum.model()
    A, B = pend.jacobians(np.zeros(4), np.zeros(1))
    K, _ = T.lqr_gain(A, B, np.eye(4), np.eye(1))
    pend_ocp = make_ocp(pend, T.design_B(pend, np.eye(4), np.eye(1), -0.5 * np.max(np.linalg.eigvals(A + B @ K).real)),
                        delta=0.1, h=0.02, N=10)
    ca = chen_allgower.model()
    ca_ocp = make_ocp(ca, T.design_B(ca, chen_allgower.Q, chen_allgower.R, chen_allgower.KAPPA), 0.1, 0.02, 15)
    a_rt = robot_problem("A", "realtime")
    beyond = robot_arm_cart.to_deviation(np.array([280.0, 0.0, 0.635, 0.0]))
    kicked = robot_arm_cart.to_deviation(np.array([290.0, 0.0, 0.635, 0.0]))

    def kick(k, x):
        return kicked.copy() if k == 5 else x

    return {
        "A-realtime": (a_rt, {}, table1, 10.0, None),
        "A-realtime-presolve": (a_rt, {"presolve": True}, table1, 10.0, None),
        "A-paper": (robot_problem("A", "paper"), {}, table1, 10.0, None),
        "B-paper": (robot_problem("B", "paper"), {}, table1, 10.0, None),
        "pendulum-B": (pend_ocp, {}, [np.array([0.1, 0.15, 0.0, 0.0])], 3.0, None),
        "pendulum-B-presolve": (pend_ocp, {"presolve": True}, [np.array([0.1, 0.15, 0.0, 0.0])], 3.0, None),
        "chen-allgower": (ca_ocp, {}, [np.array([-0.683, -0.864])], 5.0, None),
        "recovery-beyond": (a_rt, {}, [beyond], 3.0, None),
        "recovery-kick": (a_rt, {}, [table1[0]], 3.0, kick),
        "recovery-kick-presolve": (a_rt, {"presolve": True}, [table1[0]], 3.0, kick),
        "fallback-max-iter-4": (a_rt, {"settings": {"max_iter": 4}}, table1[:2], 2.0, None),
    }


def run(name: str):
    """(inputs (runs, K, nu), statuses (runs, K), iterations (runs, K)) of one case."""
    from rti_qih.closed_loop import simulate

    ocp, options, states, duration, hook = cases()[name]
    ctrl = _controller(ocp, **options)
    us, status, iters = [], [], []
    for x0 in states:
        res = simulate(ctrl, ocp, x0, duration, measurement_noise=hook, fine_grid=False)
        us.append(res.u)
        status.append(ctrl.records.view("status").copy())
        iters.append(ctrl.records.view("iterations").copy())
    return np.array(us), np.array(status), np.array(iters)


def main(out: str) -> None:
    import rti_qih
    root = Path(rti_qih.__file__).resolve().parents[1]  # the implementation recorded
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True).stdout.strip()
    data = {"commit": np.array(commit)}
    for name in cases():
        u, s, it = run(name)
        data[f"{name}/u"], data[f"{name}/status"], data[f"{name}/iterations"] = u, s, it
        print(name, u.shape, "statuses", sorted(set(s.ravel().tolist())), flush=True)
    np.savez_compressed(out, **data)


if __name__ == "__main__":
    main(sys.argv[1])
