"""Benchmarks (``make bench``): speed reported as ratios against a baseline run side by side."""
