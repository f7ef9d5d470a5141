"""ADMM iterations of the real-time steps: what the carried-over (adaptive) rho, the
termination-check interval and the duality-gap check cost, and where the p99 steps are.
(OSQP 1.x turns warm starting on in every osqp_warm_start, so a cold start is not a setting.)

Each variant (OSQP settings on top of the real-time ones) runs the four Table 1 closed loops of a
configuration (one controller, start-up at each state, then the loop), once to warm up and once
timed.  Per variant: ADMM iterations per feedback (p50 / p90 / max) and in the first two steps
after each start-up, feedback and step latency (p50 / p99 [us], compiled phases), the statuses,
and the closed loop against the default settings (largest input difference relative to the bound
range, the relative closed-loop cost change).  Prints one JSON object.

    python scripts/bench_admm.py [--config A-realtime] [--presolve]
"""
from __future__ import annotations

import argparse
import json
import platform

import numpy as np

from rti_qih.closed_loop import simulate
from rti_qih.latency import percentiles_us
from rti_qih.models import robot_arm_cart
from rti_qih.robot_example import robot_problem
from rti_qih.rti import RTIController

VARIANTS = {
    "default": {},
    "check_termination=1": {"check_termination": 1},
    "check_termination=2": {"check_termination": 2},
    "check_termination=5": {"check_termination": 5},
    "no duality-gap check": {"check_dualgap": False},
    "no duality-gap check, check_termination=1": {"check_dualgap": False, "check_termination": 1},
    "no duality-gap check, check_termination=2": {"check_dualgap": False, "check_termination": 2},
    "fixed rho (no adaptation)": {"adaptive_rho": False},
}


def run(ocp, settings, presolve, duration):
    ctrl = RTIController(ocp, osqp_settings=settings, presolve=presolve, record_capacity=10000)
    loops = []
    for x0 in robot_arm_cart.table1_states():
        res = simulate(ctrl, ocp, x0, duration)
        r = ctrl.records
        loops.append({"u": res.u, "cost": res.cost, "iterations": r.view("iterations").copy(),
                      "feedback_ns": r.view("feedback_ns").copy(),
                      "total_ns": r.view("feedback_ns") + r.view("prepare_ns"), "status": r.status_names()})
    return loops


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="A-realtime", help="controller-config, e.g. A-realtime, B-paper")
    ap.add_argument("--presolve", action="store_true", help="RTIController(presolve=True)")
    ap.add_argument("--duration", type=float, default=10.0, help="closed-loop length [s]")
    args = ap.parse_args(argv)
    controller, config = args.config.split("-")
    ocp = robot_problem(controller, config)
    out = {"config": args.config, "presolve": args.presolve, "machine": platform.processor() or platform.machine(),
           "variants": {}}
    reference = None
    for name, settings in VARIANTS.items():
        run(ocp, settings, args.presolve, args.duration)  # warm-up (compilation, caches)
        loops = run(ocp, settings, args.presolve, args.duration)
        if reference is None:
            reference = loops
        it = np.concatenate([lp["iterations"] for lp in loops])
        first = np.concatenate([lp["iterations"][:2] for lp in loops])
        du = max(float(np.max(np.abs(lp["u"] - rf["u"]) / (ocp.u_max - ocp.u_min))) for lp, rf in zip(loops, reference))
        dcost = max(abs(lp["cost"] - rf["cost"]) / rf["cost"] for lp, rf in zip(loops, reference))
        statuses = sorted({s for lp in loops for s in lp["status"]})
        out["variants"][name] = {
            "settings": settings,
            "iterations": {"p50": float(np.median(it)), "p90": float(np.percentile(it, 90)), "max": int(it.max())},
            "first_two_steps_max_iterations": int(first.max()),
            "later_steps_max_iterations": int(max(lp["iterations"][2:].max() for lp in loops)),
            "feedback_us": percentiles_us(np.concatenate([lp["feedback_ns"] for lp in loops])),
            "total_us": percentiles_us(np.concatenate([lp["total_ns"] for lp in loops])),
            "statuses": statuses, "max_rel_input_change": du, "max_rel_cost_change": float(dcost)}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
