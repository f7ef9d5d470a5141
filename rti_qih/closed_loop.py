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
    the controller's reset and step calls.  t_fine, x_fine: the plant on its fine grid.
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
    t_fine: np.ndarray = field(repr=False)
    x_fine: np.ndarray = field(repr=False)

    @property
    def terminal_reached(self) -> bool:
        return self.terminal_time is not None


def simulate(controller: Controller, ocp: OCP, x0, duration: float = 10.0, *, plant: Model | None = None,
             plant_substeps: int = 200, input_disturbance: Callable | None = None,
             measurement_noise: Callable | None = None) -> ClosedLoopResult:
    """Run ``controller`` for ``duration`` [s] from x0 (nx,) on ``plant`` (default: ocp.model).

    input_disturbance(k, u) -> u_plant and measurement_noise(k, x) -> x_measured are optional
    hooks (k the sample index) for disturbance and noise studies.
    """
    model = ocp.model
    plant = model if plant is None else plant
    if not isinstance(plant, Model):
        raise TypeError(f"plant: expected an rti_qih.Model, got {type(plant).__name__}")
    if (plant.nx, plant.nu) != (model.nx, model.nu):
        raise ValueError(f"plant: expected a model with nx={model.nx}, nu={model.nu} like the OCP's, got "
                         f"nx={plant.nx}, nu={plant.nu}")
    x0 = as_finite_array(x0, "x0", (model.nx,))
    duration = positive_float(duration, "duration")
    substeps = positive_int(plant_substeps, "plant_substeps")
    K = int(round(duration / ocp.delta))
    if K < 1 or abs(K * ocp.delta - duration) > 1e-9 * duration:
        raise ValueError(f"duration: expected a positive multiple of delta={ocp.delta} s, got {duration}")
    nx, nu = model.nx, model.nu
    hp = ocp.delta / substeps
    t = np.arange(K + 1) * ocp.delta
    xs = np.empty((K + 1, nx))
    us = np.empty((K, nu))
    x_fine = np.empty((K * substeps + 1, nx))
    u_fine = np.empty((K * substeps + 1, nu))
    xs[0] = x_fine[0] = x0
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
        base = k * substeps
        for j in range(substeps):
            plant.kernels.rk4_simulate(x_fine[base + j], u_plant, plant.p, hp, 1, x_fine[base + j + 1])
        u_fine[base:base + substeps] = u_plant
        xs[k + 1] = x_fine[base + substeps]
    u_fine[-1] = us[-1]
    # stage cost of the controller along the plant: Simpson's rule per interval (even substeps)
    y, _, _ = model.stage_output(x_fine, u_fine, ocp.terminal.kind)
    W = ocp.W
    F = np.einsum("ni,ij,nj->n", y, W, y)
    cost = 0.0
    for k in range(K):
        seg = F[k * substeps:(k + 1) * substeps + 1].copy()
        y_end, _, _ = model.stage_output(x_fine[(k + 1) * substeps], us[k], ocp.terminal.kind)
        seg[-1] = y_end @ W @ y_end  # the input on [t_k, t_k+1) holds up to t_k+1
        cost += _simpson(seg, hp)
    hvals = model.path(x_fine)
    state_violation = float(np.max(np.maximum(hvals - ocp.h_max, ocp.h_min - hvals), initial=0.0))
    input_violation = float(np.max(np.maximum(us - ocp.u_max, ocp.u_min - us), initial=0.0))
    levels = ocp.terminal.level(model, xs)
    inside = np.flatnonzero(levels <= ocp.terminal.alpha)
    return ClosedLoopResult(t, xs, us, float(cost), max(input_violation, 0.0), max(state_violation, 0.0),
                            float(np.max(np.abs(hvals), initial=0.0)), float(t[inside[0]]) if inside.size else None,
                            cpu, startup, np.arange(K * substeps + 1) * hp, x_fine)


def _simpson(values: np.ndarray, h: float) -> float:
    """Composite Simpson's rule on an odd number of equally spaced samples (even intervals);
    the trapezoid rule closes an odd interval count."""
    n = values.size - 1
    if n % 2:
        return float(np.trapezoid(values, dx=h))
    return float(h / 3.0 * (values[0] + values[-1] + 4.0 * values[1:-1:2].sum() + 2.0 * values[2:-1:2].sum()))
