"""The dataset an attack edits: the (first) target's frames, labels, truth tables and poses.

Files are replaced (written to a temporary file and renamed), never written into, so an attacked copy may
hard-link its frames to the clean dataset (:func:`lidar_fg.attacks.apply.attack_dataset`). Truth is read
and written through :mod:`lidar_fg.io.truth`; what is written is described in ``docs/attacks.md``.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lidar_fg.attacks.spec import AttackSpec
from lidar_fg.errors import InputError
from lidar_fg.files import atomic_write
from lidar_fg.geometry import T_from_xyz_quat
from lidar_fg.io.dataset import Dataset, load_dataset
from lidar_fg.io.frames import read_frame, write_frame
from lidar_fg.io.tables import read_text_table
from lidar_fg.io.truth import (
    Truth,
    append_attacks,
    attack_kinds,
    attack_label_path,
    existing_attacks,
    label_path,
    read_attack_frames,
    rewrite_frames_table,
    write_attack_frames,
    write_attack_labels,
    write_labels,
)
from lidar_fg.types import Frame

#: actor label written for injected points when truth/labels/<target>/<stamp>.npz is rewritten
ATTACK_LABEL = -1

#: wraps an attack's frame loop (a progress bar)
FrameLoop = Callable[[Iterable[int]], Iterable[int]]


@dataclass
class FrameTruth:
    """Attack truth of one target frame: per-point injected mask and removed points (sensor frame)."""

    injected: np.ndarray
    removed: np.ndarray
    touched: bool = False


@dataclass
class AttackPlan:
    """An attack checked against the dataset: its spec, resolved frame range and stream, and the values
    resolved before the points are read (``info``, extended by the applier; goes to truth/attacks.json)."""

    spec: AttackSpec
    start: int
    end: int
    index: int  # position in truth/attacks.json (seeds the attack's random stream)
    info: dict  # resolved values that go to truth/attacks.json


class AttackContext:
    """The (first) target of a dataset folder, its stamps/files, truth tables and poses; all writes go here."""

    def __init__(self, root: Path, ds: Dataset | None = None):
        self.root = Path(root)
        self.ds = ds if ds is not None else load_dataset(self.root)
        rec = self.ds.target
        self.name = rec.name
        self.info = rec.info
        self.frames_dir = self.root / rec.name / "frames"
        self.stamps_ns: list[int] = [int(s) for s in rec.stamps_ns]
        self.exts = [Path(n).suffix for n in rec.names]
        self.N = len(self.stamps_ns)
        if self.N == 0:
            raise InputError("the target has no frames", self.frames_dir)
        d = np.diff(self.stamps_ns) * 1e-9
        self.period = float(np.median(d)) if len(d) else 1.0 / self.info.rate_hz
        self.truth_dir = self.root / "truth"
        self.truth = Truth({}, root=self.truth_dir)  # per-point label files
        self.labels_dir = label_path(self.truth_dir, self.name, 0).parent
        refs = self.ds.references
        self.ref_name = refs[0].name if refs else None
        self.ref_stamps_ns = [int(s) for s in refs[0].stamps_ns] if refs else []
        # truth/frames.csv (kept as text: untouched cells stay byte-identical)
        self.fcsv_path = self.truth_dir / "frames.csv"
        self.fcsv: tuple[list[str], list[list[str]]] | None = None
        self.t_true: np.ndarray | None = None
        self.poses: np.ndarray | None = None
        self.pose_source = None
        if self.fcsv_path.is_file():
            header, rows = read_text_table(self.fcsv_path)
            if len(rows) != self.N:
                raise InputError(f"{len(rows)} rows for {self.N} target frames", self.fcsv_path)
            self.fcsv = (header, rows)
            col = {c: i for i, c in enumerate(header)}
            try:
                if "t_true" in col:
                    self.t_true = np.array([float(r[col["t_true"]]) for r in rows])
                if all(c in col for c in ("x", "y", "z", "qx", "qy", "qz", "qw")):
                    xyz = np.array([[float(r[col[c]]) for c in ("x", "y", "z")] for r in rows])
                    q = np.array([[float(r[col[c]]) for c in ("qx", "qy", "qz", "qw")] for r in rows])
                    self.poses = T_from_xyz_quat(xyz, q).reshape(-1, 4, 4)
                    self.pose_source = "truth/frames.csv"
            except ValueError as e:
                raise InputError(f"unparsable number ({e})", self.fcsv_path) from None
        if self.poses is None and self.info.T_world_sensor is not None:
            self.poses = np.tile(self.info.T_world_sensor, (self.N, 1, 1))
            self.pose_source = f"{self.name}/scanner.json T_world_sensor (fixed)"
        # truth/attack_frames.csv
        self.af_path = self.truth_dir / "attack_frames.csv"
        self.kinds: list[list[str]] = [[] for _ in range(self.N)]
        self.n_injected = np.zeros(self.N, np.int64)
        self.n_removed = np.zeros(self.N, np.int64)
        self.time_shift = np.zeros(self.N)
        if self.af_path.is_file():
            af = read_attack_frames(self.af_path)
            if len(af["frame"]) != self.N:
                raise InputError(f"{len(af['frame'])} rows for {self.N} target frames", self.af_path)
            if any(af[c].size and af[c].dtype.kind != "i" for c in ("n_injected", "n_removed")):
                raise InputError("columns 'n_injected', 'n_removed' must hold integers", self.af_path)
            self.kinds = [attack_kinds(a) for a in af["attack"]]
            self.n_injected[:] = af["n_injected"]
            self.n_removed[:] = af["n_removed"]
            self.time_shift[:] = af["time_shift"]
        elif self.fcsv is not None and "attack" in self.fcsv[0]:
            i = self.fcsv[0].index("attack")
            self.kinds = [attack_kinds(r[i]) for r in self.fcsv[1]]
        self.ftruth: dict[int, FrameTruth] = {}
        self.renamed: dict[int, int] = {}  # frame -> stamp_ns it had when this run started

    # ---- poses
    def pose(self, k: int, frame_mode: str = "world") -> np.ndarray:
        """T_world_sensor of target frame k (identity for ``frame_mode="sensor"``)."""
        if frame_mode == "sensor":
            return np.eye(4)
        if self.poses is None:
            raise InputError("no target pose (truth/frames.csv or T_world_sensor in scanner.json)", self.root)
        return self.poses[k]

    def require_pose(self, spec: AttackSpec, why: str) -> None:
        """Raise the spec's error unless the target pose is known or the spec works in the sensor frame."""
        if spec.params.get("frame") == "sensor" or self.poses is not None:
            return
        raise spec.error(
            f"{why} needs the target pose: none in truth/frames.csv (x,y,z,qx..qw) nor T_world_sensor in "
            f"{self.name}/scanner.json; add one, or give sensor-frame parameters (frame=sensor treats the "
            f"sensor frame as the world, right for a fixed target)", "frame")

    def pose_source_of(self, spec: AttackSpec) -> str | None:
        """Where the poses of ``spec`` come from (for truth/attacks.json)."""
        return "sensor frame (frame=sensor)" if spec.params["frame"] == "sensor" else self.pose_source

    # ---- frames, labels
    def path(self, k: int) -> Path:
        """The frame file of target frame k."""
        return self.frames_dir / f"{self.stamps_ns[k]}{self.exts[k]}"

    def read(self, k: int) -> Frame:
        """Target frame k as it is now."""
        f = read_frame(self.path(k), self.stamps_ns[k])
        f.index, f.scanner = k, self.name
        return f

    def write(self, k: int, frame: Frame) -> None:
        """Replace target frame k (under its current stamp)."""
        frame.stamp_ns = self.stamps_ns[k]
        atomic_write(self.path(k), lambda p: write_frame(p, frame))

    def labels(self, k: int) -> np.ndarray | None:
        """Per-point actor labels of target frame k (truth/labels), None when absent."""
        return self.label_file(self.name, self.stamps_ns[k])

    def label_file(self, scanner: str, stamp_ns: int) -> np.ndarray | None:
        """Per-point actor labels of one frame of any scanner, None when absent."""
        if not label_path(self.truth_dir, scanner, stamp_ns).is_file():
            return None
        return self.truth.labels(scanner, stamp_ns)

    def write_labels(self, k: int, label: np.ndarray) -> None:
        """Replace the actor labels of target frame k (int32)."""
        write_labels(self.truth_dir, self.name, self.stamps_ns[k], np.asarray(label, np.int32))

    def rewrite_labels(self, k: int, fn: Callable[[np.ndarray], np.ndarray]) -> None:
        """Replace the actor labels of target frame k by ``fn(labels)`` when it has labels."""
        lab = self.labels(k)
        if lab is not None:
            self.write_labels(k, fn(lab.astype(np.int32)))

    def frame_truth(self, k: int, n_points: int) -> FrameTruth:
        """Attack truth of target frame k (loaded once, for its ``n_points`` points before this run)."""
        ft = self.ftruth.get(k)
        if ft is None:
            d = self.truth.attack_labels(self.name, self.stamps_ns[k], n_points)
            ft = FrameTruth(d["injected"], d["removed"])
            if len(ft.injected) != n_points:
                raise InputError(f"{len(ft.injected)} labels for {n_points} points of the frame",
                                 attack_label_path(self.truth_dir, self.name, self.stamps_ns[k]))
            self.ftruth[k] = ft
        return ft

    def mark(self, k: int, kind: str, time_shift: float = 0.0) -> None:
        """Record that ``kind`` attacked target frame k (adding ``time_shift`` s to its content shift)."""
        if kind not in self.kinds[k]:
            self.kinds[k].append(kind)
        self.time_shift[k] += time_shift
        ft = self.ftruth.get(k)
        if ft is not None:
            ft.touched = True

    def replace_content(self, k: int, g: Frame, kind: str, time_shift: float) -> None:
        """Whole-frame replacement: every point is fake, nothing is 'removed' (the genuine frame is gone)."""
        self.write(k, g)
        if self.labels(k) is not None:
            self.write_labels(k, np.full(len(g), ATTACK_LABEL, np.int32))
        ft = self.ftruth[k]  # loaded by the caller for the frame's previous point count
        ft.injected = np.ones(len(g), bool)
        ft.removed = np.zeros((0, 3))
        self.mark(k, kind, time_shift)

    def restamp(self, k: int, new_ns: int) -> None:
        """Rename frame k (frame file, actor labels, attack labels) to a new stamp."""
        old = self.stamps_ns[k]
        if new_ns == old:
            return
        self.renamed.setdefault(k, old)
        moves = [(self.path(k), self.frames_dir / f"{new_ns}{self.exts[k]}")]
        for path_of in (label_path, attack_label_path):
            if path_of(self.truth_dir, self.name, old).is_file():
                moves.append((path_of(self.truth_dir, self.name, old), path_of(self.truth_dir, self.name, new_ns)))
        for a, b in moves:
            if b.exists():
                raise InputError(f"cannot rename to existing {b.name}", b.parent)
            os.replace(a, b)
        self.stamps_ns[k] = int(new_ns)

    # ---- truth tables
    def write_truth(self, resolved: list[dict]) -> None:
        """Write the attack labels of the frames touched, truth/attack_frames.csv, the ``attack`` (and for
        renamed frames ``stamp``, ``offset_true``) cells of truth/frames.csv, and append ``resolved`` to
        truth/attacks.json."""
        self.truth_dir.mkdir(parents=True, exist_ok=True)
        for k, ft in self.ftruth.items():
            if not ft.touched:
                continue
            self.n_injected[k] = int(ft.injected.sum())
            self.n_removed[k] = len(ft.removed)
            write_attack_labels(self.truth_dir, self.name, self.stamps_ns[k], ft.injected, ft.removed)
        attack = ["+".join(k) if k else "none" for k in self.kinds]
        rows = [[k, self.stamps_ns[k] * 1e-9, attack[k], int(self.n_injected[k]), int(self.n_removed[k]),
                 round(float(self.time_shift[k]), 9)] for k in range(self.N)]
        write_attack_frames(self.truth_dir, rows)
        if self.fcsv is not None:
            header, frows = self.fcsv
            if "attack" not in header:
                header.append("attack")
                for r in frows:
                    r.append("none")
            col = {c: i for i, c in enumerate(header)}
            for k, r in enumerate(frows):
                r[col["attack"]] = attack[k]
                if k in self.renamed:
                    stamp = self.stamps_ns[k] * 1e-9
                    if "stamp" in col:
                        r[col["stamp"]] = repr(float(stamp))
                    if "offset_true" in col and self.t_true is not None:
                        r[col["offset_true"]] = repr(float(self.t_true[k] - stamp))
            rewrite_frames_table(self.truth_dir, header, frows)
        if resolved:
            append_attacks(self.truth_dir, resolved)

    def n_existing_attacks(self) -> int:
        """How many attacks truth/attacks.json lists already (0 without that file)."""
        return len(existing_attacks(self.truth_dir))
