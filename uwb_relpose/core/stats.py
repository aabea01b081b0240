"""
Chi-square quantiles, the one distribution the package tests against (NEES, fit costs).

Plain Python on purpose: scipy.stats costs an offline command 1.5 s of import and
scipy.special 0.4 s, for a function of two numbers. The regularised incomplete gamma P(a, x)
is its series below x = a + 1 and its complement's continued fraction above (Numerical
Recipes, section 6.2), both to double precision; the quantile inverts the smaller tail by
Newton's method on its logarithm, from the Wilson-Hilferty approximation, safeguarded by
bisection. test_stats checks it against scipy. And a running median over a window
(RunningMedian), for the Tracker's noise scale.
"""

from bisect import bisect_left, insort
from collections import deque
from functools import lru_cache
import math

import numpy as np

_EPS = 1e-15
_MAX_TERMS = 1000


def _gamma_regularized(a: float, x: float):
    """Return (P(a, x), Q(a, x) = 1 - P), each to double precision, for a > 0, x >= 0."""
    if x <= 0.0:
        return 0.0, 1.0
    log_front = a * math.log(x) - x - math.lgamma(a)
    if x < a + 1.0:
        term = total = 1.0 / a
        ap = a
        for _ in range(_MAX_TERMS):
            ap += 1.0
            term *= x / ap
            total += term
            if abs(term) < abs(total) * _EPS:
                break
        lower = total * math.exp(log_front)
        return lower, 1.0 - lower
    # The complement Q(a, x) by Lentz's continued fraction.
    tiny = 1e-300
    b = x + 1.0 - a
    c = 1.0 / tiny
    d = 1.0 / b
    h = d
    for i in range(1, _MAX_TERMS):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < _EPS:
            break
    upper = math.exp(log_front) * h
    return 1.0 - upper, upper


def _chi2_quantile(p: float, dof: float) -> float:
    """Return x with P(dof/2, x/2) = p (0 < p < 1, dof > 0)."""
    if not (0.0 < p < 1.0 and dof > 0.0):
        if p == 0.0:
            return 0.0
        if p == 1.0:
            return math.inf
        return math.nan
    a = 0.5 * dof
    lower_tail = p < 0.5
    target = math.log(p if lower_tail else 1.0 - p)
    # Start: Wilson-Hilferty, or for a small lower tail P(a, y) ~ y^a / Gamma(a + 1).
    z = math.sqrt(2.0) * _erfinv(2.0 * p - 1.0)
    c = 2.0 / (9.0 * dof)
    x = dof * max(1.0 - c + z * math.sqrt(c), 1e-3) ** 3
    if lower_tail:
        x = min(x, 2.0 * math.exp((target + math.lgamma(a + 1.0)) / a))
    # Newton on the log of the smaller tail (smooth and monotone in x), safeguarded by
    # bisection (geometric: the quantiles span decades) inside the bracket it keeps.
    lo, hi = 0.0, math.inf
    for _ in range(200):
        lower, upper = _gamma_regularized(a, 0.5 * x)
        tail = lower if lower_tail else upper
        f = math.log(tail) - target if tail > 0.0 else -math.inf
        if (f > 0.0) == lower_tail:
            hi = x
        else:
            lo = x
        log_pdf = (a - 1.0) * math.log(0.5 * x) - 0.5 * x - math.lgamma(a) - math.log(2.0)
        slope = math.exp(log_pdf) / tail if tail > 0.0 else math.inf
        new = x - f / (slope if lower_tail else -slope)
        if not lo < new < hi:
            new = math.sqrt(lo * hi) if lo > 0.0 and math.isfinite(hi) else \
                (0.5 * hi if math.isfinite(hi) else 2.0 * x)
        if abs(new - x) <= 1e-15 * x:
            return new
        x = new
    return x


def _erfinv(y: float) -> float:
    """Return erf^-1(y) for |y| < 1 (Giles' single-precision start, two Newton steps)."""
    w = -math.log((1.0 - y) * (1.0 + y))
    if w < 5.0:
        w -= 2.5
        p = 2.81022636e-08
        for c in (3.43273939e-07, -3.5233877e-06, -4.39150654e-06, 0.00021858087,
                  -0.00125372503, -0.00417768164, 0.246640727, 1.50140941):
            p = c + p * w
    else:
        w = math.sqrt(w) - 3.0
        p = -0.000200214257
        for c in (0.000100950558, 0.00134934322, -0.00367342844, 0.00573950773,
                  -0.0076224613, 0.00943887047, 1.00167406, 2.83297682):
            p = c + p * w
    x = p * y
    for _ in range(2):
        x -= (math.erf(x) - y) / (2.0 / math.sqrt(math.pi) * math.exp(-x * x))
    return x


def chi2_quantile(p, dof):
    """Return the p-quantile of chi-square(dof); p and dof broadcast like numpy arrays."""
    p, dof = np.broadcast_arrays(np.asarray(p, float), np.asarray(dof, float))
    out = np.array([_chi2_quantile(float(a), float(b)) for a, b in zip(p.ravel(), dof.ravel())])
    return out.reshape(p.shape) if p.ndim else float(out[0])


@lru_cache(maxsize=None)
def chi2_median(dof: int) -> float:
    """Return the chi-square median for dof degrees of freedom (cached: one call per epoch)."""
    return _chi2_quantile(0.5, float(dof))


@lru_cache(maxsize=None)
def chi2_limit(false_alarm: float, dof: int) -> float:
    """Return the chi-square(dof) quantile at 1 - false_alarm (cached: tests reuse a few)."""
    return _chi2_quantile(1.0 - false_alarm, float(dof))


def _noncentral_chi2_sf(x: float, dof: float, nc: float) -> float:
    """
    Return P(chi'^2(dof, nc) > x): a Poisson(nc / 2) mixture of chi-square(dof + 2k) tails.

    The tails Q(dof / 2 + k, x / 2) come by the upward recurrence Q(a + 1, y) = Q(a, y) +
    y^a e^-y / Gamma(a + 1) (positive terms: stable) from one incomplete gamma, summed to
    ten standard deviations of the Poisson weights past their mean.
    """
    if x <= 0.0:
        return 1.0
    half, a, y = 0.5 * nc, 0.5 * dof, 0.5 * x
    q = _gamma_regularized(a, y)[1]
    if half <= 0.0:
        return q
    log_half, log_y = math.log(half), math.log(y)
    log_w = -half                                    # log Poisson weight of k = 0
    total = 0.0
    for k in range(int(half + 10.0 * math.sqrt(half) + 10.0) + 1):
        total += math.exp(log_w) * q
        q += math.exp((a + k) * log_y - y - math.lgamma(a + k + 1.0))
        log_w += log_half - math.log(k + 1.0)
    return min(total, 1.0)


@lru_cache(maxsize=None)
def detectable_noncentrality(false_alarm: float, dof: int, power: float) -> float:
    """
    Return the noncentrality a chi-square(dof) test at false_alarm detects with `power`.

    The fit's test statistic under one faulty range is noncentral chi-square with
    noncentrality lambda = b^2 (1 - h) / sigma^2 (b the fault, h the range's leverage); the
    smallest fault the test detects with the given power is the one whose lambda is this
    (Baarda's minimal detectable bias; his classical power is 0.8). The tail grows with
    lambda: a bracket by doubling, then the Illinois variant of false position to 1e-12.
    """
    limit = chi2_limit(false_alarm, dof)

    def excess(lam):
        return _noncentral_chi2_sf(limit, dof, lam) - power

    lo, hi = 0.0, 8.0
    f_lo, f_hi = excess(lo), excess(hi)
    while f_hi < 0.0:
        lo, f_lo, hi = hi, f_hi, 2.0 * hi
        f_hi = excess(hi)
    side = 0
    for _ in range(100):
        mid = (lo * f_hi - hi * f_lo) / (f_hi - f_lo)
        f_mid = excess(mid)
        if abs(f_mid) < 1e-12 or hi - lo < 1e-12 * hi:
            return mid
        if f_mid < 0.0:
            lo, f_lo = mid, f_mid
            if side == -1:
                f_hi *= 0.5
            side = -1
        else:
            hi, f_hi = mid, f_mid
            if side == 1:
                f_lo *= 0.5
            side = 1
    return mid


class RunningMedian:
    """
    The median of the last `window` floats (np.median's value), kept as the values arrive.

    A sorted copy of the window is updated by bisection instead of sorted again every epoch;
    NaNs are counted apart (np.median of a window with one is NaN).
    """

    def __init__(self, window: int):
        self._values = deque(maxlen=max(int(window), 1))
        self._sorted = []
        self._nans = 0

    def append(self, value: float) -> None:
        """Add a value, dropping the oldest when the window is full."""
        if len(self._values) == self._values.maxlen:
            old = self._values[0]
            if old != old:
                self._nans -= 1
            else:
                del self._sorted[bisect_left(self._sorted, old)]
        self._values.append(value)
        if value != value:
            self._nans += 1
        else:
            insort(self._sorted, value)

    def __len__(self) -> int:
        return len(self._values)

    def __iter__(self):
        return iter(self._values)

    def median(self) -> float:
        """Return the median of the window (NaN if it holds a NaN or nothing)."""
        s = self._sorted
        if self._nans or not s:
            return math.nan
        half = len(s) // 2
        return float(s[half]) if len(s) % 2 else 0.5 * (s[half - 1] + s[half])
