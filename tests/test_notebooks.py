"""The notebooks run top to bottom (executed with nbclient on the project's kernel); one that reads the real
recordings (``metadata.lidar_fg.needs_real_data``) is skipped when ``../shared/data/real`` is absent. They run on their
small settings (``LIDAR_FG_NOTEBOOK_QUICK``: fewer frames); the saved outputs are of the full settings."""

from __future__ import annotations

from pathlib import Path

import pytest
from conftest import REAL_DATA

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs(path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    nb = nbformat.read(path, as_version=4)
    if nb.metadata.get("lidar_fg", {}).get("needs_real_data") and not REAL_DATA.is_dir():
        pytest.skip(f"real recordings not present at {REAL_DATA}")
    from jupyter_client.kernelspec import KernelSpecManager

    km = KernelSpecManager()
    name = "python3" if "python3" in km.find_kernel_specs() else None
    if name is None:
        pytest.skip("no python3 kernel installed")
    monkeypatch.setenv("LIDAR_FG_NOTEBOOK_QUICK", "1")  # small settings: the kernel inherits the environment
    client = nbclient.NotebookClient(
        nb, timeout=300, kernel_name=name, resources={"metadata": {"path": str(path.parent)}}
    )
    client.execute()
    errors = [
        o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.get("output_type") == "error"
    ]
    assert not errors, errors
