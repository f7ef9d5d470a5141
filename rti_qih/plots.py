"""Time profiles of closed loops against t [s]: the robot's φ [deg], r [m], T1 [Nm], T2 [N] with the
constraints (:func:`profile_figure`), or every state and input of a problem file's model, labelled with
its names and units and drawn in its shown coordinates (:func:`problem_profile_figure`); and
minimal-horizon maps (:func:`region_figure`).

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


def problem_profile_figure(runs: Sequence[Run], problem, title: str | None = None) -> Figure:
    """Every state (in the problem's shown coordinates, rti_qih.problem.Display) and every input (held,
    with the bounds of U as dotted lines) of the runs against t, one panel each, two columns,
    labelled with the problem's state and input names and units."""
    runs = _check_runs(runs)
    display, ocp = problem.display, problem.ocp
    nx, nu = ocp.model.nx, ocp.model.nu
    panels = nx + nu
    rows = -(-panels // 2)
    fig = Figure(figsize=(11, max(3.0, 2.2 * rows)), layout="constrained")
    axes = np.atleast_1d(fig.subplots(rows, 2, sharex=True)).ravel()
    for i, (label, res, style) in enumerate(runs):
        color = f"C{i % 10}"
        stride = max(1, -(-res.t_fine.size // MAX_POINTS))
        idx = np.unique(np.r_[np.arange(0, res.t_fine.size, stride), res.t_fine.size - 1])
        shown = display.states(res.x_fine[idx])
        for j in range(nx):
            axes[j].plot(res.t_fine[idx], shown[:, j], linestyle=style, color=color, label=label)
        u_held = np.vstack([res.u, res.u[-1:]])
        for j in range(nu):
            axes[nx + j].step(res.t, u_held[:, j], where="post", linestyle=style, color=color, label=label)
    for j, name in enumerate(display.state_labels() + display.input_labels()):
        axes[j].set_ylabel(name)
        axes[j].grid(True, alpha=0.3)
    for j in range(nu):
        for b in (ocp.u_min[j], ocp.u_max[j]):
            axes[nx + j].axhline(b, color="0.4", linestyle=":", linewidth=1.0)
    for ax in axes[panels:]:
        ax.set_visible(False)
    for ax in axes[max(0, panels - 2):panels]:
        ax.set_xlabel("t [s]")
    axes[0].legend(fontsize="small", loc="best")
    if title:
        fig.suptitle(title)
    return fig


def save_problem_profiles(runs: Sequence[Run], problem, path, title: str | None = None, dpi: int = 110) -> Path:
    """Write :func:`problem_profile_figure` of the runs to ``path`` (format from the suffix)."""
    path = Path(path)
    problem_profile_figure(runs, problem, title).savefig(path, dpi=dpi)
    return path


# -- minimal-horizon maps (rti_qih.region) -------------------------------------------------
def _cell_edges(centres: np.ndarray) -> np.ndarray:
    """Cell edges (n+1,) around grid centres (n,): midpoints, the outer cells as wide as their neighbour."""
    c = np.asarray(centres, dtype=float)
    if c.size == 1:
        return np.array([c[0] - 0.5, c[0] + 0.5])
    mid = 0.5 * (c[1:] + c[:-1])
    return np.concatenate([[2 * c[0] - mid[0]], mid, [2 * c[-1] - mid[-1]]])


def region_figure(maps: Sequence[dict], mark_horizon_s: float | None = 1.0) -> Figure:
    """Heatmaps of minimal-horizon maps side by side, one panel per map.

    maps: dicts as returned by :func:`rti_qih.region.robot_region` (keys controller, config,
    phi_deg, r, dphi, dr, min_horizon_s [i_phi][j_r], max_horizon_s, feasible_fraction (its keys
    are the candidate horizons)) or by :func:`rti_qih.region.problem_region` (axes [{state, values}]
    in place of phi_deg, r; its axes labelled with the state names, no robot marks); one shared, discrete colour scale (up to the longest horizon found) of the
    shortest feasible horizon [s], grey where no horizon up to max_horizon_s is feasible.  Marked:
    the state constraint 0 <= phi <= 270 deg (24b) (dotted lines), the Table 1 states (numbered;
    filled when their velocities are the map's, hollow otherwise) and, when mark_horizon_s is
    given, the boundary of the states feasible within that horizon (white line).
    """
    import matplotlib as mpl

    maps = list(maps)
    if not maps:
        raise ValueError("maps: expected at least one map")
    fig = Figure(figsize=(5.2 * len(maps) + 1.0, 4.4), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(maps), sharey=True))
    vmax = max(m["max_horizon_s"] for m in maps)
    found = [v for m in maps for row in m["min_horizon_s"] for v in row if v is not None]
    top = max(found, default=vmax)  # the colours span the horizons that occur
    horizons = sorted({float(T) for m in maps for T in m["feasible_fraction"] if float(T) <= top + 1e-9})
    step = horizons[0]
    edges = np.concatenate([[0.5 * step], 0.5 * (np.array(horizons[1:]) + np.array(horizons[:-1])),
                            [horizons[-1] + 0.5 * step]])
    cmap = mpl.colormaps["viridis"].resampled(len(horizons)).with_extremes(bad="0.75")
    norm = mpl.colors.BoundaryNorm(edges, len(horizons))
    mesh = None
    for ax, m in zip(axes, maps):
        robot = "phi_deg" in m
        if robot:
            phi, r = np.asarray(m["phi_deg"], float), np.asarray(m["r"], float)
        else:
            phi, r = (np.asarray(a["values"], float) for a in m["axes"])
        T = np.array([[np.nan if v is None else v for v in row] for row in m["min_horizon_s"]], dtype=float)
        mesh = ax.pcolormesh(_cell_edges(phi), _cell_edges(r), np.ma.masked_invalid(T.T), cmap=cmap, norm=norm)
        if mark_horizon_s is not None and phi.size > 1 and r.size > 1:
            inside = np.nan_to_num(T, nan=np.inf) <= mark_horizon_s + 1e-9
            if inside.any() and not inside.all():
                ax.contour(phi, r, inside.T.astype(float), levels=[0.5], colors="white", linewidths=1.2)
        ax.set_title(f"controller {m['controller']}, {m['config']} configuration")
        if not robot:
            for set_label, a in zip((ax.set_xlabel, ax.set_ylabel), m["axes"]):
                set_label(a["state"] if a["unit"] in ("", "1") else f"{a['state']} [{a['unit']}]")
            continue
        for b in (robot_arm_cart.PHI_MIN_DEG, robot_arm_cart.PHI_MAX_DEG):
            ax.axvline(b, color="k", linestyle=":", linewidth=1.2)
        for k, (p, dp, rr, dr) in enumerate(robot_arm_cart.TABLE1_STATES, start=1):
            at_rest = dp == m["dphi"] and dr == m["dr"]
            ax.plot(p, rr, "o", markersize=7, markeredgecolor="red", markeredgewidth=1.5,
                    markerfacecolor="red" if at_rest else "none", clip_on=False)
            ax.annotate(str(k), (p, rr), textcoords="offset points", xytext=(5, 4), color="red", fontsize=9)
        ax.set_xlabel("phi [deg]")
    if "phi_deg" in maps[0]:
        axes[0].set_ylabel("r [m]")
    ticks = horizons if len(horizons) <= 12 else horizons[1::2]
    cbar = fig.colorbar(mesh, ax=list(axes), shrink=0.9, ticks=ticks)
    cbar.set_label(f"shortest feasible T_p [s] (grey: none up to {vmax:g} s)")
    first = maps[0]
    if "phi_deg" in first:
        note = f"phi' = {first['dphi']:g} rad/s, r' = {first['dr']:g} m/s; dotted: 0 <= phi <= 270 deg\nred: Table 1 states"
    else:
        note = "other states: " + ", ".join(f"{v:g}" for v in first["x0"]) + " (the map's axes replace theirs)"
    if mark_horizon_s is not None:
        note += f"; white: boundary of T_p <= {mark_horizon_s:g} s"
    fig.suptitle(note, fontsize=9)
    return fig


def save_region_maps(maps: Sequence[dict], path, dpi: int = 100, **options) -> Path:
    """Write :func:`region_figure` of the maps to ``path`` (format from the suffix)."""
    path = Path(path)
    region_figure(maps, **options).savefig(path, dpi=dpi)
    return path
