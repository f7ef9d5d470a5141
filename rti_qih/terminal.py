"""Terminal ingredients of the quasi-infinite-horizon scheme: K, P, the law k(x) and the level alpha.

Controller A (Section 4, Steps 1-4): feedback linearisation (18); K the LQR gain of the linear
z-system (26); P from the Lyapunov equation (21); E(x) = Phi(x)' P Phi(x) (22b); k(x) = (19).
Controller B (reference [6]): K the LQR gain of the Jacobian linearisation; P from the
kappa-shifted Lyapunov equation (A_K + kappa I)' P + P (A_K + kappa I) = -(Q + K' R K); k(x) = K x.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla

from rti_qih.model import Model, OutputKind
from rti_qih.validation import as_finite_array, positive_float, symmetric_matrix


@dataclass(frozen=True)
class TerminalDesign:
    """Terminal penalty E(x) = y(x)' P y(x), region {E(x) <= alpha} and terminal law k(x).

    controller: "A" (feedback-linearised, kind FEEDBACK_LINEARISED) or "B" (quadratic).
    Q (nx, nx), R (nu, nu): the weights of the stage cost F = y' blkdiag(Q, R) y.
    K (nu, nx): the linear gain (v = K z for A, u = K x for B).  P (nx, nx).  alpha > 0.
    kappa: the shift of controller B (None for A).
    binding_constraint / argmin: which constraint fixes alpha and where (None when alpha was given).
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
    return (symmetric_matrix(Q, "Q", model.nx, "definite"), symmetric_matrix(R, "R", model.nu, "definite"))


def _stabilising(K, A, B, name="K"):
    AK = A + B @ K
    lam = np.max(np.linalg.eigvals(AK).real)
    if lam >= 0:
        raise ValueError(f"{name}: expected a stabilising gain, max Re eig(A + B K) = {lam:.4g} >= 0")
    return AK


def design_A(model: Model, Q, R, alpha, K=None) -> TerminalDesign:
    """Controller A, Steps 1-3 of Section 4 with a given level alpha (Step 4 sets it).

    K defaults to the LQR gain of (26); P solves (21): A_K' P + P A_K = -(Q + K' R K).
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
    return TerminalDesign("A", OutputKind.FEEDBACK_LINEARISED, Q, R, K, P, positive_float(alpha, "alpha"))


def design_B(model: Model, Q, R, kappa, alpha) -> TerminalDesign:
    """Controller B of reference [6] with a given level alpha: K by LQR of the Jacobian
    linearisation at the origin, P from the kappa-shifted Lyapunov equation."""
    Q, R = _weights(model, Q, R)
    A, B = model.jacobians(np.zeros(model.nx), np.zeros(model.nu))
    K, _ = lqr_gain(A, B, Q, R)
    AK = A + B @ K
    kappa = positive_float(kappa, "kappa")
    bound = -np.max(np.linalg.eigvals(AK).real)
    if kappa >= bound:
        raise ValueError(f"kappa: expected kappa < -max Re eig(A_K) = {bound:.6g}, got {kappa}")
    shifted = AK + kappa * np.eye(model.nx)
    P = sla.solve_continuous_lyapunov(shifted.T, -(Q + K.T @ R @ K))
    P = 0.5 * (P + P.T)
    return TerminalDesign("B", OutputKind.QUADRATIC, Q, R, K, P, positive_float(alpha, "alpha"), kappa=kappa)
