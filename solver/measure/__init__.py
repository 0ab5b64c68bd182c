"""Measures of a rest shape: its deviation from a target surface after registration (:mod:`.deviation`, paper
eq. (4)) and its curvatures (:mod:`.curvature`, the scaling study of paper Fig. 4).

Above :mod:`solver.geometry`; used by the inverse design (:mod:`solver.design`).
"""
