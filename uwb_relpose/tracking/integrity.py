"""
Single-range faults in one fit: each range's leverage, and the worst fault the test misses.

A fault b on range i shifts a least-squares fit by P g_i b / sigma_i^2 (g_i the range's
gradient, P the fit's inverse information) and leaves the residual b (1 - h_i), with
h_i = g_i P g_i^T / sigma_i^2 the range's leverage: a range the pose absorbs (h near 1)
shows little of its fault. The Tracker's gate and integrity test standardise residuals by
it (Baarda's w-test), and its protection figure is Baarda's external reliability: what the
smallest fault the integrity test detects does to the pose.
"""

import math
from typing import Optional, Tuple

import numpy as np

from uwb_relpose.core.layout import Layout
from uwb_relpose.core.model import ranges_and_jacobian
from uwb_relpose.core.solver import PoseResult
from uwb_relpose.core.stats import chi2_quantile, detectable_noncentrality

# A fault counts as detectable once the integrity test finds it with this probability,
# Baarda's classical 0.8; a pose is protected when no fault smaller than that moves it
# beyond the 3-sigma bound of its covariance: chi-square(6) at the two-sided 3-sigma
# probability 0.9973.
DETECTION_POWER = 0.8
NEES_3SIGMA = chi2_quantile(math.erf(3.0 / math.sqrt(2.0)), 6)      # 20.06


def range_shifts(layout: Layout, res: PoseResult, sigma: np.ndarray):
    """
    Return (shift (m, n, 6), leverage (m, n)) of every pair at the fit, or None without P.

    shift: the pose shift per metre of fault on that range (P g / sigma^2, with P the fit's
    inverse information, res.crlb); leverage h = shift . g.
    """
    bound = res.crlb
    if bound is None or not np.all(np.isfinite(bound)):
        return None
    _, jac = ranges_and_jacobian(layout.tags, layout.anchors, res.position, res.rotation)
    shift = (jac @ bound) / (sigma * sigma)[..., None]
    return shift, np.sum(shift * jac, axis=-1)


def undetected_fault(layout: Layout, res: PoseResult, sigma: np.ndarray,
                     test_var: np.ndarray, params: int,
                     false_alarm: float) -> Tuple[float, Optional[Tuple[int, int]]]:
    """
    Return (NEES, pair) of the worst single-range fault the integrity test would miss.

    For each range used: the smallest fault the chi-square test (its redundancy, at
    false_alarm) detects with probability DETECTION_POWER, b^2 = lambda var / (1 - h) with
    lambda the test's detectable noncentrality and var the range's variance in the test, and
    the NEES of the shift it causes in the published covariance. The largest over the
    ranges, and its (tag, anchor). inf with no spare range (no test), or where a range's
    fault would not show at all (h = 1); NaN without a bound or covariance.
    """
    used = np.isfinite(res.residuals).ravel()
    redundancy = int(np.count_nonzero(used)) - params
    if redundancy < 1:
        return math.inf, None
    shifts = range_shifts(layout, res, sigma)
    cov = res.covariance
    if shifts is None or cov is None or not np.isfinite(cov).all():
        return math.nan, None
    shift, lever = shifts[0].reshape(-1, 6), shifts[1].ravel()
    try:
        per_metre = np.sum((shift @ np.linalg.inv(cov)) * shift, axis=1)
    except np.linalg.LinAlgError:
        return math.nan, None
    lam = detectable_noncentrality(false_alarm, redundancy, DETECTION_POWER)
    blind = used & ~(lever < 1.0)
    if blind.any():
        k = int(np.argmax(blind))
        return math.inf, divmod(k, res.residuals.shape[1])
    # The missed fault's squared size times its NEES per square metre; -1 where not used.
    nees = np.where(used, lam * test_var.ravel() / np.where(used, 1.0 - lever, 1.0)
                    * np.maximum(per_metre, 0.0), -1.0)
    k = int(np.argmax(nees))
    return float(nees[k]), divmod(k, res.residuals.shape[1])


def worst_range(layout: Layout, res: PoseResult, sigma: np.ndarray, var: np.ndarray):
    """
    Return (i, j, |w|) of the fit's range with the largest standardised residual.

    w = r / sqrt(var (1 - h)), h the range's leverage (range_shifts; 0 without a bound), so
    that a range the pose absorbs (small residual, large leverage) is not missed. var: each
    range's error variance. The fit must use at least one range.
    """
    used = np.isfinite(res.residuals)
    shifts = range_shifts(layout, res, sigma)
    lever = 0.0 if shifts is None else shifts[1]
    w2 = np.where(used, res.residuals ** 2 / (var * np.maximum(1.0 - lever, 1e-12)), -1.0)
    i, j = np.unravel_index(int(np.argmax(w2)), w2.shape)
    return int(i), int(j), math.sqrt(max(float(w2[i, j]), 0.0))
