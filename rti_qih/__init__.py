"""rti_qih: real-time-iteration quasi-infinite-horizon NMPC (Numba kernels + warm-started OSQP)."""
from rti_qih.integrator import IntervalLinearisation, integrate, rollout
from rti_qih.model import Model, OutputKind

__all__ = ["IntervalLinearisation", "Model", "OutputKind", "integrate", "rollout"]
__version__ = "0.1.0"
