"""The report's figures: one function per figure, each drawing on a ``matplotlib.figure.Figure`` (Agg, no pyplot
state, no display), saving a PNG and returning its caption; :class:`NoFigureError` when the inputs cannot
give the figure (its message is shown in the page instead). Numbers come from :mod:`lidar_fg.metrics`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from lidar_fg.integrity.config import TESTS
from lidar_fg.io.truth import attack_kinds
from lidar_fg.metrics.rates import frame_scores, rate_with_ci, roc_curve
from lidar_fg.report.inputs import ReportInputs

FIGURES = ("statistics", "calibration", "offset", "birdseye", "roc")
MAX_MAP_POINTS = 150_000
MAX_BOXES = 400
_COLOURS = (
    "tab:blue",
    "tab:orange",
    "tab:green",
    "tab:red",
    "tab:purple",
    "tab:brown",
    "tab:pink",
    "tab:olive",
    "tab:cyan",
    "tab:gray",
)
_SHADES = ("#f4a582", "#92c5de", "#b8e186", "#fdb863", "#c2a5cf", "#f1b6da", "#bababa", "#80cdc1")


class NoFigureError(Exception):
    """A figure that cannot be drawn from the inputs at hand; its message is shown instead."""


def _new_figure(w: float, h: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(w, h), dpi=100, layout="constrained")


def _test_colour(name: str, names: Sequence[str]) -> str:
    order = list(TESTS) + [n for n in names if n not in TESTS]
    return _COLOURS[order.index(name) % len(_COLOURS)] if name in order else "k"


def _attack_runs(attack: np.ndarray | None) -> list[tuple[int, int, str]]:
    """Contiguous runs (first, last, attack text) of frames whose truth is an attack."""
    if attack is None:
        return []
    runs: list[tuple[int, int, str]] = []
    for i, a in enumerate(attack):
        label = "+".join(sorted(attack_kinds(a))) if a is not None else ""
        if not label:
            continue
        if runs and runs[-1][1] == i - 1 and runs[-1][2] == label:
            runs[-1] = (runs[-1][0], i, label)
        else:
            runs.append((i, i, label))
    return runs


def _shade_attacks(ax, runs, x_of=None, legend: bool = True) -> None:
    labels = list(dict.fromkeys(r[2] for r in runs))
    seen: set[str] = set()
    for a, b, lab in runs:
        lo, hi = (a - 0.5, b + 0.5) if x_of is None else x_of(a, b)
        ax.axvspan(
            lo,
            hi,
            color=_SHADES[labels.index(lab) % len(_SHADES)],
            alpha=0.45,
            lw=0,
            zorder=0,
            label=f"truth: {lab}" if legend and lab not in seen else None,
        )
        seen.add(lab)


def _set_yscale(ax, values: np.ndarray, decades: float = 1.5, keep: float = 5.0) -> None:
    """Log y when the positive values span more than ``decades``; the axis keeps at most ``keep`` decades
    below the largest value (tiny statistics of clean frames would otherwise take most of the panel)."""
    v = values[np.isfinite(values)]
    pos = v[v > 0]
    if pos.size < 2 or np.log10(pos.max() / pos.min()) < decades:
        return
    lo = max(pos.min(), pos.max() * 10.0**-keep)
    if (v <= 0).any():
        ax.set_yscale("symlog", linthresh=float(max(np.percentile(pos, 5), lo)))
    else:
        ax.set_yscale("log")
        ax.set_ylim(lo / 1.5, pos.max() * 1.5)


def fig_statistics(inp: ReportInputs, m: dict, path: Path) -> str:
    if not inp.tests:
        raise NoFigureError("No tests.csv: no per-test statistics to plot.")
    from matplotlib.lines import Line2D

    names = list(inp.tests)
    fig = _new_figure(10, 1.65 * len(names) + 1.1)
    axes = np.atleast_1d(fig.subplots(len(names), 1, sharex=True, squeeze=False)[:, 0])
    x = np.arange(inp.n_frames)
    runs = _attack_runs(inp.truth_attack)
    for i, (ax, name) in enumerate(zip(axes, names, strict=True)):
        t = inp.tests[name]
        c = _test_colour(name, names)
        _shade_attacks(ax, runs, legend=i == 0)
        ok = np.isfinite(t.statistic)
        row = m["tests"].get(name, {})
        title = f"{name}: flagged {row.get('n_flagged', 0)} of {row.get('n_run', 0)} frames run"
        if math.isfinite(t.nominal_alpha):
            title += f" (α = {t.alpha_text()})"
        if not ok.any():
            ax.text(
                0.5,
                0.5,
                f"{name}: no statistic on any frame (test did not run)",
                ha="center",
                va="center",
                transform=ax.transAxes,
                color="0.35",
            )
            ax.set_yticks([])
            title = f"{name}: did not run"
        else:
            ax.plot(x, np.where(ok, t.statistic, np.nan), ".-", color=c, lw=0.7, ms=2.5)  # gaps where it did not run
            th = t.threshold
            fin = np.isfinite(th)
            if fin.any():
                if np.ptp(th[fin]) <= 1e-12 * max(1.0, abs(th[fin][0])):
                    ax.axhline(th[fin][0], color="k", ls="--", lw=0.9)
                else:
                    ax.step(x, th, where="mid", color="k", ls="--", lw=0.9)
            flag = t.rejected & ok
            if flag.any():
                ax.plot(x[flag], t.statistic[flag], "x", color="crimson", ms=5, mew=1.2)
            _set_yscale(ax, np.r_[t.statistic[ok], th[fin]])
        ax.set_title(title, loc="left", fontsize=8, pad=2)
        ax.set_ylabel("statistic", fontsize=8)
        ax.tick_params(labelsize=8)
        ax.grid(alpha=0.3, lw=0.5)
    axes[-1].set_xlabel("target frame")
    axes[-1].set_xlim(-0.5, inp.n_frames - 0.5)
    handles = [
        Line2D([], [], color="0.3", marker=".", lw=0.7, label="statistic (colour per test)"),
        Line2D([], [], color="k", ls="--", lw=0.9, label="rejection threshold"),
        Line2D([], [], color="crimson", marker="x", ls="", mew=1.2, label="flagged frame"),
    ]
    handles += axes[0].get_legend_handles_labels()[0]
    fig.legend(handles=handles, loc="outside upper center", ncol=min(len(handles), 6), fontsize=7, frameon=False)
    fig.savefig(path)
    note = "" if inp.has_truth else " No truth: no attack shading."
    return (
        "Each test's statistic per target frame with its rejection threshold; crosses are frames the test "
        f"rejected, shaded spans are frames attacked in the ground truth.{note}"
    )


def _uniform_band(n: int, level: float = 0.95) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    from scipy.stats import beta

    i = np.arange(1, n + 1)
    e = i / (n + 1)
    return e, beta.ppf((1 - level) / 2, i, n + 1 - i), beta.ppf((1 + level) / 2, i, n + 1 - i)


def fig_calibration(inp: ReportInputs, m: dict, path: Path) -> str:
    from scipy.stats import chi2, norm

    clean = inp.clean_mask()
    if not clean.any():
        raise NoFigureError("No clean frames (truth 'none' or verdict clean): nothing to calibrate on.")
    src = "truth 'none'" if inp.has_truth else "verdict clean"
    fig = _new_figure(11, 4.6)
    ax0, ax1 = fig.subplots(1, 2)

    # left: the raw global chi-square statistic against its nominal chi-square distribution
    g = inp.tests.get("global_chi2")
    sel = clean & np.isfinite(g.statistic) & np.isfinite(g.dof) & (g.dof > 0) if g is not None else None
    if g is None or not sel.any():
        ax0.text(
            0.5,
            0.5,
            "no global_chi2 statistic on clean frames",
            ha="center",
            va="center",
            transform=ax0.transAxes,
            color="0.35",
        )
        ax0.set_xticks([])
        ax0.set_yticks([])
    else:
        s, d = g.statistic[sel], g.dof[sel]
        n = s.size
        raw = float(np.mean(chi2.sf(s, d) <= g.nominal_alpha)) if math.isfinite(g.nominal_alpha) else math.nan
        if np.ptp(d) == 0:
            exp = chi2.ppf((np.arange(1, n + 1) - 0.5) / n, d[0])
            obs = np.sort(s)
            ax0.set_xlabel(f"χ²({d[0]:g}) quantile")
            ax0.set_ylabel("global_chi2 statistic (sorted)")
            ref = np.array([exp.min(), exp.max()])
            ax0.plot(ref, ref, "k-", lw=0.8, label="y = x")
            if math.isfinite(g.nominal_alpha):
                ax0.axhline(
                    chi2.isf(g.nominal_alpha, d[0]),
                    color="0.4",
                    ls=":",
                    lw=0.9,
                    label=f"χ² {100 * (1 - g.nominal_alpha):g}% quantile",
                )
        else:
            exp = norm.ppf((np.arange(1, n + 1) - 0.5) / n)
            obs = np.sort(norm.isf(np.clip(chi2.sf(s, d), 1e-300, 1.0)))
            ax0.set_xlabel("standard normal quantile")
            ax0.set_ylabel("normal score of χ²(dof) upper tail")
            ref = np.array([exp.min(), exp.max()])
            ax0.plot(ref, ref, "k-", lw=0.8, label="y = x")
        ax0.plot(
            exp,
            obs,
            ".",
            color=_test_colour("global_chi2", list(inp.tests)),
            ms=3,
            label=f"clean frames (n={n}); nominal χ² rate at α: {100 * raw:.1f}%",
        )
        if obs.max() > 0 and exp.min() > 0 and obs.max() / max(obs.min(), 1e-12) > 100:
            ax0.set_xscale("log")
            ax0.set_yscale("log")
        ax0.legend(fontsize=7, loc="upper left")
    ax0.set_title("global_chi2 statistic vs nominal χ² (heavy tail = above the line)", fontsize=9)
    ax0.grid(alpha=0.3, lw=0.5)

    # right: reported p-values against uniform
    series = [(name, t.p_value, t.rejected, t.nominal_alpha) for name, t in inp.tests.items()]
    pv = inp.integrity["p_value"]
    series.append(("frame (family-wise)", pv, inp.integrity["verdict"] == "spoofed", inp.alpha))
    n_max = 0
    for name, p, rej, alpha in series:
        ok = clean & np.isfinite(p)
        if not ok.any():
            continue
        q = np.sort(np.clip(p[ok], 1e-300, 1.0))
        n = q.size
        n_max = max(n_max, n)
        r = rate_with_ci(int(rej[ok].sum()), n)
        colour = "k" if name.startswith("frame") else _test_colour(name, list(inp.tests))
        e = np.arange(1, n + 1) / (n + 1)
        ax1.plot(
            -np.log10(e),
            -np.log10(q),
            ".-" if name.startswith("frame") else ".",
            ms=3,
            lw=0.6,
            color=colour,
            label=f"{name}: {r.k}/{r.n} = {100 * r.rate:.1f}% flagged at α={alpha:g}",
        )
    if n_max == 0:
        raise NoFigureError("No p-values on clean frames: nothing to calibrate.")
    e, lo, hi = _uniform_band(n_max)
    ax1.fill_between(-np.log10(e), -np.log10(lo), -np.log10(hi), color="0.85", lw=0, label="95% band (uniform)")
    top = -np.log10(1.0 / (n_max + 1))
    ax1.plot([0, top], [0, top], "k-", lw=0.8)
    ax1.axhline(2.0, color="crimson", ls="--", lw=0.9, label="p = 0.01")
    ax1.set_xlabel("expected −log10 p (uniform)")
    ax1.set_ylabel("observed −log10 p")
    ax1.set_title(f"p-value QQ on clean frames ({src})", fontsize=9)
    ax1.legend(fontsize=7, loc="upper left")
    ax1.grid(alpha=0.3, lw=0.5)
    fig.savefig(path)
    caveat = (
        ""
        if inp.has_truth
        else (" Without truth, clean frames are those the detector called clean, so the measured rates are biased low.")
    )
    return (
        f"Calibration on {int(clean.sum())} clean frames ({src}): left, the raw global χ² statistic against its "
        "nominal χ² quantiles; right, every test's p-values against the uniform (points above the band are "
        f"over-confident), with the flagged fraction at each test's α in the legend.{caveat}"
    )


def fig_offset(inp: ReportInputs, m: dict, path: Path) -> str:
    if inp.sync is None:
        raise NoFigureError("No sync.csv: no offset track.")
    st, off, sig = (np.asarray(inp.sync[c], dtype=float) for c in ("stamp", "offset", "offset_sigma"))
    ok = np.isfinite(st) & np.isfinite(off)
    if not ok.any():
        raise NoFigureError("sync.csv has no estimated offset (all NaN).")
    t0 = float(st[np.isfinite(st)][0])
    ref = float(np.median(off[ok]))
    ref = round(ref, 3) if abs(ref) > 1e-3 else 0.0
    x = st - t0
    y = (off - ref) * 1e3
    fig = _new_figure(10, 3.8)
    ax = fig.subplots()
    stamps = st

    def span(a: int, b: int) -> tuple[float, float]:
        dt = np.nanmedian(np.diff(stamps)) if stamps.size > 1 else 0.1
        return float(stamps[a] - t0 - dt / 2), float(stamps[b] - t0 + dt / 2)

    _shade_attacks(ax, _attack_runs(inp.truth_attack), x_of=span)
    s_ok = ok & np.isfinite(sig)
    if s_ok.any():
        ax.fill_between(
            x[s_ok], (y - 3e3 * sig)[s_ok], (y + 3e3 * sig)[s_ok], color="tab:blue", alpha=0.2, lw=0, label="±3σ"
        )
    ax.plot(x[ok], y[ok], ".-", color="tab:blue", lw=0.8, ms=2.5, label="estimated offset")
    if inp.offset_true is not None and np.isfinite(inp.offset_true).any():
        ax.plot(x, (inp.offset_true - ref) * 1e3, "--", color="k", lw=0.8, label="true offset")
    flag = ok & (inp.integrity["verdict"] == "spoofed")
    if flag.any():
        ax.plot(x[flag], y[flag], "x", color="crimson", ms=5, mew=1.2, label=f"spoofed ({int(flag.sum())})")
    ax.set_xlabel(f"target stamp − {t0:.3f} (s)")
    ax.set_ylabel(f"offset − {ref:g} s (ms)" if ref else "offset (ms)")
    ax.set_title("Clock offset t − stamp with its 3σ band", fontsize=10)
    ax.grid(alpha=0.3, lw=0.5)
    ax.legend(fontsize=7, loc="best", ncol=3)
    fig.savefig(path)
    return (
        "Estimated clock offset (t_est − stamp) per frame with its ±3σ band; crosses are frames with verdict "
        "spoofed" + (", dashed the true offset" if inp.offset_true is not None else "") + "."
    )


def fig_birdseye(inp: ReportInputs, m: dict, path: Path) -> str:
    sus = [s for s in (inp.suspects or []) if as_xyz(s.get("centroid")) is not None]
    pts = inp.reference_map
    if (pts is None or not len(pts)) and not sus:
        raise NoFigureError("No reference_map.npz and no suspect clusters: no bird's-eye view.")
    xy_all = [pts[:, :2]] if pts is not None and len(pts) else []
    xy_all += [np.array([as_xyz(s["centroid"])[:2] for s in sus])] if sus else []
    med = np.median(np.vstack(xy_all), axis=0)
    origin = np.where(np.abs(med) > 1000, np.round(med, -2), 0.0)
    fig = _new_figure(8, 7.2)
    ax = fig.subplots()
    if pts is not None and len(pts):
        step = max(1, len(pts) // MAX_MAP_POINTS)
        p = pts[::step]
        ax.scatter(
            p[:, 0] - origin[0],
            p[:, 1] - origin[1],
            s=0.5,
            c="0.7",
            lw=0,
            rasterized=True,
            label=f"reference map ({len(pts)} pts)",
        )
    from matplotlib.patches import Rectangle

    sus_sorted = sorted(sus, key=suspect_order)[:MAX_BOXES]
    names = list(inp.tests) or list(TESTS)
    seen: set[str] = set()
    for s in sus_sorted:
        test = str(s.get("test", "?"))
        c = _test_colour(test, names + [test])
        cen = as_xyz(s["centroid"]) - np.r_[origin, 0]
        lo, hi = as_xyz(s.get("bbox_min")), as_xyz(s.get("bbox_max"))
        if lo is not None and hi is not None:
            ax.add_patch(
                Rectangle(
                    (lo[0] - origin[0], lo[1] - origin[1]), hi[0] - lo[0], hi[1] - lo[1], fill=False, ec=c, lw=1.0
                )
            )
        ax.plot(cen[0], cen[1], "o", color=c, ms=3, label=test if test not in seen else None)
        seen.add(test)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(_shifted("x", origin[0]))
    ax.set_ylabel(_shifted("y", origin[1]))
    ax.set_title("Bird's-eye view: flagged clusters by test", fontsize=10)
    ax.grid(alpha=0.3, lw=0.5)
    leg = ax.legend(fontsize=7, loc="upper right", markerscale=2)
    for h in leg.legend_handles:
        if hasattr(h, "set_sizes"):
            h.set_sizes([15])
    fig.savefig(path)
    extra = f" (the {MAX_BOXES} most significant of {len(sus)})" if len(sus) > MAX_BOXES else ""
    nomap = " No reference_map.npz: map not drawn." if pts is None else ""
    nosus = " No suspect clusters." if not sus else ""
    return (
        f"Reference static map (grey, world x-y) with the flagged clusters of suspects.json as bounding boxes "
        f"and centroids coloured by test{extra}.{nomap}{nosus}"
    )


def fig_roc(inp: ReportInputs, m: dict, path: Path) -> str:
    if not inp.has_truth:
        raise NoFigureError("No ground truth: no ROC curves.")
    kinds = [k for k in m["kinds"] if k in m.get("auc", {})]
    if not kinds:
        raise NoFigureError("Truth has no attacked frames or no clean frames: no ROC curves.")
    scores = frame_scores(inp.integrity["p_value"])
    clean = inp.clean_mask()
    thr = -math.log10(inp.alpha)
    fig = _new_figure(6.2, 5.6)
    ax = fig.subplots()
    for i, kind in enumerate(kinds):
        pos = inp.positives(kind)
        sel = pos | clean
        fpr, tpr, th = roc_curve(scores[sel], pos[sel])
        c = _COLOURS[i % len(_COLOURS)]
        ax.plot(fpr, tpr, "-", color=c, lw=1.4, label=f"{kind} (n+={int(pos.sum())}, AUC={m['auc'][kind]:.3f})")
        j = np.searchsorted(-th, -thr, side="right") - 1  # last threshold >= -log10(alpha)
        ax.plot(fpr[j], tpr[j], "o", color=c, ms=5, mfc="white")
    ax.plot([0, 1], [0, 1], ":", color="0.5", lw=0.8, label="chance")
    ax.plot([], [], "o", color="0.3", mfc="white", label=f"operating point p ≤ {inp.alpha:g}")
    ax.set_xlim(-0.01, 1.01)
    ax.set_ylim(-0.01, 1.01)
    ax.set_aspect("equal")
    ax.set_xlabel(f"false-alarm rate (truth 'none', n={int(clean.sum())})")
    ax.set_ylabel("detection rate")
    ax.set_title("ROC per attack kind (score −log10 frame p-value)", fontsize=10)
    ax.grid(alpha=0.3, lw=0.5)
    ax.legend(fontsize=7, loc="lower right")
    fig.savefig(path)
    return (
        "ROC per attack kind, scoring each frame by −log10 of its family-wise p-value (frames without one score "
        "lowest); circles mark the detector's operating point at α."
    )


FIGURE_FUNCS = {
    "statistics": fig_statistics,
    "calibration": fig_calibration,
    "offset": fig_offset,
    "birdseye": fig_birdseye,
    "roc": fig_roc,
}
FIGURE_TITLES = {
    "statistics": "Test statistics over time",
    "calibration": "Calibration on clean frames",
    "offset": "Offset track",
    "birdseye": "Bird's-eye view of suspects",
    "roc": "ROC per attack kind",
}


def _shifted(axis: str, origin: float) -> str:
    if not origin:
        return f"{axis} (m)"
    return f"{axis} {'−' if origin > 0 else '+'} {abs(origin):g} (m)"


def as_xyz(v: object) -> np.ndarray | None:
    """The first three finite coordinates of a JSON value, or None."""
    try:
        a = np.asarray(v, dtype=float).ravel()
    except (TypeError, ValueError):
        return None
    return a[:3] if a.size >= 3 and np.isfinite(a[:3]).all() else None


def suspect_order(s: Mapping) -> tuple[float, float]:
    """Sort key of suspects: smallest p-value first, then most points."""
    p = s.get("p_value")
    p = float(p) if isinstance(p, int | float) and math.isfinite(p) else math.inf
    n = s.get("n_points")
    return p, -(float(n) if isinstance(n, int | float) else 0.0)


