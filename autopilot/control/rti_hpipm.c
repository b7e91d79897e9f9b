/* One real-time iteration of the NMPC: linearise every shooting interval with the CasADi-generated
 * function qp_stage, then solve the structured QP.
 *
 * The QP solver is a Riccati recursion inside an active-set loop over the rotor-thrust boxes and the
 * soft path boxes, warm-started with the previous tick's active sets: in flight the boxes are rarely
 * active, so most ticks cost one linearisation and one or two Riccati sweeps (O(N nx^3), no
 * iterations of an interior point method). A path box enters a sweep as a quadratic term of its
 * stage's cost: held at its bound (a stiff penalty) or past it (the slack's own penalty), so a sweep
 * stays a sweep; from the constrained start, where a velocity or tilt box is active along the
 * horizon for 0.84 s, the sets settle in 1-5 sweeps. When they do not settle within sweeps_max
 * sweeps (rti_create's; 0 sends every QP there), the same QP goes to HPIPM's interior point method,
 * which handles every constraint; HPIPM ships with CasADi. Its solution's boxes at or past their
 * bounds are the next tick's active sets.
 *
 * The QP, in HPIPM's stage-wise form with absolute variables:
 *   min  sum_k 0.5 e_k'Q e_k + 0.5 t_k'R t_k + r't_k + c + E(t_k)  +  0.5 e_N'Q_N e_N,  e_k = x_k - x_ref,k
 *   s.t. x_{k+1} = A_k x_k + B_k t_k + b_k      (the step F linearised at the previous solution)
 *        x_0 = x_hat;  t_min <= t_k <= t_max;  path_min <= x_k[path_idx] <= path_max for k >= 1
 * with the path boxes soft (a violation s >= 0 costs 0.5 Z s^2 + z s: HPIPM's slacks) and E the energy
 * term, replaced in the QP by its second-order model (qp_energy). Every number of it (Q, Q_N, R, r, c, the energy coefficient, bounds, boxed state indices) comes from ocp.py through
 * rti_create, and the dimensions through the -D flags of codegen.py, which rti_dims reports back; this
 * file holds only the algorithm. Built with the generated C into one shared library, called by
 * solver.py through ctypes; each rti_create makes an independent solver.
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "hpipm_d_ocp_qp.h"
#include "hpipm_d_ocp_qp_dim.h"
#include "hpipm_d_ocp_qp_ipm.h"
#include "hpipm_d_ocp_qp_sol.h"

#if !defined(QP_NX) || !defined(QP_NU) || !defined(QP_N) || !defined(QP_NBX_PATH) || !defined(QP_QUAT)
#error "QP_NX, QP_NU, QP_N, QP_NBX_PATH and QP_QUAT are defined by codegen.py"
#endif

typedef long long casadi_int;
int qp_stage(const double **arg, double **res, casadi_int *iw, double *w, int mem); /* (x, t, d) */
int qp_stage_work(casadi_int *sz_arg, casadi_int *sz_res, casadi_int *sz_iw, casadi_int *sz_w);
/* (t, a) -> energy per rotor and its QP model (ocp.energy_function) */
int qp_energy(const double **arg, double **res, casadi_int *iw, double *w, int mem);
int qp_energy_work(casadi_int *sz_arg, casadi_int *sz_res, casadi_int *sz_iw, casadi_int *sz_w);

/* A path box held at its bound enters the sweep as the stiff penalty 0.5 BOX_RHO (x - bound)^2: the
 * state sits at most z / BOX_RHO past the bound, its multiplier is BOX_RHO times that. By measurement
 * against HPIPM on the constrained start's QPs (median state difference: 1e9 5e-5, 1e10 2e-5, 1e11
 * 1e-5, 1e12 2e-5 as rounding sets in). */
#define BOX_RHO 1e11
/* HPIPM's settings, by measurement on bench solver's constrained start (mean interior-point
 * iterations per QP: SPEED 27, BALANCE 39, ROBUST 26, SPEED_ABS 17; SPEED_ABS with mu0 1e3: 14; a
 * warm start from the previous tick's solution made it fail on min_step). mu0: this QP's cost is in
 * the thousands (position weights 300-400, terminal x5), HPIPM's default start is far below. */
#define HPIPM_MODE SPEED_ABS
#define HPIPM_MU0 1e3

/* rti_create's error codes */
#define RTI_ENOMEM 1
#define RTI_EINVAL 2

typedef struct {
    struct d_ocp_qp_dim dim;
    struct d_ocp_qp qp;
    struct d_ocp_qp_sol sol;
    struct d_ocp_qp_ipm_arg arg;
    struct d_ocp_qp_ipm_ws ws;
    void *mem, *dim_mem, *ws_mem;
    int idx_x0[QP_NX], idx_u[QP_NU], idx_path[QP_NBX_PATH];
    double Q[QP_NX * QP_NX], QN[QP_NX * QP_NX], R[QP_NU * QP_NU], r_u[QP_NU], c_u, energy_a;
    double S[QP_NU * QP_NX]; /* HPIPM's cross term t'S x: zero in this OCP */
    /* Per-stage input Hessian and gradient: R, r plus the energy term's model at this tick's
     * linearisation point. */
    double Rk[QP_N][QP_NU * QP_NU], rk[QP_N][QP_NU];
    double lbu[QP_NU], ubu[QP_NU], lbx_path[QP_NBX_PATH], ubx_path[QP_NBX_PATH];
    double Z_path[QP_NBX_PATH], z_path[QP_NBX_PATH]; /* the path boxes' slack penalty */
    int idxs_path[QP_NBX_PATH], idxs_term[QP_NBX_PATH]; /* their places among stage k's boxes [u, x] */
    double A[QP_N][QP_NX * QP_NX], B[QP_N][QP_NX * QP_NU], b[QP_N][QP_NX], q[QP_N + 1][QP_NX];
    /* Riccati: cost-to-go V_k(x) = 0.5 x'P_k x + p_k'x, policy t_k = K_k x_k + k_k */
    double P[QP_N + 1][QP_NX * QP_NX], p[QP_N + 1][QP_NX], K[QP_N][QP_NU * QP_NX], kff[QP_N][QP_NU];
    signed char active[QP_N][QP_NU]; /* 0 free, -1 at lower bound, +1 at upper bound */
    /* the path boxes of stages 1..N: 0 inside, -1/+1 held at the lower/upper bound, -2/+2 past it */
    signed char sbox[QP_N + 1][QP_NBX_PATH];
    int sweeps_max; /* Riccati sweeps before a QP goes to HPIPM */
    casadi_int *iw;
    double *w;
} rti_t;

/* The dimensions this library was built for (solver.py checks them against the OcpConfig). */
int rti_dims(int *nx, int *nu, int *n, int *nbx_path) {
    *nx = QP_NX;
    *nu = QP_NU;
    *n = QP_N;
    *nbx_path = QP_NBX_PATH;
    return 0;
}

void rti_free(void *handle) {
    rti_t *s = handle;
    if (!s) return;
    free(s->mem);
    free(s->dim_mem);
    free(s->ws_mem);
    free(s->iw);
    free(s->w);
    free(s);
}

static void *fail(rti_t *s, int code, const char *what, int *err, char *msg, int msg_size) {
    *err = code;
    snprintf(msg, msg_size, "%s", what);
    rti_free(s);
    return NULL;
}

/* A new solver for the QP described in the header (ocp.qp_description), matrices column-major:
 * Q, QN: QP_NX x QP_NX; R: QP_NU x QP_NU; r, lbu, ubu: QP_NU; idx_path, lbx_path, ubx_path, Z_path,
 * z_path: QP_NBX_PATH; sweeps_max: the active-set loop's limit; iter_max, tol: HPIPM's. The arrays
 * are copied. NULL on failure, with *err an RTI_E* code and msg (msg_size bytes) the reason; free a
 * solver with rti_free. */
void *rti_create(const double *Q, const double *QN, const double *R, const double *r, double c,
                 double energy_a, const double *lbu, const double *ubu, const int *idx_path,
                 const double *lbx_path, const double *ubx_path, const double *Z_path, const double *z_path,
                 int sweeps_max, int iter_max, double tol,
                 int *err, char *msg, int msg_size) {
    *err = 0;
    for (int i = 0; i < QP_NBX_PATH; i++)
        if (idx_path[i] < 0 || idx_path[i] >= QP_NX)
            return fail(NULL, RTI_EINVAL, "path box index outside the state", err, msg, msg_size);
    if (sweeps_max < 0) return fail(NULL, RTI_EINVAL, "sweeps_max below 0", err, msg, msg_size);
    casadi_int sz_arg, sz_res, sz_iw, sz_w;
    qp_energy_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
    if (sz_iw > 0 || sz_w > 0) /* energy() calls it without work arrays */
        return fail(NULL, RTI_EINVAL, "qp_energy needs work arrays", err, msg, msg_size);
    /* calloc: every pointer NULL (so rti_free can undo a partial create) and no thrust box active */
    rti_t *s = calloc(1, sizeof *s);
    if (!s) return fail(NULL, RTI_ENOMEM, "out of memory for the solver state", err, msg, msg_size);

    int nx[QP_N + 1], nu[QP_N + 1], nbx[QP_N + 1], nbu[QP_N + 1], ng[QP_N + 1], ns[QP_N + 1];
    for (int k = 0; k <= QP_N; k++) {
        nx[k] = QP_NX;
        nu[k] = k < QP_N ? QP_NU : 0;
        nbx[k] = k == 0 ? QP_NX : QP_NBX_PATH;
        nbu[k] = k < QP_N ? QP_NU : 0;
        ng[k] = 0;
        ns[k] = k == 0 ? 0 : QP_NBX_PATH;
    }
    s->dim_mem = malloc(d_ocp_qp_dim_memsize(QP_N));
    if (!s->dim_mem) return fail(s, RTI_ENOMEM, "out of memory for HPIPM's dimensions", err, msg, msg_size);
    d_ocp_qp_dim_create(QP_N, &s->dim, s->dim_mem);
    d_ocp_qp_dim_set_all(nx, nu, nbx, nbu, ng, ns, &s->dim);

    hpipm_size_t qp_size = d_ocp_qp_memsize(&s->dim), sol_size = d_ocp_qp_sol_memsize(&s->dim);
    hpipm_size_t arg_size = d_ocp_qp_ipm_arg_memsize(&s->dim);
    char *mem = malloc(qp_size + sol_size + arg_size);
    if (!mem) return fail(s, RTI_ENOMEM, "out of memory for HPIPM's QP", err, msg, msg_size);
    s->mem = mem;
    d_ocp_qp_create(&s->dim, &s->qp, mem);
    d_ocp_qp_sol_create(&s->dim, &s->sol, mem + qp_size);
    d_ocp_qp_ipm_arg_create(&s->dim, &s->arg, mem + qp_size + sol_size);
    d_ocp_qp_ipm_arg_set_default(HPIPM_MODE, &s->arg);
    double mu0 = HPIPM_MU0;
    d_ocp_qp_ipm_arg_set_mu0(&mu0, &s->arg);
    d_ocp_qp_ipm_arg_set_iter_max(&iter_max, &s->arg);
    d_ocp_qp_ipm_arg_set_tol_stat(&tol, &s->arg);
    d_ocp_qp_ipm_arg_set_tol_eq(&tol, &s->arg);
    d_ocp_qp_ipm_arg_set_tol_ineq(&tol, &s->arg);
    d_ocp_qp_ipm_arg_set_tol_comp(&tol, &s->arg);
    s->ws_mem = malloc(d_ocp_qp_ipm_ws_memsize(&s->dim, &s->arg));
    if (!s->ws_mem) return fail(s, RTI_ENOMEM, "out of memory for HPIPM's workspace", err, msg, msg_size);
    d_ocp_qp_ipm_ws_create(&s->dim, &s->arg, &s->ws, s->ws_mem);
    /* everything lives until rti_free: no per-call malloc */

    qp_stage_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
    s->iw = malloc(sizeof(casadi_int) * (sz_iw > 0 ? sz_iw : 1));
    s->w = malloc(sizeof(double) * (sz_w > 0 ? sz_w : 1));
    if (!s->iw || !s->w) return fail(s, RTI_ENOMEM, "out of memory for qp_stage's work arrays", err, msg, msg_size);

    for (int i = 0; i < QP_NX; i++) s->idx_x0[i] = i;
    for (int i = 0; i < QP_NU; i++) s->idx_u[i] = i;
    memcpy(s->idx_path, idx_path, sizeof s->idx_path);
    memcpy(s->Q, Q, sizeof s->Q);
    memcpy(s->QN, QN, sizeof s->QN);
    memcpy(s->R, R, sizeof s->R);
    memcpy(s->r_u, r, sizeof s->r_u);
    s->c_u = c;
    s->sweeps_max = sweeps_max;
    s->energy_a = energy_a;
    memcpy(s->lbu, lbu, sizeof s->lbu);
    memcpy(s->ubu, ubu, sizeof s->ubu);
    memcpy(s->lbx_path, lbx_path, sizeof s->lbx_path);
    memcpy(s->ubx_path, ubx_path, sizeof s->ubx_path);
    memcpy(s->Z_path, Z_path, sizeof s->Z_path);
    memcpy(s->z_path, z_path, sizeof s->z_path);
    for (int i = 0; i < QP_NBX_PATH; i++) {
        s->idxs_path[i] = QP_NU + i; /* HPIPM orders a stage's boxes inputs first */
        s->idxs_term[i] = i;         /* the last stage has no inputs */
    }
    return s;
}

/* Solve H_FF y = rhs on the free index set (H symmetric positive definite, at most QP_NU). */
static void solve_free(const double *H, const signed char *act, double *rhs_cols, int ncols) {
    int free_idx[QP_NU], nf = 0;
    for (int i = 0; i < QP_NU; i++)
        if (!act[i]) free_idx[nf++] = i;
    double L[QP_NU * QP_NU];
    for (int a = 0; a < nf; a++)
        for (int c = 0; c <= a; c++) {
            double v = H[free_idx[c] * QP_NU + free_idx[a]];
            for (int l = 0; l < c; l++) v -= L[a * QP_NU + l] * L[c * QP_NU + l];
            L[a * QP_NU + c] = a == c ? sqrt(v) : v / L[c * QP_NU + c];
        }
    for (int col = 0; col < ncols; col++) {
        double *y = rhs_cols + col * QP_NU, z[QP_NU];
        for (int a = 0; a < nf; a++) {
            double v = y[free_idx[a]];
            for (int l = 0; l < a; l++) v -= L[a * QP_NU + l] * z[l];
            z[a] = v / L[a * QP_NU + a];
        }
        for (int a = nf - 1; a >= 0; a--) {
            double v = z[a];
            for (int l = a + 1; l < nf; l++) v -= L[l * QP_NU + a] * z[l];
            z[a] = v / L[a * QP_NU + a];
        }
        for (int i = 0; i < QP_NU; i++) y[i] = 0.0;
        for (int a = 0; a < nf; a++) y[free_idx[a]] = z[a];
    }
}

/* Path box i's term in stage k's cost for the current active set, as the diagonal Hessian entry h and
 * the gradient g at x = 0: nothing inside the box, the stiff penalty at the bound, and past it the
 * slack's own penalty 0.5 Z s^2 + z s (s = x - ub or lb - x). */
static void box_term(const rti_t *s, int k, int i, double *h, double *g) {
    const int m = s->sbox[k][i];
    const double bound = m > 0 ? s->ubx_path[i] : s->lbx_path[i];
    if (m == 0) {
        *h = *g = 0.0;
    } else if (m == 1 || m == -1) {
        *h = BOX_RHO;
        *g = -BOX_RHO * bound;
    } else {
        *h = s->Z_path[i];
        *g = (m > 0 ? s->z_path[i] : -s->z_path[i]) - s->Z_path[i] * bound;
    }
}

/* Add the path boxes' terms of stage k to its cost-to-go (P, p) in place. */
static void add_box_terms(const rti_t *s, int k, double *P, double *p) {
    for (int i = 0; i < QP_NBX_PATH; i++) {
        double h, g;
        box_term(s, k, i, &h, &g);
        const int j = s->idx_path[i];
        P[j * QP_NX + j] += h;
        p[j] += g;
    }
}

/* One backward and forward sweep for the current active set; fills xs, ts. The policy of stage k
 * minimises over the free thrusts with the active ones held at their bounds; the cost-to-go then
 * simplifies to P = Q + A'PA + G'K and p = q + A'(P b + p) + G'k (the optimality of the free part
 * cancels the other terms). */
static void riccati_sweep(rti_t *s, const double *x_hat, double *xs, double *ts) {
    const int nx = QP_NX, nu = QP_NU;
    memcpy(s->P[QP_N], s->QN, sizeof s->QN);
    memcpy(s->p[QP_N], s->q[QP_N], sizeof s->q[QP_N]);
    add_box_terms(s, QP_N, s->P[QP_N], s->p[QP_N]);
    for (int k = QP_N - 1; k >= 0; k--) {
        const double *A = s->A[k], *B = s->B[k], *P1 = s->P[k + 1], *p1 = s->p[k + 1];
        double PA[QP_NX * QP_NX], PB[QP_NX * QP_NU], H[QP_NU * QP_NU], G[QP_NU * QP_NX], g[QP_NU], Pbp[QP_NX];
        for (int j = 0; j < nx; j++)
            for (int i = 0; i < nx; i++) {
                double v = 0.0;
                for (int l = 0; l < nx; l++) v += P1[l * nx + i] * A[j * nx + l];
                PA[j * nx + i] = v;
            }
        for (int j = 0; j < nu; j++)
            for (int i = 0; i < nx; i++) {
                double v = 0.0;
                for (int l = 0; l < nx; l++) v += P1[l * nx + i] * B[j * nx + l];
                PB[j * nx + i] = v;
            }
        for (int i = 0; i < nx; i++) {
            double v = p1[i];
            for (int l = 0; l < nx; l++) v += P1[l * nx + i] * s->b[k][l];
            Pbp[i] = v;
        }
        for (int j = 0; j < nu; j++) {
            for (int i = 0; i < nu; i++) {
                double v = s->Rk[k][j * nu + i];
                for (int l = 0; l < nx; l++) v += B[i * nx + l] * PB[j * nx + l];
                H[j * nu + i] = v;
            }
            double v = s->rk[k][j];
            for (int l = 0; l < nx; l++) v += B[j * nx + l] * Pbp[l];
            g[j] = v;
        }
        for (int j = 0; j < nx; j++)
            for (int i = 0; i < nu; i++) {
                double v = 0.0;
                for (int l = 0; l < nx; l++) v += B[i * nx + l] * PA[j * nx + l];
                G[j * nu + i] = v;
            }
        /* Policy: K_F = -H_FF^-1 G_F, k_F = -H_FF^-1 (g_F + H_FC c_C); K_C = 0, k_C = c_C. */
        const signed char *act = s->active[k];
        double *K = s->K[k], *kk = s->kff[k], c[QP_NU];
        for (int i = 0; i < nu; i++) c[i] = act[i] < 0 ? s->lbu[i] : act[i] > 0 ? s->ubu[i] : 0.0;
        for (int j = 0; j < nx; j++)
            for (int i = 0; i < nu; i++) K[j * nu + i] = -G[j * nu + i];
        for (int i = 0; i < nu; i++) {
            double v = -g[i];
            for (int l = 0; l < nu; l++)
                if (act[l]) v -= H[l * nu + i] * c[l];
            kk[i] = v;
        }
        solve_free(H, act, K, nx);
        solve_free(H, act, kk, 1);
        for (int i = 0; i < nu; i++)
            if (act[i]) kk[i] = c[i];
        /* P = Q + A'PA + G'K (symmetric: fill the upper triangle and mirror) */
        double *P = s->P[k], *p = s->p[k];
        for (int j = 0; j < nx; j++)
            for (int i = 0; i <= j; i++) {
                double v = s->Q[j * nx + i];
                for (int l = 0; l < nx; l++) v += A[i * nx + l] * PA[j * nx + l];
                for (int l = 0; l < nu; l++) v += G[i * nu + l] * K[j * nu + l];
                P[j * nx + i] = P[i * nx + j] = v;
            }
        for (int i = 0; i < nx; i++) {
            double v = s->q[k][i];
            for (int l = 0; l < nx; l++) v += A[i * nx + l] * Pbp[l];
            for (int l = 0; l < nu; l++) v += G[i * nu + l] * kk[l];
            p[i] = v;
        }
        if (k > 0) add_box_terms(s, k, P, p);
    }
    memcpy(xs, x_hat, sizeof(double) * nx);
    for (int k = 0; k < QP_N; k++) {
        const double *x = xs + k * nx;
        double *t = ts + k * nu, *xn = xs + (k + 1) * nx;
        for (int i = 0; i < nu; i++) {
            double v = s->kff[k][i];
            for (int l = 0; l < nx; l++) v += s->K[k][l * nu + i] * x[l];
            t[i] = v;
        }
        for (int i = 0; i < nx; i++) {
            double v = s->b[k][i];
            for (int l = 0; l < nx; l++) v += s->A[k][l * nx + i] * x[l];
            for (int l = 0; l < nu; l++) v += s->B[k][l * nx + i] * t[l];
            xn[i] = v;
        }
    }
}

/* Update the active set from a sweep's solution: free thrusts past a bound join it, held ones whose
 * multiplier has the wrong sign leave. Returns the number of changes (0: KKT point of the QP). */
static int update_active_set(rti_t *s, const double *xs, const double *ts) {
    const int nx = QP_NX, nu = QP_NU;
    int changes = 0;
    const double eps = 1e-9;
    for (int k = 0; k < QP_N; k++) {
        const double *t = ts + k * nu, *xn = xs + (k + 1) * nx;
        signed char *act = s->active[k];
        int any_active = 0;
        for (int i = 0; i < nu; i++) any_active |= act[i];
        double grad[QP_NU] = {0};
        if (any_active) {
            /* dL/dt = R t + r + B' lambda_{k+1}, lambda = P x + p (the cost-to-go gradient) */
            double lam[QP_NX];
            for (int i = 0; i < nx; i++) {
                double v = s->p[k + 1][i];
                for (int l = 0; l < nx; l++) v += s->P[k + 1][l * nx + i] * xn[l];
                lam[i] = v;
            }
            for (int i = 0; i < nu; i++) {
                double v = s->rk[k][i];
                for (int l = 0; l < nu; l++) v += s->Rk[k][l * nu + i] * t[l];
                for (int l = 0; l < nx; l++) v += s->B[k][i * nx + l] * lam[l];
                grad[i] = v;
            }
        }
        for (int i = 0; i < nu; i++) {
            if (!act[i] && t[i] < s->lbu[i] - eps) { act[i] = -1; changes++; }
            else if (!act[i] && t[i] > s->ubu[i] + eps) { act[i] = 1; changes++; }
            else if (act[i] < 0 && grad[i] < -eps) { act[i] = 0; changes++; }
            else if (act[i] > 0 && grad[i] > eps) { act[i] = 0; changes++; }
        }
    }
    return changes;
}

/* The same for the path boxes, a semismooth Newton step on their exact penalty: a state past a box
 * it was inside is held at the bound; a held one leaves when its multiplier turns negative (the
 * state came back inside) or grows past the L1 weight z (the slack opens); an open slack closes
 * when the state comes back inside. Returns the number of changes. */
static int update_state_boxes(rti_t *s, const double *xs) {
    int changes = 0;
    const double eps = 1e-9, release = 1e-12;
    for (int k = 1; k <= QP_N; k++)
        for (int i = 0; i < QP_NBX_PATH; i++) {
            const double v = xs[k * QP_NX + s->idx_path[i]], lb = s->lbx_path[i], ub = s->ubx_path[i];
            const double z = s->z_path[i];
            signed char *m = &s->sbox[k][i], was = *m;
            switch (was) {
            case 0: *m = v > ub + eps ? 1 : v < lb - eps ? -1 : 0; break;
            case 1: *m = v < ub - release ? 0 : BOX_RHO * (v - ub) > z ? 2 : 1; break;
            case -1: *m = v > lb + release ? 0 : BOX_RHO * (lb - v) > z ? -2 : -1; break;
            case 2: *m = v < ub ? 1 : 2; break;
            default: *m = v > lb ? -1 : -2; break;
            }
            changes += *m != was;
        }
    return changes;
}

static int hpipm_solve(rti_t *s, const double *x_hat, double *xs, double *ts, int *iter);

/* The energy term at rotor thrusts t (QP_NU) per rotor, and its QP model 0.5 h t^2 + l t. */
static void energy(const rti_t *s, const double *t, double *value, double *h, double *l) {
    const double *arg[2] = {t, &s->energy_a};
    double *res[3] = {value, h, l};
    qp_energy(arg, res, NULL, NULL, 0);
}

/* traj: in/out, [x_0..x_N (QP_NX each), t_0..t_{N-1} (QP_NU each)]: the linearisation point in, the
 * new solution out. x_ref: (N+1) x QP_NX. force: the external world force (3) the model predicts
 * with. info out: [status, iterations, cost, 1 if HPIPM solved the QP, the new iterate's nonlinear
 * defect max |F(x_k, t_k) - x_{k+1}|: the QP step is only as good as the linearisation it was taken on,
 * and a large defect says the step left it (the caller's divergence guard)]. */
int rti_solve(void *handle, const double *x_hat, const double *x_ref, const double *force, double *traj,
              double *info) {
    rti_t *s = handle;
    double *xs = traj, *ts = traj + (QP_N + 1) * QP_NX;
    double xnext[QP_NX];
    for (int k = 0; k < QP_N; k++) {
        const double *arg[3] = {xs + k * QP_NX, ts + k * QP_NU, force};
        double *res[3] = {xnext, s->A[k], s->B[k]};
        qp_stage(arg, res, s->iw, s->w, 0);
        /* b = F(xbar, tbar) - A xbar - B tbar: the affine part of the linearised step */
        for (int i = 0; i < QP_NX; i++) {
            double acc = xnext[i];
            for (int j = 0; j < QP_NX; j++) acc -= s->A[k][j * QP_NX + i] * xs[k * QP_NX + j];
            for (int j = 0; j < QP_NU; j++) acc -= s->B[k][j * QP_NX + i] * ts[k * QP_NU + j];
            s->b[k][i] = acc;
        }
    }
    for (int k = 0; k <= QP_N; k++) { /* the tracking cost's gradient at x = 0: q = -Q x_ref */
        const double *Qk = k < QP_N ? s->Q : s->QN, *xr = x_ref + k * QP_NX;
        for (int i = 0; i < QP_NX; i++) {
            double v = 0.0;
            for (int j = 0; j < QP_NX; j++) v += Qk[j * QP_NX + i] * xr[j];
            s->q[k][i] = -v;
        }
    }
    for (int k = 0; k < QP_N; k++) {
        memcpy(s->Rk[k], s->R, sizeof s->R);
        memcpy(s->rk[k], s->r_u, sizeof s->r_u);
        if (s->energy_a > 0.0) { /* E's second-order model about the linearisation point */
            double value[QP_NU], h[QP_NU], l[QP_NU];
            energy(s, ts + k * QP_NU, value, h, l);
            for (int i = 0; i < QP_NU; i++) {
                s->Rk[k][i * QP_NU + i] += h[i];
                s->rk[k][i] += l[i];
            }
        }
    }
    int status = 0, iter = 0, settled = 0;
    for (iter = 1; iter <= s->sweeps_max; iter++) {
        riccati_sweep(s, x_hat, xs, ts);
        const int changes = update_active_set(s, xs, ts) + update_state_boxes(s, xs);
        if (changes == 0) {
            settled = 1;
            break;
        }
    }
    int used_hpipm = !settled;
    if (used_hpipm) {
        status = hpipm_solve(s, x_hat, xs, ts, &iter);
        for (int k = 0; k < QP_N; k++) /* the next tick's active set, from this solution */
            for (int i = 0; i < QP_NU; i++) {
                double t = ts[k * QP_NU + i];
                s->active[k][i] = status != 0 ? 0 : t <= s->lbu[i] + 1e-6 ? -1 : t >= s->ubu[i] - 1e-6 ? 1 : 0;
            }
        for (int k = 1; k <= QP_N; k++) /* and its path boxes at or past their bounds */
            for (int i = 0; i < QP_NBX_PATH; i++) {
                const double v = xs[k * QP_NX + s->idx_path[i]], lb = s->lbx_path[i], ub = s->ubx_path[i];
                s->sbox[k][i] = status != 0 ? 0 : v > ub + 1e-6 ? 2 : v >= ub - 1e-6 ? 1
                              : v < lb - 1e-6 ? -2 : v <= lb + 1e-6 ? -1 : 0;
            }
    }
    /* Keep unit quaternions in the new linearisation point (the model preserves the norm only
     * to first order, and the QP step is linear). */
    for (int k = 0; k <= QP_N; k++) {
        double *qk = xs + k * QP_NX + QP_QUAT;
        double n = sqrt(qk[0] * qk[0] + qk[1] * qk[1] + qk[2] * qk[2] + qk[3] * qk[3]);
        if (n > 1e-9)
            for (int i = 0; i < 4; i++) qk[i] /= n;
    }
    /* The nonlinear defect of the new iterate (F only: its Jacobian outputs are not asked for). */
    double defect = 0.0;
    for (int k = 0; k < QP_N; k++) {
        const double *arg[3] = {xs + k * QP_NX, ts + k * QP_NU, force};
        double *res[3] = {xnext, NULL, NULL};
        qp_stage(arg, res, s->iw, s->w, 0);
        for (int i = 0; i < QP_NX; i++) {
            double d = fabs(xnext[i] - xs[(k + 1) * QP_NX + i]);
            defect = d > defect || d != d ? d : defect; /* a NaN is kept: it is a defect too */
        }
    }
    /* The OCP's cost of the new iterate (the QP's objective at its solution). */
    double cost = 0.0;
    for (int k = 0; k <= QP_N; k++) {
        const double *Qk = k < QP_N ? s->Q : s->QN;
        double e[QP_NX];
        for (int i = 0; i < QP_NX; i++) e[i] = xs[k * QP_NX + i] - x_ref[k * QP_NX + i];
        for (int i = 0; i < QP_NX; i++)
            for (int j = 0; j < QP_NX; j++) cost += 0.5 * Qk[j * QP_NX + i] * e[i] * e[j];
        for (int i = 0; k > 0 && i < QP_NBX_PATH; i++) { /* the soft path boxes' penalty */
            double v = xs[k * QP_NX + s->idx_path[i]];
            double over = v < s->lbx_path[i] ? s->lbx_path[i] - v : v > s->ubx_path[i] ? v - s->ubx_path[i] : 0.0;
            cost += (0.5 * s->Z_path[i] * over + s->z_path[i]) * over;
        }
        if (k < QP_N) { /* 0.5 t'R t + r't + c + E(t) */
            const double *t = ts + k * QP_NU;
            double value[QP_NU], h[QP_NU], l[QP_NU];
            cost += s->c_u;
            energy(s, t, value, h, l);
            for (int i = 0; i < QP_NU; i++) cost += value[i];
            for (int i = 0; i < QP_NU; i++) {
                double v = s->r_u[i];
                for (int l = 0; l < QP_NU; l++) v += 0.5 * s->R[l * QP_NU + i] * t[l];
                cost += v * t[i];
            }
        }
    }
    info[0] = status;
    info[1] = iter;
    info[2] = cost;
    info[3] = used_hpipm;
    info[4] = defect;
    return status;
}

static int hpipm_solve(rti_t *s, const double *x_hat, double *xs, double *ts, int *iter) {
    for (int k = 0; k < QP_N; k++) {
        d_ocp_qp_set("A", k, s->A[k], &s->qp);
        d_ocp_qp_set("B", k, s->B[k], &s->qp);
        d_ocp_qp_set("b", k, s->b[k], &s->qp);
    }
    for (int k = 0; k <= QP_N; k++) {
        d_ocp_qp_set("Q", k, k < QP_N ? s->Q : s->QN, &s->qp);
        d_ocp_qp_set("q", k, s->q[k], &s->qp);
        if (k < QP_N) {
            d_ocp_qp_set("R", k, s->Rk[k], &s->qp);
            d_ocp_qp_set("S", k, s->S, &s->qp);
            d_ocp_qp_set("r", k, s->rk[k], &s->qp);
            d_ocp_qp_set("idxbu", k, s->idx_u, &s->qp);
            d_ocp_qp_set("lbu", k, s->lbu, &s->qp);
            d_ocp_qp_set("ubu", k, s->ubu, &s->qp);
        }
        if (k == 0) {
            d_ocp_qp_set("idxbx", 0, s->idx_x0, &s->qp);
            d_ocp_qp_set("lbx", 0, (void *)x_hat, &s->qp);
            d_ocp_qp_set("ubx", 0, (void *)x_hat, &s->qp);
        } else {
            d_ocp_qp_set("idxbx", k, s->idx_path, &s->qp);
            d_ocp_qp_set("lbx", k, s->lbx_path, &s->qp);
            d_ocp_qp_set("ubx", k, s->ubx_path, &s->qp);
            d_ocp_qp_set("idxs", k, k < QP_N ? s->idxs_path : s->idxs_term, &s->qp);
            d_ocp_qp_set("Zl", k, s->Z_path, &s->qp);
            d_ocp_qp_set("Zu", k, s->Z_path, &s->qp);
            d_ocp_qp_set("zl", k, s->z_path, &s->qp);
            d_ocp_qp_set("zu", k, s->z_path, &s->qp);
        }
    }
    d_ocp_qp_ipm_solve(&s->qp, &s->sol, &s->arg, &s->ws);
    int status;
    d_ocp_qp_ipm_get_status(&s->ws, &status);
    d_ocp_qp_ipm_get_iter(&s->ws, iter);
    for (int k = 0; k <= QP_N; k++) d_ocp_qp_sol_get_x(k, &s->sol, xs + k * QP_NX);
    for (int k = 0; k < QP_N; k++) d_ocp_qp_sol_get_u(k, &s->sol, ts + k * QP_NU);
    return status;
}
