"""The unstable two-state example of Chen and Allgower (1998), the original quasi-infinite-horizon
NMPC paper (Automatica 34(10), Section 5): a model unrelated to the robot and the cart-pendulum,
with one input and no path constraints (nh = 0).

  x1' = x2 + u (mu + (1 - mu) x1)
  x2' = x1 + u (mu - 4 (1 - mu) x2),     |u| <= 2,  mu = 0.5.

Dimensionless states and input.  The Jacobian linearisation at the origin is controllable but
unstable (eigenvalues +-1); with Q = 0.5 I, R = 1 and kappa = 0.95 that paper reports
K = -[2.118, 2.118], P = [[16.5926, 11.5926], [11.5926, 16.5926]] and a terminal level
alpha = 0.7.  No feedback linearisation is given: controller B applies.
"""
import sympy as sp

from codegen.spec import ModelSpec


def spec() -> ModelSpec:
    x1, x2 = sp.symbols("x1 x2", real=True)
    u = sp.Symbol("u1", real=True)
    mu = sp.Symbol("mu", positive=True)
    return ModelSpec(
        name="chen_allgower",
        description="Unstable two-state example of Chen and Allgower (1998), no path constraints",
        states=[x1, x2],
        inputs=[u],
        params={mu: 0.5},
        positive_params=("mu",),
        rhs=[x2 + u * (mu + (1 - mu) * x1), x1 + u * (mu - 4 * (1 - mu) * x2)],
        input_bounds=([-2.0], [2.0]),
        units={"x1": "1", "x2": "1", "u1": "1", "mu": "1"},
    )
