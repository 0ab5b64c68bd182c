"""Slow, obvious oracles of library functions, used only by the tests: each computes what a fast function
of :mod:`solver` computes, the plain way (Python loops, dense matrices, SciPy's general routines), so that a
test can compare the two.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp
from scipy.optimize import minimize

from solver.geometry.registration import initial_poses, rotation_matrix
from solver.geometry.target import Target
from solver.geometry.triangles import as_points
from solver.measure.curvature import _valid
from solver.numerics.assembly import Assembler, element_dofs, free_numbering


# --------------------------------------------------------- genetic operators (solver.design.operators)
def rank_expectation_reference(scores, n_parents):
    """Slow reference for :func:`rank_expectation` (explicit rank counting)."""
    scores = list(map(float, scores))
    S = len(scores)
    raw = []
    for i in range(S):
        # rank = 1 + number of strictly better + number of equal ones before i
        rank = 1 + sum(1 for j in range(S) if scores[j] < scores[i] or (scores[j] == scores[i] and j < i))
        raw.append(1.0 / math.sqrt(rank))
    total = sum(raw)
    return np.array([n_parents * r / total for r in raw])


def select_stochastic_uniform_reference(expectation, n_parents, start):
    """Slow reference: MATLAB's double loop, given the start draw."""
    wheel = np.cumsum(expectation) / np.sum(expectation)
    step = 1.0 / n_parents
    position = start * step
    lowest = 0
    parents = []
    for _ in range(n_parents):
        for j in range(lowest, len(wheel)):
            if position < wheel[j] or j == len(wheel) - 1:
                parents.append(j)
                lowest = j
                break
        position += step
    return np.array(parents, dtype=np.int64)


def crossover_scattered_reference(first, second, coins):
    """Slow reference given the (C, P) coin array."""
    child = np.zeros(first.shape, dtype=bool)
    for c in range(first.shape[0]):
        for g in range(first.shape[1]):
            child[c, g] = first[c, g] if coins[c, g] < 0.5 else second[c, g]
    return child


# --------------------------------------------------------- registration (solver.geometry.registration)
def register_reference(points, target: Target, n_starts: int = 24, iterations: int = 60) -> tuple[np.ndarray, np.ndarray, float]:
    """Slow, plain reference: point-to-point ICP with exact closest points and Kabsch/SVD updates, from
    every principal-axes candidate plus rotations spread over SO(3) about the centroid, keeping the
    pose of least mean squared distance.

    Returns
    -------
    rotation : (3, 3) float
    translation : (3,) float
    mean_squared : float
    """
    x = as_points(points, "simulated nodes")
    R0, t0 = initial_poses(x, target, in_plane=True)
    mu = x.mean(axis=0)
    starts = [(R, t) for R, t in zip(R0, t0)]
    # a deterministic spread of extra rotations (golden-spiral axes, several angles)
    for i in range(n_starts):
        z = 1 - 2 * (i + 0.5) / n_starts
        phi = i * math.pi * (3 - math.sqrt(5))
        axis = np.array([math.sqrt(1 - z * z) * math.cos(phi), math.sqrt(1 - z * z) * math.sin(phi), z])
        R = rotation_matrix(axis * (math.pi * (i % 4 + 1) / 4))
        starts.append((R, target.centroid - R @ mu))
    best = (None, None, math.inf)
    for R, t in starts:
        for _ in range(iterations):
            y = x @ R.T + t
            _, c, _ = target.closest(y)
            # Kabsch: best rotation of x onto its closest points c
            mx, mc = x.mean(axis=0), c.mean(axis=0)
            H = (x - mx).T @ (c - mc)
            u, _, vt = np.linalg.svd(H)
            D = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))])
            R = vt.T @ D @ u.T
            t = mc - R @ mx
        d = target.distance(x @ R.T + t)
        ms = float(np.mean(d * d))
        if ms < best[2]:
            best = (R, t, ms)
    return best


# -------------------------------------------------------------------- filling (solver.geometry.smooth)
def harmonic_fill_reference(weave, point_positions, iterations: int = 20000, tol: float = 1e-13) -> np.ndarray:
    """Slow reference for :func:`harmonic_fill`: Gauss-Seidel sweeps, one point at a time."""
    X = np.array(point_positions, dtype=np.float64)
    unknown = np.flatnonzero(np.isnan(X).any(axis=1))
    edges, _ = weave.edges
    nbrs = {int(i): [] for i in unknown}
    for a, b in edges:
        if int(a) in nbrs:
            nbrs[int(a)].append(int(b))
        if int(b) in nbrs:
            nbrs[int(b)].append(int(a))
    X[unknown] = np.nanmean(X, axis=0)
    for _ in range(iterations):
        change = 0.0
        for i in unknown:
            new = X[nbrs[int(i)]].mean(axis=0)
            change = max(change, float(np.abs(new - X[i]).max()))
            X[i] = new
        if change < tol:
            break
    return X


# ------------------------------------------------------------ factorization (solver.numerics.linsolve)
def upper_to_lower_reference(upper_csc: sp.csc_matrix) -> sp.csc_matrix:
    """Slow, obvious oracle for :func:`upper_to_lower_map`: SciPy's transpose (keeps explicit zeros)."""
    lower = upper_csc.T.tocsc()
    lower.sort_indices()
    return lower


def dense_solve_reference(upper_csc: sp.csc_matrix, b: np.ndarray) -> np.ndarray:
    """Slow, obvious oracle for :meth:`Factor.solve`: dense LAPACK solve of the full symmetric matrix.

    Parameters
    ----------
    upper_csc : (n, n) scipy.sparse.csc_matrix, float64
    b : (n,) float64

    Returns
    -------
    (n,) float64
    """
    U = upper_csc.toarray()
    A = U + np.triu(U, 1).T
    return np.linalg.solve(A, b)


# ---------------------------------------------------------------- curvature (solver.measure.curvature)
def menger_curvature_reference(line: np.ndarray) -> list:
    """Slow obvious :func:`menger_curvature` for one (L, 2) line: circumradius R = abc / (4 area)
    of each triangle, by a Python loop; sign from the turn direction."""
    out = []
    for l in range(len(line) - 2):
        a, b, c = (np.asarray(line[l + k], dtype=float) for k in range(3))
        if not (np.isfinite(a).all() and np.isfinite(b).all() and np.isfinite(c).all()):
            out.append(np.nan)
            continue
        la, lb, lc = np.hypot(*(c - b)), np.hypot(*(c - a)), np.hypot(*(b - a))
        area2 = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
        if la * lb * lc == 0:
            out.append(np.nan)
            continue
        out.append(np.sign(area2) * 4.0 * (abs(area2) / 2.0) / (la * lb * lc))
    return out


def fit_circle_reference(profile: np.ndarray) -> float:
    """Slow obvious :func:`fit_circle`: minimise over the centre c the spread of |p - c| about its
    mean (Nelder-Mead from the algebraic Kåsa fit). Not usable for nearly straight profiles."""
    s, z = _valid(profile)
    A = np.stack([s, z, np.ones_like(s)], axis=1)
    sol, *_ = np.linalg.lstsq(A, s * s + z * z, rcond=None)
    c0 = sol[:2] / 2.0

    def cost(c):
        r = np.hypot(s - c[0], z - c[1])
        return np.sum((r - r.mean()) ** 2)

    c = minimize(cost, c0, method="Nelder-Mead", options={"xatol": 1e-12, "fatol": 1e-20, "maxiter": 20000}).x
    R = np.hypot(s - c[0], z - c[1]).mean()
    return float(np.sign(c[1] - z.mean()) / R)


# ----------------------------------------------------------------- assembly (solver.numerics.assembly)
def assembler_reference(n_nodes: int, groups: list[np.ndarray], fixed_dofs: np.ndarray, upper: bool = False) -> Assembler:
    """The plain construction (one unique over all element-matrix entries): the oracle of :meth:`Assembler.build`."""
    n_dof = 3 * n_nodes
    free, free_of = free_numbering(n_dof, fixed_dofs)
    n_free = len(free)
    dofs = [element_dofs(c) for c in groups]
    keys, masks = [], []
    for d in dofs:
        fd = free_of[d]
        ne = d.shape[1]
        r = np.repeat(fd, ne, axis=1).reshape(-1)  # row = dof of entry (a, b): a
        c = np.tile(fd, (1, ne)).reshape(-1)
        ok = (r >= 0) & (c >= 0)
        if upper:
            ok &= r <= c
        keys.append(np.where(ok, c * n_free + r, -1))  # column-major key for CSC
        masks.append(ok)
    allk = np.concatenate([k[m] for k, m in zip(keys, masks)])
    uniq, inv = np.unique(allk, return_inverse=True)
    slot, start = [], 0
    for k, m in zip(keys, masks):
        s = np.full(len(k), -1, dtype=np.int64)
        nk = int(m.sum())
        s[m] = inv[start : start + nk]
        start += nk
        slot.append(s)
    cols, rows = np.divmod(uniq, n_free)
    indptr = np.zeros(n_free + 1, dtype=np.int64)
    np.add.at(indptr, cols + 1, 1)
    indptr = np.cumsum(indptr)
    return Assembler(
        n_dof=n_dof, free=free, free_of=free_of, dofs=dofs, slot=slot, indptr=indptr, indices=rows.astype(np.int64), upper=upper
    )
