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
"""
from __future__ import annotations

import ctypes
import math
import re
import weakref
from pathlib import Path

import llvmlite.binding as llvm
import numba as nb
import numpy as np
import osqp
from numba import types

from rti_qih.osqp_solver import REALTIME_SETTINGS, SolveInfo, check_settings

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
_STRUCTS: dict[str, type] | None = None
_PROBLEM: str | None = None
_CHECKED = False


def _declare(lib: ctypes.CDLL, S: dict[str, type]) -> None:
    Solver, Settings, Csc = S["OSQPSolver"], S["OSQPSettings"], S["OSQPCscMatrix"]
    pp = ctypes.POINTER(ctypes.POINTER(Solver))
    ps = ctypes.POINTER(Solver)
    dp = ctypes.c_void_p
    lib.osqp_set_default_settings.argtypes = [ctypes.POINTER(Settings)]
    lib.osqp_set_default_settings.restype = None
    lib.osqp_setup.argtypes = [pp, ctypes.POINTER(Csc), dp, ctypes.POINTER(Csc), dp, dp, OSQP_INT, OSQP_INT,
                               ctypes.POINTER(Settings)]
    lib.osqp_setup.restype = OSQP_INT
    lib.osqp_update_settings.argtypes = [ps, ctypes.POINTER(Settings)]
    lib.osqp_update_settings.restype = OSQP_INT
    lib.osqp_update_rho.argtypes = [ps, OSQP_FLOAT]
    lib.osqp_update_rho.restype = OSQP_INT
    lib.osqp_cleanup.argtypes = [ps]
    lib.osqp_cleanup.restype = OSQP_INT
    lib.osqp_get_dimensions.argtypes = [ps, ctypes.c_void_p, ctypes.c_void_p]
    lib.osqp_get_dimensions.restype = None
    for name in _HOT_PATH:
        getattr(lib, name)  # AttributeError when the extension lacks a hot-path symbol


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


def _round_trip(lib, S) -> str | None:
    """None when the parsed layout reads what the C library writes; else the first difference."""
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
    # a one-variable QP: min 1/2 x^2 - x s.t. 0 <= x <= 0.5 -> x = 0.5, y = 0.5, objective -0.375
    P_x, A_x = np.array([1.0]), np.array([1.0])
    ip, ii = np.array([0, 1], dtype=np.int32), np.array([0], dtype=np.int32)
    q, l, u = np.array([-1.0]), np.array([0.0]), np.array([0.5])
    P, A = _csc(S, 1, 1, ip, ii, P_x), _csc(S, 1, 1, ip, ii, A_x)
    st = _settings_struct(S, lib, {"verbose": 0, "eps_abs": 1e-9, "eps_rel": 1e-9, "polishing": 1})
    solverp = ctypes.POINTER(S["OSQPSolver"])()
    if lib.osqp_setup(ctypes.byref(solverp), ctypes.byref(P), q.ctypes.data, ctypes.byref(A), l.ctypes.data,
                      u.ctypes.data, 1, 1, ctypes.byref(st)) != 0:
        return "osqp_setup failed on a one-variable QP"
    try:
        dims = (ctypes.c_int64 * 2)(-1, -1)
        lib.osqp_get_dimensions(solverp, ctypes.byref(dims, 0), ctypes.byref(dims, 8))
        if list(dims) != [1 | (-1 << 32), 1 | (-1 << 32)]:
            return f"osqp_get_dimensions wrote {list(dims)}: OSQPInt is not a 32-bit integer"
        solver = solverp.contents
        back = ctypes.cast(solver.settings, ctypes.POINTER(Settings)).contents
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
    finally:
        lib.osqp_cleanup(solverp)
    return None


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
    return problem


def _view(address: int, ctype, count: int) -> np.ndarray:
    """A NumPy view of ``count`` C values at ``address`` (memory owned by OSQP)."""
    return np.ctypeslib.as_array((ctype * count).from_address(address))


class NativeQPSolver:
    """The OSQP problem of :class:`rti_qih.osqp_solver.QPSolver`, set up through OSQP's C API.

    The same methods (the start-up and slow paths use them); compiled code calls OSQP on
    :attr:`address` with the array attributes x (n,) and y (m,) of the solution, status_val and
    iterations (1,) int32 of the info, solve_time (1,) [s], and the settings' check_termination (1,) int32,
    eps_abs and eps_rel (1,) float64 (views of OSQP's live settings).
    Raises RuntimeError when :func:`abi_problem` reports a problem.
    """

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
        self.address = ctypes.cast(solverp, ctypes.c_void_p).value
        solver = solverp.contents
        Info, Sol, Set = S["OSQPInfo"], S["OSQPSolution"], S["OSQPSettings"]
        sol = Sol.from_address(solver.solution)
        self._live_settings = Set.from_address(solver.settings)
        self.x = _view(sol.x, OSQP_FLOAT, self.n)
        self.y = _view(sol.y, OSQP_FLOAT, self.m)
        self.status_val = _view(solver.info + Info.status_val.offset, OSQP_INT, 1)
        self.iterations = _view(solver.info + Info.iter.offset, OSQP_INT, 1)
        self.solve_time = _view(solver.info + Info.solve_time.offset, OSQP_FLOAT, 1)
        self.check_termination = _view(solver.settings + Set.check_termination.offset, OSQP_INT, 1)
        self.eps_abs = _view(solver.settings + Set.eps_abs.offset, OSQP_FLOAT, 1)  # read by rti_qih.predictor
        self.eps_rel = _view(solver.settings + Set.eps_rel.offset, OSQP_FLOAT, 1)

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
        update_matrices(self.address, Px, Ax, q, l, u)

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
        update_bounds(self.address, l, u)

    def warm_start(self, x, y) -> None:
        warm_start(self.address, x, y)

    def solve(self) -> SolveInfo:
        solve(self.address)
        return SolveInfo(int(self.status_val[0]), int(self.iterations[0]), float(self.solve_time[0]))

    def solution(self) -> tuple[np.ndarray, np.ndarray]:
        return self.x.copy(), self.y.copy()


# -- compiled calls (also used by the compiled RTI phases) ----------------------------------
@nb.njit(cache=True)
def update_matrices(solver, Px, Ax, q, l, u):
    """New values of q, l, u and of P, A (same pattern): OSQP re-scales and refactorises."""
    c_update_data_vec(solver, q.ctypes.data, l.ctypes.data, u.ctypes.data)
    return c_update_data_mat(solver, Px.ctypes.data, 0, np.int32(Px.shape[0]), Ax.ctypes.data, 0,
                             np.int32(Ax.shape[0]))


@nb.njit(cache=True)
def update_bounds(solver, l, u):
    """New bounds l, u (m,) only: no refactorisation."""
    return c_update_data_vec(solver, 0, l.ctypes.data, u.ctypes.data)


@nb.njit(cache=True)
def warm_start(solver, x, y):
    """Primal (n,) and dual (m,) start of the next solve."""
    return c_warm_start(solver, x.ctypes.data, y.ctypes.data)


@nb.njit(cache=True)
def solve(solver):
    """ADMM from the warm start; status, iterations and solution are in the solver's views."""
    return c_solve(solver)
