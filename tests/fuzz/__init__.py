"""Fuzz targets: hostile and broken input for every decoder (see tests/fuzz/fuzzing.py)."""
