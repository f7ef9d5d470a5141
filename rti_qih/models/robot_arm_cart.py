"""The robot arm-cart of the paper's Section 5 (equation (23)) and its Table 1 coordinates.

Deviation coordinates: x1 = phi - phi_s [rad], x2 = phi' [rad/s], x3 = r - r_s [m], x4 = r' [m/s];
Table 1 (physical) coordinates: (phi [deg], phi' [rad/s], r [m], r' [m/s]); phi_s = 135 deg.
"""
from __future__ import annotations

import math

import numpy as np

from rti_qih.model import Model
from rti_qih.models import robot_arm_cart_kernels as kernels
from rti_qih.validation import as_finite_array

PHI_S_DEG = 135.0
PHI_MIN_DEG, PHI_MAX_DEG = 0.0, 270.0  # (24b)

#: Initial states of Table 1, physical coordinates (phi [deg], phi' [rad/s], r [m], r' [m/s]).
TABLE1_STATES = ((0.0, 0.0, 0.3, 0.0), (270.0, 0.0, 1.0, 0.0), (240.0, 1.0, 1.0, 1.0), (23.0, -1.0, 0.27, -1.0))

#: Weights (25) of the paper.
Q = np.diag([1.0, 0.5, 1.0, 0.5])
R = np.diag([0.1, 0.1])


def model(**params: float) -> Model:
    """The robot arm-cart model; parameters m [kg], rho [-], J [kg m^2], r_s [m] by name.

    Defaults m = 1, rho = 1, J = 6.43147775, r_s = 0.635 (docs/design.md §1: J + m r_s^2 = 6.8347, rho m = 1).
    """
    return Model(kernels, **params)


def to_deviation(physical, r_s: float = 0.635) -> np.ndarray:
    """Table 1 coordinates (..., 4) (phi [deg], phi', r, r') -> deviation coordinates (..., 4)."""
    s = as_finite_array(physical, "physical", (..., 4))
    out = s.copy()
    out[..., 0] = np.radians(s[..., 0] - PHI_S_DEG)
    out[..., 2] = s[..., 2] - r_s
    return out


def to_physical(x, r_s: float = 0.635) -> np.ndarray:
    """Deviation coordinates (..., 4) -> Table 1 coordinates (phi [deg], phi', r, r') (..., 4)."""
    d = as_finite_array(x, "x", (..., 4))
    out = d.copy()
    out[..., 0] = np.degrees(d[..., 0]) + PHI_S_DEG
    out[..., 2] = d[..., 2] + r_s
    return out


def table1_states(r_s: float = 0.635) -> np.ndarray:
    """The four Table 1 initial states in deviation coordinates (4, 4)."""
    return to_deviation(np.array(TABLE1_STATES), r_s)


X1_MAX = math.radians(PHI_MAX_DEG - PHI_S_DEG)  # |x1| <= 135 deg = 3 pi / 4
