"""Model code generation: SymPy model specs -> Numba kernel modules (``python -m codegen``).

The names below are loaded on first use, so that ``import codegen.kernel_cache`` (a cached
user model) does not import SymPy.
"""
import importlib

_EXPORTS = {"FeedbackLinearisation": "codegen.spec", "ModelSpec": "codegen.spec",
            "generate_source": "codegen.generate", "load_spec": "codegen.generate", "write_model": "codegen.generate"}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'codegen' has no attribute {name!r}")
