"""Real multi-LiDAR recordings in SensorsCalibration's lidar2lidar format (PJLab-ADG/SensorsCalibration): the
``real_world`` road scenes and the hesai scene of ``../shared/data/real/pjlab``, read into :class:`Scene`, and
1-frame dataset folders (reference + one target) written from them. See ``docs/integrity_real.md``.

    scenes = [read_scene(p) for p in list_scenes(pjlab_root())]
    write_pair_dataset("ds", scenes[0], "left", T_world_target)
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lidar_fg.geometry import T_from_rpy
from lidar_fg.io.dataset import DatasetWriter
from lidar_fg.io.frames import read_frame
from lidar_fg.types import Frame, ScannerInfo

SCENES_SUBDIR = "lidar2lidar_real_world"
HESAI_SUBDIR = "lidar2lidar_hesai_scene1"
TARGETS = ("left", "right")  # real_world targets
NO_TIME_STAMP_NS = 0  # stamp of every frame of a recording without time (hesai): one shared instant
MODELS = {"top": "64-ring spinning (PJLab top)", "left": "short-range spinning (PJLab left)",
          "right": "short-range spinning (PJLab right)", "p64": "Hesai Pandar64", "qt": "Hesai PandarQT"}


def pjlab_root() -> Path | None:
    """``../shared/data/real/pjlab`` next to the project root (or ``$LIDAR_FG_PJLAB``); None when absent."""
    env = os.environ.get("LIDAR_FG_PJLAB")
    cands = [Path(env)] if env else []
    cands += [Path(__file__).resolve().parents[2].parent / "shared/data/real/pjlab", Path("../shared/data/real/pjlab")]
    for c in cands:
        if (c / SCENES_SUBDIR).is_dir():
            return c.resolve()
    return None


def hesai_dir(root: Path | None) -> Path | None:
    """The hesai scene folder under ``root`` (None when absent)."""
    if root is None or not (Path(root) / HESAI_SUBDIR / "initial_extrinsic.txt").is_file():
        return None
    return Path(root) / HESAI_SUBDIR


@dataclass
class Scene:
    """One instant seen by a rig: the frames (sensor frames; per-point ``t`` relative to the frame's stamp
    where the file has time) and the rough extrinsics ``T_<reference>_<target>`` of ``initial_extrinsic.txt``.
    ``family``: ``real_world`` or ``hesai``; ``time``: how the stamps were made."""

    name: str
    frames: dict[str, Frame]
    rough: dict[str, np.ndarray]
    rough_rpy_t: dict[str, list[float]] = field(default_factory=dict)
    family: str = "real_world"
    reference: str = "top"
    targets: tuple[str, ...] = TARGETS
    time: str = "per-point Unix seconds, one shared clock; stamp = the frame's first point"

    def model(self, sensor: str) -> str:
        return MODELS.get(sensor, MODELS.get(sensor.split("_")[0], "unknown"))


def rough_extrinsic(roll: float, pitch: float, yaw: float, t) -> np.ndarray:
    """SensorsCalibration's reading of ``initial_extrinsic.txt`` (``TransformUtil::GetRotation`` =
    ``Rz(yaw) Ry(pitch) Rx(roll)``, degrees in the file): maps target points into the reference frame."""
    return T_from_rpy(roll, pitch, yaw, t, degrees=True)


def _read_pcd(path: Path) -> Frame:
    """A frame with its stamp: per-point ``timestamp`` (absolute Unix seconds, one shared clock) -> stamp =
    the first point, ``t`` relative to it; an all-zero ``timestamp`` is no time -> stamp
    ``NO_TIME_STAMP_NS``, no ``t``. Not :mod:`lidar_fg.io.importers`' conversion, which keeps more float64
    resolution (whole seconds first): on these files its stamps differ by up to ~0.1 us and its ``t`` by up
    to 0.24 us, which would change every result; and it reads all-zero times as a relative ``t`` of 0."""
    f = read_frame(path, 0)
    ts = np.asarray(f.extra.pop("timestamp"), np.float64)
    name = path.stem.split("-")[0]
    if not np.any(ts):
        return Frame(f.points, NO_TIME_STAMP_NS, name, intensity=f.intensity, extra=f.extra, source=path)
    stamp_ns = int(round(float(ts.min()) * 1e9))
    return Frame(f.points, stamp_ns, name, t=ts - stamp_ns * 1e-9, intensity=f.intensity,
                 extra=f.extra, source=path)


def _by_device(text: str, key: str) -> dict[int, str]:
    """``device_id: N`` blocks of SensorsCalibration's text files: device -> the value after ``key``."""
    out, dev = {}, None
    for ln in text.splitlines():
        if ln.startswith("device_id:"):
            dev = int(ln.split(":", 1)[1])
        elif ln.startswith(key) and dev is not None:
            out[dev] = ln.split(":", 1)[1].strip()
    return out


def read_rig(folder: Path, family: str = "real_world") -> Scene:
    """A scene folder of SensorsCalibration's lidar2lidar format: ``lidar_cloud_path.txt`` (device ->
    file; device 0 is the reference) and ``initial_extrinsic.txt`` (device -> roll pitch yaw in degrees, x y z
    in metres, of the device in device 0's frame)."""
    folder = Path(folder)
    files = _by_device((folder / "lidar_cloud_path.txt").read_text(), "path")
    vals = {d: [float(v) for v in s.split()]
            for d, s in _by_device((folder / "initial_extrinsic.txt").read_text(), "(Roll").items()}
    frames = {d: _read_pcd(folder / Path(files[d]).name) for d in sorted(files)}
    names = {d: f.scanner for d, f in frames.items()}
    targets = tuple(names[d] for d in sorted(names) if d != 0)
    rough = {names[d]: rough_extrinsic(*vals[d][:3], vals[d][3:]) for d in sorted(names) if d != 0}
    time = ("none in the files (timestamp field all zeros): every frame stamped NO_TIME_STAMP_NS, no per-point t"
            if all(f.t is None for f in frames.values()) else Scene.time)
    name = folder.name.removeprefix("lidar2lidar_") if family != "real_world" else folder.name
    return Scene(name, {names[d]: frames[d] for d in sorted(frames)}, rough,
                 {names[d]: vals[d] for d in sorted(names) if d != 0}, family, names[0], targets, time)


def read_scene(folder: Path) -> Scene:
    """A ``real_world`` road scene (top, left, right)."""
    return read_rig(folder, "real_world")


def read_hesai_scene(folder: Path) -> Scene:
    """The hesai scene (p64, qt_201..qt_204)."""
    return read_rig(folder, "hesai")


def list_scenes(root: Path) -> list[Path]:
    """The ``real_world`` scene folders."""
    return sorted(p for p in (Path(root) / SCENES_SUBDIR).iterdir() if p.is_dir())


def scene_specs(root: Path, families: tuple[str, ...] = ("real_world", "hesai")) -> list[tuple[str, Path]]:
    """(family, folder) of every scene present: the real_world scenes, then the hesai scene."""
    out = [("real_world", p) for p in list_scenes(root)] if "real_world" in families else []
    h = hesai_dir(root)
    if "hesai" in families and h is not None:
        out.append(("hesai", h))
    return out


def load_scene(folder: Path, family: str | None = None) -> Scene:
    """A scene of either family (default: ``hesai`` for the hesai folder, else ``real_world``)."""
    family = family or ("hesai" if Path(folder).name == HESAI_SUBDIR else "real_world")
    return read_rig(folder, family)


def write_pair_dataset(root: Path, scene: Scene, target: str, T_world_target: np.ndarray) -> Path:
    """Dataset folder: the reference frame as the trusted reference (identity pose) and one target frame (a
    fixed target with the known pose ``T_world_target``), one frame each, NPZ."""
    ref = scene.reference
    with DatasetWriter(root, name=f"{scene.name}_{target}", overwrite=True) as w:
        w.add_scanner(ScannerInfo(ref, "reference", model=scene.model(ref), rate_hz=10.0,
                                  T_world_sensor=np.eye(4), clock="gnss"))
        w.add_scanner(ScannerInfo(target, "target", model=scene.model(target), rate_hz=10.0,
                                  T_world_sensor=T_world_target, clock="ntp"))
        w.write_frame(ref, scene.frames[ref])
        w.write_frame(target, scene.frames[target])
    return Path(root)
