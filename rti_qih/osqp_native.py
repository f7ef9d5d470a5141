"""OSQP's C API driven directly: set up from Python (ctypes), called from Numba-compiled code.

The ``osqp`` 1.x wheel's extension (``osqp/ext_builtin*.so``) exports OSQP's C API and the wheel
ships OSQP's public headers (for its code generation).  This module loads the extension's
hot-path symbols' addresses into Numba's JIT under their names (``llvmlite.binding.add_symbol``;
the extension stays out of the process's global symbol scope) and declares them by name
(``types.ExternalFunction``), so compiled code that calls them is cached like any other (a ctypes
function pointer would be baked in as an address).  A solver is set up with
``osqp_setup`` through ctypes off the hot path; its solution, info and settings structures stay at
fixed addresses for the solver's lifetime and are exposed as NumPy views, which compiled code
reads and writes like any array.

ABI check (:func:`abi_problem`, once per process): OSQP's integer and float types must be the
ones declared here (int32, double: the extension's ``OSQP_USE_LONG`` / ``OSQP_USE_FLOAT``); the
structure layouts are parsed from the shipped ``osqp_api_types.h`` and verified by a round trip
(OSQP's default settings written by the C library and read through the parsed layout must equal
the ones the extension's Python binding reports, field by field; a settings update read back from
the solver's settings; a one-variable QP solved with the known solution, status and dimensions
read through the layout).  Any mismatch, or missing symbols, makes :func:`abi_problem` return the
reason and callers use OSQP's Python API instead (``rti_qih.osqp_solver.QPSolver``).

Two backends drive the compiled phases: the wheel's extension (:class:`NativeQPSolver`,
``backend = "wheel"``) and OSQP's embedded sources built on this machine (rti_qih.osqp_build;
:class:`EmbeddedQPSolver`, ``backend = "native"``: no interrupt handlers, this machine's
compiler, the wheel's results bit for bit).  Their hot-path functions are registered under names
of their own (the native ones prefixed ``rtiq_native_``), so both coexist in one process; compiled
code calls the one a solver handle ``(address, backend)`` names (:data:`WHEEL`, :data:`NATIVE`; a third,
rti_qih.osqp_solver.PYTHON, is OSQP's Python API reached through a callback, where the C API is not usable).
The native build has an ABI check of its own (:func:`native_problem`: ``sizeof`` / ``offsetof`` of
every structure and field of the header, compiled into the library, against the ctypes layout,
then the same round trip).  :func:`make_solver` picks the backend: native by default, the wheel's
extension when ``RTI_QIH_OSQP_BACKEND=wheel`` (or ``backend="wheel"``), and when the native build
is not usable (no compiler, a build error, a failed check: a one-line warning).
"""
from __future__ import annotations

import ctypes
import math
import os
import re
import tempfile
import warnings
import weakref
from pathlib import Path

import llvmlite.binding as llvm
import numba as nb
import numpy as np
import osqp
from llvmlite import ir
from numba import types

from rti_qih import osqp_build
from rti_qih.osqp_solver import (OP_SOLVE, OP_UPDATE_BOUNDS, OP_UPDATE_MATRICES, OP_WARM_START, PYTHON,
                                  REALTIME_SETTINGS, SolveInfo, check_settings)

#: OSQP's index and value types this module (and the compiled calls below) is declared for.
OSQP_INT, OSQP_FLOAT = ctypes.c_int32, ctypes.c_double

_EXT_PATH = Path(osqp.ext_builtin.__file__)
_HEADER = Path(osqp.__file__).parent / "codegen" / "codegen_src" / "inc" / "public" / "osqp_api_types.h"

# hot-path C functions, declared by name (pointers passed as intp: the same registers on LP64 ABIs)
_p = types.intp
_i = types.int32
c_update_data_vec = types.ExternalFunction("osqp_update_data_vec", _i(_p, _p, _p, _p))
c_update_data_mat = types.ExternalFunction("osqp_update_data_mat", _i(_p, _p, _p, _i, _p, _p, _i))
c_warm_start = types.ExternalFunction("osqp_warm_start", _i(_p, _p, _p))
c_solve = types.ExternalFunction("osqp_solve", _i(_p))
_HOT_PATH = ("osqp_update_data_vec", "osqp_update_data_mat", "osqp_warm_start", "osqp_solve")
#: The native build's hot-path functions, registered under these names (rtiq_native_ + OSQP's).
NATIVE_NAMES = tuple("rtiq_native_" + name for name in _HOT_PATH)
n_update_data_vec = types.ExternalFunction(NATIVE_NAMES[0], _i(_p, _p, _p, _p))
n_update_data_mat = types.ExternalFunction(NATIVE_NAMES[1], _i(_p, _p, _p, _i, _p, _p, _i))
n_warm_start = types.ExternalFunction(NATIVE_NAMES[2], _i(_p, _p, _p))
n_solve = types.ExternalFunction(NATIVE_NAMES[3], _i(_p))
#: Backends of a solver handle (address, backend); PYTHON (rti_qih.osqp_solver.QPSolver, OSQP's Python
#: API) is the third: its address is a callback's (rti_qih.osqp_solver.CALLBACK).
WHEEL, NATIVE = 0, 1
#: Environment variable selecting the backend of the compiled path: "native" (default) or "wheel".
BACKEND_ENV = "RTI_QIH_OSQP_BACKEND"
BACKENDS = ("native", "wheel")


def read_header() -> str:
    """The text of the wheel's ``osqp_api_types.h``."""
    return _HEADER.read_text()


def parse_structs(header: str, packed: bool) -> dict[str, type]:
    """ctypes Structures for the ``typedef struct {...} Name;`` blocks of OSQP's types header.

    OSQPInt / OSQPFloat map to :data:`OSQP_INT` / :data:`OSQP_FLOAT`, enums to C int, pointers to
    void pointers; ``packed`` applies ``OSQP_ATTR_PACK`` (the header's OSQP_PACK_SETTINGS option)."""
    text = re.sub(r"//[^\n]*|/\*.*?\*/", "", header, flags=re.S)
    scalar = {"OSQPInt": OSQP_INT, "OSQPFloat": OSQP_FLOAT, "char": ctypes.c_char}
    structs = {}
    for attrs, body, name in re.findall(r"typedef\s+struct\s*(\w*)\s*\{(.*?)\}\s*(\w+)\s*;", text, flags=re.S):
        fields = []
        for decl in body.split(";"):
            decl = " ".join(decl.split())
            if not decl:
                continue
            m = re.fullmatch(r"(?:enum\s+)?(\w+)\s*(\*?)\s*(\w+)(?:\[(\d+)\])?", decl)
            if m is None:
                raise ValueError(f"osqp_api_types.h: cannot read the field {decl!r} of {name}")
            ctype_name, pointer, field, count = m.groups()
            ctype = ctypes.c_void_p if pointer else scalar.get(ctype_name, ctypes.c_int)
            fields.append((field, ctype * int(count) if count else ctype))
        attrs_dict = {"_fields_": fields}
        if packed and attrs == "OSQP_ATTR_PACK":
            attrs_dict["_pack_"] = 1
        structs[name] = type(name, (ctypes.Structure,), attrs_dict)
    return structs


_LIB: ctypes.CDLL | None = None
_PACKED = [False]  # the settings' packing the shipped header's check found
_STRUCTS: dict[str, type] | None = None
_PROBLEM: str | None = None
_CHECKED = False


def _declare(lib: ctypes.CDLL, S: dict[str, type], embedded: bool = False) -> None:
    """Argument and result types of the C functions used (embedded: the functions of an embedded
    build, which has no osqp_setup / osqp_cleanup)."""
    Solver, Settings, Csc = S["OSQPSolver"], S["OSQPSettings"], S["OSQPCscMatrix"]
    pp = ctypes.POINTER(ctypes.POINTER(Solver))
    ps = ctypes.POINTER(Solver)
    dp = ctypes.c_void_p
    lib.osqp_set_default_settings.argtypes = [ctypes.POINTER(Settings)]
    lib.osqp_set_default_settings.restype = None
    if not embedded:
        lib.osqp_setup.argtypes = [pp, ctypes.POINTER(Csc), dp, ctypes.POINTER(Csc), dp, dp, OSQP_INT, OSQP_INT,
                                   ctypes.POINTER(Settings)]
        lib.osqp_setup.restype = OSQP_INT
        lib.osqp_cleanup.argtypes = [ps]
        lib.osqp_cleanup.restype = OSQP_INT
    lib.osqp_update_settings.argtypes = [ps, ctypes.POINTER(Settings)]
    lib.osqp_update_settings.restype = OSQP_INT
    lib.osqp_update_rho.argtypes = [ps, OSQP_FLOAT]
    lib.osqp_update_rho.restype = OSQP_INT
    lib.osqp_get_dimensions.argtypes = [ps, ctypes.c_void_p, ctypes.c_void_p]
    lib.osqp_get_dimensions.restype = None
    lib.osqp_solve.argtypes = [ps]
    lib.osqp_solve.restype = OSQP_INT
    for name in _HOT_PATH:
        getattr(lib, name)  # AttributeError when the library lacks a hot-path symbol


def _csc(S, m, n, indptr, indices, data):
    return S["OSQPCscMatrix"](m, n, indptr.ctypes.data, indices.ctypes.data, data.ctypes.data, data.shape[0], -1, 0)


def _settings_struct(S, lib, settings: dict):
    s = S["OSQPSettings"]()
    lib.osqp_set_default_settings(ctypes.byref(s))
    for key, value in settings.items():
        if key not in dict(s._fields_):
            raise ValueError(f"settings: unknown OSQP setting {key!r}")
        setattr(s, key, type(getattr(s, key))(value))
    return s


#: The round trip's one-variable QP: min 1/2 x^2 - x s.t. 0 <= x <= 0.5 -> x = 0.5, y = 0.5,
#: objective -0.375 (P, A = [1]; q, l, u) and its settings.
_TINY_QP = (np.array([-1.0]), np.array([0.0]), np.array([0.5]))
_TINY_SETTINGS = {"verbose": 0, "eps_abs": 1e-9, "eps_rel": 1e-9, "polishing": 1}


def _tiny_matrices():
    import scipy.sparse as sps

    one = sps.csc_matrix(np.array([[1.0]]))
    return one, one.copy()


def _defaults_problem(lib, S) -> str | None:
    """None when OSQP's default settings written by lib read through the layout S are the binding's."""
    Settings = S["OSQPSettings"]
    raw = (ctypes.c_ubyte * (ctypes.sizeof(Settings) + 64))(*([0xA5] * (ctypes.sizeof(Settings) + 64)))
    lib.osqp_set_default_settings(ctypes.cast(raw, ctypes.POINTER(Settings)))
    if any(b != 0xA5 for b in raw[ctypes.sizeof(Settings):]):
        return "OSQP writes past the end of OSQPSettings as its header declares it"
    ours = Settings.from_buffer(raw)
    ref = osqp.ext_builtin.OSQPSettings()
    osqp.ext_builtin.osqp_set_default_settings(ref)
    for field, _ in Settings._fields_:
        if hasattr(ref, field):
            want = getattr(ref, field)
            want = int(want) if not isinstance(want, float) else want
            if getattr(ours, field) != want:
                return f"OSQPSettings.{field}: {getattr(ours, field)} read through the header, {want} from the binding"
    return None


def _solve_problem(lib, S, solverp) -> str | None:
    """None when a settings update on the solver of the one-variable QP (_TINY_QP) reads back, and
    its solve gives the known solution, status and dimensions through the layout S."""
    Settings = S["OSQPSettings"]
    dims = (ctypes.c_int64 * 2)(-1, -1)
    lib.osqp_get_dimensions(solverp, ctypes.byref(dims, 0), ctypes.byref(dims, 8))
    if list(dims) != [1 | (-1 << 32), 1 | (-1 << 32)]:
        return f"osqp_get_dimensions wrote {list(dims)}: OSQPInt is not a 32-bit integer"
    solver = solverp.contents
    back = ctypes.cast(solver.settings, ctypes.POINTER(Settings)).contents
    st = _settings_struct(S, lib, _TINY_SETTINGS)
    st.check_termination, st.eps_abs = 7, 2.5e-9
    lib.osqp_update_settings(solverp, ctypes.byref(st))
    if (back.check_termination, back.eps_abs, back.polishing, back.verbose) != (7, 2.5e-9, 1, 0):
        return "OSQPSettings read back from the solver differ from the ones written"
    if lib.osqp_solve(solverp) != 0:
        return "osqp_solve failed on a one-variable QP"
    info = ctypes.cast(solver.info, ctypes.POINTER(S["OSQPInfo"])).contents
    sol = ctypes.cast(solver.solution, ctypes.POINTER(S["OSQPSolution"])).contents
    x = ctypes.cast(sol.x, ctypes.POINTER(OSQP_FLOAT))[0]
    y = ctypes.cast(sol.y, ctypes.POINTER(OSQP_FLOAT))[0]
    if (info.status_val != int(osqp.SolverStatus.OSQP_SOLVED) or info.status != b"solved"
            or not 1 <= info.iter <= 4000 or abs(x - 0.5) > 1e-6 or abs(y - 0.5) > 1e-6
            or abs(info.obj_val + 0.375) > 1e-6 or not math.isfinite(info.solve_time) or info.solve_time < 0):
        return (f"OSQPInfo / OSQPSolution read through the header are wrong (status {info.status_val}, "
                f"iter {info.iter}, x {x}, y {y}, objective {info.obj_val})")
    return None


def _round_trip(lib, S) -> str | None:
    """None when the parsed layout reads what the C library writes; else the first difference."""
    found = _defaults_problem(lib, S)
    if found is not None:
        return found
    P_x, A_x = np.array([1.0]), np.array([1.0])
    ip, ii = np.array([0, 1], dtype=np.int32), np.array([0], dtype=np.int32)
    q, l, u = _TINY_QP
    P, A = _csc(S, 1, 1, ip, ii, P_x), _csc(S, 1, 1, ip, ii, A_x)
    st = _settings_struct(S, lib, _TINY_SETTINGS)
    solverp = ctypes.POINTER(S["OSQPSolver"])()
    if lib.osqp_setup(ctypes.byref(solverp), ctypes.byref(P), q.ctypes.data, ctypes.byref(A), l.ctypes.data,
                      u.ctypes.data, 1, 1, ctypes.byref(st)) != 0:
        return "osqp_setup failed on a one-variable QP"
    try:
        return _solve_problem(lib, S, solverp)
    finally:
        lib.osqp_cleanup(solverp)


def abi_problem(header: str | None = None) -> str | None:
    """None when OSQP's C API can be driven directly (checked once per process, or for ``header``
    when given: a header text to check against instead of the shipped one); else the reason."""
    global _LIB, _STRUCTS, _PROBLEM, _CHECKED
    if _CHECKED and header is None:
        return _PROBLEM
    problem, lib, structs = None, None, None
    ext = osqp.ext_builtin
    if ctypes.sizeof(ctypes.c_void_p) != 8:
        problem = "pointers are not 64-bit"
    elif getattr(ext, "OSQP_USE_LONG", None) != 0 or getattr(ext, "OSQP_USE_FLOAT", None) != 0:
        problem = (f"the extension uses OSQP_USE_LONG={getattr(ext, 'OSQP_USE_LONG', '?')}, "
                   f"OSQP_USE_FLOAT={getattr(ext, 'OSQP_USE_FLOAT', '?')}; int32 and double are declared")
    else:
        try:
            text = read_header() if header is None else header
            lib = ctypes.CDLL(str(_EXT_PATH))
            for packed in (False, True):
                structs = parse_structs(text, packed)
                _declare(lib, structs)
                found = _round_trip(lib, structs)
                problem = found if problem is None else problem  # report the unpacked layout's problem
                if found is None:
                    problem = None
                    if header is None:
                        _PACKED[0] = packed
                    break
            if problem is None:  # the addresses for the names the compiled code calls, without
                # loading the extension into the global symbol scope (it would interpose its
                # symbols on other OSQP builds in the process, e.g. an exported C controller)
                for name in _HOT_PATH:
                    llvm.add_symbol(name, ctypes.cast(getattr(lib, name), ctypes.c_void_p).value)
        except (OSError, AttributeError, KeyError, ValueError, TypeError) as exc:
            problem = f"{type(exc).__name__}: {exc}"
    if header is None:
        _LIB, _STRUCTS, _PROBLEM, _CHECKED = (lib, structs, problem, True) if problem is None else \
            (None, None, problem, True)
        if problem is None:
            _register_native(lib)
    return problem


#: The check itself, for link_symbols (whatever a caller substitutes for abi_problem, e.g. a test's simulation).
_abi_check = abi_problem
#: The address the C names get where OSQP's C API is not usable: no C-API solver can exist in the process
#: then (NativeQPSolver and EmbeddedQPSolver refuse), so it is never called.
_STUB = ctypes.CFUNCTYPE(OSQP_INT)(lambda: -1)


def link_symbols() -> None:
    """Make every C name the compiled calls declare resolvable before compiled code that holds them is
    linked (a controller on OSQP's Python API links them too: the backends are branches of the same
    calls).  Where OSQP's C API is usable they are its functions (the check registers them, and the
    native build's, once per process); where not, a stub that is never called."""
    if _abi_check() is None:
        return
    for name in (*_HOT_PATH, *NATIVE_NAMES):
        if llvm.address_of_symbol(name) is None:
            llvm.add_symbol(name, ctypes.cast(_STUB, ctypes.c_void_p).value)


# -- the native build (rti_qih.osqp_build) ------------------------------------------------------
_NATIVE: osqp_build.Library | None = None
_NATIVE_PROBLEM: str | None = None


def abi_source(structs: dict[str, type]) -> tuple[str, list[str]]:
    """(C text, entry names) of the layout table compiled into the native library: ``sizeof`` of
    OSQPInt, OSQPFloat and of every structure of ``structs``, ``offsetof`` of each of their fields,
    as ``long long rtiq_abi_layout[]`` (and its length ``rtiq_abi_count``)."""
    names, exprs = ["sizeof OSQPInt", "sizeof OSQPFloat"], ["sizeof(OSQPInt)", "sizeof(OSQPFloat)"]
    for struct, cls in structs.items():
        names.append(f"sizeof {struct}")
        exprs.append(f"sizeof({struct})")
        for field, _ in cls._fields_:
            names.append(f"{struct}.{field}")
            exprs.append(f"offsetof({struct}, {field})")
    text = "\n".join(["/* Layout of OSQP's public structures as this compiler lays them out (rti_qih.osqp_native). */",
                      "#include <stddef.h>", '#include "osqp_api_types.h"', "",
                      "const long long rtiq_abi_layout[] = {", *[f"  (long long){e}, /* {n} */" for n, e in
                                                                 zip(names, exprs)],
                      "};", f"const int rtiq_abi_count = {len(names)};", ""])
    return text, names


def _layout(structs: dict[str, type], name: str) -> int | None:
    """The ctypes value of a layout-table entry (None when the structure or field is missing)."""
    if name == "sizeof OSQPInt":
        return ctypes.sizeof(OSQP_INT)
    if name == "sizeof OSQPFloat":
        return ctypes.sizeof(OSQP_FLOAT)
    if name.startswith("sizeof "):
        cls = structs.get(name[7:])
        return None if cls is None else ctypes.sizeof(cls)
    struct, field = name.split(".")
    cls = structs.get(struct)
    return getattr(getattr(cls, field, None), "offset", None)


def _native_check(library: osqp_build.Library, lib: ctypes.CDLL, names: list[str], S: dict[str, type]) -> str | None:
    """None when the native library's layout table matches the ctypes layout S entry by entry and
    the round trip (default settings; the one-variable QP's embedded workspace: a settings update
    read back, the known solution) passes; else the first difference."""
    count = ctypes.c_int.in_dll(lib, "rtiq_abi_count").value
    if count != len(names):
        return f"the native layout table has {count} entries, {len(names)} expected"
    table = (ctypes.c_longlong * count).in_dll(lib, "rtiq_abi_layout")
    for name, value in zip(names, table):
        ours = _layout(S, name)
        if ours != value:
            return f"{name}: {value} compiled, {ours} in the ctypes layout"
    _declare(lib, S, embedded=True)
    return _defaults_problem(lib, S) or _solve_problem(lib, S, _embedded_solver(library, S, *_tiny_matrices(),
                                                                               *_TINY_QP, _TINY_SETTINGS)[1])


def _embedded_solver(library: osqp_build.Library, S, P, A, q, l, u, settings):
    """(loaded workspace, its initialised solver as a ctypes pointer, whether it was compiled now)
    of the QP built natively against ``library`` (rti_qih.osqp_build)."""
    with tempfile.TemporaryDirectory(prefix="rtiq_codegen_") as tmp:
        osqp_build.osqp_codegen(P, q, A, l, u, settings, tmp, profiling=True, include_sources=False)
        ws, built = osqp_build.load_workspace(library, Path(tmp))
    ws.rtiq_workspace_init.restype = ctypes.c_void_p
    ws.rtiq_workspace_init.argtypes = []
    return ws, ctypes.cast(ws.rtiq_workspace_init(), ctypes.POINTER(S["OSQPSolver"])), built


def _build_native(S: dict[str, type]) -> osqp_build.Library:
    """The native library for the layout S, built (or loaded from the cache) and checked.
    Raises osqp_build.BuildError with the reason."""
    with tempfile.TemporaryDirectory(prefix="rtiq_codegen_") as tmp:  # the configuration of the build
        (P, A), (q, l, u) = _tiny_matrices(), _TINY_QP
        osqp_build.osqp_codegen(P, q, A, l, u, _TINY_SETTINGS, tmp, profiling=True, include_sources=False)
        configure_h = osqp_build._text(Path(tmp) / "osqp_configure.h")
    text, names = abi_source(S)
    library = osqp_build.library(configure_h, {"rtiq_abi.c": text})
    try:
        problem = _native_check(library, library.lib, names, S)
    except (OSError, AttributeError, ValueError, TypeError) as exc:
        problem = f"{type(exc).__name__}: {exc}"
    if problem is not None:
        raise osqp_build.BuildError(f"the native build's ABI check failed: {problem}")
    return library


def _register_native(wheel: ctypes.CDLL) -> None:
    """Build and check the native library once per process (unless BACKEND_ENV says "wheel") and
    register its hot-path functions under NATIVE_NAMES; when it is not usable, those names get the
    wheel's addresses (never called then: no solver of the native backend exists in the process;
    compiled code that names both backends links either way)."""
    global _NATIVE, _NATIVE_PROBLEM
    source = wheel
    if os.environ.get(BACKEND_ENV, "native") == "wheel":
        _NATIVE_PROBLEM = f"{BACKEND_ENV}=wheel"
    else:
        try:
            _NATIVE = _build_native(_STRUCTS)
            source = _NATIVE.lib
        except osqp_build.BuildError as exc:
            _NATIVE_PROBLEM = str(exc).splitlines()[0]
        except Exception as exc:  # anything else the optional build raises (a source or the cache folder
            # not readable / writable, OSQP.codegen's own checks): the wheel's extension, as for a build error
            _NATIVE_PROBLEM = f"{type(exc).__name__}: {exc}"
    for native_name, name in zip(NATIVE_NAMES, _HOT_PATH):
        llvm.add_symbol(native_name, ctypes.cast(getattr(source, name), ctypes.c_void_p).value)


def native_problem(header: str | None = None) -> str | None:
    """None when the native build (rti_qih.osqp_build) is usable: the wheel's C API passes its check
    (the start-up's polished solves run there) and the library was built, loaded and checked (once
    per process); with ``header`` (a header text), the native library's check against that header's
    layout instead of the shipped one.  Else the reason."""
    wheel = abi_problem()
    if wheel is not None:
        return f"the wheel's C API is not usable ({wheel})"
    if header is None or _NATIVE_PROBLEM is not None:
        return _NATIVE_PROBLEM
    S = parse_structs(header, _PACKED[0])
    try:
        lib = ctypes.CDLL(str(_NATIVE.path), mode=osqp_build.DLOPEN_MODE)  # function objects of its own
        return _native_check(_NATIVE, lib, abi_source(_STRUCTS)[1], S)
    except (OSError, AttributeError, ValueError, TypeError) as exc:
        return f"{type(exc).__name__}: {exc}"


def _view(address: int, ctype, count: int) -> np.ndarray:
    """A NumPy view of ``count`` C values at ``address`` (memory owned by OSQP)."""
    return np.ctypeslib.as_array((ctype * count).from_address(address))


def _bind_views(obj, S, solverp, backend: int) -> None:
    """The solver's handle ``(address, backend)``, its live settings structure and the NumPy views
    of the compiled phases (see NativeQPSolver) as attributes of obj."""
    obj.address = ctypes.cast(solverp, ctypes.c_void_p).value
    obj.handle = (obj.address, backend)
    solver = solverp.contents
    Info, Sol, Set = S["OSQPInfo"], S["OSQPSolution"], S["OSQPSettings"]
    sol = Sol.from_address(solver.solution)
    obj._live_settings = Set.from_address(solver.settings)
    obj.x = _view(sol.x, OSQP_FLOAT, obj.n)
    obj.y = _view(sol.y, OSQP_FLOAT, obj.m)
    obj.status_val = _view(solver.info + Info.status_val.offset, OSQP_INT, 1)
    obj.iterations = _view(solver.info + Info.iter.offset, OSQP_INT, 1)
    obj.solve_time = _view(solver.info + Info.solve_time.offset, OSQP_FLOAT, 1)
    obj.check_termination = _view(solver.settings + Set.check_termination.offset, OSQP_INT, 1)
    obj.eps_abs = _view(solver.settings + Set.eps_abs.offset, OSQP_FLOAT, 1)  # read by rti_qih.predictor
    obj.eps_rel = _view(solver.settings + Set.eps_rel.offset, OSQP_FLOAT, 1)


class NativeQPSolver:
    """The OSQP problem of :class:`rti_qih.osqp_solver.QPSolver`, set up through OSQP's C API of
    the wheel's extension (``backend = "wheel"``).

    The same methods (the start-up and slow paths use them); compiled code calls OSQP on
    :attr:`handle` (address, :data:`WHEEL`) with the array attributes x (n,) and y (m,) of the solution, status_val and
    iterations (1,) int32 of the info, solve_time (1,) [s], and the settings' check_termination (1,) int32,
    eps_abs and eps_rel (1,) float64 (views of OSQP's live settings).
    Raises RuntimeError when :func:`abi_problem` reports a problem.
    """

    backend = "wheel"

    def __init__(self, P, q, A, l, u, settings: dict | None = None):
        problem = abi_problem()
        if problem is not None:
            raise RuntimeError(f"OSQP's C API cannot be used directly: {problem}")
        lib, S = _LIB, _STRUCTS
        self._lib, self._S = lib, S
        self.settings = {**REALTIME_SETTINGS, **(settings or {})}
        check_settings(self.settings)
        self.n, self.m = P.shape[0], A.shape[0]
        self.nnz_P, self.nnz_A = P.nnz, A.nnz
        self._keep = [np.ascontiguousarray(a, dtype=t) for a, t in
                      ((P.indptr, np.int32), (P.indices, np.int32), (P.data, float),
                       (A.indptr, np.int32), (A.indices, np.int32), (A.data, float))]
        vec = [np.ascontiguousarray(v, dtype=float) for v in (q, l, u)]
        Pc = _csc(S, self.n, self.n, *self._keep[:3])
        Ac = _csc(S, self.m, self.n, *self._keep[3:])
        try:
            self._settings = _settings_struct(S, lib, self.settings)
        except (ValueError, TypeError) as exc:
            raise ValueError(f"settings: OSQP rejected {settings}: {exc}") from None
        solverp = ctypes.POINTER(S["OSQPSolver"])()
        code = lib.osqp_setup(ctypes.byref(solverp), ctypes.byref(Pc), vec[0].ctypes.data, ctypes.byref(Ac),
                              vec[1].ctypes.data, vec[2].ctypes.data, self.m, self.n, ctypes.byref(self._settings))
        if code != 0:
            raise ValueError(f"settings: OSQP rejected {settings} (osqp_setup error {code})")
        self._solverp = solverp
        if "rho" in self.settings:  # as osqp.OSQP.setup
            lib.osqp_update_rho(solverp, float(self.settings["rho"]))
        weakref.finalize(self, lib.osqp_cleanup, solverp)
        _bind_views(self, S, solverp, WHEEL)

    # -- the QPSolver interface (Python level: start-up and slow paths) ---------------------
    def current_settings(self, keys) -> dict:
        """The settings as configured (as osqp.OSQP.settings: rho is the configured one, not the
        value adaptive rho moved it to)."""
        return {k: getattr(self._settings, k) for k in keys}

    def update_settings(self, **settings) -> None:
        """As osqp.OSQP.update_settings: rho through osqp_update_rho, the rest through osqp_update_settings."""
        settings = dict(settings)
        if "rho" in settings:
            self._lib.osqp_update_rho(self._solverp, float(settings["rho"]))
        rest = {k: v for k, v in settings.items() if k != "rho"}
        unknown = sorted(k for k in rest if not hasattr(self._settings, k))
        if unknown:
            raise ValueError(f"settings: unrecognized OSQP settings {unknown}")
        for key, value in rest.items():
            setattr(self._settings, key, type(getattr(self._settings, key))(value))
        if rest:
            code = self._lib.osqp_update_settings(self._solverp, ctypes.byref(self._settings))
            if code != 0:
                raise ValueError(f"settings: OSQP rejected {rest} (error {code})")
        self.settings.update(settings)

    def update_matrices(self, Px, Ax, q, l, u) -> None:
        update_matrices(self.handle, Px, Ax, q, l, u)

    def set_time_limit(self, seconds: float) -> None:
        """OSQP's time limit for the next solves [s]: one setting through osqp_update_settings,
        without :meth:`update_settings`' keyword handling (the budgeted loop calls it every sample)."""
        self._settings.time_limit = seconds
        code = self._lib.osqp_update_settings(self._solverp, ctypes.byref(self._settings))
        if code != 0:
            raise ValueError(f"seconds: OSQP rejected time_limit = {seconds!r} (error {code})")
        self.settings["time_limit"] = seconds

    def set_check_termination(self, interval: int) -> None:
        self.check_termination[0] = interval
        self._settings.check_termination = interval
        self.settings["check_termination"] = interval

    @property
    def rho(self) -> float:
        return float(self._live_settings.rho)

    def reset_rho(self) -> None:
        self._lib.osqp_update_rho(self._solverp, float(self.settings.get("rho", 0.1)))

    def update_bounds(self, l, u) -> None:
        update_bounds(self.handle, l, u)

    def warm_start(self, x, y) -> None:
        warm_start(self.handle, x, y)

    def solve(self) -> SolveInfo:
        solve(self.handle)
        return SolveInfo(int(self.status_val[0]), int(self.iterations[0]), float(self.solve_time[0]))

    def solution(self) -> tuple[np.ndarray, np.ndarray]:
        return self.x.copy(), self.y.copy()


class EmbeddedQPSolver:
    """The OSQP problem of :class:`NativeQPSolver` on OSQP's embedded sources built on this machine
    (rti_qih.osqp_build; ``backend = "native"``): the same methods and views; compiled code calls
    the native build on :attr:`handle` (address, :data:`NATIVE`).

    An embedded build has no polishing, which the start-up SQP uses: a :class:`NativeQPSolver` of the
    same problem (:attr:`startup`) gets every Python-level update (matrices, bounds, warm start) and
    setting too, and runs the Python-level solves with polishing on; rho follows the solver that last
    ran (copied to the other around each such solve: from there both factorise the same KKT matrix).
    ``compiled_now``: whether the workspace was compiled for this solver (False: from the cache).
    Raises RuntimeError when :func:`native_problem` reports a problem, osqp_build.BuildError when
    the workspace does not build, ValueError for settings OSQP rejects.
    """

    backend = "native"

    def __init__(self, P, q, A, l, u, settings: dict | None = None):
        problem = native_problem()
        if problem is not None:
            raise RuntimeError(f"the native OSQP build cannot be used: {problem}")
        self.startup = NativeQPSolver(P, q, A, l, u, settings)
        self.settings = self.startup.settings
        self.n, self.m, self.nnz_P, self.nnz_A = self.startup.n, self.startup.m, P.nnz, A.nnz
        lib, S = _NATIVE.lib, _STRUCTS
        self._lib = lib
        self._workspace, solverp, self.compiled_now = _embedded_solver(_NATIVE, S, P, A, q, l, u, self.settings)
        self._solverp = solverp
        _bind_views(self, S, solverp, NATIVE)
        ours, theirs = self._live_settings, self.startup._live_settings
        for field, _ in S["OSQPSettings"]._fields_:  # what OSQP.codegen exported is what the start-up runs
            if getattr(ours, field) != getattr(theirs, field):
                raise osqp_build.BuildError(f"the generated workspace's OSQPSettings.{field} is "
                                            f"{getattr(ours, field)}, the solver's {getattr(theirs, field)}")
        self._polished = False  # the last Python-level solve ran on the start-up's solver
        self._time_limit = _view(ctypes.addressof(ours) + S["OSQPSettings"].time_limit.offset, OSQP_FLOAT, 1)

    @staticmethod
    def _set_rho(lib, solverp, rho: float) -> None:
        if lib.osqp_update_rho(solverp, rho) != 0:
            raise ValueError(f"settings: OSQP rejected rho = {rho!r}")

    # -- the QPSolver interface ---------------------------------------------------------------
    def current_settings(self, keys) -> dict:
        return self.startup.current_settings(keys)

    def update_settings(self, **settings) -> None:
        """As NativeQPSolver.update_settings, on both solvers."""
        self.startup.update_settings(**settings)
        if "rho" in settings:
            self._set_rho(self._lib, self._solverp, float(settings["rho"]))
        if any(k != "rho" for k in settings):
            code = self._lib.osqp_update_settings(self._solverp, ctypes.byref(self.startup._settings))
            if code != 0:
                raise ValueError(f"settings: OSQP rejected {settings} (error {code})")

    def set_time_limit(self, seconds: float) -> None:
        """OSQP's time limit for the next solves [s] (validated by the start-up's solver, then written
        into the native solver's live settings: no C call)."""
        self.startup.set_time_limit(seconds)
        self._time_limit[0] = seconds

    def set_check_termination(self, interval: int) -> None:
        self.startup.set_check_termination(interval)
        self.check_termination[0] = interval

    @property
    def rho(self) -> float:
        return float(self._live_settings.rho)

    def reset_rho(self) -> None:
        self.startup.reset_rho()
        self._set_rho(self._lib, self._solverp, float(self.settings.get("rho", 0.1)))

    def update_matrices(self, Px, Ax, q, l, u) -> None:
        update_matrices(self.handle, Px, Ax, q, l, u)
        self.startup.update_matrices(Px, Ax, q, l, u)

    def update_bounds(self, l, u) -> None:
        update_bounds(self.handle, l, u)
        self.startup.update_bounds(l, u)

    def warm_start(self, x, y) -> None:
        warm_start(self.handle, x, y)
        self.startup.warm_start(x, y)

    def solve(self) -> SolveInfo:
        """A Python-level solve: on the native solver, or with polishing on (the start-up's) on
        :attr:`startup` from the rho the native one has (its rho is the native one's afterwards)."""
        if not self.settings.get("polishing"):
            self._polished = False
            solve(self.handle)
            return SolveInfo(int(self.status_val[0]), int(self.iterations[0]), float(self.solve_time[0]))
        self._polished = True
        if self.startup.rho != self.rho:
            self._set_rho(self.startup._lib, self.startup._solverp, self.rho)
        info = self.startup.solve()
        if self.startup.rho != self.rho:
            self._set_rho(self._lib, self._solverp, self.startup.rho)
        return info

    def solution(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the last Python-level solve's solution (x (n,), y (m,))."""
        return self.startup.solution() if self._polished else (self.x.copy(), self.y.copy())


def selected_backend(backend: str | None = None) -> str:
    """The backend asked for: ``backend`` ("native" or "wheel"), else $RTI_QIH_OSQP_BACKEND, else "native"."""
    choice = backend if backend is not None else os.environ.get(BACKEND_ENV, "native")
    if choice not in BACKENDS:
        where = "osqp_backend" if backend is not None else BACKEND_ENV
        raise ValueError(f"{where}: expected one of {BACKENDS}, got {choice!r}")
    return choice


def make_solver(P, q, A, l, u, settings: dict | None = None, backend: str | None = None):
    """The solver of the compiled phases: an :class:`EmbeddedQPSolver` when the native backend is
    selected (:func:`selected_backend`) and usable, else (with a one-line RuntimeWarning when the native
    build was selected but is not usable) a :class:`NativeQPSolver` on the wheel's extension."""
    if selected_backend(backend) == "native":
        problem = native_problem()
        if problem is None:
            try:
                return EmbeddedQPSolver(P, q, A, l, u, settings)
            except osqp_build.BuildError as exc:
                problem = str(exc).splitlines()[0]
            except OSError as exc:  # the cache folder not writable
                problem = f"{type(exc).__name__}: {exc}"
        if backend is not None or problem != f"{BACKEND_ENV}=wheel":  # silent only when the environment chose
            warnings.warn(f"rti_qih: native OSQP build not usable ({problem}); using the osqp wheel's extension",
                          RuntimeWarning, stacklevel=3)
    return NativeQPSolver(P, q, A, l, u, settings)


# -- compiled calls (also used by the compiled RTI phases) ----------------------------------
@nb.extending.intrinsic
def _call_python(typingctx, address, op, a, b, c, d, e):
    """int call(int op, intp a, b, c, d, e) at ``address`` (intp): a QPSolver's callback
    (rti_qih.osqp_solver.CALLBACK), called by address (data, not a constant: the caller stays cached)."""
    def codegen(context, builder, sig, args):
        intp = context.get_value_type(types.intp)
        fnty = ir.FunctionType(ir.IntType(32), [ir.IntType(32)] + [intp] * 5)
        target = builder.inttoptr(context.cast(builder, args[0], sig.args[0], types.intp), fnty.as_pointer())
        values = [context.cast(builder, args[1], sig.args[1], types.int32)]
        values += [context.cast(builder, v, t, types.intp) for v, t in zip(args[2:], sig.args[2:])]
        return builder.call(target, values)

    return types.int32(address, op, a, b, c, d, e), codegen


# solver: the handle (address, backend) of a NativeQPSolver (WHEEL), an EmbeddedQPSolver (NATIVE) or a
# rti_qih.osqp_solver.QPSolver (PYTHON)
@nb.njit(cache=True)
def update_matrices(solver, Px, Ax, q, l, u):
    """New values of q, l, u and of P, A (same pattern): OSQP re-scales and refactorises."""
    address, backend = solver
    if backend == NATIVE:
        n_update_data_vec(address, q.ctypes.data, l.ctypes.data, u.ctypes.data)
        return n_update_data_mat(address, Px.ctypes.data, 0, np.int32(Px.shape[0]), Ax.ctypes.data, 0,
                                 np.int32(Ax.shape[0]))
    if backend == PYTHON:
        return _call_python(address, OP_UPDATE_MATRICES, Px.ctypes.data, Ax.ctypes.data, q.ctypes.data,
                            l.ctypes.data, u.ctypes.data)
    c_update_data_vec(address, q.ctypes.data, l.ctypes.data, u.ctypes.data)
    return c_update_data_mat(address, Px.ctypes.data, 0, np.int32(Px.shape[0]), Ax.ctypes.data, 0,
                             np.int32(Ax.shape[0]))


@nb.njit(cache=True)
def update_bounds(solver, l, u):
    """New bounds l, u (m,) only: no refactorisation."""
    address, backend = solver
    if backend == NATIVE:
        return n_update_data_vec(address, 0, l.ctypes.data, u.ctypes.data)
    if backend == PYTHON:
        return _call_python(address, OP_UPDATE_BOUNDS, l.ctypes.data, u.ctypes.data, 0, 0, 0)
    return c_update_data_vec(address, 0, l.ctypes.data, u.ctypes.data)


@nb.njit(cache=True)
def warm_start(solver, x, y):
    """Primal (n,) and dual (m,) start of the next solve."""
    address, backend = solver
    if backend == NATIVE:
        return n_warm_start(address, x.ctypes.data, y.ctypes.data)
    if backend == PYTHON:
        return _call_python(address, OP_WARM_START, x.ctypes.data, y.ctypes.data, 0, 0, 0)
    return c_warm_start(address, x.ctypes.data, y.ctypes.data)


@nb.njit(cache=True)
def solve(solver):
    """ADMM from the warm start; status, iterations and solution are in the solver's views."""
    address, backend = solver
    if backend == NATIVE:
        return n_solve(address)
    if backend == PYTHON:
        return _call_python(address, OP_SOLVE, 0, 0, 0, 0, 0)
    return c_solve(address)
