/* osqp_tic / osqp_toc (timing.h) on CLOCK_MONOTONIC: OSQP's solve_time, update_time and its
 * time_limit read them (the embedded sources use no other timer function). */
#include "osqp_configure.h"
#include "types.h"
#include "timing.h"
#include "osqp_timer.h"

void osqp_tic(OSQPTimer* t) {
  clock_gettime(CLOCK_MONOTONIC, &t->tic);
}

OSQPFloat osqp_toc(OSQPTimer* t) {
  struct timespec now;
  clock_gettime(CLOCK_MONOTONIC, &now);
  return (OSQPFloat)(now.tv_sec - t->tic.tv_sec) + (OSQPFloat)(now.tv_nsec - t->tic.tv_nsec) * 1e-9;
}
