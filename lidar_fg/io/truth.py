"""Ground truth of a dataset folder (``truth/``): the one reader and writer of its tables.

```
truth/frames.csv                          per target frame: stamp, t_true, offset_true, pose, attack (simulator)
truth/attacks.json                        {"attacks": [...]} resolved attack specs
truth/attack_frames.csv                   per target frame: attack kinds ('+'-joined or 'none'), points
                                          injected/removed, time shift (attack injectors, docs/attacks.md)
truth/attack_labels/<scanner>/<stamp_ns>.npz, truth/labels/<scanner>/<stamp_ns>.npz, actors.npz, reference_frames.csv
truth/<target>/frames.csv, reference_frames.csv, attacks.json, attack_frames.csv   each target's, when a simulated
                                          dataset has several (labels, actors.npz, scene.json stay in truth/)
```
Truth is never read by ``sync`` or ``detect``; ``eval``, ``report`` and the benchmarks score against it.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lidar_fg.errors import InputError
from lidar_fg.files import atomic_write
from lidar_fg.io.tables import json_default, read_table, save_npz, write_table

TRUTH_COLUMNS = ("frame", "stamp", "t_true", "offset_true", "x", "y", "z", "qx", "qy", "qz", "qw", "attack")
#: truth/attack_frames.csv (written by lidar_fg.attacks; see docs/attacks.md)
ATTACK_FRAME_COLUMNS = ("frame", "stamp", "attack", "n_injected", "n_removed", "time_shift")
NO_ATTACK = "none"


def attack_kinds(attack: str | None) -> list[str]:
    """The kinds of an ``attack`` cell, in order ('tree+delay' -> ['tree', 'delay']; 'none', '' or None -> [])."""
    kinds = [k.strip() for k in str(attack or "").split("+")]
    return [k for k in kinds if k and k.lower() != NO_ATTACK]


def read_attack_frames(path: str | Path) -> dict[str, np.ndarray]:
    """Columns of ``truth/attack_frames.csv`` (:data:`ATTACK_FRAME_COLUMNS`; ``attack`` as text, ``frame`` integers)."""
    cols = read_table(path, ATTACK_FRAME_COLUMNS[:2] + ATTACK_FRAME_COLUMNS[3:], text_columns=["attack"])
    if cols["frame"].size and cols["frame"].dtype.kind != "i":
        raise InputError("column 'frame' must hold integers", path)
    return cols


def write_truth(truth_dir: str | Path, rows: Iterable[Mapping], attacks: Iterable[Mapping] = ()) -> Path:
    """Write ``truth/frames.csv`` (columns :data:`TRUTH_COLUMNS`) and ``truth/attacks.json``."""
    tdir = Path(truth_dir)
    write_table(tdir / "frames.csv", TRUTH_COLUMNS, rows)
    (tdir / "attacks.json").write_text(json.dumps({"attacks": list(attacks)}, indent=2, default=float) + "\n")
    return tdir


def label_path(truth_dir: str | Path, scanner: str, stamp_ns: int) -> Path:
    """``truth/labels/<scanner>/<stamp_ns>.npz``: per-point actor ids of one frame."""
    return Path(truth_dir) / "labels" / scanner / f"{stamp_ns}.npz"


def attack_label_path(truth_dir: str | Path, scanner: str, stamp_ns: int) -> Path:
    """``truth/attack_labels/<scanner>/<stamp_ns>.npz``: injected mask and removed points of one frame."""
    return Path(truth_dir) / "attack_labels" / scanner / f"{stamp_ns}.npz"


def write_labels(truth_dir: str | Path, scanner: str, stamp_ns: int, label: np.ndarray) -> None:
    """Write (atomically, replacing) the per-point actor ids of one frame, in the dtype given."""
    save_npz(label_path(truth_dir, scanner, stamp_ns), label=label)


def write_attack_labels(truth_dir: str | Path, scanner: str, stamp_ns: int, injected: np.ndarray,
                        removed: np.ndarray) -> None:
    """Replace (atomically) the attack truth of one frame: ``injected`` per point, ``removed`` (M, 3) sensor frame."""
    save_npz(attack_label_path(truth_dir, scanner, stamp_ns), injected=injected,
             removed=np.asarray(removed, np.float64).reshape(-1, 3))


def write_attack_frames(truth_dir: str | Path, rows: Iterable[Sequence]) -> Path:
    """Replace (atomically) ``truth/attack_frames.csv`` (rows in :data:`ATTACK_FRAME_COLUMNS` order)."""
    path = Path(truth_dir) / "attack_frames.csv"
    atomic_write(path, lambda p: write_table(p, ATTACK_FRAME_COLUMNS, rows))
    return path


def rewrite_frames_table(truth_dir: str | Path, header: Sequence[str], rows: Iterable[Sequence[str]]) -> Path:
    """Replace (atomically) ``truth/frames.csv`` with text cells (read by :func:`~lidar_fg.io.tables.read_text_table`),
    so that cells an edit did not touch stay byte-identical."""
    path = Path(truth_dir) / "frames.csv"
    atomic_write(path, lambda p: write_table(p, header, rows))
    return path


def write_reference_frames(truth_dir: str | Path, rows: Iterable[Sequence]) -> Path:
    """``truth/reference_frames.csv``: per reference frame ``frame, stamp, t_true``."""
    return write_table(Path(truth_dir) / "reference_frames.csv", ("frame", "stamp", "t_true"), rows)


def write_actors(truth_dir: str | Path, **tracks: np.ndarray) -> Path:
    """``truth/actors.npz``: the actor tracks (keys as :meth:`Truth.actors` returns them)."""
    path = Path(truth_dir) / "actors.npz"
    np.savez_compressed(path, **tracks)
    return path


def write_scene(truth_dir: str | Path, info: Mapping) -> Path:
    """``truth/scene.json``: how the simulator drew the scene (seed, frames, clock, models, ...)."""
    path = Path(truth_dir) / "scene.json"
    path.write_text(json.dumps(info, indent=2) + "\n")
    return path


def read_scene(truth_dir: str | Path) -> dict:
    """``truth/scene.json`` ({} without that file)."""
    p = Path(truth_dir) / "scene.json"
    return read_json(p) if p.is_file() else {}


def existing_attacks(truth_dir: str | Path) -> list[dict]:
    """The attacks ``truth/attacks.json`` lists ([] without that file)."""
    p = Path(truth_dir) / "attacks.json"
    return read_json(p).get("attacks", []) if p.is_file() else []


def append_attacks(truth_dir: str | Path, resolved: list[dict]) -> Path:
    """Append resolved attack specs to ``truth/attacks.json`` (replaced atomically)."""
    p = Path(truth_dir) / "attacks.json"
    text = json.dumps({"attacks": existing_attacks(truth_dir) + resolved}, indent=2, default=json_default) + "\n"
    atomic_write(p, lambda q: q.write_text(text))
    return p


def read_json(path: Path) -> dict:
    """A JSON object from ``path``; :class:`InputError` naming the file when missing, invalid or not an object."""
    if not path.is_file():
        raise InputError("file not found", path)
    try:
        d = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise InputError(f"invalid JSON ({e})", path) from None
    if not isinstance(d, dict):
        raise InputError("expected a JSON object", path)
    return d



@dataclass
class Truth:
    """Simulator ground truth: per target frame columns of ``truth/frames.csv``, the attack list, and
    (read on demand) per-point actor labels, actor tracks and reference frame times."""

    frames: dict[str, np.ndarray]
    attacks: list[dict] = field(default_factory=list)
    root: Path | None = None
    shared: Path | None = None  # truth/ of a per-target view truth/<target>/: labels, actors.npz found there

    def __len__(self) -> int:
        return len(self.frames["frame"])

    def labels(self, scanner: str, stamp_ns: int) -> np.ndarray:
        """Per-point actor id of one frame (0 static, > 0 actor), in the frame file's point order."""
        path = self._path("labels", scanner, f"{stamp_ns}.npz")
        with np.load(path) as d:
            return d["label"]

    def attack_frames(self) -> dict[str, np.ndarray]:
        """Per target frame: ``frame, stamp, attack`` ('+'-joined kinds or 'none'), ``n_injected, n_removed,
        time_shift`` (s) from ``truth/attack_frames.csv``; without that file, from ``frames.csv`` (zeros)."""
        if self.root is not None and (self.root / "attack_frames.csv").is_file():
            return read_attack_frames(self.root / "attack_frames.csv")
        n = len(self)
        attack = self.frames.get("attack", np.asarray(["none"] * n, dtype=object))
        return {"frame": self.frames["frame"], "stamp": self.frames["stamp"], "attack": attack,
                "n_injected": np.zeros(n, np.int64), "n_removed": np.zeros(n, np.int64), "time_shift": np.zeros(n)}

    def attack_labels(self, scanner: str, stamp_ns: int, n_points: int | None = None) -> dict[str, np.ndarray] | None:
        """``injected`` (bool per point of the frame file) and ``removed`` ((M, 3) sensor frame) of an attacked
        frame (``truth/attack_labels/<scanner>/<stamp_ns>.npz``). For a frame without that file (not attacked):
        None, or all-False / empty when ``n_points`` is given."""
        p = None if self.root is None else attack_label_path(self.root, scanner, stamp_ns)
        if p is None or not p.is_file():
            if n_points is None:
                return None
            return {"injected": np.zeros(int(n_points), bool), "removed": np.zeros((0, 3))}
        with np.load(p) as d:
            return {"injected": d["injected"].astype(bool), "removed": d["removed"].reshape(-1, 3)}

    def actors(self) -> dict[str, np.ndarray]:
        """Actor tracks: ``times`` (reference clock), ``ids``, ``kind``, ``positions`` (A, T, 3), ``yaw``,
        ``visible``, ``sizes``, ``rig_id``; with several targets also ``target_names`` and ``target_rig_ids``,
        and in a target's view (truth/<target>/) ``rig_id`` is that target's rig."""
        with np.load(self._path("actors.npz")) as d:
            out = {k: d[k] for k in d.files}
        if "target_names" in out and self.root is not None and self.root.name in out["target_names"].tolist():
            out["rig_id"] = out["target_rig_ids"][out["target_names"].tolist().index(self.root.name)]
        return out

    def reference_frames(self) -> dict[str, np.ndarray]:
        return read_table(self._path("reference_frames.csv"), ["frame", "stamp", "t_true"])

    def _path(self, *parts: str) -> Path:
        if self.root is None:
            raise InputError("truth has no folder to read from")
        p = self.root.joinpath(*parts)
        if not p.exists() and self.shared is not None and self.shared.joinpath(*parts).exists():
            return self.shared.joinpath(*parts)
        if not p.exists():
            raise InputError("missing ground-truth file", p)
        return p


def read_truth(truth_dir: str | Path) -> Truth:
    """``truth/``; a folder with only ``attack_frames.csv`` (an attacked real recording) gives its columns. For one
    target's ``truth/<target>/`` the labels and actor tracks are read from ``truth/`` (what every target shares)."""
    truth_dir = Path(truth_dir)
    parent = truth_dir.parent
    shared = parent if parent.name == "truth" and (parent / "actors.npz").is_file() else None
    if not (truth_dir / "frames.csv").is_file() and (truth_dir / "attack_frames.csv").is_file():
        cols = read_attack_frames(truth_dir / "attack_frames.csv")
    else:
        cols = read_table(truth_dir / "frames.csv", TRUTH_COLUMNS[:-1], text_columns=["attack"])
    attacks_path = truth_dir / "attacks.json"
    attacks = read_json(attacks_path).get("attacks", []) if attacks_path.is_file() else []
    return Truth(cols, attacks, truth_dir, shared)


def frame_truth(truth_dir: Path, n_frames: int, notes: list[str]) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Per target frame 0..n_frames-1: the attack text (None where truth has no row) and the true offset (NaN
    where unknown), each None when the truth has none; what is missing or ignored is appended to ``notes``."""
    tdir = Path(truth_dir)
    af_path, fr_path = tdir / "attack_frames.csv", tdir / "frames.csv"
    no_truth = f"No ground truth in {tdir} (truth/attack_frames.csv): detection rates and ROC need truth."
    if not af_path.is_file() and not fr_path.is_file():
        notes.append(no_truth)
        return None, None
    truth = read_truth(tdir)
    offset: np.ndarray | None = None
    if "offset_true" in truth.frames:
        offset = np.full(n_frames, np.nan)
        f = truth.frames["frame"]
        ok = (f >= 0) & (f < n_frames)
        offset[f[ok].astype(int)] = truth.frames["offset_true"][ok]
    if not af_path.is_file():
        if "attack" not in truth.frames:
            notes.append(no_truth)
            return None, offset
        notes.append(f"Truth attacks read from {fr_path} (no truth/attack_frames.csv).")
    af = truth.attack_frames()
    f = np.asarray(af["frame"]).astype(int)
    ok = (f >= 0) & (f < n_frames)
    if af_path.is_file() and (~ok).any():
        notes.append(f"{int((~ok).sum())} truth rows of {af_path.name} are outside frames 0..{n_frames - 1}; ignored.")
    attack = np.full(n_frames, None, dtype=object)
    attack[f[ok]] = af["attack"][ok]
    missing = int(sum(a is None for a in attack))
    if missing:
        notes.append(f"Truth has no row for {missing} of {n_frames} frames; they are left out of truth metrics.")
    return attack, offset
