"""search.py
---------
Search methods for the inverse design that spend rest-shape solves where they pay, beside the paper's GA
(:func:`solver.design.ga.run_ga`). All of them minimise the same fitness (paper eq. (4)) over binary design
vectors θ (one bit per cell) and count their cost in *solves*: distinct patterns evaluated; a pattern seen
before comes from the cache for free.

Methods (:data:`METHODS`):

``descent`` (the default of ``snagstudio design``)
    Iterated local search (Lourenço, Martin & Stützle, "Iterated local search", Handbook of Metaheuristics,
    2003). First the bare sheet's responses: every single-snag pattern and every snag block and row (runs of
    3-5 cells, blocks of 2 x 2 to 3 x 3: the paper's cylinders and domes, :func:`cell_groups`) is evaluated
    once; the single-snag responses rank later flips, and the first ``starts`` descents start from the best
    single snag, the best group, the next best single snag, and so on (:func:`first_starts`, one pattern per
    orbit: a scattered pattern grows from one snag, a block or a strip from a group).
    A descent takes *model steps* while they improve: every single flip of the pattern is solved, and their
    responses, measured on the registered lattice points, give a quadratic model of L (a Gauss-Newton model,
    :meth:`_Descent._model`) whose ``MODEL_SETS`` best-predicted sets of 2 or 3 flips (enumerated,
    :func:`best_flip_sets`) are solved too; the best of all these is taken. Several flips that each make L worse
    can together make it better: the model finds such sets without solving them all. The next model steps of
    the descent reuse these responses (a chord method): only their ``MODEL_SINGLES`` best-predicted flips and
    the best sets are solved, and all flips again only when that finds no improvement. Where no model step
    improves, first-improvement neighbourhoods follow (:meth:`_Descent._local_search`): single flips, the
    *linearised step* (the same model minimised over sets of 2-6 flips, :meth:`_Descent._linearised`), two-cell
    steps (move a snag up to two cells away, or add two orthogonally adjacent snags) and groups with at least
    two new snags, each tried in chunks of ``chunk`` patterns ordered by the change in L each flip made the last
    time it was evaluated (the two-cell and group neighbourhoods for at most ``scan`` candidates); the best
    improving pattern of the first chunk that has one is taken. After them the model steps again, until
    neither improves. After the first descents the search restarts from the best pattern with 2 or 3 random
    flips near its snags, from the best with a row of 2-4 snags added, or from the bare sheet with one of the 8
    best single snags or a row (a randomised greedy start), a third of the time each.
    With ``SearchOptions(start=cells)`` the first descent is from that pattern (a designer's own), before all
    of this.
``paper-ga`` is :func:`solver.design.ga.run_ga` with the paper's settings; :func:`run_search` runs it too.

**Symmetry.** A fitness that knows the symmetries it is invariant under (``fitness.symmetries()``;
:class:`solver.design.fitness.SnagFitness` gives its weave's, :func:`solver.design.symmetry.weave_symmetries`: the
quarter turns of a square sheet) has one pattern of each orbit solved; a pattern rotated onto a solved one
is a cache hit, free like any other.

**Budgets.** ``max_solves`` (cache hits free), ``time_limit`` (s of search) and ``stop_below`` (a fitness
that ends the search once reached) end a run cleanly with the best pattern found; ``should_stop`` and the
callback stop it from outside.

**Resume by replay.** The methods are deterministic functions of their seed and the fitness values they
see. A checkpoint (:class:`~solver.design.searchstate.SearchState`) holds the cache; resuming runs the method again from its start
with that cache, so every pattern evaluated before comes back without a solve, the run retraces its own
path exactly and goes on where it stopped. A run resumed with a larger budget therefore ends exactly as a
run given the larger budget from the start.

Evaluation goes through the GA's back ends (serial, process pool, Dask; :class:`solver.design.executors.Evaluator`);
chunks do not depend on the number of workers, so a seeded run gives the same result on any of them.

The options, the checkpoint state and the budgeted, cached evaluation are in :mod:`solver.design.searchstate`.
"""

from __future__ import annotations

from dataclasses import replace
from itertools import combinations
from typing import Any, Callable

import numpy as np

from .ga import check_version, run_ga
from .state import GAOptions, GAResult, GAState, pack, unpack
from .executors import Evaluator as _Evaluator
from .searchstate import (
    DEFAULT_CHUNK,
    DEFAULT_METHOD,
    HISTORY_KEYS,
    LINEAR_BEAM,
    LINEAR_DEPTH,
    METHODS,
    MODEL_FLIPS,
    MODEL_SETS,
    MODEL_SET_SIZES,
    MODEL_SINGLES,
    SearchOptions,
    SearchState,
    BudgetedFitness,
    SearchStopped,
    fitness_version_of,
    load_state,
    method_of,
)


__all__ = [
    "METHODS",
    "DEFAULT_METHOD",
    "SearchOptions",
    "SearchState",
    "load_state",
    "run_search",
    "descend",
    "cell_neighbours",
    "best_flip_sets",
    "first_starts",
    "fitness_version_of",
]

# ----------------------------------------------------------------------------------------------
# structure of the weave
# ----------------------------------------------------------------------------------------------


def cell_neighbours(weave) -> list[np.ndarray]:
    """Cells sharing at least one corner point with each cell (8-neighbourhood on a sheet).

    Parameters
    ----------
    weave : solver.Weave

    Returns
    -------
    list of P int arrays, sorted, without the cell itself.
    """
    cells = np.asarray(weave.cells)
    P = len(cells)
    point_cells: dict[int, list[int]] = {}
    for c in range(P):
        for p in cells[c]:
            point_cells.setdefault(int(p), []).append(c)
    out = []
    for c in range(P):
        s = {d for p in cells[c] for d in point_cells[int(p)]}
        s.discard(c)
        out.append(np.array(sorted(s), dtype=np.int64))
    return out


def cell_lines(weave) -> list[np.ndarray]:
    """Rows and columns of cells within each face (from ``weave.address``), each in order, at least 2 long.

    Returns
    -------
    list of int arrays (cell indices along a row or column of a face).
    """
    addr = np.asarray(weave.address)
    out = []
    for face in np.unique(addr[:, 0]):
        on = np.flatnonzero(addr[:, 0] == face)
        for axis in (1, 2):
            other = 3 - axis
            for v in np.unique(addr[on, axis]):
                cells = on[addr[on, axis] == v]
                cells = cells[np.argsort(addr[cells, other])]
                # split where the run is not consecutive
                gaps = np.flatnonzero(np.diff(addr[cells, other]) != 1) + 1
                out += [c for c in np.split(cells, gaps) if len(c) >= 2]
    return out


def cell_groups(weave, lines, runs=(3, 4, 5), blocks=((2, 2), (2, 3), (3, 2), (3, 3))) -> list[np.ndarray]:
    """Snag blocks a descent may add in one step: runs along ``lines`` and rectangular blocks within a face.

    Parameters
    ----------
    weave : solver.Weave or None
        Gives the blocks (from ``weave.address``: face, row, column); None: runs only.
    lines : list of int arrays (:func:`cell_lines`)
    runs : tuple of int
        Lengths of the runs (rows of snags: the paper's cylinders).
    blocks : tuple of (rows, cols)
        Block sizes (the paper's snag blocks: domes).

    Returns
    -------
    list of int arrays (sorted cells of each group), without duplicates, in a fixed order.
    """
    out = {tuple(sorted(int(c) for c in line[i : i + n])) for n in runs for line in lines for i in range(len(line) - n + 1)}
    if weave is not None:
        index = {tuple(int(v) for v in a): i for i, a in enumerate(np.asarray(weave.address))}
        for (f, r, c), i in index.items():
            for h, w in blocks:
                block = [index.get((f, r + dr, c + dc)) for dr in range(h) for dc in range(w)]
                if None not in block:
                    out.add(tuple(sorted(block)))
    return [np.array(g, dtype=np.int64) for g in sorted(out, key=lambda g: (len(g), g))]


def first_starts(patterns: np.ndarray, values: np.ndarray, n_single: int, n: int, symmetries=None) -> list[int]:
    """Rows of ``patterns`` the first descents start from: the best single snag, the best group, the next best
    single snag, the next group, ... (each kind in order of L), one pattern per orbit, at most ``n``.

    Alternating keeps both kinds of answer in reach of the first descents: a scattered pattern grows from
    one snag, a block or a strip from a group (a group alone often scores better than any single snag, so an
    order by L alone would spend the first descents on groups).

    Parameters
    ----------
    patterns : (S, P) bool
        The ``n_single`` single-snag patterns first, then the groups.
    values : (S,) float
        L of each.
    n_single, n : int
    symmetries : solver.design.symmetry.Symmetries, optional
        A pattern that one of its ``maps`` takes onto an earlier start is left out (images of one start
        would retrace one descent).

    Returns
    -------
    list of int (rows of ``patterns``)
    """
    patterns = np.asarray(patterns, dtype=bool)
    values = np.asarray(values, dtype=np.float64)
    seen: set[bytes] = set()

    def distinct(rows):
        out = []
        for i in rows:
            t = patterns[i]
            images = {pack(t)} if symmetries is None else {pack(img) for img in symmetries.images(t)}
            if not images & seen:
                seen.update(images)
                out.append(int(i))
        return out

    single = distinct(np.argsort(values[:n_single], kind="stable"))
    groups = distinct(n_single + np.argsort(values[n_single:], kind="stable"))
    order = [i for pair in zip(single, groups) for i in pair]
    longer = single if len(single) > len(groups) else groups
    order += longer[min(len(single), len(groups)) :]
    return order[:n]


_COMBOS: dict[tuple[int, int], np.ndarray] = {}


def _combos(k: int, r: int) -> np.ndarray:
    """(C(k, r), r) int: every r-subset of range(k), in lexicographic order (cached)."""
    if (k, r) not in _COMBOS:
        _COMBOS[(k, r)] = np.array(list(combinations(range(k), r)), dtype=np.int64).reshape(-1, r)
    return _COMBOS[(k, r)]


def best_flip_sets(Q: np.ndarray, lin: np.ndarray, n: int, sizes=(2, 3), flips: np.ndarray | None = None):
    """The ``n`` flip sets with the lowest predicted change of L under the quadratic model

        E(S) = Σ_{p∈S} (lin_p + Q_pp) + 2 Σ_{p<q∈S} Q_pq,

    found by enumerating every set of each size (:meth:`_Descent._model` gives Q and lin).

    Parameters
    ----------
    Q : (P, P) float, symmetric
    lin : (P,) float
        inf for a flip that may not be taken.
    n : int
    sizes : tuple of int
        Set sizes (each at least 2).
    flips : (K,) int, optional
        The cells sets are drawn from (default all); sets with a flip of infinite ``lin`` are left out.

    Returns
    -------
    sets : list of (r,) int arrays, sorted cells, best first (ties in enumeration order)
    changes : (len(sets),) float, the predicted E(S)
    """
    Q = np.asarray(Q, dtype=np.float64)
    lin = np.asarray(lin, dtype=np.float64)
    cells = np.arange(len(lin)) if flips is None else np.sort(np.asarray(flips, dtype=np.int64))
    cells = cells[np.isfinite(lin[cells])]
    one = lin + np.diag(Q)
    sets, vals = [], []
    for r in sizes:
        if len(cells) < r:
            continue
        C = cells[_combos(len(cells), r)]
        v = one[C].sum(axis=1)
        for a, b in combinations(range(r), 2):
            v += 2.0 * Q[C[:, a], C[:, b]]
        top = np.argsort(v, kind="stable")[:n]
        sets += list(C[top])
        vals += list(v[top])
    if not sets:
        return [], np.zeros(0)
    vals = np.array(vals)
    order = np.argsort(vals, kind="stable")[:n]
    return [sets[i] for i in order], vals[order]


# ----------------------------------------------------------------------------------------------
# the methods
# ----------------------------------------------------------------------------------------------

_TOL = 1e-9  # an improvement must exceed this (relative to max(1, |L|)): ties never cycle


def _better(a: float, b: float) -> bool:
    return a < b - _TOL * max(1.0, abs(b))


class _Descent:
    """Model steps, then first-improvement descent over flips and moves with learned move ordering (see the
    module docstring)."""

    def __init__(
        self, ev: BudgetedFitness, neighbours, chunk: int | None, lines, groups, scan: int | None = None, residual=None, lam: float = 0.0
    ):
        P = len(neighbours)
        self.ev, self.chunk = ev, chunk or DEFAULT_CHUNK
        self.residual, self.lam = residual, float(lam)  # the linearised step's model (None: no such step)
        # cells within two steps of each cell (neighbours of neighbours): where a move may take a snag
        self.nb = [np.setdiff1d(np.unique(np.concatenate([n] + [neighbours[j] for j in n])), [i]) for i, n in enumerate(neighbours)]
        self.scan = scan  # at most this many two-cell steps or groups are tried (None: all); flips: all
        self.single = None  # L(one snag) - L(bare) of every cell, from the first sweep
        self.delta = np.full(P, np.nan)  # change in L the flip of each cell made when last evaluated
        # orthogonally adjacent cell pairs (consecutive along a row or column of a face)
        pairs = {(int(a), int(b)) for line in lines for a, b in zip(line[:-1], line[1:])}
        self.pairs = np.array(sorted(pairs), dtype=np.int64).reshape(-1, 2)
        self.groups = groups
        self._chord = None  # (pattern, G, valid): the flip responses of the last full model step

    def _first_improving(self, x, fx, cands, prio, limit=None):
        """Evaluate candidate patterns in priority order, chunk by chunk; (index, value) of the best improving
        one of the first chunk that has one, or (None, fx). Returns also all values found (NaN: not evaluated)."""
        order = np.argsort(prio, kind="stable")[:limit]
        vals = np.full(len(cands), np.nan)
        for s in range(0, len(order), self.chunk):
            idx = order[s : s + self.chunk]
            v = self.ev.score(cands[idx])
            vals[idx] = v
            j = int(np.argmin(v))
            if _better(v[j], fx):
                return int(idx[j]), float(v[j]), vals
        return None, fx, vals

    def _linearised(self, x, fx):
        """Flip sets predicted from the single-flip responses at a local optimum of single flips.

        With y the registered lattice points of x, s = n . (y - c) their point-to-plane residual on the target
        (:meth:`solver.design.fitness.SnagFitness.signed_residual`) and g_p = n . (y_p - y) the change the flip of
        cell p made (every flip of x has just been solved), a set S of flips is predicted to give the residual
        s + Σ_{p∈S} g_p (the flip effects added as in a Gauss-Newton step, their registrations in them), so

            L(x ⊕ S) ≈ κ/V |s + Σ_S g_p|² + λ (Σθ + Σ_S ±1),     κ = (L(x) - λΣθ) V / |s|²

        with V lattice points (κ rescales their mean to the fitness's nodes). Expanded, this is a quadratic
        in the indicator of S, κ/V (|s|² + 2 Σ_S g_p.s + Σ_{p,q∈S} g_p.g_q), minimised here without any
        solve: every pair exactly (:func:`best_flip_sets`), then a steepest descent over sets of at most LINEAR_DEPTH flips from each
        single flip and each of the LINEAR_BEAM best pairs. Several flips that each make L worse can together
        make it better: that is the local optimum this leaves. The sets of two or more flips are returned
        best-predicted first.

        Returns (candidates (B, P) bool, predicted L (B,)) or None when the fitness gives no points.
        """
        P = len(x)
        model = self._model(x, fx)
        if model is None:
            return None
        Q, lin = model
        valid = np.isfinite(lin)
        # every pair: E({p, q}) - E(∅) = lin_p + lin_q + Q_pp + Q_qq + 2 Q_pq; the best ones start descents too
        pairs, pair_e = best_flip_sets(Q, lin, LINEAR_BEAM, (2,))
        pairs = [tuple(int(c) for c in S2) for S2 in pairs]
        found: dict[tuple, float] = {}
        starts = [[p] for p in range(P) if valid[p]] + [list(S2) for S2 in pairs]
        for S in starts:
            m = np.zeros(P, dtype=bool)
            m[S] = True
            e = float(lin[m].sum() + Q[np.ix_(m, m)].sum())
            while True:
                qm = Q[:, m].sum(axis=1)  # Σ_{q∈S} Q_pq
                # change of E on adding p (not in S) or removing p (in S)
                d = np.where(m, -(lin + 2.0 * qm - np.diag(Q)), lin + 2.0 * qm + np.diag(Q))
                if m.sum() >= min(LINEAR_DEPTH, P):
                    d[~m] = np.inf
                j = int(np.argmin(d))
                if not d[j] < -1e-12:
                    break
                m[j] = ~m[j]
                e += float(d[j])
            if m.sum() >= 2:
                found[tuple(np.flatnonzero(m).tolist())] = e
        for S2, e in zip(pairs, pair_e):
            found.setdefault(S2, float(e))
        sets = sorted(found, key=lambda S2: (found[S2], S2))
        cands = np.repeat(x[None, :], len(sets), axis=0)
        for r, S2 in enumerate(sets):
            cands[r, list(S2)] ^= True
        return cands, np.array([fx + found[S2] for S2 in sets])

    def _responses(self, x):
        """The measured responses of every single flip of x (all solved): (G (P, V) float, valid (P,) bool),
        G_p = n . (y_p - y) on the V registered lattice points of x (0 where x's residual is undefined or the
        flip removed the point), valid False for a flip without points. None when the fitness gives no points."""
        P = len(x)
        eye = np.eye(P, dtype=bool)
        pts = self.ev.points_of(np.concatenate([x[None, :], x[None, :] ^ eye]))
        if pts[0] is None:
            return None
        s, n = self.residual(pts[0])
        ok = np.isfinite(s)
        G = np.zeros((P, len(s)))
        valid = np.zeros(P, dtype=bool)
        for p, yp in enumerate(pts[1:]):
            if yp is not None:
                # a point the flip removed (NaN): no change
                G[p, ok] = np.nan_to_num(np.einsum("ij,ij->i", yp[ok] - pts[0][ok], n[ok]))
                valid[p] = True
        return G, valid

    def _quadratic(self, x, fx, G, valid):
        """The quadratic model of L around x (solved) from flip responses G (P, V), valid (P,)
        (:meth:`_responses`, of x or of an earlier pattern): (Q (P, P), lin (P,)) with
        L(x ⊕ S) - L(x) ≈ Σ_S lin_p + Σ_{p,q∈S} Q_pq (:meth:`_linearised` derives it); lin is inf for an
        invalid flip. None when x has no points or no residual."""
        pts = self.ev.points_of(x[None])[0]
        if pts is None:
            return None
        s, _ = self.residual(pts)
        ok = np.isfinite(s)
        ss = float(s[ok] @ s[ok]) if ok.any() else 0.0
        if ss <= 0:
            return None
        Gk = G[:, ok]
        c = max(fx - self.lam * x.sum(), 0.0) / ss  # κ/V
        Q = c * (Gk @ Gk.T)  # (P, P)
        lin = c * 2.0 * (Gk @ s[ok]) + self.lam * np.where(x, -1.0, 1.0)  # (P,)
        lin[~valid] = np.inf
        return Q, lin

    def _model(self, x, fx):
        """The quadratic model of L around x from the responses of its own single flips (every one solved):
        :meth:`_quadratic` of :meth:`_responses`, or None when the fitness gives no points."""
        r = self._responses(x)
        return None if r is None else self._quadratic(x, fx, *r)

    def _set_candidates(self, x, Q, lin, singles: int = 0):
        """x with each of the model's MODEL_SETS best-predicted sets of 2-3 flips (among the MODEL_FLIPS flips
        it ranks best alone) and, first, its ``singles`` best-predicted single flips: (B, P) bool."""
        P = len(x)
        order = np.argsort(lin + np.diag(Q), kind="stable")  # the flips, best-predicted alone first
        out = [x[None, :] ^ np.eye(P, dtype=bool)[order[:singles]]]
        sets, _ = best_flip_sets(Q, lin, MODEL_SETS, MODEL_SET_SIZES, order[:MODEL_FLIPS])
        if sets:
            cands = np.repeat(x[None, :], len(sets), axis=0)
            for r, S in enumerate(sets):
                cands[r, S] ^= True
            out.append(cands)
        return np.concatenate(out)

    def _model_step(self, x, fx):
        """One model step from x: (the best pattern it solved, its L).

        First with the responses measured at the descent's last full step, if there is one (the chord
        method's reuse of an old Jacobian: Kelley, "Iterative Methods for Linear and Nonlinear Equations",
        SIAM 1995): a flip of a cell flipped since is taken to undo its old response. Its MODEL_SINGLES
        best-predicted single flips and MODEL_SETS best sets are solved, and the best of them is taken if it
        improves. Else a full step: every single flip of x is solved (fresh responses, kept for the next steps)
        and so are the best-predicted sets of the model they give; the best of all is taken."""
        P = len(x)
        if self._chord is not None:
            x0, G0, valid = self._chord
            G = G0.copy()
            G[x ^ x0] *= -1.0
            model = self._quadratic(x, fx, G, valid)
            if model is not None:
                cands = self._set_candidates(x, *model, singles=MODEL_SINGLES)
                v = self.ev.score(cands)
                k = int(np.argmin(v))
                if _better(float(v[k]), fx):
                    return cands[k], float(v[k])
        cands = x[None, :] ^ np.eye(P, dtype=bool)
        v = self.ev.score(cands)
        self.delta = v - fx
        j = int(np.argmin(v))
        best, fbest = cands[j], float(v[j])
        r = self._responses(x) if self.residual is not None else None
        self._chord = None if r is None else (x.copy(), *r)
        model = None if r is None else self._quadratic(x, fx, *r)
        if model is not None:
            cands = self._set_candidates(x, *model)
            if len(cands):
                v = self.ev.score(cands)
                k = int(np.argmin(v))
                if v[k] < fbest:
                    best, fbest = cands[k], float(v[k])
        return best, fbest

    def run(self, x: np.ndarray, fx: float) -> tuple[np.ndarray, float]:
        """Descend from x to a local optimum: model steps while they improve, then the first-improvement
        neighbourhoods (:meth:`_local_search`); again from where those end, until neither improves."""
        self._chord = None  # responses are reused within a run of model steps only
        while True:
            y, fy = self._model_step(x, fx)
            if _better(fy, fx):
                x, fx = y, fy
                continue
            self._chord = None
            y, fy = self._local_search(x, fx)
            if not _better(fy, fx):
                return x, fx
            x, fx = y, fy

    def _local_search(self, x: np.ndarray, fx: float) -> tuple[np.ndarray, float]:
        """First-improvement descent over single flips, the linearised step, two-cell steps and groups."""
        P = len(x)
        eye = np.eye(P, dtype=bool)
        while True:
            unknown = np.isnan(self.delta)
            if unknown.any():  # first sweep: every flip once (the single-snag responses from the bare sheet)
                cands = x[None, :] ^ eye[unknown]
                v = self.ev.score(cands)
                self.delta[unknown] = v - fx
                if self.single is None and not x.any():
                    self.single = self.delta.copy()
            cands = x[None, :] ^ eye
            j, fj, vals = self._first_improving(x, fx, cands, self.delta)
            done = ~np.isnan(vals)
            self.delta[done] = vals[done] - fx
            if j is not None:
                self.delta[j] = fx - fj  # undoing it would cost what it gained
                x, fx = cands[j], fj
                continue
            # local optimum of flips: the flip sets the single-flip responses predict to be better together
            if self.residual is not None:
                lin = self._linearised(x, fx)
                if lin is not None and len(lin[0]):
                    j, fj, _ = self._first_improving(x, fx, lin[0], lin[1], 2 * self.chunk)
                    if j is not None:
                        x, fx = lin[0][j], fj
                        continue
            # Two-cell steps: move one snag up to two cells away, or add
            # two orthogonally adjacent snags (snags act together: in a row, each alone can make L worse
            # while the row makes it better)
            snags = np.flatnonzero(x)
            two = [(i, c) for i in snags for c in self.nb[i] if not x[c]]
            two += [(int(a), int(b)) for a, b in self.pairs if not x[a] and not x[b]]
            if not two:
                return x, fx
            two = np.array(two, dtype=np.int64)
            cands = np.repeat(x[None, :], len(two), axis=0)
            r = np.arange(len(two))
            cands[r, two[:, 0]] ^= True
            cands[r, two[:, 1]] ^= True
            j, fj, _ = self._first_improving(x, fx, cands, self.delta[two[:, 0]] + self.delta[two[:, 1]], self.scan)
            if j is not None:
                x, fx = cands[j], fj
                continue
            # local optimum of one- and two-cell steps: add a group (a 2 x 2 block or three in a row) with at
            # least two new snags, which may reach a better basin where its parts alone do not
            new = [g[~x[g]] for g in self.groups]
            new = [g for g in new if len(g) >= 2]
            if not new:
                return x, fx
            cands = np.repeat(x[None, :], len(new), axis=0)
            for r, g in enumerate(new):
                cands[r, g] = True
            j, fj, _ = self._first_improving(x, fx, cands, np.array([self.delta[g].sum() for g in new]), self.scan)
            if j is None:
                return x, fx
            x, fx = cands[j], fj


def _run_descent(ev: BudgetedFitness, opts: SearchOptions, P: int, neighbours, rng, lines, groups, model) -> None:
    st = ev.state
    bare = np.zeros(P, dtype=bool)
    desc = _Descent(ev, neighbours, opts.chunk, lines, groups, opts.scan, *model)
    if opts.start is not None:  # the given pattern is refined first (its own sweep ranks the flips)
        x = bare.copy()
        x[list(opts.start)] = True
        desc.run(x, float(ev.score(x[None])[0]))
    f0 = float(ev.score(bare[None])[0])
    # the responses of the bare sheet to one snag and to one group (a 2 x 2 block, three in a row): they rank
    # every flip, and the best of each kind, in turn, are the starts of the first descents
    eye = np.eye(P, dtype=bool)
    desc.delta = ev.score(eye) - f0
    desc.single = desc.delta.copy()
    starts = np.concatenate([eye, np.array([bare | eye[g].any(axis=0) for g in groups], dtype=bool).reshape(-1, P)])
    start_vals = np.concatenate([desc.single + f0, ev.score(starts[P:]) if len(starts) > P else np.zeros(0)])
    order = first_starts(starts, start_vals, P, opts.starts, ev.sym)
    x, fx = bare, f0
    idle = 0  # restarts in a row that met no unseen pattern
    while True:
        before = len(ev.seen)
        if order:  # the first descents: from the best single-snag and group patterns
            i = order.pop(0)
            x, fx = starts[i].copy(), float(start_vals[i])
        x, fx = desc.run(x, fx)
        if order:
            continue
        st.population, st.scores = x[None].copy(), np.array([fx])
        # its orbit's key: restarts do not depend on which image of the best pattern was asked for first
        best = unpack(ev.best_key, P)
        # restart: a few flips of the best pattern, mostly near its snags
        region = np.zeros(P, dtype=bool)
        for i in np.flatnonzero(best):
            region[i] = True
            region[neighbours[i]] = True
        x = best.copy()
        kind = rng.random()
        if kind < 1 / 3 or not lines:
            w = np.where(region, 3.0, 1.0)
            k = int(rng.integers(2, opts.perturb + 1))
            x[rng.choice(P, size=min(k, P), replace=False, p=w / w.sum())] ^= True
        else:
            # a strip of 2-4 snags somewhere, on the best with up to two of its snags removed or (a third
            # of the restarts) on the bare sheet: a group in one step, which single flips reach only across
            # worse patterns, and away from the best's basin
            snags = np.flatnonzero(x)
            if kind >= 2 / 3:
                x[:] = False
                if rng.random() < 0.5 and desc.single is not None:
                    # a greedy start from another of the best single snags (GRASP: a random one of the 8 best)
                    top = np.argsort(desc.single, kind="stable")[:8]
                    x[int(rng.choice(top))] = True
                    fx = float(ev.score(x[None])[0])
                    idle = idle + 1 if len(ev.seen) == before else 0
                    continue
            elif len(snags):
                x[rng.choice(snags, size=min(int(rng.integers(0, 3)), len(snags)), replace=False)] = False
            line = lines[int(rng.integers(len(lines)))]
            n = int(rng.integers(2, min(4, len(line)) + 1))
            s0 = int(rng.integers(0, len(line) - n + 1))
            x[line[s0 : s0 + n]] = True
        fx = float(ev.score(x[None])[0])
        idle = idle + 1 if len(ev.seen) == before else 0
        if len(ev.seen) >= 2**P or idle > 200:
            raise SearchStopped("no unseen patterns left near the best")


def _structure(weave, n_genes: int):
    """(neighbours, lines, groups) of the cells: :func:`cell_neighbours`, :func:`cell_lines`, :func:`cell_groups`;
    without a weave the cells are a row of n_genes."""
    if weave is not None:
        if weave.n_cells != n_genes:
            raise ValueError(f"the weave has {weave.n_cells} cells, the search has {n_genes}")
        neighbours, lines = cell_neighbours(weave), cell_lines(weave)
    else:
        neighbours = [np.array([j for j in (i - 1, i + 1) if 0 <= j < n_genes]) for i in range(n_genes)]
        lines = [np.arange(n_genes)] if n_genes >= 2 else []
    return neighbours, lines, cell_groups(weave, lines)


def _fitness_structure(fitness, options: SearchOptions):
    """(symmetries or None, (residual or None, λ)): what the fitness offers the search."""
    # fitnesses that know the symmetries they are invariant under give them (SnagFitness: its weave's)
    sym_of = getattr(fitness, "symmetries", None)
    symmetries = sym_of() if (options.symmetry and callable(sym_of)) else None
    # the linearised step needs the fitness's residual model (SnagFitness has one)
    residual = getattr(fitness, "signed_residual", None) if options.linearised else None
    model = (residual, float(getattr(fitness, "lam", 0.0))) if callable(residual) else (None, 0.0)
    return symmetries, model


def descend(
    fitness: Callable[[np.ndarray], Any],
    theta,
    *,
    weave=None,
    options: SearchOptions | None = None,
    state: SearchState | None = None,
    executor: Any = "serial",
    n_workers: int | None = None,
    mp_context: str | None = None,
) -> GAResult:
    """One descent of the ``descent`` method from ``theta`` to its local optimum (no starts, no restarts).

    The local search of :func:`run_search` alone: model steps, improving single flips, the linearised
    step, two-cell steps and groups (the module docstring), until none improves. Used to polish a pattern and to measure
    the basin of a pattern (``benchmarks/basin.py``).

    Parameters
    ----------
    fitness, weave, executor, n_workers, mp_context
        As for :func:`run_search`.
    theta : (P,) bool
        The start pattern.
    options : SearchOptions, optional
        ``chunk``, ``scan``, ``linearised`` and ``symmetry`` apply.
    state : SearchState, optional
        The state of an earlier call or run with the same fitness: its cache is used and grows (patterns
        solved before cost nothing).

    Returns
    -------
    solver.design.state.GAResult
        ``best_theta`` is the local optimum (a descent only takes improvements), ``state`` a
        :class:`SearchState` whose cache holds every pattern solved so far; ``n_evaluations`` counts the
        distinct patterns this descent asked for (cached ones included).
    """
    theta = np.asarray(theta, dtype=bool).ravel()
    n_genes = len(theta)
    options = options or SearchOptions()
    neighbours, lines, groups = _structure(weave, n_genes)
    version = fitness_version_of(fitness)
    if state is None:
        state = SearchState(options=options, n_genes=n_genes, fitness_version=version)
    elif state.n_genes != n_genes:
        raise ValueError(f"the state is for {state.n_genes} cells, the pattern has {n_genes}")
    else:
        check_version(state.fitness_version, version)
        state.best_theta, state.best_score, state.done = None, np.inf, None
        state.history = {k: [] for k in HISTORY_KEYS}
    symmetries, model = _fitness_structure(fitness, options)
    with _Evaluator(fitness, n_genes, executor, n_workers, mp_context) as evaluate:
        ev = BudgetedFitness(evaluate, state, None, None, None, None, None, {k: [] for k in HISTORY_KEYS}, symmetries)
        desc = _Descent(ev, neighbours, options.chunk, lines, groups, options.scan, *model)
        x, fx = desc.run(theta, float(ev.score(theta[None])[0]))
    state.population, state.scores, state.done = x[None].copy(), np.array([fx]), "local optimum"
    return GAResult.of(state)


def run_search(
    fitness: Callable[[np.ndarray], Any],
    n_genes: int,
    method: str = DEFAULT_METHOD,
    *,
    options: SearchOptions | GAOptions | None = None,
    weave=None,
    max_solves: int | None = None,
    time_limit: float | None = None,
    stop_below: float | None = None,
    executor: Any = "process",
    n_workers: int | None = None,
    mp_context: str | None = None,
    resume=None,
    callback: Callable[[Any], Any] | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> GAResult:
    """Minimise ``fitness`` over (P,) bool design vectors with one of :data:`METHODS`.

    Parameters
    ----------
    fitness : callable (P,) bool -> float or FitnessRecord
        As for :func:`solver.design.ga.run_ga` (picklable for the process pool and Dask). Its ``version``
        attribute, if any, is stored in the checkpoint; a checkpoint of another version is refused.
    n_genes : int
    method : str
        ``"descent"`` (default) or ``"paper-ga"``.
    options : SearchOptions (descent) or GAOptions (paper-ga), optional
        Defaults: ``SearchOptions(method=method)``, the paper's ``GAOptions()``.
    weave : solver.Weave, optional
        Gives the moves' neighbourhood (cells sharing a corner). Without it the cells are taken as a row
        of n_genes (neighbours i ± 1); for a sheet pass ``solver.sheet(M, N)``.
    max_solves, time_limit, stop_below
        Budget: at most this many solves (cache hits free), this many seconds of search (including the
        time before a resume), stop once the best L is at most this.
    executor, n_workers, mp_context
        As for :func:`solver.design.ga.run_ga`.
    resume : SearchState or GAState, optional
        A checkpoint of the same method (from ``callback``); see the module docstring.
    callback : callable(state) -> bool or None
        Called after solves (at most every 0.5 s, and at the end); True stops the run.
    should_stop : callable () -> bool, optional

    Returns
    -------
    solver.design.state.GAResult
        ``state`` is a :class:`SearchState` (or the GA's :class:`GAState`).
    """
    if method not in METHODS:
        raise ValueError(f"unknown search method {method!r}; choose from {', '.join(METHODS)}")
    if max_solves is not None and (isinstance(max_solves, bool) or not isinstance(max_solves, (int, np.integer)) or max_solves < 1):
        raise ValueError(f"max_solves must be a positive integer, got {max_solves!r}")
    if time_limit is not None and not (isinstance(time_limit, (int, float)) and time_limit > 0):
        raise ValueError(f"time_limit must be a positive number of seconds, got {time_limit!r}")
    version = fitness_version_of(fitness)
    if method == "paper-ga":
        if resume is not None and not isinstance(resume, GAState):
            raise ValueError(f"the checkpoint is of method {method_of(resume)!r}, not 'paper-ga'")
        return run_ga(
            fitness,
            n_genes,
            options,
            executor=executor,
            n_workers=n_workers,
            mp_context=mp_context,
            resume=resume,
            callback=callback,
            should_stop=should_stop,
            max_solves=max_solves,
            time_limit=time_limit,
            stop_below=stop_below,
        )
    n_genes = int(n_genes)
    if options is None:
        options = SearchOptions(method=method)
    if not isinstance(options, SearchOptions):
        raise ValueError(f"options of method {method!r} must be SearchOptions, got {type(options).__name__}")
    if options.method != method:
        options = replace(options, method=method)
    if options.start and max(options.start) >= n_genes:
        raise ValueError(f"search option start names cell {max(options.start)}, the search has {n_genes} cells (0-{n_genes - 1})")
    neighbours, lines, groups = _structure(weave, n_genes)

    if resume is not None:
        if not isinstance(resume, SearchState) or resume.method != method:
            raise ValueError(f"the checkpoint is of method {method_of(resume)!r}, not {method!r}")
        if resume.n_genes != n_genes:
            raise ValueError(f"checkpoint is for {resume.n_genes} cells, this run has {n_genes}")
        check_version(resume.fitness_version, version)
        options = resume.options
        saved = resume.history
        state = SearchState(options=options, n_genes=n_genes, fitness_version=version, cache=resume.cache, failures=resume.failures)
    else:
        saved = {k: [] for k in HISTORY_KEYS}
        state = SearchState(options=options, n_genes=n_genes, fitness_version=version)
    rng = np.random.default_rng(options.seed)
    symmetries, model = _fitness_structure(fitness, options)
    with _Evaluator(fitness, n_genes, executor, n_workers, mp_context) as evaluate:
        ev = BudgetedFitness(evaluate, state, max_solves, time_limit, stop_below, should_stop, callback, saved, symmetries)
        try:
            _run_descent(ev, options, n_genes, neighbours, rng, lines, groups, model)
        except SearchStopped as stop:
            state.done = str(stop)
    if state.population is None and state.best_theta is not None:
        state.population, state.scores = state.best_theta[None].copy(), np.array([state.best_score])
    if callback is not None:
        callback(state)
    return GAResult.of(state)
