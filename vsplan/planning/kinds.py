"""Codes of the image models for the compiled kernel (:mod:`vsplan.planning._kernels`).

A model hands the kernel its data through ``kernel_data()`` (``(kind, pts, nvec, d_star)``), so neither the
kernel nor :mod:`vsplan.planning.fast` imports the model classes.
"""

#: Known target (sec. 2): ``pts`` are the target points in the goal frame (m).
KNOWN = 0
#: Planar target (sec. 3): ``pts`` are ``m*_j = A^-1 p*_j`` (N, 3), ``nvec = n*``.
PLANAR = 1
