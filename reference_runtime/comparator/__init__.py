"""Comparing two runs: pose-space differences, metrics against ground truth."""
