/*
 * Opt-in compiled per-tick kernel of the MPSMC closed-form path (MPSMCConfig.kernel = "native").
 *
 * One call fuses what MPSMC.step does in numpy after the pinocchio snapshot, for the
 * joint manifold (the stations' controller):
 *
 *   task terms (tasks.py)        A_i = M_i J_i,
 *                                b_i = M_i (xdd_r - Jdot_i qdot) - D_i e_dot - K_i e + F_i,
 *                                sigma0_i = M_i e_dot + D_i e                       (3.59), (3.79)
 *   sliding variable             Sigma_q = qdot - qdot_0                            (3.46)/(4.3)
 *   super-twisting               v_smc = -k1 sqrt|S| u(S) - k2 int u(S),
 *                                u(s) = s / (|s| + eps)                             (3.55)/(4.4), (3.80)
 *   friction estimate            tau_f = b qdot + (tau_c + (tau_s - tau_c) e^{-alpha|qdot|}) sgn(qdot)  (3.78)
 *   inverse-dynamics bias        n_hat + tau_f - J_0^T F_meas                       (3.2)
 *   closed-form hierarchy        v <- v + (A P)^+_eps (b - A v), P <- P - (A P)^+ (A P)  (3.64)/(2.1)
 *                                (one SVD per level: one-sided Jacobi, with LAPACK's dgesdd,
 *                                the numpy path's routine, as the fallback)
 *   limit rows on v              torque (3.65b) with the sliding share (3.68), joint range (3.65c)
 *   torque                       tau = B (v_0 + v_smc) + bias, clipped              (3.2)
 *
 * and, only when every limit row holds (the closed form then is the cascade's optimum,
 * Sec. 3.6.1), commits the controller state: q_dot_0 += T_s v_0, int u += T_s u,
 * int I_i += T_s I_i(v_0). Otherwise nothing is changed and the caller runs the numpy
 * tick (QP cascade) from the same snapshot; or, with the lifted hierarchy of lexqp.py bound
 * (bind_qp), the kernel writes that hierarchy's rows (the limit rows, each level's objective
 * rows) into the caller's arrays, keeps the tick's terms, and finish(v_0) completes the tick
 * from the v_0 DAQP returns (MPSMCConfig.hierarchy = "daqp"). Rigid-body terms (B, n, J, Jdot qdot) are
 * pinocchio's, computed by the caller; LAPACK comes from scipy.linalg.cython_lapack
 * (no link-time dependency). The layout of the parameters and of the per-tick
 * arguments is packed by native.py, which is the only caller.
 */
#define PY_SSIZE_T_CLEAN
#define NPY_NO_DEPRECATED_API NPY_1_7_API_VERSION
#include <Python.h>
#include <numpy/arrayobject.h>
#include <math.h>
#include <string.h>

typedef void (*dgesdd_t)(char *, int *, int *, double *, int *, double *, double *, int *, double *, int *,
                         double *, int *, int *, int *);
static dgesdd_t dgesdd_ = NULL;

#define MAXNV 12
#define MAXM 12
#define MAXT 6
#define MAXL 4
#define MAXLIM 4
#define MAXR (MAXT * MAXM + MAXNV)
/* a step's fresh output arrays: 5 of nv, 3 per task, and each task's Sigma_i (task manifold) */
#define NOUT_MAX (5 + 4 * MAXT)

enum { K_POSITION = 0, K_ORIENTATION = 1, K_JOINT = 2 };
enum { L_TORQUE = 0, L_JOINT = 1, L_BOX = 2 };
#define MAXBF 4 /* frames of one forbidden box */

typedef struct {
    int kind, m, level;
    int idx[MAXM];
    double weight, sqrtw;
    double Mi[MAXM * MAXM], Di[MAXM * MAXM], Ki[MAXM * MAXM];
    double Minv[MAXM * MAXM]; /* M_i^-1, for the task manifold */
} Task;

typedef struct {
    int kind, share; /* share: the sliding share (torque), the number of frames (box) */
    double lo[MAXNV], hi[MAXNV], horizon; /* the box: its corners (3 each) */
    /* the box's rows of this tick, one per frame: g v_0 <= h */
    double g[MAXBF][MAXNV], h[MAXBF];
} Limit;

typedef struct {
    PyObject_HEAD
    int nv, ntask, nlevel, sliding, law, clip, has_fric, nlim;
    int level_first[MAXL + 1];
    Task task[MAXT];
    Limit lim[MAXLIM];
    double reg, dt, ueps, lam;
    double k1[MAXNV], k2[MAXNV], tau_lo[MAXNV], tau_hi[MAXNV];
    double fb[MAXNV], fc[MAXNV], fdrop[MAXNV], fnalpha[MAXNV], fsmooth;
    int nargs, out_len;
    /* workspace */
    double A[MAXT][MAXM * MAXNV], b[MAXT][MAXM], e[MAXT][MAXM], s0[MAXT][MAXM];
    double Ab[MAXR * MAXNV], bb[MAXR], AP[MAXR * MAXNV], AF[MAXR * MAXNV];
    double U[MAXR * MAXNV], S[MAXNV], VT[MAXNV * MAXNV], P[MAXNV * MAXNV];
    double ucm[MAXR * MAXNV], vtcm[MAXNV * MAXNV];
    double work[4 * MAXNV * MAXNV + MAXR + 9 * MAXNV + 64];
    int iwork[8 * MAXNV];
    /* the lifted hierarchy (lexqp.LiftedLayout) the kernel fills when a limit row fails */
    PyObject *qpA, *qpbu, *qpbl;
    int qp_cols, qp_rows;
    /* the terms of a tick whose limit row failed, for finish() */
    int sv_valid;
    double sv_M[MAXNV * MAXNV], sv_bias[MAXNV], sv_vsmc[MAXNV], sv_u[MAXNV], sv_s[MAXNV];
    /* B(q) made symmetric from pinocchio's column-major upper triangle (step's M) */
    double Msym[MAXNV * MAXNV];
    /* the task manifold (3.61)-(3.62) (manifold = "task"): its switch, null-space sliding,
     * the pseudo-inverses' rcond; this tick's J_i, Sigma_i and delta, committed by tail() */
    int tman, nss, ism, adapt;
    double rcond;
    /* sig: the integrals to commit; sigu: the Sigma_i used and returned (Sigma_0 with the
     * no-ISM sigma_0(t_0) and the no-adaptation integral of I_0 added) */
    double Jk[MAXT][MAXM * MAXNV], sig[MAXT][MAXM], sigu[MAXT][MAXM], dcur[MAXNV];
} Kernel;

/* ------------------------------------------------------------------ arrays */
/* The per-tick arrays are read through the numpy C API (a type, layout and size check
 * and a data pointer): the buffer protocol costs about 0.2-0.4 us per fresh array,
 * which at ~30 arrays a tick is most of the call. */
typedef struct {
    int n;
} Bufs;

static void release(Bufs *B) { B->n = 0; }

/* data of a C-contiguous float64 ndarray of exactly `len` items (writable if asked) */
static double *get(Bufs *B, PyObject *o, Py_ssize_t len, int writable, const char *what) {
    (void)B;
    if (!PyArray_Check(o) || PyArray_TYPE((PyArrayObject *)o) != NPY_DOUBLE ||
        !PyArray_IS_C_CONTIGUOUS((PyArrayObject *)o) || PyArray_SIZE((PyArrayObject *)o) != len ||
        (writable && !PyArray_ISWRITEABLE((PyArrayObject *)o))) {
        PyErr_Format(PyExc_ValueError, "native kernel: %s must be a C-contiguous%s float64 array of %zd items", what,
                     writable ? " writable" : "", len);
        return NULL;
    }
    return (double *)PyArray_DATA((PyArrayObject *)o);
}

/* B(q) of step's first argument: a C-contiguous (nv, nv) array as it is (RobotModel.compute's
 * symmetric copy), or pinocchio's own data.M (RobotModel.compute_views: Fortran-ordered, only
 * the upper triangle filled) made symmetric from that triangle into the kernel's workspace, as
 * compute() makes its copy (np.copyto(M, M.T, where=lower)): the same numbers either way. */
static double *get_inertia(Kernel *K, PyObject *o) {
    const int nv = K->nv;
    if (PyArray_Check(o) && PyArray_TYPE((PyArrayObject *)o) == NPY_DOUBLE && PyArray_NDIM((PyArrayObject *)o) == 2 &&
        PyArray_DIM((PyArrayObject *)o, 0) == nv && PyArray_DIM((PyArrayObject *)o, 1) == nv &&
        !PyArray_IS_C_CONTIGUOUS((PyArrayObject *)o) && PyArray_IS_F_CONTIGUOUS((PyArrayObject *)o)) {
        const double *F = (const double *)PyArray_DATA((PyArrayObject *)o); /* F[c * nv + r] = B[r][c] */
        for (int i = 0; i < nv; i++)
            for (int j = 0; j < nv; j++) K->Msym[i * nv + j] = i <= j ? F[j * nv + i] : F[i * nv + j];
        return K->Msym;
    }
    return get(NULL, o, (Py_ssize_t)nv * nv, 0, "M");
}

static PyObject *new_vector(int n) {
    npy_intp d = n;
    return PyArray_SimpleNew(1, &d, NPY_DOUBLE);
}

/* ------------------------------------------------------------------ helpers */
/* y = X @ x, X (r x c) row-major */
static void matvec(const double *X, const double *x, double *y, int r, int c) {
    for (int i = 0; i < r; i++) {
        double s = 0.0;
        for (int k = 0; k < c; k++) s += X[i * c + k] * x[k];
        y[i] = s;
    }
}

/* SVD of the row-major (r x c) X: X = U diag(S) VT, thin, U (r x k), VT (k x c), k = min(r, c),
 * all row-major on return, S descending. LAPACK dgesdd with jobz 'S' on the column-major copy of X
 * and the workspace size scipy's f2py wrapper uses (4 k^2 + max(r, c) + 9 k). Returns LAPACK's info. */
static int svd_lapack(Kernel *K, const double *X, int r, int c, double *U, double *S, double *VT) {
    int k = r < c ? r : c;
    double *a = K->AF, *u = K->ucm, *vt = K->vtcm;
    for (int i = 0; i < r; i++)
        for (int j = 0; j < c; j++) a[j * r + i] = X[i * c + j];
    int lwork = 4 * k * k + (r > c ? r : c) + 9 * k, info = 0, m_ = r, n_ = c, lda = r, ldu = r, ldvt = k;
    char jobz = 'S';
    dgesdd_(&jobz, &m_, &n_, a, &lda, S, u, &ldu, vt, &ldvt, K->work, &lwork, K->iwork, &info);
    if (info != 0) return info;
    for (int i = 0; i < r; i++)
        for (int j = 0; j < k; j++) U[i * k + j] = u[j * r + i];
    for (int i = 0; i < k; i++)
        for (int j = 0; j < c; j++) VT[i * c + j] = vt[j * k + i];
    return 0;
}

/* One-sided Jacobi (Hestenes) SVD of the column set of W (n columns of length len, column j at
 * W + j * len), rotations accumulated in the n x n V (column j at V + j * n). On return the
 * columns of W are orthogonal: W = X V with X the input. Returns 0, or -1 without convergence.
 * For the 3 x 7 and 17 x 7 matrices of a tick LAPACK's dgesdd costs 6-15 us a call, mostly
 * set-up; this costs about a tenth of it and is accurate to working precision. */
static int jacobi(double *W, int len, int n, double *V) {
    const double tol = 1e-15;
    for (int i = 0; i < n * n; i++) V[i] = 0.0;
    for (int i = 0; i < n; i++) V[i * n + i] = 1.0;
    for (int sweep = 0; sweep < 40; sweep++) {
        int rotated = 0;
        for (int p = 0; p < n - 1; p++)
            for (int q = p + 1; q < n; q++) {
                double *wp = W + p * len, *wq = W + q * len, al = 0.0, be = 0.0, ga = 0.0;
                for (int i = 0; i < len; i++) {
                    al += wp[i] * wp[i];
                    be += wq[i] * wq[i];
                    ga += wp[i] * wq[i];
                }
                if (ga == 0.0 || fabs(ga) <= tol * sqrt(al * be)) continue;
                rotated = 1;
                double zeta = (be - al) / (2.0 * ga);
                double t = (zeta >= 0 ? 1.0 : -1.0) / (fabs(zeta) + sqrt(1.0 + zeta * zeta));
                double cs = 1.0 / sqrt(1.0 + t * t), sn = cs * t;
                for (int i = 0; i < len; i++) {
                    double x = wp[i], y = wq[i];
                    wp[i] = cs * x - sn * y;
                    wq[i] = sn * x + cs * y;
                }
                double *vp = V + p * n, *vq = V + q * n;
                for (int i = 0; i < n; i++) {
                    double x = vp[i], y = vq[i];
                    vp[i] = cs * x - sn * y;
                    vq[i] = sn * x + cs * y;
                }
            }
        if (!rotated) return 0;
    }
    return -1;
}

/* The SVD of svd_lapack by one-sided Jacobi (on the columns of X if r >= c, else of X^T), with
 * LAPACK as the fallback when Jacobi does not converge or meets a non-finite value. */
static int svd(Kernel *K, const double *X, int r, int c, double *U, double *S, double *VT) {
    int k = r < c ? r : c, tall = r >= c, len = tall ? r : c, n = tall ? c : r;
    double *W = K->AF, *V = K->vtcm, nrm[MAXNV];
    int order[MAXNV];
    /* W: the n columns (of X if tall, else of X^T = the rows of X), each contiguous */
    for (int i = 0; i < r; i++)
        for (int j = 0; j < c; j++) {
            if (tall) W[j * r + i] = X[i * c + j];
            else W[i * c + j] = X[i * c + j];
        }
    if (jacobi(W, len, n, V) != 0) return svd_lapack(K, X, r, c, U, S, VT);
    for (int j = 0; j < n; j++) {
        double ss = 0.0;
        for (int i = 0; i < len; i++) ss += W[j * len + i] * W[j * len + i];
        nrm[j] = sqrt(ss);
        if (!isfinite(nrm[j])) return svd_lapack(K, X, r, c, U, S, VT);
        order[j] = j;
    }
    for (int a = 1; a < n; a++) /* descending, stable */
        for (int b = a; b > 0 && nrm[order[b]] > nrm[order[b - 1]]; b--) {
            int tmp = order[b];
            order[b] = order[b - 1];
            order[b - 1] = tmp;
        }
    /* tall: X = (W / S) S V^T: U = W / S (len x n), VT = V^T.  wide: X^T = (W / S) S V^T, so
     * X = V S (W / S)^T: U = V (r x r), VT = (W / S)^T (r x c). */
    for (int a = 0; a < k; a++) {
        int j = order[a];
        double sj = nrm[j], inv = sj > 0 ? 1.0 / sj : 0.0;
        S[a] = sj;
        if (tall) {
            for (int i = 0; i < r; i++) U[i * k + a] = W[j * r + i] * inv;
            for (int i = 0; i < c; i++) VT[a * c + i] = V[j * n + i];
        } else {
            for (int i = 0; i < r; i++) U[i * k + a] = V[j * n + i];
            for (int i = 0; i < c; i++) VT[a * c + i] = W[j * c + i] * inv;
        }
    }
    return 0;
}

/* ------------------------------------------------------------------- object */
static void Kernel_dealloc(Kernel *self) {
    Py_XDECREF(self->qpA);
    Py_XDECREF(self->qpbu);
    Py_XDECREF(self->qpbl);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* rows of the lifted hierarchy's hard block that carry x: 2 nv per limit, then each level's
 * objective rows (its tasks, then the lower-task damping rows of levels > 0) */
static int limit_rows(const Limit *L, int nv) { return L->kind == L_BOX ? L->share : 2 * nv; }

static int qp_rows(const Kernel *self) {
    int r = 0;
    for (int k = 0; k < self->nlim; k++) r += limit_rows(&self->lim[k], self->nv);
    for (int l = 0; l < self->nlevel; l++) {
        for (int t = self->level_first[l]; t < self->level_first[l + 1]; t++) r += self->task[t].m;
        if (l > 0 && self->lam > 0) r += self->nv;
    }
    return r;
}

/* a bound for DAQP: +-inf as its infinity 1e30 */
static double qp_bound(double x) { return x > 1e30 ? 1e30 : x < -1e30 ? -1e30 : x; }

/* tau = B (v_0 + v_smc) + bias clipped (3.2), the residuals I_i(v_0) and their integrals, and the
 * state q_dot_0 += T_s v_0, int u += T_s u; returns whether tau was clipped */
static int tail(Kernel *self, const double *M, const double *v0, const double *vsmc, const double *bias,
                const double *u, double *tau, double *tau_req, double **res_out, double **res_int, double *q0d,
                double *iu, double *dprev, double **sigint) {
    const int nv = self->nv;
    int saturated = 0;
    double vout[MAXNV];
    for (int j = 0; j < nv; j++) vout[j] = v0[j] + vsmc[j];
    matvec(M, vout, tau_req, nv, nv);
    for (int j = 0; j < nv; j++) {
        tau_req[j] = tau_req[j] + bias[j];
        tau[j] = self->clip ? fmin(fmax(tau_req[j], self->tau_lo[j]), self->tau_hi[j]) : tau_req[j];
        if (self->clip && (isnan(tau_req[j]))) tau[j] = tau_req[j];
    }
    for (int t = 0; t < self->ntask; t++) {
        const int m = self->task[t].m;
        for (int i = 0; i < m; i++) {
            double av = 0.0;
            for (int c = 0; c < nv; c++) av += self->A[t][i * nv + c] * v0[c];
            res_out[t][i] = av - self->b[t][i];
            res_int[t][i] += self->dt * res_out[t][i];
        }
    }
    for (int j = 0; j < nv; j++) {
        q0d[j] = q0d[j] + self->dt * v0[j];
        if (self->sliding) iu[j] += self->dt * u[j];
        if (tau[j] != tau_req[j]) saturated = 1;
    }
    if (self->tman && self->sliding) { /* the task manifold's state: delta and each Sigma_i */
        memcpy(dprev, self->dcur, sizeof(double) * nv);
        for (int t = 0; t < self->ntask; t++) memcpy(sigint[t], self->sig[t], sizeof(double) * self->task[t].m);
    }
    return saturated;
}

/* Sigma_q of the task manifold (3.61)-(3.62), controller.py MPSMC._task_manifold: Sigma_i =
 * Sigma_i + M_i (J_i (delta - delta_prev)), delta = q_dot_sigma - q_dot_0, into self->sig
 * (committed by tail()); the impedance task's manifold used is that plus [no ISM] sigma_0(t_0)
 * (sig0) plus [no adaptation] the integral of I_0(v_0) (res0), into self->sigu; then
 * sliding.py null_space_sum over the levels (every level with null-space sliding, else the
 * first):
 *   out = J_0^+ w_0,  out += (J_l P)^+ (w_l - J_l out),  P -= (J_l P)^+ (J_l P),
 * w_l the stacked M_i^-1 Sigma_i, each pseudo-inverse by SVD with numpy.linalg.pinv's cut-off
 * (singular values <= rcond * s_max dropped). Returns 0, or 1 when an SVD fails. */
static int task_manifold(Kernel *self, const double *vs, const double *q0d, const double *dprev,
                         double *const *sigint, const double *sig0, const double *res0, double *out) {
    const int nv = self->nv;
    double dd[MAXNV];
    for (int j = 0; j < nv; j++) {
        self->dcur[j] = vs[j] - q0d[j];
        dd[j] = self->dcur[j] - dprev[j];
    }
    for (int t = 0; t < self->ntask; t++) {
        const Task *T = &self->task[t];
        double Jd[MAXM];
        matvec(self->Jk[t], dd, Jd, T->m, nv);
        for (int i = 0; i < T->m; i++) {
            double mj = 0.0;
            for (int k = 0; k < T->m; k++) mj += T->Mi[i * T->m + k] * Jd[k];
            self->sig[t][i] = sigint[t][i] + mj;
            double su = self->sig[t][i];
            if (t == 0 && !self->ism) su = su + sig0[i];
            if (t == 0 && !self->adapt) su = su + res0[i];
            self->sigu[t][i] = su;
        }
    }
    const int nl = self->nss ? self->nlevel : 1;
    double P[MAXNV * MAXNV];
    int have_out = 0, have_P = 0;
    for (int j = 0; j < nv; j++) out[j] = 0.0;
    for (int l = 0; l < nl; l++) {
        double w[MAXR];
        int R = 0;
        for (int t = self->level_first[l]; t < self->level_first[l + 1]; t++) {
            const Task *T = &self->task[t];
            for (int i = 0; i < T->m; i++, R++) {
                memcpy(self->Ab + R * nv, self->Jk[t] + i * nv, sizeof(double) * nv);
                double wi = 0.0;
                for (int k = 0; k < T->m; k++) wi += T->Minv[i * T->m + k] * self->sigu[t][k];
                w[R] = wi;
            }
        }
        const double *JP = self->Ab;
        if (have_P) {
            for (int i = 0; i < R; i++)
                for (int c = 0; c < nv; c++) {
                    double sum = 0.0;
                    for (int k = 0; k < nv; k++) sum += self->Ab[i * nv + k] * P[k * nv + c];
                    self->AP[i * nv + c] = sum;
                }
            JP = self->AP;
        }
        if (svd(self, JP, R, nv, self->U, self->S, self->VT) != 0) return 1;
        const int k = R < nv ? R : nv;
        const double *S = self->S, cut = self->rcond * S[0];
        double y[MAXR], z[MAXNV];
        for (int i = 0; i < R; i++) {
            double jo = 0.0;
            if (have_out)
                for (int c = 0; c < nv; c++) jo += self->Ab[i * nv + c] * out[c];
            y[i] = have_out ? w[i] - jo : w[i];
        }
        for (int i = 0; i < k; i++) {
            z[i] = 0.0;
            if (S[i] > cut) {
                double ut = 0.0;
                for (int q = 0; q < R; q++) ut += self->U[q * k + i] * y[q];
                z[i] = ut / S[i];
            }
        }
        for (int c = 0; c < nv; c++) {
            double dv = 0.0;
            for (int i = 0; i < k; i++) dv += self->VT[i * nv + c] * z[i];
            out[c] = have_out ? out[c] + dv : dv;
        }
        have_out = 1;
        if (l < nl - 1) {
            for (int i = 0; i < nv; i++)
                for (int c = 0; c < nv; c++) {
                    double vv = 0.0;
                    for (int q = 0; q < k; q++)
                        if (S[q] > cut) vv += self->VT[q * nv + i] * self->VT[q * nv + c];
                    P[i * nv + c] = (have_P ? P[i * nv + c] : (i == c ? 1.0 : 0.0)) - vv;
                }
            have_P = 1;
        }
    }
    return 0;
}

/* the step's result tuple from its output arrays (takes the references of outs[]) */
static PyObject *result(Kernel *self, PyObject **outs, int saturated) {
    const int nt = self->ntask;
    const int ns = self->tman ? nt : 0;
    PyObject *res = PyTuple_New(nt), *err = PyTuple_New(nt), *s0 = PyTuple_New(nt), *sg = PyTuple_New(ns), *ret = NULL;
    if (res && err && s0 && sg) {
        for (int t = 0; t < nt; t++) { /* the tuples take the references */
            PyTuple_SET_ITEM(res, t, outs[5 + 3 * t]);
            PyTuple_SET_ITEM(err, t, outs[6 + 3 * t]);
            PyTuple_SET_ITEM(s0, t, outs[7 + 3 * t]);
            outs[5 + 3 * t] = outs[6 + 3 * t] = outs[7 + 3 * t] = NULL;
        }
        for (int t = 0; t < ns; t++) {
            PyTuple_SET_ITEM(sg, t, outs[5 + 3 * nt + t]);
            outs[5 + 3 * nt + t] = NULL;
        }
        ret = Py_BuildValue("(OOOOOONNNN)", saturated ? Py_True : Py_False, outs[0], outs[1], outs[2], outs[3],
                            outs[4], res, err, s0, sg);
        res = err = s0 = sg = NULL;
    }
    Py_XDECREF(res);
    Py_XDECREF(err);
    Py_XDECREF(s0);
    Py_XDECREF(sg);
    for (int k = 0; k < NOUT_MAX; k++) Py_XDECREF(outs[k]);
    return ret;
}

#define NEED(cond, msg)                                        \
    do {                                                       \
        if (!(cond)) {                                         \
            PyErr_SetString(PyExc_ValueError, "native kernel: " msg); \
            goto fail;                                         \
        }                                                      \
    } while (0)

/* Kernel(ip: int32 buffer, dp: float64 buffer); the layout is native.py's _pack(). */
static int Kernel_init(Kernel *self, PyObject *args, PyObject *kw) {
    (void)kw;
    PyObject *io, *dobj;
    Py_buffer ib = {0}, db = {0};
    if (!PyArg_ParseTuple(args, "OO", &io, &dobj)) return -1;
    if (PyObject_GetBuffer(io, &ib, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return -1;
    if (PyObject_GetBuffer(dobj, &db, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) {
        PyBuffer_Release(&ib);
        return -1;
    }
    const int *ip = (const int *)ib.buf;
    const double *dp = (const double *)db.buf;
    Py_ssize_t ni = ib.len / 4, nd = db.len / 8, ii = 0, di = 0;
    int short_ = 0; /* a read past the end gives 0 and is reported at the end */
#define PI_() (ii < ni ? ip[ii++] : (short_ = 1, 0))
#define PD_() (di < nd ? dp[di++] : (short_ = 1, 0.0))
    NEED(ib.itemsize == 4 && db.itemsize == 8, "parameters must be int32 and float64");
    int nv = self->nv = PI_();
    NEED(nv >= 1 && nv <= MAXNV, "nv out of range");
    self->ntask = PI_();
    self->nlevel = PI_();
    NEED(self->ntask >= 1 && self->ntask <= MAXT && self->nlevel >= 1 && self->nlevel <= MAXL, "too many tasks/levels");
    self->sliding = PI_();
    self->law = PI_();
    self->clip = PI_();
    self->has_fric = PI_();
    self->nlim = PI_();
    NEED(self->nlim >= 0 && self->nlim <= MAXLIM, "too many limits");
    self->reg = PD_();
    self->dt = PD_();
    self->ueps = PD_();
    self->lam = PD_();
    for (int j = 0; j < nv; j++) self->k1[j] = PD_();
    for (int j = 0; j < nv; j++) self->k2[j] = PD_();
    for (int j = 0; j < nv; j++) self->tau_lo[j] = PD_();
    for (int j = 0; j < nv; j++) self->tau_hi[j] = PD_();
    if (self->has_fric) {
        self->fsmooth = PD_();
        for (int j = 0; j < nv; j++) self->fb[j] = PD_();
        for (int j = 0; j < nv; j++) self->fc[j] = PD_();
        for (int j = 0; j < nv; j++) self->fdrop[j] = PD_();
        for (int j = 0; j < nv; j++) self->fnalpha[j] = PD_();
    }
    int prev_level = -1, out_len = 5 * nv, nargs = 8;
    for (int t = 0; t < self->ntask; t++) {
        Task *T = &self->task[t];
        T->kind = PI_();
        T->m = PI_();
        T->level = PI_();
        NEED(T->kind >= 0 && T->kind <= 2 && T->m >= 1 && T->m <= MAXM, "bad task");
        NEED(T->level == prev_level || T->level == prev_level + 1, "tasks must be ordered by level");
        if (T->level != prev_level) self->level_first[T->level] = t;
        prev_level = T->level;
        for (int i = 0; i < T->m; i++) {
            T->idx[i] = PI_();
            NEED(T->idx[i] >= 0 && T->idx[i] < (T->kind == K_JOINT ? nv : 3), "bad task index");
        }
        T->weight = PD_();
        T->sqrtw = sqrt(T->weight);
        int mm = T->m * T->m;
        for (int i = 0; i < mm; i++) T->Mi[i] = PD_();
        for (int i = 0; i < mm; i++) T->Di[i] = PD_();
        for (int i = 0; i < mm; i++) T->Ki[i] = PD_();
        out_len += 3 * T->m;
        nargs += 1 + (T->kind == K_JOINT ? 4 : T->kind == K_POSITION ? 8 : 7);
    }
    NEED(prev_level == self->nlevel - 1, "level count does not match the tasks");
    self->level_first[self->nlevel] = self->ntask;
    int rows = 0;
    for (int l = 0; l < self->nlevel; l++) {
        int r = 0;
        for (int t = self->level_first[l]; t < self->level_first[l + 1]; t++) r += self->task[t].m;
        if (l > 0 && self->lam > 0) r += nv;
        if (r > rows) rows = r;
    }
    NEED(rows <= MAXR, "too many rows in a level");
    for (int k = 0; k < self->nlim; k++) {
        Limit *L = &self->lim[k];
        L->kind = PI_();
        L->share = PI_();
        L->horizon = PD_();
        NEED(L->kind >= 0 && L->kind <= 2, "bad limit kind");
        const int nb = L->kind == L_BOX ? 3 : nv;
        for (int j = 0; j < nb; j++) L->lo[j] = PD_();
        for (int j = 0; j < nb; j++) L->hi[j] = PD_();
        if (L->kind == L_BOX) {
            NEED(L->share >= 1 && L->share <= MAXBF, "bad number of forbidden-box frames");
            nargs += 4 * L->share; /* per frame: p, J, J v, Jdot_qdot */
        }
    }
    self->tman = PI_();
    self->nss = PI_();
    self->ism = PI_();
    self->adapt = PI_();
    self->rcond = PD_();
    if (self->tman) {
        for (int t = 0; t < self->ntask; t++) {
            Task *T = &self->task[t];
            for (int i = 0; i < T->m * T->m; i++) T->Minv[i] = PD_();
            out_len += T->m;
        }
        /* delta_prev, each task's Sigma_i integral, then sigma_0(t_0) (or None) without ISM */
        nargs += 1 + self->ntask + (self->ism ? 0 : 1);
    }
    NEED(!short_ && ii == ni && di == nd, "parameters do not match their layout");
    self->nargs = nargs;
    self->out_len = out_len;
    PyBuffer_Release(&ib);
    PyBuffer_Release(&db);
    return 0;
fail:
    PyBuffer_Release(&ib);
    PyBuffer_Release(&db);
    return -1;
#undef PI_
#undef PD_
}

/*
 * step(M, h, qe, ve, v_sigma, f_meas, qdot0, int_u, <per task: res_int, inputs...>)
 *
 * M: B(q), C-contiguous and symmetric, or pinocchio's data.M itself (see get_inertia).
 * inputs of a position task:    p (3), J (6 nv), Jdot_qdot (6), J v (6), x_r, xd_r, xdd_r, F (m each)
 * inputs of an orientation task: log3(R R_r^T) (3), J, Jdot_qdot, J v, omega_r (3), omega_dot_r (3), F (m)
 * inputs of a joint task:        q_r, qd_r, qdd_r, F (m each)
 *
 * then, with the task manifold: delta_prev (nv), each task's Sigma_i integral (m), both written,
 * and without ISM sigma_0(t_0) of the impedance task (m_0; None on the first tick: this tick's).
 *
 * Returns, with the state committed, (saturated, tau, tau_requested, v_0, v_smc, Sigma_q,
 * (I_i(v_0), ...), (e_i, ...), (sigma0_i, ...), (Sigma_i, ...) (task manifold, else ())),
 * fresh arrays; or the int 1 (closed form not finite) or 2 (a limit row fails), with no
 * state changed.
 */
static PyObject *Kernel_step(Kernel *self, PyObject *const *args, Py_ssize_t nargs) {
    const int nv = self->nv;
    const int want = self->nargs;
    if (nargs != want) {
        PyErr_Format(PyExc_TypeError, "native kernel step: expected %d arguments, got %zd", want, nargs);
        return NULL;
    }
    Bufs B;
    B.n = 0;
    int code = 0, a = 0;
    self->sv_valid = 0;
    const Task *T0 = &self->task[0];
    PyObject *outs[NOUT_MAX] = {NULL};
    int saturated = 0;
    double *M, *h, *qe, *ve, *vs, *fm, *q0d, *iu;
    if (!(M = get_inertia(self, args[a++]))) goto fail;
    if (!(h = get(&B, args[a++], nv, 0, "h"))) goto fail;
    if (!(qe = get(&B, args[a++], nv, 0, "q"))) goto fail;
    if (!(ve = get(&B, args[a++], nv, 0, "v"))) goto fail;
    if (!(vs = get(&B, args[a++], nv, 0, "v_sigma"))) goto fail;
    if (!(fm = get(&B, args[a++], T0->m, 0, "f_meas"))) goto fail;
    if (!(q0d = get(&B, args[a++], nv, 1, "qdot_0"))) goto fail;
    if (!(iu = get(&B, args[a++], nv, 1, "integral"))) goto fail;
    /* fresh output arrays (a caller may keep them): tau, tau_req, v0, v_smc, Sigma_q, then
     * per task I_i(v_0), e_i, sigma0_i */
    const int nout = 5 + 3 * self->ntask + (self->tman ? self->ntask : 0);
    for (int k = 0; k < nout; k++) {
        int len = k < 5 ? nv : k < 5 + 3 * self->ntask ? self->task[(k - 5) / 3].m : self->task[k - 5 - 3 * self->ntask].m;
        outs[k] = new_vector(len);
        if (!outs[k]) goto fail;
    }
#define OUT(k) ((double *)PyArray_DATA((PyArrayObject *)outs[k]))
    double *tau = OUT(0), *tau_req = OUT(1), *v0 = OUT(2), *vsmc = OUT(3), *s = OUT(4);
    double *res_int[MAXT], *res_out[MAXT], *e_out[MAXT], *s0_out[MAXT];
    double J0[MAXM * MAXNV];
    for (int t = 0; t < self->ntask; t++) {
        res_out[t] = OUT(5 + 3 * t);
        e_out[t] = OUT(6 + 3 * t);
        s0_out[t] = OUT(7 + 3 * t);
    }
#undef OUT

    /* ---- task terms (tasks.py: Task.terms) */
    for (int t = 0; t < self->ntask; t++) {
        const Task *T = &self->task[t];
        const int m = T->m;
        double e[MAXM], ed[MAXM], acc[MAXM], Jt[MAXM * MAXNV];
        const double *F;
        if (!(res_int[t] = get(&B, args[a++], m, 1, "residual integral"))) goto fail;
        if (T->kind == K_JOINT) {
            double *qr, *qdr, *qddr;
            if (!(qr = get(&B, args[a++], m, 0, "q_r")) || !(qdr = get(&B, args[a++], m, 0, "qd_r")) ||
                !(qddr = get(&B, args[a++], m, 0, "qdd_r")) || !(F = get(&B, args[a++], m, 0, "force")))
                goto fail;
            memset(Jt, 0, sizeof(double) * m * nv);
            for (int i = 0; i < m; i++) {
                int j = T->idx[i];
                e[i] = qe[j] - qr[i];
                ed[i] = ve[j] - qdr[i];
                Jt[i * nv + j] = 1.0;
                acc[i] = qddr[i] - 0.0; /* drift J_dot qdot = 0 */
            }
        } else {
            double *x3, *J6, *a6, *w6, *r1, *r2;
            const double *r0 = NULL;
            const int pos = T->kind == K_POSITION;
            if (!(x3 = get(&B, args[a++], 3, 0, pos ? "p" : "log3")) || !(J6 = get(&B, args[a++], 6 * nv, 0, "J")) ||
                !(a6 = get(&B, args[a++], 6, 0, "Jdot_qdot")) || !(w6 = get(&B, args[a++], 6, 0, "J v")))
                goto fail;
            if (pos && !(r0 = get(&B, args[a++], m, 0, "x_r"))) goto fail;
            if (!(r1 = get(&B, args[a++], pos ? m : 3, 0, "xd_r")) || !(r2 = get(&B, args[a++], pos ? m : 3, 0, "xdd_r")) ||
                !(F = get(&B, args[a++], m, 0, "force")))
                goto fail;
            for (int i = 0; i < m; i++) {
                int r = T->idx[i], row = pos ? r : 3 + r;
                e[i] = pos ? x3[r] - r0[i] : x3[r];
                ed[i] = w6[row] - (pos ? r1[i] : r1[r]);
                memcpy(Jt + i * nv, J6 + row * nv, sizeof(double) * nv);
                acc[i] = (pos ? r2[i] : r2[r]) - a6[row];
            }
        }
        if (t == 0) memcpy(J0, Jt, sizeof(double) * m * nv);
        if (self->tman) memcpy(self->Jk[t], Jt, sizeof(double) * m * nv);
        double *A = self->A[t], *b = self->b[t];
        for (int i = 0; i < m; i++) {
            for (int c = 0; c < nv; c++) {
                double sum = 0.0;
                for (int k = 0; k < m; k++) sum += T->Mi[i * m + k] * Jt[k * nv + c];
                A[i * nv + c] = sum;
            }
            double ma = 0.0, de = 0.0, ke = 0.0, me = 0.0, dd = 0.0;
            for (int k = 0; k < m; k++) {
                ma += T->Mi[i * m + k] * acc[k];
                de += T->Di[i * m + k] * ed[k];
                ke += T->Ki[i * m + k] * e[k];
                me += T->Mi[i * m + k] * ed[k];
                dd += T->Di[i * m + k] * e[k];
            }
            b[i] = ma - de - ke + F[i];
            s0_out[t][i] = me + dd;
            e_out[t][i] = e[i];
        }
    }

    /* the task manifold's state (read here, written by tail() on a committed tick) */
    double *dprev = NULL, *sigint[MAXT] = {NULL};
    const double *sig0 = s0_out[0]; /* sigma_0(t_0): this tick's on the first tick (None) */
    if (self->tman) {
        if (!(dprev = get(&B, args[a++], nv, 1, "delta_prev"))) goto fail;
        for (int t = 0; t < self->ntask; t++)
            if (!(sigint[t] = get(&B, args[a++], self->task[t].m, 1, "task manifold integral"))) goto fail;
        if (!self->ism) {
            PyObject *o = args[a++];
            if (o != Py_None && !(sig0 = get(&B, o, T0->m, 0, "sigma_0(t_0)"))) goto fail;
        }
    }
    /* the forbidden boxes' rows (limits.py ForbiddenBox.inequality): per frame the face of
     * largest signed distance, n^T p <= off, as n^T J v_0 <= 4/h^2 (off - n^T p - h n^T J v)
     * - n^T Jdot_qdot (n = +-e_k: the rows are +-J's row k) */
    for (int k = 0; k < self->nlim; k++) {
        Limit *L = &self->lim[k];
        if (L->kind != L_BOX) continue;
        const double cc = 4.0 / (L->horizon * L->horizon);
        for (int f = 0; f < L->share; f++) {
            double *p3, *J6, *w6, *a6;
            if (!(p3 = get(&B, args[a++], 3, 0, "box frame p")) || !(J6 = get(&B, args[a++], 6 * nv, 0, "box frame J")) ||
                !(w6 = get(&B, args[a++], 6, 0, "box frame J v")) || !(a6 = get(&B, args[a++], 6, 0, "box frame Jdot_qdot")))
                goto fail;
            double best = -INFINITY, sgn = 0.0, off = 0.0;
            int kb = -1;
            for (int q = 0; q < 3; q++)
                for (int side = 0; side < 2; side++) {
                    const double sign = side ? -1.0 : 1.0, bound = side ? L->lo[q] : L->hi[q];
                    if (!isfinite(bound)) continue;
                    const double d = sign * (p3[q] - bound);
                    if (d > best) {
                        best = d;
                        kb = q;
                        sgn = -sign;
                        off = -sign * bound;
                    }
                }
            if (kb < 0) { /* no finite face: an empty row (0 <= 0), as the zero normal gives */
                for (int c = 0; c < nv; c++) L->g[f][c] = 0.0;
                L->h[f] = cc * (0.0 - 0.0 - L->horizon * 0.0) - 0.0;
                continue;
            }
            for (int c = 0; c < nv; c++) L->g[f][c] = sgn * J6[kb * nv + c];
            L->h[f] = cc * (off - sgn * p3[kb] - L->horizon * (sgn * w6[kb])) - sgn * a6[kb];
        }
    }

    /* ---- sliding variable (3.46) or (3.61)-(3.62), and super-twisting (3.55)/(4.4) with (3.80) */
    double u[MAXNV];
    if (!self->sliding) {
        for (int j = 0; j < nv; j++) s[j] = vsmc[j] = u[j] = 0.0;
    } else {
        if (self->tman) {
            double ssum = 0.0;
            if (task_manifold(self, vs, q0d, dprev, sigint, sig0, res_int[0], s) != 0) {
                code = 1;
                goto done;
            }
            for (int j = 0; j < nv; j++) ssum += s[j];
            if (!isfinite(ssum)) { /* the numpy tick decides (nothing committed here) */
                code = 1;
                goto done;
            }
            for (int t = 0; t < self->ntask; t++) /* this tick's Sigma_i, as ControlOutput.task_sigma */
                memcpy(PyArray_DATA((PyArrayObject *)outs[5 + 3 * self->ntask + t]), self->sigu[t],
                       sizeof(double) * self->task[t].m);
        } else {
            for (int j = 0; j < nv; j++) s[j] = vs[j] - q0d[j];
        }
        if (self->law == 0) {
            double ss = 0.0;
            for (int j = 0; j < nv; j++) ss += s[j] * s[j];
            double nrm = sqrt(ss), sq = sqrt(nrm);
            for (int j = 0; j < nv; j++) {
                u[j] = s[j] / (nrm + self->ueps);
                vsmc[j] = -self->k1[j] * (sq * u[j]) - self->k2[j] * iu[j];
            }
        } else {
            for (int j = 0; j < nv; j++) {
                u[j] = s[j] / (fabs(s[j]) + self->ueps);
                vsmc[j] = -self->k1[j] * (sqrt(fabs(s[j])) * u[j]) - self->k2[j] * iu[j];
            }
        }
    }

    /* ---- bias n_hat + tau_f(qdot) - J_0^T F_meas (3.2), (3.78) */
    double bias[MAXNV], tsmc[MAXNV];
    for (int j = 0; j < nv; j++) {
        double bj = h[j];
        if (self->has_fric) {
            double qd = ve[j];
            double sg = self->fsmooth > 0 ? tanh(qd / self->fsmooth) : (qd > 0) - (qd < 0);
            bj = bj + (self->fb[j] * qd + (self->fc[j] + self->fdrop[j] * exp(self->fnalpha[j] * fabs(qd))) * sg);
        }
        double jf = 0.0;
        for (int i = 0; i < T0->m; i++) jf += J0[i * nv + j] * fm[i];
        bias[j] = bj - jf;
    }
    matvec(M, vsmc, tsmc, nv, nv);

    /* ---- closed-form hierarchy (3.64): controller.py MPSMC._closed_form */
    {
        int have_v = 0, have_P = 0;
        const double eps = self->reg;
        for (int j = 0; j < nv; j++) v0[j] = 0.0;
        for (int l = 0; l < self->nlevel; l++) {
            int R = 0;
            for (int t = self->level_first[l]; t < self->level_first[l + 1]; t++) {
                const Task *T = &self->task[t];
                const double w = T->weight == 1.0 ? 1.0 : T->sqrtw;
                for (int i = 0; i < T->m; i++, R++) {
                    for (int c = 0; c < nv; c++) self->Ab[R * nv + c] = T->weight == 1.0 ? self->A[t][i * nv + c] : w * self->A[t][i * nv + c];
                    self->bb[R] = T->weight == 1.0 ? self->b[t][i] : w * self->b[t][i];
                }
            }
            if (l > 0 && self->lam > 0) {
                for (int i = 0; i < nv; i++, R++) {
                    for (int c = 0; c < nv; c++) self->Ab[R * nv + c] = i == c ? self->lam : 0.0;
                    self->bb[R] = 0.0;
                }
            }
            const double *AP = self->Ab;
            if (have_P) {
                for (int i = 0; i < R; i++)
                    for (int c = 0; c < nv; c++) {
                        double sum = 0.0;
                        for (int k = 0; k < nv; k++) sum += self->Ab[i * nv + k] * self->P[k * nv + c];
                        self->AP[i * nv + c] = sum;
                    }
                AP = self->AP;
            }
            int k = R < nv ? R : nv, finite = 1;
            for (int i = 0; i < R * nv; i++) finite &= isfinite(AP[i]);
            if (!finite) {
                code = 1;
                goto done;
            }
            if (svd(self, AP, R, nv, self->U, self->S, self->VT) != 0) {
                code = 1;
                goto done;
            }
            const double *S = self->S;
            int r = k;
            if (!(k && S[k - 1] > 1e-9 * S[0])) { /* numerical rank only */
                r = 0;
                if (k && S[0] > 0)
                    for (int i = 0; i < k; i++) r += S[i] > 1e-9 * S[0];
            }
            double res[MAXR], g[MAXNV];
            for (int i = 0; i < R; i++) {
                double av = 0.0;
                if (have_v)
                    for (int c = 0; c < nv; c++) av += self->Ab[i * nv + c] * v0[c];
                res[i] = have_v ? self->bb[i] - av : self->bb[i];
            }
            for (int i = 0; i < r; i++) {
                double ut = 0.0;
                for (int q = 0; q < R; q++) ut += self->U[q * k + i] * res[q];
                g[i] = (S[i] / (S[i] * S[i] + eps)) * ut;
            }
            for (int c = 0; c < nv; c++) {
                double dv = 0.0;
                for (int i = 0; i < r; i++) dv += self->VT[i * nv + c] * g[i];
                v0[c] = have_v ? v0[c] + dv : dv;
            }
            have_v = 1;
            if (l < self->nlevel - 1) {
                for (int i = 0; i < nv; i++)
                    for (int c = 0; c < nv; c++) {
                        double vv = 0.0;
                        for (int q = 0; q < r; q++) vv += self->VT[q * nv + i] * self->VT[q * nv + c];
                        self->P[i * nv + c] = (have_P ? self->P[i * nv + c] : (i == c ? 1.0 : 0.0)) - vv;
                    }
                have_P = 1;
            }
        }
        double sum = 0.0;
        for (int j = 0; j < nv; j++) sum += v0[j];
        if (!isfinite(sum)) {
            code = 1;
            goto done;
        }
    }

    /* ---- limit rows on the closed-form v_0 (limits.py: _satisfied) */
    {
        double Bv[MAXNV];
        matvec(M, v0, Bv, nv, nv);
        for (int k = 0; k < self->nlim && code == 0; k++) {
            const Limit *L = &self->lim[k];
            if (L->kind == L_BOX) {
                for (int f = 0; f < L->share; f++) {
                    double gv = 0.0;
                    for (int c = 0; c < nv; c++) gv += L->g[f][c] * v0[c];
                    if (!(gv <= L->h[f])) {
                        code = 2;
                        break;
                    }
                }
                continue;
            }
            for (int j = 0; j < nv; j++) {
                int ok;
                if (L->kind == L_TORQUE) {
                    double shift = L->share ? bias[j] + tsmc[j] : bias[j];
                    ok = (Bv[j] <= L->hi[j] - shift) && (-Bv[j] <= -(L->lo[j] - shift));
                } else {
                    double c = 4.0 / (L->horizon * L->horizon), pred = qe[j] + L->horizon * ve[j];
                    ok = (v0[j] <= c * (L->hi[j] - pred)) && (-v0[j] <= -(c * (L->lo[j] - pred)));
                }
                if (!ok) {
                    code = 2;
                    break;
                }
            }
        }
        if (code == 2 && self->qpA) { /* the lifted hierarchy's x columns and bounds (lexqp.py) */
            double *QA = (double *)PyArray_DATA((PyArrayObject *)self->qpA);
            double *bu = (double *)PyArray_DATA((PyArrayObject *)self->qpbu);
            double *bl = (double *)PyArray_DATA((PyArrayObject *)self->qpbl);
            const int N = self->qp_cols;
            int row = 0;
            for (int k = 0; k < self->nlim; k++) { /* [G; -G] v_0 <= [up; -lo]: limits.py's inequality() */
                const Limit *L = &self->lim[k];
                if (L->kind == L_BOX) {
                    for (int f = 0; f < L->share; f++, row++) {
                        double *g = QA + (size_t)row * N;
                        for (int c = 0; c < nv; c++) g[c] = L->g[f][c];
                        bu[row] = qp_bound(L->h[f]);
                    }
                    continue;
                }
                for (int side = 0; side < 2; side++) {
                    const double sg = side ? -1.0 : 1.0;
                    for (int j = 0; j < nv; j++, row++) {
                        double *g = QA + (size_t)row * N;
                        if (L->kind == L_TORQUE) {
                            double shift = L->share ? bias[j] + tsmc[j] : bias[j];
                            for (int c = 0; c < nv; c++) g[c] = sg * M[j * nv + c];
                            bu[row] = qp_bound(side ? -(L->lo[j] - shift) : L->hi[j] - shift);
                        } else {
                            double cc = 4.0 / (L->horizon * L->horizon), pred = qe[j] + L->horizon * ve[j];
                            for (int c = 0; c < nv; c++) g[c] = c == j ? sg : 0.0;
                            bu[row] = qp_bound(side ? -(cc * (L->lo[j] - pred)) : cc * (L->hi[j] - pred));
                        }
                    }
                }
            }
            for (int l = 0; l < self->nlevel; l++) { /* sqrt(w) A_i v_0 - r = sqrt(w) b_i */
                for (int t = self->level_first[l]; t < self->level_first[l + 1]; t++) {
                    const Task *T = &self->task[t];
                    const double w = T->weight == 1.0 ? 1.0 : T->sqrtw;
                    for (int i = 0; i < T->m; i++, row++) {
                        double *g = QA + (size_t)row * N;
                        for (int c = 0; c < nv; c++) g[c] = w * self->A[t][i * nv + c];
                        bu[row] = bl[row] = w * self->b[t][i];
                    }
                }
                if (l > 0 && self->lam > 0)
                    for (int i = 0; i < nv; i++, row++) {
                        double *g = QA + (size_t)row * N;
                        for (int c = 0; c < nv; c++) g[c] = i == c ? self->lam : 0.0;
                        bu[row] = bl[row] = 0.0;
                    }
            }
            memcpy(self->sv_M, M, sizeof(double) * nv * nv);
            memcpy(self->sv_bias, bias, sizeof(double) * nv);
            memcpy(self->sv_vsmc, vsmc, sizeof(double) * nv);
            memcpy(self->sv_u, u, sizeof(double) * nv);
            memcpy(self->sv_s, s, sizeof(double) * nv);
            for (int t = 0; t < self->ntask; t++) {
                memcpy(self->e[t], e_out[t], sizeof(double) * self->task[t].m);
                memcpy(self->s0[t], s0_out[t], sizeof(double) * self->task[t].m);
            }
            self->sv_valid = 1;
        }
        if (code) goto done;
    }

    /* ---- inverse dynamics (3.2), residuals, state */
    saturated = tail(self, M, v0, vsmc, bias, u, tau, tau_req, res_out, res_int, q0d, iu, dprev, sigint);
done:
    release(&B);
    if (code) {
        for (int k = 0; k < NOUT_MAX; k++) Py_XDECREF(outs[k]);
        return PyLong_FromLong(code);
    }
    return result(self, outs, saturated);
fail:
    release(&B);
    for (int k = 0; k < NOUT_MAX; k++) Py_XDECREF(outs[k]);
    return NULL;
}

/* bind_qp(A, bu, bl): the lifted hierarchy's arrays (lexqp.LiftedLayout), filled by a step whose
 * limit row fails; A C-contiguous float64 (rows >= qp_rows, cols >= nv), bu and bl of A's rows */
static PyObject *Kernel_bind_qp(Kernel *self, PyObject *args) {
    PyObject *A, *bu, *bl;
    if (!PyArg_ParseTuple(args, "OOO", &A, &bu, &bl)) return NULL;
    const int need = qp_rows(self);
    if (!PyArray_Check(A) || PyArray_NDIM((PyArrayObject *)A) != 2 || PyArray_TYPE((PyArrayObject *)A) != NPY_DOUBLE ||
        !PyArray_IS_C_CONTIGUOUS((PyArrayObject *)A) || !PyArray_ISWRITEABLE((PyArrayObject *)A) ||
        PyArray_DIM((PyArrayObject *)A, 0) < need || PyArray_DIM((PyArrayObject *)A, 1) < self->nv) {
        PyErr_Format(PyExc_ValueError, "native kernel bind_qp: A must be a writable C-contiguous float64 matrix of "
                     ">= %d rows and >= %d columns", need, self->nv);
        return NULL;
    }
    const npy_intp m = PyArray_DIM((PyArrayObject *)A, 0);
    PyObject *v[2] = {bu, bl};
    for (int k = 0; k < 2; k++)
        if (!PyArray_Check(v[k]) || PyArray_NDIM((PyArrayObject *)v[k]) != 1 ||
            PyArray_TYPE((PyArrayObject *)v[k]) != NPY_DOUBLE || !PyArray_IS_C_CONTIGUOUS((PyArrayObject *)v[k]) ||
            !PyArray_ISWRITEABLE((PyArrayObject *)v[k]) || PyArray_DIM((PyArrayObject *)v[k], 0) != m) {
            PyErr_SetString(PyExc_ValueError, "native kernel bind_qp: bu and bl must be writable float64 vectors of A's rows");
            return NULL;
        }
    Py_INCREF(A);
    Py_INCREF(bu);
    Py_INCREF(bl);
    Py_XDECREF(self->qpA);
    Py_XDECREF(self->qpbu);
    Py_XDECREF(self->qpbl);
    self->qpA = A;
    self->qpbu = bu;
    self->qpbl = bl;
    self->qp_cols = (int)PyArray_DIM((PyArrayObject *)A, 1);
    self->qp_rows = need;
    self->sv_valid = 0;
    Py_RETURN_NONE;
}

/*
 * finish(v_0, qdot0, int_u, <per task: res_int>[, delta_prev, <per task: Sigma_i integral>]):
 * completes the last step, whose limit row failed, with the v_0 of the lifted hierarchy: the
 * same result tuple as step, state committed (the task manifold's arguments as in step).
 */
static PyObject *Kernel_finish(Kernel *self, PyObject *const *args, Py_ssize_t nargs) {
    const int nv = self->nv, nt = self->ntask;
    if (!self->sv_valid) {
        PyErr_SetString(PyExc_RuntimeError, "native kernel finish: no step waiting for its v_0");
        return NULL;
    }
    const int want = 3 + nt + (self->tman ? 1 + nt : 0);
    if (nargs != want) {
        PyErr_Format(PyExc_TypeError, "native kernel finish: expected %d arguments, got %zd", want, nargs);
        return NULL;
    }
    Bufs B;
    B.n = 0;
    PyObject *outs[NOUT_MAX] = {NULL};
    double *vin, *q0d, *iu, *res_int[MAXT], *res_out[MAXT];
    if (!(vin = get(&B, args[0], nv, 0, "v0")) || !(q0d = get(&B, args[1], nv, 1, "qdot_0")) ||
        !(iu = get(&B, args[2], nv, 1, "integral")))
        return NULL;
    for (int t = 0; t < nt; t++)
        if (!(res_int[t] = get(&B, args[3 + t], self->task[t].m, 1, "residual integral"))) return NULL;
    double *dprev = NULL, *sigint[MAXT] = {NULL};
    if (self->tman) {
        if (!(dprev = get(&B, args[3 + nt], nv, 1, "delta_prev"))) return NULL;
        for (int t = 0; t < nt; t++)
            if (!(sigint[t] = get(&B, args[4 + nt + t], self->task[t].m, 1, "task manifold integral"))) return NULL;
    }
    const int nout = 5 + 3 * nt + (self->tman ? nt : 0);
    for (int k = 0; k < nout; k++) {
        outs[k] = new_vector(k < 5 ? nv : k < 5 + 3 * nt ? self->task[(k - 5) / 3].m : self->task[k - 5 - 3 * nt].m);
        if (!outs[k]) {
            for (int q = 0; q < nout; q++) Py_XDECREF(outs[q]);
            return NULL;
        }
    }
#define OUT(k) ((double *)PyArray_DATA((PyArrayObject *)outs[k]))
    double *tau = OUT(0), *tau_req = OUT(1), *v0 = OUT(2);
    memcpy(v0, vin, sizeof(double) * nv);
    memcpy(OUT(3), self->sv_vsmc, sizeof(double) * nv);
    memcpy(OUT(4), self->sv_s, sizeof(double) * nv);
    for (int t = 0; t < nt; t++) {
        res_out[t] = OUT(5 + 3 * t);
        memcpy(OUT(6 + 3 * t), self->e[t], sizeof(double) * self->task[t].m);
        memcpy(OUT(7 + 3 * t), self->s0[t], sizeof(double) * self->task[t].m);
        if (self->tman) memcpy(OUT(5 + 3 * nt + t), self->sigu[t], sizeof(double) * self->task[t].m);
    }
#undef OUT
    int saturated = tail(self, self->sv_M, v0, self->sv_vsmc, self->sv_bias, self->sv_u, tau, tau_req, res_out,
                         res_int, q0d, iu, dprev, sigint);
    self->sv_valid = 0;
    return result(self, outs, saturated);
}

static PyObject *Kernel_qp_rows(Kernel *self, void *c) {
    (void)c;
    return PyLong_FromLong(qp_rows(self));
}

static PyMethodDef Kernel_methods[] = {
    {"step", (PyCFunction)(void (*)(void))Kernel_step, METH_FASTCALL, "One fused closed-form tick; see the module doc."},
    {"bind_qp", (PyCFunction)Kernel_bind_qp, METH_VARARGS, "Bind the lifted hierarchy's arrays (lexqp.py)."},
    {"finish", (PyCFunction)(void (*)(void))Kernel_finish, METH_FASTCALL, "Complete the last step from a v_0."},
    {NULL, NULL, 0, NULL}};

static PyObject *Kernel_out_len(Kernel *self, void *c) {
    (void)c;
    return PyLong_FromLong(self->out_len); }
static PyGetSetDef Kernel_getset[] = {{"out_len", (getter)Kernel_out_len, NULL, "length of the out buffer", NULL},
                                      {"qp_rows", (getter)Kernel_qp_rows, NULL, "x rows of the lifted hierarchy", NULL},
                                      {NULL}};

static PyTypeObject KernelType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "teleop.common.control.mpsmc._kernel.Kernel",
    .tp_basicsize = sizeof(Kernel),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Kernel_init,
    .tp_dealloc = (destructor)Kernel_dealloc,
    .tp_methods = Kernel_methods,
    .tp_getset = Kernel_getset,
    .tp_doc = "Compiled closed-form MPSMC tick (see native.py).",
};

static struct PyModuleDef moddef = {PyModuleDef_HEAD_INIT, "_kernel", "Compiled MPSMC closed-form tick.", -1, NULL, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__kernel(void) {
    /* dgesdd from scipy.linalg.cython_lapack (the LAPACK that scipy.linalg.lapack.dgesdd wraps) */
    PyObject *lapack = PyImport_ImportModule("scipy.linalg.cython_lapack");
    if (!lapack) return NULL;
    PyObject *capi = PyObject_GetAttrString(lapack, "__pyx_capi__");
    Py_DECREF(lapack);
    if (!capi) return NULL;
    PyObject *cap = PyDict_GetItemString(capi, "dgesdd");
    if (!cap) {
        Py_DECREF(capi);
        PyErr_SetString(PyExc_ImportError, "scipy.linalg.cython_lapack has no dgesdd");
        return NULL;
    }
    dgesdd_ = (dgesdd_t)PyCapsule_GetPointer(cap, PyCapsule_GetName(cap));
    Py_DECREF(capi);
    if (!dgesdd_) return NULL;
    import_array();
    if (PyType_Ready(&KernelType) < 0) return NULL;
    PyObject *m = PyModule_Create(&moddef);
    if (!m) return NULL;
    Py_INCREF(&KernelType);
    if (PyModule_AddObject(m, "Kernel", (PyObject *)&KernelType) < 0) {
        Py_DECREF(&KernelType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
