"""Benchmarks (`mixline bench ...`)."""
