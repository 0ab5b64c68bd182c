"""operators.py
------------
The genetic operators of one generation, as MATLAB ``ga`` applies them (MathWorks, "How the genetic algorithm
works"): the initial population, rank scaling (:func:`rank_expectation`), stochastic uniform selection,
scattered crossover, flip mutation, :func:`next_generation` and the stall test (:func:`stall_reached`). Every
random number comes from the ``numpy.random.Generator`` passed in, in a fixed order.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from .state import GAOptions


# ----------------------------------------------------------------------------------------------
# operators (fast batched versions, each with its slow obvious reference)
# ----------------------------------------------------------------------------------------------


def initial_population(n_genes: int, options: GAOptions, rng: np.random.Generator) -> np.ndarray:
    """The paper's initial population, topped up MATLAB-style.

    Row 0 is all zero; rows 1 .. n_seeded-1 each get ``k ~ U{1..P}`` ones at distinct random cells;
    the remaining rows are uniform random bits (MATLAB's bitstring creation function).

    Returns
    -------
    (S, P) bool
    """
    S, P = options.population_size, n_genes
    pop = np.zeros((S, P), dtype=bool)
    n_var = max(options.n_seeded - 1, 0)
    if n_var:
        k = rng.integers(1, P + 1, size=n_var)
        # a random permutation per row; its first k entries are the ones
        ranks = np.argsort(rng.random((n_var, P)), axis=1)
        pop[1 : 1 + n_var] = ranks < k[:, None]
    first_random = options.n_seeded  # n_seeded = 0: no all-zero row either
    pop[first_random:] = rng.random((S - first_random, P)) < 0.5
    return pop


def rank_expectation(scores: np.ndarray, n_parents: int) -> np.ndarray:
    """MATLAB ``fitscalingrank``: expectation ∝ 1/√rank, summing to ``n_parents``.

    Parameters
    ----------
    scores : (S,) float
        Raw fitness (smaller is better). Ties are ranked in index order (stable sort).
    n_parents : int

    Returns
    -------
    (S,) float
    """
    scores = np.asarray(scores, dtype=np.float64)
    order = np.argsort(scores, kind="stable")
    expectation = np.zeros(len(scores))
    expectation[order] = 1.0 / np.sqrt(np.arange(1, len(scores) + 1))
    return n_parents * expectation / expectation.sum()


def select_stochastic_uniform(expectation: np.ndarray, n_parents: int, rng: np.random.Generator) -> np.ndarray:
    """MATLAB ``selectionstochunif`` (stochastic universal sampling).

    Lays the individuals on a line, each section as long as its expectation, and steps along it in
    equal steps of ``1/n_parents`` from a uniform random start below one step.

    Parameters
    ----------
    expectation : (S,) float
    n_parents : int
    rng : numpy.random.Generator
        One uniform number is drawn.

    Returns
    -------
    (n_parents,) int
        Indices of the selected parents, in line order.
    """
    start = rng.random()
    return _sus_positions(expectation, n_parents, start)


def _sus_positions(expectation, n_parents, start):
    wheel = np.cumsum(expectation) / np.sum(expectation)
    step = 1.0 / n_parents
    positions = start * step + step * np.arange(n_parents)
    # first section whose right end lies beyond the position (MATLAB: position < wheel(j))
    idx = np.searchsorted(wheel, positions, side="right")
    return np.minimum(idx, len(wheel) - 1)


def crossover_scattered(first: np.ndarray, second: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """MATLAB ``crossoverscattered``: each gene from the first parent where a coin says so.

    Parameters
    ----------
    first, second : (C, P) bool
        Parent pairs.
    rng : numpy.random.Generator
        Draws a (C, P) uniform array.

    Returns
    -------
    (C, P) bool
    """
    take_first = rng.random(first.shape) < 0.5
    return np.where(take_first, first, second)


def mutate_flip(parents: np.ndarray, rate: float, rng: np.random.Generator) -> np.ndarray:
    """Bitstring ``mutationuniform``: flip each gene with probability ``rate``.

    Parameters
    ----------
    parents : (C, P) bool
    rate : float
    rng : numpy.random.Generator
        Draws a (C, P) uniform array.

    Returns
    -------
    (C, P) bool
    """
    return parents ^ (rng.random(parents.shape) < rate)


def next_generation(population: np.ndarray, scores: np.ndarray, options: GAOptions, rng: np.random.Generator) -> np.ndarray:
    """One MATLAB ``stepGA``: elites, crossover children, mutation children (in that row order).

    Parameters
    ----------
    population : (S, P) bool
    scores : (S,) float
    options : GAOptions
    rng : numpy.random.Generator

    Returns
    -------
    (S, P) bool
        The next population; rows 0 .. E-1 are the elites, best first.
    """
    E, C = options.elite_count, options.n_crossover
    n_parents = options.n_parents
    expectation = rank_expectation(scores, n_parents)
    parents = select_stochastic_uniform(expectation, n_parents, rng)
    # stepGA shuffles: the selection is in line order, which would pair neighbours of similar rank
    parents = parents[rng.permutation(n_parents)]
    elites = population[np.argsort(scores, kind="stable")[:E]]
    pairs = parents[: 2 * C].reshape(C, 2)
    xover = crossover_scattered(population[pairs[:, 0]], population[pairs[:, 1]], rng)
    mutants = mutate_flip(population[parents[2 * C :]], options.mutation_rate, rng)
    return np.concatenate([elites, xover, mutants], axis=0)


def stall_reached(best: Sequence[float], window: int, tolerance: float) -> bool:
    """MATLAB's ``totalChange`` stall test on the per-generation best fitness.

    ``|best[-1-W] - best[-1]| / (W · max(1, |best[-1]|)) <= tolerance`` (False while fewer than W+1
    values exist). Note the ``max(1, ·)``: below 1 the test is on absolute change per generation.
    """
    if len(best) <= window:
        return False
    old, new = float(best[-1 - window]), float(best[-1])
    return abs(old - new) / (window * max(1.0, abs(new))) <= tolerance
