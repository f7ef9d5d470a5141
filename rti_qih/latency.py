"""Latency statistics of per-step timings: percentiles in microseconds from nanosecond samples.

One definition for the CLI and the benchmarks (docs/design.md §4): p50, p90, p99 by NumPy's default
(linear-interpolation) percentile, and the maximum, of the samples in microseconds.  The caller
decides which steps enter (e.g. after a warm-up that excludes Numba compilation).
"""
from __future__ import annotations

import numpy as np

#: Keys of :func:`percentiles_us`, in order.
PERCENTILE_KEYS = ("p50", "p90", "p99", "max")
_LEVELS = (50.0, 90.0, 99.0)


def percentiles_us(ns) -> dict[str, float]:
    """{"p50", "p90", "p99", "max"} [µs] of the per-step durations ``ns`` (k,) [ns].

    Raises ValueError for an empty sample or a non-finite or negative duration.
    """
    try:
        a = np.asarray(ns, dtype=float).ravel()
    except (TypeError, ValueError):
        raise TypeError(f"ns: expected a numeric array of durations in ns, got {ns!r}") from None
    if a.size == 0:
        raise ValueError("ns: expected at least one duration, got an empty sample")
    if not np.all(np.isfinite(a)) or a.min() < 0:
        raise ValueError("ns: expected finite, non-negative durations")
    us = a * 1e-3
    p = np.percentile(us, _LEVELS)
    return {"p50": float(p[0]), "p90": float(p[1]), "p99": float(p[2]), "max": float(us.max())}


def phase_latency_us(prepare_ns, feedback_ns) -> dict[str, dict[str, float]]:
    """{"prepare", "feedback", "total"}, each :func:`percentiles_us`, of per-step phase durations.

    prepare_ns, feedback_ns (k,) [ns] of the same steps; total is their per-step sum (so the
    percentiles of total are not the sums of the phases' percentiles).
    """
    prep = np.asarray(prepare_ns, dtype=float).ravel()
    feed = np.asarray(feedback_ns, dtype=float).ravel()
    if prep.shape != feed.shape:
        raise ValueError(f"prepare_ns, feedback_ns: expected the same number of steps, got {prep.size} and {feed.size}")
    return {"prepare": percentiles_us(prep), "feedback": percentiles_us(feed), "total": percentiles_us(prep + feed)}


def format_latency(lat: dict[str, dict[str, float]]) -> str:
    """One line per phase of a :func:`phase_latency_us` dict, e.g. ``total  p50 55.1 ... us``."""
    return "\n".join(f"{phase:<9}" + "  ".join(f"{k} {lat[phase][k]:9.1f}" for k in PERCENTILE_KEYS) + "  us"
                     for phase in ("prepare", "feedback", "total"))
