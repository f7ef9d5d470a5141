"""Minimal-horizon maps of controllers A and B over (phi, r) at rest, side by side, and their areas.

Runs :func:`rti_qih.region.robot_region` for both controllers on the same grid (resumable: the
result files ``<out stem>_A.jsonl`` / ``_B.jsonl`` are kept next to the figure), writes the heatmap
figure and prints one JSON object: per controller the area of the (phi, r) grid rectangle
feasible within each horizon (grid points x cell area [deg m], and as a fraction), and for the
horizon --compare the grid points where B is feasible and A is not (the paper's claim: none).

    python scripts/region_figure.py [--config realtime] [--phi 0:270:7.5] [--r 0.2:1.2:0.05]
        [--max-horizon 3] [--workers N] [--out docs/figures/region_map.png] [--compare 1]
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from rti_qih.grid import parse_axis
from rti_qih.plots import save_region_maps
from rti_qih.region import robot_region


def areas(m: dict, cell: float) -> dict:
    """{T_p: {"points", "area_deg_m", "fraction"}} of one map: the states feasible within T_p."""
    n = m["points"]
    return {T: {"points": round(f * n), "area_deg_m": round(f * n) * cell, "fraction": f}
            for T, f in m["feasible_fraction"].items()}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="realtime", choices=("paper", "realtime"))
    parser.add_argument("--phi", default="0:270:7.5")
    parser.add_argument("--r", default="0.2:1.2:0.05")
    parser.add_argument("--max-horizon", type=float, default=3.0)
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument("--out", default="docs/figures/region_map.png")
    parser.add_argument("--compare", default="1", help="horizon [s] at which the feasible sets are compared")
    args = parser.parse_args(argv)
    phi, r = parse_axis(args.phi, "--phi"), parse_axis(args.r, "--r")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    maps = {c: robot_region(c, args.config, phi.values, r.values, max_horizon_s=args.max_horizon,
                            workers=args.workers, resume=out.with_name(f"{out.stem}_{c}.jsonl"), progress=True)
            for c in "AB"}
    save_region_maps(list(maps.values()), out, mark_horizon_s=float(args.compare))
    cell = phi.step * r.step
    T = float(args.compare)
    feasible = {c: np.array([[v is not None and v <= T + 1e-9 for v in row] for row in m["min_horizon_s"]])
                for c, m in maps.items()}
    only_B = np.argwhere(feasible["B"] & ~feasible["A"])
    report = {
        "config": args.config, "phi_deg": args.phi, "r": args.r, "max_horizon_s": args.max_horizon,
        "points": maps["A"]["points"], "cell_deg_m": cell, "figure": str(out),
        "areas": {c: areas(m, cell) for c, m in maps.items()},
        "compare_horizon_s": T,
        "B_feasible_A_not": [[float(phi.values[i]), float(r.values[j])] for i, j in only_B],
        "wall_time_s": {c: m["wall_time_s"] for c, m in maps.items()},
        "maps": maps,
    }
    print(json.dumps(report))
    return report


if __name__ == "__main__":
    main()
