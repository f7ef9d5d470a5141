"""Benchmark: wall time of the whole offline terminal design (K, P and the level alpha) for the robot's
controllers A and B, median of a few repeats after a warm-up (Numba compilation excluded), as JSON.

    python scripts/bench_terminal.py [--repeats 5]
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

from rti_qih.cli_terminal import KAPPA_B
from rti_qih.models import robot_arm_cart
from rti_qih.terminal import design_A, design_B


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    model = robot_arm_cart.model()
    Q, R = robot_arm_cart.Q, robot_arm_cart.R
    designs = {"A": lambda: design_A(model, Q, R), "B": lambda: design_B(model, Q, R, KAPPA_B)}
    out = {"repeats": args.repeats}
    for name, run in designs.items():
        d = run()  # warm-up
        times, alpha_times = [], []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            d = run()
            times.append(time.perf_counter() - t0)
            alpha_times.append(d.alpha_seconds)
        out[name] = {"design_s": {"median": statistics.median(times), "min": min(times), "max": max(times)},
                     "alpha_s_median": statistics.median(alpha_times), "alpha": d.alpha,
                     "binding_constraint": d.binding_constraint}
    print(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
