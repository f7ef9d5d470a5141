"""The `rti-qih terminal` verb: terminal ingredients of a problem file, or of the robot example
(docs/design.md §1, §3), as a report.

The robot: controller A is design_A with Q, R of (25), controller B design_B with kappa = KAPPA_B.
Both levels are computed (Step 4 / reference [6]); the terminal polytope is the fine one of
`rti_qih.fine_polytope`, with the facets carried per QP and the level the problem's RTI options ask for.
"""
from __future__ import annotations

import numpy as np

from rti_qih.models import robot_arm_cart
from rti_qih.terminal import design_A, design_B

#: kappa of controller B (docs/design.md §1, the paper's reference [6] procedure).
KAPPA_B = 0.48


def terminal_report(controller: str, facets: int | None = None) -> dict:
    """The docs/design.md §3 report of the robot's terminal ingredients for controller "A" or "B"
    (:func:`design_report`)."""
    if not isinstance(controller, str) or controller.upper() not in ("A", "B"):
        raise ValueError(f"controller: expected 'A' or 'B', got {controller!r}")
    controller = controller.upper()
    model = robot_arm_cart.model()
    if controller == "A":
        design = design_A(model, robot_arm_cart.Q, robot_arm_cart.R)
    else:
        design = design_B(model, robot_arm_cart.Q, robot_arm_cart.R, KAPPA_B)
    return design_report(controller, design, facets)


def problem_report(problem, facets: int | None = None) -> dict:
    """:func:`design_report` of a :class:`rti_qih.problem.Problem`: its terminal design, the facets
    carried per QP (``facets``, else the problem's ``carried`` option) and its ``polytope_level``."""
    options = problem.options
    return design_report(problem.controller, problem.ocp.terminal,
                         options.carried if facets is None else facets, options.polytope_level)


def design_report(controller: str, design, facets: int | None = None, level: float | None = None) -> dict:
    """The report of a terminal design of controller "A" or "B".

    facets: the fine polytope's facets carried per QP (None: the default for the dimension); level: the
    fraction of alpha it reaches in every direction (None: the default).  The polytope is the controller's
    default terminal set (rti_qih.fine_polytope.default_terminal_set): above nx = 8 the grid-free set
    (cells 0, facets 0: one row in the node's own direction).
    Returns {"controller", "P" (nx x nx list), "K" (nu x nx list), "alpha", "kappa" (None for A),
    "polytope": {"facets" (of P_fine, 2 n G^(n-1)), "volume_ratio" (its certified lower bound c^n:
    P_fine contains the ball of radius c in whitened coordinates), "level" (c^2: the fraction of alpha
    reached in every direction), "carried" (facets per QP), "cells" (G)}, "binding_constraint",
    "alpha_seconds" [s]}.
    """
    from rti_qih.fine_polytope import default_terminal_set

    poly, _ = default_terminal_set(design.P, design.alpha, level=level, carried=facets)  # the controller's default
    return {
        "controller": controller,
        "P": np.asarray(design.P).tolist(),
        "K": np.asarray(design.K).tolist(),
        "alpha": float(design.alpha),
        "kappa": None if design.kappa is None else float(design.kappa),
        "polytope": {"facets": int(poly.facets), "volume_ratio": float(poly.offset ** poly.n),
                     "level": float(poly.level), "carried": int(poly.carried), "cells": int(poly.cells)},
        "binding_constraint": design.binding_constraint,
        "alpha_seconds": float(design.alpha_seconds),
    }


def format_terminal_report(d: dict) -> str:
    """Human summary of a `terminal_report` dict (several lines, no trailing newline)."""
    def rows(M, indent="    "):
        return "\n".join(indent + "  ".join(f"{v:10.4f}" for v in row) for row in M)

    kappa = "" if d["kappa"] is None else f", kappa = {d['kappa']:g}"
    return "\n".join([
        f"controller {d['controller']}{kappa}",
        f"  alpha = {d['alpha']:.6f}  (binding: {d['binding_constraint']}; computed in {d['alpha_seconds']:.2f} s)",
        "  P =", rows(d["P"]),
        "  K =", rows(d["K"]),
        f"  terminal polytope: {d['polytope']['facets']} facets ({d['polytope']['cells']} cells per face axis), "
        f"{d['polytope']['carried']} carried per QP; reaches {d['polytope']['level']:.6f} alpha in every direction, "
        f"volume ratio >= {d['polytope']['volume_ratio']:.6f} of the ellipsoid",
    ])
