"""Benchmark of the terminal polytope: construction time and volume ratio per method and facet count.

Prints one JSON object on stdout (also written to --out if given).  For each of the robot's terminal
ellipsoids (P_A, alpha = 2.95; P_B, alpha = 2.1: docs/design.md §1), each method and each requested facet count:
the facets and vertices obtained, the Monte Carlo volume ratio and its standard error, the exact volume
ratio (volume of the convex hull of the vertices), the roundness (the largest s with the s-scaled
ellipsoid inside the polytope) and the construction time in seconds, median of --repeats:
  cold: the spread points on the sphere are recomputed (what the first call in a process costs);
  warm: they come from the in-process cache (later calls with the same facet count and dimension).
Because the machines are shared, each timing is also given relative to a baseline measured in the same
run: one vertex enumeration (scipy HalfspaceIntersection) of the same polytope.

    python scripts/bench_polytope.py [--repeats 5] [--facets 8,12,16,24,32,48,64] [--out bench.json]
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time

import numpy as np
from scipy.spatial import ConvexHull, HalfspaceIntersection

from rti_qih import polytope as poly

P_A = np.array([[2.1960, 2.1613, 0, 0], [2.1613, 4.7463, 0, 0], [0, 0, 1.0642, 0.3162], [0, 0, 0.3162, 0.3365]])
P_B = np.array([[44.9619, 48.8059, 0, 0], [48.8059, 96.0076, 0, 0], [0, 0, 2.0011, 0.6200], [0, 0, 0.6200, 0.4978]])
ELLIPSOIDS = {"A": (P_A, 2.95), "B": (P_B, 2.1)}


def ellipsoid_volume(P: np.ndarray, alpha: float) -> float:
    n = P.shape[0]
    return math.pi ** (n / 2) / math.gamma(n / 2 + 1) * alpha ** (n / 2) / math.sqrt(np.linalg.det(P))


def timed(fun, repeats: int, before=None) -> float:
    """Median wall time (s) of fun() over repeats, calling before() (untimed) ahead of each run."""
    times = []
    for _ in range(repeats):
        if before is not None:
            before()
        t0 = time.perf_counter_ns()
        fun()
        times.append((time.perf_counter_ns() - t0) * 1e-9)
    return statistics.median(times)


def bench_one(P, alpha, method, facets, repeats, mc_samples) -> dict:
    build = lambda: poly.inner_polytope(P, alpha, facets=facets, method=method, mc_samples=mc_samples)  # noqa: E731
    cold = timed(build, repeats, before=poly._spread_points_cached.cache_clear)
    p = build()
    warm = timed(build, repeats)
    halfspaces = np.hstack([p.H, -p.h[:, None]])
    base = timed(lambda: HalfspaceIntersection(halfspaces, np.zeros(P.shape[0])), repeats)
    return {
        "method": method,
        "facets_requested": facets,
        "facets": p.facets,
        "vertices": int(p.vertices.shape[0]),
        "volume_ratio": p.volume_ratio,
        "volume_ratio_se": p.volume_ratio_se,
        "volume_ratio_exact": ConvexHull(p.vertices).volume / ellipsoid_volume(P, alpha),
        "roundness": poly.roundness(P, alpha, p),
        "max_level_over_alpha": poly.max_level_on_vertices(P, p.vertices) / alpha,
        "construction_s": {"cold_median": cold, "warm_median": warm},
        "baseline_vertex_enumeration_s": base,
        "ratio_to_baseline": {"cold": cold / base, "warm": warm / base},
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--facets", default="8,12,16,24,32,48,64")
    ap.add_argument("--methods", default=",".join(poly.METHODS))
    ap.add_argument("--mc-samples", type=int, default=poly.DEFAULT_MC_SAMPLES)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    facet_counts = [int(f) for f in args.facets.split(",")]
    methods = args.methods.split(",")
    results = []
    for name, (P, alpha) in ELLIPSOIDS.items():
        for method in methods:
            for nf in facet_counts:
                row = bench_one(P, alpha, method, nf, args.repeats, args.mc_samples)
                results.append({"controller": name, "alpha": alpha, **row})
                print(f"{name} {method:8s} {nf:3d}: {row['facets']:3d} facets, ratio {row['volume_ratio_exact']:.4f}, "
                      f"cold {row['construction_s']['cold_median']:.3f} s", file=sys.stderr)
    out = {
        "default": {"method": poly.DEFAULT_METHOD, "facets": poly.DEFAULT_FACETS},
        "mc_samples": args.mc_samples,
        "repeats": args.repeats,
        "results": results,
    }
    text = json.dumps(out, indent=1)
    print(text)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
