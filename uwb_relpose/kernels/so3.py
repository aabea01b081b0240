"""
SO(3) in the kernels: exp and log of rotation vectors, and the Kabsch (Procrustes) rotation.

exp and log follow scipy's Rotation route through unit quaternions (from_rotvec / as_rotvec,
with the same Taylor series near zero), so they agree with it to rounding; exp(-phi) is
exp(phi)^T to the bit. The Python wrappers are what uwb_relpose.core.geometry exposes.
"""

import math

import numpy as np

from uwb_relpose.kernels.compile import jit, kernel_array
from uwb_relpose.kernels.eigen import eigh_into


@jit()
def exp_left(phi, c, out):
    """Write exp([phi]x) @ c into out (the quaternion route of scipy's from_rotvec)."""
    angle = math.sqrt(phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2])
    if angle <= 1e-3:     # Taylor series of sin(a/2)/a, as scipy: exact to rounding there
        a2 = angle * angle
        scale = 0.5 - a2 / 48.0 + a2 * a2 / 3840.0
    else:
        scale = math.sin(0.5 * angle) / angle
    x, y, z, w = scale * phi[0], scale * phi[1], scale * phi[2], math.cos(0.5 * angle)
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    e00, e01, e02 = x2 - y2 - z2 + w2, 2.0 * (xy - zw), 2.0 * (xz + yw)
    e10, e11, e12 = 2.0 * (xy + zw), -x2 + y2 - z2 + w2, 2.0 * (yz - xw)
    e20, e21, e22 = 2.0 * (xz - yw), 2.0 * (yz + xw), -x2 - y2 + z2 + w2
    for b in range(3):
        c0, c1, c2 = c[0, b], c[1, b], c[2, b]
        out[0, b] = e00 * c0 + e01 * c1 + e02 * c2
        out[1, b] = e10 * c0 + e11 * c1 + e12 * c2
        out[2, b] = e20 * c0 + e21 * c1 + e22 * c2


@jit()
def log(m, out):
    """Write the rotation vector of m into out (|phi| <= pi, scipy's from_matrix/as_rotvec)."""
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    # The largest of (m00, m11, m22, trace), first one on ties (numpy's argmax, as scipy).
    choice, best = 0, m[0, 0]
    if m[1, 1] > best:
        choice, best = 1, m[1, 1]
    if m[2, 2] > best:
        choice, best = 2, m[2, 2]
    if tr > best:
        choice = 3
    if choice == 0:
        x, y, z = 1.0 - tr + 2.0 * m[0, 0], m[1, 0] + m[0, 1], m[2, 0] + m[0, 2]
        w = m[2, 1] - m[1, 2]
    elif choice == 1:
        x, y, z = m[0, 1] + m[1, 0], 1.0 - tr + 2.0 * m[1, 1], m[2, 1] + m[1, 2]
        w = m[0, 2] - m[2, 0]
    elif choice == 2:
        x, y, z = m[0, 2] + m[2, 0], m[1, 2] + m[2, 1], 1.0 - tr + 2.0 * m[2, 2]
        w = m[1, 0] - m[0, 1]
    else:
        x, y, z = m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]
        w = 1.0 + tr
    nq = math.sqrt(x * x + y * y + z * z + w * w)
    if w < 0.0:
        nq = -nq
    x, y, z, w = x / nq, y / nq, z / nq, w / nq
    angle = 2.0 * math.atan2(math.sqrt(x * x + y * y + z * z), w)
    if angle <= 1e-3:
        a2 = angle * angle
        scale = 2.0 + a2 / 12.0 + 7.0 * a2 * a2 / 2880.0
    else:
        scale = angle / math.sin(0.5 * angle)
    out[0], out[1], out[2] = scale * x, scale * y, scale * z


@jit()
def times_transpose(r, r0, out):
    """Write r r0^T (3x3) into out: the left rotation offset of r from r0, before its log."""
    for a in range(3):
        for c in range(3):
            out[a, c] = r[a, 0] * r0[c, 0] + r[a, 1] * r0[c, 1] + r[a, 2] * r0[c, 2]


@jit()
def _exp_batch(phi, out):
    """Write exp([phi_k]x) into out[k] for (N, 3) rotation vectors."""
    eye = np.eye(3)
    for k in range(phi.shape[0]):
        exp_left(phi[k], eye, out[k])


@jit()
def _log_batch(rot, out):
    """Write the rotation vector of rot[k] into out[k] for (N, 3, 3) matrices."""
    for k in range(rot.shape[0]):
        log(rot[k], out[k])


@jit()
def _procrustes_batch(cov, out):
    """
    Write the proper rotation R maximising tr(R^T cov_k) into out[k] for (N, 3, 3) cov.

    Horn's closed form: R's unit quaternion is the top eigenvector of a symmetric 4x4 matrix
    of cov's entries (one small eigen-decomposition instead of an SVD and a determinant; the
    same rotation, which is unique where the top eigenvalue is simple).
    """
    nm, vecs = np.empty((4, 4)), np.empty((4, 4))
    vals, scratch = np.empty(4), np.empty(4)
    for k in range(cov.shape[0]):
        # S = cov^T: body coordinates first, host second.
        sxx, sxy, sxz = cov[k, 0, 0], cov[k, 1, 0], cov[k, 2, 0]
        syx, syy, syz = cov[k, 0, 1], cov[k, 1, 1], cov[k, 2, 1]
        szx, szy, szz = cov[k, 0, 2], cov[k, 1, 2], cov[k, 2, 2]
        nm[0, 0], nm[0, 1], nm[0, 2], nm[0, 3] = sxx + syy + szz, syz - szy, szx - sxz, sxy - syx
        nm[1, 1], nm[1, 2], nm[1, 3] = sxx - syy - szz, sxy + syx, szx + sxz
        nm[2, 2], nm[2, 3] = -sxx + syy - szz, syz + szy
        nm[3, 3] = -sxx - syy + szz
        for a in range(4):
            for b in range(a):
                nm[a, b] = nm[b, a]
        eigh_into(nm, 4, vals, scratch, vecs)
        w, x, y, z = vecs[0, 3], vecs[1, 3], vecs[2, 3], vecs[3, 3]
        nq = w * w + x * x + y * y + z * z
        s = 2.0 / nq if nq > 0.0 else 0.0
        out[k, 0, 0] = 1.0 - s * (y * y + z * z)
        out[k, 0, 1] = s * (x * y - w * z)
        out[k, 0, 2] = s * (x * z + w * y)
        out[k, 1, 0] = s * (x * y + w * z)
        out[k, 1, 1] = 1.0 - s * (x * x + z * z)
        out[k, 1, 2] = s * (y * z - w * x)
        out[k, 2, 0] = s * (x * z - w * y)
        out[k, 2, 1] = s * (y * z + w * x)
        out[k, 2, 2] = 1.0 - s * (x * x + y * y)


def procrustes_rotations(cov) -> np.ndarray:
    """
    Return the proper rotations (..., 3, 3) maximising tr(R^T cov) for (..., 3, 3) cov.

    cov = sum w (host - host centroid)(body - body centroid)^T: R takes body to host (Kabsch).
    cov must be finite.
    """
    cov = np.asarray(cov, dtype=float)
    out = np.empty(cov.shape)
    _procrustes_batch(kernel_array(cov.reshape(-1, 3, 3)), out.reshape(-1, 3, 3))
    return out


def so3_exp(phi) -> np.ndarray:
    """Return exp([phi]x) (..., 3, 3) for rotation vectors (..., 3), compiled (scipy's route)."""
    phi = np.asarray(phi, dtype=float)
    out = np.empty(phi.shape[:-1] + (3, 3))
    _exp_batch(kernel_array(phi.reshape(-1, 3)), out.reshape(-1, 3, 3))
    return out


def so3_log(rot) -> np.ndarray:
    """Return rotation vectors (..., 3), |phi| <= pi, of matrices (..., 3, 3), compiled."""
    rot = np.asarray(rot, dtype=float)
    out = np.empty(rot.shape[:-2] + (3,))
    _log_batch(kernel_array(rot.reshape(-1, 3, 3)), out.reshape(-1, 3))
    return out


# The compiled functions the Python wrappers above call: what the cache must hold for this
# module (kernels.warmup checks them).
ENTRY_POINTS = {'exp': _exp_batch, 'log': _log_batch, 'procrustes': _procrustes_batch}
