"""
Start hypotheses of the uninformed solve: multilateration, alignment, turned and mirrored.

Closed forms only (no iteration): per-tag multilateration and its mirror about the anchors'
flattest direction, Kabsch (6-DOF) or yaw-only (4-DOF) alignment of the tags to those points,
the tag plane turned over, the mirror image of a pose about the anchors' plane, and the
helpers for a yaw about the host's up axis.
"""

from typing import Optional

import numpy as np

from uwb_relpose.core import geometry
from uwb_relpose.core.layout import Layout
from uwb_relpose.kernels.lm import FREE_6DOF


# A tag needs ranges to three anchors to be multilaterated (placed up to its mirror image).
PLACED_RANGES = 3


def partial_epochs(w: np.ndarray) -> np.ndarray:
    """Return (K,) True where a tag has too few ranges (w (K, m, n) > 0) to be placed."""
    return ((w > 0).sum(-1) < PLACED_RANGES).any(-1)


def multilaterate(anchors: np.ndarray, d: np.ndarray, w: np.ndarray):
    """
    Return per-tag positions in FG from ranges to the anchors (section III.C, eq. 2-8 start).

    d, w: (K, m, n) ranges and weights (0 where missing). Linear closed form on
    |y|^2 - 2 b_j.y + |b_j|^2 = d_j^2 about the weighted anchor centroid. Returns
    (points (K, m, 3), mirror (K, m, 3), ok (K, m)): `mirror` is the solution reflected about the
    anchors' weakest direction (the plane of coplanar anchors), the twin that the ranges may not
    tell apart; ok is False for a tag with fewer than 3 ranges.
    """
    wsum = w.sum(-1)
    ok = (w > 0).sum(-1) >= PLACED_RANGES
    wn = w / np.maximum(wsum, 1e-300)[..., None]
    centroid = np.einsum('kmn,na->kma', wn, anchors)
    b = anchors - centroid[..., None, :]                            # (K, m, n, 3)
    b2 = np.einsum('kmna,kmna->kmn', b, b)
    rho2 = np.einsum('kmn,kmn->km', wn, d * d - b2)
    rhs = d * d - b2 - rho2[..., None]                               # = -2 b_j . y
    bw = b * wn[..., None]
    normal = np.einsum('kmna,kmnb->kmab', bw, b)                     # B^T W B
    vals, vecs = np.linalg.eigh(normal)
    proj = np.einsum('kmna,kmn->kma', bw, -0.5 * rhs)               # B^T W g
    coef = np.einsum('kmab,kma->kmb', vecs, proj)
    # Directions the anchors do not span (coplanar anchors) come from the sphere |y| = rho.
    strong = vals > 1e-6 * vals[..., -1:]
    coef = np.where(strong, coef / np.where(strong, vals, 1.0), 0.0)
    y_in = np.einsum('kmab,kmb->kma', vecs, coef)
    weak_dir = vecs[..., 0]                                          # weakest eigenvector
    along_ls = np.einsum('kma,kma->km', y_in, weak_dir)
    y_perp = y_in - along_ls[..., None] * weak_dir
    out = np.sqrt(np.maximum(rho2 - np.einsum('kma,kma->km', y_perp, y_perp), 0.0))
    along = np.where(strong[..., 0], along_ls, out)
    point = centroid + y_perp + along[..., None] * weak_dir
    mirror = centroid + y_perp - along[..., None] * weak_dir
    return point, mirror, ok


def _tag_plane_turn(layout: Layout) -> np.ndarray:
    """
    Return the half-turn about an in-plane axis through the tag centroid (tags turned over).

    The axis is taken from the tag farthest from the centroid's normal line, so a tag that sits
    on the centroid (a cross with its centre tag listed first) cannot make it vanish.
    """
    _, normal, cen = geometry.planar_thickness(layout.tags)
    axes = np.cross(normal, layout.tags - cen)
    norms = np.linalg.norm(axes, axis=-1)
    j = int(np.argmax(norms))
    if norms[j] < 1e-12:
        return np.eye(3)
    return geometry.so3_exp(np.pi * axes[j] / norms[j])


def kabsch_starts(layout: Layout, d: np.ndarray, w: np.ndarray, free, tilt: np.ndarray,
                  level: Optional[np.ndarray] = None):
    """
    Return start hypotheses (K, S, 3), (K, S, 3, 3) from multilateration + alignment.

    Order: the multilateration start, its mirror twin about the anchors' flattest direction,
    then both again with the tag plane turned over (6-DOF) or the yaw turned by pi (4-DOF);
    in 6-DOF, where a tag has too few ranges to be multilaterated, those four turned by a
    quarter, a half and three quarters about the line through the two best-ranged tags
    (quarter_turn_starts).
    level: (K, 3, 3) rotations taking the host's up axis to +z (4-DOF yaw axis; None = +z).
    """
    point, mirror, ok = multilaterate(layout.anchors, d, w)
    wt = ok.astype(float) + 1e-9
    starts_t, starts_c = [], []
    for host in (point, mirror):
        if len(free) == 6:
            t, c = geometry.kabsch(layout.tags, host, wt)
        else:
            t, c = _yaw_align(layout.tags, host, wt, tilt, level)
        starts_t.append(t)
        starts_c.append(c)
    cen = layout.tags.mean(0)
    if len(free) == 6:
        # The tag triangle seen from its other side: the start a noisy multilateration misses.
        turn = layout._once('tag_plane_turn', lambda: _tag_plane_turn(layout))
        for t, c in list(zip(starts_t, starts_c)):
            c2 = c @ turn
            starts_t.append(t + (c - c2) @ cen)
            starts_c.append(c2)
        partial = ~ok.all(-1)
        if partial.any():
            t_s, c_s = quarter_turn_starts(layout, np.stack(starts_t, 1), np.stack(starts_c, 1),
                                           w, partial)
            starts_t.extend(np.moveaxis(t_s, 1, 0))
            starts_c.extend(np.moveaxis(c_s, 1, 0))
    else:
        half = _yaw_rotation(np.full(len(d), np.pi), level)
        for t, c in list(zip(starts_t, starts_c)):
            c2 = half @ c
            starts_t.append(t + (c - c2) @ cen)
            starts_c.append(c2)
    return np.stack(starts_t, 1), np.stack(starts_c, 1)


def quarter_turn_starts(layout: Layout, t: np.ndarray, c: np.ndarray, w: np.ndarray,
                        partial: np.ndarray):
    """
    Return more starts (K, 3 S, 3), (K, 3 S, 3, 3): each start turned about a line of two tags.

    A tag with fewer than three ranges has no multilateration, so the alignment places the
    tracked robot by the other tags alone: with two of them, its turn about the line through
    them is a guess, and a partial epoch's fit can have several minima along that turn (a
    tag's single range is met on both sides of the line). Each start (t, c) (K, S) is turned
    by a quarter, a half and three quarters about the line through the two tags with the
    most ranges (w (K, m, n) > 0), the first of them held in place. Epochs not `partial` (K,)
    get copies of their first start instead, so that a batch keeps one shape; a copy ends
    where that start does.
    """
    count = (w > 0).sum(-1)                                       # (K, m) ranges per tag
    two = np.argsort(-count, axis=-1, kind='stable')[:, :2]
    pa, pb = layout.tags[two[:, 0]], layout.tags[two[:, 1]]       # (K, 3) in the body frame
    axis = (pb - pa) / np.linalg.norm(pb - pa, axis=-1, keepdims=True)
    out_t, out_c = [], []
    for s in range(t.shape[1]):
        for quarter in (1, 2, 3):
            c2 = c[:, s] @ geometry.so3_exp(0.5 * np.pi * quarter * axis)
            t2 = t[:, s] + np.einsum('kij,kj->ki', c[:, s] - c2, pa)   # the tag at pa stays
            out_t.append(np.where(partial[:, None], t2, t[:, 0]))
            out_c.append(np.where(partial[:, None, None], c2, c[:, 0]))
    return np.stack(out_t, 1), np.stack(out_c, 1)


def _yaw_rotation(yaw: np.ndarray, level: Optional[np.ndarray]) -> np.ndarray:
    """Return rotations by yaw (K,) about the host's up axis (L^T Rz(yaw) L; +z if no level)."""
    rz = geometry.so3_exp(np.stack([0 * yaw, 0 * yaw, yaw], -1))
    if level is None:
        return rz
    return np.swapaxes(level, -1, -2) @ rz @ level


def _yaw_align(tags, host, w, tilt, level: Optional[np.ndarray] = None):
    """Return (t, C = R_up(yaw) tilt) aligning tags to host points about the host's up axis."""
    if level is not None:
        # Work in a host frame turned so that its up axis is +z; turn the answer back.
        host = np.einsum('kab,kmb->kma', level, host)
        tilt = level @ tilt
    body = np.einsum('kab,mb->kma', tilt, tags)
    wn = w / w.sum(-1, keepdims=True)
    cb = np.einsum('km,kma->ka', wn, body)
    ch = np.einsum('km,kma->ka', wn, host)
    b = body - cb[:, None]
    h = host - ch[:, None]
    s = np.einsum('km,km->k', wn, b[..., 0] * h[..., 1] - b[..., 1] * h[..., 0])
    cc = np.einsum('km,km->k', wn, b[..., 0] * h[..., 0] + b[..., 1] * h[..., 1])
    rz = _yaw_rotation(np.arctan2(s, cc), None)
    t, rot = ch - np.einsum('kab,kb->ka', rz, cb), rz @ tilt
    if level is None:
        return t, rot
    back = np.swapaxes(level, -1, -2)
    return np.einsum('kab,kb->ka', back, t), back @ rot


def level_rotations(up: np.ndarray) -> np.ndarray:
    """Return (K, 3, 3) rotations L with L up = +z (the smallest such rotation)."""
    z = np.array([0.0, 0.0, 1.0])
    return np.stack([geometry.align_vectors(u, z) for u in up])


def project_yaw(rot, tilt, level: Optional[np.ndarray] = None):
    """Return R_up(yaw) tilt with the yaw (about the host's up axis) closest to rot's."""
    rel = rot @ np.swapaxes(tilt, -1, -2)
    if level is not None:
        rel = level @ rel @ np.swapaxes(level, -1, -2)
    yaw = np.arctan2(rel[:, 1, 0], rel[:, 0, 0])
    return _yaw_rotation(yaw, level) @ tilt


def mirror_pose(layout: Layout, position: np.ndarray, rotation: np.ndarray):
    """Return the mirror twin(s) (K, 3), (K, 3, 3) of poses about the anchors' plane."""
    position = np.atleast_2d(np.asarray(position, float))
    rotation = np.asarray(rotation, float).reshape(-1, 3, 3)
    return mirror_image(layout, position, rotation, FREE_6DOF, None)


def flat_mirror_jacobian(layout: Layout, rotation: np.ndarray) -> np.ndarray:
    """
    Return d(mirror image) / d(pose) (6, 6) at a pose of flat tags, in the left chart.

    For t' = R t + R C l + s, C' = R C S (mirror_image): dt' = R dt - R [C l]x dtheta and,
    as R is a reflection (R [v]x R^T = -[R v]x), dtheta' = -R dtheta.
    """
    refl, _, lever, _ = layout._once('flat_mirror', lambda: _flat_mirror(layout))
    jac = np.zeros((6, 6))
    jac[:3, :3] = refl
    jac[:3, 3:] = -refl @ geometry.skew(np.asarray(rotation, float) @ lever)
    jac[3:, 3:] = -refl
    return jac


def _flat_mirror(layout):
    """Return the flat-tag mirror's constants: R, S, p - S p and 2 (centroid . n) n."""
    normal, centroid = layout.anchor_plane()
    m, p = layout.tag_plane()
    refl = np.eye(3) - 2.0 * np.outer(normal, normal)
    flip = np.eye(3) - 2.0 * np.outer(m, m)
    return refl, flip, p - flip @ p, 2.0 * float(centroid @ normal) * normal


def mirror_image(layout, t, c, free, tilt, level: Optional[np.ndarray] = None):
    """Return the pose whose tags are the mirror images of (t, c)'s about the anchor plane."""
    normal, centroid = layout.anchor_plane()
    if len(free) == 6 and layout.checked_tags_coplanar():
        # Flat tags: the mirror image is a rigid motion of the tag set, in closed form. With
        # R = I - 2 n n^T (the anchor plane's reflection) and S = I - 2 m m^T (the tag
        # plane's, body frame, through the tags' centroid p): C' = R C S (proper again) and
        # t' = R t + R C (p - S p) + 2 (centroid . n) n.
        refl, flip, lever, shift = layout._once('flat_mirror', lambda: _flat_mirror(layout))
        rc = refl @ c
        return t @ refl.T + rc @ lever + shift, rc @ flip
    host = t[:, None, :] + np.einsum('kab,mb->kma', c, layout.tags)
    off = (host - centroid) @ normal
    mirrored = host - 2.0 * off[..., None] * normal
    w = np.ones(host.shape[:2])
    if len(free) == 6:
        return geometry.kabsch(layout.tags, mirrored, w)
    return _yaw_align(layout.tags, mirrored, w, tilt, level)
