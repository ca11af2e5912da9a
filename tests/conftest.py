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


#: fixture scopes shared by several tests of a module: the tests that share one run on one worker, so it is built
#: once, not once per worker
SHARED_SCOPES = ("module", "class", "package")


#: the longest modules (minutes of fixtures), handed to the workers first: a long group that starts last leaves the
#: other worker idle at the end (the suite took 300-460 s with the same tests in file order); the tests that share no
#: fixture (the doc snippets, the notebooks, ...), spread one by one, fill the end
LONG_MODULES = ("test_fleet", "test_sync", "test_integrity", "test_notebooks", "test_integrity_real", "test_live",
                "test_sim_city", "test_generality")


def _shared_fixtures(item: pytest.Item) -> set[str]:
    """The module-, class- or package-scoped fixtures ``item`` uses, directly or through other fixtures."""
    info = getattr(item, "_fixtureinfo", None)
    if info is None:  # not a python test function: keep it with its module
        return {"<module>"}
    return {name for name, defs in info.name2fixturedefs.items() if defs and defs[-1].scope in SHARED_SCOPES}


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """``make test`` runs ``pytest -n 2 --dist loadgroup``: the tests of a module that share a module-scoped
    fixture (directly or through another test: one connected set of fixtures) form one ``xdist_group``; a test
    that uses none is spread on its own (the doc snippets, the notebooks, the statistics tests). Two fixtures of a
    module that no test uses together (a 45-frame detect run and a 12-frame one) may be built on both workers at
    once, each still only once."""

    def module_of(item: pytest.Item) -> str:
        return getattr(getattr(item, "module", None), "__name__", "")

    def rank(item: pytest.Item) -> int:
        module = module_of(item).rsplit(".", 1)[-1]
        return LONG_MODULES.index(module) if module in LONG_MODULES else len(LONG_MODULES)

    items.sort(key=rank)  # stable: file order within a module and among the others
    shared = {id(item): _shared_fixtures(item) for item in items}
    parent: dict[tuple[str, str], tuple[str, str]] = {}  # union-find over (module, fixture)

    def find(x: tuple[str, str]) -> tuple[str, str]:
        while parent.setdefault(x, x) != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for item in items:
        keys = sorted((module_of(item), name) for name in shared[id(item)])
        for k in keys[1:]:
            parent[find(k)] = find(keys[0])
    for item in items:
        names = shared[id(item)]
        if names and item.get_closest_marker("xdist_group") is None:  # a module's own group (test_fleet) stays
            module, name = find((module_of(item), min(names)))
            # no "]" in the name: xdist reads the group after the last "@" of the node id only when no "]" follows
            item.add_marker(pytest.mark.xdist_group(f"{module}:{name}"))
