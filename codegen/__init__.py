"""Model code generation: SymPy model specs -> Numba kernel modules (``python -m codegen``)."""
from codegen.generate import generate_source, load_spec, write_model
from codegen.spec import FeedbackLinearisation, ModelSpec

__all__ = ["FeedbackLinearisation", "ModelSpec", "generate_source", "load_spec", "write_model"]
