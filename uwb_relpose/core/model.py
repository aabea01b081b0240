"""Range model d_ij = |t + C p_i - a_j| (eq. 2-3) and its Jacobian (eq. 2-7, 3-1, 3-12)."""

import numpy as np

from uwb_relpose.kernels import rangemodel


def tag_positions_in_host(tags: np.ndarray, position: np.ndarray, rotation: np.ndarray):
    """Return t + C p_i for all tags: (..., m, 3)."""
    return position[..., None, :] + np.einsum('...ab,mb->...ma', rotation, tags)


def predict_ranges(tags: np.ndarray, anchors: np.ndarray, position: np.ndarray,
                   rotation: np.ndarray) -> np.ndarray:
    """Return the noiseless ranges f(theta) as (..., m, n) (eq. 2-3, 2-4)."""
    host_tags = tag_positions_in_host(tags, np.asarray(position, float),
                                      np.asarray(rotation, float))
    diff = host_tags[..., :, None, :] - anchors
    return np.linalg.norm(diff, axis=-1)


def ranges_and_jacobian(tags: np.ndarray, anchors: np.ndarray, position: np.ndarray,
                        rotation: np.ndarray):
    """
    Return (f, J): ranges (..., m, n) and Jacobian (..., m, n, 6).

    Columns of J are [dt_x, dt_y, dt_z, dtheta_x, dtheta_y, dtheta_z] with the rotation error
    a left (host-frame) perturbation C = exp([dtheta]x) C_hat, as on the wire (doc/design.md).
    Row (i, j): [u_ij^T, (C p_i x u_ij)^T] with u_ij the unit vector of eq. 3-2; the rotation
    part is eq. 3-11/3-12 written for the left perturbation. The compiled
    kernels.rangemodel.range_row is the one implementation (the solver's LM and covariance
    use it too).
    """
    return rangemodel.ranges_and_jacobian(tags, anchors, position, rotation)
