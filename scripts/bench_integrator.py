"""Integrator benchmark: the all-intervals linearisation kernel (RK4 + forward sensitivities +
stage-cost quadrature with gradient and Gauss-Newton Hessian + path constraints at every grid point).

Reports per-call latency (p50/p99, us) for the realtime configuration (N = 5, 10 substeps) and the
paper configuration (N = 10 and N = 20, 20 substeps) for controller A's feedback-linearised cost,
after a warm-up that excludes compilation; the flop count of one call (counted from the kernel's
loops) and the achieved rate; the ratio to a plain RK4 rollout of the same trajectory (no
sensitivities) measured in the same run; and, in fresh subprocesses, the import + first-call time
with an empty Numba cache (compilation) and with a warm cache.  Prints one JSON object.

``--baseline FILE`` also times the ``linearize_all`` of another generated kernel module of the robot
(e.g. one of an earlier revision: ``git show REV:rti_qih/models/robot_arm_cart_kernels.py > old.py``),
interleaved with the current one in the same process, and reports the ratio current / baseline of
the p50s and the largest relative difference of the outputs; with ``--work`` the comparison times
the real-time form ``linearize_all_work`` (scratch from the caller, what the compiled RTI phases
call; of the grid states only the interval ends compared).  ``--skip-fresh`` skips the
fresh-process timings.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

from rti_qih.integrator import IntervalLinearisation
from rti_qih.latency import percentiles_us
from rti_qih.model import OutputKind
from rti_qih.models import robot_arm_cart

CASES = [("realtime", 5, 10, 0.02), ("paper", 10, 20, 0.005), ("paper", 20, 20, 0.005)]
W = np.diag([1.0, 0.5, 1.0, 0.5, 0.1, 0.1])


def flops_per_call(N: int, M: int, nx: int = 4, nu: int = 2, nh: int = 1) -> int:
    """Multiply-adds of one linearize_all call, counted from the kernel's loops (dense, no
    structural zeros skipped): per RK4 stage the stage point and its sensitivity (nx + nx nw), the
    model's forward sensitivity (generated: ~6 nw for this model), the stage cost's weighting and
    vector-Jacobian products (~2 ny + nw) and the gradient D' wx (nx nw); per step the output
    sensitivity (ny nw), the Hessian (ny nw + ny nw (nw+1)/2), the step update (4 nx nw) and the
    path sensitivity (nh nw)."""
    nw = ny = nx + nu
    stage = nx + nx * nw + 6 * nw + 2 * ny + nw + nx * nw
    step = 4 * stage + ny * nw + ny * nw + ny * nw * (nw + 1) // 2 + 4 * (nx + nx * nw) + nh * nw
    return 2 * N * M * step


def time_calls(fn, samples: int = 3000) -> np.ndarray:
    for _ in range(100):
        fn()
    t = np.empty(samples, dtype=np.int64)
    for i in range(samples):
        a = time.perf_counter_ns()
        fn()
        t[i] = time.perf_counter_ns() - a
    return t


def fresh_process_times() -> dict:
    """Import + first linearize_all call in a fresh interpreter: empty Numba cache, then warm cache."""
    code = ("import time; t0 = time.perf_counter(); import numpy as np; "
            "from rti_qih.integrator import IntervalLinearisation; from rti_qih.models import robot_arm_cart; "
            "m = robot_arm_cart.model(); lin = IntervalLinearisation(m, 5, 10, 1, np.eye(6)); "
            "lin.evaluate(np.zeros((6, 4)), np.zeros((5, 2)), 0.02); print(time.perf_counter() - t0)")
    out = {}
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        for label in ("cold_cache_s", "warm_cache_s"):
            res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
            out[label] = float(res.stdout.strip().splitlines()[-1])
        shutil.rmtree(cache, ignore_errors=True)
    return out


def load_module(path: str):
    """A generated kernel module from a file (registered in sys.modules, as Numba's cache needs)."""
    name = "_baseline_" + os.path.splitext(os.path.basename(path))[0]
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def compare_baseline(baseline, model, rng, rounds: int = 30, calls: int = 300, work: bool = False) -> list:
    """Current vs baseline linearize_all (``work``: linearize_all_work) on the benchmark cases,
    interleaved rounds of ``calls``."""
    out = []
    for config, N, M, h in CASES:
        xs = rng.uniform(-0.5, 0.5, (N + 1, 4))
        us = rng.uniform(-5, 5, (N, 2))
        runs = {}
        for label, kern in (("current", model.kernels), ("baseline", baseline)):
            lin = IntervalLinearisation(model, N, M, OutputKind.FEEDBACK_LINEARISED, W)
            args = (xs, us, model.p, h, M, lin.kind, lin.W, lin.w_diag, lin.xsub, lin.Ssub, lin.q, lin.g, lin.H,
                    lin.hsub, lin.Jhsub, lin.defects)
            fn = kern.linearize_all_work if work else kern.linearize_all
            args = (*args, np.zeros(kern.WORK)) if work else args
            fn(*args)
            runs[label] = (fn, args, lin)
        med = {label: [] for label in runs}
        for _ in range(rounds):
            for label, (fn, args, _) in runs.items():
                med[label].append(np.median(time_calls(lambda: fn(*args), samples=calls)))
        p50 = {label: float(np.median(v)) / 1e3 for label, v in med.items()}
        def output(label, name):
            value = getattr(runs[label][2], name)
            return value[:, M] if work and name in ("xsub", "Ssub") else value

        diff = max(float(np.abs(output("current", a) - output("baseline", a)).max()
                         / max(np.abs(output("baseline", a)).max(), 1e-300))
                   for a in ("xsub", "Ssub", "q", "g", "H", "hsub", "Jhsub", "defects"))
        out.append({"config": config, "N": N, "substeps": M, "current_p50_us": p50["current"],
                    "baseline_p50_us": p50["baseline"], "ratio_current_to_baseline": p50["current"] / p50["baseline"],
                    "max_relative_difference": diff})
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", default=None, help="a generated robot kernel module to compare against")
    parser.add_argument("--work", action="store_true",
                        help="compare the real-time form linearize_all_work instead of linearize_all")
    parser.add_argument("--skip-fresh", action="store_true", help="skip the fresh-process compile timings")
    args = parser.parse_args(argv)
    model = robot_arm_cart.model()
    rng = np.random.default_rng(0)
    results = []
    for config, N, M, h in CASES:
        lin = IntervalLinearisation(model, N, M, OutputKind.FEEDBACK_LINEARISED, W)
        xs = rng.uniform(-0.5, 0.5, (N + 1, 4))
        us = rng.uniform(-5, 5, (N, 2))
        t_lin = time_calls(lambda: lin.evaluate(xs, us, h))
        out = np.empty(4)

        def rollout():
            for k in range(N):
                model.kernels.rk4_simulate(xs[k], us[k], model.p, h, M, out)

        t_roll = time_calls(rollout)
        lat = percentiles_us(t_lin)
        flops = flops_per_call(N, M)
        results.append({
            "config": config, "N": N, "substeps": M,
            "latency_us": lat,
            "plain_rk4_rollout_us": percentiles_us(t_roll),
            "ratio_p50_to_plain_rollout": lat["p50"] / percentiles_us(t_roll)["p50"],
            "flops_per_call": flops,
            "gflops_at_p50": flops / (lat["p50"] * 1e3),
        })
    report = {"linearize_all": results}
    if args.baseline:
        report["baseline"] = {"module": args.baseline,
                              "kernel": "linearize_all_work" if args.work else "linearize_all",
                              "cases": compare_baseline(load_module(args.baseline), model, rng, work=args.work)}
    if not args.skip_fresh:
        report["fresh_process"] = fresh_process_times()
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
