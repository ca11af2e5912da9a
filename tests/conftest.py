"""Shared fixtures: the real recordings folder (tests skip when it is absent) and small synthetic frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lidar_fg.types import Frame

REAL_DATA = (Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "real").resolve()


@pytest.fixture
def real_data() -> Path:
    if not REAL_DATA.is_dir():
        pytest.skip(f"real recordings not present at {REAL_DATA}")
    return REAL_DATA


def make_frame(n: int = 500, stamp_ns: int = 1_000_000_000, seed: int = 0, extras: bool = True) -> Frame:
    rng = np.random.default_rng(seed)
    return Frame(
        points=rng.normal(scale=15.0, size=(n, 3)),
        stamp_ns=stamp_ns,
        t=np.sort(rng.uniform(0.0, 0.1, n)),
        intensity=rng.uniform(0, 200, n).astype(np.float32),
        extra={"ring": rng.integers(0, 32, n).astype(np.uint16)} if extras else {},
    )


@pytest.fixture
def frame() -> Frame:
    return make_frame()


#: modules whose tests are spread one by one over the workers (``make test`` runs ``pytest -n 2 --dist loadgroup``);
#: every other module runs on one worker, so its module-scoped fixtures (a simulated dataset, a detect run) are built
#: once, not once per worker
SPREAD_MODULES = ("test_doc_snippets",)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        module = getattr(getattr(item, "module", None), "__name__", "")
        if module.rsplit(".", 1)[-1] not in SPREAD_MODULES:
            item.add_marker(pytest.mark.xdist_group(module))
