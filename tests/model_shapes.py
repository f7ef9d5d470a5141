"""Test models of any shape: chains of integrators with a pendulum-like nonlinearity.

``chain_spec(nx, nu, nh, feedback_linearisation)``: the states split into nu chains
(lengths as equal as possible); chain c with states s_1..s_L reads
    s_i' = s_{i+1} (i < L),   s_L' = -a sin(s_1) + b u_c      (a = 0.5, b = 1),
and the path functions are h_j = x_j, |h_j| <= 1 (j = 1..nh).  With the feedback linearisation
z = x, v_c = -a sin(s_1) + b u_c (so u_c = (v_c + a sin(s_1)) / b), the z-system is a chain of
integrators.  Inputs |u| <= 2.
"""
import sympy as sp

from codegen.spec import FeedbackLinearisation, ModelSpec


def chain_spec(nx: int, nu: int, nh: int, feedback_linearisation: bool) -> ModelSpec:
    x = list(sp.symbols(f"x1:{nx + 1}", real=True))
    u = list(sp.symbols(f"u1:{nu + 1}", real=True))
    v = list(sp.symbols(f"v1:{nu + 1}", real=True))
    a, b = sp.symbols("a b", positive=True)
    lengths = [nx // nu + (1 if c < nx % nu else 0) for c in range(nu)]
    rhs, v_of_u, u_of_v, start = [], [], [], 0
    for c, length in enumerate(lengths):
        chain = x[start:start + length]
        rhs += chain[1:]
        rhs.append(-a * sp.sin(chain[0]) + b * u[c])
        v_of_u.append(-a * sp.sin(chain[0]) + b * u[c])
        u_of_v.append((v[c] + a * sp.sin(chain[0])) / b)
        start += length
    fl = FeedbackLinearisation(z=x, v=v, v_of_u=v_of_u, u_of_v=u_of_v) if feedback_linearisation else None
    return ModelSpec(
        name=f"chain_{nx}x{nu}h{nh}{'fl' if feedback_linearisation else ''}",
        description=f"{nu} integrator chain(s), {nx} states, {nh} path functions",
        states=x, inputs=u, params={a: 0.5, b: 1.0}, positive_params=("a", "b"), rhs=rhs,
        input_bounds=([-2.0] * nu, [2.0] * nu), path=x[:nh], path_bounds=([-1.0] * nh, [1.0] * nh),
        feedback_linearisation=fl)


def curved_output_spec() -> ModelSpec:
    """A model whose feedback-linearising output is not the state: s' = w + s^3, w' = u, with
    z = Phi(x) = (s, w + s^3) (so z1' = z2, z2' = v), v = u + 3 s^2 (w + s^3); the Jacobian of Phi,
    [[1, 0], [3 s^2, 1]], is not symmetric away from the origin.  |u| <= 2, path |s| <= 1."""
    s, w, u, v = sp.symbols("s w u v", real=True)
    fl = FeedbackLinearisation(z=[s, w + s ** 3], v=[v], v_of_u=[u + 3 * s ** 2 * (w + s ** 3)],
                               u_of_v=[v - 3 * s ** 2 * (w + s ** 3)])
    return ModelSpec(
        name="curved_output", description="two states, a feedback-linearising output other than the state",
        states=[s, w], inputs=[u], params={}, positive_params=(), rhs=[w + s ** 3, u],
        input_bounds=([-2.0], [2.0]), path=[s], path_bounds=([-1.0], [1.0]), feedback_linearisation=fl)
