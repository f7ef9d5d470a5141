"""The paper's Section 5 reproduced: Table 1 (CPU time of 10 s closed loops) and Fig. 1 (time profiles).

Table 1 (:func:`table1`, printed by :func:`format_table1`).  For each Table 1 initial state, the
controller time of a closed loop of ``duration`` seconds (default 10 s, the paper's) with controller
A and controller B in the paper configuration (delta = 0.1 s, h = 0.005 s, T_p = 1 s for A and 2 s
for B), once with the full NLP (:class:`rti_qih.nlp.NLPController`, optimality tolerance 1e-4 like
the paper) and once with the RTI (:class:`rti_qih.rti.RTIController`, ellipsoidal terminal row,
start-up SQP included); the B/A ratios; controller A in the realtime configuration (delta = 0.2 s,
h = 0.02 s; the paper: about 9 s); the minimal feasible horizons at t = 0 (paper configuration,
:func:`rti_qih.horizon.minimal_horizon`).  "CPU time" is what :func:`rti_qih.closed_loop.simulate`
reports: the wall time spent inside the controller's ``reset`` and ``step`` calls (single thread;
the plant integration is not counted), measured after a short untimed warm-up closed loop per
(controller, configuration, solver) so that Numba compilation and first-call costs are excluded.
The paper's numbers (2003 hardware, a different NLP code) are listed next to ours; the ratios are
the comparable quantity.

Fig. 1 (:func:`fig1`).  Time profiles of phi [deg], r [m], T1 [Nm], T2 [N] of the closed loop with
controller A (solid) and controller B (dash-dot), with the constraint lines (24): one figure for a
chosen Table 1 state and a 4-panel overview of all four states (one colour per state).
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from rti_qih.closed_loop import ClosedLoopResult, simulate
from rti_qih.horizon import minimal_horizon
from rti_qih.models import robot_arm_cart
from rti_qih.nlp import NLPController
from rti_qih.ocp import configuration
from rti_qih.robot_example import CONTROLLERS, robot_problem, terminal_design
from rti_qih.rti import RTIController

#: The paper's Table 1: elapsed CPU time [s] of a 10 s simulation, per Table 1 state.
PAPER_CPU_S = {"A": (426.93, 414.94, 428.89, 405.55), "B": (2593.94, 2514.97, 2728.63, 2523.06)}
#: The paper's real-time configuration of controller A (delta = 0.2 s, h = 0.02 s): "about 9 s".
PAPER_REALTIME_A_CPU_S = 9.0
#: The paper's horizons, "as short as possible such that [...] feasible at time t = 0" [s].
PAPER_MIN_HORIZON_S = {"A": 1.0, "B": 2.0}
#: NLP optimality tolerance of the Table 1 closed loops (the paper's).
TABLE1_NLP_TOL = 1e-4
#: Untimed warm-up closed loop before the timed ones [sampling periods].
WARMUP_SAMPLES = 3
SOLVERS = ("nlp", "rti")


def _controller(solver: str, ocp, nlp_tol: float):
    if solver == "nlp":
        return NLPController(ocp, tol=nlp_tol)
    if solver == "rti":
        return RTIController(ocp, terminal=None, record_capacity=20000)
    raise ValueError(f"solver: expected one of {list(SOLVERS)}, got {solver!r}")


def _state_indices(states) -> list[int]:
    n = len(robot_arm_cart.TABLE1_STATES)
    if states is None:
        return list(range(n))
    idx = [int(i) for i in states]
    bad = [i for i in idx if not 0 <= i < n]
    if bad or not idx:
        raise ValueError(f"states: expected Table 1 state indices in 0..{n - 1}, got {list(states)!r}")
    return idx


def closed_loop(controller: str, config: str, solver: str, x0, duration: float = 10.0, *,
                nlp_tol: float = TABLE1_NLP_TOL, warm_up: bool = True) -> ClosedLoopResult:
    """One closed loop of the robot example from x0 (4,) [deviation coordinates]: controller "A"/"B",
    config "paper"/"realtime", solver "nlp" (tolerance nlp_tol) or "rti" (ellipsoidal terminal row).
    warm_up: run an untimed closed loop of WARMUP_SAMPLES samples first with the same controller
    object (excludes Numba compilation and first-call costs from ``cpu_time_s``)."""
    ocp = robot_problem(controller, config)
    ctrl = _controller(solver, ocp, nlp_tol)
    x0 = np.asarray(x0, dtype=float)
    if warm_up:
        simulate(ctrl, ocp, x0, WARMUP_SAMPLES * ocp.delta)
    return simulate(ctrl, ocp, x0, duration)


def table1(states=None, *, duration: float = 10.0, nlp_tol: float = TABLE1_NLP_TOL,
           horizons: bool = True) -> dict:
    """Table 1 reproduced for the Table 1 states with indices ``states`` (default all four, 0-based).

    Returns a JSON-ready dict:
      ``rows``: one per state: ``index``, ``x0_physical`` (phi [deg], phi' [rad/s], r [m], r' [m/s]),
        ``x0`` (deviation coordinates), ``cpu_s`` {"A": {"nlp", "rti"}, "B": {...}} [s] (paper
        configuration), ``paper_cpu_s`` {"A", "B"}, ``ratio_B_over_A`` {"nlp", "rti", "paper"},
        ``realtime_A_cpu_s`` {"nlp", "rti"}, ``cost`` {"A": {"nlp", "rti"}, "B": {...},
        "realtime_A": {...}} (closed-loop stage-cost integral), ``max_state_violation`` (largest over
        all its closed loops), ``nlp_status_counts`` {"A", "B", "realtime_A"};
      ``totals``: the same CPU times summed over the rows, and their ratios;
      ``paper_realtime_A_cpu_s`` (9.0), ``duration_s``, ``nlp_tol``, ``cpu_time_note``;
      ``min_horizon_s`` {"A": [...], "B": [...]} (one value per row, None when infeasible up to 4 s;
        absent when ``horizons`` is False), ``paper_min_horizon_s`` {"A": 1.0, "B": 2.0};
      ``wall_time_s``: the time this call took.
    """
    t_start = time.perf_counter()
    idx = _state_indices(states)
    x0s = robot_arm_cart.table1_states()
    rows = []
    for i in idx:
        x0 = x0s[i]
        row = {"index": i, "x0_physical": list(robot_arm_cart.TABLE1_STATES[i]), "x0": x0.tolist(),
               "cpu_s": {}, "cost": {}, "nlp_status_counts": {}, "paper_cpu_s": {c: PAPER_CPU_S[c][i] for c in CONTROLLERS}}
        violation = 0.0
        for key, c, cfg in (("A", "A", "paper"), ("B", "B", "paper"), ("realtime_A", "A", "realtime")):
            cpu, cost = {}, {}
            for solver in SOLVERS:
                res = closed_loop(c, cfg, solver, x0, duration, nlp_tol=nlp_tol)
                cpu[solver], cost[solver] = res.cpu_time_s, res.cost
                violation = max(violation, res.max_state_violation, res.max_input_violation)
            row["cost"][key] = cost
            if key == "realtime_A":
                row["realtime_A_cpu_s"] = cpu
            else:
                row["cpu_s"][key] = cpu
        row["ratio_B_over_A"] = {s: row["cpu_s"]["B"][s] / row["cpu_s"]["A"][s] for s in SOLVERS}
        row["ratio_B_over_A"]["paper"] = PAPER_CPU_S["B"][i] / PAPER_CPU_S["A"][i]
        row["max_state_violation"] = violation
        rows.append(row)
    totals = {key: {s: sum(r["cpu_s"][key][s] for r in rows) for s in SOLVERS} for key in CONTROLLERS}
    totals["realtime_A"] = {s: sum(r["realtime_A_cpu_s"][s] for r in rows) for s in SOLVERS}
    totals["ratio_B_over_A"] = {s: totals["B"][s] / totals["A"][s] for s in SOLVERS}
    totals["ratio_B_over_A"]["paper"] = sum(PAPER_CPU_S["B"][i] for i in idx) / sum(PAPER_CPU_S["A"][i] for i in idx)
    out = {
        "duration_s": float(duration), "nlp_tol": float(nlp_tol), "rows": rows, "totals": totals,
        "paper_realtime_A_cpu_s": PAPER_REALTIME_A_CPU_S, "paper_min_horizon_s": dict(PAPER_MIN_HORIZON_S),
        "cpu_time_note": ("controller wall time (reset + step calls, single thread) of each closed loop after an "
                          f"untimed {WARMUP_SAMPLES}-sample warm-up; NLP tol {nlp_tol:g}; RTI with the ellipsoidal "
                          "terminal row, start-up SQP included"),
    }
    if horizons:
        out["min_horizon_s"] = min_horizons(idx)
    out["wall_time_s"] = time.perf_counter() - t_start
    return out


def min_horizons(states=None, config: str = "paper", max_horizon_s: float = 4.0) -> dict:
    """{"A": [T_p or None, ...], "B": [...]}: the shortest feasible horizon [s] at t = 0 per Table 1
    state (indices ``states``, default all), multiples of delta up to max_horizon_s."""
    cfg = configuration(config)
    model = robot_arm_cart.model()
    x0s = robot_arm_cart.table1_states()
    max_N = int(round(max_horizon_s / cfg["delta"]))
    return {c: [minimal_horizon(model, terminal_design(c), x0s[i], cfg["delta"], cfg["h"], max_N=max_N)[1]
                for i in _state_indices(states)] for c in CONTROLLERS}


def format_table1(d: dict) -> str:
    """Human-readable Table 1 of a :func:`table1` result."""
    def s(v):
        return f"{v:.3f}"

    head = (f"{'initial state (phi deg, phi, r, r)':<30}{'A nlp':>9}{'A rti':>9}{'A paper':>9}{'B nlp':>9}"
            f"{'B rti':>9}{'B paper':>9}{'B/A nlp':>9}{'B/A rti':>9}{'B/A pap':>9}{'rt-A nlp':>10}{'rt-A rti':>10}")
    lines = [f"Table 1: controller CPU time [s] of {d['duration_s']:g} s closed loops, paper configuration "
             f"(delta 0.1 s, h 0.005 s, T_p 1 s for A, 2 s for B); rt-A: controller A, realtime configuration "
             f"(delta 0.2 s, h 0.02 s; paper about {d['paper_realtime_A_cpu_s']:g} s)", "", head, "-" * len(head)]
    for r in d["rows"]:
        label = "(" + ", ".join(f"{v:g}" for v in r["x0_physical"]) + ")"
        c, q = r["cpu_s"], r["ratio_B_over_A"]
        lines.append(f"{label:<30}{s(c['A']['nlp']):>9}{s(c['A']['rti']):>9}{r['paper_cpu_s']['A']:>9.2f}"
                     f"{s(c['B']['nlp']):>9}{s(c['B']['rti']):>9}{r['paper_cpu_s']['B']:>9.2f}"
                     f"{q['nlp']:>9.2f}{q['rti']:>9.2f}{q['paper']:>9.2f}"
                     f"{s(r['realtime_A_cpu_s']['nlp']):>10}{s(r['realtime_A_cpu_s']['rti']):>10}")
    t = d["totals"]
    lines.append("-" * len(head))
    lines.append(f"{'total':<30}{s(t['A']['nlp']):>9}{s(t['A']['rti']):>9}{'':>9}{s(t['B']['nlp']):>9}"
                 f"{s(t['B']['rti']):>9}{'':>9}{t['ratio_B_over_A']['nlp']:>9.2f}{t['ratio_B_over_A']['rti']:>9.2f}"
                 f"{t['ratio_B_over_A']['paper']:>9.2f}{s(t['realtime_A']['nlp']):>10}{s(t['realtime_A']['rti']):>10}")
    lines += ["", "closed-loop cost (stage-cost integral along the plant):"]
    for r in d["rows"]:
        label = "(" + ", ".join(f"{v:g}" for v in r["x0_physical"]) + ")"
        cs = r["cost"]
        lines.append(f"  {label:<28} A nlp {cs['A']['nlp']:.4f} rti {cs['A']['rti']:.4f} | B nlp {cs['B']['nlp']:.4f} "
                     f"rti {cs['B']['rti']:.4f} | rt-A nlp {cs['realtime_A']['nlp']:.4f} rti {cs['realtime_A']['rti']:.4f}"
                     f" | max violation {r['max_state_violation']:.2g}")
    if "min_horizon_s" in d:
        mh = d["min_horizon_s"]
        fmt = lambda v: "none" if v is None else f"{v:g}"  # noqa: E731
        lines += ["", f"shortest feasible horizon T_p [s] at t = 0, paper configuration (paper: A "
                      f"{d['paper_min_horizon_s']['A']:g} s, B {d['paper_min_horizon_s']['B']:g} s):",
                  "  A: " + ", ".join(fmt(v) for v in mh["A"]), "  B: " + ", ".join(fmt(v) for v in mh["B"])]
    lines += ["", d["cpu_time_note"], f"wall time {d['wall_time_s']:.1f} s"]
    return "\n".join(lines)


# -- Fig. 1 ------------------------------------------------------------------------------------
_STYLE = {"A": "-", "B": "-."}
_COLOURS = ("tab:blue", "tab:red", "tab:green", "tab:purple")


def _profiles(res: ClosedLoopResult):
    """(t_fine, phi [deg], r [m], t (K+1,), T1 (K+1,), T2 (K+1,)) of a closed loop; inputs padded
    with their last value for a step plot."""
    phys = robot_arm_cart.to_physical(res.x_fine)
    u = np.vstack([res.u, res.u[-1:]])
    return res.t_fine, phys[:, 0], phys[:, 2], res.t, u[:, 0], u[:, 1]


def _constraint_lines(axes, ocp) -> None:
    ax_phi, ax_r, ax_t1, ax_t2 = axes
    for v in (robot_arm_cart.PHI_MIN_DEG, robot_arm_cart.PHI_MAX_DEG):
        ax_phi.axhline(v, color="k", lw=0.8, ls=":")
    ax_phi.axhline(robot_arm_cart.PHI_S_DEG, color="0.6", lw=0.6, ls="--")
    ax_r.axhline(0.635, color="0.6", lw=0.6, ls="--")
    for ax, j in ((ax_t1, 0), (ax_t2, 1)):
        ax.axhline(ocp.u_min[j], color="k", lw=0.8, ls=":")
        ax.axhline(ocp.u_max[j], color="k", lw=0.8, ls=":")
    for ax, label in zip(axes, (r"$\varphi$ [deg]", "r [m]", r"$T_1$ [Nm]", r"$T_2$ [N]")):
        ax.set_ylabel(label)
        ax.grid(True, lw=0.3)
    ax_t1.set_xlabel("t [s]")
    ax_t2.set_xlabel("t [s]")


def _draw(axes, res: ClosedLoopResult, controller: str, colour: str, label: str) -> None:
    tf, phi, r, t, T1, T2 = _profiles(res)
    ls = _STYLE[controller]
    axes[0].plot(tf, phi, ls, color=colour, lw=1.2, label=label)
    axes[1].plot(tf, r, ls, color=colour, lw=1.2)
    axes[2].step(t, T1, ls, where="post", color=colour, lw=1.0)
    axes[3].step(t, T2, ls, where="post", color=colour, lw=1.0)


def fig1(path, state_index: int = 0, *, solver: str = "nlp", config: str = "paper", duration: float = 10.0,
         nlp_tol: float = TABLE1_NLP_TOL) -> list[str]:
    """Write Fig. 1 as PNG: ``path`` for Table 1 state ``state_index`` (0-based) and
    ``<stem>_all<suffix>`` next to it, a 4-panel overview (phi, r, T1, T2) of all four states.

    Controller A solid, B dash-dot; dotted lines: the constraints (24) (0 <= phi <= 270 deg,
    |T1| <= 20 Nm, |T2| <= 10 N); dashed grey: the steady state.  solver: "nlp" (the exact NMPC of
    the paper, tolerance nlp_tol) or "rti".  Returns the two paths written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    idx = _state_indices([state_index])[0]
    path = Path(path)
    if not path.parent.is_dir():
        raise ValueError(f"path: directory {str(path.parent)!r} does not exist")
    overview = path.with_name(f"{path.stem}_all{path.suffix or '.png'}")
    x0s = robot_arm_cart.table1_states()
    runs = {(c, i): closed_loop(c, config, solver, x0s[i], duration, nlp_tol=nlp_tol, warm_up=False)
            for i in range(len(x0s)) for c in CONTROLLERS}
    ocp = robot_problem("A", config)
    written = []

    fig, axs = plt.subplots(2, 2, figsize=(10, 6.5), sharex=True)
    axes = axs.ravel()
    for c in CONTROLLERS:
        _draw(axes, runs[(c, idx)], c, "k", f"controller {c}")
    _constraint_lines(axes, ocp)
    axes[0].legend(loc="best", fontsize=8)
    state = ", ".join(f"{v:g}" for v in robot_arm_cart.TABLE1_STATES[idx])
    fig.suptitle(f"Fig. 1: controller A (solid), B (dash-dot); x0 = ({state}); {config} configuration, {solver}")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    written.append(str(path))

    fig, axs = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    axes = axs.ravel()
    for i in range(len(x0s)):
        state = "(" + ", ".join(f"{v:g}" for v in robot_arm_cart.TABLE1_STATES[i]) + ")"
        for c in CONTROLLERS:
            _draw(axes, runs[(c, i)], c, _COLOURS[i], f"{state} {c}")
    _constraint_lines(axes, ocp)
    axes[0].legend(loc="best", fontsize=7, ncol=2)
    fig.suptitle(f"Fig. 1, all Table 1 states: controller A (solid), B (dash-dot); {config} configuration, {solver}")
    fig.tight_layout()
    fig.savefig(overview, dpi=120)
    plt.close(fig)
    written.append(str(overview))
    return written

