"""Imports every module that registers benchmarks (one module per pipeline stage)."""

from lidar_fg.bench import (  # noqa: F401  (registers on import)
    estimation_bench,
    integrity_bench,
    integrity_real_bench,
    io_bench,
    pipeline_bench,
    sim_bench,
    similarity_bench,
    sync_bench,
)
