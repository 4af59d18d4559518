"""Validation studies and the report (HMPS against FEM, theory and the paper): not built yet."""
