"""The shortest feasible prediction horizon of Problem 1 at t = 0 (the paper's Section 5 choice of T_p).

The paper chooses T_p "as short as possible such that the corresponding constrained optimization
problems are feasible at time t = 0" (1 s for controller A, 2 s for B).  Feasibility is decided by
the reference NLP's phase 1 (:func:`rti_qih.nlp.find_feasible`): the least-violation problem, from
more than one start, is driven to a plan meeting every constraint within ``tol`` or to a
stationary point of the violation.  A verdict "infeasible" is local (SLSQP is a local method), so
every start must agree before an N is declared infeasible.
"""
from __future__ import annotations

import numpy as np

from rti_qih.model import Model
from rti_qih.nlp import NLPResult, find_feasible
from rti_qih.ocp import make_ocp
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


def feasible_at(model: Model, terminal: TerminalDesign, x0, delta: float, h: float, N: int, *,
                tol: float = 1e-6, previous: NLPResult | None = None) -> NLPResult:
    """Phase-1 verdict for horizon N (delta [s], h [s]): the first feasible plan over the starts of
    :func:`_starts`, else the least-violation result (status "infeasible" or "failed")."""
    ocp = make_ocp(model, terminal, delta, h, N)
    worst = None
    for start in _starts(ocp, previous):
        res = find_feasible(ocp, x0, tol=tol, warm_start=start)
        if res.feasible:
            return res
        if worst is None or res.max_violation < worst.max_violation:
            worst = res
    return worst


def minimal_horizon(model: Model, terminal: TerminalDesign, x0, delta: float, h: float, *, max_N: int = 40,
                    min_N: int = 1, tol: float = 1e-6) -> tuple[int | None, float | None]:
    """The smallest N in [min_N, max_N] for which Problem 1 is feasible at t = 0 from x0 (nx,)
    [deviation coordinates], with sampling time delta [s] and RK4 step h [s]; returns
    (N, T_p = N delta [s]), or (None, None) when no N up to max_N is feasible.

    Every N from min_N upwards is checked (no monotonicity in N is assumed: the discretised
    problem, with piecewise-constant inputs, need not inherit Remark 2 exactly).
    """
    x0 = as_finite_array(x0, "x0", (model.nx,))
    positive_float(delta, "delta")
    min_N = positive_int(min_N, "min_N")
    max_N = positive_int(max_N, "max_N")
    if max_N < min_N:
        raise ValueError(f"max_N: expected max_N >= min_N = {min_N}, got {max_N}")
    previous = None
    for N in range(min_N, max_N + 1):
        res = feasible_at(model, terminal, x0, delta, h, N, tol=tol, previous=previous)
        if res.feasible:
            return N, round(N * delta, 12)
        previous = res
    return None, None
