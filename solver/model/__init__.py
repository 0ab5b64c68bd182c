"""The model: what a woven sheet with snags is, before anything is solved.

* :mod:`.material` the ribbon material (Mylar by default) and its bar & hinge stiffnesses;
* :mod:`.weave` the weave pattern (a sheet of over/under crossings) and :mod:`.weaves3d` woven cones and
  other 3D weaves; :mod:`.ribbons` the ribbons that run through a weave;
* :mod:`.snags` snag blocks and the trivial (flat-folded) shape of every snag;
* :mod:`.mesh` the bar & hinge mesh of a trivial shape; :mod:`.elements` the energy, forces and stiffness of
  one bar and one hinge (Liu & Paulino 2017);
* :mod:`.graph` connected components, the one graph routine the model needs.

The bottom layer of :mod:`solver`: it imports nothing of the package but :mod:`solver.backend`.
"""
