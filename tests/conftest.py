"""Shared fixtures: models built once per session (kernels come from Numba's cache)."""
import numpy as np
import pytest

from rti_qih.models import cart_pendulum, robot_arm_cart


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


def central_difference(fun, z, eps=1e-6):
    """Jacobian of fun (vector -> vector) at z by central differences, (m, len(z))."""
    z = np.asarray(z, dtype=float)
    cols = []
    for i in range(z.size):
        dz = np.zeros_like(z)
        dz[i] = eps * max(1.0, abs(z[i]))
        cols.append((np.asarray(fun(z + dz)) - np.asarray(fun(z - dz))) / (2 * dz[i]))
    return np.stack(cols, axis=-1)
