"""Cramer-Rao lower bound (eq. 2-6) and the paper's analytic error approximations."""

import math
from typing import Optional

import numpy as np
from numpy.typing import ArrayLike

from uwb_relpose.core.layout import Layout
from uwb_relpose.core.model import ranges_and_jacobian
from uwb_relpose.kernels.lm import grid_stats

AXIS_NAMES = ('x', 'y', 'z', 'rot_x', 'rot_y', 'rot_z')
# An FIM eigenvalue below this fraction of the largest is numerically zero: inverting it would
# amplify rounding noise of about 1e-16 relative into the covariance.
UNOBSERVABLE_RCOND = 1e-10


class UnobservableError(ValueError):
    """The Fisher information is singular: some pose direction is not determined by the ranges."""

    def __init__(self, directions: np.ndarray, names=AXIS_NAMES):
        self.directions = np.atleast_2d(directions)
        text = '; '.join(describe_direction(d, names) for d in self.directions)
        super().__init__(f'pose: unobservable direction(s) {text}; add tags/anchors off the '
                         'degenerate line/plane, add ranges, or supply a prior for them')


def describe_direction(vec: np.ndarray, names=AXIS_NAMES) -> str:
    """Return a short text for a unit direction in state space, e.g. '0.71 x + 0.71 rot_z'."""
    vals = [float(v) for v in vec] if type(vec) is list else np.asarray(vec, float).tolist()
    big = vals[0]
    for v in vals:
        if v != v:
            return '()'                            # NaN: no direction to name
        if abs(v) > abs(big):
            big = v                                # the first of the largest, as np.argmax
    sign = (big > 0.0) - (big < 0.0)
    parts = [f'{v * sign:+.2f} {n}' for v, n in zip(vals, names) if abs(v) >= 0.05]
    return '(' + ' '.join(parts).lstrip('+') + ')'


def broadcast_grid(a: np.ndarray, shape: tuple) -> np.ndarray:
    """
    Return the float array a broadcast to shape (a ValueError if it does not broadcast).

    One epoch's grid for one epoch (the common call) is a reshaped view, without the cost of
    np.broadcast_to.
    """
    if a.shape == shape[len(shape) - a.ndim:] and a.size == math.prod(shape):
        return a.reshape(shape)
    return np.broadcast_to(a, shape)


def sigma_grid(sigma, shape) -> np.ndarray:
    """Return sigma broadcast to `shape`, refusing non-positive or non-finite values."""
    s = np.asarray(sigma, dtype=float)
    try:
        s = broadcast_grid(s, shape)
    except ValueError:
        raise ValueError(f'sigma: must be a scalar or shaped {shape[-2:]} (tags x anchors), got '
                         f'shape {np.shape(sigma)}') from None
    finite, lowest, _ = grid_stats(s)
    if not finite or lowest <= 0.0:
        raise ValueError('sigma: must be positive and finite (metres); use NaN in ranges, not '
                         'in sigma, to mark a missing pair')
    return s


def fisher_information(layout: Layout, position, rotation, sigma,
                       mask: Optional[ArrayLike] = None) -> np.ndarray:
    """Return the FIM J^T Sigma^-1 J (..., 6, 6) at pose(s); mask (m, n) marks usable pairs."""
    position = np.asarray(position, float)
    rotation = np.asarray(rotation, float)
    _, jac = ranges_and_jacobian(layout.tags, layout.anchors, position, rotation)
    w = 1.0 / sigma_grid(sigma, jac.shape[:-1]) ** 2
    if mask is not None:
        w = w * np.asarray(mask, bool)
    jw = jac * w[..., None]
    return np.einsum('...mni,...mnj->...ij', jw, jac)


def invert_information(info: np.ndarray, names=AXIS_NAMES) -> np.ndarray:
    """Return info^-1 for one FIM; raise UnobservableError instead of inverting a singular one."""
    vals, vecs = np.linalg.eigh(info)      # reads one triangle: symmetric by construction
    bad = vals <= UNOBSERVABLE_RCOND * max(vals[-1], 0.0)
    if bad.all() or not np.all(np.isfinite(vals)):
        raise UnobservableError(np.eye(len(vals)), names)
    if bad.any():
        raise UnobservableError(vecs[:, bad].T, names)
    return (vecs / vals) @ vecs.T


def crlb_covariance(layout: Layout, position, rotation, sigma,
                    mask: Optional[ArrayLike] = None,
                    prior_information: Optional[ArrayLike] = None) -> np.ndarray:
    """
    Return the 6x6 CRLB (J^T Sigma^-1 J + prior)^-1 at a pose (eq. 2-6), wire ordering.

    Raises UnobservableError (a ValueError naming the directions) for a singular FIM.
    """
    info = fisher_information(layout, position, rotation, sigma, mask)
    if prior_information is not None:
        info = info + np.asarray(prior_information, float)
    if info.ndim == 3:
        return np.stack([invert_information(i) for i in info])
    return invert_information(info)


def crlb_covariance_4dof(layout: Layout, position, rotation, sigma,
                         mask: Optional[ArrayLike] = None) -> np.ndarray:
    """Return the 4x4 CRLB on (x, y, z, yaw) with roll and pitch known (section III.C end)."""
    info = fisher_information(layout, position, rotation, sigma, mask)
    sel = [0, 1, 2, 5]
    return invert_information(info[np.ix_(sel, sel)], tuple(AXIS_NAMES[i] for i in sel))


def smallest_singular_value(layout: Layout, position, rotation,
                            mask: Optional[ArrayLike] = None):
    """
    Return s_6 of the unweighted Jacobian J (eq. 2-7); CRLB's largest eigen is sigma^2/s_6^2.

    Batched poses ((K, 3), (K, 3, 3)) give (K,) values, one per pose.
    """
    position = np.asarray(position, float)
    _, jac = ranges_and_jacobian(layout.tags, layout.anchors, position,
                                 np.asarray(rotation, float))
    rows = jac.reshape(position.shape[:-1] + (-1, 6))
    if mask is not None:
        rows = rows[..., np.asarray(mask, bool).ravel(), :]
    s6 = np.linalg.svd(rows, compute_uv=False)[..., -1]
    return float(s6) if s6.ndim == 0 else s6


def position_error_approx(sigma: float, distance, anchor_altitude: float):
    """Return Remark 1's worst-axis position std 2 sigma d / (3 z_a) (s_6 ~ 3 z_a / (2 d))."""
    return 2.0 * sigma * np.asarray(distance, float) / (3.0 * anchor_altitude)


def orientation_error_approx(sigma: float, distance, anchor_altitude: float,
                             tag_altitude: float):
    """Return Remark 3's worst-axis rotation std 2 sigma d / (sqrt(3) z_a h_1) in radians."""
    return (2.0 * sigma * np.asarray(distance, float)
            / (np.sqrt(3.0) * anchor_altitude * tag_altitude))


def crlb_errors(cov: np.ndarray):
    """Return (sqrt(trace) of the position block, same for the rotation block) of CRLB(s)."""
    cov = np.asarray(cov, float)
    pos = np.sqrt(np.trace(cov[..., :3, :3], axis1=-2, axis2=-1))
    rot = np.sqrt(np.trace(cov[..., 3:, 3:], axis1=-2, axis2=-1))
    return pos, rot
