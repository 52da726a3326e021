"""Benchmarks: ``python -m defoneos_mava.bench physics ...`` (results under benchmarks/)."""
