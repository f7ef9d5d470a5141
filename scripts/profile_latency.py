"""Latency profile: per-phase histograms, per-step breakdown, latency time series with active constraints.

The same as ``rti-qih profile`` (see ``--help``; the profiling itself is rti_qih/profiling.py), e.g.

    python scripts/profile_latency.py --json
    python scripts/profile_latency.py --config paper --histogram hist.png --timeseries ts.png
"""
import sys

from rti_qih.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["profile", *sys.argv[1:]]))
