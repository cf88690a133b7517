/*
 * twin.operator._resmlp: the ResMLP operator's forward for one initial state, compiled.
 *
 * The same network as the numpy path of twin/operator/fast_operator.py (``_export_resmlp``):
 * the residual stream is carried halved, with one extra constant column so that every bias
 * rides in its layer's matrix, and each SiLU is silu(2 y) = 2 y sigmoid(2 y). At batch 1 the
 * numpy path spends half its time in a few dozen small ufunc calls; here one call runs the
 * whole network, each layer as the accumulation y += a_i W[i, :] over the rows of a matrix
 * stored (in, out), rows padded to a multiple of 8 floats, a tile of 64 columns at a time so
 * that the sums stay in vector registers.
 *
 *   resmlp(packed, width, blocks, n_out, x, out) -> None
 *       packed: float32 (C-contiguous), the layers one after the other, each (rows, stride)
 *               with stride = round_up(columns, 8) and zeros in the padding:
 *                 lift   (12, round_up(width, 8))        x0 -> halved stream (with the bias
 *                 bias   (1, round_up(width, 8))          and the constant column)
 *                 per block: fc1, fc2 (width, round_up(width, 8))
 *                 out    (width, round_up(n_out, 8))
 *               width counts the constant column (the network's width + 1).
 *       x:      float32 (12,), the initial state in state units (the normalisation is folded
 *               into the lifting layer).
 *       out:    float32 (n_out,), written: the scaled offsets D, row-major (points, 12).
 *
 *   sample(band, start, d, x0, out) -> None
 *       The sampled trajectory of one state, out = x0 + B[:, 1:] D, where each row of the
 *       cubic B-spline's design matrix has at most BAND = 4 non-zero entries (de Boor's local
 *       support): band float64 (samples, 4), the entries of B[m, 1:] in columns start[m] ..
 *       start[m] + 3 (every other entry of the row zero); start int32 (samples,), each in
 *       [0, points - 4]; d float32 (points, 12) the offsets as resmlp writes them; x0
 *       float64 (12,); out float64 (samples, 12), written (summed in float64: 4 terms per
 *       value instead of the dense product's points).
 *
 *   STRIDE_ALIGN: the padding unit (8); BAND: the non-zeros of a design row (4).
 *
 * exp is computed by range reduction (x = k ln 2 + r, |r| <= ln 2 / 2) and a degree-7 Taylor
 * polynomial for e^r (truncation below 6e-9 relative, under float32's half ulp), so the result
 * agrees with the numpy path to float32 rounding.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <string.h>

#define STATE 12
#define STRIDE_ALIGN 8
#define BAND 4 /* a cubic B-spline sample depends on 4 control points */
#define MAX_WIDTH 8192

#if defined(__GNUC__) && !defined(__clang__) && (defined(__x86_64__) || defined(_M_X64)) && \
    __GNUC__ >= 11 && defined(__linux__)
/* One build for every x86-64: an AVX2/FMA clone chosen at load time where the CPU has them. */
#define KERNEL __attribute__((target_clones("arch=x86-64-v3", "default")))
#else
#define KERNEL
#endif
#if defined(__GNUC__) && !defined(__clang__)
/* The clamp below vectorises only where the compiler may treat it as a min/max (no NaN
 * semantics); a NaN input still comes out NaN, through the numerator 2 y. */
#define FINITE __attribute__((optimize("finite-math-only")))
#else
#define FINITE
#endif

static Py_ssize_t round_up(Py_ssize_t n)
{
    return (n + STRIDE_ALIGN - 1) / STRIDE_ALIGN * STRIDE_ALIGN;
}

/* y[0:TILE] (+)= a (rows) W[:, 0:TILE] for one column tile: the accumulators stay in
 * registers while the rows stream past (TILE / 8 independent vector sums). */
#define TILE_KERNEL(TILE)                                                                     \
    static inline void tile_##TILE(const float *restrict a, const float *restrict w,         \
                                   Py_ssize_t rows, Py_ssize_t stride, float *restrict y,    \
                                   int accumulate)                                           \
    {                                                                                         \
        float acc[TILE];                                                                      \
        for (int k = 0; k < TILE; k++)                                                        \
            acc[k] = accumulate ? y[k] : 0.0f;                                                \
        for (Py_ssize_t i = 0; i < rows; i++) {                                               \
            const float ai = a[i];                                                            \
            const float *restrict wi = w + i * stride;                                        \
            for (int k = 0; k < TILE; k++)                                                    \
                acc[k] += ai * wi[k];                                                         \
        }                                                                                     \
        for (int k = 0; k < TILE; k++)                                                        \
            y[k] = acc[k];                                                                    \
    }
TILE_KERNEL(64)
TILE_KERNEL(8)

/* y (stride) = a (rows) W (rows, stride) [+ y when accumulate]; stride % 8 == 0. */
KERNEL static void accumulate_rows(const float *restrict a, const float *restrict w,
                                   Py_ssize_t rows, Py_ssize_t stride, float *restrict y,
                                   int accumulate)
{
    Py_ssize_t j = 0;
    for (; j + 64 <= stride; j += 64)
        tile_64(a, w + j, rows, stride, y + j, accumulate);
    for (; j < stride; j += 8)
        tile_8(a, w + j, rows, stride, y + j, accumulate);
}

/* out = silu(2 y) = 2 y / (1 + exp(-2 y)), element-wise over n values. */
FINITE KERNEL static void silu_half(const float *restrict y, float *restrict out, Py_ssize_t n)
{
    const float log2e = 1.44269504088896341f;
    const float ln2_hi = 0.693145751953125f; /* ln 2 split so that k ln2_hi is exact */
    const float ln2_lo = 1.428606765330187e-06f;
    const float magic = 12582912.0f; /* 1.5 * 2^23: adding and subtracting it rounds */
    for (Py_ssize_t j = 0; j < n; j++) {
        float z = -2.0f * y[j];
        z = __builtin_fmaxf(__builtin_fminf(z, 88.0f), -87.0f); /* e^z finite and normal */
        const float kf = (z * log2e + magic) - magic;
        const float r = (z - kf * ln2_hi) - kf * ln2_lo;
        float p = 1.0f / 5040.0f;
        p = p * r + 1.0f / 720.0f;
        p = p * r + 1.0f / 120.0f;
        p = p * r + 1.0f / 24.0f;
        p = p * r + 1.0f / 6.0f;
        p = p * r + 0.5f;
        p = p * r + 1.0f;
        p = p * r + 1.0f;
        const int32_t bits = ((int32_t)kf + 127) << 23;
        float scale;
        memcpy(&scale, &bits, sizeof scale);
        out[j] = 2.0f * y[j] / (1.0f + p * scale);
    }
}

static int get_typed(Py_buffer *v, PyObject *o, Py_ssize_t count, const char *format,
                     Py_ssize_t itemsize, int writable, const char *name)
{
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(o, v, flags) < 0)
        return -1;
    if (v->itemsize != itemsize || v->format == NULL || strcmp(v->format, format) != 0 ||
        v->len != count * itemsize) {
        PyErr_Format(PyExc_ValueError, "%s: expected %zd values of type '%s', C-contiguous",
                     name, count, format);
        PyBuffer_Release(v);
        return -1;
    }
    return 0;
}

static float *get(Py_buffer *v, PyObject *o, Py_ssize_t count, int writable, const char *name)
{
    return get_typed(v, o, count, "f", 4, writable, name) == 0 ? (float *)v->buf : NULL;
}

static PyObject *resmlp(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 6) {
        PyErr_SetString(PyExc_TypeError, "resmlp(packed, width, blocks, n_out, x, out)");
        return NULL;
    }
    const Py_ssize_t width = PyLong_AsSsize_t(args[1]);
    const Py_ssize_t blocks = PyLong_AsSsize_t(args[2]);
    const Py_ssize_t n_out = PyLong_AsSsize_t(args[3]);
    if (PyErr_Occurred())
        return NULL;
    if (width < 2 || width > MAX_WIDTH || blocks < 0 || n_out < 1 || n_out > 16 * MAX_WIDTH) {
        PyErr_SetString(PyExc_ValueError, "resmlp: width, blocks or n_out out of range");
        return NULL;
    }
    const Py_ssize_t sw = round_up(width), so = round_up(n_out);
    const Py_ssize_t total = (STATE + 1) * sw + 2 * blocks * width * sw + width * so;
    Py_buffer vp, vx, vo;
    const float *packed = get(&vp, args[0], total, 0, "packed");
    if (packed == NULL)
        return NULL;
    const float *x = get(&vx, args[4], STATE, 0, "x");
    if (x == NULL) {
        PyBuffer_Release(&vp);
        return NULL;
    }
    float *out = get(&vo, args[5], n_out, 1, "out");
    if (out == NULL) {
        PyBuffer_Release(&vp);
        PyBuffer_Release(&vx);
        return NULL;
    }
    float *scratch = PyMem_Malloc((size_t)(3 * sw + so) * sizeof(float));
    if (scratch == NULL) {
        PyBuffer_Release(&vp);
        PyBuffer_Release(&vx);
        PyBuffer_Release(&vo);
        return PyErr_NoMemory();
    }
    float *h = scratch, *a = scratch + sw, *u = scratch + 2 * sw, *d = scratch + 3 * sw;
    const float *w = packed;
    memcpy(h, w + STATE * sw, (size_t)sw * sizeof(float)); /* the bias row */
    accumulate_rows(x, w, STATE, sw, h, 1);
    w += (STATE + 1) * sw;
    for (Py_ssize_t b = 0; b < blocks; b++) {
        silu_half(h, a, width);
        accumulate_rows(a, w, width, sw, u, 0);
        w += width * sw;
        silu_half(u, a, width);
        accumulate_rows(a, w, width, sw, h, 1); /* the residual: h += fc2(...) */
        w += width * sw;
    }
    silu_half(h, a, width);
    accumulate_rows(a, w, width, so, d, 0);
    memcpy(out, d, (size_t)n_out * sizeof(float));
    PyMem_Free(scratch);
    PyBuffer_Release(&vp);
    PyBuffer_Release(&vx);
    PyBuffer_Release(&vo);
    Py_RETURN_NONE;
}

/* out[m, :] = x0 + sum_k band[m, k] d[start[m] + k, :], over the 12 components at once. */
KERNEL static void sample_band(const double *restrict band, const int32_t *restrict start,
                               const float *restrict d, const double *restrict x0,
                               Py_ssize_t n_samples, double *restrict out)
{
    for (Py_ssize_t m = 0; m < n_samples; m++) {
        const float *restrict rows = d + (Py_ssize_t)start[m] * STATE;
        const double *restrict b = band + m * BAND;
        double acc[STATE];
        for (int c = 0; c < STATE; c++)
            acc[c] = x0[c];
        for (int k = 0; k < BAND; k++)
            for (int c = 0; c < STATE; c++)
                acc[c] += b[k] * (double)rows[k * STATE + c];
        for (int c = 0; c < STATE; c++)
            out[m * STATE + c] = acc[c];
    }
}

static PyObject *sample(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError, "sample(band, start, d, x0, out)");
        return NULL;
    }
    Py_buffer vb, vs, vd, vx, vo;
    if (PyObject_GetBuffer(args[1], &vs, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0)
        return NULL;
    const Py_ssize_t n_samples = vs.len / 4;
    if (vs.itemsize != 4 || vs.format == NULL || strcmp(vs.format, "i") != 0 || n_samples < 1) {
        PyErr_SetString(PyExc_ValueError, "start: expected int32 values, C-contiguous");
        PyBuffer_Release(&vs);
        return NULL;
    }
    PyObject *err = NULL;
    int held = 0; /* buffers acquired after start's, released in reverse */
    if (get_typed(&vb, args[0], n_samples * BAND, "d", 8, 0, "band") == 0 && ++held &&
        PyObject_GetBuffer(args[2], &vd, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) == 0 && ++held &&
        get_typed(&vx, args[3], STATE, "d", 8, 0, "x0") == 0 && ++held &&
        get_typed(&vo, args[4], n_samples * STATE, "d", 8, 1, "out") == 0 && ++held) {
        const Py_ssize_t n_points = vd.len / (STATE * 4);
        const int32_t *start = vs.buf;
        if (vd.itemsize != 4 || vd.format == NULL || strcmp(vd.format, "f") != 0 ||
            vd.len != n_points * STATE * 4 || n_points < BAND) {
            err = PyExc_ValueError;
            PyErr_SetString(err, "d: expected (points >= 4, 12) float32 values, C-contiguous");
        }
        for (Py_ssize_t m = 0; err == NULL && m < n_samples; m++)
            if (start[m] < 0 || start[m] > n_points - BAND) {
                err = PyExc_ValueError;
                PyErr_Format(err, "start[%zd] = %d leaves the %zd offsets", m, (int)start[m],
                             n_points);
            }
        if (err == NULL)
            sample_band(vb.buf, start, vd.buf, vx.buf, n_samples, vo.buf);
    } else {
        err = PyExc_ValueError;
    }
    if (held >= 4)
        PyBuffer_Release(&vo);
    if (held >= 3)
        PyBuffer_Release(&vx);
    if (held >= 2)
        PyBuffer_Release(&vd);
    if (held >= 1)
        PyBuffer_Release(&vb);
    PyBuffer_Release(&vs);
    if (err != NULL)
        return NULL;
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"resmlp", (PyCFunction)(void (*)(void))resmlp, METH_FASTCALL,
     "resmlp(packed, width, blocks, n_out, x, out): the ResMLP forward for one state."},
    {"sample", (PyCFunction)(void (*)(void))sample, METH_FASTCALL,
     "sample(band, start, d, x0, out): out = x0 + B D for one state, B banded."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_resmlp",
    "The ResMLP operator's forward for one initial state (twin/operator/_resmlp.c).", -1,
    methods,
};

PyMODINIT_FUNC PyInit__resmlp(void)
{
    PyObject *m = PyModule_Create(&module);
    if (m != NULL && (PyModule_AddIntConstant(m, "STRIDE_ALIGN", STRIDE_ALIGN) < 0 ||
                      PyModule_AddIntConstant(m, "BAND", BAND) < 0)) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
