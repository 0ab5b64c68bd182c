/* The solver's C kernels, a Python extension module (called from solver/numerics/kernels.py and solver/numerics/linsolve.py; the
 * numpy versions there are the fallback without a C compiler and the tests' oracle):
 * - snag_ldl_factor_rows: the numeric node-block LDLᵀ of solver.numerics.linsolve (QDLDL's up-looking algorithm on 3 x 3
 *   blocks), snag_ldl_solve_free its triangular solves, and its setup passes (block pattern, elimination tree,
 *   entry maps, the values' scatter);
 * - snag_assemble: residual, tangent and energy of the bar & hinge model in one pass, and the Newton loop's small
 *   kernels (energy, load derivative, predicted bar forces, free step, max |a - b|);
 * - the assembler's and the trivial shape's setup kernels (node-pair unique, CSC slots, union-find components).
 *
 * Why C with vectors for the factorization: it spends its time in one update, Y[m] -= L[q] (D_c L[k, c]ᵀ), a
 * 3 x 3 block times a 3 x 3 block, 31,000 times per 9 x 9 GA tangent; here each row of Y[m] is one 4-wide vector
 * (padded with a zero), so the update is 9 vector multiply-adds. GCC's vector extensions keep the source
 * portable; on x86-64 those functions are compiled for AVX-512, AVX2 and the baseline and the loader picks the
 * best at run time (target_clones), so a build runs on any x86-64 machine.
 *
 * Block storage (row-major 3 x 3 blocks): Ab (nA, 3, 3) the blocks K[Ai[p], k] of the permuted upper block pattern
 * (Ap, Ai: CSC by block column k, rows Ai[p] <= k, the diagonal block stored full); Lx (nL, 3, 3) the blocks
 * L[Li[q], c] of block column c in Lp[c]:Lp[c+1]; Dinv (n, 3, 3) the inverse pivot blocks; the work rows Y and a
 * copy of the inverse pivots D4 are (n, 3, 4), the fourth column zero. The module's Python entry points (bottom)
 * wrap them.
 */
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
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

/* Rows k0 .. k1 - 1 of the factorization (nxt initialised to Lp[:-1] before the first call). Row k reads only the
 * rows of its reach, all in its elimination subtree, so rows of disjoint subtrees may run at once on their own Y,
 * mark, yidx, ebuf. out (3,) receives sigma (min |det D_k| / ‖D_k‖_F²), dmax (max |D| entry) and pd (all pivot
 * blocks positive definite). Returns -1, or the row whose pivot block is exactly singular or not finite (Y and
 * mark are then left dirty). */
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

/* K⁻¹ b over the free DOFs with the factor of snag_ldl_factor_rows:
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
 * Residual and tangent of the bar & hinge model in one pass (the formulas of solver/model/elements.py, Liu & Paulino
 * 2017 for the hinges, with the assembler's slot maps). Each 3-vector and each row of a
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

/* Python's float modulo (numpy's % and Python's, as solver/model/elements.py takes θ mod 2π): the sign of the divisor */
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
 * The Newton loop's small kernels and the per-design setup kernels (their numpy versions in solver/numerics/kernels.py,
 * solver/numerics/assembly.py and solver/numerics/linsolve.py are the fallback and the tests' oracle). No contraction into fused
 * multiply-adds here: free_step must give numpy's x + alpha d bit for bit, and the energies, the load vector and
 * the predicted bar forces keep the rounding of their numpy formulas' order of operations.
 * ------------------------------------------------------------------------------------------------ */
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC push_options
#pragma GCC optimize("fp-contract=off")
#elif defined(__clang__)
#pragma STDC FP_CONTRACT OFF
#endif

/* hinge (i, j, k, l) at x: a = x_i - x_j, e = x_k - x_j, b = x_k - x_l, m = a × e, n = e × b; returns θ in [0, 2π) */
static double hinge_frame(const double *x, const int64_t *nd, double *a, double *e, double *b, double *m, double *n,
                          double *mm, double *nn, double *kj2, double *kj)
{
    const double *xi = x + 3 * nd[0], *xj = x + 3 * nd[1], *xk = x + 3 * nd[2], *xl = x + 3 * nd[3];
    for (int p = 0; p < 3; p++) {
        a[p] = xi[p] - xj[p];
        e[p] = xk[p] - xj[p];
        b[p] = xk[p] - xl[p];
    }
    m[0] = a[1] * e[2] - a[2] * e[1], m[1] = a[2] * e[0] - a[0] * e[2], m[2] = a[0] * e[1] - a[1] * e[0];
    n[0] = e[1] * b[2] - e[2] * b[1], n[1] = e[2] * b[0] - e[0] * b[2], n[2] = e[0] * b[1] - e[1] * b[0];
    *mm = m[0] * m[0] + m[1] * m[1] + m[2] * m[2];
    *nn = n[0] * n[0] + n[1] * n[1] + n[2] * n[2];
    *kj2 = e[0] * e[0] + e[1] * e[1] + e[2] * e[2];
    *kj = sqrt(*kj2);
    double mb = m[0] * b[0] + m[1] * b[1] + m[2] * b[2], mn = m[0] * n[0] + m[1] * n[1] + m[2] * n[2];
    return pymod(atan2(*kj * mb, mn), TWO_PI);
}

/* (bending, stretching) energy: Σ ½ K_B (θ − θ_SF)², Σ ½ K_A (L − L0)² */
void snag_energy(const double *x, int64_t n_bars, const int64_t *bars, const double *L0, const double *K_A,
                 int64_t n_hinges, const int64_t *hinges, const double *theta_sf, const double *K_B, double *out)
{
    double a[3], e[3], b[3], m[3], n[3], mm, nn, kj2, kj, Eb = 0.0, Es = 0.0;
    for (int64_t h = 0; h < n_hinges; h++) {
        double dth = hinge_frame(x, hinges + 4 * h, a, e, b, m, n, &mm, &nn, &kj2, &kj) - theta_sf[h];
        Eb += 0.5 * K_B[h] * dth * dth;
    }
    for (int64_t s = 0; s < n_bars; s++) {
        const double *x0 = x + 3 * bars[2 * s], *x1 = x + 3 * bars[2 * s + 1];
        double d0 = x1[0] - x0[0], d1 = x1[1] - x0[1], d2 = x1[2] - x0[2];
        double dl = sqrt(d0 * d0 + d1 * d1 + d2 * d2) - L0[s];
        Es += 0.5 * K_A[s] * dl * dl;
    }
    out[0] = Eb, out[1] = Es;
}

/* r (n_free,) = Σ_h coef_h ∂θ_h/∂x over free DOFs, hinges with coef 0 skipped (Liu & Paulino 2017, (A.9)-(A.12)) */
void snag_hinge_load(const double *x, int64_t n_hinges, const int64_t *hinges, const double *coef,
                     const int64_t *free_of, int64_t n_free, double *r)
{
    double a[3], e[3], b[3], m[3], n[3], mm, nn, kj2, kj, g[12];
    memset(r, 0, sizeof(double) * (size_t)n_free);
    for (int64_t h = 0; h < n_hinges; h++) {
        double ch = coef[h];
        if (ch == 0.0)
            continue;
        const int64_t *nd = hinges + 4 * h;
        hinge_frame(x, nd, a, e, b, m, n, &mm, &nn, &kj2, &kj);
        double A = (a[0] * e[0] + a[1] * e[1] + a[2] * e[2]) / kj2, B = (b[0] * e[0] + b[1] * e[1] + b[2] * e[2]) / kj2;
        double c_m = kj / mm, c_n = kj / nn;
        for (int p = 0; p < 3; p++) {
            double gi = c_m * m[p], gl = -c_n * n[p];
            g[p] = gi;
            g[9 + p] = gl;
            g[3 + p] = (A - 1.0) * gi - B * gl;
            g[6 + p] = (B - 1.0) * gl - A * gi;
        }
        for (int c = 0; c < 4; c++)
            for (int p = 0; p < 3; p++) {
                int64_t f = free_of[3 * nd[c] + p];
                if (f >= 0)
                    r[f] += ch * g[3 * c + p];
            }
    }
}

/* out (n_bars,) = K_A (L − L0 + u·(dx_1 − dx_0)): the bar forces after x → x + dx, linearised */
void snag_predicted_bar_force(const double *x, const double *dx, int64_t n_bars, const int64_t *bars,
                              const double *L0, const double *K_A, double *out)
{
    for (int64_t s = 0; s < n_bars; s++) {
        int64_t n0 = 3 * bars[2 * s], n1 = 3 * bars[2 * s + 1];
        double d0 = x[n1] - x[n0], d1 = x[n1 + 1] - x[n0 + 1], d2 = x[n1 + 2] - x[n0 + 2];
        double L = sqrt(d0 * d0 + d1 * d1 + d2 * d2);
        double du = d0 * (dx[n1] - dx[n0]) + d1 * (dx[n1 + 1] - dx[n0 + 1]) + d2 * (dx[n1 + 2] - dx[n0 + 2]);
        out[s] = K_A[s] * (L - L0[s] + du / L);
    }
}

/* dx (3 n,) the free DOFs' step alpha d (0 at fixed DOFs) and x1 = x + dx: numpy's dx.flat[free] = alpha * d; x + dx */
void snag_free_step(int64_t n3, const double *x, const double *d, double alpha, const int64_t *free_of, double *x1,
                    double *dx)
{
    for (int64_t t = 0; t < n3; t++) {
        int64_t f = free_of[t];
        double v = f >= 0 ? alpha * d[f] : 0.0;
        dx[t] = v;
        x1[t] = x[t] + v;
    }
}

/* max |a − b| over n values, NaN when a difference is NaN (np.max(np.abs(a - b))) */
double snag_max_abs_diff(int64_t n, const double *a, const double *b)
{
    double m = 0.0;
    for (int64_t t = 0; t < n; t++) {
        double v = fabs(a[t] - b[t]);
        if (v != v)
            return NAN;
        if (v > m)
            m = v;
    }
    return m;
}

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC pop_options
#endif

/* kind (n_elem, ne²) of every node block of every element from its slots (n_elem, (3 ne)²): 0 none stored, 1 all
 * 9, 2 some */
void snag_block_kinds(int64_t n_elem, int64_t ne, const int64_t *slot, int64_t *out)
{
    int64_t m = 3 * ne;
    for (int64_t el = 0; el < n_elem; el++) {
        const int64_t *s = slot + el * m * m;
        for (int64_t a = 0; a < ne; a++)
            for (int64_t b = 0; b < ne; b++) {
                int stored = 0;
                for (int p = 0; p < 3; p++)
                    for (int q = 0; q < 3; q++)
                        stored += s[m * (3 * a + p) + 3 * b + q] >= 0;
                out[el * ne * ne + ne * a + b] = stored == 0 ? 0 : (stored == 9 ? 1 : 2);
            }
    }
}

/* np.unique(keys, return_inverse=True) for N keys = column * n + row < n², by two counting sorts (O(N + n)):
 * uniq (N,) receives the sorted distinct keys (the first m of it), inv (N,) their index. Returns m, -1 if out of
 * memory. */
int64_t snag_unique_pair_keys(int64_t N, const int64_t *keys, int64_t n, int64_t *uniq, int64_t *inv)
{
    int64_t *col = malloc(sizeof(int64_t) * (size_t)(N + 1)), *row = malloc(sizeof(int64_t) * (size_t)(N + 1));
    int64_t *by_row = malloc(sizeof(int64_t) * (size_t)(N + 1)), *cnt = malloc(sizeof(int64_t) * (size_t)(n + 2));
    int64_t m = -1, last = -1;
    if (!col || !row || !by_row || !cnt)
        goto done;
    for (int64_t t = 0; t < N; t++) {
        int64_t c = keys[t] / n;
        col[t] = c;
        row[t] = keys[t] - c * n;
    }
    memset(cnt, 0, sizeof(int64_t) * (size_t)(n + 1));
    for (int64_t t = 0; t < N; t++)
        cnt[row[t] + 1]++;
    for (int64_t i = 0; i < n; i++)
        cnt[i + 1] += cnt[i];
    for (int64_t t = 0; t < N; t++)
        by_row[cnt[row[t]]++] = t;
    memset(cnt, 0, sizeof(int64_t) * (size_t)(n + 1));
    for (int64_t t = 0; t < N; t++)
        cnt[col[t] + 1]++;
    for (int64_t i = 0; i < n; i++)
        cnt[i + 1] += cnt[i];
    int64_t *order = row; /* (row is no longer needed) */
    for (int64_t t = 0; t < N; t++) { /* stable by column: within a column the rows stay sorted */
        int64_t e = by_row[t];
        order[cnt[col[e]]++] = e;
    }
    for (int64_t t = 0; t < N; t++) {
        int64_t e = order[t], k = keys[e];
        if (k != last) {
            uniq[++m] = k;
            last = k;
        }
        inv[e] = m;
    }
    m += 1;
done:
    free(col), free(row), free(by_row), free(cnt);
    return m;
}

/* Connected components of the undirected graph on n vertices with edges (s0[e], s1[e]): labels (n,) numbered in
 * the order of each component's smallest vertex (scipy.sparse.csgraph.connected_components' numbering). Union-find
 * with path halving, every root its component's smallest vertex. Returns their number, -1 if out of memory. */
int64_t snag_components(int64_t n, int64_t n_edges, const int64_t *s0, const int64_t *s1, int64_t *labels)
{
    int64_t *parent = malloc(sizeof(int64_t) * (size_t)(n + 1)), m = 0;
    if (!parent)
        return -1;
    for (int64_t v = 0; v < n; v++)
        parent[v] = v;
    for (int64_t e = 0; e < n_edges; e++) {
        int64_t a = s0[e], b = s1[e];
        while (parent[a] != a)
            a = parent[a] = parent[parent[a]];
        while (parent[b] != b)
            b = parent[b] = parent[parent[b]];
        if (a < b)
            parent[b] = a;
        else if (b < a)
            parent[a] = b;
    }
    for (int64_t v = 0; v < n; v++) { /* a root comes before its members: its label is set first */
        int64_t r = v;
        while (parent[r] != r)
            r = parent[r];
        labels[v] = r == v ? m++ : labels[r];
    }
    free(parent);
    return m;
}

/* CSC structure of the free-DOF matrix from node pairs pi, pj (n_pairs,) sorted by (pj, pi), and every pair's 3 x 3
 * block of slots: indptr (n_free + 1,), pslot (n_pairs, 3, 3) (-1 where a row or column is fixed or, with upper,
 * below the diagonal), indices (room for 9 n_pairs). The pairs of one column node come together and in row order
 * and free DOFs keep the order of (node, component), so each column's entries arrive in row order. Returns nnz,
 * -1 if out of memory. */
int64_t snag_pair_slots(int64_t n_pairs, const int64_t *pi, const int64_t *pj, const int64_t *free_of,
                        int64_t n_free, int64_t upper, int64_t *indptr, int64_t *pslot, int64_t *indices)
{
    memset(indptr, 0, sizeof(int64_t) * (size_t)(n_free + 1));
    for (int64_t t = 0; t < n_pairs; t++) /* count the stored entries per column; keep each one's row for the fill */
        for (int q = 0; q < 3; q++) {
            int64_t c = free_of[3 * pj[t] + q];
            for (int p = 0; p < 3; p++) {
                int64_t r = free_of[3 * pi[t] + p];
                int ok = c >= 0 && r >= 0 && (!upper || r <= c);
                pslot[9 * t + 3 * p + q] = ok ? r : -1;
                if (ok)
                    indptr[c + 1]++;
            }
        }
    for (int64_t c = 0; c < n_free; c++)
        indptr[c + 1] += indptr[c];
    int64_t *nxt = malloc(sizeof(int64_t) * (size_t)(n_free + 1));
    if (!nxt)
        return -1;
    memcpy(nxt, indptr, sizeof(int64_t) * (size_t)n_free);
    for (int64_t t = 0; t < n_pairs; t++) /* fill: rows held in pslot become slots */
        for (int q = 0; q < 3; q++) {
            int64_t c = free_of[3 * pj[t] + q];
            for (int p = 0; p < 3; p++) {
                int64_t *s = pslot + 9 * t + 3 * p + q;
                if (*s >= 0) {
                    indices[nxt[c]] = *s;
                    *s = nxt[c]++;
                }
            }
        }
    free(nxt);
    return indptr[n_free];
}

/* out[e, 3 ia + p, 3 ib + q] = pslot[pe[e, ia, ib], p, q]: the CSC slot of every element-matrix entry */
void snag_element_slots(int64_t n_elem, int64_t ne, const int64_t *pe, const int64_t *pslot, int64_t *out)
{
    int64_t m = 3 * ne;
    for (int64_t e = 0; e < n_elem; e++)
        for (int64_t ia = 0; ia < ne; ia++)
            for (int64_t ib = 0; ib < ne; ib++) {
                const int64_t *s = pslot + 9 * pe[(e * ne + ia) * ne + ib];
                int64_t *o = out + e * m * m + 3 * ia * m + 3 * ib;
                for (int p = 0; p < 3; p++)
                    for (int q = 0; q < 3; q++)
                        o[p * m + q] = s[3 * p + q];
            }
}

/* row node na, column node nb, row component pr, column component pc (nnz,) of every entry of the free-DOF CSC
 * pattern (indptr (nf + 1,), indices) with the free index free_of (n3,) of every DOF (-1 fixed). -1 if out of memory */
int64_t snag_entry_nodes(int64_t n3, const int64_t *free_of, int64_t nf, const int64_t *indptr, const int64_t *indices,
                         int64_t *na, int64_t *nb, int64_t *pr, int64_t *pc)
{
    int64_t *node_of = malloc(sizeof(int64_t) * (size_t)(2 * nf + 1));
    if (!node_of)
        return -1;
    int64_t *comp_of = node_of + nf;
    for (int64_t d = 0; d < n3; d++)
        if (free_of[d] >= 0) {
            node_of[free_of[d]] = d / 3;
            comp_of[free_of[d]] = d % 3;
        }
    for (int64_t c = 0; c < nf; c++)
        for (int64_t e = indptr[c]; e < indptr[c + 1]; e++) {
            int64_t r = indices[e];
            na[e] = node_of[r], pr[e] = comp_of[r], nb[e] = node_of[c], pc[e] = comp_of[c];
        }
    free(node_of);
    return 0;
}

/* Upper block pattern of the node pairs (a[e], b[e]) of nnz matrix entries, each node's diagonal added: Ap (n + 1,),
 * Ai (room for nnz + n; block column hi = max(a, b), diagonal first, then rows lo = min(a, b) in first-seen order,
 * or sorted with sorted_rows), blk (nnz,) the block of every entry (may be NULL), diag (n,) the block of every
 * node's diagonal (may be NULL). O(nnz + n) without sorting. Returns nA, -1 if out of memory. */
int64_t snag_block_pattern(int64_t n, int64_t nnz, const int64_t *a, const int64_t *b, int64_t sorted_rows,
                           int64_t *Ap, int64_t *Ai, int64_t *blk, int64_t *diag)
{
    int64_t *count = malloc(sizeof(int64_t) * (size_t)(n + 1)), *by_col = malloc(sizeof(int64_t) * (size_t)(nnz + 1));
    int64_t *where = malloc(sizeof(int64_t) * (size_t)(n + 1)), *seen = malloc(sizeof(int64_t) * (size_t)(n + 1));
    int64_t nA = -1;
    if (!count || !by_col || !where || !seen)
        goto done;
    memset(count, 0, sizeof(int64_t) * (size_t)(n + 1));
    for (int64_t e = 0; e < nnz; e++)
        count[(a[e] > b[e] ? a[e] : b[e]) + 1]++;
    for (int64_t j = 0; j < n; j++)
        count[j + 1] += count[j];
    memcpy(where, count, sizeof(int64_t) * (size_t)n);
    for (int64_t e = 0; e < nnz; e++) /* entries bucketed by block column (where[] as the fill pointer) */
        by_col[where[a[e] > b[e] ? a[e] : b[e]]++] = e;
    for (int64_t j = 0; j < n; j++)
        seen[j] = -1;
    nA = 0;
    for (int64_t j = 0; j < n; j++) {
        Ap[j] = nA;
        Ai[nA] = j;
        if (diag)
            diag[j] = nA;
        seen[j] = j;
        where[j] = nA++;
        for (int64_t t = count[j]; t < count[j + 1]; t++) {
            int64_t e = by_col[t], i = a[e] < b[e] ? a[e] : b[e];
            if (seen[i] != j) {
                seen[i] = j;
                where[i] = nA;
                Ai[nA++] = i;
            }
            if (blk)
                blk[e] = where[i];
        }
        if (sorted_rows) /* insertion sort: a column holds a few dozen rows */
            for (int64_t p = Ap[j] + 1; p < nA; p++) {
                int64_t v = Ai[p], q = p - 1;
                while (q >= Ap[j] && Ai[q] > v) {
                    Ai[q + 1] = Ai[q];
                    q--;
                }
                Ai[q + 1] = v;
            }
    }
    Ap[n] = nA;
done:
    free(count), free(by_col), free(where), free(seen);
    return nA;
}

/* Elimination tree etree (n,) (-1 at roots) and the block counts Lnz (n,) of the columns of L from the upper block
 * pattern Ap, Ai (QDLDL's etree). Returns 0, -1 if out of memory. */
int64_t snag_etree_counts(int64_t n, const int64_t *Ap, const int64_t *Ai, int64_t *etree, int64_t *Lnz)
{
    int64_t *work = malloc(sizeof(int64_t) * (size_t)(n + 1));
    if (!work)
        return -1;
    for (int64_t j = 0; j < n; j++)
        Lnz[j] = 0, etree[j] = -1;
    for (int64_t j = 0; j < n; j++) {
        work[j] = j;
        for (int64_t p = Ap[j]; p < Ap[j + 1]; p++)
            for (int64_t i = Ai[p]; work[i] != j; i = etree[i]) {
                if (etree[i] == -1)
                    etree[i] = j;
                Lnz[i]++;
                work[i] = j;
            }
    }
    free(work);
    return 0;
}

/* dst, dst_sym (nnz,): flat position in the (nA, 3, 3) blocks of every entry, and of its mirror inside a diagonal
 * block (-1 elsewhere), from the entries' nodes, components, the inverse node permutation and their blocks */
void snag_entry_slots(int64_t nnz, const int64_t *pinv, const int64_t *na, const int64_t *nb, const int64_t *pr,
                      const int64_t *pc, const int64_t *blk, int64_t *dst, int64_t *dst_sym)
{
    for (int64_t e = 0; e < nnz; e++) {
        int64_t a = pinv[na[e]], b = pinv[nb[e]], p = a > b ? pc[e] : pr[e], q = a > b ? pr[e] : pc[e];
        dst[e] = 9 * blk[e] + 3 * p + q;
        dst_sym[e] = (a == b && p != q) ? 9 * blk[e] + 3 * q + p : -1;
    }
}

/* Ab.flat[dst] = data and the mirrors Ab.flat[dst_sym] = data (dst_sym >= 0). Returns the first entry that is NaN
 * or infinite (Ab is then partly written), -1 if none. */
int64_t snag_scatter(int64_t nnz, const double *data, const int64_t *dst, const int64_t *dst_sym, double *Ab)
{
    for (int64_t e = 0; e < nnz; e++) {
        double v = data[e];
        if (!isfinite(v))
            return e;
        Ab[dst[e]] = v;
        if (dst_sym[e] >= 0)
            Ab[dst_sym[e]] = v;
    }
    return -1;
}

/* ------------------------------------------------------------------------------------------------
 * Python entry points (METH_FASTCALL). Arrays fixed for a pattern come as their addresses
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

/* ------------------------------------------------------------------------------------------------
 * Entry points of the kernels above, through one argument parser: spec letters 'i' int, 'f' float, 'a' address
 * (an int, or None for NULL), 'r' a C-contiguous buffer read, 'w' one written, 'o' a buffer read or None. The
 * Python side (solver/numerics/kernels.py, solver/numerics/linsolve.py) passes arrays of the right dtype and size.
 * ------------------------------------------------------------------------------------------------ */
#define MAXARGS 16
typedef struct {
    int64_t i[MAXARGS];
    double f[MAXARGS];
    void *p[MAXARGS];
    Py_ssize_t len[MAXARGS]; /* bytes of each buffer */
    Py_buffer v[MAXARGS];
    int nv;
} args_t;

static void args_release(args_t *A)
{
    for (int k = 0; k < A->nv; k++)
        if (A->v[k].obj)
            PyBuffer_Release(&A->v[k]);
    A->nv = 0;
}

static int parse(PyObject *const *args, Py_ssize_t nargs, const char *name, const char *spec, args_t *A)
{
    Py_ssize_t want = (Py_ssize_t)strlen(spec);
    A->nv = 0;
    if (!nargs_are(nargs, want, name))
        return -1;
    for (Py_ssize_t k = 0; k < want; k++) {
        PyObject *o = args[k];
        A->p[k] = NULL;
        A->len[k] = 0;
        switch (spec[k]) {
        case 'i':
            if (take_int(o, &A->i[k]))
                goto fail;
            break;
        case 'f':
            A->f[k] = PyFloat_AsDouble(o);
            if (A->f[k] == -1.0 && PyErr_Occurred())
                goto fail;
            break;
        case 'a':
            if (take_addr(o, &A->p[k]))
                goto fail;
            break;
        default: { /* r, w, o */
            Py_buffer *view = &A->v[A->nv];
            if (o == Py_None && spec[k] != 'o') {
                PyErr_Format(PyExc_TypeError, "%s: argument %zd must be an array, got None", name, k + 1);
                goto fail;
            }
            if (take_buffer(o, view, spec[k] == 'w'))
                goto fail;
            A->nv++;
            A->p[k] = view->buf;
            A->len[k] = view->len;
        }
        }
    }
    return 0;
fail:
    args_release(A);
    return -1;
}

#define N8(k) ((int64_t)(A.len[k] / 8)) /* items of a buffer of 8-byte values */
#define I64(k) ((int64_t *)A.p[k])
#define F64(k) ((double *)A.p[k])

static PyObject *no_memory(args_t *A)
{
    args_release(A);
    return PyErr_NoMemory();
}

/* energy(x, n_bars, bars, L0, K_A, n_hinges, hinges, theta_sf, K_B) -> (bending, stretching): x, theta_sf buffers,
 * the rest ints and addresses */
static PyObject *py_energy(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    args_t A;
    if (parse(args, nargs, "energy", "riaaaiara", &A))
        return NULL;
    double out[2];
    Py_BEGIN_ALLOW_THREADS
    snag_energy(F64(0), A.i[1], A.p[2], A.p[3], A.p[4], A.i[5], A.p[6], F64(7), A.p[8], out);
    Py_END_ALLOW_THREADS
    args_release(&A);
    return Py_BuildValue("(dd)", out[0], out[1]);
}

/* hinge_load(x, n_hinges, hinges, coef, free_of, r): r (n_free,) receives Σ coef_h ∂θ_h/∂x */
static PyObject *py_hinge_load(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    args_t A;
    if (parse(args, nargs, "hinge_load", "riarrw", &A))
        return NULL;
    Py_BEGIN_ALLOW_THREADS
    snag_hinge_load(F64(0), A.i[1], A.p[2], F64(3), I64(4), N8(5), F64(5));
    Py_END_ALLOW_THREADS
    args_release(&A);
    Py_RETURN_NONE;
}

/* predicted_bar_force(x, dx, n_bars, bars, L0, K_A, out) */
static PyObject *py_predicted_bar_force(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    args_t A;
    if (parse(args, nargs, "predicted_bar_force", "rriaaaw", &A))
        return NULL;
    Py_BEGIN_ALLOW_THREADS
    snag_predicted_bar_force(F64(0), F64(1), A.i[2], A.p[3], A.p[4], A.p[5], F64(6));
    Py_END_ALLOW_THREADS
    args_release(&A);
    Py_RETURN_NONE;
}

/* free_step(x, d, alpha, free_of, x1, dx): x, free_of, x1, dx (3 n,) */
static PyObject *py_free_step(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    args_t A;
    if (parse(args, nargs, "free_step", "rrfrww", &A))
        return NULL;
    if (A.len[0] != A.len[3] || A.len[4] != A.len[0] || A.len[5] != A.len[0]) {
        args_release(&A);
        PyErr_SetString(PyExc_ValueError, "free_step: x, free_of, x1 and dx differ in size");
        return NULL;
    }
    snag_free_step(N8(0), F64(0), F64(1), A.f[2], I64(3), F64(4), F64(5));
    args_release(&A);
    Py_RETURN_NONE;
}

/* max_abs_diff(a, b) -> max |a − b| (NaN if any difference is NaN) */
static PyObject *py_max_abs_diff(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    args_t A;
    if (parse(args, nargs, "max_abs_diff", "rr", &A))
        return NULL;
    if (A.len[0] != A.len[1]) {
        args_release(&A);
        PyErr_SetString(PyExc_ValueError, "max_abs_diff: a and b differ in size");
        return NULL;
    }
    double m = snag_max_abs_diff(N8(0), F64(0), F64(1));
    args_release(&A);
    return PyFloat_FromDouble(m);
}

/* block_kinds(slot, ne, out): slot (n_elem, (3 ne)²), out (n_elem, ne²) */
static PyObject *py_block_kinds(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    args_t A;
    if (parse(args, nargs, "block_kinds", "riw", &A))
        return NULL;
    int64_t ne = A.i[1];
    snag_block_kinds(ne > 0 ? N8(0) / (9 * ne * ne) : 0, ne, I64(0), I64(2));
    args_release(&A);
    Py_RETURN_NONE;
}

/* unique_pair_keys(keys, n, uniq, inv) -> m */
static PyObject *py_unique_pair_keys(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    args_t A;
    if (parse(args, nargs, "unique_pair_keys", "riww", &A))
        return NULL;
    int64_t m = snag_unique_pair_keys(N8(0), I64(0), A.i[1], I64(2), I64(3));
    if (m < 0)
        return no_memory(&A);
    args_release(&A);
    return PyLong_FromLongLong(m);
}

/* components(n, s0, s1, labels) -> number of components */
static PyObject *py_components(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    args_t A;
    if (parse(args, nargs, "components", "irrw", &A))
        return NULL;
    int64_t m = snag_components(A.i[0], N8(1), I64(1), I64(2), I64(3));
    if (m < 0)
        return no_memory(&A);
    args_release(&A);
    return PyLong_FromLongLong(m);
}

/* pair_slots(pi, pj, free_of, n_free, upper, indptr, pslot, indices) -> nnz */
static PyObject *py_pair_slots(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    args_t A;
    if (parse(args, nargs, "pair_slots", "rrriiwww", &A))
        return NULL;
    int64_t nnz = snag_pair_slots(N8(0), I64(0), I64(1), I64(2), A.i[3], A.i[4], I64(5), I64(6), I64(7));
    if (nnz < 0)
        return no_memory(&A);
    args_release(&A);
    return PyLong_FromLongLong(nnz);
}

/* element_slots(pe, pslot, n_elem, ne, out) */
static PyObject *py_element_slots(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    args_t A;
    if (parse(args, nargs, "element_slots", "rriiw", &A))
        return NULL;
    snag_element_slots(A.i[2], A.i[3], I64(0), I64(1), I64(4));
    args_release(&A);
    Py_RETURN_NONE;
}

/* entry_nodes(free_of, indptr, indices, na, nb, pr, pc) */
static PyObject *py_entry_nodes(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    args_t A;
    if (parse(args, nargs, "entry_nodes", "rrrwwww", &A))
        return NULL;
    if (snag_entry_nodes(N8(0), I64(0), N8(1) - 1, I64(1), I64(2), I64(3), I64(4), I64(5), I64(6)) < 0)
        return no_memory(&A);
    args_release(&A);
    Py_RETURN_NONE;
}

/* block_pattern(n, a, b, sorted_rows, Ap, Ai, blk | None, diag | None) -> nA; Ai has room for len(a) + n */
static PyObject *py_block_pattern(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    args_t A;
    if (parse(args, nargs, "block_pattern", "irriwwoo", &A))
        return NULL;
    int64_t nA = snag_block_pattern(A.i[0], N8(1), I64(1), I64(2), A.i[3], I64(4), I64(5), I64(6), I64(7));
    if (nA < 0)
        return no_memory(&A);
    args_release(&A);
    return PyLong_FromLongLong(nA);
}

/* etree_counts(Ap, Ai, etree, Lnz) */
static PyObject *py_etree_counts(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    args_t A;
    if (parse(args, nargs, "etree_counts", "rrww", &A))
        return NULL;
    if (snag_etree_counts(N8(0) - 1, I64(0), I64(1), I64(2), I64(3)) < 0)
        return no_memory(&A);
    args_release(&A);
    Py_RETURN_NONE;
}

/* entry_slots(pinv, na, nb, pr, pc, blk, dst, dst_sym) */
static PyObject *py_entry_slots(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    args_t A;
    if (parse(args, nargs, "entry_slots", "rrrrrrww", &A))
        return NULL;
    snag_entry_slots(N8(1), I64(0), I64(1), I64(2), I64(3), I64(4), I64(5), I64(6), I64(7));
    args_release(&A);
    Py_RETURN_NONE;
}

/* scatter(nnz, dst, dst_sym, Ab, data) -> first non-finite entry or -1: addresses of the pattern's arrays, data a
 * buffer */
static PyObject *py_scatter(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    args_t A;
    if (parse(args, nargs, "scatter", "iaaar", &A))
        return NULL;
    if (N8(4) != A.i[0]) {
        args_release(&A);
        PyErr_SetString(PyExc_ValueError, "scatter: data has the wrong length");
        return NULL;
    }
    int64_t bad = snag_scatter(A.i[0], F64(4), A.p[1], A.p[2], A.p[3]);
    args_release(&A);
    return PyLong_FromLongLong(bad);
}

static PyMethodDef methods[] = {
    {"factor_rows", (PyCFunction)(void (*)(void))py_factor_rows, METH_FASTCALL, "Rows k0..k1-1 of the block LDLᵀ."},
    {"solve_free", (PyCFunction)(void (*)(void))py_solve_free, METH_FASTCALL, "Triangular solves over the free DOFs."},
    {"assemble", (PyCFunction)(void (*)(void))py_assemble, METH_FASTCALL, "Residual, tangent and energies."},
#define FC(name, doc) {#name, (PyCFunction)(void (*)(void))py_##name, METH_FASTCALL, doc}
    FC(energy, "Bending and stretching energies."),
    FC(hinge_load, "Sum of coef_h dtheta_h/dx over free DOFs."),
    FC(predicted_bar_force, "Bar forces after a step, linearised."),
    FC(free_step, "x + dx with dx the free DOFs' step."),
    FC(max_abs_diff, "max |a - b|."),
    FC(block_kinds, "Which node blocks of each element are stored."),
    FC(unique_pair_keys, "np.unique with inverse of node-pair keys."),
    FC(components, "Connected components (union-find)."),
    FC(pair_slots, "CSC structure and 3 x 3 block slots of node pairs."),
    FC(element_slots, "CSC slot of every element-matrix entry."),
    FC(entry_nodes, "Nodes and components of CSC entries."),
    FC(block_pattern, "Upper node-block pattern."),
    FC(etree_counts, "Elimination tree and column counts."),
    FC(entry_slots, "Block positions of CSC entries."),
    FC(scatter, "CSC values into the node blocks."),
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_ckernels", "C kernels of the solver (solver/numerics/kernels.py, solver/numerics/linsolve.py).",
                                    -1, methods};

PyMODINIT_FUNC PyInit__ckernels(void) { return PyModule_Create(&module); }
