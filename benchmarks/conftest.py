"""Benchmarks run on whatever JAX backend is present; results name it (see results/)."""
