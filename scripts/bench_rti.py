"""RTI latency benchmark: prepare / feedback / total per step over the Table 1 closed loops.

For each configuration (A-realtime N=5, A-paper N=10, B-paper N=20) the four Table 1 closed
loops run once to warm up (Numba compilation and caches excluded), then ``--repeats`` times
timed; every step's phases are measured with time.perf_counter_ns.  In the same process a
baseline is measured: a bare warm-started OSQP solve of an identical QP (same matrices, same
settings, through the same extension calls) repeated from its own solution - the floor that an
OSQP-based RTI pays for its solver - and the ratios total/baseline are reported.  Each
configuration runs with and without the prepare's presolve (``--presolve both``, the default), one
after the other in the same process.

Prints one JSON object.  Usage:
    python scripts/bench_rti.py [--configs A-realtime,A-paper,B-paper] [--repeats 3]
                                [--settings '{"eps_abs": 1e-4}'] [--polytope] [--presolve on|off|both]
"""
from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np

from rti_qih.closed_loop import simulate
from rti_qih.latency import percentiles_us
from rti_qih.models import robot_arm_cart
from rti_qih.osqp_solver import QPSolver
from rti_qih.robot_example import robot_problem, terminal_polytope
from rti_qih.rti import RTIController


def breakdown(ctrl: RTIController, samples: int = 2000) -> dict:
    """Median cost [us] of each piece of one step at the controller's current trajectory."""
    xs, us, y = ctrl.xs.copy(), ctrl.us.copy(), ctrl.y.copy()
    x = xs[0].copy()

    def median(fn):
        for _ in range(20):
            fn()
        t = np.empty(samples)
        for i in range(samples):
            a = time.perf_counter_ns()
            fn()
            t[i] = time.perf_counter_ns() - a
        return float(np.median(t) / 1e3)

    lin = ctrl.lin
    out = {"linearisation_kernel": median(lambda: lin.evaluate(ctrl.xs, ctrl.us, ctrl.ocp.h)),
           "qp_value_update": median(ctrl._linearise) , "osqp_update_matrices": median(
               lambda: ctrl.solver.update_matrices(ctrl.Px_s, ctrl.Ax_s, ctrl.q_s, ctrl.l_s, ctrl.u_s))}
    out["qp_value_update"] -= out["linearisation_kernel"]

    def restore_and_prepare():
        ctrl.xs[:], ctrl.us[:], ctrl.y[:] = xs, us, y
        ctrl._shift_pending = True
        ctrl.prepare()

    def solve():
        ctrl.solver.warm_start(ctrl.z_ws, ctrl.y_ws)
        return ctrl.solver.solve()

    out["prepare_total"] = median(restore_and_prepare)
    info = solve()
    out["osqp_solve_wall"] = median(solve)
    out["osqp_solve_own"] = info.solve_time_s * 1e6
    out["osqp_iterations"] = info.iterations
    ctrl.xs[:], ctrl.us[:], ctrl.y[:] = xs, us, y
    return out


def bare_osqp_baseline(ctrl: RTIController, samples: int = 2000) -> dict:
    """Warm-started update(q, l, u, Px, Ax) + solve of an identical QP, from its own solution."""
    lay = ctrl.layout
    P, A = lay.matrices()
    P.data[:] = ctrl.Px_s
    A.data[:] = ctrl.Ax_s
    solver = QPSolver(P, ctrl.q_s, A, ctrl.l_s, ctrl.u_s, ctrl.solver.settings)
    solver.solve()
    x, y = solver.solution()
    t = np.empty(samples, dtype=np.int64)
    iters = np.empty(samples, dtype=np.int64)
    for i in range(samples):
        a = time.perf_counter_ns()
        solver.update_matrices(ctrl.Px_s, ctrl.Ax_s, ctrl.q_s, ctrl.l_s, ctrl.u_s)
        solver.warm_start(x, y)
        info = solver.solve()
        t[i] = time.perf_counter_ns() - a
        iters[i] = info.iterations
    return {"latency_us": percentiles_us(t), "iterations_p50": float(np.median(iters)), "n": lay.n, "m": lay.m}


def run(config: str, repeats: int, settings: dict, polytope: bool, path_on_grid: bool = True,
        presolve: bool = True) -> dict:
    controller, cfg = config.split("-")
    ocp = robot_problem(controller, cfg, path_on_grid=path_on_grid)
    ctrl = RTIController(ocp, terminal=terminal_polytope(controller) if polytope else None, osqp_settings=settings,
                         presolve=presolve)
    states = robot_arm_cart.table1_states()
    for x0 in states:  # warm-up: compilation, caches, branch predictors
        simulate(ctrl, ocp, x0, 10.0)
    prep, fb, iters, costs, status, cpu, startup, pre_iters = [], [], [], [], [], [], [], []
    for _ in range(repeats):
        for x0 in states:
            r = simulate(ctrl, ocp, x0, 10.0)
            rec = ctrl.records
            prep.append(rec.view("prepare_ns").copy())
            fb.append(rec.view("feedback_ns").copy())
            iters.append(rec.view("iterations").copy())
            pre_iters.append(rec.view("presolve_iterations").copy())
            status += rec.status_names()
            costs.append(r.cost)
            cpu.append(float((rec.view("prepare_ns").sum() + rec.view("feedback_ns").sum()) / 1e9))
            startup.append(ctrl.startup.time_s)
    prep, fb, iters, pre_iters = (np.concatenate(a) for a in (prep, fb, iters, pre_iters))
    total = prep + fb
    simulate(ctrl, ocp, states[0], 2.0)
    base = bare_osqp_baseline(ctrl)
    stats = {"prepare": percentiles_us(prep), "feedback": percentiles_us(fb), "total": percentiles_us(total)}
    return {
        "config": config, "presolve": presolve, "N": ocp.N, "M": ocp.M, "qp": {"n": ctrl.layout.n, "m": ctrl.layout.m,
                                                        "nnz_P": ctrl.solver.nnz_P, "nnz_A": ctrl.solver.nnz_A},
        "terminal": "polytope" if polytope else "linearised ellipsoid",
        "path_constraint": "every integration grid point" if path_on_grid else "shooting nodes",
        "steps": int(total.size),
        "latency_us": stats,
        "osqp_iterations": {"p50": float(np.median(iters)), "p90": float(np.percentile(iters, 90)),
                            "max": int(iters.max())},
        "presolve_iterations": {"p50": float(np.median(pre_iters)), "p90": float(np.percentile(pre_iters, 90)),
                                "max": int(pre_iters.max())},
        "status_counts": {s: status.count(s) for s in sorted(set(status))},
        "closed_loop_cost": costs[:len(states)],
        "controller_cpu_per_10s_loop_ms": {"p50": 1e3 * float(np.median(cpu)), "max": 1e3 * float(np.max(cpu))},
        "startup_s": {"p50": float(np.median(startup)), "max": float(np.max(startup))},
        "breakdown_us": breakdown(ctrl),
        "baseline_bare_osqp": base,
        "ratio_total_p50_to_bare_osqp_p50": stats["total"]["p50"] / base["latency_us"]["p50"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--configs", default="A-realtime,A-paper,B-paper")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--settings", default="{}", help="OSQP settings overrides (JSON)")
    parser.add_argument("--polytope", action="store_true", help="polytopic terminal set instead of the ellipsoid row")
    parser.add_argument("--path-on-nodes", action="store_true", help="path constraint at the shooting nodes only")
    parser.add_argument("--presolve", choices=("on", "off", "both"), default="both",
                        help="the prepare's presolve at the predicted state (RTIController(presolve=...))")
    args = parser.parse_args()
    settings = json.loads(args.settings)
    import numba
    import osqp
    out = {"machine": {"python": platform.python_version(), "platform": platform.platform(),
                       "processor": platform.processor(), "numpy": np.__version__, "numba": numba.__version__,
                       "osqp": osqp.__version__},
           "settings_override": settings,
           "results": [run(c, args.repeats, settings, args.polytope, not args.path_on_nodes, mode == "on")
                       for c in args.configs.split(",")
                       for mode in (("on", "off") if args.presolve == "both" else (args.presolve,))]}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
