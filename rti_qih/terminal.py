"""Terminal ingredients of the quasi-infinite-horizon scheme: K, P, the law k(x) and the level alpha.

Controller A (Section 4, Steps 1-4): feedback linearisation (18); K the LQR gain of the linear
z-system (26); P from the Lyapunov equation (21); E(x) = Phi(x)' P Phi(x) (22b); k(x) = (19);
alpha the largest level with Omega in X and k(Omega) in U (Step 4).
Controller B (reference [6]): K the LQR gain of the Jacobian linearisation; P from the
kappa-shifted Lyapunov equation (A_K + kappa I)' P + P (A_K + kappa I) = -(Q + K' R K); k(x) = K x;
alpha_1 the largest level with K x in U and x in X, alpha <= alpha_1 the largest level on which
x' P phi(x) <= kappa x' P x, phi(x) = f(x, K x) - A_K x -- equivalently, condition (4) with
F = x' Q x + u' R u.

The level (`_largest_level`) is the infimum of E over the points where some condition fails,
computed per condition in two stages:
1. dense sampling: rays x = s d from the origin (d spread over the unit sphere of E's quadratic
   form at 0, s on a radial grid covering the interior shells and beyond), the first crossing of
   each condition on each ray located by bisection; the smallest E there is an upper bound of the
   level and the candidate set;
2. optimisation: minimise E(x) subject to the condition's margin <= 0 (it reaches its bound) with
   SLSQP from the best sampled crossings and further deterministic starts, each end point moved
   onto the condition's boundary along its ray by bisection (whatever SLSQP's status: a point of
   the set bounds the level from above).
alpha = min over conditions of min(sampled, optimised); the binding condition and its argmin
point are returned.  Everything is deterministic (fixed seed).  Its run time is recorded in
`TerminalDesign.alpha_seconds` (the robot's: docs/benchmarks.md, scripts/bench_terminal.py).
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla
from scipy.optimize import minimize

from rti_qih.model import Model, OutputKind
from rti_qih.validation import as_finite_array, positive_float, positive_int, symmetric_matrix

DECREASE = "decrease (4)"


@dataclass(frozen=True)
class TerminalDesign:
    """Terminal penalty E(x) = y(x)' P y(x), region {E(x) <= alpha} and terminal law k(x).

    controller: "A" (feedback-linearised, kind FEEDBACK_LINEARISED) or "B" (quadratic).
    Q (nx, nx), R (nu, nu): the weights of the stage cost F = y' blkdiag(Q, R) y.
    K (nu, nx): the linear gain (v = K z for A, u = K x for B).  P (nx, nx).  alpha > 0.
    kappa: the shift of controller B (None for A).
    binding_constraint / argmin: which condition fixes alpha and where (None when alpha was given).
    alpha_seconds: wall time of the level computation [s].
    extra: details of the level computation (per-condition levels, sampled levels, method).
    bounds: (u_min (nu,), u_max (nu,), h_min (nh,), h_max (nh,)) the level was computed for.
    """

    controller: str
    kind: OutputKind
    Q: np.ndarray
    R: np.ndarray
    K: np.ndarray
    P: np.ndarray
    alpha: float
    kappa: float | None = None
    binding_constraint: str | None = None
    argmin: np.ndarray | None = None
    alpha_seconds: float = 0.0
    extra: dict = field(default_factory=dict)
    bounds: tuple | None = None

    @property
    def W(self) -> np.ndarray:
        """Stage weight blkdiag(Q, R) (ny, ny)."""
        return sla.block_diag(self.Q, self.R)

    def law(self, model: Model, x) -> np.ndarray:
        """k(x) (..., nu): (19) for A, K x for B."""
        return model.terminal_law(x, self.K, self.kind)

    def level(self, model: Model, x) -> np.ndarray:
        """E(x) = y(x)' P y(x) (...,); x is in Omega when E(x) <= alpha."""
        y, _ = model.terminal_output(x, self.kind)
        return np.einsum("...i,ij,...j->...", y, self.P, y)


def lqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K, X) with u = K x the continuous-time LQR law (A_K = A + B K Hurwitz) and X the Riccati solution."""
    try:
        X = sla.solve_continuous_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ValueError(f"(A, B): the Riccati equation has no stabilising solution ({exc}); "
                         "expected a stabilisable pair") from None
    K = -np.linalg.solve(R, B.T @ X)
    if np.max(np.linalg.eigvals(A + B @ K).real) >= 0:
        raise ValueError("(A, B): expected a stabilisable pair, the LQR gain does not stabilise it")
    return K, X


def _weights(model: Model, Q, R):
    if not isinstance(model, Model):
        raise TypeError(f"model: expected an rti_qih.Model, got {type(model).__name__}")
    return (symmetric_matrix(Q, "Q", model.nx, "definite"), symmetric_matrix(R, "R", model.nu, "definite"))


def _stabilising(K, A, B, name="K"):
    AK = A + B @ K
    lam = np.max(np.linalg.eigvals(AK).real)
    if lam >= 0:
        raise ValueError(f"{name}: expected a stabilising gain, max Re eig(A + B K) = {lam:.4g} >= 0")
    return AK


def _bounds(model: Model, u_min, u_max, h_min, h_max) -> tuple:
    """Bounds (model's by default; +-inf allowed) as float arrays, lower < upper, else ValueError."""
    out = []
    for name, value, default in (("u_min", u_min, model.u_min), ("u_max", u_max, model.u_max),
                                 ("h_min", h_min, model.h_min), ("h_max", h_max, model.h_max)):
        arr = np.array(default if value is None else value, dtype=float).reshape(-1)
        if arr.shape != default.shape or np.any(np.isnan(arr)):
            raise ValueError(f"{name}: expected {default.shape[0]} numbers (+-inf allowed), got {value!r}")
        arr.setflags(write=False)
        out.append(arr)
    for lo, hi, name in ((out[0], out[1], "u"), (out[2], out[3], "h")):
        if np.any(lo >= hi):
            raise ValueError(f"{name}_min, {name}_max: expected {name}_min < {name}_max, got {lo} and {hi}")
    return tuple(out)


def design_A(model: Model, Q, R, alpha=None, K=None, *, u_min=None, u_max=None, h_min=None, h_max=None,
             seed: int = 0) -> TerminalDesign:
    """Controller A, Steps 1-4 of Section 4.

    K defaults to the LQR gain of (26); P solves (21): A_K' P + P A_K = -(Q + K' R K).
    alpha=None: Step 4, the largest level with Omega in X and k(x) in U on Omega, for the model's
    bounds or the given overrides (u_min, u_max (nu,), h_min, h_max (nh,)); else the given level.
    """
    Q, R = _weights(model, Q, R)
    A, B = model.linear_z_system()
    if K is None:
        K, _ = lqr_gain(A, B, Q, R)
    else:
        K = as_finite_array(K, "K", (model.nu, model.nx))
    AK = _stabilising(K, A, B)
    P = sla.solve_continuous_lyapunov(AK.T, -(Q + K.T @ R @ K))  # (21)
    P = 0.5 * (P + P.T)
    bounds = _bounds(model, u_min, u_max, h_min, h_max)
    draft = TerminalDesign("A", OutputKind.FEEDBACK_LINEARISED, Q, R, K, P, np.inf, bounds=bounds)
    # (4) holds with equality for A (Section 4): only U and X bound the level.
    return _with_level(model, draft, alpha, decrease=False, seed=seed)


def kappa_bound(model: Model, Q, R) -> float:
    """The bound design B's kappa must stay below: -max Re eig(A + B K) [1/s], the decay rate of the
    LQR loop (gain K for Q (nx, nx), R (nu, nu)) of the Jacobian linearisation at the origin."""
    Q, R = _weights(model, Q, R)
    A, B = model.jacobians(np.zeros(model.nx), np.zeros(model.nu))
    K, _ = lqr_gain(A, B, Q, R)
    return _decay_rate(A + B @ K)


def _decay_rate(AK: np.ndarray) -> float:
    return float(-np.max(np.linalg.eigvals(AK).real))


def design_B(model: Model, Q, R, kappa, alpha=None, *, u_min=None, u_max=None, h_min=None, h_max=None,
             seed: int = 0) -> TerminalDesign:
    """Controller B of reference [6]: K by LQR of the Jacobian linearisation at the origin, P from the
    kappa-shifted Lyapunov equation; alpha=None: the largest level alpha <= alpha_1 (K x in U,
    x in X) on which x' P phi(x) <= kappa x' P x, for the model's bounds or the given overrides."""
    Q, R = _weights(model, Q, R)
    A, B = model.jacobians(np.zeros(model.nx), np.zeros(model.nu))
    K, _ = lqr_gain(A, B, Q, R)
    AK = A + B @ K
    kappa = positive_float(kappa, "kappa")
    bound = _decay_rate(AK)
    if kappa >= bound:
        raise ValueError(f"kappa: expected kappa < -max Re eig(A_K) = {bound:.6g}, got {kappa}")
    shifted = AK + kappa * np.eye(model.nx)
    P = sla.solve_continuous_lyapunov(shifted.T, -(Q + K.T @ R @ K))
    P = 0.5 * (P + P.T)
    bounds = _bounds(model, u_min, u_max, h_min, h_max)
    draft = TerminalDesign("B", OutputKind.QUADRATIC, Q, R, K, P, np.inf, kappa=kappa, bounds=bounds)
    return _with_level(model, draft, alpha, decrease=True, seed=seed)


def _with_level(model: Model, draft: TerminalDesign, alpha, decrease: bool, seed: int) -> TerminalDesign:
    if alpha is not None:
        return dataclasses.replace(draft, alpha=positive_float(alpha, "alpha"))
    t0 = time.perf_counter()
    conditions = _Conditions(model, draft, draft.bounds, decrease)
    level, name, x_star, extra = _largest_level(model, draft, conditions, seed)
    if decrease:
        others = [v for k, v in extra["alpha_by_condition"].items() if k != DECREASE]
        extra["alpha_1"] = min(others) if others else np.inf
    return dataclasses.replace(draft, alpha=level, binding_constraint=name, argmin=x_star,
                               alpha_seconds=time.perf_counter() - t0, extra=extra)


# -- conditions on the terminal region -------------------------------------------------------
def decrease_residual(model: Model, design: TerminalDesign, x) -> np.ndarray:
    """Left side of (4), dE/dx f(x, k(x)) + F(x, k(x)) (...,), F = y' W y the design's stage cost.

    A: 0 to round-off wherever the feedback linearisation is defined; B: <= 0 on Omega_B.
    """
    x = as_finite_array(x, "x", (..., model.nx))
    u = design.law(model, x)
    y, _, _ = model.stage_output(x, u, design.kind)
    F = np.einsum("...i,ij,...j->...", y, design.W, y)
    yE, dyE = model.terminal_output(x, design.kind)
    xdot = model.f(x, u)
    return 2.0 * np.einsum("...i,ij,...jk,...k->...", yE, design.P, dyE, xdot) + F


class _Conditions:
    """The conditions defining the terminal region as margins (n, m), >= 0 where satisfied.

    Columns: u_i <= u_max_i, u_i >= u_min_i for k(x); h_j <= h_max_j, h_j >= h_min_j for the path
    constraints (infinite bounds omitted); with decrease=True also -(4) / E(x) (dimensionless).
    """

    def __init__(self, model: Model, design: TerminalDesign, bounds: tuple, decrease: bool):
        self.model, self.design, self.decrease = model, design, decrease
        u_min, u_max, h_min, h_max = bounds
        self.names, cols = [], []
        for i, nm in enumerate(model.input_names):
            if np.isfinite(u_max[i]):
                self.names.append(f"{nm} <= {u_max[i]:g}")
                cols.append(("u", i, +1.0, u_max[i]))
            if np.isfinite(u_min[i]):
                self.names.append(f"{nm} >= {u_min[i]:g}")
                cols.append(("u", i, -1.0, u_min[i]))
        for j in range(model.nh):
            if np.isfinite(h_max[j]):
                self.names.append(f"h{j + 1} <= {h_max[j]:.6g}")
                cols.append(("h", j, +1.0, h_max[j]))
            if np.isfinite(h_min[j]):
                self.names.append(f"h{j + 1} >= {h_min[j]:.6g}")
                cols.append(("h", j, -1.0, h_min[j]))
        self._cols = cols
        self.labels = [(model.input_names[i] if w == "u" else f"h{i + 1}", sg, b) for w, i, sg, b in cols]
        if decrease:
            self.names.append(DECREASE)
        zero = self(np.zeros((1, model.nx)))[0, :len(cols)]
        if np.any(zero <= 0):
            bad = [n for n, z in zip(self.names, zero) if z <= 0]
            raise ValueError(f"u_min/u_max/h_min/h_max: expected the origin strictly inside U and X, "
                             f"fails {bad}")

    @property
    def m(self) -> int:
        return len(self.names)

    def __call__(self, X: np.ndarray, chunk: int = 65536) -> np.ndarray:
        """Margins (n, m) at the points X (n, nx)."""
        X = np.asarray(X, dtype=float)
        if X.shape[0] > chunk:
            return np.concatenate([self(X[i:i + chunk], chunk) for i in range(0, X.shape[0], chunk)])
        u = self.design.law(self.model, X)
        h = self.model.path(X)
        out = np.empty((X.shape[0], self.m))
        for c, (which, i, sign, b) in enumerate(self._cols):
            val = u[:, i] if which == "u" else h[:, i]
            out[:, c] = sign * (b - val)
        if self.decrease:
            E = self.design.level(self.model, X)
            res = decrease_residual(self.model, self.design, X)
            out[:, -1] = -res / np.maximum(E, 1e-300)
        return out


def _quadratic_form_at_origin(model: Model, design: TerminalDesign) -> np.ndarray:
    """M (nx, nx) with E(x) = x' M x + O(|x|^3): dPhi(0)' P dPhi(0)."""
    _, dy = model.terminal_output(np.zeros(model.nx), design.kind)
    M = dy.T @ design.P @ dy
    return 0.5 * (M + M.T)


def _directions(M: np.ndarray, n: int, rng) -> np.ndarray:
    """n directions (n, nx) spread over the unit sphere of x' M x (uniform in the M-metric)."""
    w = rng.standard_normal((n, M.shape[0]))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    L = np.linalg.cholesky(M)
    return sla.solve_triangular(L, w.T, trans="T", lower=True).T


def _central_gradient(fun, x: np.ndarray, eps: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """(fun(x) (m,), d fun/dx (m, nx)) with fun a batch function (n, nx) -> (n, m); one batch call."""
    n = x.size
    steps = eps * np.maximum(1.0, np.abs(x))
    pts = np.repeat(x[None, :], 2 * n + 1, axis=0)
    pts[1:n + 1] += np.diag(steps)
    pts[n + 1:] -= np.diag(steps)
    vals = fun(pts)
    return vals[0], ((vals[1:n + 1] - vals[n + 1:]) / (2.0 * steps[:, None])).T


def _largest_level(model: Model, design: TerminalDesign, cond: _Conditions, seed: int,
                   n_dir: int = 4096, n_radial: int = 48, n_refine: int = 64, n_starts: int = 12):
    """(alpha, binding condition name, argmin (nx,), details) -- see the module docstring."""
    rng = np.random.default_rng(seed)
    M = _quadratic_form_at_origin(model, design)
    D = _directions(M, n_dir, rng)

    def E(X):
        return design.level(model, X)

    # radial extent: four times the smallest level of the conditions linearised at the origin
    lin = []
    Minv = np.linalg.inv(M)
    n_lin = cond.m - (1 if cond.decrease else 0)
    if n_lin:
        m0, g0 = _central_gradient(lambda X: cond(X)[:, :n_lin], np.zeros(model.nx))
        for j in range(n_lin):
            q = g0[j] @ Minv @ g0[j]
            lin.append(m0[j] ** 2 / q if q > 0 else np.inf)
    s_max = np.sqrt(4.0 * min(lin)) if lin and np.isfinite(min(lin)) else 1.0

    for _ in range(30):
        grid = s_max * np.arange(1, n_radial + 1) / n_radial
        X = (grid[None, :, None] * D[:, None, :]).reshape(-1, model.nx)
        marg = cond(X).reshape(n_dir, n_radial, cond.m)
        crossed = np.any(marg < 0, axis=1)  # (n_dir, m)
        if crossed.any():
            break
        s_max *= 2.0
    else:
        raise ValueError("no condition bounds the terminal level (all bounds infinite?); give alpha")

    sampled, optimised, points = {}, {}, {}
    for j, name in enumerate(cond.names):
        dirs = np.flatnonzero(crossed[:, j])
        if dirs.size == 0:
            continue
        k = np.argmax(marg[dirs, :, j] < 0, axis=1)  # first violated radial index
        s_hi = grid[k]
        s_lo = np.where(k > 0, grid[np.maximum(k - 1, 0)], 0.0)
        m_lo = np.where(k > 0, marg[dirs, np.maximum(k - 1, 0), j], np.inf)
        m_hi = marg[dirs, k, j]
        s_int = np.where(np.isfinite(m_lo), s_lo + (s_hi - s_lo) * m_lo / np.maximum(m_lo - m_hi, 1e-300), s_hi)
        best = np.argsort(s_int)[:n_refine]
        lo, hi, Dj = s_lo[best].copy(), s_hi[best].copy(), D[dirs[best]]
        for _ in range(40):  # bisection on the first crossing of each ray
            mid = 0.5 * (lo + hi)
            bad = cond(mid[:, None] * Dj)[:, j] < 0
            hi = np.where(bad, mid, hi)
            lo = np.where(bad, lo, mid)
        Xc = hi[:, None] * Dj
        Ec = E(Xc)
        order = np.argsort(Ec)
        sampled[name] = float(Ec[order[0]])
        points[name] = Xc[order[0]]
        starts = list(Xc[order[:n_starts // 2]])
        rest = order[n_starts // 2:]
        starts += list(Xc[rng.choice(rest, size=min(rest.size, n_starts - len(starts)), replace=False)])
        optimised[name] = np.inf
        for x0 in starts:
            x_opt = _slsqp_level(model, design, cond, j, x0)
            if x_opt is not None:
                e = float(E(x_opt[None, :])[0])
                if e < optimised[name]:
                    optimised[name] = e
                    if e < sampled[name]:
                        points[name] = x_opt
    by_cond = {n: min(sampled[n], optimised[n]) for n in sampled}
    binding = min(by_cond, key=by_cond.get)
    name = _binding_name(cond, by_cond, binding)
    extra = {
        "method": (f"{n_dir} rays x {n_radial} radial points (s <= {s_max:.4g}), first crossings bisected, "
                   f"then SLSQP min E s.t. margin <= 0 from {n_starts} starts per condition; seed {seed}"),
        "alpha_by_condition": by_cond,
        "alpha_sampled": sampled,
        "alpha_optimised": optimised,
        "not_reached": {n: float(s_max ** 2) for n in cond.names if n not in by_cond},
    }
    return by_cond[binding], name, np.array(points[binding]), extra


def _binding_name(cond: _Conditions, by_cond: dict, binding: str, rtol: float = 1e-8) -> str:
    """The binding condition's name; "|u2| <= 10" when both sides of symmetric bounds bind equally."""
    if binding == DECREASE:
        return binding
    label, _, b = cond.labels[cond.names.index(binding)]
    for name, (lab, _, b2) in zip(cond.names, cond.labels):
        if name != binding and lab == label and b2 == -b and name in by_cond \
                and abs(by_cond[name] - by_cond[binding]) <= rtol * by_cond[binding]:
            return f"|{label}| <= {abs(b):.6g}"
    return binding


def _slsqp_level(model: Model, design: TerminalDesign, cond: _Conditions, j: int, x0: np.ndarray):
    """argmin E(x) s.t. margin_j(x) <= 0 from x0 by SLSQP, moved onto the set's boundary along its ray
    from the origin (:func:`_onto_boundary`); None when SLSQP's point is not finite or not within a
    relative 1e-6 of the set.  Any point of the set bounds the level from above, as the sampled
    crossings do, so SLSQP's own success flag is not required: with the constraint's
    central-difference gradient it often ends at the minimum reporting that its line search can no
    longer descend (SciPy 1.17, u1 >= -20 of the robot's controller A: 5.1363435740 against the
    minimum 5.1363435741), a little inside or outside the set, where the point's last digits depend
    on the BLAS library's thread count; the boundary point along the ray does not."""
    def obj(x):
        y, dy = model.terminal_output(x, design.kind)
        Py = design.P @ y
        return float(y @ Py), 2.0 * dy.T @ Py

    cache = {}

    def con(x):
        key = x.tobytes()
        if key not in cache:
            cache.clear()
            cache[key] = _central_gradient(lambda X: cond(X)[:, [j]], x)
        return cache[key]

    res = minimize(obj, x0, jac=True, method="SLSQP",
                   constraints=[{"type": "ineq", "fun": lambda x: -con(x)[0], "jac": lambda x: -con(x)[1]}],
                   options={"ftol": 1e-14, "maxiter": 200})
    if not np.all(np.isfinite(res.x)):
        return None
    return _onto_boundary(cond, j, res.x)


def _onto_boundary(cond: _Conditions, j: int, x: np.ndarray, reach: float = 1e-6):
    """The first point s x (s within reach of 1) where margin_j turns negative along the ray through x,
    bisected to the last bit (the violated side: a point of the set); x itself when it is inside the
    set by more than reach, None when s = 1 + reach is not yet in it."""
    def violated(s):
        return cond((s * x)[None, :])[0, j] < 0

    if violated(1.0):
        lo, hi = 1.0 - reach, 1.0
        if violated(lo):
            return x
    else:
        lo, hi = 1.0, 1.0 + reach
        if not violated(hi):
            return None
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        if violated(mid):
            hi = mid
        else:
            lo = mid
    return hi * x


# -- certification ------------------------------------------------------------------------
def certify_level(model: Model, design: TerminalDesign, alpha=None, samples: int = 10 ** 6, seed: int = 0,
                  *, tol: float = 1e-9, u_min=None, u_max=None, h_min=None, h_max=None) -> dict:
    """Check the terminal region {E(x) <= alpha} by sampling (half on the boundary, half uniform inside).

    alpha defaults to design.alpha; the bounds to those of the design (else the model's).
    Conditions: k(x) in U and x in X per component and side (margin in the constraint's unit), and
    (4) as the margin -(dE/dx f + F) / E (dimensionless; for A 0 to round-off).  Margins > 0 hold.
    Returns {"alpha", "samples", "margins": {condition: worst margin}, "worst_points": {condition: x},
    "worst", "worst_condition", "satisfied"} with satisfied = every worst margin >= -tol.
    """
    alpha = design.alpha if alpha is None else alpha
    alpha = positive_float(alpha, "alpha")
    samples = positive_int(samples, "samples")
    overrides = (u_min, u_max, h_min, h_max)
    base = design.bounds if design.bounds is not None else (None,) * 4
    bounds = _bounds(model, *(o if o is not None else b for o, b in zip(overrides, base)))
    cond = _Conditions(model, design, bounds, decrease=True)
    rng = np.random.default_rng(seed)
    M = _quadratic_form_at_origin(model, design)
    n_b = samples // 2
    levels = np.concatenate([np.full(n_b, alpha),
                             alpha * rng.uniform(0.0, 1.0, samples - n_b) ** (2.0 / model.nx)])
    worst = np.full(cond.m, np.inf)
    where = np.zeros((cond.m, model.nx))
    chunk = 1 << 17
    for i in range(0, samples, chunk):
        lev = levels[i:i + chunk]
        X = _on_level(model, design, _directions(M, lev.size, rng), lev)
        marg = cond(X)
        k = np.argmin(marg, axis=0)
        val = marg[k, np.arange(cond.m)]
        better = val < worst
        worst[better] = val[better]
        where[better] = X[k[better]]
    margins = dict(zip(cond.names, worst.tolist()))
    name = min(margins, key=margins.get)
    return {"alpha": alpha, "samples": samples, "margins": margins,
            "worst_points": dict(zip(cond.names, where)), "worst": margins[name],
            "worst_condition": name, "satisfied": bool(margins[name] >= -tol)}


def _on_level(model: Model, design: TerminalDesign, D: np.ndarray, levels: np.ndarray) -> np.ndarray:
    """Points s_i d_i on the rays d_i (unit in E's form at 0) with E(s_i d_i) = levels_i (n, nx).

    Fixed point s <- s sqrt(level / E(s d)): exact after one evaluation when E is quadratic.
    """
    s = np.sqrt(levels)
    for _ in range(100):
        X = s[:, None] * D
        e = design.level(model, X)
        ratio = np.where(levels > 0, levels / np.maximum(e, 1e-300), 1.0)
        if np.max(np.abs(ratio - 1.0)) <= 1e-12:
            return X
        s = s * np.sqrt(ratio)
    raise RuntimeError("certify_level: the level set of E is not reached along the sampled rays")
