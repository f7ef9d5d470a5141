"""rti_qih: real-time-iteration quasi-infinite-horizon NMPC (Numba kernels + warm-started OSQP).

The public API, importable from the package root::

    from rti_qih import Model, design_A, design_B, make_ocp, RTIController, RTIOptions, NLPController, simulate

Names are loaded on first use (PEP 562), so ``import rti_qih`` stays cheap for tools that need one part.
"""
from __future__ import annotations

import importlib

#: public name -> the module that defines it
_EXPORTS = {
    "Model": "rti_qih.model",
    "OutputKind": "rti_qih.model",
    "IntervalLinearisation": "rti_qih.integrator",
    "integrate": "rti_qih.integrator",
    "rollout": "rti_qih.integrator",
    "TerminalDesign": "rti_qih.terminal",
    "design_A": "rti_qih.terminal",
    "design_B": "rti_qih.terminal",
    "OCP": "rti_qih.ocp",
    "make_ocp": "rti_qih.ocp",
    "RTIOptions": "rti_qih.options",
    "RTIController": "rti_qih.rti",
    "NLPController": "rti_qih.nlp",
    "solve_nlp": "rti_qih.nlp",
    "simulate": "rti_qih.closed_loop",
    "robot_problem": "rti_qih.robot_example",
}

__all__ = sorted(_EXPORTS)
__version__ = "0.1.0"


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'rti_qih' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
