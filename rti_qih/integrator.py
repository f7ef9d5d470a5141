"""Fixed-step RK4 over sampling intervals with exact forward sensitivities (NumPy-facing API).

The kernels themselves are generated per model (``codegen/templates/rk4_kernels.py.in``);
this module validates arguments and owns the preallocated output arrays.
"""
from __future__ import annotations

import numpy as np

from rti_qih.model import Model
from rti_qih.validation import as_finite_array, positive_float, positive_int


def integrate(model: Model, x, u, dt: float, steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """RK4 over one interval of length ``dt`` [s] in ``steps`` equal steps, input held constant.

    Returns (x_next (nx,), A = d x_next / d x (nx, nx), B = d x_next / d u (nx, nu)); A and B are
    the exact derivatives of the RK4 map (forward sensitivity propagation).
    """
    lin = IntervalLinearisation(model, 1, steps)
    x = as_finite_array(x, "x", (model.nx,))
    u = as_finite_array(u, "u", (model.nu,))
    lin.evaluate(np.stack([x, x]), u[None, :], positive_float(dt, "dt") / lin.M)
    return lin.xsub[0, -1].copy(), lin.A(0).copy(), lin.B(0).copy()


class IntervalLinearisation:
    """Preallocated outputs of the all-intervals kernel ``linearize_all`` for N intervals of M steps.

    After :meth:`evaluate`, per interval k: ``xsub[k]`` (M+1, nx) grid states, ``Ssub[k]``
    (M+1, nx, nw) their sensitivities to w_k = (x_k, u_k), ``q[k]`` the stage-cost integral,
    ``g[k]`` (nw,) its gradient, ``H[k]`` (nw, nw) its Gauss-Newton Hessian, ``hsub[k]`` (M, nh)
    and ``Jhsub[k]`` (M, nh, nw) the path functions at grid points 1..M, ``defects[k]`` (nx,).
    A controller's compiled phases (rti_qih.rti_phases) refill these arrays through the kernel's
    real-time form ``linearize_all_work``, which writes of the grid states only the interval ends
    ``xsub[k, M]``, ``Ssub[k, M]`` (the points between then hold an earlier evaluation's).
    """

    def __init__(self, model: Model, N: int, M: int, kind=0, W=None):
        self.model = model
        self.N = positive_int(N, "N")
        self.M = positive_int(M, "steps")
        self.kind = model.kind(kind)
        nx, nu, nh = model.nx, model.nu, model.nh
        nw = nx + nu
        self.W = np.eye(nw) if W is None else as_finite_array(W, "W", (nw, nw))
        self.w_diag = bool(np.count_nonzero(self.W - np.diag(np.diag(self.W))) == 0)
        self.xsub = np.zeros((N, M + 1, nx))
        self.Ssub = np.zeros((N, M + 1, nx, nw))
        self.q = np.zeros(N)
        self.g = np.zeros((N, nw))
        self.H = np.zeros((N, nw, nw))
        self.hsub = np.zeros((N, M, nh))
        self.Jhsub = np.zeros((N, M, nh, nw))
        self.defects = np.zeros((N, nx))

    def evaluate(self, xs: np.ndarray, us: np.ndarray, h: float) -> float:
        """Linearise at nodes xs (N+1, nx), inputs us (N, nu) with step h [s]; returns the total
        stage cost.  Arrays must be float64 and C-contiguous (not re-validated: hot path)."""
        return self.model.kernels.linearize_all(
            xs, us, self.model.p, h, self.M, self.kind, self.W, self.w_diag, self.xsub, self.Ssub,
            self.q, self.g, self.H, self.hsub, self.Jhsub, self.defects)

    def A(self, k: int) -> np.ndarray:
        """d x_end / d x_k of interval k (nx, nx) (a view)."""
        return self.Ssub[k, self.M, :, : self.model.nx]

    def B(self, k: int) -> np.ndarray:
        """d x_end / d u_k of interval k (nx, nu) (a view)."""
        return self.Ssub[k, self.M, :, self.model.nx:]


def rollout(model: Model, x0, us, h: float, M: int) -> np.ndarray:
    """Simulate the controller's RK4 discretisation from x0 under inputs us (N, nu) -> nodes (N+1, nx)."""
    x0 = as_finite_array(x0, "x0", (model.nx,))
    us = as_finite_array(us, "us", (..., model.nu))
    xs = np.empty((us.shape[0] + 1, model.nx))
    xs[0] = x0
    for k in range(us.shape[0]):
        model.kernels.rk4_simulate(xs[k], us[k], model.p, h, M, xs[k + 1])
    return xs
