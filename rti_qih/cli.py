"""rti-qih: real-time-iteration quasi-infinite-horizon NMPC of the paper's robot arm-cart (Section 5).

Every verb prints a human summary, or one JSON object on stdout with --json.  States in JSON are
deviation coordinates [x1, x2, x3, x4] (rad, rad/s, m, m/s); --x0 is given as Table 1 gives it,
PHI_DEG,DPHI,R,DR (phi in degrees, the physical angle 0..270; r in metres).  Errors print one
line "rti-qih: error: ..." on stderr and exit with status 2.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

from rti_qih.grid import parse_axis
from rti_qih.latency import format_latency, phase_latency_us
from rti_qih.validation import finite_float, positive_float, positive_int

PROG = "rti-qih"
#: Length of the warm-up closed loop [sampling periods] run before every timed closed loop.
WARMUP_SAMPLES = 5
LATENCY_NOTE = (f"latency: prepare() and feedback() of every step, from their start to the end of their work on "
                f"time.perf_counter_ns's clock (the compiled phases read it themselves), measured after a "
                f"{WARMUP_SAMPLES}-sample warm-up closed loop of a throw-away controller in the same process; it "
                f"excludes Numba compilation and first-call costs (the start-up SQP at t = 0 is reported separately)")

NLP_LATENCY_NOTE = (f"latency: the NLP solve wall time of every step (prepare 0, feedback = total = solve), measured "
                    f"after a {WARMUP_SAMPLES}-sample warm-up closed loop in the same process")

X0_HELP = ("initial state as Table 1 gives it: PHI_DEG,DPHI,R,DR (phi [deg], phi' [rad/s], r [m], r' [m/s]), "
           "e.g. 0,0,0.3,0; a leading minus needs the = form: --x0=-10,0,0.5,0.  Any finite phi is accepted "
           "(outside 0..270 deg violates the state bound: the RTI's soft constraints absorb it, the NLP reports "
           "it infeasible); r must be > 0 (the arm radius)")


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    """argparse with usage errors raised as :class:`CliError` (one line, no usage block)."""

    def error(self, message):
        verb = self.prog[len(PROG):].strip()
        hint = f" (see {self.prog} --help)"
        if message.endswith("expected one argument"):
            hint = " (a value starting with '-' needs the = form, e.g. --x0=-10,0,0.5,0)" + hint
        raise CliError(f"{verb}: {message}{hint}" if verb else f"{message}{hint}")


# -- argument types --------------------------------------------------------------------------
def parse_x0(text: str) -> tuple[float, float, float, float]:
    """PHI_DEG,DPHI,R,DR -> four finite floats with R > 0 (argparse type of --x0)."""
    parts = [p.strip() for p in str(text).split(",")]
    if len(parts) != 4:
        raise argparse.ArgumentTypeError(
            f"expected 4 comma-separated numbers PHI_DEG,DPHI,R,DR, got {len(parts)} in {text!r}")
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 4 numbers PHI_DEG,DPHI,R,DR, got {text!r}") from None
    if not all(math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"expected finite numbers PHI_DEG,DPHI,R,DR, got {text!r}")
    if vals[2] <= 0.0:
        raise argparse.ArgumentTypeError(f"R (the arm radius) must be > 0 m, got {vals[2]:g} in {text!r}")
    return vals


def _argument_type(check):
    """An argparse type from a validation.* check: its message becomes the argparse error."""
    def convert(text: str):
        try:
            return check(text)
        except (TypeError, ValueError) as exc:
            raise argparse.ArgumentTypeError(str(exc).removeprefix("value: ")) from None
    return convert


_positive_float = _argument_type(lambda text: positive_float(text, "value"))
_positive_int = _argument_type(lambda text: positive_int(int(text), "value"))
_finite_float = _argument_type(lambda text: finite_float(text, "value"))  # region's --dphi and --dr


# -- output ----------------------------------------------------------------------------------
def _jsonable(obj):
    """Plain JSON types: numpy scalars/arrays converted, NaN/inf -> None."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    return obj


def _emit(args, payload: dict, summary: str) -> None:
    if args.json:
        print(json.dumps(_jsonable(payload), allow_nan=False))
    else:
        print(summary)


def _fmt_counts(counts: dict) -> str:
    return ", ".join(f"{k} {v}" for k, v in counts.items())


# -- building blocks -------------------------------------------------------------------------
def _terminal_choice(args) -> tuple[str, int | None]:
    """(terminal set name, facets carried per QP) of the RTI; CliError for contradictory options.
    The NLP always uses the exact ellipsoid ("ellipsoid")."""
    solver = getattr(args, "solver", "rti")
    if solver == "nlp" and args.terminal is not None:
        raise CliError(f"--terminal {args.terminal}: the NLP uses the exact terminal ellipsoid; the terminal set "
                       "is an RTI option")
    if solver == "nlp" and args.facets is not None:
        raise CliError("--facets: an RTI option (the NLP uses the exact terminal ellipsoid)")
    terminal = "ellipsoid" if solver == "nlp" else args.terminal or "polytope"
    if args.facets is not None and terminal != "polytope":
        raise CliError("--facets: only with --terminal polytope")
    if solver == "nlp" and args.presolve:
        raise CliError("--presolve: an RTI option (the NLP solves once per step)")
    return terminal, args.facets


def _factory(controller: str, config: str, solver: str, terminal: str, facets: int | None, tol: float,
             duration: float, presolve: bool = False, fine_grid: bool = True):
    """(ocp, make) for the robot example: ``make()`` builds a fresh controller whose records hold
    every step of ``duration`` [s] (an RTI's ``make(compiled=False)``: with the Python phases).  Every timed closed loop gets a fresh controller, so its result
    equals ``simulate(make(), ocp, x0, duration)`` whatever ran before in the process.
    A duration beyond what the closed loop records (with the plant's fine grid, or streamed:
    ``fine_grid=False``) is a CliError before anything is allocated."""
    from rti_qih.closed_loop import sample_count
    from rti_qih.robot_example import robot_problem, terminal_set

    ocp = robot_problem(controller, config)
    try:
        sample_count(ocp, duration, fine_grid=fine_grid)
    except ValueError as exc:
        raise CliError(f"--{exc}") from None
    if solver == "nlp":
        from rti_qih.nlp import NLPController

        return ocp, lambda: NLPController(ocp, tol)
    from rti_qih.rti import RTIController

    term = terminal_set(controller, terminal, facets)
    capacity = max(20000, int(duration / ocp.delta) + 2)
    return ocp, lambda compiled=None: RTIController(ocp, terminal=term, record_capacity=capacity, presolve=presolve,
                                                    compiled=compiled)


def _warm_up(make, ocp, x0) -> float:
    """A short closed loop of a throw-away controller before the timed ones (Numba first calls,
    caches, the plant kernels); returns its wall time [s]."""
    from rti_qih.closed_loop import simulate

    t0 = time.perf_counter()
    simulate(make(), ocp, x0, WARMUP_SAMPLES * ocp.delta)
    return time.perf_counter() - t0


def _step_stats(ctrl) -> tuple[np.ndarray, np.ndarray, dict, dict | None]:
    """(prepare_ns, feedback_ns, status counts, start-up dict or None) of the last closed loop.

    NLP controller: the whole solve is the feedback phase (prepare 0, feedback = total = the
    NLP's solve wall time per step); the counts are the NLP's statuses.
    """
    from rti_qih.rti import RTIController

    if isinstance(ctrl, RTIController):
        rec = ctrl.records
        s = ctrl.startup
        startup = {"iterations": s.iterations, "qp_iterations": s.qp_iterations, "time_s": s.time_s,
                   "converged": s.converged}
        return (rec.view("prepare_ns").copy(), rec.view("feedback_ns").copy(),
                dict(Counter(rec.status_names())), startup)
    feedback = np.array([r["solve_time_s"] * 1e9 for r in ctrl.records])
    return np.zeros_like(feedback), feedback, dict(Counter(r["status"] for r in ctrl.records)), None


def _timed_loop(make, ocp, x0, duration: float) -> tuple:
    """The timed closed loop of a fresh controller: (ClosedLoopResult, prepare_ns, feedback_ns, counts,
    startup, terminal levels E(x_N) of every step's plan after the step)."""
    from rti_qih.closed_loop import simulate

    ctrl = make()
    res = simulate(ctrl, ocp, x0, duration)
    return (res, *_step_stats(ctrl), ctrl.terminal_levels())


def _max_level_ratio(levels: np.ndarray, alpha: float) -> float | None:
    """The largest E(x_N) / alpha over the steps with a plan (None without one)."""
    finite = levels[np.isfinite(levels)]
    return float(finite.max() / alpha) if finite.size else None


# -- verbs -----------------------------------------------------------------------------------
def _cmd_closed_loop(args) -> None:
    from rti_qih.models import robot_arm_cart

    terminal, facets = _terminal_choice(args)
    x0 = robot_arm_cart.to_deviation(np.array(args.x0))
    ocp, make = _factory(args.controller, args.config, args.solver, terminal, facets, args.tol, args.duration,
                         args.presolve)
    _warm_up(make, ocp, x0)
    res, prep, feed, counts, startup, levels = _timed_loop(make, ocp, x0, args.duration)
    lat = phase_latency_us(prep, feed)
    alpha = float(ocp.terminal.alpha)
    payload = {
        "t": res.t, "x": res.x, "u": res.u, "cost": res.cost,
        "max_input_violation": res.max_input_violation, "max_state_violation": res.max_state_violation,
        "terminal_reached": res.terminal_reached, "qp_status_counts": counts, "latency_us": lat,
        "cpu_time_s": res.cpu_time_s,
        "controller": args.controller, "config": args.config, "solver": args.solver, "terminal": terminal,
        "facets": facets, "terminal_time": res.terminal_time, "startup": startup,
        "terminal_levels": levels, "alpha": alpha,
    }
    phys = robot_arm_cart.to_physical(res.x[-1])
    top = _max_level_ratio(levels, alpha)
    term = "never" if res.terminal_time is None else f"at t = {res.terminal_time:g} s"
    lines = [
        f"closed loop: controller {args.controller}, {args.config} configuration, solver {args.solver}, "
        f"terminal set {terminal}{'' if facets is None else f' ({facets} facets)'}, {args.duration:g} s "
        f"({res.u.shape[0]} steps of {ocp.delta:g} s)",
        f"  cost (stage-cost integral along the plant) {res.cost:.6f}",
        f"  max input violation {res.max_input_violation:.3g}, max state violation {res.max_state_violation:.3g} rad",
        f"  entered the terminal region {term}; final state (phi deg, phi', r, r') = "
        + ", ".join(f"{v:.4g}" for v in phys),
        "  largest predicted terminal level E(x_N) / alpha over the steps' plans: "
        + ("none (no plan)" if top is None else f"{top:.7f}") + f" (alpha {alpha:.6f})",
        f"  step status: {_fmt_counts(counts)}",
        f"  cpu time {res.cpu_time_s:.3f} s" + ("" if startup is None else
                                                 f" (start-up SQP {startup['iterations']} iterations, "
                                                 f"{startup['time_s'] * 1e3:.1f} ms)"),
        "  " + (LATENCY_NOTE if args.solver == "rti" else NLP_LATENCY_NOTE),
        format_latency(lat),
    ]
    _emit(args, payload, "\n".join(lines))


def _cmd_nlp(args) -> None:
    from rti_qih.models import robot_arm_cart
    from rti_qih.nlp import solve_nlp
    from rti_qih.robot_example import robot_problem

    ocp = robot_problem(args.controller, args.config)
    res = solve_nlp(ocp, robot_arm_cart.to_deviation(np.array(args.x0)), tol=args.tol)
    payload = {
        "feasible": res.feasible, "cost": res.cost, "u": res.u, "x": res.x, "solve_time_s": res.solve_time_s,
        "status": res.status, "iterations": res.iterations, "terminal_level": res.terminal_level,
        "alpha": float(ocp.terminal.alpha), "max_violation": res.max_violation,
        "violated_constraint": res.violated_constraint, "controller": args.controller, "config": args.config,
    }
    lines = [
        f"NLP (single-shooting SLSQP, exact terminal ellipsoid): controller {args.controller}, {args.config} "
        f"configuration, N = {ocp.N}, tol {args.tol:g}",
        f"  status {res.status} (feasible: {res.feasible}), {res.iterations} iterations, {res.solve_time_s:.3f} s",
        f"  cost (3) {res.cost:.8f}; terminal level E(x_N) = {res.terminal_level:.6f} (alpha {ocp.terminal.alpha:.6f})",
        f"  u0 = [{res.u[0, 0]:.6f}, {res.u[0, 1]:.6f}]",
    ]
    if res.violated_constraint:
        lines.append(f"  violated: {res.violated_constraint}")
    _emit(args, payload, "\n".join(lines))


def _cmd_terminal(args) -> None:
    from rti_qih.cli_terminal import format_terminal_report, terminal_report

    report = terminal_report(args.controller, args.facets)
    _emit(args, report, format_terminal_report(report))


def _output_folder(path, flag: str) -> Path:
    """The folder of a verb's PNGs (created when its parent exists); CliError otherwise."""
    folder = Path(path)
    if not folder.is_dir():
        if not folder.parent.is_dir():
            raise CliError(f"{flag}: directory {str(folder.parent)!r} does not exist")
        try:
            folder.mkdir()
        except OSError as exc:
            raise CliError(f"{flag}: cannot create {str(folder)!r}: {exc.strerror or exc}") from None
    return folder


def _add_out(p) -> None:
    p.add_argument("--out", default=".", metavar="DIR",
                   help="folder of the PNGs (default: the current folder; created if missing); a relative PNG "
                        "path below is taken inside it")


def _cmd_table1(args) -> None:
    from rti_qih.reproduction import format_table1, table1

    report = table1(horizons=not args.no_horizons)
    _emit(args, report, format_table1(report))


def _cmd_fig1(args) -> None:
    from rti_qih.reproduction import fig1

    out = Path(args.out)
    if out.suffix.lower() != ".png":  # a folder: fig1.png (and the overview) inside it
        out = _output_folder(out, "--out") / "fig1.png"
    if not out.parent.is_dir():
        raise CliError(f"--out: directory {str(out.parent)!r} does not exist")
    if not 1 <= args.state <= 4:
        raise CliError(f"--state: expected a Table 1 state number 1..4, got {args.state}")
    paths = fig1(out, args.state - 1, solver=args.solver)
    _emit(args, {"plots": [str(p) for p in paths]}, "\n".join(f"wrote {p}" for p in paths))


def _cmd_demo(args) -> None:
    from rti_qih.models import robot_arm_cart

    t_wall = time.perf_counter()
    terminal, facets = _terminal_choice(args)
    plot = None if args.no_plot else _output_folder(args.out, "--out") / args.plot
    if plot is not None and not plot.parent.is_dir():
        raise CliError(f"--plot: directory {str(plot.parent)!r} does not exist")
    states_phys = np.array(robot_arm_cart.TABLE1_STATES)
    ocp, make = _factory(args.controller, args.config, "rti", terminal, facets, 1e-4, args.duration, args.presolve)
    warm = _warm_up(make, ocp, robot_arm_cart.to_deviation(states_phys[0]))

    u_max = np.asarray(ocp.u_max)
    x1_max_deg = math.degrees(float(ocp.h_max[0]))
    entries, runs, all_prep, all_feed, total_counts = [], [], [], [], Counter()
    for phys0 in states_phys:
        x0 = robot_arm_cart.to_deviation(phys0)
        res, prep, feed, counts, startup, levels = _timed_loop(make, ocp, x0, args.duration)
        all_prep.append(prep)
        all_feed.append(feed)
        total_counts.update(counts)
        max_x1 = math.degrees(float(np.abs(res.x_fine[:, 0]).max()))
        max_u = np.abs(res.u).max(axis=0)
        entries.append({
            "x0_physical": phys0, "x0": x0, "cost": res.cost,
            "max_abs_x1_deg": max_x1, "x1_margin_deg": x1_max_deg - max_x1,
            "max_abs_T1": max_u[0], "max_abs_T2": max_u[1],
            "T1_margin": u_max[0] - max_u[0], "T2_margin": u_max[1] - max_u[1],
            "max_input_violation": res.max_input_violation, "max_state_violation": res.max_state_violation,
            "terminal_reached": res.terminal_reached, "terminal_time": res.terminal_time,
            "final_state_norm": float(np.linalg.norm(res.x[-1])),
            "qp_status_counts": counts, "latency_us": phase_latency_us(prep, feed), "startup": startup,
            "cpu_time_s": res.cpu_time_s, "max_terminal_level_over_alpha": _max_level_ratio(levels, ocp.terminal.alpha),
        })
        label = "(" + ", ".join(f"{v:g}" for v in phys0) + ")"
        runs.append((label, res, "-"))
    lat = phase_latency_us(np.concatenate(all_prep), np.concatenate(all_feed))
    if plot is not None:
        from rti_qih.plots import save_profiles

        try:
            save_profiles(runs, plot, title=f"rti-qih demo: controller {args.controller}, {args.config} "
                                            f"configuration, RTI, terminal set {terminal}")
        except OSError as exc:
            raise CliError(f"--plot: cannot write {str(plot)!r}: {exc.strerror or exc}") from None
    wall = time.perf_counter() - t_wall
    payload = {
        "controller": args.controller, "config": args.config, "solver": "rti", "terminal": terminal,
        "facets": facets, "duration_s": args.duration, "delta": ocp.delta, "N": ocp.N, "states": entries,
        "latency_us": lat, "qp_status_counts": dict(total_counts), "steps": int(sum(p.size for p in all_prep)),
        "warmup_s": warm, "wall_time_s": wall, "plot": None if plot is None else str(plot),
        "latency_note": LATENCY_NOTE,
    }
    _emit(args, payload, _demo_summary(args, ocp, terminal, facets, entries, lat, total_counts, plot, wall))


def _demo_summary(args, ocp, terminal, facets, entries, lat, counts, plot, wall) -> str:
    state_col = "initial state (phi deg, phi', r, r')"
    head = (f"{state_col:<36}{'cost':>9}{'max|x1| deg (margin)':>22}{'max|T1|':>9}"
            f"{'max|T2|':>9}{'t in Omega':>12}{'max E/a':>11}{'p50 us':>9}{'p99 us':>9}  {'step status':<14}"
            "start-up SQP")
    lines = [
        f"rti-qih demo: controller {args.controller}, {args.config} configuration (delta = {ocp.delta:g} s, "
        f"h = {ocp.h:g} s, N = {ocp.N}), RTI with terminal set {terminal}"
        f"{'' if facets is None else f' ({facets} facets)'}, {args.duration:g} s per Table 1 state",
        "", head, "-" * len(head),
    ]
    for e in entries:
        label = "(" + ", ".join(f"{v:g}" for v in e["x0_physical"]) + ")"
        t_in = "never" if e["terminal_time"] is None else f"{e['terminal_time']:.2f} s"
        top = e["max_terminal_level_over_alpha"]
        top = "-" if top is None else f"{top:.7f}"
        su = e["startup"]
        lines.append(
            f"{label:<36}{e['cost']:>9.4f}{e['max_abs_x1_deg']:>13.2f} ({e['x1_margin_deg']:5.2f}){e['max_abs_T1']:>9.3f}"
            f"{e['max_abs_T2']:>9.3f}{t_in:>12}{top:>11}{e['latency_us']['total']['p50']:>9.1f}"
            f"{e['latency_us']['total']['p99']:>9.1f}  {_fmt_counts(e['qp_status_counts']):<14}"
            f"{su['iterations']} it, {su['time_s'] * 1e3:.1f} ms")
    lines += [
        "",
        f"bounds: |x1| <= {math.degrees(float(ocp.h_max[0])):g} deg (0 <= phi <= 270 deg), |T1| <= {ocp.u_max[0]:g} Nm, "
        f"|T2| <= {ocp.u_max[1]:g} N; margins are bound minus the largest value (0: on the bound); max E/a: the "
        f"largest predicted terminal level E(x_N) / alpha of any step's plan (alpha = {ocp.terminal.alpha:.6f})",
        f"step status over all {sum(counts.values())} steps: {_fmt_counts(dict(counts))}",
        LATENCY_NOTE,
        "latency over all four closed loops:",
        format_latency(lat),
        f"plot: {plot}" if plot is not None else "plot: not written (--no-plot)",
        f"wall time {wall:.2f} s",
    ]
    return "\n".join(lines)


def _duration_s(text: str):
    """A time with a unit (s, ms, us; e.g. 1ms, 100us, 0.2s; a bare number is seconds) -> seconds;
    'delta' -> None (the sampling time).  argparse type of --budget and --period."""
    t = str(text).strip().lower()
    if t == "delta":
        return None
    for suffix, scale in (("us", 1e-6), ("µs", 1e-6), ("ms", 1e-3), ("s", 1.0)):
        if t.endswith(suffix):
            t, factor = t[: -len(suffix)], scale
            break
    else:
        factor = 1.0
    try:
        v = float(t) * factor
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a time such as 0.2s, 1ms, 100us or 'delta', got {text!r}") from None
    if not math.isfinite(v) or v <= 0.0:
        raise argparse.ArgumentTypeError(f"expected a positive finite time, got {text!r}")
    return v


def _loop_states(args) -> tuple[list[str], np.ndarray]:
    from rti_qih.models import robot_arm_cart

    phys = np.array([args.x0]) if getattr(args, "x0", None) is not None else np.array(robot_arm_cart.TABLE1_STATES)
    labels = ["(" + ", ".join(f"{v:g}" for v in p) + ")" for p in phys]
    return labels, robot_arm_cart.to_deviation(phys)


def _cmd_loop(args) -> None:
    from rti_qih.realtime_loop import StatusLine, combined_summary, loop_summary, run_loop

    terminal, facets = _terminal_choice(args)
    ocp, make = _factory(args.controller, args.config, "rti", terminal, facets, 1e-4, args.duration, args.presolve,
                         fine_grid=False)
    budget = ocp.delta if args.budget is None else args.budget
    period = (ocp.delta if args.period is None else args.period) if args.paced else None
    if args.period is not None and not args.paced:
        raise CliError("--period: only with --paced")
    labels, states = _loop_states(args)
    _warm_up(make, ocp, states[0])
    live = sys.stdout.isatty() and not args.json
    entries, results = [], []
    for label, x0 in zip(labels, states):
        status = StatusLine(f"x0 = {label}") if live else None
        try:
            res = run_loop(make(), ocp, x0, args.duration, budget_s=budget, period_s=period, on_step=status,
                           fine_grid=False)  # streamed: memory ~0.3 kB per sample (records for the percentiles)
        finally:
            if status is not None:
                status.close()
        results.append(res)
        entries.append({"x0_physical": [float(v) for v in label.strip("()").split(",")], "x0": x0,
                        **loop_summary(res, ocp)})
    total = combined_summary(results)
    payload = {"controller": args.controller, "config": args.config, "terminal": terminal, "facets": facets,
               "budget_s": budget, "mode": "paced" if args.paced else "fast", "period_s": period,
               "delta": ocp.delta, "N": ocp.N, "duration_s": args.duration, **total, "states": entries,
               "note": LOOP_NOTE}
    lines = [f"time-budgeted loop: controller {args.controller}, {args.config} configuration (delta = {ocp.delta:g} s, "
             f"N = {ocp.N}), budget {budget * 1e6:g} us per sample, "
             + (f"paced at {period:g} s" if args.paced else "as fast as possible") + f", {args.duration:g} s per state",
             "", f"{'initial state':<26}{'misses':>8}{'fallbacks':>10}{'late':>6}{'cost':>10}{'T1 marg':>9}"
             f"{'T2 marg':>9}{'phi marg deg':>13}{'p50 us':>9}{'p99 us':>9}{'max us':>9}"]
    for label, e in zip(labels, entries):
        lat = e["latency_us"]["total"]
        lines.append(f"{label:<26}{e['deadline_misses']:>4}/{e['samples']:<3}{e['fallbacks']:>10}"
                     f"{e['late_solutions_replaced']:>6}{e['cost']:>10.4f}{e['input_margin'][0]:>9.3f}"
                     f"{e['input_margin'][1]:>9.3f}{math.degrees(e['state_margin']):>13.3f}{lat['p50']:>9.1f}"
                     f"{lat['p99']:>9.1f}{lat['max']:>9.1f}"
                     + (f"  overruns {e['overruns']}" if args.paced else ""))
    lines += ["", f"all {total['samples']} samples: {total['deadline_misses']} deadline misses, {total['fallbacks']} "
              f"fallback inputs ({total['late_solutions_replaced']} late solutions replaced), total cost "
              f"{total['cost_total']:.4f}", format_latency(total["latency_us"]), LOOP_NOTE]
    _emit(args, payload, "\n".join(lines))


LOOP_NOTE = ("compute per sample = preparation window (after the previous input was sent) + feedback window "
             "(state in, input out), time.perf_counter_ns; a sample over budget is a deadline miss and applies "
             "the fallback (first input of the shifted previous plan, clipped to U), also when OSQP solved too "
             "late; OSQP's time limit is the budget left after the preparation minus a reserve for the feedback "
             "phase outside OSQP; start-up SQP at t = 0 not budgeted; plant simulation excluded")


def _cmd_profile(args) -> None:
    from rti_qih.profiling import (format_profile, histogram_figure, profile_closed_loops, save_figure,
                                   timeseries_figure)

    terminal, facets = _terminal_choice(args)
    plots = {}
    if not args.no_plot:
        folder = _output_folder(args.out, "--out")
        for key, path in (("histogram", folder / args.histogram), ("timeseries", folder / args.timeseries)):
            if not Path(path).parent.is_dir():
                raise CliError(f"--{key}: directory {str(Path(path).parent)!r} does not exist")
            plots[key] = str(path)
    ocp, make = _factory(args.controller, args.config, "rti", terminal, facets, 1e-4, args.duration, args.presolve)
    labels, states = _loop_states(args)
    prof = profile_closed_loops(ocp, make, states, labels, args.duration, args.controller, args.config)
    for key, fig in (("histogram", histogram_figure), ("timeseries", timeseries_figure)):
        if key in plots:
            try:
                save_figure(fig(prof), plots[key])
            except OSError as exc:
                raise CliError(f"--{key}: cannot write {plots[key]!r}: {exc.strerror or exc}") from None
    js = prof.to_json(plots)
    js["terminal"], js["facets"] = terminal, facets
    js["terminal_rows"] = make().layout.nf  # the QP's terminal rows (facets carried, or the one ellipsoid row)
    _emit(args, js, format_profile(js) + f"\nterminal set: {terminal}, {js['terminal_rows']} terminal row"
          + ("s carried per QP" if js["terminal_rows"] > 1 else " per QP"))


#: Largest grid of ``region`` without --resume (hours of NLPs: such a run should survive an interruption).
REGION_MAX_POINTS = 2000


def _cmd_region(args) -> None:
    from rti_qih.ocp import configuration
    from rti_qih.region import robot_region

    delta = configuration(args.config)["delta"]
    n_max = round(args.max_horizon / delta)
    if n_max < 1 or abs(n_max * delta - args.max_horizon) > 1e-9:
        raise CliError(f"--max-horizon: expected a multiple of delta = {delta:g} s ({args.config} configuration), "
                       f"got {args.max_horizon:g}")
    if args.r.start <= 0.0:
        raise CliError(f"--r: expected arm radii > 0 m, got START {args.r.start:g}")
    points = args.phi.n * args.r.n
    if points > REGION_MAX_POINTS and args.resume is None:
        raise CliError(f"--phi, --r: {args.phi.n} x {args.r.n} = {points} points, more than {REGION_MAX_POINTS} "
                       f"without --resume FILE")
    plot = None if args.plot is None else Path(args.plot)
    if plot is not None and not plot.parent.is_dir():
        raise CliError(f"--plot: directory {str(plot.parent)!r} does not exist")
    payload = robot_region(args.controller, args.config, args.phi.values, args.r.values, dphi=args.dphi, dr=args.dr,
                           max_horizon_s=args.max_horizon, workers=args.workers, scheduler=args.scheduler,
                           resume=args.resume, progress=not args.json)
    if plot is not None:
        from rti_qih.plots import save_region_maps

        try:
            save_region_maps([payload], plot)
        except OSError as exc:
            raise CliError(f"--plot: cannot write {str(plot)!r}: {exc.strerror or exc}") from None
    fmt = lambda v: "-" if v is None else f"{v:g}"  # noqa: E731
    lines = [f"shortest feasible horizon T_p [s] at t = 0: controller {args.controller}, {args.config} configuration, "
             f"phi' = {payload['dphi']:g} rad/s, r' = {payload['dr']:g} m/s; '-': none up to {args.max_horizon:g} s"]
    if len(payload["r"]) <= 16 and len(payload["phi_deg"]) <= 60:
        lines.append(f"{'phi deg  r m':>13}" + "".join(f"{v:>7g}" for v in payload["r"]))
        lines += [f"{p:>13g}" + "".join(f"{fmt(v):>7}" for v in row)
                  for p, row in zip(payload["phi_deg"], payload["min_horizon_s"])]
    else:
        lines.append(f"({len(payload['phi_deg'])} x {len(payload['r'])} grid: see --json or --plot)")
    lines += ["feasible fraction of the grid per T_p: "
              + ", ".join(f"{T} s {f:.3f}" for T, f in payload["feasible_fraction"].items()),
              f"{payload['points']} points, {payload['wall_time_s']:.1f} s, {payload['workers']} workers "
              f"({payload['engine']}{'' if payload['scheduler'] is None else ', ' + payload['scheduler']})"
              + ("" if args.resume is None else f", results in {args.resume}")
              + ("" if plot is None else f"; plot {plot}")]
    _emit(args, payload, "\n".join(lines))


# -- parser ----------------------------------------------------------------------------------
def _add_problem(p, controller_help="controller: A (feedback-linearisation terminal ingredients) or B "
                                    "(Jacobian linearisation, kappa = 0.48)") -> None:
    p.add_argument("--controller", type=str.upper, choices=("A", "B"), default="A", help=controller_help + " (default A)")
    p.add_argument("--config", choices=("paper", "realtime"), default="realtime",
                   help="paper: delta 0.1 s, h 0.005 s; realtime: delta 0.2 s, h 0.02 s (default realtime); "
                        "horizon 1 s for A, 2 s for B")


def _add_rti_options(p) -> None:
    p.add_argument("--presolve", action="store_true",
                   help="RTI: also solve the QP at the predicted state in the preparation, so the feedback is "
                        "about one ADMM iteration (RTIController(presolve=True))")
    p.add_argument("--terminal", choices=("polytope", "ellipsoid"), default=None,
                   help="RTI terminal set: polytope (default: the fine polytope inside x'Px <= alpha, reaching "
                        "0.9999 alpha in every direction, the facets nearest the predicted terminal state carried "
                        "per QP; docs/polytope.md) or ellipsoid (one linearised row of x'Px <= alpha)")
    p.add_argument("--facets", type=_positive_int, default=None,
                   help="facets of the polytope carried per QP (with --terminal polytope; default: the library's, 8)")


def _verb(sub, run, name: str, **kwargs) -> argparse.ArgumentParser:
    """A verb's parser with the common --json flag and its handler."""
    p = sub.add_parser(name, **kwargs)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=run)
    return p


def _add_x0(p, required: bool) -> None:
    p.add_argument("--x0", type=parse_x0, required=required, default=None, metavar="PHI_DEG,DPHI,R,DR",
                   help=X0_HELP if required else "one initial state (default: the four Table 1 states). " + X0_HELP)


def _add_duration(p, what: str) -> None:
    p.add_argument("--duration", type=_positive_float, default=10.0,
                   help=f"{what} [s], a multiple of delta (default 10)")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="verb", required=True, metavar="VERB")

    demo = _verb(sub, _cmd_demo, "demo", help="closed loops of the four Table 1 states: cost, margins, latency, PNG",
                 description="Controller A, realtime configuration, RTI, all four Table 1 states, 10 s "
                             "each: prints cost, constraint margins, time to enter the terminal region, the largest "
                             "predicted terminal level E(x_N) / alpha, "
                             "latency and step status; writes a PNG of phi, r, T1, T2. " + LATENCY_NOTE)
    _add_problem(demo)
    _add_rti_options(demo)
    _add_duration(demo, "simulated time per state")
    _add_out(demo)
    demo.add_argument("--plot", default="rti_qih_demo.png", metavar="PATH",
                      help="PNG of the time profiles (default rti_qih_demo.png in the current directory)")
    demo.add_argument("--no-plot", action="store_true", help="do not write the PNG")

    cl = _verb(sub, _cmd_closed_loop, "closed-loop", help="one closed loop from --x0 with the RTI or the NLP",
               description="One closed loop against an independently integrated plant (RK4, 200 steps "
                           "per sample). JSON keys: t, x, u, cost, max_input_violation, "
                           "max_state_violation, terminal_reached, qp_status_counts, latency_us "
                           "{prepare, feedback, total} x {p50, p90, p99, max}, cpu_time_s, and controller, "
                           "config, solver, terminal, facets, terminal_time, startup, terminal_levels (E(x_N) of every "
                           "step's plan after the step), alpha. " + LATENCY_NOTE +
                           ". With --solver nlp: prepare 0, feedback = total = the NLP solve time, "
                           "qp_status_counts holds the NLP statuses, startup is null.")
    _add_problem(cl)
    cl.add_argument("--solver", choices=("rti", "nlp"), default="rti",
                    help="rti: one QP per sample (default); nlp: the converged reference NLP per sample")
    _add_x0(cl, required=True)
    _add_duration(cl, "simulated time")
    _add_rti_options(cl)
    cl.add_argument("--tol", type=_positive_float, default=1e-4,
                    help="NLP optimality tolerance with --solver nlp (default 1e-4, like the paper)")

    nlp = _verb(sub, _cmd_nlp, "nlp", help="the reference full NLP of Problem 1 at --x0",
                description="Solve the discretised Problem 1 at x0 to convergence (SLSQP, exact terminal "
                            "ellipsoid). JSON keys: feasible, cost (objective (3)), u [[u1,u2],...] (N), "
                            "x [[x1..x4],...] (nodes 0..N, deviation coordinates), solve_time_s, and "
                            "status, iterations, terminal_level, alpha, max_violation, "
                            "violated_constraint, controller, config. An infeasible problem is a result "
                            "(feasible false, exit status 0).")
    _add_problem(nlp)
    _add_x0(nlp, required=True)
    nlp.add_argument("--tol", type=_positive_float, default=1e-8,
                     help="relative optimality tolerance (default 1e-8, the validation tolerance)")

    term = _verb(sub, _cmd_terminal, "terminal", help="terminal ingredients P, K, alpha and the terminal polytope",
                 description="JSON keys: controller, P, K, alpha, kappa, polytope {facets, volume_ratio, level, "
                             "carried, cells}, "
                             "binding_constraint, alpha_seconds.")
    term.add_argument("--controller", type=str.upper, choices=("A", "B"), default="A", help="A or B (default A)")
    term.add_argument("--facets", type=_positive_int, default=None, help="facets of the polytope carried per QP")

    t1 = _verb(sub, _cmd_table1, "table1", help="the paper's Table 1: CPU time of 10 s closed loops, A and B, NLP and RTI",
               description="Table 1 reproduced: controller CPU time of a 10 s closed loop per Table 1 "
                           "state for controllers A and B (paper configuration) with the full NLP and "
                           "the RTI, next to the paper's numbers, B/A ratios, the realtime configuration "
                           "for A, and the minimal feasible horizons (JSON key min_horizon_s).")
    t1.add_argument("--no-horizons", action="store_true", help="skip the minimal-horizon study (about 10 s)")

    f1 = _verb(sub, _cmd_fig1, "fig1", help="the paper's Fig. 1: A solid, B dash-dot, for one Table 1 state and all four",
               description="Writes Fig. 1 (phi, r, T1, T2 against time, constraint lines; controller A "
                           "solid, B dash-dot) for one Table 1 state, and a four-state overview.")
    f1.add_argument("--state", type=int, default=1, help="Table 1 state number 1..4 (default 1)")
    f1.add_argument("--solver", choices=("nlp", "rti"), default="nlp", help="closed loops with the NLP or the RTI")
    f1.add_argument("--out", default="fig1.png", metavar="DIR|PATH",
                    help="folder of fig1.png, or its PNG path (default fig1.png in the current folder); the "
                         "overview is written beside it")

    loop = _verb(sub, _cmd_loop, "loop", help="time-budgeted real-time loop against the simulated plant",
                 description="The RTI against the simulated plant with a compute budget per sample "
                             "(default delta): misses, fallbacks, latency, margins, cost per Table 1 state "
                             "(or --x0). JSON keys: controller, config, terminal, facets, budget_s, mode, "
                             "period_s, delta, N, duration_s, samples, deadline_misses, fallbacks, "
                             "late_solutions_replaced, latency_us, cost_total, states [per state: "
                             "x0_physical, x0, samples, deadline_misses, fallbacks, late_solutions_replaced, "
                             "status_counts, latency_us, osqp_time_limit_us, osqp_iterations, cost, "
                             "input_margin, state_margin (rad), max_input_violation, max_state_violation, "
                             "inputs_finite, terminal_time, startup_s; paced: release_late_us, overruns], "
                             "note. " + LOOP_NOTE)
    _add_problem(loop)
    _add_rti_options(loop)
    loop.add_argument("--budget", type=_duration_s, default=None, metavar="TIME",
                      help="compute budget per sample, e.g. 1ms, 100us, 1us, 0.2s or delta (default delta)")
    loop.add_argument("--paced", action="store_true",
                      help="pace the loop in wall-clock time (sleep to the period) instead of as fast as possible")
    loop.add_argument("--period", type=_duration_s, default=None, metavar="TIME",
                      help="wall-clock period with --paced (default delta: real time)")
    _add_x0(loop, required=False)
    _add_duration(loop, "simulated time per state")

    prof = _verb(sub, _cmd_profile, "profile", help="latency profile: percentiles, per-step breakdown, histogram and time-series PNGs",
                 description="Per-phase latency over the four Table 1 closed loops (or --x0) and the "
                             "per-step breakdown (linearisation kernel, QP data update, OSQP updates, OSQP "
                             "solve as OSQP reports it, Python overhead). JSON keys: latency_us {prepare, "
                             "feedback, total} x {p50, p90, p99, max}, breakdown_us {linearisation_kernel, "
                             "qp_data_update, osqp_update_matrices, osqp_update_bounds, osqp_solve, "
                             "osqp_solve_call, python_overhead, total} x {p50, p90, p99, max, mean}, "
                             "osqp_iterations, status_counts, active_constraint_steps, steps, loops, "
                             "instrumentation_us, controller, config, N, M, delta, plots, note, terminal, terminal_rows, "
                             "facets.")
    _add_problem(prof)
    _add_rti_options(prof)
    _add_x0(prof, required=False)
    _add_duration(prof, "simulated time per state")
    _add_out(prof)
    prof.add_argument("--histogram", default="rti_qih_latency_hist.png", metavar="PATH",
                      help="PNG of the per-phase histograms (default rti_qih_latency_hist.png)")
    prof.add_argument("--timeseries", default="rti_qih_latency_timeseries.png", metavar="PATH",
                      help="PNG of latency over the closed loops with active constraints "
                           "(default rti_qih_latency_timeseries.png)")
    prof.add_argument("--no-plot", action="store_true", help="do not write the PNGs")

    reg = _verb(sub, _cmd_region, "region",
                help="minimal-horizon map over initial states (phi, r): the region of attraction per horizon",
                description="The shortest feasible horizon T_p (a multiple of delta up to --max-horizon) of "
                            "Problem 1 at t = 0 from every grid state (phi [deg], --dphi, r [m], --dr), by the "
                            "reference NLP's feasibility verdict; computed by local processes (default: all "
                            "cores; --workers 1: in this process) or a Dask cluster (--scheduler). JSON keys: "
                            "controller, config, phi_deg, r, dphi, dr, min_horizon_s [i_phi][j_r] (null: none "
                            "up to the maximum), max_horizon_s, feasible_fraction {T_p: fraction of the grid "
                            "with a shortest horizon <= T_p}, points, wall_time_s, workers, engine (local or "
                            "dask), scheduler. A progress bar on a terminal (stderr), none with --json.")
    _add_problem(reg)
    grid_axis = _argument_type(lambda text: parse_axis(text, "value"))
    reg.add_argument("--phi", type=grid_axis, required=True, metavar="START:STOP:STEP",
                     help="grid of phi [deg] (physical angle, the bound is 0..270); STOP is included when on the "
                          "grid: 0:270:270 is {0, 270}")
    reg.add_argument("--r", type=grid_axis, required=True, metavar="START:STOP:STEP", help="grid of r [m], r > 0")
    reg.add_argument("--dphi", type=_finite_float, default=0.0, metavar="V", help="phi' [rad/s] of every state (default 0)")
    reg.add_argument("--dr", type=_finite_float, default=0.0, metavar="V", help="r' [m/s] of every state (default 0)")
    reg.add_argument("--max-horizon", type=_positive_float, default=4.0, metavar="S",
                     help="longest horizon tried [s], a multiple of delta (default 4)")
    engine = reg.add_mutually_exclusive_group()
    engine.add_argument("--workers", type=_positive_int, default=None, metavar="N",
                        help="local processes (default: all cores)")
    engine.add_argument("--scheduler", default=None, metavar="ADDRESS",
                        help="Dask scheduler, e.g. tcp://host:8786 (needs the [dask] extra; rti_qih on the workers)")
    reg.add_argument("--resume", default=None, metavar="FILE",
                     help=f"append every finished point to FILE (one JSON line each) and skip the points already "
                          f"in it; a file of another grid or problem is refused; required above "
                          f"{REGION_MAX_POINTS} points")
    reg.add_argument("--plot", default=None, metavar="PATH", help="PNG heatmap of the map")
    return parser


def main(argv=None) -> int:
    """Run the CLI on argv (default sys.argv[1:]); returns the exit status (0, or 2 on an error)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        args.run(args)
    except (CliError, ValueError, TypeError) as exc:
        msg = " ".join(str(exc).split())
        print(f"{PROG}: error: {msg}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # stdout closed early (e.g. piped into head): not an error of the run
        sys.stdout = open(os.devnull, "w")
        return 0
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
