"""Time-budgeted real-time loop: the RTI against the simulated plant with a compute budget per sample.

The same as ``rti-qih loop`` (see ``--help``; the loop itself is rti_qih/realtime_loop.py), e.g.

    python scripts/control_loop.py --budget 100us
    python scripts/control_loop.py --budget 1ms --paced --x0 240,1,1,1
"""
import sys

from rti_qih.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["loop", *sys.argv[1:]]))
