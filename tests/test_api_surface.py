"""The public API rejects an unknown keyword argument with an error naming it (in the style of
python-control's kwargs_test.py).

Public: every name without a leading underscore that a module of rti_qih or codegen defines
(functions, classes and the public methods of those classes).  Left out, each for a stated reason:
the generated ``*_kernels`` modules and the Numba dispatchers (compiled kernels with positional
array arguments: Numba's calling convention, not an API of keyword options), exception classes
and typing protocols (Python's own constructors), ctypes structures (their fields are keywords).

A function or method without ``**kwargs`` rejects an unknown keyword by Python's rules; each is
called with one and the error must name it.  One with ``**kwargs`` forwards options and must
check them itself: it is listed in FORWARDING with a call that passes a bogus option, and the
inventory test fails for any new ``**kwargs`` function not listed there.
"""
from __future__ import annotations

import ctypes
import enum
import importlib
import inspect
import pkgutil
import typing

import numba
import pytest

import codegen
import rti_qih

BOGUS = "bogus_option"


def _modules():
    mods = []
    for pkg in (rti_qih, codegen):
        mods.append(pkg)
        for info in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
            if info.name.endswith("_kernels") or info.name.endswith("__main__"):
                continue
            mods.append(importlib.import_module(info.name))
    return mods


def _excluded(obj) -> bool:
    if isinstance(obj, numba.core.registry.CPUDispatcher):
        return True
    if inspect.isclass(obj) and issubclass(obj, numba.core.types.Type):  # Numba typing of compiled structures
        return True
    if inspect.isclass(obj):
        return (issubclass(obj, BaseException) or getattr(obj, "_is_protocol", False)
                or issubclass(obj, (ctypes.Structure, enum.Enum)) or obj is typing.Protocol)
    return False


def public_callables():
    """(qualified name, object, owning class or None) for every public function, class and method."""
    out = []
    for mod in _modules():
        for name, obj in sorted(vars(mod).items()):
            if name.startswith("_") or not callable(obj) or getattr(obj, "__module__", None) != mod.__name__:
                continue
            if _excluded(obj):
                continue
            out.append((f"{mod.__name__}.{name}", obj, None))
            if inspect.isclass(obj):
                for meth_name, meth in sorted(vars(obj).items()):
                    if not meth_name.startswith("_") and inspect.isfunction(meth):
                        out.append((f"{mod.__name__}.{name}.{meth_name}", meth, obj))
    return out


def _var_keyword(obj) -> bool:
    try:
        params = inspect.signature(obj).parameters.values()
    except (TypeError, ValueError):
        return False
    return any(p.kind == p.VAR_KEYWORD for p in params)


def _robot_loop_call(**bogus):
    from rti_qih.models import robot_arm_cart
    from rti_qih.realtime_loop import run_loop
    from rti_qih.robot_example import robot_problem
    from rti_qih.rti import RTIController

    ocp = robot_problem("A", "realtime")
    return run_loop(RTIController(ocp), ocp, robot_arm_cart.table1_states()[0], 0.4, **bogus)


def _model_call(module):
    def call(**bogus):
        return importlib.import_module(f"rti_qih.models.{module}").model(**bogus)
    return call


def _solver_call(**bogus):
    from rti_qih.osqp_solver import QPSolver
    from rti_qih.robot_example import robot_problem
    from rti_qih.rti import RTIController

    solver = RTIController(robot_problem("A", "realtime"), compiled=False).solver
    assert isinstance(solver, QPSolver)
    return solver.update_settings(**bogus)


def _native_solver_call(**bogus):
    from rti_qih import osqp_native
    from rti_qih.robot_example import robot_problem
    from rti_qih.rti import RTIController

    if osqp_native.abi_problem() is not None:
        pytest.skip(f"OSQP's C API is not usable here: {osqp_native.abi_problem()}")
    solver = RTIController(robot_problem("A", "realtime"), terminal="ellipsoid", compiled=True, osqp_backend="wheel").solver
    assert isinstance(solver, osqp_native.NativeQPSolver)
    return solver.update_settings(**bogus)


def _embedded_solver_call(**bogus):
    from rti_qih import osqp_native
    from rti_qih.robot_example import robot_problem
    from rti_qih.rti import RTIController

    if osqp_native.native_problem() is not None:
        pytest.skip(f"the native OSQP build is not usable here: {osqp_native.native_problem()}")
    solver = RTIController(robot_problem("A", "realtime"), terminal="ellipsoid", osqp_backend="native").solver
    assert isinstance(solver, osqp_native.EmbeddedQPSolver)
    return solver.update_settings(**bogus)


#: The functions with **kwargs: a call that hands them a bogus option, and what the error must
#: also name (the function the user called, or what the options are).
FORWARDING = {
    "rti_qih.osqp_solver.QPSolver.update_settings": (_solver_call, "settings"),
    "rti_qih.osqp_native.NativeQPSolver.update_settings": (_native_solver_call, "settings"),
    "rti_qih.osqp_native.EmbeddedQPSolver.update_settings": (_embedded_solver_call, "settings"),
    "rti_qih.plots.save_region_maps": (lambda **bogus: rti_qih.plots.save_region_maps([], "unused.png", **bogus),
                                       "region_figure"),
    "rti_qih.region.robot_region": (lambda **bogus: rti_qih.region.robot_region("A", "realtime", [0.0], [0.5],
                                                                                 **bogus), "minimal_horizon_map"),
    "rti_qih.rti.RTIController": (lambda **bogus: rti_qih.rti.RTIController(
        rti_qih.robot_example.robot_problem("A"), **bogus), "RTIOptions field"),
    "rti_qih.options.RTIOptions.replace": (lambda **bogus: rti_qih.options.RTIOptions().replace(**bogus),
                                           "RTIOptions field"),
    "rti_qih.model.Model": (lambda **bogus: rti_qih.model.Model(
        importlib.import_module("rti_qih.models.robot_arm_cart_kernels"), **bogus), "params"),
    "rti_qih.robot_example.robot_problem": (lambda **bogus: rti_qih.robot_example.robot_problem("A", **bogus),
                                            "robot_problem"),
    "rti_qih.realtime_loop.run_loop": (_robot_loop_call, "run_loop"),
    # every shipped model's model(**params)
    **{f"rti_qih.models.{info.name}.model": (_model_call(info.name), "params")
       for info in pkgutil.iter_modules(importlib.import_module("rti_qih.models").__path__)
       if not info.name.endswith("_kernels")},
}


def test_inventory_covers_the_public_api():
    """The scan finds the public API (a broken scan would make the next tests vacuous), and every
    **kwargs function is in FORWARDING."""
    names = {name for name, _, _ in public_callables()}
    for expected in ("rti_qih.rti.RTIController", "rti_qih.rti.RTIController.reset", "rti_qih.ocp.make_ocp",
                     "rti_qih.closed_loop.simulate", "rti_qih.nlp.solve_nlp", "rti_qih.terminal.design_B",
                     "rti_qih.polytope.inner_polytope", "rti_qih.realtime_loop.BudgetedController"):
        assert expected in names
    assert len(names) >= 80
    forwarding = {name for name, obj, _ in public_callables() if _var_keyword(obj)}
    assert forwarding == set(FORWARDING)


@pytest.mark.parametrize("name, obj, owner", [c for c in public_callables() if not _var_keyword(c[1])],
                         ids=lambda v: v if isinstance(v, str) else "")
def test_unknown_keyword_is_rejected_by_name(name, obj, owner):
    takes_nothing = inspect.isclass(obj) and obj.__init__ is object.__init__ and obj.__new__ is object.__new__  # a mixin
    with pytest.raises(TypeError, match="takes no arguments" if takes_nothing else BOGUS):
        if owner is None:
            obj(**{BOGUS: 1})
        else:  # an unbound method: the instance is never reached
            obj(object(), **{BOGUS: 1})


@pytest.mark.parametrize("name", sorted(FORWARDING))
def test_forwarded_options_are_checked(name):
    """A function forwarding **kwargs rejects an unknown option by name (TypeError, or ValueError
    where the options are parameter values: a model's parameters, OSQP's settings)."""
    call, context = FORWARDING[name]
    with pytest.raises((TypeError, ValueError), match=BOGUS) as err:
        call(**{BOGUS: 1})
    assert context in str(err.value)
