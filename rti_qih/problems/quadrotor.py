"""Quadrotor, 12 states and 4 inputs, around hover (the usual rigid-body model with Z-Y-X Euler angles).

States: x1..x3 = position (p_x, p_y, p_z) [m] in the world frame (z up), x4..x6 = roll phi, pitch
theta, yaw psi [rad], x7..x9 = world-frame velocity [m/s], x10..x12 = body rates (p, q, r) [rad/s].
Inputs (deviations from hover): u1 = total thrust minus m g [N], u2..u4 = body torques [N m].
  position' = velocity
  velocity' = (m g + u1) / m * R(phi, theta, psi) e_3 - g e_3        (R: body to world, Z-Y-X)
  (phi, theta, psi)' = W(phi, theta) (p, q, r)                          (Euler-angle kinematics)
  I (p, q, r)' = (u2, u3, u4) - (p, q, r) x I (p, q, r)                 (I = diag(Ixx, Iyy, Izz))
Constraints: thrust between 0.5 m g and 1.5 m g, torques within +-0.5 N m; roll and pitch within
+-0.6 rad (the path).  Not feedback linearisable by the state itself: controller B applies.
"""
import sympy as sp

from codegen.spec import ModelSpec

#: Weights of the stage cost (diagonals of Q, R) and an initial state of the shipped closed-loop tests and
#: terminal-set benchmark (tests/test_terminal_nd.py, scripts/bench_terminal_set.py).
Q_DIAG = [1.0] * 9 + [0.1] * 3
R_DIAG = [1.0, 10.0, 10.0, 10.0]
X0 = [0.5, -0.3, 0.2] + [0.0] * 9


def spec() -> ModelSpec:
    px, py, pz, phi, th, psi, vx, vy, vz, p, q, r = sp.symbols("x1:13", real=True)
    u1, u2, u3, u4 = sp.symbols("u1:5", real=True)
    m, g, Ixx, Iyy, Izz = sp.symbols("m g Ixx Iyy Izz", positive=True)
    thrust = (m * g + u1) / m
    cf, sf, ct, st, cp, sp_ = sp.cos(phi), sp.sin(phi), sp.cos(th), sp.sin(th), sp.cos(psi), sp.sin(psi)
    rhs = [
        vx, vy, vz,
        p + (sf * q + cf * r) * st / ct,
        cf * q - sf * r,
        (sf * q + cf * r) / ct,
        thrust * (cf * st * cp + sf * sp_),
        thrust * (cf * st * sp_ - sf * cp),
        thrust * cf * ct - g,
        (u2 + (Iyy - Izz) * q * r) / Ixx,
        (u3 + (Izz - Ixx) * p * r) / Iyy,
        (u4 + (Ixx - Iyy) * p * q) / Izz,
    ]
    mg = 1.0 * 9.81
    return ModelSpec(
        name="quadrotor",
        description="Quadrotor around hover, 12 states (position, Euler angles, velocity, body rates), 4 inputs",
        states=[px, py, pz, phi, th, psi, vx, vy, vz, p, q, r],
        inputs=[u1, u2, u3, u4],
        params={m: 1.0, g: 9.81, Ixx: 0.02, Iyy: 0.02, Izz: 0.04},
        positive_params=("m", "g", "Ixx", "Iyy", "Izz"),
        rhs=rhs,
        input_bounds=([-0.5 * mg, -0.5, -0.5, -0.5], [0.5 * mg, 0.5, 0.5, 0.5]),
        path=[phi, th],
        path_bounds=([-0.6, -0.6], [0.6, 0.6]),
        units={"x1": "m", "x2": "m", "x3": "m", "x4": "rad", "x5": "rad", "x6": "rad", "x7": "m/s", "x8": "m/s",
               "x9": "m/s", "x10": "rad/s", "x11": "rad/s", "x12": "rad/s", "u1": "N", "u2": "N m", "u3": "N m",
               "u4": "N m", "m": "kg", "g": "m/s^2", "Ixx": "kg m^2", "Iyy": "kg m^2", "Izz": "kg m^2"},
    )
