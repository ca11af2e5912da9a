"""I/O benchmarks: reading a 100k-point PCD, iterating a 300-frame dataset."""

from __future__ import annotations

import numpy as np

from lidar_fg.bench.registry import BenchContext, benchmark
from lidar_fg.io.dataset import DatasetWriter, load_dataset
from lidar_fg.io.frames import read_frame, write_frame
from lidar_fg.types import Frame, ScannerInfo


def _frame(n: int, rng: np.random.Generator, stamp_ns: int = 0) -> Frame:
    return Frame(
        points=rng.normal(scale=20.0, size=(n, 3)),
        stamp_ns=stamp_ns,
        t=np.sort(rng.uniform(0.0, 0.1, n)),
        intensity=rng.uniform(0, 255, n).astype(np.float32),
        extra={"ring": rng.integers(0, 32, n).astype(np.uint16)},
    )


@benchmark("io.read_pcd_100k", "read a 100k-point binary PCD (x y z intensity t ring)")
def read_pcd_100k(ctx: BenchContext) -> dict:
    rng = np.random.default_rng(0)
    metrics = {}
    for compressed in (False, True):
        name = "binary_compressed" if compressed else "binary"
        path = write_frame(ctx.tmp / f"{name}.pcd", _frame(100_000, rng), compressed=compressed)
        for _ in range(ctx.repeat(20)):
            with ctx.timer(f"read_{name}"):
                f = read_frame(path, stamp_ns=0)
        metrics[f"points_{name}"] = len(f)
        metrics[f"file_MB_{name}"] = path.stat().st_size / 1e6
    return metrics


@benchmark("io.iterate_300_frames", "iterate a 300-frame dataset of 24k-point .npz frames (frames/s)")
def iterate_300(ctx: BenchContext) -> dict:
    rng = np.random.default_rng(1)
    n_frames = 30 if ctx.quick else 300
    root = ctx.tmp / "ds"
    with DatasetWriter(root, name="bench") as w:
        w.add_scanner(ScannerInfo("target", "target", model="synthetic", pattern="non_repetitive"))
        for k in range(n_frames):
            w.write_frame("target", _frame(24_000, rng, stamp_ns=k * 100_000_000))
    metrics = {"frames": n_frames, "points_per_frame": 24_000}
    rates = []
    for _ in range(ctx.repeat(3)):
        rec = load_dataset(root).target
        with ctx.timer("iterate_all"):
            n = sum(1 for _ in rec)
        rates.append(n / ctx.samples["iterate_all"][-1])
    metrics["frames_per_s_median"] = float(np.median(rates))
    return metrics
