"""RTIOptions: one validated object holds every controller option, and the controller obeys it."""
import dataclasses
import inspect
import subprocess
import sys

import numpy as np
import pytest

from rti_qih.models import robot_arm_cart
from rti_qih.options import STARTUP_SETTINGS, RTIOptions
from rti_qih.robot_example import robot_problem
from rti_qih.rti import RTIController


def test_public_api_from_the_package_root():
    """The names a user starts with import from ``rti_qih`` itself, in a fresh interpreter."""
    code = ("from rti_qih import Model, design_A, design_B, make_ocp, RTIController, RTIOptions, NLPController, "
            "simulate, robot_problem; import rti_qih.rti, rti_qih.nlp; "
            "assert RTIController is rti_qih.rti.RTIController and NLPController is rti_qih.nlp.NLPController")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    import rti_qih
    with pytest.raises(AttributeError, match="no_such_name"):
        rti_qih.no_such_name  # noqa: B018


def test_every_field_has_a_default_and_a_comment():
    """Each field has a default and a ``#:`` comment line right above it (its documentation)."""
    source = inspect.getsource(RTIOptions).splitlines()
    fields = dataclasses.fields(RTIOptions)
    assert len(fields) >= 15
    for f in fields:
        assert f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING, f.name
        line = next(i for i, text in enumerate(source) if text.strip().startswith(f"{f.name}:"))
        above = source[line - 1].strip()
        assert above.startswith("#:") or source[line - 2].strip().startswith("#:"), f.name


@pytest.mark.parametrize("field, value, message", [
    ("terminal", "sphere", "terminal"),
    ("carried", 0, "carried"),
    ("carried", 2.5, "carried"),
    ("polytope_level", 1.0, "polytope_level"),
    ("path_rows", "every", "path_rows"),
    ("presolve", "yes", "presolve"),
    ("compiled", 1, "compiled"),
    ("osqp_settings", [("max_iter", 3)], "osqp_settings"),
    ("osqp_backend", "cuda", "osqp_backend"),
    ("record_capacity", 0, "record_capacity"),
    ("rehearsal_steps", -1, "rehearsal_steps"),
    ("startup_max_iterations", -1, "startup_max_iterations"),
    ("startup_tol", 0.0, "startup_tol"),
    ("startup_tol", float("nan"), "startup_tol"),
    ("startup_retry_rho", (1.0, -2.0), "startup_retry_rho"),
    ("startup_fine_settled", 0, "startup_fine_settled"),
    ("startup_flat_decay", 1.0, "startup_flat_decay"),
])
def test_bad_values_are_rejected_by_name(field, value, message):
    with pytest.raises((TypeError, ValueError), match=message):
        RTIOptions(**{field: value})


def test_cross_field_checks():
    with pytest.raises(ValueError, match="converged_steps"):
        RTIOptions(rehearsal_steps=1, converged_steps=2)
    with pytest.raises(ValueError, match="carried"):
        RTIOptions(terminal="ellipsoid", carried=8)
    with pytest.raises(TypeError, match="bogus"):
        RTIOptions().replace(bogus=1)


def test_options_are_frozen_and_settings_are_read_only():
    opts = RTIOptions(osqp_settings={"max_iter": 50})
    with pytest.raises(dataclasses.FrozenInstanceError):
        opts.presolve = True
    with pytest.raises(TypeError):
        opts.osqp_settings["max_iter"] = 1
    assert opts.startup_settings() == {**STARTUP_SETTINGS}
    assert RTIOptions(startup_osqp_settings={"max_iter": 7}).startup_settings()["max_iter"] == 7


@pytest.fixture(scope="module")
def ocp():
    return robot_problem("A", "realtime")


def test_keywords_and_the_object_build_the_same_controller(ocp):
    a = RTIController(ocp, RTIOptions(terminal="ellipsoid", record_capacity=64, rehearsal_steps=1))
    b = RTIController(ocp, terminal="ellipsoid", record_capacity=64, rehearsal_steps=1)
    c = RTIController(ocp, RTIOptions(terminal="ellipsoid"), record_capacity=64, rehearsal_steps=1)
    assert a.options == b.options == c.options
    assert a.records.capacity == 64 and a.rehearsal_steps == 1 and a.converged_steps == 1
    assert a.fine is None and a.layout.linearised_ellipsoid
    x0 = robot_arm_cart.table1_states()[0]
    for ctrl in (a, b):
        ctrl.reset(x0)
    np.testing.assert_array_equal(a.step(x0), b.step(x0))


def test_a_positional_terminal_is_refused_with_the_keyword_named(ocp):
    with pytest.raises(TypeError, match="terminal="):
        RTIController(ocp, "ellipsoid")


def test_the_controller_obeys_its_options(ocp):
    """Options reach what they govern: the fine polytope's facets carried and level, the start-up SQP's
    iteration cap and the OSQP settings of the real-time solves."""
    fine = RTIController(ocp, carried=10, polytope_level=0.99, rehearsal_steps=0)
    assert fine.fine.carried == 10 and fine.layout.nf == 10
    assert 0.99 <= fine.fine.offset ** 2 < RTIController(ocp, rehearsal_steps=0).fine.offset ** 2
    x0 = robot_arm_cart.table1_states()[1]
    capped = RTIController(ocp, terminal="ellipsoid", startup_max_iterations=0, rehearsal_steps=0)
    report = capped.reset(x0)
    assert report.iterations == 0 and not report.converged
    one = RTIController(ocp, terminal="ellipsoid", osqp_settings={"max_iter": 1}, rehearsal_steps=0)
    one.reset(x0)
    one.step(x0)
    assert one.records.view("iterations")[0] <= 1


def test_every_field_is_in_the_user_guide_table():
    """docs/user-guide.md lists each field of RTIOptions in its options table, and no field that is gone."""
    import re
    from pathlib import Path
    text = (Path(__file__).resolve().parent.parent / "docs" / "user-guide.md").read_text()
    table = text[text.index("| option | default | meaning |"):]
    table = table[:table.index("\n\n")]
    documented = re.findall(r"^\| `(\w+)` \|", table, re.M)
    assert documented == [f.name for f in dataclasses.fields(RTIOptions)]
