"""Per-stage timing: ``with timings.timer("stage"):`` blocks collect samples; ``summary()`` gives median/p95."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np


@dataclass
class Timings:
    samples: dict[str, list[float]] = field(default_factory=dict)

    @contextmanager
    def timer(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.add(name, time.perf_counter() - t0)

    def add(self, name: str, seconds: float) -> None:
        self.samples.setdefault(name, []).append(seconds)

    def merge(self, other: Timings) -> None:
        for k, v in other.samples.items():
            self.samples.setdefault(k, []).extend(v)

    def summary(self) -> dict[str, dict[str, float]]:
        """Per stage: n, median, p95, mean and total (ms)."""
        out = {}
        for k, v in self.samples.items():
            a = np.asarray(v) * 1e3
            out[k] = {"n": len(a), "median_ms": float(np.median(a)), "p95_ms": float(np.percentile(a, 95)),
                      "mean_ms": float(a.mean()), "total_ms": float(a.sum())}
        return out
