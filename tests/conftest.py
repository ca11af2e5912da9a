"""Shared fixtures: the real recordings folder (tests skip when it is absent) and small synthetic frames."""

from __future__ import annotations

import os
from pathlib import Path

# `pytest -n N` runs N worker processes, one per core: each worker's numerical libraries (OpenMP in Open3D and
# small_gicp, OpenBLAS) use one thread, not one per core each (2 workers x 2 threads on 2 cores ran the suite
# about 15 % slower). Set before numpy is imported; a value the caller set stays.
if os.environ.get("PYTEST_XDIST_WORKER"):
    for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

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


#: the longest modules (minutes of fixtures), handed to the workers first: a long group that starts last leaves the
#: other worker idle at the end (the suite took 300-460 s with the same tests in file order); the doc snippets,
#: spread one by one, fill the end
LONG_MODULES = ("test_fleet", "test_sync", "test_integrity", "test_notebooks", "test_integrity_real", "test_live",
                "test_sim_city", "test_generality")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    def rank(item: pytest.Item) -> int:
        module = getattr(getattr(item, "module", None), "__name__", "").rsplit(".", 1)[-1]
        return LONG_MODULES.index(module) if module in LONG_MODULES else len(LONG_MODULES)

    items.sort(key=rank)  # stable: file order within a module and among the others
    for item in items:
        module = getattr(getattr(item, "module", None), "__name__", "")
        if module.rsplit(".", 1)[-1] not in SPREAD_MODULES:
            item.add_marker(pytest.mark.xdist_group(module))
