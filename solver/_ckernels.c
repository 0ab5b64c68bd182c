/* C kernels of the solver with short vectors, a Python extension module (solver/ckernels.py):
 * - snag_ldl_factor_rows: the numeric node-block LDLᵀ of solver.linsolve (the alternative to
 *   solver/_ldl_numba.py::factor_rows; the same algorithm, the same arguments but two padded work arrays);
 * - snag_ldl_solve_free: its triangular solves (scalar: what C saves here is numba's dispatch of eight arrays);
 * - snag_assemble: residual, tangent and energy of the bar & hinge model (solver/_kernels_numba.py::assemble_energy).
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
 * The module's Python entry points (bottom) wrap them.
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

/* K⁻¹ b over the free DOFs with the factor of snag_ldl_factor_rows (solver/_ldl_numba.py::solve_free_finite):
 * b (nfree,), pos (nfree,) the slot 3 k + c of each free DOF in the permuted node blocks; z (n, 3) work; x (nfree,)
 * receives the solution (negated with negate). Returns 1 when it is all finite, else 0. */
CLONES
int64_t snag_ldl_solve_free(int64_t n, const int64_t *Lp, const int64_t *Li, const double *Lx, const double *Dinv,
                            int64_t nfree, const double *b, const int64_t *pos, int64_t negate, double *z, double *x)
{
    memset(z, 0, sizeof(double) * 3 * (size_t)n);
    for (int64_t i = 0; i < nfree; i++)
        z[pos[i]] = b[i];
    for (int64_t k = 0; k < n; k++) { /* (I + L) w = z */
        double z0 = z[3 * k], z1 = z[3 * k + 1], z2 = z[3 * k + 2];
        for (int64_t q = Lp[k]; q < Lp[k + 1]; q++) {
            double *zm = z + 3 * Li[q];
            const double *l = Lx + 9 * q;
            zm[0] -= l[0] * z0 + l[1] * z1 + l[2] * z2;
            zm[1] -= l[3] * z0 + l[4] * z1 + l[5] * z2;
            zm[2] -= l[6] * z0 + l[7] * z1 + l[8] * z2;
        }
    }
    for (int64_t k = 0; k < n; k++) { /* D v = w */
        const double *d = Dinv + 9 * k;
        double z0 = z[3 * k], z1 = z[3 * k + 1], z2 = z[3 * k + 2];
        z[3 * k] = d[0] * z0 + d[1] * z1 + d[2] * z2;
        z[3 * k + 1] = d[3] * z0 + d[4] * z1 + d[5] * z2;
        z[3 * k + 2] = d[6] * z0 + d[7] * z1 + d[8] * z2;
    }
    for (int64_t k = n - 1; k >= 0; k--) { /* (I + L)ᵀ x = v */
        double s0 = 0.0, s1 = 0.0, s2 = 0.0;
        for (int64_t q = Lp[k]; q < Lp[k + 1]; q++) {
            const double *zm = z + 3 * Li[q];
            const double *l = Lx + 9 * q;
            s0 += l[0] * zm[0] + l[3] * zm[1] + l[6] * zm[2];
            s1 += l[1] * zm[0] + l[4] * zm[1] + l[7] * zm[2];
            s2 += l[2] * zm[0] + l[5] * zm[1] + l[8] * zm[2];
        }
        z[3 * k] -= s0;
        z[3 * k + 1] -= s1;
        z[3 * k + 2] -= s2;
    }
    int64_t finite = 1;
    for (int64_t i = 0; i < nfree; i++) {
        double v = z[pos[i]];
        x[i] = negate ? -v : v;
        if (!isfinite(v))
            finite = 0;
    }
    return finite;
}

/* ------------------------------------------------------------------------------------------------
 * Residual and tangent of the bar & hinge model in one pass (the C twin of _kernels_numba.assemble_energy: the
 * same formulas, Liu & Paulino 2017 for the hinges, the same slot maps). Each 3-vector and each row of a
 * 3 x 3 node block is one 4-wide vector (fourth lane 0), so the hinge Hessian, 16 node blocks of
 * chain-rule sums, is built a row at a time.
 *
 * x (n_nodes, 3); bars (n_bars, 2), L0, K_A (n_bars,); bar_slot (n_bars, 36); hinges (n_hinges, 4) = (i, j, k, l),
 * hinge (j, k); theta_sf, K_B (n_hinges,); hinge_slot (n_hinges, 144) CSC data slot of every entry of the
 * element matrix (row-major), -1 where not stored; hinge_blk (n_hinges, 16) 0 / 1 / 2: no, all, some
 * entries of a node block stored; free_of (3 n_nodes,) free DOF or -1. bar_force (n_bars,) or NULL: the bar
 * forces of the geometric stiffness (the mixed tangent; NULL: those at x). r (n_free,) and, with
 * stiffness, data (nnz,) must be zero on entry; energy (2,) or NULL receives (bending, stretching).
 * ------------------------------------------------------------------------------------------------ */
#define V3(a, b, c) ((v4){(a), (b), (c), 0.0})
#define XN(n) V3(x[3 * (n)], x[3 * (n) + 1], x[3 * (n) + 2])

static inline v4 cross4(v4 u, v4 v)
{
    return V3(u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]);
}

static inline double dot4(v4 u, v4 v) { return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]; }

#define TWO_PI 6.283185307179586

/* Python's float modulo (what numba's % is): the result takes the sign of the divisor */
static inline double pymod(double a, double b)
{
    double m = fmod(a, b);
    if (m != 0.0) {
        if ((b < 0.0) != (m < 0.0))
            m += b;
    } else {
        m = copysign(0.0, b);
    }
    return m;
}

CLONES
void snag_assemble(const double *x, int64_t n_bars, const int64_t *bars, const double *L0, const double *K_A,
                   const int64_t *bar_slot, int64_t n_hinges, const int64_t *hinges, const double *theta_sf,
                   const double *K_B, const int64_t *hinge_slot, const int64_t *hinge_blk, const int64_t *free_of,
                   int64_t stiffness, const double *bar_force, double *r, double *data, double *energy)
{
    double Eb = 0.0, Es = 0.0;
    for (int64_t h = 0; h < n_hinges; h++) {
        const int64_t *nd = hinges + 4 * h;
        v4 xi = XN(nd[0]), xj = XN(nd[1]), xk = XN(nd[2]), xl = XN(nd[3]);
        v4 a = xi - xj, e = xk - xj, b = xk - xl;
        v4 m = cross4(a, e), n = cross4(e, b);
        double mm = dot4(m, m), nn = dot4(n, n), kj2 = dot4(e, e), kj = sqrt(kj2);
        double theta = pymod(atan2(kj * dot4(m, b), dot4(m, n)), TWO_PI);
        double dth = theta - theta_sf[h], kb = K_B[h];
        double M = kb * dth; /* hinge moment */
        Eb += 0.5 * kb * dth * dth;
        /* gradient of θ, Liu & Paulino (2017) eq. (A.9)-(A.12), A = (a·e)/|e|², B = (b·e)/|e|² */
        double A = dot4(a, e) / kj2, B = dot4(b, e) / kj2, c_m = kj / mm, c_n = kj / nn;
        v4 g[4];
        g[0] = c_m * m;
        g[3] = -c_n * n;
        g[1] = (A - 1.0) * g[0] - B * g[3];
        g[2] = (B - 1.0) * g[3] - A * g[0];
        for (int c = 0; c < 4; c++)
            for (int p = 0; p < 3; p++) {
                int64_t f = free_of[3 * nd[c] + p];
                if (f >= 0)
                    r[f] += M * g[c][p];
            }
        if (!stiffness)
            continue;
        /* the exact Hessian of θ: D[row][var] row p = d g_row[p] / d var, rows (i, j, k, l), vars (a, e, b) */
        double w_m = 2.0 * kj / (mm * mm), w_n = 2.0 * kj / (nn * nn);
        v4 mxe = cross4(m, e), mxa = cross4(m, a), nxe = cross4(n, e), nxb = cross4(n, b);
        v4 dA_da = e / kj2;
        v4 dA_de = a / kj2 - (2.0 * A / kj2) * e;
        v4 dB_de = b / kj2 - (2.0 * B / kj2) * e;
        /* rows of the skew matrices S(v) (S(v) w = v × w) */
        v4 Se[3] = {V3(0.0, -e[2], e[1]), V3(e[2], 0.0, -e[0]), V3(-e[1], e[0], 0.0)};
        v4 Sa[3] = {V3(0.0, -a[2], a[1]), V3(a[2], 0.0, -a[0]), V3(-a[1], a[0], 0.0)};
        v4 Sb[3] = {V3(0.0, -b[2], b[1]), V3(b[2], 0.0, -b[0]), V3(-b[1], b[0], 0.0)};
        v4 D[4][3][3]; /* [row][var][p] */
        v4 z = {0.0, 0.0, 0.0, 0.0};
        for (int p = 0; p < 3; p++) {
            double gi = g[0][p], gl = g[3][p];
            v4 dgi_da = -c_m * Se[p] + (w_m * m[p]) * mxe;
            v4 dgi_de = c_m * Sa[p] - (w_m * m[p]) * mxa + (m[p] / (mm * kj)) * e;
            v4 dgl_db = -c_n * Se[p] + (w_n * n[p]) * nxe;
            v4 dgl_de = c_n * Sb[p] - (w_n * n[p]) * nxb - (n[p] / (nn * kj)) * e;
            D[0][0][p] = dgi_da;
            D[0][1][p] = dgi_de;
            D[0][2][p] = z;
            D[1][0][p] = (A - 1.0) * dgi_da + gi * dA_da;
            D[1][1][p] = (A - 1.0) * dgi_de + gi * dA_de - B * dgl_de - gl * dB_de;
            D[1][2][p] = -B * dgl_db - gl * dA_da;
            D[2][0][p] = -A * dgi_da - gi * dA_da;
            D[2][1][p] = (B - 1.0) * dgl_de + gl * dB_de - A * dgi_de - gi * dA_de;
            D[2][2][p] = (B - 1.0) * dgl_db + gl * dA_da;
            D[3][0][p] = z;
            D[3][1][p] = dgl_de;
            D[3][2][p] = dgl_db;
        }
        /* chain rule to node DOFs: d/dx_i = d/da, d/dx_j = -d/da - d/de, d/dx_k = d/de + d/db, d/dx_l = -d/db;
         * only the node blocks that are stored */
        const int64_t *slot = hinge_slot + 144 * h, *kind = hinge_blk + 16 * h;
        for (int rw = 0; rw < 4; rw++) {
            for (int cl = 0; cl < 4; cl++) {
                int64_t kd = kind[4 * rw + cl];
                if (kd == 0)
                    continue;
                for (int p = 0; p < 3; p++) {
                    v4 da = D[rw][0][p], de = D[rw][1][p], db = D[rw][2][p];
                    v4 Hb = cl == 0 ? da : (cl == 1 ? -da - de : (cl == 2 ? de + db : -db));
                    v4 val = (kb * g[rw][p]) * g[cl] + M * Hb;
                    const int64_t *s = slot + 12 * (3 * rw + p) + 3 * cl;
                    if (kd == 1) {
                        data[s[0]] += val[0];
                        data[s[1]] += val[1];
                        data[s[2]] += val[2];
                    } else {
                        for (int q = 0; q < 3; q++)
                            if (s[q] >= 0)
                                data[s[q]] += val[q];
                    }
                }
            }
        }
    }
    for (int64_t sb = 0; sb < n_bars; sb++) {
        int64_t n0 = bars[2 * sb], n1 = bars[2 * sb + 1];
        v4 d = XN(n1) - XN(n0);
        double L = sqrt(dot4(d, d));
        v4 u = d / L;
        double dl = L - L0[sb], ka = K_A[sb];
        double N = ka * dl; /* bar force */
        Es += 0.5 * ka * dl * dl;
        for (int p = 0; p < 3; p++) {
            int64_t f0 = free_of[3 * n0 + p], f1 = free_of[3 * n1 + p];
            if (f0 >= 0)
                r[f0] -= N * u[p];
            if (f1 >= 0)
                r[f1] += N * u[p];
        }
        if (!stiffness)
            continue;
        double NL = (bar_force ? bar_force[sb] : N) / L;
        const int64_t *slot = bar_slot + 36 * sb;
        for (int p = 0; p < 3; p++) {
            v4 eye = V3(p == 0 ? 1.0 : 0.0, p == 1 ? 1.0 : 0.0, p == 2 ? 1.0 : 0.0);
            v4 H = (ka * u[p]) * u + NL * (eye - u[p] * u);
            for (int sa = 0; sa < 2; sa++)
                for (int sbb = 0; sbb < 2; sbb++) {
                    const int64_t *s = slot + 6 * (3 * sa + p) + 3 * sbb;
                    v4 val = sa == sbb ? H : -H;
                    for (int q = 0; q < 3; q++)
                        if (s[q] >= 0)
                            data[s[q]] += val[q];
                }
        }
    }
    if (energy) {
        energy[0] = Eb;
        energy[1] = Es;
    }
}

/* ------------------------------------------------------------------------------------------------
 * Python entry points (METH_FASTCALL; solver/ckernels.py). Arrays fixed for a pattern come as their addresses
 * (Python ints, taken once by the caller, which keeps the arrays alive); the arrays of one call come as
 * C-contiguous buffers. ctypes cost about 1 µs per address argument of a call; these take tens of ns.
 * Each kernel runs with the GIL released (the factorization's second thread relies on it).
 * ------------------------------------------------------------------------------------------------ */
static int take_int(PyObject *o, int64_t *v)
{
    *v = (int64_t)PyLong_AsLongLong(o);
    return (*v == -1 && PyErr_Occurred()) ? -1 : 0;
}

static int take_addr(PyObject *o, void **p)
{
    if (o == Py_None) {
        *p = NULL;
        return 0;
    }
    *p = PyLong_AsVoidPtr(o);
    return (*p == NULL && PyErr_Occurred()) ? -1 : 0;
}

/* args[first .. first + n - 1] as addresses into p */
static int take_addrs(PyObject *const *args, int first, int n, void **p)
{
    for (int i = 0; i < n; i++)
        if (take_addr(args[first + i], &p[i]))
            return -1;
    return 0;
}

/* a C-contiguous buffer of an array (None: NULL); release with PyBuffer_Release when view->obj */
static int take_buffer(PyObject *o, Py_buffer *view, int writable)
{
    view->obj = NULL;
    view->buf = NULL;
    view->len = 0;
    if (o == Py_None)
        return 0;
    return PyObject_GetBuffer(o, view, PyBUF_C_CONTIGUOUS | (writable ? PyBUF_WRITABLE : 0));
}

static void release(Py_buffer *views, int n)
{
    for (int i = 0; i < n; i++)
        if (views[i].obj)
            PyBuffer_Release(&views[i]);
}

static int nargs_are(Py_ssize_t nargs, Py_ssize_t want, const char *name)
{
    if (nargs == want)
        return 1;
    PyErr_Format(PyExc_TypeError, "%s takes %zd arguments, got %zd", name, want, nargs);
    return 0;
}

/* factor_rows(k0, k1, Ap, Ai, Ab, Lp, etree, Li, Lx, Dinv, Y, mark, yidx, ebuf, nxt, D4, out): addresses; -> bad */
static PyObject *py_factor_rows(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (!nargs_are(nargs, 17, "factor_rows"))
        return NULL;
    int64_t k0, k1;
    void *p[15];
    if (take_int(args[0], &k0) || take_int(args[1], &k1) || take_addrs(args, 2, 15, p))
        return NULL;
    int64_t bad;
    Py_BEGIN_ALLOW_THREADS
    bad = snag_ldl_factor_rows(k0, k1, p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7], p[8], p[9], p[10], p[11],
                               p[12], p[13], p[14]);
    Py_END_ALLOW_THREADS
    return PyLong_FromLongLong(bad);
}

/* solve_free(n, Lp, Li, Lx, Dinv, pos, z, negate, b, x): n, the addresses, negate; b, x (nfree,) arrays -> finite */
static PyObject *py_solve_free(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (!nargs_are(nargs, 10, "solve_free"))
        return NULL;
    int64_t n, negate;
    void *p[6];
    if (take_int(args[0], &n) || take_int(args[7], &negate) || take_addrs(args, 1, 6, p))
        return NULL;
    Py_buffer v[2];
    if (take_buffer(args[8], &v[0], 0))
        return NULL;
    if (take_buffer(args[9], &v[1], 1)) {
        release(v, 1);
        return NULL;
    }
    int64_t nfree = (int64_t)(v[0].len / (Py_ssize_t)sizeof(double)), finite;
    if (v[1].len != v[0].len) {
        release(v, 2);
        PyErr_SetString(PyExc_ValueError, "solve_free: b and x differ in length");
        return NULL;
    }
    Py_BEGIN_ALLOW_THREADS
    finite = snag_ldl_solve_free(n, p[0], p[1], p[2], p[3], nfree, v[0].buf, p[4], negate, p[5], v[1].buf);
    Py_END_ALLOW_THREADS
    release(v, 2);
    return PyBool_FromLong((long)finite);
}

/* assemble(n_bars, bars, L0, K_A, bar_slot, n_hinges, hinges, K_B, hinge_slot, hinge_blk, free_of,   (ints)
 *          x, theta_sf, stiffness, bar_force | None, r, data | None, energy | None)                 (arrays)
 * r and data are zeroed here (np.empty will do); energy (2,) receives (bending, stretching). */
static PyObject *py_assemble(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (!nargs_are(nargs, 18, "assemble"))
        return NULL;
    int64_t nb, nh, stiffness;
    void *p[9];
    if (take_int(args[0], &nb) || take_int(args[5], &nh) || take_int(args[13], &stiffness))
        return NULL;
    const int idx[9] = {1, 2, 3, 4, 6, 7, 8, 9, 10};
    for (int i = 0; i < 9; i++)
        if (take_addr(args[idx[i]], &p[i]))
            return NULL;
    Py_buffer v[6]; /* x, theta_sf, bar_force, r, data, energy */
    const int at[6] = {11, 12, 14, 15, 16, 17}, wr[6] = {0, 0, 0, 1, 1, 1};
    for (int i = 0; i < 6; i++)
        if (take_buffer(args[at[i]], &v[i], wr[i])) {
            release(v, i);
            return NULL;
        }
    if (!v[0].buf || !v[1].buf || !v[3].buf || (stiffness && !v[4].buf) || (v[5].buf && v[5].len < 2 * (Py_ssize_t)sizeof(double))) {
        release(v, 6);
        PyErr_SetString(PyExc_ValueError, "assemble: x, theta_sf, r (and data with stiffness) are required, energy holds 2");
        return NULL;
    }
    memset(v[3].buf, 0, (size_t)v[3].len);
    if (stiffness)
        memset(v[4].buf, 0, (size_t)v[4].len);
    Py_BEGIN_ALLOW_THREADS
    snag_assemble(v[0].buf, nb, p[0], p[1], p[2], p[3], nh, p[4], v[1].buf, p[5], p[6], p[7], p[8], stiffness,
                  v[2].buf, v[3].buf, v[4].buf, v[5].buf);
    Py_END_ALLOW_THREADS
    release(v, 6);
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"factor_rows", (PyCFunction)(void (*)(void))py_factor_rows, METH_FASTCALL, "Rows k0..k1-1 of the block LDLᵀ."},
    {"solve_free", (PyCFunction)(void (*)(void))py_solve_free, METH_FASTCALL, "Triangular solves over the free DOFs."},
    {"assemble", (PyCFunction)(void (*)(void))py_assemble, METH_FASTCALL, "Residual, tangent and energies."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_ckernels", "C kernels of the solver (solver/ckernels.py).",
                                    -1, methods};

PyMODINIT_FUNC PyInit__ckernels(void) { return PyModule_Create(&module); }
