/* Numeric node-block LDLᵀ of solver.linsolve in C with short vectors (the compiled alternative to
 * solver/_ldl_numba.py::factor_rows; the same algorithm, the same arguments but two padded work arrays).
 *
 * Why C: the factorization spends its time in one update, Y[m] -= L[q] (D_c L[k, c]ᵀ), a 3 x 3 block
 * times a 3 x 3 block, 31,000 times per 9 x 9 GA tangent. numba compiles it to 27 scalar multiply-adds
 * (its SLP vectorizer is off by default, numba#8852); here each row of Y[m] is one 4-wide vector
 * (padded with a zero), so the update is 9 vector multiply-adds. GCC's vector extensions keep the
 * source portable; on x86-64 the function is compiled for AVX-512, AVX2 and the baseline and the
 * loader picks the best at run time (target_clones), so a build runs on any x86-64 machine.
 *
 * Storage as in _ldl_numba.py (row-major 3 x 3 blocks): Ab (nA, 3, 3), Lx (nL, 3, 3), Dinv (n, 3, 3);
 * the work rows Y and a copy of the inverse pivots D4 are (n, 3, 4), the fourth column zero.
 * The module is loaded with ctypes (solver/linsolve.py); PyInit__ldl_c only makes it importable.
 */
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

typedef double v4 __attribute__((vector_size(32)));
/* unaligned, may alias the double arrays: plain vector loads and stores, no memcpy through the stack */
typedef double v4u __attribute__((vector_size(32), aligned(8), may_alias));
#define LD(p) (*(const v4u *)(p))
#define ST(p, v) (*(v4u *)(p) = (v))

#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__) && __GNUC__ >= 12
#define CLONES __attribute__((target_clones("arch=x86-64-v4", "arch=x86-64-v3", "default")))
#else
#define CLONES
#endif

/* Rows k0 .. k1 - 1 of the factorization (nxt initialised to Lp[:-1] before the first call; see
 * _ldl_numba.factor_rows: rows of disjoint elimination subtrees may run at once on their own Y, mark,
 * yidx, ebuf). out (3,) receives sigma, dmax, pd. Returns -1, or the row whose pivot block is exactly
 * singular or not finite (Y and mark are then left dirty). */
CLONES
int64_t snag_ldl_factor_rows(int64_t k0, int64_t k1, const int64_t *Ap, const int64_t *Ai, const double *Ab,
                             const int64_t *Lp, const int64_t *etree, int64_t *Li, double *Lx, double *Dinv,
                             double *Y, int64_t *mark, int64_t *yidx, int64_t *ebuf, int64_t *nxt,
                             double *D4, double *out)
{
    double sigma = INFINITY, dmax = 0.0;
    int pd = 1;
    for (int64_t k = k0; k < k1; k++) {
        int64_t nnzY = 0;
        v4 K0 = {0.0, 0.0, 0.0, 0.0}, K1 = K0, K2 = K0; /* the rows of the pivot block D_k */
        for (int64_t p = Ap[k]; p < Ap[k + 1]; p++) {
            int64_t b = Ai[p];
            const double *a = Ab + 9 * p;
            if (b == k) {
                K0 = (v4){a[0], a[1], a[2], 0.0};
                K1 = (v4){a[3], a[4], a[5], 0.0};
                K2 = (v4){a[6], a[7], a[8], 0.0};
                continue;
            }
            double *yb = Y + 12 * b;
            /* whole-vector stores: a later vector load of a row written by scalar stores stalls */
            ST(yb, ((v4){a[0], a[1], a[2], 0.0}));
            ST(yb + 4, ((v4){a[3], a[4], a[5], 0.0}));
            ST(yb + 8, ((v4){a[6], a[7], a[8], 0.0}));
            if (mark[b] == 0) {
                /* climb the elimination tree to the first marked node: that path, reversed, is the next
                 * stretch of the topological order of the reach */
                mark[b] = 1;
                ebuf[0] = b;
                int64_t nE = 1, nx = etree[b];
                while (nx != -1 && nx < k) {
                    if (mark[nx] == 1)
                        break;
                    mark[nx] = 1;
                    ebuf[nE++] = nx;
                    nx = etree[nx];
                }
                while (nE > 0)
                    yidx[nnzY++] = ebuf[--nE];
            }
        }
        for (int64_t ii = nnzY - 1; ii >= 0; ii--) {
            int64_t c = yidx[ii];
            double *yc = Y + 12 * c;
            /* y = D_c L[k, c]ᵀ is final: push it into the rows below c, then L[k, c] = yᵀ D_c⁻¹ */
            v4 y0 = LD(yc), y1 = LD(yc + 4), y2 = LD(yc + 8);
            for (int64_t q = Lp[c]; q < nxt[c]; q++) {
                double *ym = Y + 12 * Li[q];
                const double *l = Lx + 9 * q;
                ST(ym, LD(ym) - (l[0] * y0 + l[1] * y1 + l[2] * y2));
                ST(ym + 4, LD(ym + 4) - (l[3] * y0 + l[4] * y1 + l[5] * y2));
                ST(ym + 8, LD(ym + 8) - (l[6] * y0 + l[7] * y1 + l[8] * y2));
            }
            int64_t t = nxt[c];
            Li[t] = k;
            const double *d4 = D4 + 12 * c;
            v4 e0 = LD(d4), e1 = LD(d4 + 4), e2 = LD(d4 + 8);
            v4 L0 = yc[0] * e0 + yc[4] * e1 + yc[8] * e2;
            v4 L1 = yc[1] * e0 + yc[5] * e1 + yc[9] * e2;
            v4 L2 = yc[2] * e0 + yc[6] * e1 + yc[10] * e2;
            double *lt = Lx + 9 * t; /* (scalar stores: a vector store would spill into the next block) */
            lt[0] = L0[0], lt[1] = L0[1], lt[2] = L0[2];
            lt[3] = L1[0], lt[4] = L1[1], lt[5] = L1[2];
            lt[6] = L2[0], lt[7] = L2[1], lt[8] = L2[2];
            K0 -= L0[0] * y0 + L0[1] * y1 + L0[2] * y2;
            K1 -= L1[0] * y0 + L1[1] * y1 + L1[2] * y2;
            K2 -= L2[0] * y0 + L2[1] * y1 + L2[2] * y2;
            nxt[c] = t + 1;
            v4 z = {0.0, 0.0, 0.0, 0.0};
            ST(yc, z);
            ST(yc + 4, z);
            ST(yc + 8, z);
            mark[c] = 0;
        }
        /* 3 x 3 pivot block: inverse by cofactors (no pivoting inside: it is inverted whole) */
        double a = K0[0], b_ = K0[1], c_ = K0[2], d = K1[0], e = K1[1], f = K1[2], g = K2[0], h = K2[1], i_ = K2[2];
        double C00 = e * i_ - f * h, C01 = f * g - d * i_, C02 = d * h - e * g;
        double det = a * C00 + b_ * C01 + c_ * C02;
        if (det == 0.0 || !isfinite(det)) {
            out[0] = 0.0, out[1] = 0.0, out[2] = 0.0;
            return k;
        }
        double Dk[9] = {a, b_, c_, d, e, f, g, h, i_}, fro = 0.0;
        for (int r = 0; r < 9; r++) {
            fro += Dk[r] * Dk[r];
            if (fabs(Dk[r]) > dmax)
                dmax = fabs(Dk[r]);
        }
        if (fabs(det) / fro < sigma)
            sigma = fabs(det) / fro;
        if (!(a > 0.0 && a * e - b_ * d > 0.0 && det > 0.0))
            pd = 0;
        double inv = 1.0 / det, *D = Dinv + 9 * k, *q4 = D4 + 12 * k;
        D[0] = C00 * inv, D[1] = (c_ * h - b_ * i_) * inv, D[2] = (b_ * f - c_ * e) * inv;
        D[3] = C01 * inv, D[4] = (a * i_ - c_ * g) * inv, D[5] = (c_ * d - a * f) * inv;
        D[6] = C02 * inv, D[7] = (b_ * g - a * h) * inv, D[8] = (a * e - b_ * d) * inv;
        for (int r = 0; r < 3; r++)
            ST(q4 + 4 * r, ((v4){D[3 * r], D[3 * r + 1], D[3 * r + 2], 0.0}));
    }
    out[0] = sigma, out[1] = dmax, out[2] = pd;
    return -1;
}

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_ldl_c",
                                    "Block LDL^T kernel (called through ctypes by solver.linsolve).", -1, NULL};

PyMODINIT_FUNC PyInit__ldl_c(void) { return PyModule_Create(&module); }
