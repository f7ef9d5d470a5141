/* Start of one natively built embedded OSQP workspace (rti_qih.osqp_build).
 *
 * OSQP 1.1's code generation writes the OSQPWorkspace initializer of a build without profiling:
 * with OSQP_ENABLE_PROFILING its last two values (rho_updated, last_rel_kkt) land in the timer
 * pointer and first_run, and the fields after them stay zero.  rtiq_workspace_init sets every
 * profiling field and the two displaced ones by name, as osqp_setup leaves them, except first_run:
 * 0, so that time_limit counts the updates since the last solve plus the solve (as after a
 * first solve; there is no setup time in an embedded build). */
#include "types.h"
#include "osqp_timer.h"
#include "rtiq_workspace.h"

static OSQPTimer rtiq_timer;

/* the solver of this workspace, initialised; one call per load */
OSQPSolver* rtiq_workspace_init(void) {
  OSQPWorkspace* work = rtiq_solver.work;
  work->timer = &rtiq_timer;
  work->first_run = 0;
  work->clear_update_time = 0;
  work->rho_update_from_solve = 0;
  work->rho_updated = 0;
  work->last_rel_kkt = OSQP_INFTY;
  return &rtiq_solver;
}
