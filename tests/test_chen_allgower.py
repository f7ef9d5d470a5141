"""The third shipped model end to end: the Chen-Allgower system (nu = 1, no path constraints)
against the terminal ingredients of its paper, RTI against NLP, and its C export against the
Python controller (from the API and from the command line)."""
import numpy as np
import pytest

from rti_qih.c_harness import compiler
from rti_qih.closed_loop import simulate
from rti_qih.models import chen_allgower
from rti_qih.nlp import NLPController
from rti_qih.polytope import inner_polytope
from rti_qih.rti import RTIController
from rti_qih.terminal import certify_level
from tests.conftest import chen_allgower_ocp

X0 = np.array([-0.683, -0.864])  # far outside Omega: the input bound is active for the first samples


@pytest.fixture(scope="module")
def ocp():
    return chen_allgower_ocp(15)


def test_terminal_ingredients_match_the_paper(ocp):
    """Chen and Allgower (1998) print K and P to 4-5 digits and use alpha = 0.7, which must
    satisfy every condition on Omega: the largest level found is at least that."""
    d = ocp.terminal
    np.testing.assert_allclose(d.K, chen_allgower.PAPER_K, rtol=1e-3)
    np.testing.assert_allclose(d.P, chen_allgower.PAPER_P, rtol=1e-5)
    assert chen_allgower.PAPER_ALPHA <= d.alpha < 1.1 * chen_allgower.PAPER_ALPHA
    assert d.binding_constraint == "decrease (4)"
    assert certify_level(ocp.model, d, samples=20000)["satisfied"]


def test_rti_and_nlp_closed_loops_agree(ocp):
    rti = simulate(RTIController(ocp), ocp, X0, 5.0)
    poly = simulate(RTIController(ocp, terminal=inner_polytope(ocp.terminal.P, ocp.terminal.alpha)), ocp, X0, 5.0)
    nlp = simulate(NLPController(ocp), ocp, X0, 5.0)
    for res in (rti, poly):
        assert abs(res.cost - nlp.cost) <= 0.01 * nlp.cost
    for res in (rti, poly, nlp):
        assert np.linalg.norm(res.x[-1]) < 0.02 * np.linalg.norm(X0)
        assert np.all(np.abs(res.u) <= 2.0 + 1e-9) and res.terminal_reached
    assert np.abs(rti.u).max() > 1.99


@pytest.mark.skipif(compiler() is None, reason="no C compiler")
def test_c_export_matches_the_python_controller(ocp, tmp_path):
    from rti_qih.c_harness import CController, lockstep

    py = RTIController(ocp)
    out = lockstep(py, CController(py, tmp_path / "api"), X0, 3.0)
    assert out["max_rel_input_error"] < 1e-9
    np.testing.assert_array_equal(out["iter_py"], out["iter_c"])


@pytest.mark.skipif(compiler() is None, reason="no C compiler")
def test_c_export_command_line_for_a_shipped_model(tmp_path):
    """``--model chen_allgower`` takes the module's Q, R and kappa; the built benchmark steers
    the RK4 plant to the origin inside U."""
    import json
    import subprocess

    from codegen import c_export

    out = tmp_path / "cli"
    assert c_export.main(["--model", "chen_allgower", "--controller", "B", "--horizon", "1.5",
                          "--x0=-0.683,-0.864", str(out)]) == 0
    assert "#define RTI_NH 0" in (out / "rti_data.h").read_text()
    subprocess.run(["make", "-s", "-C", str(out), "rti_bench"], check=True, capture_output=True, timeout=300)
    run = json.loads(subprocess.run([str(out / "rti_bench")], check=True, capture_output=True, text=True,
                                    timeout=60).stdout.splitlines()[0])
    assert set(run["status"]) == {1}
    assert np.linalg.norm(run["final_state"]) < 0.05 * np.linalg.norm(X0)
    with pytest.raises(SystemExit):
        c_export.main(["--model", "chen_allgower", "--controller", "A", str(tmp_path / "no")])  # no FL map
