"""Benchmarks behind ``o2vmap bench``: each prints JSON ratios against a reference run in the same process."""
