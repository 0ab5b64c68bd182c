"""symmetry.py
---------------
Symmetries of a weave under which rest shapes are rigid motions of each other, so that the inverse-design
fitness (paper eq. (4), registered rigidly) takes the same value on a pattern and on its image, and a
search need solve one pattern of each orbit.

Which plane transforms qualify is checked by solving (:func:`weave_symmetries`): on a square plain weave
of odd size the rotations by 90 degrees pass and the reflections fail (a reflection swaps which ribbon is
on top). A pattern that some transform of the plane maps onto itself is kept out of the orbits
(:meth:`Symmetries.canonical`): its symmetric state may lose stability, and the stable rest shape chosen by
the branch convention (docs/solver.md, "Stable rest shapes") is not the rotated image of the one chosen
for its rotated copy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.align import aligned_distance
from ..morph import solve
from .state import pack

__all__ = ["Symmetries", "plane_transforms", "weave_symmetries"]


@dataclass(frozen=True)
class Symmetries:
    """Physical symmetries of a weave and every plane transform that maps its cells onto cells.

    Attributes
    ----------
    maps : list of (cell_map (P,) int, point_map (V,) int)
        The physical symmetries other than the identity: pattern θ maps to θ' with ``θ'[cell_map] = θ``, and
        lattice point v of θ's rest shape corresponds to point ``point_map[v]`` of θ''s.
    cell_maps : (K, P) int
        Cell maps of every plane transform of the weave other than the identity (physical or not).
    """

    maps: list
    cell_maps: np.ndarray

    def images(self, theta: np.ndarray) -> np.ndarray:
        """The pattern and its images under :attr:`maps`: (1 + len(maps), P) bool, the pattern first.

        Each image is the same design turned. Images of a mirror-symmetric pattern can score differently (the
        branch convention picks a branch for its symmetric state), which is why :meth:`canonical` keeps such a
        pattern's own key."""
        theta = np.asarray(theta, dtype=bool)
        out = np.zeros((1 + len(self.maps), len(theta)), dtype=bool)
        out[0] = theta
        for g, (cmap, _) in enumerate(self.maps, start=1):
            out[g, cmap] = theta
        return out

    def canonical(self, thetas: np.ndarray) -> tuple[list[bytes], np.ndarray]:
        """One key per orbit.

        Parameters
        ----------
        thetas : (B, P) bool

        Returns
        -------
        keys : list of B bytes
            The smallest :func:`solver.design.state.pack` of a pattern's images under :attr:`maps`; a pattern that
            some transform in :attr:`cell_maps` maps onto itself keeps its own key.
        which : (B,) int
            0 when the key is the pattern's own, else 1 + the index in :attr:`maps` of the symmetry giving it.
        """
        thetas = np.asarray(thetas, dtype=bool)
        keys = [pack(t) for t in thetas]
        which = np.zeros(len(keys), dtype=np.int64)
        if not self.maps:
            return keys, which
        symmetric = np.zeros(len(keys), dtype=bool)
        for cmap in self.cell_maps:
            img = np.zeros_like(thetas)
            img[:, cmap] = thetas
            symmetric |= (img == thetas).all(axis=1)
        for g, (cmap, _) in enumerate(self.maps, start=1):
            img = np.zeros_like(thetas)
            img[:, cmap] = thetas
            for i, t in enumerate(img):
                if not symmetric[i]:
                    k = pack(t)
                    if k < keys[i]:
                        keys[i], which[i] = k, g
        return keys, which


def plane_transforms(weave) -> list[tuple[np.ndarray, np.ndarray]]:
    """Rotations and reflections of a flat weave's plane (the square's dihedral group about the lattice's
    centre, identity left out) that map cells onto cells and lattice points onto lattice points.

    Parameters
    ----------
    weave : solver.Weave

    Returns
    -------
    list of (cell_map (P,) int, point_map (V,) int), as in :attr:`Symmetries.maps`; empty for a weave whose
    lattice points are not all at z = 0.
    """
    pts = np.asarray(weave.points, dtype=np.float64)
    if np.ptp(pts[:, 2]) > 0:
        return []
    c = (pts[:, :2].min(axis=0) + pts[:, :2].max(axis=0)) / 2
    xy = pts[:, :2] - c
    centres = xy[np.asarray(weave.cells)].mean(axis=1)

    def lookup(a, b):  # index of each row of b in a (coordinates on the half-cell lattice), or None
        ka = {tuple(v): i for i, v in enumerate(np.round(2 * a).astype(np.int64))}
        out = [ka.get(tuple(v)) for v in np.round(2 * b).astype(np.int64)]
        return None if None in out else np.array(out, dtype=np.int64)

    out = []
    for k in range(4):
        for reflect in (False, True):
            if k == 0 and not reflect:
                continue
            ang = k * np.pi / 2
            A = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]]).round()
            if reflect:
                A = A @ np.diag([1.0, -1.0])
            cmap, pmap = lookup(centres, centres @ A.T), lookup(xy, xy @ A.T)
            if cmap is not None and pmap is not None:
                out.append((cmap, pmap))
    return out


def weave_symmetries(weave, material=None, seed: int = 0, tol: float = 1e-6) -> Symmetries:
    """The plane transforms of a flat weave that map every pattern's rest shape to a rigid motion of itself.

    Each of :func:`plane_transforms` is checked by solving: a random pattern (about a sixth of the cells,
    not mapped onto itself) and its image are solved, and the two rest shapes must agree at corresponding
    lattice points after the best rigid motion (Kabsch) to ``tol`` times the weave's size.

    Parameters
    ----------
    weave : solver.Weave
    material : solver.Material, optional
    seed : int
        Seed of the check pattern.
    tol : float
        Relative rms tolerance of the check.

    Returns
    -------
    Symmetries
    """
    cands = plane_transforms(weave)
    P = weave.n_cells
    kept = []
    if cands:
        rng = np.random.default_rng(seed)
        theta = rng.random(P) < 1 / 6
        theta[int(rng.integers(P))] = True
        base = None
        for cmap, pmap in cands:
            image = np.zeros(P, dtype=bool)
            image[cmap] = theta
            if np.array_equal(image, theta):
                continue  # the check pattern would not tell
            if base is None:
                base = np.asarray(solve(theta, weave=weave, material=material).point_positions)
            other = np.asarray(solve(image, weave=weave, material=material).point_positions)[pmap]
            rms = float(np.sqrt(np.nanmean(aligned_distance(base, other) ** 2)))
            if rms <= tol * float(np.max(np.nanmax(base, axis=0) - np.nanmin(base, axis=0))):
                kept.append((cmap, pmap))
    cell_maps = np.array([c for c, _ in cands], dtype=np.int64).reshape(len(cands), P)
    return Symmetries(maps=kept, cell_maps=cell_maps)
