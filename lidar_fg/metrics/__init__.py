"""Metrics against truth: one definition of each, used by ``lidar-fg eval``, the report and the benchmarks.

See ``docs/design.md`` (section "Layout").
"""
