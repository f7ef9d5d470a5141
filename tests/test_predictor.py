"""The presolve's verified tangential predictor (rti_qih.predictor): its prediction against independent
solves of the perturbed QP, its rejection of points that are not solutions, and its use in closed loop."""
import numpy as np
import osqp
import pytest
import scipy.sparse as sp

from rti_qih import predictor
from rti_qih.fine_polytope import check_solution, enforced_facets
from rti_qih.models import cart_pendulum, robot_arm_cart
from rti_qih.ocp import make_ocp
from rti_qih.osqp_solver import REALTIME_SETTINGS, SOLVED
from rti_qih.robot_example import robot_problem
from rti_qih import terminal as T
from rti_qih.rti import RTIController
from tests.conftest import plant_after

STATES = robot_arm_cart.table1_states()
#: OSQP settings of the reference solves and of the controllers whose presolve is converged tightly.
TIGHT = {"eps_abs": 1e-10, "eps_rel": 1e-10, "max_iter": 200000, "check_termination": 1}


def _pendulum_ocp():
    model = cart_pendulum.model()
    A, B = model.jacobians(np.zeros(4), np.zeros(1))
    K, _ = T.lqr_gain(A, B, np.eye(4), np.eye(1))
    design = T.design_B(model, np.eye(4), np.eye(1), -0.5 * np.max(np.linalg.eigvals(A + B @ K).real))
    return make_ocp(model, design, delta=0.1, h=0.02, N=10)



def _presolved(ocp, x0, steps, settings=None, terminal="ellipsoid"):
    """A presolve=True controller after `steps` closed-loop steps from x0 and a prepare: its presolve
    solved, its predictor set up."""
    ctrl = RTIController(ocp, terminal=terminal, presolve=True, osqp_settings=settings)
    x = np.array(x0, dtype=float)
    ctrl.reset(x)
    ctrl.prepare()
    for _ in range(steps):
        u = ctrl.feedback(x)
        ctrl.prepare()
        x = plant_after(ocp, x, u)
    assert ctrl._presolved and ctrl._pred_arrays["n_active"][0] > 0
    return ctrl, x


def _qp(ctrl, delta):
    """The prepared QP with the initial-state rows moved by delta (scaled), as SciPy/NumPy data."""
    lay = ctrl.layout
    P = sp.csc_matrix((ctrl.Px_s.copy(), lay.P_indices, lay.P_indptr), shape=(lay.n, lay.n))
    A = sp.csc_matrix((ctrl.Ax_s.copy(), lay.A_indices, lay.A_indptr), shape=(lay.m, lay.n))
    l, u = ctrl.l_s.copy(), ctrl.u_s.copy()
    l[:lay.nx] += delta
    u[:lay.nx] += delta
    return P, ctrl.q_s.copy(), A, l, u


def _reference(P, q, A, l, u):
    """The QP's solution by OSQP from a cold start, converged to 1e-10 and polished (None, None when
    OSQP does not report it solved)."""
    solver = osqp.OSQP()
    solver.setup(P, q, A, l, u, verbose=False, polishing=True, scaling=10, **TIGHT)
    res = solver.solve(raise_error=False)
    if res.info.status_val != SOLVED:
        return None, None
    return res.x, res.y


def _passes_osqp_test(P, q, A, l, u, z, y, eps_abs, eps_rel):
    """OSQP 1.x's termination test for (z, y), computed here with SciPy from the definitions: y in the
    normal cone of [l, u] at ztilde = the bound where y != 0, else the projection of A z; primal and dual
    residuals and the duality gap below eps_abs + eps_rel * (the norms OSQP scales them by)."""
    Az = A @ z
    Pz = P @ z + sp.triu(P, 1).T @ z
    Aty = A.T @ y
    zt = np.where(y > 0, u, np.where(y < 0, l, np.clip(Az, l, u)))
    if np.any((y > 0) & (u >= 1e26)) or np.any((y < 0) & (l <= -1e26)):
        return False
    prim = np.abs(Az - zt).max()
    dual = np.abs(Pz + q + Aty).max()
    support = u @ np.maximum(y, 0) + l @ np.minimum(y, 0)
    gap = z @ Pz + q @ z + support
    return bool(prim < eps_abs + eps_rel * max(np.abs(Az).max(), np.abs(zt).max())
                and dual < eps_abs + eps_rel * max(np.abs(q).max(), np.abs(Aty).max(), np.abs(Pz).max())
                and abs(gap) < eps_abs + eps_rel * max(abs(z @ Pz), abs(q @ z), abs(support)))


def _predict(ctrl, delta):
    P, q, A, l, u = _qp(ctrl, delta)
    ok = predictor.predict(ctrl._pred, q, l, u)
    pa = ctrl._pred_arrays
    return ok, pa["z"].copy(), pa["y"].copy(), (P, q, A, l, u)


@pytest.mark.parametrize("problem", ["robot", "pendulum"])
def test_prediction_equals_the_solution_of_the_perturbed_qp(problem):
    """At a presolved QP converged to 1e-10 (A-realtime from a Table 1 state, a constrained step; the
    pendulum), the prediction for a small change of the initial state (1e-3 of the scaled rows, 1e-4 in
    the pendulum's) equals OSQP's polished solution of the perturbed QP to 1e-6 in z and y (the QP's
    solution is affine in the initial state while the active set stays: the difference is the two
    solves' tolerances times the conditioning), and the predictor accepts it at ten times the
    presolve's tolerances (the prediction keeps the presolve's dual residual, which OSQP leaves just
    below its tolerance: 4.6352e-10 against 4.6358e-10 in the robot's case with OSQP 1.1, and its
    duality gap moves with the change: 1.4e-10 against a tolerance of 1.2e-10 there)."""
    if problem == "robot":
        ctrl, _ = _presolved(robot_problem("A", "realtime"), STATES[2], 0, TIGHT)
        size = 1e-3
    else:
        ctrl, _ = _presolved(_pendulum_ocp(), [0.1, 0.15, 0.0, 0.0], 2, TIGHT)
        size = 1e-4
    ctrl._pred_arrays["eps_abs"][0] = 10 * TIGHT["eps_abs"]  # the predictor's test only: no solve follows
    ctrl._pred_arrays["eps_rel"][0] = 10 * TIGHT["eps_rel"]
    nx = ctrl.layout.nx
    rng = np.random.default_rng(3)
    inequality_active = 0
    for _ in range(3):
        delta = size * rng.standard_normal(nx)
        ok, z, y, qp = _predict(ctrl, delta)
        z_ref, y_ref = _reference(*qp)
        assert ok and z_ref is not None
        np.testing.assert_allclose(z, z_ref, rtol=0, atol=1e-6)
        np.testing.assert_allclose(y, y_ref, rtol=0, atol=1e-6)
        kind = ctrl._pred_arrays["row_kind"][ctrl.layout.row_in:ctrl.layout.row_slack]
        inequality_active = max(inequality_active, int(np.sum(kind != predictor.INACTIVE)))
    if problem == "robot":
        assert inequality_active > 0  # the test covers active input/path/terminal rows, not only equalities


@pytest.mark.parametrize("problem", ["robot", "pendulum"])
def test_affine_maps_equal_the_direct_products(problem):
    """The set-up's maps (A z, P z, A'y as affine functions of the change d of the initial-state
    bounds) equal SciPy's products of the prepared QP's P and A with the prediction formed from the
    same z*, Z, y*_a, Y, for random d, to 1e-12 of the products' size (rounding)."""
    if problem == "robot":
        ctrl, _ = _presolved(robot_problem("A", "realtime"), STATES[2], 2)
    else:
        ctrl, _ = _presolved(_pendulum_ocp(), [0.1, 0.15, 0.0, 0.0], 2)
    pa, lay = ctrl._pred_arrays, ctrl.layout
    P, _, A, _, _ = _qp(ctrl, 0.0)
    P_full = P + sp.triu(P, 1).T
    k = pa["n_active"][0]
    assert np.all(pa["y"] == 0.0)  # the prediction's duals start at 0: predict writes the active rows only
    for d in np.random.default_rng(5).standard_normal((3, lay.nx)):
        z = pa["z_base"] + pa["Z"] @ d
        y = np.zeros(lay.m)
        y[pa["active"][:k]] = pa["y_base"][:k] + pa["Y"][:k] @ d
        for base, gain, direct in (("Az_base", "AZ", A @ z), ("Pz_base", "PZ", P_full @ z), ("Aty_base", "AtY", A.T @ y)):
            np.testing.assert_allclose(pa[base] + pa[gain] @ d, direct, rtol=0, atol=1e-12 * max(np.abs(direct).max(), 1.0))


def test_rejects_a_change_of_the_active_set_and_accepts_only_solutions():
    """A-realtime at its first presolve from a Table 1 state (three input rows and the terminal row active), real-time
    tolerances: along random directions of growing size the prediction is accepted exactly when
    OSQP's termination test, computed independently here, passes for it; large moves of the initial
    state change the active set (the reference solve's active rows differ, or the QP becomes
    infeasible) and are rejected; every accepted prediction is within 1e-2 of the reference solution
    in the scaled variables."""
    ctrl, _ = _presolved(robot_problem("A", "realtime"), STATES[2], 0)
    eps_abs, eps_rel = REALTIME_SETTINGS["eps_abs"], REALTIME_SETTINGS["eps_rel"]
    nx = ctrl.layout.nx
    kind = ctrl._pred_arrays["row_kind"].copy()
    rng = np.random.default_rng(7)
    accepted = rejected_changed = 0
    for _ in range(6):
        direction = rng.standard_normal(nx)
        for size in (1e-4, 1e-2, 0.1, 1.0, 3.0):
            ok, z, y, qp = _predict(ctrl, size * direction)
            assert ok == _passes_osqp_test(*qp, z, y, eps_abs, eps_rel)
            z_ref, y_ref = _reference(*qp)
            if z_ref is None:  # no solution: nothing may be accepted
                assert not ok
                rejected_changed += 1
                continue
            active_ref = (np.abs(y_ref) > 1e-6) | (qp[3] == qp[4])
            changed = np.any(active_ref != (kind != predictor.INACTIVE))
            if ok:
                accepted += 1
                assert np.abs(z - z_ref).max() < 1e-2
            elif changed and np.abs(z - z_ref).max() > 1e-2:
                rejected_changed += 1
    assert accepted >= 6 and rejected_changed >= 3
    # the smallest initial-state change that drives an upper-active row's dual through zero (5 % past
    # it, along its sensitivity row of Y): the row leaves the active set; the linear prediction keeps it
    # at its bound with a dual of the wrong sign, which no QP solution has
    pa = ctrl._pred_arrays
    lay = ctrl.layout
    uppers = [a for a in range(pa["n_active"][0]) if lay.row_in <= pa["active"][a] < lay.row_slack
              and kind[pa["active"][a]] == predictor.UPPER and np.linalg.norm(pa["Y"][a]) > 0]
    a = min(uppers, key=lambda a: abs(pa["y_base"][a]) / np.linalg.norm(pa["Y"][a]))  # the terminal row here
    Ya = pa["Y"][a]
    delta = -1.05 * pa["y_base"][a] * Ya / (Ya @ Ya)
    ok, _, _, qp = _predict(ctrl, delta)
    k = pa["n_active"][0]
    z = pa["z_base"] + pa["Z"] @ delta  # the linear prediction, formed here
    y = np.zeros(lay.m)
    y[pa["active"][:k]] = pa["y_base"][:k] + pa["Y"][:k] @ delta
    r = pa["active"][a]  # y[r] = -0.05 y_base[a] by the choice of delta: the wrong sign
    z_ref, y_ref = _reference(*qp)
    assert not ok and not _passes_osqp_test(*qp, z, y, eps_abs, eps_rel)
    assert z_ref is None or abs(y_ref[r]) < 1e-6 or np.sign(y_ref[r]) == np.sign(pa["y_base"][a])


def test_degenerate_active_set_or_indefinite_p_gives_no_predictor():
    """setup returns 0 (and predict declines) for more active rows than variables, for an active row
    that is zero (S rank-deficient: the Schur pivot test) and for a P block that is not positive
    definite (the block pivot test); the same QP with one active input row has a predictor."""
    ctrl, _ = _presolved(robot_problem("A", "realtime"), STATES[0], 1)
    lay, pr = ctrl.layout, ctrl._pred
    z = np.zeros(lay.n)
    assert predictor.setup(pr, z, np.ones(lay.m), ctrl.Px_s, ctrl.Ax_s, ctrl.l_s, ctrl.u_s) == 0
    assert not predictor.predict(pr, ctrl.q_s, ctrl.l_s, ctrl.u_s)
    y = np.zeros(lay.m)
    y[lay.row_in] = 1.0  # the first input row active at its upper bound
    assert predictor.setup(pr, z, y, ctrl.Px_s, ctrl.Ax_s, ctrl.l_s, ctrl.u_s) == lay.row_in + 1
    Ax = ctrl.Ax_s.copy()
    Ax[lay.A_indices == lay.row_in] = 0.0
    assert predictor.setup(pr, z, y, ctrl.Px_s, Ax, ctrl.l_s, ctrl.u_s) == 0
    Px = ctrl.Px_s.copy()
    Px[lay.P_indptr[lay.col_u(0) + 1] - 1] *= -1.0  # a diagonal entry of the first block negated
    assert predictor.setup(pr, z, y, Px, ctrl.Ax_s, ctrl.l_s, ctrl.u_s) == 0


def _lockstep_against_admm(ocp, x0, steps, plant_p=None, terminal="polytope"):
    """The compiled presolve controller (predictor) and a reference presolve controller whose predictor
    is switched off after every prepare (the ADMM continuation), fed the same measured states (the plant
    driven by the predictor's inputs, with parameters plant_p).  Returns (predictor controller, reference,
    the two input sequences)."""
    ctrl = RTIController(ocp, terminal=terminal, presolve=True)
    ref = RTIController(ocp, terminal=terminal, presolve=True)
    x = np.array(x0, dtype=float)
    ctrl.reset(x), ref.reset(x)
    ctrl.prepare(), ref.prepare()
    ref._pred_arrays["n_active"][0] = 0
    u_pred, u_ref = [], []
    for _ in range(steps):
        u_pred.append(ctrl.feedback(x))
        u_ref.append(ref.feedback(x))
        ctrl.prepare(), ref.prepare()
        ref._pred_arrays["n_active"][0] = 0
        x = plant_after(ocp, x, u_pred[-1], plant_p)
    return ctrl, ref, np.array(u_pred), np.array(u_ref)


#: Applied inputs of the predictor against the ADMM continuation, relative to the input range: both are
#: solutions of the same QPs to OSQP's tolerance 1e-3 (scaled), not the same solution (at a presolved
#: QP the presolve's own solution is 3.7e-3 off the exact one in the scaled variables,
#: test_rejects_...), and the loop carries the difference on through plans and duals.  Measured over the
#: Table 1 loops below: at most 3.0e-4 with the plant equal to the model, 3.0e-3 with it 5 % off.
INPUT_AGREEMENT = 1e-2


@pytest.mark.parametrize("x0", STATES, ids=[f"state{i}" for i in range(len(STATES))])
def test_closed_loop_uses_the_predictor_and_agrees_with_admm(x0):
    """A-realtime, presolve, fine polytope, each Table 1 state, 4 s (20 steps): every step solved,
    the predictor used in at least 80 % of the steps, the inputs within INPUT_AGREEMENT (of the input
    range) of the ADMM continuation's, which never uses the predictor."""
    ocp = robot_problem("A", "realtime")
    ctrl, ref, u_pred, u_ref = _lockstep_against_admm(ocp, x0, 20)
    rec = ctrl.records
    assert np.all(rec.view("status") == SOLVED) and np.all(ref.records.view("status") == SOLVED)
    assert rec.view("predicted").mean() >= 0.8 and ref.records.view("predicted").sum() == 0
    assert np.all(rec.view("iterations")[rec.view("predicted") == 1] == 0)
    err = np.abs(u_pred - u_ref).max(axis=0) / (ocp.u_max - ocp.u_min)
    assert err.max() <= INPUT_AGREEMENT


def test_plant_mismatch_is_verified_or_falls_back():
    """A-realtime, presolve, the ellipsoid row and the fine polytope: the plant's parameters 5 % off
    the model's (so x differs from the presolve's prediction), 20 steps from each Table 1 state: every
    step solved, inputs within INPUT_AGREEMENT of the ADMM continuation's; the predictor is still used
    in some steps and declines (falls back to ADMM) in others."""
    ocp = robot_problem("A", "realtime")
    p = ocp.model.p * 1.05
    used = declined = 0
    for terminal in ("ellipsoid", "polytope"):
        for x0 in STATES:
            ctrl, ref, u_pred, u_ref = _lockstep_against_admm(ocp, x0, 20, p, terminal)
            rec = ctrl.records
            assert np.all(rec.view("status") == SOLVED)
            err = np.abs(u_pred - u_ref).max(axis=0) / (ocp.u_max - ocp.u_min)
            assert err.max() <= INPUT_AGREEMENT
            predicted = rec.view("predicted")
            used += int(predicted.sum())
            declined += int((predicted == 0).sum())
            assert np.all(rec.view("iterations")[predicted == 0] > 0)
    assert used > 0 and declined > 0


def test_block_factors_and_a_wrong_sensitivity():
    """P's block Cholesky factors equal NumPy's of the dense blocks (P is block diagonal: the dense
    P off the blocks is zero) and a non-positive-definite block is refused; a sensitivity corrupted in
    its equality duals (orthogonal to their bounds: primal point, signs and gap kept, stationarity broken) is rejected
    by the dual-residual test, which agrees with the test computed here."""
    ctrl, _ = _presolved(robot_problem("A", "realtime"), STATES[2], 0)
    lay, pr, pa = ctrl.layout, ctrl._pred, ctrl._pred_arrays
    P = sp.csc_matrix((ctrl.Px_s, lay.P_indices, lay.P_indptr), shape=(lay.n, lay.n)).toarray()
    P = P + np.triu(P, 1).T
    bs = pa["block_start"]
    mask = np.zeros_like(P, dtype=bool)
    for s, e in zip(bs[:-1], bs[1:]):
        mask[s:e, s:e] = True
        np.testing.assert_allclose(np.tril(pa["L"][s:e, :e - s]), np.linalg.cholesky(P[s:e, s:e]), rtol=1e-12,
                                   atol=1e-14)
    assert np.all(P[~mask] == 0.0) and bs.size - 1 == lay.N + 1 + lay.N + 1  # intervals, dx_N, slacks
    Px = ctrl.Px_s.copy()
    Px[lay.P_indptr[lay.col_u(0) + 1] - 1] *= -1.0
    assert not predictor._factor_p_blocks(pr, Px)
    assert predictor._factor_p_blocks(pr, ctrl.Px_s)
    # the equality rows' duals moved along a direction orthogonal to their bounds: the primal point,
    # the signs and the duality gap (b'y) stay, stationarity P z + q + A'y = 0 is broken
    k = pa["n_active"][0]
    delta = np.zeros(lay.nx)
    delta[0] = 1e-2
    ok, z, y, qp = _predict(ctrl, delta)
    assert ok
    eq = np.flatnonzero(pa["row_kind"][pa["active"][:k]] == predictor.EQUALITY)
    b = qp[3][pa["active"][eq]]
    w = np.random.default_rng(1).standard_normal(eq.size)
    w -= (w @ b) / (b @ b) * b
    pa["y_base"][eq] += w / np.abs(w).max()
    predictor.affine_maps(pr, k, ctrl.Px_s, ctrl.Ax_s)  # the products formed from it, as the set-up would
    ok, z, y, qp = _predict(ctrl, delta)
    eps = (REALTIME_SETTINGS["eps_abs"], REALTIME_SETTINGS["eps_rel"])
    assert not ok and not _passes_osqp_test(*qp, z, y, *eps)


def test_prediction_leaving_the_carried_cap_goes_to_admm():
    """Fine polytope, A-realtime, the fourth Table 1 state 10 steps in: for an initial state whose
    prediction passes OSQP's test but whose terminal node leaves the carried facets' cap
    (check_solution, found along random directions), the feedback does not use it: ADMM continues and
    reselects; the compiled and the Python path make the same step, bit for bit."""
    ocp = robot_problem("A", "realtime")
    ctrls = [RTIController(ocp, terminal="polytope", presolve=True, compiled=flag) for flag in (True, False)]
    for ctrl in ctrls:
        x = STATES[3].copy()
        ctrl.reset(x)
        ctrl.prepare()
        for _ in range(10):
            u = ctrl.feedback(x)
            ctrl.prepare()
            x = plant_after(ocp, x, u)
    c, p = ctrls
    lay, fp, N = c.layout, c.fine, ocp.N
    rng = np.random.default_rng(0)
    for _ in range(40):
        delta = rng.standard_normal(lay.nx)
        ok, z, _, _ = _predict(c, delta)
        if ok and check_solution(z, c.scaling.D, N * lay.nw, c.xs[N], c._yN, c._JN, fp.geometry, fp.igeometry,
                                 c.facet_ids[:enforced_facets(c.h_poly)], np.zeros(lay.nx), np.zeros(lay.nx), np.zeros((1, lay.nx)), np.zeros(1),
                                 np.zeros(1, dtype=np.int64), np.zeros(lay.nx + 3), np.zeros(2 * lay.nx, dtype=np.int64)):
            break
    else:
        pytest.fail("no prediction leaving the cap along 40 directions")
    x = c.xs[0] + (c._pred_arrays["l_base"] + delta) / c.E_x0
    reselections = c._reselections
    uc, up = c.feedback(x), p.feedback(x)
    np.testing.assert_array_equal(uc, up)
    assert c.records.view("predicted")[-1] == 0 and p.records.view("predicted")[-1] == 0
    assert c.records.view("iterations")[-1] > 0 and c._reselections > reselections
    assert c.records.view("status")[-1] == SOLVED
