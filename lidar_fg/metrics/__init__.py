"""Metrics against truth: one definition of each, used by ``lidar-fg eval``, the report and the benchmarks
(``docs/design.md`` section 6).

    from lidar_fg.metrics.evaluate import evaluate_run, format_eval
    res = evaluate_run("ds", "out")          # writes out/eval.json; the integrity metrics too for a detect run

Modules: :mod:`.rates` (Wilson intervals, ROC/AUC, frame score, false-alarm and detection rates),
:mod:`.evaluate` (``lidar-fg eval``), :mod:`.integrity` (attacks, localisation, the report's numbers),
:mod:`.pipeline` (stages a-c), :mod:`.guarantee` (stage d), :mod:`.estimation` (the estimator on synthetic
sequences). Nothing in the processing chain imports this package.
"""
