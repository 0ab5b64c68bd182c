"""curvature.py
----------------
Curvatures κ_x, κ_y of a snagged sheet's substrate (paper, section 4 and Fig. 4).

The paper computes κ_x and κ_y "based on the coordinates of the sampled nodes on the sheet
substrates and not on the snags" and calls them "the maximum absolute curvature value of the
substrate bending about the y axis (κ_y) and about the x axis (κ_x)". It does not say which nodes
or which fit. This module implements the readings listed in :data:`MEASURES`, all from the
substrate lattice nodes of a rest shape (``RestShape.grid``, NaN inside snag blocks).

Axes
    Bending *about the y axis* bends lines that run along x: **κ_y is the curvature of the profile
    z(x) along the mid-line y = N/2**; **κ_x is the curvature of z(y) along the mid-line x = M/2**
    (M × N here are the sheet's cells along x and y, not the snag size).
    (A 1 × N strip along y folds the sheet along the strip, so κ_y is its large one, as the paper
    says.) On a lattice with an even number of cells across, the mid-line is a lattice line; with an
    odd number it runs between two lattice lines and is sampled by the midpoints of the lattice edges
    that cross it (the mean of the two neighbouring lines, NaN where either node is missing).

Pose
    A rest shape is in an arbitrary rigid pose (the solver's 3-2-1 support). The substrate nodes are
    first registered rigidly (Kabsch, least squares, no scaling, proper rotation) onto their flat
    lattice positions (i, j, 0) — the alignment ``docs/model.md`` "Reference figures" uses. The
    aligned frame has x along the lattice's i direction, y along j, z along the sheet's outward
    normal (the side the snag tops stand on), origin at the substrate centroid. Profiles are the
    (x, z) or (y, z) coordinates of the samples, i.e. projections onto the mid-plane of the line.

Sign
    κ > 0 when the profile is concave toward +z (its centre of curvature lies on the snag side: the
    sheet edges lift toward the snag tops); κ < 0 when it bulges toward the snag tops (a dome).
    Units are 1 / (unit of the input coordinates), 1/mm for rest shapes.

Measures
    ``"circle"``
        Geometric least-squares circle through the mid-line samples (minimises the sum of squared
        orthogonal distances; parametrised so a straight line, κ = 0, is a regular case).
    ``"parabola"``
        Least-squares parabola z = c0 + c1 s + c2 s² through the mid-line samples; κ = 2 c2, the
        curvature at the parabola's vertex.
    ``"local"``
        Signed curvature of the circle through every three consecutive mid-line samples (Menger
        curvature; triples that straddle a missing node are skipped); the value of largest |κ|.
    ``"local-all"``
        As ``"local"`` but over every lattice line of that direction, not only the mid-line
        (the paper's "maximum absolute curvature of the substrate", read literally).

Every measure can also drop the nodes that lie on a snag's boundary (the feet of its walls), a second
reading of "not on the snags": pass ``exclude`` (see :func:`snag_corner_mask`).
"""

from __future__ import annotations

import numpy as np

MEASURES = ("circle", "parabola", "local", "local-all")


# --------------------------------------------------------------------------- input and pose
def _as_grid(grid) -> np.ndarray:
    """Accept a RestShape-like object (``.grid``) or an array; return (M+1, N+1, 3) float."""
    weave = getattr(grid, "weave", None)
    if weave is not None and getattr(weave, "grid_shape", None) is None:
        raise ValueError(f"curvature κ_x, κ_y is defined on flat sheets; this shape's weave is a {weave.name!r}")
    if hasattr(grid, "grid"):
        grid = grid.grid
    if grid is None:
        raise ValueError("curvature needs a sheet: the shape has no lattice grid (grid is None)")
    g = np.asarray(grid, dtype=np.float64)
    if g.ndim != 3 or g.shape[2] != 3 or g.shape[0] < 2 or g.shape[1] < 2:
        raise ValueError(f"substrate grid must be (M+1, N+1, 3) with M, N >= 1, got shape {g.shape}")
    bad = np.isnan(g).any(axis=2) != np.isnan(g).all(axis=2)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise ValueError(f"substrate grid node ({i}, {j}) is partly NaN: {g[i, j]}")
    if np.isinf(g).any():
        i, j = np.argwhere(np.isinf(g).any(axis=2))[0]
        raise ValueError(f"substrate grid node ({i}, {j}) is infinite: {g[i, j]}")
    if np.isfinite(g[..., 0]).sum() < 3:
        raise ValueError("substrate grid has fewer than 3 substrate nodes; nothing to align")
    return g


def snag_corner_mask(pattern) -> np.ndarray:
    """Lattice points that are a corner of a marked cell.

    Parameters
    ----------
    pattern : (M, N) array-like of bool or 0/1
        Snag pattern of the sheet.

    Returns
    -------
    mask : (M+1, N+1) bool
        True at every lattice point touching a marked cell (inside a block or on its boundary).
    """
    p = np.asarray(pattern)
    if p.ndim != 2 or p.size == 0:
        raise ValueError(f"snag pattern must be a non-empty (M, N) array, got shape {p.shape}")
    p = p.astype(bool)
    mask = np.zeros((p.shape[0] + 1, p.shape[1] + 1), dtype=bool)
    mask[:-1, :-1] |= p
    mask[1:, :-1] |= p
    mask[:-1, 1:] |= p
    mask[1:, 1:] |= p
    return mask


def align_substrate(grid) -> np.ndarray:
    """Rigidly register the substrate nodes onto the flat lattice (Kabsch).

    Parameters
    ----------
    grid : (M+1, N+1, 3) float or RestShape
        Substrate lattice nodes, NaN where a lattice point has none.

    Returns
    -------
    aligned : (M+1, N+1, 3) float
        The same nodes after the proper rotation and translation that best map them (least squares)
        onto (i, j, 0); origin at the substrate centroid. NaN stays NaN.
    """
    g = _as_grid(grid)
    ok = np.isfinite(g[..., 0])
    ii, jj = np.nonzero(ok)
    p = g[ok]
    q = np.stack([ii, jj, np.zeros(len(ii))], axis=1).astype(np.float64)
    pc, qc = p - p.mean(axis=0), q - q.mean(axis=0)
    # rotation R minimising |R pc - qc|; the lattice scale does not change R (SVD factors unchanged)
    u, _, vt = np.linalg.svd(pc.T @ qc)
    s = np.ones(3)
    s[2] = np.sign(np.linalg.det(u @ vt)) or 1.0  # proper rotation only: keep the outward side
    rot = (vt.T * s) @ u.T
    out = np.full_like(g, np.nan)
    out[ok] = pc @ rot.T
    return out


# --------------------------------------------------------------------------- sampling
def _mid_line(a: np.ndarray, axis: int) -> np.ndarray:
    """Samples of the mid-line across ``axis`` of an aligned grid.

    a : (M+1, N+1, 3); axis 1 -> the line y = N/2 (runs along x), axis 0 -> x = M/2 (along y).
    Returns (L, 3) float, NaN rows where a sample is missing.
    """
    n = a.shape[axis] - 1  # cells across
    take = lambda k: np.take(a, k, axis=axis)  # noqa: E731
    if n % 2 == 0:
        return take(n // 2)
    return 0.5 * (take(n // 2) + take(n // 2 + 1))  # midpoints of the crossing edges


def profiles(grid, exclude=None) -> dict:
    """Mid-line profiles of the aligned substrate.

    Parameters
    ----------
    grid : (M+1, N+1, 3) float or RestShape
    exclude : (M+1, N+1) bool, optional
        Lattice points to drop besides the missing ones (e.g. :func:`snag_corner_mask`).

    Returns
    -------
    dict
        ``"x"``: (L, 2) float (s, z) along the mid-line x = M/2 (s = aligned y), for κ_x;
        ``"y"``: (L, 2) float (s, z) along the mid-line y = N/2 (s = aligned x), for κ_y.
        Rows with a missing sample are NaN (kept, so consecutive samples stay consecutive).
    """
    a = _masked(align_substrate(grid), exclude)
    line_y = _mid_line(a, axis=1)  # along x
    line_x = _mid_line(a, axis=0)  # along y
    return {"x": line_x[:, [1, 2]], "y": line_y[:, [0, 2]]}


def _masked(a: np.ndarray, exclude) -> np.ndarray:
    if exclude is None:
        return a
    ex = np.asarray(exclude, dtype=bool)
    if ex.shape != a.shape[:2]:
        raise ValueError(f"exclude mask has shape {ex.shape}, the grid needs {a.shape[:2]}")
    a = a.copy()
    a[ex] = np.nan
    return a


# --------------------------------------------------------------------------- fits (fast paths)
def menger_curvature(lines: np.ndarray) -> np.ndarray:
    """Signed curvature of the circle through consecutive samples, for many lines at once.

    Parameters
    ----------
    lines : (K, L, 2) float
        K profiles of L samples (s, z), s increasing; NaN rows are missing samples.

    Returns
    -------
    kappa : (K, L-2) float
        Curvature of the circle through samples (l, l+1, l+2), positive when the three samples turn
        toward +z; NaN where one of them is missing or two coincide.
    """
    lines = np.asarray(lines, dtype=np.float64)
    if lines.ndim != 3 or lines.shape[2] != 2:
        raise ValueError(f"lines must be (K, L, 2), got shape {lines.shape}")
    if lines.shape[1] < 3:
        return np.full((lines.shape[0], 0), np.nan)
    a, b, c = lines[:, :-2], lines[:, 1:-1], lines[:, 2:]
    ab, ac, bc = b - a, c - a, c - b
    cross = ab[..., 0] * ac[..., 1] - ab[..., 1] * ac[..., 0]  # twice the signed triangle area
    denom = np.linalg.norm(ab, axis=-1) * np.linalg.norm(ac, axis=-1) * np.linalg.norm(bc, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        k = 2.0 * cross / denom
    k[~np.isfinite(k)] = np.nan
    return k


def fit_parabola(profile: np.ndarray) -> float:
    """κ = 2 c2 of the least-squares parabola z = c0 + c1 s + c2 s² (curvature at its vertex).

    Parameters
    ----------
    profile : (L, 2) float
        Samples (s, z); NaN rows ignored.
    """
    s, z = _valid(profile)
    s0 = s.mean()
    A = np.stack([np.ones_like(s), s - s0, (s - s0) ** 2], axis=1)
    c, *_ = np.linalg.lstsq(A, z, rcond=None)
    return float(2.0 * c[2])


def _circle_residual(params, s, z):
    """Signed orthogonal distances to the circle (κ, φ, ρ).

    The circle passes through q = (0, ρ)·rot(φ) with unit tangent t = (cos φ, sin φ), normal
    n = (-sin φ, cos φ) and centre q + n/κ. With w = p - q and g = w·n - κ|w|²/2, the distance toward
    the centre is 2g / (1 + sqrt(1 - 2κg)) (exact; tends to the line distance w·n as κ -> 0).
    """
    kappa, phi, rho = params
    n = np.array([-np.sin(phi), np.cos(phi)])
    ws, wz = s - rho * n[0], z - rho * n[1]
    g = ws * n[0] + wz * n[1] - 0.5 * kappa * (ws * ws + wz * wz)
    return 2.0 * g / (1.0 + np.sqrt(np.maximum(1.0 - 2.0 * kappa * g, 0.0)))


def fit_circle(profile: np.ndarray) -> float:
    """Signed curvature of the geometric least-squares circle through a profile.

    Parameters
    ----------
    profile : (L, 2) float
        Samples (s, z); NaN rows ignored.

    Returns
    -------
    kappa : float
        1/R of the circle minimising the summed squared orthogonal distances, positive when its
        centre lies toward +z of the samples.
    """
    from scipy.optimize import least_squares

    s, z = _valid(profile)
    s0, z0 = s.mean(), z.mean()
    s, z = s - s0, z - z0
    scale = max(np.sqrt(np.mean(s * s + z * z)), 1e-300)
    s, z = s / scale, z / scale  # unit-size data: one set of tolerances for any units
    # start from the parabola: slope c1 and curvature at s = 0
    A = np.stack([np.ones_like(s), s, s * s], axis=1)
    c, *_ = np.linalg.lstsq(A, z, rcond=None)
    phi0 = np.arctan(c[1])
    x0 = np.array([2.0 * c[2] / (1.0 + c[1] ** 2) ** 1.5, phi0, c[0] * np.cos(phi0)])
    res = least_squares(_circle_residual, x0, args=(s, z), method="lm", xtol=1e-14, ftol=1e-14, gtol=1e-14)
    kappa, phi, _ = res.x
    if np.cos(phi) < 0:  # (κ, φ) and (-κ, φ+π) are the same circle; report it with n·z > 0
        kappa = -kappa
    return float(kappa / scale)


def _valid(profile: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(profile, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"profile must be (L, 2), got shape {p.shape}")
    ok = np.isfinite(p).all(axis=1)
    if ok.sum() < 3:
        raise ValueError(f"a curvature fit needs at least 3 substrate samples on the line, got {int(ok.sum())}")
    s, z = p[ok, 0], p[ok, 1]
    if np.ptp(s) <= 0:
        raise ValueError("substrate samples on the line all sit at the same position")
    return s, z


def _max_abs(k: np.ndarray) -> float:
    k = k[np.isfinite(k)]
    if len(k) == 0:
        raise ValueError("no three consecutive substrate samples on the line: local curvature undefined")
    return float(k[np.argmax(np.abs(k))])


# --------------------------------------------------------------------------- public entry
def sheet_curvature(grid, measure: str = "circle", exclude=None, strict: bool = True) -> tuple[float, float]:
    """κ_x and κ_y of a sheet's substrate by one named measure (see the module docstring).

    Parameters
    ----------
    grid : (M+1, N+1, 3) float or RestShape
        Substrate lattice nodes (mm), NaN inside snag blocks; any rigid pose.
    measure : {"circle", "parabola", "local", "local-all"}
    exclude : (M+1, N+1) bool, optional
        Extra lattice points to leave out (e.g. ``snag_corner_mask(pattern)``).
    strict : bool
        If False, a component that is undefined (too few samples on its line) is NaN instead of an error.

    Returns
    -------
    kappa_x, kappa_y : float
        Signed curvatures (1/length): κ_x of the profile along y (bending about x), κ_y of the
        profile along x (bending about y).
    """
    if measure not in MEASURES:
        raise ValueError(f"unknown curvature measure {measure!r}; choose one of {', '.join(MEASURES)}")
    if measure == "local-all":
        a = _masked(align_substrate(grid), exclude)
        # lines along y (fixed i) give κ_x; lines along x (fixed j) give κ_y
        jobs = [lambda: _max_abs(menger_curvature(a[:, :, [1, 2]])), lambda: _max_abs(menger_curvature(np.swapaxes(a, 0, 1)[:, :, [0, 2]]))]
    else:
        prof = profiles(grid, exclude)
        if measure == "local":
            fit = lambda p: _max_abs(menger_curvature(p[None]))  # noqa: E731
        else:
            fit = fit_circle if measure == "circle" else fit_parabola
        jobs = [lambda: fit(prof["x"]), lambda: fit(prof["y"])]
    out = []
    for job, name in zip(jobs, ("kappa_x", "kappa_y")):
        try:
            out.append(job())
        except ValueError as exc:
            if strict:
                raise ValueError(f"{measure} {name}: {exc}") from None
            out.append(float("nan"))
    return out[0], out[1]


def all_curvatures(grid, exclude=None) -> dict:
    """Every measure at once: ``{measure: (kappa_x, kappa_y)}``; a component that is undefined on this
    grid (too few samples on its line) is NaN."""
    _as_grid(grid)  # bad input is still an error
    return {m: sheet_curvature(grid, m, exclude, strict=False) for m in MEASURES}
