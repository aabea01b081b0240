"""
Rotation algebra and simplex geometry (numpy, vectorised over leading axes).

The SO(3) exponential and logarithm run in the compiled kernel (kernels.so3), which follows
scipy's Rotation route (quaternions) step for step: one call costs a microsecond instead of
scipy's tens, and the solver calls them on every epoch.
"""

from itertools import combinations
from typing import Optional

import numpy as np

from uwb_relpose.kernels import so3

_EPS = 1e-12


def skew(v: np.ndarray) -> np.ndarray:
    """Return the skew-symmetric matrix [v]x of vectors v (..., 3) as (..., 3, 3)."""
    v = np.asarray(v, dtype=float)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]
    return out


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """Return exp([phi]x) for rotation vectors phi (..., 3) (Rodrigues, compiled)."""
    return so3.so3_exp(phi)


def so3_log(rot: np.ndarray) -> np.ndarray:
    """Return the rotation vector phi (..., 3) with exp([phi]x) = rot, |phi| <= pi."""
    return so3.so3_log(rot)


def rotation_to_quaternion(rot: np.ndarray) -> np.ndarray:
    """
    Return unit quaternions (..., 4), (x, y, z, w) with w >= 0, of rotation matrices.

    Shepperd's method: the quaternion component of largest magnitude is taken from the
    diagonal (the best conditioned of the four square roots), the others from the
    off-diagonal sums and differences; a matrix that is not quite orthonormal gives the
    quaternion of a nearby rotation, normalised.
    """
    r = np.asarray(rot, dtype=float).reshape(-1, 3, 3)
    tr = r[:, 0, 0] + r[:, 1, 1] + r[:, 2, 2]
    cand = np.stack([r[:, 0, 0], r[:, 1, 1], r[:, 2, 2], tr], -1)
    choice = np.argmax(cand, -1)
    q = np.empty((len(r), 4))
    for c in range(4):
        k = choice == c
        if not k.any():
            continue
        m = r[k]
        if c == 3:
            v = np.stack([m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0],
                          m[:, 1, 0] - m[:, 0, 1], 1.0 + tr[k]], -1)
        else:
            i, j, h = c, (c + 1) % 3, (c + 2) % 3
            v = np.empty((len(m), 4))
            v[:, i] = 1.0 - tr[k] + 2.0 * m[:, i, i]
            v[:, j] = m[:, j, i] + m[:, i, j]
            v[:, h] = m[:, h, i] + m[:, i, h]
            v[:, 3] = m[:, h, j] - m[:, j, h]
        q[k] = v
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q *= np.where(q[:, 3:4] < 0.0, -1.0, 1.0)
    return q.reshape(np.shape(rot)[:-2] + (4,))


def quaternion_to_rotation(q: np.ndarray) -> np.ndarray:
    """Return rotation matrices (..., 3, 3) of quaternions (..., 4) in (x, y, z, w) order."""
    q = np.asarray(q, dtype=float)
    norm = np.linalg.norm(q, axis=-1)
    if not np.all(np.isfinite(norm)) or np.any(norm < 1e-9):
        raise ValueError('quaternion: must be finite and non-zero; send a unit (x, y, z, w)')
    x, y, z, w = np.moveaxis(q / norm[..., None], -1, 0)
    # Filled entry by entry: for one quaternion these are scalar operations, where nested
    # np.stack calls cost ten times the arithmetic.
    r = np.empty(np.shape(q)[:-1] + (3, 3))
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - z * w)
    r[..., 0, 2] = 2 * (x * z + y * w)
    r[..., 1, 0] = 2 * (x * y + z * w)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - x * w)
    r[..., 2, 0] = 2 * (x * z - y * w)
    r[..., 2, 1] = 2 * (y * z + x * w)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def align_vectors(a, b) -> np.ndarray:
    """Return the smallest rotation R (3, 3) with R a parallel to b (unit or not)."""
    a = np.asarray(a, float) / np.linalg.norm(a)
    b = np.asarray(b, float) / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(np.dot(a, b))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        # Opposite vectors: a half-turn about any axis perpendicular to a.
        perp = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        return so3_exp(np.pi * perp / np.linalg.norm(perp))
    return so3_exp(axis / s * np.arctan2(s, c))


def orthonormalize(rot: np.ndarray) -> np.ndarray:
    """Return the nearest proper rotation (polar decomposition) of 3x3 matrices (..., 3, 3)."""
    u, _, vt = np.linalg.svd(rot)
    det = np.linalg.det(u @ vt)
    d = np.ones(np.shape(rot)[:-1])
    d[..., 2] = det
    return (u * d[..., None, :]) @ vt


def medoid_direction(units: np.ndarray, slack: float = 0.0) -> int:
    """
    Return the index of the unit vector (rows of units) nearest the others (the medoid).

    The one whose summed angle to the rest is smallest, except that the last is kept unless
    its sum exceeds the smallest by more than slack (rad): of three or more, a single vector
    more than slack from the rest is never chosen.
    """
    angles = np.arccos(np.clip(units @ units.T, -1.0, 1.0)).sum(axis=1)
    best = int(np.argmin(angles))
    return len(angles) - 1 if angles[-1] <= angles[best] + slack else best


def rotation_error(rot_true: np.ndarray, rot_est: np.ndarray) -> np.ndarray:
    """Return the paper's orientation error |log(C^T C_hat)| in radians (eq. 4-2)."""
    rel = np.swapaxes(rot_true, -1, -2) @ rot_est
    return np.linalg.norm(so3_log(rel), axis=-1)


def kabsch(body: np.ndarray, host: np.ndarray, weights: Optional[np.ndarray] = None):
    """
    Return (t, C) minimising sum w |t + C body_i - host_i|^2 with C a proper rotation.

    body, host: (..., m, 3); weights (..., m) or None. Vectorised over leading axes.
    """
    body = np.asarray(body, dtype=float)
    host = np.asarray(host, dtype=float)
    if weights is None:
        weights = np.ones(body.shape[:-1])
    w = weights / np.sum(weights, axis=-1, keepdims=True)
    cb = np.einsum('...i,...ij->...j', w, body)
    ch = np.einsum('...i,...ij->...j', w, host)
    cov = np.einsum('...i,...ij,...ik->...jk', w, host - ch[..., None, :], body - cb[..., None, :])
    rot = so3.procrustes_rotations(cov)           # compiled (Horn's quaternion form)
    t = ch - np.einsum('...ij,...j->...i', rot, cb)
    return t, rot


def regular_triangle(edge: float, center=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Return the 3 vertices (3, 3) of a regular triangle of the given edge in the z=0 plane."""
    if not np.isfinite(edge) or edge <= 0.0:
        raise ValueError(f'edge: must be a positive length in metres, got {edge!r}')
    r = edge / np.sqrt(3.0)  # circumradius
    ang = np.deg2rad([90.0, 210.0, 330.0])
    pts = np.stack([r * np.cos(ang), r * np.sin(ang), np.zeros(3)], axis=-1)
    return pts + np.asarray(center, dtype=float)


def regular_tetrahedron(edge: float, center=(0.0, 0.0, 0.0)) -> np.ndarray:
    """
    Return the 4 vertices (4, 3) of a regular tetrahedron: a z=0 base triangle and an apex.

    The base lies in the plane z = 0 centred on the xy origin (so the host's anchors sit on its
    deck) and the apex is above it at the tetrahedron's altitude edge*sqrt(2/3).
    """
    base = regular_triangle(edge)
    apex = np.array([[0.0, 0.0, edge * np.sqrt(2.0 / 3.0)]])
    return np.vstack([base, apex]) + np.asarray(center, dtype=float)


def triangle_circumradius(edge: float) -> float:
    """Return the circumradius of a regular triangle of the given edge."""
    return edge / np.sqrt(3.0)


def tetrahedron_circumradius(edge: float) -> float:
    """Return the circumradius of a regular tetrahedron of the given edge."""
    return edge * np.sqrt(3.0 / 8.0)


def triangle_altitudes(points: np.ndarray) -> np.ndarray:
    """Return h_i, the distance of vertex i to the line of the other two (paper Fig. 4)."""
    p = np.asarray(points, dtype=float)
    out = np.empty(3)
    for i in range(3):
        a, b = p[(i + 1) % 3], p[(i + 2) % 3]
        ab = b - a
        out[i] = np.linalg.norm(np.cross(p[i] - a, ab)) / max(np.linalg.norm(ab), _EPS)
    return out


def tetrahedron_altitudes(points: np.ndarray) -> np.ndarray:
    """Return h_i, the distance of vertex i to the plane of the other three (paper appendix)."""
    p = np.asarray(points, dtype=float)
    out = np.empty(4)
    for i in range(4):
        a, b, c = (p[k] for k in range(4) if k != i)
        n = np.cross(b - a, c - a)
        out[i] = abs(np.dot(p[i] - a, n)) / max(np.linalg.norm(n), _EPS)
    return out


def shortest_altitude(points: np.ndarray, k: Optional[int] = None) -> float:
    """
    Return the shortest altitude of the best k-simplex in a point set (paper section III).

    k = 3: triangle altitudes (h_1 of the tags); k = 4: tetrahedron altitudes (z_a of the
    anchors); default: 4 if there are at least 4 points, else 3. For exactly k points this is
    the paper's shortest altitude; with more points it is the largest shortest-altitude over all
    k-point subsets (the best-conditioned simplex the layout contains), so adding a point never
    lowers it.
    """
    p = np.asarray(points, dtype=float)
    if k is None:
        k = 4 if len(p) >= 4 else 3
    return shortest_altitude_of_order(p, k)


def shortest_altitude_of_order(points: np.ndarray, k: int) -> float:
    """Return the largest shortest altitude over all k-point subsets (k=3 triangle, 4 tetra)."""
    p = np.asarray(points, dtype=float)
    if len(p) < k:
        return 0.0
    fn = triangle_altitudes if k == 3 else tetrahedron_altitudes
    return float(max(fn(p[list(idx)]).min() for idx in combinations(range(len(p)), k)))


def planar_thickness(points: np.ndarray) -> tuple:
    """Return (thickness, normal, centroid): the point set's extent along its thinnest axis."""
    p = np.asarray(points, dtype=float)
    c = p.mean(axis=0)
    _, _, vt = np.linalg.svd(p - c)
    normal = vt[-1]
    proj = (p - c) @ normal
    return float(proj.max() - proj.min()), normal, c


def linear_thickness(points: np.ndarray) -> float:
    """Return the largest distance of a point to the best-fit line of the set (0 if collinear)."""
    p = np.asarray(points, dtype=float)
    c = p.mean(axis=0)
    _, _, vt = np.linalg.svd(p - c)
    axis = vt[0]
    q = p - c
    return float(np.max(np.linalg.norm(q - np.outer(q @ axis, axis), axis=1)))
