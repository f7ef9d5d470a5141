"""Command-line interface ``rti-qih``: every verb prints a human summary, or one JSON object with --json.

Bad arguments print one line to stderr and exit with status 2 (no traceback).
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from rti_qih.integrator import rollout
from rti_qih.models import robot_arm_cart


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


def _emit(args, payload: dict, summary: str) -> None:
    print(json.dumps(payload) if getattr(args, "json", False) else summary)


def _cmd_demo(args) -> None:
    """Open-loop simulation of the four Table 1 states with zero input (controller not built yet)."""
    model = robot_arm_cart.model()
    lines, rows = ["open-loop simulation (u = 0), 1 s, RK4 h = 0.02 s; the controller is not built yet"], []
    for x0 in robot_arm_cart.table1_states():
        xs = rollout(model, x0, np.zeros((5, 2)), 0.02, 10)
        rows.append(robot_arm_cart.to_physical(xs[-1]).tolist())
        lines.append("x(1 s) = " + ", ".join(f"{v:8.3f}" for v in rows[-1]))
    _emit(args, {"x_final_physical": rows}, "\n".join(lines))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rti-qih", description=__doc__)
    sub = parser.add_subparsers(dest="verb", required=True)
    demo = sub.add_parser("demo", help="the main job: the four Table 1 states")
    demo.add_argument("--json", action="store_true")
    demo.set_defaults(run=_cmd_demo)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        args.run(args)
    except (CliError, ValueError, TypeError) as exc:
        print(f"rti-qih: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
