"""Benchmarks behind ``lidar-fg bench``: timings (median, p95) and accuracy metrics, saved as JSON + Markdown."""

from lidar_fg.bench.registry import BenchContext, all_benchmarks, benchmark, run

__all__ = ["BenchContext", "all_benchmarks", "benchmark", "run"]
