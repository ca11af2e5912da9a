"""Benchmarks behind ``lidar-fg bench``: timings (median, p95) and accuracy metrics, saved as JSON + Markdown.

Each ``*_bench.py`` module registers its benchmarks with :func:`lidar_fg.bench.registry.benchmark` and keeps
only case building and tables (the logic is the library's); :mod:`lidar_fg.bench.runner` runs them:

    from lidar_fg.bench.runner import all_benchmarks, run
    run(["sync.*"], out=Path("bench_out"), quick=True)
"""
