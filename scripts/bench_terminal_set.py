"""Terminal-set benchmark: the fine polytope (the default) against the linearised ellipsoid row, in one run.

For each configuration (A-realtime, A-paper, B-paper) both controllers run the four Table 1 closed
loops (10 s) once to warm up, then ``--repeats`` rounds in which they alternate (ellipsoid,
polytope, ..., then the reverse order in the next round), so the machine's noise falls on both
alike.  Every step's prepare and feedback are timed with time.perf_counter_ns
(RTIController.records).  Reported per terminal set: total latency p50 / p99 / max [us], OSQP
iterations, the largest predicted terminal level E(x_N) / alpha of any plan, the closed-loop costs,
the within-step re-selections of the polytope's facets; and the ratios to the ellipsoid of the p50
and p99 latency, over all rounds and (by_round) the median of each round's ratio.  The ellipsoid
and the polytope run the compiled phases (the default); ``polytope_8_python`` is the default
polytope on the Python implementation of the phases (``compiled=False``), with its ratio to the
compiled polytope.  With
``--carried 4,8,16`` the compiled polytope runs once per facet count (the trade-off table of
docs/polytope.md).

Prints one JSON object.  Usage:
    python scripts/bench_terminal_set.py [--configs A-realtime,A-paper,B-paper] [--repeats 3] [--carried 8]
"""
from __future__ import annotations

import argparse
import json
import platform

import numpy as np

from rti_qih.closed_loop import simulate
from rti_qih.fine_polytope import fine_polytope
from rti_qih.latency import percentiles_us
from rti_qih.models import robot_arm_cart
from rti_qih.robot_example import robot_problem
from rti_qih.rti import RTIController


def _loops(ctrl, ocp, states) -> dict:
    """The four closed loops of one controller: per-step totals [ns], iterations, levels, costs."""
    total, iters, levels, costs = [], [], [], []
    r0 = ctrl._reselections
    for x0 in states:
        res = simulate(ctrl, ocp, x0, 10.0)
        rec = ctrl.records
        total.append(rec.view("prepare_ns") + rec.view("feedback_ns"))
        iters.append(rec.view("iterations").copy())
        levels.append(float(np.max(ctrl.terminal_levels())) / ocp.terminal.alpha)
        costs.append(res.cost)
        assert all(s == "solved" for s in rec.status_names()), "a QP was not solved"
    return {"total": np.concatenate(total), "iterations": np.concatenate(iters), "levels": levels, "costs": costs,
            "reselections": ctrl._reselections - r0}


def _ratios_by_round(runs, ellipsoid_runs) -> dict:
    """The p50 and p99 latency ratios to the ellipsoid of each round (the two measured minutes apart
    at most), and their medians: a machine whose speed drifts between rounds moves the pooled ratio,
    not these."""
    out = {}
    for q, pct in (("p50", 50), ("p99", 99)):
        rounds = [float(np.percentile(r["total"], pct) / np.percentile(e["total"], pct))
                  for r, e in zip(runs, ellipsoid_runs)]
        out[q] = float(np.median(rounds))
        out[f"{q}_rounds"] = rounds
    return out


def run(config: str, repeats: int, carried: list[int]) -> dict:
    controller, cfg = config.split("-")
    ocp = robot_problem(controller, cfg)
    states = robot_arm_cart.table1_states()
    ctrls = {"ellipsoid": RTIController(ocp, "ellipsoid")}
    for k in carried:
        ctrls[f"polytope_{k}"] = RTIController(ocp, fine_polytope(ocp.terminal.P, ocp.terminal.alpha, carried=k))
    ctrls["polytope_8_python"] = RTIController(ocp, "polytope", compiled=False)
    for c in ctrls.values():  # warm-up: compilation, caches
        _loops(c, ocp, states)
    acc = {name: [] for name in ctrls}
    names = list(ctrls)
    for r in range(repeats):  # the order reversed every other round: no set always follows another
        for name in (names if r % 2 == 0 else names[::-1]):
            acc[name].append(_loops(ctrls[name], ocp, states))
    out = {"config": config, "N": ocp.N, "alpha": ocp.terminal.alpha, "terminal_sets": {}}
    for name, runs in acc.items():
        total = np.concatenate([r["total"] for r in runs])
        iters = np.concatenate([r["iterations"] for r in runs])
        lay = ctrls[name].layout
        out["terminal_sets"][name] = {
            "terminal_rows": lay.nf, "qp_rows": lay.m, "steps": int(total.size),
            "latency_us": percentiles_us(total),
            "osqp_iterations": {"p50": float(np.median(iters)), "p99": float(np.percentile(iters, 99)),
                                "max": int(iters.max())},
            "max_terminal_level_over_alpha": max(max(r["levels"]) for r in runs),
            "closed_loop_cost": runs[0]["costs"],
            "reselections_per_round": runs[0]["reselections"],
        }
    sets = out["terminal_sets"]
    ell = sets["ellipsoid"]["latency_us"]
    for name, d in sets.items():
        d["compiled"] = ctrls[name].compiled
        if name != "ellipsoid":
            d["ratio_to_ellipsoid"] = {q: d["latency_us"][q] / ell[q] for q in ("p50", "p99")}
            d["ratio_to_ellipsoid_by_round"] = _ratios_by_round(acc[name], acc["ellipsoid"])
    if "polytope_8" in sets:
        compiled = sets["polytope_8"]["latency_us"]
        sets["polytope_8_python"]["ratio_to_compiled_polytope"] = {
            q: sets["polytope_8_python"]["latency_us"][q] / compiled[q] for q in ("p50", "p99")}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--configs", default="A-realtime,A-paper,B-paper")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--carried", default="8", help="comma-separated facet counts of the polytope")
    args = parser.parse_args()
    carried = [int(k) for k in args.carried.split(",")]
    results = [run(c, args.repeats, carried) for c in args.configs.split(",")]
    print(json.dumps({"machine": platform.platform(), "python": platform.python_version(), "repeats": args.repeats,
                      "results": results}, indent=1))


if __name__ == "__main__":
    main()
