"""Dataset folders (``docs/formats.md``): reading and writing; ``truth/`` is read by :mod:`lidar_fg.io.truth`.

```
DATASET/
  dataset.json                 {"name", "crs" (optional), "scanners": [names], ...extra metadata}
  <scanner>/scanner.json       role, model, pattern, rate_hz, T_world_sensor, clock
  <scanner>/frames/<stamp_ns>.<pcd|ply|npz|bin|las|laz>
  <scanner>/gnss.csv, <scanner>/ahrs.csv   optional
  truth/frames.csv, truth/attacks.json     simulator only
  truth/attack_frames.csv, truth/attack_labels/<scanner>/<stamp_ns>.npz   attack injectors (docs/attacks.md)
```
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

from lidar_fg.errors import InputError
from lidar_fg.io.frames import FRAME_EXTENSIONS, read_frame, write_frame
from lidar_fg.io.nav import read_ahrs_csv, read_gnss_csv, write_ahrs_csv, write_gnss_csv
from lidar_fg.io.paths import check_name, confined, prepare_output
from lidar_fg.io.tables import json_default
from lidar_fg.io.truth import Truth, read_json, read_truth, write_truth
from lidar_fg.types import AhrsSeries, Frame, GnssSeries, Recording, ScannerInfo

#: the largest stamp a frame may carry: int64 nanoseconds
MAX_STAMP_NS = 2**63 - 1


def _frame_files(frames_dir: Path) -> tuple[list[int], list[Path]]:
    """List frame files; reject unknown extensions, bad names and duplicated stamps."""
    if not frames_dir.is_dir():
        raise InputError("missing frames/ folder", frames_dir)
    stamped: list[tuple[int, Path]] = []
    for p in frames_dir.iterdir():
        if p.name.startswith("."):
            continue
        if p.suffix.lower() not in FRAME_EXTENSIONS:
            raise InputError(f"unknown frame extension {p.suffix!r} (known: {', '.join(FRAME_EXTENSIONS)})", p)
        if not (p.stem.isascii() and p.stem.isdigit()):  # '²' is a digit to isdigit, not to int
            raise InputError("frame file name must be <stamp_ns>.<ext> (integer nanoseconds)", p)
        if int(p.stem) > MAX_STAMP_NS:
            raise InputError(f"stamp {p.stem} ns is beyond int64 nanoseconds (year 2262); expected Unix-epoch "
                             "nanoseconds", p)
        stamped.append((int(p.stem), p))
    stamped.sort()
    for (s0, p0), (s1, p1) in zip(stamped, stamped[1:], strict=False):
        if s0 == s1:
            raise InputError(f"duplicate stamp {s0} ns: '{p0.name}' and '{p1.name}'", frames_dir)
    return [s for s, _ in stamped], [p for _, p in stamped]


def _load_file_frame(paths: list[Path], stamps: list[int], i: int) -> Frame:
    try:
        return read_frame(paths[i], stamps[i])
    except InputError as e:  # name the frame's index as well as its file
        if e.frame is not None:
            raise
        raise InputError(e.problem, e.path or paths[i], frame=i) from None


@dataclass
class Dataset:
    """A dataset folder: recordings by scanner name plus metadata."""

    root: Path
    name: str
    recordings: dict[str, Recording]
    crs: str | None = None
    meta: dict = field(default_factory=dict)
    truth_root: Path | None = None  # where this view's truth lies (default ROOT/truth; see :meth:`select`)

    @property
    def references(self) -> list[Recording]:
        return [r for r in self.recordings.values() if r.info.is_reference]

    @property
    def targets(self) -> list[Recording]:
        return [r for r in self.recordings.values() if not r.info.is_reference]

    @property
    def reference(self) -> Recording:
        """The (first) reference recording."""
        if not self.references:
            raise InputError("dataset has no reference scanner", self.root / "dataset.json")
        return self.references[0]

    @property
    def target(self) -> Recording:
        """The (first) target recording."""
        if not self.targets:
            raise InputError("dataset has no target scanner", self.root / "dataset.json")
        return self.targets[0]

    @property
    def truth_dir(self) -> Path:
        """``ROOT/truth``, or ``ROOT/truth/<target>`` for a view of one target of several (:meth:`select`)."""
        return self.truth_root if self.truth_root is not None else self.root / "truth"

    def select(self, target: str | None = None, reference: str | None = None) -> Dataset:
        """A view with one target (``target``: its name; default the first) and the references (``reference``:
        only that one). Frames stay on disk; the view's truth is ``truth/<target>/`` (the simulator writes one per
        target when there are several); ``truth/`` itself counts as the first target's only."""
        tgt = self._named(target, self.targets, "target") if target is not None else self.target
        refs = [self._named(reference, self.references, "reference")] if reference is not None else self.references
        per_target = self.root / "truth" / tgt.name
        # truth/ itself is the first target's; another target's truth is truth/<target>/ or none at all
        first = tgt is self.target
        truth_root = per_target if (per_target / "frames.csv").is_file() or not first else self.truth_root
        keep = {r.name for r in refs} | {tgt.name}
        recordings = {n: r for n, r in self.recordings.items() if n in keep}
        return Dataset(self.root, self.name, recordings, self.crs, self.meta, truth_root)

    def _named(self, name: str, recs: list[Recording], role: str) -> Recording:
        for r in recs:
            if r.name == name:
                return r
        raise InputError(f"no {role} scanner named {name!r} (the {role}s: {', '.join(r.name for r in recs) or 'none'})",
                         self.root / "dataset.json")

    def truth(self) -> Truth | None:
        """Ground truth, when the folder has ``truth/`` (never read by sync or detect)."""
        return read_truth(self.truth_dir) if self.truth_dir.is_dir() else None

    def require_truth(self, why: str) -> Truth:
        """:meth:`truth`, or an :class:`InputError` naming the folder and ``why`` the truth is needed."""
        truth = self.truth()
        if truth is None:
            raise InputError(f"dataset has no truth/ folder ({why})", self.root)
        return truth

    def __repr__(self) -> str:
        recs = ", ".join(f"{r.name}:{r.info.role}:{len(r)}" for r in self.recordings.values())
        return f"Dataset({self.name!r}, crs={self.crs}, {recs}, root={str(self.root)!r})"


def load_dataset(root: str | Path) -> Dataset:
    """Open a dataset folder; frames stay on disk until iterated."""
    root = Path(root)
    if not root.is_dir():
        raise InputError("dataset folder not found", root)
    meta = read_json(root / "dataset.json")
    names = meta.get("scanners")
    if not isinstance(names, list) or not names:
        raise InputError("'scanners' must be a non-empty list of scanner names", root / "dataset.json")
    crs = meta.get("crs")
    recordings: dict[str, Recording] = {}
    for entry in names:
        name = entry if isinstance(entry, str) else entry.get("name") if isinstance(entry, dict) else None
        if not name:
            raise InputError(f"bad scanner entry {entry!r}", root / "dataset.json")
        check_name(name, "scanner name", root / "dataset.json")
        sdir = confined(root, root / name, f"scanner folder {name!r}")
        sj = read_json(sdir / "scanner.json")
        try:
            info = ScannerInfo.from_dict(name, sj)
        except KeyError as e:
            raise InputError(f"missing key {e}", sdir / "scanner.json") from None
        except InputError as e:
            raise InputError(e.problem, sdir / "scanner.json") from None
        stamps, paths = _frame_files(confined(root, sdir / "frames", f"frames folder of {name!r}"))
        for p in paths:
            confined(root, p, "frame file")
        gnss = read_gnss_csv(sdir / "gnss.csv", crs) if (sdir / "gnss.csv").is_file() else None
        ahrs = read_ahrs_csv(sdir / "ahrs.csv") if (sdir / "ahrs.csv").is_file() else None
        recordings[name] = Recording(
            info,
            stamps,
            partial(_load_file_frame, paths, stamps),
            names=[p.name for p in paths],
            gnss=gnss,
            ahrs=ahrs,
            where=sdir / "frames",
        )
    return Dataset(root=root, name=meta.get("name", root.name), recordings=recordings, crs=crs, meta=meta)


def describe_dataset(ds: Dataset) -> str:
    """A short human-readable summary of a dataset (reads the first frame of each scanner)."""
    lines = [f"dataset {ds.name!r} at {ds.root} (crs: {ds.crs or 'local'})"]
    for rec in ds.recordings.values():
        lines.append(f"  {rec!r}")
        if len(rec):
            f = rec[0]
            rate = (len(rec) - 1) / (rec.stamps[-1] - rec.stamps[0]) if len(rec) > 1 else float("nan")
            lines.append(f"    first frame: {f!r}; measured rate {rate:.2f} Hz")
    truth = ds.truth()
    if truth is not None:
        lines.append(f"  truth: {len(truth)} target frames, {len(truth.attacks)} attacks")
    return "\n".join(lines)


class DatasetWriter:
    """Writes a dataset folder scanner by scanner; ``close()`` (or the context manager) writes dataset.json.

    >>> with DatasetWriter("out", name="demo", crs="EPSG:6677") as w:   # doctest: +SKIP
    ...     w.add_scanner(info)
    ...     w.write_frame(info.name, frame)
    """

    def __init__(
        self,
        root: str | Path,
        name: str | None = None,
        crs: str | None = None,
        meta: Mapping | None = None,
        frame_format: str = "npz",
        overwrite: bool = False,
        compress: bool | None = None,
        command: str = "DatasetWriter",
        sources: Iterable[str | Path] = (),
    ):
        """``compress``: None uses each format's default (NPZ compressed, PCD/PLY not); see ``write_frame``.
        ``overwrite`` replaces only a previous output of the same ``command`` and never a folder that is, holds
        or lies inside one of ``sources`` (:func:`lidar_fg.io.paths.prepare_output`)."""
        self.compress = compress
        self.root = prepare_output(root, command, sources, overwrite)
        ext = "." + frame_format.lstrip(".").lower()
        if ext not in FRAME_EXTENSIONS:
            raise InputError(f"unknown frame format {frame_format!r} (known: {', '.join(FRAME_EXTENSIONS)})")
        self.ext = ext
        self.name = name or self.root.name
        self.crs = crs
        self.meta = dict(meta or {})
        self.scanners: dict[str, ScannerInfo] = {}
        self._last_stamp: dict[str, int] = {}

    def add_scanner(self, info: ScannerInfo) -> Path:
        check_name(info.name, "scanner name", self.root)
        if info.name in self.scanners:
            raise InputError(f"scanner '{info.name}' added twice", self.root)
        self.scanners[info.name] = info
        sdir = self.root / info.name
        (sdir / "frames").mkdir(parents=True, exist_ok=True)
        (sdir / "scanner.json").write_text(json.dumps(info.to_dict(), indent=2) + "\n")
        return sdir

    def write_frame(self, scanner: str, frame: Frame) -> Path:
        """Write a frame as ``<scanner>/frames/<stamp_ns>.<ext>``; stamps must increase."""
        if scanner not in self.scanners:
            raise InputError(f"unknown scanner '{scanner}' (add_scanner first)", self.root)
        last = self._last_stamp.get(scanner)
        if last is not None and frame.stamp_ns <= last:
            kind = "duplicate" if frame.stamp_ns == last else "decreasing"
            raise InputError(f"{kind} stamp {frame.stamp_ns} ns after {last} ns", self.root / scanner, frame.index)
        self._last_stamp[scanner] = frame.stamp_ns
        return write_frame(self.root / scanner / "frames" / f"{frame.stamp_ns}{self.ext}", frame, self.compress)

    def write_gnss(self, scanner: str, gnss: GnssSeries, latlon: bool = False) -> Path:
        if latlon and not self.crs:
            raise InputError("writing GNSS as lat/lon needs the dataset crs", self.root)
        return write_gnss_csv(self.root / scanner / "gnss.csv", gnss, self.crs if latlon else None)

    def write_ahrs(self, scanner: str, ahrs: AhrsSeries) -> Path:
        return write_ahrs_csv(self.root / scanner / "ahrs.csv", ahrs)

    def write_truth(self, rows: Iterable[Mapping], attacks: Iterable[Mapping] = ()) -> Path:
        """Write ``truth/frames.csv`` (columns :data:`~lidar_fg.io.truth.TRUTH_COLUMNS`) and ``truth/attacks.json``."""
        return write_truth(self.root / "truth", rows, attacks)

    def close(self) -> Path:
        d = {"name": self.name, **({"crs": self.crs} if self.crs else {}), "scanners": list(self.scanners)}
        d.update({k: v for k, v in self.meta.items() if k not in d})
        (self.root / "dataset.json").write_text(json.dumps(d, indent=2, default=json_default) + "\n")
        return self.root

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type, *_) -> None:
        if exc_type is None:
            self.close()
