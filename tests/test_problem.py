"""Problem files (rti_qih/problem.py, docs/problem-files.md): the shipped robot files give exactly
robot_problem's OCPs and closed loops; a user's file reaches the model, the design, the OCP and the
RTI options; every bad file is one ProblemFileError line naming the key."""
import dataclasses
import pickle
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla

from rti_qih.closed_loop import simulate
from rti_qih.models import robot_arm_cart
from rti_qih.ocp import CONFIGURATIONS
from rti_qih.options import RTIOptions
from rti_qih.problem import Problem, ProblemFileError, ProblemHorizon, shipped
from rti_qih.robot_example import robot_problem
from rti_qih.rti import RTIController

FILES = Path(__file__).resolve().parent / "problem_files"
PENDULUM = FILES / "damped_pendulum.toml"
ROBOT_FILES = [(c, cfg) for c in "AB" for cfg in ("realtime", "paper")]


@pytest.fixture(scope="session", autouse=True)
def kernel_cache(tmp_path_factory):
    """The spec files' kernels in a folder of this test session (not the user's cache)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RTI_QIH_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "problem_kernels"))  # shared by both modules
        yield


def assert_same_ocp(a, b):
    """Every field of two OCPs equal: the model (name, parameters), the terminal design's numbers,
    and every grid, bound and weight exactly."""
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name == "model":
            assert x.name == y.name and np.array_equal(x.p, y.p)
        elif f.name == "terminal":
            assert (x.controller, int(x.kind), x.kappa) == (y.controller, int(y.kind), y.kappa)
            for key in ("Q", "R", "K", "P", "alpha"):
                np.testing.assert_array_equal(getattr(x, key), getattr(y, key), err_msg=key)
        else:
            np.testing.assert_array_equal(x, y, err_msg=f.name)


# -- the robot's shipped files ------------------------------------------------------------------
@pytest.mark.parametrize("controller, config", ROBOT_FILES)
def test_shipped_robot_files_are_robot_problem(controller, config):
    p = Problem.load(shipped(f"robot_{controller}_{config}"))
    assert_same_ocp(p.ocp, robot_problem(controller, config))
    assert (p.controller, p.config, p.duration) == (controller, config, 10.0)
    assert p.ocp.delta == CONFIGURATIONS[config]["delta"] and p.ocp.horizon == pytest.approx(
        CONFIGURATIONS[config]["horizon"][controller])
    assert p.options == RTIOptions()
    # the named states are Table 1's, exactly, and show as Table 1 gives them (phi in degrees, r)
    np.testing.assert_array_equal(np.array(list(p.states.values())), robot_arm_cart.table1_states())
    np.testing.assert_allclose(p.display.states(np.array(list(p.states.values()))),
                               np.array(robot_arm_cart.TABLE1_STATES), rtol=0, atol=1e-12)
    x = np.array([0.3, -1.0, 0.2, 0.5])
    np.testing.assert_allclose(p.display.states(x), robot_arm_cart.to_physical(x), rtol=0, atol=1e-12)
    assert p.display.state_labels()[0] == "phi [deg]" and p.display.input_labels() == ["T1 [Nm]", "T2 [N]"]


@pytest.mark.parametrize("controller", ["A", "B"])
def test_shipped_robot_file_gives_robot_problem_closed_loop_inputs(controller):
    """The same inputs, bit for bit, from the file's OCP and options as from robot_problem's."""
    p = Problem.load(shipped(f"robot_{controller}_realtime"))
    ocp = robot_problem(controller, "realtime")
    x0 = robot_arm_cart.to_deviation([240.0, 1.0, 1.0, 1.0])
    a = simulate(RTIController(p.ocp, p.options), p.ocp, x0, 2.0)
    b = simulate(RTIController(ocp), ocp, x0, 2.0)
    np.testing.assert_array_equal(a.u, b.u)
    assert np.abs(a.u).max() > 1.0  # a loop that does something


def test_shipped_names():
    assert shipped("robot_B_paper").name == "robot_B_paper.toml"
    with pytest.raises(ValueError, match="robot_A_realtime"):
        shipped("robot_C_paper")


# -- a user's file ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def pendulum():
    return Problem.load(PENDULUM)


def test_user_file_reaches_model_design_ocp_and_options(pendulum):
    """Every table of tests/problem_files/damped_pendulum.toml, against the file's numbers and an
    independent design B: the pendulum's Jacobians at the origin by hand (A = [[0, 1], [-a, -c]],
    B = [[0], [b]]), the LQR gain from SciPy's Riccati solver, P from the kappa-shifted Lyapunov
    equation."""
    p, ocp = pendulum, pendulum.ocp
    model = ocp.model
    assert (model.name, model.nx, model.nu, model.nh) == ("damped_pendulum", 2, 1, 0)
    assert model.params == {"a": 1.0, "b": 1.0, "c": 0.2}  # c overridden, a and b the spec's
    assert (ocp.delta, ocp.h, ocp.N, ocp.M) == (0.1, 0.02, 10, 5)
    np.testing.assert_array_equal(ocp.u_min, [-1.5])  # the file's, not the spec's +-2
    np.testing.assert_array_equal(ocp.u_max, [1.5])
    d = ocp.terminal
    assert (d.controller, d.kappa) == ("B", 0.3)
    Q, R = np.diag([1.0, 0.5]), np.array([[0.1]])
    np.testing.assert_array_equal(d.Q, Q)
    np.testing.assert_array_equal(d.R, R)
    A, B = np.array([[0.0, 1.0], [-1.0, -0.2]]), np.array([[0.0], [1.0]])
    X = sla.solve_continuous_are(A, B, Q, R)
    K = -np.linalg.solve(R, B.T @ X)
    np.testing.assert_allclose(d.K, K, rtol=1e-9)
    AK = A + B @ K + 0.3 * np.eye(2)
    P = sla.solve_continuous_lyapunov(AK.T, -(Q + K.T @ R @ K))
    np.testing.assert_allclose(d.P, P, rtol=1e-9)
    assert 0.0 < d.alpha < np.inf
    # the design's level respects the file's input bound: K x stays in |u| <= 1.5 on Omega, and
    # the bound is what limits it (the largest |K x| on the ellipsoid is sqrt(alpha K P^-1 K'))
    reach = np.sqrt(d.alpha * (K @ np.linalg.solve(P, K.T))[0, 0])
    assert reach <= 1.5 * (1 + 1e-6)
    assert p.options == RTIOptions(presolve=True, carried=4)
    assert list(p.states) == ["left", "swing"]
    np.testing.assert_array_equal(p.states["swing"], [-0.5, 1.0])
    assert (p.duration, p.controller, p.config) == (2.0, "B", "pendulum")
    assert p.display.state_labels() == ["x1 [rad]", "x2 [rad/s]"] and p.display.input_labels() == ["u1 [N m]"]


def test_spec_path_relative_to_the_file_or_absolute(tmp_path, pendulum):
    """The same spec by an absolute path from another folder: the same OCP."""
    text = PENDULUM.read_text().replace('spec = "damped_pendulum.py"', f'spec = "{FILES / "damped_pendulum.py"}"')
    assert_same_ocp(Problem.load(_write(tmp_path, text)).ocp, pendulum.ocp)
    with pytest.raises(ProblemFileError, match="model.spec: expected an existing .py file"):
        Problem.load(_write(tmp_path, PENDULUM.read_text()))  # relative to tmp_path: not there


def _write(folder: Path, text: str, name: str = "p.toml") -> Path:
    path = folder / name
    path.write_text(text)
    return path


#: A valid file of the shipped Chen-Allgower model (nx = 2, nu = 1, nh = 0), the base of the bad files.
BASE = """\
[model]
name = "chen_allgower"

[design]
controller = "B"
kappa = 0.95
Q = [0.5, 0.5]
R = [1.0]

[ocp]
delta = 0.1
h = 0.02
horizon = 1.0
"""


def test_full_matrices_and_rti_tables(tmp_path):
    """Q as a full matrix gives the design of its diagonal form; [rti] keys are RTIOptions fields by
    name (a table for the OSQP settings); [display] names and the shown view; an explicit alpha."""
    diag = Problem.load(_write(tmp_path, BASE, "diag.toml"))
    full = Problem.load(_write(tmp_path, BASE.replace("Q = [0.5, 0.5]", "Q = [[0.5, 0.0], [0.0, 0.5]]")
                               .replace("R = [1.0]", "R = [[1.0]]") + """
[rti]
terminal = "ellipsoid"
record_capacity = 500
rehearsal_steps = 0
startup_tol = 1e-6
osqp_settings = { max_iter = 77, eps_abs = 1e-5 }

[display]
state_names = ["p", "q"]
input_units = ["V"]
scale = [2.0, 1.0]
offset = [1.0, 0.0]
""", "full.toml"))
    assert_same_ocp(full.ocp, diag.ocp)
    assert full.options == RTIOptions(terminal="ellipsoid", record_capacity=500, rehearsal_steps=0, startup_tol=1e-6,
                                      osqp_settings={"max_iter": 77, "eps_abs": 1e-5})
    assert full.display.state_labels() == ["p", "q"] and full.display.input_labels() == ["u1 [V]"]
    np.testing.assert_array_equal(full.display.states([1.0, 3.0]), [3.0, 3.0])
    fixed = Problem.load(_write(tmp_path, BASE.replace("kappa = 0.95", "kappa = 0.95\nalpha = 0.5"), "alpha.toml"))
    assert fixed.ocp.terminal.alpha == 0.5
    np.testing.assert_array_equal(fixed.ocp.terminal.P, diag.ocp.terminal.P)
    # the terminal ingredients of the Chen-Allgower paper (K, P to its 4 printed digits)
    np.testing.assert_allclose(diag.ocp.terminal.K, [[-2.118, -2.118]], atol=6e-4)
    np.testing.assert_allclose(diag.ocp.terminal.P, [[16.5926, 11.5926], [11.5926, 16.5926]], atol=6e-5)


def test_every_rti_options_field_is_a_key(tmp_path):
    """Every field of RTIOptions is accepted under its own name with a value other than its default,
    so a new field needs no edit of the reader."""
    special = {"terminal": '"ellipsoid"', "path_rows": '"all"', "osqp_backend": '"wheel"', "compiled": "false",
               "startup_retry_rho": "[2.0]"}
    for f in dataclasses.fields(RTIOptions):
        default = getattr(RTIOptions(), f.name)
        if f.name in special:
            text = special[f.name]
        elif isinstance(default, bool):
            text = "true"
        elif isinstance(default, float) or f.name == "polytope_level":
            text = "0.5"
        elif default is None or isinstance(default, int):
            text = "4"
        else:  # the OSQP settings' mappings
            text = "{ max_iter = 9 }"
        p = Problem.load(_write(tmp_path, BASE + f"\n[rti]\n{f.name} = {text}\n"))
        assert getattr(p.options, f.name) != default, f.name


def test_horizon_factory_is_the_file_with_another_horizon(pendulum):
    f = ProblemHorizon(str(PENDULUM))
    assert pickle.loads(pickle.dumps(f)) == f
    ocp = f(0.5)
    assert ocp.N == 5
    assert_same_ocp(dataclasses.replace(ocp, N=10), pendulum.ocp)
    with pytest.raises(ValueError, match="horizon: expected a positive multiple of delta = 0.1"):
        pendulum.with_horizon(0.25)


def test_states_by_name_or_numbers(pendulum):
    np.testing.assert_array_equal(pendulum.state("left"), [0.8, 0.0])
    np.testing.assert_array_equal(pendulum.state("-0.5, 2"), [-0.5, 2.0])
    for text, fragment in (("right", "a state name of damped_pendulum.toml (left, swing)"),
                           ("1,2,3", "expected 2 comma-separated finite numbers"), ("1,nan", "finite")):
        with pytest.raises(ValueError, match=r"^x0: ") as exc:
            pendulum.state(text)
        assert fragment in str(exc.value)


#: (edit of BASE, fragment of the one-line message): the key and what was expected.
BAD_FILES = [
    (lambda t: t.replace("[design]\n", "[desing]\n"), "p.toml: desing: expected one of the keys"),
    (lambda t: t.split("[design]")[0], "p.toml: [design]: expected a table (missing)"),
    (lambda t: t.replace("Q = [0.5, 0.5]\n", ""), "p.toml: design.Q: expected a list of 2 diagonal weights"),
    (lambda t: t.replace("Q = [0.5, 0.5]", "Q = [0.5, 0.5, 1.0]"), "p.toml: design.Q: expected 2 diagonal weights or a 2x2 matrix"),
    (lambda t: t.replace("R = [1.0]", "R = [[1.0, 0.0]]"), "p.toml: design.R: expected 1 diagonal weights or a 1x1 matrix"),
    (lambda t: t.replace("R = [1.0]", "R = [-1.0]"), "p.toml: design.R: expected"),
    (lambda t: t.replace("delta = 0.1", 'delta = "0.1"'), "p.toml: ocp.delta: expected a finite number, got '0.1'"),
    (lambda t: t.replace('controller = "B"', "controller = 2"), "p.toml: design.controller: expected a string, got 2"),
    (lambda t: t.replace('controller = "B"', 'controller = "C"'), "p.toml: design.controller: expected 'A'"),
    (lambda t: t.replace('controller = "B"', 'controller = "A"').replace("kappa = 0.95\n", ""),
     "p.toml: design.controller: expected 'B': model 'chen_allgower' has no feedback-linearising map"),
    (lambda t: t.replace("kappa = 0.95\n", ""), "p.toml: design.kappa: expected a number (missing key)"),
    (lambda t: t.replace("horizon = 1.0", "horizon = 1.05"), "p.toml: ocp.horizon: expected a positive multiple of ocp.delta = 0.1 s, got 1.05"),
    (lambda t: t.replace("horizon = 1.0", "horizon = 0.0"), "p.toml: ocp.horizon: expected a positive number"),
    (lambda t: t.replace("h = 0.02", "h = 0.03"), "p.toml: ocp.h: expected an RK4 step that divides ocp.delta"),
    (lambda t: t.replace("horizon = 1.0", "horizn = 1.0"), "p.toml: ocp.horizn: expected one of the keys"),
    (lambda t: t + "u_max = [1.0, 2.0]\n", "p.toml: ocp.u_max: expected a list of 1 finite numbers (nu = 1)"),
    (lambda t: t + "path_on_grid = 1\n", "p.toml: ocp.path_on_grid: expected true or false, got 1"),
    (lambda t: t + "slack_l1 = -1.0\n", "p.toml: ocp.slack_l1: expected a positive number"),
    (lambda t: t + "u_min = [0.5]\n", "p.toml: ocp.u_min/u_max/h_min/h_max: expected the origin strictly inside U"),
    (lambda t: t.replace('name = "chen_allgower"', 'spec = "missing_model.py"'), "p.toml: model.spec: expected an existing .py file"),
    (lambda t: t.replace('name = "chen_allgower"', 'name = "quadrotor"'), "p.toml: model.name: expected a shipped model"),
    (lambda t: t.replace('name = "chen_allgower"', 'name = "chen_allgower"\nspec = "m.py"'), "p.toml: model: expected exactly one of"),
    (lambda t: t.replace('name = "chen_allgower"', 'name = "chen_allgower"\nparams = { nu = 1.0 }'),
     "p.toml: model.params: unknown parameter name(s) ['nu']"),
    (lambda t: t + "\n[rti]\nterminl = \"ellipsoid\"\n", "p.toml: rti.terminl: expected one of the keys ['terminal'"),
    (lambda t: t + "\n[rti]\npath_rows = \"some\"\n", "p.toml: rti.path_rows: expected 'critical' or 'all'"),
    (lambda t: t + "\n[rti]\nrecord_capacity = 0\n", "p.toml: rti.record_capacity: expected an integer >= 1"),
    (lambda t: t + "\n[states]\nfar = [1.0]\n", "p.toml: states.far: expected a list of 2 finite numbers (nx = 2: x1, x2)"),
    (lambda t: t + "\n[simulation]\nduration = -2\n", "p.toml: simulation.duration: expected a positive number"),
    (lambda t: t + "\n[display]\nscale = [1.0, 0.0]\n", "p.toml: display.scale: expected non-zero factors"),
    (lambda t: t + "solver = 1\n", "p.toml: ocp.solver: expected one of the keys"),
    (lambda t: "solver = 1\n" + t, "p.toml: solver: expected one of the keys ['config'"),
    (lambda t: t + "[[ocp]]\n", "p.toml: not valid TOML"),
]


@pytest.mark.parametrize("edit, fragment", BAD_FILES, ids=[f[1].split(": ")[1] for f in BAD_FILES])
def test_bad_files_raise_one_line_naming_the_key(tmp_path, edit, fragment):
    path = _write(tmp_path, edit(BASE))
    with pytest.raises(ProblemFileError) as exc:
        Problem.load(path)
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith(fragment), msg


def test_a_missing_file_is_named(tmp_path):
    with pytest.raises(ProblemFileError, match="problem: expected an existing TOML file"):
        Problem.load(tmp_path / "nope.toml")
