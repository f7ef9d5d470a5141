"""A readable reference of the controller's real-time phases, for the lockstep tests (not in the package).

The package runs prepare and feedback as compiled calls only (rti_qih.rti_phases).  This oracle is
the same algorithm written in Python over OSQP's Python-level solver methods, operation by operation
in the compiled phases' order, so that a test can hold the compiled phases to it bit for bit
(tests/test_native_osqp.py, "lockstep"): shift, linearisation and QP write, OSQP's update, the
presolve with its tangential predictor, the state embedding, the solve, the fine polytope's facet
selection, solution check and reselection, the full step or the fallback, recovery and the penalty
schedule, and the record.  :class:`OracleController` is an RTIController whose prepare() and
feedback(x) are these; its start-up (reset: the SQP and the rehearsal) is the package's, so that both
controllers start every loop from the same state.  The SQP's start-up flag is never set here: the
oracle's phases are the real-time ones."""
from __future__ import annotations

import math
import time

import numba as nb
import numpy as np

from rti_qih import predictor
from rti_qih.fine_polytope import (MAX_RESELECTIONS, carries_rehearsal, carry_facets, check_solution,
                                   enforced_facets, facet_multiplier, inside_by_model, radial_row, relax_far_facets,
                                   relaxed, select_facets)
from rti_qih.osqp_solver import SOLVED, TIME_LIMIT_REACHED, SolveInfo
from rti_qih.qp import appended_stage_duals, write_qp_values, write_slack_weights, write_terminal_rows
from rti_qih.rti import RTIController
from rti_qih.rti_phases import rehearsed_step, rehearsed_warm_start, shift_warm_start
from rti_qih.validation import as_finite_array


@nb.njit(cache=True)
def _embed_state(x, x0bar, E_x0, D_x0, l_s, u_s, z_ws, h1, Jh1, h_min, h_max):
    """Initial-state rows dx_0 = x - xbar_0 (scaled bounds l_s = u_s) and the primal warm start.

    Returns the largest violation of the path bounds one integration step after x with the
    planned input, to first order: h1 + Jh1[:, :nx] (x - xbar_0) with h1 (nh,), Jh1 (nh, nw) the
    path functions and their Jacobian at grid point 1 of the linearisation (a violation the input
    cannot prevent: docs/design.md §11)."""
    nx = x.shape[0]
    for i in range(nx):
        d = x[i] - x0bar[i]
        l_s[i] = d * E_x0[i]
        u_s[i] = l_s[i]
        z_ws[i] = d / D_x0[i]
    violation = 0.0
    for i in range(h1.shape[0]):
        v = h1[i]
        for j in range(nx):
            v += Jh1[i, j] * (x[j] - x0bar[j])
        violation = max(violation, v - h_max[i], h_min[i] - v)
    return violation


@nb.njit(cache=True)
def _apply_step(zhat, D, xs, us, u_min, u_max, u_apply, inv_path_l1, inv_term_l1, z_ws):
    """Full step: xs, us += D zhat (unscaled); u_apply = us[0] clipped to U; the slacks of zhat
    into the primal warm start z_ws (absolute values, unlike the trajectory deviations).

    Returns (largest slack in constraint units, largest move of the input into U); the slack
    variables are the path slacks (weight 1/inv_path_l1) then the terminal one."""
    N, nx, nu = us.shape[0], xs.shape[1], us.shape[1]
    nw = nx + nu
    for k in range(N):
        for i in range(nx):
            xs[k, i] += zhat[k * nw + i] * D[k * nw + i]
        for j in range(nu):
            us[k, j] += zhat[k * nw + nx + j] * D[k * nw + nx + j]
    c0 = N * nw
    for i in range(nx):
        xs[N, i] += zhat[c0 + i] * D[c0 + i]
    slack = 0.0
    for s in range(c0 + nx, zhat.shape[0] - 1):
        slack = max(slack, zhat[s] * D[s] * inv_path_l1)
        z_ws[s] = zhat[s]
    last = zhat.shape[0] - 1
    z_ws[last] = zhat[last]
    slack = max(slack, zhat[last] * D[last] * inv_term_l1)
    projection = 0.0
    for j in range(nu):
        v = min(max(us[0, j], u_min[j]), u_max[j])
        projection = max(projection, abs(v - us[0, j]))
        u_apply[j] = v
    return slack, projection


class OracleController(RTIController):
    """RTIController with prepare() and feedback(x) written in Python (module docstring); step(x) is
    the two.  Its solver's Python-level methods are called (any backend)."""

    def prepare(self) -> None:
        self._prepare(self.presolve)

    def feedback(self, x) -> np.ndarray:
        t0 = time.perf_counter_ns()
        x = as_finite_array(x, "x", (self.model.nx,))
        info = self._solve_at(x, recover=True)
        if self.presolve:  # the next prediction starts here
            self._x_last[:] = x
        self._shift_pending = True
        self._steps += 1
        self._record(info, time.perf_counter_ns() - t0)
        return self.u_apply.copy()

    def step(self, x) -> np.ndarray:
        self.prepare()
        return self.feedback(x)

    def _write_args(self):
        o, lay, lin = self.ocp, self.layout, self.lin
        return (lin.Ssub, lin.g, lin.H, lin.hsub, lin.Jhsub, lin.defects, self.us, self.xs[o.N], self.dE, self.HE,
                o.terminal.alpha, lay.grid, lay.critical_path_rows, o.u_min, o.u_max, o.h_min, o.h_max, self.H_poly,
                self.h_poly, lay.linearised_ellipsoid, o.slack_l2, o.terminal_slack_l2, lay.pos_dynA, lay.pos_dynB,
                lay.pos_path, lay.pos_path_s, lay.pos_Pblk, lay.pos_Pterm, lay.pos_Pslack, lay.pos_term,
                lay.pos_term_s, lay.row_dyn, lay.row_in, lay.row_path, lay.row_term, lay.col_s0, self.Px, self.Ax,
                self.q, self.l, self.u, self._P_factor, self._A_factor, self._q_factor, self._E_row, self.Px_s,
                self.Ax_s, self.q_s, self.l_s, self.u_s)

    def _linearise_py(self, rehearsed: int = -1) -> None:
        """Linearise at (xs, us) and write all QP values (unscaled and scaled for OSQP) except
        the initial-state rows; rehearsed: the start-up rehearsal's entry of this step, or -1."""
        o, lin = self.ocp, self.lin
        lin.evaluate(self.xs, self.us, o.h)
        self._last_level = self.model.kernels.terminal_cost(self.kind, self.xs[o.N], self.P, self.model.p,
                                                            self.dE, self.HE)
        if self.fine is not None:
            if self._select_facets(rehearsed) == 0:
                self._same_facets += 1
            else:
                self._same_facets = 0
            # away from the boundary only the radial row (the first) is enforced
            relax_far_facets(self._last_level, self.ocp.terminal.alpha, self.H_poly, self.h_poly, self.y_ws,
                             self.layout.row_term)
        self._term_norm = write_qp_values(self._last_level, self._mu, self._weights[0], self._weights[1],
                                          *self._write_args())

    def _select_facets(self, rehearsed: int = -1) -> int:
        """The fine polytope's rows at the linearisation point (H_poly, h_poly and the terminal rows'
        dual warm start): for a rehearsed step (entry rehearsed >= 0) the rehearsal's facets when its
        step carried facets (carry_facets, carries_rehearsal), else in a real-time step away from the
        boundary the radial row of the linearisation point's direction alone
        (rti_qih.fine_polytope.radial_row), else the K nearest (select_facets); returns how many
        facets with a nonzero dual in the QP of the duals y_ws are no longer carried."""
        fp, xN = self.fine, self.xs[self.ocp.N]
        self.model.kernels.terminal_output_jac(self.kind, xN, self.model.p, self._yN, self._JN)
        alpha, row_term = self.ocp.terminal.alpha, self.layout.row_term
        relax = relaxed(self._last_level, alpha)
        if rehearsed >= 0 and carries_rehearsal(self._reh_ids[rehearsed]):
            rows = 1 if relax else len(self.h_poly)  # the relaxed rows are not rebuilt
            self.facet_ids[:] = self._reh_ids[rehearsed]
            return carry_facets(self.facet_ids, self._yN, self._JN, xN, fp.geometry, fp.igeometry,
                                self._reh_ids[rehearsed], self.H_poly[:rows], self.h_poly[:rows], self.y_ws,
                                row_term, self._sel_work, self._sel_iwork)
        if relax:
            return radial_row(self._last_level, self.dE, xN, alpha, fp.offset, self._y_facet_ids, self.facet_ids,
                              self.H_poly[:1], self.h_poly[:1], self.y_ws, row_term)
        return select_facets(self._yN, self._JN, xN, fp.geometry, fp.igeometry, self._y_facet_ids, self.facet_ids,
                             self.H_poly, self.h_poly, self.y_ws, row_term, self._sel_work, self._sel_iwork)

    def _prepare(self, presolve: bool) -> None:
        t0 = time.perf_counter_ns()
        o = self.ocp
        shifted = self._shift_pending
        rehearsed = rehearsed_step(self._istate) if shifted else -1
        if self._shift_pending:
            if 0 <= rehearsed < self._converged:  # the rehearsal's converged plan is this step's linearisation point
                self.xs[:], self.us[:] = self._reh_xs[rehearsed], self._reh_us[rehearsed]
            else:
                self.model.kernels.shift_trajectory(self.kind, self.xs, self.us, self.K, self.model.p, o.h, o.M,
                                                    o.u_min, o.u_max)
            if rehearsed >= 0:
                rehearsed_warm_start(self._reh_xs[rehearsed], self._reh_us[rehearsed], self._reh_y[rehearsed],
                                     self._reh_z[rehearsed], self.xs, self.us, self.scaling.D, self.layout.col_s0,
                                     self.y_ws, self.z_ws)
            else:
                shift_warm_start(self.y, self.layout.dual_shift, self.dual_shift_ratio, self.y_ws, self.z_ws,
                                 self.layout.col_s0)
            self._shift_pending = False
        else:
            self.y_ws[:] = self.y
        self._linearise_py(rehearsed)
        if shifted and rehearsed < 0:
            lay = self.layout
            appended_stage_duals(self.Ax_s, self.q_s, self.y_ws, lay.row_term, lay.nf, lay.costate_row,
                                 lay.costate_col, lay.costate_diag, lay.costate_ptr, lay.costate_pos, lay.costate_src)
        self.solver.update_matrices(self.Px_s, self.Ax_s, self.q_s, self.l_s, self.u_s)
        self._presolved = False
        self._presolve_iterations = 0
        pa = self._pred_arrays
        pa["n_active"][0] = 0
        if presolve and self._has_plan:
            if shifted:  # the state the applied input leads to, by the model over delta
                self.model.kernels.rk4_simulate(self._x_last, self.u_apply, self.model.p, o.h, o.M, self._x_pred)
            else:  # the plan starts at the state it was computed for
                self._x_pred[:] = self.xs[0]
            if math.isfinite(self._x_pred.sum()):
                if self._embed(self._x_pred) > o.recovery_threshold and not self._at_recovery:
                    self._enter_recovery()
                self.solver.update_bounds(self.l_s, self.u_s)
                self.solver.warm_start(self.z_ws, self.y_ws)
                info = self.solver.solve()
                if self.fine is not None and info.status_val == SOLVED:  # the cap follows the predicted state
                    info = self._check_terminal(info)[0]
                self._presolve_iterations = info.iterations
                self._presolved = info.status_val == SOLVED
                if self._presolved:  # the tangential predictor of the feedback
                    pa["eps_abs"][0], pa["eps_rel"][0] = self.solver.settings["eps_abs"], self.solver.settings["eps_rel"]
                    zhat, y = self.solver.solution()
                    predictor.setup(self._pred, zhat, y, self.Px_s, self.Ax_s, self.l_s, self.u_s)
        self._prepare_ns = time.perf_counter_ns() - t0

    def _embed(self, x) -> float:
        o = self.ocp
        return _embed_state(x, self.xs[0], self.E_x0, self.D_x0, self.l_s, self.u_s, self.z_ws, self._h1, self._Jh1,
                            o.h_min, o.h_max)

    def _solve_at(self, x, recover: bool = False):
        """Embed x, solve, update the trajectory or fall back; sets ``u_apply``; returns SolveInfo.

        recover: adapt the L1 weights (the real-time steps; docs/design.md §11)."""
        self._violation = self._embed(x)
        recovering = recover and self._violation > self.ocp.recovery_threshold and not self._at_recovery
        if recovering:
            self._enter_recovery()  # now: the prepared QP would need a slack at weight 1e4
        self._solved_l1 = self._weights[0]
        pa = self._pred_arrays
        pa["used"][0] = 0
        if recover and self._presolved and not recovering and self._predicted_solution():
            return self._finish_solve(SolveInfo(SOLVED, 0, 0.0), x, recover,
                                      (self._check_z, self._check_y) if self.fine is not None else (pa["z"], pa["y"]))
        self.solver.update_bounds(self.l_s, self.u_s)
        if recover and self._presolved:  # continue ADMM from the presolve's iterates
            interval = self.solver.settings["check_termination"]
            if interval > 1:  # near its solution: a check at every iteration ends it soonest
                self.solver.set_check_termination(1)
                info = self.solver.solve()
                self.solver.set_check_termination(interval)
            else:
                info = self.solver.solve()
        else:
            self.solver.warm_start(self.z_ws, self.y_ws)
            info = self.solver.solve()
        solution = None
        if recover and self.fine is not None and info.status_val == SOLVED:
            info, solution = self._check_terminal(info)
        return self._finish_solve(info, x, recover, solution)

    def _predicted_solution(self) -> bool:
        """The presolve's tangential predictor at the embedded state (rti_qih.predictor.predict): True
        when it passed OSQP's termination test (and, with the fine polytope, its terminal node stays in
        the carried cap, check_solution's first check of _check_terminal, the node projected into
        _check_z); sets the predictor's ``used`` flag."""
        pa = self._pred_arrays
        if not predictor.predict(self._pred, self.q_s, self.l_s, self.u_s):
            return False
        if self.fine is not None:
            self._check_z[:] = pa["z"]
            self._check_y[:] = pa["y"]
            if self._left_cap(self._check_z):
                return False  # it left the carried cap: the ADMM continuation reselects
        pa["used"][0] = 1
        return True

    def _finish_solve(self, info, x, recover: bool, solution):
        """_solve_at's end: apply the solution (or fall back), adapt the L1 weights; returns info."""
        solved = self._use_solution(info, x, recover, solution)
        if recover:
            if solved:
                if not self._at_exact and self._violation <= self.ocp.recovery_threshold:
                    self._set_weights([min(10.0 * w, e) for w, e in zip(self._weights, self._exact_weights)])
            elif info.status_val != TIME_LIMIT_REACHED:
                self._set_weights(self._recovery_weights)
        return info

    def _left_cap(self, zhat) -> bool:
        """The terminal node of the scaled solution zhat (n,) against P_fine (check_solution over the
        enforced carried facets, unless the level's model puts it inside the ellipsoid: inside_by_model):
        True when it left the carried cap, else the node within ADMM's tolerance outside P_fine is
        projected in zhat."""
        lay, fp, N = self.layout, self.fine, self.ocp.N
        c0 = N * lay.nw
        if inside_by_model(self._last_level, self.dE, self.HE, self.ocp.terminal.alpha, zhat, self.scaling.D, c0):
            return False
        return check_solution(zhat, self.scaling.D, c0, self.xs[N], self._yN, self._JN, fp.geometry,
                              fp.igeometry, self.facet_ids[:enforced_facets(self.h_poly)], self._sel_x, self._sel_y,
                              self._top_H, self._top_h, self._top_id, self._check_work, self._sel_iwork)

    def _check_terminal(self, info):
        """The solution's terminal node against P_fine (rti_qih.fine_polytope.check_solution): while
        it has left the cap of the carried facets (its most violated facet not carried, E / alpha >
        1 + PROJECTION_LEVEL_TOL), carry the K facets nearest to it instead and solve again from the
        solution, duals carried over by facet (at most MAX_RESELECTIONS times per QP); a node within
        ADMM's tolerance outside P_fine is projected onto it.  Returns (SolveInfo of the last solve with
        the iterations and solve times summed, its solution (zhat, y) with the projected node)."""
        lay, fp, N = self.layout, self.fine, self.ocp.N
        iterations, solve_time = info.iterations, info.solve_time_s
        for attempt in range(MAX_RESELECTIONS + 1):
            zhat, y = self.solver.solution()
            if not self._left_cap(zhat) or attempt == MAX_RESELECTIONS:
                break
            self._sel_ids[:] = self.facet_ids
            select_facets(self._sel_y, self._JN, self._sel_x, fp.geometry, fp.igeometry, self._sel_ids, self.facet_ids,
                          self.H_poly, self.h_poly, y, lay.row_term, self._sel_work, self._sel_iwork)
            write_terminal_rows(self.H_poly, self.h_poly, self.xs[N], lay.pos_term, lay.row_term, self.Ax, self.u,
                                self._A_factor, self._E_row, self.Ax_s, self.u_s)
            self.solver.update_matrices(self.Px_s, self.Ax_s, self.q_s, self.l_s, self.u_s)
            self.solver.warm_start(zhat, y)
            info = self.solver.solve()
            iterations += info.iterations
            solve_time += info.solve_time_s
            self._reselections += 1
            if info.status_val != SOLVED:
                break
        return SolveInfo(info.status_val, iterations, solve_time), (zhat, y)

    def _enter_recovery(self) -> None:
        """Switch the prepared QP to the recovery weights: its slack entries, then OSQP's
        matrix update (a refactorisation)."""
        self._set_weights(self._recovery_weights)
        o, lay = self.ocp, self.layout
        write_slack_weights(self._weights[0], self._weights[1], o.slack_l2, o.terminal_slack_l2, lay.pos_path_s,
                            lay.pos_term_s, lay.pos_Pslack, self.Ax, self.Px, self._A_factor, self._P_factor,
                            self.Ax_s, self.Px_s)
        self.solver.update_matrices(self.Px_s, self.Ax_s, self.q_s, self.l_s, self.u_s)

    def _set_weights(self, weights) -> None:
        """L1 weights for the next QP writes; the warm start of the slacks (shat = l1 s) follows."""
        lay = self.layout
        self.z_ws[lay.col_s0:lay.col_sT] *= weights[0] / self._weights[0]
        self.z_ws[lay.col_sT] *= weights[1] / self._weights[1]
        self._weights[:] = weights

    @property
    def _at_exact(self) -> bool:
        w, v = self._weights, self._exact_weights  # (path, terminal) L1 weights, compared without temporaries
        return bool(w[0] == v[0] and w[1] == v[1])

    @property
    def _at_recovery(self) -> bool:
        w, v = self._weights, self._recovery_weights  # (path, terminal) L1 weights, compared without temporaries
        return bool(w[0] == v[0] and w[1] == v[1])

    def _use_solution(self, info, x, recover: bool, solution=None) -> bool:
        """Apply a solved QP's step, else the fallback (sets ``u_apply``); True when solved.
        solution: (zhat, y) to use instead of the solver's (the terminal node projected, _check_terminal).

        recover: a failure at a state beyond a path bound restarts the plan from x (the shifted
        plan does not start where the state is: its linearisation is what failed)."""
        lay, sc = self.layout, self.scaling
        if info.status_val == SOLVED:
            zhat, y = self.solver.solution() if solution is None else solution
            if math.isfinite(zhat.sum()):  # a NaN in the data (a diverged plan) can come back "solved"
                self.y[:] = y
                self._y_facet_ids[:] = self.facet_ids
                if lay.linearised_ellipsoid:  # multiplier of E <= alpha (the row is normalised by |dE|)
                    self._mu = max(float(y[lay.row_term]) * self._E_row[lay.row_term] / sc.c, 0.0) / self._term_norm
                elif self.fine is not None:  # the carried facets' multipliers summed (unit normals, like the row)
                    self._mu = facet_multiplier(y, self._E_row, lay.row_term, lay.nf, sc.c) / self._term_norm
                self._slack, self._projection = _apply_step(zhat, sc.D, self.xs, self.us, self.ocp.u_min,
                                                            self.ocp.u_max, self.u_apply, 1.0 / self._weights[0],
                                                            1.0 / self._weights[1], self.z_ws)
                self._has_plan = True
                self._status = info.status_val
                return True
        self._slack = float("nan")
        self._projection = 0.0
        restart = recover and self._violation > self.ocp.recovery_threshold
        if self._has_plan and not restart and np.all(np.isfinite(self.us[0])):
            np.clip(self.us[0], self.ocp.u_min, self.ocp.u_max, out=self.u_apply)
            self._status = -1
        else:
            self._terminal_law_fallback(x, restart)
            self._status = -2
        return False

    def _terminal_law_fallback(self, x, restart: bool) -> None:
        """u_apply = the terminal law at x clipped to U (0 projected onto U if that is not finite).
        With restart, or when the plan is not finite (a diverged prediction), the plan is
        re-initialised with the terminal law rolled out from x (the start-up's initial guess)."""
        o = self.ocp
        if restart or not (np.all(np.isfinite(self.xs)) and np.all(np.isfinite(self.us))):
            self._start_plan(x)
        u = self.ocp.terminal.law(self.model, x)
        if not np.all(np.isfinite(u)):
            u = np.zeros(self.model.nu)
        np.clip(u, o.u_min, o.u_max, out=self.u_apply)

    def _start_plan(self, x) -> None:
        """The start-up's initial guess at x: the terminal law rolled out and clipped to U, the
        duals of unused slacks (in the scaling in use), a zero primal warm start, no plan yet."""
        o = self.ocp
        self.model.kernels.rollout_terminal_law(self.kind, x, self.K, self.model.p, o.h, o.M, o.u_min, o.u_max,
                                                self.xs, self.us)
        self._reset_duals()
        self.z_ws[:] = 0.0
        self._has_plan = False

    def _reset_duals(self) -> None:
        """Duals consistent with unused slacks and no active row (OSQP's convention
        P z + q + A'y = 0 with q = 1 on the scaled slacks), in the scaling in use."""
        self.y[:] = 0.0
        self.y[self.layout.row_slack:] = -self.scaling.c / self._E_row[self.layout.row_slack:]

    def _record(self, info, feedback_ns: int) -> None:
        self.records.append(self._prepare_ns, feedback_ns, self._status, info.status_val, info.iterations,
                            int(info.solve_time_s * 1e9), self._slack, self._projection, self.xs[-1],
                            self._solved_l1, self._presolve_iterations, int(self._pred_arrays["used"][0]))
