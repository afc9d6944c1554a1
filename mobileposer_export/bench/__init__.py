"""Latency benchmarks (mpx bench)."""
