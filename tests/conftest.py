"""Shared fixtures (models built once per session; kernels come from Numba's cache), helpers, and
the default parallel run."""
import contextlib
import io
import os

import numpy as np
import pytest

from rti_qih import cli
from rti_qih.models import cart_pendulum, chen_allgower, robot_arm_cart
from rti_qih.ocp import make_ocp
from rti_qih.terminal import design_B


#: Most pytest-xdist workers of a run without -n: Numba compiles each kernel in every worker that
#: needs it before it reaches the cache, so more workers than cores only repeat compilations.
MAX_WORKERS = 4


@pytest.hookimpl(tryfirst=True)
def pytest_cmdline_main(config):
    """``pytest`` alone runs on pytest-xdist workers, one per available core (at most MAX_WORKERS),
    with --dist loadgroup (the tests of one xdist_group, e.g. one compiled user model, on one
    worker); -n, --dist or --tx given, -p no:xdist, or a single core: as asked, in this process
    when nothing asks otherwise.  The same as passing ``-n N --dist loadgroup``, kept out of
    addopts so that ``-p no:xdist`` stays a valid command line."""
    if "PYTEST_XDIST_WORKER" in os.environ or hasattr(config, "workerinput"):
        return  # a worker: its controller decided
    if not config.pluginmanager.hasplugin("xdist") or config.getoption("numprocesses", None) is not None \
            or config.getoption("dist") != "no" or config.getoption("tx") or config.getoption("collectonly"):
        return
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    workers = min(cores, MAX_WORKERS)
    if workers > 1:
        config.option.numprocesses = workers
        config.option.dist = "loadgroup"
        config.option.tx = ["popen"] * workers


@pytest.fixture(scope="session")
def robot():
    return robot_arm_cart.model()


@pytest.fixture(scope="session")
def pendulum():
    return cart_pendulum.model()


@pytest.fixture(scope="session", params=["robot", "pendulum"])
def any_model(request, robot, pendulum):
    return {"robot": robot, "pendulum": pendulum}[request.param]


def random_points(rng, model, n, scale=1.0):
    """n random (x, u) pairs with states of order `scale` and inputs inside U."""
    x = rng.uniform(-scale, scale, size=(n, model.nx))
    u = rng.uniform(model.u_min, model.u_max, size=(n, model.nu))
    return x, u


def plant_after(ocp, x, u, p=None):
    """The plant's state (nx,) one sample (ocp.delta) after x with u held: the model's RK4 in 40
    steps, with parameters p (default the model's)."""
    out = np.empty_like(x)
    ocp.model.kernels.rk4_simulate(x, u, ocp.model.p if p is None else p, ocp.delta / 40, 40, out)
    return out


def central_difference(fun, z, eps=1e-6):
    """Jacobian of fun (vector -> vector) at z by central differences, (m, len(z))."""
    z = np.asarray(z, dtype=float)
    cols = []
    for i in range(z.size):
        dz = np.zeros_like(z)
        dz[i] = eps * max(1.0, abs(z[i]))
        cols.append((np.asarray(fun(z + dz)) - np.asarray(fun(z - dz))) / (2 * dz[i]))
    return np.stack(cols, axis=-1)


def run_main(argv, stderr=None):
    """(exit status, stdout, stderr) of cli.main(argv) in-process (usable outside a test's capsys);
    stderr: the text stream stderr goes to (default a fresh buffer)."""
    out, err = io.StringIO(), stderr if stderr is not None else io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main(argv)
    return rc, out.getvalue(), err.getvalue()


def chen_allgower_ocp(N: int):
    """The Chen-Allgower example with its design B (the paper's Q, R, kappa), delta 0.1 s, h 0.02 s, N intervals."""
    model = chen_allgower.model()
    return make_ocp(model, design_B(model, chen_allgower.Q, chen_allgower.R, chen_allgower.KAPPA), 0.1, 0.02, N)
