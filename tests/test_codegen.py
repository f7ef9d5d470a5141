"""The generator: committed modules in sync, specs validated, generality (a user's own model)."""
from pathlib import Path

import pytest
import sympy as sp

from codegen import FeedbackLinearisation, ModelSpec, generate_source, load_spec
from codegen.specs import SPECS

MODELS = Path(__file__).resolve().parent.parent / "rti_qih" / "models"


@pytest.mark.parametrize("name", SPECS)
def test_committed_module_is_in_sync_with_the_generator(name, tmp_path):
    spec, spec_path = load_spec(name)
    fresh = generate_source(spec, spec_path)
    committed = (MODELS / f"{name}_kernels.py").read_text()
    assert fresh == committed, f"rti_qih/models/{name}_kernels.py is stale: run `python -m codegen`"


def _toy(rhs=None, fl=None):
    x, u, k = sp.symbols("x u k")
    return ModelSpec(name="toy", description="scalar", states=[x], inputs=[u], params={k: 2.0},
                     rhs=rhs if rhs is not None else [-k * x + u], input_bounds=([-1.0], [1.0]),
                     feedback_linearisation=fl)


def test_spec_rejects_a_non_equilibrium_origin():
    x, u, k = sp.symbols("x u k")
    with pytest.raises(ValueError, match="f\\(0, 0\\)"):
        generate_source(_toy(rhs=[-k * x + u + 1]), "toy")


def test_spec_rejects_a_map_that_does_not_linearise():
    x, u, k = sp.symbols("x u k")
    v = sp.Symbol("v")
    bad = FeedbackLinearisation(z=[x], v=[v], v_of_u=[u + x**2], u_of_v=[v - x**2])  # x**3 is left over
    good = FeedbackLinearisation(z=[x], v=[v], v_of_u=[u - k * x], u_of_v=[v + k * x])
    generate_source(_toy(rhs=[-k * x + u], fl=good), "toy")
    with pytest.raises(ValueError, match="feedback_linearisation"):
        generate_source(_toy(rhs=[-k * x + u + x**3], fl=bad), "toy")


def test_spec_rejects_undeclared_symbols():
    x, u, q = sp.symbols("x u q")
    with pytest.raises(ValueError, match="undeclared"):
        generate_source(_toy(rhs=[q * x + u]), "toy")


def test_a_users_own_model_generates_and_integrates(tmp_path):
    """The README's 'Your own model' tank, end to end: spec -> generated module -> Model ->
    integrate, against the exact solution of the linear ODE h' = (q - k h) / area."""
    import importlib.util
    import math

    import numpy as np

    from codegen import write_model
    from rti_qih import Model, integrate

    h, q = sp.symbols("x1 u1", real=True)
    area, k = sp.symbols("area k", positive=True)
    spec = ModelSpec(name="tank", description="Linearised tank", states=[h], inputs=[q],
                     params={area: 2.0, k: 0.5}, positive_params=("area", "k"),
                     rhs=[(q - k * h) / area], input_bounds=([-1.0], [1.0]),
                     path=[h], path_bounds=([-0.5], [0.5]))
    path = write_model(spec, "tests/test_codegen.py", tmp_path)
    module_spec = importlib.util.spec_from_file_location("tank_kernels", path)
    kernels = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(kernels)
    model = Model(kernels, k=0.7)
    x_next, A, B = integrate(model, [0.1], [0.2], dt=0.1, steps=10)
    a, b = -0.7 / 2.0, 1.0 / 2.0
    exact = math.exp(a * 0.1) * 0.1 + (math.exp(a * 0.1) - 1.0) / a * b * 0.2
    assert abs(x_next[0] - exact) < 1e-9
    np.testing.assert_allclose(A, [[math.exp(a * 0.1)]], rtol=1e-9)
    np.testing.assert_allclose(B, [[(math.exp(a * 0.1) - 1.0) / a * b]], rtol=1e-9)
    with pytest.raises(ValueError, match="kind"):
        model.stage_output([0.0], [0.0], "feedback_linearised")
