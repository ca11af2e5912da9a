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
import socket
import time
import uuid
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

from lidar_fg.errors import InputError
from lidar_fg.files import write_text_atomic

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
    return read_marker_file(Path(out) / MARKER)


def read_marker_file(p: Path) -> dict | None:
    """A small JSON object file (marker, lock), or None when missing or unreadable."""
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


def mark_output(out: str | Path, command: str, files: Iterable[str | Path] | None = None, run_id: str | None = None,
                complete: bool = True) -> str:
    """Write the marker saying that ``command`` wrote ``out``; returns the run's id.

    With ``files`` (a run's outputs, names or paths inside ``out``) the marker is the run's manifest: which
    files this run wrote and whether it finished, so that a reader (``report``) refuses files left by another
    run in the same folder. Write it with ``complete=False`` before the first output and again at the end."""
    d: dict = {"command": command, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
               "run_id": run_id or uuid.uuid4().hex}
    if files is not None:
        d["complete"] = bool(complete)
        d["files"] = sorted({Path(f).name for f in files})
    write_text_atomic(Path(out) / MARKER, json.dumps(d) + "\n")
    return d["run_id"]


def add_to_manifest(out: str | Path, files: Iterable[str | Path]) -> None:
    """Add ``files`` (written after the run's outputs, by the same run) to the manifest of ``out``'s marker; a
    folder without a manifest is left as it is."""
    d = read_marker(out)
    if d is None or "files" not in d:
        return
    d["files"] = sorted(set(d["files"]) | {Path(f).name for f in files})
    write_text_atomic(Path(out) / MARKER, json.dumps(d) + "\n")


def check_same_run(out: str | Path, names: Iterable[str]) -> dict | None:
    """Raise :class:`InputError` unless the files ``names`` (those present in ``out``) were all written by the
    last, finished run in ``out`` (its marker's manifest). Returns the marker; None for a folder without a
    manifest (written before manifests existed: nothing to check)."""
    out = Path(out)
    marker = read_marker(out)
    if marker is None or "files" not in marker:
        return None
    run = f"`lidar-fg {marker.get('command')}` (started {marker.get('created')})"
    if not marker.get("complete"):
        raise InputError(f"the last run writing this folder, {run}, did not finish: its outputs are incomplete; "
                         "rerun it", out)
    for name in names:
        if (out / name).exists() and name not in marker["files"]:
            raise InputError(f"{name} was not written by the last run here, {run}, which wrote "
                             f"{', '.join(marker['files'])}: it is left from an older run; rerun, or use a new folder",
                             out)
    return marker


#: held in an output folder while a run writes it (``output_lock``)
LOCK = ".lidar_fg.lock"


@contextmanager
def output_lock(out: str | Path, command: str) -> Iterator[Path]:
    """Hold ``out`` (created if missing; removed again if the run leaves it empty) for one run: a second run into
    it while this one is alive is an :class:`InputError` naming the holder; a lock left by a run that died (its
    process is gone) is taken over."""
    out = Path(out)
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    path = out / LOCK
    me = {"pid": os.getpid(), "host": socket.gethostname(), "command": command,
          "since": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    tmp = out / f".lidar_fg.lock.{os.getpid()}"
    tmp.write_text(json.dumps(me) + "\n")
    try:
        for _ in range(3):
            try:
                os.link(tmp, path)  # atomic: the lock appears with its content, or not at all
                break
            except FileExistsError:
                holder = read_marker_file(path)
                if _alive(holder, path):
                    h = holder or {}
                    raise InputError(f"in use by another run: `lidar-fg {h.get('command')}` (pid {h.get('pid')} on "
                                     f"{h.get('host')}, since {h.get('since')}); wait for it, or write to another "
                                     f"folder (a lock left by a run that cannot be checked: delete {LOCK})",
                                     out) from None
                path.unlink(missing_ok=True)  # its run is gone
        else:
            raise InputError(f"could not take the lock {LOCK} (other runs keep taking it)", out)
    finally:
        tmp.unlink(missing_ok=True)
    try:
        yield out
    finally:
        if read_marker_file(path) == me:  # never remove another run's lock
            path.unlink(missing_ok=True)
        if created and not any(out.iterdir()):  # a run that failed before writing leaves no empty folder
            out.rmdir()


#: a lock of another host, or one that cannot be read, counts as held until it is this old (s)
LOCK_EXPIRY_S = 24 * 3600.0


def _alive(holder: dict | None, path: Path) -> bool:
    """Whether the run that holds a lock still runs: its process, when on this host; otherwise (another host, an
    unreadable lock) until the lock is :data:`LOCK_EXPIRY_S` old."""
    try:
        age = time.time() - path.stat().st_mtime
    except OSError:
        return False  # gone meanwhile
    pid = holder.get("pid") if holder else None
    if not isinstance(pid, int) or holder.get("host") != socket.gethostname():
        return age < LOCK_EXPIRY_S
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
