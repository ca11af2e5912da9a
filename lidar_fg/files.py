"""Atomic file writes: every output is written to a temporary file in its folder and renamed over the target,
so an interrupted run leaves the previous file or none, never a truncated one."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path


def atomic_write(path: Path, write: Callable[[Path], object]) -> None:
    """Write through a temporary file in the same folder and rename it over ``path``: never writes into a
    hard-linked file (an attacked copy's frames may be links to the clean ones). The temporary name starts with
    '.', which dataset readers skip, and keeps the extension, which frame writers use to pick the format."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_text_atomic(path: str | Path, text: str, encoding: str = "utf-8") -> Path:
    """``path.write_text(text)`` through :func:`atomic_write` (the folder is created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda p: p.write_text(text, encoding=encoding))
    return path
