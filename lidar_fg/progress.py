"""Progress bars for long loops (tqdm), off when ``enabled`` is False."""

from __future__ import annotations

from collections.abc import Iterable


def progress(it: Iterable, total: int, desc: str, enabled: bool = True, leave: bool = True) -> Iterable:
    """``it`` wrapped in a tqdm bar counting frames (or ``it`` itself when disabled)."""
    if not enabled:
        return it
    from tqdm import tqdm

    return tqdm(it, total=total, desc=desc, unit="frame", leave=leave)
