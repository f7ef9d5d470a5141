"""The shortest feasible prediction horizon of Problem 1 at t = 0 (the paper's Section 5 choice of T_p).

The paper chooses T_p "as short as possible such that the corresponding constrained optimization
problems are feasible at time t = 0" (1 s for controller A, 2 s for B).  Feasibility is decided by
the reference NLP's phase 1 (:func:`rti_qih.nlp.find_feasible`): the least-violation problem, from
more than one start, is driven to a plan meeting every constraint within ``tol`` or to a
stationary point of the violation.  A verdict "infeasible" is local (SLSQP is a local method), so
every start must agree before an N is declared infeasible.
"""
from __future__ import annotations

from typing import Callable, Iterable

import numpy as np

from rti_qih.model import Model
from rti_qih.nlp import NLPResult, find_feasible
from rti_qih.ocp import OCP, make_ocp
from rti_qih.terminal import TerminalDesign
from rti_qih.validation import as_finite_array, positive_float, positive_int


def _starts(ocp, previous: NLPResult | None):
    """Initial plans (N, nu) or None (the terminal law along its rollout, solve_nlp's cold start):
    the cold start, zero input, and the previous horizon's least-violation plan extended by its
    last input."""
    yield None
    yield np.zeros((ocp.N, ocp.model.nu))
    if previous is not None:
        yield np.vstack([previous.u, previous.u[-1:]])[: ocp.N]


def feasible(ocp: OCP, x0, *, tol: float = 1e-6, previous: NLPResult | None = None) -> NLPResult:
    """Phase-1 verdict for the OCP from x0 (nx,): the first feasible plan over the starts of
    :func:`_starts`, else the least-violation result (status "infeasible" or "failed")."""
    worst = None
    for start in _starts(ocp, previous):
        res = find_feasible(ocp, x0, tol=tol, warm_start=start)
        if res.feasible:
            return res
        if worst is None or res.max_violation < worst.max_violation:
            worst = res
    return worst


def feasible_at(model: Model, terminal: TerminalDesign, x0, delta: float, h: float, N: int, *,
                tol: float = 1e-6, previous: NLPResult | None = None) -> NLPResult:
    """:func:`feasible` for the OCP of horizon N (delta [s], h [s])."""
    return feasible(make_ocp(model, terminal, delta, h, N), x0, tol=tol, previous=previous)


def shortest_feasible(ocp_of: Callable[[int], OCP], x0, horizons: Iterable[int], *, tol: float = 1e-6) -> int | None:
    """The first N of ``horizons`` (increasing interval counts) whose OCP ``ocp_of(N)`` is feasible
    from x0 (nx,), or None.  Every N is checked in turn (no monotonicity in N is assumed: the
    discretised problem, with piecewise-constant inputs, need not inherit Remark 2 exactly); each
    N is warm-started from the previous N's least-violation plan (:func:`_starts`)."""
    previous = None
    for N in horizons:
        res = feasible(ocp_of(N), x0, tol=tol, previous=previous)
        if res.feasible:
            return N
        previous = res
    return None


def minimal_horizon(model: Model, terminal: TerminalDesign, x0, delta: float, h: float, *, max_N: int = 40,
                    min_N: int = 1, tol: float = 1e-6) -> tuple[int | None, float | None]:
    """The smallest N in [min_N, max_N] for which Problem 1 is feasible at t = 0 from x0 (nx,)
    [deviation coordinates], with sampling time delta [s] and RK4 step h [s]; returns
    (N, T_p = N delta [s]), or (None, None) when no N up to max_N is feasible (every N from min_N
    upwards is checked, :func:`shortest_feasible`).
    """
    x0 = as_finite_array(x0, "x0", (model.nx,))
    positive_float(delta, "delta")
    min_N = positive_int(min_N, "min_N")
    max_N = positive_int(max_N, "max_N")
    if max_N < min_N:
        raise ValueError(f"max_N: expected max_N >= min_N = {min_N}, got {max_N}")
    N = shortest_feasible(lambda n: make_ocp(model, terminal, delta, h, n), x0, range(min_N, max_N + 1), tol=tol)
    return (None, None) if N is None else (N, round(N * delta, 12))
