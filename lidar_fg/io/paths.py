"""Paths that input files name, confined to their folder, and output folders that are safe to (re)write.

* A scanner name is one path component: no ``/``, ``\\``, ``..``, absolute path or NUL (it names a folder of
  the dataset). :func:`confined` resolves a path (symlinks too) and rejects one that leaves its root.
* :func:`prepare_output` creates an output folder. It refuses a path that is a file, is not writable, or is,
  holds or lies inside a source. ``overwrite`` deletes an existing folder only when its marker file
  (:data:`MARKER`) says that a previous run of the same command wrote it, never anything else.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Iterable
from pathlib import Path

from lidar_fg.errors import InputError

#: written into every output folder a command creates; ``--overwrite`` deletes only folders that hold it
MARKER = ".lidar_fg_output.json"


def check_name(name: object, what: str, where: str | Path | None = None) -> str:
    """``name`` if it is a usable folder name (one path component), else :class:`InputError`."""
    if not isinstance(name, str) or not name.strip():
        raise InputError(f"{what} must be a non-empty string, got {name!r}", where)
    bad = name in (".", "..") or any(c in name for c in ("/", "\\", "\0")) or Path(name).is_absolute()
    if bad:
        raise InputError(f"{what} {name!r} is not a plain folder name (no '/', '\\', '..', absolute paths)", where)
    return name


def is_within(path: str | Path, root: str | Path) -> bool:
    """Whether ``path`` (resolved, symlinks followed) is ``root`` or lies below it."""
    p, r = Path(path).resolve(), Path(root).resolve()
    return p == r or r in p.parents


def confined(root: str | Path, path: str | Path, what: str) -> Path:
    """``path`` if it stays inside ``root`` once resolved (symlinks followed), else :class:`InputError`."""
    if not is_within(path, root):
        raise InputError(f"{what} leaves its folder {root} (resolves to {Path(path).resolve()})", path)
    return Path(path)


def read_marker(out: str | Path) -> dict | None:
    """The marker of an output folder (command, time), or None when it has none or it is unreadable."""
    p = Path(out) / MARKER
    try:
        d = json.loads(p.read_text())
    except (OSError, ValueError):
        return None
    return d if isinstance(d, dict) else None


def check_output(out: str | Path, command: str, sources: Iterable[str | Path] = (), overwrite: bool = False,
                 must_be_empty: bool = True) -> Path:
    """Raise :class:`InputError` (naming ``out``) unless ``out`` may be written by ``command``; changes nothing.

    ``out`` must not be a file, must not be, hold or lie inside any of ``sources``, and its nearest existing
    folder must be writable. With ``must_be_empty``, an existing non-empty ``out`` needs ``overwrite`` and the
    marker of a previous ``command`` run.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError("output path exists and is a file, not a folder", out)
    for src in sources:
        if is_within(out, src) or is_within(src, out):
            raise InputError(f"output folder must not be, hold or lie inside the source {src}", out)
    parent = next(p for p in (out, *out.parents) if p.exists())
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"cannot write there ({parent} is not writable)", out)
    if must_be_empty and out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise InputError("output folder exists and is not empty (use overwrite)", out)
        marker = read_marker(out)
        if marker is None or marker.get("command") != command:
            wrote = f"`lidar-fg {marker.get('command')}`" if marker else "no lidar-fg command"
            raise InputError(f"overwrite deletes only a previous output of `lidar-fg {command}` (marked by {MARKER}); "
                             f"this folder holds {wrote}'s output: delete it yourself if you mean it", out)
    return out


def prepare_output(out: str | Path, command: str, sources: Iterable[str | Path] = (), overwrite: bool = False) -> Path:
    """:func:`check_output`, then delete a previous output of ``command`` (overwrite), create ``out`` and mark it."""
    out = check_output(out, command, sources, overwrite)
    if out.is_dir() and any(out.iterdir()):
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    mark_output(out, command)
    return out


def mark_output(out: str | Path, command: str) -> None:
    """Write the marker saying that ``command`` wrote ``out``."""
    (Path(out) / MARKER).write_text(json.dumps({"command": command, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
                                    + "\n")
