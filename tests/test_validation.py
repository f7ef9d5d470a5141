"""The RTI solves the same problem as the exact NMPC: RTI vs reference NLP at t = 0 and in closed loop,
and Lemma 2 / inequality (17) along the NLP closed loop.

Every test prints one line of measured numbers (``pytest -s`` shows them; docs/validation.md holds
the tables).  Tolerances are justified in each docstring, from measurement (numbers below are from
this machine, OSQP 1.1.3, SciPy SLSQP) or first principles.

Accuracy of the reference: ``solve_nlp`` stops when an SLSQP iteration changes the objective by
less than tol relative; its inputs are then accurate to about sqrt(tol) of their range (nlp.py).
At t = 0 we use tol = 1e-10 (inputs to ~1e-5 of the range).  The closed-loop references use
tol = 1e-6: measured against tol = 1e-8 the closed-loop costs agree to 4e-5 relative and the
inputs after entering Omega to 3e-5 of the range -- below every closed-loop tolerance here by a
factor >= 10 -- while a 10 s loop takes ~0.6-15 s instead of ~2-20 s.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest
from scipy.optimize import minimize

from rti_qih.closed_loop import simulate
from rti_qih.models import robot_arm_cart
from rti_qih.nlp import NLPController, ShootingProblem, solve_nlp
from rti_qih.ocp import make_ocp
from rti_qih.robot_example import robot_problem, terminal_polytope
from rti_qih.rti import RTIController
from reference_values import TABLE1_MIN_HORIZON_S

STATES = robot_arm_cart.table1_states()
T0_NLP_TOL = 1e-10
CL_NLP_TOL = 1e-6


def _plan_cost(ocp, x0, us):
    """Objective (3) of the inputs us (N, nu) on the RK4 rollout from x0 (single shooting: the
    RTI's multiple-shooting defects do not enter), and the rollout nodes (N+1, nx)."""
    prob = ShootingProblem(ocp, x0)
    prob.evaluate(us)
    return prob.cost, prob.x.copy()


def _input_gap(ocp, u1, u2) -> float:
    """max |u1 - u2| as a fraction of the bound range u_max - u_min."""
    return float(np.max(np.abs(np.asarray(u1) - np.asarray(u2)) / (ocp.u_max - ocp.u_min)))


def _polytope_nlp(ocp, x0, poly, u0, *, tol=1e-12, phase1=False):
    """Problem 1 with the terminal polytope H x_N <= h instead of the ellipsoid, by SLSQP on the
    single-shooting problem of :class:`ShootingProblem` (exact gradients; the terminal Jacobian is
    H dx_N/dU).  Independent of the QP path: the like-with-like reference for the RTI with the polytope.

    phase1: instead minimise t subject to the path constraints and H x_N - h <= t (the least
    terminal violation reachable under U and X); returns t* (> 0: infeasible for this local solver).
    Otherwise returns (cost, u (N, nu), max(H x_N - h), min path margin).
    """
    prob = ShootingProblem(ocp, x0)
    s = np.tile(np.maximum(np.abs(ocp.u_min), np.abs(ocp.u_max)), ocp.N)
    box = list(zip(np.tile(ocp.u_min, ocp.N) / s, np.tile(ocp.u_max, ocp.N) / s))
    H, h, n, npath = poly.H, poly.h, s.size, prob.n_path
    z0 = np.asarray(u0).reshape(-1) / s

    def ev(z):
        prob.evaluate(z * s)

    def dxN(z):  # d x_N / d z
        ev(z)
        return prob._Phi * s

    if phase1:
        def cons(w):
            ev(w[:n])
            return np.concatenate([prob.cons[:npath], w[n] + h - H @ prob.x[-1]])

        def jac(w):
            ev(w[:n])
            Jp = prob.jac[:npath] * s
            return np.vstack([np.hstack([Jp, np.zeros((npath, 1))]), np.hstack([-H @ dxN(w[:n]), np.ones((h.size, 1))])])

        res = minimize(lambda w: w[-1], np.append(z0, 1.0), jac=lambda w: np.eye(n + 1)[-1], method="SLSQP",
                       bounds=box + [(None, None)], constraints=[{"type": "ineq", "fun": cons, "jac": jac}],
                       options={"ftol": 1e-12, "maxiter": 500})
        return float(res.x[-1])
    ev(z0)
    J0 = prob.cost

    def cons(z):
        ev(z)
        return np.concatenate([prob.cons[:npath], h - H @ prob.x[-1]])

    def jac(z):
        ev(z)
        return np.vstack([prob.jac[:npath] * s, -H @ dxN(z)])

    res = minimize(lambda z: (ev(z), prob.cost / J0)[1], z0, jac=lambda z: (ev(z), prob.grad * s / J0)[1],
                   method="SLSQP", bounds=box, constraints=[{"type": "ineq", "fun": cons, "jac": jac}],
                   options={"ftol": tol, "maxiter": 1000})
    assert res.status == 0, res.message
    ev(res.x)
    return prob.cost, (res.x * s).reshape(ocp.N, -1), float(np.max(H @ prob.x[-1] - h)), float(prob.cons[:npath].min())


# ---------------------------------------------------------------------------------------------
# t = 0: the start-up SQP on the QP path reaches the NLP optimum
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("index", range(4))
@pytest.mark.parametrize("controller", ["A", "B"])
def test_startup_sqp_reaches_nlp_optimum(controller, index):
    """RTI ``reset`` (QP path iterated to convergence, one-row linearised ellipsoid) vs
    ``solve_nlp(tol=1e-10)`` (exact ellipsoid), paper configuration.

    Tolerances (the issue's): cost relative difference <= 1e-5, inputs within 1e-4 of the bound
    range.  Measured: cost 5e-16 .. 1e-9 relative, inputs 2e-8 .. 6e-6 of the range; the NLP's own
    input accuracy at tol 1e-10 is ~1e-5 of the range (sqrt(tol)), so the input tolerance has a
    margin of 10 over the reference's noise and the cost tolerance of 1e4 over the measurement.
    The RTI cost is evaluated on the RK4 rollout of its inputs, and its plan must meet the exact
    terminal constraint on that rollout (E <= alpha (1 + 1e-6): at convergence the linearised row is
    the exact constraint, up to the start-up tolerance 1e-6 on the step).
    """
    ocp = robot_problem(controller, "paper")
    x0 = STATES[index]
    ref = solve_nlp(ocp, x0, tol=T0_NLP_TOL)
    assert ref.status == "optimal" and ref.feasible
    ctrl = RTIController(ocp, terminal=None)
    rep = ctrl.reset(x0)
    assert rep.converged, rep
    _, us = ctrl.plan
    cost, xr = _plan_cost(ocp, x0, us)
    rel = abs(cost - ref.cost) / ref.cost
    du = _input_gap(ocp, us, ref.u)
    level = float(ocp.terminal.level(ocp.model, xr[-1]))
    print(f"\n[t=0 ellipsoid] {controller} state {index}: NLP {ref.cost:.8f} RTI {cost:.8f} rel {rel:.1e} "
          f"du/range {du:.1e} E(x_N)/alpha {level / ocp.terminal.alpha:.6f} SQP it {rep.iterations}")
    assert rel <= 1e-5
    assert du <= 1e-4
    assert level <= ocp.terminal.alpha * (1 + 1e-6)


POLY_CASES = [("A", 1.2, i) for i in range(4)] + [("B", 2.0, i) for i in range(4)] + [("A", 1.0, 0)]


@pytest.mark.parametrize("controller,horizon,index", POLY_CASES)
def test_polytope_costs_at_least_the_ellipsoid(controller, horizon, index):
    """RTI ``reset`` with the 32-facet inner polytope vs (a) the ellipsoid NLP at the same horizon and
    (b) an independent SLSQP solve with the same polytope (``_polytope_nlp``).

    (a) The polytope lies inside the ellipsoid (vertex-verified), so every plan feasible for the
    polytope is feasible for the ellipsoid: the polytope optimum can only cost more.  Asserted:
    J_poly >= J_ell (1 - 1e-9) (1e-9 covers the ellipsoid reference's tolerance 1e-10 relative).
    Measured gaps: A (1.2 s) +4.9 .. +13.2 %, A (1 s, state 1) +22.4 %, B (2 s) +1.4 .. +2.2 %.
    (b) Like with like: cost relative difference <= 1e-5 and inputs within 1e-4 of the range, the
    tolerances of the ellipsoid comparison (measured: cost <= 2.4e-6 relative, inputs <= 7e-6 of
    the range; the largest for B state 2, where the RTI plan ends 1.7e-7 inside a facet).
    Controller A uses T_p = 1.2 s: at 1 s the polytope problem is infeasible for Table 1 states 3
    and 4 (indices 2, 3; :func:`test_polytope_infeasible_at_1s`); Table 1 state 1 is also checked at 1 s.
    Table 1 states are numbered 1-4 in docstrings, ``index`` 0-3 in code.
    """
    ocp = robot_problem(controller, "paper", horizon=horizon)
    poly = terminal_polytope(controller)
    x0 = STATES[index]
    ell = solve_nlp(ocp, x0, tol=T0_NLP_TOL)
    assert ell.status == "optimal"
    ctrl = RTIController(ocp, terminal=poly)
    rep = ctrl.reset(x0)
    assert rep.converged, rep
    _, us = ctrl.plan
    cost, xr = _plan_cost(ocp, x0, us)
    ref_cost, ref_u, ref_viol, _ = _polytope_nlp(ocp, x0, poly, ell.u)
    gap = (cost - ell.cost) / ell.cost
    rel = abs(cost - ref_cost) / ref_cost
    du = _input_gap(ocp, us, ref_u)
    viol = float(np.max(poly.H @ xr[-1] - poly.h))
    print(f"\n[t=0 polytope] {controller} T_p={horizon} state {index}: ellipsoid NLP {ell.cost:.6f} polytope "
          f"RTI {cost:.6f} (gap {100 * gap:+.2f} %) polytope NLP {ref_cost:.6f} rel {rel:.1e} du/range {du:.1e} "
          f"max(Hx_N-h) {viol:.1e}")
    assert viol <= 1e-6
    assert cost >= ell.cost * (1 - 1e-9)
    assert ref_cost >= ell.cost * (1 - 1e-9)
    assert rel <= 1e-5
    assert du <= 1e-4


@pytest.mark.parametrize("index", [2, 3])
def test_polytope_infeasible_at_1s(index):
    """Controller A, T_p = 1 s, Table 1 states 3 and 4: feasible with the exact ellipsoid, infeasible
    with the 32-facet polytope (it shrinks Omega: volume ratio 0.58).

    The least terminal violation t* = min max(H x_N - h) over U subject to the path constraints
    (``_polytope_nlp`` phase 1, from the ellipsoid optimum) is positive: measured 0.0196 (state 3)
    and 0.0618 (state 4) -- both far above SLSQP's accuracy (1e-12), so asserted t* > 1e-3.  At
    1.2 s the same states are feasible (t* < 0, :func:`test_polytope_costs_at_least_the_ellipsoid`).
    """
    ocp = robot_problem("A", "paper", horizon=1.0)
    ell = solve_nlp(ocp, STATES[index], tol=1e-8)
    assert ell.feasible
    t_star = _polytope_nlp(ocp, STATES[index], terminal_polytope("A"), ell.u, phase1=True)
    print(f"\n[t=0 polytope, A, 1 s] state {index}: least terminal violation t* = {t_star:.4g}")
    assert t_star > 1e-3


def test_polytope_startup_converges_state_2_at_1s():
    """Controller A, T_p = 1 s, Table 1 state 2 (270 deg, 0, 1.0, 0), polytope: the problem is
    feasible (phase-1 t* = -0.167), so the start-up SQP should converge to the polytope NLP optimum
    (same tolerances as :func:`test_polytope_costs_at_least_the_ellipsoid`)."""
    ocp = robot_problem("A", "paper", horizon=1.0)
    poly = terminal_polytope("A")
    x0 = STATES[1]
    ell = solve_nlp(ocp, x0, tol=T0_NLP_TOL)
    ctrl = RTIController(ocp, terminal=poly)
    assert ctrl.reset(x0).converged
    cost, _ = _plan_cost(ocp, x0, ctrl.plan[1])
    ref_cost, ref_u, _, _ = _polytope_nlp(ocp, x0, poly, ell.u)
    assert abs(cost - ref_cost) / ref_cost <= 1e-5
    assert _input_gap(ocp, ctrl.plan[1], ref_u) <= 1e-4


# ---------------------------------------------------------------------------------------------
# closed loop: RTI vs NLP
# ---------------------------------------------------------------------------------------------

class _RecordingRTI(RTIController):
    """RTIController that keeps every step's plan (for the terminal level of its nonlinear rollout)."""

    def reset(self, x0):
        self.plans = []
        return super().reset(x0)

    def step(self, x):
        u = super().step(x)
        self.plans.append(self.plan)
        return u


class _RecordingNLP(NLPController):
    """NLPController that keeps every step's predicted end node x_N (for the candidate (10))."""

    def reset(self, x0=None):
        super().reset(x0)
        self.x_end = []

    def step(self, x):
        u = super().step(x)
        self.x_end.append(self.last.x[-1].copy())
        return u


@lru_cache(maxsize=None)
def _closed_loops(controller: str, config: str, index: int) -> dict:
    """RTI and NLP closed loops of 10 s from Table 1 state ``index``, and derived gaps (cached)."""
    ocp = robot_problem(controller, config)
    x0 = STATES[index]
    rti = _RecordingRTI(ocp, terminal="ellipsoid")
    r_rti = simulate(rti, ocp, x0, 10.0)
    nlp = _RecordingNLP(ocp, tol=CL_NLP_TOL)
    r_nlp = simulate(nlp, ocp, x0, 10.0)
    term = ocp.terminal
    node_levels = rti.terminal_levels()
    rollout_levels = np.array([term.level(ocp.model, _plan_cost(ocp, xs[0], us)[1][-1]) for xs, us in rti.plans])
    return {"ocp": ocp, "rti": rti, "nlp": nlp, "r_rti": r_rti, "r_nlp": r_nlp,
            "node_levels": node_levels, "rollout_levels": rollout_levels}


#: (controller, config): (closed-loop cost gap bound (relative), input bound after entering Omega
#: (fraction of range)).  Measured maxima over the four states (the linearised ellipsoid row, with the
#: start-up rehearsal): A-realtime 1.1e-4 / 1.04e-3, A-paper 3.1e-3 / 1.1e-3, B-paper 3.5e-4 / 1.8e-4;
#: bounds about 2-4x the maxima (B-paper's input bound 1.7x).
CL_BOUNDS = {("A", "realtime"): (4e-4, 4e-3), ("A", "paper"): (1e-2, 4e-3), ("B", "paper"): (1e-3, 3e-4)}
#: Largest excess of the terminal level of the RTI plans' nonlinear rollouts over alpha, relative
#: (measured maxima over the four states: A-realtime 4.2e-9 (the rehearsal's converged first steps
#: keep its plans on the boundary), A-paper 0.0179, B-paper 0.0040; bounds 2x, A-realtime 1e-6).
ROLLOUT_EXCESS = {("A", "realtime"): 1e-6, ("A", "paper"): 0.035, ("B", "paper"): 0.01}


@pytest.mark.parametrize("controller,config,index", [
    pytest.param(c, cfg, i, marks=[] if cfg == "realtime" or i == 0 else pytest.mark.slow)
    for c, cfg in CL_BOUNDS for i in range(4)])  # the paper's configurations from state 0 (the rest: -m slow)
def test_closed_loop_rti_matches_nlp(controller, config, index):
    """10 s closed loop, RTI with the linearised ellipsoid row (one QP per sample after a converged
    start-up and its rehearsal) vs the exact NMPC (NLP to tol 1e-6 at every sample); the fine
    polytope's closed loops are tests/test_fine_polytope.py's.

    Why they differ: the RTI takes one Gauss-Newton step per sample, so its plan satisfies the
    dynamics and the terminal row only in linearised form until the next steps close the
    defects.  While the terminal constraint is active (before the state enters Omega) the RTI's
    predicted terminal level on the nonlinear rollout can exceed alpha (measured up to +1.8 % of
    alpha for A-paper, +0.4 % for B-paper; A-realtime's plans stay on the boundary): the RTI then
    effectively uses a slightly larger terminal set, and its closed-loop cost can be *lower* than
    the NMPC's (A-paper states 3 and 4: -0.3 %; the NMPC is optimal for its finite-horizon problem,
    not for the closed-loop cost).
    Bounds (CL_BOUNDS): the cost gap |J_rti - J_nlp| / J_nlp and, from the later of the two entry
    times into Omega on, the input gap, each at 2-4x the measured maximum over the four states.
    After entry the terminal constraint is inactive for both, the two feedbacks are the same
    smooth optimal feedback up to the RTI's one-step linearisation error, and the remaining
    input gap is the response to the state difference accumulated before entry, which decays
    with the closed loop.  Also: both respect U and X on the fine plant grid (the soft constraints
    of the RTI are never active here: max violation 0), every RTI step is "solved", the records
    hold each step's plan end node, the rollout levels stay within ROLLOUT_EXCESS of alpha, at most
    alpha / 2 once inside Omega (measured <= 0.40 alpha), and over the last 10 steps the plan's
    nodes and its rollout agree to 1e-5 alpha in level (measured <= 1.1e-6: the defects closed).
    """
    d = _closed_loops(controller, config, index)
    ocp, r_rti, r_nlp = d["ocp"], d["r_rti"], d["r_nlp"]
    cost_bound, input_bound = CL_BOUNDS[(controller, config)]
    gap = (r_rti.cost - r_nlp.cost) / r_nlp.cost
    assert r_rti.terminal_reached and r_nlp.terminal_reached
    k_in = int(round(max(r_rti.terminal_time, r_nlp.terminal_time) / ocp.delta))
    du_all = _input_gap(ocp, r_rti.u, r_nlp.u)
    du_in = _input_gap(ocp, r_rti.u[k_in:], r_nlp.u[k_in:])
    alpha = ocp.terminal.alpha
    node, roll = d["node_levels"], d["rollout_levels"]
    print(f"\n[closed loop] {controller}-{config} state {index}: J_nlp {r_nlp.cost:.6f} J_rti {r_rti.cost:.6f} "
          f"gap {100 * gap:+.3f} % | du/range all {du_all:.2e}, after t={k_in * ocp.delta:.1f} s in Omega "
          f"{du_in:.2e} | max predicted E/alpha: node {node.max() / alpha:.4f}, rollout {roll.max() / alpha:.4f}")
    assert set(d["rti"].records.status_names()) == {"solved"}
    assert all(r["status"] == "optimal" for r in d["nlp"].records)
    assert r_rti.max_state_violation == 0.0 and r_rti.max_input_violation == 0.0
    assert r_nlp.max_state_violation == 0.0 and r_nlp.max_input_violation == 0.0
    # the records hold each step's plan: its last node, exactly
    np.testing.assert_array_equal(d["rti"].records.view("plan_xN"), np.array([xs[-1] for xs, _ in d["rti"].plans]))
    assert roll.max() <= alpha * (1 + ROLLOUT_EXCESS[(controller, config)])
    assert roll[k_in:].max() <= 0.5 * alpha  # inside Omega the plans end well inside it
    assert np.abs(roll - node)[-10:].max() <= 1e-5 * alpha  # the defects have closed
    assert abs(gap) <= cost_bound
    assert du_in <= input_bound


# ---------------------------------------------------------------------------------------------
# Lemma 2 / inequality (17) along the NLP closed loop
# ---------------------------------------------------------------------------------------------

def _interval_costs(ocp, res) -> np.ndarray:
    """Integral of F over each sampling interval along the plant's fine grid (Simpson), (K,)."""
    model, K = ocp.model, res.u.shape[0]
    sub = (res.x_fine.shape[0] - 1) // K
    hp = ocp.delta / sub
    out = np.empty(K)
    for k in range(K):
        xf = res.x_fine[k * sub:(k + 1) * sub + 1]
        y, _, _ = model.stage_output(xf, np.repeat(res.u[k][None], sub + 1, axis=0), ocp.terminal.kind)
        F = np.einsum("ni,ij,nj->n", y, ocp.W, y)
        out[k] = hp / 3.0 * (F[0] + F[-1] + 4.0 * F[1:-1:2].sum() + 2.0 * F[2:-1:2].sum())
    return out


def _lemma2(controller: str, config: str, index: int):
    """(r, rho, V): r_k = V(x_k+1) - V(x_k) + int_k F along the NLP closed loop; rho_k the excess of the
    appended interval of the candidate (10) with the input k(x_N) held over delta:
    q(x_N, k(x_N)) + E(x_N+1) - E(x_N); V_k the NLP optimum at x_k."""
    d = _closed_loops(controller, config, index)
    ocp, nlp = d["ocp"], d["nlp"]
    V = np.array([r["cost"] for r in nlp.records])
    q = _interval_costs(ocp, d["r_nlp"])
    r = V[1:] - V[:-1] + q[:-1]
    one = make_ocp(ocp.model, ocp.terminal, ocp.delta, ocp.h, 1)
    rho = np.empty(len(nlp.x_end) - 1)
    for k, xN in enumerate(nlp.x_end[:-1]):
        u = np.clip(ocp.terminal.law(ocp.model, xN), ocp.u_min, ocp.u_max)
        prob = ShootingProblem(one, xN)
        prob.evaluate(u[None, :])
        rho[k] = prob.cost - float(ocp.terminal.level(ocp.model, xN))
    return r, rho, V


@pytest.mark.parametrize("index", range(4))
def test_lemma2_B_value_decreases_with_margin(index):
    """Controller B, paper configuration: V(x(t+delta)) - V(x(t)) <= -int F holds with margin.

    First principles: with (A_K + kappa I)'P + P(A_K + kappa I) = -(Q + K'RK) and alpha chosen so that
    x'P phi(x) <= kappa x'P x on Omega, dE/dt <= -F - 2 (kappa x'Px - x'P phi) along u = Kx, i.e.
    the terminal cost over-estimates the cost-to-go by a margin of first order in delta E(x_N),
    which dominates the O(delta^2) excess of holding Kx_N over the appended interval.  Measured:
    r_k <= -4.4e-3 V_k at every step of all four loops (NLP tol 1e-8).  Asserted: r_k < 0 and
    r_k <= -1e-3 V_k (the NLP's V is accurate to ~1e-6 V relative at tol 1e-6), and the NLP
    optimum never exceeds the candidate (10): r_k <= rho_k + 2e-6 V_k.  Measured at tol 1e-6:
    max r_k / V_k = -4.43e-3 .. -4.45e-3, and rho_k < 0 throughout (max -1.3e-7 .. -1.8e-7): for B
    even the held appended interval decreases the value.
    """
    r, rho, V = _lemma2("B", "paper", index)
    print(f"\n[Lemma 2] B-paper state {index}: max r {r.max():.3e}, max r/V {np.max(r / V[:-1]):.3e}, "
          f"max rho {rho.max():.3e}")
    assert np.all(r < 0)
    assert np.all(r <= -1e-3 * V[:-1])
    assert np.all(r <= rho + 2e-6 * V[:-1] + 1e-9)


@pytest.mark.parametrize("index", range(4))
def test_lemma2_A_residual_is_the_hold_excess(index):
    """Controller A, paper configuration (delta = 0.1 s): (17) holds up to a small positive residual.

    E_A(x) = z'Pz is the exact continuous-time cost-to-go of v = Kz ((4) with equality), but the
    discretised Problem 1 continues with piecewise-constant inputs: the candidate (10) appends
    k(x_N) *held* over delta, which costs q + E(x_N+1) - E(x_N) = rho_k > 0 (O(delta^2) E(x_N)).
    By optimality V(x_k+1) <= J(candidate) = V(x_k) - int_k F + rho_k, so the residual
    r_k = V(x_k+1) - V(x_k) + int_k F is bounded by rho_k -- asserted up to the NLP's accuracy
    (2e-6 V_k: tol 1e-6 relative on each of the two values) and 1e-9 (plant vs RK4 prediction).
    Measured: max r = 2.5e-5 .. 6.9e-5 over the four states (tol 1e-6; 2.7e-5 .. 3.6e-5 at tol
    1e-8), positive from the 4th-8th sample on, max rho = 1.2e-4 .. 2.1e-4; at tol 1e-6 the NLP
    accepts the candidate once the terminal constraint is inactive (r = rho to 1e-17: by Bellman's
    principle (14) the shifted plan is optimal up to the O(rho) appended interval).  Asserted:
    rho > 0 and 0 < max r <= 2e-4 (about 3x the measured maximum; the issue's order 1e-4).
    """
    r, rho, V = _lemma2("A", "paper", index)
    print(f"\n[Lemma 2] A-paper state {index}: max r {r.max():.3e} (k={int(r.argmax())}), max rho {rho.max():.3e}, "
          f"max (r - rho) {np.max(r - rho):.3e}")
    assert np.all(rho > 0)
    assert np.all(r <= rho + 2e-6 * V[:-1] + 1e-9)
    assert 0 < r.max() <= 2e-4


# ---------------------------------------------------------------------------------------------
# the reproduction functions (Table 1, Fig. 1) on short runs
# ---------------------------------------------------------------------------------------------

def test_table1_short_run(monkeypatch):
    """table1 on one state and 1 s: the plant respects X on every closed loop (max violation 0),
    and min_horizon_s is what the horizon study returns for the requested states (the study itself,
    about 20 s per state, is checked in tests/test_horizon.py: TABLE1_MIN_HORIZON_S by bisection,
    and in full by the slow `table1 --json` test).  The paper's CPU times and their ratios are
    copied constants and the implementation's arithmetic, so they are not asserted; the text
    table is."""
    from rti_qih import reproduction

    asked = []
    monkeypatch.setattr(reproduction, "min_horizons",
                        lambda states: asked.append(list(states)) or {c: [v[i] for i in states]
                                                                      for c, v in TABLE1_MIN_HORIZON_S.items()})
    d = reproduction.table1([0], duration=1.0)
    (row,) = d["rows"]
    assert row["max_state_violation"] == 0.0
    assert asked == [[0]] and d["min_horizon_s"] == {"A": [0.9], "B": [1.6]}
    text = reproduction.format_table1(d)
    assert "(0, 0, 0.3, 0)" in text and "426.93" in text and "A: 0.9" in text
    with pytest.raises(ValueError):
        reproduction.table1([4])


def test_fig1_writes_two_pngs(tmp_path):
    """fig1 writes the chosen state's figure and the 4-panel overview as PNG files."""
    from rti_qih.reproduction import fig1

    paths = fig1(tmp_path / "f.png", 3, solver="rti", duration=1.0)
    assert paths == [str(tmp_path / "f.png"), str(tmp_path / "f_all.png")]
    for p in paths:
        with open(p, "rb") as fh:
            assert fh.read(8) == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError):
        fig1(tmp_path / "missing" / "f.png")
