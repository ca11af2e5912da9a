"""Core data model: frames, scanners, recordings, navigation series.

Conventions
-----------
* ``T_a_b`` is the 4x4 homogeneous transform that maps points from frame ``b`` to frame ``a``
  (``p_a = T_a_b @ p_b``), e.g. ``T_world_sensor``.
* Frame stamps are integers in nanoseconds on the scanner's *own* clock (``stamp_ns``);
  ``stamp`` is the same in seconds. Per-point times ``t`` are seconds relative to the stamp.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from functools import partial
from pathlib import Path

import numpy as np

from lidar_fg.errors import InputError

ROLES = ("reference", "target")
PATTERNS = ("spinning", "non_repetitive")
CLOCKS = ("gnss", "ntp", "free")


class FrameStatus(StrEnum):
    """Per-frame status of a synchronisation output row (``docs/formats.md``)."""

    OK = "ok"
    UNVERIFIABLE = "unverifiable"
    REJECTED = "rejected"


@dataclass
class Frame:
    """One LiDAR frame.

    Attributes:
        points: (N, 3) float64 coordinates in the sensor frame, all finite.
        stamp_ns: stamp on the scanner's own clock, ns.
        scanner: name of the scanner that produced it.
        t: optional (N,) per-point time offsets from the stamp, s.
        intensity: optional (N,) float32 intensity / reflectivity.
        extra: further per-point fields (ring, ...), each (N,) or (N, k).
        index: 0-based index in its recording's stamp order (-1 when unknown).
        source: file the frame was read from, if any.
        n_invalid: points dropped on reading (NaN/inf coordinates); never dropped silently.
    """

    points: np.ndarray
    stamp_ns: int
    scanner: str = ""
    t: np.ndarray | None = None
    intensity: np.ndarray | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    index: int = -1
    source: Path | None = None
    n_invalid: int = 0

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise InputError(f"points must be N x 3, got shape {pts.shape}", self.source, self._label())
        self.points = pts
        self.stamp_ns = int(self.stamp_ns)
        n = len(pts)
        if self.t is not None:
            self.t = np.asarray(self.t, dtype=np.float64).reshape(-1)
        if self.intensity is not None:
            self.intensity = np.asarray(self.intensity, dtype=np.float32).reshape(-1)
        for name, arr in [("t", self.t), ("intensity", self.intensity), *self.extra.items()]:
            if arr is not None and len(arr) != n:
                raise InputError(f"field '{name}' has {len(arr)} values for {n} points", self.source, self._label())

    def _label(self) -> int | str | None:
        return self.index if self.index >= 0 else None

    @property
    def stamp(self) -> float:
        """Stamp in seconds on the scanner's clock."""
        return self.stamp_ns * 1e-9

    def __len__(self) -> int:
        return len(self.points)

    @property
    def is_empty(self) -> bool:
        return len(self.points) == 0

    def select(self, mask: np.ndarray) -> Frame:
        """A copy holding only the points where ``mask`` is true (or the given indices)."""
        return Frame(
            points=self.points[mask],
            stamp_ns=self.stamp_ns,
            scanner=self.scanner,
            t=None if self.t is None else self.t[mask],
            intensity=None if self.intensity is None else self.intensity[mask],
            extra={k: v[mask] for k, v in self.extra.items()},
            index=self.index,
            source=self.source,
            n_invalid=self.n_invalid,
        )

    def __repr__(self) -> str:
        fields = (
            ["xyz"]
            + (["t"] if self.t is not None else [])
            + (["intensity"] if self.intensity is not None else [])
            + list(self.extra)
        )
        return (
            f"Frame(scanner={self.scanner!r}, index={self.index}, stamp={self.stamp:.9f}, "
            f"points={len(self)}, fields={fields}, n_invalid={self.n_invalid})"
        )


#: |R^T R - I| and |det R - 1| above this: not a rotation (a printed matrix with 6 decimals is ~1e-6 off)
ROTATION_TOLERANCE = 1e-3


def _float_array(value: object, what: str) -> np.ndarray:
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{what} must be numbers, got {value!r}") from None


def check_transform(T: object, what: str = "transform") -> np.ndarray:
    """``T`` as a float64 4x4 rigid transform, or :class:`InputError` saying what is wrong with it (shape,
    finiteness, bottom row ``0 0 0 1``, a rotation block that is not orthonormal with determinant +1)."""
    A = _float_array(T, what)
    if A.shape != (4, 4):
        raise InputError(f"{what} must be a 4x4 matrix, got shape {A.shape}")
    if not np.all(np.isfinite(A)):
        raise InputError(f"{what} must be finite")
    if not np.allclose(A[3], [0.0, 0.0, 0.0, 1.0], rtol=0.0, atol=1e-9):
        raise InputError(f"{what}: bottom row must be 0 0 0 1, got {A[3].tolist()}")
    R = A[:3, :3]
    off = float(np.max(np.abs(R.T @ R - np.eye(3))))
    det = float(np.linalg.det(R))
    if off > ROTATION_TOLERANCE or abs(det - 1.0) > ROTATION_TOLERANCE:
        raise InputError(f"{what}: the 3x3 block is not a rotation (max |R^T R - I| = {off:.3g}, det = {det:.6g}); "
                         "a scale or shear cannot be a sensor pose")
    return A


@dataclass
class ScannerInfo:
    """Static description of one scanner (``<scanner>/scanner.json``).

    ``gnss_lever_arm`` is the GNSS antenna position in the sensor frame (m), when the scanner carries
    GNSS; ``extra`` keeps any further keys of scanner.json (round-tripped, not interpreted).
    """

    name: str
    role: str
    model: str = "unknown"
    pattern: str = "spinning"
    rate_hz: float = 10.0
    T_world_sensor: np.ndarray | None = None
    clock: str = "ntp"
    gnss_lever_arm: np.ndarray | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        who = f"scanner '{self.name}'"
        if self.gnss_lever_arm is not None:
            arm = _float_array(self.gnss_lever_arm, f"{who}: gnss_lever_arm")
            if arm.shape != (3,) or not np.all(np.isfinite(arm)):
                raise InputError(f"{who}: gnss_lever_arm must be 3 finite numbers (m), got {self.gnss_lever_arm!r}")
            self.gnss_lever_arm = arm
        if self.role not in ROLES:
            raise InputError(f"{who}: role must be one of {ROLES}, got {self.role!r}")
        if self.pattern not in PATTERNS:
            raise InputError(f"{who}: pattern must be one of {PATTERNS}, got {self.pattern!r}")
        if self.clock not in CLOCKS:
            raise InputError(f"{who}: clock must be one of {CLOCKS}, got {self.clock!r}")
        if isinstance(self.rate_hz, bool) or not isinstance(self.rate_hz, int | float | np.integer | np.floating):
            raise InputError(f"{who}: rate_hz must be a number (Hz), got {self.rate_hz!r}")
        if not (np.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise InputError(f"{who}: rate_hz must be a finite number > 0, got {self.rate_hz}")
        if self.T_world_sensor is not None:
            self.T_world_sensor = check_transform(self.T_world_sensor, f"{who}: T_world_sensor")
        if self.role == "reference" and self.T_world_sensor is None:
            raise InputError(f"{who}: a reference scanner needs a surveyed T_world_sensor")

    @property
    def is_reference(self) -> bool:
        return self.role == "reference"

    def to_dict(self) -> dict:
        return {
            "role": self.role,
            "model": self.model,
            "pattern": self.pattern,
            "rate_hz": self.rate_hz,
            "T_world_sensor": None if self.T_world_sensor is None else self.T_world_sensor.tolist(),
            "clock": self.clock,
            **({"gnss_lever_arm": self.gnss_lever_arm.tolist()} if self.gnss_lever_arm is not None else {}),
            **self.extra,
        }

    @classmethod
    def from_dict(cls, name: str, d: dict) -> ScannerInfo:
        T = d.get("T_world_sensor")
        known = {"role", "model", "pattern", "rate_hz", "T_world_sensor", "clock", "gnss_lever_arm"}
        return cls(
            name=name,
            role=d["role"],
            model=d.get("model", "unknown"),
            pattern=d.get("pattern", "spinning"),
            rate_hz=d.get("rate_hz", 10.0),
            T_world_sensor=T,
            clock=d.get("clock", "ntp"),
            gnss_lever_arm=d.get("gnss_lever_arm"),
            extra={k: v for k, v in d.items() if k not in known},
        )


@dataclass
class GnssSeries:
    """GNSS fixes: ``t`` on GNSS time (s), ``xyz`` (N, 3) in the dataset CRS, ``sigma`` (N,) in m."""

    t: np.ndarray
    xyz: np.ndarray
    sigma: np.ndarray

    def __post_init__(self) -> None:
        self.t = np.asarray(self.t, dtype=np.float64).reshape(-1)
        self.xyz = np.asarray(self.xyz, dtype=np.float64).reshape(-1, 3)
        self.sigma = np.asarray(self.sigma, dtype=np.float64).reshape(-1)
        if not (len(self.t) == len(self.xyz) == len(self.sigma)):
            raise InputError("GNSS series: t, xyz and sigma differ in length")

    def __len__(self) -> int:
        return len(self.t)

    def position_at(self, t: float | np.ndarray) -> np.ndarray:
        """Linear interpolation of the position at GNSS time(s) ``t`` (NaN outside the series)."""
        t = np.asarray(t, dtype=np.float64)
        out = np.stack([np.interp(t, self.t, self.xyz[:, i], left=np.nan, right=np.nan) for i in range(3)], -1)
        return out


@dataclass
class AhrsSeries:
    """AHRS attitude: ``stamp`` on the scanner clock (s), roll/pitch/yaw in degrees, ``sigma`` in degrees."""

    stamp: np.ndarray
    rpy_deg: np.ndarray
    sigma: np.ndarray

    def __post_init__(self) -> None:
        self.stamp = np.asarray(self.stamp, dtype=np.float64).reshape(-1)
        self.rpy_deg = np.asarray(self.rpy_deg, dtype=np.float64).reshape(-1, 3)
        self.sigma = np.asarray(self.sigma, dtype=np.float64).reshape(-1)
        if not (len(self.stamp) == len(self.rpy_deg) == len(self.sigma)):
            raise InputError("AHRS series: stamp, rpy and sigma differ in length")

    def __len__(self) -> int:
        return len(self.stamp)


def check_increasing_stamps(stamps_ns: Sequence[int], names: Sequence[str], where: str | Path) -> None:
    """Raise :class:`InputError` naming the two frames when stamps are duplicated or decreasing."""
    for i in range(1, len(stamps_ns)):
        if stamps_ns[i] == stamps_ns[i - 1]:
            raise InputError(f"duplicate stamp {stamps_ns[i]} ns in '{names[i - 1]}' and '{names[i]}'", where, i)
        if stamps_ns[i] < stamps_ns[i - 1]:
            raise InputError(
                f"decreasing stamp: '{names[i]}' ({stamps_ns[i]} ns) comes after "
                f"'{names[i - 1]}' ({stamps_ns[i - 1]} ns)",
                where,
                i,
            )


def _shifted_load(loader: Callable[[int], Frame], start: int, i: int) -> Frame:
    return loader(start + i)


class Recording:
    """The frames of one scanner, yielded lazily in stamp order.

    A recording is either backed by files (``paths`` + a ``reader``) or by frames in memory.
    ``len``, indexing and ``stamps`` never read point data.
    """

    def __init__(
        self,
        info: ScannerInfo,
        stamps_ns: Sequence[int],
        loader: Callable[[int], Frame],
        names: Sequence[str] | None = None,
        gnss: GnssSeries | None = None,
        ahrs: AhrsSeries | None = None,
        where: str | Path = "",
    ):
        self.info = info
        self.stamps_ns = np.asarray(stamps_ns, dtype=np.int64)
        names = list(names) if names is not None else [str(s) for s in self.stamps_ns]
        check_increasing_stamps(self.stamps_ns.tolist(), names, where or info.name)
        self._loader = loader
        self.names = names
        self.gnss = gnss
        self.ahrs = ahrs
        self.where = where  # the frames folder, for messages

    @classmethod
    def from_frames(
        cls,
        info: ScannerInfo,
        frames: Sequence[Frame],
        gnss: GnssSeries | None = None,
        ahrs: AhrsSeries | None = None,
    ) -> Recording:
        frames = list(frames)
        for i, f in enumerate(frames):
            f.index = i
            f.scanner = info.name
        return cls(info, [f.stamp_ns for f in frames], frames.__getitem__, gnss=gnss, ahrs=ahrs)

    @property
    def name(self) -> str:
        return self.info.name

    @property
    def stamps(self) -> np.ndarray:
        """Frame stamps in seconds on the scanner clock."""
        return self.stamps_ns * 1e-9

    def __len__(self) -> int:
        return len(self.stamps_ns)

    def __getitem__(self, i: int) -> Frame:
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(f"recording '{self.name}' has {len(self)} frames, asked for {i}")
        frame = self._loader(i)
        frame.index = i
        frame.scanner = self.info.name
        return frame

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def subset(self, start: int, stop: int) -> Recording:
        """Frames ``start`` .. ``stop - 1`` as a recording of their own (indices from 0; navigation shared)."""
        if not 0 <= start < stop <= len(self):
            raise IndexError(f"recording '{self.name}' has {len(self)} frames, asked for {start}..{stop - 1}")
        return Recording(self.info, self.stamps_ns[start:stop], partial(_shifted_load, self._loader, start),
                         self.names[start:stop], self.gnss, self.ahrs, self.where)

    def __repr__(self) -> str:
        span = f", {self.stamps[0]:.3f}..{self.stamps[-1]:.3f} s" if len(self) else ""
        return (
            f"Recording({self.name!r}, role={self.info.role}, model={self.info.model!r}, "
            f"frames={len(self)}{span}, gnss={len(self.gnss) if self.gnss else 0}, "
            f"ahrs={len(self.ahrs) if self.ahrs else 0})"
        )
