"""Benchmark registry and runner: named benchmarks -> JSON + a Markdown table.

A benchmark is a function taking a :class:`BenchContext`; it times the parts it cares about with
``ctx.timer(name)`` (each ``with`` block is one sample; per-item samples via ``ctx.add``) and
returns a dict of metrics. The runner records median and p95 of every timer, the metrics, and a line
describing the machine.

    @benchmark("io.read_pcd_100k", "read a 100k-point binary PCD")
    def _(ctx):
        path = ctx.tmp / "f.pcd"; ...
        for _ in range(ctx.repeat(20)):
            with ctx.timer("read"):
                read_frame(path)
        return {"points": 100_000}
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lidar_fg.io.outputs import flatten, write_summary
from lidar_fg.timing import Timings

_REGISTRY: dict[str, Benchmark] = {}


@dataclass
class Benchmark:
    name: str
    description: str
    func: Callable[[BenchContext], dict]
    report: Callable[[dict], str] | None = None  # extra Markdown for bench.md from the whole results dict


def benchmark(name: str, description: str = "", report: Callable[[dict], str] | None = None) -> Callable:
    """Register ``func`` as the benchmark ``name``; ``report(results)`` adds tables to bench.md."""

    def deco(func: Callable[[BenchContext], dict]) -> Callable[[BenchContext], dict]:
        if name in _REGISTRY:
            raise ValueError(f"benchmark {name!r} registered twice")
        _REGISTRY[name] = Benchmark(name, description or (func.__doc__ or "").strip().split("\n")[0], func, report)
        return func

    return deco


def registered() -> dict[str, Benchmark]:
    """The benchmarks registered so far (by the modules imported), by name."""
    return dict(sorted(_REGISTRY.items()))


@dataclass
class BenchContext(Timings):
    """Timings (``ctx.timer(name)``, ``ctx.add(name, s)``) plus a temporary folder and the quick flag."""

    tmp: Path = Path(".")
    quick: bool = False
    seeds: tuple[int, ...] = ()  # ``--seeds``: benchmarks over many seeds use these instead of their defaults
    frames: int = 0  # ``--frames``: sequence length instead of the benchmark's default (0: the default)
    keep: Path | None = None  # the output folder (``--out``): benchmarks may keep per-item records there
    modes: tuple[str, ...] = ()  # ``--modes``: many-seed benchmarks run only these of their modes (() = all)

    def repeat(self, n: int) -> int:
        """``n`` repetitions, or a few when running quick (smoke) mode."""
        return max(1, min(n, 3)) if self.quick else n


def machine_line() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (ValueError, OSError):
        mem = float("nan")
    return (
        f"{cpu}, {os.cpu_count()} cores, {mem:.0f} GiB, {platform.system()} {platform.release()}, "
        f"Python {platform.python_version()}, numpy {np.__version__}"
    )


def code_state() -> str:
    """The git commit of the running code, marked when ``lidar_fg/`` has uncommitted changes."""
    here = Path(__file__).resolve().parents[2]
    try:
        git = ["git", "-C", str(here)]
        head = subprocess.run([*git, "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=10)
        status = [*git, "status", "--porcelain", "--untracked-files=no", "lidar_fg"]
        dirty = subprocess.run(status, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    if head.returncode != 0:
        return "unknown (not a git checkout)"
    return head.stdout.strip() + (" + uncommitted changes in lidar_fg/" if dirty.stdout.strip() else "")


def kept_or_run(path: Path | None, frames: int, run: Callable[[], dict],
                reusable: Callable[[dict], bool] = lambda rec: True) -> tuple[dict, bool]:
    """One seed's record: the one kept at ``path`` when the same committed code wrote it for as many ``frames``
    (and ``reusable`` accepts it), else ``run()``, kept at ``path`` (strict JSON, read back as a kept record is).
    Returns (record, reused)."""
    code = code_state()
    if path is not None and path.is_file():
        old = json.loads(path.read_text())
        if old.get("code") == code and old.get("frames") == frames and "uncommitted" not in code and reusable(old):
            return old, True
    rec = run()
    if path is not None:
        write_summary(path, rec)
        rec = json.loads(path.read_text())
    return rec, False


#: metrics kept in bench.json only (too long for the table)
JSON_ONLY = ("config", "per_seed")


def _fmt(v: object) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def to_markdown(results: dict) -> str:
    lines = [
        f"Machine: {results['machine']}  ",
        f"Date: {results['date']}" + (" (quick)" if results["quick"] else "") + "  ",
        f"Code: {results.get('code', 'unknown')}",
        "",
        "| benchmark | timer | n | median ms | p95 ms |",
        "|---|---|---|---|---|",
    ]
    for name, e in results["benchmarks"].items():
        if "error" in e:
            lines.append(f"| {name} | ERROR: {e['error']} | | | |")
        for tname, s in e["timings"].items():
            lines.append(f"| {name} | {tname} | {s['n']} | {s['median_ms']:.2f} | {s['p95_ms']:.2f} |")
    lines += ["", "| benchmark | metric | value |", "|---|---|---|"]
    for name, e in results["benchmarks"].items():
        shown = {m: x for m, x in e["metrics"].items() if m not in JSON_ONLY}
        for k, v in flatten(shown).items():
            lines.append(f"| {name} | {k} | {_fmt(v)} |")
    return "\n".join(lines) + "\n"


