"""Generate a module of Numba kernels from a :class:`codegen.spec.ModelSpec`.

Every generated kernel takes the parameter vector ``p`` as an argument (parameters change
without regenerating) and writes into caller-provided arrays (no allocation).  Jacobians are
exact (symbolic differentiation) and every kernel is common-subexpression eliminated.

Kernels emitted (shapes: nx states, nu inputs, nw = nx + nu, nh path functions, ny = nw):

    f(x, u, p, out)                          out (nx,)            = f(x, u)
    f_jac(x, u, p, out, dx, du)              dx (nx, nx), du (nx, nu)
    path(x, p, out) / path_jac(x, p, out, dx) / path_fwd(x, p, D, out, dout)   (dout: forward sensitivity)
    stage_output(kind, x, u, p, y) / stage_output_jac(..., y, dx, du)
    stage(kind, x, u, p, D, c, W, w_diag, k, dk, wx, wu) / stage_dy(..., k, dk, dy, wx, wu)
        (D, dk, dy as flat row-major 1-D arrays, as in the C export: constant offsets)
        one RK4 stage in one straight-line kernel: k = f, dk = f_x D + f_u [0 I] (, dy), and the
        stage cost's vector-Jacobian products wx = 2c y_x' W y, wu = 2c y_u' W y; returns c y' W y
        kind 0: y = (x, u)            (quadratic stage cost, controller B)
        kind 1: y = (Phi(x), v(x, u)) (feedback-linearised cost (22a), controller A)
    terminal_output_jac(kind, x, p, y, dx)    kind 0: y = x; kind 1: y = Phi(x)   (22b)
    fl_control(x, v, p, out) / fl_control_jac(x, v, p, out, dx, dv)   u = u(x, v), (18)
    fl_linear(p, A, B)                        the constant (A, B) of zdot = A z + B v, (26)

followed by the model-independent RK4 kernels of ``templates/rk4_kernels.py.in``.

Run ``python -m codegen`` to regenerate every shipped model into ``rti_qih/models/``.
"""
from __future__ import annotations

import importlib
import re
from pathlib import Path

import sympy as sp
from sympy.printing.pycode import PythonCodePrinter

from codegen.spec import ModelSpec

TEMPLATE = Path(__file__).with_name("templates") / "rk4_kernels.py.in"
KIND_QUADRATIC = 0
KIND_FEEDBACK_LINEARISED = 1
# Model kernels are small and called per RK4 stage: inlining them into the integrator removes
# the call and array-view reference counting that otherwise doubles the linearisation time.
_INLINE = "@nb.njit(cache=True, inline='always')"


class NumericPrinting:
    """Printing rules shared by the Numba (Python) and C kernel printers, so both evaluate the same
    arithmetic: small integer powers unrolled into products, reciprocals as divisions, floats
    printed round-trip, integers and rationals as floating-point literals."""

    sqrt_function = "math.sqrt"

    def _print_Pow(self, expr, rational=False):
        base, exp = expr.as_base_exp()
        if exp.is_Integer and 1 < abs(int(exp)) <= 4:
            prod = "*".join([self.parenthesize(base, 100)] * abs(int(exp)))
            return f"({prod})" if exp > 0 else f"(1.0/({prod}))"
        if exp == -1:
            return f"(1.0/{self.parenthesize(base, 100)})"
        if exp == sp.Rational(1, 2):
            return f"{self.sqrt_function}({self._print(base)})"
        return super()._print_Pow(expr, rational=rational)

    def _print_Float(self, expr):
        return repr(float(expr))

    def _print_Integer(self, expr):
        return f"{int(expr)}.0"

    def _print_Rational(self, expr):
        return f"({int(expr.p)}.0/{int(expr.q)}.0)"


class _KernelPrinter(NumericPrinting, PythonCodePrinter):
    """Python printer for the Numba kernels."""


_PRINTER = _KernelPrinter({"fully_qualified_modules": True, "standard": "python3"})
_INDEX = re.compile(r"^(\w+)\[(\d+), (\d+)\]$")


def flat_index(name: str, cols: dict) -> str:
    """``A[i, j]`` as ``A[i*cols + j]`` (row-major, the number computed) for the arrays named in
    ``cols`` (array name -> columns); any other name unchanged."""
    name = str(name)
    match = _INDEX.match(name)
    if match and match.group(1) in cols:
        array, i, j = match.group(1), int(match.group(2)), int(match.group(3))
        return f"{array}[{i * cols[array] + j}]"
    return name


class _FlatPrinter(_KernelPrinter):
    """The Numba printer with the 2-D symbols ``D[i, j]`` of the arrays in ``cols`` flattened to
    ``D[i*cols + j]``: the RK4 kernels keep these arrays as 1-D blocks of one scratch array, so
    every access is a constant offset (no stride arithmetic)."""

    def __init__(self, cols: dict):
        super().__init__({"fully_qualified_modules": True, "standard": "python3"})
        self.cols = cols

    def _print_Symbol(self, expr):
        flat = flat_index(expr.name, self.cols)
        return flat if flat != expr.name else super()._print_Symbol(expr)


def _emit(assignments, indent="    ", cols=None):
    """Lines computing [(target, expr)] with shared subexpressions hoisted into temporaries; the
    arrays named in ``cols`` (name -> columns) flat (:class:`_FlatPrinter`)."""
    printer = _FlatPrinter(cols) if cols else _PRINTER
    targets = [flat_index(t, cols or {}) for t, _ in assignments]
    exprs = [sp.sympify(e) for _, e in assignments]
    temps, reduced = sp.cse(exprs, symbols=sp.numbered_symbols("t"), optimizations="basic")
    lines = [f"{indent}{sym} = {printer.doprint(val)}" for sym, val in temps]
    lines += [f"{indent}{t} = {printer.doprint(e)}" for t, e in zip(targets, reduced)]
    return lines


def _kernel(name, args, doc, assignments, cols=None):
    body = _emit(assignments, cols=cols) if assignments else ["    pass"]
    return ["", "", _INLINE, f"def {name}({', '.join(args)}):",
            f'    """{doc}"""'] + body


class _Symbols:
    """Substitution of spec symbols by array accesses in generated code."""

    def __init__(self, spec: ModelSpec):
        self.x = [sp.Symbol(f"x[{i}]", real=True) for i in range(len(spec.states))]
        self.u = [sp.Symbol(f"u[{i}]", real=True) for i in range(len(spec.inputs))]
        self.p = [sp.Symbol(f"p[{i}]", real=True) for i in range(len(spec.params))]
        self.subs = dict(zip(spec.states, self.x))
        self.subs.update(zip(spec.inputs, self.u))
        self.subs.update(zip(spec.params, self.p))
        nx, nw = len(spec.states), len(spec.states) + len(spec.inputs)
        self.D = sp.Matrix(nx, nw, lambda i, j: sp.Symbol(f"D[{i}, {j}]", real=True))
        self.nx, self.nu, self.nw = nx, len(spec.inputs), nw

    def __call__(self, exprs):
        return [sp.sympify(e).xreplace(self.subs) for e in exprs]


def _function_kernels(name, doc, exprs, sym: _Symbols, uses_u: bool, kind_prefix="", fwd: bool = False):
    """Value and Jacobian kernels of a vector function of (x[, u]), with ``fwd`` also its
    forward-sensitivity kernel (the integrator needs it only for the path functions: f and the
    stage outputs enter it through the per-stage kernels)."""
    n = len(exprs)
    e = sp.Matrix(sym(exprs)) if n else sp.zeros(0, 1)
    xargs = ["x", "u", "p"] if uses_u else ["x", "p"]
    out = []
    out += _kernel(f"{name}", [*xargs, "out"], f"{doc} -> out ({n},).",
                   [(f"out[{i}]", e[i]) for i in range(n)])
    jx = e.jacobian(sym.x)
    assign = [(f"out[{i}]", e[i]) for i in range(n)]
    assign += [(f"dx[{i}, {j}]", jx[i, j]) for i in range(n) for j in range(sym.nx)]
    args = [*xargs, "out", "dx"]
    if uses_u:
        ju = e.jacobian(sym.u)
        assign += [(f"du[{i}, {j}]", ju[i, j]) for i in range(n) for j in range(sym.nu)]
        args.append("du")
    out += _kernel(f"{name}_jac", args, f"{doc} and its exact Jacobians dx ({n}, nx)"
                   + (f", du ({n}, nu)." if uses_u else "."), assign)
    if fwd:
        out += _kernel(f"{name}_fwd", [*xargs, "D", "out", "dout"],
                       f"{doc} and its forward sensitivity dout ({n}, nw) = e_x D + e_u [0 I] "
                       "(D (nx*nw,) flat, row-major).",
                       forward_sensitivity_assignments(exprs, sym, uses_u), cols={"D": sym.nw})
    return out


def forward_sensitivity_assignments(exprs, sym: _Symbols, uses_u: bool) -> list:
    """[(target, expr)] of e(x[, u]) -> out and its forward sensitivity d/dw e(X(w), u) -> dout,
    with dX/dw = D and du/dw = [0 I] (w = (x0, u) of the interval)."""
    n = len(exprs)
    e = sp.Matrix(sym(exprs)) if n else sp.zeros(0, 1)
    dw = e.jacobian(sym.x) * sym.D
    if uses_u:
        ju = e.jacobian(sym.u)
        for j in range(sym.nu):
            dw[:, sym.nx + j] += ju[:, j]
    return ([(f"out[{i}]", e[i]) for i in range(n)]
            + [(f"dout[{i}, {j}]", dw[i, j]) for i in range(n) for j in range(sym.nw)])


def stage_program(rhs, output, sym: _Symbols, with_dy: bool) -> tuple[list, list]:
    """Straight-line program of one RK4 stage with sensitivities at the stage point X (``x``) with
    sensitivity D = dX/dw: k = f(X, u) (nx,) and dk = f_x D + f_u [0 I] (nx, nw); with ``with_dy``
    the output sensitivity dy = y_x D + y_u [0 I] (ny, nw); the stage cost's vector-Jacobian
    products wx = 2c y_x' W y (nx,), wu = 2c y_u' W y (nu,) of the output y = output(X, u) (ny,).

    Returns (before, after), lists of [(name, expr)] around the weighting of
    :func:`weighted_residual` (which reads the locals ``y_i`` and sets ``r_i = 2c (W y)_i``):
    ``before`` computes the temporaries, ``k[i]``, ``dk[i, j]`` (, ``dy[i, j]``) and the locals
    ``y_i``; ``after`` the temporaries that read ``r_i`` and ``wx[j]``, ``wu[j]``.  One
    common-subexpression elimination covers all of it, so f, the output and the products share
    their temporaries; no loop, no array but D, the inputs and the outputs."""
    n = len(output)
    rename = {"out": "k", "dout": "dk"}
    dynamics = [(rename[t.split("[")[0]] + t[t.index("["):], e)
                for t, e in forward_sensitivity_assignments(rhs, sym, True)]
    if with_dy:
        dynamics += [("dy" + t[t.index("["):], e) for t, e in forward_sensitivity_assignments(output, sym, True)
                     if t.startswith("dout")]
    e = sp.Matrix(sym(output))
    r = [sp.Symbol(f"r_{i}", real=True) for i in range(n)]
    wx = e.jacobian(sym.x).T * sp.Matrix(r)
    wu = e.jacobian(sym.u).T * sp.Matrix(r)
    first = dynamics + [(f"y_{i}", e[i]) for i in range(n)]
    products = [(f"wx[{j}]", wx[j]) for j in range(sym.nx)] + [(f"wu[{j}]", wu[j]) for j in range(sym.nu)]
    temps, reduced = sp.cse([sp.sympify(v) for _, v in first + products], symbols=sp.numbered_symbols("t"),
                            optimizations="basic")
    late = set(r)
    before, after = [], []
    for name, value in temps:  # in dependency order: a temporary reading r_i goes after the weighting
        if value.free_symbols & late:
            late.add(name)
            after.append((name, value))
        else:
            before.append((name, value))
    before += [(name, value) for (name, _), value in zip(first, reduced[:len(first)])]
    after += [(name, value) for (name, _), value in zip(products, reduced[len(first):])]
    return before, after


def weighted_residual(ny: int, weight, used_r) -> tuple[list, list, list, str]:
    """Statements [(name, text)] of the stage-cost weighting from the locals y_i: (wy_i = (W y)_i
    for a diagonal W, the same for a full W, r_i = 2c wy_i for the r_i in ``used_r``) and the text
    of the value c y' W y.  ``weight(a, b)`` prints W[a, b].  Both printers emit these words, so the
    Numba and C kernels evaluate the same operations in the same order."""
    diag = [(f"wy_{a}", f"{weight(a, a)}*y_{a}") for a in range(ny)]
    full = [(f"wy_{a}", " + ".join(f"{weight(a, b)}*y_{b}" for b in range(ny))) for a in range(ny)]
    r = [(f"r_{a}", f"2.0*c*wy_{a}") for a in range(ny) if f"r_{a}" in used_r]
    value = "c*(" + " + ".join(f"wy_{a}*y_{a}" for a in range(ny)) + ")"
    return diag, full, r, value


def _stage_kernel(name, doc, rhs, output, sym: _Symbols, with_dy: bool):
    """The Numba kernel of :func:`stage_program`; returns c F = c y' W y."""
    before, after = stage_program(rhs, output, sym, with_dy)
    used = {str(s) for _, v in after for s in v.free_symbols}
    diag, full, r, value = weighted_residual(len(output), lambda a, b: f"W[{a}, {b}]", used)
    cols = {"D": sym.nw, "dk": sym.nw, "dy": sym.nw}
    printer = _FlatPrinter(cols)
    body = [f"    {flat_index(n, cols)} = {printer.doprint(v)}" for n, v in before]
    body += ["    if w_diag:"] + [f"        {n} = {t}" for n, t in diag]
    body += ["    else:"] + [f"        {n} = {t}" for n, t in full]
    body += [f"    {n} = {t}" for n, t in r]
    body += [f"    {flat_index(n, cols)} = {printer.doprint(v)}" for n, v in after]
    body.append(f"    return {value}")
    args = ", ".join(["x", "u", "p", "D", "c", "W", "w_diag", "k", "dk"] + (["dy"] if with_dy else []) + ["wx", "wu"])
    return ["", "", _INLINE, f"def {name}({args}):", f'    """{doc}"""'] + body


def _dispatch(name, args, doc, branches, returns=False):
    """A kernel selecting one of several generated kernels by an integer ``kind`` (returning the
    selected kernel's value when ``returns``)."""
    lines = ["", "", _INLINE, f"def {name}(kind, {', '.join(args)}):", f'    """{doc}"""']
    for i, (kind, call) in enumerate(branches):
        lines.append(f"    {'if' if i == 0 else 'elif'} kind == {kind}:")
        lines.append(f"        {'return ' if returns else ''}{call}")
    lines += ["    else:", f"        raise ValueError('{name}: unsupported kind')"]
    return lines


def generate_source(spec: ModelSpec, spec_module: str) -> str:
    """The full text of the generated module for ``spec``."""
    spec.validate()
    sym = _Symbols(spec)
    nx, nu = sym.nx, sym.nu
    fl = spec.feedback_linearisation
    lines = [
        f'"""Numba kernels of the model {spec.name!r}: {spec.description}.',
        "",
        f"GENERATED by `python -m codegen` from {spec_module} and codegen/templates/rk4_kernels.py.in;",
        ('do not edit by hand (tests/test_codegen.py fails when this file is out of date)."""'
         if spec_module.startswith("codegen/specs/") else 'do not edit by hand: edit the spec and generate again."""'),
        "import math",
        "",
        "import numba as nb",
        "import numpy as np",
        "from numba.core import types as nb_types",
        "from numba.extending import intrinsic",
        "from numba.np.arrayobj import make_array, populate_array",
        "",
        f"NAME = {spec.name!r}",
        f"NX = {nx}",
        f"NU = {nu}",
        f"NW = {nx + nu}",
        f"NY = {nx + nu}",
        f"NH = {len(spec.path)}",
        f"NP = {len(spec.params)}",
        f"STATE_NAMES = {tuple(str(s) for s in spec.states)!r}",
        f"INPUT_NAMES = {tuple(str(s) for s in spec.inputs)!r}",
        f"PARAM_NAMES = {tuple(str(s) for s in spec.params)!r}",
        f"PARAM_DEFAULTS = {tuple(float(v) for v in spec.params.values())!r}",
        f"POSITIVE_PARAMS = {tuple(spec.positive_params)!r}",
        f"U_MIN = {tuple(float(v) for v in spec.input_bounds[0])!r}",
        f"U_MAX = {tuple(float(v) for v in spec.input_bounds[1])!r}",
        f"H_MIN = {tuple(float(v) for v in spec.path_bounds[0])!r}",
        f"H_MAX = {tuple(float(v) for v in spec.path_bounds[1])!r}",
        f"UNITS = {dict(spec.units)!r}",
        f"HAS_FEEDBACK_LINEARISATION = {fl is not None}",
    ]
    lines += _function_kernels("f", "ODE right-hand side f(x, u)", spec.rhs, sym, True)
    lines += _function_kernels("path", "Path constraints h(x)", spec.path, sym, False, fwd=True)
    quad = list(spec.states) + list(spec.inputs)
    lines += _function_kernels("_stage_output_quadratic", "Least-squares stage output y = (x, u)",
                               quad, sym, True)
    lines += _function_kernels("_terminal_output_quadratic", "Terminal output y = x",
                               list(spec.states), sym, False)
    kinds = [KIND_QUADRATIC]
    if fl is not None:
        _check_feedback_linearisation(spec)
        lines += _function_kernels("_stage_output_fl", "Stage output y = (Phi(x), v(x, u)) of (22a)",
                                   list(fl.z) + list(fl.v_of_u), sym, True)
        if list(fl.z) == list(spec.states):  # Phi = identity: the same kernels as y = x
            lines += ["", "", "# Phi(x) = x: the feedback-linearised terminal output is the quadratic one"]
            lines += [f"_terminal_output_fl{s} = _terminal_output_quadratic{s}" for s in ("", "_jac")]
        else:
            lines += _function_kernels("_terminal_output_fl", "Terminal output y = Phi(x) of (22b)",
                                       list(fl.z), sym, False)
        vsyms = [sp.Symbol(f"v[{i}]", real=True) for i in range(nu)]
        u_of_v = sp.Matrix([sp.sympify(e).xreplace(sym.subs).xreplace(dict(zip(fl.v, vsyms)))
                            for e in fl.u_of_v])
        jx, jv = u_of_v.jacobian(sym.x), u_of_v.jacobian(vsyms)
        lines += _kernel("fl_control", ["x", "v", "p", "out"],
                         "Linearising feedback u = u(x, v), (18)/(27) -> out (nu,).",
                         [(f"out[{i}]", u_of_v[i]) for i in range(nu)])
        lines += _kernel("fl_control_jac", ["x", "v", "p", "out", "dx", "dv"],
                         "u(x, v) and its Jacobians dx (nu, nx), dv (nu, nu).",
                         [(f"out[{i}]", u_of_v[i]) for i in range(nu)]
                         + [(f"dx[{i}, {j}]", jx[i, j]) for i in range(nu) for j in range(nx)]
                         + [(f"dv[{i}, {j}]", jv[i, j]) for i in range(nu) for j in range(nu)])
        a_lin, b_lin = _linear_z_system(spec)
        lines += _kernel("fl_linear", ["p", "A", "B"],
                         "Constant (A, B) of the linearised system zdot = A z + B v, (26).",
                         [(f"A[{i}, {j}]", sym([a_lin[i, j]])[0]) for i in range(nx) for j in range(nx)]
                         + [(f"B[{i}, {j}]", sym([b_lin[i, j]])[0]) for i in range(nx) for j in range(nu)])
        kinds.append(KIND_FEEDBACK_LINEARISED)
    stage = [(KIND_QUADRATIC, "_stage_output_quadratic{s}")]
    term = [(KIND_QUADRATIC, "_terminal_output_quadratic{s}")]
    if fl is not None:
        stage.append((KIND_FEEDBACK_LINEARISED, "_stage_output_fl{s}"))
        term.append((KIND_FEEDBACK_LINEARISED, "_terminal_output_fl{s}"))
    for suffix, args in (("", ["x", "u", "p", "y"]), ("_jac", ["x", "u", "p", "y", "dx", "du"])):
        lines += _dispatch(f"stage_output{suffix}", args,
                           f"Stage output{suffix} by kind (0 quadratic, 1 feedback-linearised).",
                           [(k, f"{n.format(s=suffix)}({', '.join(args)})") for k, n in stage])
    outputs = [(KIND_QUADRATIC, "quadratic", "y = (x, u)", quad)]
    if fl is not None:
        outputs.append((KIND_FEEDBACK_LINEARISED, "fl", "y = (Phi(x), v(x, u)) of (22a)", list(fl.z) + list(fl.v_of_u)))
    for suffix, with_dy in (("", False), ("_dy", True)):
        doc = ("RK4 stage at X = x with sensitivity D (nx, nw), output {out}: k (nx,) = f, dk (nx, nw) = "
               "f_x D + f_u [0 I]" + (", dy (ny, nw) = y_x D + y_u [0 I]" if with_dy else "")
               + "; wx (nx,) = 2c y_x' W y, wu (nu,) = 2c y_u' W y; returns c y' W y.  D, dk"
               + (", dy" if with_dy else "") + " flat (row-major 1-D).")
        for kind, tag, out, exprs in outputs:
            lines += _stage_kernel(f"_stage_{tag}{suffix}", doc.format(out=out), spec.rhs, exprs, sym, with_dy)
        args = ["x", "u", "p", "D", "c", "W", "w_diag", "k", "dk"] + (["dy"] if with_dy else []) + ["wx", "wu"]
        lines += _dispatch(f"stage{suffix}", args, f"RK4 stage{' with dy' if with_dy else ''} by output kind "
                           "(0 quadratic, 1 feedback-linearised); returns c y' W y.",
                           [(kind, f"_stage_{tag}{suffix}({', '.join(args)})") for kind, tag, _, _ in outputs],
                           returns=True)
    lines += _dispatch("terminal_output_jac", ["x", "p", "y", "dx"],
                       "Terminal output and its Jacobian by kind (0: x, 1: Phi(x)).",
                       [(k, f"{n.format(s='_jac')}(x, p, y, dx)") for k, n in term])
    lines += _terminal_law(fl is not None)
    lines.append("")
    lines.append(TEMPLATE.read_text())
    return "\n".join(lines).rstrip() + "\n"


def _terminal_law(has_fl: bool):
    """Kernels of the terminal feedback k(x): Kx (kind 0) or u(x, K Phi(x)) (kind 1, (19)); the
    ``_work`` form takes its scratch (NX + NU floats) from the caller."""
    lines = ["", "", _INLINE, "def terminal_law_work(kind, x, K, p, u, work):",
             '    """Terminal feedback k(x) -> u (nu,): kind 0 u = K x; kind 1 u = u(x, K Phi(x)), (19);',
             '    work (>= NX + NU,) scratch (kind 1)."""',
             "    if kind == 0:",
             "        for i in range(NU):",
             "            acc = 0.0",
             "            for j in range(NX):",
             "                acc += K[i, j] * x[j]",
             "            u[i] = acc"]
    if has_fl:
        lines += ["    elif kind == 1:",
                  "        z = work[:NX]",
                  "        _terminal_output_fl(x, p, z)",
                  "        v = work[NX:NX + NU]",
                  "        for i in range(NU):",
                  "            acc = 0.0",
                  "            for j in range(NX):",
                  "                acc += K[i, j] * z[j]",
                  "            v[i] = acc",
                  "        fl_control(x, v, p, u)"]
    lines += ["    else:", "        raise ValueError('terminal_law: unsupported kind')",
              "", "", _INLINE, "def terminal_law(kind, x, K, p, u):",
              '    """terminal_law_work with its own scratch (allocated for kind 1 only)."""',
              "    terminal_law_work(kind, x, K, p, u, np.empty(NX + NU) if kind == 1 else u)"]
    return lines


def _linear_z_system(spec: ModelSpec):
    """(A, B) of zdot = A z + B v at the origin (symbolic in the parameters)."""
    fl = spec.feedback_linearisation
    zero = {s: 0 for s in list(spec.states) + list(fl.v)}
    zdot = sp.Matrix(fl.z).jacobian(spec.states) * sp.Matrix(spec.rhs).xreplace(
        dict(zip(spec.inputs, fl.u_of_v)))
    a_lin = zdot.jacobian(spec.states).xreplace(zero)
    b_lin = zdot.jacobian(fl.v).xreplace(zero)
    return sp.simplify(a_lin), sp.simplify(b_lin)


def _check_feedback_linearisation(spec: ModelSpec) -> None:
    """Raise ValueError unless the map makes the system exactly linear and u(x, v(x, u)) = u."""
    fl = spec.feedback_linearisation
    nx, nu = len(spec.states), len(spec.inputs)
    if len(fl.z) != nx or len(fl.v) != nu or len(fl.v_of_u) != nu or len(fl.u_of_v) != nu:
        raise ValueError("feedback_linearisation: z needs nx entries; v, v_of_u, u_of_v need nu")
    a_lin, b_lin = _linear_z_system(spec)
    zdot = sp.Matrix(fl.z).jacobian(spec.states) * sp.Matrix(spec.rhs).xreplace(
        dict(zip(spec.inputs, fl.u_of_v)))
    residual = sp.simplify(zdot - a_lin * sp.Matrix(fl.z) - b_lin * sp.Matrix(fl.v))
    if residual != sp.zeros(nx, 1):
        raise ValueError(f"feedback_linearisation: zdot is not linear in (z, v): residual {residual.T}")
    roundtrip = sp.simplify(sp.Matrix(fl.u_of_v).xreplace(dict(zip(fl.v, fl.v_of_u))) - sp.Matrix(spec.inputs))
    if roundtrip != sp.zeros(nu, 1):
        raise ValueError("feedback_linearisation: u_of_v(x, v_of_u(x, u)) != u")


def load_spec(name: str) -> tuple[ModelSpec, str]:
    """The spec of a shipped model and the path of its spec module (for the header)."""
    module = importlib.import_module(f"codegen.specs.{name}")
    return module.spec(), f"codegen/specs/{name}.py"


def write_model(spec: ModelSpec, spec_module: str, out_dir: Path) -> Path:
    """Write ``<out_dir>/<spec.name>_kernels.py``; return its path."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{spec.name}_kernels.py"
    path.write_text(generate_source(spec, spec_module))
    return path
