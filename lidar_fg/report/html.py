"""``OUT/report.html``: the page (summary tables, figures embedded base64, top suspects) of a detect run."""

from __future__ import annotations

import base64
import contextlib
import html
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from lidar_fg import __version__
from lidar_fg.files import write_text_atomic
from lidar_fg.io.outputs import VERDICTS, flatten
from lidar_fg.metrics.rates import Rate
from lidar_fg.report.figures import FIGURE_FUNCS, FIGURE_TITLES, FIGURES, NoFigureError, as_xyz, suspect_order
from lidar_fg.report.inputs import ReportInputs, compute_metrics, load_report_inputs

TOP_SUSPECTS = 25
_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:1.5em auto;max-width:1100px;
color:#222;line-height:1.4;padding:0 1em}
h1{font-size:1.5em;margin-bottom:.2em}
h2{font-size:1.2em;border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:1.6em}
table{border-collapse:collapse;margin:.6em 0;font-size:.9em}
th,td{border:1px solid #ccc;padding:.25em .6em;text-align:right}
th{background:#f2f2f2}td.l,th.l{text-align:left}.meta{color:#555;font-size:.9em}
.note{background:#fff8e1;border-left:4px solid #f0b400;padding:.4em .8em;margin:.4em 0;font-size:.9em}
figure{margin:1em 0}figure img{max-width:100%;border:1px solid #ddd}figcaption{font-size:.9em;color:#444}
details{margin:.6em 0}summary{cursor:pointer;color:#333}
.clean{color:#1a7f37}.spoofed{color:#c62828}.unverifiable{color:#777}
"""


def _e(v: object) -> str:
    return html.escape(str(v))


def _num(v: object, fmt: str = ".3g") -> str:
    if v is None:
        return "–"
    if isinstance(v, list | tuple):
        return ", ".join(_num(x, fmt) for x in v)
    if isinstance(v, int | np.integer) and not isinstance(v, bool):
        return str(int(v))
    if isinstance(v, float | np.floating):
        return "–" if not math.isfinite(v) else format(float(v), fmt)
    return _e(v)


def _td(v: object, metric: str | None = None, cls: str = "", fmt: str = ".3g") -> str:
    attrs = f' class="{cls}"' if cls else ""
    if metric:
        attrs += f' data-metric="{_e(metric)}"'
    if isinstance(v, Rate):
        if metric:
            attrs += f' data-k="{v.k}" data-n="{v.n}"'
        return f"<td{attrs}>{_e(str(v))}</td>"
    return f"<td{attrs}>{_num(v, fmt)}</td>"


def _table(header: Sequence[str], rows: Sequence[str], left: int = 1) -> str:
    th = "".join(f'<th class="l">{_e(h)}</th>' if i < left else f"<th>{_e(h)}</th>" for i, h in enumerate(header))
    return f"<table><tr>{th}</tr>\n" + "\n".join(f"<tr>{r}</tr>" for r in rows) + "</table>"


def _key_value_table(d: Mapping) -> str:
    return _table(["key", "value"], [f'<td class="l">{_e(k)}</td>{_td(v, fmt=".4g")}' for k, v in flatten(d).items()])


def _summary_html(inp: ReportInputs, m: dict) -> str:
    parts = ["<h2>Summary</h2>"]
    counts = m["counts"]
    rows = [
        f'<td class="l {k}">{k}</td>' + _td(counts[k], f"count.{k}") + _td(counts[k] / m["n_frames"], fmt=".1%")
        for k in VERDICTS
    ]
    rows.append('<td class="l"><b>frames</b></td>' + _td(m["n_frames"], "count.frames") + "<td></td>")
    parts.append(_table(["verdict", "frames", "share"], rows))
    sc = inp.integrity_summary.get("counts")
    if isinstance(sc, Mapping):
        diff = [k for k in VERDICTS if k in sc and sc[k] != counts[k]]
        if diff:
            parts.append(
                f'<p class="note">summary.json counts differ from integrity.csv for {_e(", ".join(diff))} '
                "(the table shows integrity.csv).</p>"
            )
    parts.append(
        f'<p class="meta">Frame verdicts use family-wise α = <span data-metric="alpha">{inp.alpha:g}</span>.</p>'
    )

    if m["tests"]:
        kinds = m["kinds"]
        head = ["test", "α", "frames run", "frames flagged"]
        if inp.has_truth:
            head += ["false alarms on clean frames [95% CI]"] + [f"detected: {k}" for k in kinds]
        rows = []
        for name, t in m["tests"].items():
            r = (
                f'<td class="l">{_e(name)}</td>'
                + _td(t["alpha_text"], f"test.{name}.alpha")
                + _td(t["n_run"], f"test.{name}.run")
                + _td(t["n_flagged"], f"test.{name}.flagged")
            )
            if inp.has_truth:
                r += _td(t["false_alarm"], f"test.{name}.false_alarm")
                r += "".join(_td(t["detection"][k], f"test.{name}.detect.{k}") for k in kinds)
            rows.append(r)
        parts.append("<h3>Per test</h3>")
        parts.append(_table(head, rows))
        parts.append(
            '<p class="meta">Rates count a test only on frames where it ran (finite statistic or p-value); '
            "intervals are Wilson score intervals.</p>"
        )
    if inp.has_truth:
        parts.append("<h3>Frame verdict against truth</h3>")
        rows = [
            f'<td class="l">false alarms (truth none, verified: {m["false_alarm"].n})</td>'
            + _td(m["false_alarm"], "frame.false_alarm")
            + "<td>–</td><td>–</td>"
        ]
        for k in m["kinds"]:
            rows.append(
                f'<td class="l">detected: {_e(k)}</td>'
                + _td(m["detection"][k], f"frame.detect.{k}")
                + _td(m["unverifiable_attacked"][k], f"frame.unverifiable.{k}")
                + _td(m["auc"].get(k, math.nan), f"auc.{k}", fmt=".3f")
            )
        parts.append(_table(["", "frames flagged spoofed [95% CI]", "unverifiable", "ROC AUC"], rows))
        parts.append(
            '<p class="meta">Detection counts every frame with that attack kind in its truth (unverifiable '
            "frames count as missed); false alarms count clean-truth frames that received a verdict.</p>"
        )
    cal = inp.integrity_summary.get("calibration")
    fam = inp.integrity_summary.get("family_alpha")
    extra = {
        k: v
        for k, v in inp.integrity_summary.items()
        if k not in ("calibration", "family_alpha", "counts", "dataset", "alpha")
    }
    if isinstance(fam, Mapping) and fam:
        parts.append("<h3>Family α (summary.json)</h3>")
        parts.append(_table(["test", "α"], [f'<td class="l">{_e(k)}</td>{_td(v, fmt="g")}' for k, v in fam.items()]))
    if isinstance(cal, Mapping) and cal:
        parts.append("<h3>Calibration (summary.json)</h3>")
        src = cal.get("source", "self")
        if src == "self":
            parts.append('<p class="meta">The nulls were fitted on this very sequence (self-calibration): an attack '
                         "that covers much of it can calibrate itself away. Fit them on a clean recording of the same "
                         "rig with <code>lidar-fg calibrate</code> and pass it with <code>--calibration</code>.</p>")
        else:
            fitted = cal.get("self_fitted") or []
            parts.append(f'<p class="meta">Nulls from the calibration {_e(src)}'
                         + (f"; fitted on this sequence because the calibration lacks them: {_e(', '.join(fitted))}"
                            if fitted else "") + ".</p>")
        parts.append(_key_value_table(cal))
    if extra:
        parts.append("<details><summary>Other integrity entries of summary.json</summary>")
        parts.append(_key_value_table(extra))
        parts.append("</details>")
    return "\n".join(parts)


def _suspects_html(inp: ReportInputs) -> str:
    out = ["<h2>Top suspects</h2>"]
    if inp.suspects is None:
        return out[0] + '<p class="note">No suspects.json.</p>'
    if not inp.suspects:
        return out[0] + "<p>No suspect clusters were flagged.</p>"
    rows = []
    for s in sorted(inp.suspects, key=suspect_order)[:TOP_SUSPECTS]:
        c, lo, hi = as_xyz(s.get("centroid")), as_xyz(s.get("bbox_min")), as_xyz(s.get("bbox_max"))
        size = "–" if lo is None or hi is None else " × ".join(f"{v:.2f}" for v in hi - lo)
        cen = "–" if c is None else ", ".join(f"{v:.2f}" for v in c)
        rows.append(
            _td(s.get("frame", "–"))
            + f'<td class="l">{_e(s.get("test", "–"))}</td>'
            + _td(s.get("p_value", math.nan))
            + f"<td>{_e(cen)}</td><td>{_e(size)}</td>"
            + _td(s.get("n_points", "–"))
        )
    out.append(_table(["frame", "test", "p-value", "centroid x, y, z (m)", "bbox size (m)", "points"], rows, left=0))
    out.append(
        f'<p class="meta">{min(TOP_SUSPECTS, len(inp.suspects))} of {len(inp.suspects)} clusters, smallest '
        "p-value first.</p>"
    )
    return "\n".join(out)


def _dataset_label(ds: Path | None) -> str:
    if ds is None:
        return "unknown"
    name = ds.name
    meta = ds / "dataset.json"
    if meta.is_file():
        with contextlib.suppress(OSError, ValueError, AttributeError):
            name = json.loads(meta.read_text()).get("name") or name
    return f"{name} ({ds})"


def write_report(out: str | Path, dataset: str | Path | None = None) -> Path:
    """Write ``OUT/report.html`` and ``OUT/figures/*.png`` from a ``lidar-fg detect`` output folder.

    ``dataset`` (optional) is the dataset folder whose ``truth/`` gives detection rates and ROC curves;
    without it the one named in ``summary.json["integrity"]["dataset"]`` is tried. Raises
    :class:`InputError` naming the file when ``integrity.csv`` is missing or any input is malformed.
    """
    inp = load_report_inputs(out, dataset)
    m = compute_metrics(inp)
    fig_dir = inp.out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    blocks = []
    for name in FIGURES:
        png = fig_dir / f"{name}.png"
        try:
            caption = FIGURE_FUNCS[name](inp, m, png)
        except NoFigureError as e:
            png.unlink(missing_ok=True)
            blocks.append(f'<h3>{_e(FIGURE_TITLES[name])}</h3><p class="note">{_e(e)}</p>')
            continue
        b64 = base64.b64encode(png.read_bytes()).decode("ascii")
        blocks.append(
            f'<h3>{_e(FIGURE_TITLES[name])}</h3><figure><img alt="{_e(name)}" '
            f'src="data:image/png;base64,{b64}"><figcaption>{_e(caption)}</figcaption></figure>'
        )
    ds_label = _dataset_label(inp.dataset) if inp.dataset else str(inp.integrity_summary.get("dataset", "unknown"))
    notes = "".join(f'<p class="note">{_e(n)}</p>' for n in inp.notes)
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>lidar-fg integrity report: {_e(inp.out.name)}</title>
<style>{_CSS}</style></head><body>
<h1>lidar-fg integrity report</h1>
<p class="meta">Dataset: <b>{_e(ds_label)}</b><br>Output folder: {_e(inp.out)}<br>{m["n_frames"]} target frames;
clean reference for rates: {"ground truth" if inp.has_truth else "detector verdicts (no truth)"};
lidar_fg {_e(__version__)}</p>
{notes}
{_summary_html(inp, m)}
<h2>Figures</h2>
{"".join(blocks)}
{_suspects_html(inp)}
</body></html>
"""
    path = inp.out / "report.html"
    write_text_atomic(path, page)
    return path


def run_report(out: str | Path, dataset: str | Path | None = None) -> int:
    """``lidar-fg report OUT [--dataset DS]`` without argparse: write the report, print its path, return 0."""
    path = write_report(out, dataset)
    print(f"wrote {path}")
    return 0
