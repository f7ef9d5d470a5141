"""Closed-loop simulation (9): a controller against a plant integrated independently of it.

The plant is RK4 with a step ``plant_substeps`` times finer than the sampling time (default
200 steps per sample; error far below the controller's RK4) on its own Model instance, so
parameter mismatch is a different Model.  Inputs are held over each sampling interval.
Recorded: sampling instants, states, inputs, the controller's stage-cost integral along the
plant (Simpson's rule on the fine grid), constraint margins on the fine grid (also between
samples), and when the state first enters the terminal region.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from rti_qih.model import Model
from rti_qih.ocp import OCP
from rti_qih.validation import as_finite_array, positive_float, positive_int

#: Memory of a closed loop's fine-grid record and its evaluation (see :func:`max_samples`).
MAX_RECORD_BYTES = 2 << 30
#: The most samples of one closed loop (its per-sample arrays; 10^7 is 23 days at delta = 0.2 s).
MAX_SAMPLES = 10_000_000


class Controller(Protocol):
    """What the closed loop needs of a controller."""

    def reset(self, x0: np.ndarray): ...

    def step(self, x: np.ndarray) -> np.ndarray: ...


@dataclass
class ClosedLoopResult:
    """t (K+1,) sampling instants [s]; x (K+1, nx) plant states at t; u (K, nu) inputs on [t_k, t_k+1).

    cost: integral of the controller's stage cost F along the plant over the duration.
    max_input_violation / max_state_violation: largest violation of U / of the path bounds on the
    fine plant grid (0 when respected).  max_abs_path: largest |h(x)| on the fine grid.
    terminal_time: first t_k with E(x_k) <= alpha (None if never).  cpu_time_s: time spent in
    the controller's reset and step calls.  path_min, path_max (nh,): extremes of h(x) on the fine
    grid.  t_fine, x_fine: the plant on its fine grid (None when simulated with fine_grid=False).
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    cost: float
    max_input_violation: float
    max_state_violation: float
    max_abs_path: float
    terminal_time: float | None
    cpu_time_s: float
    startup_time_s: float
    path_min: np.ndarray
    path_max: np.ndarray
    t_fine: np.ndarray | None = field(repr=False)
    x_fine: np.ndarray | None = field(repr=False)

    @property
    def terminal_reached(self) -> bool:
        return self.terminal_time is not None


def simulate(controller: Controller, ocp: OCP, x0, duration: float = 10.0, *, plant: Model | None = None,
             plant_substeps: int = 200, input_disturbance: Callable | None = None,
             measurement_noise: Callable | None = None, fine_grid: bool = True) -> ClosedLoopResult:
    """Run ``controller`` for ``duration`` [s] from x0 (nx,) on ``plant`` (default: ocp.model).

    input_disturbance(k, u) -> u_plant and measurement_noise(k, x) -> x_measured are optional
    hooks (k the sample index) for disturbance and noise studies.  fine_grid: keep the plant on
    its fine grid (``t_fine``, ``x_fine``; at most :func:`max_samples` samples, a one-line
    ValueError beyond, before anything is allocated); False streams it (cost, margins and
    violations are the same; memory about (nx + nu) doubles per sample, at most MAX_SAMPLES).
    """
    model = ocp.model
    plant = model if plant is None else plant
    if not isinstance(plant, Model):
        raise TypeError(f"plant: expected an rti_qih.Model, got {type(plant).__name__}")
    if (plant.nx, plant.nu) != (model.nx, model.nu):
        raise ValueError(f"plant: expected a model with nx={model.nx}, nu={model.nu} like the OCP's, got "
                         f"nx={plant.nx}, nu={plant.nu}")
    x0 = as_finite_array(x0, "x0", (model.nx,))
    if not isinstance(fine_grid, (bool, np.bool_)):
        raise TypeError(f"fine_grid: expected True or False, got {fine_grid!r}")
    K = sample_count(ocp, duration, fine_grid=fine_grid, plant_substeps=plant_substeps)
    substeps = int(plant_substeps)  # checked by sample_count
    nx, nu = model.nx, model.nu
    hp = ocp.delta / substeps
    t = np.arange(K + 1) * ocp.delta
    xs = np.empty((K + 1, nx))
    us = np.empty((K, nu))
    x_fine = np.empty((K * substeps + 1, nx)) if fine_grid else None
    seg_x = np.empty((substeps + 1, nx))  # the plant over one sample (both ends)
    seg_u = np.empty((substeps + 1, nu))
    xs[0] = x0
    W, kind = ocp.W, ocp.terminal.kind
    cost, input_violation = 0.0, 0.0
    h_lo, h_hi = np.full(model.nh, np.inf), np.full(model.nh, -np.inf)
    cpu = 0.0
    t0 = time.perf_counter()
    controller.reset(x0)
    startup = time.perf_counter() - t0
    cpu += startup
    for k in range(K):
        measured = xs[k] if measurement_noise is None else as_finite_array(
            measurement_noise(k, xs[k].copy()), "measurement_noise (its return value)", (nx,))
        t0 = time.perf_counter()
        u = controller.step(measured)
        cpu += time.perf_counter() - t0
        us[k] = u
        u_plant = u if input_disturbance is None else as_finite_array(
            input_disturbance(k, u.copy()), "input_disturbance (its return value)", (nu,))
        seg_x[0] = xs[k]
        for j in range(substeps):
            plant.kernels.rk4_simulate(seg_x[j], u_plant, plant.p, hp, 1, seg_x[j + 1])
        xs[k + 1] = seg_x[substeps]
        if fine_grid:
            x_fine[k * substeps:(k + 1) * substeps + 1] = seg_x
        # stage cost of the controller along the plant (Simpson's rule); the input on [t_k, t_k+1)
        # holds up to t_k+1 (the same input at both ends of the sample)
        seg_u[:] = u_plant
        y, _, _ = model.stage_output(seg_x, seg_u, kind)
        cost += _simpson(np.einsum("ni,ij,nj->n", y, W, y), hp)
        hv = model.path(seg_x)
        np.minimum(h_lo, hv.min(axis=0, initial=np.inf), out=h_lo)
        np.maximum(h_hi, hv.max(axis=0, initial=-np.inf), out=h_hi)
        input_violation = max(input_violation, float(np.max(np.maximum(u - ocp.u_max, ocp.u_min - u), initial=0.0)))
    state_violation = float(np.max(np.maximum(h_hi - ocp.h_max, ocp.h_min - h_lo), initial=0.0))
    levels = ocp.terminal.level(model, xs)
    inside = np.flatnonzero(levels <= ocp.terminal.alpha)
    return ClosedLoopResult(t, xs, us, float(cost), max(input_violation, 0.0), max(state_violation, 0.0),
                            float(np.max(np.maximum(np.abs(h_lo), np.abs(h_hi)), initial=0.0)),
                            float(t[inside[0]]) if inside.size else None, cpu, startup, h_lo, h_hi,
                            np.arange(K * substeps + 1) * hp if fine_grid else None, x_fine)


def sample_count(ocp: OCP, duration, *, fine_grid: bool = True, plant_substeps: int = 200) -> int:
    """The number of samples K of a closed loop of ``duration`` [s] (K delta = duration).

    A ValueError naming ``duration`` when it is not a positive multiple of delta, or beyond what
    the loop records: :func:`max_samples` with the plant's fine grid (``fine_grid=True``, the
    plant's ``plant_substeps`` points per sample, a positive integer), else MAX_SAMPLES (streamed)."""
    plant_substeps = positive_int(plant_substeps, "plant_substeps")
    duration = positive_float(duration, "duration")
    K = int(round(duration / ocp.delta))
    if K < 1 or abs(K * ocp.delta - duration) > 1e-9 * duration:
        raise ValueError(f"duration: expected a positive multiple of delta={ocp.delta} s, got {duration}")
    limit = max_samples(ocp.model, plant_substeps) if fine_grid else MAX_SAMPLES
    if K > limit:
        raise ValueError(f"duration: at most {limit * ocp.delta:.6g} s ({limit} samples of delta = {ocp.delta:g} s) "
                         + (f"fit the {MAX_RECORD_BYTES >> 30} GiB record of the plant's fine grid ({plant_substeps} "
                            "points per sample; fine_grid=False streams it)" if fine_grid else
                            "per closed loop") + f", got {duration:g} s")
    return K


def max_samples(model: Model, plant_substeps: int = 200) -> int:
    """The most samples a closed loop with the fine-grid record (``fine_grid=True``) takes: the
    record and its evaluation (states, inputs, stage outputs and their Jacobians, path values:
    2 (nx + nu) + ny (1 + nx + nu) + nh + 1 doubles per fine point) within MAX_RECORD_BYTES."""
    ny = model.nx + model.nu
    per_point = 8 * (2 * (model.nx + model.nu) + ny * (1 + model.nx + model.nu) + model.nh + 1)
    return min(MAX_SAMPLES, MAX_RECORD_BYTES // (per_point * plant_substeps))


def _simpson(values: np.ndarray, h: float) -> float:
    """Composite Simpson's rule on an odd number of equally spaced samples (even intervals);
    the trapezoid rule closes an odd interval count."""
    n = values.size - 1
    if n % 2:
        return float(np.trapezoid(values, dx=h))
    return float(h / 3.0 * (values[0] + values[-1] + 4.0 * values[1:-1:2].sum() + 2.0 * values[2:-1:2].sum()))
