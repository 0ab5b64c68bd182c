"""Benchmark scenes shared by the benchmark scripts: the shipped paper patterns and larger sheets."""

from __future__ import annotations

from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def shipped_patterns() -> dict[str, np.ndarray]:
    from snagstudio.patterns import read_pattern

    return {p.stem: read_pattern(p) for p in sorted((ROOT / "assets" / "patterns").glob("*.txt"))}


def several_blocks(M: int, N: int | None = None) -> np.ndarray:
    """An M x N sheet with several snag blocks spread over it: a square, a strip, a diagonal, singles."""
    N = M if N is None else N
    p = np.zeros((M, N), dtype=bool)
    ci, cj = M // 2, N // 2
    p[ci - 1 : ci + 2, cj - 1 : cj + 2] = True  # 3 x 3 square at the centre
    p[M // 5, N // 4 : N // 4 + max(3, N // 8)] = True  # strip along y
    for k in range(max(3, M // 8)):  # diagonal cells (separate blocks)
        p[(3 * M) // 4 - k, N // 5 + k] = True
    p[(4 * M) // 5, (4 * N) // 5] = True  # single cells
    p[M // 5, (4 * N) // 5] = True
    return p


def centre_cell(M: int) -> np.ndarray:
    p = np.zeros((M, M), dtype=bool)
    p[M // 2, M // 2] = True
    return p


def size_scenes() -> dict[str, np.ndarray]:
    return {
        "9x9 centre cell": centre_cell(9),
        "9x9 several blocks": several_blocks(9),
        "21x21 several blocks": several_blocks(21),
        "41x41 several blocks": several_blocks(41),
        "60x60 several blocks": several_blocks(60),
        "15x31 several blocks (rectangular)": several_blocks(15, 31),
    }
