"""A user's own model through every part: Model.from_spec (cache outside the package), models of
every shape (nh = 0, nu = 1, nx 2..8, with and without a feedback linearisation) through terminal
designs A and B, the RTI with both terminal sets, the NLP, the closed and the real-time loop,
profiling and the C export."""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from model_shapes import chain_spec
from rti_qih import Model
from rti_qih.closed_loop import simulate
from rti_qih.nlp import NLPController
from rti_qih.ocp import make_ocp
from rti_qih.polytope import inner_polytope
from rti_qih.realtime_loop import loop_summary, run_loop
from rti_qih.rti import RTIController
from rti_qih.terminal import design_A, design_B, lqr_gain

ROOT = Path(__file__).resolve().parent.parent
C_COMPILER = __import__("rti_qih.c_harness", fromlist=["compiler"]).compiler()
needs_cc = pytest.mark.skipif(C_COMPILER is None, reason="no C compiler")
#: (nx, nu, nh, feedback linearisation); each new model costs ~25 s of Numba compilation, so the
#: model with the map also runs design B (the quadratic kind), and nx = 4 is the shipped models'
SHAPES = [(2, 1, 0, True), (5, 2, 2, True), (8, 2, 1, False)]


@pytest.fixture(scope="session")
def kernel_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("kernel_cache")


def _problem(shape, cache, N=10, controller=None):
    model = Model.from_spec(chain_spec(*shape), cache_dir=cache)
    Q, R = np.eye(model.nx), np.eye(model.nu)
    if (controller or ("A" if shape[3] else "B")) == "A":
        design = design_A(model, Q, R)
    else:
        A, B = model.jacobians(np.zeros(model.nx), np.zeros(model.nu))
        K, _ = lqr_gain(A, B, Q, R)
        design = design_B(model, Q, R, -0.5 * float(np.max(np.linalg.eigvals(A + B @ K).real)))
    return make_ocp(model, design, 0.1, 0.02, N)


def _check_loop(res, ocp, x0):
    """Inputs inside U, path bounds held on the fine plant grid, the terminal level decreased."""
    assert np.all(np.isfinite(res.u)) and np.all(np.isfinite(res.x))
    assert np.all(res.u >= ocp.u_min - 1e-9) and np.all(res.u <= ocp.u_max + 1e-9)
    assert res.max_state_violation <= 1e-4
    E = ocp.terminal.level(ocp.model, np.stack([x0, res.x[-1]]))
    assert E[1] < 0.5 * E[0]


@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: f"nx{s[0]}-nu{s[1]}-nh{s[2]}-{'A' if s[3] else 'B'}")
def test_every_shape_runs_the_rti_with_both_terminal_sets_and_the_real_time_loop(shape, kernel_cache):
    ocp = _problem(shape, kernel_cache)
    model, d = ocp.model, ocp.terminal
    assert (model.nx, model.nu, model.nh, model.has_feedback_linearisation) == shape
    x0 = np.full(model.nx, 0.3)
    terminal_sets = [None] if model.nx > 5 else [None, inner_polytope(d.P, d.alpha)]  # nx = 8: polytope ~8 s
    for poly in terminal_sets:
        _check_loop(simulate(RTIController(ocp, terminal=poly), ocp, x0, 2.0), ocp, x0)
    loop = run_loop(RTIController(ocp), ocp, x0, 1.0)
    summary = loop_summary(loop, ocp)
    assert summary["samples"] == 10 and summary["inputs_finite"]
    assert (summary["state_margin"] is None) == (model.nh == 0)
    if model.has_feedback_linearisation:  # design B on the same model (its quadratic output kind)
        ocp_b = _problem(shape, kernel_cache, controller="B")
        assert ocp_b.terminal.controller == "B" and ocp_b.terminal.kind == 0
        _check_loop(simulate(RTIController(ocp_b), ocp_b, x0, 2.0), ocp_b, x0)


def test_no_path_constraints_rti_and_nlp_agree(kernel_cache):
    """nh = 0 (the start-up merit, the loop summary and the profile used to reduce over empty
    path arrays): RTI and NLP closed-loop costs within 1 %, the state converges, inputs in U."""
    ocp = _problem((2, 1, 0, True), kernel_cache, N=15)
    x0 = np.array([2.0, 1.0])
    rti = simulate(RTIController(ocp), ocp, x0, 6.0)
    nlp = simulate(NLPController(ocp), ocp, x0, 6.0)
    assert abs(rti.cost - nlp.cost) <= 0.01 * nlp.cost
    for res in (rti, nlp):
        assert np.linalg.norm(res.x[-1]) < 1e-2 * np.linalg.norm(x0)
        assert np.all(np.abs(res.u) <= 2.0 + 1e-9)
    assert np.abs(rti.u).max() > 1.99  # the input bound is active at the start: U matters


def test_profile_of_a_model_without_path_constraints(kernel_cache):
    from rti_qih.profiling import active_names, histogram_figure, profile_closed_loops, timeseries_figure

    ocp = _problem((2, 1, 0, True), kernel_cache)
    x0 = np.array([2.0, 1.0])
    prof = profile_closed_loops(ocp, lambda compiled=None: RTIController(ocp, record_capacity=50, compiled=compiled), [x0], ["a"], duration=0.5)
    js = prof.to_json()
    assert active_names(ocp.model) == ("input_u1", "terminal", "fallback")
    lp = prof.loops[0]
    assert lp.active.shape == (5, 3)
    np.testing.assert_array_equal(lp.active[:, 0], np.abs(lp.result.u[:, 0]) >= 2.0 - 1e-3 * 4.0)  # 1e-3 of U
    assert js["active_constraint_steps"]["input_u1"] == int(lp.active[:, 0].sum()) >= 1
    histogram_figure(prof), timeseries_figure(prof)


@needs_cc
@pytest.mark.parametrize("shape", [(2, 1, 0, True), (8, 2, 1, False)], ids=["nx2-nh0-A", "nx8-nh1-B"])
def test_c_export_of_a_spec_model_matches_python(shape, kernel_cache, tmp_path):
    from rti_qih.c_harness import CController, lockstep

    ocp = _problem(shape, kernel_cache)
    py = RTIController(ocp)
    c = CController(py, tmp_path / "c")
    warnings = [ln for ln in c.build_log.splitlines() if "warning:" in ln and "/osqp/" not in ln]
    assert not warnings, warnings  # the template compiles cleanly for this shape (nh = 0 included)
    out = lockstep(py, c, np.full(ocp.model.nx, 0.3), 1.0)
    assert out["max_rel_input_error"] < 1e-9
    np.testing.assert_array_equal(out["status_py"], out["status_c"])


# -- Model.from_spec -------------------------------------------------------------------------

SPEC_FILE = '''import sympy as sp
from codegen.spec import ModelSpec

def spec():
    x, u = sp.symbols("x1 u1", real=True)
    k = sp.Symbol("k", positive=True)
    return ModelSpec(name="leaky", description="leaky integrator", states=[x], inputs=[u],
                     params={k: %s}, rhs=[-k * x + u], input_bounds=([-1.0], [1.0]))
'''


def _tree(root: Path) -> dict:
    return {str(p): (p.stat().st_size, p.stat().st_mtime_ns) for p in root.rglob("*") if p.is_file()}


def test_from_spec_file_writes_nothing_into_the_package_and_caches(tmp_path, monkeypatch):
    spec_path = tmp_path / "user" / "leaky_spec.py"
    spec_path.parent.mkdir()
    spec_path.write_text(SPEC_FILE % "2.0")
    cache = tmp_path / "cache"
    monkeypatch.chdir(spec_path.parent)
    monkeypatch.setenv("RTI_QIH_CACHE_DIR", str(cache))
    before = {name: _tree(ROOT / name) for name in ("rti_qih", "codegen")}
    model = Model.from_spec("leaky_spec.py", k=3.0)  # relative to the current folder, cache from the environment
    np.testing.assert_allclose(model.f([0.5], [0.25]), [-3.0 * 0.5 + 0.25])
    assert {name: _tree(ROOT / name) for name in ("rti_qih", "codegen")} == before
    generated = list(cache.glob("leaky-*/leaky_kernels.py"))
    assert len(generated) == 1
    stamp = generated[0].stat().st_mtime_ns
    assert Model.from_spec(spec_path).kernels is model.kernels  # a hit: the same module, not regenerated
    assert generated[0].stat().st_mtime_ns == stamp
    assert model.symbolic_spec().name == "leaky"
    spec_path.write_text(SPEC_FILE % "4.0")  # an edited spec is a new key
    with pytest.raises(ValueError, match="changed since"):
        model.symbolic_spec()
    assert Model.from_spec(spec_path).params == {"k": 4.0}
    assert len(list(cache.glob("leaky-*/leaky_kernels.py"))) == 2


def test_a_cached_spec_file_loads_without_sympy(tmp_path):
    spec_path = tmp_path / "leaky_spec.py"
    spec_path.write_text(SPEC_FILE % "2.0")
    Model.from_spec(spec_path, cache_dir=tmp_path / "cache")
    code = ("import sys; from rti_qih import Model; "
            f"m = Model.from_spec({str(spec_path)!r}, cache_dir={str(tmp_path / 'cache')!r}); "
            "print(m.nx, 'sympy' in sys.modules)")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=tmp_path,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["1", "False"]


def test_default_cache_folder_follows_the_platform_and_the_environment(monkeypatch, tmp_path):
    from codegen.kernel_cache import default_cache_dir

    monkeypatch.setenv("RTI_QIH_CACHE_DIR", str(tmp_path / "mine"))
    assert default_cache_dir() == tmp_path / "mine"
    monkeypatch.delenv("RTI_QIH_CACHE_DIR")
    if sys.platform.startswith("linux"):
        monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
        assert default_cache_dir() == tmp_path / "xdg" / "rti_qih"
    assert ROOT not in default_cache_dir().parents and default_cache_dir().name == "rti_qih"


@pytest.mark.parametrize("bad, match", [("missing.py", "existing .py file"), ("not_python.txt", "existing .py file"),
                                         (42, "ModelSpec or the path")])
def test_from_spec_rejects_what_is_not_a_spec(bad, match, tmp_path):
    (tmp_path / "not_python.txt").write_text("x")
    arg = bad if not isinstance(bad, str) else tmp_path / bad
    with pytest.raises((TypeError, ValueError), match=match):
        Model.from_spec(arg, cache_dir=tmp_path)


def test_from_spec_file_without_spec_function(tmp_path):
    path = tmp_path / "empty_spec.py"
    path.write_text("x = 1\n")
    with pytest.raises(ValueError, match="defines no function spec"):
        Model.from_spec(path, cache_dir=tmp_path / "cache")


def test_codegen_command_line_writes_a_spec_file_module(tmp_path):
    spec_path = tmp_path / "leaky_spec.py"
    spec_path.write_text(SPEC_FILE % "2.0")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-m", "codegen", str(spec_path), "--out", str(tmp_path / "gen")],
                         capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    from codegen import generate_source
    from codegen.kernel_cache import load_spec_file

    written = (tmp_path / "gen" / "leaky_kernels.py").read_text()
    assert written == generate_source(load_spec_file(spec_path), "leaky_spec.py")
    # the written module is a working model: f = -k x + u and its Jacobians in closed form (k = 2)
    import importlib.util

    loader = importlib.util.spec_from_file_location("leaky_kernels_written", tmp_path / "gen" / "leaky_kernels.py")
    module = importlib.util.module_from_spec(loader)
    loader.loader.exec_module(module)
    model = Model(module)
    np.testing.assert_allclose(model.f([0.5], [0.25]), [-2.0 * 0.5 + 0.25], rtol=1e-15)
    A, B = model.jacobians(np.array([0.5]), np.array([0.25]))
    np.testing.assert_allclose(A, [[-2.0]], rtol=1e-15)
    np.testing.assert_allclose(B, [[1.0]], rtol=1e-15)


def test_export_c_of_a_model_from_a_module_on_disk_needs_its_spec(tmp_path):
    import importlib.util

    from codegen import write_model
    from codegen.c_export import export_c, model_source
    from codegen.kernel_cache import load_spec_file

    spec_path = tmp_path / "leaky_spec.py"
    spec_path.write_text(SPEC_FILE % "2.0")
    spec = load_spec_file(spec_path)
    path = write_model(spec, "leaky_spec.py", tmp_path / "gen")
    loader = importlib.util.spec_from_file_location("leaky_kernels_on_disk", path)
    module = importlib.util.module_from_spec(loader)
    loader.loader.exec_module(module)
    model = Model(module)
    ocp = make_ocp(model, design_B(model, np.eye(1), np.eye(1), 1.0), 0.1, 0.02, 5)
    ctrl = RTIController(ocp)
    with pytest.raises(ValueError, match="its spec is unknown"):
        export_c(ctrl, tmp_path / "c")
    export_c(ctrl, tmp_path / "c", spec=spec)
    assert (tmp_path / "c" / "rti_model.h").read_text() == model_source(spec, ctrl.kind)
