"""One axis of a grid of initial states, written START:STOP:STEP (the ``rti-qih region`` flags).

``START:STOP:STEP`` is the grid START, START + STEP, ... up to STOP, with STOP included when it
lies on the grid (to 1e-9 of a step): ``0:270:270`` is {0, 270}, ``0:270:100`` is {0, 100, 200}.
A one-point axis is ``V:V:STEP`` with any positive STEP.  Grid values are rounded to 12 decimals,
so that ``0.3:1:0.1`` gives 0.3, 0.4, ..., 1.0 and not 0.30000000000000004.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Tolerance, in steps, for STOP to count as on the grid.
ON_GRID_TOL = 1e-9
#: Upper bound on the points of one axis (beyond it the count is not computed exactly).
MAX_STEPS = 1e12


@dataclass(frozen=True)
class GridAxis:
    """start, step [axis unit] and the number of points n >= 1; :attr:`values` (n,) the points."""

    start: float
    step: float
    n: int

    @property
    def values(self) -> np.ndarray:
        return np.round(self.start + self.step * np.arange(self.n), 12)


def parse_axis(text: str, name: str) -> GridAxis:
    """``START:STOP:STEP`` -> :class:`GridAxis`; ValueError naming ``name`` for an empty text, a
    wrong number of fields, a non-numeric or non-finite field, STEP <= 0 or STOP < START."""
    text = str(text).strip()
    form = "START:STOP:STEP, e.g. 0:270:10"
    if not text:
        raise ValueError(f"{name}: empty grid; expected {form}")
    parts = [p.strip() for p in text.split(":")]
    if len(parts) != 3:
        raise ValueError(f"{name}: expected {form} (three numbers separated by ':'), got {text!r}")
    try:
        start, stop, step = (float(p) for p in parts)
    except ValueError:
        raise ValueError(f"{name}: expected numbers in {form}, got {text!r}") from None
    if not all(math.isfinite(v) for v in (start, stop, step)):
        raise ValueError(f"{name}: expected finite numbers in {form}, got {text!r}")
    if step <= 0.0:
        raise ValueError(f"{name}: STEP must be positive, got {step:g} in {text!r}")
    if stop < start:
        raise ValueError(f"{name}: reversed grid, STOP {stop:g} < START {start:g} in {text!r}; expected START <= STOP")
    steps = (stop - start) / step
    if not steps < MAX_STEPS:
        raise ValueError(f"{name}: more than {MAX_STEPS:.0e} points in {text!r}")
    return GridAxis(start, step, int(math.floor(steps + ON_GRID_TOL)) + 1)
