/* Timing main of the exported RTI controller: closed loops on an RK4 plant, clock_gettime.
 *
 *   ./rti_bench [STEPS [SUBSTEPS [PLANS]]]
 *
 * PLANS: a text file of start-up plans, one per closed loop, each the numbers
 *   x0 (RTI_NX)  xs ((RTI_N+1) RTI_NX)  us (RTI_N RTI_NU)  y (RTI_NC)  mu  rho
 * separated by white space (as written by scripts/bench_c.py); without it, one closed loop from
 * the plan baked in at export time.  Each loop: STEPS samples (default 50); the plant is the
 * controller's model integrated by RK4 with SUBSTEPS (default 200) steps per sample.  Prints one
 * JSON object: per-step prepare / feedback / total latencies [ns], statuses and iterations.
 */
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#include "rti.h"

#define MAX_STEPS 20000

static long prep_ns[MAX_STEPS], fb_ns[MAX_STEPS];
static int status[MAX_STEPS], iters[MAX_STEPS];
static double plan_xs[(RTI_N + 1) * RTI_NX], plan_us[RTI_N * RTI_NU], plan_y[RTI_NC];

static long elapsed_ns(const struct timespec *a, const struct timespec *b)
{
    return (long)(b->tv_sec - a->tv_sec) * 1000000000L + (long)(b->tv_nsec - a->tv_nsec);
}

static int read_numbers(FILE *fp, double *out, int n)
{
    int i;
    for (i = 0; i < n; ++i)
        if (fscanf(fp, "%lf", &out[i]) != 1) return 0;
    return 1;
}

int main(int argc, char **argv)
{
    const int steps = argc > 1 ? atoi(argv[1]) : 50;
    const int substeps = argc > 2 ? atoi(argv[2]) : 200;
    FILE *fp = argc > 3 ? fopen(argv[3], "r") : NULL;
    double x[RTI_NX], xn[RTI_NX], u[RTI_NU], mu, rho;
    long count = 0, k;
    int loops = 0, i, j;
    if (argc > 3 && !fp) {
        fprintf(stderr, "rti_bench: cannot open %s\n", argv[3]);
        return 2;
    }
    for (;;) {
        if (fp) {
            if (!read_numbers(fp, x, RTI_NX)) break;
            if (!read_numbers(fp, plan_xs, (RTI_N + 1) * RTI_NX) || !read_numbers(fp, plan_us, RTI_N * RTI_NU)
                || !read_numbers(fp, plan_y, RTI_NC) || !read_numbers(fp, &mu, 1) || !read_numbers(fp, &rho, 1)) {
                fprintf(stderr, "rti_bench: truncated plan %d\n", loops);
                return 2;
            }
            if (rti_set_plan(plan_xs, plan_us, plan_y, mu, rho, 1, 0)) return 3;
        } else {
            if (loops > 0 || rti_init()) break;
            rti_get_plan(plan_xs, plan_us, NULL);
            for (i = 0; i < RTI_NX; ++i) x[i] = plan_xs[i];
        }
        for (j = 0; j < steps && count < MAX_STEPS; ++j, ++count) {
            struct timespec t0, t1, t2;
            clock_gettime(CLOCK_MONOTONIC, &t0);
            if (rti_prepare()) return 4;
            clock_gettime(CLOCK_MONOTONIC, &t1);
            status[count] = rti_feedback(x, u);
            clock_gettime(CLOCK_MONOTONIC, &t2);
            prep_ns[count] = elapsed_ns(&t0, &t1);
            fb_ns[count] = elapsed_ns(&t1, &t2);
            iters[count] = rti_status()->iterations;
            for (i = 0; i < substeps; ++i) {
                rti_simulate(x, u, rti_delta / substeps, 1, xn);
                for (k = 0; k < RTI_NX; ++k) x[k] = xn[k];
            }
        }
        ++loops;
    }
    if (fp) fclose(fp);
    printf("{\"loops\": %d, \"steps\": %ld, \"prepare_ns\": [", loops, count);
    for (k = 0; k < count; ++k) printf("%s%ld", k ? ", " : "", prep_ns[k]);
    printf("], \"feedback_ns\": [");
    for (k = 0; k < count; ++k) printf("%s%ld", k ? ", " : "", fb_ns[k]);
    printf("], \"status\": [");
    for (k = 0; k < count; ++k) printf("%s%d", k ? ", " : "", status[k]);
    printf("], \"iterations\": [");
    for (k = 0; k < count; ++k) printf("%s%d", k ? ", " : "", iters[k]);
    printf("], \"final_state\": [");
    for (i = 0; i < RTI_NX; ++i) printf("%s%.17g", i ? ", " : "", x[i]);
    printf("]}\n");
    return 0;
}
