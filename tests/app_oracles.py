"""Slow, obvious versions of the app's painting, outline and colormap kernels: the oracles the app tests compare
the kernels with (one cell, one segment, one colour at a time)."""

from __future__ import annotations

import numpy as np

from snagstudio.app.overlay import COLORMAP
from snagstudio.app.scene import _sort_segments
from solver.model.weave import Weave


def line_cells_reference(a, b) -> np.ndarray:
    """Slow obvious version of :func:`snagstudio.app.painting.line_cells`: step the long axis, round the short one by hand."""
    (i0, j0), (i1, j1) = [int(v) for v in a], [int(v) for v in b]
    n = max(abs(i1 - i0), abs(j1 - j0))
    out = []
    for s in range(n + 1):
        point = []
        for p0, p1 in ((i0, i1), (j0, j1)):
            from fractions import Fraction

            x = Fraction((p1 - p0) * s, n) if n else Fraction(0)
            r = int(abs(x) + Fraction(1, 2))  # round half away from zero
            point.append(p0 + (r if x >= 0 else -r))
        out.append(point)
    return np.array(out, dtype=np.int64).reshape(-1, 2)


def mirror_ids_reference(ids, weave: Weave, mirror: str) -> np.ndarray:
    """Slow obvious version of :func:`snagstudio.app.painting.mirror_ids`: search every cell for each image's address."""
    addr = [tuple(int(v) for v in a) for a in np.asarray(weave.address)]
    where = {a: p for p, a in enumerate(addr)}
    out = set()
    for p in np.asarray(ids).reshape(-1):
        f, r, c = addr[int(p)]
        R = 1 + max(a[1] for a in addr if a[0] == f)
        C = 1 + max(a[2] for a in addr if a[0] == f)
        images = [(f, r, c)]
        if mirror in ("x", "xy"):
            images.append((f, R - 1 - r, c))
        if mirror in ("y", "xy"):
            images.append((f, r, C - 1 - c))
        if mirror == "xy":
            images.append((f, R - 1 - r, C - 1 - c))
        out.update(where[a] for a in images if a in where)
    return np.array(sorted(out), dtype=np.int64)


def block_outline_segments_reference(block: np.ndarray) -> np.ndarray:
    """Slow obvious version of :func:`snagstudio.app.scene.block_outline_segments`: visit every cell's four edges."""
    b = np.asarray(block)
    M, N = b.shape
    get = lambda i, j: int(b[i, j]) if 0 <= i < M and 0 <= j < N else -1  # noqa: E731
    seen = set()
    for i in range(M):
        for j in range(N):
            if b[i, j] < 0:
                continue
            for (ni, nj), seg in (
                ((i - 1, j), ((i, j), (i, j + 1))),
                ((i + 1, j), ((i + 1, j), (i + 1, j + 1))),
                ((i, j - 1), ((i, j), (i + 1, j))),
                ((i, j + 1), ((i, j + 1), (i + 1, j + 1))),
            ):
                if get(ni, nj) != b[i, j]:
                    seen.add(seg)
    seg = np.array(sorted(seen), dtype=np.float64).reshape(-1, 2, 2)
    return _sort_segments(seg)


def colormap_rgba_reference(values, vmax: float, name: str = COLORMAP) -> np.ndarray:
    """Slow obvious version of :func:`snagstudio.app.overlay.colormap_rgba`: one value at a time, table entry picked by hand."""
    import matplotlib

    cmap = matplotlib.colormaps[name]
    out = []
    for v in np.asarray(values, dtype=np.float64):
        s = min(max(v / vmax, 0.0), 1.0)
        # matplotlib picks table entry floor(s * N), the last entry for s == 1
        k = min(int(s * cmap.N), cmap.N - 1)
        # matplotlib's bytes=True truncates (x * 255), it does not round
        out.append([int(c * 255) for c in cmap(k)])
    return np.array(out, dtype=np.uint8).reshape(-1, 4)
