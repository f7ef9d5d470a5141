"""Export a built :class:`rti_qih.rti.RTIController` as a standalone C99 RTI controller.

``export_c(controller, folder)`` writes a self-contained folder (no Python, no dynamic
allocation, all workspace static, a plain ``Makefile``):

    rti_model.h     model kernels from the SymPy spec (sympy's C printer, CSE'd): f; one RK4 stage
                    (f, its forward sensitivity and the stage cost's vector-Jacobian products, with
                    the output sensitivity at the grid points); the path functions, the terminal
                    output and its Jacobian, the terminal law
    rti_data.h/.c   dimensions and every constant of the controller: parameters, grid, weights,
                    bounds, terminal ingredients, the QP's CSC pattern positions (the same order as
                    rti_qih.qp.QPLayout), the frozen Ruiz scaling factors, the dual-shift map and
                    the start-up plan the controller held at export time
    rti.h, rti.c    the controller: RK4 with forward sensitivities over the intervals, the in-place
                    QP value update (scaling baked in), shift and warm start, OSQP calls, fallback
    rti_bench.c     a timing main (clock_gettime) running closed loops on an RK4 plant
    osqp/           OSQP's embedded solver (mode 2: matrix updates) from ``OSQP.codegen``
    Makefile        librti.a, librti.so, rti_bench; gcc (or $(CC)) only

The numbers are those of the Python controller: the model kernels come from the same symbolic
expressions through the same common-subexpression elimination as the Numba kernels of
``codegen.generate``, and the RK4, QP-writing, shift and step code follows
``codegen/templates/rk4_kernels.py.in``, ``rti_qih.qp`` and ``rti_qih.rti`` operation by operation.

Run ``python -m codegen.c_export --controller A --config realtime OUT`` for the robot example, or
``python -m codegen.c_export --model path/to/spec.py --controller B OUT`` for the model of a spec
file (see docs/embedded.md).
"""
from __future__ import annotations

import argparse
import re
import shutil
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sps
import sympy as sp
from sympy.printing.c import C99CodePrinter

from codegen.generate import (KIND_FEEDBACK_LINEARISED, NumericPrinting, _Symbols, flat_index,
                              forward_sensitivity_assignments, stage_program, weighted_residual)
from codegen.spec import ModelSpec
from rti_qih import osqp_build
from rti_qih.osqp_build import osqp_codegen as generate_osqp

if TYPE_CHECKING:
    from rti_qih.rti import RTIController

TEMPLATES = Path(__file__).with_name("templates") / "c"
OSQP_PREFIX = osqp_build.PREFIX


class _CKernelPrinter(NumericPrinting, C99CodePrinter):
    """C99 printer with the Numba printer's numeric rules (codegen.generate.NumericPrinting);
    ``D[i, j]`` symbols of the arrays in ``cols`` flattened to row-major ``D[i*cols + j]``
    (codegen.generate.flat_index, as the Numba RK4 kernels' flat arrays)."""

    sqrt_function = "sqrt"

    def __init__(self, cols: dict):
        super().__init__()
        self.cols = cols

    def _print_Symbol(self, expr):
        flat = flat_index(expr.name, self.cols)
        return flat if flat != expr.name else super()._print_Symbol(expr)


def _c_kernel(name: str, args: str, doc: str, assignments, cols: dict) -> list[str]:
    """A static inline C function computing [(target, expr)] with CSE'd temporaries (the same
    ``sp.cse`` call as codegen.generate, so the operations match the Numba kernels)."""
    printer = _CKernelPrinter(cols)
    lines = ["", f"/* {doc} */", f"static inline void {name}({args})", "{"]
    if assignments:
        exprs = [sp.sympify(e) for _, e in assignments]
        temps, reduced = sp.cse(exprs, symbols=sp.numbered_symbols("t"), optimizations="basic")
        lines += [f"    const double {s} = {printer.doprint(v)};" for s, v in temps]
        lines += [f"    {flat_index(t, cols)} = {printer.doprint(e)};" for (t, _), e in zip(assignments, reduced)]
    used = {a.split()[-1].lstrip("*") for a in args.split(",")}
    body = "\n".join(lines[4:])
    for arg in sorted(used):
        if not re.search(rf"\b{arg}\[", body):
            lines.append(f"    (void){arg};")
    lines.append("}")
    return lines


def _c_stage_kernel(name: str, doc: str, rhs, output, sym: _Symbols, with_dy: bool, cols: dict) -> list[str]:
    """The C form of codegen.generate's stage kernel (:func:`codegen.generate.stage_program` and
    :func:`codegen.generate.weighted_residual`, the same operations): one RK4 stage, returns c y' W y
    with the weight rti_W (diagonal when RTI_W_DIAG)."""
    printer = _CKernelPrinter(cols)
    ny = len(output)
    before, after = stage_program(rhs, output, sym, with_dy)
    used = {str(s) for _, v in after for s in v.free_symbols}
    diag, full, r, value = weighted_residual(ny, lambda a, b: f"rti_W[{a * ny + b}]", used)
    args = ("const double *x, const double *u, const double *p, const double *D, double c, double *k, double *dk, "
            + ("double *dy, " if with_dy else "") + "double *wx, double *wu")
    lines = ["", f"/* {doc} */", f"static inline double {name}({args})", "{"]
    local = re.compile(r"^(t\d+|y_\d+)$")

    def assign(target, text):
        target = str(target)
        if local.match(target):
            return f"    const double {target} = {text};"
        return f"    {flat_index(target, cols)} = {text};"

    lines += [assign(n, printer.doprint(v)) for n, v in before]
    lines += ["#if RTI_W_DIAG"] + [f"    const double {n} = {t};" for n, t in diag]
    lines += ["#else"] + [f"    const double {n} = {t};" for n, t in full] + ["#endif"]
    lines += [f"    const double {n} = {t};" for n, t in r]
    lines += [assign(n, printer.doprint(v)) for n, v in after]
    body = "\n".join(lines[4:])
    for arg in ("x", "u", "p", "D"):
        if not re.search(rf"\b{arg}\[", body):
            lines.append(f"    (void){arg};")
    lines += [f"    return {value};", "}"]
    return lines


def model_source(spec: ModelSpec, kind: int) -> str:
    """Text of ``rti_model.h``: the model kernels of ``spec`` for output kind ``kind``."""
    spec.validate()
    sym = _Symbols(spec)
    nx, nu, nw = sym.nx, sym.nu, sym.nw
    cols = {"D": nw, "dout": nw, "dx": nx}
    fl = spec.feedback_linearisation
    if kind == KIND_FEEDBACK_LINEARISED:
        if fl is None:
            raise ValueError(f"model {spec.name!r} has no feedback-linearising map (kind 1)")
        stage, terminal = list(fl.z) + list(fl.v_of_u), list(fl.z)
    else:
        stage, terminal = list(spec.states) + list(spec.inputs), list(spec.states)
    lines = ["/* Model kernels of '%s': %s." % (spec.name, spec.description),
             " * GENERATED by codegen/c_export.py from the SymPy spec; do not edit. */",
             "#ifndef RTI_MODEL_H", "#define RTI_MODEL_H", "#include <math.h>", "", '#include "rti_data.h"']
    fx = sp.Matrix(sym(spec.rhs))
    lines += _c_kernel("rti_f", "const double *x, const double *u, const double *p, double *out",
                       "ODE right-hand side f(x, u) -> out (nx)",
                       [(f"out[{i}]", fx[i]) for i in range(nx)], cols)
    args_x = "const double *x, const double *p, const double *D, double *out, double *dout"
    for name, with_dy in (("rti_stage", False), ("rti_stage_dy", True)):
        lines += _c_stage_kernel(name, f"RK4 stage at x with sensitivity D (nx, nw), stage output of kind {kind}: "
                                 "k (nx) = f, dk (nx, nw) = f_x D + f_u [0 I]"
                                 + (", dy (ny, nw) = y_x D + y_u [0 I]" if with_dy else "")
                                 + "; wx (nx) = 2c y_x' W y, wu (nu) = 2c y_u' W y; returns c y' W y",
                                 spec.rhs, stage, sym, with_dy, {"D": nw, "dk": nw, "dy": nw})
    lines += _c_kernel("rti_path_fwd", args_x, "path functions h(x) (nh) and their forward sensitivity (nh, nw)",
                       forward_sensitivity_assignments(spec.path, sym, False), cols)
    ty = sp.Matrix(sym(terminal))
    tj = ty.jacobian(sym.x)
    lines += _c_kernel("rti_terminal_output_jac", "const double *x, const double *p, double *out, double *dx",
                       f"terminal output (22b) of kind {kind} -> out (nx) and its Jacobian dx (nx, nx)",
                       [(f"out[{i}]", ty[i]) for i in range(nx)]
                       + [(f"dx[{i}, {j}]", tj[i, j]) for i in range(nx) for j in range(nx)], cols)
    lines += _c_kernel("rti_terminal_output", "const double *x, const double *p, double *out",
                       f"terminal output (22b) of kind {kind} -> out (nx)",
                       [(f"out[{i}]", ty[i]) for i in range(nx)], cols)
    law = ["", "/* Terminal feedback k(x) -> u (nu): "
           + ("u = u(x, K Phi(x)), (19) */" if kind == KIND_FEEDBACK_LINEARISED else "u = K x */")]
    if kind == KIND_FEEDBACK_LINEARISED:
        vsyms = [sp.Symbol(f"v[{i}]", real=True) for i in range(nu)]
        u_of_v = sp.Matrix([sp.sympify(e).xreplace(sym.subs).xreplace(dict(zip(fl.v, vsyms)))
                            for e in fl.u_of_v])
        lines += _c_kernel("rti_fl_control", "const double *x, const double *v, const double *p, double *out",
                           "linearising feedback u = u(x, v), (18)", [(f"out[{i}]", u_of_v[i]) for i in range(nu)],
                           cols)
        law += ["static inline void rti_terminal_law(const double *x, const double *K, const double *p, double *u)",
                "{", f"    double z[{nx}], v[{nu}];", "    int i, j;",
                "    rti_terminal_output(x, p, z);",
                f"    for (i = 0; i < {nu}; ++i) {{", "        double acc = 0.0;",
                f"        for (j = 0; j < {nx}; ++j) acc += K[i * {nx} + j] * z[j];", "        v[i] = acc;", "    }",
                "    rti_fl_control(x, v, p, u);", "}"]
    else:
        law += ["static inline void rti_terminal_law(const double *x, const double *K, const double *p, double *u)",
                "{", "    int i, j;", "    (void)p;",
                f"    for (i = 0; i < {nu}; ++i) {{", "        double acc = 0.0;",
                f"        for (j = 0; j < {nx}; ++j) acc += K[i * {nx} + j] * x[j];", "        u[i] = acc;", "    }",
                "}"]
    lines += law
    lines += ["", "#endif /* RTI_MODEL_H */", ""]
    return "\n".join(lines)


# -- constants ---------------------------------------------------------------------------------

def _fmt(v: float) -> str:
    v = float(v)
    if v >= 1e30:
        return "1e30"
    if v <= -1e30:
        return "-1e30"
    return repr(v)


def _array(ctype: str, name: str, values, per_line: int = 4) -> tuple[str, str]:
    """(declaration, definition) of a static const C array."""
    flat = np.asarray(values).ravel()
    if flat.size == 0:
        flat = np.zeros(1, dtype=np.asarray(values).dtype)
    fmt = _fmt if ctype == "double" else (lambda v: str(int(v)))
    items = [fmt(v) for v in flat]
    rows = [", ".join(items[i:i + per_line]) for i in range(0, len(items), per_line)]
    body = ",\n    ".join(rows)
    return (f"extern const {ctype} {name}[{flat.size}];",
            f"const {ctype} {name}[{flat.size}] = {{\n    {body}\n}};")


def data_source(controller: "RTIController") -> tuple[str, str]:
    """Texts of ``rti_data.h`` and ``rti_data.c``: every constant of the controller."""
    ocp, lay, sc = controller.ocp, controller.layout, controller.scaling
    model = controller.model
    nx, nu, nw, nh, N, M = lay.nx, lay.nu, lay.nw, lay.nh, lay.N, ocp.M
    W = np.asarray(ocp.W, dtype=float)
    w_diag = int(np.count_nonzero(W - np.diag(np.diag(W))) == 0)
    state = controller.warm_state()
    defines = {
        "RTI_NX": nx, "RTI_NU": nu, "RTI_NW": nw, "RTI_NY": nw, "RTI_NH": nh, "RTI_NP": model.p.size,
        "RTI_N": N, "RTI_M": M, "RTI_NGRID": lay.grid.size, "RTI_G": lay.G, "RTI_NF": lay.nf,
        "RTI_NV": lay.n, "RTI_NC": lay.m, "RTI_NNZ_P": lay.P_data.size, "RTI_NNZ_A": lay.A_data.size,
        "RTI_ROW_DYN": lay.row_dyn, "RTI_ROW_IN": lay.row_in, "RTI_ROW_PATH": lay.row_path,
        "RTI_ROW_TERM": lay.row_term, "RTI_ROW_SLACK": lay.row_slack, "RTI_COL_S0": lay.col_s0,
        "RTI_KIND": controller.kind, "RTI_W_DIAG": w_diag, "RTI_CRITICAL": int(lay.critical_path_rows),
        "RTI_LINEARISED_ELLIPSOID": int(lay.linearised_ellipsoid), "RTI_PRESOLVE": int(controller.presolve),
        "RTI_FINE_POLYTOPE": int(lay.fine_polytope), "RTI_NCOSTATE": lay.costate_row.shape[0],
        "RTI_REHEARSAL": controller.rehearsal_steps, "RTI_REHEARSAL_CAP": max(controller.rehearsal_steps, 1),
    }
    fine = controller.fine
    if fine is not None:  # the selection's constants (rti_qih.fine_polytope, rti_qih.rti)
        from rti_qih import fine_polytope as fp_mod, rti as rti_mod

        defines.update({"RTI_FINE_CELLS": fine.cells, "RTI_FINE_REACH": fine.reach,
                        "RTI_FINE_PROJECTION_STEPS": fp_mod.PROJECTION_STEPS,
                        "RTI_FINE_MAX_RESELECTIONS": rti_mod.MAX_RESELECTIONS})
    scalars = {"rti_h": ocp.h, "rti_delta": ocp.delta, "rti_alpha": ocp.terminal.alpha,
               "rti_slack_l1": ocp.slack_l1, "rti_slack_l2": ocp.slack_l2,
               "rti_terminal_slack_l1": ocp.terminal_slack_l1, "rti_terminal_slack_l2": ocp.terminal_slack_l2,
               "rti_recovery_threshold": ocp.recovery_threshold, "rti_cost_scaling": sc.c,
               "rti_plan_mu": state["mu"], "rti_plan_rho": state["rho"],
               "rti_rho0": float(controller.solver.settings.get("rho", 0.1))}
    if fine is not None:
        scalars.update({"RTI_FINE_LEVEL_TOL": fp_mod.LEVEL_TOL,
                        "RTI_FINE_PROJECTION_LEVEL_TOL": fp_mod.PROJECTION_LEVEL_TOL,
                        "RTI_FINE_RELAX_LEVEL": fp_mod.RELAX_LEVEL, "RTI_FINE_RELAXED_OFFSET": fp_mod.RELAXED_OFFSET})
    if controller.presolve:  # the feedback's tangential predictor (rti_qih.predictor)
        from rti_qih import predictor

        pred_defines, pred_scalars, pred_arrays = predictor.c_constants(controller._pred_arrays)
        defines.update(pred_defines)
        scalars.update(pred_scalars)
    H_poly = controller.H_poly
    h_poly = controller.h_poly
    Ax_init = lay.A_data * sc.A_factor
    arrays = [
        ("double", "rti_p", model.p), ("double", "rti_W", W), ("double", "rti_P", controller.P),
        ("double", "rti_K", controller.K), ("double", "rti_u_min", ocp.u_min), ("double", "rti_u_max", ocp.u_max),
        ("double", "rti_h_min", ocp.h_min), ("double", "rti_h_max", ocp.h_max),
        ("double", "rti_H_poly", H_poly), ("double", "rti_h_poly", h_poly),
        ("int", "rti_grid", lay.grid),
        ("int", "rti_pos_dynA", lay.pos_dynA), ("int", "rti_pos_dynB", lay.pos_dynB),
        ("int", "rti_pos_path", lay.pos_path), ("int", "rti_pos_path_s", lay.pos_path_s),
        ("int", "rti_pos_Pblk", np.where(lay.pos_Pblk >= 0, lay.pos_Pblk, 0)),
        ("int", "rti_pos_Pterm", np.where(lay.pos_Pterm >= 0, lay.pos_Pterm, 0)),
        ("int", "rti_pos_Pslack", lay.pos_Pslack), ("int", "rti_pos_term", lay.pos_term),
        ("int", "rti_pos_term_s", lay.pos_term_s),
        ("double", "rti_P_factor", sc.P_factor), ("double", "rti_A_factor", sc.A_factor),
        ("double", "rti_q_factor", sc.q_factor), ("double", "rti_E", sc.E), ("double", "rti_D", sc.D),
        ("int", "rti_dual_src", lay.dual_shift), ("double", "rti_dual_ratio", controller.dual_shift_ratio),
        ("int", "rti_costate_row", lay.costate_row), ("int", "rti_costate_col", lay.costate_col),
        ("int", "rti_costate_diag", lay.costate_diag), ("int", "rti_costate_ptr", lay.costate_ptr),
        ("int", "rti_costate_pos", lay.costate_pos), ("int", "rti_costate_src", lay.costate_src),
        ("double", "rti_Ax_init", Ax_init),
        ("double", "rti_plan_xs", state["xs"]), ("double", "rti_plan_us", state["us"]),
        ("double", "rti_plan_y", state["y"]),
        ("double", "rti_recovery_l1", np.array(controller.recovery_weights, dtype=float)),
        ("double", "rti_plan_l1", np.array(state["weights"], dtype=float)), ("double", "rti_plan_slacks", state["slacks"]),
        ("double", "rti_fine_geometry", np.zeros(1) if fine is None else fine.geometry),
    ]
    rehearsal = state["rehearsal"]  # the start-up rehearsal held at export time (rti_set_rehearsal)
    arrays += [("double", f"rti_plan_reh_{name}", rehearsal[name]) for name in ("xs", "us", "y", "z")]
    arrays.append(("long long", "rti_plan_reh_ids", rehearsal["facet_ids"]))
    if controller.presolve:
        arrays += pred_arrays
    head = ["/* Constants of the exported RTI controller (GENERATED by codegen/c_export.py; do not edit).",
            f" * Model {model.name!r}, output kind {controller.kind}, N = {N}, M = {M}, delta = {ocp.delta} s,",
            f" * h = {ocp.h} s, terminal set: "
            + ("linearised ellipsoid" if lay.linearised_ellipsoid else
               f"fine polytope ({lay.nf} facets carried)" if fine is not None else f"polytope ({lay.nf} facets)")
            + f", path rows: {'critical' if lay.critical_path_rows else 'all'}. */",
            "#ifndef RTI_DATA_H", "#define RTI_DATA_H", ""]
    head += [f"#define {k} {int(v)}" for k, v in defines.items()]
    head.append(f"#define RTI_PLAN_HAS_PLAN {int(state['has_plan'])}")
    head.append(f"#define RTI_PLAN_REHEARSED {int(state['rehearsed'])}")
    head.append(f"#define RTI_PLAN_CONVERGED {int(state['converged'])}")
    head.append(f"#define RTI_PLAN_STEPS {int(state['steps'])}")
    head.append("")
    body = ['#include "rti_data.h"', ""]
    for name, value in scalars.items():
        head.append(f"extern const double {name};")
        body.append(f"const double {name} = {_fmt(value)};")
    for ctype, name, values in arrays:
        decl, defn = _array(ctype, name, values)
        head.append(decl)
        body += [defn, ""]
    head += ["", "#endif /* RTI_DATA_H */", ""]
    return "\n".join(head), "\n".join(body)


# -- OSQP -------------------------------------------------------------------------------------

def osqp_codegen(controller: "RTIController", folder: Path) -> Path:
    """OSQP's embedded solver (mode 2, matrix updates) for the controller's scaled QP and settings,
    without OSQP's timers (rti_qih.osqp_build.osqp_codegen), in ``folder/osqp``."""
    lay = controller.layout
    P = sps.csc_matrix((controller.Px_s.copy(), lay.P_indices, lay.P_indptr), shape=(lay.n, lay.n))
    A = sps.csc_matrix((controller.Ax_s.copy(), lay.A_indices, lay.A_indptr), shape=(lay.m, lay.n))
    settings = dict(controller.solver.settings)
    settings.pop("time_limit", None)  # needs OSQP's timers (profiling) in embedded mode
    out = Path(folder) / "osqp"
    if out.exists():
        shutil.rmtree(out)
    generate_osqp(P, controller.q_s, A, controller.l_s, controller.u_s, settings, out, profiling=False)
    for extra in out.glob("*emosqp*.c"):
        extra.unlink()  # its sample main
    (out / "Makefile").unlink(missing_ok=True)
    return out


# -- the folder -------------------------------------------------------------------------------

def export_c(controller: "RTIController", folder, spec: ModelSpec | None = None) -> Path:
    """Write the standalone C controller of ``controller`` into ``folder``; return its path.

    The plan, duals, multiplier estimate and rho the controller holds at export time become
    the default start (``rti_init``); call ``controller.reset(x0)`` first to export the
    start-up plan at x0 (``rti_set_plan`` loads any other plan at run time).  spec: the model's
    ModelSpec, needed only for a model built from a kernel module of its own (``Model(module)``);
    models from ``Model.from_spec`` and the shipped ones know theirs."""
    if spec is None:
        spec = controller.model.symbolic_spec()
    elif not isinstance(spec, ModelSpec) or spec.name != controller.model.name:
        raise ValueError(f"spec: expected the ModelSpec of model {controller.model.name!r}, got {spec!r:.80}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "rti_model.h").write_text(model_source(spec, controller.kind))
    header, source = data_source(controller)
    (folder / "rti_data.h").write_text(header)
    (folder / "rti_data.c").write_text(source)
    for name in ("rti.h", "rti.c", "rti_bench.c", "Makefile"):
        text = (TEMPLATES / name).read_text().replace("@OSQP_PREFIX@", OSQP_PREFIX)
        (folder / name).write_text(text)
    osqp_codegen(controller, folder)
    return folder


def _numbers(text: str | None, flag: str, n: int, default) -> np.ndarray:
    """A comma-separated list of n finite numbers (or the default when text is None)."""
    if text is None:
        return np.asarray(default, dtype=float)
    try:
        values = np.array([float(v) for v in text.split(",")])
    except ValueError:
        raise ValueError(f"{flag}: expected {n} comma-separated numbers, got {text!r}") from None
    if values.size != n or not np.all(np.isfinite(values)):
        raise ValueError(f"{flag}: expected {n} comma-separated finite numbers, got {text!r}")
    return values


def _model_controller(args):
    """(RTIController, start-up state) of a shipped model other than the robot or of a spec file."""
    import importlib

    from rti_qih.model import Model
    from rti_qih.ocp import make_ocp
    from rti_qih.rti import RTIController
    from rti_qih.terminal import design_A, design_B, kappa_bound

    from codegen.specs import SPECS

    if args.model in SPECS:
        module = importlib.import_module(f"rti_qih.models.{args.model}")
        model = module.model()
    else:
        module, model = None, Model.from_spec(args.model)
    Q = np.diag(_numbers(args.Q, "--Q", model.nx, np.diag(getattr(module, "Q", np.eye(model.nx)))))
    R = np.diag(_numbers(args.R, "--R", model.nu, np.diag(getattr(module, "R", np.eye(model.nu)))))
    if args.controller == "A":
        design = design_A(model, Q, R)
    else:
        kappa = args.kappa if args.kappa is not None else getattr(module, "KAPPA", None)
        if kappa is None:  # half the largest admissible kappa
            kappa = 0.5 * kappa_bound(model, Q, R)
        design = design_B(model, Q, R, kappa)
    N = int(round(args.horizon / args.delta))
    if N < 1 or abs(N * args.delta - args.horizon) > 1e-9 * args.horizon:
        raise ValueError(f"--horizon: expected a positive multiple of --delta={args.delta} s, got {args.horizon}")
    ocp = make_ocp(model, design, args.delta, args.h, N)
    ctrl = RTIController(ocp, terminal=args.terminal, presolve=args.presolve)
    return ctrl, _numbers(args.x0, "--x0", model.nx, np.zeros(model.nx))


def main(argv=None) -> int:
    from rti_qih.cli import parse_x0
    from rti_qih.models import robot_arm_cart
    from rti_qih.robot_example import robot_problem, terminal_set
    from rti_qih.rti import RTIController

    parser = argparse.ArgumentParser(
        prog="python -m codegen.c_export",
        description="Export an RTI controller as a C99 folder: the robot example (default), another shipped "
                    "model, or the model of a spec file (--model SPEC.py).")
    parser.add_argument("folder", type=Path)
    parser.add_argument("--model", default="robot_arm_cart", metavar="NAME|SPEC.py",
                        help="a shipped model or a .py file defining spec() (default robot_arm_cart)")
    parser.add_argument("--controller", choices=("A", "B"), default="A",
                        help="A: feedback-linearisation terminal design (needs the spec's map); B: Jacobian linearisation")
    parser.add_argument("--config", choices=("paper", "realtime"), default="realtime",
                        help="the robot's configuration (robot only)")
    parser.add_argument("--Q", default=None, metavar="Q1,...", help="diagonal of Q (other models; default identity)")
    parser.add_argument("--R", default=None, metavar="R1,...", help="diagonal of R (other models; default identity)")
    parser.add_argument("--kappa", type=float, default=None,
                        help="controller B's kappa (other models; default half the largest admissible)")
    parser.add_argument("--delta", type=float, default=0.1, help="sampling time [s] (other models; default 0.1)")
    parser.add_argument("--h", type=float, default=0.01, help="RK4 step [s] (other models; default 0.01)")
    parser.add_argument("--horizon", type=float, default=1.0, help="horizon T_p [s] (other models; default 1)")
    parser.add_argument("--terminal", choices=("polytope", "ellipsoid"), default="polytope",
                        help="terminal set: the fine polytope (default, rti_qih.fine_polytope) or the linearised "
                             "ellipsoid row")
    parser.add_argument("--x0", default=None,
                        help="start-up state: robot PHI_DEG,DPHI,R,DR (default Table 1 state 1); other models "
                             "X1,...,XN in the model's coordinates (default the origin; write --x0=-1,2 for a leading minus)")
    parser.add_argument("--presolve", action="store_true",
                        help="export RTIController(presolve=True): the feedback continues from a presolve")
    args = parser.parse_args(argv)
    try:
        if args.model == "robot_arm_cart":
            ocp = robot_problem(args.controller, args.config)
            ctrl = RTIController(ocp, terminal=terminal_set(args.controller, args.terminal), presolve=args.presolve)
            phys = robot_arm_cart.TABLE1_STATES[0] if args.x0 is None else parse_x0(args.x0)
            x0 = robot_arm_cart.to_deviation(phys)
        else:
            ctrl, x0 = _model_controller(args)
    except argparse.ArgumentTypeError as exc:
        parser.error(f"--x0: {exc}")
    except (ValueError, TypeError) as exc:
        parser.error(str(exc))
    ctrl.reset(x0)
    print(export_c(ctrl, args.folder))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
