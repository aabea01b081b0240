"""Cramer-Rao lower bound (eq. 2-6) and the paper's analytic error approximations."""

import math
from typing import Optional

import numpy as np
from numpy.typing import ArrayLike

from uwb_relpose.core.layout import Layout
from uwb_relpose.core.model import ranges_and_jacobian
from uwb_relpose.kernels.checks import grid_stats
from uwb_relpose.kernels.covariance import pose_covariance
from uwb_relpose.kernels.linalg import UNOBSERVABLE_RCOND  # noqa: F401 (the test's threshold)
from uwb_relpose.kernels.linalg import yaw_basis
from uwb_relpose.kernels.rangemodel import fisher_information as _information

AXIS_NAMES = ('x', 'y', 'z', 'rot_x', 'rot_y', 'rot_z')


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


def _weights(layout: Layout, shape, sigma, mask) -> np.ndarray:
    """Return the weights 1/sigma (..., m, n), 0 where mask is False."""
    w = 1.0 / sigma_grid(sigma, shape)
    if mask is not None:
        w = w * np.asarray(mask, bool)
    return w


def fisher_information(layout: Layout, position, rotation, sigma,
                       mask: Optional[ArrayLike] = None) -> np.ndarray:
    """Return the FIM J^T Sigma^-1 J (..., 6, 6) at pose(s); mask (m, n) marks usable pairs."""
    _, jac = ranges_and_jacobian(layout.tags, layout.anchors, position, rotation)
    return _information(jac, _weights(layout, jac.shape[:-1], sigma, mask))


def _bound(layout, position, rotation, sigma, mask, prior_information, basis, names):
    """Return the CRLB (..., 6, 6) over a basis (None: 6-DOF); raise UnobservableError."""
    _, jac = ranges_and_jacobian(layout.tags, layout.anchors, position, rotation)
    lead = jac.shape[:-3]
    jk = jac.reshape((-1,) + jac.shape[-3:])
    sw = np.broadcast_to(_weights(layout, jac.shape[:-1], sigma, mask), jac.shape[:-1])
    sw = sw.reshape((-1,) + sw.shape[-2:])
    k = len(jk)
    prior = None if prior_information is None else \
        np.broadcast_to(np.asarray(prior_information, float), (k, 6, 6))
    b = None if basis is None else np.broadcast_to(basis, (k,) + basis.shape[-2:])
    crlb, _, bad, vecs, _, _, _ = pose_covariance(jk, sw, b, prior)
    if bad.any():
        kk = int(np.flatnonzero(bad.any(-1))[0])
        p = 6 if b is None else b.shape[-1]
        dirs = vecs[kk, :p, :p][:, bad[kk, :p]]
        raise UnobservableError((dirs if b is None else b[kk] @ dirs).T, names)
    return crlb.reshape(lead + (6, 6))


def crlb_covariance(layout: Layout, position, rotation, sigma,
                    mask: Optional[ArrayLike] = None,
                    prior_information: Optional[ArrayLike] = None) -> np.ndarray:
    """
    Return the 6x6 CRLB (J^T Sigma^-1 J + prior)^-1 at a pose (eq. 2-6), wire ordering.

    Batched poses ((K, 3), (K, 3, 3)) give (K, 6, 6). Raises UnobservableError (a ValueError
    naming the directions) for a singular FIM.
    """
    return _bound(layout, position, rotation, sigma, mask, prior_information, None, AXIS_NAMES)


def crlb_covariance_4dof(layout: Layout, position, rotation, sigma,
                         mask: Optional[ArrayLike] = None, up=None) -> np.ndarray:
    """
    Return the 4x4 CRLB on (x, y, z, yaw) with roll and pitch known (section III.C end).

    The yaw turns about `up`, the host's up axis in FG (+z by default; the host's gravity
    direction when the host is tilted), as the solver's 4-DOF mode does.
    """
    basis = yaw_basis([0.0, 0.0, 1.0] if up is None else up)[0]
    full = _bound(layout, position, rotation, sigma, mask, None, basis, AXIS_NAMES)
    return np.swapaxes(basis, -1, -2) @ full @ basis


def smallest_singular_value(layout: Layout, position, rotation,
                            mask: Optional[ArrayLike] = None):
    """
    Return s_6 of the unweighted Jacobian J (eq. 2-7); CRLB's largest eigen is sigma^2/s_6^2.

    Batched poses ((K, 3), (K, 3, 3)) give (K,) values, one per pose.
    """
    position = np.asarray(position, float)
    _, jac = ranges_and_jacobian(layout.tags, layout.anchors, position, rotation)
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
