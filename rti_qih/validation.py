"""Argument checks shared by the public API: every error names the argument and the expected form."""
from __future__ import annotations

import inspect
import math

import numpy as np


def as_finite_array(value, name: str, shape: tuple) -> np.ndarray:
    """``value`` as a float64 array of the given shape, all entries finite.

    shape: a tuple of ints; a leading ``...`` allows any leading dimensions, e.g. ``(..., 4)``.
    Raises TypeError for non-numeric input and ValueError for a wrong shape or NaN/inf.
    """
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise TypeError(f"{name}: expected a numeric array of shape {_fmt(shape)}, got {value!r}") from None
    if shape and shape[0] is Ellipsis:
        fixed = tuple(shape[1:])
        ok = arr.ndim >= len(fixed) and arr.shape[arr.ndim - len(fixed):] == fixed
    else:
        ok = arr.shape == tuple(shape)
    if not ok:
        raise ValueError(f"{name}: expected shape {_fmt(shape)}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected finite values, got NaN or inf in {arr.tolist() if arr.size <= 16 else 'the array'}")
    return arr


def _fmt(shape: tuple) -> str:
    return "(" + ", ".join("..." if s is Ellipsis else str(s) for s in shape) + (",)" if len(shape) == 1 else ")")


def finite_float(value, name: str) -> float:
    """``value`` as a finite float, else ValueError/TypeError naming ``name``."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name}: expected a real number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name}: expected a finite number, got {value!r}")
    return v


def positive_float(value, name: str) -> float:
    """``value`` as a finite float > 0, else ValueError/TypeError naming ``name``."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name}: expected a positive number, got {value!r}") from None
    if not math.isfinite(v) or v <= 0.0:
        raise ValueError(f"{name}: expected a positive finite number, got {value!r}")
    return v


def positive_int(value, name: str) -> int:
    """``value`` as an int >= 1, else ValueError/TypeError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name}: expected a positive integer, got {value!r}")
    if value < 1:
        raise ValueError(f"{name}: expected a positive integer, got {value}")
    return int(value)


def substeps(delta: float, h: float) -> int:
    """Number of RK4 steps M with M h = delta; ValueError unless h divides delta (to 1e-9 relative)."""
    delta = positive_float(delta, "delta")
    h = positive_float(h, "h")
    ratio = delta / h
    m = round(ratio)
    if m < 1 or abs(ratio - m) > 1e-9 * max(1.0, ratio):
        raise ValueError(f"h: expected a step that divides delta={delta} s into a whole number of steps, "
                         f"got h={h} s (delta/h = {ratio:.6g})")
    return int(m)


def symmetric_matrix(value, name: str, n: int, definite: str) -> np.ndarray:
    """A symmetric n x n matrix that is positive 'definite' or 'semidefinite', else ValueError."""
    M = as_finite_array(value, name, (n, n))
    if not np.allclose(M, M.T, rtol=1e-10, atol=1e-12):
        raise ValueError(f"{name}: expected a symmetric {n}x{n} matrix")
    M = 0.5 * (M + M.T)
    eig = np.linalg.eigvalsh(M)
    tol = 1e-12 * max(1.0, float(np.max(np.abs(eig))))
    if definite == "definite" and eig.min() <= tol:
        raise ValueError(f"{name}: expected a positive definite matrix, smallest eigenvalue {eig.min():.3g}")
    if definite == "semidefinite" and eig.min() < -tol:
        raise ValueError(f"{name}: expected a positive semidefinite matrix, smallest eigenvalue {eig.min():.3g}")
    return M


def forwarded_options(options: dict, target, caller: str) -> dict:
    """``options`` (keyword arguments a function forwards to ``target``), checked against target's
    keyword-only parameters: TypeError naming the caller, the unknown names and the accepted ones."""
    accepted = [p.name for p in inspect.signature(target).parameters.values() if p.kind == p.KEYWORD_ONLY]
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise TypeError(f"{caller}: unexpected keyword argument(s) {unknown}; expected some of {accepted} "
                        f"(the options of {target.__name__})")
    return options
