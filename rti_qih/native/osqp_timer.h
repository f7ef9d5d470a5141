/* OSQP's timer (timing.h's OSQPTimer) for the natively built embedded OSQP of rti_qih.osqp_build:
 * the shipped embedded sources declare it but do not define it. */
#ifndef RTIQ_OSQP_TIMER_H
#define RTIQ_OSQP_TIMER_H

#include <time.h>

struct OSQPTimer_ {
  struct timespec tic; /* CLOCK_MONOTONIC at the last osqp_tic */
};

#endif /* RTIQ_OSQP_TIMER_H */
