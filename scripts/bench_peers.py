"""Side-by-side latency of this project's RTI and acados' RTI on the same problem, plant and machine.

The problem is the robot example's controller A in its real-time configuration (N = 5 intervals of
delta = 0.2 s, RK4 with M = 10 steps, Gauss-Newton, the feedback-linearised stage cost, E = x'Px with
the hard terminal constraint E <= alpha, |u| bounds, the phi bound), written for acados from the
project's own OCP and model specification (the dynamics and cost outputs are the specification's
expressions, evaluated with CasADi), so both controllers solve the same problem; acados puts the
stage cost and the path bound at the nodes (a path function that is a state becomes one of its
simple bounds), this project integrates the cost and checks the path on the integration grid
(soft, exact penalty).

Two long-lived worker processes (this project: the running python; acados: ``--acados-python``, a
CPython with acados_template, casadi and ACADOS_SOURCE_DIR set) take turns round by round (the first
round of each is a warm-up).  A round runs the four Table 1 closed loops of 50 samples with every
variant, on one NumPy plant (RK4, 100 steps per sample, of the specification's dynamics), timed at
the same boundary: state in, input out (``step``), or feedback alone and preparation (``split``).
Variants: acados FC-HPIPM, PC-HPIPM (SPEED_ABS), FC-qpOASES (SQP_RTI, Cython interface; split:
rti_phase 2 then 1); this project's RTIController default (fine polytope) and with the linearised-ellipsoid
terminal row, each with and without presolve; with ``--c`` the
exported C controller through rti_qih.c_harness.CController, and its timing main ``rti_bench``
(pure C, clock_gettime) against acados' own ``time_tot`` per step.

Prints a table and one JSON object (per-variant percentiles [us] and the ratios project / best
acados, measured in this run).  Without an acados python only the project's variants are timed.

    python scripts/bench_peers.py [--rounds 4] [--acados-python /path/to/python] [--c] [--out peers.json]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time

import numpy as np

NSTEPS, PLANT_SUBSTEPS = 50, 100
ACADOS_VARIANTS = (("acados FC-HPIPM", "FULL_CONDENSING_HPIPM", None),
                   ("acados PC-HPIPM SPEED_ABS", "PARTIAL_CONDENSING_HPIPM", "SPEED_ABS"),
                   ("acados FC-qpOASES", "FULL_CONDENSING_QPOASES", None))
_MATH = ("sin", "cos", "tan", "exp", "log", "sqrt", "tanh", "atan", "asin", "acos")


# -- the problem, as data both interpreters read ---------------------------------------------
def _expressions(spec) -> dict:
    """The specification's dynamics, cost outputs (z = Phi(x), v = v(x, u)) and path functions as
    text, with the names they use and the parameter values."""
    import sympy as sp
    x, u = spec.states, spec.inputs
    fl = spec.feedback_linearisation
    v_of_u = [sp.sympify(e) for e in fl.v_of_u]
    return {"rhs": [str(e) for e in spec.rhs], "z": [str(e) for e in fl.z], "v": [str(e) for e in v_of_u],
            "path": [str(e) for e in spec.path], "states": [str(s) for s in x], "inputs": [str(s) for s in u],
            "params": {str(k): float(v) for k, v in spec.params.items()}}


def make_problem() -> dict:
    """The robot example's OCP (A, realtime) as plain data both interpreters read: dimensions,
    weights, bounds, the Table 1 initial states and :func:`_expressions`."""
    from codegen.generate import load_spec
    from rti_qih.models import robot_arm_cart
    from rti_qih.robot_example import robot_problem

    ocp = robot_problem("A", "realtime")
    spec, _ = load_spec(ocp.model.name)
    t = ocp.terminal
    return {**_expressions(spec), "N": ocp.N, "M": ocp.M, "delta": ocp.delta, "W": ocp.W.tolist(),
            "P": t.P.tolist(), "alpha": float(t.alpha), "u_min": ocp.u_min.tolist(), "u_max": ocp.u_max.tolist(),
            "h_min": ocp.h_min.tolist(), "h_max": ocp.h_max.tolist(),
            "states0": robot_arm_cart.table1_states().tolist()}


def plant_function(problem: dict):
    """x_next = plant(x, u): RK4 with PLANT_SUBSTEPS steps per sample of the specification's
    dynamics (NumPy, the same arithmetic in both workers)."""
    code = compile("[" + ", ".join(problem["rhs"]) + "]", "rhs", "eval")
    names = {n: getattr(np, n) for n in _MATH}
    names.update(problem["params"])

    def f(x, u):
        env = dict(names)
        env.update(zip(problem["states"], x))
        env.update(zip(problem["inputs"], u))
        return np.array(eval(code, env))  # the specification's own expressions

    hp = problem["delta"] / PLANT_SUBSTEPS

    def plant(x, u):
        u = np.clip(u, problem["u_min"], problem["u_max"])
        for _ in range(PLANT_SUBSTEPS):
            k1 = f(x, u)
            k2 = f(x + 0.5 * hp * k1, u)
            k3 = f(x + 0.5 * hp * k2, u)
            k4 = f(x + hp * k3, u)
            x = x + (hp / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        return x

    return plant


# -- workers ----------------------------------------------------------------------------------
def _serve(variants: dict, problem: dict, extra=None) -> None:
    """Worker loop: 'go' runs every variant over the Table 1 loops and prints one JSON line."""
    plant = plant_function(problem)
    print("ready", flush=True)
    for line in sys.stdin:
        if line.strip() != "go":
            break
        out = {}
        for name, (reset, step, feedback, prepare, internal) in variants.items():
            for split in (False, True):
                lat, prep, inner = [], [], []
                for x0 in problem["states0"]:
                    x = np.array(x0)
                    reset(x)
                    if split:
                        prepare()
                    for _ in range(NSTEPS):
                        if split:
                            t0 = time.perf_counter_ns()
                            u = feedback(x)
                            t1 = time.perf_counter_ns()
                            prepare()
                            t2 = time.perf_counter_ns()
                            prep.append((t2 - t1) / 1e3)
                        else:
                            t0 = time.perf_counter_ns()
                            u = step(x)
                            t1 = time.perf_counter_ns()
                            if internal is not None:
                                inner.append(internal())
                        lat.append((t1 - t0) / 1e3)
                        x = plant(x, u)
                out[f"{name} {'split' if split else 'step'}"] = {"lat": lat, "prep": prep, "internal": inner}
        if extra is not None:
            out.update(extra())
        print(json.dumps(out), flush=True)


def rti_worker(problem: dict, with_c: bool) -> None:
    from rti_qih.robot_example import robot_problem
    from rti_qih.rti import RTIController

    ocp = robot_problem("A", "realtime")
    ctrls = {"rti_qih default": RTIController(ocp), "rti_qih presolve": RTIController(ocp, presolve=True),
             "rti_qih ellipsoid": RTIController(ocp, terminal="ellipsoid"),
             "rti_qih ellipsoid presolve": RTIController(ocp, terminal="ellipsoid", presolve=True)}
    extra = None
    if with_c:
        from rti_qih.c_harness import CController, build

        ctrls["rti_qih C"] = CController(RTIController(ocp))
        ctrls["rti_qih C presolve"] = CController(RTIController(ocp, presolve=True))
        c = ctrls["rti_qih C"]
        build(c.folder, targets=("all",))
        plans = os.path.join(str(c.folder), "plans.txt")
        ref = RTIController(ocp)
        with open(plans, "w") as fp:
            for x0 in problem["states0"]:
                ref.reset(np.array(x0))
                s = ref.warm_state()
                nums = [*x0, *s["xs"].ravel(), *s["us"].ravel(), *s["y"].ravel(), s["mu"], s["rho"]]
                fp.write(" ".join(repr(float(v)) for v in nums) + "\n")

        def extra():
            run = subprocess.run([str(c.folder / "rti_bench"), str(NSTEPS), "200", plans], capture_output=True,
                                 text=True, check=True)
            main = json.loads(run.stdout)
            total = (np.array(main["prepare_ns"]) + np.array(main["feedback_ns"])) / 1e3
            return {"rti_qih C rti_bench (pure C)": {"lat": total.tolist(), "prep": [], "internal": []}}

    variants = {name: (c.reset, c.step, c.feedback, c.prepare, None) for name, c in ctrls.items()}
    _serve(variants, problem, extra)


def acados_worker(problem: dict) -> None:
    import ctypes

    import casadi as ca
    try:
        from acados_template import AcadosModel, AcadosOcp, AcadosOcpSolver
    except ImportError:  # the comma-deps-acados wheel ships it inside the acados package
        from acados.acados_template import AcadosModel, AcadosOcp, AcadosOcpSolver
    os.environ["PATH"] = os.path.dirname(sys.executable) + os.pathsep + os.environ.get("PATH", "")  # cython
    libdir = os.path.join(os.environ["ACADOS_SOURCE_DIR"], "lib")
    for stem in ("libblasfeo", "libhpipm", "libqpOASES_e", "libacados"):  # the generated solvers link to these
        libs = sorted(f for f in os.listdir(libdir) if f.startswith(stem + ".so"))
        if libs:
            ctypes.CDLL(os.path.join(libdir, libs[-1]), mode=ctypes.RTLD_GLOBAL)

    nx, nu = len(problem["states"]), len(problem["inputs"])
    x, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
    env = {n: getattr(ca, n) for n in _MATH}
    env.update(problem["params"])
    env.update({name: x[i] for i, name in enumerate(problem["states"])})
    env.update({name: u[i] for i, name in enumerate(problem["inputs"])})

    def expr(texts):
        return ca.vertcat(*[eval(t, env) for t in texts])  # the specification's own expressions

    z, v = expr(problem["z"]), expr(problem["v"])
    P, W = np.array(problem["P"]), np.array(problem["W"])
    build_dir = tempfile.mkdtemp(prefix="bench_peers_acados_")
    solvers = {}
    for i, (name, qp_solver, hpipm_mode) in enumerate(ACADOS_VARIANTS):
        model = AcadosModel()
        model.name = f"peers{i}"
        model.x, model.u = x, u
        model.f_expl_expr = expr(problem["rhs"])
        model.cost_y_expr = ca.vertcat(z, v)   # F = y'Wy, (22a)
        model.cost_y_expr_e = z                # E = z'Pz, (22b)
        bounds = [problem["states"].index(h) for h in problem["path"] if h in problem["states"]]
        if len(bounds) < len(problem["path"]):
            model.con_h_expr = expr(problem["path"])
        model.con_h_expr_e = ca.mtimes([z.T, P, z])
        ocp = AcadosOcp()
        ocp.model = model
        if hasattr(ocp.solver_options, "N_horizon"):
            ocp.solver_options.N_horizon = problem["N"]
        else:
            ocp.dims.N = problem["N"]
        ocp.cost.cost_type = ocp.cost.cost_type_e = "NONLINEAR_LS"
        ocp.cost.W, ocp.cost.W_e = 2 * W, 2 * P  # acados' 1/2 |y|^2_W
        ocp.cost.yref, ocp.cost.yref_e = np.zeros(W.shape[0]), np.zeros(nx)
        c = ocp.constraints
        c.x0 = np.array(problem["states0"][0])
        c.idxbu, c.lbu, c.ubu = np.arange(nu), np.array(problem["u_min"]), np.array(problem["u_max"])
        if len(bounds) == len(problem["path"]):  # path functions that are states: acados' simple bounds
            c.idxbx = c.idxbx_e = np.array(bounds)
            c.lbx = c.lbx_e = np.array(problem["h_min"])
            c.ubx = c.ubx_e = np.array(problem["h_max"])
        else:
            c.lh, c.uh = np.array(problem["h_min"]), np.array(problem["h_max"])
        c.lh_e, c.uh_e = np.array([-1e3]), np.array([problem["alpha"]])  # E >= 0: the lower side never binds
        o = ocp.solver_options
        o.tf = problem["N"] * problem["delta"]
        o.qp_solver = qp_solver
        if hpipm_mode is not None:
            o.hpipm_mode = hpipm_mode
        o.hessian_approx = "GAUSS_NEWTON"
        o.integrator_type = "ERK"
        o.sim_method_num_stages, o.sim_method_num_steps = 4, problem["M"]
        o.nlp_solver_type = "SQP_RTI"
        o.print_level = 0
        ocp.code_export_directory = os.path.join(build_dir, f"c_{i}")
        json_file = os.path.join(build_dir, f"ocp_{i}.json")
        cwd = os.getcwd()
        os.chdir(build_dir)
        try:
            AcadosOcpSolver.generate(ocp, json_file=json_file)
            AcadosOcpSolver.build(ocp.code_export_directory, with_cython=True, verbose=False)
        finally:
            os.chdir(cwd)
        solvers[name] = _cython_solver(ocp.code_export_directory, model.name, problem["N"])
    N = problem["N"]

    def make(s):
        def reset(x0):
            s.reset()
            for k in range(N + 1):
                s.set(k, "x", x0)
            for k in range(N):
                s.set(k, "u", np.zeros(nu))
            s.options_set("rti_phase", 0)

        def embed(xm):
            s.set(0, "lbx", xm)
            s.set(0, "ubx", xm)

        def step(xm):
            embed(xm)
            s.solve()
            return s.get(0, "u")

        def feedback(xm):
            embed(xm)
            s.options_set("rti_phase", 2)
            s.solve()
            return s.get(0, "u")

        def prepare():
            s.options_set("rti_phase", 1)
            s.solve()

        def internal():
            return float(np.ravel(s.get_stats("time_tot"))[0]) * 1e6

        return reset, step, feedback, prepare, internal

    _serve({name: make(s) for name, s in solvers.items()}, problem)


def _cython_solver(folder: str, model_name: str, N: int):
    """The Cython interface of a built acados solver (its extension module loaded from the folder)."""
    import ctypes
    import importlib.util

    ctypes.CDLL(os.path.join(folder, f"libacados_ocp_solver_{model_name}.so"), mode=ctypes.RTLD_GLOBAL)
    so = next(f for f in os.listdir(folder) if f.startswith("acados_ocp_solver_pyx") and f.endswith(".so"))
    spec = importlib.util.spec_from_file_location("acados_ocp_solver_pyx", os.path.join(folder, so))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.AcadosOcpSolverCython(model_name, "SQP_RTI", N)


# -- driver -----------------------------------------------------------------------------------
def _start(cmd):
    p = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    for line in p.stdout:  # acados prints its build output on stdout
        if line.strip() == "ready":
            return p
    raise SystemExit(f"bench_peers: the worker {cmd[-3:]} did not start (see its output above)")


def _result(p):
    for line in p.stdout:
        if line.startswith("{"):
            return json.loads(line)
    raise SystemExit("bench_peers: a worker stopped")


def summarise(acc: dict) -> tuple[dict, dict]:
    summary = {}
    for k, v in acc.items():
        lat = np.array(v["lat"])
        s = {"p50": float(np.median(lat)), "p90": float(np.percentile(lat, 90)), "p99": float(np.percentile(lat, 99)),
             "max": float(lat.max()), "n": int(lat.size)}
        if v["prep"]:
            s["prep_p50"] = float(np.median(v["prep"]))
        if v["internal"]:
            s["internal_p50"] = float(np.median(v["internal"]))
        summary[k] = s
    ratios = {}
    acados = {k: s for k, s in summary.items() if k.startswith("acados")}
    if acados:
        best = {m: min(s[m] for k, s in acados.items() if k.endswith(" step")) for m in ("p50", "p99")}
        best_fb = min(s["p50"] for k, s in acados.items() if k.endswith(" split"))
        ratios = {"step_p50 default / best acados": summary["rti_qih default step"]["p50"] / best["p50"],
                  "step_p99 default / best acados": summary["rti_qih default step"]["p99"] / best["p99"],
                  "feedback_p50 default / best acados": summary["rti_qih default split"]["p50"] / best_fb,
                  "feedback_p50 presolve / best acados": summary["rti_qih presolve split"]["p50"] / best_fb,
                  "step_p50 ellipsoid / best acados": summary["rti_qih ellipsoid step"]["p50"] / best["p50"],
                  "step_p99 ellipsoid / best acados": summary["rti_qih ellipsoid step"]["p99"] / best["p99"],
                  "feedback_p50 ellipsoid / best acados": summary["rti_qih ellipsoid split"]["p50"] / best_fb,
                  "feedback_p50 ellipsoid presolve / best acados":
                      summary["rti_qih ellipsoid presolve split"]["p50"] / best_fb}
        if "rti_qih C step" in summary:
            ratios["C step_p50 (CController) / best acados"] = summary["rti_qih C step"]["p50"] / best["p50"]
        if "rti_qih C rti_bench (pure C)" in summary:
            pure = summary["rti_qih C rti_bench (pure C)"]["p50"]
            ratios["C rti_bench step_p50 / best acados time_tot p50"] = pure / min(
                s["internal_p50"] for k, s in acados.items() if k.endswith(" step"))
    return summary, ratios


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=4, help="timed rounds per worker (after one warm-up round)")
    ap.add_argument("--acados-python", help="a python with acados_template and casadi (ACADOS_SOURCE_DIR set)")
    ap.add_argument("--c", action="store_true", help="also the exported C controller (needs a C compiler)")
    ap.add_argument("--out", help="also write the JSON to this file")
    ap.add_argument("--worker", choices=("rti", "acados"), help=argparse.SUPPRESS)
    ap.add_argument("--problem", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        with open(args.problem) as fp:
            problem = json.load(fp)
        rti_worker(problem, args.c) if args.worker == "rti" else acados_worker(problem)
        return
    problem = make_problem()
    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as fp:
        json.dump(problem, fp)
    here = os.path.abspath(__file__)
    env_note = None
    workers = [_start([sys.executable, here, "--worker", "rti", "--problem", fp.name] + (["--c"] if args.c else []))]
    if args.acados_python:
        workers.append(_start([args.acados_python, here, "--worker", "acados", "--problem", fp.name]))
    else:
        env_note = "no --acados-python: the project's variants only"
    acc = {}
    for r in range(args.rounds + 1):
        for w in (workers if r % 2 == 0 else workers[::-1]):  # interleaved, alternating order
            w.stdin.write("go\n")
            w.stdin.flush()
            res = _result(w)
            if r == 0:
                continue  # warm-up
            for k, v in res.items():
                a = acc.setdefault(k, {"lat": [], "prep": [], "internal": []})
                for key in a:
                    a[key] += v[key]
    for w in workers:
        w.stdin.write("stop\n")
        w.stdin.flush()
        w.wait()
    os.unlink(fp.name)
    summary, ratios = summarise(acc)
    print(f"{'variant':42s} {'p50':>8s} {'p90':>8s} {'p99':>8s} {'max':>8s} {'prep50':>8s} {'inner50':>8s}")
    for k, s in summary.items():
        print(f"{k:42s} {s['p50']:8.1f} {s['p90']:8.1f} {s['p99']:8.1f} {s['max']:8.0f} "
              f"{s.get('prep_p50', float('nan')):8.1f} {s.get('internal_p50', float('nan')):8.1f}")
    out = {"machine": {"processor": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
                       "load_average": os.getloadavg()},
           "rounds": args.rounds, "note": env_note, "summary_us": summary, "ratios": ratios}
    print(json.dumps(out))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
