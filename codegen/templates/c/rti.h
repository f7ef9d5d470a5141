/* Real-time-iteration NMPC (quasi-infinite horizon), exported by codegen/c_export.py.
 *
 * One sampling period:
 *     rti_prepare();             before the new state is known: shift, linearise, update OSQP
 *     rti_feedback(x, u);        at the measured state: solve the prepared QP, u = first input
 * Start: rti_init() once (loads the start-up plan baked in at export time), or rti_set_plan()
 * with a plan from elsewhere (e.g. the Python start-up SQP), or rti_set_rollout(x0).
 * No dynamic allocation; all workspace is static; not reentrant (one controller per program).
 *
 * Units and order: states x (RTI_NX), inputs u (RTI_NU) in the model's deviation coordinates;
 * arrays row-major: xs (RTI_N + 1, RTI_NX), us (RTI_N, RTI_NU), y (RTI_NC) OSQP's scaled duals.
 */
#ifndef RTI_H
#define RTI_H

#include "rti_data.h"

#ifdef __cplusplus
extern "C" {
#endif

/* Per-step status (rti_info.status): OSQP's status value (1 solved, 2 solved inaccurate,
 * 7 max iterations, ... see osqp_api_constants.h) when the step used the QP solution, or: */
#define RTI_FALLBACK_SHIFTED_PLAN (-1) /* QP not solved: first input of the shifted plan, clipped to U */
#define RTI_FALLBACK_TERMINAL_LAW (-2) /* QP not solved, no plan: terminal law k(x) clipped to U */
#define RTI_BAD_STATE (-3)             /* non-finite state: nothing solved, plan unchanged (see rti_feedback) */

typedef struct {
    int status;        /* see above */
    int osqp_status;   /* OSQP's status value of the last solve */
    int iterations;    /* ADMM iterations of the last solve */
    double slack;      /* largest slack of the solution in constraint units (NaN after a fallback) */
    double projection; /* how far the applied input was moved into U */
    double mu;         /* multiplier estimate of the terminal constraint E <= alpha */
    double rho;        /* OSQP's current rho (adaptive) */
    double level;      /* E at the last node of the linearisation trajectory (last prepare) */
    long steps;        /* feedback calls since the last start */
    double slack_l1;   /* the path rows' L1 weight of the last QP (below rti_slack_l1 while recovering) */
    int presolve_iterations; /* ADMM iterations of the last prepare's presolve (0: none) */
    int predicted;     /* 1: the last feedback used the presolve's verified tangential predictor (0 iterations) */
} rti_info_t;

/* Load the plan baked in at export time; returns 0, or OSQP's error code. */
int rti_init(void);

/* Start from a given plan: xs (RTI_N+1)*RTI_NX, us RTI_N*RTI_NU, y RTI_NC scaled duals (NULL: the
 * duals of unused slacks), the terminal multiplier mu, OSQP's rho (<= 0: keep), has_plan (0: the
 * fallback before the first solved QP is the terminal law), shift_pending (1: the plan is that of
 * the previous sample, shift it at the next prepare); clears the start-up rehearsal (rti_set_rehearsal).
 * Returns 0 or OSQP's error code. */
int rti_set_plan(const double *xs, const double *us, const double *y, double mu, double rho,
                 int has_plan, int shift_pending);

/* The L1 weights in use (path, terminal) and the slack warm start (RTI_N + 1 scaled values, NULL:
 * zero), e.g. from a start-up that ended in recovery; rti_set_plan resets them to the exact weights
 * and zero. */
void rti_set_penalty(double path_l1, double term_l1, const double *slacks);

/* The last measured state (RTI_NX) and applied input (RTI_NU): the next prepare's presolve
 * predicts the state from them when a shift is pending (loaded with a plan from elsewhere). */
void rti_set_last(const double *x, const double *u);
/* With the fine polytope as the terminal set: the facets (RTI_NF ids) the duals of rti_set_plan belong
 * to; -1 for another terminal set. */
int rti_set_facets(const long long *y_ids);

/* The start-up rehearsal (RTIController.reset) to continue from, loaded after rti_set_plan (which
 * clears it): held (<= RTI_REHEARSAL) rehearsed steps, of which the first converged are converged
 * plans (the linearisation points of their steps), their solutions xs held*(RTI_N+1)*RTI_NX,
 * us held*RTI_N*RTI_NU, scaled duals y held*RTI_NC, scaled primal z held*RTI_NV (its slacks are used)
 * and, with the fine polytope, the facets of the duals ids held*RTI_NF (ignored otherwise); steps:
 * the feedbacks since the start-up.  Feedback k = 1 .. held after the start-up is warm-started from
 * entry k - 1 (and linearised at its plan when k <= converged).  Returns 0, or -1 for counts out of
 * range or a missing array. */
int rti_set_rehearsal(int held, int converged, int steps, const double *xs, const double *us, const double *y,
                      const double *z, const long long *ids);

/* Start without a plan: the terminal law rolled out from x0 and clipped to U (the start-up guess
 * of the Python controller, without its SQP iterations). */
int rti_set_rollout(const double *x0);

/* Preparation phase.  Returns 0 or OSQP's error code (KKT refactorisation). */
int rti_prepare(void);

/* Feedback phase at x (RTI_NX): writes u (RTI_NU), always finite and inside U; returns the status.
 * A non-finite x returns RTI_BAD_STATE and the shifted plan's first input clipped to U (zero
 * input without a plan) and leaves the controller as it was (call rti_feedback again). */
int rti_feedback(const double *x, double *u);

/* ADMM time limit per feedback [s] (0: none, the default): OSQP then runs in chunks of two
 * termination-check intervals with the clock read between chunks; a solve stopped by the limit
 * returns osqp_status OSQP_TIME_LIMIT_REACHED and the fallback, without the recovery weights.
 * Returns 0, or -1 for a negative or NaN limit or a positive one without a clock. */
int rti_set_time_limit(double seconds);

/* The clock of the time limit: a function returning seconds (monotonic).  Default on POSIX
 * systems: clock_gettime(CLOCK_MONOTONIC); elsewhere there is none until one is set.  NULL
 * restores the default. */
void rti_set_clock(double (*now_s)(void));

/* Statistics of the last step. */
const rti_info_t *rti_status(void);

/* Copy the current plan (xs (RTI_N+1)*RTI_NX, us RTI_N*RTI_NU) and the duals (y RTI_NC; may be NULL). */
void rti_get_plan(double *xs, double *us, double *y);

/* The current plan's nodes in place ((RTI_N+1)*RTI_NX, read-only, updated by every step). */
const double *rti_nodes(void);

/* The controller's RK4 model: `steps` steps of size h [s] from x with constant u -> out (RTI_NX). */
void rti_simulate(const double *x, const double *u, double h, int steps, double *out);

#ifdef __cplusplus
}
#endif

#endif /* RTI_H */
