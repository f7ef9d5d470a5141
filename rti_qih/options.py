"""Every option of the RTI controller, with its default, in one frozen object.

``RTIController(ocp, RTIOptions(presolve=True))`` or, equivalently, ``RTIController(ocp, presolve=True)``
(keyword overrides of the defaults).  The C export, the CLI and problem files (``[rti]`` table) read the
same fields by the same names.  The problem's own data (model, weights, bounds, delta, h, horizon and the
soft rows' penalty weights) are the OCP's (rti_qih.ocp.make_ocp); the fine polytope's geometric
construction constants live beside it in rti_qih.fine_polytope.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Mapping

import numpy as np

from rti_qih.osqp_native import BACKENDS

#: OSQP settings of the start-up SQP (cold, far from the solution; not time-critical), before
#: ``RTIOptions.startup_osqp_settings``.
STARTUP_SETTINGS = MappingProxyType({"max_iter": 20000, "eps_abs": 1e-3, "eps_rel": 1e-3, "polishing": True,
                                     "polish_refine_iter": 10})


def _frozen_mapping(value, name: str) -> Mapping[str, Any]:
    if value is None:
        return MappingProxyType({})
    if not isinstance(value, Mapping) or not all(isinstance(k, str) for k in value):
        raise TypeError(f"{name}: expected a mapping of OSQP setting names to values, got {value!r}")
    return MappingProxyType(dict(value))


def _count(value, name: str, low: int, optional: bool = False):
    """An int >= low (None allowed when optional), else ValueError naming ``name``."""
    if optional and value is None:
        return None
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"{name}: expected {'None or ' if optional else ''}an integer >= {low}, got {value!r}")
    return int(value)


def _number(value, name: str, high: float = math.inf, optional: bool = False):
    """A float in (0, high) (None allowed when optional), else ValueError naming ``name``."""
    if optional and value is None:
        return None
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)) \
            or not 0.0 < float(value) < high:
        raise ValueError(f"{name}: expected {'None or ' if optional else ''}a number in (0, {high:g}), got {value!r}")
    return float(value)


def _flag(value, name: str, optional: bool = False):
    if optional and value is None:
        return None
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name}: expected {'None, ' if optional else ''}True or False, got {value!r}")
    return bool(value)


@dataclass(frozen=True)
class RTIOptions:
    """Options of :class:`rti_qih.rti.RTIController` (docs/design.md explains each mechanism).

    Validated on construction: a wrong type or range raises naming the field.  Fields that depend on the
    problem (``carried`` against nx, ``converged_steps`` against the resolved ``rehearsal_steps``) are
    checked again when the controller is built.
    """

    #: Terminal set of the QP (6d): "polytope" (the fine polytope inside the ellipsoid, chosen per
    #: linearisation), "ellipsoid" or None (one linearised row of E(x_N) <= alpha), or a prebuilt
    #: rti_qih.fine_polytope.FinePolytope or rti_qih.polytope.Polytope (H x <= h, every row in every QP).
    terminal: Any = "polytope"
    #: Facets of the default fine polytope carried per QP; None: the fine polytope's own default for the
    #: model's dimension.  Only with terminal="polytope".
    carried: int | None = None
    #: The level the default fine polytope reaches in every direction, as a fraction of alpha (0 < . < 1);
    #: None: the fine polytope's own default.  Only with terminal="polytope".
    polytope_level: float | None = None
    #: "critical" (one path row per interval, at its worst grid point) or "all" (a row per grid point).
    path_rows: str = "critical"
    #: Solve the prepared QP at the predicted state in prepare(), so the feedback needs about no ADMM
    #: iteration (its verified tangential predictor); False leaves every iteration to the feedback.
    presolve: bool = False
    #: OSQP settings over rti_qih.osqp_solver.REALTIME_SETTINGS for the real-time solves.
    osqp_settings: Mapping[str, Any] = field(default_factory=dict)
    #: The compiled path's OSQP: "native" (OSQP's sources built on this machine and cached, falling back
    #: to "wheel" with a one-line warning) or "wheel" (the osqp wheel's extension); None reads the
    #: environment variable RTI_QIH_OSQP_BACKEND, default "native".
    osqp_backend: str | None = None
    #: None: each phase one compiled call over OSQP's C API when OSQP's ABI check passes, else (one-line
    #: warning) over OSQP's Python API; True requires the compiled path; False forces OSQP's Python API.
    compiled: bool | None = None
    #: Steps kept in RTIController.records (a ring buffer, preallocated).
    record_capacity: int = 20000
    #: Real-time steps after each start-up warm-started from the start-up rehearsal; None: the horizon's N.
    rehearsal_steps: int | None = None
    #: The first of the rehearsed steps linearised at the rehearsal's converged plan; None: min(2, rehearsal_steps).
    converged_steps: int | None = None
    #: Start-up SQP (reset): the most Gauss-Newton iterations (0: keep the terminal-law guess).
    startup_max_iterations: int = 300
    #: Start-up SQP: converged once the largest input step is below this [input units].
    startup_tol: float = 1e-8
    #: OSQP settings of the start-up solves over STARTUP_SETTINGS (tight, polished, high iteration cap).
    startup_osqp_settings: Mapping[str, Any] = field(default_factory=dict)
    #: Fixed rho values a start-up QP is retried with when OSQP (adaptive rho) does not solve it: adaptive
    #: rho can run away on a QP near the solution, where a fixed rho converges.
    startup_retry_rho: tuple[float, ...] = (1.0, 10.0)
    #: With the fine polytope, the start-up SQP has converged once its input step is below this with the
    #: active facets carried startup_fine_settled times in a row: a vertex of P_fine is the meeting point
    #: of n nearly parallel facets, which ADMM solves only to about 1e-6, so the step stalls above startup_tol.
    startup_fine_tol: float = 1e-5
    startup_fine_settled: int = 3
    #: In the start-up SQP the curvature (1 + mu) HE of the fine polytope's rows shrinks by this factor per
    #: linearisation that still carries the last QP's active facets, so the SQP converges onto a vertex
    #: of P_fine (the real-time steps keep the full curvature: strongly convex along the boundary).
    startup_flat_decay: float = 0.1

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        terminal = self.terminal
        if isinstance(terminal, str) and terminal not in ("polytope", "ellipsoid"):
            raise ValueError(f"terminal: expected 'polytope', 'ellipsoid', None, a FinePolytope or a Polytope, "
                             f"got {terminal!r}")
        if (self.carried is not None or self.polytope_level is not None) and terminal != "polytope":
            raise ValueError("carried, polytope_level: only with terminal='polytope' (a prebuilt polytope carries "
                             "its own)")
        if self.path_rows not in ("critical", "all"):
            raise ValueError(f"path_rows: expected 'critical' or 'all', got {self.path_rows!r}")
        if self.osqp_backend is not None and self.osqp_backend not in BACKENDS:
            raise ValueError(f"osqp_backend: expected None or one of {BACKENDS}, got {self.osqp_backend!r}")
        checked = {
            "carried": _count(self.carried, "carried", 1, optional=True),
            "polytope_level": _number(self.polytope_level, "polytope_level", 1.0, optional=True),
            "presolve": _flag(self.presolve, "presolve"),
            "compiled": _flag(self.compiled, "compiled", optional=True),
            "osqp_settings": _frozen_mapping(self.osqp_settings, "osqp_settings"),
            "startup_osqp_settings": _frozen_mapping(self.startup_osqp_settings, "startup_osqp_settings"),
            "record_capacity": _count(self.record_capacity, "record_capacity", 1),
            "rehearsal_steps": _count(self.rehearsal_steps, "rehearsal_steps", 0, optional=True),
            "converged_steps": _count(self.converged_steps, "converged_steps", 0, optional=True),
            "startup_max_iterations": _count(self.startup_max_iterations, "startup_max_iterations", 0),
            "startup_tol": _number(self.startup_tol, "startup_tol"),
            "startup_fine_tol": _number(self.startup_fine_tol, "startup_fine_tol"),
            "startup_fine_settled": _count(self.startup_fine_settled, "startup_fine_settled", 1),
            "startup_flat_decay": _number(self.startup_flat_decay, "startup_flat_decay", 1.0),
        }
        try:
            checked["startup_retry_rho"] = tuple(_number(r, "startup_retry_rho") for r in self.startup_retry_rho)
        except TypeError:
            raise TypeError(f"startup_retry_rho: expected a sequence of positive numbers, "
                            f"got {self.startup_retry_rho!r}") from None
        for name, value in checked.items():
            set_(self, name, value)
        if self.rehearsal_steps is not None and self.converged_steps is not None \
                and self.converged_steps > self.rehearsal_steps:
            raise ValueError(f"converged_steps: expected at most rehearsal_steps = {self.rehearsal_steps}, "
                             f"got {self.converged_steps}")

    def replace(self, **changes) -> "RTIOptions":
        """A copy with the named fields changed; TypeError naming an unknown field."""
        names = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(changes) - names)
        if unknown:
            raise TypeError(f"{unknown[0]}: not an RTIOptions field (fields: {', '.join(sorted(names))})")
        return dataclasses.replace(self, **changes)

    def startup_settings(self) -> dict:
        """The start-up SQP's OSQP settings: STARTUP_SETTINGS with ``startup_osqp_settings`` over them."""
        return {**STARTUP_SETTINGS, **self.startup_osqp_settings}


def options_from(options: "RTIOptions | None", overrides: dict) -> RTIOptions:
    """``options`` (default RTIOptions()) with keyword ``overrides``; TypeError for anything else."""
    if options is None:
        options = RTIOptions()
    elif not isinstance(options, RTIOptions):
        raise TypeError(f"options: expected an rti_qih.RTIOptions (the terminal set is the keyword terminal=...), "
                        f"got {type(options).__name__}")
    return options.replace(**overrides) if overrides else options
