"""Throughput of the minimal-horizon map (rti_qih.region): points per second per worker, and the scaling
from one worker in this process to local processes on all cores and to a Dask LocalCluster of local
worker processes.

One grid of the robot example (default: controller B, realtime configuration, the region figure's
phi 0:270:10 x r 0.2:1.2:0.1 at rest, T_p up to 2 s: 308 points whose cost ranges from one NLP
(inside Omega) to about 25 (a shortest horizon of 1.6 s)) is mapped by each engine:
  * ``serial``: workers=1, in this process (the baseline; its Numba kernels and terminal designs are
    loaded by an untimed one-point map first);
  * ``local``: local processes on all cores, a fresh process pool per call (so its start-up, imports
    and terminal designs are inside the time, as in every real call);
  * ``dask_cold`` / ``dask``: a LocalCluster with one single-threaded worker process per core on
    loopback TCP: the first call (workers import rti_qih and compute the terminal designs), then
    warm workers; the cluster's own start-up is reported separately.  The cluster (its scheduler
    runs in this process) is closed before the next in-process run: on a loaded machine the
    scheduler's thread, holding the GIL while descheduled, slowed the in-process map several-fold.
Each engine runs --repeats times, interleaved (serial, local, dask, serial, ...), so that a change
of the machine's load hits all of them; per engine the fastest and the median wall time [s],
points/s and points/s per worker of the fastest, the speed-up min(serial) / min(engine), and whether
every map equals the serial one (it must).  The load average is recorded: on a shared machine the
ratios, not the absolute times, are the comparable quantity.  Prints one JSON object (also to --out).

    python scripts/bench_region.py [--controller B] [--config realtime] [--phi 0:270:10] [--r 0.2:1.2:0.1]
        [--max-horizon 2] [--workers N] [--repeats 2] [--out bench_region.json]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import time

from rti_qih.grid import parse_axis
from rti_qih.region import local_cores, robot_region


def entry(name: str, runs: list[dict], baseline: list[dict] | None) -> dict:
    """Statistics of one engine's runs (dicts of robot_region) against the serial runs."""
    times = sorted(m["wall_time_s"] for m in runs)
    m = runs[0]
    best = times[0]
    e = {"engine": name, "workers": m["workers"], "runs": len(runs), "wall_time_s_min": best,
         "wall_time_s_median": statistics.median(times), "points_per_s": m["points"] / best,
         "points_per_s_per_worker": m["points"] / best / m["workers"]}
    if baseline is not None:
        e["speedup_vs_serial"] = min(b["wall_time_s"] for b in baseline) / best
        e["same_map_as_serial"] = all(r["min_horizon_s"] == baseline[0]["min_horizon_s"] for r in runs)
    return e


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--controller", default="B", choices=("A", "B"))
    parser.add_argument("--config", default="realtime", choices=("paper", "realtime"))
    parser.add_argument("--phi", default="0:270:10")
    parser.add_argument("--r", default="0.2:1.2:0.1")
    parser.add_argument("--max-horizon", type=float, default=2.0)
    parser.add_argument("--workers", type=int, default=None, help="local processes and Dask workers (default: all cores)")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    from distributed import Client, LocalCluster

    phi, r = parse_axis(args.phi, "--phi").values, parse_axis(args.r, "--r").values
    workers = args.workers or local_cores()
    run = lambda **kw: robot_region(args.controller, args.config, phi, r, max_horizon_s=args.max_horizon, **kw)  # noqa: E731
    load_before = os.getloadavg()
    robot_region(args.controller, args.config, phi[:1], r[:1], max_horizon_s=args.max_horizon, workers=1)
    runs = {"serial": [], "local": [], "dask_cold": [], "dask": []}
    cluster_start = []
    for _ in range(args.repeats):
        runs["serial"].append(run(workers=1))
        runs["local"].append(run(workers=workers))
        t0 = time.perf_counter()
        with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                          dashboard_address=None) as cluster, Client(cluster) as client:
            cluster_start.append(time.perf_counter() - t0)
            runs["dask_cold"].append(run(scheduler=client))
            runs["dask"].append(run(scheduler=client))
    rows = [entry(name, r, runs["serial"]) for name, r in runs.items()]
    serial = runs["serial"][0]
    report = {
        "controller": args.controller, "config": args.config, "phi_deg": args.phi, "r": args.r,
        "max_horizon_s": args.max_horizon, "points": serial["points"], "cores": local_cores(),
        "workers": workers, "repeats": args.repeats, "dask_cluster_start_s": min(cluster_start), "engines": rows,
        "feasible_fraction": serial["feasible_fraction"],
        "load_average_before": load_before, "load_average_after": os.getloadavg(),
        "serial_s_per_point": rows[0]["wall_time_s_min"] / serial["points"],
    }
    print(json.dumps(report))
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(report, fh, indent=1)
    return report


if __name__ == "__main__":
    main()
