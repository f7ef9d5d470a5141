"""All benchmarks in one run, one JSON file.

Runs, each as a subprocess of this interpreter (a fresh process, so one benchmark's caches and
heap do not bias the next): bench_integrator, bench_rti, bench_nlp, bench_scaling, and with
--polytope also bench_terminal and bench_polytope.  Every sub-benchmark reports its own
in-process baseline and ratios (see each script's docstring).  On top, a common baseline is
measured in this process at the start and at the end: a fixed NumPy loop (``--matmul-size``
square float64 matmul, median of 200 repeats); the start/end ratio exposes machine noise over
the run.  For every timing figure of every sub-benchmark (a number whose key path carries a unit:
``..._us``, ``..._ms``, ``..._s``) the file also gives the figure divided by the common baseline
(start value, same unit) under ``ratios_to_common_baseline`` (key paths joined with "/").

Output keys: machine (platform, processor, CPUs, Python, NumPy, SciPy, Numba, OSQP, Matplotlib
versions), common_baseline {name, start_us, end_us, end_over_start}, benchmarks {name: the
sub-benchmark's JSON}, wall_time_s {name: seconds}, ratios_to_common_baseline {name: {path:
ratio}}, failed {name: stderr tail} (empty when all ran), total_wall_time_s.

    python scripts/bench.py [--out bench_results.json] [--polytope] [--only rti,scaling]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

SCRIPTS = Path(__file__).resolve().parent
#: (name, script, arguments); the polytope group only with --polytope.
BENCHMARKS = [("integrator", "bench_integrator.py", []), ("rti", "bench_rti.py", []),
              ("nlp", "bench_nlp.py", []), ("scaling", "bench_scaling.py", [])]
POLYTOPE_BENCHMARKS = [("terminal", "bench_terminal.py", []), ("polytope", "bench_polytope.py", [])]
UNIT_SUFFIX = (("_us", 1.0), ("_ms", 1e3), ("_s", 1e6))


def matmul_baseline_us(size: int, repeats: int = 200) -> float:
    """Median wall time [us] of one size x size float64 matmul (fixed seed)."""
    rng = np.random.default_rng(0)
    a, b = rng.standard_normal((size, size)), rng.standard_normal((size, size))
    out = np.empty((size, size))
    for _ in range(20):
        np.matmul(a, b, out=out)
    t = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter_ns()
        np.matmul(a, b, out=out)
        t[i] = time.perf_counter_ns() - t0
    return float(np.median(t) * 1e-3)


def machine() -> dict:
    import matplotlib
    import numba
    import osqp
    import scipy

    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__,
            "scipy": scipy.__version__, "numba": numba.__version__, "osqp": osqp.__version__,
            "matplotlib": matplotlib.__version__}


def _unit_scale(key: str, inherited: float | None) -> float | None:
    """us per unit of the figure named ``key`` (or inherited from its parents' keys)."""
    for suffix, scale in UNIT_SUFFIX:
        if key.endswith(suffix):
            return scale
    return inherited


def timing_ratios(obj, baseline_us: float, path: str = "", scale: float | None = None, out=None) -> dict:
    """{key path: figure [us] / baseline_us} for every number under a key carrying a time unit."""
    out = {} if out is None else out
    if isinstance(obj, dict):
        for k, v in obj.items():
            if str(k).startswith("ratio"):
                continue
            timing_ratios(v, baseline_us, f"{path}/{k}" if path else str(k), _unit_scale(str(k), scale), out)
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            timing_ratios(v, baseline_us, f"{path}/{i}", scale, out)
    elif isinstance(obj, (int, float)) and not isinstance(obj, bool) and scale is not None:
        out[path] = obj * scale / baseline_us
    return out


def run_benchmark(script: str, args: list[str], timeout: float) -> tuple[dict | None, float, str]:
    env = dict(os.environ)
    root = str(SCRIPTS.parent)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    t0 = time.perf_counter()
    try:
        proc = subprocess.run([sys.executable, str(SCRIPTS / script), *args], capture_output=True, text=True,
                              env=env, timeout=timeout)
    except subprocess.TimeoutExpired:
        return None, time.perf_counter() - t0, f"timed out after {timeout:g} s"
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        return None, wall, proc.stderr[-2000:]
    try:
        return json.loads(proc.stdout), wall, ""
    except json.JSONDecodeError as exc:
        return None, wall, f"output is not one JSON object: {exc}"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="bench_results.json", help="JSON file (default bench_results.json)")
    parser.add_argument("--polytope", action="store_true", help="also the terminal-design and polytope benchmarks")
    parser.add_argument("--only", default=None, help="comma-separated subset of the benchmark names")
    parser.add_argument("--matmul-size", type=int, default=200, help="size of the common-baseline matmul")
    parser.add_argument("--timeout", type=float, default=1800.0, help="per benchmark [s]")
    args = parser.parse_args(argv)
    t_start = time.perf_counter()
    todo = BENCHMARKS + (POLYTOPE_BENCHMARKS if args.polytope else [])
    if args.only:
        names = set(args.only.split(","))
        unknown = names - {n for n, _, _ in BENCHMARKS + POLYTOPE_BENCHMARKS}
        if unknown:
            parser.error(f"--only: unknown benchmark(s) {sorted(unknown)}")
        todo = [b for b in BENCHMARKS + POLYTOPE_BENCHMARKS if b[0] in names]
    base_start = matmul_baseline_us(args.matmul_size)
    results, walls, failed = {}, {}, {}
    for name, script, extra in todo:
        print(f"bench: {name} ...", file=sys.stderr, flush=True)
        res, wall, err = run_benchmark(script, extra, args.timeout)
        walls[name] = wall
        if res is None:
            failed[name] = err
            print(f"bench: {name} FAILED: {err.strip().splitlines()[-1] if err.strip() else '?'}", file=sys.stderr)
        else:
            results[name] = res
            print(f"bench: {name} done in {wall:.1f} s", file=sys.stderr)
    base_end = matmul_baseline_us(args.matmul_size)
    out = {
        "machine": machine(),
        "common_baseline": {"name": f"numpy matmul {args.matmul_size}x{args.matmul_size} float64, median of 200",
                            "start_us": base_start, "end_us": base_end, "end_over_start": base_end / base_start},
        "benchmarks": results,
        "wall_time_s": walls,
        "ratios_to_common_baseline": {name: timing_ratios(res, base_start) for name, res in results.items()},
        "failed": failed,
        "total_wall_time_s": time.perf_counter() - t_start,
    }
    Path(args.out).write_text(json.dumps(out, indent=1))
    print(f"bench: wrote {args.out} ({out['total_wall_time_s']:.1f} s; baseline end/start "
          f"{out['common_baseline']['end_over_start']:.3f})", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
