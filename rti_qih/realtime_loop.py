"""The time-budgeted real-time loop: an RTI controller against the simulated plant with a
per-sample compute budget.

Per sample k (the plant is :func:`rti_qih.closed_loop.simulate`, RK4 on its own fine grid):

  state x_k arrives   (paced mode: at wall time t_start + k * period; the loop sleeps until then)
  feedback window     OSQP's time limit is set from what is left of the budget after this sample's
                      preparation, minus a reserve for the feedback phase's work outside OSQP;
                      ``feedback(x_k)``; the deadline decision; the input u_k is sent.
  preparation window  right after sending: bookkeeping, ``prepare()`` for sample k+1 (shift,
                      linearise, OSQP update, and with presolve=True the solve at the predicted state, whose OSQP
                      time limit is the budget less the feedback reserve), the fallback input of
                      sample k+1.

Compute of sample k = its preparation window (run after u_{k-1} was sent) + its feedback window,
both measured with ``time.perf_counter_ns``.  The sample **misses its deadline** when the compute
exceeds the budget.  Applied input of a missed sample (the fallback of rti.py, docs/design.md §8): the
first input of the prepared (shifted previous) plan clipped to U.  Two cases:

  * OSQP stopped at its time limit (or did not converge): the controller itself applied that
    fallback and left its plan untouched (rti.py's semantics).
  * OSQP returned ``solved`` but the wall clock says the deadline passed: the solution came too
    late to be sent, so the loop sends the same fallback instead (held over the whole sample, the
    conservative model of "the actuator got the fallback at the deadline"); the late solution is
    kept as the controller's linearisation trajectory for the next sample (it is a valid, better
    linearisation point; only its first input was not applied in time).

Either way the applied input is finite and inside U, so a budget too small to ever solve (1 us)
runs open-loop on the shifted plan and is reported honestly: every sample missed, every input
a fallback.  OSQP's time limit counts its own update time too (``info.run_time``), so it stops
a few microseconds earlier than the wall-clock remainder (conservative).  The reserve is a running
estimate (mean + :data:`RESERVE_DEVIATIONS` mean absolute deviations, exponentially weighted) of the feedback phase's
non-OSQP time, starting at :data:`INITIAL_RESERVE_S`.  Python's cyclic garbage collector is off
during the timed loop (reference counting still frees memory) and restored afterwards.
"""
from __future__ import annotations

import gc
import math
import sys
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from rti_qih.closed_loop import ClosedLoopResult, sample_count, simulate
from rti_qih.latency import percentiles_us, phase_latency_us
from rti_qih.ocp import OCP
from rti_qih.rti import RTIController
from rti_qih.validation import forwarded_options, positive_float

#: Reserve for the feedback phase's work outside OSQP before any sample was observed [s].
INITIAL_RESERVE_S = 25e-6
#: The reserve is the running mean of the feedback phase's non-OSQP time plus this many mean
#: absolute deviations.
RESERVE_DEVIATIONS = 2.0
#: Smallest OSQP time limit (OSQP rejects 0; this stops it before its first iteration) [s].
MIN_TIME_LIMIT_S = 1e-9
#: OSQP's "no limit" value (its default time_limit) [s].
NO_TIME_LIMIT_S = 1e10
#: The paced loop sleeps until this close to the release time, then spins [s].
SPIN_S = 300e-6


@dataclass
class LoopSteps:
    """Per-sample records of one budgeted loop (arrays of length K, the number of samples).

    prepare_ns, feedback_ns, compute_ns [ns]: the preparation window, the feedback window and their
    sum; time_limit_s: OSQP's time limit in that sample; missed: compute over budget; fallback: the
    applied input is the fallback (the controller's own, or the loop's replacement of a late
    solution); late_solution: OSQP solved but after the deadline (replaced by the fallback);
    status: the controller's step status names; iterations, osqp_solve_ns: OSQP's report;
    release_late_ns (paced mode): how late the loop was ready for x_k after its release time
    (0 when on time).
    """

    prepare_ns: np.ndarray
    feedback_ns: np.ndarray
    compute_ns: np.ndarray
    time_limit_s: np.ndarray
    missed: np.ndarray
    fallback: np.ndarray
    late_solution: np.ndarray
    status: list[str]
    iterations: np.ndarray
    osqp_solve_ns: np.ndarray
    release_late_ns: np.ndarray


class BudgetedController:
    """An :class:`RTIController` run under a per-sample compute budget (the Controller protocol of
    :mod:`rti_qih.closed_loop`: ``reset(x0)``, ``step(x) -> u``).

    budget_s: compute budget per sample [s] (prepare + feedback windows).
    period_s: None runs as fast as possible; a period [s] paces the loop in wall-clock time
      (state k is released at start + k * period_s).
    on_step(k, compute_ns, misses): called after each sample's preparation window, outside the
      timed windows (live status).
    capacity: samples recorded (one closed loop).
    """

    def __init__(self, ctrl: RTIController, budget_s: float, *, period_s: float | None = None,
                 on_step: Callable[[int, int, int], None] | None = None, capacity: int = 20000):
        if not isinstance(ctrl, RTIController):
            raise TypeError(f"ctrl: expected an RTIController, got {type(ctrl).__name__}")
        self.ctrl = ctrl
        self.budget_s = positive_float(budget_s, "budget_s")
        self.period_s = None if period_s is None else positive_float(period_s, "period_s")
        self.on_step = on_step
        self.capacity = int(capacity)
        n = self.capacity
        self._prep = np.zeros(n, dtype=np.int64)
        self._feed = np.zeros(n, dtype=np.int64)
        self._limit = np.zeros(n)
        self._missed = np.zeros(n, dtype=bool)
        self._fallback = np.zeros(n, dtype=bool)
        self._late = np.zeros(n, dtype=bool)
        self._release_late = np.zeros(n, dtype=np.int64)
        self._u_fb = np.zeros(ctrl.model.nu)
        self.count = 0
        self.misses = 0

    # -- the loop ------------------------------------------------------------------------
    def reset(self, x0) -> None:
        """Start-up SQP at x0 (not budgeted, reported as ctrl.startup), then the first preparation."""
        c = self.ctrl
        c.reset(x0)
        self.count = self.misses = 0
        self._reserve_ns = INITIAL_RESERVE_S * 1e9
        self._reserve_dev_ns = 0.0
        self._budget_ns = int(round(self.budget_s * 1e9))
        self._u_min, self._u_max = c.ocp.u_min, c.ocp.u_max
        t0 = time.perf_counter_ns()
        self._prepare_within_budget()
        self._prep_ns = time.perf_counter_ns() - t0
        self._release0 = 0

    def _prepare_within_budget(self) -> None:
        """prepare() (with presolve: OSQP's time limit for its solve at the budget less the
        feedback reserve), then the fallback input of the next sample."""
        c = self.ctrl
        if c.presolve:  # the only solve in the preparation
            left_ns = self._budget_ns - self._reserve_ns - RESERVE_DEVIATIONS * self._reserve_dev_ns
            c.solver.set_time_limit(max(left_ns * 1e-9, MIN_TIME_LIMIT_S))
        c.prepare()
        np.clip(c.us[0], self._u_min, self._u_max, out=self._u_fb)

    def step(self, x) -> np.ndarray:
        """The feedback window of sample k at the measured state x, then the preparation of k+1."""
        c, k = self.ctrl, self.count
        if k >= self.capacity:
            raise ValueError(f"capacity: {self.capacity} samples recorded already; make a new BudgetedController")
        if self.period_s is not None:
            if k == 0:  # sample 0 is released when the loop starts
                self._release0 = time.perf_counter_ns()
                self._release_late[0] = 0
            else:
                self._release_late[k] = self._wait_release(self._release0 + int(round(k * self.period_s * 1e9)))
        t0 = time.perf_counter_ns()
        # ---- feedback window ----
        left_ns = self._budget_ns - self._prep_ns - self._reserve_ns - RESERVE_DEVIATIONS * self._reserve_dev_ns
        limit = max(left_ns * 1e-9, MIN_TIME_LIMIT_S)
        c.solver.set_time_limit(limit)
        u = c.feedback(x)
        rec = c.records
        i = (rec.count - 1) % rec.capacity
        solved = rec.status[i] >= 0
        feed_ns = time.perf_counter_ns() - t0  # the decision (and send) time of sample k
        missed = self._prep_ns + feed_ns > self._budget_ns
        if missed and solved:  # late solution: the fallback was due at the deadline
            u[:] = self._u_fb
        # ---- u sent; preparation window of sample k+1 ----
        t1 = time.perf_counter_ns()
        self._prep[k], self._feed[k], self._limit[k] = self._prep_ns, feed_ns, limit
        self._missed[k], self._late[k] = missed, missed and solved
        self._fallback[k] = missed or not solved
        self.misses += missed
        self.count = k + 1
        obs = feed_ns - rec.osqp_solve_ns[i]  # feedback-phase time outside OSQP's solve
        dev = abs(obs - self._reserve_ns)
        self._reserve_ns += 0.1 * (obs - self._reserve_ns)
        self._reserve_dev_ns += 0.1 * (dev - self._reserve_dev_ns)
        self._prepare_within_budget()
        self._prep_ns = time.perf_counter_ns() - t1
        if self.on_step is not None:
            self.on_step(k, self._prep[k] + self._feed[k], self.misses)
        return u

    @staticmethod
    def _wait_release(release_ns: int) -> int:
        """Sleep, then spin, until release_ns (perf_counter_ns); returns how late the loop was [ns]."""
        now = time.perf_counter_ns()
        if now >= release_ns:
            return now - release_ns
        coarse = (release_ns - now) * 1e-9 - SPIN_S
        if coarse > 0:
            time.sleep(coarse)
        while time.perf_counter_ns() < release_ns:
            pass
        return 0

    def steps(self) -> LoopSteps:
        """The records of the samples run since the last reset."""
        K, rec = self.count, self.ctrl.records
        if rec.count < K or rec.count > rec.capacity:
            raise ValueError("the controller's records do not hold this loop (record_capacity too small, "
                             "or steps taken outside the loop)")
        sl = slice(0, K)
        return LoopSteps(self._prep[sl].copy(), self._feed[sl].copy(), self._prep[sl] + self._feed[sl],
                         self._limit[sl].copy(), self._missed[sl].copy(), self._fallback[sl].copy(),
                         self._late[sl].copy(), rec.status_names()[-K:], rec.view("iterations")[-K:].copy(),
                         rec.view("osqp_solve_ns")[-K:].copy(), self._release_late[sl].copy())


@dataclass
class LoopResult:
    """One budgeted closed loop: the plant (:class:`ClosedLoopResult`), the per-sample records, and
    the budget and period it ran with [s]."""

    closed_loop: ClosedLoopResult
    steps: LoopSteps
    budget_s: float
    period_s: float | None
    startup_time_s: float
    x0: np.ndarray = field(repr=False)


def run_loop(ctrl: RTIController, ocp: OCP, x0, duration: float = 10.0, *, budget_s: float | None = None,
             period_s: float | None = None, on_step: Callable | None = None, **simulate_options) -> LoopResult:
    """Run ``ctrl`` for ``duration`` [s] from x0 under the budget (default: the sampling time delta).

    period_s: None as fast as possible, else the paced wall-clock period [s].  simulate_options go
    to :func:`rti_qih.closed_loop.simulate` (plant, plant_substeps, input_disturbance,
    measurement_noise, fine_grid: False for long loops, which then stream the plant's fine grid).  OSQP's time limit is back at "none" afterwards.
    """
    forwarded_options(simulate_options, simulate, "run_loop")
    budget_s = ocp.delta if budget_s is None else budget_s
    K = sample_count(ocp, duration, fine_grid=simulate_options.get("fine_grid", True),
                     plant_substeps=simulate_options.get("plant_substeps", 200))
    loop = BudgetedController(ctrl, budget_s, period_s=period_s, on_step=on_step, capacity=max(K, 1))
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        res = simulate(loop, ocp, x0, duration, **simulate_options)
    finally:
        if gc_was_enabled:
            gc.enable()
        ctrl.solver.set_time_limit(NO_TIME_LIMIT_S)
    return LoopResult(res, loop.steps(), float(budget_s), period_s, ctrl.startup.time_s, np.asarray(x0, float))


# -- summary ---------------------------------------------------------------------------------
def loop_summary(result: LoopResult, ocp: OCP) -> dict:
    """Misses, fallbacks, latency percentiles, constraint margins and cost of one loop (JSON-able);
    state_margin is None for a model without path constraints."""
    s, res = result.steps, result.closed_loop
    u_abs_max = np.abs(res.u).max(axis=0)
    counts: dict[str, int] = {}
    for name in s.status:
        counts[name] = counts.get(name, 0) + 1
    out = {
        "samples": int(s.compute_ns.size),
        "deadline_misses": int(s.missed.sum()),
        "fallbacks": int(s.fallback.sum()),
        "late_solutions_replaced": int(s.late_solution.sum()),
        "status_counts": counts,
        "latency_us": {**phase_latency_us(s.prepare_ns, s.feedback_ns)},
        "osqp_time_limit_us": percentiles_us(s.time_limit_s * 1e9),
        "osqp_iterations": {"p50": float(np.median(s.iterations)), "max": int(s.iterations.max())},
        "cost": res.cost,
        "input_margin": (np.asarray(ocp.u_max) - u_abs_max).tolist(),
        "state_margin": (float(min(np.min(ocp.h_max - res.path_max), np.min(res.path_min - ocp.h_min)))
                         if ocp.model.nh else None),  # no path constraints: no margin
        "max_input_violation": res.max_input_violation,
        "max_state_violation": res.max_state_violation,
        "inputs_finite": bool(np.all(np.isfinite(res.u))),
        "terminal_time": res.terminal_time,
        "startup_s": result.startup_time_s,
    }
    if result.period_s is not None:
        out["release_late_us"] = percentiles_us(s.release_late_ns)
        out["overruns"] = int((s.release_late_ns > 0).sum())
    return out


def combined_summary(results: list[LoopResult]) -> dict:
    """Totals over several loops: misses, fallbacks, samples and latency percentiles of all samples."""
    prep = np.concatenate([r.steps.prepare_ns for r in results])
    feed = np.concatenate([r.steps.feedback_ns for r in results])
    return {
        "samples": int(prep.size),
        "deadline_misses": int(sum(r.steps.missed.sum() for r in results)),
        "fallbacks": int(sum(r.steps.fallback.sum() for r in results)),
        "late_solutions_replaced": int(sum(r.steps.late_solution.sum() for r in results)),
        "latency_us": phase_latency_us(prep, feed),
        "cost_total": float(sum(r.closed_loop.cost for r in results)),
    }


class StatusLine:
    """A live one-line status (sample, latency, misses) on a terminal, at most every ``interval_s``."""

    def __init__(self, label: str, stream=None, interval_s: float = 0.1):
        self.label, self.stream, self.interval_s = label, stream or sys.stdout, interval_s
        self._last = -math.inf

    def __call__(self, k: int, compute_ns: int, misses: int) -> None:
        now = time.monotonic()
        if now - self._last < self.interval_s:
            return
        self._last = now
        self.stream.write(f"\r{self.label}  sample {k + 1:5d}  compute {compute_ns * 1e-3:9.1f} us  "
                          f"misses {misses:5d}\x1b[K")
        self.stream.flush()

    def close(self) -> None:
        self.stream.write("\r\x1b[K")
        self.stream.flush()
