"""Validation studies and their report (``hmps-validate``): HMPS against FEM, theory and the paper.

Studies (each a :class:`validation.checks.StudyResult` of checks against an independent truth,
with figures): :mod:`validation.cantilever` (tip deflections against Timoshenko, the elastica
and converged FEM), :mod:`validation.topology` (the same IESO run with both backends; in 3D
self-consistency and the refined-FEM arbiter, :mod:`validation.arbiter`),
:mod:`validation.snapthrough` (limit loads of arches by both methods), :mod:`validation.paper`
(the paper's cases as ratios on a load pad the material survives, and its own protocol,
:mod:`validation.protocol`), :mod:`validation.initial_shapes` (method 2: CA-IESO from the
pre-cut starts).  :mod:`validation.report` runs them by scale and writes ``report.md`` and
``results.json``; :mod:`validation.cli` is the command.
"""
