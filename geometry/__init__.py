"""Geometry (NumPy only): the geometrizer Gamma and the persistent scene memory mu."""
