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
polytope on OSQP's Python API (``compiled=False``: the same compiled phases, the solver reached through
a Python callback), run in its own lockstep rounds beside the compiled default polytope, with its ratio to it.

User-style models (``--models quadrotor,mass_chain``, the spec files of rti_qih/problems with their
weights and initial state, controller B, delta = 0.1 s, h = 0.02 s, N = 10): the default terminal set
(RTIController(ocp); grid-free above nx = 8) against the ellipsoid row, the same lockstep rounds from the
spec's X0 (5 s).  ``--timings``: Model.from_spec, design_B and the first RTIController(ocp), each model
in a fresh process with a fresh kernel cache (cold) and again in a second process on that cache (warm),
plus the default terminal set's construction time and peak memory (tracemalloc) per nx = 2 .. 30, each
in a fresh process.

Prints one JSON object.  Usage:
    python scripts/bench_terminal_set.py [--configs A-realtime,A-paper,B-paper] [--repeats 3] [--carried 8]
        [--models quadrotor,mass_chain] [--timings]
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import platform
import subprocess
import sys
import tempfile
import time
import tracemalloc
import warnings
from pathlib import Path

import numpy as np

from rti_qih import Model
from rti_qih.closed_loop import sample_count, simulate
from rti_qih.fine_polytope import default_terminal_set, fine_polytope
from rti_qih.latency import percentiles_us
from rti_qih.models import robot_arm_cart
from rti_qih.robot_example import robot_problem
from rti_qih.ocp import make_ocp
from rti_qih.rti import RTIController
from rti_qih.terminal import design_B, lqr_gain

#: The plant's RK4 steps per sample (simulate's default).
PLANT_SUBSTEPS = 200
ROOT = Path(__file__).resolve().parent.parent
#: The user-style models' spec files: the shipped ones and, for nx = 4, the cart-pendulum's.
SPEC_FILES = {"quadrotor": ROOT / "rti_qih" / "problems" / "quadrotor.py",
              "mass_chain": ROOT / "rti_qih" / "problems" / "mass_chain.py",
              "cart_pendulum": ROOT / "codegen" / "specs" / "cart_pendulum.py"}


def _simulated(ctrl, ocp, states, duration: float = 10.0) -> dict:
    """The four closed loops of one controller through simulate: inputs, costs, levels, reselections."""
    inputs, levels, costs = [], [], []
    r0 = ctrl._reselections
    for x0 in states:
        res = simulate(ctrl, ocp, x0, duration, plant_substeps=PLANT_SUBSTEPS)
        assert all(s == "solved" for s in ctrl.records.status_names()), "a QP was not solved"
        inputs.append(res.u)
        levels.append(float(np.max(ctrl.terminal_levels())) / ocp.terminal.alpha)
        costs.append(res.cost)
    return {"inputs": inputs, "levels": levels, "costs": costs, "reselections": ctrl._reselections - r0}


def _lockstep(ctrls: dict, ocp, states, inputs: dict, rng, duration: float = 10.0) -> dict:
    """One round: the four closed loops with the controllers ``ctrls`` stepping in lockstep (module
    docstring); per controller the per-step totals [ns] and OSQP iterations.  The inputs must equal
    ``inputs`` (simulate's, per controller and state)."""
    model = ocp.model
    K = sample_count(ocp, duration, plant_substeps=PLANT_SUBSTEPS)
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


def user_problem(name: str, cache_dir=None, timings: dict | None = None):
    """The OCP of a user-style model (module docstring) and its initial state; ``timings`` receives the
    seconds of Model.from_spec and design_B."""
    path = SPEC_FILES[name]
    loader = importlib.util.spec_from_file_location(f"problem_{name}", path)
    constants = importlib.util.module_from_spec(loader)
    loader.loader.exec_module(constants)
    t0 = time.perf_counter()
    model = Model.from_spec(path, cache_dir=cache_dir)
    t1 = time.perf_counter()
    nx, nu = model.nx, model.nu
    Q = np.diag(getattr(constants, "Q_DIAG", [1.0] * nx))
    R = np.diag(getattr(constants, "R_DIAG", [1.0] * nu))
    A, B = model.jacobians(np.zeros(nx), np.zeros(nu))
    K, _ = lqr_gain(A, B, Q, R)
    d = design_B(model, Q, R, -0.5 * float(np.max(np.linalg.eigvals(A + B @ K).real)))
    if timings is not None:
        timings.update(from_spec_s=t1 - t0, design_s=time.perf_counter() - t1)
    x0 = np.array(getattr(constants, "X0", [0.1] * nx), dtype=float)
    return make_ocp(model, d, 0.1, 0.02, 10), x0


def run_model(name: str, repeats: int) -> dict:
    """The default terminal set against the ellipsoid row on a user-style model, in lockstep (5 s loops)."""
    ocp, x0 = user_problem(name)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ctrls = {"ellipsoid": RTIController(ocp, terminal="ellipsoid"), "default": RTIController(ocp)}
    loops = {n: _simulated(c, ocp, [x0], 5.0) for n, c in ctrls.items()}
    inputs = {n: d["inputs"] for n, d in loops.items()}
    rng = np.random.default_rng(0)
    acc: dict = {n: [] for n in ctrls}
    for _ in range(repeats):
        for n, d in _lockstep(ctrls, ocp, [x0], inputs, rng, 5.0).items():
            acc[n].append(d)
    out = {"model": name, "nx": ocp.model.nx, "nu": ocp.model.nu, "N": ocp.N, "alpha": ocp.terminal.alpha,
           "warnings": sorted({str(w.message) for w in caught}), "terminal_sets": {}}
    for n, runs in acc.items():
        total = np.concatenate([r["total"] for r in runs])
        iters = np.concatenate([r["iterations"] for r in runs])
        out["terminal_sets"][n] = {
            "terminal_rows": ctrls[n].layout.nf, "cells": None if ctrls[n].fine is None else ctrls[n].fine.cells,
            "steps": int(total.size), "latency_us": percentiles_us(total),
            "step_median_latency_us": percentiles_us(np.median(np.stack([r["total"] for r in runs]), axis=0)),
            "osqp_iterations": {"p50": float(np.median(iters)), "p99": float(np.percentile(iters, 99)),
                                "max": int(iters.max())},
            "max_terminal_level_over_alpha": max(loops[n]["levels"]), "closed_loop_cost": loops[n]["costs"],
            "reselections_per_round": loops[n]["reselections"]}
    sets = out["terminal_sets"]
    sets["default"]["ratio_to_ellipsoid"] = {
        q: sets["default"]["latency_us"][q] / sets["ellipsoid"]["latency_us"][q] for q in ("p50", "p99")}
    sets["default"]["ratio_to_ellipsoid_by_round"] = _ratios_by_round(acc["default"], acc["ellipsoid"])
    return out


def _first_controller(name: str, cache_dir: str) -> dict:
    """One process's Model.from_spec, design_B and first RTIController(ocp) times [s] (--first-controller)."""
    timings: dict = {}
    ocp, _ = user_problem(name, cache_dir, timings)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        RTIController(ocp)
    timings["first_controller_s"] = time.perf_counter() - t0
    return {"nx": ocp.model.nx, **timings}


def _construction(n: int) -> dict:
    """The default terminal set's construction for a random P (n, n) (--construction): seconds, peak bytes."""
    rng = np.random.default_rng(n)
    V, _ = np.linalg.qr(rng.standard_normal((n, n)))
    P = (V * np.geomspace(1.0, 1e3, n)) @ V.T
    tracemalloc.start()
    t0 = time.perf_counter()
    fp, why = default_terminal_set(P, 1.0)
    seconds = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return {"nx": n, "seconds": seconds, "peak_bytes": peak, "cells": fp.cells, "carried": fp.carried,
            "level": fp.level, "grid_free": why is not None}


def _in_process(*args: str) -> dict:
    out = subprocess.run([sys.executable, __file__, *args], check=True, capture_output=True, text=True)
    return json.loads(out.stdout)


def timings(models: list[str]) -> dict:
    """Cold and warm first-controller times per model and the construction per nx, each in its own process."""
    first = {}
    for name in models:
        with tempfile.TemporaryDirectory() as cache:
            first[name] = {"cold": _in_process("--first-controller", name, cache),
                           "warm": _in_process("--first-controller", name, cache)}
    return {"first_controller": first, "construction": [_in_process("--construction", str(n)) for n in range(2, 31)]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--configs", default="A-realtime,A-paper,B-paper")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--carried", default="8", help="comma-separated facet counts of the polytope")
    parser.add_argument("--models", default="", help="comma-separated user-style models (quadrotor,mass_chain)")
    parser.add_argument("--timings", action="store_true", help="first-controller and construction times")
    parser.add_argument("--first-controller", nargs=2, metavar=("MODEL", "CACHE_DIR"), help=argparse.SUPPRESS)
    parser.add_argument("--construction", type=int, metavar="NX", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.first_controller:
        print(json.dumps(_first_controller(*args.first_controller)))
        return
    if args.construction:
        print(json.dumps(_construction(args.construction)))
        return
    carried = [int(k) for k in args.carried.split(",")]
    models = [m for m in args.models.split(",") if m]
    results = [run(c, args.repeats, carried) for c in args.configs.split(",") if c]
    out = {"machine": platform.platform(), "python": platform.python_version(), "repeats": args.repeats,
           "results": results, "models": [run_model(m, args.repeats) for m in models]}
    if args.timings:
        out["timings"] = timings(["cart_pendulum", *models] if models else ["cart_pendulum", "quadrotor", "mass_chain"])
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
