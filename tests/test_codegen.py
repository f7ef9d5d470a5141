"""The generator: committed modules in sync, specs validated, generality (a user's own model)."""
from pathlib import Path

import pytest

sp = pytest.importorskip("sympy", reason="codegen tests need the 'codegen' extra (sympy)")

from codegen import FeedbackLinearisation, ModelSpec, generate_source, load_spec  # noqa: E402
from codegen.specs import SPECS  # noqa: E402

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
