"""The `rti-qih terminal` verb: terminal ingredients of the robot example (docs/design.md §1, §3) as a report.

Controller A: design_A with Q, R of (25); controller B: design_B with kappa = KAPPA_B.  Both levels
are computed (Step 4 / reference [6]); the terminal polytope comes from `rti_qih.polytope`.
"""
from __future__ import annotations

import numpy as np

from rti_qih.models import robot_arm_cart
from rti_qih.terminal import design_A, design_B

#: kappa of controller B (docs/design.md §1, the paper's reference [6] procedure).
KAPPA_B = 0.48


def terminal_report(controller: str, facets: int | None = None) -> dict:
    """The docs/design.md §3 report of the robot's terminal ingredients for controller "A" or "B".

    facets: number of rows of the inner polytope (None: the polytope module's default).
    Returns {"controller", "P" (4x4 list), "K" (2x4 list), "alpha", "kappa" (None for A),
    "polytope": {"facets", "volume_ratio"}, "binding_constraint", "alpha_seconds" [s]}.
    """
    if not isinstance(controller, str) or controller.upper() not in ("A", "B"):
        raise ValueError(f"controller: expected 'A' or 'B', got {controller!r}")
    controller = controller.upper()
    model = robot_arm_cart.model()
    if controller == "A":
        design = design_A(model, robot_arm_cart.Q, robot_arm_cart.R)
    else:
        design = design_B(model, robot_arm_cart.Q, robot_arm_cart.R, KAPPA_B)
    from rti_qih.polytope import inner_polytope  # lazily: only this verb needs it

    poly = inner_polytope(design.P, design.alpha, facets=facets)
    return {
        "controller": controller,
        "P": np.asarray(design.P).tolist(),
        "K": np.asarray(design.K).tolist(),
        "alpha": float(design.alpha),
        "kappa": None if design.kappa is None else float(design.kappa),
        "polytope": {"facets": int(poly.facets), "volume_ratio": float(poly.volume_ratio)},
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
        f"  terminal polytope: {d['polytope']['facets']} facets, "
        f"volume ratio {d['polytope']['volume_ratio']:.3f} of the ellipsoid",
    ])
