"""The paper's example assembled: robot model, controller A or B, configuration, terminal set.

``robot_problem("A", "realtime")`` gives the OCP of docs/design.md §1 (weights (25), kappa = 0.48 for B,
horizons 1 s for A and 2 s for B); ``terminal_set("A", "polytope")`` the RTI's default terminal set,
the fine polytope inside its terminal ellipsoid (rti_qih.fine_polytope); ``terminal_polytope("A")``
a fixed inner polytope of it (rti_qih.polytope, every row in every QP).
"""
from __future__ import annotations

import math
from functools import lru_cache

from rti_qih.fine_polytope import DEFAULT_CARRIED, FinePolytope, fine_polytope
from rti_qih.ocp import OCP, configuration, make_ocp
from rti_qih.polytope import Polytope, inner_polytope
from rti_qih.models import robot_arm_cart
from rti_qih.terminal import TerminalDesign, design_A, design_B
from rti_qih.validation import forwarded_options

KAPPA_B = 0.48
CONTROLLERS = ("A", "B")


def _check_controller(controller: str) -> str:
    if controller not in CONTROLLERS:
        raise ValueError(f"controller: expected one of {list(CONTROLLERS)}, got {controller!r}")
    return controller


@lru_cache(maxsize=None)
def terminal_design(controller: str) -> TerminalDesign:
    """Terminal ingredients of controller A (Section 4) or B (reference [6]) for the default robot."""
    model = robot_arm_cart.model()
    if _check_controller(controller) == "A":
        return design_A(model, robot_arm_cart.Q, robot_arm_cart.R)
    return design_B(model, robot_arm_cart.Q, robot_arm_cart.R, KAPPA_B)


@lru_cache(maxsize=None)
def terminal_polytope(controller: str, facets: int | None = None) -> Polytope:
    """A fixed inner polytope of the terminal ellipsoid {x'Px <= alpha} (rti_qih.polytope.inner_polytope)."""
    d = terminal_design(controller)
    return inner_polytope(d.P, d.alpha, facets=facets)


@lru_cache(maxsize=None)
def fine_terminal_polytope(controller: str, carried: int | None = None) -> FinePolytope:
    """The fine polytope inside the terminal ellipsoid (the RTI's default terminal set), ``carried``
    facets per QP (default DEFAULT_CARRIED)."""
    d = terminal_design(controller)
    return fine_polytope(d.P, d.alpha, carried=DEFAULT_CARRIED if carried is None else carried)


def terminal_set(controller: str, terminal: str = "polytope", facets: int | None = None):
    """The RTIController ``terminal`` argument for the robot: "polytope" (the fine polytope,
    ``facets`` carried per QP) or "ellipsoid" (the linearised row; facets must be None)."""
    if terminal == "ellipsoid":
        if facets is not None:
            raise ValueError("facets: only with terminal='polytope'")
        return "ellipsoid"
    if terminal != "polytope":
        raise ValueError(f"terminal: expected 'polytope' or 'ellipsoid', got {terminal!r}")
    return fine_terminal_polytope(controller, facets)


def robot_problem(controller: str = "A", config: str = "realtime", *, horizon: float | None = None,
                  **ocp_options) -> OCP:
    """The OCP of the robot example; horizon [s] defaults to the paper's (1 s for A, 2 s for B);
    ocp_options go to :func:`rti_qih.ocp.make_ocp`."""
    forwarded_options(ocp_options, make_ocp, "robot_problem")
    cfg = configuration(config)
    design = terminal_design(_check_controller(controller))
    try:
        T = cfg["horizon"][controller] if horizon is None else float(horizon)
    except (TypeError, ValueError):
        raise TypeError(f"horizon: expected a number of seconds, got {horizon!r}") from None
    N = int(round(T / cfg["delta"])) if math.isfinite(T) else 0
    if N < 1 or abs(N * cfg["delta"] - T) > 1e-9:
        raise ValueError(f"horizon: expected a positive multiple of delta={cfg['delta']} s, got {horizon}")
    return make_ocp(robot_arm_cart.model(), design, cfg["delta"], cfg["h"], N, **ocp_options)
