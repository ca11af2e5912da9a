"""Integrity tests: the statistics (against known distributions), the time evidence, and detect end to end
on a small simulated run with an injected tree (against the attack truth), through the CLI."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from scipy.stats import nbinom

from lidar_fg.cli import main
from lidar_fg.errors import InputError
from lidar_fg.guarantee import OffsetLikelihood
from lidar_fg.integrity.config import TESTS, DetectConfig, IntegrityConfig
from lidar_fg.integrity.detect import TEST_COLUMNS
from lidar_fg.integrity.spatial import _scan_gap
from lidar_fg.integrity.stats import BetaBinomialNull, ChiSquareNull, GapNull, NegBinomialNull, bh_adjusted
from lidar_fg.integrity.temporal import cusum, duplicate_tests, frame_digest, glr_at, time_statistic
from lidar_fg.io.outputs import read_integrity_csv
from lidar_fg.io.tables import read_table


# ------------------------------------------------------------------------------------------------ statistics
def test_bh_adjusted_matches_the_step_up_definition():
    p = np.array([0.01, 0.04, 0.03, 0.2, 0.001])
    adj = bh_adjusted(p)
    m = len(p)
    order = np.argsort(p)
    ranked = p[order] * m / np.arange(1, m + 1)
    expect = np.minimum.accumulate(ranked[::-1])[::-1]
    assert np.allclose(adj[order], expect)
    q = 0.05  # rejections at q: the largest i with p_(i) <= i q / m, and all below
    i_max = max(i for i in range(1, m + 1) if p[order][i - 1] <= i * q / m)
    assert set(np.flatnonzero(adj <= q)) == set(order[:i_max])


def test_chi_square_null_recovers_scale_and_correlation_and_is_calibrated():
    rng = np.random.default_rng(0)
    a, ell, K = 3.0, 20.0, 4000
    n = rng.integers(2000, 8000, K)
    nu = n / ell
    m = a * rng.chisquare(nu) / nu
    attacked = rng.random(K) < 0.1
    m_obs = np.where(attacked, m * 1.6, m)  # a minority of attacked frames must not spoil the fit
    null = ChiSquareNull.fit(m_obs, n)
    assert null.a == pytest.approx(a, rel=0.03)
    assert null.ell == pytest.approx(ell, rel=0.2)
    p = np.array([null.test("g", mi, ni, 0.01).p_value for mi, ni in zip(m[~attacked], n[~attacked], strict=True)])
    assert 0.005 <= np.mean(p <= 0.01) <= 0.02
    p_att = np.array(
        [null.test("g", mi, ni, 0.01).p_value for mi, ni in zip(m_obs[attacked], n[attacked], strict=True)]
    )
    assert np.mean(p_att <= 0.01) > 0.95


def test_negative_binomial_null_trims_attacked_clusters():
    rng = np.random.default_rng(1)
    mean, var = 5.0, 20.0
    p_nb = mean / var
    r = mean * p_nb / (1 - p_nb)
    k = nbinom.rvs(r, p_nb, size=3000, random_state=rng)
    k_obs = np.r_[k, rng.integers(150, 4000, 200)]  # tree clusters
    null = NegBinomialNull.fit(k_obs)
    assert null.mean == pytest.approx(mean, rel=0.1)
    assert null.var == pytest.approx(var, rel=0.25)
    assert np.mean(null.p_value(k) <= 0.01) <= 0.015  # discrete: at most alpha (+ sampling)
    assert np.all(null.p_value(np.arange(150, 160)) < 1e-6)


def test_negative_binomial_null_survives_a_large_attacked_share():
    """40 % of frames attacked (the integrity benchmarks' share): the forward search keeps the clean fit."""
    rng = np.random.default_rng(3)
    mean, var = 2.0, 6.0
    p_nb = mean / var
    k = nbinom.rvs(mean * p_nb / (1 - p_nb), p_nb, size=90, random_state=rng)
    null = NegBinomialNull.fit(np.r_[k, rng.integers(28, 40, 25), rng.integers(150, 250, 35)])
    assert null.mean == pytest.approx(k.mean(), rel=0.25) and null.var < 3 * var
    assert null.p_value(28) < 1e-4


def test_gap_null_fits_share_and_overdispersion_and_flags_an_emptied_footprint():
    rng = np.random.default_rng(5)
    c, rho = 1.5, 0.03
    p0 = rng.uniform(0.05, 0.3, 2000)
    n = rng.integers(100, 1000, 2000)
    pe = c * p0 / (1 - p0 + c * p0)
    s = (1 - rho) / rho
    k = rng.binomial(n, rng.beta(pe * s, (1 - pe) * s))
    deleted = rng.random(2000) < 0.05  # removed objects: the footprint keeps only a few stray rays
    k_obs = np.where(deleted, rng.binomial(n, 0.1 * pe), k)
    null = GapNull.fit(k_obs, n, p0)
    assert null.c == pytest.approx(c, rel=0.1) and null.rho == pytest.approx(rho, rel=0.35)
    p = null.p_value(k_obs, n, p0)
    assert np.mean(p[~deleted] <= 0.01) <= 0.02
    assert np.mean(p[deleted] <= 0.01) > 0.8


def _wall_scan(person: bool, rng):
    """A target at the origin scanning a wall 10 m ahead (uniform random rays), a person 0.5 x 1.6 m in
    front of it at 8 m; returns (unit rays, the person's points as the reference sees them)."""
    az, el = rng.uniform(-0.3, 0.3, 20000), rng.uniform(-0.2, 0.25, 20000)
    u = np.c_[np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]
    gy, gz = np.meshgrid(np.linspace(-0.25, 0.25, 6), np.linspace(-0.3, 1.3, 14))
    P = np.c_[np.full(gy.size, 8.0), gy.ravel(), gz.ravel()]
    if not person:  # the attacker deleted the returns on the person: those rays are gone
        y, z = u[:, 1] / u[:, 0] * 8.0, u[:, 2] / u[:, 0] * 8.0
        u = u[~((np.abs(y) <= 0.25) & (z >= -0.3) & (z <= 1.3))]
    return u, P


def test_scan_gap_sees_a_deleted_object():
    rng = np.random.default_rng(6)
    cfg = IntegrityConfig()
    origin = np.zeros(3)
    u, P = _wall_scan(True, rng)
    k1, n1, p1 = _scan_gap(P, origin, u, cfg)
    assert k1 / n1 == pytest.approx(p1, rel=0.25)  # rays as dense on the person as around it
    u, P = _wall_scan(False, rng)
    k0, n0, p0 = _scan_gap(P, origin, u, cfg)
    assert p0 == p1 and k0 < 0.5 * k1  # edge cells keep the rays that miss the person
    null = GapNull(1.0, 0.01)  # rho as fitted on the rooftop benchmark's clean objects (0.01-0.03)
    assert null.p_value(k0, n0, p0) < 0.01 and null.p_value(k1, n1, p1) > 0.05
    # at the edge of the scan (no rays left of the object) there is no evidence
    keep = u[:, 1] / u[:, 0] * 8.0 > -0.3
    assert _scan_gap(P, origin, u[keep], cfg) is None


def test_beta_binomial_null_fits_rate_and_overdispersion():
    rng = np.random.default_rng(2)
    p0, rho = 0.2, 0.1
    s = (1 - rho) / rho
    n = rng.integers(20, 200, 3000)
    k = rng.binomial(n, rng.beta(p0 * s, (1 - p0) * s, len(n)))
    null = BetaBinomialNull.fit(np.r_[k, [60] * 50], np.r_[n, [60] * 50])  # + removed objects: all rays through
    assert null.p0 == pytest.approx(p0, abs=0.02)
    assert null.rho == pytest.approx(rho, rel=0.3)
    assert null.p_value(np.array([60]), np.array([60]))[0] < 1e-6


# ------------------------------------------------------------------------------------------------ time
def test_glr_of_a_parabolic_curve_is_the_squared_z():
    x = np.linspace(-0.1, 0.1, 201)
    sigma = 0.005
    lk = OffsetLikelihood(0, 0.0, "continuous", x, 3.0 * (x - 0.01) ** 2, offset=0.01, sigma=sigma, informative=True)
    assert glr_at(lk, 0.01 + 2 * sigma) == pytest.approx(4.0, rel=0.02)
    assert glr_at(lk, 0.01) == pytest.approx(0.0, abs=1e-6)
    assert glr_at(lk, 0.5) == pytest.approx(-2 * lk.log_likelihood().min())  # outside: the curve's worst


def test_time_statistic_trusts_the_refined_peak_near_it_and_the_curve_far_from_it():
    x = np.linspace(-0.1, 0.1, 201)
    sigma = 0.005
    # the grid curve's minimum at -5 ms, the refined peak at +4 ms (the curve's sampling, not the clock)
    lk = OffsetLikelihood(0, 0.0, "continuous", x, 2.0 * (x + 0.005) ** 2 / sigma**2 / 2, offset=0.004, sigma=sigma,
                          informative=True)
    pred_sigma = 0.002
    # at the refined peak: no evidence, although the curve puts its minimum 1.8 sigma away
    assert time_statistic(lk, 0.004, pred_sigma) == pytest.approx(0.0, abs=1e-9)
    assert glr_at(lk, 0.004) == pytest.approx((0.009 / sigma) ** 2, rel=0.02)
    # 3 sigma (both variances) from the peak, away from the curve's minimum: the innovation's NIS, 9
    d = 3 * np.hypot(sigma, pred_sigma)
    assert time_statistic(lk, 0.004 + d, pred_sigma) == pytest.approx(9.0, rel=1e-6)
    # towards the curve's minimum the curve is the milder judge and bounds it
    assert time_statistic(lk, 0.004 - d, pred_sigma) == pytest.approx(glr_at(lk, 0.004 - d))
    assert glr_at(lk, 0.004 - d) < 9.0
    # far away the curve bounds it: a flat curve cannot accuse, however narrow its peak
    flat = OffsetLikelihood(0, 0.0, "continuous", x, np.full_like(x, 1.0), offset=0.0, sigma=0.001, informative=True)
    assert time_statistic(flat, 0.08, pred_sigma) == pytest.approx(0.0, abs=1e-9)


def test_cusum_accumulates_a_sustained_small_shift():
    z = np.r_[np.zeros(10), np.full(5, 4.0), np.zeros(10)]
    s = cusum(z, 2.0)
    assert np.all(s[:10] == 0) and np.allclose(s[10:15], 2.0 * np.arange(1, 6))
    assert s[15] == pytest.approx(8.0) and s[-1] == 0.0  # decays by k per frame once the shift stops


def test_duplicate_flags_repeats_only():
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(100, 3)), rng.normal(size=(100, 3))
    res = duplicate_tests([frame_digest(x) for x in (a, b, a.copy(), b + 1e-9)], 0.01)
    assert [r.rejected for r in res] == [False, False, True, False]


# ------------------------------------------------------------------------------------------------ end to end
@pytest.fixture(scope="module")
def detected(tmp_path_factory):
    from lidar_fg.sim import simulate

    tmp = tmp_path_factory.mktemp("integrity")
    ds = simulate(
        "rooftop", tmp / "ds", frames=45, seed=1, attacks=["tree:start=15,end=30,distance=12"], progress=False
    )
    out = tmp / "out"
    assert main(["detect", str(ds), "--out", str(out), "--report", "--quiet"]) == 0
    return ds, out


def test_detect_writes_one_row_per_frame_and_flags_the_tree(detected):
    ds, out = detected
    rows = read_integrity_csv(out / "integrity.csv")
    truth = read_table(ds / "truth" / "attack_frames.csv", ["frame"], text_columns=["attack"])
    assert len(rows["frame"]) == len(truth["frame"]) >= 40  # the simulator drops a frame now and then
    tree = truth["attack"] == "tree"
    assert tree.sum() == 15
    spoofed = rows["verdict"] == "spoofed"
    assert spoofed[tree].mean() >= 0.9  # target 99 % (docs/design.md section 8): the benchmark measures 150+ frames
    assert spoofed[~tree].mean() <= 0.1  # clean frames (alpha = 0.01; 30 frames here)
    tests = read_table(out / "tests.csv", TEST_COLUMNS, text_columns=["test"])
    assert set(tests["test"]) <= set(TESTS)
    ran = np.isfinite(tests["p_value"])
    assert np.all(tests["alpha"][ran] <= 0.01 + 1e-12)  # Bonferroni share of the frame's alpha
    cfg = DetectConfig.load(out / "detect_config.json")
    assert cfg.integrity.alpha == 0.01


def test_suspects_localise_the_tree(detected):
    ds, out = detected
    attack = json.loads((ds / "truth" / "attacks.json").read_text())["attacks"][0]
    lo, hi = np.asarray(attack["world_bbox"][0]), np.asarray(attack["world_bbox"][1])
    sus = [s for s in json.loads((out / "suspects.json").read_text())["suspects"] if 15 <= s["frame"] < 30]
    assert sus, "no suspects in the tree frames"
    c = np.array([s["centroid"] for s in sus])
    inside = np.all((c >= lo - 0.5) & (c <= hi + 0.5), axis=1)
    assert inside.mean() >= 0.8


def test_report_and_eval_from_the_files(detected, capsys):
    ds, out = detected
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64") >= 4 and 'src="http' not in html
    assert main(["eval", str(ds), str(out)]) == 0
    text = capsys.readouterr().out
    assert "false alarms on clean frames" in text and "tree[15:30]" in text
    res = json.loads((out / "eval.json").read_text())["integrity"]
    tree = res["per_attack"][0]
    assert tree["detection_rate"] >= 0.9 and tree["latency_frames"] <= 1 and tree["auc"] > 0.9
    assert tree["iou"] > 0.3


def test_detect_rejects_bad_config(tmp_path, detected):
    ds, _ = detected
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"integrity": {"tests": ["global_chi2", "nope"]}}))
    assert main(["detect", str(ds), "--out", str(tmp_path / "o"), "--config", str(cfg), "--quiet"]) == 3


def test_time_tests_are_calibrated_and_flag_a_sustained_shift_within_three_frames():
    from lidar_fg.integrity.config import IntegrityConfig
    from lidar_fg.integrity.temporal import TimeEvidence, calibrate_time, time_tests

    rng = np.random.default_rng(4)
    K = 3000
    glr = 0.6 * rng.chisquare(1, K)  # heavy enough: the scale is unknown to the calibration
    glr[rng.random(K) < 0.4] = np.nan  # uninformative frames
    attack = np.zeros(K, bool)
    attack[2000:2040] = True  # a delay: every informative frame in the block matches badly
    glr[attack] = np.where(np.isfinite(glr[attack]), 0.6 * rng.chisquare(1, attack.sum()) + 12.0, np.nan)
    z = np.full(K, np.nan)
    ev = TimeEvidence(z, z, glr, z, np.zeros(K, bool))
    cfg = IntegrityConfig(cusum_sim_frames=100_000)
    cal = calibrate_time(ev, cfg)
    nis, cus = time_tests(ev, cal, cfg)
    p_nis = np.array([t.p_value for t in nis])
    p_cus = np.array([t.p_value for t in cus])
    clean = ~attack & np.isfinite(p_nis)
    assert 0.004 <= np.mean(p_nis[clean] <= 0.01) <= 0.02
    tested = np.isfinite(p_cus)  # the CUSUM is tested on frames with time evidence of their own
    assert np.array_equal(tested, np.isfinite(glr))
    far = np.mean(p_cus[:1990][tested[:1990]] <= 0.01)  # well before the attack (no CUSUM tail)
    assert 0.002 <= far <= 0.03  # one run: CUSUM alarms come in bursts, so this varies (seeds 0-11: 0.7-2.3 %)
    fars = []
    for seed in range(5, 11):  # the mean over runs is tighter
        r = np.random.default_rng(seed)
        g = 0.6 * r.chisquare(1, K)
        g[r.random(K) < 0.4] = np.nan
        e = TimeEvidence(z, z, g, z, np.zeros(K, bool))
        p = np.array([t.p_value for t in time_tests(e, calibrate_time(e, cfg), cfg)[1]])
        fars.append(np.mean(p[np.isfinite(p)] <= 0.01))
    assert 0.005 <= np.mean(fars) <= 0.02
    first = np.flatnonzero((p_cus[2000:2040] <= 0.01) | (p_nis[2000:2040] <= 0.01))
    assert len(first) and first[0] <= 2
    assert np.mean(p_cus[2000:2040][tested[2000:2040]] <= 0.01) > 0.9


def _ar1(phi: float, n: int, rng: np.random.Generator) -> np.ndarray:
    e = np.zeros(n)
    e[0] = rng.normal()
    w = rng.normal(size=n) * np.sqrt(1 - phi**2)
    for i in range(1, n):
        e[i] = phi * e[i - 1] + w[i]
    return e


def test_stationary_bootstrap_blocks_have_the_mean_length_and_block_length_follows_the_correlation():
    from lidar_fg.integrity.stats import block_length, stationary_bootstrap

    rng = np.random.default_rng(0)
    idx = stationary_bootstrap(50, 200_000, 6.0, rng)
    assert idx.min() >= 0 and idx.max() == 49
    breaks = np.flatnonzero(np.diff(idx) % 50 != 1)  # a new block starts (or, rarely, continues by chance)
    assert 200_000 / (len(breaks) + 1) == pytest.approx(6.0, rel=0.05)
    iid = [block_length(rng.chisquare(1, 3000)) for _ in range(5)]
    corr = [block_length(_ar1(0.8, 3000, rng) ** 2) for _ in range(5)]
    assert max(iid) < 5 < 10 < min(corr)
    x = _ar1(0.8, 3000, rng) ** 2
    x[rng.random(3000) < 0.4] = np.nan  # frames without evidence
    assert block_length(x) > 8


def test_cusum_null_of_a_correlated_clean_sequence_is_calibrated():
    """Clean clock errors persist over frames (AR(1), phi 0.8): resampled frame by frame their runs looked like a
    sustained shift (3.9 % of the frames flagged at alpha 0.01); in blocks the rate is alpha's."""
    from lidar_fg.integrity.config import IntegrityConfig
    from lidar_fg.integrity.temporal import TimeEvidence, calibrate_time, time_tests

    K, cfg = 3000, IntegrityConfig(cusum_sim_frames=100_000)
    z = np.full(K, np.nan)
    fars = []
    for seed in range(6):
        rng = np.random.default_rng(seed)
        glr = 0.6 * _ar1(0.8, K, rng) ** 2
        glr[rng.random(K) < 0.4] = np.nan
        ev = TimeEvidence(z, z, glr, z, np.zeros(K, bool))
        p = np.array([t.p_value for t in time_tests(ev, calibrate_time(ev, cfg), cfg)[1]])
        fars.append(np.mean(p[np.isfinite(p)] <= 0.01))
    assert 0.005 <= np.mean(fars) <= 0.02


@pytest.fixture(scope="module")
def clean_detected(tmp_path_factory):
    """A short clean recording and its CLI detect output (which holds the calibration.json of its nulls)."""
    from lidar_fg.sim import simulate

    tmp = tmp_path_factory.mktemp("clean")
    ds = simulate("rooftop", tmp / "ds", frames=12, seed=1, progress=False)
    assert main(["detect", str(ds), "--out", str(tmp / "out"), "--quiet"]) == 0
    return ds, tmp / "out"


def test_a_saved_calibration_reproduces_the_fitted_nulls(clean_detected, tmp_path):
    """detect writes the nulls it fitted (calibration.json); detect with a saved calibration uses the same nulls (the
    CUSUM sample thinned to CUSUM_KEPT values), so on the evidence they were fitted on the p-values repeat."""
    from lidar_fg.integrity import DetectConfig, detect
    from lidar_fg.integrity.calibration import (
        config_mismatch,
        fitted_on,
        load_calibration,
        rig_mismatch,
        rig_of,
        save_calibration,
    )
    from lidar_fg.io.dataset import load_dataset

    ds_path, out = clean_detected
    ds = load_dataset(ds_path)
    cli_cal, cli_fitted = load_calibration(out)  # what the CLI's detect run wrote
    assert cli_cal.source == str(out / "calibration.json") and cli_fitted["nulls_from"] == "self"
    assert cli_fitted["frames"] == len(ds.target) and rig_mismatch(cli_fitted, rig_of(ds)) == []
    run = detect(ds)
    assert cli_cal.residual_scale == pytest.approx(run.calibration.residual_scale, rel=1e-2)
    loaded, saved = load_calibration(save_calibration(tmp_path, run.calibration, fitted_on(run)))
    again = detect(ds, sync_run=run.sync, calibration=loaded)
    assert np.allclose([r.p_value for r in again.rows], [r.p_value for r in run.rows], atol=1e-3, equal_nan=True)
    assert [r.verdict for r in again.rows] == [r.verdict for r in run.rows]
    assert again.summary()["calibration"]["source"] == str(tmp_path / "calibration.json")
    # where the nulls were fitted travels on with them into the next output's calibration.json
    assert fitted_on(again)["calibration_fitted_on"] == saved and saved["dataset"] == str(ds_path)
    assert "calibration_fitted_on" not in fitted_on(run)
    # the judging configuration against the calibration's: the level and the tests run may differ, a statistic may not
    cfg = DetectConfig()
    assert config_mismatch(cli_fitted, cfg.to_dict()) == []
    assert config_mismatch(cli_fitted, cfg.replace(integrity=cfg.integrity.replace(alpha=0.05)).to_dict()) == []
    changed = config_mismatch(cli_fitted, cfg.replace(integrity=cfg.integrity.replace(cusum_k=3.0)).to_dict())
    assert changed == ["integrity.cusum_k: calibrated with 2.0, judged with 3.0"]
    assert config_mismatch(cli_fitted, cfg.with_overrides(["sync.similarity.time.sigma_scale=1.0"]).to_dict())
    assert config_mismatch({}, cfg.to_dict()) == ["the calibration does not record its detect configuration"]
    # threads change the speed, not the statistic; a passed-on calibration is compared with the run it was fitted in
    assert config_mismatch(cli_fitted, cfg.with_overrides(["sync.similarity.pose.registration.num_threads=2"])
                           .to_dict()) == []
    passed_on = {"detect_config": {"mode": "online"}, "calibration_fitted_on": saved}
    assert config_mismatch(passed_on, cfg.to_dict()) == []
    # a calibration without time nulls gets them from the sequence, and says so
    loaded.time = None
    third = detect(ds, sync_run=run.sync, calibration=loaded)
    assert third.calibration.self_fitted == ("time",) and third.summary()["calibration"]["self_fitted"] == ["time"]
    other = dict(cli_fitted, rig={**cli_fitted["rig"], "target.model": "another"})
    assert rig_mismatch(other, rig_of(ds)) and "another" in rig_mismatch(other, rig_of(ds))[0]
    rate = rig_of(ds)["target.rate_hz"]  # an imported recording's rate is 1 / median(dt): equal within 1 %
    assert rig_mismatch(dict(cli_fitted, rig={**cli_fitted["rig"], "target.rate_hz": rate * 1.00002}), rig_of(ds)) == []
    assert rig_mismatch(dict(cli_fitted, rig={**cli_fitted["rig"], "target.rate_hz": rate * 2}), rig_of(ds))
    assert rig_mismatch({}, rig_of(ds)) == ["the calibration does not record its rig"]


BAD_CALIBRATIONS = {
    "negative residual scale": (lambda d: d["nulls"].update(residual_scale=-1.0), "residual_scale"),
    "a NaN literal": (lambda d: d["nulls"]["free_space"].update(var="NaN-literal"), "NaN"),
    "rho 0": (lambda d: d["nulls"]["missing_return"].update(rho=0.0), "rho"),
    "var = mean": (lambda d: d["nulls"]["free_space"].update(var=d["nulls"]["free_space"]["mean"]), "var"),
    "a string in cusum_sim": (lambda d: d["nulls"]["time"]["cusum_sim"].insert(0, "a"), "cusum_sim"),
    "block_frames null": (lambda d: d["nulls"]["time"].update(block_frames=None), "block_frames"),
    "cusum_cap a string": (lambda d: d["nulls"]["time"].update(cusum_cap="x"), "cusum_cap"),
    "no free_space": (lambda d: d["nulls"].pop("free_space"), "free_space"),
    "not a calibration": (lambda d: d.update(format="other"), "format"),
}


@pytest.mark.parametrize("case", sorted(BAD_CALIBRATIONS))
def test_detect_refuses_a_bad_calibration_before_the_run(clean_detected, tmp_path, capsys, case):
    ds, out = clean_detected
    doc = json.loads((out / "calibration.json").read_text())
    mutate, expected = BAD_CALIBRATIONS[case]
    mutate(doc)
    bad = tmp_path / "calibration.json"
    bad.write_text(json.dumps(doc).replace('"NaN-literal"', "NaN"))
    assert main(["detect", str(ds), "--out", str(tmp_path / "o"), "--calibration", str(bad), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "calibration.json" in err and expected in err
    assert not (tmp_path / "o").exists()


def test_a_calibration_from_an_unfinished_or_mixed_run_is_refused(clean_detected, tmp_path):
    """load_calibration reads a folder's calibration.json only when the folder's last run finished and wrote it."""
    from lidar_fg.integrity.calibration import load_calibration
    from lidar_fg.io.paths import MARKER

    _, out = clean_detected
    folder = tmp_path / "calib"
    shutil.copytree(out, folder)
    load_calibration(folder)  # as written: fine
    marker = json.loads((folder / MARKER).read_text())
    (folder / MARKER).write_text(json.dumps({**marker, "complete": False}))
    with pytest.raises(InputError, match="did not finish"):
        load_calibration(folder)
    others = [f for f in marker["files"] if f != "calibration.json"]
    (folder / MARKER).write_text(json.dumps({**marker, "files": others}))
    with pytest.raises(InputError, match="calibration.json was not written by the last run"):
        load_calibration(folder / "calibration.json")


def test_no_calibration_is_fitted_where_the_target_pose_is_unverified(monkeypatch, tmp_path):
    """A recording whose target pose rests on an unverified global registration gives no nulls: its spatial and time
    evidence was taken at a guessed place (fit_calibration refuses, naming the recording and the reason)."""
    from importlib import import_module
    from types import SimpleNamespace

    detect_module = import_module("lidar_fg.integrity.detect")  # the package's `detect` is the function

    problem = "initial pose from global registration not verified: 29 % of its structure where the reference saw"
    run = SimpleNamespace(sync=SimpleNamespace(target_init=SimpleNamespace(pose_problem=problem)))
    monkeypatch.setattr(detect_module, "detect", lambda ds, cfg=None, progress=False: run)
    with pytest.raises(InputError, match="cannot fit the integrity nulls") as err:
        detect_module.fit_calibration(SimpleNamespace(root=tmp_path / "recording"))
    assert "not verified" in str(err.value) and "recording" in str(err.value)


def test_detect_refuses_a_binary_calibration_and_one_inside_its_output(clean_detected, tmp_path, capsys):
    ds, out = clean_detected
    (tmp_path / "calibration.json").write_bytes(bytes(range(256)))
    assert main(["detect", str(ds), "--out", str(tmp_path / "o"), "--calibration", str(tmp_path), "--quiet"]) == 2
    assert "cannot read the calibration" in capsys.readouterr().err
    assert main(["detect", str(ds), "--out", str(out), "--calibration", str(out), "--quiet"]) == 2
    assert "overwrite" in capsys.readouterr().err


def test_eval_scores_attack_truth_alone(detected, tmp_path, capsys):
    """An attacked real recording has attack truth only (no truth/frames.csv): eval scores the integrity and says
    that the sync has no truth to be scored against (it died with KeyError 'offset_true')."""
    ds, out = detected
    copy = tmp_path / "attacked_real"
    shutil.copytree(ds, copy)
    (copy / "truth" / "frames.csv").unlink()
    assert main(["eval", str(copy), str(out)]) == 0
    text = capsys.readouterr().out
    assert "sync metrics skipped" in text and "tree[15:30]" in text
    res = json.loads((out / "eval.json").read_text())
    assert res["sync_truth"] is False and res["integrity"]["clean_frames"] > 0
