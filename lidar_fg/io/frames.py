"""Frame readers and writers: PCD, PLY (Open3D tensor API), NPZ, KITTI .bin, LAS/LAZ (laspy).

Every reader returns a :class:`~lidar_fg.types.Frame` whose points are finite float64; points with
NaN/inf coordinates are dropped and counted in ``Frame.n_invalid`` (and logged), never silently.
Headers are checked against the file size first, because Open3D reads a truncated binary PLY
without complaint and reports a truncated PCD only as an empty cloud.

Field names: ``t`` is per-point time in seconds relative to the frame stamp (the dataset contract).
A ``t`` field whose values cannot be seconds within a frame (beyond +-1000: absolute Unix seconds, or
nanoseconds as some drivers write) is kept as ``extra["t_raw"]`` instead; ``lidar-fg import`` converts
such fields properly. ``intensity`` also accepts ``scalar_intensity``, ``reflectivity`` and
``remission``. Any other per-point field (ring, absolute timestamps, ...) is kept in ``Frame.extra``.
"""

from __future__ import annotations

import logging
import re
import struct
from pathlib import Path

import numpy as np

from lidar_fg.errors import InputError
from lidar_fg.types import Frame

log = logging.getLogger(__name__)

FRAME_EXTENSIONS = (".pcd", ".ply", ".npz", ".bin", ".las", ".laz")
MAX_RELATIVE_TIME = 1000.0  # s; a per-point 't' beyond this is an absolute time, not an offset from the stamp
INTENSITY_NAMES = ("intensity", "scalar_intensity", "reflectivity", "remission")

_PCD_SIZES = {
    "F": {4: "f4", 8: "f8"},
    "U": {1: "u1", 2: "u2", 4: "u4", 8: "u8"},
    "I": {1: "i1", 2: "i2", 4: "i4", 8: "i8"},
}
_PLY_SIZES = {
    "char": 1,
    "int8": 1,
    "uchar": 1,
    "uint8": 1,
    "short": 2,
    "int16": 2,
    "ushort": 2,
    "uint16": 2,
    "int": 4,
    "int32": 4,
    "uint": 4,
    "uint32": 4,
    "float": 4,
    "float32": 4,
    "double": 8,
    "float64": 8,
}


# ----------------------------------------------------------------------------------------------- headers
def _ascii_header(path: Path, raw: bytes, fmt: str, comment: str) -> str:
    """The header as text; anything but a comment line must be ASCII (a flipped byte in a field name would reach
    Open3D, which fails to decode it)."""
    text = raw.decode("ascii", errors="replace")
    for line in text.splitlines():
        if "\ufffd" in line and not line.lstrip().startswith(comment):
            raise InputError(f"corrupt {fmt} header: a line that is not ASCII text ({line[:40]!r})", path)
    return text


def _check_pcd(path: Path, data: bytes) -> dict:
    """Validate a PCD header against the file; return n, kind, names, sizes, types, counts, body_start."""
    m = re.search(rb"(?m)^DATA[ \t]+(\S+)[^\n]*\n", data[:65536])
    if m is None:
        raise InputError("not a PCD file, or a truncated header: no DATA line", path)
    header = _ascii_header(path, data[: m.start()], "PCD", "#")
    line_end = m.end() - 1
    fields: dict[str, list[str]] = {}
    for line in header.splitlines():
        parts = line.split()
        if parts and not parts[0].startswith("#"):
            fields[parts[0].upper()] = parts[1:]
    try:
        n = int(fields["POINTS"][0]) if "POINTS" in fields else int(fields["WIDTH"][0]) * int(fields["HEIGHT"][0])
        sizes = [int(s) for s in fields["SIZE"]]
        types = [t.upper() for t in fields["TYPE"]]
        counts = [int(c) for c in fields.get("COUNT", ["1"] * len(sizes))]
        kind = m.group(1).decode("ascii", errors="replace").lower()
        names = fields["FIELDS"]
    except (KeyError, ValueError, IndexError) as e:
        raise InputError(f"corrupt PCD header ({e!r})", path) from None
    if not {"x", "y", "z"} <= set(names):
        raise InputError(f"PCD has no x y z fields (fields: {' '.join(names)})", path)
    if not len(names) == len(sizes) == len(types) == len(counts):
        raise InputError("corrupt PCD header: FIELDS, SIZE, TYPE and COUNT differ in length", path)
    body = len(data) - (line_end + 1)
    point_size = sum(s * c for s, c in zip(sizes, counts, strict=False))
    if kind == "binary":
        if body < n * point_size:
            raise InputError(
                f"truncated PCD: header declares {n} points ({n * point_size} bytes), file holds {body}", path
            )
    elif kind == "binary_compressed":
        if n and body < 8:
            raise InputError("truncated PCD: compressed block missing", path)
        if n:
            comp, raw = struct.unpack("<II", data[line_end + 1 : line_end + 9])
            if body - 8 < comp:
                raise InputError(f"truncated PCD: compressed block of {comp} bytes, file holds {body - 8}", path)
            if raw != n * point_size:
                raise InputError(f"corrupt PCD: {raw} uncompressed bytes for {n} points of {point_size} bytes", path)
    elif kind == "ascii":
        lines = sum(1 for ln in data[line_end + 1 :].splitlines() if ln.strip())
        if lines < n:
            raise InputError(f"truncated PCD: header declares {n} points, file holds {lines} lines", path)
    else:
        raise InputError(f"unknown PCD DATA kind {kind!r}", path)
    return {
        "n": n,
        "kind": kind,
        "names": names,
        "sizes": sizes,
        "types": types,
        "counts": counts,
        "body_start": line_end + 1,
    }


def _pcd_dtype(path: Path, h: dict) -> np.dtype:
    parts = []
    for i, (name, size, typ, count) in enumerate(zip(h["names"], h["sizes"], h["types"], h["counts"], strict=True)):
        code = _PCD_SIZES.get(typ, {}).get(size)
        if code is None:
            raise InputError(f"corrupt PCD header: field {name!r} has TYPE {typ} SIZE {size}", path)
        name = name if name != "_" else f"_pad{i}"
        parts.append((name, "<" + code) if count == 1 else (name, "<" + code, (count,)))
    return np.dtype(parts)


def _check_ply(path: Path, data: bytes) -> int:
    """Validate a PLY header against the file; return the vertex count."""
    if not data.startswith(b"ply"):
        raise InputError("not a PLY file (missing 'ply' magic)", path)
    end = data.find(b"end_header")
    if end < 0:
        raise InputError("corrupt PLY: no end_header", path)
    body_start = data.find(b"\n", end) + 1
    header = _ascii_header(path, data[:end], "PLY", "comment").splitlines()
    fmt, elements = "", []  # [(name, count, row_size or None)]
    for line in header:
        p = line.split()
        if not p:
            continue
        if p[0] in ("format", "element", "property") and len(p) < (2 if p[0] == "format" else 3):
            raise InputError(f"corrupt PLY header line {line!r}", path)
        if p[0] == "format":
            fmt = p[1]
        elif p[0] == "element":
            if not p[2].isdigit():
                raise InputError(f"corrupt PLY header line {line!r}: the element count is not a count", path)
            elements.append([p[1], int(p[2]), 0])
        elif p[0] == "property" and elements:
            if p[1] == "list":
                elements[-1][2] = None
            elif elements[-1][2] is not None:
                if p[1] not in _PLY_SIZES:
                    raise InputError(f"corrupt PLY: unknown property type {p[1]!r}", path)
                elements[-1][2] += _PLY_SIZES[p[1]]
    vertex = [e for e in elements if e[0] == "vertex"]
    if not vertex:
        raise InputError("PLY has no vertex element", path)
    n = vertex[0][1]
    body = len(data) - body_start
    if fmt.startswith("binary"):
        need = 0
        for name, count, size in elements:
            if size is None:
                break
            need += count * size
            if name == "vertex":
                break
        if body < need:
            raise InputError(f"truncated PLY: header declares {n} vertices ({need} bytes), file holds {body}", path)
    elif fmt == "ascii":
        lines = sum(1 for ln in data[body_start:].splitlines() if ln.strip())
        if lines < n:
            raise InputError(f"truncated PLY: header declares {n} vertices, file holds {lines} lines", path)
    else:
        raise InputError(f"unknown PLY format {fmt!r}", path)
    return n


# ----------------------------------------------------------------------------------------------- readers
def frame_from_fields(path: Path, xyz: np.ndarray, fields: dict[str, np.ndarray], stamp_ns: int) -> Frame:
    """Build a Frame from raw xyz + named per-point fields; drop and count non-finite points."""
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    n = len(xyz)
    fields = {k: _squeeze(np.asarray(v)) for k, v in fields.items()}  # (N, 1) -> (N,)
    for name, arr in fields.items():
        if arr.ndim == 0 or len(arr) != n:
            raise InputError(f"field '{name}' has {arr.size if arr.ndim == 0 else len(arr)} values for {n} points",
                             path)
    for name in ("t", *INTENSITY_NAMES):
        a = fields.get(name)
        if a is not None and (a.ndim != 1 or not np.issubdtype(a.dtype, np.number)):
            raise InputError(f"field '{name}' must hold one number per point, got shape {a.shape} of {a.dtype}",
                             path)
    t = fields.pop("t", None)
    if t is not None and len(t) and np.nanmax(np.abs(t)) > MAX_RELATIVE_TIME:
        log.warning("%s: per-point 't' is not seconds relative to the stamp; kept as extra field 't_raw'", path)
        fields["t_raw"], t = t, None
    intensity = None
    for name in INTENSITY_NAMES:
        if name in fields:
            intensity = fields.pop(name)
            break
    ok = np.isfinite(xyz).all(axis=1)
    if t is not None:
        ok &= np.isfinite(np.asarray(t, dtype=np.float64))
    n_bad = int(n - ok.sum())
    if n_bad:
        log.warning("%s: dropped %d of %d points with non-finite coordinates or time", path, n_bad, n)
    frame = Frame(
        points=xyz,
        stamp_ns=stamp_ns,
        t=t,
        intensity=intensity,
        extra={k: np.asarray(v) for k, v in fields.items()},
        source=path,
    )
    if n_bad:
        frame = frame.select(ok)
    frame.n_invalid = n_bad
    return frame


def _squeeze(a: np.ndarray) -> np.ndarray:
    return a[:, 0] if a.ndim == 2 and a.shape[1] == 1 else a


def _read_o3d(path: Path, stamp_ns: int) -> Frame:
    import open3d as o3d

    data = path.read_bytes()
    if path.suffix.lower() == ".pcd":
        h = _check_pcd(path, data)
        n = h["n"]
        if h["kind"] == "binary":  # numpy is ~20x faster than Open3D for uncompressed binary PCD
            a = np.frombuffer(data, dtype=_pcd_dtype(path, h), count=n, offset=h["body_start"])
            xyz = np.column_stack([a["x"], a["y"], a["z"]])
            fields = {k: a[k].copy() for k in a.dtype.names if k not in ("x", "y", "z") and not k.startswith("_pad")}
            return frame_from_fields(path, xyz, fields, stamp_ns)
    else:
        n = _check_ply(path, data)
    if n == 0:  # an empty cloud keeps its declared fields (fuzz: an empty PLY with t read back without t)
        return frame_from_fields(path, np.zeros((0, 3)), {k: np.zeros(0) for k in _ply_fields(data)}, stamp_ns)
    pc = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in pc.point or len(pc.point.positions) != n:
        got = len(pc.point.positions) if "positions" in pc.point else 0
        raise InputError(f"corrupt file: header declares {n} points, Open3D read {got}", path)
    fields = {k: _squeeze(v.numpy()) for k, v in pc.point.items() if k != "positions"}
    return frame_from_fields(path, pc.point.positions.numpy(), fields, stamp_ns)


def _ply_fields(data: bytes) -> list[str]:
    """Scalar properties of a PLY header's vertex element other than x, y, z."""
    out, in_vertex = [], False
    for line in data[: data.find(b"end_header")].decode("ascii", "replace").splitlines():
        p = line.split()
        if p[:1] == ["element"]:
            in_vertex = p[1:2] == ["vertex"]
        elif in_vertex and p[:1] == ["property"] and len(p) == 3 and p[2] not in ("x", "y", "z"):
            out.append(p[2])
    return out


def _read_npz(path: Path, stamp_ns: int) -> Frame:
    try:
        with np.load(path, allow_pickle=False) as d:
            arrays = {k: d[k] for k in d.files}
    except Exception as e:  # zipfile and numpy raise many unrelated types for bad bytes (fuzz: BadZipFile, zlib.error,
        # EOFError, ValueError, NotImplementedError "zip file version 10.9", struct.error)
        raise InputError(f"corrupt or truncated .npz ({type(e).__name__}: {e})", path) from None
    key = "points" if "points" in arrays else "xyz" if "xyz" in arrays else None
    if key is None:
        raise InputError(f".npz has no 'points' array (keys: {sorted(arrays)})", path)
    xyz = arrays.pop(key)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise InputError(f"'{key}' must be N x 3, got shape {xyz.shape}", path)
    fields = {k: v for k, v in arrays.items() if v.ndim >= 1 and len(v) == len(xyz)}
    return frame_from_fields(path, xyz, fields, stamp_ns)


def _read_kitti_bin(path: Path, stamp_ns: int) -> Frame:
    raw = path.read_bytes()
    if len(raw) % 16:
        raise InputError(f"KITTI .bin size {len(raw)} is not a multiple of 16 bytes (x y z intensity float32)", path)
    a = np.frombuffer(raw, dtype="<f4").reshape(-1, 4)
    return frame_from_fields(path, a[:, :3], {"intensity": a[:, 3].copy()}, stamp_ns)


def _read_las(path: Path, stamp_ns: int) -> Frame:
    import laspy

    try:
        las = laspy.read(path)
    except Exception as e:  # laspy raises several unrelated types for bad files
        raise InputError(f"cannot read LAS/LAZ ({type(e).__name__}: {e})", path) from None
    xyz = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1)
    fields: dict[str, np.ndarray] = {"intensity": np.asarray(las.intensity, dtype=np.float32)}
    for dim in las.point_format.extra_dimension_names:
        fields[dim] = np.asarray(las[dim])
    if "gps_time" in las.point_format.dimension_names:
        fields["gps_time"] = np.asarray(las.gps_time)
    return frame_from_fields(path, xyz, fields, stamp_ns)


_READERS = {
    ".pcd": _read_o3d,
    ".ply": _read_o3d,
    ".npz": _read_npz,
    ".bin": _read_kitti_bin,
    ".las": _read_las,
    ".laz": _read_las,
}


def stamp_from_name(path: Path) -> int:
    """The stamp in ns encoded in a dataset frame's file name (``<stamp_ns>.<ext>``)."""
    m = re.fullmatch(r"([0-9]+)", path.stem)
    if not m:
        raise InputError("frame file name must be <stamp_ns>.<ext> (integer nanoseconds)", path)
    return int(m.group(1))


def read_frame(path: str | Path, stamp_ns: int | None = None) -> Frame:
    """Read one frame file. ``stamp_ns`` defaults to the integer in the file name."""
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in _READERS:
        raise InputError(f"unknown frame extension {ext!r} (known: {', '.join(FRAME_EXTENSIONS)})", path)
    if not path.is_file():
        raise InputError("file not found", path)
    if stamp_ns is None:
        stamp_ns = stamp_from_name(path)
    return _READERS[ext](path, stamp_ns)


# ----------------------------------------------------------------------------------------------- writers
def _empty_header(path: Path, frame: Frame) -> None:
    """Open3D refuses to write an empty cloud; write a valid zero-point header by hand."""
    names = (
        ["x", "y", "z"]
        + (["intensity"] if frame.intensity is not None else [])
        + (["t"] if frame.t is not None else [])
    )
    if path.suffix.lower() == ".pcd":
        n = len(names)
        path.write_text(
            "# .PCD v0.7\nVERSION 0.7\nFIELDS "
            + " ".join(names)
            + "\nSIZE "
            + " ".join(["8"] * n)
            + "\nTYPE "
            + " ".join(["F"] * n)
            + "\nCOUNT "
            + " ".join(["1"] * n)
            + "\nWIDTH 0\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 0\nDATA binary\n"
        )
    else:
        props = "".join(f"property double {nm}\n" for nm in names)
        path.write_text(f"ply\nformat binary_little_endian 1.0\nelement vertex 0\n{props}end_header\n")


def write_frame(path: str | Path, frame: Frame, compressed: bool | None = None) -> Path:
    """Write a frame; the format follows the extension. Returns the path.

    ``compressed`` defaults to False for PCD/PLY (uncompressed binary PCD reads fastest) and True for NPZ.
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in _READERS:
        raise InputError(f"unknown frame extension {ext!r} (known: {', '.join(FRAME_EXTENSIONS)})", path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if ext in (".pcd", ".ply"):
        if frame.is_empty:
            _empty_header(path, frame)
            return path
        import open3d as o3d

        pc = o3d.t.geometry.PointCloud()
        pc.point.positions = o3d.core.Tensor(frame.points)
        if frame.intensity is not None:
            pc.point.intensity = o3d.core.Tensor(frame.intensity.reshape(-1, 1))
        if frame.t is not None:
            pc.point.t = o3d.core.Tensor(frame.t.reshape(-1, 1))
        for k, v in frame.extra.items():
            pc.point[k] = o3d.core.Tensor(np.ascontiguousarray(v.reshape(len(v), -1)))
        if not o3d.t.io.write_point_cloud(str(path), pc, write_ascii=False, compressed=bool(compressed)):
            raise InputError("Open3D failed to write the frame", path, frame.index)
    elif ext == ".npz":
        arrays = {"points": frame.points, **frame.extra}
        if frame.t is not None:
            arrays["t"] = frame.t
        if frame.intensity is not None:
            arrays["intensity"] = frame.intensity
        (np.savez if compressed is False else np.savez_compressed)(path, **arrays)
    elif ext == ".bin":
        inten = frame.intensity if frame.intensity is not None else np.zeros(len(frame), np.float32)
        np.column_stack([frame.points, inten]).astype("<f4").tofile(path)
    else:
        import laspy

        header = laspy.LasHeader(point_format=0, version="1.2")
        lo = frame.points.min(axis=0) if len(frame) else np.zeros(3)
        header.offsets = np.floor(lo)
        header.scales = np.array([1e-4, 1e-4, 1e-4])
        if frame.t is not None:
            header.add_extra_dim(laspy.ExtraBytesParams(name="t", type=np.float64))
        las = laspy.LasData(header)
        las.x, las.y, las.z = frame.points[:, 0], frame.points[:, 1], frame.points[:, 2]
        if frame.intensity is not None:
            las.intensity = np.rint(np.clip(frame.intensity, 0, 65535)).astype(np.uint16)
        if frame.t is not None:
            las.t = frame.t
        las.write(path)
    return path
