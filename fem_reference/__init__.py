"""Voxel FEM reference (FORMULATION.md §3): not built yet; the FEM issue fills this package."""
