"""The discretised Problem 1 (5)-(7): model, terminal design, grid, bounds and soft-constraint weights.

Piecewise-constant inputs on the sampling grid delta, horizon T_p = N delta, RK4 of step h
(h divides delta: M = delta / h steps per interval), the stage-cost integral by the same RK4,
input bounds (6b) on every interval, the path constraints (6c) at every integration grid point
(or only at the shooting nodes), and the terminal constraint (6d).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rti_qih.model import Model
from rti_qih.terminal import TerminalDesign
from rti_qih.validation import as_finite_array, positive_float, positive_int, substeps

#: The paper's two configurations (docs/design.md §1): sampling time delta [s], RK4 step h [s], and the
#: horizon T_p [s] per controller.
CONFIGURATIONS = {
    "paper": {"delta": 0.1, "h": 0.005, "horizon": {"A": 1.0, "B": 2.0}},
    "realtime": {"delta": 0.2, "h": 0.02, "horizon": {"A": 1.0, "B": 2.0}},
}


#: The most RK4 steps over the horizon (N M): the linearisation stores sensitivities at each.
MAX_GRID_POINTS = 100_000


@dataclass(frozen=True)
class OCP:
    """A validated, discretised instance of Problem 1.  Build with :func:`make_ocp`.

    delta [s], h [s], N intervals, M = delta / h RK4 steps per interval.
    u_min, u_max (nu,): input bounds U.  h_min, h_max (nh,): path-constraint bounds (X).
    path_on_grid: the path constraints at every integration grid point (True) or only at the
    shooting nodes 1..N (False).
    slack_l1, slack_l2: exact (L1) and quadratic penalty weights of the soft path rows [cost per unit
    of h], terminal_slack_l1, terminal_slack_l2 those of the terminal rows [cost per unit distance
    along the terminal row's unit normal].  The L1 weights must exceed the constraints' multipliers
    for the penalty to be exact (measured on the Table 1 problems: path <= 46, terminal <= 494;
    the defaults 1e4 leave a factor 20).
    recovery_slack_l1: the L1 weight (capped at the exact ones) of every soft row while the RTI recovers from an infeasible
    situation (a measured state beyond a path bound by more than recovery_threshold [units of h],
    or a QP that OSQP could not solve).  An active slack's multiplier equals its weight, and ADMM
    needs thousands of iterations to build up one of 1e4, far fewer one of 30 (docs/design.md §11;
    the measurements behind the choice of 30 are in docs/reliability.md, finding 1).
    """

    model: Model
    terminal: TerminalDesign
    delta: float
    h: float
    N: int
    M: int
    u_min: np.ndarray
    u_max: np.ndarray
    h_min: np.ndarray
    h_max: np.ndarray
    path_on_grid: bool = True
    slack_l1: float = 1e4
    slack_l2: float = 1e2
    terminal_slack_l1: float = 1e4
    terminal_slack_l2: float = 1e2
    recovery_slack_l1: float = 30.0
    recovery_threshold: float = 1e-3

    @property
    def horizon(self) -> float:
        """T_p = N delta [s]."""
        return self.N * self.delta

    @property
    def W(self) -> np.ndarray:
        """Stage weight blkdiag(Q, R) (nw, nw)."""
        return self.terminal.W


def make_ocp(model: Model, terminal: TerminalDesign, delta: float, h: float, N: int, *, u_min=None, u_max=None,
             h_min=None, h_max=None, path_on_grid: bool = True, slack_l1: float = 1e4,
             slack_l2: float = 1e2, terminal_slack_l1: float = 1e4, terminal_slack_l2: float = 1e2,
             recovery_slack_l1: float = 30.0, recovery_threshold: float = 1e-3) -> OCP:
    """Validate and build an :class:`OCP`; bounds default to the model's."""
    if not isinstance(model, Model):
        raise TypeError(f"model: expected a rti_qih.Model, got {type(model).__name__}")
    if not isinstance(terminal, TerminalDesign):
        raise TypeError(f"terminal: expected a TerminalDesign, got {type(terminal).__name__}")
    if terminal.P.shape != (model.nx, model.nx) or terminal.K.shape != (model.nu, model.nx):
        raise ValueError(f"terminal: P/K shapes {terminal.P.shape}/{terminal.K.shape} do not fit the model "
                         f"(nx={model.nx}, nu={model.nu})")
    model.kind(terminal.kind)
    if not isinstance(path_on_grid, (bool, np.bool_)):
        raise TypeError(f"path_on_grid: expected True or False, got {path_on_grid!r}")
    M = substeps(delta, h)
    N = positive_int(N, "N")
    if N * M > MAX_GRID_POINTS:
        raise ValueError(f"N, h: at most {MAX_GRID_POINTS} RK4 steps over the horizon (N delta / h), got N = {N} "
                         f"intervals of M = {M} steps")
    bounds = {}
    for name, value, default, n in (("u_min", u_min, model.u_min, model.nu), ("u_max", u_max, model.u_max, model.nu),
                                    ("h_min", h_min, model.h_min, model.nh), ("h_max", h_max, model.h_max, model.nh)):
        bounds[name] = as_finite_array(default if value is None else value, name, (n,)).copy()
    for lo, hi in (("u_min", "u_max"), ("h_min", "h_max")):
        bad = np.flatnonzero(bounds[lo] > bounds[hi])
        if bad.size:
            raise ValueError(f"{lo}, {hi}: expected {lo} <= {hi}, violated at index {bad.tolist()}")
    if np.any(bounds["u_min"] > 0) or np.any(bounds["u_max"] < 0):
        raise ValueError("u_min, u_max: the equilibrium input 0 must lie in U (assumption A2)")
    if np.any(bounds["h_min"] > 0) or np.any(bounds["h_max"] < 0):
        raise ValueError("h_min, h_max: the equilibrium state 0 must satisfy the path constraints (A2)")
    for arr in bounds.values():
        arr.setflags(write=False)
    weights = {name: positive_float(value, name) for name, value in (
        ("slack_l1", slack_l1), ("slack_l2", slack_l2), ("terminal_slack_l1", terminal_slack_l1),
        ("terminal_slack_l2", terminal_slack_l2), ("recovery_slack_l1", recovery_slack_l1),
        ("recovery_threshold", recovery_threshold))}
    return OCP(model, terminal, float(delta), float(h), N, M, path_on_grid=bool(path_on_grid), **weights, **bounds)


def configuration(name: str) -> dict:
    """The named configuration of docs/design.md §1 ('paper' or 'realtime')."""
    if name not in CONFIGURATIONS:
        raise ValueError(f"config: expected one of {sorted(CONFIGURATIONS)}, got {name!r}")
    return CONFIGURATIONS[name]
