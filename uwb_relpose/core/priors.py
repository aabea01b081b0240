"""Prior information on the relative pose (MAP): a pose prior and both robots' gravity."""

from dataclasses import dataclass
from typing import Optional

import numpy as np

from uwb_relpose.core import geometry
from uwb_relpose.kernels.rangemodel import prior_information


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
        return prior_information(rot, None if self.pose is None else self.pose[2],
                                 self.gravity)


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
