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
 *   sample(design_t, n_points, d, x0, out) -> None
 *       The sampled trajectory of one state, out = x0 + B[:, 1:] D: design_t float32
 *       (n_points, round_up(samples, 8)), the design matrix's columns 2..l transposed and
 *       padded; d float32 (n_points, 12) the offsets as resmlp writes them; x0 float64 (12,);
 *       out float64 (samples, 12), written (the offsets summed in float32, x0 added in
 *       float64, as the numpy path does).
 *
 *   STRIDE_ALIGN: the padding unit (8).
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

static float *get(Py_buffer *v, PyObject *o, Py_ssize_t count, int writable, const char *name)
{
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(o, v, flags) < 0)
        return NULL;
    if (v->itemsize != 4 || v->format == NULL || strcmp(v->format, "f") != 0 ||
        (count >= 0 && v->len != count * 4)) {
        PyErr_Format(PyExc_ValueError, "%s: expected %zd float32 values in a C-contiguous array",
                     name, count);
        PyBuffer_Release(v);
        return NULL;
    }
    return (float *)v->buf;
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

static PyObject *sample(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError, "sample(design_t, n_points, d, x0, out)");
        return NULL;
    }
    const Py_ssize_t n_points = PyLong_AsSsize_t(args[1]);
    if (PyErr_Occurred())
        return NULL;
    Py_buffer vb, vd, vx, vo;
    if (PyObject_GetBuffer(args[3], &vx, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0)
        return NULL;
    if (vx.itemsize != 8 || strcmp(vx.format, "d") != 0 || vx.len != STATE * 8 ||
        PyObject_GetBuffer(args[4], &vo, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_WRITABLE) < 0) {
        PyBuffer_Release(&vx);
        if (!PyErr_Occurred())
            PyErr_SetString(PyExc_ValueError, "x0: expected 12 float64 values");
        return NULL;
    }
    const Py_ssize_t n_samples = vo.len / (STATE * 8);
    const Py_ssize_t stride = round_up(n_samples);
    const float *bt = NULL, *d = NULL;
    if (vo.itemsize != 8 || strcmp(vo.format, "d") != 0 || vo.len != n_samples * STATE * 8 ||
        n_points < 1 || n_samples < 1) {
        PyErr_SetString(PyExc_ValueError, "out: expected (samples, 12) float64 values");
    } else if ((bt = get(&vb, args[0], n_points * stride, 0, "design_t")) != NULL) {
        d = get(&vd, args[2], n_points * STATE, 0, "d");
        if (d == NULL)
            PyBuffer_Release(&vb);
    }
    if (d == NULL) {
        PyBuffer_Release(&vx);
        PyBuffer_Release(&vo);
        return NULL;
    }
    float *scratch = PyMem_Malloc((size_t)(n_points + stride) * sizeof(float));
    if (scratch != NULL) {
        const double *x0 = vx.buf;
        double *out = vo.buf;
        float *a = scratch, *y = scratch + n_points;
        for (int c = 0; c < STATE; c++) {
            for (Py_ssize_t k = 0; k < n_points; k++)
                a[k] = d[k * STATE + c];
            accumulate_rows(a, bt, n_points, stride, y, 0);
            for (Py_ssize_t m = 0; m < n_samples; m++)
                out[m * STATE + c] = x0[c] + (double)y[m];
        }
        PyMem_Free(scratch);
    }
    PyBuffer_Release(&vb);
    PyBuffer_Release(&vd);
    PyBuffer_Release(&vx);
    PyBuffer_Release(&vo);
    return scratch == NULL ? PyErr_NoMemory() : (Py_INCREF(Py_None), Py_None);
}

static PyMethodDef methods[] = {
    {"resmlp", (PyCFunction)(void (*)(void))resmlp, METH_FASTCALL,
     "resmlp(packed, width, blocks, n_out, x, out): the ResMLP forward for one state."},
    {"sample", (PyCFunction)(void (*)(void))sample, METH_FASTCALL,
     "sample(design_t, n_points, d, x0, out): out = x0 + B D for one state."},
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
    if (m != NULL && PyModule_AddIntConstant(m, "STRIDE_ALIGN", STRIDE_ALIGN) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
