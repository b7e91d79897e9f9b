/* One real-time iteration of the NMPC: linearise every shooting interval with the CasADi-generated
 * function qp_stage, then solve the structured QP.
 *
 * The QP solver is a Riccati recursion inside a primal active-set loop over the rotor-thrust boxes,
 * warm-started with the previous tick's active set: in flight the boxes are rarely active, so most
 * ticks cost one linearisation and one or two Riccati sweeps (O(N nx^3), no iterations of an
 * interior point method). When the active set does not settle within AS_ITER_MAX sweeps, or the
 * solution leaves a state box (velocity, tilt), the same QP goes to HPIPM's interior point method,
 * which handles every constraint exactly; HPIPM ships with CasADi.
 *
 * The OCP (autopilot/control/ocp.py) in HPIPM's stage-wise form, absolute variables:
 *   min  sum_k 0.5 x_k'Q x_k + q_k'x_k + 0.5 t_k'R t_k + r't_k  (+ terminal 0.5 x_N'Q_N x_N + q_N'x_N)
 *   s.t. x_{k+1} = A_k x_k + B_k t_k + b_k      (RK4 step linearised at the previous solution)
 *        x_0 = x_hat;  t_min <= t_k <= t_max    (per-rotor thrusts: the inputs are the rotor thrusts,
 *                                                so the paper's U = M t and its limits are boxes)
 *        state boxes on velocity and on the tilt (q_x, q_y) from stage 1 on
 * Built once per OCP description together with the generated C (codegen.py) into one shared library;
 * the Python wrapper (solver.py) calls it through ctypes. One solver per loaded library.
 */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "hpipm_d_ocp_qp.h"
#include "hpipm_d_ocp_qp_dim.h"
#include "hpipm_d_ocp_qp_ipm.h"
#include "hpipm_d_ocp_qp_sol.h"

#ifndef QP_NX
#error "QP_NX, QP_NU, QP_N are defined by codegen.py"
#endif

typedef long long casadi_int;
int qp_stage(const double **arg, double **res, casadi_int *iw, double *w, int mem); /* (x, t, d) */
int qp_stage_work(casadi_int *sz_arg, casadi_int *sz_res, casadi_int *sz_iw, casadi_int *sz_w);

#define AS_ITER_MAX 6
#define ENERGY_T_FLOOR 0.05 /* N: below this the t^1.5 curvature is capped (it is infinite at 0) */

/* Boxes on states from stage 1: velocity (3) and tilt through q_x, q_y (2). */
#define NBX_PATH 5
static int idx_path[NBX_PATH] = {3, 4, 5, 7, 8};
static int idx_x0[QP_NX];
static int idx_u[QP_NU];

static struct {
    int ready;
    struct d_ocp_qp_dim dim;
    struct d_ocp_qp qp;
    struct d_ocp_qp_sol sol;
    struct d_ocp_qp_ipm_arg arg;
    struct d_ocp_qp_ipm_ws ws;
    void *mem, *dim_mem, *ws_mem;
    double Q[QP_NX * QP_NX], QN[QP_NX * QP_NX], R[QP_NU * QP_NU], S[QP_NU * QP_NX];
    double q_diag[QP_NX], r_u[QP_NU], u_ref_cost;
    /* Energy term a * sum t^1.5 (paper eq. 8 integrated over a shooting interval), expanded to
     * second order at each tick's linearisation point: per-stage input Hessian and gradient. */
    double energy_a, Rk[QP_N][QP_NU * QP_NU], rk[QP_N][QP_NU];  /* r_u = -2 M' diag(r) u_ref: the linear input cost */
    double terminal_scale;
    double lbu[QP_NU], ubu[QP_NU], lbx_path[NBX_PATH], ubx_path[NBX_PATH];
    double A[QP_N][QP_NX * QP_NX], B[QP_N][QP_NX * QP_NU], b[QP_N][QP_NX], q[QP_N + 1][QP_NX];
    /* Riccati: cost-to-go V_k(x) = 0.5 x'P_k x + p_k'x, policy t_k = K_k x_k + k_k */
    double P[QP_N + 1][QP_NX * QP_NX], p[QP_N + 1][QP_NX], K[QP_N][QP_NU * QP_NX], kff[QP_N][QP_NU];
    signed char active[QP_N][QP_NU]; /* 0 free, -1 at lower bound, +1 at upper bound */
    casadi_int sz_iw, sz_w;
    casadi_int *iw;
    double *w;
} S_;

/* M: 4x4 mixer (U = M t), column-major; weights diag q (QP_NX), diag r (QP_NU) on U - u_ref. */
int rti_init(const double *M, const double *q_diag, const double *r_diag, const double *u_ref,
             double terminal_scale, double t_min, double t_max, double v_max, double tilt_max_rad,
             int iter_max, double tol, double energy_a) {
    int nx[QP_N + 1], nu[QP_N + 1], nbx[QP_N + 1], nbu[QP_N + 1], ng[QP_N + 1], ns[QP_N + 1];
    for (int k = 0; k <= QP_N; k++) {
        nx[k] = QP_NX;
        nu[k] = k < QP_N ? QP_NU : 0;
        nbx[k] = k == 0 ? QP_NX : NBX_PATH;
        nbu[k] = k < QP_N ? QP_NU : 0;
        ng[k] = 0;
        ns[k] = 0;
    }
    for (int i = 0; i < QP_NX; i++) idx_x0[i] = i;
    for (int i = 0; i < QP_NU; i++) idx_u[i] = i;
    if (S_.ready) {
        free(S_.mem);
        free(S_.dim_mem);
        free(S_.ws_mem);
        free(S_.iw);
        free(S_.w);
        S_.ready = 0;
    }
    hpipm_size_t dim_size = d_ocp_qp_dim_memsize(QP_N);
    S_.dim_mem = malloc(dim_size);
    d_ocp_qp_dim_create(QP_N, &S_.dim, S_.dim_mem);
    d_ocp_qp_dim_set_all(nx, nu, nbx, nbu, ng, ns, &S_.dim);

    hpipm_size_t qp_size = d_ocp_qp_memsize(&S_.dim), sol_size = d_ocp_qp_sol_memsize(&S_.dim);
    hpipm_size_t arg_size = d_ocp_qp_ipm_arg_memsize(&S_.dim);
    char *mem = malloc(qp_size + sol_size + arg_size);
    d_ocp_qp_create(&S_.dim, &S_.qp, mem);
    d_ocp_qp_sol_create(&S_.dim, &S_.sol, mem + qp_size);
    d_ocp_qp_ipm_arg_create(&S_.dim, &S_.arg, mem + qp_size + sol_size);
    d_ocp_qp_ipm_arg_set_default(SPEED, &S_.arg);
    d_ocp_qp_ipm_arg_set_iter_max(&iter_max, &S_.arg);
    d_ocp_qp_ipm_arg_set_tol_stat(&tol, &S_.arg);
    d_ocp_qp_ipm_arg_set_tol_eq(&tol, &S_.arg);
    d_ocp_qp_ipm_arg_set_tol_ineq(&tol, &S_.arg);
    d_ocp_qp_ipm_arg_set_tol_comp(&tol, &S_.arg);
    hpipm_size_t ws_size = d_ocp_qp_ipm_ws_memsize(&S_.dim, &S_.arg);
    S_.ws_mem = malloc(ws_size);
    d_ocp_qp_ipm_ws_create(&S_.dim, &S_.arg, &S_.ws, S_.ws_mem);
    /* dim, qp, arg and workspace live until the next rti_init: no per-call malloc */
    S_.mem = mem;

    /* Quadratic costs: HPIPM's 0.5 x'Qx convention, so the weights enter doubled. */
    memset(S_.Q, 0, sizeof S_.Q);
    memset(S_.QN, 0, sizeof S_.QN);
    memset(S_.S, 0, sizeof S_.S);
    for (int i = 0; i < QP_NX; i++) {
        S_.q_diag[i] = q_diag[i];
        S_.Q[i * QP_NX + i] = 2.0 * q_diag[i];
        S_.QN[i * QP_NX + i] = 2.0 * terminal_scale * q_diag[i];
    }
    S_.terminal_scale = terminal_scale;
    /* (M t - u_ref)' diag(r) (M t - u_ref): R = 2 M' diag(r) M, r = -2 M' diag(r) u_ref. */
    for (int i = 0; i < QP_NU; i++) {
        S_.r_u[i] = 0.0;
        for (int j = 0; j < QP_NU; j++) {
            double acc = 0.0;
            for (int l = 0; l < QP_NU; l++) acc += M[i * QP_NU + l] * r_diag[l] * M[j * QP_NU + l];
            S_.R[j * QP_NU + i] = 2.0 * acc;
        }
        for (int l = 0; l < QP_NU; l++) S_.r_u[i] -= 2.0 * M[i * QP_NU + l] * r_diag[l] * u_ref[l];
        S_.lbu[i] = t_min;
        S_.ubu[i] = t_max;
    }
    S_.energy_a = energy_a;
    S_.u_ref_cost = 0.0;
    for (int l = 0; l < QP_NU; l++) S_.u_ref_cost += r_diag[l] * u_ref[l] * u_ref[l];
    double s = sin(0.5 * tilt_max_rad);
    double lb[NBX_PATH] = {-v_max, -v_max, -v_max, -s, -s}, ub[NBX_PATH] = {v_max, v_max, v_max, s, s};
    memcpy(S_.lbx_path, lb, sizeof lb);
    memcpy(S_.ubx_path, ub, sizeof ub);

    casadi_int sz_arg, sz_res;
    qp_stage_work(&sz_arg, &sz_res, &S_.sz_iw, &S_.sz_w);
    S_.iw = malloc(sizeof(casadi_int) * (S_.sz_iw > 0 ? S_.sz_iw : 1));
    S_.w = malloc(sizeof(double) * (S_.sz_w > 0 ? S_.sz_w : 1));
    S_.ready = 1;
    return 0;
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

/* One backward and forward sweep for the current active set; fills xs, ts. The policy of stage k
 * minimises over the free thrusts with the active ones held at their bounds; the cost-to-go then
 * simplifies to P = Q + A'PA + G'K and p = q + A'(P b + p) + G'k (the optimality of the free part
 * cancels the other terms). */
static void riccati_sweep(const double *x_hat, double *xs, double *ts) {
    const int nx = QP_NX, nu = QP_NU;
    memcpy(S_.P[QP_N], S_.QN, sizeof S_.QN);
    memcpy(S_.p[QP_N], S_.q[QP_N], sizeof S_.q[QP_N]);
    for (int k = QP_N - 1; k >= 0; k--) {
        const double *A = S_.A[k], *B = S_.B[k], *P1 = S_.P[k + 1], *p1 = S_.p[k + 1];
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
            for (int l = 0; l < nx; l++) v += P1[l * nx + i] * S_.b[k][l];
            Pbp[i] = v;
        }
        for (int j = 0; j < nu; j++) {
            for (int i = 0; i < nu; i++) {
                double v = S_.Rk[k][j * nu + i];
                for (int l = 0; l < nx; l++) v += B[i * nx + l] * PB[j * nx + l];
                H[j * nu + i] = v;
            }
            double v = S_.rk[k][j];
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
        const signed char *act = S_.active[k];
        double *K = S_.K[k], *kk = S_.kff[k], c[QP_NU];
        for (int i = 0; i < nu; i++) c[i] = act[i] < 0 ? S_.lbu[i] : act[i] > 0 ? S_.ubu[i] : 0.0;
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
        double *P = S_.P[k], *p = S_.p[k];
        for (int j = 0; j < nx; j++)
            for (int i = 0; i <= j; i++) {
                double v = S_.Q[j * nx + i];
                for (int l = 0; l < nx; l++) v += A[i * nx + l] * PA[j * nx + l];
                for (int l = 0; l < nu; l++) v += G[i * nu + l] * K[j * nu + l];
                P[j * nx + i] = P[i * nx + j] = v;
            }
        for (int i = 0; i < nx; i++) {
            double v = S_.q[k][i];
            for (int l = 0; l < nx; l++) v += A[i * nx + l] * Pbp[l];
            for (int l = 0; l < nu; l++) v += G[i * nu + l] * kk[l];
            p[i] = v;
        }
    }
    memcpy(xs, x_hat, sizeof(double) * nx);
    for (int k = 0; k < QP_N; k++) {
        const double *x = xs + k * nx;
        double *t = ts + k * nu, *xn = xs + (k + 1) * nx;
        for (int i = 0; i < nu; i++) {
            double v = S_.kff[k][i];
            for (int l = 0; l < nx; l++) v += S_.K[k][l * nu + i] * x[l];
            t[i] = v;
        }
        for (int i = 0; i < nx; i++) {
            double v = S_.b[k][i];
            for (int l = 0; l < nx; l++) v += S_.A[k][l * nx + i] * x[l];
            for (int l = 0; l < nu; l++) v += S_.B[k][l * nx + i] * t[l];
            xn[i] = v;
        }
    }
}

/* Update the active set from a sweep's solution: free thrusts past a bound join it, held ones whose
 * multiplier has the wrong sign leave. Returns the number of changes (0: KKT point of the QP). */
static int update_active_set(const double *xs, const double *ts) {
    const int nx = QP_NX, nu = QP_NU;
    int changes = 0;
    const double eps = 1e-9;
    for (int k = 0; k < QP_N; k++) {
        const double *t = ts + k * nu, *xn = xs + (k + 1) * nx;
        signed char *act = S_.active[k];
        int any_active = 0;
        for (int i = 0; i < nu; i++) any_active |= act[i];
        double grad[QP_NU] = {0};
        if (any_active) {
            /* dL/dt = R t + r + B' lambda_{k+1}, lambda = P x + p (the cost-to-go gradient) */
            double lam[QP_NX];
            for (int i = 0; i < nx; i++) {
                double v = S_.p[k + 1][i];
                for (int l = 0; l < nx; l++) v += S_.P[k + 1][l * nx + i] * xn[l];
                lam[i] = v;
            }
            for (int i = 0; i < nu; i++) {
                double v = S_.rk[k][i];
                for (int l = 0; l < nu; l++) v += S_.Rk[k][l * nu + i] * t[l];
                for (int l = 0; l < nx; l++) v += S_.B[k][i * nx + l] * lam[l];
                grad[i] = v;
            }
        }
        for (int i = 0; i < nu; i++) {
            if (!act[i] && t[i] < S_.lbu[i] - eps) { act[i] = -1; changes++; }
            else if (!act[i] && t[i] > S_.ubu[i] + eps) { act[i] = 1; changes++; }
            else if (act[i] < 0 && grad[i] < -eps) { act[i] = 0; changes++; }
            else if (act[i] > 0 && grad[i] > eps) { act[i] = 0; changes++; }
        }
    }
    return changes;
}

static int state_boxes_hold(const double *xs) {
    for (int k = 1; k <= QP_N; k++)
        for (int i = 0; i < NBX_PATH; i++) {
            double v = xs[k * QP_NX + idx_path[i]];
            if (v < S_.lbx_path[i] - 1e-9 || v > S_.ubx_path[i] + 1e-9) return 0;
        }
    return 1;
}

static int hpipm_solve(const double *x_hat, double *xs, double *ts, int *iter);

/* traj: in/out, [x_0..x_N (QP_NX each), t_0..t_{N-1} (QP_NU each)]: the linearisation point in, the
 * new solution out. x_ref: (N+1) x QP_NX. force: the external world force (3) the model predicts
 * with. info out: [status, iterations, cost, 1 if HPIPM solved the QP]. */
int rti_solve(const double *x_hat, const double *x_ref, const double *force, double *traj, double *info) {
    if (!S_.ready) return -1;
    double *xs = traj, *ts = traj + (QP_N + 1) * QP_NX;
    double xnext[QP_NX];
    for (int k = 0; k < QP_N; k++) {
        const double *arg[3] = {xs + k * QP_NX, ts + k * QP_NU, force};
        double *res[3] = {xnext, S_.A[k], S_.B[k]};
        qp_stage(arg, res, S_.iw, S_.w, 0);
        /* b = F(xbar, tbar) - A xbar - B tbar: the affine part of the linearised step */
        for (int i = 0; i < QP_NX; i++) {
            double acc = xnext[i];
            for (int j = 0; j < QP_NX; j++) acc -= S_.A[k][j * QP_NX + i] * xs[k * QP_NX + j];
            for (int j = 0; j < QP_NU; j++) acc -= S_.B[k][j * QP_NX + i] * ts[k * QP_NU + j];
            S_.b[k][i] = acc;
        }
    }
    for (int k = 0; k <= QP_N; k++) {
        double scale = k < QP_N ? 1.0 : S_.terminal_scale;
        for (int i = 0; i < QP_NX; i++) S_.q[k][i] = -2.0 * scale * S_.q_diag[i] * x_ref[k * QP_NX + i];
    }
    for (int k = 0; k < QP_N; k++) {
        memcpy(S_.Rk[k], S_.R, sizeof S_.R);
        memcpy(S_.rk[k], S_.r_u, sizeof S_.r_u);
        if (S_.energy_a > 0.0)
            for (int i = 0; i < QP_NU; i++) { /* a t^1.5 ~ value + g (t - tb) + h/2 (t - tb)^2 */
                double tb = fmax(ts[k * QP_NU + i], ENERGY_T_FLOOR);
                double g = 1.5 * S_.energy_a * sqrt(tb), h = 0.75 * S_.energy_a / sqrt(tb);
                S_.Rk[k][i * QP_NU + i] += h;
                S_.rk[k][i] += g - h * tb;
            }
    }
    int status = 0, iter = 0, settled = 0;
    for (iter = 1; iter <= AS_ITER_MAX; iter++) {
        riccati_sweep(x_hat, xs, ts);
        if (update_active_set(xs, ts) == 0) {
            settled = 1;
            break;
        }
    }
    int used_hpipm = !settled || !state_boxes_hold(xs);
    if (used_hpipm) {
        memset(S_.active, 0, sizeof S_.active); /* the next tick starts its active set afresh */
        status = hpipm_solve(x_hat, xs, ts, &iter);
    }
    /* Keep unit quaternions in the new linearisation point (the model preserves the norm only
     * to first order, and the QP step is linear). */
    for (int k = 0; k <= QP_N; k++) {
        double *qk = xs + k * QP_NX + 6;
        double n = sqrt(qk[0] * qk[0] + qk[1] * qk[1] + qk[2] * qk[2] + qk[3] * qk[3]);
        if (n > 1e-9)
            for (int i = 0; i < 4; i++) qk[i] /= n;
    }
    /* The OCP's cost of the new iterate (the QP's objective at its solution). */
    double cost = 0.0;
    for (int k = 0; k <= QP_N; k++) {
        double scale = k < QP_N ? 1.0 : S_.terminal_scale;
        for (int i = 0; i < QP_NX; i++) {
            double e = xs[k * QP_NX + i] - x_ref[k * QP_NX + i];
            cost += scale * S_.q_diag[i] * e * e;
        }
        if (k < QP_N) { /* |M t - u_ref|^2_r = 0.5 t'R t + r_u't + u_ref'diag(r)u_ref */
            const double *t = ts + k * QP_NU;
            cost += S_.u_ref_cost;
            for (int i = 0; i < QP_NU; i++) cost += S_.energy_a * pow(fmax(t[i], 0.0), 1.5);
            for (int i = 0; i < QP_NU; i++) {
                double v = S_.r_u[i];
                for (int l = 0; l < QP_NU; l++) v += 0.5 * S_.R[l * QP_NU + i] * t[l];
                cost += v * t[i];
            }
        }
    }
    info[0] = status;
    info[1] = iter;
    info[2] = cost;
    info[3] = used_hpipm;
    return status;
}

static int hpipm_solve(const double *x_hat, double *xs, double *ts, int *iter) {
    for (int k = 0; k < QP_N; k++) {
        d_ocp_qp_set("A", k, S_.A[k], &S_.qp);
        d_ocp_qp_set("B", k, S_.B[k], &S_.qp);
        d_ocp_qp_set("b", k, S_.b[k], &S_.qp);
    }
    for (int k = 0; k <= QP_N; k++) {
        d_ocp_qp_set("Q", k, k < QP_N ? S_.Q : S_.QN, &S_.qp);
        d_ocp_qp_set("q", k, S_.q[k], &S_.qp);
        if (k < QP_N) {
            d_ocp_qp_set("R", k, S_.Rk[k], &S_.qp);
            d_ocp_qp_set("S", k, S_.S, &S_.qp);
            d_ocp_qp_set("r", k, S_.rk[k], &S_.qp);
            d_ocp_qp_set("idxbu", k, idx_u, &S_.qp);
            d_ocp_qp_set("lbu", k, S_.lbu, &S_.qp);
            d_ocp_qp_set("ubu", k, S_.ubu, &S_.qp);
        }
        if (k == 0) {
            d_ocp_qp_set("idxbx", 0, idx_x0, &S_.qp);
            d_ocp_qp_set("lbx", 0, (void *)x_hat, &S_.qp);
            d_ocp_qp_set("ubx", 0, (void *)x_hat, &S_.qp);
        } else {
            d_ocp_qp_set("idxbx", k, idx_path, &S_.qp);
            d_ocp_qp_set("lbx", k, S_.lbx_path, &S_.qp);
            d_ocp_qp_set("ubx", k, S_.ubx_path, &S_.qp);
        }
    }
    d_ocp_qp_ipm_solve(&S_.qp, &S_.sol, &S_.arg, &S_.ws);
    int status;
    d_ocp_qp_ipm_get_status(&S_.ws, &status);
    d_ocp_qp_ipm_get_iter(&S_.ws, iter);
    for (int k = 0; k <= QP_N; k++) d_ocp_qp_sol_get_x(k, &S_.sol, xs + k * QP_NX);
    for (int k = 0; k < QP_N; k++) d_ocp_qp_sol_get_u(k, &S_.sol, ts + k * QP_NU);
    return status;
}
