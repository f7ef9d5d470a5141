"""Terminal-set benchmark: the fine polytope (the default) against the linearised ellipsoid row, in one run.

For each configuration (A-realtime, A-paper, B-paper) every controller runs the four Table 1 closed
loops (10 s) once through rti_qih.closed_loop.simulate (the costs, levels and inputs reported; also
the warm-up), then ``--repeats`` rounds in which the controllers run the same loops in lockstep: at
every sample each controller steps on its own copy of the plant (simulated as simulate does; the
inputs are checked equal to simulate's bit for bit).  Every sample of one terminal set then has a
sample of the other beside it, with the same plant and Python work between its steps, so the
machine's phases (its speed moves within seconds on these shared cores) fall on both alike.  The
order within a sample alternates for two controllers; for more it is a seeded random permutation, so
each is preceded by each other equally often on average (which one ran just before moves a step's
time by several percent through the caches).  Every step's prepare and feedback are timed with
time.perf_counter_ns (RTIController.records).

Reported per terminal set: total latency p50 / p99 / max [us], OSQP iterations, the largest
predicted terminal level E(x_N) / alpha of any plan, the closed-loop costs, the within-step
re-selections of the polytope's facets; and the ratios to the ellipsoid of the p50 and p99
latency, over all rounds, (by_round) the median of each round's ratio and (step_medians) the ratio
of the percentiles over the steps of each step's median over the rounds (the rounds repeat the same
steps, so a sample the machine preempted in one round drops out: the controller's own tail).  The
ellipsoid and the polytope run the compiled phases (the default); with ``--carried 4,8,16`` the compiled polytope runs
once per facet count (the trade-off table of docs/polytope.md).  ``polytope_8_python`` is the default
polytope on the Python implementation of the phases (``compiled=False``), run in its own lockstep
rounds beside the compiled default polytope, with its ratio to it.

Prints one JSON object.  Usage:
    python scripts/bench_terminal_set.py [--configs A-realtime,A-paper,B-paper] [--repeats 3] [--carried 8]
"""
from __future__ import annotations

import argparse
import json
import platform

import numpy as np

from rti_qih.closed_loop import sample_count, simulate
from rti_qih.fine_polytope import fine_polytope
from rti_qih.latency import percentiles_us
from rti_qih.models import robot_arm_cart
from rti_qih.robot_example import robot_problem
from rti_qih.rti import RTIController

#: The plant's RK4 steps per sample (simulate's default).
PLANT_SUBSTEPS = 200


def _simulated(ctrl, ocp, states) -> dict:
    """The four closed loops of one controller through simulate: inputs, costs, levels, reselections."""
    inputs, levels, costs = [], [], []
    r0 = ctrl._reselections
    for x0 in states:
        res = simulate(ctrl, ocp, x0, 10.0, plant_substeps=PLANT_SUBSTEPS)
        assert all(s == "solved" for s in ctrl.records.status_names()), "a QP was not solved"
        inputs.append(res.u)
        levels.append(float(np.max(ctrl.terminal_levels())) / ocp.terminal.alpha)
        costs.append(res.cost)
    return {"inputs": inputs, "levels": levels, "costs": costs, "reselections": ctrl._reselections - r0}


def _lockstep(ctrls: dict, ocp, states, inputs: dict, rng) -> dict:
    """One round: the four closed loops with the controllers ``ctrls`` stepping in lockstep (module
    docstring); per controller the per-step totals [ns] and OSQP iterations.  The inputs must equal
    ``inputs`` (simulate's, per controller and state)."""
    model = ocp.model
    K = sample_count(ocp, 10.0, plant_substeps=PLANT_SUBSTEPS)
    hp = ocp.delta / PLANT_SUBSTEPS
    names = list(ctrls)
    seg = np.empty((PLANT_SUBSTEPS + 1, model.nx))
    out = {name: {"total": [], "iterations": []} for name in names}
    for s, x0 in enumerate(states):
        x = {name: np.array(x0, dtype=float) for name in names}
        us = {name: np.empty((K, model.nu)) for name in names}
        for c in ctrls.values():
            c.reset(x0)
        for k in range(K):
            if len(names) == 2:
                order = names if k % 2 == 0 else names[::-1]
            else:
                order = [names[i] for i in rng.permutation(len(names))]
            for name in order:
                u = ctrls[name].step(x[name])
                us[name][k] = u
                seg[0] = x[name]
                for j in range(PLANT_SUBSTEPS):
                    model.kernels.rk4_simulate(seg[j], u, model.p, hp, 1, seg[j + 1])
                x[name] = seg[PLANT_SUBSTEPS].copy()
        for name in names:
            assert np.array_equal(us[name], inputs[name][s]), f"{name}: the lockstep loop left simulate's inputs"
            rec = ctrls[name].records
            out[name]["total"].append(rec.view("prepare_ns") + rec.view("feedback_ns"))
            out[name]["iterations"].append(rec.view("iterations").copy())
    return {name: {key: np.concatenate(v) for key, v in d.items()} for name, d in out.items()}


def _ratios_by_round(runs, ellipsoid_runs) -> dict:
    """The p50 and p99 latency ratios to the ellipsoid of each round (the two measured in the same
    lockstep round), and their medians: a machine whose speed drifts between rounds moves the pooled
    ratio, not these."""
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
    ctrls = {"ellipsoid": RTIController(ocp, terminal="ellipsoid")}
    for k in carried:
        ctrls[f"polytope_{k}"] = RTIController(ocp, terminal=fine_polytope(ocp.terminal.P, ocp.terminal.alpha, carried=k))
    python = {"polytope_8": ctrls.get("polytope_8") or RTIController(ocp, terminal="polytope"),
              "polytope_8_python": RTIController(ocp, terminal="polytope", compiled=False)}
    loops = {name: _simulated(c, ocp, states) for name, c in {**ctrls, **python}.items()}  # also the warm-up
    inputs = {name: d["inputs"] for name, d in loops.items()}
    rng = np.random.default_rng(0)
    acc = {name: [] for name in ctrls}
    acc_python = {name: [] for name in python}
    for _ in range(repeats):
        for group, into in ((ctrls, acc), (python, acc_python)):
            for name, d in _lockstep(group, ocp, states, inputs, rng).items():
                into[name].append(d)
    out = {"config": config, "N": ocp.N, "alpha": ocp.terminal.alpha, "terminal_sets": {}}
    sets = out["terminal_sets"]
    for name, runs in (*acc.items(), ("polytope_8_python", acc_python["polytope_8_python"])):
        total = np.concatenate([r["total"] for r in runs])
        iters = np.concatenate([r["iterations"] for r in runs])
        ctrl = ctrls.get(name) or python[name]
        sets[name] = {
            "terminal_rows": ctrl.layout.nf, "qp_rows": ctrl.layout.m, "steps": int(total.size),
            "latency_us": percentiles_us(total),
            # every round runs the same steps: the median of each step over the rounds drops the samples
            # the machine preempted in one round, leaving the controller's own tail
            "step_median_latency_us": percentiles_us(np.median(np.stack([r["total"] for r in runs]), axis=0)),
            "osqp_iterations": {"p50": float(np.median(iters)), "p99": float(np.percentile(iters, 99)),
                                "max": int(iters.max())},
            "max_terminal_level_over_alpha": max(loops[name]["levels"]),
            "closed_loop_cost": loops[name]["costs"],
            "reselections_per_round": loops[name]["reselections"],
            "compiled": ctrl.compiled,
        }
    ell = sets["ellipsoid"]["latency_us"]
    for name in acc:
        if name != "ellipsoid":
            sets[name]["ratio_to_ellipsoid"] = {q: sets[name]["latency_us"][q] / ell[q] for q in ("p50", "p99")}
            sets[name]["ratio_to_ellipsoid_by_round"] = _ratios_by_round(acc[name], acc["ellipsoid"])
            sets[name]["ratio_to_ellipsoid_step_medians"] = {
                q: sets[name]["step_median_latency_us"][q] / sets["ellipsoid"]["step_median_latency_us"][q]
                for q in ("p50", "p99")}
    compiled = percentiles_us(np.concatenate([r["total"] for r in acc_python["polytope_8"]]))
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
