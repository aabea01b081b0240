"""
Reference covariance in numpy: what the compiled covariance kernel must reproduce.

An independent statement of the published covariance's terms (the CRLB over the observable
directions, the link-bias and tilt consider terms, the bound averaged over the estimate's sigma
points and the orbit chart's second moment, the declared directions), written with whole-array
numpy operations, LAPACK's eigen-decompositions and its own range Jacobian instead of the
kernel's per-epoch loops and Cholesky factors (uwb_relpose.kernels.covariance).
"""

from typing import Optional

import numpy as np

from uwb_relpose.core import geometry
from uwb_relpose.core.covariance import WEAK_ROTATION_VARIANCE
from uwb_relpose.core.crlb import AXIS_NAMES, describe_direction, UnobservableError
from uwb_relpose.kernels.linalg import UNOBSERVABLE_RCOND

from lm_reference import ranges_and_jacobian  # noqa: I100 (the tests' own module)


def _reduce(h: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """Return B^T H B (K, p, p): a (K, 6, 6) matrix restricted to the free directions."""
    return np.swapaxes(basis, 1, 2) @ h @ basis


def positive_part(x: np.ndarray) -> np.ndarray:
    """Return the positive part of the symmetric part of x (..., 6, 6)."""
    dv, dvec = np.linalg.eigh(0.5 * (x + np.swapaxes(x, -1, -2)))
    return (dvec * np.maximum(dv, 0.0)[..., None, :]) @ np.swapaxes(dvec, -1, -2)


def pose_covariance(jac, sw, basis, info_prior: Optional[np.ndarray] = None,
                    bias_sd: Optional[np.ndarray] = None, tilt_sd: Optional[float] = None,
                    unobs_var: Optional[float] = None, pose: Optional[tuple] = None):
    """
    Return (pure CRLB (K, 6, 6), published covariance (K, 6, 6), direction texts per K).

    The CRLB is (B^T (J^T W J + prior) B)^-1 mapped back by B (the 4-DOF basis, or I): a
    pseudo-inverse over the observable directions, NaN-free. The published covariance adds:
    - the consider term of constant link biases b ~ N(0, diag(bias_sd^2)): the estimate moves
      by A b with A = B H^-1 B^T J^T W, so + A Sigma_b A^T;
    - in 4-DOF, the error of the roll/pitch taken as known (std tilt_sd about two axes
      perpendicular to the yaw axis): its own variance and what it drags into the estimated
      directions, G Sigma_t G^T with G = B_t - B H^-1 B^T I B_t;
    - pose = (positions, rotations, host array centre, tags, anchors): the bound averaged
      over the estimate's own uncertainty (see averaged_bound) and the bend of the
      likelihood's valley (see orbit_covariance), for the observable epochs;
    - with unobs_var, that variance along each unobservable direction and along rotation
      directions weaker than WEAK_ROTATION_VARIANCE (the observable part keeps its value).
    Without unobs_var the covariance of an epoch with an unobservable direction is NaN.
    """
    k = len(jac)
    jn = (jac * sw[..., None]).reshape(k, -1, 6)
    info = np.swapaxes(jn, 1, 2) @ jn
    if info_prior is not None:
        info = info + info_prior
    b = np.broadcast_to(np.eye(6), (k, 6, 6)) if basis is None else basis
    p = b.shape[-1]
    red = _reduce(info, b)
    vals, vecs = np.linalg.eigh(red)
    finite = np.all(np.isfinite(vals), -1)
    vals = np.where(finite[:, None], vals, 0.0)
    vecs = np.where(finite[:, None, None], vecs, np.eye(p))
    bad = ~(vals > UNOBSERVABLE_RCOND * np.maximum(vals[:, -1:], 0.0)) | ~finite[:, None]
    inv = np.where(bad, 0.0, 1.0 / np.where(bad, 1.0, vals))
    red_inv = (vecs * inv[:, None, :]) @ np.swapaxes(vecs, 1, 2)
    gain = b @ red_inv @ np.swapaxes(b, 1, 2)                      # B H^-1 B^T, (K, 6, 6)
    crlb = gain.copy()
    cov = gain.copy()
    if bias_sd is not None:
        jb = (jac * (sw * sw * bias_sd)[..., None]).reshape(k, -1, 6)   # J^T W diag(sb), T
        sens = gain @ np.swapaxes(jb, 1, 2)                             # (K, 6, N)
        cov += sens @ np.swapaxes(sens, 1, 2)
    if tilt_sd is not None and basis is not None:
        up = basis[:, 3:, 3]
        e1 = np.cross(up, np.where(np.abs(up[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]]))
        e1 /= np.linalg.norm(e1, axis=-1, keepdims=True)
        e2 = np.cross(up, e1)
        bt = np.zeros((k, 6, 2))
        bt[:, 3:, 0], bt[:, 3:, 1] = e1, e2
        g = bt - gain @ info @ bt
        cov += tilt_sd ** 2 * (g @ np.swapaxes(g, 1, 2))
    if pose is not None:
        ok = ~bad.any(-1)
        if ok.any():
            cov[ok] = averaged_bound(cov[ok], gain[ok], sw[ok], info_prior if info_prior is
                                     None else info_prior[ok], pose[0][ok], pose[1][ok],
                                     pose[3], pose[4])
            cov[ok] = orbit_covariance(cov[ok], pose[0][ok], pose[1][ok], pose[2])
    texts = [[] for _ in range(k)]
    names = AXIS_NAMES
    for kk in np.flatnonzero(bad.any(-1)):
        dirs = (b[kk] @ vecs[kk][:, bad[kk]]).T
        texts[kk] = [str(UnobservableError(dirs, names))]
        if unobs_var is not None:
            cov[kk] += unobs_var * (dirs.T @ dirs)
    if unobs_var is not None:
        rvals, rvecs = np.linalg.eigh(cov[:, 3:, 3:])
        weak = rvals > WEAK_ROTATION_VARIANCE
        for kk in np.flatnonzero(weak.any(-1)):
            for j in np.flatnonzero(weak[kk]):
                if rvals[kk, j] >= 0.5 * unobs_var:
                    continue                        # already declared unobservable
                v = np.zeros(6)
                v[3:] = rvecs[kk, :, j]
                cov[kk] += (unobs_var - rvals[kk, j]) * np.outer(v, v)
                texts[kk].append(f'pose: weak rotation {describe_direction(v, names)} (CRLB '
                                 f'std {np.sqrt(rvals[kk, j]):.2f} rad): declared unobservable')
    else:
        nan = bad.any(-1)
        cov[nan] = np.nan
        crlb[nan] = np.nan
    return crlb, 0.5 * (cov + np.swapaxes(cov, 1, 2)), texts


def sigma_points(cov: np.ndarray) -> np.ndarray:
    """Return the 12 unscented sigma points (K, 12, 6) of covariances (K, 6, 6)."""
    vals, vecs = np.linalg.eigh(cov)
    root = vecs * np.sqrt(np.maximum(vals, 0.0) * 6.0)[:, None, :]
    return np.concatenate([np.swapaxes(root, 1, 2), -np.swapaxes(root, 1, 2)], 1)


def orbit_covariance(cov: np.ndarray, pos: np.ndarray, rot: np.ndarray,
                     center: np.ndarray) -> np.ndarray:
    """
    Return cov plus what the orbit chart's second moment about the estimate exceeds it by.

    In the chart xi = (s, a1, a2, psi) with t = c + exp(a) (t_hat - c) (1 + s/rho) and
    C = exp(a) exp(psi) C_hat (a about the two axes across the line of sight) the arc of two
    small arrays' likelihood is straight: cov is mapped into the chart (by the inverse of the
    chart's differential, here by numpy's general inverse), its unscented sigma points are
    mapped back exactly, and the positive part of their second moment less cov is added.
    Nothing where the chart covariance is not positive semi-definite or a sigma point turns
    by pi or more.
    """
    k = len(cov)
    v = pos - center
    rho = np.maximum(np.linalg.norm(v, axis=-1), 1e-9)
    u = v / rho[:, None]
    e1 = np.cross(u, np.where(np.abs(u[:, 2:]) < 0.9, [[0.0, 0, 1]], [[1.0, 0, 0]]))
    e1 /= np.linalg.norm(e1, axis=-1, keepdims=True)
    e2 = np.cross(u, e1)
    perp = np.stack([e1, e2], -1)                                       # (K, 3, 2)
    # d(pose) = M d(xi) at xi = 0 (left rotation error, wire order).
    m = np.zeros((k, 6, 6))
    m[:, :3, 0] = u
    m[:, :3, 1:3] = -geometry.skew(v) @ perp
    m[:, 3:, 1:3] = perp
    m[:, 3:, 3:] = np.eye(3)
    minv = np.linalg.inv(m)
    p_xi = minv @ cov @ np.swapaxes(minv, 1, 2)
    p_xi = 0.5 * (p_xi + np.swapaxes(p_xi, 1, 2))
    vals = np.linalg.eigvalsh(p_xi)
    pts = sigma_points(p_xi)
    s_, a, psi = pts[..., 0], pts[..., 1:3], pts[..., 3:]
    inside = (np.linalg.norm(a, axis=-1) < np.pi) & (np.linalg.norm(psi, axis=-1) < np.pi)
    use = np.all(vals > -1e-12 * np.abs(vals).max(-1, keepdims=True), -1) & inside.all(-1)
    turn = geometry.so3_exp(np.einsum('kab,ksb->ksa', perp, a))         # (K, 12, 3, 3)
    scaled = v[:, None, :] * (1.0 + s_ / rho[:, None])[..., None]
    t_pts = np.einsum('ksab,ksb->ksa', turn, scaled) - v[:, None, :]    # t - t_hat
    r_pts = turn @ geometry.so3_exp(psi)                                # C C_hat^T
    err = np.concatenate([t_pts, geometry.so3_log(r_pts)], -1)          # (K, 12, 6)
    moment = np.einsum('ksi,ksj->kij', err, err) / 12.0
    out = cov.copy()
    out[use] += positive_part(moment[use] - cov[use])
    return out


def averaged_bound(cov: np.ndarray, crlb: np.ndarray, sw: np.ndarray,
                   info_prior: Optional[np.ndarray], pos: np.ndarray, rot: np.ndarray,
                   tags: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """
    Return cov plus the positive part of the CRLB's mean over cov's sigma points less the CRLB.

    Nothing where a sigma point's rotation reaches pi or the bound is not defined at every
    sigma point.
    """
    k = len(cov)
    pts = sigma_points(cov)
    inside = (np.linalg.norm(pts[..., 3:], axis=-1) < np.pi).all(-1)
    t_p = (pos[:, None] + pts[..., :3]).reshape(-1, 3)
    r_p = (geometry.so3_exp(pts[..., 3:]) @ rot[:, None]).reshape(-1, 3, 3)
    _, jac = ranges_and_jacobian(tags, anchors, t_p, r_p)
    jn = (jac * np.repeat(sw, 12, 0)[..., None]).reshape(k * 12, -1, 6)
    info = np.swapaxes(jn, 1, 2) @ jn
    if info_prior is not None:
        info = info + np.repeat(info_prior, 12, 0)
    iv, ivec = np.linalg.eigh(info)
    good = (iv[:, 0] > UNOBSERVABLE_RCOND * iv[:, -1]).reshape(k, 12).all(-1) & inside
    inv = (ivec / np.where(iv > 0.0, iv, 1.0)[:, None, :]) @ np.swapaxes(ivec, 1, 2)
    mean = inv.reshape(k, 12, 6, 6).mean(1)
    return np.where(good[:, None, None], cov + positive_part(mean - crlb), cov)
