"""Latency profile of the RTI over closed loops: per-phase percentiles, the per-step breakdown,
active constraints, and the histogram / time-series plots.

Two passes over the same closed loops (fresh controller per loop, after a warm-up loop that
excludes Numba compilation), both on the compiled phases users run:

  timed pass         unmodified controller: prepare / feedback / total per step (``latency_us``).
  instrumented pass  the same controller with the phases timing their pieces from inside
                     (RTIController.time_pieces: C clock reads around the model's kernel, the QP write
                     and OSQP's calls, rti_qih.rti_phases P_*): ``breakdown_us``.

Breakdown pieces (per step, us; each with p50 / p90 / p99 / max and mean; the means add up to
``total``):

  linearisation_kernel     the model's linearisation kernel (RK4 + sensitivities + cost, one kernel)
  qp_data_update           the rest of writing the QP values (terminal cost, the fine polytope's facet
                           selection, write_qp_values with its scaling)
  osqp_update_matrices     OSQP's updates of P, A, q, l, u (prepare: its refactorisation; a switch to
                           the recovery weights or a reselection of facets adds one)
  osqp_update_bounds       OSQP's updates of l, u and the warm starts (the prepare's presolve and
                           the feedback)
  osqp_solve               the solve time as OSQP reports it (``info.solve_time``), summed over
                           the step's solves (presolve, feedback, reselections)
  osqp_solve_call          wall time of the solve calls minus OSQP's own solve time
  other                    total minus all the above minus the instrumentation's own cost: the rest of
                           the compiled phases (shift, state embedding, predictor, full step, record)
                           and the Python call into them
  total                    prepare + feedback of the instrumented step as recorded, instrumentation removed

The instrumentation's cost is the step's clock reads times the cost of one read, measured in a
compiled loop (``instrumentation_us`` per step, removed from other and total).  Active constraints
per step (:func:`active_names`): input at a bound (within 1e-3 of its range), path bound touched on
the plant's fine grid during the sample (within 1e-3 of its range; no such flags when nh = 0),
terminal row active (predicted terminal level E(x_N) >= alpha
(1 - 1e-3)), and fallback steps.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from rti_qih.closed_loop import ClosedLoopResult, simulate
from rti_qih.latency import PERCENTILE_KEYS, percentiles_us, phase_latency_us
from rti_qih.ocp import OCP
from rti_qih import rti_phases
from rti_qih.rti import RTIController

#: Breakdown pieces in order (see the module docstring).
PIECES = ("linearisation_kernel", "qp_data_update", "osqp_update_matrices", "osqp_update_bounds", "osqp_solve",
          "osqp_solve_call", "other", "total")
#: Keys of :meth:`Profile.to_json`.
JSON_KEYS = ("latency_us", "breakdown_us", "osqp_iterations", "status_counts", "active_constraint_steps", "steps",
             "loops", "instrumentation_us", "controller", "config", "N", "M", "delta", "plots", "note")
#: Relative tolerance of the active-constraint flags.
ACTIVE_TOL = 1e-3


def active_names(model) -> tuple[str, ...]:
    """Names of the active-constraint flags per step: ``input_<name>`` for each input,
    ``path_<i>`` for each path function (1-based; none when nh = 0), ``terminal``, ``fallback``."""
    return (tuple(f"input_{name}" for name in model.input_names) + tuple(f"path_{i + 1}" for i in range(model.nh))
            + ("terminal", "fallback"))


@dataclass
class LoopProfile:
    """One closed loop: label, the plant result, per-step phases [ns], iterations, status names,
    active flags (K, len(active_names(model))) bool, breakdown (K, len(PIECES)) [ns] of the instrumented pass."""

    label: str
    result: ClosedLoopResult
    prepare_ns: np.ndarray
    feedback_ns: np.ndarray
    iterations: np.ndarray
    status: list
    active: np.ndarray
    breakdown_ns: np.ndarray


@dataclass
class Profile:
    controller: str
    config: str
    ocp: OCP
    loops: list
    instrumentation_ns: float

    def to_json(self, plots: dict | None = None) -> dict:
        """The profile as plain JSON types; keys :data:`JSON_KEYS`."""
        prep = np.concatenate([lp.prepare_ns for lp in self.loops])
        feed = np.concatenate([lp.feedback_ns for lp in self.loops])
        br = np.concatenate([lp.breakdown_ns for lp in self.loops])
        iters = np.concatenate([lp.iterations for lp in self.loops])
        active = np.concatenate([lp.active for lp in self.loops])
        breakdown = {}
        for j, name in enumerate(PIECES):
            col = np.maximum(br[:, j], 0.0)
            breakdown[name] = {**percentiles_us(col), "mean": float(br[:, j].mean() * 1e-3)}
        counts = Counter(s for lp in self.loops for s in lp.status)
        o = self.ocp
        return {
            "latency_us": phase_latency_us(prep, feed),
            "breakdown_us": breakdown,
            "osqp_iterations": {"p50": float(np.median(iters)), "p90": float(np.percentile(iters, 90)),
                                "max": int(iters.max())},
            "status_counts": dict(counts),
            "active_constraint_steps": {name: int(active[:, j].sum())
                                        for j, name in enumerate(active_names(o.model))},
            "steps": int(prep.size),
            "loops": [{"label": lp.label, "cost": lp.result.cost, "steps": int(lp.prepare_ns.size),
                       "latency_us": phase_latency_us(lp.prepare_ns, lp.feedback_ns)} for lp in self.loops],
            "instrumentation_us": self.instrumentation_ns * 1e-3,
            "controller": self.controller, "config": self.config, "N": o.N, "M": o.M, "delta": o.delta,
            "plots": plots or {},
            "note": "latency_us: timed pass, unmodified controller; breakdown_us: instrumented pass (pieces timed "
                    "inside the compiled phases), instrumentation cost removed; both after a warm-up closed loop",
        }


class _Instrumented:
    """Controller protocol for simulate(): steps a controller whose phases time their pieces
    (RTIController.time_pieces), stores the breakdown per step (K rows of PIECES) [ns].

    read_ns: the cost of one clock read [ns] (rti_phases.clock_read_ns), removed per read taken."""

    def __init__(self, ctrl: RTIController, K: int, read_ns: float):
        self.ctrl, self.pieces = ctrl, ctrl.time_pieces(True)
        self.rows = np.zeros((K, len(PIECES)))
        self.reads = np.zeros(K)
        self.k = 0
        self.read_ns = read_ns

    def reset(self, x0):
        self.k = 0
        return self.ctrl.reset(x0)

    def step(self, x):
        p = self.pieces
        p[:] = 0
        u = self.ctrl.step(x)
        rec = self.ctrl.records
        i = (rec.count - 1) % rec.capacity
        reads = float(p[rti_phases.P_CLOCK_READS])
        total = float(rec.prepare_ns[i] + rec.feedback_ns[i]) - reads * self.read_ns
        timed = [float(p[j]) for j in (rti_phases.P_LINEARISE, rti_phases.P_QP_DATA, rti_phases.P_UPDATE_MATRICES,
                                        rti_phases.P_UPDATE_BOUNDS, rti_phases.P_SOLVE_OWN, rti_phases.P_SOLVE_CALL)]
        self.rows[self.k] = (*timed, total - sum(timed), total)
        self.reads[self.k] = reads
        self.k += 1
        return u


def _active_flags(ctrl: RTIController, ocp: OCP, res: ClosedLoopResult) -> np.ndarray:
    """Flags (K, len(active_names(model))): inputs at a bound, path rows touched on the fine grid
    during the sample (or at its end), the terminal row active, fallback steps."""
    K = res.u.shape[0]
    nu, nh = ocp.model.nu, ocp.model.nh
    flags = np.zeros((K, nu + nh + 2), dtype=bool)
    u_tol = ACTIVE_TOL * (ocp.u_max - ocp.u_min)
    flags[:, :nu] = (res.u >= ocp.u_max - u_tol) | (res.u <= ocp.u_min + u_tol)
    hv = ocp.model.path(res.x_fine)  # (K sub + 1, nh)
    tol = ACTIVE_TOL * (ocp.h_max - ocp.h_min)
    touch = (hv >= ocp.h_max - tol) | (hv <= ocp.h_min + tol)
    sub = (res.x_fine.shape[0] - 1) // K
    flags[:, nu:nu + nh] = touch[:K * sub].reshape(K, sub, nh).any(axis=1) | touch[sub::sub][:K]
    flags[:, nu + nh] = ctrl.terminal_levels()[-K:] >= ocp.terminal.alpha * (1 - ACTIVE_TOL)
    flags[:, nu + nh + 1] = ctrl.records.view("status")[-K:] < 0
    return flags


def profile_closed_loops(ocp: OCP, make, states, labels=None, duration: float = 10.0, controller: str = "A",
                         config: str = "realtime") -> Profile:
    """Profile closed loops of ``duration`` [s] from each state of ``states`` (n, nx).

    make(): a fresh RTIController of ``ocp`` (records holding a whole loop), for the timed and the
    instrumented passes alike.  The first state's loop runs once untimed first (warm-up)."""
    states = np.atleast_2d(np.asarray(states, dtype=float))
    labels = labels or [f"x0[{i}]" for i in range(len(states))]
    K = int(round(duration / ocp.delta))
    simulate(make(), ocp, states[0], duration)  # warm-up
    warm = make()
    simulate(_Instrumented(warm, K, 0.0), ocp, states[0], min(duration, 5 * ocp.delta))
    read_ns = rti_phases.clock_read_ns()
    loops, reads = [], []
    for label, x0 in zip(labels, states):
        ctrl = make()
        res = simulate(ctrl, ocp, x0, duration)
        rec = ctrl.records
        active = _active_flags(ctrl, ocp, res)
        inst = _Instrumented(make(), K, read_ns)
        simulate(inst, ocp, x0, duration)
        reads.append(inst.reads)
        loops.append(LoopProfile(label, res, rec.view("prepare_ns").copy(), rec.view("feedback_ns").copy(),
                                 rec.view("iterations").copy(), rec.status_names(), active, inst.rows))
    return Profile(controller, config, ocp, loops, float(np.mean(np.concatenate(reads))) * read_ns)


# -- plots -----------------------------------------------------------------------------------
def histogram_figure(profile: Profile) -> Figure:
    """Per-phase latency histograms (prepare, feedback, total) with p50 and p99 marked."""
    prep = np.concatenate([lp.prepare_ns for lp in profile.loops]) * 1e-3
    feed = np.concatenate([lp.feedback_ns for lp in profile.loops]) * 1e-3
    fig = Figure(figsize=(12, 3.8), layout="constrained")
    axes = fig.subplots(1, 3)
    for ax, (name, v) in zip(axes, (("prepare", prep), ("feedback", feed), ("total", prep + feed))):
        p50, p99 = np.percentile(v, [50, 99])
        hi = max(np.percentile(v, 99.5) * 1.3, p99 * 1.05)
        ax.hist(np.minimum(v, hi), bins=60, range=(0, hi), color="C0", alpha=0.8)
        ax.axvline(p50, color="C1", label=f"p50 {p50:.1f} us")
        ax.axvline(p99, color="C3", linestyle="--", label=f"p99 {p99:.1f} us")
        ax.set_title(f"{name} ({v.size} steps; max {v.max():.0f} us)")
        ax.set_xlabel("latency [us] (last bin: >= its left edge)")
        ax.legend()
    axes[0].set_ylabel("steps")
    fig.suptitle(f"RTI latency, controller {profile.controller}, {profile.config} configuration "
                 f"(N = {profile.ocp.N}, {profile.ocp.M} substeps)")
    return fig


def timeseries_figure(profile: Profile) -> Figure:
    """Latency per step over each closed loop (prepare, feedback, total; OSQP iterations on the right)
    with the active constraints marked along the bottom."""
    n = len(profile.loops)
    fig = Figure(figsize=(11, 2.6 * n + 0.6), layout="constrained")
    axes = np.atleast_1d(fig.subplots(n, 1, sharex=True))
    model = profile.ocp.model
    names = active_names(model)
    texts = ([f"{n} at a bound" for n in model.input_names] + [f"h{i + 1} at a bound" for i in range(model.nh)]
             + ["terminal row active", "fallback"])
    colors = [f"C{2 + j % 8}" for j in range(len(names) - 1)] + ["k"]
    for ax, lp in zip(axes, profile.loops):
        t = lp.result.t[:-1]
        ax.plot(t, (lp.prepare_ns + lp.feedback_ns) * 1e-3, "-o", ms=2.5, color="C0", label="total")
        ax.plot(t, lp.prepare_ns * 1e-3, "-", lw=0.8, color="C1", label="prepare")
        ax.plot(t, lp.feedback_ns * 1e-3, "-", lw=0.8, color="C9", label="feedback")
        ax.set_yscale("log")
        ax.set_ylabel("latency [us]")
        ax.set_title(f"x0 = {lp.label}: cost {lp.result.cost:.4f}", fontsize=10)
        tr = ax.get_xaxis_transform()
        for j, (color, text) in enumerate(zip(colors, texts)):
            on = lp.active[:, j]
            ax.scatter(t[on], np.full(on.sum(), 0.04 + 0.05 * j), transform=tr, marker="s", s=9, color=color,
                       label=text)
        it = ax.twinx()
        it.plot(t, lp.iterations, ":", color="0.4", lw=0.8)
        it.set_ylabel("OSQP iterations (dotted)", fontsize=8)
    axes[0].legend(fontsize=7, ncol=4, loc="upper right")
    axes[-1].set_xlabel("t [s]")
    return fig


def save_figure(fig: Figure, path) -> Path:
    path = Path(path)
    fig.savefig(path, dpi=110)
    return path


def format_profile(js: dict) -> str:
    """Human summary of :meth:`Profile.to_json`."""
    lines = [f"latency profile: controller {js['controller']}, {js['config']} configuration (N = {js['N']}, "
             f"{js['M']} substeps), {js['steps']} steps over {len(js['loops'])} closed loops", "",
             f"{'phase':<22}" + "".join(f"{k:>10}" for k in PERCENTILE_KEYS) + f"{'mean':>10}  [us]"]
    for name in ("prepare", "feedback", "total"):
        lines.append(f"{name:<22}" + "".join(f"{js['latency_us'][name][k]:>10.1f}" for k in PERCENTILE_KEYS))
    lines += ["", "breakdown per step (instrumented pass):"]
    for name in PIECES:
        b = js["breakdown_us"][name]
        lines.append(f"  {name:<20}" + "".join(f"{b[k]:>10.1f}" for k in PERCENTILE_KEYS) + f"{b['mean']:>10.1f}")
    it = js["osqp_iterations"]
    lines += ["", f"OSQP iterations p50 {it['p50']:g}, p90 {it['p90']:g}, max {it['max']}; "
              f"status {', '.join(f'{k} {v}' for k, v in js['status_counts'].items())}",
              "steps with active constraints: " + ", ".join(f"{k} {v}" for k, v in js["active_constraint_steps"].items()),
              f"instrumentation cost removed: {js['instrumentation_us']:.2f} us per step", js["note"]]
    for k, v in js["plots"].items():
        lines.append(f"plot ({k}): {v}")
    return "\n".join(lines)
