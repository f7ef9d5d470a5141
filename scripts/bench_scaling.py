"""Scaling benchmark: RTI step latency against the horizon length N and the RK4 substeps per interval.

Controller A, realtime sampling (delta = 0.2 s, h = 0.02 s, i.e. 10 substeps), horizons
T_p = N delta for N in --horizons (default 5, 10, 20, 40, 80: robot_problem("A", "realtime",
horizon=N * delta)); then N = 5 with M in --substeps (h = delta / M).  For each case the Table 1
closed loops (--duration seconds each, default 4) run once to warm up, then timed:
prepare / feedback / total per step (time.perf_counter_ns, p50 / p90 / p99 / max us).

Growth: least-squares fit of log(p50) = a + b log(N) (and log(M)); b is the growth exponent
(1 = linear); also over the last three cases only (total_last_three), where the per-step constant
(Python calls, fixed-size work) matters less.  A sparse multiple-shooting QP is banded, so the factorisation and each ADMM
iteration are O(N); the iteration count may grow with N on its own.

Memory: peak RSS of this process (resource.getrusage ru_maxrss, kB on Linux) after each case,
and an estimate of OSQP's workspace for the case's QP (n variables, m rows):

  bytes ~ 16 (nnz_P + nnz_A)           P and A in CSC (8-byte value + 8-byte index, OSQP_USE_LONG)
        + 16 (nnz_KKT + nnz_L)         the KKT matrix [P + sigma I, A'; A, -1/rho] (upper triangle)
                                       and its LDL' factor L (QDLDL, AMD ordering; nnz_L from a
                                       SuperLU factorisation with symmetric minimum-degree ordering
                                       and diagonal pivoting, the same sparsity class)
        + 8 * 30 (n + m)               ~30 length-(n or m) vectors (iterates, scaling, rho
                                       vector, KKT right-hand side, solution, warm start, ...)

It omits OSQP's fixed-size structs (a few kB).  Baseline of the same run: the N = 5 case
(ratios p50(N) / p50(5)), and a bare warm-started OSQP update + solve of each case's QP (the
solver floor, scripts/bench_rti.py).  Prints one JSON object.

    python scripts/bench_scaling.py [--horizons 5,10,20,40,80] [--substeps 5,10,20,40] [--duration 4]
"""
from __future__ import annotations

import argparse
import json
import resource
import sys
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_rti import bare_osqp_baseline  # noqa: E402

from rti_qih.closed_loop import simulate  # noqa: E402
from rti_qih.latency import percentiles_us  # noqa: E402
from rti_qih.models import robot_arm_cart  # noqa: E402
from rti_qih.ocp import configuration, make_ocp  # noqa: E402
from rti_qih.robot_example import robot_problem, terminal_design  # noqa: E402
from rti_qih.rti import RTIController  # noqa: E402


def osqp_workspace_estimate(ctrl: RTIController) -> dict:
    """nnz of P, A, the KKT matrix and its factor, and the byte estimate of the module docstring."""
    P, A = ctrl.layout.matrices()
    n, m = P.shape[0], A.shape[0]
    # the sparsity pattern with values that keep the KKT matrix quasi-definite (sparse arithmetic
    # drops explicit zeros, and the layout's values may be zero)
    rng = np.random.default_rng(0)
    P = sp.triu(P, format="csc").astype(float)
    P.data = rng.uniform(0.1, 1.0, P.nnz)
    A = A.astype(float)
    A.data = rng.uniform(0.1, 1.0, A.nnz)
    Pfull = P + sp.triu(P, 1).T + (n + 1.0) * sp.eye(n)
    K = sp.bmat([[Pfull, A.T], [A, -(n + 1.0) * sp.eye(m)]], format="csc")
    nnz_kkt = int(sp.triu(K).nnz)
    lu = splu(K, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    nnz_l = int(lu.L.nnz - (n + m))  # strictly lower part (QDLDL stores D separately)
    nnz_p, nnz_a = int(ctrl.solver.nnz_P), int(ctrl.solver.nnz_A)
    est = 16 * (nnz_p + nnz_a) + 16 * (nnz_kkt + nnz_l) + 8 * 30 * (n + m)
    return {"n": n, "m": m, "nnz_P": nnz_p, "nnz_A": nnz_a, "nnz_KKT": nnz_kkt, "nnz_L": nnz_l,
            "bytes_estimate": int(est)}


def peak_rss_kb() -> int:
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


def run_case(ocp, duration: float, label: dict) -> dict:
    ctrl = RTIController(ocp, record_capacity=int(round(duration / ocp.delta)) + 2)
    states = robot_arm_cart.table1_states()
    simulate(ctrl, ocp, states[0], duration)  # warm-up: compilation, caches
    prep, feed, iters = [], [], []
    for x0 in states:
        simulate(ctrl, ocp, x0, duration)
        rec = ctrl.records
        prep.append(rec.view("prepare_ns").copy())
        feed.append(rec.view("feedback_ns").copy())
        iters.append(rec.view("iterations").copy())
    prep, feed, iters = np.concatenate(prep), np.concatenate(feed), np.concatenate(iters)
    base = bare_osqp_baseline(ctrl, samples=500)
    lat = {"prepare": percentiles_us(prep), "feedback": percentiles_us(feed), "total": percentiles_us(prep + feed)}
    return {**label, "N": ocp.N, "substeps": ocp.M, "steps": int(prep.size), "latency_us": lat,
            "osqp_iterations": {"p50": float(np.median(iters)), "max": int(iters.max())},
            "bare_osqp_us": base["latency_us"], "ratio_total_p50_to_bare_osqp_p50":
                lat["total"]["p50"] / base["latency_us"]["p50"],
            "osqp_workspace": osqp_workspace_estimate(ctrl), "peak_rss_kb_after": peak_rss_kb()}


def fit_exponent(x, y) -> dict:
    """Least-squares slope b and intercept a of log y = a + b log x, with R^2."""
    lx, ly = np.log(np.asarray(x, float)), np.log(np.asarray(y, float))
    b, a = np.polyfit(lx, ly, 1)
    resid = ly - (a + b * lx)
    ss_tot = float(((ly - ly.mean()) ** 2).sum())
    r2 = 1.0 - float(resid @ resid) / ss_tot if ss_tot > 0 else 1.0
    return {"exponent": float(b), "log_intercept": float(a), "r2": r2}


def growth(rows, key: str) -> dict:
    x = [r[key] for r in rows]
    out = {}
    for phase in ("prepare", "feedback", "total"):
        out[phase] = fit_exponent(x, [r["latency_us"][phase]["p50"] for r in rows])
    if len(rows) > 3:  # the tail, where the per-step constant (Python, fixed calls) matters less
        out["total_last_three"] = fit_exponent(x[-3:], [r["latency_us"]["total"]["p50"] for r in rows[-3:]])
    out["osqp_iterations_p50"] = fit_exponent(x, [max(r["osqp_iterations"]["p50"], 1.0) for r in rows])
    out["osqp_workspace_bytes"] = fit_exponent(x, [r["osqp_workspace"]["bytes_estimate"] for r in rows])
    out["bare_osqp_p50"] = fit_exponent(x, [r["bare_osqp_us"]["p50"] for r in rows])
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--horizons", default="5,10,20,40,80")
    parser.add_argument("--substeps", default="5,10,20,40")
    parser.add_argument("--duration", type=float, default=4.0, help="simulated time per Table 1 state [s]")
    args = parser.parse_args(argv)
    rss0 = peak_rss_kb()
    delta = configuration("realtime")["delta"]
    horizons = [int(v) for v in args.horizons.split(",")]
    substeps = [int(v) for v in args.substeps.split(",")]
    run_case(robot_problem("A", "realtime"), args.duration, {})  # warm-up of the process (discarded)
    by_n = [run_case(robot_problem("A", "realtime", horizon=N * delta), args.duration, {"sweep": "horizon"})
            for N in horizons]
    design = terminal_design("A")
    by_m = [run_case(make_ocp(robot_arm_cart.model(), design, delta, delta / M, horizons[0]), args.duration,
                     {"sweep": "substeps"}) for M in substeps]
    for rows in (by_n, by_m):
        p0 = rows[0]["latency_us"]["total"]["p50"]
        for r in rows:
            r["ratio_total_p50_to_first"] = r["latency_us"]["total"]["p50"] / p0
    out = {"controller": "A", "delta": delta, "duration_per_state_s": args.duration,
           "horizon_sweep": by_n, "substep_sweep": by_m,
           "growth_in_N": growth(by_n, "N"), "growth_in_substeps": growth(by_m, "substeps"),
           "peak_rss_kb": {"at_start": rss0, "at_end": peak_rss_kb()},
           "workspace_estimate": "16 (nnz_P + nnz_A + nnz_KKT + nnz_L) + 240 (n + m) bytes (module docstring)"}
    print(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
