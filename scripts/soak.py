"""Soak test of the RTI controller: 100 000 consecutive steps, one controller object.

Repeated closed loops (controller A, realtime configuration by default) from random initial states
from which Problem 1 is feasible at t = 0 (phase 1 of the reference NLP, rti_qih.nlp.find_feasible,
finds a feasible plan): each loop is ``reset(x0)`` then ``--loop-steps`` RTI steps on the nominal
plant (RK4, 20 substeps per sample).  The same RTIController is reused for every loop, as a
long-running controller would be.  The initial states are a pool of one tenth of the loops, run
ten times in the same order, so the first and the last 10 % of the steps replay the same states:
their latency difference is drift (or machine noise), not a different mix of hard states; their
OSQP iteration counts must be identical (the controller is deterministic after reset).

Reported (JSON on stdout):
  latency_us           p50/p90/p99/max of prepare + feedback over all steps, and the p99 of the
                       first and of the last 10 % of the steps (drift: their ratio; the machine is
                       shared, so a ratio within about 1.5 is noise)
  rss_kib              resident set size (VmRSS of /proc/self/status) after every 10 % of the
                       steps, the growth from the first 10 % to the end, and the peak (VmHWM)
  iterations           OSQP iterations per step: p50/p99/max, first vs last 10 % identical, and
                       the share of steps above 1000 iterations with their statuses
  status_counts        per-step statuses over all steps (no fallback expected on feasible states)
  startup              start-up SQP: loops not converged, p50/max wall time
  loops, steps, wall_time_s
Not part of CI: a few minutes.  Usage: python scripts/soak.py [--steps 100000] [--loop-steps 50]
[--controller A] [--config realtime] [--seed 0] [--distinct]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rti_qih.models import robot_arm_cart  # noqa: E402
from rti_qih.nlp import find_feasible  # noqa: E402
from rti_qih.robot_example import robot_problem  # noqa: E402
from rti_qih.rti import RTIController  # noqa: E402

PLANT_SUBSTEPS = 20


def rss_kib() -> dict:
    """VmRSS and VmHWM [KiB] of this process from /proc/self/status."""
    out = {}
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(("VmRSS:", "VmHWM:")):
                key, val = line.split(":")
                out[key] = int(val.split()[0])
    return out


def random_feasible_state(ocp, rng) -> np.ndarray:
    """A state in X with |phi'|, |r'| <= 1.5 and r in [0.2, 1.2] m from which Problem 1 is feasible."""
    while True:
        x = np.array([rng.uniform(-robot_arm_cart.X1_MAX, robot_arm_cart.X1_MAX), rng.uniform(-1.5, 1.5),
                      rng.uniform(0.2, 1.2) - 0.635, rng.uniform(-1.5, 1.5)])
        if find_feasible(ocp, x).status == "feasible":
            return x


def percentiles(a: np.ndarray) -> dict:
    return {"p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)),
            "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--loop-steps", type=int, default=50, help="RTI steps per closed loop (default 50 = 10 s)")
    ap.add_argument("--controller", choices=("A", "B"), default="A")
    ap.add_argument("--config", choices=("paper", "realtime"), default="realtime")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--distinct", action="store_true",
                    help="a fresh random state for every loop instead of the replayed pool (more hard states; "
                         "first and last 10 %% then differ in their states)")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    ocp = robot_problem(args.controller, args.config)
    model, p = ocp.model, ocp.model.p
    hp = ocp.delta / PLANT_SUBSTEPS
    rng = np.random.default_rng(args.seed)
    ctrl = RTIController(ocp, terminal=None, record_capacity=args.loop_steps + 1)
    # warm-up (Numba first calls), not counted
    x0 = random_feasible_state(ocp, rng)
    ctrl.reset(x0)
    for _ in range(5):
        ctrl.step(x0)

    loops_total = -(-args.steps // args.loop_steps)
    pool = [random_feasible_state(ocp, rng) for _ in range(loops_total if args.distinct else max(1, loops_total // 10))]
    rss_series = []
    total_ns = np.empty(args.steps, dtype=np.int64)
    iters = np.empty(args.steps, dtype=np.int64)
    heavy: Counter = Counter()
    not_converged = []
    status: Counter = Counter()
    fallback_loops = []
    startup_s, startup_fail = [], 0
    rss_early = None
    done, loops = 0, 0
    x_next = np.empty(model.nx)
    while done < args.steps:
        x0 = pool[loops % len(pool)]
        rep = ctrl.reset(x0)
        startup_s.append(rep.time_s)
        if not rep.converged:
            startup_fail += 1
            not_converged.append(x0.tolist())
        x = x0.copy()
        n = min(args.loop_steps, args.steps - done)
        for _ in range(n):
            u = ctrl.step(x)
            if not (np.all(np.isfinite(u)) and np.all(u >= ocp.u_min) and np.all(u <= ocp.u_max)):
                raise SystemExit(f"input outside U or not finite at step {done}: {u}")
            model.kernels.rk4_simulate(x, u, p, hp, PLANT_SUBSTEPS, x_next)
            x, x_next = x_next, x
        rec = ctrl.records
        total_ns[done:done + n] = rec.view("prepare_ns") + rec.view("feedback_ns")
        iters[done:done + n] = rec.view("iterations")
        names = rec.status_names()
        status.update(names)
        heavy.update(s for s, it in zip(names, rec.view("iterations")) if it > 1000)
        if any(s != "solved" for s in names):
            fallback_loops.append({"x0": x0.tolist(), "statuses": dict(Counter(names))})
        done += n
        loops += 1
        if done >= (len(rss_series) + 1) * (args.steps // 10):
            rss_series.append(rss_kib()["VmRSS"])
            if rss_early is None:
                rss_early = rss_series[0]
    rss_end = rss_kib()
    us = total_ns / 1e3
    tenth = max(1, args.steps // 10)
    first, last = percentiles(us[:tenth]), percentiles(us[-tenth:])
    out = {
        "controller": args.controller, "config": args.config, "steps": int(done), "loops": loops,
        "loop_steps": args.loop_steps,
        "latency_us": {"all": percentiles(us), "first_10pct": first, "last_10pct": last,
                       "p99_ratio_last_to_first": last["p99"] / first["p99"],
                       "p50_ratio_last_to_first": last["p50"] / first["p50"]},
        "rss_kib": {"after_first_10pct": rss_early, "end": rss_end["VmRSS"], "peak": rss_end["VmHWM"],
                    "growth": rss_end["VmRSS"] - rss_early, "every_10pct": rss_series},
        "iterations": {"p50": float(np.percentile(iters, 50)), "p99": float(np.percentile(iters, 99)),
                       "max": int(iters.max()),
                       "first_10pct_equals_last": bool(np.array_equal(iters[:tenth], iters[-tenth:])),
                       "share_above_1000": float(np.mean(iters > 1000)), "above_1000_statuses": dict(heavy)},
        "pool_states": len(pool),
        "status_counts": dict(status),
        "fallback_loops": fallback_loops[:20],
        "fallback_loop_count": len(fallback_loops),
        "startup": {"not_converged": startup_fail, "not_converged_x0": not_converged[:10], "p50_s": float(np.median(startup_s)),
                    "max_s": float(np.max(startup_s))},
        "wall_time_s": time.perf_counter() - t_start,
    }
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
