"""Benchmarks of pgat-slam (run as modules, e.g. ``python -m benchmarks.place_recognition``)."""
