"""A damped pendulum driven by a torque: two states, one input, no path constraints (nh = 0).

  x1' = x2,   x2' = -a sin(x1) - c x2 + b u1,   |u1| <= 2,

x1 the angle from the hanging equilibrium [rad], x2 its rate [rad/s], u1 the torque [N m] (per unit
inertia).  With z = x and v1 = -a sin(x1) - c x2 + b u1 it is a double integrator (controller A).
"""
import sympy as sp

from codegen.spec import FeedbackLinearisation, ModelSpec


def spec() -> ModelSpec:
    x1, x2 = sp.symbols("x1 x2", real=True)
    u1, v1 = sp.symbols("u1 v1", real=True)
    a, b, c = sp.symbols("a b c", positive=True)
    drift = -a * sp.sin(x1) - c * x2
    return ModelSpec(
        name="damped_pendulum", description="damped pendulum, torque input, no path constraints",
        states=[x1, x2], inputs=[u1], params={a: 1.0, b: 1.0, c: 0.1}, positive_params=("a", "b", "c"),
        rhs=[x2, drift + b * u1], input_bounds=([-2.0], [2.0]),
        units={"x1": "rad", "x2": "rad/s", "u1": "N m", "a": "1/s^2", "b": "1/(kg m^2)", "c": "1/s"},
        feedback_linearisation=FeedbackLinearisation(z=[x1, x2], v=[v1], v_of_u=[drift + b * u1],
                                                     u_of_v=[(v1 - drift) / b]))
