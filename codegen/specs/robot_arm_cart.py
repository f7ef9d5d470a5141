"""Robot arm with a cart, equation (23) of the paper, in deviation coordinates.

Physical model: (J + m r^2) phi'' + 2 m r phi' r' = T1,  rho m r'' - rho m r phi'^2 = T2.
Deviation coordinates around phi_s = 135 deg, r_s = 0.635 m (steady inputs are 0):
x1 = phi - phi_s [rad], x2 = phi' [rad/s], x3 = r - r_s [m], x4 = r' [m/s];
u1 = T1 [N m], u2 = T2 [N].  Constraints (24): |T1| <= 20, |T2| <= 10, 0 <= phi <= 270 deg.
Feedback linearisation (27) with Phi(x) = x.
"""
import math

import sympy as sp

from codegen.spec import FeedbackLinearisation, ModelSpec

PHI_S_DEG = 135.0


def spec() -> ModelSpec:
    x1, x2, x3, x4 = sp.symbols("x1 x2 x3 x4", real=True)
    u1, u2 = sp.symbols("u1 u2", real=True)
    v1, v2 = sp.symbols("v1 v2", real=True)
    m, rho, J, r_s = sp.symbols("m rho J r_s", positive=True)
    r = x3 + r_s
    inertia = J + m * r**2
    inertia_s = J + m * r_s**2
    rhs = [
        x2,
        (u1 - 2 * m * r * x2 * x4) / inertia,
        x4,
        (u2 + rho * m * r * x2**2) / (rho * m),
    ]
    fl = FeedbackLinearisation(
        z=[x1, x2, x3, x4],
        v=[v1, v2],
        v_of_u=[inertia_s * (u1 - 2 * m * x2 * x4 * r) / inertia, u2 + rho * m * x2**2 * r],  # (27) inverted
        u_of_v=[inertia / inertia_s * v1 + 2 * m * x2 * x4 * r, v2 - rho * m * x2**2 * r],  # (27a), (27b)
    )
    phi_max = math.radians(PHI_S_DEG)
    return ModelSpec(
        name="robot_arm_cart",
        description="Robot arm with a cart, paper equation (23), deviation coordinates around phi_s=135 deg, r_s=0.635 m",
        states=[x1, x2, x3, x4],
        inputs=[u1, u2],
        params={m: 1.0, rho: 1.0, J: 6.43147775, r_s: 0.635},
        positive_params=("m", "rho", "J", "r_s"),
        rhs=rhs,
        input_bounds=([-20.0, -10.0], [20.0, 10.0]),
        path=[x1],
        path_bounds=([-phi_max], [phi_max]),
        units={"x1": "rad", "x2": "rad/s", "x3": "m", "x4": "m/s", "u1": "N m", "u2": "N",
               "m": "kg", "rho": "1", "J": "kg m^2", "r_s": "m"},
        feedback_linearisation=fl,
    )
