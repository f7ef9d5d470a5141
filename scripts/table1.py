"""Table 1 of the paper reproduced: controller CPU time of 10 s closed loops, A vs B, NLP vs RTI.

Per Table 1 state: controllers A and B in the paper configuration with the full NLP (tolerance
1e-4, the paper's) and with the RTI, the paper's numbers and the B/A ratios, controller A in the
realtime configuration, and the shortest feasible horizons at t = 0 (rti_qih.reproduction.table1).

    python scripts/table1.py [--states 0,1,2,3] [--duration 10] [--no-horizons] [--json] [--out table1.json]
"""
from __future__ import annotations

import argparse
import json

from rti_qih.reproduction import format_table1, table1


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", default=None, help="comma-separated Table 1 state indices (0-based; default all)")
    parser.add_argument("--duration", type=float, default=10.0, help="simulated time per closed loop [s]")
    parser.add_argument("--no-horizons", action="store_true", help="skip the minimal-horizon study")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    parser.add_argument("--out", help="also write the JSON object to this file")
    args = parser.parse_args(argv)
    states = None if args.states is None else [int(s) for s in args.states.split(",")]
    d = table1(states, duration=args.duration, horizons=not args.no_horizons)
    print(json.dumps(d) if args.json else format_table1(d))
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(d, fh, indent=1)
    return d


if __name__ == "__main__":
    main()
