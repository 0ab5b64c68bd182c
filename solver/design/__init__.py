"""Inverse design: from a target surface to a snag pattern whose rest shape comes close to it (paper
section 5).

* :mod:`.fitness` L(θ) = deviation of the rest shape from the target + λ · number of snags (paper eq. (4));
* :mod:`.search` the searches over patterns (``descent``, the paper's GA), with
  :mod:`.searchstate` (their options, budget and resumable state) and :mod:`.symmetry` (one solve per orbit of
  the weave's symmetries);
* :mod:`.ga` the paper's genetic algorithm (MATLAB ``ga`` settings), with :mod:`.operators` (selection,
  crossover, mutation) and :mod:`.state` (options, state, result);
* :mod:`.executors` who evaluates a batch: this process, a process pool or a Dask cluster.

The top layer of :mod:`solver`: it uses the solve (:mod:`solver.morph`), the target and registration
(:mod:`solver.geometry`) and the deviation (:mod:`solver.measure`).
"""
