"""Fig. 1 of the paper reproduced: phi, r, T1, T2 of the closed loops with controllers A and B.

Writes OUT (the chosen Table 1 state; controller A solid, B dash-dot, constraint lines dotted)
and OUT with the suffix _all (4-panel overview of all four Table 1 states), PNG via matplotlib Agg
(rti_qih.reproduction.fig1).  Default: the exact NMPC (full NLP, tolerance 1e-4), paper configuration.

    python scripts/fig1.py [--out fig1.png] [--state 0] [--solver nlp|rti] [--config paper|realtime]
"""
from __future__ import annotations

import argparse

from rti_qih.reproduction import fig1


def main(argv=None) -> list[str]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="fig1.png", help="PNG path (default fig1.png)")
    parser.add_argument("--state", type=int, default=0, help="Table 1 state index 0..3 (default 0)")
    parser.add_argument("--solver", choices=("nlp", "rti"), default="nlp")
    parser.add_argument("--config", choices=("paper", "realtime"), default="paper")
    parser.add_argument("--duration", type=float, default=10.0)
    args = parser.parse_args(argv)
    paths = fig1(args.out, args.state, solver=args.solver, config=args.config, duration=args.duration)
    for p in paths:
        print(p)
    return paths


if __name__ == "__main__":
    main()
