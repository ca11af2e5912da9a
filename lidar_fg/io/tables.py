"""Strict CSV tables with fixed columns (sync.csv, integrity.csv, truth, GNSS, AHRS), and JSON values.

Floats are written in their shortest round-trip form, NaN as ``nan``; readers name the file,
line and column of anything they cannot parse.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np

from lidar_fg.errors import InputError
from lidar_fg.files import atomic_write


def format_value(v: object) -> str:
    """One CSV cell: booleans lower-case, floats in shortest round-trip form, NaN as ``nan``, None empty."""
    if isinstance(v, bool | np.bool_):
        return str(bool(v)).lower()
    if isinstance(v, int | np.integer):
        return str(int(v))
    if isinstance(v, float | np.floating):
        return "nan" if math.isnan(v) else repr(float(v))
    return "" if v is None else str(v)


def write_table(path: str | Path, columns: Sequence[str], rows: Iterable[Sequence | Mapping]) -> Path:
    """Write rows (sequences in column order, or mappings by column name) under a header."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)

    def write(tmp: Path) -> None:
        with tmp.open("w", newline="") as fh:
            w = csv.writer(fh, lineterminator="\n")
            w.writerow(columns)
            for row in rows:
                values = [row[c] for c in columns] if isinstance(row, Mapping) else list(row)
                if len(values) != len(columns):
                    raise ValueError(f"{path}: row has {len(values)} values for {len(columns)} columns")
                w.writerow([format_value(v) for v in values])

    atomic_write(path, write)  # an interrupted run leaves the old table or none, never a header alone
    return path


def write_columns(path: str | Path, columns: Mapping[str, Sequence]) -> Path:
    """Write a dict of equal-length columns."""
    names = list(columns)
    n = {len(v) for v in columns.values()}
    if len(n) > 1:
        raise ValueError(f"{path}: columns differ in length {sorted(n)}")
    return write_table(path, names, zip(*columns.values(), strict=True))


def read_table(
    path: str | Path,
    required: Sequence[str],
    text_columns: Sequence[str] = (),
    optional: Sequence[str] = (),
) -> dict[str, np.ndarray]:
    """Read a CSV into a dict of columns; numeric columns become float64 (ints stay exact as int64).

    Raises :class:`InputError` naming the file for a missing file or column and naming the line
    for an unparsable value.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("file not found", path)
    try:
        return _read_table(path, required, text_columns, optional)
    except UnicodeDecodeError:
        raise InputError("not a text CSV file (binary content)", path) from None


def _read_table(path: Path, required: Sequence[str], text_columns: Sequence[str],
                optional: Sequence[str]) -> dict[str, np.ndarray]:
    with path.open(newline="") as fh:
        reader = csv.reader(fh)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise InputError("empty CSV file (no header)", path) from None
        missing = [c for c in required if c not in header]
        if missing:
            raise InputError(f"missing column(s) {missing}; header is {header}", path)
        wanted = [c for c in header if c in required or c in optional or c in text_columns]
        idx = {c: header.index(c) for c in wanted}
        cols: dict[str, list] = {c: [] for c in wanted}
        for lineno, row in enumerate(reader, start=2):
            if not row or all(not x.strip() for x in row):
                continue
            if len(row) != len(header):
                raise InputError(f"line {lineno}: {len(row)} values for {len(header)} columns", path)
            for c in wanted:
                cols[c].append(row[idx[c]].strip())
    out: dict[str, np.ndarray] = {}
    for c, vals in cols.items():
        if c in text_columns:
            out[c] = np.asarray(vals, dtype=object)
            continue
        try:
            if vals and all(v.lstrip("-").isdigit() for v in vals):
                out[c] = np.asarray([int(v) for v in vals], dtype=np.int64)
            else:
                out[c] = np.asarray([float(v) for v in vals], dtype=np.float64)
        except ValueError:
            bad = next(i for i, v in enumerate(vals) if not _is_float(v))
            raise InputError(
                f"column '{c}': cannot parse {vals[bad]!r} as a number (data row {bad + 1})", path
            ) from None
    return out


def read_text_table(path: str | Path) -> tuple[list[str], list[list[str]]]:
    """The header (stripped) and rows of a CSV as text, cells as written (for edits that keep the other
    cells byte-identical, see :func:`write_table`); blank lines are skipped."""
    path = Path(path)
    if not path.is_file():
        raise InputError("file not found", path)
    header: list[str] | None = None
    rows: list[list[str]] = []
    with path.open(newline="") as fh:
        reader = csv.reader(fh)
        for row in reader:
            if not row or all(not x.strip() for x in row):
                continue
            if header is None:
                header = [h.strip() for h in row]
            elif len(row) != len(header):
                raise InputError(f"line {reader.line_num}: {len(row)} values for {len(header)} columns", path)
            else:
                rows.append(row)
    if header is None:
        raise InputError("empty CSV file (no header)", path)
    return header, rows


def _is_float(v: str) -> bool:
    try:
        float(v)
    except ValueError:
        return False
    return True


def json_default(o: object) -> object:
    """``json.dumps(default=...)`` for numpy arrays and scalars and paths."""
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def save_npz(path: Path, **arrays) -> None:
    """``np.savez_compressed`` through :func:`atomic_write` (the folder is created)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda p: np.savez_compressed(p, **arrays))
