"""Regenerate README.md's generality table from the kept benchmark results.

    .venv/bin/python scripts/generality_table.py            # rewrite the README section
    .venv/bin/python scripts/generality_table.py --check    # exit 1 when the README is out of date

Reads every ``bench.json`` under ``benchmarks/results/`` whose benchmarks are generality ones (one per run, each
with its code state) and writes, per code state (newest first), the table and the list of failing seeds between
the README's ``generality:begin`` / ``generality:end`` markers.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from lidar_fg.bench.generality_bench import readme_section

ROOT = Path(__file__).resolve().parents[1]
BEGIN, END = "<!-- generality:begin -->", "<!-- generality:end -->"


def updated_readme(readme: str) -> str:
    if BEGIN not in readme or END not in readme:
        raise SystemExit(f"README.md has no {BEGIN} ... {END} section")
    head, rest = readme.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    groups: dict[str, list[Path]] = {}
    dates: dict[str, str] = {}
    for p in sorted((ROOT / "benchmarks" / "results").glob("**/bench.json")):
        res = json.loads(p.read_text())
        if not any(k.startswith("generality.") for k in res.get("benchmarks", {})):
            continue
        groups.setdefault(res["code"], []).append(p)
        dates[res["code"]] = max(dates.get(res["code"], ""), res["date"])
    parts = []
    for code in sorted(groups, key=lambda c: dates[c], reverse=True):
        parts.append(f"#### Code {code} ({dates[code]})\n\n" + readme_section(groups[code], ROOT))
    return head + BEGIN + "\n" + ("\n".join(parts) if parts else "No generality results kept yet.\n") + END + tail


def main(argv: list[str]) -> int:
    path = ROOT / "README.md"
    old = path.read_text()
    new = updated_readme(old)
    if "--check" in argv:
        if new != old:
            print("README.md's generality table is out of date: run scripts/generality_table.py")
            return 1
        return 0
    path.write_text(new)
    print(f"updated {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
