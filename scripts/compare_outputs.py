"""Compare two trees of sync / detect output folders (``scripts/same_outputs.sh``).

``sync.csv``, ``integrity.csv``, ``tests.csv``, ``suspects.json``, ``trajectory.tum`` and the saved configs byte for
byte; ``eval.json`` without its ``out`` and ``dataset`` paths; ``report.html`` by the values it tags with
``data-metric``.
Exit code 1 when anything differs.

    python scripts/compare_outputs.py BEFORE AFTER
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

BYTES = ("sync.csv", "integrity.csv", "tests.csv", "suspects.json", "trajectory.tum", "config.json",
         "detect_config.json")
METRIC = re.compile(r'data-metric="([^"]+)"[^>]*>([^<]*)<')


def same(p: Path, q: Path) -> bool:
    if not q.is_file():
        return False
    if p.name == "eval.json":
        x, y = json.loads(p.read_text()), json.loads(q.read_text())
        for d in (x, y):
            d.pop("out", None), d.pop("dataset", None)
        return x == y
    if p.name == "report.html":
        return METRIC.findall(p.read_text()) == METRIC.findall(q.read_text())
    return p.read_bytes() == q.read_bytes()


def main(before: Path, after: Path) -> int:
    files = [p for p in sorted(before.rglob("*")) if p.name in (*BYTES, "eval.json", "report.html")]
    differ = [p.relative_to(before) for p in files if not same(p, after / p.relative_to(before))]
    for r in differ:
        print(f"DIFF {r}")
    print(f"{len(files)} files compared, {len(differ)} differ")
    return 1 if differ or not files else 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1]), Path(sys.argv[2])))
