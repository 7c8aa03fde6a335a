"""Benchmarks: each module is a `darhp bench ...` command printing JSON."""
