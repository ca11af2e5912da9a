"""``lidar_fg.metrics.rates`` (the metric helpers) against hand-computed values, and ``lidar_fg.report``: the
HTML report of a synthetic ``detect`` output folder (numbers in the page recomputed here from the same rows)."""

from __future__ import annotations

import importlib
import json
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

from lidar_fg.errors import InputError
from lidar_fg.io.outputs import (
    TEST_COLUMNS,
    IntegrityRow,
    SyncRow,
    write_integrity_csv,
    write_summary,
    write_suspects,
    write_sync_csv,
)
from lidar_fg.io.paths import mark_output
from lidar_fg.io.tables import write_table
from lidar_fg.io.truth import ATTACK_FRAME_COLUMNS, attack_kinds
from lidar_fg.report.figures import FIGURES
from lidar_fg.types import ScannerInfo

report = importlib.import_module("lidar_fg.report")
rates = importlib.import_module("lidar_fg.metrics.rates")

N = 80
TESTS = ("global_chi2", "free_space", "missing_return", "time_nis", "time_cusum", "duplicate")
ALPHA = 0.01


# ------------------------------------------------------------------------------------------------ metrics
@pytest.mark.parametrize(
    ("k", "n", "low", "high"),
    [  # Wilson score intervals at 95% (Newcombe 1998, Table I; Brown, Cai & DasGupta 2001)
        (0, 10, 0.0, 0.2775),
        (1, 10, 0.0179, 0.4042),
        (5, 10, 0.2366, 0.7634),
        (10, 10, 0.7225, 1.0),
        (81, 263, 0.2553, 0.3662),
    ],
)
def test_rate_with_ci_matches_published_wilson_intervals(k, n, low, high):
    r = rates.rate_with_ci(k, n)
    assert (r.k, r.n) == (k, n)
    assert r.rate == pytest.approx(k / n)
    assert r.low == pytest.approx(low, abs=6e-5)
    assert r.high == pytest.approx(high, abs=6e-5)


def test_rate_with_ci_edge_cases():
    r = rates.rate_with_ci(0, 0)
    assert math.isnan(r.rate) and (r.low, r.high) == (0.0, 1.0)
    assert str(r) == "0/0 (no frames)"
    assert str(rates.rate_with_ci(1, 10)) == "1/10 = 10.0% [1.8, 40.4]%"
    wider = rates.rate_with_ci(5, 10, confidence=0.99)
    assert wider.low < 0.2366 and wider.high > 0.7634
    for k, n in ((3, 2), (-1, 5)):
        with pytest.raises(ValueError):
            rates.rate_with_ci(k, n)


def test_roc_curve_hand_computed():
    scores = [0.9, 0.8, 0.7, 0.6, 0.55, 0.4]
    labels = [1, 1, 0, 1, 0, 0]
    fpr, tpr, thr = rates.roc_curve(scores, labels)
    np.testing.assert_allclose(fpr, [0, 0, 0, 1 / 3, 1 / 3, 2 / 3, 1])
    np.testing.assert_allclose(tpr, [0, 1 / 3, 2 / 3, 2 / 3, 1, 1, 1])
    assert thr[0] == np.inf
    np.testing.assert_allclose(thr[1:], scores)
    # Mann-Whitney: of the 3 x 3 (pos, neg) pairs, 8 have the positive ranked higher
    assert rates.auc(fpr, tpr) == pytest.approx(8 / 9)
    assert rates.roc_auc(scores, labels) == pytest.approx(8 / 9)


def test_roc_ties_are_one_diagonal_step():
    fpr, tpr, _ = rates.roc_curve([2.0, 1.0, 1.0, 1.0, 0.0], [1, 1, 0, 0, 0])
    np.testing.assert_allclose(fpr, [0, 0, 2 / 3, 1])
    np.testing.assert_allclose(tpr, [0, 0.5, 1, 1])
    # pairs: pos 2.0 beats all 3 negatives; pos 1.0 ties two (1/2 each) and beats one -> (3 + 2) / 6
    assert rates.roc_auc([2.0, 1.0, 1.0, 1.0, 0.0], [1, 1, 0, 0, 0]) == pytest.approx(5 / 6)
    assert rates.roc_auc([1.0, 1.0], [1, 0]) == pytest.approx(0.5)


def test_auc_separable_is_one_and_random_is_half():
    rng = np.random.default_rng(3)
    y = rng.random(4000) < 0.3
    assert rates.roc_auc(np.where(y, 5.0, 0.0) + rng.random(4000), y) == 1.0
    assert rates.roc_auc(np.where(y, 0.0, 5.0) + rng.random(4000), y) == 0.0
    assert rates.roc_auc(rng.random(4000), y) == pytest.approx(0.5, abs=0.03)


def test_roc_rejects_one_class_and_nan():
    with pytest.raises(ValueError, match="positives and negatives"):
        rates.roc_curve([0.1, 0.2], [1, 1])
    with pytest.raises(ValueError, match="NaN"):
        rates.roc_curve([0.1, np.nan], [1, 0])
    with pytest.raises(ValueError, match="non-decreasing"):
        rates.auc([0.0, 1.0, 0.5], [0.0, 1.0, 1.0])


def test_frame_scores_and_attack_kinds():
    np.testing.assert_allclose(rates.frame_scores([1.0, 0.01, 0.0, np.nan]), [0.0, 2.0, 300.0, -1.0])
    assert attack_kinds("inject+time_shift") == ["inject", "time_shift"]
    assert attack_kinds("none") == [] and attack_kinds("") == [] and attack_kinds(None) == []


# ------------------------------------------------------------------------------------------------ synthetic run
def _truth_attack() -> list[str]:
    a = ["none"] * N
    for i in range(20, 32):
        a[i] = "inject"
    for i in range(45, 51):
        a[i] = "time_shift"
    for i in range(51, 54):
        a[i] = "inject+time_shift"
    return a


def make_run(
    root: Path, *, truth=True, suspects=True, ref_map=True, tests=True, summary=True, vary=False, seed=0
) -> dict:
    """A synthetic ``detect`` output folder (and dataset with truth); returns the rows it wrote.

    ``vary``: global_chi2's dof and every test's alpha change from frame to frame (as alpha / tests run)."""
    rng = np.random.default_rng(seed)
    out, ds = root / "out", root / "ds"
    attack = _truth_attack()
    attacked = np.array([a != "none" for a in attack])
    # frame verdicts: most attacks caught, two missed, one unverifiable attacked frame, two false alarms
    p = rng.uniform(0.02, 1.0, N)
    p[attacked] = 10.0 ** -rng.uniform(4, 9, attacked.sum())
    verdict = np.where(attacked, "spoofed", "clean").astype(object)
    for i in (30, 31):  # missed injections
        verdict[i], p[i] = "clean", 0.3
    for i in (7, 66):  # false alarms
        verdict[i], p[i] = "spoofed", 0.004
    verdict[50] = "unverifiable"  # attacked (time_shift) but unverifiable
    verdict[70] = verdict[71] = "unverifiable"  # clean but unverifiable
    p[[50, 70, 71]] = np.nan
    irows = [
        IntegrityRow(i, str(verdict[i]), float(p[i]), float("nan"), float("nan"), "global_chi2", 0) for i in range(N)
    ]
    write_integrity_csv(out / "integrity.csv", irows)

    stamp = 1000.0 + 0.1 * np.arange(N)
    offset = 0.25 + 0.002 * np.sin(np.arange(N) / 9) + rng.normal(0, 2e-4, N)
    offset[45:54] += 0.03  # the time shift
    sync = [
        SyncRow(i, float(stamp[i]), float(stamp[i] + offset[i]), float(offset[i]), 5e-4, i, 0.9,
                1.0 * i, 2.0, 0.0, 0.0, 0.0, 0.0, 1.0, "ok")
        for i in range(N)
    ]  # fmt: skip
    sync[70].t_est = sync[70].offset = float("nan")
    write_sync_csv(out / "sync.csv", sync)

    trows = []
    if tests:
        for j, name in enumerate(TESTS):
            for i in range(N):
                dof = (120.0 + (i % 7 if vary else 0)) if name == "global_chi2" else 1.0
                alpha = ALPHA / (5 + i % 2) if vary else ALPHA
                thr = float(chi2.isf(alpha, dof))
                if name == "duplicate":
                    stat = pv = float("nan")
                elif name == "time_nis" and i < 3:
                    stat = pv = float("nan")  # did not run on the first frames
                else:
                    stat = float(chi2.rvs(dof, random_state=rng))
                    if attacked[i] and (
                        name in ("global_chi2", "free_space") or "time" in attack[i] and "time" in name
                    ):
                        stat *= 40.0 + 20 * j
                    pv = float(chi2.sf(stat, dof))
                rej = int(np.isfinite(pv) and pv <= alpha)
                trows.append((i, name, stat, dof, pv, alpha, thr, rej, 1000 + i))
        write_table(out / "tests.csv", TEST_COLUMNS, trows)

    sus = []
    if suspects:
        for i in np.flatnonzero(attacked)[:8]:
            c = np.array([10.0 + i, -5.0, 1.0])
            sus.append({"frame": int(i), "test": "free_space", "p_value": float(p[i]) if np.isfinite(p[i]) else None,
                        "centroid": c.tolist(), "bbox_min": (c - 1).tolist(), "bbox_max": (c + 1).tolist(),
                        "n_points": 200 + int(i)})  # fmt: skip
        sus.append({"frame": 7, "test": "missing_return", "p_value": 0.004, "centroid": [-20.0, 15.0, 0.5],
                    "bbox_min": [-21.0, 14.0, 0.0], "bbox_max": [-19.0, 16.0, 1.0], "n_points": 40})  # fmt: skip
        write_suspects(out / "suspects.json", sus)

    if ref_map:
        pts = np.vstack([rng.uniform([-40, -30, 0], [60, 30, 3], (4000, 3)), np.c_[np.linspace(-40, 60, 500),
                         np.full(500, 20.0), np.zeros(500)]])  # fmt: skip
        np.savez_compressed(out / "reference_map.npz", points=pts)

    if truth:
        ds.mkdir(parents=True, exist_ok=True)
        (ds / "dataset.json").write_text('{"name": "synthetic-yard", "scanners": []}')
        shift = np.where([("time_shift" in a) for a in attack], 0.03, 0.0)
        rows = [(i, float(stamp[i]), attack[i], 4096 if "inject" in attack[i] else 0, 0, float(shift[i]))
                for i in range(N)]  # fmt: skip
        write_table(ds / "truth" / "attack_frames.csv", ATTACK_FRAME_COLUMNS, rows)

    if summary:
        counts = {v: int((verdict == v).sum()) for v in ("clean", "spoofed", "unverifiable")}
        write_summary(out / "summary.json", {
            "sync": {"frames": N},
            "integrity": {"alpha": ALPHA, "family_alpha": {t: ALPHA for t in TESTS}, "dataset": str(ds),
                          "counts": counts, "calibration": {"global_chi2": {"scale": 1.3, "dof_eff": 96.0}},
                          "fdr_q": 0.05},
        })  # fmt: skip
    mark_output(out, "detect", files=[f.name for f in out.iterdir() if not f.name.startswith(".")])  # one run
    return {"out": out, "ds": ds, "verdict": verdict, "p": p, "attack": attack, "tests": trows, "suspects": sus}


def _metric(page: str, name: str) -> str:
    m = re.search(rf'data-metric="{re.escape(name)}"[^>]*>([^<]*)<', page)
    assert m is not None, f"no metric {name!r} in the page"
    return m.group(1)


def _metric_kn(page: str, name: str) -> tuple[int, int]:
    m = re.search(rf'data-metric="{re.escape(name)}" data-k="(\d+)" data-n="(\d+)"', page)
    assert m is not None, f"no rate {name!r} in the page"
    return int(m.group(1)), int(m.group(2))


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    run = make_run(tmp_path_factory.mktemp("full"))
    run["html"] = report.write_report(run["out"])  # dataset found through summary.json
    run["page"] = run["html"].read_text()
    return run


def test_report_is_self_contained_with_all_figures(full_run):
    page, out = full_run["page"], full_run["out"]
    assert full_run["html"] == out / "report.html"
    assert 'src="http' not in page and "<script" not in page and 'href="http' not in page
    assert page.count("data:image/png;base64,") == len(FIGURES) == 5
    for name in FIGURES:
        png = out / "figures" / f"{name}.png"
        assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert png.stat().st_size > 10_000
    assert "synthetic-yard" in page
    assert '<p class="note">' not in page  # every input is present


def test_report_numbers_match_the_csvs(full_run):
    page, verdict, attack, trows = full_run["page"], full_run["verdict"], full_run["attack"], full_run["tests"]
    for v in ("clean", "spoofed", "unverifiable"):
        assert int(_metric(page, f"count.{v}")) == int((verdict == v).sum())
    assert int(_metric(page, "count.frames")) == N
    assert float(_metric(page, "alpha")) == ALPHA

    none = np.array([a == "none" for a in attack])
    verified = verdict != "unverifiable"
    assert _metric_kn(page, "frame.false_alarm") == (
        int(((verdict == "spoofed") & none).sum()),
        int((none & verified).sum()),
    )
    assert _metric_kn(page, "frame.false_alarm") == (2, N - 21 - 2)
    for kind, expect in (("inject", (13, 15)), ("time_shift", (8, 9))):
        pos = np.array([kind in a for a in attack])
        assert _metric_kn(page, f"frame.detect.{kind}") == (int(((verdict == "spoofed") & pos).sum()), int(pos.sum()))
        assert _metric_kn(page, f"frame.detect.{kind}") == expect
    assert int(_metric(page, "frame.unverifiable.time_shift")) == 1

    # per test: flagged, run and false alarms on truth-clean frames, from the tests.csv rows
    for name in TESTS:
        rows = [r for r in trows if r[1] == name]
        ran = [r for r in rows if np.isfinite(r[2]) or np.isfinite(r[4])]
        assert int(_metric(page, f"test.{name}.run")) == len(ran)
        assert int(_metric(page, f"test.{name}.flagged")) == sum(r[7] for r in ran)
        assert float(_metric(page, f"test.{name}.alpha")) == ALPHA
        clean_ran = [r for r in ran if attack[r[0]] == "none"]
        assert _metric_kn(page, f"test.{name}.false_alarm") == (sum(r[7] for r in clean_ran), len(clean_ran))
    assert int(_metric(page, "test.duplicate.run")) == 0
    assert int(_metric(page, "test.time_nis.run")) == N - 3


def test_report_auc_matches_independent_mann_whitney(full_run):
    page, p, attack = full_run["page"], full_run["p"], full_run["attack"]
    s = np.where(np.isfinite(p), -np.log10(np.clip(np.nan_to_num(p, nan=1.0), 1e-300, 1)), -1.0)
    none = np.array([a == "none" for a in attack])
    for kind in ("inject", "time_shift"):
        pos = np.array([kind in a for a in attack])
        sp, sn = s[pos][:, None], s[none][None, :]
        expect = float(np.mean((sp > sn) + 0.5 * (sp == sn)))
        assert float(_metric(page, f"auc.{kind}")) == pytest.approx(expect, abs=5e-4)


def test_report_summary_json_and_suspects_shown(full_run):
    page = full_run["page"]
    assert "global_chi2.dof_eff" in page and "fdr_q" in page
    # top suspect is the smallest p-value, listed first
    best = min((s for s in full_run["suspects"] if s["p_value"] is not None), key=lambda s: s["p_value"])
    table = page.split("<h2>Top suspects</h2>")[1]
    first_row = table.split("<tr>")[2]
    assert f"<td>{best['frame']}</td>" in first_row and "2.00 × 2.00 × 2.00" in first_row


def test_report_renders_without_optional_inputs(tmp_path):
    run = make_run(tmp_path, truth=False, suspects=False, ref_map=False, summary=False)
    page = report.write_report(run["out"]).read_text()
    assert page.count("data:image/png;base64,") == 3  # statistics, calibration, offset
    for name in ("statistics", "calibration", "offset"):
        assert (run["out"] / "figures" / f"{name}.png").is_file()
    for name in ("birdseye", "roc"):
        assert not (run["out"] / "figures" / f"{name}.png").exists()
    assert "No reference_map.npz and no suspect clusters" in page
    assert "No ground truth: no ROC curves." in page
    assert "No summary.json" in page and "No suspects.json." in page
    assert "frame.false_alarm" not in page and "test.global_chi2.false_alarm" not in page
    assert int(_metric(page, "count.spoofed")) == int((run["verdict"] == "spoofed").sum())

    # the same folder later without tests.csv or sync.csv: stale figures are removed, notes shown
    (run["out"] / "tests.csv").unlink()
    (run["out"] / "sync.csv").unlink()
    page = report.write_report(run["out"]).read_text()
    assert page.count("data:image/png;base64,") == 1  # calibration from the frame p-values only
    assert "No tests.csv: no per-test statistics to plot." in page and "No sync.csv: no offset track." in page
    assert not (run["out"] / "figures" / "statistics.png").exists()


def test_report_with_explicit_dataset_and_no_suspect_map(tmp_path):
    run = make_run(tmp_path, ref_map=False, summary=False, vary=True)
    page = report.write_report(run["out"], dataset=run["ds"]).read_text()
    assert page.count("data:image/png;base64,") == 5  # bird's-eye with the suspects only
    assert "No reference_map.npz: map not drawn." in page
    assert _metric_kn(page, "frame.detect.inject") == (13, 15)
    # alpha varying by frame is shown as its median and range; flagged counts follow the per-frame alpha
    assert _metric(page, "test.free_space.alpha") == "0.00183 (median; 0.00167–0.002)"  # (0.01/6 + 0.01/5) / 2
    rows = [r for r in run["tests"] if r[1] == "global_chi2"]
    assert int(_metric(page, "test.global_chi2.flagged")) == sum(r[7] for r in rows)


def test_missing_integrity_csv_is_an_input_error_naming_the_file(tmp_path):
    (tmp_path / "out").mkdir()
    with pytest.raises(InputError, match="integrity.csv not found") as e:
        report.write_report(tmp_path / "out")
    assert e.value.path == tmp_path / "out" / "integrity.csv"
    with pytest.raises(InputError, match="output folder not found"):
        report.write_report(tmp_path / "nope")
    write_integrity_csv(tmp_path / "out" / "integrity.csv", [IntegrityRow(0, "clean", 0.5)])
    with pytest.raises(InputError, match="dataset folder not found"):
        report.write_report(tmp_path / "out", dataset=tmp_path / "no_ds")


def test_bad_tests_csv_is_an_input_error(tmp_path):
    out = tmp_path / "out"
    write_integrity_csv(out / "integrity.csv", [IntegrityRow(i, "clean", 0.5) for i in range(3)])
    row = (0, "global_chi2", 1.0, 1.0, 0.3, 0.01, 6.6, 0, 10)
    write_table(out / "tests.csv", TEST_COLUMNS, [row, row])
    with pytest.raises(InputError, match="more than one row for frame 0") as e:
        report.load_report_inputs(out)
    assert e.value.path == out / "tests.csv"
    write_table(out / "tests.csv", TEST_COLUMNS, [(5, *row[1:])])
    with pytest.raises(InputError, match=r"0\.\.2"):
        report.load_report_inputs(out)
    write_table(out / "tests.csv", TEST_COLUMNS, [(0, *row[1:7], "maybe", 10)])
    with pytest.raises(InputError, match="'rejected'"):
        report.load_report_inputs(out)


def test_rejected_column_accepts_booleans(tmp_path):
    out = tmp_path / "out"
    write_integrity_csv(out / "integrity.csv", [IntegrityRow(i, "clean", 0.5) for i in range(3)])
    rows = [(i, "free_space", 1.0 + i, 1.0, 0.5, 0.01, 6.6, rej, 10) for i, rej in enumerate((True, False, True))]
    write_table(out / "tests.csv", TEST_COLUMNS, rows)
    inp = report.load_report_inputs(out)
    np.testing.assert_array_equal(inp.tests["free_space"].rejected, [True, False, True])
    m = report.compute_metrics(inp)
    assert m["tests"]["free_space"]["n_flagged"] == 2
    # no truth: clean frames are the verdict-clean ones
    assert m["clean_source"] == "verdict" and m["n_clean"] == 3


def test_report_and_eval_agree_on_every_figure_they_both_show(tmp_path):
    """One definition per metric: the page's false alarms, detections and AUCs are eval's, also with unverifiable
    clean and attacked frames and frames without a p-value (where the two used to differ)."""
    from conftest import make_frame

    from lidar_fg.io.dataset import DatasetWriter
    from lidar_fg.metrics.integrity import evaluate_integrity

    run = make_run(tmp_path / "r")
    ds = tmp_path / "ds"
    with DatasetWriter(ds, name="agree") as w:
        w.add_scanner(ScannerInfo("ref", "reference", T_world_sensor=np.eye(4), clock="gnss"))
        w.add_scanner(ScannerInfo("tgt", "target"))
        for k in range(N):
            w.write_frame("tgt", make_frame(20, stamp_ns=10**9 + k * 10**8, seed=k))
        w.write_frame("ref", make_frame(20, stamp_ns=10**9, seed=99))
    shutil.copytree(run["ds"] / "truth", ds / "truth")
    # one spec per kind covering exactly that kind's frames (so eval's per-attack AUC is the page's per-kind AUC)
    (ds / "truth" / "attacks.json").write_text(json.dumps({"attacks": [
        {"kind": "inject", "start": 20, "end": 54}, {"kind": "time_shift", "start": 45, "end": 54}]}))
    ev = evaluate_integrity(ds, run["out"])
    m = report.compute_metrics(report.load_report_inputs(run["out"], ds))
    clean = np.array([a == "none" for a in run["attack"]])
    verified = run["verdict"] != "unverifiable"
    # by hand: spoofed among the clean frames that got a verdict (frames 70, 71: clean and unverifiable)
    assert (m["false_alarm"].k, m["false_alarm"].n) == (2, int((clean & verified).sum()))
    assert (ev["false_alarms"], ev["false_alarm_rate"]) == (m["false_alarm"].k, m["false_alarm"].rate)
    assert ev["false_alarm_ci95"] == [m["false_alarm"].low, m["false_alarm"].high]
    for e in ev["per_attack"]:
        kind = e["kind"]
        assert (e["detected"], e["frames"]) == (m["detection"][kind].k, m["detection"][kind].n)
        assert ev["per_kind"][kind]["detection_rate"] == m["detection"][kind].rate
        assert e["auc"] == m["auc"][kind]
        assert e["unverifiable"] == m["unverifiable_attacked"][kind]
    assert m["detection"]["time_shift"].n == 9 and m["unverifiable_attacked"]["time_shift"] == 1
