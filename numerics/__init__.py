"""Numerics both backends share, on the voxel grid: the layer between the model and the solvers.

``voxel`` (the model, problems, configuration, readers and writers) <- ``numerics`` <- ``hmps``
and ``fem_reference`` (which never import each other) <- ``optimize`` <- ``validation``.

* :mod:`numerics.stiffness`: the small-strain hexahedral stiffness ``K_0`` of a design (assembled,
  or as a product: ``StiffnessOperator``), its DOF numbering, rigid-body modes and pyamg's
  smoothed-aggregation hierarchy (seeded);
* :mod:`numerics.multigrid`: the geometric multigrid on the voxel grid (Chebyshev smoothing,
  Galerkin coarse grids; numba kernels);
* :mod:`numerics.precondition`: ``K_0^-1`` as a preconditioner, chosen by the model's shape
  and size (sparse LU, one AMG V-cycle, one multigrid V-cycle), and reused across designs;
* :mod:`numerics.eigen`: the lowest eigenpairs of a pencil by LOBPCG from a seeded start (the
  stability judgement's tangent modes, the HMPS arc length's bifurcation test);
* :mod:`numerics.continuation`: arc-length path following through limit points (one predictor,
  corrector, step control and peak fit; the backends pass their residual, linear solves and
  stop test; the HMPS and the Total-Lagrangian FEM limit loads);
* :mod:`numerics.corners`: the exact Jacobians of the voxels' trilinear maps at their corners
  (inversion and stretch tests of both backends; numba);
* :mod:`numerics.sizing`: the memory and time an analysis of a voxel box needs, before it is
  built (the size guard);
* :mod:`numerics.threads`: one BLAS thread for a block of code, through a controller made once.
"""
