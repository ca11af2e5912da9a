"""Statistics of the integrity tests: test results, nulls calibrated on data, multiple-testing control.

LiDAR residuals are heavy-tailed and spatially correlated, so no test here assumes independent
Gaussian points. Each null has a form with free parameters fitted on frames (or clusters) believed clean,
robustly (iterative trimming of the ones the current fit rejects at ``trim_p``):

* :class:`ChiSquareNull`: a per-point mean score ``m`` over ``n`` points is ``a * chi2(nu) / nu`` with
  effective degrees of freedom ``nu = n / ell`` (``ell``: points per independent piece of evidence, the
  correlation length). Fitted ``a`` and ``ell`` make it a chi-square test calibrated on data.
* :class:`BetaBinomialNull`: ``k`` contradicting points of ``n`` in a cluster, with a rate ``p0`` and an
  intra-cluster correlation ``rho`` (overdispersion) fitted by moments (Kleinman 1973).
* :class:`NegBinomialNull`: a count ``k`` (contradicting points of a cluster) is negative binomial
  (overdispersed Poisson) with mean and variance fitted by moments in a forward search from the lower half.
* :class:`GapNull`: the share of an object's footprint-and-ring rays that fall in its footprint
  (beta-binomial around the footprint's area share), lower tail: a hole in the target's scan.
* :class:`ScaledChi2Null`: a per-frame statistic ``x ~ s * chi2(dof)``, ``s`` fitted on the median.

Sequences of per-frame statistics are correlated over frames (a clean clock error persists for a few frames):
:func:`stationary_bootstrap` resamples such a sequence in blocks (Politis & Romano 1994) whose mean length
:func:`block_length` chooses from the data (Politis & White 2004), so that a null simulated from it keeps the
correlation.

:func:`bh_adjusted` gives Benjamini-Hochberg adjusted p-values (FDR control across the many local tests of a
frame; under the global null of a clean frame it also controls the family-wise rate).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.stats import betabinom, chi2, nbinom, rankdata

NAN = float("nan")


@dataclass
class TestResult:
    """One test on one frame: statistic, degrees of freedom, p-value, the level it was run at and the
    statistic's rejection threshold at that level."""

    __test__ = False  # not a pytest test class

    test: str
    statistic: float = NAN
    dof: float = NAN
    p_value: float = NAN
    alpha: float = NAN
    threshold: float = NAN
    rejected: bool = False
    n_points: int = 0

    @property
    def ran(self) -> bool:
        return bool(np.isfinite(self.p_value))

    def to_row(self, frame: int) -> dict:
        d = asdict(self)
        d["rejected"] = int(d["rejected"])
        return {"frame": frame, **d}


def bh_adjusted(p: np.ndarray) -> np.ndarray:
    """Benjamini-Hochberg adjusted p-values (reject at FDR q where adjusted <= q)."""
    p = np.asarray(p, float)
    m = len(p)
    if m == 0:
        return p
    order = np.argsort(p)
    q = p[order] * m / np.arange(1, m + 1)
    q = np.minimum.accumulate(q[::-1])[::-1]
    out = np.empty(m)
    out[order] = np.minimum(q, 1.0)
    return out


@dataclass
class ChiSquareNull:
    """``m ~ a * chi2(n / ell) / (n / ell)`` for a per-point mean score ``m`` over ``n`` points."""

    a: float
    ell: float
    n_fit: int = 0

    def dof(self, n: float) -> float:
        return max(float(n) / self.ell, 1.0)

    def statistic(self, m: float, n: float) -> float:
        return self.dof(n) * float(m) / self.a

    def test(self, name: str, m: float, n: int, alpha: float) -> TestResult:
        if not (np.isfinite(m) and n > 0):
            return TestResult(name, alpha=alpha)
        nu = self.dof(n)
        x = self.statistic(m, n)
        p = float(chi2.sf(x, nu))
        return TestResult(name, x, nu, p, alpha, float(chi2.isf(alpha, nu)), p <= alpha, int(n))

    @classmethod
    def fit(cls, m: np.ndarray, n: np.ndarray, trim_p: float = 1e-3, iterations: int = 4) -> ChiSquareNull:
        m, n = np.asarray(m, float), np.asarray(n, float)
        ok = np.isfinite(m) & (n > 0)
        m, n = m[ok], n[ok]
        if len(m) < 3:
            raise ValueError(f"ChiSquareNull.fit needs at least 3 frames, got {len(m)}")
        # robust start: median for the mean, the median of the normalised squared deviation for ell
        a = float(np.median(m))
        ell = max(float(np.median((m - a) ** 2 * n / (2 * a**2)) / chi2.median(1)), 1e-3)
        keep = np.ones(len(m), bool)
        for _ in range(iterations):
            nu = np.maximum(n / ell, 1.0)
            keep = chi2.sf(nu * m / a, nu) > trim_p
            keep &= chi2.cdf(nu * m / a, nu) > trim_p  # trim both tails: a deaf frame is suspect too
            if keep.sum() < 3:
                break
            # robust (median) estimates on the kept frames: attacked frames that the fit does not yet reject
            # would otherwise widen it (a mean-variance fit made the test deaf on the rooftop benchmark)
            a = float(np.median(m[keep]))
            ell = max(float(np.median((m[keep] - a) ** 2 * n[keep] / (2 * a**2)) / chi2.median(1)), 1e-3)
        return cls(a, ell, int(keep.sum()))


@dataclass
class BetaBinomialNull:
    """``k`` of ``n`` points contradict the reference in a clean cluster: beta-binomial(p0, rho)."""

    p0: float
    rho: float
    n_fit: int = 0

    def _ab(self) -> tuple[float, float]:
        s = (1.0 - self.rho) / self.rho
        return self.p0 * s, (1.0 - self.p0) * s

    def p_value(self, k: np.ndarray, n: np.ndarray) -> np.ndarray:
        a, b = self._ab()
        k, n = np.asarray(k), np.asarray(n)
        return np.where(n > 0, betabinom.sf(k - 1, n, a, b), 1.0)

    def threshold(self, n: int, alpha: float) -> float:
        """Smallest count k with P(K >= k) <= alpha for a cluster of ``n`` points."""
        a, b = self._ab()
        ok = np.flatnonzero(_betabinom_tails(n, a, b)[1] <= alpha)
        return float(ok[0]) if len(ok) else float("inf")

    @classmethod
    def fit(
        cls,
        k: np.ndarray,
        n: np.ndarray,
        trim_p: float = 1e-3,
        iterations: int = 4,
        min_p0: float = 1e-3,
        min_rho: float = 1e-3,
    ) -> BetaBinomialNull:
        k, n = np.asarray(k, float), np.asarray(n, float)
        ok = n > 0
        k, n = k[ok], n[ok]
        null = cls(max(min_p0, 0.5 / max(n.sum(), 1.0)), 0.05, 0)
        if len(k) < 3:
            return null
        # robust start: the median rate; clusters far above it (under a loose rho) are left out of the fit
        f = k / n
        start = cls(float(np.clip(np.median(f), min_p0, 0.99)), 0.1, len(k))
        keep = start.p_value(k, n) > trim_p
        if keep.sum() < 3:
            keep = np.ones(len(k), bool)
        for _ in range(iterations):
            kk, nn = k[keep], n[keep]
            N, M = nn.sum(), len(nn)
            p0 = max((kk.sum() + 0.5) / (N + 1.0), min_p0)
            # Kleinman's moment estimator of the intra-cluster correlation
            s2 = np.sum(nn * (kk / nn - p0) ** 2) / max(M - 1, 1)
            denom = p0 * (1 - p0) * (N - np.sum(nn**2) / N) / max(M - 1, 1)
            rho = (s2 - p0 * (1 - p0)) / denom if denom > 0 else min_rho
            rho = float(np.clip(rho, min_rho, 0.99))
            null = cls(float(p0), rho, int(keep.sum()))
            new_keep = null.p_value(k, n) > trim_p
            if new_keep.sum() < 3 or np.array_equal(new_keep, keep):
                break
            keep = new_keep
        return null


def _betabinom_tails(n: int, a: float, b: float) -> tuple[np.ndarray, np.ndarray]:
    """P(K <= k) and P(K >= k) for every k in 0..n, from one pmf (scipy's cdf and sf sum the pmf anew for each k:
    O(n^2), 10 s of a 45-frame detect run). Each tail is summed from its own end, so small tails keep their
    precision."""
    pmf = betabinom.pmf(np.arange(n + 1), n, a, b)
    return np.minimum(np.cumsum(pmf), 1.0), np.minimum(np.cumsum(pmf[::-1])[::-1], 1.0)


@dataclass
class GapNull:
    """Scan gap of an object: ``k`` of the ``n`` target rays of its footprint and ring fall in the footprint,
    whose area share is ``p0``; clean: beta-binomial with mean share ``p0`` shifted by the odds ratio ``c``
    (rings reach into the sky or out of the field of view) and intra-object correlation ``rho``. Lower tail:
    a deleted object leaves too few rays in its footprint."""

    c: float = 1.0
    rho: float = 0.05
    n_fit: int = 0

    def _ab(self, p0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = np.clip(self.c * p0 / (1.0 - p0 + self.c * p0), 1e-6, 1 - 1e-6)
        s = (1.0 - self.rho) / self.rho
        return p * s, (1.0 - p) * s

    def p_value(self, k: np.ndarray, n: np.ndarray, p0: np.ndarray) -> np.ndarray:
        k, n, p0 = np.asarray(k), np.asarray(n), np.asarray(p0, float)
        ok = (n > 0) & np.isfinite(p0)
        a, b = self._ab(np.where(ok, p0, 0.5))
        return np.where(ok, betabinom.cdf(k, np.maximum(n, 1), a, b), 1.0)

    def expected(self, n: float, p0: float) -> float:
        """Mean footprint count of a clean object with ``n`` rays and area share ``p0``."""
        return float(n * self.c * p0 / (1.0 - p0 + self.c * p0))

    def threshold(self, n: int, p0: float, alpha: float) -> float:
        """Largest footprint count ``k`` with P(K <= k) <= alpha (-1: none)."""
        a, b = self._ab(np.asarray(p0))
        ok = np.flatnonzero(_betabinom_tails(n, float(a), float(b))[0] <= alpha)
        return float(ok[-1]) if len(ok) else -1.0

    @classmethod
    def fit(cls, k, n, p0, trim_p: float = 1e-3, iterations: int = 20, min_rho: float = 1e-3) -> GapNull:
        """Moments on the objects the current fit does not put in the lower tail at ``trim_p`` (deleted
        objects are there), from a loose start."""
        k, n, p0 = (np.asarray(x, float) for x in (k, n, p0))
        ok = (n > 1) & np.isfinite(p0)
        k, n, p0 = k[ok], n[ok], p0[ok]
        null = cls(1.0, 0.2, 0)
        if len(k) < 3:
            return cls(1.0, 0.2, len(k))
        keep = null.p_value(k, n, p0) > trim_p
        for _ in range(iterations):
            if keep.sum() < 3:
                break
            kk, nn, pp = k[keep], n[keep], p0[keep]
            odds = (kk.sum() + 0.5) / max((nn - kk).sum(), 1.0)
            c = float(np.clip(odds / ((nn * pp).sum() / (nn * (1 - pp)).sum()), 0.1, 10.0))
            pe = c * pp / (1 - pp + c * pp)
            num = np.sum((kk - nn * pe) ** 2 - nn * pe * (1 - pe))
            den = np.sum(nn * (nn - 1) * pe * (1 - pe))
            rho = float(np.clip(num / den if den > 0 else min_rho, min_rho, 0.99))
            null = cls(c, rho, int(keep.sum()))
            new_keep = null.p_value(k, n, p0) > trim_p
            if np.array_equal(new_keep, keep):
                break
            keep = new_keep
        return null


@dataclass
class NegBinomialNull:
    """``k ~ NegBinomial(mean, var)`` (``var >= 1.05 mean``), fitted by moments with trimming."""

    mean: float
    var: float
    n_fit: int = 0

    def _rp(self) -> tuple[float, float]:
        p = self.mean / self.var
        return self.mean * p / (1.0 - p), p

    def p_value(self, k: np.ndarray) -> np.ndarray:
        r, p = self._rp()
        return np.asarray(nbinom.sf(np.asarray(k) - 1, r, p), float)

    def threshold(self, alpha: float) -> float:
        r, p = self._rp()
        return float(nbinom.isf(alpha, r, p) + 1)

    @classmethod
    def fit(cls, k: np.ndarray, trim_p: float = 1e-3, iterations: int = 50, min_mean: float = 0.5) -> NegBinomialNull:
        """Forward search: moments of the lower half first, then of every count the current fit does not
        reject at ``trim_p``, until the kept set is stable. Robust while the clean counts are the majority
        and lie below the attacked ones (a benchmark with 40 % attacked frames made a median/MAD start keep
        100-point fake objects, whose counts then widened the fit until it could not see them)."""
        k = np.asarray(k, float)
        if len(k) < 3:
            return cls(max(min_mean, float(k.mean()) if len(k) else min_mean), 4.0 * max(min_mean, 1.0), len(k))
        keep = k <= np.median(k)
        null = cls(min_mean, 1.05 * min_mean, 0)
        for _ in range(iterations):
            m = max(float(k[keep].mean()), min_mean)
            v = max(float(k[keep].var(ddof=1)) if keep.sum() > 1 else m, 1.05 * m)
            null = cls(m, v, int(keep.sum()))
            new_keep = null.p_value(k) > trim_p
            if new_keep.sum() < 3 or np.array_equal(new_keep, keep):
                break
            keep = new_keep
        return null


@dataclass
class ScaledChi2Null:
    """``x ~ s * chi2(dof)``; ``s`` from the median of clean values (robust to a minority of attacks)."""

    scale: float
    dof: float = 1.0
    n_fit: int = 0

    def test(self, name: str, x: float, alpha: float) -> TestResult:
        if not np.isfinite(x):
            return TestResult(name, alpha=alpha)
        z = float(x) / self.scale
        p = float(chi2.sf(z, self.dof))
        return TestResult(name, z, self.dof, p, alpha, float(chi2.isf(alpha, self.dof)), p <= alpha)

    @classmethod
    def fit(cls, x: np.ndarray, dof: float = 1.0, min_scale: float = 1e-6) -> ScaledChi2Null:
        x = np.asarray(x, float)
        x = x[np.isfinite(x)]
        if len(x) < 3:
            return cls(1.0, dof, 0)
        return cls(max(float(np.median(x) / chi2.median(dof)), min_scale), dof, len(x))


def _rank_autocorrelation(x: np.ndarray, max_lag: int) -> np.ndarray:
    """``rho_0..rho_max_lag`` of the ranks of ``x`` (NaN: missing) over the pairs ``k`` apart that are both present
    (ranks: with heavy tails one outlier would set a moment correlation); NaN where fewer than 4 pairs."""
    ok = np.isfinite(x)
    r = np.zeros(len(x))
    r[ok] = rankdata(x[ok]) - (ok.sum() + 1) / 2.0
    var = float(np.mean(r[ok] ** 2)) if ok.any() else 0.0
    rho = np.full(max_lag + 1, np.nan)
    if var <= 0:
        return rho
    for k in range(max_lag + 1):
        both = ok[k:] & ok[: len(x) - k]
        if both.sum() >= 4:
            rho[k] = float(np.sum(r[k:] * r[: len(x) - k]) / both.sum() / var)
    return rho


def block_length(x: np.ndarray) -> float:
    """Mean block (in samples, >= 1) of a stationary bootstrap of the series ``x`` (NaN: missing) by the rule of
    Politis & White (2004, corrected by Patton, Politis & White 2009): ``(G^2 / g0^2)^(1/3) n^(1/3)`` with ``G`` and
    ``g0`` the flat-top-windowed sums of ``|k| rho_k`` and ``rho_k``, the window ``2 m`` lags long, ``m`` the
    first lag after which ``K = max(5, sqrt(log10 n))`` correlations in a row are below ``2 sqrt(log10 n / n)``;
    correlations of the ranks. At most ``3 sqrt(n)`` and a third of the series."""
    x = np.asarray(x, float)
    n = len(x)
    if np.isfinite(x).sum() < 8:
        return 1.0
    cap = min(3.0 * np.sqrt(n), n / 3.0)
    K = max(5, int(np.ceil(np.sqrt(np.log10(n)))))
    max_lag = min(n - 1, int(np.ceil(cap)) + K)
    rho = np.nan_to_num(_rank_autocorrelation(x, max_lag), nan=0.0)
    small = np.abs(rho[1:]) < 2.0 * np.sqrt(np.log10(n) / n)  # small[k - 1]: lag k
    m = next((k for k in range(len(small) - K + 1) if small[k : k + K].all()), len(small))
    M = min(2 * max(m, 1), max_lag)
    lag = np.arange(-M, M + 1)
    t = np.abs(lag) / M
    window = np.where(t <= 0.5, 1.0, np.where(t <= 1.0, 2.0 * (1.0 - t), 0.0))
    R = rho[np.abs(lag)]
    G = float(np.sum(window * np.abs(lag) * R))
    g0 = float(np.sum(window * R))
    if g0 <= 0:
        return 1.0
    return float(np.clip((G**2 / g0**2) ** (1.0 / 3.0) * n ** (1.0 / 3.0), 1.0, cap))


def stationary_bootstrap(n_in: int, n_out: int, mean_block: float, rng: np.random.Generator) -> np.ndarray:
    """Indices (``n_out``, into a series of ``n_in``) of Politis & Romano's stationary bootstrap: blocks of
    geometric length with mean ``mean_block`` from uniform random starts, wrapping around the end."""
    if n_in < 1 or n_out < 1:
        return np.zeros(0, int)
    start = rng.random(n_out) < 1.0 / max(float(mean_block), 1.0)
    start[0] = True
    first = np.flatnonzero(start)
    block = np.cumsum(start) - 1
    origin = rng.integers(0, n_in, len(first))
    return (origin[block] + np.arange(n_out) - first[block]) % n_in
