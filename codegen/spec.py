"""Symbolic model specification: what a user writes once, in SymPy.

A :class:`ModelSpec` holds the ODE right-hand side ``xdot = f(x, u; p)`` in deviation
coordinates (the equilibrium is ``x = 0, u = 0``, assumption A1 of the paper), named
parameters with defaults, default input bounds, optional path constraints ``h(x)`` with
bounds, and optionally the feedback-linearising map of Section 4 (18):
``z = Phi(x)``, ``v = v(x, u)`` and its inverse ``u = u(x, v)``.

``codegen.generate`` turns a spec into a module of Numba kernels.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import sympy as sp


@dataclass(frozen=True)
class FeedbackLinearisation:
    """Feedback-linearising coordinates and feedback, equation (18) of the paper.

    z:       Phi(x), length nx (the transformed state; ``x`` itself when Phi is the identity).
    v:       the new input symbols, length nu.
    v_of_u:  v as a function of (x, u): the inverse of the linearising feedback.
    u_of_v:  u as a function of (x, v): the linearising feedback itself.

    In z-coordinates the system must read ``zdot = A z + B v`` with constant A, B; the
    generator checks this symbolically and rejects the spec otherwise.
    """

    z: list
    v: list
    v_of_u: list
    u_of_v: list


@dataclass(frozen=True)
class ModelSpec:
    """A control-affine or general nonlinear ODE model, written symbolically.

    name:            module name of the generated kernels (a Python identifier).
    description:     one line, copied into the generated module's docstring.
    states, inputs:  SymPy symbols, in order.
    params:          {symbol: default value}, in the order of the parameter vector p.
    positive_params: names of parameters that must be > 0 (masses, inertias, ...).
    rhs:             f(x, u; p), one expression per state.
    input_bounds:    (u_min, u_max), default box constraints U (finite).
    path:            path-constraint functions h(x; p) (may be empty).
    path_bounds:     (h_min, h_max) for each path function.
    units:           optional {symbol name: unit string} for docs.
    feedback_linearisation: optional, see :class:`FeedbackLinearisation`.
    """

    name: str
    description: str
    states: list
    inputs: list
    params: dict
    rhs: list
    input_bounds: tuple
    positive_params: tuple = ()
    path: list = field(default_factory=list)
    path_bounds: tuple = ((), ())
    units: dict = field(default_factory=dict)
    feedback_linearisation: FeedbackLinearisation | None = None

    def validate(self) -> None:
        """Raise ValueError when the spec is inconsistent (sizes, symbols, equilibrium)."""
        if not self.name.isidentifier():
            raise ValueError(f"name: expected a Python identifier, got {self.name!r}")
        nx, nu = len(self.states), len(self.inputs)
        if len(self.rhs) != nx:
            raise ValueError(f"rhs: expected {nx} expressions (one per state), got {len(self.rhs)}")
        for label, bounds, n in (("input_bounds", self.input_bounds, nu),
                                 ("path_bounds", self.path_bounds, len(self.path))):
            lo, hi = bounds
            if len(lo) != n or len(hi) != n:
                raise ValueError(f"{label}: expected two sequences of length {n}")
            if any(float(a) > float(b) for a, b in zip(lo, hi)):
                raise ValueError(f"{label}: lower bound above upper bound")
        known = set(self.states) | set(self.inputs) | set(self.params)
        for e in self.rhs + list(self.path):
            stray = sp.sympify(e).free_symbols - known
            if stray:
                raise ValueError(f"expression {e} uses undeclared symbols {sorted(map(str, stray))}")
        names = {str(s) for s in self.params}
        unknown = set(self.positive_params) - names
        if unknown:
            raise ValueError(f"positive_params: unknown parameter names {sorted(unknown)}")
        at_origin = {s: 0 for s in list(self.states) + list(self.inputs)}
        at_origin.update(self.params)
        f0 = [sp.N(sp.sympify(e).subs(at_origin)) for e in self.rhs]
        if any(abs(float(v)) > 1e-12 for v in f0):
            raise ValueError(f"rhs: f(0, 0) must be 0 (assumption A1), got {f0}")
