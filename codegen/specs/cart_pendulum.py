"""Inverted pendulum on a cart, around the upright equilibrium (a second, unrelated model).

States: x1 = cart position p [m], x2 = pole angle theta from upright [rad], x3 = p' [m/s],
x4 = theta' [rad/s]; input u = horizontal force on the cart [N].  Point mass m_p on a massless
rod of length l, cart mass m_c, gravity g:
  (m_c + m_p) p'' + m_p l (theta'' cos theta - theta'^2 sin theta) = u
  l theta'' + p'' cos theta = g sin theta
Constraints: |u| <= 15 N, |p| <= 1 m (the rail).  Not feedback linearisable with one input:
controller B (Jacobian linearisation) applies, controller A does not.
"""
import sympy as sp

from codegen.spec import ModelSpec


def spec() -> ModelSpec:
    x1, x2, x3, x4 = sp.symbols("x1 x2 x3 x4", real=True)
    u = sp.Symbol("u1", real=True)
    m_c, m_p, l, g = sp.symbols("m_c m_p l g", positive=True)
    s, c = sp.sin(x2), sp.cos(x2)
    den = m_c + m_p * s**2
    pdd = (u + m_p * s * (l * x4**2 - g * c)) / den
    thdd = (-u * c - m_p * l * x4**2 * c * s + (m_c + m_p) * g * s) / (l * den)
    return ModelSpec(
        name="cart_pendulum",
        description="Inverted pendulum on a cart, upright equilibrium",
        states=[x1, x2, x3, x4],
        inputs=[u],
        params={m_c: 1.0, m_p: 0.1, l: 0.5, g: 9.81},
        positive_params=("m_c", "m_p", "l", "g"),
        rhs=[x3, x4, pdd, thdd],
        input_bounds=([-15.0], [15.0]),
        path=[x1],
        path_bounds=([-1.0], [1.0]),
        units={"x1": "m", "x2": "rad", "x3": "m/s", "x4": "rad/s", "u1": "N",
               "m_c": "kg", "m_p": "kg", "l": "m", "g": "m/s^2"},
    )
