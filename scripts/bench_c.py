"""Latency and footprint of the exported C RTI controller (codegen/c_export.py), JSON.

For each case (A-realtime and B-paper, each exported from the default controller and from
RTIController(presolve=True), "+presolve"): export, build with the
folder's Makefile (its default OPT, -O3), start the four Table 1 closed loops from the Python start-up plans
(written to a plan file), then

  c_main      latencies measured inside C by the timing main ``rti_bench`` (clock_gettime around
              rti_prepare and rti_feedback; plant: the model by RK4, 200 steps per sample)
  c_main_native  the same with the folder rebuilt as ``make OPT="-O3 -march=native"``
  harness     the same closed loops driven from Python through ctypes (rti_qih.c_harness;
              perf_counter_ns around the calls, closed_loop.simulate's plant)
  python      the Python RTIController on the same closed loops: the in-run baseline
  ratios      python / c_main for each phase's p50 and p99
  footprint   static memory in bytes from ``size``: the library's own objects (rti.o, rti_data.o),
              OSQP's objects, their sum (text, data, bss), and the rti_bench binary
  match       max |u_C - u_Python| / (u_max - u_min) over the harness loops, statuses equal
  osqp_warnings  warnings of OSQP's generated sources under -Wall -Wextra (not our code)

Latencies: p50/p90/p99/max in microseconds over every step of the four loops (the first steps
after start-up, with the most ADMM iterations, included).

    python scripts/bench_c.py [--out bench_c.json] [--only A-realtime] [--duration 10]
"""
from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from rti_qih.c_harness import HOST_OPT, CController, build  # noqa: E402
from rti_qih.closed_loop import simulate  # noqa: E402
from rti_qih.latency import phase_latency_us  # noqa: E402
from rti_qih.models import robot_arm_cart  # noqa: E402
from rti_qih.robot_example import robot_problem  # noqa: E402
from rti_qih.rti import RTIController  # noqa: E402

NATIVE_OPT = HOST_OPT
#: case -> (controller, configuration, presolve): the default controller and RTIController(presolve=True)
CASES = {"A-realtime": ("A", "realtime", False), "A-realtime+presolve": ("A", "realtime", True),
         "B-paper": ("B", "paper", False), "B-paper+presolve": ("B", "paper", True)}


def size_bytes(paths) -> dict:
    """Sum of text, data and bss over ``size``'s rows for the given objects/archives/binaries."""
    out = subprocess.run(["size", *map(str, paths)], capture_output=True, text=True, check=True).stdout
    total = {"text": 0, "data": 0, "bss": 0}
    for line in out.splitlines()[1:]:
        parts = line.split()
        if len(parts) >= 3 and parts[0].isdigit():
            total["text"] += int(parts[0])
            total["data"] += int(parts[1])
            total["bss"] += int(parts[2])
    total["total"] = total["text"] + total["data"] + total["bss"]
    return total


def footprint(folder: Path) -> dict:
    osqp_objs = sorted((folder / "osqp").rglob("*.o"))
    own = size_bytes([folder / "rti.o", folder / "rti_data.o"])
    solver = size_bytes(osqp_objs)
    return {"own_objects": own, "osqp_objects": solver,
            "library": {k: own[k] + solver[k] for k in own}, "rti_bench_binary": size_bytes([folder / "rti_bench"])}


def osqp_warning_count(folder: Path) -> int:
    log = build(folder, targets=("all",), make_args=("OSQP_WARN=-Wall -Wextra",), clean=True)
    return sum(1 for line in log.splitlines() if "warning:" in line and "/osqp/" in line or
               ("warning:" in line and line.startswith("osqp/")))


def run_case(name: str, duration: float, workdir: Path) -> dict:
    controller, config, presolve = CASES[name]
    ocp = robot_problem(controller, config)
    steps = int(round(duration / ocp.delta))
    states = robot_arm_cart.table1_states()
    python = RTIController(ocp, terminal=None, presolve=presolve)
    c = CController(RTIController(ocp, terminal=None, presolve=presolve), workdir / name)
    build(c.folder, targets=("all",))
    # start-up plans (Python SQP) for the timing main
    plan_file = workdir / f"{name}_plans.txt"
    with plan_file.open("w") as fp:
        for x0 in states:
            python.reset(x0)
            s = python.warm_state()
            nums = [*np.asarray(x0).ravel(), *s["xs"].ravel(), *s["us"].ravel(), *s["y"].ravel(), s["mu"], s["rho"]]
            fp.write(" ".join(repr(float(v)) for v in nums) + "\n")
    bench_cmd = [str(c.folder / "rti_bench"), str(steps), "200", str(plan_file)]
    main = json.loads(subprocess.run(bench_cmd, capture_output=True, text=True, check=True).stdout)
    c_main = phase_latency_us(main["prepare_ns"], main["feedback_ns"])
    fp_default = footprint(c.folder)
    # the same sources built for this host's CPU (-O3 -march=native): same arithmetic (no FMA
    # contraction in ISO C mode), so the same statuses, iterations and final states
    build(c.folder, targets=("all",), make_args=(f"OPT={NATIVE_OPT}",), clean=True)
    native = json.loads(subprocess.run(bench_cmd, capture_output=True, text=True, check=True).stdout)
    c_native = phase_latency_us(native["prepare_ns"], native["feedback_ns"])
    native_same = (native["status"] == main["status"] and native["iterations"] == main["iterations"]
                   and native["final_state"] == main["final_state"])
    build(c.folder, targets=("all",), clean=True)
    # harness and Python reference on closed_loop.simulate
    prep_h, fb_h, prep_p, fb_p, iters = [], [], [], [], []
    max_err, status_equal = 0.0, True
    for x0 in states:
        ref = simulate(python, ocp, x0, duration)
        prep_p.append(python.records.view("prepare_ns").copy())
        fb_p.append(python.records.view("feedback_ns").copy())
        run = simulate(c, ocp, x0, duration)
        prep_h.append(c.records.view("prepare_ns").copy())
        fb_h.append(c.records.view("feedback_ns").copy())
        iters.append(c.records.view("iterations").copy())
        max_err = max(max_err, float(np.max(np.abs(run.u - ref.u) / (ocp.u_max - ocp.u_min))))
        status_equal &= bool(np.array_equal(c.records.view("status"), python.records.view("status")))
    harness = phase_latency_us(np.concatenate(prep_h), np.concatenate(fb_h))
    py = phase_latency_us(np.concatenate(prep_p), np.concatenate(fb_p))
    ratios = {phase: {k: py[phase][k] / c_main[phase][k] for k in ("p50", "p99")} for phase in py}
    it = np.concatenate(iters)
    return {"presolve": presolve, "N": ocp.N, "M": ocp.M, "qp": {"variables": c.reference.layout.n, "rows": c.reference.layout.m},
            "steps": int(main["steps"]), "latency_us": {"c_main": c_main, "c_main_native": c_native, "harness": harness, "python": py},
            "native_build": {"opt": NATIVE_OPT, "identical_statuses_iterations_final_states": native_same},
            "ratios_python_over_c": ratios,
            "admm_iterations": {"p50": float(np.percentile(it, 50)), "p99": float(np.percentile(it, 99)),
                                "max": int(it.max())},
            "c_main_status_counts": {str(k): int(v) for k, v in zip(*np.unique(main["status"], return_counts=True))},
            "match": {"max_rel_input_error": max_err, "statuses_equal": status_equal},
            "footprint_bytes": fp_default, "osqp_warnings_wall_wextra": osqp_warning_count(c.folder),
            "targets_A_realtime": {build_name: {"total_p50_le_20us": lat["total"]["p50"] <= 20.0,
                                                "feedback_p50_le_8us": lat["feedback"]["p50"] <= 8.0}
                                   for build_name, lat in (("default", c_main), ("native", c_native))}
            if name.startswith("A-realtime") else None}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None, help="write the JSON here (default: stdout only)")
    parser.add_argument("--only", default=",".join(CASES), help=f"comma-separated cases of {list(CASES)}")
    parser.add_argument("--duration", type=float, default=10.0, help="closed-loop duration per state [s]")
    args = parser.parse_args(argv)
    names = [n for n in args.only.split(",") if n]
    bad = [n for n in names if n not in CASES]
    if bad:
        parser.error(f"unknown case(s) {bad}; expected some of {list(CASES)}")
    t0 = time.perf_counter()
    cc = subprocess.run(["gcc", "--version"], capture_output=True, text=True).stdout.splitlines()[0]
    with tempfile.TemporaryDirectory(prefix="bench_c_") as tmp:
        result = {"machine": {"platform": platform.platform(), "processor": platform.processor(), "compiler": cc,
                              "cflags": "-O3 -std=c99 -fPIC -ffp-contract=off"},
                  "cases": {n: run_case(n, args.duration, Path(tmp)) for n in names}}
    result["wall_time_s"] = time.perf_counter() - t0
    text = json.dumps(result, indent=2)
    if args.out:
        args.out.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
