"""
The range buffer's compiled pass: the usable ranges of an epoch and their stamps' figures.

uwb_relpose.tracking.epoch.RangeBuffer holds the latest range of every pair; taking an epoch
from it is this one pass (about a dozen numpy calls per epoch before).
"""

import math

from uwb_relpose.kernels.compile import jit


@jit()
def take(rng, stamp, fresh, any_young, oldest, fresh_only, out):
    """
    Write the usable ranges into out (NaN elsewhere) and clear fresh; return their figures.

    Usable: stored (finite), stamped at or after oldest (if any_young) and, with fresh_only,
    new since the last take. Returns (usable, stored, oldest usable stamp, newest usable
    stamp, sum of the usable stamps' offsets from the oldest).
    """
    m, n = rng.shape
    n_ok = stored = 0
    lo = hi = 0
    for i in range(m):
        for j in range(n):
            r = rng[i, j]
            ok = math.isfinite(r)
            stored += 1 if ok else 0
            ok = ok and any_young and stamp[i, j] >= oldest and (fresh[i, j] or not fresh_only)
            out[i, j] = r if ok else math.nan
            if ok:
                st = stamp[i, j]
                lo = st if n_ok == 0 or st < lo else lo
                hi = st if n_ok == 0 or st > hi else hi
                n_ok += 1
            fresh[i, j] = False
    total = 0
    for i in range(m):
        for j in range(n):
            if out[i, j] == out[i, j]:
                total += stamp[i, j] - lo
    return n_ok, stored, lo, hi, total
