/* C kernels of the geometry side, a Python extension module (solver._cgeometry; used by solver/geometry/boxtree.py, pointgrid.py
 * and solver/geometry/icp.py through solver.backend):
 * - bvh_closest, bvh_tracked: exact closest faces by a walk of the target's box tree, from scratch or from
 *   each point's kept frontier (geometry/boxtree.py::_closest_kernel, _tracked_kernel);
 * - grid_query, grid_lists: exact nearest points from the point grid and the list grid, and the list
 *   grid's candidate lists (geometry/pointgrid.py::_grid_kernel, _grid_list_kernel);
 * - normal_equations, step_compose, exact_step: the registration's Gauss-Newton normal equations, the
 *   damped step with its pose update, and the exact stage's step (geometry/icp.py::_normal_equations_loop,
 *   _step_compose_loop, _exact_step_loop).
 *
 * Each is a line-by-line translation of the plain Python function named, which stays the readable
 * reference: the same operations in the same order, so the answers are the same bits (distances,
 * ties to the lowest index, poses). That needs IEEE arithmetic as written: setup.py builds this file with
 * -ffp-contract=off (no fused multiply-adds) and nothing here reassociates. Python's max(a, b, c)
 * keeps the first of equal values; MAX3 does the same (only the sign of a zero could differ, and every
 * such value is squared).
 *
 * Entry points take their arrays as C-contiguous buffers of the dtype named (float64 'd', int64, int32),
 * checked for dtype and length (TypeError / ValueError naming the function and the argument). The tree
 * and grid arrays' contents (child indices, cell ranges) are trusted: they come from build_bvh and
 * build_point_grid. Each kernel runs with the GIL released.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define BVH_STACK 256 /* boxtree._BVH_STACK: the tree is balanced, its depth ~ log2(F / leaf) + 1 */
#define LIST_EPS 1e-9  /* pointgrid._LIST_EPS */
#define LIST_RIVALS 8  /* pointgrid._LIST_RIVALS */
#define LIST_SORT 32   /* pointgrid._LIST_SORT */
#define GRID_SLACK 1e-12 /* pointgrid._GRID_SLACK */

static inline double max2(double a, double b) { return b > a ? b : a; }
static inline double min2(double a, double b) { return b < a ? b : a; }
static inline double max3(double a, double b, double c) { return max2(max2(a, b), c); }

/* ------------------------------------------------------------------------------------- box tree walk */
typedef struct {
    const double *lo, *hi;
    const int64_t *child, *start, *count, *order;
    const double *A, *AB, *AC, *C, *N, *R, *H;
    int prune;
    double tiny;
} bvh_t;

/* boxtree._triangle_point: distance and closest point q of face f to p (Ericson 5.1.5) */
static inline double triangle_point(double px, double py, double pz, int64_t f, const bvh_t *T, double *q)
{
    const double *a = T->A + 3 * f, *b = T->AB + 3 * f, *c = T->AC + 3 * f;
    double ax = a[0], ay = a[1], az = a[2];
    double bx = b[0], by = b[1], bz = b[2];
    double cx = c[0], cy = c[1], cz = c[2];
    double apx = px - ax, apy = py - ay, apz = pz - az;
    double d1 = bx * apx + by * apy + bz * apz;
    double d2 = cx * apx + cy * apy + cz * apz;
    double bpx = apx - bx, bpy = apy - by, bpz = apz - bz;
    double d3 = bx * bpx + by * bpy + bz * bpz;
    double d4 = cx * bpx + cy * bpy + cz * bpz;
    double cpx = apx - cx, cpy = apy - cy, cpz = apz - cz;
    double d5 = bx * cpx + by * cpy + bz * cpz;
    double d6 = cx * cpx + cy * cpy + cz * cpz;
    double va = d3 * d6 - d5 * d4;
    double vb = d5 * d2 - d1 * d6;
    double vc = d1 * d4 - d3 * d2;
    double s, t;
    if (d1 <= 0 && d2 <= 0)
        s = 0.0, t = 0.0;
    else if (d3 >= 0 && d4 <= d3)
        s = 1.0, t = 0.0;
    else if (vc <= 0 && d1 >= 0 && d3 <= 0)
        s = d1 / (d1 - d3), t = 0.0;
    else if (d6 >= 0 && d5 <= d6)
        s = 0.0, t = 1.0;
    else if (vb <= 0 && d2 >= 0 && d6 <= 0)
        s = 0.0, t = d2 / (d2 - d6);
    else if (va <= 0 && d4 - d3 >= 0 && d5 - d6 >= 0) {
        double w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        s = 1.0 - w, t = w;
    } else {
        double denom = va + vb + vc;
        s = vb / denom, t = vc / denom;
    }
    double qx = ax + s * bx + t * cx;
    double qy = ay + s * by + t * cy;
    double qz = az + s * bz + t * cz;
    q[0] = qx, q[1] = qy, q[2] = qz;
    double ex = px - qx, ey = py - qy, ez = pz - qz;
    return sqrt(ex * ex + ey * ey + ez * ez);
}

/* boxtree._box_d2 */
static inline double box_d2(const bvh_t *T, int64_t nd, double px, double py, double pz)
{
    const double *lo = T->lo + 3 * nd, *hi = T->hi + 3 * nd;
    double ex = max3(lo[0] - px, 0.0, px - hi[0]);
    double ey = max3(lo[1] - py, 0.0, py - hi[1]);
    double ez = max3(lo[2] - pz, 0.0, pz - hi[2]);
    return ex * ex + ey * ey + ez * ez;
}

/* boxtree._disk_d2 */
static inline double disk_d2(double px, double py, double pz, int64_t f, const bvh_t *T)
{
    const double *c = T->C + 3 * f, *n = T->N + 3 * f;
    double vx = px - c[0], vy = py - c[1], vz = pz - c[2];
    double h = vx * n[0] + vy * n[1] + vz * n[2];
    double g = sqrt(max2(vx * vx + vy * vy + vz * vz - h * h, 0.0)) - T->R[f];
    h = fabs(h) - T->H[f];
    return (h > 0.0 ? h * h : 0.0) + (g > 0.0 ? g * g : 0.0);
}

/* boxtree._bound_slack */
static inline double bound_slack(double px, double py, double pz, double tiny)
{
    return 4.0 * tiny + 1e-12 * (fabs(px) + fabs(py) + fabs(pz));
}

typedef struct {
    double d;
    int64_t f;
    double x[3];
} best_t;

/* boxtree._walk_point: the walk from the best face so far (b), listing the frontier into boxes/bkey
 * (cap entries; cap 0: no listing). Returns the number listed, -1 on overflow. */
static int64_t walk_point(double px, double py, double pz, best_t *b, int64_t *boxes, double *bkey, int64_t cap,
                          const bvh_t *T)
{
    int64_t stack[BVH_STACK];
    double sd2[BVH_STACK];
    int64_t nb = 0;
    int listing = cap > 0;
    stack[0] = 0;
    sd2[0] = box_d2(T, 0, px, py, pz);
    int64_t sp = 1;
    double slack = bound_slack(px, py, pz, T->tiny);
    double lim = b->d + T->tiny;
    double dlim = T->prune ? lim * (1.0 + 1e-12) + slack : INFINITY;
    double dlim2 = dlim * dlim;
    double q[3];
    while (sp > 0) {
        sp -= 1;
        int64_t nd = stack[sp];
        int leaf = T->child[2 * nd] < 0;
        int skip = sd2[sp] > lim * lim;
        if (listing && nb >= 0 && (leaf || skip)) {
            if (nb < cap) {
                boxes[nb] = nd, bkey[nb] = sd2[sp];
                nb += 1;
            } else
                nb = -1;
        }
        if (skip)
            continue;
        if (!leaf) {
            int64_t c0 = T->child[2 * nd], c1 = T->child[2 * nd + 1];
            double e0 = box_d2(T, c0, px, py, pz);
            if (c1 < 0) {
                stack[sp] = c0, sd2[sp] = e0;
                sp += 1;
                continue;
            }
            double e1 = box_d2(T, c1, px, py, pz);
            if (e0 <= e1) /* the nearer child on top: it tightens the bound first */
                stack[sp] = c1, sd2[sp] = e1, stack[sp + 1] = c0, sd2[sp + 1] = e0;
            else
                stack[sp] = c0, sd2[sp] = e0, stack[sp + 1] = c1, sd2[sp + 1] = e1;
            sp += 2;
            continue;
        }
        int64_t k1 = T->start[nd] + T->count[nd];
        for (int64_t k = T->start[nd]; k < k1; k++) {
            int64_t f = T->order[k];
            if (disk_d2(px, py, pz, f, T) > dlim2)
                continue;
            double dd = triangle_point(px, py, pz, f, T, q);
            if (dd < b->d || (dd == b->d && f < b->f)) {
                b->d = dd, b->f = f, b->x[0] = q[0], b->x[1] = q[1], b->x[2] = q[2];
                lim = b->d + T->tiny;
                if (T->prune) {
                    dlim = lim * (1.0 + 1e-12) + slack;
                    dlim2 = dlim * dlim;
                }
            }
        }
    }
    return nb;
}

/* boxtree._closest_kernel */
static void closest_kernel(int64_t n, const double *P, const int64_t *hint, const bvh_t *T, double *out_d,
                           double *out_x, int64_t *out_f)
{
    for (int64_t i = 0; i < n; i++) {
        double px = P[3 * i], py = P[3 * i + 1], pz = P[3 * i + 2];
        best_t b = {INFINITY, -1, {0.0, 0.0, 0.0}};
        if (hint[i] >= 0) {
            b.f = hint[i];
            b.d = triangle_point(px, py, pz, b.f, T, b.x);
        }
        walk_point(px, py, pz, &b, NULL, NULL, 0, T);
        out_d[i] = b.d, out_f[i] = b.f;
        out_x[3 * i] = b.x[0], out_x[3 * i + 1] = b.x[1], out_x[3 * i + 2] = b.x[2];
    }
}

/* boxtree._tracked_kernel (see there and BVHTracker); returns the number of points walked afresh */
static int64_t tracked_kernel(int64_t n, const double *P, const int64_t *prev, double *P0, int64_t *boxes,
                              double *bkey, int64_t *nbox, int64_t cap, double margin, const bvh_t *T,
                              double *out_d, double *out_x, int64_t *out_f)
{
    int64_t searched = 0;
    double q[3];
    const int prune = T->prune;
    for (int64_t i = 0; i < n; i++) {
        double px = P[3 * i], py = P[3 * i + 1], pz = P[3 * i + 2];
        best_t b = {INFINITY, -1, {0.0, 0.0, 0.0}};
        if (prev[i] >= 0) {
            b.f = prev[i];
            b.d = triangle_point(px, py, pz, b.f, T, b.x);
        }
        int64_t *bx = boxes + cap * i;
        double *bk = bkey + cap * i;
        int64_t nb = nbox[i];
        int ok = nb >= 0 && b.f >= 0;
        if (ok) {
            double ox = P0[3 * i], oy = P0[3 * i + 1], oz = P0[3 * i + 2];
            double dx = px - ox, dy = py - oy, dz = pz - oz;
            double moved = sqrt(dx * dx + dy * dy + dz * dz);
            int fresh = moved > margin; /* bounds from far away prune little: take them from here */
            if (fresh) {
                ox = px, oy = py, oz = pz;
                P0[3 * i] = px, P0[3 * i + 1] = py, P0[3 * i + 2] = pz;
                moved = 0.0;
            }
            double slack = bound_slack(px, py, pz, T->tiny) + 1e-12 * (b.d + moved);
            double lim = b.d + moved + slack, e = b.d + T->tiny, dlim = b.d * (1.0 + 1e-12) + slack;
            double lim2 = prune ? lim * lim : INFINITY, e2 = e * e, dlim2 = prune ? dlim * dlim : INFINITY;
            int64_t k = 0;
            while (k < nb) {
                int64_t nd = bx[k];
                double b2;
                if (fresh) {
                    b2 = box_d2(T, nd, px, py, pz);
                    bk[k] = b2;
                } else if (bk[k] > lim2) {
                    k += 1;
                    continue;
                } else
                    b2 = box_d2(T, nd, px, py, pz);
                if (b2 > e2) {
                    k += 1;
                    continue;
                }
                int64_t c0 = T->child[2 * nd];
                if (c0 >= 0) { /* open the box: its children here and at the end; node k is examined again */
                    int64_t c1 = T->child[2 * nd + 1];
                    if (c1 >= 0) {
                        if (nb == cap) {
                            ok = 0;
                            break;
                        }
                        bx[nb] = c1, bk[nb] = box_d2(T, c1, ox, oy, oz);
                        nb += 1;
                    }
                    bx[k] = c0, bk[k] = box_d2(T, c0, ox, oy, oz);
                    continue;
                }
                int64_t j1 = T->start[nd] + T->count[nd];
                for (int64_t j = T->start[nd]; j < j1; j++) {
                    int64_t f = T->order[j];
                    if (f == b.f || disk_d2(px, py, pz, f, T) > dlim2)
                        continue;
                    double dd = triangle_point(px, py, pz, f, T, q);
                    if (dd < b.d || (dd == b.d && f < b.f)) {
                        b.d = dd, b.f = f, b.x[0] = q[0], b.x[1] = q[1], b.x[2] = q[2];
                        lim = b.d + moved + slack, e = b.d + T->tiny, dlim = b.d * (1.0 + 1e-12) + slack;
                        lim2 = prune ? lim * lim : INFINITY, e2 = e * e, dlim2 = prune ? dlim * dlim : INFINITY;
                    }
                }
                k += 1;
            }
            if (ok)
                nbox[i] = nb;
        }
        if (!ok) { /* b.d, if finite, is an upper bound of the distance: the walk starts from it */
            searched += 1;
            nbox[i] = walk_point(px, py, pz, &b, bx, bk, cap, T);
            P0[3 * i] = px, P0[3 * i + 1] = py, P0[3 * i + 2] = pz;
        }
        out_d[i] = b.d, out_f[i] = b.f;
        out_x[3 * i] = b.x[0], out_x[3 * i + 1] = b.x[1], out_x[3 * i + 2] = b.x[2];
    }
    return searched;
}

/* ---------------------------------------------------------------------------------- nearest-point grids */
typedef struct {
    const double *geo;
    const int64_t *shape, *start;
    const double *pts;
    const int64_t *ids;
    const double *lgeo;
    const int64_t *lshape;
    const int32_t *lstart, *lst;
} grid_t;

/* pointgrid._nearer */
static inline void nearer(double px, double py, double pz, const grid_t *G, int64_t s, double *best, int64_t *bid)
{
    double dx = px - G->pts[3 * s];
    double dy = py - G->pts[3 * s + 1];
    double dz = pz - G->pts[3 * s + 2];
    double dd = dx * dx + dy * dy + dz * dz;
    if (dd < *best || (dd == *best && G->ids[s] < *bid))
        *best = dd, *bid = G->ids[s];
}

/* pointgrid._slab_bound */
static inline double slab_bound(double q, double lo, double hi, int64_t j, int64_t k, int64_t n, double h,
                                double tiny, double rest, double lb)
{
    if (j - k > 0) {
        double g = max3(q - (lo + (double)(j - k) * h + tiny), lo - q, 0.0);
        lb = min2(lb, g * g + rest);
    }
    if (j + k < n - 1) {
        double g = max3(lo + (double)(j + k + 1) * h - tiny - q, q - hi, 0.0);
        lb = min2(lb, g * g + rest);
    }
    return lb;
}

/* pointgrid._grid_kernel; returns the number of rows not finite, or -1 if a label is not a row of V */
static int64_t grid_kernel(int64_t n, const double *P, const grid_t *G, int64_t K, const double *V,
                           const double *Nv, double *out_d, int64_t *out_i, double *out_x, double *out_n)
{
    const double *geo = G->geo;
    double lo0 = geo[0], lo1 = geo[1], lo2 = geo[2];
    double hi0 = geo[3], hi1 = geo[4], hi2 = geo[5];
    double h = geo[6], inv_h = geo[7], tiny = geo[8];
    int64_t n0 = G->shape[0], n1 = G->shape[1], n2 = G->shape[2];
    int64_t a0 = G->shape[3], a1 = G->shape[4], a2 = G->shape[5];
    double llx = G->lgeo[0], lly = G->lgeo[1], llz = G->lgeo[2], linv = G->lgeo[4];
    int64_t m0 = G->lshape[0], m1 = G->lshape[1], m2 = G->lshape[2];
    const double shrink = 1.0 - GRID_SLACK;
    const int64_t *start = G->start;
    int gather = K > 0;
    int64_t bad = 0;
    for (int64_t i = 0; i < n; i++) {
        const double *p = P + 3 * i;
        double px = p[0], py = p[1], pz = p[2];
        if (!(fabs(px) + fabs(py) + fabs(pz) < INFINITY)) { /* nan or inf */
            bad += 1;
            out_d[i] = NAN, out_i[i] = -1;
            continue;
        }
        double best = INFINITY;
        int64_t bid = -1;
        double fx = (px - llx) * linv, fy = (py - lly) * linv, fz = (pz - llz) * linv;
        if (0.0 <= fx && fx < (double)m0 && 0.0 <= fy && fy < (double)m1 && 0.0 <= fz && fz < (double)m2) {
            int64_t cell = ((int64_t)fx * m1 + (int64_t)fy) * m2 + (int64_t)fz;
            for (int64_t t = G->lstart[cell]; t < G->lstart[cell + 1]; t++)
                nearer(px, py, pz, G, G->lst[t], &best, &bid);
        } else { /* rings of the point grid */
            double q0 = p[a0], q1 = p[a1], q2 = p[a2];
            double c0 = min2(max2(q0, lo0), hi0), c1 = min2(max2(q1, lo1), hi1), c2 = min2(max2(q2, lo2), hi2);
            double e0 = (q0 - c0) * (q0 - c0), e1 = (q1 - c1) * (q1 - c1), e2 = (q2 - c2) * (q2 - c2);
            int64_t j0 = (int64_t)((c0 - lo0) * inv_h), j1 = (int64_t)((c1 - lo1) * inv_h),
                    j2 = (int64_t)((c2 - lo2) * inv_h);
            if (j0 > n0 - 1) j0 = n0 - 1;
            if (j1 > n1 - 1) j1 = n1 - 1;
            if (j2 > n2 - 1) j2 = n2 - 1;
            int64_t k = 0;
            for (;;) {
                int64_t x_a = j0 - k > 0 ? j0 - k : 0, x_b = j0 + k < n0 - 1 ? j0 + k : n0 - 1;
                int64_t y_a = j1 - k > 0 ? j1 - k : 0, y_b = j1 + k < n1 - 1 ? j1 + k : n1 - 1;
                int64_t z_a = j2 - k > 0 ? j2 - k : 0, z_b = j2 + k < n2 - 1 ? j2 + k : n2 - 1;
                for (int64_t i0 = x_a; i0 <= x_b; i0++) {
                    double g = max3(lo0 + (double)i0 * h - tiny - q0, 0.0, q0 - (lo0 + (double)(i0 + 1) * h + tiny));
                    double g0 = g * g;
                    if ((g0 + e1 + e2) * shrink > best)
                        continue;
                    int side0 = i0 == j0 - k || i0 == j0 + k;
                    for (int64_t i1 = y_a; i1 <= y_b; i1++) {
                        g = max3(lo1 + (double)i1 * h - tiny - q1, 0.0, q1 - (lo1 + (double)(i1 + 1) * h + tiny));
                        double g01 = g0 + g * g;
                        if ((g01 + e2) * shrink > best)
                            continue;
                        int64_t base = (i0 * n1 + i1) * n2;
                        int full = side0 || i1 == j1 - k || i1 == j1 + k;
                        for (int run = 0; run < 2; run++) { /* the whole row on the ring's sides, else its end cells */
                            int64_t r_a, r_b;
                            if (full) {
                                if (run == 1)
                                    break;
                                r_a = z_a, r_b = z_b;
                            } else if (run == 0) {
                                if (j2 - k < 0)
                                    continue;
                                r_a = r_b = j2 - k;
                            } else {
                                if (j2 + k > n2 - 1)
                                    continue;
                                r_a = r_b = j2 + k;
                            }
                            g = max3(lo2 + (double)r_a * h - tiny - q2, 0.0, q2 - (lo2 + (double)(r_b + 1) * h + tiny));
                            if ((g01 + g * g) * shrink > best)
                                continue;
                            for (int64_t s = start[base + r_a]; s < start[base + r_b + 1]; s++)
                                nearer(px, py, pz, G, s, &best, &bid);
                        }
                    }
                }
                /* stop: the unscanned points lie in slabs of the box beyond the scanned cube */
                double lb = slab_bound(q0, lo0, hi0, j0, k, n0, h, tiny, e1 + e2, INFINITY);
                lb = slab_bound(q1, lo1, hi1, j1, k, n1, h, tiny, e0 + e2, lb);
                lb = slab_bound(q2, lo2, hi2, j2, k, n2, h, tiny, e0 + e1, lb);
                if (lb == INFINITY || best < lb * shrink)
                    break;
                k += 1;
            }
        }
        out_d[i] = sqrt(best), out_i[i] = bid;
        if (gather) {
            if (bid < 0 || bid >= K)
                return -1;
            for (int c = 0; c < 3; c++) {
                out_x[3 * i + c] = V[3 * bid + c];
                out_n[3 * i + c] = Nv[3 * bid + c];
            }
        }
    }
    return bad;
}

/* stable merge sort of idx[0:n] (int32) by key[0:n] (ascending; equal keys keep their order) */
static void sort_by_key(int32_t *idx, double *key, int64_t n, int32_t *tidx, double *tkey)
{
    for (int64_t w = 1; w < n; w *= 2) {
        for (int64_t a = 0; a < n; a += 2 * w) {
            int64_t m = a + w < n ? a + w : n, e = a + 2 * w < n ? a + 2 * w : n, i = a, j = m, o = a;
            while (i < m && j < e) {
                if (key[j] < key[i])
                    tidx[o] = idx[j], tkey[o++] = key[j++];
                else
                    tidx[o] = idx[i], tkey[o++] = key[i++];
            }
            while (i < m)
                tidx[o] = idx[i], tkey[o++] = key[i++];
            while (j < e)
                tidx[o] = idx[j], tkey[o++] = key[j++];
        }
        memcpy(idx, tidx, (size_t)n * sizeof(int32_t));
        memcpy(key, tkey, (size_t)n * sizeof(double));
    }
}

/* pointgrid._grid_list_kernel. Returns the list (malloc'd, *n_list entries) and fills out_start (D + 1);
 * over budget: NULL with out_start[0] = -1 and *n_list = 0; out of memory: NULL with *n_list = -1. */
static int32_t *list_kernel(const double *lgeo, const int64_t *ldims, int64_t levels, int64_t budget, int64_t M,
                            const double *pts, int32_t *out_start, int64_t *n_list)
{
    double llo0 = lgeo[0], llo1 = lgeo[1], llo2 = lgeo[2];
    double h = lgeo[3], tiny = lgeo[5];
    int64_t *cur_start = malloc(2 * sizeof(int64_t));
    int32_t *cur = malloc((size_t)(M > 0 ? M : 1) * sizeof(int32_t));
    double *buf = malloc((size_t)(M > 0 ? M : 1) * 10 * sizeof(double));
    int32_t *ts = malloc((size_t)(M > 0 ? M : 1) * sizeof(int32_t));
    int32_t *nxt = NULL;
    int64_t *nxt_start = NULL;
    *n_list = -1;
    if (!cur_start || !cur || !buf || !ts)
        goto fail;
    double *bx = buf, *by = buf + M, *bz = buf + 2 * M, *b2 = buf + 3 * M, *bm = buf + 4 * M;
    double *tx = buf + 5 * M, *ty = buf + 6 * M, *tz = buf + 7 * M, *t2 = buf + 8 * M, *tm = buf + 9 * M;
    double rx[LIST_RIVALS], ry[LIST_RIVALS], rz[LIST_RIVALS], r2[LIST_RIVALS];
    cur_start[0] = 0, cur_start[1] = M;
    for (int64_t j = 0; j < M; j++)
        cur[j] = (int32_t)j;
    int64_t n_cur = M, p1 = 1, p2 = 1, d = 0;
    for (int64_t lev = levels - 1; lev >= 0; lev--) {
        double size = h * (double)((int64_t)1 << lev);
        double hw = 0.5 * size + tiny;
        double hw2 = 2.0 * hw, e4 = 4.0 * hw * hw;
        int64_t m0 = (ldims[0] + ((int64_t)1 << lev) - 1) >> lev;
        int64_t m1 = (ldims[1] + ((int64_t)1 << lev) - 1) >> lev;
        int64_t m2 = (ldims[2] + ((int64_t)1 << lev) - 1) >> lev;
        nxt_start = malloc((size_t)(m0 * m1 * m2 + 1) * sizeof(int64_t));
        int64_t cap = 2 * n_cur > 1024 ? 2 * n_cur : 1024;
        nxt = malloc((size_t)cap * sizeof(int32_t));
        if (!nxt_start || !nxt)
            goto fail;
        int64_t n_out = 0;
        d = 0;
        nxt_start[0] = 0;
        for (int64_t i0 = 0; i0 < m0; i0++) {
            double cx = llo0 + ((double)i0 + 0.5) * size;
            for (int64_t i1 = 0; i1 < m1; i1++) {
                double cy = llo1 + ((double)i1 + 0.5) * size;
                for (int64_t i2 = 0; i2 < m2; i2++) {
                    double cz = llo2 + ((double)i2 + 0.5) * size;
                    int64_t par = ((i0 >> 1) * p1 + (i1 >> 1)) * p2 + (i2 >> 1);
                    int64_t a = cur_start[par];
                    int64_t nb = cur_start[par + 1] - a;
                    double w2 = INFINITY;
                    int64_t jw = 0;
                    for (int64_t j = 0; j < nb; j++) { /* the parent list, and its point nearest the centre */
                        int64_t s = cur[a + j];
                        double vx = pts[3 * s] - cx, vy = pts[3 * s + 1] - cy, vz = pts[3 * s + 2] - cz;
                        double v2 = vx * vx + vy * vy + vz * vz;
                        bx[j] = vx, by[j] = vy, bz[j] = vz, b2[j] = v2;
                        if (v2 < w2)
                            w2 = v2, jw = j;
                    }
                    double wx = bx[jw], wy = by[jw], wz = bz[jw];
                    for (int64_t j = 0; j < nb; j++) /* the test against the nearest point */
                        bm[j] = (b2[j] - w2 - hw2 * (fabs(wx - bx[j]) + fabs(wy - by[j]) + fabs(wz - bz[j]))
                                 - LIST_EPS * (b2[j] + w2 + e4));
                    int64_t nn = 0, nr = 0;
                    for (int64_t j = 0; j < nb; j++) { /* its survivors; the rivals are those nearest the centre */
                        if (bm[j] > 0.0)
                            continue;
                        double v2 = b2[j];
                        ts[nn] = cur[a + j], tx[nn] = bx[j], ty[nn] = by[j], tz[nn] = bz[j], t2[nn] = v2;
                        tm[nn] = -INFINITY;
                        nn += 1;
                        if (nr < LIST_RIVALS || v2 < r2[nr - 1]) {
                            int64_t k = nr < LIST_RIVALS - 1 ? nr : LIST_RIVALS - 1;
                            while (k > 0 && r2[k - 1] > v2) {
                                rx[k] = rx[k - 1], ry[k] = ry[k - 1], rz[k] = rz[k - 1], r2[k] = r2[k - 1];
                                k -= 1;
                            }
                            rx[k] = bx[j], ry[k] = by[j], rz[k] = bz[j], r2[k] = v2;
                            nr = nr + 1 < LIST_RIVALS ? nr + 1 : LIST_RIVALS;
                        }
                    }
                    for (int64_t r = 0; r < nr; r++) { /* the survivors against every rival */
                        double ux = rx[r], uy = ry[r], uz = rz[r], u2 = r2[r];
                        for (int64_t p = 0; p < nn; p++) {
                            double f = t2[p] - u2 - hw2 * (fabs(ux - tx[p]) + fabs(uy - ty[p]) + fabs(uz - tz[p]));
                            tm[p] = max2(tm[p], f - LIST_EPS * (t2[p] + u2 + e4));
                        }
                    }
                    if (n_out + nn > budget) { /* pathological (e.g. most points equidistant from many cells) */
                        out_start[0] = -1;
                        *n_list = 0;
                        goto fail;
                    }
                    if (n_out + nn > cap) {
                        int64_t grown = 2 * cap + nn < budget ? 2 * cap + nn : budget;
                        int32_t *g = realloc(nxt, (size_t)grown * sizeof(int32_t));
                        if (!g)
                            goto fail;
                        nxt = g, cap = grown;
                    }
                    int64_t first = n_out;
                    for (int64_t p = 0; p < nn; p++)
                        if (tm[p] <= 0.0) {
                            nxt[n_out] = ts[p], bm[n_out - first] = t2[p];
                            n_out += 1;
                        }
                    int64_t nk = n_out - first;
                    if (lev == 0 && nk > LIST_SORT) /* long lists (rare: equidistant points) */
                        sort_by_key(nxt + first, bm, nk, (int32_t *)ts, tx);
                    else if (lev == 0) { /* insertion sort by distance to the centre */
                        for (int64_t p = 1; p < nk; p++) {
                            int32_t s = nxt[first + p];
                            double v2 = bm[p];
                            int64_t k = p;
                            while (k > 0 && bm[k - 1] > v2) {
                                nxt[first + k] = nxt[first + k - 1], bm[k] = bm[k - 1];
                                k -= 1;
                            }
                            nxt[first + k] = s, bm[k] = v2;
                        }
                    }
                    d += 1;
                    nxt_start[d] = n_out;
                }
            }
        }
        free(cur);
        free(cur_start);
        cur = nxt, cur_start = nxt_start, n_cur = n_out;
        nxt = NULL, nxt_start = NULL;
        p1 = m1, p2 = m2;
    }
    if (levels <= 0)
        d = 1;
    for (int64_t j = 0; j <= d; j++)
        out_start[j] = (int32_t)cur_start[j];
    free(cur_start);
    free(buf);
    free(ts);
    *n_list = n_cur;
    return cur;
fail:
    free(cur_start);
    free(cur);
    free(buf);
    free(ts);
    free(nxt);
    free(nxt_start);
    return NULL;
}

/* ------------------------------------------------------------------------------------ registration */
/* icp._normal_equations_loop for the m nodes of one pose: centre (3), H (36), g (6), *L */
static void normal_equations(int64_t m, const double *y, const double *c, const double *nrm, double beta,
                             double *centre, double *H, double *g, double *L)
{
    double cx = 0.0, cy = 0.0, cz = 0.0;
    for (int64_t k = 0; k < m; k++) {
        cx += y[3 * k];
        cy += y[3 * k + 1];
        cz += y[3 * k + 2];
    }
    cx = cx / (double)m, cy = cy / (double)m, cz = cz / (double)m;
    centre[0] = cx, centre[1] = cy, centre[2] = cz;
    for (int i = 0; i < 6; i++) {
        g[i] = 0.0;
        for (int j = 0; j < 6; j++)
            H[6 * i + j] = 0.0;
    }
    double sq = 0.0, qq[9] = {0}, qs[3] = {0}, gq[3] = {0}, es[3] = {0}, J[6];
    for (int64_t k = 0; k < m; k++) {
        const double *yk = y + 3 * k, *ck = c + 3 * k, *nk = nrm + 3 * k;
        double qx = yk[0] - cx, qy = yk[1] - cy, qz = yk[2] - cz;
        double ex = yk[0] - ck[0], ey = yk[1] - ck[1], ez = yk[2] - ck[2];
        double nx = nk[0], ny = nk[1], nz = nk[2];
        double r = ex * nx + ey * ny + ez * nz;
        J[0] = qy * nz - qz * ny, J[1] = qz * nx - qx * nz, J[2] = qx * ny - qy * nx;
        J[3] = nx, J[4] = ny, J[5] = nz;
        for (int i = 0; i < 6; i++) {
            g[i] += J[i] * r;
            for (int j = 0; j < 6; j++)
                H[6 * i + j] += J[i] * J[j];
        }
        sq += qx * qx + qy * qy + qz * qz;
        double qv[3] = {qx, qy, qz};
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++)
                qq[3 * i + j] += qv[i] * qv[j];
        qs[0] += qx;
        qs[1] += qy;
        qs[2] += qz;
        gq[0] += qy * ez - qz * ey;
        gq[1] += qz * ex - qx * ez;
        gq[2] += qx * ey - qy * ex;
        es[0] += ex;
        es[1] += ey;
        es[2] += ez;
    }
    *L = sqrt(sq / (double)m);
    if (beta != 0.0) {
        for (int i = 0; i < 3; i++) {
            for (int j = 0; j < 3; j++)
                H[6 * i + j] += beta * ((i == j ? sq : 0.0) - qq[3 * i + j]);
            H[6 * (3 + i) + 3 + i] += beta * (double)m;
            g[i] += beta * gq[i];
            g[3 + i] += beta * es[i];
        }
        H[6 * 0 + 4] -= beta * qs[2];
        H[6 * 0 + 5] += beta * qs[1];
        H[6 * 1 + 3] += beta * qs[2];
        H[6 * 1 + 5] -= beta * qs[0];
        H[6 * 2 + 3] -= beta * qs[1];
        H[6 * 2 + 4] += beta * qs[0];
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++)
                H[6 * (3 + j) + i] = H[6 * i + 3 + j];
    }
}

/* icp._solve_compose_pose; out[0..2] = gain, |w|, |tau| */
static void solve_compose_pose(const double *H, const double *g, double L, const double *centre, int64_t m,
                               double damping, const double *R, const double *t, double *R_out, double *t_out,
                               double *out)
{
    double Ls = L + 1e-300;
    double D[6] = {Ls, Ls, Ls, 1.0, 1.0, 1.0};
    double A[6][7], Hs[6][6], gs[6], s[6];
    double tr = 0.0;
    for (int i = 0; i < 6; i++) {
        gs[i] = g[i] / D[i];
        for (int j = 0; j < 6; j++)
            Hs[i][j] = H[6 * i + j] / (D[i] * D[j]);
        tr += Hs[i][i];
    }
    double lam = damping / 6.0 * tr + 1e-12;
    for (int i = 0; i < 6; i++) {
        for (int j = 0; j < 6; j++)
            A[i][j] = Hs[i][j];
        A[i][i] += lam;
        A[i][6] = -gs[i];
    }
    for (int k = 0; k < 6; k++) {
        int p = k;
        for (int i = k + 1; i < 6; i++)
            if (fabs(A[i][k]) > fabs(A[p][k]))
                p = i;
        if (p != k)
            for (int j = 0; j < 7; j++) {
                double v = A[k][j];
                A[k][j] = A[p][j], A[p][j] = v;
            }
        for (int i = k + 1; i < 6; i++) {
            double f = A[i][k] / A[k][k];
            for (int j = k; j < 7; j++)
                A[i][j] -= f * A[k][j];
        }
    }
    for (int i = 5; i >= 0; i--) {
        double v = A[i][6];
        for (int j = i + 1; j < 6; j++)
            v -= A[i][j] * s[j];
        s[i] = v / A[i][i];
    }
    double gsum = 0.0, quad = 0.0;
    for (int i = 0; i < 6; i++) {
        gsum += gs[i] * s[i];
        double hs = 0.0;
        for (int j = 0; j < 6; j++)
            hs += Hs[i][j] * s[j];
        quad += s[i] * hs;
    }
    double gain = -(2.0 * gsum + quad) / (double)m;
    double w0 = s[0] / D[0], w1 = s[1] / D[1], w2 = s[2] / D[2];
    double th = sqrt(w0 * w0 + w1 * w1 + w2 * w2), a, b;
    if (th > 1e-8) {
        a = sin(th) / th;
        b = (1.0 - cos(th)) / (th * th);
    } else {
        a = 1.0 - th * th / 6.0;
        b = 0.5 - th * th / 24.0;
    }
    double K[3][3] = {{0.0, -w2, w1}, {w2, 0.0, -w0}, {-w1, w0, 0.0}}, dR[3][3];
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) {
            double kk = 0.0;
            for (int l = 0; l < 3; l++)
                kk += K[i][l] * K[l][j];
            dR[i][j] = (i == j ? 1.0 : 0.0) + a * K[i][j] + b * kk;
        }
    for (int i = 0; i < 3; i++) {
        for (int j = 0; j < 3; j++) {
            double v = 0.0;
            for (int l = 0; l < 3; l++)
                v += dR[i][l] * R[3 * l + j];
            R_out[3 * i + j] = v;
        }
        double v = 0.0;
        for (int l = 0; l < 3; l++)
            v += dR[i][l] * (t[l] - centre[l]);
        t_out[i] = v + centre[i] + s[3 + i];
    }
    out[0] = gain, out[1] = th, out[2] = sqrt(s[3] * s[3] + s[4] * s[4] + s[5] * s[5]);
}

/* x (k, 3) moved by R (3, 3), t (3): registration's y_out rows */
static void move_points(int64_t k, const double *x, const double *R, const double *t, double *out)
{
    for (int64_t j = 0; j < k; j++)
        for (int i = 0; i < 3; i++)
            out[3 * j + i] = x[3 * j] * R[3 * i] + x[3 * j + 1] * R[3 * i + 1] + x[3 * j + 2] * R[3 * i + 2] + t[i];
}

/* --------------------------------------------------------------------------- Python entry points */
enum { F64, I64, I32 };
static const char *const KIND_NAME[] = {"float64", "int64", "int32"};

/* the buffer of args[at] as a C-contiguous array of kind with n elements (n < 0: any number); returns its
 * element count, or -1 with TypeError / ValueError naming fn and the argument */
static Py_ssize_t take(PyObject *o, Py_buffer *v, int kind, int writable, Py_ssize_t n, const char *fn,
                       const char *name)
{
    v->obj = NULL;
    if (PyObject_GetBuffer(o, v, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0))) {
        v->obj = NULL;
        PyErr_Clear();
        PyErr_Format(PyExc_TypeError, "%s: %s must be a C-contiguous%s numpy array of %s, got %.100s", fn, name,
                     writable ? " writable" : "", KIND_NAME[kind], Py_TYPE(o)->tp_name);
        return -1;
    }
    const char *f = v->format ? v->format : "B";
    if (*f == '@' || *f == '=' || *f == '<')
        f++;
    int ok = f[1] == 0 && ((kind == F64 && f[0] == 'd') || (kind == I64 && v->itemsize == 8 && (f[0] == 'l' || f[0] == 'q')) ||
                           (kind == I32 && v->itemsize == 4 && (f[0] == 'i' || f[0] == 'l')));
    if (!ok) {
        PyErr_Format(PyExc_TypeError, "%s: %s must be an array of %s, got format '%s'", fn, name, KIND_NAME[kind],
                     v->format ? v->format : "B");
        PyBuffer_Release(v);
        v->obj = NULL;
        return -1;
    }
    Py_ssize_t got = v->len / v->itemsize;
    if (n >= 0 && got != n) {
        PyErr_Format(PyExc_ValueError, "%s: %s must hold %zd values, got %zd", fn, name, n, got);
        PyBuffer_Release(v);
        v->obj = NULL;
        return -1;
    }
    return got;
}
static void release(Py_buffer *v, int n)
{
    for (int i = 0; i < n; i++)
        if (v[i].obj)
            PyBuffer_Release(&v[i]);
}
static int nargs_are(Py_ssize_t nargs, Py_ssize_t want, const char *fn)
{
    if (nargs == want)
        return 1;
    PyErr_Format(PyExc_TypeError, "%s takes %zd arguments, got %zd", fn, want, nargs);
    return 0;
}
static int take_double(PyObject *o, double *x, const char *fn, const char *name)
{
    *x = PyFloat_AsDouble(o);
    if (*x == -1.0 && PyErr_Occurred()) {
        PyErr_Clear();
        PyErr_Format(PyExc_TypeError, "%s: %s must be a number, got %.100s", fn, name, Py_TYPE(o)->tp_name);
        return -1;
    }
    return 0;
}
static int take_int(PyObject *o, int64_t *x, const char *fn, const char *name)
{
    long long v = PyLong_AsLongLong(o);
    if (v == -1 && PyErr_Occurred()) {
        PyErr_Clear();
        PyErr_Format(PyExc_TypeError, "%s: %s must be an integer, got %.100s", fn, name, Py_TYPE(o)->tp_name);
        return -1;
    }
    *x = (int64_t)v;
    return 0;
}
#define TAKE(i, kind, wr, n, name) (take(args[i], &v[i], kind, wr, n, FN, name))
#define FAIL(nv)                                                                                              \
    do {                                                                                                      \
        release(v, nv);                                                                                       \
        return NULL;                                                                                          \
    } while (0)

/* the box tree and face arrays, args[first .. first + 12] (lo hi child start count order A AB AC C N R H),
 * then prune and tiny; returns the number of faces F or -1 */
static Py_ssize_t take_tree(PyObject *const *args, int first, Py_buffer *v, bvh_t *T, const char *FN)
{
    Py_ssize_t N, F;
    static const char *const names[] = {"lo", "hi", "child", "start", "count", "order", "A", "AB", "AC", "C", "N",
                                        "R", "H"};
    if ((N = take(args[first + 3], &v[first + 3], I64, 0, -1, FN, "start")) < 0)
        return -1;
    if ((F = take(args[first + 5], &v[first + 5], I64, 0, -1, FN, "order")) < 0)
        return -1;
    if (N < 1 || F < 1) {
        PyErr_Format(PyExc_ValueError, "%s: empty box tree (%zd nodes, %zd faces)", FN, N, F);
        return -1;
    }
    const int kinds[13] = {F64, F64, I64, I64, I64, I64, F64, F64, F64, F64, F64, F64, F64};
    const Py_ssize_t sizes[13] = {3 * N, 3 * N, 2 * N, N, N, F, 3 * F, 3 * F, 3 * F, 3 * F, 3 * F, F, F};
    for (int i = 0; i < 13; i++)
        if (i != 3 && i != 5 && take(args[first + i], &v[first + i], kinds[i], 0, sizes[i], FN, names[i]) < 0)
            return -1;
    T->lo = v[first].buf, T->hi = v[first + 1].buf, T->child = v[first + 2].buf, T->start = v[first + 3].buf;
    T->count = v[first + 4].buf, T->order = v[first + 5].buf, T->A = v[first + 6].buf, T->AB = v[first + 7].buf;
    T->AC = v[first + 8].buf, T->C = v[first + 9].buf, T->N = v[first + 10].buf, T->R = v[first + 11].buf;
    T->H = v[first + 12].buf;
    int prune = PyObject_IsTrue(args[first + 13]);
    if (prune < 0)
        return -1;
    T->prune = prune;
    if (take_double(args[first + 14], &T->tiny, FN, "tiny"))
        return -1;
    return F;
}

static int faces_in_range(const int64_t *f, Py_ssize_t n, Py_ssize_t F, const char *fn, const char *name)
{
    for (Py_ssize_t i = 0; i < n; i++)
        if (f[i] < -1 || f[i] >= F) {
            PyErr_Format(PyExc_ValueError, "%s: %s[%zd] = %lld is not a face index in -1..%zd", fn, name, i,
                         (long long)f[i], F - 1);
            return 0;
        }
    return 1;
}

/* bvh_closest(P, hint, lo, hi, child, start, count, order, A, AB, AC, C, N, R, H, prune, tiny, out_d, out_x,
 * out_f): boxtree._closest_kernel */
static PyObject *py_bvh_closest(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    const char *FN = "bvh_closest";
    if (!nargs_are(nargs, 20, FN))
        return NULL;
    Py_buffer v[20] = {{0}};
    Py_ssize_t n3 = TAKE(0, F64, 0, -1, "P");
    if (n3 < 0)
        FAIL(20);
    if (n3 % 3) {
        PyErr_Format(PyExc_ValueError, "%s: P must be (n, 3), got %zd values", FN, n3);
        FAIL(20);
    }
    Py_ssize_t n = n3 / 3;
    bvh_t T;
    Py_ssize_t F = take_tree(args, 2, v, &T, FN);
    if (F < 0 || TAKE(1, I64, 0, n, "hint") < 0 || TAKE(17, F64, 1, n, "out_d") < 0 ||
        TAKE(18, F64, 1, 3 * n, "out_x") < 0 || TAKE(19, I64, 1, n, "out_f") < 0 ||
        !faces_in_range(v[1].buf, n, F, FN, "hint"))
        FAIL(20);
    Py_BEGIN_ALLOW_THREADS
    closest_kernel(n, v[0].buf, v[1].buf, &T, v[17].buf, v[18].buf, v[19].buf);
    Py_END_ALLOW_THREADS
    release(v, 20);
    Py_RETURN_NONE;
}

/* bvh_tracked(P, prev, P0, boxes, bkey, nbox, margin, lo, ..., H, prune, tiny, out_d, out_x, out_f) -> walked:
 * boxtree._tracked_kernel */
static PyObject *py_bvh_tracked(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    const char *FN = "bvh_tracked";
    if (!nargs_are(nargs, 25, FN))
        return NULL;
    Py_buffer v[25] = {{0}};
    Py_ssize_t n3 = TAKE(0, F64, 0, -1, "P");
    if (n3 < 0)
        FAIL(25);
    if (n3 % 3) {
        PyErr_Format(PyExc_ValueError, "%s: P must be (n, 3), got %zd values", FN, n3);
        FAIL(25);
    }
    Py_ssize_t n = n3 / 3, nb;
    double margin;
    bvh_t T;
    Py_ssize_t F = take_tree(args, 7, v, &T, FN);
    if (F < 0 || TAKE(1, I64, 0, n, "prev") < 0 || TAKE(2, F64, 1, 3 * n, "P0") < 0 ||
        (nb = TAKE(3, I64, 1, -1, "boxes")) < 0 || TAKE(5, I64, 1, n, "nbox") < 0 ||
        take_double(args[6], &margin, FN, "margin") || TAKE(22, F64, 1, n, "out_d") < 0 ||
        TAKE(23, F64, 1, 3 * n, "out_x") < 0 || TAKE(24, I64, 1, n, "out_f") < 0 ||
        !faces_in_range(v[1].buf, n, F, FN, "prev"))
        FAIL(25);
    Py_ssize_t cap = n ? nb / n : 0;
    if (n && (cap < 1 || cap * n != nb)) {
        PyErr_Format(PyExc_ValueError, "%s: boxes must be (n, capacity), capacity >= 1, got %zd values for n = %zd",
                     FN, nb, n);
        FAIL(25);
    }
    if (TAKE(4, F64, 1, nb, "bkey") < 0)
        FAIL(25);
    const int64_t *nbox = v[5].buf;
    for (Py_ssize_t i = 0; i < n; i++)
        if (nbox[i] > cap) {
            PyErr_Format(PyExc_ValueError, "%s: nbox[%zd] = %lld exceeds the capacity %zd", FN, i,
                         (long long)nbox[i], cap);
            FAIL(25);
        }
    int64_t walked;
    Py_BEGIN_ALLOW_THREADS
    walked = tracked_kernel(n, v[0].buf, v[1].buf, v[2].buf, v[3].buf, v[4].buf, v[5].buf, cap, margin, &T,
                            v[22].buf, v[23].buf, v[24].buf);
    Py_END_ALLOW_THREADS
    release(v, 25);
    return PyLong_FromLongLong(walked);
}

/* grid_query(P, geo, shape, start, pts, ids, lgeo, lshape, lstart, lst, V, N, out_d, out_i, out_x, out_n)
 * -> rows not finite: pointgrid._grid_kernel */
static PyObject *py_grid_query(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    const char *FN = "grid_query";
    if (!nargs_are(nargs, 16, FN))
        return NULL;
    Py_buffer v[16] = {{0}};
    Py_ssize_t n3, M, K3, L, C;
    grid_t G;
    if ((n3 = TAKE(0, F64, 0, -1, "P")) < 0 || TAKE(1, F64, 0, 9, "geo") < 0 || TAKE(2, I64, 0, 6, "shape") < 0 ||
        TAKE(6, F64, 0, 6, "list_geo") < 0 || TAKE(7, I64, 0, 3, "list_shape") < 0 ||
        (M = TAKE(5, I64, 0, -1, "ids")) < 0 || TAKE(4, F64, 0, 3 * M, "points") < 0 ||
        (L = TAKE(9, I32, 0, -1, "list")) < 0 || (K3 = TAKE(10, F64, 0, -1, "V")) < 0 ||
        TAKE(11, F64, 0, K3, "N") < 0)
        FAIL(16);
    if (n3 % 3 || K3 % 3) {
        PyErr_Format(PyExc_ValueError, "%s: P and V must be (n, 3), got %zd and %zd values", FN, n3, K3);
        FAIL(16);
    }
    const int64_t *sh = v[2].buf, *lsh = v[7].buf;
    for (int i = 0; i < 3; i++)
        if (sh[i] < 1 || sh[3 + i] < 0 || sh[3 + i] > 2 || lsh[i] < 0) {
            PyErr_Format(PyExc_ValueError, "%s: shape or list_shape out of range", FN);
            FAIL(16);
        }
    C = (Py_ssize_t)(sh[0] * sh[1] * sh[2]);
    Py_ssize_t D = (Py_ssize_t)(lsh[0] * lsh[1] * lsh[2]);
    Py_ssize_t n = n3 / 3, K = K3 / 3, xn = K ? 3 * n : 0;
    if (TAKE(3, I64, 0, C + 1, "start") < 0 || TAKE(8, I32, 0, D + 1, "list_start") < 0 ||
        TAKE(12, F64, 1, n, "out_d") < 0 || TAKE(13, I64, 1, n, "out_i") < 0 || TAKE(14, F64, 1, xn, "out_x") < 0 ||
        TAKE(15, F64, 1, xn, "out_n") < 0)
        FAIL(16);
    const int64_t *st = v[3].buf;
    const int32_t *ls = v[8].buf;
    if (st[0] != 0 || st[C] != M || (D && (ls[0] != 0 || ls[D] != L)) || M < 1) {
        PyErr_Format(PyExc_ValueError, "%s: start / list_start do not span points / list", FN);
        FAIL(16);
    }
    G.geo = v[1].buf, G.shape = sh, G.start = st, G.pts = v[4].buf, G.ids = v[5].buf, G.lgeo = v[6].buf;
    G.lshape = lsh, G.lstart = ls, G.lst = v[9].buf;
    int64_t bad;
    Py_BEGIN_ALLOW_THREADS
    bad = grid_kernel(n, v[0].buf, &G, K, v[10].buf, v[11].buf, v[12].buf, v[13].buf, v[14].buf, v[15].buf);
    Py_END_ALLOW_THREADS
    release(v, 16);
    if (bad < 0) {
        PyErr_Format(PyExc_ValueError, "%s: a grid label is not a row of V (%zd rows)", FN, K);
        return NULL;
    }
    return PyLong_FromLongLong(bad);
}

/* grid_lists(lgeo, ldims, levels, budget, pts, out_start) -> bytearray of the int32 list:
 * pointgrid._grid_list_kernel */
static PyObject *py_grid_lists(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    const char *FN = "grid_lists";
    if (!nargs_are(nargs, 6, FN))
        return NULL;
    Py_buffer v[6] = {{0}};
    int64_t levels, budget, n_list;
    Py_ssize_t M3;
    if (TAKE(0, F64, 0, 6, "lgeo") < 0 || TAKE(1, I64, 0, 3, "ldims") < 0 ||
        take_int(args[2], &levels, FN, "levels") || take_int(args[3], &budget, FN, "budget") ||
        (M3 = TAKE(4, F64, 0, -1, "pts")) < 0)
        FAIL(6);
    const int64_t *dims = v[1].buf;
    if (M3 % 3 || M3 == 0 || levels < 0 || levels > 40 || dims[0] < 1 || dims[1] < 1 || dims[2] < 1 ||
        (levels > 0 && (dims[0] > ((int64_t)1 << levels) || dims[1] > ((int64_t)1 << levels) ||
                        dims[2] > ((int64_t)1 << levels))) ||
        (levels == 0 && dims[0] * dims[1] * dims[2] != 1)) {
        PyErr_Format(PyExc_ValueError, "%s: pts must be (M, 3), M >= 1, and ldims within 2^levels", FN);
        FAIL(6);
    }
    if (TAKE(5, I32, 1, dims[0] * dims[1] * dims[2] + 1, "out_start") < 0)
        FAIL(6);
    int32_t *lst;
    Py_BEGIN_ALLOW_THREADS
    lst = list_kernel(v[0].buf, dims, levels, budget, M3 / 3, v[4].buf, v[5].buf, &n_list);
    Py_END_ALLOW_THREADS
    release(v, 6);
    if (n_list < 0)
        return PyErr_NoMemory();
    PyObject *out = PyByteArray_FromStringAndSize((const char *)lst, (Py_ssize_t)(n_list * 4));
    free(lst);
    return out;
}

/* normal_equations(y, c, nrm, beta, centre, H, g, L): icp._normal_equations_loop */
static PyObject *py_normal_equations(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    const char *FN = "normal_equations";
    if (!nargs_are(nargs, 8, FN))
        return NULL;
    Py_buffer v[8] = {{0}};
    double beta;
    Py_ssize_t B, ny;
    if ((ny = TAKE(0, F64, 0, -1, "y")) < 0 || TAKE(1, F64, 0, ny, "c") < 0 || TAKE(2, F64, 0, ny, "nrm") < 0 ||
        take_double(args[3], &beta, FN, "beta") || (B = TAKE(7, F64, 1, -1, "L")) < 0)
        FAIL(8);
    if (B < 1 || ny % (3 * B) || ny == 0) {
        PyErr_Format(PyExc_ValueError, "%s: y must be (B, m, 3) with m >= 1 for B = %zd poses, got %zd values", FN,
                     B, ny);
        FAIL(8);
    }
    if (TAKE(4, F64, 1, 3 * B, "centre") < 0 || TAKE(5, F64, 1, 36 * B, "H") < 0 || TAKE(6, F64, 1, 6 * B, "g") < 0)
        FAIL(8);
    Py_ssize_t m = ny / (3 * B);
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t b = 0; b < B; b++)
        normal_equations(m, (double *)v[0].buf + 3 * m * b, (double *)v[1].buf + 3 * m * b,
                         (double *)v[2].buf + 3 * m * b, beta, (double *)v[4].buf + 3 * b, (double *)v[5].buf + 36 * b,
                         (double *)v[6].buf + 6 * b, (double *)v[7].buf + b);
    Py_END_ALLOW_THREADS
    release(v, 8);
    Py_RETURN_NONE;
}

/* step_compose(y, c, nrm, beta, damping, R, t, R_out, t_out, gain, wn, tn, xs, y_out):
 * icp._step_compose_loop */
static PyObject *py_step_compose(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    const char *FN = "step_compose";
    if (!nargs_are(nargs, 14, FN))
        return NULL;
    Py_buffer v[14] = {{0}};
    double beta, damping;
    Py_ssize_t B, ny, k3;
    if ((ny = TAKE(0, F64, 0, -1, "y")) < 0 || TAKE(1, F64, 0, ny, "c") < 0 || TAKE(2, F64, 0, ny, "nrm") < 0 ||
        take_double(args[3], &beta, FN, "beta") || take_double(args[4], &damping, FN, "damping") ||
        (B = TAKE(9, F64, 1, -1, "gain")) < 0 || (k3 = TAKE(12, F64, 0, -1, "xs")) < 0)
        FAIL(14);
    if (B < 1 || ny % (3 * B) || ny == 0 || k3 % 3) {
        PyErr_Format(PyExc_ValueError, "%s: y must be (B, m, 3) with m >= 1 for B = %zd poses (%zd values), xs (k, 3)",
                     FN, B, ny);
        FAIL(14);
    }
    if (TAKE(5, F64, 0, 9 * B, "R") < 0 || TAKE(6, F64, 0, 3 * B, "t") < 0 || TAKE(7, F64, 1, 9 * B, "R_out") < 0 ||
        TAKE(8, F64, 1, 3 * B, "t_out") < 0 || TAKE(10, F64, 1, B, "wn") < 0 || TAKE(11, F64, 1, B, "tn") < 0 ||
        TAKE(13, F64, 1, B * k3, "y_out") < 0)
        FAIL(14);
    Py_ssize_t m = ny / (3 * B), k = k3 / 3;
    int ok = 1;
    Py_BEGIN_ALLOW_THREADS
    double *work = malloc((size_t)B * 46 * sizeof(double)); /* centre (3), H (36), g (6), L per pose */
    if (!work)
        ok = 0;
    else {
        for (Py_ssize_t b = 0; b < B; b++) {
            double *w = work + 46 * b;
            normal_equations(m, (double *)v[0].buf + 3 * m * b, (double *)v[1].buf + 3 * m * b,
                             (double *)v[2].buf + 3 * m * b, beta, w, w + 3, w + 39, w + 45);
        }
        for (Py_ssize_t b = 0; b < B; b++) {
            double *w = work + 46 * b, out[3];
            double *Ro = (double *)v[7].buf + 9 * b, *to = (double *)v[8].buf + 3 * b;
            solve_compose_pose(w + 3, w + 39, w[45], w, m, damping, (double *)v[5].buf + 9 * b,
                               (double *)v[6].buf + 3 * b, Ro, to, out);
            ((double *)v[9].buf)[b] = out[0], ((double *)v[10].buf)[b] = out[1], ((double *)v[11].buf)[b] = out[2];
            move_points(k, v[12].buf, Ro, to, (double *)v[13].buf + 3 * k * b);
        }
        free(work);
    }
    Py_END_ALLOW_THREADS
    release(v, 14);
    if (!ok)
        return PyErr_NoMemory();
    Py_RETURN_NONE;
}

/* exact_step(x, R, t, d, c, beta, damping, R_out, t_out, y_out) -> (gain, |w|, |tau|):
 * icp._exact_step_loop */
static PyObject *py_exact_step(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    const char *FN = "exact_step";
    if (!nargs_are(nargs, 10, FN))
        return NULL;
    Py_buffer v[10] = {{0}};
    double beta, damping;
    Py_ssize_t m3;
    if ((m3 = TAKE(0, F64, 0, -1, "x")) < 0 || TAKE(1, F64, 0, 9, "R") < 0 || TAKE(2, F64, 0, 3, "t") < 0 ||
        TAKE(3, F64, 0, m3 / 3, "d") < 0 || TAKE(4, F64, 0, m3, "c") < 0 ||
        take_double(args[5], &beta, FN, "beta") || take_double(args[6], &damping, FN, "damping") ||
        TAKE(7, F64, 1, 9, "R_out") < 0 || TAKE(8, F64, 1, 3, "t_out") < 0 || TAKE(9, F64, 1, m3, "y_out") < 0)
        FAIL(10);
    if (m3 % 3 || m3 == 0) {
        PyErr_Format(PyExc_ValueError, "%s: x must be (m, 3), m >= 1, got %zd values", FN, m3);
        FAIL(10);
    }
    Py_ssize_t m = m3 / 3;
    double out[3] = {0};
    int ok = 1;
    Py_BEGIN_ALLOW_THREADS
    double *w = malloc((size_t)(2 * m3 + 46) * sizeof(double));
    if (!w)
        ok = 0;
    else {
        const double *x = v[0].buf, *R = v[1].buf, *t = v[2].buf, *d = v[3].buf, *c = v[4].buf;
        double *y = w + 46, *n = w + 46 + m3;
        for (Py_ssize_t k = 0; k < m; k++) {
            for (int i = 0; i < 3; i++)
                y[3 * k + i] = x[3 * k] * R[3 * i] + x[3 * k + 1] * R[3 * i + 1] + x[3 * k + 2] * R[3 * i + 2] + t[i];
            for (int i = 0; i < 3; i++)
                n[3 * k + i] = d[k] > 1e-12 ? (y[3 * k + i] - c[3 * k + i]) / d[k] : 0.0;
        }
        normal_equations(m, y, c, n, beta, w, w + 3, w + 39, w + 45);
        solve_compose_pose(w + 3, w + 39, w[45], w, m, damping, R, t, v[7].buf, v[8].buf, out);
        move_points(m, x, v[7].buf, v[8].buf, v[9].buf);
        free(w);
    }
    Py_END_ALLOW_THREADS
    release(v, 10);
    if (!ok)
        return PyErr_NoMemory();
    return Py_BuildValue("(ddd)", out[0], out[1], out[2]);
}

static PyMethodDef methods[] = {
    {"bvh_closest", (PyCFunction)(void (*)(void))py_bvh_closest, METH_FASTCALL, "Exact closest faces: box tree walk."},
    {"bvh_tracked", (PyCFunction)(void (*)(void))py_bvh_tracked, METH_FASTCALL, "Exact closest faces from kept frontiers."},
    {"grid_query", (PyCFunction)(void (*)(void))py_grid_query, METH_FASTCALL, "Exact nearest points from the grids."},
    {"grid_lists", (PyCFunction)(void (*)(void))py_grid_lists, METH_FASTCALL, "Candidate lists of the list grid."},
    {"normal_equations", (PyCFunction)(void (*)(void))py_normal_equations, METH_FASTCALL, "Gauss-Newton normal equations."},
    {"step_compose", (PyCFunction)(void (*)(void))py_step_compose, METH_FASTCALL, "Damped step and pose update."},
    {"exact_step", (PyCFunction)(void (*)(void))py_exact_step, METH_FASTCALL, "One exact-stage step."},
    {NULL, NULL, 0, NULL}};
static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_cgeometry",
                                    "C kernels of the geometry (solver/geometry: box tree, point grids, registration).", -1,
                                    methods};
PyMODINIT_FUNC PyInit__cgeometry(void) { return PyModule_Create(&module); }
