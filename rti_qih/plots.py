"""Time profiles of robot closed loops: φ [deg], r [m], T1 [Nm], T2 [N] against t [s], with the constraints.

Matplotlib without pyplot (``matplotlib.figure.Figure`` renders with the Agg canvas): no display
is needed and the global backend of the caller is untouched.  ``runs`` is a list of
``(label, ClosedLoopResult, linestyle)``: the paper's Fig. 1 draws controller A solid ("-") and
B dash-dot ("-."); the demo draws one colour per initial state.  States come from the plant's
fine grid (``t_fine``, ``x_fine``), inputs as the held (piecewise-constant) values.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
from matplotlib.figure import Figure

from rti_qih.closed_loop import ClosedLoopResult
from rti_qih.models import robot_arm_cart

#: Panel order and labels.
PANELS = ("phi [deg]", "r [m]", "T1 [Nm]", "T2 [N]")
#: Constraint lines per panel (24): 0 <= phi <= 270 deg, |T1| <= 20, |T2| <= 10; r is unconstrained.
CONSTRAINTS = ((robot_arm_cart.PHI_MIN_DEG, robot_arm_cart.PHI_MAX_DEG), (), (-20.0, 20.0), (-10.0, 10.0))
#: At most this many plotted points per state curve (the fine plant grid is decimated).
MAX_POINTS = 4000

Run = tuple[str, ClosedLoopResult, str]


def _check_runs(runs) -> list[Run]:
    runs = list(runs)
    if not runs:
        raise ValueError("runs: expected at least one (label, ClosedLoopResult, linestyle)")
    for i, run in enumerate(runs):
        if not (isinstance(run, tuple) and len(run) == 3 and isinstance(run[0], str)
                and isinstance(run[1], ClosedLoopResult) and isinstance(run[2], str)):
            raise TypeError(f"runs[{i}]: expected (label: str, ClosedLoopResult, linestyle: str), got {run!r}")
    return runs


def draw_profiles(axes: Sequence, runs: Sequence[Run], colors: Sequence | None = None,
                  r_s: float = 0.635) -> None:
    """Draw the four profiles of every run on ``axes`` (4 Axes, in :data:`PANELS` order).

    colors: one per run (default: Matplotlib's colour cycle, run i in colour Ci).  r_s [m] is the
    steady-state radius of the deviation coordinates.
    """
    runs = _check_runs(runs)
    if len(axes) != 4:
        raise ValueError(f"axes: expected 4 Axes (phi, r, T1, T2), got {len(axes)}")
    if colors is not None and len(colors) != len(runs):
        raise ValueError(f"colors: expected one colour per run ({len(runs)}), got {len(colors)}")
    for i, (label, res, style) in enumerate(runs):
        color = f"C{i % 10}" if colors is None else colors[i]
        stride = max(1, -(-res.t_fine.size // MAX_POINTS))
        idx = np.unique(np.r_[np.arange(0, res.t_fine.size, stride), res.t_fine.size - 1])
        phys = robot_arm_cart.to_physical(res.x_fine[idx], r_s)
        t = res.t_fine[idx]
        axes[0].plot(t, phys[:, 0], linestyle=style, color=color, label=label)
        axes[1].plot(t, phys[:, 2], linestyle=style, color=color, label=label)
        u_held = np.vstack([res.u, res.u[-1:]])
        for j in range(2):
            axes[2 + j].step(res.t, u_held[:, j], where="post", linestyle=style, color=color, label=label)


def draw_constraints(axes: Sequence) -> None:
    """Dotted grey lines at the bounds of (24) on the four panels, and the panels' labels."""
    for ax, name, bounds in zip(axes, PANELS, CONSTRAINTS):
        for b in bounds:
            ax.axhline(b, color="0.4", linestyle=":", linewidth=1.0)
        ax.set_ylabel(name)
        ax.grid(True, alpha=0.3)
    for ax in axes[2:]:
        ax.set_xlabel("t [s]")


def profile_figure(runs: Sequence[Run], title: str | None = None, colors: Sequence | None = None) -> Figure:
    """A 2 x 2 figure (φ, r / T1, T2) of the runs with the constraint lines and one legend."""
    fig = Figure(figsize=(11, 7), layout="constrained")
    axes = fig.subplots(2, 2, sharex=True).ravel()
    draw_profiles(axes, runs, colors)
    draw_constraints(axes)
    axes[1].legend(fontsize="small", loc="best")
    if title:
        fig.suptitle(title)
    return fig


def save_profiles(runs: Sequence[Run], path, title: str | None = None, colors: Sequence | None = None,
                  dpi: int = 110) -> Path:
    """Write :func:`profile_figure` of the runs to ``path`` (format from the suffix, e.g. .png)."""
    path = Path(path)
    profile_figure(runs, title, colors).savefig(path, dpi=dpi)
    return path
