"""Benchmarks (`make bench`, `python -m experiments.bench`): medians, p95 and ratios against a same-run baseline."""
