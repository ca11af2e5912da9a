"""The demo: the main job on an embedded default (a simulated rooftop scenario).

It runs every stage that exists so far and prints where each output is. Stages are added here as
they land (simulate -> sync -> detect -> report -> eval).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from lidar_fg.io.dataset import load_dataset


def run_demo(out: Path, frames: int = 60, seed: int = 0, echo=print) -> dict[str, Path]:
    """Simulate the default scenario into ``out/dataset`` and run the available stages on it."""
    from lidar_fg.cli import describe_dataset
    from lidar_fg.sim import simulate

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    outputs: dict[str, Path] = {}
    t0 = time.perf_counter()
    echo(f"[demo] simulating the 'rooftop' scenario: {frames} target frames, seed {seed}")
    ds_path = simulate("rooftop", out=out / "dataset", frames=frames, seed=seed, preview=True, overwrite=True)
    outputs["dataset"] = ds_path
    outputs["preview"] = ds_path / "preview.png"
    echo(f"[demo] simulated in {time.perf_counter() - t0:.1f} s")
    ds = load_dataset(ds_path)
    echo(describe_dataset(ds))
    (out / "outputs.json").write_text(json.dumps({k: str(v) for k, v in outputs.items()}, indent=2) + "\n")
    echo("[demo] outputs:")
    for k, v in outputs.items():
        echo(f"  {k:10s} {v}")
    return outputs
