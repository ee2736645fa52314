"""Fuzz targets share tests/conftest.py's fixtures; settings and seeds are in fuzzing.py."""
