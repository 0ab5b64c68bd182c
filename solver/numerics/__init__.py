"""The numerics of the bar & hinge model: from a mesh and positions to energies, residuals, tangents and
their factorization.

* :mod:`.kernels` the compiled kernels (``solver/_ckernels.c``) of the energy, residual and tangent in one
  pass (:class:`~.kernels.FusedSystem`) and of a design's topology, with their numpy fallbacks;
* :mod:`.assembly` the free-DOF numbering and the sparse assembly of element matrices (the numpy path);
* :mod:`.linsolve` the factorization of the symmetric tangent (block LDLᵀ, CHOLMOD, QDLDL, SuperLU) with its
  inertia.

Above :mod:`solver.model` and :mod:`solver.backend`; below the solve (:mod:`solver.morph`).
"""
