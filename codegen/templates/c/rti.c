/* Real-time-iteration NMPC, exported by codegen/c_export.py (template codegen/templates/c/rti.c).
 *
 * The operations follow the Python controller one by one (so the two agree to rounding):
 *   RK4 with forward sensitivities and the cost quadrature  codegen/templates/rk4_kernels.py.in
 *   QP values in CSC order, frozen scaling                   rti_qih/qp.py (write_qp_values, scale_qp_values)
 *   shift, dual shift, state embedding, step, fallback,     rti_qih/rti.py (RTIController)
 *   recovery weights and restart
 */
#if !defined(_POSIX_C_SOURCE) && (defined(__unix__) || defined(__APPLE__))
#define _POSIX_C_SOURCE 199309L /* clock_gettime, the default clock of the time limit */
#endif
#include <math.h>
#include <string.h>
#if defined(_POSIX_C_SOURCE)
#include <time.h>
#endif

#include "rti.h"
#include "rti_model.h"
#include "osqp.h"
#include "@OSQP_PREFIX@workspace.h"

#define SOLVER (&@OSQP_PREFIX@solver)
#define INF 1e30

/* --- controller state (static) --------------------------------------------------------------- */
static double xs[(RTI_N + 1) * RTI_NX]; /* linearisation trajectory: nodes */
static double us[RTI_N * RTI_NU];       /* and inputs */
static double y[RTI_NC];                /* scaled duals of the last solved QP */
static double y_ws[RTI_NC];             /* dual warm start */
static double z_ws[RTI_NV];             /* primal warm start (deviations: 0 but the dx_0 part; slacks) */
static double Px_s[RTI_NNZ_P], Ax_s[RTI_NNZ_A]; /* scaled QP values, OSQP's CSC order */
static double q_s[RTI_NV], l_s[RTI_NC], u_s[RTI_NC];
static double dE[RTI_NX], HE[RTI_NX * RTI_NX];
static double u_apply[RTI_NU];
static double mu, term_norm = 1.0;

static double w_path = 1.0, w_term = 1.0;   /* L1 weights in use (exact, or recovery) */
static double x_last[RTI_NX];               /* last measured state (the presolve's prediction) */
#if RTI_PRESOLVE
static double x_pred[RTI_NX];               /* the state predicted for the next sample */
#endif
static int presolved;                       /* the prepared QP was solved at x_pred */
static double h1[RTI_NH > 0 ? RTI_NH : 1], Jh1[(RTI_NH > 0 ? RTI_NH : 1) * RTI_NW]; /* grid point 1 */
static int has_plan, shift_pending;
#if RTI_FINE_POLYTOPE   /* the fine polytope's carried facets (rti_qih/fine_polytope.py) */
static long long facet_ids[RTI_NF];       /* carried by the QP being written */
static long long y_facet_ids[RTI_NF];     /* carried by the QP the duals y come from */
static double H_fine[RTI_NF * RTI_NX], h_fine[RTI_NF];
static double yN[RTI_NX], JN[RTI_NX * RTI_NX]; /* terminal output at xbar_N and its Jacobian */
static double zsol[RTI_NV], ysol[RTI_NC]; /* a solution, its terminal node projected */
#endif
/* The start-up rehearsal (rti_qih/rti.py, "Start-up rehearsal"): the solution of each rehearsed step
 * (plan, scaled duals and primal, the facets of its duals), the entries held, feedbacks since the start. */
static double reh_xs[RTI_REHEARSAL_CAP * (RTI_N + 1) * RTI_NX], reh_us[RTI_REHEARSAL_CAP * RTI_N * RTI_NU];
static double reh_y[RTI_REHEARSAL_CAP * RTI_NC], reh_z[RTI_REHEARSAL_CAP * RTI_NV];
#if RTI_FINE_POLYTOPE
static long long reh_ids[RTI_REHEARSAL_CAP * RTI_NF];
#endif
static int rehearsed, converged, steps_since_start; /* converged: the first entries are converged plans */
static rti_info_t info;
static double time_limit;               /* [s] of ADMM per feedback, 0: none (rti_set_time_limit) */

#if defined(_POSIX_C_SOURCE)
static double posix_clock(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec + 1e-9 * (double)t.tv_nsec;
}
static double (*clock_s)(void) = posix_clock;
#else
static double (*clock_s)(void) = 0;     /* no default clock: rti_set_clock first */
#endif

/* --- RK4 work arrays (one interval at a time) ---------------------------------------------- */
static double wk[4 * RTI_NX], wdk[4 * RTI_NX * RTI_NW], wX[RTI_NX], wD[RTI_NX * RTI_NW];
static double wdy[RTI_NY * RTI_NW], wwdy[RTI_NY * RTI_NW]; /* output sensitivity, 2c W dy */
static double wwx[RTI_NX], wwu[RTI_NU];                    /* a stage cost's vector-Jacobian products */
static double ix[RTI_NX], iS[RTI_NX * RTI_NW];   /* grid state and its sensitivity */
static double ig[RTI_NW], iH[RTI_NW * RTI_NW];     /* cost gradient, Gauss-Newton Hessian (upper) */
static double ihs[RTI_M * (RTI_NH > 0 ? RTI_NH : 1)];
static double iJh[RTI_M * (RTI_NH > 0 ? RTI_NH : 1) * RTI_NW];

static double dmin(double a, double b) { return a < b ? a : b; }
static double dmax(double a, double b) { return a > b ? a : b; }
static double clip(double v, double lo, double hi) { return dmin(dmax(v, lo), hi); }

/* g += D' wx + [0; wu]: a stage's 2c dy' W y from its vector-Jacobian products (D = wD) */
static void accumulate_gradient(void)
{
    int i, a;
    for (a = 0; a < RTI_NU; ++a) ig[RTI_NX + a] += wwu[a];
    for (i = 0; i < RTI_NX; ++i) {
        const double t = wwx[i];
        for (a = 0; a < RTI_NW; ++a) ig[a] += wD[i * RTI_NW + a] * t;
    }
}

/* H += 2c dy' W dy, upper triangle, through wdy = 2c W dy */
static void accumulate_hessian(double c)
{
    int r, a, b;
    for (r = 0; r < RTI_NY; ++r) {
#if RTI_W_DIAG
        const double t = 2.0 * c * rti_W[r * RTI_NY + r];
        for (a = 0; a < RTI_NW; ++a) wwdy[r * RTI_NW + a] = t * wdy[r * RTI_NW + a];
#else
        int s;
        for (a = 0; a < RTI_NW; ++a) {
            double wd = 0.0;
            for (s = 0; s < RTI_NY; ++s) wd += rti_W[r * RTI_NY + s] * wdy[s * RTI_NW + a];
            wwdy[r * RTI_NW + a] = 2.0 * c * wd;
        }
#endif
    }
    for (a = 0; a < RTI_NW; ++a) {
        for (b = a; b < RTI_NW; ++b) {
            double acc = iH[a * RTI_NW + b];
            for (r = 0; r < RTI_NY; ++r) acc += wwdy[r * RTI_NW + a] * wdy[r * RTI_NW + b];
            iH[a * RTI_NW + b] = acc;
        }
    }
}

/* One sampling interval: M RK4 steps of size h from x0 with constant u; leaves the end state and
 * its sensitivity in ix, iS, the cost gradient and Hessian in ig, iH, the path functions at grid
 * points 1..M in ihs, iJh; returns the stage-cost integral. */
static double rk4_interval(const double *x0, const double *u)
{
    const double h = rti_h;
    double q = 0.0;
    int i, a, j, st;
    for (i = 0; i < RTI_NX; ++i) {
        ix[i] = x0[i];
        for (a = 0; a < RTI_NW; ++a) iS[i * RTI_NW + a] = (a == i) ? 1.0 : 0.0;
    }
    for (a = 0; a < RTI_NW * RTI_NW; ++a) iH[a] = 0.0;
    for (a = 0; a < RTI_NW; ++a) ig[a] = 0.0;
    for (j = 0; j < RTI_M; ++j) {
        double h6;
        for (st = 0; st < 4; ++st) {
            double c;
            if (st == 0) {
                memcpy(wX, ix, sizeof wX);
                memcpy(wD, iS, sizeof wD);
            } else {
                const double cst = (st == 3) ? h : 0.5 * h;
                for (i = 0; i < RTI_NX; ++i) {
                    wX[i] = ix[i] + cst * wk[(st - 1) * RTI_NX + i];
                    for (a = 0; a < RTI_NW; ++a)
                        wD[i * RTI_NW + a] = iS[i * RTI_NW + a] + cst * wdk[((st - 1) * RTI_NX + i) * RTI_NW + a];
                }
            }
            c = (st == 0 || st == 3) ? h / 6.0 : h / 3.0;
            if (st == 0) {
                q += rti_stage_dy(wX, u, rti_p, wD, c, wk, wdk, wdy, wwx, wwu);
                accumulate_hessian(h);
            } else {
                q += rti_stage(wX, u, rti_p, wD, c, wk + st * RTI_NX, wdk + st * RTI_NX * RTI_NW, wwx, wwu);
            }
            accumulate_gradient();
        }
        h6 = h / 6.0;
        for (i = 0; i < RTI_NX; ++i) {
            ix[i] = ix[i] + h6 * (wk[i] + 2.0 * wk[RTI_NX + i] + 2.0 * wk[2 * RTI_NX + i] + wk[3 * RTI_NX + i]);
            for (a = 0; a < RTI_NW; ++a) {
                const int e = i * RTI_NW + a, d = RTI_NX * RTI_NW;
                iS[e] = iS[e] + h6 * (wdk[e] + 2.0 * wdk[d + e] + 2.0 * wdk[2 * d + e] + wdk[3 * d + e]);
            }
        }
#if RTI_NH > 0
        rti_path_fwd(ix, rti_p, iS, ihs + j * RTI_NH, iJh + j * RTI_NH * RTI_NW);
#endif
    }
    return q;
}

static double scale_l(double v, int r) { return v > -INF ? v * rti_E[r] : -INF; }
static double scale_u(double v, int r) { return v < INF ? v * rti_E[r] : INF; }

/* Scaled QP values of interval k from the RK4 results (write_qp_values + scale_qp_values). */
static void write_interval(int k)
{
    int i, j, a, b;
    for (i = 0; i < RTI_NX; ++i) {
        int r = RTI_ROW_DYN + k * RTI_NX + i, p;
        double d;
        for (j = 0; j < RTI_NX; ++j) {
            p = rti_pos_dynA[(k * RTI_NX + i) * RTI_NX + j];
            Ax_s[p] = -iS[i * RTI_NW + j] * rti_A_factor[p];
        }
        for (j = 0; j < RTI_NU; ++j) {
            p = rti_pos_dynB[(k * RTI_NX + i) * RTI_NU + j];
            Ax_s[p] = -iS[i * RTI_NW + RTI_NX + j] * rti_A_factor[p];
        }
        d = ix[i] - xs[(k + 1) * RTI_NX + i];
        l_s[r] = scale_l(d, r);
        u_s[r] = scale_u(d, r);
    }
    for (j = 0; j < RTI_NU; ++j) {
        int r = RTI_ROW_IN + k * RTI_NU + j;
        l_s[r] = scale_l(rti_u_min[j] - us[k * RTI_NU + j], r);
        u_s[r] = scale_u(rti_u_max[j] - us[k * RTI_NU + j], r);
    }
#if RTI_NH > 0
    {
        const double inv_l1 = 1.0 / w_path;
        int gi;
        for (gi = 0; gi < RTI_G; ++gi) {
            for (i = 0; i < RTI_NH; ++i) {
                int jj = rti_grid[gi] - 1, r, p, base;
                double hv;
#if RTI_CRITICAL
                int cc;
                double best = INFINITY;
                for (cc = 0; cc < RTI_NGRID; ++cc) { /* the grid point with the smallest margin */
                    double hc = ihs[(rti_grid[cc] - 1) * RTI_NH + i];
                    double margin = dmin(hc - rti_h_min[i], rti_h_max[i] - hc);
                    if (margin < best) { best = margin; jj = rti_grid[cc] - 1; }
                }
#endif
                hv = ihs[jj * RTI_NH + i];
                base = ((k * RTI_G + gi) * RTI_NH + i);
                for (a = 0; a < RTI_NW; ++a) {
                    p = rti_pos_path[base * RTI_NW + a];
                    Ax_s[p] = iJh[(jj * RTI_NH + i) * RTI_NW + a] * rti_A_factor[p];
                }
                p = rti_pos_path_s[base];  /* soften the nearer side; the far side stays hard */
                Ax_s[p] = (hv - rti_h_min[i] <= rti_h_max[i] - hv ? inv_l1 : -inv_l1) * rti_A_factor[p];
                r = RTI_ROW_PATH + base;
                l_s[r] = scale_l(rti_h_min[i] - hv, r);
                u_s[r] = scale_u(rti_h_max[i] - hv, r);
            }
        }
    }
#endif
    for (a = 0; a < RTI_NW; ++a) {
        q_s[k * RTI_NW + a] = ig[a] * rti_q_factor[k * RTI_NW + a];
        for (b = a; b < RTI_NW; ++b) {
            int p = rti_pos_Pblk[(k * RTI_NW + a) * RTI_NW + b];
            Px_s[p] = iH[a * RTI_NW + b] * rti_P_factor[p];
        }
    }
}

/* E(x) = y'Py (22b), its gradient dE and Gauss-Newton Hessian HE = 2 J'PJ (terminal_cost). */
static double terminal_cost(const double *x)
{
    double yv[RTI_NX], J[RTI_NX * RTI_NX], E = 0.0;
    int i, j, a, b;
    rti_terminal_output_jac(x, rti_p, yv, J);
#if RTI_FINE_POLYTOPE
    memcpy(yN, yv, sizeof yN);
    memcpy(JN, J, sizeof JN);
#endif
    for (i = 0; i < RTI_NX; ++i) {
        double py = 0.0;
        for (j = 0; j < RTI_NX; ++j) py += rti_P[i * RTI_NX + j] * yv[j];
        E += yv[i] * py;
    }
    for (a = 0; a < RTI_NX; ++a) {
        double acc = 0.0;
        for (i = 0; i < RTI_NX; ++i) {
            double py = 0.0;
            for (j = 0; j < RTI_NX; ++j) py += rti_P[i * RTI_NX + j] * yv[j];
            acc += J[i * RTI_NX + a] * py;
        }
        dE[a] = 2.0 * acc;
        for (b = 0; b < RTI_NX; ++b) {
            acc = 0.0;
            for (i = 0; i < RTI_NX; ++i)
                for (j = 0; j < RTI_NX; ++j) acc += J[i * RTI_NX + a] * rti_P[i * RTI_NX + j] * J[j * RTI_NX + b];
            HE[a * RTI_NX + b] = 2.0 * acc;
        }
    }
    return E;
}

/* The terminal slack's entries of A and every slack's entry of P at the weights in use
 * (qp._slack_entries, scaled). */
static void write_slack_entries(void)
{
    const double inv_l1 = 1.0 / w_path, inv_l1_term = 1.0 / w_term;
    int i, p;
    for (i = 0; i < RTI_NF; ++i) {
        p = rti_pos_term_s[i];
        Ax_s[p] = -inv_l1_term * rti_A_factor[p];
    }
    for (i = 0; i < RTI_N; ++i) {
        p = rti_pos_Pslack[i];
        Px_s[p] = rti_slack_l2 * inv_l1 * inv_l1 * rti_P_factor[p];
    }
    p = rti_pos_Pslack[RTI_N];
    Px_s[p] = rti_terminal_slack_l2 * inv_l1_term * inv_l1_term * rti_P_factor[p];
}

#if RTI_FINE_POLYTOPE
static int solve(void);

static int carry_facets(const long long *ids, const double *yv, const double *J, const double *x,
                        const long long *y_ids, double *H, double *h, double *y_w, int K, int rows);
static void facet_rows(const long long *ids, const double *yv, const double *J, const double *x, double *H,
                       double *h, int rows);

/* w = S y (the fine polytope's whitened output) in place; returns the axis a of its largest entry
 * (*wa = |w_a|), with w = +e_0 at the origin (or NaN): rti_qih.fine_polytope._whitened. */
static int whitened(const double *yv, double *w, double *wa)
{
    const int n = RTI_NX;
    const double *S = rti_fine_geometry + 2;
    int i, j, a = 0;
    for (i = 0; i < n; ++i) {
        double acc = 0.0;
        for (j = 0; j < n; ++j) acc += S[i * n + j] * yv[j];
        w[i] = acc;
    }
    *wa = fabs(w[0]);
    for (i = 1; i < n; ++i)
        if (fabs(w[i]) > *wa) { a = i; *wa = fabs(w[i]); }
    if (!(*wa > 0.0)) {
        for (i = 0; i < n; ++i) w[i] = 0.0;
        w[0] = 1.0;
        a = 0;
        *wa = 1.0;
    }
    return a;
}

/* The cell j of a face axis with edges[j] <= p < edges[j + 1], clipped to the face:
 * rti_qih.fine_polytope._cell_of. */
static int cell_of(double p)
{
    const double *edges = rti_fine_geometry + 2 + RTI_NX * RTI_NX;
    int lo = 0, hi = RTI_FINE_CELLS;
    while (hi - lo > 1) {
        const int mid = (lo + hi) / 2;
        if (edges[mid] <= p) lo = mid;
        else hi = mid;
    }
    return lo;
}

/* The grid-free set's one row at (y, J, x), w = S y on entry (overwritten): the half-space of y's own
 * whitened direction at the offset c with a unit normal in x, ids[0] = -1, the dual left where it is
 * (rti_qih.fine_polytope._own_direction_row, operation for operation).  Returns 0. */
static int own_direction_row(const double *yv, const double *J, const double *x, double *w, long long *ids,
                             double *H, double *h)
{
    const int n = RTI_NX;
    const double *S = rti_fine_geometry + 2;
    double r = 0.0, nrm = 0.0, rhs = rti_fine_geometry[0];
    int i, o, c;
    for (i = 0; i < n; ++i) r += w[i] * w[i];
    r = sqrt(r);
    for (i = 0; i < n; ++i) w[i] /= r;
    for (c = 0; c < RTI_NX; ++c) {
        double acc = 0.0;
        for (i = 0; i < n; ++i) {
            double acc2 = 0.0;
            for (o = 0; o < n; ++o) acc2 += S[i * n + o] * w[o];
            acc += acc2 * J[i * RTI_NX + c];
        }
        H[c] = acc;
        nrm += acc * acc;
    }
    nrm = dmax(sqrt(nrm), 1e-300);
    for (i = 0; i < n; ++i) {
        double acc2 = 0.0, lin = yv[i];
        for (o = 0; o < n; ++o) acc2 += S[i * n + o] * w[o];
        for (c = 0; c < RTI_NX; ++c) lin -= J[i * RTI_NX + c] * x[c];
        rhs -= acc2 * lin;
    }
    for (c = 0; c < RTI_NX; ++c) H[c] /= nrm;
    h[0] = rhs / nrm;
    ids[0] = -1;
    return 0;
}

/* The K facets of P_fine carried at (y, J, x): rti_qih.fine_polytope.select_facets, operation for
 * operation.  ids, H (rows x nx), h: the rows of the first rows <= K facets (1 when the others are
 * relaxed); the terminal rows' duals y_w carried over by facet from y_ids.  Returns how many facets
 * with a nonzero dual in that QP are no longer carried. */
static int select_facets(const double *yv, const double *J, const double *x, const long long *y_ids, long long *ids,
                         double *H, double *h, double *y_w, int K, int rows)
{
    const int n = RTI_NX, G = RTI_FINE_CELLS, reach = RTI_FINE_REACH, m = RTI_NX - 1;
    const double edge_ratio = rti_fine_geometry[1];
    const double *centres = rti_fine_geometry + 2 + RTI_NX * RTI_NX + G + 1;
    double w[RTI_NX], score[RTI_NF] = {0.0}; /* score: zeroed only to quiet -Wmaybe-uninitialized
                                                (count < K guards every read) */
    long long base[RTI_NX], cell[RTI_NX], Gm = 1;
    int i, b, count = 0;
    double wa;
    const int a = whitened(yv, w, &wa);
    if (G == 0) return own_direction_row(yv, J, x, w, ids, H, h);
    for (i = 0; i < m; ++i) Gm *= G;
    for (b = 0; b < n; ++b) {
        const double wb = fabs(w[b]);
        double sgn;
        long long face;
        int k, o, done = 0;
        if (b != a && !(wb >= edge_ratio * wa)) continue;
        sgn = w[b] >= 0.0 ? 1.0 : -1.0;
        face = 2 * b + (w[b] >= 0.0 ? 0 : 1);
        k = 0;
        for (o = 0; o < n; ++o) {
            if (o == b) continue;
            base[k] = cell_of(w[o] / wb);
            cell[k] = -reach;
            ++k;
        }
        while (!done) {
            int inside = 1;
            double num = sgn * w[b], den = 1.0;
            long long fid = face * Gm, stride = 1;
            k = 0;
            for (o = 0; o < n; ++o) {
                long long jj;
                double t;
                if (o == b) continue;
                jj = base[k] + cell[k];
                if (jj < 0 || jj >= G) { inside = 0; break; }
                t = centres[jj];
                num += t * w[o];
                den += t * t;
                fid += jj * stride;
                stride *= G;
                ++k;
            }
            if (inside) {
                const double sc = num / sqrt(den);
                if (count < K || sc > score[K - 1] || (sc == score[K - 1] && fid < ids[K - 1])) {
                    int pos = count < K ? count : K - 1;
                    while (pos > 0 && (sc > score[pos - 1] || (sc == score[pos - 1] && fid < ids[pos - 1]))) {
                        score[pos] = score[pos - 1];
                        ids[pos] = ids[pos - 1];
                        --pos;
                    }
                    score[pos] = sc;
                    ids[pos] = fid;
                    if (count < K) ++count;
                }
            }
            k = 0;
            for (;;) {
                if (k == m) { done = 1; break; }
                cell[k] += 1;
                if (cell[k] <= reach) break;
                cell[k] = -reach;
                ++k;
            }
        }
    }
    return carry_facets(ids, yv, J, x, y_ids, H, h, y_w, K, rows);
}

/* A relaxing step's one enforced row: the half-space of the linearisation point's own whitened direction at
 * the covering offset c, linearised in x, dE'(x' - x) <= 2 c sqrt(alpha E) - 2 E, with a unit normal
 * (rti_qih.fine_polytope.radial_row, operation for operation): its row H[0], h[0], no grid facet carried
 * (ids all -1); the terminal rows' duals y_w only read (the relaxation that follows moves them onto the
 * first row).  Returns how many rows with a nonzero dual in the QP of the facets y_ids held a facet. */
static int radial_row(double E, const double *x, const long long *y_ids, long long *ids, double *H, double *h,
                      const double *y_w, int K)
{
    double nrm = 0.0, rhs = 2.0 * rti_fine_geometry[0] * sqrt(rti_alpha * E) - 2.0 * E;
    int c, g, lost = 0;
    for (c = 0; c < RTI_NX; ++c) {
        nrm += dE[c] * dE[c];
        rhs += dE[c] * x[c];
    }
    nrm = dmax(sqrt(nrm), 1e-12);
    for (c = 0; c < RTI_NX; ++c) H[c] = dE[c] / nrm;
    h[0] = rhs / nrm;
    for (g = 0; g < K; ++g) {
        if (y_w[g] != 0.0 && y_ids[g] >= 0) ++lost;
        ids[g] = -1;
    }
    return lost;
}

/* The rows of the first rows facets of ids at (y, J, x): rti_qih.fine_polytope._facet_rows. */
static void facet_rows(const long long *ids, const double *yv, const double *J, const double *x, double *H,
                       double *h, int rows)
{
    const int n = RTI_NX, G = RTI_FINE_CELLS;
    const double offset = rti_fine_geometry[0];
    const double *S = rti_fine_geometry + 2;
    const double *centres = rti_fine_geometry + 2 + RTI_NX * RTI_NX + G + 1;
    double w[RTI_NX];
    long long base[RTI_NX] = {0}, Gm = 1; /* base: zeroed only to quiet -Wmaybe-uninitialized
                                             (o != bb guards every read) */
    int i, f;
    for (i = 0; i < n - 1; ++i) Gm *= G;
    for (f = 0; f < rows; ++f) {
        const long long fid = ids[f];
        const long long face = fid / Gm;
        long long rest = fid - face * Gm;
        const int bb = (int)(face / 2);
        const double sgn = face % 2 == 0 ? 1.0 : -1.0;
        double den = 1.0, nv, nrm = 0.0, rhs = offset;
        int o, c;
        for (o = 0; o < n; ++o) {
            if (o == bb) continue;
            base[o] = rest % G;
            rest /= G;
            den += centres[base[o]] * centres[base[o]];
        }
        nv = sqrt(den);
        for (i = 0; i < n; ++i) {
            double acc = 0.0;
            for (o = 0; o < n; ++o) {
                const double d = o == bb ? sgn / nv : centres[base[o]] / nv;
                acc += S[i * n + o] * d;
            }
            w[i] = acc;
        }
        for (c = 0; c < RTI_NX; ++c) {
            double acc = 0.0;
            for (i = 0; i < n; ++i) acc += w[i] * J[i * RTI_NX + c];
            H[f * RTI_NX + c] = acc;
            nrm += acc * acc;
        }
        nrm = dmax(sqrt(nrm), 1e-300);
        for (i = 0; i < n; ++i) {
            double lin = yv[i];
            for (c = 0; c < RTI_NX; ++c) lin -= J[i * RTI_NX + c] * x[c];
            rhs -= w[i] * lin;
        }
        for (c = 0; c < RTI_NX; ++c) H[f * RTI_NX + c] /= nrm;
        h[f] = rhs / nrm;
    }
}

/* The rows of the first rows facets of ids (K) at (y, J, x) and the dual carry of select_facets
 * (rti_qih.fine_polytope.carry_facets); returns how many facets with a nonzero dual in the QP of the
 * facets y_ids are not among ids. */
static int carry_facets(const long long *ids, const double *yv, const double *J, const double *x,
                        const long long *y_ids, double *H, double *h, double *y_w, int K, int rows)
{
    double ytmp[RTI_NF];
    int f, g, lost = 0;
    double mass = 0.0;
    facet_rows(ids, yv, J, x, H, h, rows);
    for (f = 0; f < K; ++f) ytmp[f] = y_w[f];
    for (f = 0; f < K; ++f) {
        double v = 0.0;
        for (g = 0; g < K; ++g)
            if (y_ids[g] == ids[f]) { v = ytmp[g]; break; }
        y_w[f] = v;
    }
    for (g = 0; g < K; ++g) {
        if (ytmp[g] != 0.0) {
            int found = 0;
            for (f = 0; f < K; ++f)
                if (ids[f] == y_ids[g]) { found = 1; break; }
            if (!found) { ++lost; mass += ytmp[g]; }
        }
    }
    y_w[0] += mass;
    return lost;
}

/* The carried rows H dx_N <= h - H xbar_N into the scaled QP values (qp.write_terminal_rows). */
static void write_fine_rows(void)
{
    int f, j;
    for (f = 0; f < RTI_NF; ++f) {
        double acc = 0.0;
        for (j = 0; j < RTI_NX; ++j) {
            const int p = rti_pos_term[f * RTI_NX + j];
            Ax_s[p] = H_fine[f * RTI_NX + j] * rti_A_factor[p];
            acc += H_fine[f * RTI_NX + j] * xs[RTI_N * RTI_NX + j];
        }
        l_s[RTI_ROW_TERM + f] = -INF;
        u_s[RTI_ROW_TERM + f] = scale_u(h_fine[f] - acc, RTI_ROW_TERM + f);
    }
}

/* The node of zsol inside the ellipsoid by the linearised level's model
 * (fine_polytope.inside_by_model): check_solution need not run. */
static int inside_by_model(void)
{
    const int c0 = RTI_N * RTI_NW;
    double level = info.level; /* E at the linearisation point (this step's prepare) */
    int i, j;
    for (i = 0; i < RTI_NX; ++i) {
        const double di = zsol[c0 + i] * rti_D[c0 + i];
        double acc = 0.0;
        for (j = 0; j < RTI_NX; ++j) acc += HE[i * RTI_NX + j] * (zsol[c0 + j] * rti_D[c0 + j]);
        level += di * (dE[i] + 0.5 * acc);
    }
    return level <= rti_alpha;
}

/* A solution's terminal node against P_fine (fine_polytope.check_solution, unless inside_by_model);
 * zsol in place.  x, ylin receive the node and its linearised output.  1: it left the carried cap. */
static int check_solution(double *x, double *ylin)
{
    const double *S = rti_fine_geometry + 2;
    const double *xbar = xs + RTI_N * RTI_NX;
    const int c0 = RTI_N * RTI_NW;
    double top_H[RTI_NX], top_h[1], top_yw[1];
    long long top_id[1] = {0}; /* written by select_facets; zeroed only to quiet -Wmaybe-uninitialized */
    int i, j, f, step, moved = 0;
    if (inside_by_model()) return 0;
    for (i = 0; i < RTI_NX; ++i) x[i] = xbar[i] + zsol[c0 + i] * rti_D[c0 + i];
    for (step = 0; step < RTI_FINE_PROJECTION_STEPS; ++step) {
        double level = 0.0, r;
        for (i = 0; i < RTI_NX; ++i) {
            double acc = yN[i];
            for (j = 0; j < RTI_NX; ++j) acc += JN[i * RTI_NX + j] * (x[j] - xbar[j]);
            ylin[i] = acc;
        }
        for (i = 0; i < RTI_NX; ++i) {
            double acc = 0.0;
            for (j = 0; j < RTI_NX; ++j) acc += S[i * RTI_NX + j] * ylin[j];
            level += acc * acc;
        }
        if (!(level > 1.0 + RTI_FINE_LEVEL_TOL)) break;
        top_yw[0] = 0.0;
        select_facets(ylin, JN, x, top_id, top_id, top_H, top_h, top_yw, 1, 1);
        if (!(level <= 1.0 + RTI_FINE_PROJECTION_LEVEL_TOL)) {
            if (RTI_FINE_CELLS == 0) return 1; /* grid-free: the carried row is xbar_N's direction */
            for (f = 0; f < RTI_NF && h_fine[f] < RTI_FINE_RELAXED_OFFSET; ++f) /* the enforced rows */
                if (facet_ids[f] == top_id[0]) return 0;
            return 1;
        }
        r = -top_h[0];
        for (j = 0; j < RTI_NX; ++j) r += top_H[j] * x[j];
        if (!(r > 0.0)) break;
        for (j = 0; j < RTI_NX; ++j) x[j] -= r * top_H[j];
        moved = 1;
    }
    if (moved)
        for (i = 0; i < RTI_NX; ++i) zsol[c0 + i] = (x[i] - xbar[i]) / rti_D[c0 + i];
    return 0;
}

/* RTIController._check_terminal: copy the solution into zsol, ysol; while its terminal node left the
 * carried cap, carry the facets nearest to it and solve again from it (at most
 * RTI_FINE_MAX_RESELECTIONS times); info.iterations sums the solves.  Returns the last status. */
static int check_terminal(int status)
{
    double x[RTI_NX], ylin[RTI_NX];
    long long old_ids[RTI_NF];
    int attempt, iterations = info.iterations;
    for (attempt = 0; attempt <= RTI_FINE_MAX_RESELECTIONS; ++attempt) {
        memcpy(zsol, SOLVER->solution->x, sizeof zsol);
        memcpy(ysol, SOLVER->solution->y, sizeof ysol);
        if (!check_solution(x, ylin) || attempt == RTI_FINE_MAX_RESELECTIONS) break;
        memcpy(old_ids, facet_ids, sizeof old_ids);
        select_facets(ylin, JN, x, old_ids, facet_ids, H_fine, h_fine, ysol + RTI_ROW_TERM, RTI_NF, RTI_NF);
        write_fine_rows();
        osqp_update_data_vec(SOLVER, q_s, l_s, u_s);
        osqp_update_data_mat(SOLVER, Px_s, 0, RTI_NNZ_P, Ax_s, 0, RTI_NNZ_A);
        osqp_warm_start(SOLVER, zsol, ysol);
        status = solve();
        iterations += info.iterations;
        if (status != OSQP_SOLVED) break;
    }
    info.iterations = iterations;
    return status;
}
#endif

/* Terminal rows and blocks, slack entries (the rest of write_qp_values). */
static void write_terminal(double E)
{
    const int c0 = RTI_N * RTI_NW;
    const double curvature = 1.0 + mu;
    int a, b, f, s;
    for (a = 0; a < RTI_NX; ++a) {
        q_s[c0 + a] = dE[a] * rti_q_factor[c0 + a];
        for (b = a; b < RTI_NX; ++b) {
            int p = rti_pos_Pterm[a * RTI_NX + b];
            Px_s[p] = curvature * HE[a * RTI_NX + b] * rti_P_factor[p];
        }
    }
#if RTI_LINEARISED_ELLIPSOID
    {   /* normalised like a polytope facet, so the frozen row scaling stays valid */
        double nrm = 0.0;
        int j;
        for (j = 0; j < RTI_NX; ++j) nrm += dE[j] * dE[j];
        nrm = dmax(sqrt(nrm), 1e-12);
        for (j = 0; j < RTI_NX; ++j) {
            int p = rti_pos_term[j];
            Ax_s[p] = dE[j] / nrm * rti_A_factor[p];
        }
        l_s[RTI_ROW_TERM] = -INF;
        u_s[RTI_ROW_TERM] = scale_u((rti_alpha - E) / nrm, RTI_ROW_TERM);
        (void)f;
    }
#elif RTI_FINE_POLYTOPE
    write_fine_rows();
    (void)f;
    (void)E;
#else
    for (f = 0; f < RTI_NF; ++f) {
        double acc = 0.0;
        int j;
        for (j = 0; j < RTI_NX; ++j) acc += rti_H_poly[f * RTI_NX + j] * xs[RTI_N * RTI_NX + j];
        l_s[RTI_ROW_TERM + f] = -INF;
        u_s[RTI_ROW_TERM + f] = scale_u(rti_h_poly[f] - acc, RTI_ROW_TERM + f);
    }
#endif
    write_slack_entries();
    for (s = RTI_COL_S0; s < RTI_NV; ++s) q_s[s] = 1.0 * rti_q_factor[s];
}

/* Change the L1 weights of the written QP (qp.write_slack_weights): the slack entries only. */
static void write_slack_weights(void)
{
    const double inv_l1 = 1.0 / w_path;
    int i;
    for (i = 0; i < RTI_N * RTI_G * RTI_NH; ++i) {
        const int p = rti_pos_path_s[i];
        Ax_s[p] = (Ax_s[p] > 0.0 ? inv_l1 : -inv_l1) * rti_A_factor[p];
    }
    write_slack_entries();
}

/* L1 weights for the next QP writes; the slack warm start (shat = l1 s) follows. */
static void set_weights(double path_l1, double term_l1)
{
    int c;
    for (c = RTI_COL_S0; c < RTI_NV - 1; ++c) z_ws[c] *= path_l1 / w_path;
    z_ws[RTI_NV - 1] *= term_l1 / w_term;
    w_path = path_l1;
    w_term = term_l1;
}

void rti_simulate(const double *x, const double *u, double h, int steps, double *out)
{
    double k1[RTI_NX], k2[RTI_NX], k3[RTI_NX], k4[RTI_NX], X[RTI_NX];
    int i, s;
    for (i = 0; i < RTI_NX; ++i) out[i] = x[i];
    for (s = 0; s < steps; ++s) {
        rti_f(out, u, rti_p, k1);
        for (i = 0; i < RTI_NX; ++i) X[i] = out[i] + 0.5 * h * k1[i];
        rti_f(X, u, rti_p, k2);
        for (i = 0; i < RTI_NX; ++i) X[i] = out[i] + 0.5 * h * k2[i];
        rti_f(X, u, rti_p, k3);
        for (i = 0; i < RTI_NX; ++i) X[i] = out[i] + h * k3[i];
        rti_f(X, u, rti_p, k4);
        for (i = 0; i < RTI_NX; ++i) out[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
    }
}

/* u_out = k(x) clipped to U; x_out = RK4 over one interval from x under u_out */
static void law_interval(const double *x, double *u_out, double *x_out)
{
    int i;
    rti_terminal_law(x, rti_K, rti_p, u_out);
    for (i = 0; i < RTI_NU; ++i) u_out[i] = clip(u_out[i], rti_u_min[i], rti_u_max[i]);
    rti_simulate(x, u_out, rti_h, RTI_M, x_out);
}

/* Drop the first interval, append one under the terminal law clipped to U, as in (10). */
static void shift_trajectory(void)
{
    memmove(xs, xs + RTI_NX, sizeof(double) * RTI_N * RTI_NX);
    memmove(us, us + RTI_NU, sizeof(double) * (RTI_N - 1) * RTI_NU);
    law_interval(xs + (RTI_N - 1) * RTI_NX, us + (RTI_N - 1) * RTI_NU, xs + RTI_N * RTI_NX);
}

static void reset_vectors(void)
{
    int i;
    memcpy(Ax_s, rti_Ax_init, sizeof Ax_s);
    memset(Px_s, 0, sizeof Px_s);
    memset(q_s, 0, sizeof q_s);
    memset(l_s, 0, sizeof l_s);
    memset(u_s, 0, sizeof u_s);
    memset(z_ws, 0, sizeof z_ws);
    for (i = 0; i < RTI_NF; ++i) l_s[RTI_ROW_TERM + i] = -INF;
    for (i = RTI_ROW_SLACK; i < RTI_NC; ++i) u_s[i] = INF;
    memset(&info, 0, sizeof info);
    w_path = rti_slack_l1;
    w_term = rti_terminal_slack_l1;
}

/* Duals consistent with unused slacks (P z + q + A'y = 0, q = 1) and no active row. */
static void reset_duals(void)
{
    int i;
    memset(y, 0, sizeof y);
    for (i = RTI_ROW_SLACK; i < RTI_NC; ++i) y[i] = -rti_cost_scaling / rti_E[i];
}

int rti_set_plan(const double *xs_in, const double *us_in, const double *y_in, double mu_in, double rho,
                 int has_plan_in, int shift_pending_in)
{
    reset_vectors();
    memcpy(xs, xs_in, sizeof xs);
    memcpy(us, us_in, sizeof us);
    if (y_in) {
        memcpy(y, y_in, sizeof y);
    } else {
        reset_duals();
    }
    mu = mu_in;
    has_plan = has_plan_in;
    shift_pending = shift_pending_in;
    rehearsed = converged = steps_since_start = 0;
    info.mu = mu;
    info.rho = SOLVER->settings->rho;
    if (rho > 0.0) {
        int err = (int)osqp_update_rho(SOLVER, rho);
        info.rho = SOLVER->settings->rho;
        return err;
    }
    return 0;
}

int rti_set_facets(const long long *y_ids)
{
#if RTI_FINE_POLYTOPE
    memcpy(y_facet_ids, y_ids, sizeof y_facet_ids);
    return 0;
#else
    (void)y_ids;
    return -1;
#endif
}

int rti_set_rehearsal(int held, int converged_in, int steps, const double *xs_r, const double *us_r,
                      const double *y_r, const double *z_r, const long long *ids_r)
{
    if (held < 0 || held > RTI_REHEARSAL || converged_in < 0 || converged_in > held || steps < 0
        || (held > 0 && !(xs_r && us_r && y_r && z_r))) return -1;
#if RTI_FINE_POLYTOPE
    if (held > 0 && !ids_r) return -1;
    if (held > 0) memcpy(reh_ids, ids_r, sizeof(long long) * held * RTI_NF);
#else
    (void)ids_r;
#endif
    if (held > 0) {
        memcpy(reh_xs, xs_r, sizeof(double) * held * (RTI_N + 1) * RTI_NX);
        memcpy(reh_us, us_r, sizeof(double) * held * RTI_N * RTI_NU);
        memcpy(reh_y, y_r, sizeof(double) * held * RTI_NC);
        memcpy(reh_z, z_r, sizeof(double) * held * RTI_NV);
    }
    rehearsed = held;
    converged = converged_in;
    steps_since_start = steps;
    return 0;
}

/* The warm start of rehearsed step e (rti_phases.rehearsed_warm_start): the rehearsal's plan as the
 * deviation from the linearisation point, its slacks and scaled duals. */
static void rehearsed_warm_start(int e)
{
    const double *xr = reh_xs + e * (RTI_N + 1) * RTI_NX, *ur = reh_us + e * RTI_N * RTI_NU;
    const double *zr = reh_z + e * RTI_NV;
    int k, i;
    for (k = 0; k < RTI_N; ++k) {
        for (i = 0; i < RTI_NX; ++i)
            z_ws[k * RTI_NW + i] = (xr[k * RTI_NX + i] - xs[k * RTI_NX + i]) / rti_D[k * RTI_NW + i];
        for (i = 0; i < RTI_NU; ++i)
            z_ws[k * RTI_NW + RTI_NX + i] = (ur[k * RTI_NU + i] - us[k * RTI_NU + i]) / rti_D[k * RTI_NW + RTI_NX + i];
    }
    for (i = 0; i < RTI_NX; ++i)
        z_ws[RTI_N * RTI_NW + i] = (xr[RTI_N * RTI_NX + i] - xs[RTI_N * RTI_NX + i]) / rti_D[RTI_N * RTI_NW + i];
    for (i = RTI_COL_S0; i < RTI_NV; ++i) z_ws[i] = zr[i];
    memcpy(y_ws, reh_y + e * RTI_NC, sizeof y_ws);
}

void rti_set_last(const double *x, const double *u)
{
    memcpy(x_last, x, sizeof x_last);
    memcpy(u_apply, u, sizeof u_apply);
}

void rti_set_penalty(double path_l1, double term_l1, const double *slacks)
{
    int i;
    w_path = path_l1;
    w_term = term_l1;
    for (i = 0; i < RTI_N + 1; ++i) z_ws[RTI_COL_S0 + i] = slacks ? slacks[i] : 0.0;
}

int rti_init(void)
{
    int err = rti_set_plan(rti_plan_xs, rti_plan_us, rti_plan_y, rti_plan_mu, rti_plan_rho, RTI_PLAN_HAS_PLAN, 0);
    rti_set_penalty(rti_plan_l1[0], rti_plan_l1[1], rti_plan_slacks);
    rti_set_rehearsal(RTI_PLAN_REHEARSED, RTI_PLAN_CONVERGED, RTI_PLAN_STEPS, rti_plan_reh_xs, rti_plan_reh_us, rti_plan_reh_y,
                      rti_plan_reh_z, rti_plan_reh_ids);
    return err;
}

/* The terminal law clipped to U rolled out from x0: nodes xo (RTI_N+1)*RTI_NX, inputs uo. */
static void rollout(const double *x0, double *xo, double *uo)
{
    int k;
    memcpy(xo, x0, sizeof(double) * RTI_NX);
    for (k = 0; k < RTI_N; ++k) law_interval(xo + k * RTI_NX, uo + k * RTI_NU, xo + (k + 1) * RTI_NX);
}

int rti_set_rollout(const double *x0)
{
    static double xr[(RTI_N + 1) * RTI_NX], ur[RTI_N * RTI_NU];
    rollout(x0, xr, ur);
    return rti_set_plan(xr, ur, 0, 0.0, rti_rho0, 0, 0); /* the configured rho, as RTIController.reset */
}

static int finite_state(const double *x)
{
    double s = 0.0;
    int i;
    for (i = 0; i < RTI_NX; ++i) s += x[i];
    return isfinite(s);
}

/* Initial-state rows dx_0 = x - xbar_0 and the primal warm start; returns the violation of the
 * path bounds one integration step after x, to first order (rti._embed_state). */
static double embed(const double *x)
{
    double violation = 0.0;
    int i, j;
    for (i = 0; i < RTI_NX; ++i) {
        const double d = x[i] - xs[i];
        l_s[i] = d * rti_E[i];
        u_s[i] = l_s[i];
        z_ws[i] = d / rti_D[i];
    }
    for (i = 0; i < RTI_NH; ++i) {
        double v = h1[i];
        for (j = 0; j < RTI_NX; ++j) v += Jh1[i * RTI_NW + j] * (x[j] - xs[j]);
        violation = dmax(dmax(violation, v - rti_h_max[i]), rti_h_min[i] - v);
    }
    return violation;
}

static int at_recovery(void) { return w_path == rti_recovery_l1[0] && w_term == rti_recovery_l1[1]; }

/* The prepared QP at the recovery weights: slack entries, then OSQP's update (refactorisation). */
static void enter_recovery(void)
{
    set_weights(rti_recovery_l1[0], rti_recovery_l1[1]);
    write_slack_weights();
    osqp_update_data_vec(SOLVER, q_s, l_s, u_s);
    osqp_update_data_mat(SOLVER, Px_s, 0, RTI_NNZ_P, Ax_s, 0, RTI_NNZ_A);
}

#if RTI_PRESOLVE
/* --- the presolve's verified tangential predictor (rti_qih/predictor.py, the same operations in the
 * same order): setup after a solved presolve, predict in the feedback ------------------------------ */
#define PRED_INACTIVE 0
#define PRED_EQUALITY 1
#define PRED_UPPER 2
#define PRED_LOWER 3
static double pred_L[RTI_NV * RTI_PRED_BMAX];         /* Cholesky factors of P's diagonal blocks */
static double pred_W[RTI_NV * RTI_NV], pred_S[RTI_NV * RTI_NV]; /* L^-1 A_a' by rows; Cholesky of S */
static int pred_S_first[RTI_NV];                      /* S's envelope: the first nonzero of each row */
static double pred_Y[RTI_NV * RTI_NX], pred_Z[RTI_NV * RTI_NX]; /* dy_a/db, dz/db */
static double pred_zb[RTI_NV], pred_yb[RTI_NV], pred_lb[RTI_NX]; /* the presolve's solution, x0 bounds */
static double pred_z[RTI_NV], pred_y[RTI_NC], pred_d[RTI_NX]; /* the prediction, the change of the x0 bounds */
static double pred_Azb[RTI_NC], pred_AZ[RTI_NC * RTI_NX];     /* A z = Azb + AZ d */
static double pred_Pzb[RTI_NV], pred_PZ[RTI_NV * RTI_NX];     /* P z = Pzb + PZ d */
static double pred_Atyb[RTI_NV], pred_AtY[RTI_NV * RTI_NX];   /* A'y = Atyb + AtY d */
static int pred_n_active, pred_active[RTI_NV], pred_kind[RTI_NC];
static int pred_block_rows[RTI_PRED_NB * RTI_NV], pred_block_count[RTI_PRED_NB], pred_block_mark[RTI_PRED_NB];

static int pred_factor_p_blocks(void)
{
    int b, i, j, k, c, p;
    for (b = 0; b < RTI_PRED_NB; ++b) {
        const int s = rti_pred_block_start[b], e = rti_pred_block_start[b + 1];
        for (i = s; i < e; ++i)
            for (j = 0; j < e - s; ++j) pred_L[i * RTI_PRED_BMAX + j] = 0.0;
        for (c = s; c < e; ++c)
            for (p = rti_pred_P_indptr[c]; p < rti_pred_P_indptr[c + 1]; ++p)
                pred_L[c * RTI_PRED_BMAX + rti_pred_P_indices[p] - s] = Px_s[p];
        for (j = 0; j < e - s; ++j) {
            const double diag = pred_L[(s + j) * RTI_PRED_BMAX + j];
            double d = diag;
            for (k = 0; k < j; ++k) d -= pred_L[(s + j) * RTI_PRED_BMAX + k] * pred_L[(s + j) * RTI_PRED_BMAX + k];
            if (!(d > RTI_PRED_PIVOT_TOL * diag)) return 0;
            d = sqrt(d);
            pred_L[(s + j) * RTI_PRED_BMAX + j] = d;
            for (i = j + 1; i < e - s; ++i) {
                double v = pred_L[(s + i) * RTI_PRED_BMAX + j];
                for (k = 0; k < j; ++k) v -= pred_L[(s + i) * RTI_PRED_BMAX + k] * pred_L[(s + j) * RTI_PRED_BMAX + k];
                pred_L[(s + i) * RTI_PRED_BMAX + j] = v / d;
            }
        }
    }
    return 1;
}

/* predictor.setup: the active set of the solution (z, y) of the prepared QP and its sensitivity. */
/* predictor.affine_maps: A z, P z and A'y of the prediction as affine maps of d; the prediction's
 * duals set to 0 (pred_predict writes only the k active rows). */
static void pred_affine_maps(int k)
{
    int a, c, i, p, r;
    for (r = 0; r < RTI_NC; ++r) {
        pred_Azb[r] = 0.0;
        pred_y[r] = 0.0;
        for (i = 0; i < RTI_NX; ++i) pred_AZ[r * RTI_NX + i] = 0.0;
    }
    for (c = 0; c < RTI_NV; ++c) {
        pred_Pzb[c] = 0.0;
        pred_Atyb[c] = 0.0;
        for (i = 0; i < RTI_NX; ++i) {
            pred_PZ[c * RTI_NX + i] = 0.0;
            pred_AtY[c * RTI_NX + i] = 0.0;
        }
    }
    for (c = 0; c < RTI_NV; ++c) {
        for (p = rti_pred_A_indptr[c]; p < rti_pred_A_indptr[c + 1]; ++p) {
            const double v = Ax_s[p];
            r = rti_pred_A_indices[p];
            pred_Azb[r] += v * pred_zb[c];
            for (i = 0; i < RTI_NX; ++i) pred_AZ[r * RTI_NX + i] += v * pred_Z[c * RTI_NX + i];
        }
        for (p = rti_pred_P_indptr[c]; p < rti_pred_P_indptr[c + 1]; ++p) {
            const double v = Px_s[p];
            r = rti_pred_P_indices[p];
            pred_Pzb[r] += v * pred_zb[c];
            for (i = 0; i < RTI_NX; ++i) pred_PZ[r * RTI_NX + i] += v * pred_Z[c * RTI_NX + i];
            if (r != c) {
                pred_Pzb[c] += v * pred_zb[r];
                for (i = 0; i < RTI_NX; ++i) pred_PZ[c * RTI_NX + i] += v * pred_Z[r * RTI_NX + i];
            }
        }
    }
    for (a = 0; a < k; ++a) {
        r = pred_active[a];
        for (p = rti_pred_row_ptr[r]; p < rti_pred_row_ptr[r + 1]; ++p) {
            const double v = Ax_s[rti_pred_row_pos[p]];
            c = rti_pred_row_col[p];
            pred_Atyb[c] += v * pred_yb[a];
            for (i = 0; i < RTI_NX; ++i) pred_AtY[c * RTI_NX + i] += v * pred_Y[a * RTI_NX + i];
        }
    }
}

static int pred_setup(const double *z, const double *yv)
{
    int r, k = 0, a, b, c, t, t2, i, j, p;
    pred_n_active = 0;
    for (i = 0; i < RTI_NX; ++i)
        if (l_s[i] != u_s[i]) return 0;
    if (!pred_factor_p_blocks()) return 0;
    for (r = 0; r < RTI_NC; ++r) {
        int kind = PRED_INACTIVE;
        if (l_s[r] == u_s[r]) kind = PRED_EQUALITY;
        else if (yv[r] > RTI_PRED_ACTIVE_DUAL_TOL) kind = PRED_UPPER;
        else if (yv[r] < -RTI_PRED_ACTIVE_DUAL_TOL) kind = PRED_LOWER;
        pred_kind[r] = kind;
        if (kind != PRED_INACTIVE) {
            const double bound = kind == PRED_UPPER ? u_s[r] : l_s[r];
            if (k == RTI_NV || !(fabs(bound) < RTI_PRED_INFINITE_BOUND)) return 0;
            pred_active[k] = r;
            pred_yb[k] = yv[r];
            ++k;
        }
    }
    for (b = 0; b < RTI_PRED_NB; ++b) {
        pred_block_count[b] = 0;
        pred_block_mark[b] = -1;
    }
    for (a = 0; a < k; ++a) {
        r = pred_active[a];
        for (p = rti_pred_row_ptr[r]; p < rti_pred_row_ptr[r + 1]; ++p) {
            b = rti_pred_col_block[rti_pred_row_col[p]];
            if (pred_block_mark[b] != a) {
                pred_block_mark[b] = a;
                pred_block_rows[b * RTI_NV + pred_block_count[b]] = a;
                pred_block_count[b] += 1;
                for (c = rti_pred_block_start[b]; c < rti_pred_block_start[b + 1]; ++c) pred_W[a * RTI_NV + c] = 0.0;
            }
        }
        for (p = rti_pred_row_ptr[r]; p < rti_pred_row_ptr[r + 1]; ++p)
            pred_W[a * RTI_NV + rti_pred_row_col[p]] = Ax_s[rti_pred_row_pos[p]];
    }
    for (b = 0; b < RTI_PRED_NB; ++b) {
        const int s = rti_pred_block_start[b], e = rti_pred_block_start[b + 1];
        for (t = 0; t < pred_block_count[b]; ++t) {
            double *w = pred_W + pred_block_rows[b * RTI_NV + t] * RTI_NV;
            for (i = 0; i < e - s; ++i) {
                double v = w[s + i];
                for (j = 0; j < i; ++j) v -= pred_L[(s + i) * RTI_PRED_BMAX + j] * w[s + j];
                w[s + i] = v / pred_L[(s + i) * RTI_PRED_BMAX + i];
            }
        }
    }
    for (a = 0; a < k; ++a) pred_S_first[a] = a;
    for (b = 0; b < RTI_PRED_NB; ++b)
        for (t = 0; t < pred_block_count[b]; ++t) {
            const int first = pred_block_rows[b * RTI_NV];
            a = pred_block_rows[b * RTI_NV + t];
            if (first < pred_S_first[a]) pred_S_first[a] = first;
        }
    for (a = 0; a < k; ++a)
        for (c = pred_S_first[a]; c <= a; ++c) pred_S[a * RTI_NV + c] = 0.0;
    for (b = 0; b < RTI_PRED_NB; ++b) {
        const int s = rti_pred_block_start[b], e = rti_pred_block_start[b + 1];
        for (t = 0; t < pred_block_count[b]; ++t) {
            a = pred_block_rows[b * RTI_NV + t];
            for (t2 = 0; t2 <= t; ++t2) {
                double acc = 0.0;
                c = pred_block_rows[b * RTI_NV + t2];
                for (i = s; i < e; ++i) acc += pred_W[a * RTI_NV + i] * pred_W[c * RTI_NV + i];
                pred_S[a * RTI_NV + c] += acc;
            }
        }
    }
    for (j = 0; j < k; ++j) {
        const double diag = pred_S[j * RTI_NV + j];
        double d = diag;
        for (t = pred_S_first[j]; t < j; ++t) d -= pred_S[j * RTI_NV + t] * pred_S[j * RTI_NV + t];
        if (!(d > RTI_PRED_PIVOT_TOL * diag)) return 0;
        d = sqrt(d);
        pred_S[j * RTI_NV + j] = d;
        for (i = j + 1; i < k; ++i)
            if (pred_S_first[i] <= j) {
                double v = pred_S[i * RTI_NV + j];
                const int t0 = pred_S_first[i] > pred_S_first[j] ? pred_S_first[i] : pred_S_first[j];
                for (t = t0; t < j; ++t) v -= pred_S[i * RTI_NV + t] * pred_S[j * RTI_NV + t];
                pred_S[i * RTI_NV + j] = v / d;
            }
    }
    for (i = 0; i < RTI_NX; ++i) {
        for (a = 0; a < k; ++a) {
            double v = a == i ? -1.0 : 0.0;
            for (t = pred_S_first[a]; t < a; ++t) v -= pred_S[a * RTI_NV + t] * pred_Y[t * RTI_NX + i];
            pred_Y[a * RTI_NX + i] = v / pred_S[a * RTI_NV + a];
        }
        for (a = k - 1; a >= 0; --a) {
            double v = pred_Y[a * RTI_NX + i];
            for (t = a + 1; t < k; ++t)
                if (pred_S_first[t] <= a) v -= pred_S[t * RTI_NV + a] * pred_Y[t * RTI_NX + i];
            pred_Y[a * RTI_NX + i] = v / pred_S[a * RTI_NV + a];
        }
    }
    for (b = 0; b < RTI_PRED_NB; ++b) {
        const int s = rti_pred_block_start[b], e = rti_pred_block_start[b + 1];
        for (c = s; c < e; ++c)
            for (i = 0; i < RTI_NX; ++i) {
                double acc = 0.0;
                for (t = 0; t < pred_block_count[b]; ++t) {
                    a = pred_block_rows[b * RTI_NV + t];
                    acc += pred_W[a * RTI_NV + c] * pred_Y[a * RTI_NX + i];
                }
                pred_Z[c * RTI_NX + i] = acc;
            }
        for (i = 0; i < RTI_NX; ++i) {
            for (c = e - 1; c >= s; --c) {
                double v = pred_Z[c * RTI_NX + i];
                for (j = c + 1; j < e; ++j) v -= pred_L[j * RTI_PRED_BMAX + c - s] * pred_Z[j * RTI_NX + i];
                pred_Z[c * RTI_NX + i] = v / pred_L[c * RTI_PRED_BMAX + c - s];
            }
            for (c = s; c < e; ++c) pred_Z[c * RTI_NX + i] = -pred_Z[c * RTI_NX + i];
        }
    }
    for (c = 0; c < RTI_NV; ++c) pred_zb[c] = z[c];
    for (i = 0; i < RTI_NX; ++i) pred_lb[i] = l_s[i];
    pred_affine_maps(k);
    pred_n_active = k;
    return k;
}

/* predictor.predict: the predicted solution (pred_z, pred_y) at the embedded state; 1 when it passes
 * OSQP's termination test. */
static int pred_predict(void)
{
    const OSQPSettings *st = SOLVER->settings;
    const int k = pred_n_active;
    double prim = 0.0, norm_Az = 0.0, norm_zt = 0.0, support = 0.0;
    double dual = 0.0, norm_q = 0.0, norm_Aty = 0.0, norm_Pz = 0.0, zPz = 0.0, qz = 0.0, gap;
    int a, c, i, r, same_set = 1;
    if (k == 0) return 0;
    for (i = 0; i < RTI_NX; ++i) pred_d[i] = l_s[i] - pred_lb[i];
    for (c = 0; c < RTI_NV; ++c) {
        double acc = pred_zb[c];
        for (i = 0; i < RTI_NX; ++i) acc += pred_Z[c * RTI_NX + i] * pred_d[i];
        pred_z[c] = acc;
    }
    for (a = 0; a < k; ++a) {
        double acc = pred_yb[a];
        int kind;
        for (i = 0; i < RTI_NX; ++i) acc += pred_Y[a * RTI_NX + i] * pred_d[i];
        r = pred_active[a];
        kind = pred_kind[r];
        if ((kind == PRED_UPPER && acc < 0.0) || (kind == PRED_LOWER && acc > 0.0)) same_set = 0;
        pred_y[r] = acc;
    }
    if (!same_set) return 0;
    for (r = 0; r < RTI_NC; ++r) {
        const int kind = pred_kind[r];
        double Az = pred_Azb[r], zt;
        for (i = 0; i < RTI_NX; ++i) Az += pred_AZ[r * RTI_NX + i] * pred_d[i];
        if (kind == PRED_UPPER) {
            zt = u_s[r];
            support += u_s[r] * pred_y[r];
        } else if (kind == PRED_INACTIVE) {
            zt = dmin(dmax(Az, l_s[r]), u_s[r]);
        } else { /* equality (l = u) or lower-active (y <= 0): u'max(y, 0) + l'min(y, 0) = l y */
            zt = l_s[r];
            support += l_s[r] * pred_y[r];
        }
        prim = dmax(prim, fabs(Az - zt));
        norm_Az = dmax(norm_Az, fabs(Az));
        norm_zt = dmax(norm_zt, fabs(zt));
    }
    for (c = 0; c < RTI_NV; ++c) {
        const double zc = pred_z[c];
        double Pz = pred_Pzb[c], Aty = pred_Atyb[c];
        for (i = 0; i < RTI_NX; ++i) {
            Pz += pred_PZ[c * RTI_NX + i] * pred_d[i];
            Aty += pred_AtY[c * RTI_NX + i] * pred_d[i];
        }
        dual = dmax(dual, fabs(Pz + q_s[c] + Aty));
        norm_q = dmax(norm_q, fabs(q_s[c]));
        norm_Aty = dmax(norm_Aty, fabs(Aty));
        norm_Pz = dmax(norm_Pz, fabs(Pz));
        zPz += Pz * zc;
        qz += q_s[c] * zc;
    }
    if (!(prim < st->eps_abs + st->eps_rel * dmax(norm_Az, norm_zt))) return 0;
    if (!(dual < st->eps_abs + st->eps_rel * dmax(norm_q, dmax(norm_Aty, norm_Pz)))) return 0;
    gap = zPz + qz + support;
    if (!(fabs(gap) < st->eps_abs + st->eps_rel * dmax(fabs(zPz), dmax(fabs(qz), fabs(support))))) return 0;
    return 1;
}
#endif

static int solve(void);

/* The dual warm start of the shifted plan's end (qp.appended_stage_duals): its terminal rows start
   inactive, the costates of the last two nodes follow from stationarity at the plan, the last first. */
static void appended_stage_duals(void)
{
    int i, e;
    for (i = 0; i < RTI_NF; ++i) y_ws[RTI_ROW_TERM + i] = 0.0;
    for (i = 0; i < RTI_NCOSTATE; ++i) {
        double acc = q_s[rti_costate_col[i]];
        for (e = rti_costate_ptr[i]; e < rti_costate_ptr[i + 1]; ++e)
            acc += Ax_s[rti_costate_pos[e]] * y_ws[rti_costate_src[e]];
        y_ws[rti_costate_row[i]] = -acc / Ax_s[rti_costate_diag[i]];
    }
}

int rti_prepare(void)
{
    double E, nrm = 0.0;
    const int shifted = shift_pending;
    /* the start-up rehearsal's entry of this step, or -1 */
    const int rehearsal = shifted && steps_since_start >= 1 && steps_since_start <= rehearsed ? steps_since_start - 1 : -1;
    int k, i, err;
    if (shift_pending) {
        if (rehearsal >= 0 && rehearsal < converged) { /* the rehearsal's converged plan: this step's linearisation point */
            memcpy(xs, reh_xs + rehearsal * (RTI_N + 1) * RTI_NX, sizeof xs);
            memcpy(us, reh_us + rehearsal * RTI_N * RTI_NU, sizeof us);
        } else {
            shift_trajectory();
        }
        if (rehearsal >= 0) {
            rehearsed_warm_start(rehearsal);
        } else {
            for (i = 0; i < RTI_NC; ++i) y_ws[i] = y[rti_dual_src[i]] * rti_dual_ratio[i];
            for (i = 0; i < RTI_COL_S0; ++i) z_ws[i] = 0.0;                  /* deviations from the shifted plan */
            for (i = RTI_COL_S0; i < RTI_NV - 2; ++i) z_ws[i] = z_ws[i + 1]; /* path slacks shift */
        }
        shift_pending = 0;
    } else {
        memcpy(y_ws, y, sizeof y_ws);
    }
    for (k = 0; k < RTI_N; ++k) {
        rk4_interval(xs + k * RTI_NX, us + k * RTI_NU);
        write_interval(k);
        if (k == 0) {
            memcpy(h1, ihs, sizeof h1);
            memcpy(Jh1, iJh, sizeof Jh1);
        }
    }
    E = terminal_cost(xs + RTI_N * RTI_NX);
    info.level = E;
#if RTI_FINE_POLYTOPE  /* the facets carried at xbar_N (the real-time steps keep the full curvature) */
    /* away from the boundary: the radial row only (radial_row, relax_far_facets) */
    const int relax = E < RTI_FINE_RELAX_LEVEL * rti_alpha;
    if (rehearsal >= 0 && reh_ids[rehearsal * RTI_NF] >= 0) { /* the rehearsal's (carries_rehearsal) */
        memcpy(facet_ids, reh_ids + rehearsal * RTI_NF, sizeof facet_ids);
        carry_facets(facet_ids, yN, JN, xs + RTI_N * RTI_NX, reh_ids + rehearsal * RTI_NF, H_fine, h_fine,
                     y_ws + RTI_ROW_TERM, RTI_NF, relax ? 1 : RTI_NF);
    } else if (relax) {
        radial_row(E, xs + RTI_N * RTI_NX, y_facet_ids, facet_ids, H_fine, h_fine, y_ws + RTI_ROW_TERM, RTI_NF);
    } else {
        select_facets(yN, JN, xs + RTI_N * RTI_NX, y_facet_ids, facet_ids, H_fine, h_fine, y_ws + RTI_ROW_TERM,
                      RTI_NF, RTI_NF);
    }
    if (relax)
        for (i = 1; i < RTI_NF; ++i) {
            for (k = 0; k < RTI_NX; ++k) H_fine[i * RTI_NX + k] = 0.0;
            h_fine[i] = RTI_FINE_RELAXED_OFFSET;
            y_ws[RTI_ROW_TERM] += y_ws[RTI_ROW_TERM + i];
            y_ws[RTI_ROW_TERM + i] = 0.0;
        }
#endif
    for (i = 0; i < RTI_NX; ++i) nrm += dE[i] * dE[i];
    term_norm = dmax(sqrt(nrm), 1e-12);
    write_terminal(E);
    if (shifted && rehearsal < 0) appended_stage_duals();
    for (i = 0; i < RTI_NX; ++i) l_s[i] = u_s[i] = 0.0; /* initial-state rows: set by the feedback */
    err = (int)osqp_update_data_vec(SOLVER, q_s, l_s, u_s);
    if (err) return err;
    err = (int)osqp_update_data_mat(SOLVER, Px_s, 0, RTI_NNZ_P, Ax_s, 0, RTI_NNZ_A);
    if (err) return err;
    presolved = 0;
    info.presolve_iterations = 0;
#if RTI_PRESOLVE  /* the QP at the predicted state; the feedback continues from its iterates */
    pred_n_active = 0;
    if (has_plan) {
        if (shifted) rti_simulate(x_last, u_apply, rti_h, RTI_M, x_pred);
        else memcpy(x_pred, xs, sizeof x_pred);
        if (finite_state(x_pred)) {
            if (embed(x_pred) > rti_recovery_threshold && !at_recovery()) enter_recovery();
            osqp_update_data_vec(SOLVER, 0, l_s, u_s);
            osqp_warm_start(SOLVER, z_ws, y_ws);
            {
                int st = solve();
#if RTI_FINE_POLYTOPE  /* the cap follows the predicted state */
                if (st == OSQP_SOLVED) st = check_terminal(st);
#endif
                presolved = st == OSQP_SOLVED;
            }
            if (presolved) pred_setup(SOLVER->solution->x, SOLVER->solution->y); /* the feedback's predictor */
            info.presolve_iterations = info.iterations;
        }
    }
#else
    (void)shifted;
#endif
    return 0;
}

/* OSQP's solve, within the time limit when one is set: ADMM in chunks of two termination-check
 * intervals, the clock read between chunks (the limit is exceeded by at most one chunk).  A chunk
 * continues from the iterates of the last (warm start), and its termination checks fall on the same
 * iterations as in one solve, so the iterates are those of one solve until rho would adapt (every
 * adaptive_rho_interval iterations, which does not happen within a chunked solve).  Returns OSQP's
 * status, OSQP_TIME_LIMIT_REACHED when the limit stopped it; sets info.iterations. */
static int solve(void)
{
    OSQPSettings *st = SOLVER->settings;
    const OSQPInt max_iter = st->max_iter;
    const OSQPInt chunk = 2 * (st->check_termination > 0 ? st->check_termination : 1);
    OSQPInt done = 0;
    double t0;
    int status;
    if (time_limit <= 0.0 || !clock_s) {
        osqp_solve(SOLVER);
        info.iterations = (int)SOLVER->info->iter;
        return (int)SOLVER->info->status_val;
    }
    t0 = clock_s();
    for (;;) {
        st->max_iter = chunk < max_iter - done ? chunk : max_iter - done;
        SOLVER->info->status_val = OSQP_UNSOLVED;
        osqp_solve(SOLVER);
        done += SOLVER->info->iter;
        status = (int)SOLVER->info->status_val;
        if ((status != OSQP_MAX_ITER_REACHED && status != OSQP_SOLVED_INACCURATE) || done >= max_iter) break;
        if (clock_s() - t0 >= time_limit) {
            status = OSQP_TIME_LIMIT_REACHED;
            break;
        }
    }
    st->max_iter = max_iter;
    info.iterations = (int)done;
    return status;
}

int rti_set_time_limit(double seconds)
{
    if (!(seconds >= 0.0) || (seconds > 0.0 && !clock_s)) return -1;
    time_limit = seconds;
    return 0;
}

void rti_set_clock(double (*now_s)(void))
{
#if defined(_POSIX_C_SOURCE)
    clock_s = now_s ? now_s : posix_clock;
#else
    clock_s = now_s;
#endif
}

int rti_feedback(const double *x, double *u)
{
    double violation;
    int i, status, recovering;
#if RTI_PRESOLVE
    int pred_used = 0; /* this step's solution is the predictor's */
#endif
    if (!finite_state(x)) {
        for (i = 0; i < RTI_NU; ++i) u[i] = has_plan ? clip(us[i], rti_u_min[i], rti_u_max[i]) : 0.0;
        info.status = RTI_BAD_STATE;
        return RTI_BAD_STATE;
    }
    violation = embed(x);
    recovering = violation > rti_recovery_threshold && !at_recovery();
    if (recovering) enter_recovery();
    info.slack_l1 = w_path;
#if RTI_PRESOLVE  /* the presolve's verified tangential predictor (pred_predict) */
    if (presolved && !recovering && pred_predict()) {
        pred_used = 1;
#if RTI_FINE_POLYTOPE  /* its terminal node against P_fine, as a solver's (check_terminal's first check) */
        {
            double xn[RTI_NX], ylin[RTI_NX];
            memcpy(zsol, pred_z, sizeof zsol);
            memcpy(ysol, pred_y, sizeof ysol);
            if (check_solution(xn, ylin)) pred_used = 0; /* it left the carried cap: ADMM reselects */
        }
#endif
    }
    info.predicted = pred_used;
    if (pred_used) {
        status = OSQP_SOLVED;
        info.iterations = 0;
        memcpy(x_last, x, sizeof x_last);
    } else
#endif
    {
        osqp_update_data_vec(SOLVER, 0, l_s, u_s);
        if (presolved) { /* continue ADMM from the presolve's iterates, a check at every iteration */
            const OSQPInt interval = SOLVER->settings->check_termination;
            if (interval > 1) SOLVER->settings->check_termination = 1;
            status = solve();
            SOLVER->settings->check_termination = interval;
        } else {
            osqp_warm_start(SOLVER, z_ws, y_ws);
            status = solve();
        }
        memcpy(x_last, x, sizeof x_last);
#if RTI_FINE_POLYTOPE
        if (status == OSQP_SOLVED) status = check_terminal(status);
#endif
    }
    info.osqp_status = status;
    if (status == OSQP_SOLVED) {
#if RTI_FINE_POLYTOPE
        const double *zhat = zsol;
#elif RTI_PRESOLVE
        const double *zhat = pred_used ? pred_z : SOLVER->solution->x;
#else
        const double *zhat = SOLVER->solution->x;
#endif
        double slack = 0.0, projection = 0.0;
        int k;
#if RTI_FINE_POLYTOPE
        memcpy(y, ysol, sizeof y);
        memcpy(y_facet_ids, facet_ids, sizeof y_facet_ids);
        {   /* the carried facets' multipliers summed (unit normals, like the ellipsoid row) */
            double total = 0.0;
            for (i = 0; i < RTI_NF; ++i)
                total += dmax(y[RTI_ROW_TERM + i] * rti_E[RTI_ROW_TERM + i] / rti_cost_scaling, 0.0);
            mu = total / term_norm;
        }
#elif RTI_PRESOLVE
        memcpy(y, pred_used ? pred_y : SOLVER->solution->y, sizeof y);
#else
        memcpy(y, SOLVER->solution->y, sizeof y);
#endif
        memcpy(z_ws + RTI_COL_S0, zhat + RTI_COL_S0, sizeof(double) * (RTI_NV - RTI_COL_S0));
#if RTI_LINEARISED_ELLIPSOID   /* multiplier of E <= alpha (the row is normalised by |dE|) */
        mu = dmax(y[RTI_ROW_TERM] * rti_E[RTI_ROW_TERM] / rti_cost_scaling, 0.0) / term_norm;
#endif
        for (k = 0; k < RTI_N; ++k) { /* full step: xs, us += D zhat */
            for (i = 0; i < RTI_NX; ++i) xs[k * RTI_NX + i] += zhat[k * RTI_NW + i] * rti_D[k * RTI_NW + i];
            for (i = 0; i < RTI_NU; ++i)
                us[k * RTI_NU + i] += zhat[k * RTI_NW + RTI_NX + i] * rti_D[k * RTI_NW + RTI_NX + i];
        }
        for (i = 0; i < RTI_NX; ++i) xs[RTI_N * RTI_NX + i] += zhat[RTI_N * RTI_NW + i] * rti_D[RTI_N * RTI_NW + i];
        for (i = RTI_N * RTI_NW + RTI_NX; i < RTI_NV - 1; ++i) slack = dmax(slack, zhat[i] * rti_D[i] * (1.0 / w_path));
        slack = dmax(slack, zhat[RTI_NV - 1] * rti_D[RTI_NV - 1] * (1.0 / w_term));
        for (i = 0; i < RTI_NU; ++i) {
            const double v = clip(us[i], rti_u_min[i], rti_u_max[i]);
            projection = dmax(projection, fabs(v - us[i]));
            u_apply[i] = v;
        }
        info.slack = slack;
        info.projection = projection;
        has_plan = 1;
        info.status = status;
        if ((w_path != rti_slack_l1 || w_term != rti_terminal_slack_l1) && violation <= rti_recovery_threshold)
            set_weights(dmin(10.0 * w_path, rti_slack_l1), dmin(10.0 * w_term, rti_terminal_slack_l1));
    } else {
        const int restart = violation > rti_recovery_threshold; /* the plan does not start at x */
        info.slack = NAN;
        info.projection = 0.0;
        if (status != OSQP_TIME_LIMIT_REACHED) set_weights(rti_recovery_l1[0], rti_recovery_l1[1]);
        if (restart) { /* the terminal law rolled out from x (the start-up's guess), duals reset */
            rollout(x, xs, us);
            reset_duals();
            memset(z_ws, 0, sizeof z_ws);
            has_plan = 0;
        }
        if (has_plan) {
            for (i = 0; i < RTI_NU; ++i) u_apply[i] = clip(us[i], rti_u_min[i], rti_u_max[i]);
            info.status = RTI_FALLBACK_SHIFTED_PLAN;
        } else {
            rti_terminal_law(x, rti_K, rti_p, u_apply);
            for (i = 0; i < RTI_NU; ++i) u_apply[i] = clip(u_apply[i], rti_u_min[i], rti_u_max[i]);
            info.status = RTI_FALLBACK_TERMINAL_LAW;
        }
    }
    shift_pending = 1;
    steps_since_start += 1;
    info.mu = mu;
    info.rho = SOLVER->settings->rho;
    info.steps += 1;
    memcpy(u, u_apply, sizeof u_apply);
    return info.status;
}

const rti_info_t *rti_status(void) { return &info; }

const double *rti_nodes(void) { return xs; }

void rti_get_plan(double *xs_out, double *us_out, double *y_out)
{
    memcpy(xs_out, xs, sizeof xs);
    memcpy(us_out, us, sizeof us);
    if (y_out) memcpy(y_out, y, sizeof y);
}
