"""A posteriori scale of the time matches: are their residuals as small as their sigmas say?

A time match's sigma comes from the curvature of its similarity curve (:mod:`lidar_fg.guarantee.likelihood`),
scaled once by a constant fitted on one seed. On data nobody fitted it on, the matches can scatter more than
their sigmas claim (rooftop development seed 203: five accepted matches 112, 140, 22, 11 and -2 ms off the
truth with sigmas of 16-185 ms gave an offset 65 ms off with a 12 ms sigma). The classic remedy of least
squares is the variance factor of unit weight: the residuals' chi-square over its degrees of freedom. Here it
is the robust (Huber) version, so that the outliers the graph's kernel already discounts do not inflate it
twice, and it only ever inflates: with a few matches its estimate is noisy, and a sigma made smaller on that
noise would be a confident answer the data do not support.

Two estimators: :func:`variance_factor` (Huber, efficient) for the residuals of accepted matches about a fit,
:func:`mad_scale` (median absolute deviation, robust to half the sample being wrong) for the innovations of the
clock tracker's accepted matches.
"""

from __future__ import annotations

import numpy as np
from scipy.special import ndtr, ndtri


def _finite(z: np.ndarray) -> np.ndarray:
    z = np.asarray(z, dtype=np.float64)
    return z[np.isfinite(z)]


def huber_rho(z: np.ndarray, k: float) -> np.ndarray:
    """Huber's rho scaled as a chi-square: ``z^2`` inside ``|z| <= k``, ``2 k |z| - k^2`` outside."""
    a = np.abs(np.asarray(z, dtype=np.float64))
    return np.where(a <= k, a**2, 2 * k * a - k**2)


def expected_huber(k: float) -> float:
    """E[huber_rho(z, k)] for z ~ N(0, 1) (1 as k grows; 0.933 at k = 1.345)."""
    pdf = np.exp(-k**2 / 2.0) / np.sqrt(2 * np.pi)  # scipy.stats.norm's formulas, without importing scipy.stats
    return float(2 * ndtr(k) - 1 + 2 * k * pdf - 2 * k**2 * ndtr(-k))


def variance_factor(z: np.ndarray, n_params: int, k: float, iterations: int = 60) -> float:
    """Robust variance factor (>= 1) of whitened residuals ``z`` of a fit with ``n_params`` parameters: the
    ``s^2`` with ``sum rho(z / s) = E[rho] (n - n_params)`` (an M-estimate of scale with Huber's rho, consistent for
    Gaussian residuals of any scale; rho is unbounded, so a gross outlier still inflates it in proportion); 1 when
    that sum is already below its expectation at ``s = 1``, or when the residuals are too few to say
    (``n <= n_params``)."""
    z = _finite(z)
    dof = len(z) - n_params
    if dof < 1:
        return 1.0
    target = expected_huber(k) * dof
    s2 = 1.0
    for _ in range(iterations):  # fixed point s^2 <- s^2 sum rho(z / s) / target: monotone from s = 1
        ratio = float(np.sum(huber_rho(z / np.sqrt(s2), k))) / target
        if ratio <= 1.0 + 1e-9:
            break
        s2 *= ratio
    return s2


#: the MAD of a standard normal is this fraction of its sigma
MAD_NORMAL = float(ndtri(0.75))


def mad_scale(z: np.ndarray) -> float:
    """Scale (>= 1) of whitened innovations ``z`` from their median absolute value (consistent for Gaussian ``z``
    of any scale; up to half of them may be outliers); 1 without finite values."""
    z = _finite(z)
    if not len(z):
        return 1.0
    return max(1.0, float(np.median(np.abs(z))) / MAD_NORMAL)
