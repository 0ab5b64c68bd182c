"""Geometry of target surfaces and of rest shapes, with no physics in it.

* :mod:`.triangles` closest points on triangles (the kernel every search ends in) and the all-pairs oracle;
* :mod:`.boxtree` and :mod:`.pointgrid` a box tree over a target's faces and grids over its vertices, with the
  plain Python walks that the C extension (``solver/_cgeometry.c``) translates;
* :mod:`.target` :class:`~.target.Target`, a triangle mesh prepared for exact point-to-surface queries, and
  :mod:`.trackers` for point sets that move a little between queries;
* :mod:`.registration` the rigid registration of simulated nodes to a target, its steps in :mod:`.icp`;
* :mod:`.smooth` the smoothed surface of a rest shape (snag tops and walls removed) and the filled surface;
* :mod:`.align` rigid alignment of corresponding points; :mod:`.targets` analytic target surfaces.

Above :mod:`solver.model` and :mod:`solver.backend`; independent of the solve (:mod:`solver.morph`).
"""
