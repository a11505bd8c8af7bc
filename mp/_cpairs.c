/* Cholesky factors of grouped trajectory marginals, fused in one pass per batch element.
 *
 * For weights w ~ N(mu, L L^T) (DoF-major, D DoFs x W weights) and basis rows r_a at the
 * selected points, the covariance of the values at the points a, b of one group is
 *
 *     C[(d, a), (e, b)] = r_a^T Sigma_de r_b + var [(d, a) == (e, b)],   Sigma = L L^T,
 *
 * computed here as G_ab = M_a M_b^T with M_a[d, :] = (I (x) r_a)^T L (rows of L mixed by the
 * basis), then factored C = F F^T. Everything runs in float64 from L in float32 or float64.
 *
 * Why hand-written: PyTorch factors a batch of small matrices with one LAPACK call per matrix
 * (~1.5 us each for 14 x 14, so 37 ms for TCE's 24 pairs x 1024 episodes, more than the
 * whole contraction), and neither PyTorch nor NumPy/SciPy offers a batched small Cholesky on
 * the CPU. numba was tried: its loops over 8-24 lanes were not vectorised (2-4x slower than
 * this). Here the groups of one element are the SIMD lanes of the factorisation, and the
 * basis-mixed rows M stay in cache for all the groups that share a point.
 *
 * The Python side (mp/_pair_kernel.py) checks shapes, dtypes and contiguity and hands over
 * PyTorch's OpenMP runtime; the entry points release the GIL.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

typedef double v8 __attribute__((vector_size(64)));
typedef float v8f __attribute__((vector_size(32)));
typedef long long v8i __attribute__((vector_size(64)));
static const v8 ONES = {1, 1, 1, 1, 1, 1, 1, 1};

#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__)
#define CLONES __attribute__((target_clones("avx512f", "avx2", "default")))
#else
#define CLONES
#endif

#define ALIGN 64

static void *zalloc(size_t bytes)
{
    size_t size = (bytes + ALIGN - 1) / ALIGN * ALIGN;
    void *p = aligned_alloc(ALIGN, size ? size : ALIGN);
    if (p) memset(p, 0, size ? size : ALIGN);
    return p;
}

/* Returns the number of non-positive (or NaN) pivots, or -1 when out of memory.
 *
 * L: [N, P, P] (float32 if l64 == 0, else float64), P = D W; only its lower triangle is read.
 * rows: [Nr, UQ, W] float64, the basis rows of the UQ distinct (point, derivative) pairs;
 *       Nr = N (per element) when rows_per_elem, else 1.
 * pairs: [NP, 2] int64, the (x, y) row ids of the Gram blocks G_xy computed per element.
 * lut: [S, QK, QK] int64; lut[s, i, j] = 2 * block + t: C entry ((d, i), (e, j)) of group s is
 *      G_block[d, e] (t == 0) or G_block[e, d] (t == 1).
 * out: [N, S, n, n] (float32 if o64 == 0, else float64), n = D QK; written for b in [lo, hi).
 *
 * Eight batch elements are processed at once, one per SIMD lane: every step below is the
 * same for all of them, so each scalar operation of the algorithm is one vector operation.
 */
CLONES
static int64_t pair_factors(const void *L, int l64, const double *rows, int rows_per_elem,
                            const int64_t *pairs, const int64_t *lut, double var, void *out, int o64,
                            int64_t D, int64_t W, int64_t UQ, int64_t S, int64_t QK, int64_t NP,
                            int64_t lo, int64_t hi)
{
    const int64_t P = D * W, n = D * QK;
    const int64_t PP = (P + 3) / 4 * 4;         /* rows of Lv and M padded with zeros to whole blocks of 4 */
    v8 *Lv = zalloc(sizeof(v8) * P * PP);       /* [i][j], lower triangle of L, zero above */
    v8 *R = zalloc(sizeof(v8) * UQ * W);        /* [uq][k] basis rows per lane */
    v8 *M = zalloc(sizeof(v8) * UQ * D * PP);   /* [uq][d][p] = sum_k r[uq][k] L[dW + k][p] */
    v8 *G = zalloc(sizeof(v8) * NP * D * D);    /* [block][d][e] = M[x][d] . M[y][e] */
    v8 *C = zalloc(sizeof(v8) * n * n);         /* [i][j] one group's covariance, then factor */
    int64_t bad = 0;
    if (!Lv || !R || !M || !G || !C) {
        bad = -1;
        goto done;
    }
    for (int64_t b0 = lo; b0 < hi; b0 += 8) {
        const int64_t lanes = hi - b0 < 8 ? hi - b0 : 8;  /* padding lanes repeat the last element */
        /* 1. L in float64, lane v = element b0 + v: eight sequential row reads per store */
        int64_t el[8];
        for (int64_t v = 0; v < 8; ++v) el[v] = b0 + (v < lanes ? v : lanes - 1);
        for (int64_t i = 0; i < P; ++i) {
            v8 *dst = Lv + i * PP;
            if (l64) {
                const double *src[8];
                for (int64_t v = 0; v < 8; ++v) src[v] = (const double *)L + (el[v] * P + i) * P;
                for (int64_t j = 0; j <= i; ++j)
                    dst[j] = (v8){src[0][j], src[1][j], src[2][j], src[3][j], src[4][j], src[5][j], src[6][j], src[7][j]};
            } else {
                const float *src[8];
                for (int64_t v = 0; v < 8; ++v) src[v] = (const float *)L + (el[v] * P + i) * P;
                for (int64_t j = 0; j <= i; ++j)
                    dst[j] = (v8){src[0][j], src[1][j], src[2][j], src[3][j], src[4][j], src[5][j], src[6][j], src[7][j]};
            }
        }
        if (rows_per_elem || b0 == lo)
            for (int64_t v = 0; v < 8; ++v) {
                const double *rb = rows + (rows_per_elem ? el[v] * UQ * W : 0);
                for (int64_t x = 0; x < UQ * W; ++x) ((double *)(R + x))[v] = rb[x];
            }
        /* 2. M[uq][d][p] for p < (d+1)W (L[dW + k][p] = 0 beyond, so rounding the range up to
         *    a block of four computes zeros). The points are the inner loop, so the W x 4 block
         *    of L they all mix stays in L1; four p at a time keep four FMA chains in flight. */
        for (int64_t d = 0; d < D; ++d) {
            const int64_t pe = ((d + 1) * W + 3) / 4 * 4;
            for (int64_t p = 0; p < pe; p += 4)
                for (int64_t uq = 0; uq < UQ; ++uq) {
                    const v8 *r = R + uq * W;
                    v8 a0 = {0}, a1 = {0}, a2 = {0}, a3 = {0};
                    for (int64_t k = 0; k < W; ++k) {
                        const v8 *l = Lv + (d * W + k) * PP + p;
                        a0 += r[k] * l[0];
                        a1 += r[k] * l[1];
                        a2 += r[k] * l[2];
                        a3 += r[k] * l[3];
                    }
                    v8 *m = M + (uq * D + d) * PP + p;
                    m[0] = a0;
                    m[1] = a1;
                    m[2] = a2;
                    m[3] = a3;
                }
        }
        /* 3. G_xy[d][e] = sum_{p < (min(d, e) + 1) W} M[x][d][p] M[y][e][p]. Blocks come sorted
         *    by x, so M[x] (D P vectors) stays in L1 across them; for each row e of M[y], four
         *    rows d of M[x] at a time (one load of y for four FMAs; a block of four runs to the
         *    longest of its four ranges, over zeros beyond the shorter ones). x == y: d >= e
         *    only, mirrored. */
        for (int64_t blk = 0; blk < NP; ++blk) {
            const v8 *Mx = M + pairs[2 * blk] * D * PP;
            const v8 *My = M + pairs[2 * blk + 1] * D * PP;
            v8 *g = G + blk * D * D;
            const int sym = pairs[2 * blk] == pairs[2 * blk + 1];
            for (int64_t e = 0; e < D; ++e) {
                const v8 *y = My + e * PP;
                int64_t d = sym ? e : 0;
                for (; d + 4 <= D; d += 4) {
                    const int64_t pe = ((d + 3 < e ? d + 3 : e) + 1) * W;
                    const v8 *x0 = Mx + d * PP, *x1 = x0 + PP, *x2 = x1 + PP, *x3 = x2 + PP;
                    v8 a0 = {0}, a1 = {0}, a2 = {0}, a3 = {0};
                    for (int64_t p = 0; p < pe; ++p) {
                        const v8 yp = y[p];
                        a0 += x0[p] * yp;
                        a1 += x1[p] * yp;
                        a2 += x2[p] * yp;
                        a3 += x3[p] * yp;
                    }
                    g[d * D + e] = a0;
                    g[(d + 1) * D + e] = a1;
                    g[(d + 2) * D + e] = a2;
                    g[(d + 3) * D + e] = a3;
                }
                for (; d < D; ++d) {
                    const v8 *x = Mx + d * PP;
                    const int64_t pe = ((d < e ? d : e) + 1) * W;
                    v8 a0 = {0}, a1 = {0};
                    int64_t p = 0;
                    for (; p + 2 <= pe; p += 2) {
                        a0 += x[p] * y[p];
                        a1 += x[p + 1] * y[p + 1];
                    }
                    for (; p < pe; ++p) a0 += x[p] * y[p];
                    g[d * D + e] = a0 + a1;
                }
            }
            if (sym)
                for (int64_t d = 0; d < D; ++d)
                    for (int64_t e = d + 1; e < D; ++e) g[d * D + e] = g[e * D + d];
        }
        for (int64_t s = 0; s < S; ++s) {
            /* 4. C[i][j] for j <= i, i = d QK + a, j = e QK + c */
            const int64_t *ls = lut + s * QK * QK;
            for (int64_t d = 0; d < D; ++d)
                for (int64_t a = 0; a < QK; ++a) {
                    const int64_t i = d * QK + a;
                    for (int64_t e = 0; e <= d; ++e) {
                        const int64_t cend = e == d ? a + 1 : QK;
                        for (int64_t c = 0; c < cend; ++c) {
                            const int64_t code = ls[a * QK + c];
                            const v8 *g = G + (code >> 1) * D * D;
                            C[i * n + e * QK + c] = (code & 1) ? g[e * D + d] : g[d * D + e];
                        }
                    }
                    C[i * n + i] += var;
                }
            /* 5. right-looking Cholesky in place */
            for (int64_t j = 0; j < n; ++j) {
                v8 x = C[j * n + j];
                for (int64_t v = 0; v < lanes; ++v) bad += !(x[v] > 0.0);
                const v8i pos = x > 0.0;  /* lanes of -1 (true) or 0; NaN compares false */
                x = (v8)(((v8i)x & pos) | ((v8i)ONES & ~pos));  /* bad pivots -> 1, to go on */
                for (int64_t v = 0; v < 8; ++v) x[v] = sqrt(x[v]);
                C[j * n + j] = x;
                const v8 inv = 1.0 / x;
                for (int64_t i = j + 1; i < n; ++i) C[i * n + j] *= inv;
                for (int64_t i = j + 1; i < n; ++i) {
                    const v8 cij = C[i * n + j];
                    v8 *ci = C + i * n;
                    const v8 *cj = C + j;
                    for (int64_t k = j + 1; k <= i; ++k) ci[k] -= cij * cj[k * n];
                }
            }
            /* 6. out[b][s], row-major, zero above the diagonal */
            if (o64) {
                double *o[8];
                for (int64_t v = 0; v < lanes; ++v) o[v] = (double *)out + ((b0 + v) * S + s) * n * n;
                for (int64_t i = 0; i < n; ++i)
                    for (int64_t j = 0; j < n; ++j) {
                        const v8 c = j <= i ? C[i * n + j] : (v8){0};
                        for (int64_t v = 0; v < lanes; ++v) o[v][i * n + j] = c[v];
                    }
            } else if (lanes == 8) {
                float *o = (float *)out + (b0 * S + s) * n * n;
                const int64_t st = S * n * n;  /* from one element's factor to the next's */
                for (int64_t v = 0; v < 8; ++v) memset(o + v * st, 0, sizeof(float) * n * n);
                for (int64_t i = 0; i < n; ++i)
                    for (int64_t j = 0; j <= i; ++j) {
                        const v8f c = __builtin_convertvector(C[i * n + j], v8f);
                        float *q = o + i * n + j;
                        q[0] = c[0];
                        q[st] = c[1];
                        q[2 * st] = c[2];
                        q[3 * st] = c[3];
                        q[4 * st] = c[4];
                        q[5 * st] = c[5];
                        q[6 * st] = c[6];
                        q[7 * st] = c[7];
                    }
            } else {
                float *o[8];
                for (int64_t v = 0; v < lanes; ++v) o[v] = (float *)out + ((b0 + v) * S + s) * n * n;
                for (int64_t i = 0; i < n; ++i)
                    for (int64_t j = 0; j < n; ++j) {
                        const v8f c = j <= i ? __builtin_convertvector(C[i * n + j], v8f) : (v8f){0};
                        for (int64_t v = 0; v < lanes; ++v) o[v][i * n + j] = c[v];
                    }
            }
        }
    }
done:
    free(Lv);
    free(R);
    free(M);
    free(G);
    free(C);
    return bad;
}

/* One pass over L [N, P, P] for b in [lo, hi): the number of NaN/inf entries, the largest
 * |entry| of the strict upper triangle and the smallest diagonal entry (what
 * check_scale_tril in mp/distribution.py needs; PyTorch takes three passes and a copy). */
/* NaN/inf probe (x - x is NaN exactly for NaN and inf), max |strict upper| (entries times a
 * 0/1 mask of the strict upper triangle), min diagonal: in the factor's own precision and in
 * loops over whole matrices, which vectorise */
#define CHECK_TRIL(T, ABS)                                                                       \
    {                                                                                            \
        T *mask = zalloc(sizeof(T) * P * P);                                                     \
        if (!mask) return -1;                                                                    \
        for (int64_t i = 0; i < P; ++i)                                                          \
            for (int64_t j = i + 1; j < P; ++j) mask[i * P + j] = 1;                             \
        for (int64_t b = lo; b < hi; ++b) {                                                      \
            const T *m = (const T *)L + b * P * P;                                               \
            T probe = 0, mx = 0;                                                                 \
            _Pragma("omp simd reduction(+ : probe) reduction(max : mx)")                         \
            for (int64_t j = 0; j < P * P; ++j) {                                                \
                probe += m[j] - m[j];                                                            \
                const T a = ABS(m[j]) * mask[j];                                                 \
                mx = mx > a ? mx : a;                                                            \
            }                                                                                    \
            nan_probe += probe;                                                                  \
            if (mx > up) up = mx;                                                                \
            for (int64_t i = 0; i < P; ++i)                                                      \
                if (m[i * P + i] < dmin) dmin = m[i * P + i];                                    \
        }                                                                                        \
        free(mask);                                                                              \
    }

CLONES
static int check_tril(const void *L, int l64, int64_t P, int64_t lo, int64_t hi, int64_t *nonfinite,
                      double *upper, double *diag)
{
    double nan_probe = 0.0, up = 0.0, dmin = INFINITY;
    if (l64)
        CHECK_TRIL(double, fabs)
    else
        CHECK_TRIL(float, fabsf)
    int64_t bad = 0;
    if (nan_probe != 0.0 || isnan(nan_probe))  /* rare: count exactly */
        for (int64_t b = lo; b < hi; ++b)
            for (int64_t j = 0; j < P * P; ++j)
                bad += !isfinite(l64 ? ((const double *)L)[b * P * P + j] : ((const float *)L)[b * P * P + j]);
    *nonfinite = bad;
    *upper = up;
    *diag = dmin;
    return 0;
}

/* ------------------------------------------------------------------ threads
 * Work is split over the threads of the OpenMP runtime PyTorch already loaded (libgomp's
 * GOMP_parallel ABI, looked up by mp/_pair_kernel.py), so that it runs on PyTorch's own
 * intra-op threads: a second pool of threads would compete for the cores with PyTorch's,
 * which spin for milliseconds after every parallel op (1.5x slower here). Without a
 * runtime (set_openmp not called) the Python side splits the work over its own threads. */
typedef void (*gomp_parallel_fn)(void (*)(void *), void *, unsigned, unsigned);
typedef int (*omp_int_fn)(void);
static gomp_parallel_fn gomp_parallel = NULL;
static omp_int_fn omp_thread_num = NULL, omp_num_threads = NULL;

static PyObject *py_set_openmp(PyObject *self, PyObject *args)
{
    unsigned long long par, num, tid;
    if (!PyArg_ParseTuple(args, "KKK", &par, &num, &tid)) return NULL;
    gomp_parallel = (gomp_parallel_fn)(uintptr_t)par;
    omp_num_threads = (omp_int_fn)(uintptr_t)num;
    omp_thread_num = (omp_int_fn)(uintptr_t)tid;
    Py_RETURN_NONE;
}

#define MAX_THREADS 256

struct pair_job {
    const void *L; int l64; const double *rows; int rows_per_elem; const int64_t *pairs, *lut; double var;
    void *out; int o64; int64_t D, W, UQ, S, QK, NP, lo, hi;
    int64_t bad[MAX_THREADS];
    int used;
};

static void pair_worker(void *p)
{
    struct pair_job *j = p;
    const int64_t t = omp_thread_num(), nt = omp_num_threads();
    if (t == 0) j->used = (int)nt;
    const int64_t groups = (j->hi - j->lo + 7) / 8;  /* whole lane groups per thread */
    const int64_t lo = j->lo + 8 * (groups * t / nt), hi = j->lo + 8 * (groups * (t + 1) / nt);
    j->bad[t] = pair_factors(j->L, j->l64, j->rows, j->rows_per_elem, j->pairs, j->lut, j->var, j->out, j->o64,
                             j->D, j->W, j->UQ, j->S, j->QK, j->NP, lo, hi < j->hi ? hi : j->hi);
}

struct check_job {
    const void *L; int l64; int64_t P, lo, hi;
    int64_t nonfinite[MAX_THREADS]; double upper[MAX_THREADS], diag[MAX_THREADS]; int err[MAX_THREADS];
    int used;
};

static void check_worker(void *p)
{
    struct check_job *j = p;
    const int64_t t = omp_thread_num(), nt = omp_num_threads();
    if (t == 0) j->used = (int)nt;
    const int64_t n = j->hi - j->lo;
    j->err[t] = check_tril(j->L, j->l64, j->P, j->lo + n * t / nt, j->lo + n * (t + 1) / nt, &j->nonfinite[t],
                           &j->upper[t], &j->diag[t]);
}

static PyObject *py_check_tril(PyObject *self, PyObject *args)
{
    unsigned long long L;
    int l64, threads;
    long long P, lo, hi;
    if (!PyArg_ParseTuple(args, "KpLLLi", &L, &l64, &P, &lo, &hi, &threads)) return NULL;
    int64_t nonfinite = 0;
    double upper = 0.0, diag = INFINITY;
    int err = 0;
    if (threads > MAX_THREADS) threads = MAX_THREADS;
    if (gomp_parallel && threads > 1) {
        struct check_job *j = calloc(1, sizeof(struct check_job));
        if (!j) return PyErr_NoMemory();
        j->L = (const void *)(uintptr_t)L; j->l64 = l64; j->P = P; j->lo = lo; j->hi = hi;
        Py_BEGIN_ALLOW_THREADS
        gomp_parallel(check_worker, j, (unsigned)threads, 0);
        Py_END_ALLOW_THREADS
        for (int t = 0; t < j->used; ++t) {
            nonfinite += j->nonfinite[t];
            if (j->upper[t] > upper) upper = j->upper[t];
            if (j->diag[t] < diag) diag = j->diag[t];
            err |= j->err[t];
        }
        free(j);
    } else {
        Py_BEGIN_ALLOW_THREADS
        err = check_tril((const void *)(uintptr_t)L, l64, P, lo, hi, &nonfinite, &upper, &diag);
        Py_END_ALLOW_THREADS
    }
    if (err) return PyErr_NoMemory();
    return Py_BuildValue("Ldd", (long long)nonfinite, upper, diag);
}

static PyObject *py_pair_factors(PyObject *self, PyObject *args)
{
    unsigned long long L, rows, pairs, lut, out;
    int l64, rows_per_elem, o64, threads;
    double var;
    long long D, W, UQ, S, QK, NP, lo, hi;
    if (!PyArg_ParseTuple(args, "KpKpKKdKpLLLLLLLLi", &L, &l64, &rows, &rows_per_elem, &pairs, &lut, &var, &out,
                          &o64, &D, &W, &UQ, &S, &QK, &NP, &lo, &hi, &threads))
        return NULL;
    int64_t bad = 0;
    if (threads > MAX_THREADS) threads = MAX_THREADS;
    if (gomp_parallel && threads > 1 && hi - lo > 8) {
        struct pair_job *j = calloc(1, sizeof(struct pair_job));
        if (!j) return PyErr_NoMemory();
        *j = (struct pair_job){(const void *)(uintptr_t)L, l64, (const double *)(uintptr_t)rows, rows_per_elem,
                               (const int64_t *)(uintptr_t)pairs, (const int64_t *)(uintptr_t)lut, var,
                               (void *)(uintptr_t)out, o64, D, W, UQ, S, QK, NP, lo, hi, {0}, 0};
        Py_BEGIN_ALLOW_THREADS
        gomp_parallel(pair_worker, j, (unsigned)threads, 0);
        Py_END_ALLOW_THREADS
        for (int t = 0; t < j->used; ++t) {
            if (j->bad[t] < 0) bad = -1;
            if (bad >= 0) bad += j->bad[t];
        }
        free(j);
    } else {
        Py_BEGIN_ALLOW_THREADS
        bad = pair_factors((const void *)(uintptr_t)L, l64, (const double *)(uintptr_t)rows, rows_per_elem,
                           (const int64_t *)(uintptr_t)pairs, (const int64_t *)(uintptr_t)lut, var,
                           (void *)(uintptr_t)out, o64, D, W, UQ, S, QK, NP, lo, hi);
        Py_END_ALLOW_THREADS
    }
    if (bad < 0) return PyErr_NoMemory();
    return PyLong_FromLongLong(bad);
}

static PyMethodDef methods[] = {
    {"set_openmp", py_set_openmp, METH_VARARGS,
     "set_openmp(GOMP_parallel, omp_get_num_threads, omp_get_thread_num): addresses in the loaded runtime."},
    {"check_tril", py_check_tril, METH_VARARGS,
     "check_tril(L, l64, P, lo, hi, threads) -> (NaN/inf count, max |strict upper|, min diagonal)."},
    {"pair_factors", py_pair_factors, METH_VARARGS,
     "pair_factors(L, l64, rows, rows_per_elem, pairs, lut, var, out, o64, D, W, UQ, S, QK, NP, lo, hi, threads) -> "
     "number of non-positive pivots. Raw pointers; see mp/_pair_kernel.py."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_cpairs", NULL, -1, methods};

PyMODINIT_FUNC PyInit__cpairs(void) { return PyModule_Create(&module); }
