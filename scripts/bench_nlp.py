"""Benchmark of the reference NLP: per-solve time and iterations over the Table 1 closed loops.

For each controller (A, B) and configuration (paper, realtime), the NLPController (warm-started
from the shifted plan, tolerance --tol, default the paper's 1e-4) runs the four Table 1 closed loops
of --duration seconds (rti_qih.closed_loop.simulate); reported: the per-solve wall time in ms
(p50 / p90 / max over all solves of the four loops), the SLSQP iterations (p50 / p90 / max / mean),
the status counts, and each loop's total controller time.  Also the cold solve at t = 0 with tol
1e-8 (cost (3), iterations, time) per state.  Because the machines are shared, the per-solve p50
is also given relative to a baseline measured in the same run: one trajectory evaluation with
exact sensitivities (ShootingProblem.evaluate, median over 200 calls) of the same OCP.
Numba compilation is excluded by a warm-up solve.  Prints one JSON object (also to --out).

    python scripts/bench_nlp.py [--tol 1e-4] [--duration 10] [--out bench_nlp.json]
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

from rti_qih.closed_loop import simulate
from rti_qih.models import robot_arm_cart
from rti_qih.nlp import NLPController, ShootingProblem, solve_nlp
from rti_qih.ocp import CONFIGURATIONS, make_ocp
from rti_qih.terminal import design_A, design_B


def percentiles(values, scale=1.0) -> dict:
    a = np.asarray(values, dtype=float) * scale
    return {"p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)), "max": float(a.max())}


def evaluation_baseline_us(ocp, x0, repeats: int = 200) -> float:
    """Median time [us] of one trajectory evaluation with sensitivities at fresh inputs."""
    prob = ShootingProblem(ocp, x0)
    rng = np.random.default_rng(0)
    plans = rng.uniform(ocp.u_min, ocp.u_max, size=(repeats + 1, ocp.N, ocp.model.nu))
    prob.evaluate(plans[-1])
    times = []
    for u in plans[:-1]:
        t0 = time.perf_counter_ns()
        prob.evaluate(u)
        times.append((time.perf_counter_ns() - t0) * 1e-3)
    return statistics.median(times)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tol", type=float, default=1e-4)
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--out")
    args = parser.parse_args(argv)

    model = robot_arm_cart.model()
    designs = {"A": design_A(model, robot_arm_cart.Q, robot_arm_cart.R),
               "B": design_B(model, robot_arm_cart.Q, robot_arm_cart.R, 0.48)}
    states = robot_arm_cart.table1_states()
    out = {"tol": args.tol, "duration_s": args.duration,
           "alpha": {c: float(d.alpha) for c, d in designs.items()}, "runs": {}}
    for config, spec in CONFIGURATIONS.items():
        for c, design in designs.items():
            N = int(round(spec["horizon"][c] / spec["delta"]))
            ocp = make_ocp(model, design, delta=spec["delta"], h=spec["h"], N=N)
            solve_nlp(ocp, states[0], tol=args.tol)  # warm-up: Numba compilation, caches
            baseline = evaluation_baseline_us(ocp, states[0])
            t0_solves = [solve_nlp(ocp, x0, tol=1e-8) for x0 in states]
            ctrl = NLPController(ocp, tol=args.tol)
            times, iters, statuses, loop_s, final = [], [], {}, [], []
            for x0 in states:
                res = simulate(ctrl, ocp, x0, args.duration)
                times += [r["solve_time_s"] for r in ctrl.records]
                iters += [r["iterations"] for r in ctrl.records]
                for r in ctrl.records:
                    statuses[r["status"]] = statuses.get(r["status"], 0) + 1
                loop_s.append(float(sum(r["solve_time_s"] for r in ctrl.records)))
                final.append(float(np.linalg.norm(res.x[-1])))
            p = percentiles(times, 1e3)
            out["runs"][f"{c}-{config}"] = {
                "N": N, "M": ocp.M, "solves": len(times),
                "solve_time_ms": p,
                "iterations": {**percentiles(iters), "mean": float(np.mean(iters))},
                "status_counts": statuses,
                "closed_loop_solver_time_s": loop_s,
                "final_state_norm": final,
                "baseline_evaluation_us": baseline,
                "p50_over_baseline": p["p50"] * 1e3 / baseline,
                "t0_tol_1e-8": {"cost": [r.cost for r in t0_solves], "status": [r.status for r in t0_solves],
                                "iterations": [r.iterations for r in t0_solves],
                                "solve_time_ms": [r.solve_time_s * 1e3 for r in t0_solves]},
            }
    text = json.dumps(out)
    print(text)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text + "\n")
    return out


if __name__ == "__main__":
    main()
