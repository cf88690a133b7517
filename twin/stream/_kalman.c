/*
 * twin.stream._kalman: the estimator's Kalman equations on one half of the state, compiled.
 *
 * The same equations as the numpy code of twin/stream/estimator.py (its module docstring gives
 * the model), written out for a bank of M <= 2 models of one 6-D half, so that one fused
 * measurement costs a few Python calls instead of a few dozen numpy ones. Each function works
 * in place on float64 C-contiguous buffers (numpy arrays):
 *
 *   x  (M, 6)    the models' means
 *   P  (M, 6, 6) their covariances
 *   mu (M,)      their probabilities
 *
 * block 0 is translation [p, v] (p' = v, v' = w_a), block 1 rotation [e, w] (e' = W(e) w,
 * w' = w_alpha), ZYX Euler angles with yaw (row 2) wrapped to (-pi, pi].
 *
 *   predict(block, x, P, mu, psd, dt, max_step, onset_per_s, end_per_s) -> None
 *       IMM mixing through the two-state Markov chain, then n equal steps of at most max_step:
 *       x = x + f(x) h (midpoint rule for the angles), P = F P F' + G Qb G'.
 *   innovate(block, x, P, rows, z, r, ws, H, pred, R) -> min over models of NIS
 *       y = z - h(x), S = H P H' + R, NIS = y' S^-1 y and the log-likelihoods, kept in the
 *       workspace ws (WORKSPACE doubles) for update. H, pred, R None: H selects the rows of
 *       the block named by the tuple rows, pred = H x, R = diag(r); else (a late measurement)
 *       H (M, k, 6), pred (M, k), R (M, k, k) as given.
 *   update(block, x, P, mu, ws) -> NIS of the update, sum_j mu_j NIS_j
 *       x = x + K y, P = (I - K H) P (I - K H)' + K R K' (Joseph form, symmetrised),
 *       K = P H' S^-1, and mu_j = mu_j L_j / sum_i mu_i L_i (floored at 1e-9).
 *   combine(x_tr, P_tr, mu_tr, x_rot, P_rot, mu_rot, out_x, out_P) -> None
 *       each half's moment-matched mixture with weights mu into its rows of out_x (12,) and
 *       its diagonal block of out_P (12, 12) (the rest of out_P is left as it is: zero).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

#define N 6
#define NN 36
#define MAX_MODELS 2
#define YAW 2
#define MIN_COS_PITCH 1e-3
#define MAX_SUBSTEPS 100
#define MIN_MODE_PROBABILITY 1e-9
#define LOG_2PI 1.8378770664093453
/* workspace: [k, then per model: y (6), S^-1 (36), H (36), R (36), nis, loglik] */
#define WS_MODEL (N + NN + NN + NN + 2)
#define WORKSPACE (1 + MAX_MODELS * WS_MODEL)

/* -- buffers ---------------------------------------------------------------------------- */

typedef struct {
    Py_buffer view[8];
    int n;
} Buffers;

static void release(Buffers *b)
{
    for (int i = 0; i < b->n; i++)
        PyBuffer_Release(&b->view[i]);
    b->n = 0;
}

/* The float64 C-contiguous buffer of o, of `count` values (-1: any); NULL with an error set. */
static double *get(Buffers *b, PyObject *o, Py_ssize_t count, int writable, const char *name)
{
    if (b->n >= (int)(sizeof b->view / sizeof b->view[0])) {
        PyErr_SetString(PyExc_SystemError, "_kalman: too many buffers in one call");
        return NULL;
    }
    Py_buffer *v = &b->view[b->n];
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(o, v, flags) < 0)
        return NULL;
    b->n++;
    if (v->itemsize != 8 || v->format == NULL || strcmp(v->format, "d") != 0 ||
        (count >= 0 && v->len != count * 8)) {
        PyErr_Format(PyExc_ValueError, "%s: expected %zd float64 values in a C-contiguous array",
                     name, count);
        return NULL;
    }
    return (double *)v->buf;
}

/* -- scalar helpers, as in the numpy code ------------------------------------------------ */

static double safe_cos(double theta)
{
    double c = cos(theta);
    return fabs(c) >= MIN_COS_PITCH ? c : copysign(MIN_COS_PITCH, c);
}

/* a wrapped to (-pi, pi]: pi - (pi - a) mod 2 pi, with Python's float modulo */
static double wrap(double a)
{
    const double two_pi = 2.0 * M_PI;
    double m = fmod(M_PI - a, two_pi);
    if (m != 0.0) {
        if (m < 0.0)
            m += two_pi;
    } else {
        m = 0.0;
    }
    return M_PI - m;
}

static void floor_mu(double *mu, int m)
{
    double total = 0.0;
    for (int j = 0; j < m; j++) {
        if (mu[j] < MIN_MODE_PROBABILITY)
            mu[j] = MIN_MODE_PROBABILITY;
        total += mu[j];
    }
    for (int j = 0; j < m; j++)
        mu[j] /= total;
}

/* C (a x c) = A (a x b) B (b x c), row-major */
static void mul(const double *A, const double *B, double *C, int a, int b, int c)
{
    for (int i = 0; i < a; i++)
        for (int j = 0; j < c; j++) {
            double s = 0.0;
            for (int l = 0; l < b; l++)
                s += A[i * b + l] * B[l * c + j];
            C[i * c + j] = s;
        }
}

/* C (a x c) = A (a x b) B' with B (c x b) */
static void mul_bt(const double *A, const double *B, double *C, int a, int b, int c)
{
    for (int i = 0; i < a; i++)
        for (int j = 0; j < c; j++) {
            double s = 0.0;
            for (int l = 0; l < b; l++)
                s += A[i * b + l] * B[j * b + l];
            C[i * c + j] = s;
        }
}

/* P (6 x 6) = F P F' + Q */
static void propagate(double *P, const double *F, const double *Q)
{
    double FP[NN];
    mul(F, P, FP, N, N, N);
    mul_bt(FP, F, P, N, N, N);
    for (int i = 0; i < NN; i++)
        P[i] += Q[i];
}

/* S^-1 (k x k) by Gauss-Jordan elimination with partial pivoting, and log |det S|; -1 when S is
 * singular. S is overwritten. */
static int invert(double *S, double *S_inv, int k, double *logdet)
{
    double ld = 0.0;
    for (int i = 0; i < k * k; i++)
        S_inv[i] = 0.0;
    for (int i = 0; i < k; i++)
        S_inv[i * k + i] = 1.0;
    for (int c = 0; c < k; c++) {
        int piv = c;
        for (int i = c + 1; i < k; i++)
            if (fabs(S[i * k + c]) > fabs(S[piv * k + c]))
                piv = i;
        double d = S[piv * k + c];
        if (d == 0.0 || !isfinite(d))
            return -1;
        if (piv != c)
            for (int j = 0; j < k; j++) {
                double t = S[c * k + j];
                S[c * k + j] = S[piv * k + j];
                S[piv * k + j] = t;
                t = S_inv[c * k + j];
                S_inv[c * k + j] = S_inv[piv * k + j];
                S_inv[piv * k + j] = t;
            }
        ld += log(fabs(d));
        for (int j = 0; j < k; j++) {
            S[c * k + j] /= d;
            S_inv[c * k + j] /= d;
        }
        for (int i = 0; i < k; i++) {
            if (i == c)
                continue;
            double f = S[i * k + c];
            if (f == 0.0)
                continue;
            for (int j = 0; j < k; j++) {
                S[i * k + j] -= f * S[c * k + j];
                S_inv[i * k + j] -= f * S_inv[c * k + j];
            }
        }
    }
    *logdet = ld;
    return 0;
}

/* Qb (6 x 6) of a double integrator per axis over h: [[q h^3/3, q h^2/2], [q h^2/2, q h]] */
static void white_noise(const double *psd, double h, double *Qb)
{
    memset(Qb, 0, sizeof(double) * NN);
    double h2 = pow(h, 2.0), h3 = pow(h, 3.0);
    for (int i = 0; i < 3; i++) {
        double q = psd[i];
        Qb[i * N + i] = q * h3 / 3.0;
        Qb[i * N + i + 3] = Qb[(i + 3) * N + i] = q * h2 / 2.0;
        Qb[(i + 3) * N + i + 3] = q * h;
    }
}

/* One step of h of a rotation model [roll, pitch, yaw, p, q, r]: F = I + A(x) h and
 * G = blockdiag(W(e), I) at the old mean, then the new mean (midpoint rule, yaw wrapped). */
static void rotation_step(double *x, double h, double *F, double *G)
{
    double e0 = x[0], e1 = x[1], e2 = x[2], p = x[3], q = x[4], r = x[5];
    double sphi = sin(e0), cphi = cos(e0);
    double cth = safe_cos(e1);
    double tth = sin(e1) / cth;
    double qs_rc = q * sphi + r * cphi, qc_rs = q * cphi - r * sphi;
    /* W(e) = [[1, s t, c t], [0, c, -s], [0, s / cth, c / cth]] */
    double w01 = sphi * tth, w02 = cphi * tth, w21 = sphi / cth, w22 = cphi / cth;
    memset(F, 0, sizeof(double) * NN);
    memset(G, 0, sizeof(double) * NN);
    double rowF[3][N] = {
        {1.0 + qc_rs * tth * h, qs_rc / (cth * cth) * h, 0.0, h, w01 * h, w02 * h},
        {-qs_rc * h, 1.0, 0.0, 0.0, cphi * h, -sphi * h},
        {qc_rs / cth * h, qs_rc * tth / cth * h, 1.0, 0.0, w21 * h, w22 * h},
    };
    double rowG[3][3] = {{1.0, w01, w02}, {0.0, cphi, -sphi}, {0.0, w21, w22}};
    for (int i = 0; i < 3; i++) {
        memcpy(F + i * N, rowF[i], sizeof(double) * N);
        memcpy(G + i * N, rowG[i], sizeof(double) * 3);
        F[(i + 3) * N + i + 3] = G[(i + 3) * N + i + 3] = 1.0;
    }
    /* e_mid = e + W(e) w h / 2; e = e + W(e_mid) w h */
    double m0 = e0 + 0.5 * h * (p + w01 * q + w02 * r);
    double m1 = e1 + 0.5 * h * (cphi * q - sphi * r);
    double sm = sin(m0), cm = cos(m0);
    double cthm = safe_cos(m1);
    double tthm = sin(m1) / cthm;
    x[2] = wrap(e2 + h * (sm / cthm * q + cm / cthm * r));
    x[0] = e0 + h * (p + sm * tthm * q + cm * tthm * r);
    x[1] = e1 + h * (cm * q - sm * r);
}

/* x_j = x0 + w1 d, P_j = w0 P0 + w1 P1 + w0 w1 d d' with d = x1 - x0 (yaw wrapped) */
static void mixture(int rot, const double *x, const double *P, double w0, double w1,
                    double *xj, double *Pj)
{
    double d[N];
    for (int i = 0; i < N; i++)
        d[i] = x[N + i] - x[i];
    if (rot)
        d[YAW] = wrap(d[YAW]);
    for (int i = 0; i < N; i++)
        xj[i] = x[i] + w1 * d[i];
    if (rot)
        xj[YAW] = wrap(xj[YAW]);
    double w01 = w0 * w1;
    for (int i = 0; i < N; i++)
        for (int l = 0; l < N; l++)
            Pj[i * N + l] = w0 * P[i * N + l] + w1 * P[NN + i * N + l] + w01 * (d[i] * d[l]);
}

/* -- argument parsing ---------------------------------------------------------------------- */

static int models_of(Buffers *b, PyObject *xo, PyObject *Po, PyObject *muo, double **x,
                     double **P, double **mu, int writable)
{
    *mu = get(b, muo, -1, writable, "mu");
    if (*mu == NULL)
        return -1;
    Py_ssize_t m = b->view[b->n - 1].len / 8;
    if (m < 1 || m > MAX_MODELS) {
        PyErr_SetString(PyExc_ValueError, "mu: expected 1 or 2 models");
        return -1;
    }
    *x = get(b, xo, m * N, writable, "x");
    if (*x == NULL)
        return -1;
    *P = get(b, Po, m * NN, writable, "P");
    if (*P == NULL)
        return -1;
    return (int)m;
}

/* x (M, 6) and P (M, 6, 6), read-only; M from x */
static int means_of(Buffers *b, PyObject *xo, PyObject *Po, double **x, double **P)
{
    *x = get(b, xo, -1, 0, "x");
    if (*x == NULL)
        return -1;
    Py_ssize_t len = b->view[b->n - 1].len / 8, m = len / N;
    if (m < 1 || m > MAX_MODELS || m * N != len) {
        PyErr_SetString(PyExc_ValueError, "x: expected 1 or 2 models of 6 rows");
        return -1;
    }
    *P = get(b, Po, m * NN, 0, "P");
    return *P == NULL ? -1 : (int)m;
}

static int check_nargs(Py_ssize_t nargs, Py_ssize_t want, const char *name)
{
    if (nargs != want) {
        PyErr_Format(PyExc_TypeError, "%s() takes %zd arguments (%zd given)", name, want, nargs);
        return -1;
    }
    return 0;
}

/* -- predict ---------------------------------------------------------------------------- */

static PyObject *predict(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (check_nargs(nargs, 9, "predict") < 0)
        return NULL;
    int rot = PyObject_IsTrue(args[0]);
    double dt = PyFloat_AsDouble(args[5]), max_step = PyFloat_AsDouble(args[6]);
    double onset = PyFloat_AsDouble(args[7]), end = PyFloat_AsDouble(args[8]);
    if (rot < 0 || PyErr_Occurred())
        return NULL;
    Buffers b = {.n = 0};
    double *x, *P, *mu;
    int m = models_of(&b, args[1], args[2], args[3], &x, &P, &mu, 1);
    double *psd = m < 0 ? NULL : get(&b, args[4], m * 3, 0, "psd");
    if (psd == NULL) {
        release(&b);
        return NULL;
    }
    if (dt > 0.0) {
        if (m == 2) {
            /* T_ij = p(j | i); c_j = sum_i T_ij mu_i; model j starts from the mixture with
             * weights w_ij = T_ij mu_i / c_j */
            double a = -expm1(-onset * dt), e = -expm1(-end * dt);
            double T[2][2] = {{1.0 - a, a}, {e, 1.0 - e}};
            double mu0 = mu[0], mu1 = mu[1];
            double c[2] = {mu0 * T[0][0] + mu1 * T[1][0], mu0 * T[0][1] + mu1 * T[1][1]};
            double xs[2 * N], Ps[2 * NN];
            for (int j = 0; j < 2; j++)
                mixture(rot, x, P, T[0][j] * mu0 / c[j], T[1][j] * mu1 / c[j], xs + j * N,
                        Ps + j * NN);
            memcpy(x, xs, sizeof xs);
            memcpy(P, Ps, sizeof Ps);
            mu[0] = c[0];
            mu[1] = c[1];
        }
        int n = (int)ceil(dt / max_step - 1e-9);
        n = n < 1 ? 1 : (n > MAX_SUBSTEPS ? MAX_SUBSTEPS : n);
        double h = dt / n;
        for (int j = 0; j < m; j++) {
            double Qb[NN], F[NN], G[NN], GQ[NN], Q[NN];
            double *xj = x + j * N, *Pj = P + j * NN;
            white_noise(psd + 3 * j, h, Qb);
            if (!rot) {
                memset(F, 0, sizeof F);
                for (int i = 0; i < N; i++)
                    F[i * N + i] = 1.0;
                for (int i = 0; i < 3; i++)
                    F[i * N + i + 3] = h; /* p' = v */
            }
            for (int s = 0; s < n; s++) {
                if (rot) {
                    rotation_step(xj, h, F, G); /* x = x + f(x) h; F, G at the old x */
                    mul(G, Qb, GQ, N, N, N);
                    mul_bt(GQ, G, Q, N, N, N); /* Q = G Qb G' */
                    propagate(Pj, F, Q);
                } else {
                    propagate(Pj, F, Qb);
                    for (int i = 0; i < 3; i++)
                        xj[i] = xj[i] + xj[i + 3] * h; /* p = p + v h */
                }
            }
        }
        floor_mu(mu, m);
    }
    release(&b);
    Py_RETURN_NONE;
}

/* -- innovate ------------------------------------------------------------------------------ */

static PyObject *innovate(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (check_nargs(nargs, 10, "innovate") < 0)
        return NULL;
    int rot = PyObject_IsTrue(args[0]);
    if (rot < 0)
        return NULL;
    PyObject *rows = args[3];
    if (!PyTuple_Check(rows) || PyTuple_GET_SIZE(rows) < 1 || PyTuple_GET_SIZE(rows) > N) {
        PyErr_SetString(PyExc_ValueError, "rows: expected a tuple of 1 to 6 row indices");
        return NULL;
    }
    int k = (int)PyTuple_GET_SIZE(rows);
    int idx[N], yaw = -1;
    for (int i = 0; i < k; i++) {
        long v = PyLong_AsLong(PyTuple_GET_ITEM(rows, i));
        if (v == -1 && PyErr_Occurred())
            return NULL;
        if (v < 0 || v >= N) {
            PyErr_SetString(PyExc_ValueError, "rows: indices must lie in 0..5");
            return NULL;
        }
        idx[i] = (int)v;
        if (rot && v == YAW)
            yaw = i;
    }
    Buffers b = {.n = 0};
    double *x, *P, *z = NULL, *r = NULL, *ws = NULL, *H = NULL, *pred = NULL, *R = NULL;
    int m = means_of(&b, args[1], args[2], &x, &P);
    PyObject *result = NULL;
    if (m < 0)
        goto done;
    if ((z = get(&b, args[4], k, 0, "z")) == NULL || (r = get(&b, args[5], k, 0, "r")) == NULL ||
        (ws = get(&b, args[6], WORKSPACE, 1, "ws")) == NULL)
        goto done;
    int general = args[7] != Py_None;
    if (general && ((H = get(&b, args[7], m * k * N, 0, "H")) == NULL ||
                    (pred = get(&b, args[8], m * k, 0, "pred")) == NULL ||
                    (R = get(&b, args[9], m * k * k, 0, "R")) == NULL))
        goto done;
    ws[0] = k;
    double best = INFINITY;
    for (int j = 0; j < m; j++) {
        double *w = ws + 1 + j * WS_MODEL;
        double *y = w, *S_inv = w + N, *Hj = w + N + NN, *Rj = w + N + 2 * NN;
        const double *xj = x + j * N, *Pj = P + j * NN;
        if (general) {
            memcpy(Hj, H + j * k * N, sizeof(double) * k * N);
            memcpy(Rj, R + j * k * k, sizeof(double) * k * k);
            for (int i = 0; i < k; i++)
                y[i] = z[i] - pred[j * k + i]; /* y = z - h(x) */
        } else {
            memset(Hj, 0, sizeof(double) * k * N);
            memset(Rj, 0, sizeof(double) * k * k);
            for (int i = 0; i < k; i++) {
                Hj[i * N + idx[i]] = 1.0;
                Rj[i * k + i] = r[i];
                y[i] = z[i] - xj[idx[i]];
            }
        }
        if (yaw >= 0)
            y[yaw] = wrap(y[yaw]);
        double PHt[N * N], S[NN], logdet;
        mul_bt(Pj, Hj, PHt, N, N, k); /* P H' (6 x k) */
        mul(Hj, PHt, S, k, N, k);     /* S = H P H' + R */
        for (int i = 0; i < k * k; i++)
            S[i] += Rj[i];
        if (invert(S, S_inv, k, &logdet) < 0) {
            PyErr_SetString(PyExc_ArithmeticError, "singular innovation covariance");
            goto done;
        }
        double nis = 0.0; /* NIS = y' S^-1 y */
        for (int i = 0; i < k; i++) {
            double s = 0.0;
            for (int l = 0; l < k; l++)
                s += S_inv[i * k + l] * y[l];
            nis += y[i] * s;
        }
        w[N + 3 * NN] = nis;
        w[N + 3 * NN + 1] = -0.5 * (nis + logdet + k * LOG_2PI);
        if (nis < best)
            best = nis;
    }
    result = PyFloat_FromDouble(best);
done:
    release(&b);
    return result;
}

/* -- update -------------------------------------------------------------------------------- */

static PyObject *update(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (check_nargs(nargs, 5, "update") < 0)
        return NULL;
    int rot = PyObject_IsTrue(args[0]);
    if (rot < 0)
        return NULL;
    Buffers b = {.n = 0};
    double *x, *P, *mu, *ws = NULL;
    int m = models_of(&b, args[1], args[2], args[3], &x, &P, &mu, 1);
    if (m < 0 || (ws = get(&b, args[4], WORKSPACE, 0, "ws")) == NULL) {
        release(&b);
        return NULL;
    }
    int k = (int)ws[0];
    if (k < 1 || k > N) {
        release(&b);
        PyErr_SetString(PyExc_ValueError, "ws: no innovation in the workspace");
        return NULL;
    }
    double logw[MAX_MODELS], top = -INFINITY;
    for (int j = 0; j < m; j++) {
        const double *w = ws + 1 + j * WS_MODEL;
        const double *y = w, *S_inv = w + N, *Hj = w + N + NN, *Rj = w + N + 2 * NN;
        double *xj = x + j * N, *Pj = P + j * NN;
        double PHt[N * N], K[N * N], KH[NN], KR[N * N], T[NN], Pn[NN];
        mul_bt(Pj, Hj, PHt, N, N, k);  /* P H' */
        mul(PHt, S_inv, K, N, k, k);   /* K = P H' S^-1 */
        for (int i = 0; i < N; i++) {  /* x = x + K y */
            double s = 0.0;
            for (int l = 0; l < k; l++)
                s += K[i * k + l] * y[l];
            xj[i] += s;
        }
        if (rot)
            xj[YAW] = wrap(xj[YAW]);
        mul(K, Hj, KH, N, k, N); /* I - K H */
        for (int i = 0; i < NN; i++)
            KH[i] = (i % (N + 1) == 0 ? 1.0 : 0.0) - KH[i];
        mul(KH, Pj, T, N, N, N);
        mul_bt(T, KH, Pn, N, N, N); /* (I - K H) P (I - K H)' */
        mul(K, Rj, KR, N, k, k);
        mul_bt(KR, K, T, N, k, N); /* K R K' */
        for (int i = 0; i < N; i++)
            for (int l = 0; l < N; l++)
                Pj[i * N + l] = Pn[i * N + l] + T[i * N + l];
        for (int i = 0; i < N; i++) /* symmetrise */
            for (int l = i + 1; l < N; l++) {
                double s = 0.5 * (Pj[i * N + l] + Pj[l * N + i]);
                Pj[i * N + l] = Pj[l * N + i] = s;
            }
        logw[j] = log(mu[j]) + w[N + 3 * NN + 1];
        if (logw[j] > top)
            top = logw[j];
    }
    /* mu_j = mu_j L_j / sum_i mu_i L_i, in logarithms; NIS = sum_j mu_j NIS_j */
    double total = 0.0, nis = 0.0;
    for (int j = 0; j < m; j++) {
        logw[j] = exp(logw[j] - top);
        total += logw[j];
    }
    for (int j = 0; j < m; j++) {
        mu[j] = logw[j] / total;
        nis += mu[j] * ws[1 + j * WS_MODEL + N + 3 * NN];
    }
    floor_mu(mu, m);
    ws[0] = 0; /* used */
    release(&b);
    return PyFloat_FromDouble(nis);
}

/* -- combine ------------------------------------------------------------------------------- */

/* one half's mixture with weights mu into rows row0..row0+5 of out_x (12,), out_P (12, 12) */
static void combine_half(int rot, int m, const double *x, const double *P, const double *mu,
                         double *ox, double *oP, int row0)
{
    double xm[N], Pm[NN];
    if (m == 1) {
        memcpy(xm, x, sizeof xm);
        memcpy(Pm, P, sizeof Pm);
    } else {
        mixture(rot, x, P, mu[0], mu[1], xm, Pm);
    }
    for (int i = 0; i < N; i++) {
        ox[row0 + i] = xm[i];
        memcpy(oP + (row0 + i) * 12 + row0, Pm + i * N, sizeof(double) * N);
    }
}

static PyObject *combine(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (check_nargs(nargs, 8, "combine") < 0)
        return NULL;
    Buffers b = {.n = 0};
    double *xt, *Pt, *mut, *xr, *Pr, *mur, *ox = NULL, *oP = NULL;
    int mt = models_of(&b, args[0], args[1], args[2], &xt, &Pt, &mut, 0);
    int mr = mt < 0 ? -1 : models_of(&b, args[3], args[4], args[5], &xr, &Pr, &mur, 0);
    if (mr < 0 || (ox = get(&b, args[6], 12, 1, "out_x")) == NULL ||
        (oP = get(&b, args[7], 144, 1, "out_P")) == NULL) {
        release(&b);
        return NULL;
    }
    combine_half(0, mt, xt, Pt, mut, ox, oP, 0);
    combine_half(1, mr, xr, Pr, mur, ox, oP, N);
    release(&b);
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"predict", (PyCFunction)(void (*)(void))predict, METH_FASTCALL,
     "predict(block, x, P, mu, psd, dt, max_step, onset_per_s, end_per_s): IMM prediction of "
     "one bank over dt s, in place."},
    {"innovate", (PyCFunction)(void (*)(void))innovate, METH_FASTCALL,
     "innovate(block, x, P, rows, z, r, ws, H, pred, R) -> min NIS: a measurement against "
     "each model, kept in ws for update."},
    {"update", (PyCFunction)(void (*)(void))update, METH_FASTCALL,
     "update(block, x, P, mu, ws) -> NIS: the Kalman update of every model and of mu, in "
     "place."},
    {"combine", (PyCFunction)(void (*)(void))combine, METH_FASTCALL,
     "combine(x_tr, P_tr, mu_tr, x_rot, P_rot, mu_rot, out_x, out_P): both halves' mixtures "
     "into the 12-D estimate."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_kalman",
    "The estimator's Kalman equations on one half of the state, compiled (see _kalman.c).", -1,
    methods,
};

PyMODINIT_FUNC PyInit__kalman(void)
{
    PyObject *mod = PyModule_Create(&module);
    if (mod != NULL && PyModule_AddIntConstant(mod, "WORKSPACE", WORKSPACE) < 0) {
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
