"""The RTI phases as single compiled calls on a workspace: the one implementation of the
controller's algorithm in the package (rti_qih.rti drives it; the C export repeats it).

:func:`prepare` and :func:`feedback` are the two phases (docs/design.md §8) plus the record
of the step: shift, linearisation, QP value write, OSQP matrix update, presolve with its tangential
predictor (rti_qih.predictor), state embedding, the predictor's verified use, warm start, ADMM,
solution read, fallback, penalty-weight adaptation and the record all run without returning to
Python; with the fine polytope also its facet selection, the solution check with its reselections
and second solves, the projection of the terminal node and the facets' multiplier
(rti_qih.fine_polytope's kernels).  The start-up SQP (rti_qih.rti) calls pieces of them:
:func:`prepare_qp`, :func:`startup_embed`, :func:`use_solution`, :func:`set_weights`,
:func:`start_plan`.  OSQP is called through its C API (rti_qih.osqp_native), or its Python API
through a callback (rti_qih.osqp_solver.QPSolver); the model's kernels through first-class function
values held in the workspace (typed by signature, so the phases are cached once for every model).

The workspace is a Numba structref holding the controller's own arrays (the memory rti_qih.rti's
start-up reads and writes too) and two state vectors: ``fstate`` (float64, the F_* indices) and
``istate`` (int64, the I_* indices), the scalar state of the controller.
"""
from __future__ import annotations

import ctypes
import functools
import math
import platform
import sys
import time
import warnings

import numba as nb
import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.core.datamodel import models
from numba.core.pythonapi import NativeValue
from numba.experimental import structref
from numba.np.arrayobj import make_array

from rti_qih import osqp_native as native
from rti_qih import predictor
from rti_qih.fine_polytope import (MAX_RESELECTIONS, carries_rehearsal, carry_facets, check_solution, enforced_facets,
                                   facet_multiplier, inside_by_model, radial_row, relax_far_facets, relaxed,
                                   select_facets)
from rti_qih.osqp_solver import SOLVED, TIME_LIMIT_REACHED
from rti_qih.qp import appended_stage_duals, write_qp_values, write_slack_weights, write_terminal_rows

#: fstate indices: terminal multiplier, L1 weights in use (path, terminal), last measured state's
#: path violation, the step's path L1 weight, largest slack, input projection, |dE|, terminal level.
F_MU, F_W_PATH, F_W_TERM, F_VIOLATION, F_SOLVED_L1, F_SLACK, F_PROJECTION, F_TERM_NORM, F_LEVEL = range(9)
N_FSTATE = 9
#: istate indices: a plan exists, a shift is pending, the QP was presolved, presolve iterations,
#: the step's status (OSQP's, or -1 / -2 fallback), the last preparation time [ns], consecutive
#: linearisations carrying the fine polytope's active facets, its within-step reselections (cumulative),
#: feedbacks since the last start-up, the start-up rehearsal's steps held and how many of them (the first)
#: are converged plans (docs/design.md §12), whether the start-up SQP is running (its linearisations fade
#: the fine polytope's curvature and relax no facet: :func:`linearise`) and whether the phases time their
#: pieces (P_*).
(I_HAS_PLAN, I_SHIFT_PENDING, I_PRESOLVED, I_PRESOLVE_ITERATIONS, I_STATUS, I_PREPARE_NS, I_SAME_FACETS,
 I_RESELECTIONS, I_STEPS, I_REHEARSED, I_CONVERGED, I_STARTUP, I_PROFILE) = range(13)
N_ISTATE = 13
#: The pieces the phases time while istate[I_PROFILE] is set (rti_qih.profiling's breakdown), summed [ns] into
#: the workspace's ``pieces`` until the caller clears it: the model's linearisation kernel, the rest of the QP
#: write (terminal cost, facet selection, write_qp_values), OSQP's matrix updates, its bound updates and warm
#: starts, its solves as OSQP times them and the rest of the solve calls; then the clock reads taken (a count).
P_LINEARISE, P_QP_DATA, P_UPDATE_MATRICES, P_UPDATE_BOUNDS, P_SOLVE_OWN, P_SOLVE_CALL, P_CLOCK_READS = range(7)
N_PIECES = 7



@structref.register
class KernelsType(types.StructRef):
    """The model's kernels as first-class functions."""


class Kernels(structref.StructRefProxy):
    """Boxed :class:`KernelsType` (made by :func:`make_kernels`)."""


structref.define_boxing(KernelsType, Kernels)

#: The model kernels the phases call: the forms taking their scratch from the caller (``ws.work``).
KERNEL_NAMES = ("linearize_all_work", "terminal_cost_work", "shift_trajectory_work", "rk4_simulate_work",
                "rollout_terminal_law_work", "terminal_law_work")


def make_kernels(kernels, arg_types: dict) -> Kernels:
    """The kernels ``KERNEL_NAMES`` of a model's kernel module, compiled for the argument types
    ``arg_types[name]`` (a tuple of Numba types) and held as function values."""
    results = {"linearize_all_work": types.float64, "terminal_cost_work": types.float64}
    fields = [(name, types.FunctionType(results.get(name, types.none)(*arg_types[name]))) for name in KERNEL_NAMES]
    ktype = KernelsType(fields)
    ctor = nb.njit(ktype(types.TypeRef(ktype), *[t for _, t in fields]), cache=True)(_new_kernels)
    return ctor(ktype, *[getattr(kernels, name) for name in KERNEL_NAMES])


def _new_kernels(ktype, linearize_all, terminal_cost, shift_trajectory, rk4_simulate, rollout_terminal_law,
                 terminal_law):
    k = structref.new(ktype)
    k.linearize_all_work = linearize_all
    k.terminal_cost_work = terminal_cost
    k.shift_trajectory_work = shift_trajectory
    k.rk4_simulate_work = rk4_simulate
    k.rollout_terminal_law_work = rollout_terminal_law
    k.terminal_law_work = terminal_law
    return k


@structref.register
class WorkspaceType(types.StructRef):
    """All arrays and constants of the compiled phases (fields: :data:`WORKSPACE_FIELDS`)."""

    def preprocess_fields(self, fields):
        return tuple((name, types.unliteral(t)) for name, t in fields)


class Workspace(structref.StructRefProxy):
    """Boxed :class:`WorkspaceType`; built by ``RTIController`` (rti_qih.rti)."""


#: Field names of the workspace, in constructor order.
WORKSPACE_FIELDS = (
    "kern", "solver", "sol_x", "sol_y", "osqp_status", "osqp_iter", "osqp_time", "check_termination",
    "kind", "K", "P", "p", "h", "M", "W", "w_diag", "u_min", "u_max", "h_min", "h_max", "alpha",
    "slack_l2", "terminal_slack_l2", "recovery_threshold", "exact_weights", "recovery_weights", "presolve",
    "startup_flat_decay",
    "xsub", "Ssub", "qcost", "g", "H", "hsub", "Jhsub", "defects", "h1", "Jh1",
    "xs", "us", "dE", "HE", "u_apply", "x_in", "x_last", "x_pred", "u_law", "work",
    "grid", "critical", "linearised_ellipsoid", "pos_dynA", "pos_dynB", "pos_path", "pos_path_s", "pos_Pblk",
    "pos_Pterm", "pos_Pslack", "pos_term", "pos_term_s", "row_dyn", "row_in", "row_path", "row_term", "row_slack",
    "col_s0", "col_sT", "dual_shift", "costate_row", "costate_col", "costate_diag", "costate_ptr", "costate_pos",
    "costate_src",
    "Px", "Ax", "q", "l", "u", "P_factor", "A_factor", "q_factor", "E_row", "Px_s", "Ax_s", "q_s", "l_s", "u_s",
    "H_poly", "h_poly", "D", "c", "E_x0", "D_x0", "dual_shift_ratio",
    "z_ws", "y", "y_ws", "fstate", "istate",
    "fine", "geometry", "igeometry", "facet_ids", "y_facet_ids", "yN", "JN", "sel_work", "sel_iwork", "sel_x",
    "sel_y", "sel_ids", "top_id", "top_H", "top_h", "check_work", "chk_z", "chk_y",
    "rec_count", "rec_prepare_ns", "rec_feedback_ns", "rec_status", "rec_osqp_status", "rec_iterations",
    "rec_osqp_solve_ns",
    "rec_slack", "rec_plan_xN", "rec_projection", "rec_slack_l1", "rec_presolve_iterations",
    "pred", "rec_predicted", "reh_xs", "reh_us", "reh_y", "reh_z", "reh_ids", "clock", "out_at",
    "vector_abi", "pieces",
)

structref.define_boxing(WorkspaceType, Workspace)


def make_workspace(values: dict) -> Workspace:
    """The workspace over ``values`` (a dict with every name of :data:`WORKSPACE_FIELDS`; arrays are
    borrowed, see :func:`new_struct`: the caller keeps ``values`` alive as long as the workspace;
    scalars by value).  The constructor is compiled once and cached for each combination of field
    types."""
    return new_struct(WorkspaceType, WORKSPACE_FIELDS, values)


def new_struct(struct_class, fields, values: dict):
    """A new instance of the structref type class ``struct_class`` with the named ``fields``
    holding ``values[name]`` (typed by Numba's typeof).  Arrays are stored as borrowed views (a
    null MemInfo: reading such a field in compiled code costs no atomic reference counting, a few
    hundred reads per control step through the workspace); the caller keeps every array of
    ``values`` alive as long as the instance."""
    ordered = tuple(values[name] for name in fields)
    return _new_struct(struct_class([(name, nb.typeof(v)) for name, v in zip(fields, ordered)]), ordered)


@nb.extending.intrinsic
def _store_fields(typingctx, inst_type, values_type):
    """Store the tuple ``values`` into the fields of a new (zeroed) structref, in field order
    (what one ``inst.name = value`` per field would do, for any number of fields), the arrays as
    views without a reference (null MemInfo)."""
    def codegen(context, builder, sig, args):
        inst, values = args
        data = structref._Utils(context, builder, inst_type).get_data_struct(inst)
        for i, (name, field_type) in enumerate(inst_type.field_dict.items()):
            value = context.cast(builder, builder.extract_value(values, i), values_type[i], field_type)
            if isinstance(field_type, types.Array):
                view = make_array(field_type)(context, builder, value=value)
                view.meminfo = cgutils.get_null_value(view.meminfo.type)
                value = view._getvalue()
            else:
                context.nrt.incref(builder, field_type, value)
            setattr(data, name, value)
        return context.get_dummy_value()

    return types.none(inst_type, values_type), codegen


@nb.njit(cache=True)
def _new_struct(struct_type, values):
    inst = structref.new(struct_type)
    _store_fields(inst, values)
    return inst


# -- pieces (inlined into the two phases) ----------------------------------------------------
@nb.njit(cache=True, inline="always")
def _finite_sum(a) -> bool:
    s = 0.0
    for v in a.ravel():
        s += v
    return math.isfinite(s)


@nb.njit(cache=True, inline="always")
def _copy(dst, src):
    """dst[:] = src element by element (a slice assignment may allocate an overlap copy)."""
    for i in range(dst.shape[0]):
        dst[i] = src[i]


@nb.njit(cache=True, inline="always")
def _copy_rows(dst, src):
    """dst[:, :] = src element by element (2-D, no temporary)."""
    for i in range(dst.shape[0]):
        for j in range(dst.shape[1]):
            dst[i, j] = src[i, j]


@nb.njit(cache=True)
def shift_warm_start(y, src, ratio, y_ws, z_ws, col_s0):
    """Warm start after a shift (scaled space, qp.QPScaling): duals y_ws[r] = y[src[r]] * ratio[r];
    path slacks z_ws[col_s0 + k] = z_ws[col_s0 + k + 1] (the last interval's and the terminal
    slack keep their values).  The trajectory part of z_ws, a deviation from the shifted plan, is 0
    (the initial-state entries are written by the feedback, a rehearsed step writes the rest)."""
    for r in range(y_ws.shape[0]):
        y_ws[r] = y[src[r]] * ratio[r]
    for c in range(col_s0):
        z_ws[c] = 0.0
    for c in range(col_s0, z_ws.shape[0] - 2):
        z_ws[c] = z_ws[c + 1]


@nb.njit(cache=True)
def rehearsed_step(istate) -> int:
    """The start-up rehearsal's entry for the preparation after a shift (istate[I_STEPS] feedbacks
    since the start-up), or -1 when there is none (docs/design.md §12)."""
    k = istate[I_STEPS]
    return k - 1 if 1 <= k <= istate[I_REHEARSED] else -1


@nb.njit(cache=True)
def rehearsed_warm_start(reh_xs, reh_us, reh_y, reh_z, xs, us, D, col_s0, y_ws, z_ws):
    """The warm start of a rehearsed step (scaled space, qp.QPScaling): the rehearsal's solution of
    that step, its plan reh_xs (N+1, nx), reh_us (N, nu) as the deviation from the linearisation
    point (xs, us) in z_ws[:col_s0] (the initial-state entries are rewritten by the feedback), its
    slacks reh_z[col_s0:] (reh_z (n,)) and scaled duals reh_y (m,) copied."""
    N, nx, nu = us.shape[0], xs.shape[1], us.shape[1]
    nw = nx + nu
    for k in range(N):
        for i in range(nx):
            z_ws[k * nw + i] = (reh_xs[k, i] - xs[k, i]) / D[k * nw + i]
        for j in range(nu):
            z_ws[k * nw + nx + j] = (reh_us[k, j] - us[k, j]) / D[k * nw + nx + j]
    for i in range(nx):
        z_ws[N * nw + i] = (reh_xs[N, i] - xs[N, i]) / D[N * nw + i]
    for c in range(col_s0, z_ws.shape[0]):
        z_ws[c] = reh_z[c]
    for r in range(y_ws.shape[0]):
        y_ws[r] = reh_y[r]


@nb.njit(cache=True, inline="always")
def _all_finite(a) -> bool:
    for v in a.ravel():
        if not math.isfinite(v):
            return False
    return True


@nb.njit(cache=True, inline="always")
def _at(ws, weights) -> bool:
    return ws.fstate[F_W_PATH] == weights[0] and ws.fstate[F_W_TERM] == weights[1]


@nb.njit(cache=True)
def set_weights(ws, w_path, w_term):
    """L1 weights (path, terminal) for the next QP writes; the slack warm start (shat = l1 s) follows."""
    fs = ws.fstate
    r = w_path / fs[F_W_PATH]
    for c in range(ws.col_s0, ws.col_sT):
        ws.z_ws[c] *= r
    ws.z_ws[ws.col_sT] *= w_term / fs[F_W_TERM]
    fs[F_W_PATH], fs[F_W_TERM] = w_path, w_term


@nb.njit(cache=True)
def enter_recovery(ws):
    """The prepared QP at the recovery weights: slack entries rewritten, OSQP refactorises."""
    set_weights(ws, ws.recovery_weights[0], ws.recovery_weights[1])
    write_slack_weights(ws.fstate[F_W_PATH], ws.fstate[F_W_TERM], ws.slack_l2, ws.terminal_slack_l2, ws.pos_path_s,
                        ws.pos_term_s, ws.pos_Pslack, ws.Ax, ws.Px, ws.A_factor, ws.P_factor, ws.Ax_s, ws.Px_s)
    _update_matrices(ws)


@nb.njit(cache=True)
def embed(ws, x) -> float:
    """Initial-state rows and primal warm start at x; returns the first-order path violation
    one integration step after x to first order, h1 + Jh1[:, :nx] (x - xbar_0) with h1, Jh1 the path
    functions and their Jacobian at grid point 1 of the linearisation (a violation the input cannot
    prevent: docs/design.md §11)."""
    nx = x.shape[0]
    for i in range(nx):
        d = x[i] - ws.xs[0, i]
        ws.l_s[i] = d * ws.E_x0[i]
        ws.u_s[i] = ws.l_s[i]
        ws.z_ws[i] = d / ws.D_x0[i]
    violation = 0.0
    for i in range(ws.h1.shape[0]):
        v = ws.h1[i]
        for j in range(nx):
            v += ws.Jh1[i, j] * (x[j] - ws.xs[0, j])
        violation = max(violation, v - ws.h_max[i], ws.h_min[i] - v)
    return violation


@nb.njit(cache=True)
def linearise(ws, rehearsed):
    """Linearise at (xs, us) and write the QP values; rehearsed: the start-up rehearsal's entry of
    this step (its facets carried), or -1.  In the start-up SQP (istate[I_STARTUP]) the curvature
    (1 + mu) HE of the fine polytope's rows is faded, mu by startup_flat_decay per linearisation
    that still carries the last QP's active facets, so that the SQP converges onto a vertex of
    P_fine (RTIOptions.startup_flat_decay)."""
    k = ws.kern
    N = ws.us.shape[0]
    t = _tic(ws)
    k.linearize_all_work(ws.xs, ws.us, ws.p, ws.h, ws.M, ws.kind, ws.W, ws.w_diag, ws.xsub, ws.Ssub, ws.qcost,
                         ws.g, ws.H, ws.hsub, ws.Jhsub, ws.defects, ws.work)
    t = _toc(ws, P_LINEARISE, t)
    fs = ws.fstate
    fs[F_LEVEL] = k.terminal_cost_work(ws.kind, ws.xs[N], ws.P, ws.p, ws.dE, ws.HE, ws.work)
    mu = fs[F_MU]
    if ws.fine:  # directly after the terminal cost: its output and Jacobian are in ws.work
        _select_carried_facets(ws, rehearsed)
        # the start-up fades the curvature of grid facets carried again and again (the grid-free set's
        # row is the ball's tangent at the node's own direction: its curvature stays)
        if ws.istate[I_STARTUP] and ws.igeometry[1] != 0:
            mu *= math.pow(ws.startup_flat_decay, float(ws.istate[I_SAME_FACETS]))
    fs[F_TERM_NORM] = write_qp_values(
        fs[F_LEVEL], mu, fs[F_W_PATH], fs[F_W_TERM], ws.Ssub, ws.g, ws.H, ws.hsub, ws.Jhsub, ws.defects,
        ws.us, ws.xs[N], ws.dE, ws.HE, ws.alpha, ws.grid, ws.critical, ws.u_min, ws.u_max, ws.h_min, ws.h_max,
        ws.H_poly, ws.h_poly, ws.linearised_ellipsoid, ws.slack_l2, ws.terminal_slack_l2, ws.pos_dynA, ws.pos_dynB,
        ws.pos_path, ws.pos_path_s, ws.pos_Pblk, ws.pos_Pterm, ws.pos_Pslack, ws.pos_term, ws.pos_term_s,
        ws.row_dyn, ws.row_in, ws.row_path, ws.row_term, ws.col_s0, ws.Px, ws.Ax, ws.q, ws.l, ws.u, ws.P_factor,
        ws.A_factor, ws.q_factor, ws.E_row, ws.Px_s, ws.Ax_s, ws.q_s, ws.l_s, ws.u_s)
    _toc(ws, P_QP_DATA, t)


@nb.njit(cache=True)
def _select_carried_facets(ws, rehearsed):
    """The fine polytope's rows at the linearisation point: for a rehearsed step (entry rehearsed >=
    0) the rehearsal's facets when its step carried facets (carries_rehearsal), else away from the
    boundary the radial row of the linearisation point's direction alone (radial_row), else the K
    nearest (select_facets); in the real-time steps (not the start-up SQP, istate[I_STARTUP], which
    carries every row at every level) the rows after the first relaxed away from the boundary
    (relax_far_facets); counts the linearisations carrying the last QP's active facets
    (istate[I_SAME_FACETS]).  Called directly after terminal_cost_work, whose terminal
    output and Jacobian it takes from ws.work (into yN, JN)."""
    xN = ws.xs[ws.us.shape[0]]
    fs = ws.fstate
    nx = xN.shape[0]
    for i in range(nx):  # the terminal output and its Jacobian, left in ws.work by terminal_cost_work
        ws.yN[i] = ws.work[i]
        for j in range(nx):
            ws.JN[i, j] = ws.work[nx + i * nx + j]
    startup = ws.istate[I_STARTUP] != 0  # the start-up SQP carries every row at every level
    relax = not startup and relaxed(fs[F_LEVEL], ws.alpha)
    if rehearsed >= 0 and carries_rehearsal(ws.reh_ids[rehearsed]):
        rows = 1 if relax else ws.h_poly.shape[0]  # the relaxed rows are not rebuilt
        _copy(ws.facet_ids, ws.reh_ids[rehearsed])
        lost = carry_facets(ws.facet_ids, ws.yN, ws.JN, xN, ws.geometry, ws.igeometry, ws.reh_ids[rehearsed],
                            ws.H_poly[:rows], ws.h_poly[:rows], ws.y_ws, ws.row_term, ws.sel_work, ws.sel_iwork)
    elif relax:
        lost = radial_row(fs[F_LEVEL], ws.dE, xN, ws.alpha, ws.geometry[0], ws.y_facet_ids, ws.facet_ids,
                          ws.H_poly[:1], ws.h_poly[:1], ws.y_ws, ws.row_term)
    else:
        lost = select_facets(ws.yN, ws.JN, xN, ws.geometry, ws.igeometry, ws.y_facet_ids, ws.facet_ids,
                             ws.H_poly, ws.h_poly, ws.y_ws, ws.row_term, ws.sel_work, ws.sel_iwork)
    if lost == 0:
        ws.istate[I_SAME_FACETS] += 1
    else:
        ws.istate[I_SAME_FACETS] = 0
    if not startup:
        relax_far_facets(fs[F_LEVEL], ws.alpha, ws.H_poly, ws.h_poly, ws.y_ws, ws.row_term)


#: _left_cap's outcomes: the level's model puts the node inside the ellipsoid (nothing copied, the
#: solution is the one given), the node checked and inside P_fine (the solution in chk_z, chk_y),
#: the node left the carried cap.
MODEL_INSIDE, CHECKED_INSIDE, LEFT_CAP = 0, 1, 2


@nb.njit(cache=True)
def _left_cap(ws, z, y) -> int:
    """The terminal node of the solution (z (n,), y (m,), scaled) against P_fine: MODEL_INSIDE when
    the level's model puts it inside the ellipsoid (inside_by_model; z, y are the solution), else
    the solution copied into (chk_z, chk_y) and checked over the enforced carried facets
    (check_solution): LEFT_CAP when it left the carried cap, else CHECKED_INSIDE with the node within
    ADMM's tolerance outside P_fine projected in chk_z."""
    N = ws.us.shape[0]
    c0 = N * (ws.xs.shape[1] + ws.us.shape[1])
    if inside_by_model(ws.fstate[F_LEVEL], ws.dE, ws.HE, ws.alpha, z, ws.D, c0):
        return MODEL_INSIDE
    _copy(ws.chk_z, z)
    _copy(ws.chk_y, y)
    if check_solution(ws.chk_z, ws.D, c0, ws.xs[N], ws.yN, ws.JN,
                      ws.geometry, ws.igeometry, ws.facet_ids[:enforced_facets(ws.h_poly)], ws.sel_x, ws.sel_y,
                      ws.top_H, ws.top_h, ws.top_id, ws.check_work, ws.sel_iwork):
        return LEFT_CAP
    return CHECKED_INSIDE


@nb.njit(cache=True, inline="always")
def _checked_solution(ws, outcome, z, y):
    """The solution to apply after _left_cap's ``outcome`` on (z, y): (z, y) itself after
    MODEL_INSIDE (nothing was copied), else its checked copy (chk_z, chk_y)."""
    if outcome == MODEL_INSIDE:
        return z, y
    return ws.chk_z, ws.chk_y


@nb.njit(cache=True)
def _check_terminal(ws):
    """The solved QP's terminal node against P_fine, reselecting and re-solving while it left the
    carried cap (at most MAX_RESELECTIONS times: the K facets nearest to the node carried instead, the
    duals carried over by facet, solved again from the solution).  OSQP's status of the last solve is left in
    ws.osqp_status; returns (iterations, solve time [s]) summed and the last _left_cap outcome: the
    solution to use is (sol_x, sol_y) after MODEL_INSIDE, else (chk_z, chk_y)."""
    xN = ws.xs[ws.us.shape[0]]
    iterations, solve_time = ws.osqp_iter[0], ws.osqp_time[0]
    for attempt in range(MAX_RESELECTIONS + 1):
        outcome = _left_cap(ws, ws.sol_x, ws.sol_y)
        if outcome != LEFT_CAP or attempt == MAX_RESELECTIONS:
            break
        _copy(ws.sel_ids, ws.facet_ids)
        select_facets(ws.sel_y, ws.JN, ws.sel_x, ws.geometry, ws.igeometry, ws.sel_ids, ws.facet_ids, ws.H_poly,
                      ws.h_poly, ws.chk_y, ws.row_term, ws.sel_work, ws.sel_iwork)
        write_terminal_rows(ws.H_poly, ws.h_poly, xN, ws.pos_term, ws.row_term, ws.Ax, ws.u, ws.A_factor, ws.E_row,
                            ws.Ax_s, ws.u_s)
        _update_matrices(ws)
        _warm_start(ws, ws.chk_z, ws.chk_y)
        _solve(ws)
        iterations += ws.osqp_iter[0]
        solve_time += ws.osqp_time[0]
        ws.istate[I_RESELECTIONS] += 1
        if ws.osqp_status[0] != SOLVED:
            break
    return iterations, solve_time, outcome


# -- OSQP's calls, each piece timed while istate[I_PROFILE] is set (P_*) ------------------------
@nb.njit(cache=True, inline="always")
def _tic(ws) -> int:
    """The C clock [ns] while the phases time their pieces, else 0 (no clock read)."""
    if ws.istate[I_PROFILE]:
        ws.pieces[P_CLOCK_READS] += 1
        return _clock_ns(ws.clock)
    return 0


@nb.njit(cache=True, inline="always")
def _toc(ws, piece, t) -> int:
    """While the phases time their pieces: the time since t (from _tic or _toc) added to ``piece``;
    returns the clock read (the next piece's start), else 0."""
    if ws.istate[I_PROFILE]:
        now = _clock_ns(ws.clock)
        ws.pieces[P_CLOCK_READS] += 1
        ws.pieces[piece] += now - t
        return now
    return 0


@nb.njit(cache=True)
def _update_matrices(ws):
    """OSQP's update of P, A, q, l, u from the scaled QP (its refactorisation)."""
    t = _tic(ws)
    native.update_matrices(ws.solver, ws.Px_s, ws.Ax_s, ws.q_s, ws.l_s, ws.u_s)
    _toc(ws, P_UPDATE_MATRICES, t)


@nb.njit(cache=True)
def _update_bounds(ws):
    """OSQP's update of l, u from the scaled QP."""
    t = _tic(ws)
    native.update_bounds(ws.solver, ws.l_s, ws.u_s)
    _toc(ws, P_UPDATE_BOUNDS, t)


@nb.njit(cache=True)
def _warm_start(ws, z, y):
    """OSQP's warm start from (z (n,), y (m,)) (timed with the bound updates)."""
    t = _tic(ws)
    native.warm_start(ws.solver, z, y)
    _toc(ws, P_UPDATE_BOUNDS, t)


@nb.njit(cache=True)
def _solve(ws):
    """ADMM from OSQP's warm start; timed as OSQP's own solve time and the rest of the call."""
    t = _tic(ws)
    native.solve(ws.solver)
    if ws.istate[I_PROFILE]:
        wall = _clock_ns(ws.clock) - t
        ws.pieces[P_CLOCK_READS] += 1
        own = int(ws.osqp_time[0] * 1e9)
        ws.pieces[P_SOLVE_OWN] += own
        ws.pieces[P_SOLVE_CALL] += wall - own


@nb.njit(cache=True)
def _solve_warm(ws):
    _warm_start(ws, ws.z_ws, ws.y_ws)
    _solve(ws)


@nb.njit(cache=True)
def start_plan(ws, x):
    """The terminal law rolled out from x and clipped to U, duals of unused slacks, zero primal
    warm start, no plan: the start-up's initial guess at x (nx,)."""
    ws.kern.rollout_terminal_law_work(ws.kind, x, ws.K, ws.p, ws.h, ws.M, ws.u_min, ws.u_max, ws.xs, ws.us,
                                      ws.work)
    ws.y[:] = 0.0
    for r in range(ws.row_slack, ws.y.shape[0]):
        ws.y[r] = -ws.c / ws.E_row[r]
    ws.z_ws[:] = 0.0
    ws.istate[I_HAS_PLAN] = 0


@nb.njit(cache=True)
def _apply_solution(ws, zhat, yhat):
    """A solved QP's full step from its scaled solution (zhat (n,), yhat (m,)): xs, us += D zhat, the
    duals and their facets kept, the terminal multiplier, the slacks into the primal warm start, the
    first input clipped to U into u_apply; False (nothing done) when the solution is not finite."""
    fs = ws.fstate
    if not _finite_sum(zhat):
        return False
    _copy(ws.y, yhat)
    _copy(ws.y_facet_ids, ws.facet_ids)
    if ws.linearised_ellipsoid:
        rt = ws.row_term
        fs[F_MU] = max(ws.y[rt] * ws.E_row[rt] / ws.c, 0.0) / fs[F_TERM_NORM]
    elif ws.fine:  # the carried facets' multipliers summed
        fs[F_MU] = facet_multiplier(ws.y, ws.E_row, ws.row_term, ws.facet_ids.shape[0], ws.c) / fs[F_TERM_NORM]
    N, nx, nu = ws.us.shape[0], ws.xs.shape[1], ws.us.shape[1]
    nw = nx + nu
    D = ws.D
    for k in range(N):
        for i in range(nx):
            ws.xs[k, i] += zhat[k * nw + i] * D[k * nw + i]
        for j in range(nu):
            ws.us[k, j] += zhat[k * nw + nx + j] * D[k * nw + nx + j]
    c0 = N * nw
    for i in range(nx):
        ws.xs[N, i] += zhat[c0 + i] * D[c0 + i]
    inv_path, inv_term = 1.0 / fs[F_W_PATH], 1.0 / fs[F_W_TERM]
    slack = 0.0
    last = zhat.shape[0] - 1
    for s in range(c0 + nx, last):
        slack = max(slack, zhat[s] * D[s] * inv_path)
        ws.z_ws[s] = zhat[s]
    ws.z_ws[last] = zhat[last]
    slack = max(slack, zhat[last] * D[last] * inv_term)
    projection = 0.0
    for j in range(nu):
        v = min(max(ws.us[0, j], ws.u_min[j]), ws.u_max[j])
        projection = max(projection, abs(v - ws.us[0, j]))
        ws.u_apply[j] = v
    fs[F_SLACK], fs[F_PROJECTION] = slack, projection
    ws.istate[I_HAS_PLAN] = 1
    return True


@nb.njit(cache=True)
def _fall_back(ws, x, restart):
    """The fallback input (docs/design.md §8): the shifted plan's first input clipped to U, or
    (with restart, no plan or a plan that is not finite) the terminal law at x clipped to U, the plan
    restarted from x when asked or not finite."""
    ws.fstate[F_SLACK] = math.nan
    ws.fstate[F_PROJECTION] = 0.0
    nu = ws.us.shape[1]
    if ws.istate[I_HAS_PLAN] and not restart and _all_finite(ws.us[0]):
        for j in range(nu):
            ws.u_apply[j] = min(max(ws.us[0, j], ws.u_min[j]), ws.u_max[j])
        ws.istate[I_STATUS] = -1
        return
    if restart or not (_all_finite(ws.xs) and _all_finite(ws.us)):
        start_plan(ws, x)
    ws.kern.terminal_law_work(ws.kind, x, ws.K, ws.p, ws.u_law, ws.work)
    if not _all_finite(ws.u_law):
        ws.u_law[:] = 0.0
    for j in range(nu):
        ws.u_apply[j] = min(max(ws.u_law[j], ws.u_min[j]), ws.u_max[j])
    ws.istate[I_STATUS] = -2


# -- the two phases -------------------------------------------------------------------------
@nb.njit(cache=True)
def prepare_qp(ws):
    """The preparation up to OSQP: after an applied step the shift (or a rehearsed step's plan) and
    the warm start moved with it, else the duals held as the warm start; the linearisation and the QP
    values (:func:`linearise`), the appended stage's costates; no presolve yet.  The start-up SQP calls
    it and updates OSQP itself (its solver through Python: rti_qih.rti).  Returns whether it shifted."""
    ist = ws.istate
    shifted = ist[I_SHIFT_PENDING] != 0
    rehearsed = rehearsed_step(ist) if shifted else -1
    if shifted:
        if 0 <= rehearsed < ist[I_CONVERGED]:  # the rehearsal's converged plan is this step's linearisation point
            _copy_rows(ws.xs, ws.reh_xs[rehearsed])
            _copy_rows(ws.us, ws.reh_us[rehearsed])
        else:
            ws.kern.shift_trajectory_work(ws.kind, ws.xs, ws.us, ws.K, ws.p, ws.h, ws.M, ws.u_min, ws.u_max,
                                          ws.work)
        if rehearsed >= 0:
            rehearsed_warm_start(ws.reh_xs[rehearsed], ws.reh_us[rehearsed], ws.reh_y[rehearsed],
                                 ws.reh_z[rehearsed], ws.xs, ws.us, ws.D, ws.col_s0, ws.y_ws, ws.z_ws)
        else:
            shift_warm_start(ws.y, ws.dual_shift, ws.dual_shift_ratio, ws.y_ws, ws.z_ws, ws.col_s0)
        ist[I_SHIFT_PENDING] = 0
    else:
        _copy(ws.y_ws, ws.y)
    linearise(ws, rehearsed)
    if shifted and rehearsed < 0:
        appended_stage_duals(ws.Ax_s, ws.q_s, ws.y_ws, ws.row_term, ws.H_poly.shape[0], ws.costate_row,
                             ws.costate_col, ws.costate_diag, ws.costate_ptr, ws.costate_pos, ws.costate_src)
    ist[I_PRESOLVED] = 0
    ist[I_PRESOLVE_ITERATIONS] = 0
    ws.pred.n_active[0] = 0
    return shifted


@nb.njit(cache=True)
def prepare(ws):
    """Preparation phase (docs/design.md §8): :func:`prepare_qp`, OSQP's matrix update and,
    with presolve and a plan, the solve at the predicted state and, when it is solved, the
    feedback's tangential predictor (rti_qih.predictor.setup on OSQP's solution of the QP as it
    stands, after the fine polytope's reselections)."""
    ist = ws.istate
    shifted = prepare_qp(ws)
    _update_matrices(ws)
    if ws.presolve and ist[I_HAS_PLAN]:
        if shifted:
            ws.kern.rk4_simulate_work(ws.x_last, ws.u_apply, ws.p, ws.h, ws.M, ws.x_pred, ws.work)
        else:
            _copy(ws.x_pred, ws.xs[0])
        if _finite_sum(ws.x_pred):
            if embed(ws, ws.x_pred) > ws.recovery_threshold and not _at(ws, ws.recovery_weights):
                enter_recovery(ws)
            _update_bounds(ws)
            _solve_warm(ws)
            iterations = ws.osqp_iter[0]
            if ws.fine and ws.osqp_status[0] == SOLVED:  # the cap follows the predicted state
                iterations = _check_terminal(ws)[0]
            ist[I_PRESOLVE_ITERATIONS] = iterations
            ist[I_PRESOLVED] = 1 if ws.osqp_status[0] == SOLVED else 0
            if ist[I_PRESOLVED]:  # the tangential predictor of the feedback (rti_qih.predictor)
                predictor.setup(ws.pred, ws.sol_x, ws.sol_y, ws.Px_s, ws.Ax_s, ws.l_s, ws.u_s)


# -- the start-up SQP's pieces (its loop, homotopy, polish, rho retries and line search: rti_qih.rti) ----
@nb.njit(cache=True)
def startup_embed(ws, x):
    """The start-up QP at the state x (nx,): the initial-state rows and the primal warm start
    (:func:`embed`), the state's path violation and the QP's path weight kept, no predictor."""
    fs = ws.fstate
    fs[F_VIOLATION] = embed(ws, x)
    fs[F_SOLVED_L1] = fs[F_W_PATH]
    ws.pred.used[0] = 0


@nb.njit(cache=True)
def use_solution(ws, x, status, zhat, yhat):
    """A start-up QP's outcome at the state x (nx,): with OSQP's ``status`` SOLVED the full step from
    its scaled solution (zhat (n,), yhat (m,): OSQP's, or its polished form), else (or when that is not
    finite) the fallback input, without a restart (docs/design.md §8).  True when applied."""
    if status == SOLVED and _apply_solution(ws, zhat, yhat):
        ws.istate[I_STATUS] = status
        return True
    _fall_back(ws, x, False)
    return False


@nb.njit(cache=True)
def feedback(ws):
    """Feedback phase at the measured state ``ws.x_in`` (nx,) (docs/design.md §8): after a
    presolve (and no switch to the recovery weights now) the predictor's point when it passes
    OSQP's termination test (rti_qih.predictor.predict) and, with the fine polytope, its terminal
    node stays in the carried cap (check_solution, the first check of _check_terminal; its projection
    applies), else solve; apply or fall back, adapt the L1 weights, record the step.  Returns the
    record slot, or -1 (nothing done) when the state is not finite."""
    x = ws.x_in
    if not _finite_sum(x):
        return -1
    fs, ist, pr = ws.fstate, ws.istate, ws.pred
    violation = embed(ws, x)
    fs[F_VIOLATION] = violation
    recovering = violation > ws.recovery_threshold and not _at(ws, ws.recovery_weights)
    if recovering:
        enter_recovery(ws)
    fs[F_SOLVED_L1] = fs[F_W_PATH]
    pr.used[0] = 0
    outcome = MODEL_INSIDE
    if ist[I_PRESOLVED] and not recovering and predictor.predict(pr, ws.q_s, ws.l_s, ws.u_s):
        pr.used[0] = 1
        if ws.fine:  # the predicted node against P_fine, as a solver's
            outcome = _left_cap(ws, pr.z, pr.y)
            if outcome == LEFT_CAP:
                pr.used[0] = 0  # it left the carried cap: the ADMM continuation reselects
    if pr.used[0]:
        status, iterations, solve_time = SOLVED, 0, 0.0
        z, y = _checked_solution(ws, outcome, pr.z, pr.y)
        solved = _apply_solution(ws, z, y)
    else:
        _update_bounds(ws)
        if ist[I_PRESOLVED]:
            interval = ws.check_termination[0]
            if interval > 1:
                ws.check_termination[0] = 1
                _solve(ws)
                ws.check_termination[0] = interval
            else:
                _solve(ws)
        else:
            _solve_warm(ws)
        status, iterations, solve_time = ws.osqp_status[0], ws.osqp_iter[0], ws.osqp_time[0]
        outcome = MODEL_INSIDE
        if ws.fine and status == SOLVED:
            iterations, solve_time, outcome = _check_terminal(ws)
            status = ws.osqp_status[0]
        z, y = _checked_solution(ws, outcome, ws.sol_x, ws.sol_y)
        solved = status == SOLVED and _apply_solution(ws, z, y)
    if solved:
        ist[I_STATUS] = status
        if not _at(ws, ws.exact_weights) and violation <= ws.recovery_threshold:
            set_weights(ws, min(10.0 * fs[F_W_PATH], ws.exact_weights[0]), min(10.0 * fs[F_W_TERM],
                                                                               ws.exact_weights[1]))
    else:
        _fall_back(ws, x, violation > ws.recovery_threshold)
        if status != TIME_LIMIT_REACHED:
            set_weights(ws, ws.recovery_weights[0], ws.recovery_weights[1])
    if ws.presolve:
        _copy(ws.x_last, x)
    ist[I_SHIFT_PENDING] = 1
    ist[I_STEPS] += 1
    # the record (feedback_ns is written by the caller, which times this call)
    cap = ws.rec_status.shape[0]
    i = ws.rec_count[0] % cap
    ws.rec_prepare_ns[i] = ist[I_PREPARE_NS]
    ws.rec_status[i] = ist[I_STATUS]
    ws.rec_osqp_status[i] = status
    ws.rec_iterations[i] = iterations
    ws.rec_osqp_solve_ns[i] = int(solve_time * 1e9)
    ws.rec_slack[i] = fs[F_SLACK]
    ws.rec_projection[i] = fs[F_PROJECTION]
    _copy(ws.rec_plan_xN[i], ws.xs[ws.xs.shape[0] - 1])
    ws.rec_slack_l1[i] = fs[F_SOLVED_L1]
    ws.rec_presolve_iterations[i] = ist[I_PRESOLVE_ITERATIONS]
    ws.rec_predicted[i] = pr.used[0]
    ws.rec_count[0] += 1
    return i


# -- the phases' entry points from Python ------------------------------------------------------
# Unboxing a structref argument looks its ``_meminfo`` attribute up by name on every call, a type
# argument (TypeRef) costs more, and an array argument is unboxed into an NRT allocation; assigning
# the state into the workspace from Python (x_in[:] = x) is slow when the interpreter's caches are
# cold, as between two control steps (docs/design.md §9; figures in docs/benchmarks.md, Entry points).
# The entry points therefore take a WorkspaceAt (the
# workspace's MemInfo address as a Python int, its type in the signature) and the state as a
# BorrowedVector (a view of the caller's float64 array without a reference), write the input into
# an output vector the caller allocated before the state arrived (no copy of u_apply from Python),
# and time themselves against the caller's clock reading t0 (ENTRY_CLOCK).  The
# caller keeps the workspace alive (RTIController holds it) and checks x's type, dtype and shape
# before the call.
class WorkspaceAt(types.Type):
    """The workspace of type ``ws_type`` given by the address of its MemInfo (workspace_address),
    unboxed from a Python int as an integer."""

    def __init__(self, ws_type):
        self.ws_type = ws_type
        super().__init__(name=f"WorkspaceAt({ws_type})")


@nb.extending.register_model(WorkspaceAt)
class _IntpModel(models.PrimitiveModel):
    """The data model of the types held as an intp (an address)."""

    def __init__(self, dmm, fe_type):
        super().__init__(dmm, fe_type, dmm.lookup(types.intp).get_value_type())


@nb.extending.unbox(WorkspaceAt)
def _unbox_workspace_at(typ, obj, c):
    return c.unbox(types.intp, obj)


class BorrowedVector(types.Array):
    """A float64 vector argument viewed without a reference (null MemInfo, no NRT allocation): the
    caller checks that it is a 1-D float64 ndarray and keeps it alive during the call."""

    def __init__(self):
        super().__init__(types.float64, 1, "A", name="BorrowedVector")


nb.extending.register_model(BorrowedVector)(models.ArrayModel)


@nb.extending.unbox(BorrowedVector)
def _unbox_borrowed_vector(typ, obj, c):
    """Numba's helper numba_adapt_ndarray (its array adaptor without NRT) fills the array structure
    from the ndarray: data, size, itemsize, shape, strides and a null MemInfo."""
    ary = c.context.make_array(typ)(c.context, c.builder)
    adapt = cgutils.get_or_insert_function(
        c.builder.module, ir.FunctionType(ir.IntType(32), [c.pyapi.pyobj, c.pyapi.voidptr]), "numba_adapt_ndarray")
    error = c.builder.call(adapt, (obj, c.builder.bitcast(ary._getpointer(), c.pyapi.voidptr)))
    failed = c.builder.or_(cgutils.is_not_null(c.builder, error),
                           c.builder.icmp_unsigned("!=", ary.itemsize, ary.itemsize.type(8)))
    with c.builder.if_then(failed, likely=False):
        c.pyapi.err_set_string("PyExc_TypeError", "expected a float64 ndarray")
    return NativeValue(c.builder.load(ary._getpointer()), is_error=failed)


class ObjectAddress(types.Type):
    """A Python object argument taken as its address (its PyObject*), without a reference or a
    check: the caller keeps the object alive during the call.  The entry points read the state
    vector from it through NumPy's array structure (VECTOR_LAYOUT), so that the caller's Python
    code makes no NumPy call before the state reaches the compiled code (``x.dtype`` and
    ``x.ndim`` are slow between two control steps, NumPy's code being cold then; docs/benchmarks.md)."""

    def __init__(self):
        super().__init__(name="ObjectAddress")


nb.extending.register_model(ObjectAddress)(_IntpModel)


@nb.extending.unbox(ObjectAddress)
def _unbox_object_address(typ, obj, c):
    return NativeValue(c.builder.ptrtoint(obj, c.context.get_value_type(types.intp)))


@nb.extending.intrinsic
def _object_address(typingctx, obj_type):
    """The address an ObjectAddress holds, as an intp."""
    return types.intp(obj_type), lambda context, builder, sig, args: args[0]


#: Byte offsets in CPython's object header and NumPy's array structure (PyArrayObject_fields in
#: numpy/ndarraytypes.h, after PyObject_HEAD) on a 64-bit CPython: the type, the data pointer, the
#: number of dimensions (an int), the dimensions' and the strides' pointers, the dtype.  The
#: ObjectAddress entry points are used only where :func:`vector_abi` confirms them.
OB_TYPE, ARRAY_DATA, ARRAY_ND, ARRAY_DIMENSIONS, ARRAY_STRIDES, ARRAY_DESCR = 8, 16, 24, 32, 40, 56
VECTOR_LAYOUT = (OB_TYPE, ARRAY_DATA, ARRAY_ND, ARRAY_DIMENSIONS, ARRAY_STRIDES, ARRAY_DESCR)
_CPYTHON_64 = platform.python_implementation() == "CPython" and sys.maxsize == 2 ** 63 - 1
#: _take_state's results besides 0 (the entry points return them).
WRONG_SIZE, NOT_A_VECTOR = -2, -4


def _loader(value_type):
    @nb.extending.intrinsic
    def load(typingctx, address_type):
        def codegen(context, builder, sig, args):
            ptr = builder.inttoptr(args[0], context.get_value_type(value_type).as_pointer())
            return builder.load(ptr)

        return value_type(types.intp), codegen

    return load


#: The value of the given type at an address (intp).
_load_intp, _load_int32, _load_float64 = _loader(types.intp), _loader(types.int32), _loader(types.float64)


@nb.njit(cache=True)
def _read_layout(address, layout, deref, out):
    """The words at the offsets ``layout`` (6,) (VECTOR_LAYOUT's order) of the object at ``address``
    into out (6,) int64: type, data, nd (an int), then with ``deref`` the first dimension and the first
    stride through their pointers (else the pointers themselves), and the dtype."""
    out[0] = _load_intp(address + layout[0])
    out[1] = _load_intp(address + layout[1])
    out[2] = _load_int32(address + layout[2])
    out[3] = _load_intp(address + layout[3])
    out[4] = _load_intp(address + layout[4])
    if deref:
        out[3] = _load_intp(out[3])
        out[4] = _load_intp(out[4])
    out[5] = _load_intp(address + layout[5])


def layout_matches(layout=VECTOR_LAYOUT) -> bool:
    """True when NumPy's arrays are laid out as the offsets ``layout`` say on this interpreter: read
    from probe arrays of several shapes, strides, dtypes and an ndarray subclass, the words agree
    with what NumPy reports (type, data address, ndim, dtype; then, these confirmed, the first
    dimension and stride through their pointers, which a wrong layout could not safely follow).
    A 64-bit CPython only (id() is the object's address there)."""
    if not _CPYTHON_64:
        return False
    base = np.arange(24.0).reshape(4, 6)
    probes = (np.array([1.5, -2.0, 3.25]), base[:, 1], base[::-1, 2], base, np.arange(5, dtype=np.int64),
              np.arange(3, dtype=np.float32), np.arange(4.0).view(np.recarray))
    offsets, got = np.array(layout, dtype=np.int64), np.zeros(6, dtype=np.int64)
    for deref in (False, True):
        for a in probes:
            _read_layout(id(a), offsets, deref, got)
            if (got[0], got[1], got[2], got[5]) != (id(type(a)), a.ctypes.data, a.ndim, id(a.dtype)):
                return False
            if deref and (got[3], got[4]) != (a.shape[0], a.strides[0]):
                return False
    return True


@functools.cache
def vector_abi() -> tuple[int, int] | None:
    """The workspace's ``vector_abi``: the addresses of np.ndarray and of the float64 dtype where
    VECTOR_LAYOUT is confirmed (:func:`layout_matches`), else None: the entry points then take the
    state as a BorrowedVector, its type checked in Python (a one-line warning where a 64-bit
    CPython's layout differs)."""
    if layout_matches():
        return id(np.ndarray), id(np.dtype(np.float64))
    if _CPYTHON_64:
        warnings.warn("rti_qih: NumPy's array layout is not the one expected; the state is checked in Python "
                      "(slower per feedback; docs/benchmarks.md)", RuntimeWarning, stacklevel=2)
    return None


@nb.extending.intrinsic
def _address_of(typingctx, ws_type):
    def codegen(context, builder, sig, args):
        st = cgutils.create_struct_proxy(ws_type)(context, builder, value=args[0])
        return builder.ptrtoint(st.meminfo, context.get_value_type(types.intp))

    return types.intp(ws_type), codegen


@nb.extending.intrinsic
def _workspace_at(typingctx, ref_type):
    ws_type = ref_type.ws_type

    def codegen(context, builder, sig, args):
        st = cgutils.create_struct_proxy(ws_type)(context, builder)
        st.meminfo = builder.inttoptr(args[0], st.meminfo.type)
        value = st._getvalue()
        context.nrt.incref(builder, ws_type, value)  # a new reference, released by the caller
        return value

    return ws_type(ref_type), codegen


@nb.extending.intrinsic
def _store_at(typingctx, address_type, index_type, value_type):
    """value (float64) stored at the float64 array whose data starts at ``address`` (intp), entry
    ``index``."""
    def codegen(context, builder, sig, args):
        f64p = context.get_value_type(types.float64).as_pointer()
        base = builder.inttoptr(args[0], f64p)
        builder.store(args[2], builder.gep(base, [args[1]]))
        return context.get_dummy_value()

    return types.void(types.intp, types.intp, types.float64), codegen


@nb.njit(cache=True)
def workspace_address(ws) -> int:
    """The address of the workspace's MemInfo (valid while the workspace is alive)."""
    return _address_of(ws)


# The C library's clock_gettime on the clock ``ws.clock[0]`` (time.CLOCK_MONOTONIC), its struct
# timespec written to ws.clock[1:3] (two 64-bit fields: LP64 POSIX).  Where it is perf_counter_ns's
# clock (ENTRY_CLOCK), the entry points time the call from the caller's reading t0; elsewhere the
# caller times them (t0 None).
_clock_gettime = types.ExternalFunction("clock_gettime", types.intc(types.intc, types.voidptr))
#: The C library's clock is usable and is time.perf_counter_ns's (CPython on Linux).
ENTRY_CLOCK = (hasattr(time, "CLOCK_MONOTONIC") and ctypes.sizeof(ctypes.c_long) == 8
               and time.get_clock_info("perf_counter").implementation == "clock_gettime(CLOCK_MONOTONIC)")


@nb.njit(cache=True, inline="always")
def _clock_ns(clock) -> int:
    _clock_gettime(np.intc(clock[0]), clock[1:].ctypes.data)
    return clock[1] * 1_000_000_000 + clock[2]


@nb.njit(cache=True)
def prepare_at(ref, u, t0):
    """:func:`prepare` on the workspace ``ref`` (WorkspaceAt); with t0 an integer (perf_counter_ns,
    ENTRY_CLOCK) its time since t0 into istate[I_PREPARE_NS], with None (typed so, the branch is
    compiled out) the caller times it.  u (BorrowedVector, (nu,)): the next feedback's output, whose
    data address is kept in out_at[0] for :func:`feedback_out_at` (the caller keeps u alive until
    that feedback, or another entry, has used it); a u of another size is not kept."""
    ws = _workspace_at(ref)
    prepare(ws)
    ws.out_at[0] = u.ctypes.data if u.shape[0] == ws.u_apply.shape[0] else 0
    if t0 is not None:
        ws.istate[I_PREPARE_NS] = _clock_ns(ws.clock) - t0


def _is_vector(ws, x):
    """True when x is a 1-D float64 vector: always for an array argument, and for an ObjectAddress
    when the object is exactly an ndarray (not a subclass) of one dimension and of the float64
    dtype (what ``type(x) is np.ndarray and x.dtype is np.dtype(np.float64) and x.ndim == 1`` tests),
    read through NumPy's array structure (VECTOR_LAYOUT).  Compiled only (the overload below)."""


@nb.extending.overload(_is_vector, jit_options={"cache": True})
def _is_vector_impl(ws, x):
    if isinstance(x, ObjectAddress):
        def is_vector(ws, x):
            a = _object_address(x)
            return (_load_intp(a + OB_TYPE) == ws.vector_abi[0] and _load_int32(a + ARRAY_ND) == 1
                    and _load_intp(a + ARRAY_DESCR) == ws.vector_abi[1])
        return is_vector
    return lambda ws, x: True


def _take_state(ws, x, u):
    """x into ws.x_in; returns 0, NOT_A_VECTOR (not _is_vector) or WRONG_SIZE (x's size not nx, or
    u's, the output's, not nu).  Compiled only (the overload below)."""


@nb.extending.overload(_take_state, jit_options={"cache": True})
def _take_state_impl(ws, x, u):
    if isinstance(x, ObjectAddress):
        def take(ws, x, u):
            if not _is_vector(ws, x):
                return NOT_A_VECTOR
            a = _object_address(x)
            n = _load_intp(_load_intp(a + ARRAY_DIMENSIONS))
            if n != ws.x_in.shape[0] or u.shape[0] != ws.u_apply.shape[0]:
                return WRONG_SIZE
            data, stride = _load_intp(a + ARRAY_DATA), _load_intp(_load_intp(a + ARRAY_STRIDES))
            for i in range(n):
                ws.x_in[i] = _load_float64(data + i * stride)
            return 0
        return take

    def take_array(ws, x, u):
        if x.shape[0] != ws.x_in.shape[0] or u.shape[0] != ws.u_apply.shape[0]:
            return WRONG_SIZE
        _copy(ws.x_in, x)
        return 0
    return take_array


@nb.njit(cache=True)
def feedback_at(ref, x, u, t0):
    """:func:`feedback` at the state x (BorrowedVector, (nx,)) on the workspace ``ref``, the input
    written to u (BorrowedVector, (nu,)) as well as ws.u_apply; t0 as for :func:`prepare_at`, the
    record's feedback_ns.  Returns 0 (a small integer: no Python int is made), -1 when x is not finite
    and WRONG_SIZE (-2) when its size is not nx or u's not nu, NOT_A_VECTOR (-4) when x (an
    ObjectAddress) is not a 1-D float64 ndarray (nothing done)."""
    ws = _workspace_at(ref)
    taken = _take_state(ws, x, u)
    if taken < 0:
        return taken
    i = feedback(ws)
    if i < 0:
        return i
    _copy(u, ws.u_apply)
    ws.out_at[0] = 0  # the prepared output is u or unused: never written after this feedback
    if t0 is not None:  # alone in its test: Numba prunes the branch when t0 is typed None
        ws.rec_feedback_ns[i] = _clock_ns(ws.clock) - t0
    return 0


@nb.njit(cache=True)
def feedback_out_at(ref, x, t0):
    """:func:`feedback_at` writing the input to the output prepare_at kept (out_at[0]), which it then
    forgets: one argument fewer to convert from Python on every feedback.  t0 an
    integer (ENTRY_CLOCK).  Returns as feedback_at, and -3 when no output is kept (nothing done)."""
    ws = _workspace_at(ref)
    out = ws.out_at[0]
    if out == 0:
        return -3
    taken = _take_state(ws, x, ws.u_apply)  # x itself, its size (u_apply's is nu)
    if taken < 0:
        return taken
    i = feedback(ws)
    if i < 0:
        return i
    for j in range(ws.u_apply.shape[0]):
        _store_at(out, j, ws.u_apply[j])
    ws.out_at[0] = 0
    ws.rec_feedback_ns[i] = _clock_ns(ws.clock) - t0
    return 0


@nb.njit(cache=True)
def step_at(ref, x, u, t0):
    """:func:`prepare` then :func:`feedback` at x on the workspace ``ref``, the input written to u
    (ENTRY_CLOCK only: t0 is the caller's perf_counter_ns), the preparation timed into
    istate[I_PREPARE_NS] (what RTIController.prepare records) and the record's feedback_ns the rest
    of the time since t0.  Returns as :func:`feedback_at`; the preparation is done also when x is
    rejected, except when it is not a vector (NOT_A_VECTOR: nothing done)."""
    ws = _workspace_at(ref)
    if not _is_vector(ws, x):
        return NOT_A_VECTOR
    t_prepare = _clock_ns(ws.clock)
    prepare(ws)
    t_fed = _clock_ns(ws.clock)
    ws.istate[I_PREPARE_NS] = t_fed - t_prepare
    taken = _take_state(ws, x, u)
    if taken < 0:
        return taken
    i = feedback(ws)
    if i < 0:
        return i
    _copy(u, ws.u_apply)
    ws.out_at[0] = 0
    ws.rec_feedback_ns[i] = _clock_ns(ws.clock) - t0 - (t_fed - t_prepare)
    return 0


def clock_read_ns(reads: int = 20000) -> float:
    """The cost of one read of the C clock the phases time their pieces with [ns], over ``reads``
    reads in a row (rti_qih.profiling removes it per read taken)."""
    return _clock_reads(np.array([getattr(time, "CLOCK_MONOTONIC", 0), 0, 0], dtype=np.int64), reads)


@nb.njit(cache=True)
def _clock_reads(clock, reads):
    t0 = _clock_ns(clock)
    for _ in range(reads):
        _clock_ns(clock)
    return (_clock_ns(clock) - t0) / (reads + 1)
