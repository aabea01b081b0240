"""
One-pass input checks of the solver's arrays: ranges, starts, rotations and value grids.

Each is one compiled pass over an array instead of a dozen numpy calls: the solver checks
every epoch's inputs with them, so their cost is per epoch.
"""

import math

import numpy as np

from uwb_relpose.kernels.compile import jit, kernel_array


@jit()
def _rotation_checks(rot):
    """Return (smallest |det|, smallest det, largest |R R^T - I| entry) over K matrices."""
    min_abs, min_det, dev = np.inf, np.inf, 0.0
    for k in range(rot.shape[0]):
        r = rot[k]
        det = (r[0, 0] * (r[1, 1] * r[2, 2] - r[1, 2] * r[2, 1])
               - r[0, 1] * (r[1, 0] * r[2, 2] - r[1, 2] * r[2, 0])
               + r[0, 2] * (r[1, 0] * r[2, 1] - r[1, 1] * r[2, 0]))
        min_abs = min(min_abs, abs(det))
        min_det = min(min_det, det)
        for a in range(3):
            for b in range(3):
                g = r[a, 0] * r[b, 0] + r[a, 1] * r[b, 1] + r[a, 2] * r[b, 2]
                dev = max(dev, abs(g - (1.0 if a == b else 0.0)))
    return min_abs, min_det, dev


def rotation_checks(rot: np.ndarray):
    """
    Return (smallest |det|, smallest det, largest deviation of R R^T from I) of (K, 3, 3).

    One compiled pass instead of a dozen array calls: the solver checks every warm start and
    held tilt with it. rot must be finite.
    """
    return _rotation_checks(kernel_array(rot))


@jit()
def _start_checks(pos, rot):
    """Return (all finite, then _rotation_checks of rot) for starts pos (K, 3), rot (K, 3, 3)."""
    for k in range(pos.shape[0]):
        for a in range(3):
            if not math.isfinite(pos[k, a]):
                return False, 0.0, 0.0, 0.0
            for b in range(3):
                if not math.isfinite(rot[k, a, b]):
                    return False, 0.0, 0.0, 0.0
    min_abs, min_det, dev = _rotation_checks(rot)
    return True, min_abs, min_det, dev


def start_checks(pos: np.ndarray, rot: np.ndarray):
    """
    Return (finite, smallest |det|, smallest det, largest |R R^T - I| entry) of K starts.

    pos (K, 3), rot (K, 3, 3); the rotation figures are 0 where something is not finite.
    """
    return _start_checks(kernel_array(pos), kernel_array(rot))


@jit()
def _prepare_ranges(d, d0, sw, used):
    """
    Split ranges (K, m, n) into d0 (0 where NaN) and the mask sw (1 where present, else 0).

    used (K,) gets the present pairs per epoch. Returns (how many values are negative or
    infinite, the fewest present pairs of an epoch).
    """
    bad = 0
    fewest = d.shape[1] * d.shape[2]
    for k in range(d.shape[0]):
        count = 0
        for i in range(d.shape[1]):
            for j in range(d.shape[2]):
                x = d[k, i, j]
                if math.isnan(x):
                    d0[k, i, j] = 0.0
                    sw[k, i, j] = 0.0
                    continue
                if not (x >= 0.0 and x < math.inf):
                    bad += 1
                d0[k, i, j] = x
                sw[k, i, j] = 1.0
                count += 1
        used[k] = count
        fewest = min(fewest, count)
    return bad, fewest


def prepare_ranges(d: np.ndarray):
    """
    Return (bad, fewest, d0, sw, used) for K epochs of ranges d (K, m, n), NaN where missing.

    d0: the ranges with 0 where missing; sw: 1 where present, 0 where missing (the caller
    scales it to the weights 1/sigma); used
    (K,): present pairs per epoch; fewest: their minimum; bad: how many values are negative or
    infinite (the caller refuses those). One compiled pass over the ranges.
    """
    d = kernel_array(d)
    d0, sw, used = np.empty(d.shape), np.empty(d.shape), np.empty(d.shape[0], np.int64)
    bad, fewest = _prepare_ranges(d, d0, sw, used)
    return bad, fewest, d0, sw, used


@jit()
def _grid_stats(a):
    """Return (all finite, smallest, largest) of a 1-D array (0, 0 when empty)."""
    if a.size == 0:
        return True, 0.0, 0.0
    lo, hi = math.inf, -math.inf
    for x in a:
        if not math.isfinite(x):
            return False, 0.0, 0.0
        lo = min(lo, x)
        hi = max(hi, x)
    return True, lo, hi


def grid_stats(a) -> tuple:
    """Return (all finite, smallest, largest) of the values of an array (one compiled pass)."""
    return _grid_stats(kernel_array(np.ravel(a)))


@jit()
def _in_metres(res, sw, out):
    """Write res / sw into out where sw > 0, NaN elsewhere (normalised residuals to metres)."""
    flat_r, flat_w, flat_o = res.reshape(-1), sw.reshape(-1), out.reshape(-1)
    for i in range(flat_r.size):
        flat_o[i] = flat_r[i] / flat_w[i] if flat_w[i] > 0.0 else math.nan


def residuals_in_metres(res: np.ndarray, sw: np.ndarray) -> np.ndarray:
    """Return normalised residuals res (..., m, n) in metres: res / sw, NaN where sw is 0."""
    res, sw = kernel_array(res), kernel_array(sw)
    out = np.empty(res.shape)
    _in_metres(res, sw, out)
    return out


# The compiled functions the Python wrappers above call: what the cache must hold for this
# module (kernels.warmup checks them).
ENTRY_POINTS = {'rotation_checks': _rotation_checks, 'start_checks': _start_checks,
                'prepare_ranges': _prepare_ranges, 'grid_stats': _grid_stats,
                'in_metres': _in_metres}
