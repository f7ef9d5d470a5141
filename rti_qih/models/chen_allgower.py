"""The unstable two-state example of Chen and Allgower (1998) (a third model: nu = 1, no path
constraints), with that paper's weights and terminal ingredients.

x1, x2 dimensionless states; u1 dimensionless input, |u1| <= 2; parameter mu (default 0.5).
"""
from __future__ import annotations

import numpy as np

from rti_qih.model import Model
from rti_qih.models import chen_allgower_kernels as kernels

#: Stage weights of the paper: F = x' Q x + u' R u.
Q = 0.5 * np.eye(2)
R = np.eye(1)
#: kappa of the terminal design (controller B) in the paper.
KAPPA = 0.95
#: The paper's terminal ingredients for mu = 0.5 (reference values for tests and docs).
PAPER_K = np.array([[-2.118, -2.118]])
PAPER_P = np.array([[16.5926, 11.5926], [11.5926, 16.5926]])
PAPER_ALPHA = 0.7


def model(**params: float) -> Model:
    """The Chen-Allgower model; parameter mu [-] by name (default 0.5)."""
    return Model(kernels, **params)
