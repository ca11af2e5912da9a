"""Runs the benchmarks behind ``lidar-fg bench``: imports every module that registers one, runs the chosen ones,
writes ``bench.json`` and ``bench.md`` (with the machine line and the code state)."""

from __future__ import annotations

import fnmatch
import tempfile
import time
import traceback
from collections.abc import Callable
from pathlib import Path

from lidar_fg.bench import (  # noqa: F401  (each registers its benchmarks on import)
    calibration_bench,
    estimation_bench,
    fault_bench,
    fleet_bench,
    generality_bench,
    integrity_bench,
    integrity_real_bench,
    io_bench,
    pipeline_bench,
    profile_bench,
    sim_bench,
    similarity_bench,
    sync_bench,
)
from lidar_fg.bench.registry import BenchContext, Benchmark, code_state, machine_line, registered, to_markdown
from lidar_fg.io.outputs import write_summary


def all_benchmarks() -> dict[str, Benchmark]:
    """All benchmarks of the project, by name."""
    return registered()


def run(
    patterns: list[str] | None = None, out: Path | None = None, quick: bool = False,
    echo: Callable[[str], None] = print, seeds: tuple[int, ...] = (), frames: int = 0, modes: tuple[str, ...] = (),
) -> dict:
    """Run the benchmarks whose names match any glob in ``patterns``; write ``bench.json`` and ``bench.md``.

    ``seeds``, ``frames`` and ``modes`` override the defaults of the benchmarks that run over many seeds
    (generality)."""
    benches = all_benchmarks()
    chosen = [b for n, b in benches.items() if not patterns or any(fnmatch.fnmatch(n, p) for p in patterns)]
    if not chosen:
        raise ValueError(f"no benchmark matches {patterns}; known: {', '.join(benches)}")
    results = {
        "machine": machine_line(),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "code": code_state(),
        "quick": quick,
        "seeds": list(seeds),
        "frames": int(frames),
        "modes": list(modes),
        "benchmarks": {},
    }
    for b in chosen:
        echo(f"[bench] {b.name}: {b.description}")
        with tempfile.TemporaryDirectory(prefix="lidar_fg_bench_") as tmp:
            ctx = BenchContext(tmp=Path(tmp), quick=quick, seeds=tuple(seeds), frames=int(frames), keep=out,
                               modes=tuple(modes))
            t0 = time.perf_counter()
            try:
                metrics, error = b.func(ctx) or {}, None
            except Exception as e:  # a failing benchmark is reported, the others still run
                metrics, error = {}, f"{type(e).__name__}: {e}"
                echo(traceback.format_exc())
            entry = {
                "description": b.description,
                "wall_s": time.perf_counter() - t0,
                "timings": ctx.summary(),
                "metrics": metrics,
            }
            if error:
                entry["error"] = error
            results["benchmarks"][b.name] = entry
    md = to_markdown(results)
    for report in dict.fromkeys(b.report for b in chosen if b.report is not None):
        md += "\n" + report(results)
    echo(md)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        write_summary(out / "bench.json", results)
        (out / "bench.md").write_text(md)
        echo(f"[bench] wrote {out / 'bench.json'} and {out / 'bench.md'}")
    return results
