"""Prior information on the relative pose (MAP): a pose prior and both robots' gravity."""

from dataclasses import dataclass

from typing import Optional

import numpy as np

from uwb_relpose.core import geometry


@dataclass
class Priors:
    """
    Prior information added to the range likelihood (MAP), arrays with leading K.

    pose: (mean position (K, 3), mean rotation (K, 3, 3), information (K, 6, 6)) on the error
    [t - t0, log(C C0^T)] (wire ordering, left rotation error). gravity: (up in FG (K, 3), up
    in FB (K, 3), 1/sigma (K,)) for the residual (C u_B - u_G) / sigma: both robots' gravity
    directions fix relative roll and pitch, not yaw.
    """

    pose: tuple = None
    gravity: tuple = None

    def select(self, idx) -> 'Priors':
        """Return the priors of the problems idx."""
        pick = (lambda tup: None if tup is None else tuple(a[idx] for a in tup))
        return Priors(pick(self.pose), pick(self.gravity))

    def information(self, rot: np.ndarray) -> np.ndarray:
        """Return the prior's information matrices, (K, 6, 6), at the given rotations."""
        return self.terms(np.zeros((len(rot), 3)), rot, cost_only=False, at_mean=True)[1]

    def terms(self, t, c, cost_only=False, at_mean=False):
        """Return (cost (K,), information (K, 6, 6), descent vector (K, 6)) at (t, c)."""
        k = len(t)
        cost = np.zeros(k)
        h = np.zeros((k, 6, 6))
        g = np.zeros((k, 6))
        if self.pose is not None:
            t0, c0, info = self.pose
            if not at_mean:
                e = np.concatenate([t - t0, geometry.so3_log(c @ np.swapaxes(c0, -1, -2))], -1)
                cost += np.einsum('ki,kij,kj->k', e, info, e)
                g -= np.einsum('kij,kj->ki', info, e)
            h += info
        if self.gravity is not None:
            up_g, up_b, w = self.gravity
            cu = np.einsum('kab,kb->ka', c, up_b)
            res = (cu - up_g) * w[:, None]
            jr = -geometry.skew(cu) * w[:, None, None]        # d res / d(left dtheta)
            if not at_mean:
                cost += np.sum(res * res, -1)
                g[:, 3:] -= np.einsum('kai,ka->ki', jr, res)
            h[:, 3:, 3:] += np.swapaxes(jr, 1, 2) @ jr
        return cost, h, g


def make_priors(k: int, prior: Optional[tuple] = None, gravity: Optional[tuple] = None):
    """Return Priors for K epochs from the public prior / gravity arguments (or None)."""
    if prior is None and gravity is None:
        return None
    pose = grav = None
    if prior is not None:
        try:
            pos, rot, cov = prior
            pos = np.broadcast_to(np.asarray(pos, float), (k, 3))
            rot = geometry.orthonormalize(np.broadcast_to(np.asarray(rot, float), (k, 3, 3)))
            cov = np.broadcast_to(np.asarray(cov, float), (k, 6, 6))
        except (TypeError, ValueError):
            raise ValueError('prior: must be (position (3,), rotation (3, 3), covariance '
                             '(6, 6)), batched with a leading K') from None
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(cov))):
            raise ValueError('prior: contains NaN or infinite values; give a large variance '
                             '(e.g. 1e12) for an unknown degree of freedom')
        vals, vecs = np.linalg.eigh(0.5 * (cov + np.swapaxes(cov, 1, 2)))
        if np.any(vals <= 0.0):
            raise ValueError('prior: covariance must be positive definite (large variance '
                             'for an unknown degree of freedom)')
        # Variances of 1e9 or more (m^2 or rad^2) carry no information: dropped exactly.
        inv = np.where(vals >= 1e9, 0.0, 1.0 / vals)
        pose = (pos.copy(), rot, np.einsum('kab,kb,kcb->kac', vecs, inv, vecs))
    if gravity is not None:
        try:
            up_g, up_b, sig = gravity
            up_g = np.broadcast_to(np.asarray(up_g, float), (k, 3))
            up_b = np.broadcast_to(np.asarray(up_b, float), (k, 3))
            sig = np.broadcast_to(np.asarray(sig, float), (k,))
        except (TypeError, ValueError):
            raise ValueError('gravity: must be (up in host frame (3,), up in tracked frame '
                             '(3,), sigma in rad)') from None
        ng, nb = np.linalg.norm(up_g, axis=-1), np.linalg.norm(up_b, axis=-1)
        if not (np.all(np.isfinite(ng)) and np.all(np.isfinite(nb))) or np.any(ng < 1e-9) \
                or np.any(nb < 1e-9):
            raise ValueError('gravity: up vectors must be finite and non-zero')
        if not np.all(np.isfinite(sig)) or np.any(sig <= 0.0):
            raise ValueError('gravity: sigma must be a positive angle in radians')
        grav = (up_g / ng[:, None], up_b / nb[:, None], 1.0 / sig)
    return Priors(pose, grav)
