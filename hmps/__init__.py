"""HMPS particle solver (FORMULATION.md §2): not built yet; the HMPS issue fills this package."""
