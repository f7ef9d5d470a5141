"""Drive the exported C controller (codegen/c_export.py) from Python through ctypes.

:class:`CController` exports a built :class:`rti_qih.rti.RTIController`, builds the folder with
its Makefile (the system's C compiler, ``make``) and offers the same ``reset`` / ``prepare`` /
``feedback`` / ``step`` protocol, so :func:`rti_qih.closed_loop.simulate` runs it unchanged.
The start-up SQP stays in Python: ``reset(x0)`` runs the Python controller's ``reset`` and loads
its converged plan, duals, terminal multiplier and OSQP rho into the C controller
(``rti_set_plan``); every later step runs in C only.
"""
from __future__ import annotations

import ctypes
import math
import os
import shutil
import subprocess
import tempfile
import time
import weakref
from pathlib import Path

import numba as nb
import numpy as np
from llvmlite import ir
from numba import types
from numba.experimental import structref

from codegen.c_export import export_c
from rti_qih.osqp_build import c_compiler
from rti_qih.rti import _FLOAT64, RTIController, StepRecords, _now_ns
from rti_qih.rti_phases import (ENTRY_CLOCK, BorrowedVector, WorkspaceAt, _clock_ns, _copy, _finite_sum,
                                _workspace_at, new_struct, workspace_address)
from rti_qih.validation import as_finite_array


class RTIInfo(ctypes.Structure):
    """Mirror of ``rti_info_t`` (rti.h)."""

    _fields_ = [("status", ctypes.c_int), ("osqp_status", ctypes.c_int), ("iterations", ctypes.c_int),
                ("slack", ctypes.c_double), ("projection", ctypes.c_double), ("mu", ctypes.c_double),
                ("rho", ctypes.c_double), ("level", ctypes.c_double), ("steps", ctypes.c_long),
                ("slack_l1", ctypes.c_double), ("presolve_iterations", ctypes.c_int),
                ("predicted", ctypes.c_int)]


#: The Makefile's OPT for a library built and run on this machine.
HOST_OPT = "-O3 -march=native"


def compiler() -> str | None:
    """The C compiler the Makefile will use ($CC or gcc), or None when it (or make) is missing."""
    cc = c_compiler()
    return cc if cc is not None and shutil.which("make") is not None else None


def build(folder, targets=("librti.so",), make_args=(), clean: bool = False) -> str:
    """Run ``make`` in an exported folder; returns the compiler output (stdout and stderr).
    Raises RuntimeError with that output when the build fails."""
    folder = Path(folder)
    if compiler() is None:
        raise RuntimeError("no C compiler: install gcc (or set CC) and make to build the exported controller")
    if clean:
        subprocess.run(["make", "-C", str(folder), "clean"], capture_output=True, text=True, check=False)
    jobs = str(max(1, min(8, os.cpu_count() or 1)))
    proc = subprocess.run(["make", "-C", str(folder), "-j", jobs, *make_args, *targets], capture_output=True,
                          text=True, check=False)
    out = proc.stdout + proc.stderr
    if proc.returncode != 0:
        raise RuntimeError(f"building {folder} failed:\n{out}")
    return out


def _ptr(a: np.ndarray):
    return a.ctypes.data_as(ctypes.POINTER(ctypes.c_double))


@structref.register
class _RecorderType(types.StructRef):
    """The C controller's statistics (views of its memory) and the records they are copied into."""


class _Recorder(structref.StructRefProxy):
    """Boxed :class:`_RecorderType`."""


structref.define_boxing(_RecorderType, _Recorder)

_RECORDER_FIELDS = ("info_i32", "info_f64", "int_at", "float_at", "nodes", "x", "clock", "pending_prepare_ns",
                    "count", "prepare_ns", "feedback_ns", "status", "osqp_status", "iterations", "slack", "projection",
                    "plan_xN", "slack_l1", "presolve_iterations", "predicted")
_INFO_INT = ("status", "osqp_status", "iterations", "presolve_iterations", "predicted")
_INFO_FLOAT = ("slack", "projection", "slack_l1")


@nb.njit(cache=True)
def _record(r, prepare_ns, feedback_ns):
    """One step's record from the C controller's rti_info_t (viewed as int32 and as float64; int_at,
    float_at: the indices of _INFO_INT and _INFO_FLOAT in those views) and its plan's last node."""
    i = r.count[0] % r.status.shape[0]
    a, b = r.int_at, r.float_at
    r.prepare_ns[i] = prepare_ns
    r.feedback_ns[i] = feedback_ns
    r.status[i] = r.info_i32[a[0]]
    r.osqp_status[i] = r.info_i32[a[1]]
    r.iterations[i] = r.info_i32[a[2]]
    r.presolve_iterations[i] = r.info_i32[a[3]]
    r.predicted[i] = r.info_i32[a[4]]
    r.slack[i] = r.info_f64[b[0]]
    r.projection[i] = r.info_f64[b[1]]
    r.slack_l1[i] = r.info_f64[b[2]]
    nx = r.plan_xN.shape[1]
    base = r.nodes.shape[0] - nx
    for j in range(nx):
        r.plan_xN[i, j] = r.nodes[base + j]
    r.count[0] += 1


# -- the phases as one compiled call each -----------------------------------------------------
# Called through ctypes, with the state's finiteness checked, copied into the library's buffer and
# the input copied out by NumPy, the C feedback cost several us more than the rti_feedback call
# inside it (docs/benchmarks.md, The exported C controller).  The entries below call the
# library's functions through their addresses (arguments, not constants: Numba's cache stays
# valid), take the recorder by address (rti_phases.WorkspaceAt) and the state and output as
# borrowed vectors, and time themselves from the caller's perf_counter_ns reading where that is the
# C library's clock (rti_phases.ENTRY_CLOCK).
#: _feedback_at's code for a non-finite state (rti_feedback not called).
NOT_FINITE = -(1 << 30)


@nb.extending.intrinsic
def _call_prepare(typingctx, address):
    """int rti_prepare(void) at ``address`` (intp)."""
    def codegen(context, builder, sig, args):
        fnty = ir.FunctionType(ir.IntType(32), [])
        return builder.call(builder.inttoptr(args[0], fnty.as_pointer()), [])

    return types.int32(address), codegen


@nb.extending.intrinsic
def _call_feedback(typingctx, address, x, u):
    """int rti_feedback(const double *x, double *u) at ``address`` (intp), on the data of the
    contiguous float64 vectors x and u."""
    def codegen(context, builder, sig, args):
        dp = ir.DoubleType().as_pointer()
        fnty = ir.FunctionType(ir.IntType(32), [dp, dp])
        xa = context.make_array(sig.args[1])(context, builder, args[1])
        ua = context.make_array(sig.args[2])(context, builder, args[2])
        return builder.call(builder.inttoptr(args[0], fnty.as_pointer()), [xa.data, ua.data])

    return types.int32(address, x, u), codegen


@nb.njit(cache=True)
def _prepare_at(address, ref, t0):
    """rti_prepare at ``address`` (the recorder ``ref``, WorkspaceAt); with t0 an integer
    (perf_counter_ns, ENTRY_CLOCK) its time since t0 kept for the next record; returns its code."""
    r = _workspace_at(ref)
    code = _call_prepare(address)
    if t0 is not None:
        r.pending_prepare_ns[0] = _clock_ns(r.clock) - t0
    return code


@nb.njit(cache=True)
def _feedback_at(address, ref, x, u, t0):
    """rti_feedback at ``address`` on the state x (BorrowedVector (nx,), copied into the recorder's
    contiguous r.x), the input written to u (a contiguous (nu,) array), the step recorded with t0 as
    for :func:`_prepare_at` (None: the caller records).  Returns rti_feedback's status, or NOT_FINITE
    (nothing done) when x is not finite."""
    r = _workspace_at(ref)
    if not _finite_sum(x):
        return NOT_FINITE
    _copy(r.x, x)
    code = _call_feedback(address, r.x, u)
    if t0 is not None:
        _record(r, r.pending_prepare_ns[0], _clock_ns(r.clock) - t0)
    return code


class CController:
    """The C controller exported from ``controller`` (an RTIController), in the Python loop.

    folder: where to export and build (default: a temporary folder, removed with the object).  The
    library is built for and loaded on this machine: OPT is HOST_OPT (``-march=native``; the exported
    Makefile's own default, ``-O3``, is portable; floating point stays unfused either way, so the
    results are the same bit for bit).  The Python controller is kept as
    :attr:`reference` for the start-up SQP.  :attr:`records` has the fields of the Python
    controller's (prepare_ns and feedback_ns: the times of the prepare() and feedback() calls, from
    their start to the C function's return).
    """

    def __init__(self, controller: RTIController, folder=None, record_capacity: int = 20000):
        self.reference = controller
        self.ocp = controller.ocp
        self.model = controller.model
        self.folder = Path(tempfile.mkdtemp(prefix="rti_c_")) if folder is None else Path(folder)
        if folder is None:  # a temporary build: removed with the object (the library stays mapped)
            weakref.finalize(self, shutil.rmtree, str(self.folder), True)
        export_c(controller, self.folder)
        self.build_log = build(self.folder, make_args=(f"OPT={HOST_OPT}",))
        self.lib = ctypes.CDLL(str((self.folder / "librti.so").resolve()))
        lib = self.lib
        dp = ctypes.POINTER(ctypes.c_double)
        lib.rti_init.restype = ctypes.c_int
        lib.rti_set_plan.argtypes = [dp, dp, dp, ctypes.c_double, ctypes.c_double, ctypes.c_int, ctypes.c_int]
        lib.rti_set_plan.restype = ctypes.c_int
        lib.rti_set_rollout.argtypes = [dp]
        lib.rti_set_time_limit.argtypes = [ctypes.c_double]
        lib.rti_set_time_limit.restype = ctypes.c_int
        lib.rti_set_penalty.argtypes = [ctypes.c_double, ctypes.c_double, dp]
        lib.rti_set_last.argtypes = [dp, dp]
        lib.rti_set_facets.argtypes = [ctypes.POINTER(ctypes.c_longlong)]
        lib.rti_set_facets.restype = ctypes.c_int
        lib.rti_set_rehearsal.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int, dp, dp, dp, dp,
                                          ctypes.POINTER(ctypes.c_longlong)]
        lib.rti_set_rehearsal.restype = ctypes.c_int
        lib.rti_set_last.restype = None
        lib.rti_set_penalty.restype = None
        lib.rti_prepare.restype = ctypes.c_int
        lib.rti_feedback.argtypes = [dp, dp]
        lib.rti_feedback.restype = ctypes.c_int
        lib.rti_status.restype = ctypes.POINTER(RTIInfo)
        lib.rti_get_plan.argtypes = [dp, dp, dp]
        lib.rti_nodes.restype = ctypes.c_void_p
        lib.rti_nodes.argtypes = []
        lib.rti_simulate.argtypes = [dp, dp, ctypes.c_double, ctypes.c_int, dp]
        lib.rti_init.argtypes = []
        lay = controller.layout
        self.nx, self.nu, self.N, self.m = lay.nx, lay.nu, lay.N, lay.m
        self._x_shape = (self.nx,)
        self._u_next = np.empty(self.nu)  # the next feedback's output, allocated before the state arrives
        self._info = lib.rti_status().contents
        self.records = StepRecords(record_capacity, self.nx)
        self.startup = None
        # views of the C controller's memory (static storage: fixed for the library's lifetime)
        self._nodes = np.ctypeslib.as_array((ctypes.c_double * ((self.N + 1) * self.nx)).from_address(lib.rti_nodes()))
        size = ctypes.sizeof(RTIInfo)
        info = ctypes.addressof(self._info)
        rec = self.records
        self._recorder_arrays = {  # borrowed by the recorder (rti_phases.new_struct): kept here
            "info_i32": np.ctypeslib.as_array((ctypes.c_int32 * (size // 4)).from_address(info)),
            "info_f64": np.ctypeslib.as_array((ctypes.c_double * (size // 8)).from_address(info)),
            "int_at": np.array([getattr(RTIInfo, f).offset // 4 for f in _INFO_INT]),
            "float_at": np.array([getattr(RTIInfo, f).offset // 8 for f in _INFO_FLOAT]),
            "nodes": self._nodes, "x": np.zeros(self.nx),
            "clock": np.array([getattr(time, "CLOCK_MONOTONIC", 0), 0, 0], dtype=np.int64),
            "pending_prepare_ns": np.zeros(1, dtype=np.int64), "count": rec.count_array, "prepare_ns": rec.prepare_ns,
            "feedback_ns": rec.feedback_ns, "status": rec.status, "osqp_status": rec.osqp_status,
            "iterations": rec.iterations, "slack": rec.slack, "projection": rec.projection, "plan_xN": rec.plan_xN,
            "slack_l1": rec.slack_l1, "presolve_iterations": rec.presolve_iterations,
            "predicted": rec.predicted}
        self._recorder = new_struct(_RecorderType, _RECORDER_FIELDS, self._recorder_arrays)
        self._pending_prepare_ns = self._recorder_arrays["pending_prepare_ns"]
        # the compiled calls of rti_prepare and rti_feedback ("the phases as one compiled call each")
        ref = WorkspaceAt(nb.typeof(self._recorder))
        self._recorder_address = workspace_address(self._recorder)
        self._entry_clock = ENTRY_CLOCK
        t0_type = types.int64 if ENTRY_CLOCK else types.none
        vector = BorrowedVector()
        self._prepare_address = ctypes.cast(lib.rti_prepare, ctypes.c_void_p).value
        self._feedback_address = ctypes.cast(lib.rti_feedback, ctypes.c_void_p).value
        self._prepare_entry = _prepare_at.compile((types.intp, ref, t0_type))
        self._feedback_entry = _feedback_at.compile((types.intp, ref, vector, vector, t0_type))
        self._check(lib.rti_init(), "rti_init")

    @staticmethod
    def _check(code: int, what: str) -> None:
        if code != 0:
            raise RuntimeError(f"{what}: OSQP error code {code}")

    # -- start ----------------------------------------------------------------------------
    def load_plan(self, controller: RTIController | None = None) -> None:
        """Continue from the state of a Python controller (default: the reference): its plan,
        duals, terminal multiplier, OSQP rho, pending shift, L1 weights, slack warm start and start-up
        rehearsal."""
        s = (self.reference if controller is None else controller).warm_state()
        xs, us, y = (np.ascontiguousarray(s[k], dtype=float) for k in ("xs", "us", "y"))
        self._check(self.lib.rti_set_plan(_ptr(xs), _ptr(us), _ptr(y), s["mu"], s["rho"], int(s["has_plan"]),
                                          int(s["shift_pending"])), "rti_set_plan")
        slacks = np.ascontiguousarray(s["slacks"], dtype=float)
        self.lib.rti_set_penalty(s["weights"][0], s["weights"][1], _ptr(slacks))
        x_last, u_last = (np.ascontiguousarray(s[k], dtype=float) for k in ("x_last", "u_last"))
        self.lib.rti_set_last(_ptr(x_last), _ptr(u_last))
        if self.reference.fine is not None:
            ids = np.ascontiguousarray(s["facet_ids"], dtype=np.int64)
            self._check(self.lib.rti_set_facets(ids.ctypes.data_as(ctypes.POINTER(ctypes.c_longlong))),
                        "rti_set_facets")
        r = s["rehearsal"]
        xr, ur, yr, zr = (np.ascontiguousarray(r[k], dtype=float) for k in ("xs", "us", "y", "z"))
        ids = np.ascontiguousarray(r["facet_ids"], dtype=np.int64)
        self._check(self.lib.rti_set_rehearsal(s["rehearsed"], s["converged"], s["steps"], _ptr(xr), _ptr(ur), _ptr(yr),
                                               _ptr(zr), ids.ctypes.data_as(ctypes.POINTER(ctypes.c_longlong))),
                    "rti_set_rehearsal")
        self.records.clear()

    def reset(self, x0):
        """Start-up at x0: the Python controller's SQP (``RTIController.reset``, with its options), then
        its plan loaded into the C controller.  Returns the start-up report."""
        self.startup = self.reference.reset(x0)
        self.load_plan()
        return self.startup

    def reset_rollout(self, x0) -> None:
        """Start without the SQP: the terminal law rolled out from x0 and clipped to U (C only)."""
        x0 = np.ascontiguousarray(as_finite_array(x0, "x0", (self.nx,)))
        self._check(self.lib.rti_set_rollout(_ptr(x0)), "rti_set_rollout")
        self.records.clear()

    def set_time_limit(self, seconds: float) -> None:
        """The C controller's ADMM time limit per feedback [s] (0: none; ``rti_set_time_limit``)."""
        seconds = float(seconds)
        if self.lib.rti_set_time_limit(seconds) != 0:
            raise ValueError(f"seconds: expected a time limit >= 0 (and a clock), got {seconds}")

    # -- phases ---------------------------------------------------------------------------
    def prepare(self) -> None:
        t0 = _now_ns()
        if self._entry_clock:  # timed inside the call
            code = self._prepare_entry(self._prepare_address, self._recorder_address, t0)
        else:
            code = self._prepare_entry(self._prepare_address, self._recorder_address, None)
            self._pending_prepare_ns[0] = _now_ns() - t0
        if code != 0:
            self._check(code, "rti_prepare")
        if self._u_next is None:  # the next feedback's output
            self._u_next = np.empty(self.nu)

    def feedback(self, x) -> np.ndarray:
        """Feedback at the measured state x (nx,); returns u (nu,).  Raises ValueError for a
        wrong shape or a non-finite state (as the Python controller)."""
        t0 = _now_ns()
        if not (type(x) is np.ndarray and x.dtype is _FLOAT64 and x.shape == self._x_shape):
            x = as_finite_array(x, "x", self._x_shape)  # the slow path names what is wrong, or converts
        u = self._u_next
        if u is None:  # a step, or a second feedback without a preparation
            u = np.empty(self.nu)
        code = self._feedback_entry(self._feedback_address, self._recorder_address, x, u,
                                    t0 if self._entry_clock else None)  # x, u borrowed: checked
        if code == NOT_FINITE:
            as_finite_array(x, "x", self._x_shape)  # raises
        self._u_next = None
        if not self._entry_clock:
            _record(self._recorder, self._pending_prepare_ns[0], _now_ns() - t0)
        return u

    def step(self, x) -> np.ndarray:
        self.prepare()
        return self.feedback(x)

    # -- inspection -----------------------------------------------------------------------
    def status(self) -> dict:
        """The C controller's statistics of the last step (``rti_status``)."""
        info = self._info
        return {name: getattr(info, name) for name, _ in RTIInfo._fields_}

    @property
    def plan(self) -> tuple[np.ndarray, np.ndarray]:
        """Current trajectory (nodes (N+1, nx), inputs (N, nu)), copies."""
        xs, us = np.zeros((self.N + 1, self.nx)), np.zeros((self.N, self.nu))
        self.lib.rti_get_plan(_ptr(xs), _ptr(us), None)
        return xs, us

    @property
    def duals(self) -> np.ndarray:
        """OSQP's scaled duals of the last solved QP (m,)."""
        xs, us, y = np.zeros((self.N + 1, self.nx)), np.zeros((self.N, self.nu)), np.zeros(self.m)
        self.lib.rti_get_plan(_ptr(xs), _ptr(us), _ptr(y))
        return y

    def simulate(self, x, u, h: float, steps: int) -> np.ndarray:
        """The C model's RK4: ``steps`` steps of size h [s] from x under constant u -> (nx,)."""
        x = np.ascontiguousarray(as_finite_array(x, "x", (self.nx,)))
        u = np.ascontiguousarray(as_finite_array(u, "u", (self.nu,)))
        out = np.zeros(self.nx)
        self.lib.rti_simulate(_ptr(x), _ptr(u), float(h), int(steps), _ptr(out))
        return out

    def terminal_levels(self) -> np.ndarray:
        """E at the last node of each recorded step's plan."""
        return self.ocp.terminal.level(self.model, self.records.view("plan_xN"))


def lockstep(python: RTIController, c: CController, x0, duration: float = 10.0, plant_substeps: int = 200):
    """Run the Python and the C controller side by side on the plant driven by the Python
    controller's inputs (both see the same measured state every step).

    Returns a dict: "u_py", "u_c" (K, nu) inputs, "status_py", "status_c" (K,) statuses,
    "iter_py", "iter_c" (K,) ADMM iterations, "x" (K+1, nx) plant states.
    """
    ocp = python.ocp
    K = int(round(duration / ocp.delta))
    python.reset(x0)
    c.load_plan(python)
    nx, nu = c.nx, c.nu
    x = np.empty((K + 1, nx))
    x[0] = as_finite_array(x0, "x0", (nx,))
    u_py, u_c = np.empty((K, nu)), np.empty((K, nu))
    hp = ocp.delta / plant_substeps
    for k in range(K):
        u_py[k] = python.step(x[k])
        u_c[k] = c.step(x[k])
        xk = x[k].copy()
        for _ in range(plant_substeps):
            ocp.model.kernels.rk4_simulate(xk.copy(), u_py[k], ocp.model.p, hp, 1, xk)
        x[k + 1] = xk
    return {"u_py": u_py, "u_c": u_c, "status_py": python.records.view("status").copy(),
            "status_c": c.records.view("status").copy(), "iter_py": python.records.view("iterations").copy(),
            "iter_c": c.records.view("iterations").copy(), "x": x,
            "max_rel_input_error": float(np.max(np.abs(u_py - u_c) / (ocp.u_max - ocp.u_min))) if K else math.nan}
