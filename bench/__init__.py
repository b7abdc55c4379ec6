"""Corral's benchmarks: ``python -m bench [--quick] [SECTION ...]`` (``make bench``)."""
