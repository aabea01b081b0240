"""
The covariance kernel: the published covariance of K estimates, one epoch per loop.

The arithmetic of uwb_relpose.core.covariance, which says what each term models and why (and
doc/solver.md derives them): the CRLB over the observable directions, the link-bias and tilt
consider terms, the bound averaged over the estimate's own uncertainty, the orbit chart's
second moment, and the variances declared for unobservable and weak directions.
test/covariance_reference.py states the same steps with numpy array operations and
test_covariance_kernel checks that the two agree epoch for epoch.
"""

import math
from typing import Optional

from numba import prange
import numpy as np

from uwb_relpose.kernels.compile import chunks, jit, kernel_array, PARALLEL_LOCK, use_parallel
from uwb_relpose.kernels.eigen import eigh
from uwb_relpose.kernels.linalg import (add_positive_part, copy_block, expand, finite,
                                        finite_block,
                                        information_inverse, pseudo_inverse, reduce, sandwich,
                                        symmetrize)
from uwb_relpose.kernels.rangemodel import information, information_at
from uwb_relpose.kernels.so3 import exp_left, log

# A rotation whose standard deviation exceeds WEAK_ROTATION_SIGMA is not determined by the
# data in any useful sense: its 3-sigma range then passes pi, the injectivity radius of exp,
# where the tangent-space Gaussian of the CRLB wraps round and no longer describes the error
# on SO(3). Such a direction is declared unobservable instead of published as if known.
WEAK_ROTATION_SIGMA = math.pi / 3.0
WEAK_ROTATION_VARIANCE = WEAK_ROTATION_SIGMA ** 2
# The unscented sigma points of a 6-D Gaussian: +-sqrt(6) standard deviations along each
# eigen-direction, weight 1/12 each (the symmetric set, kappa = 0); they reproduce its mean
# and covariance exactly.
SIGMA_SCALE = math.sqrt(6.0)
# The orbit chart is not taken closer than this to the host array's centre (m): the bearing
# it turns about is undefined there.
ORBIT_MIN_RADIUS = 1e-6


@jit()
def _sigma_point(vals, vecs, s, pt):
    """Write unscented sigma point s (0..11) of the eigen-decomposition (vals, vecs) into pt."""
    j = s % 6
    scale = SIGMA_SCALE * math.sqrt(max(vals[j], 0.0))
    if s >= 6:
        scale = -scale
    for i in range(6):
        pt[i] = scale * vecs[i, j]


@jit()
def _consider_bias(gain, jac, sw, bias, sb, red, tmp, cov):
    """Add A Sigma_b A^T with A = gain J^T W: gain (sum_ij (sw^2 sb)^2 g g^T) gain."""
    for a in range(6):
        for b in range(6):
            sb[a, b] = 0.0
    for i in range(sw.shape[0]):
        for j in range(sw.shape[1]):
            w = sw[i, j] * sw[i, j] * bias[i, j]
            if w == 0.0:
                continue
            for a in range(6):
                ga = jac[i, j, a] * w
                for b in range(6):
                    sb[a, b] += ga * jac[i, j, b] * w
    sandwich(gain, sb, red, tmp)
    for a in range(6):
        for b in range(6):
            cov[a, b] += red[a, b]


@jit()
def _consider_tilt(gain, info, up, tilt_sd, tmp, g, cov):
    """
    Add the held tilt's error G Sigma_t G^T (4-DOF), G = B_t - gain info B_t.

    B_t: two rotation directions across the yaw axis up, each with variance tilt_sd^2. g (6, 6)
    is scratch (its first two columns are G).
    """
    up0, up1, up2 = up[0], up[1], up[2]
    if abs(up0) < 0.9:
        a0, a1, a2 = 0.0, up2, -up1
    else:
        a0, a1, a2 = -up2, 0.0, up0
    norm = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    e1 = (a0 / norm, a1 / norm, a2 / norm)
    e2 = (up1 * e1[2] - up2 * e1[1], up2 * e1[0] - up0 * e1[2], up0 * e1[1] - up1 * e1[0])
    for a in range(6):
        for c in range(6):
            s = 0.0
            for b in range(6):
                s += gain[a, b] * info[b, c]
            tmp[a, c] = s
    for a in range(6):
        g[a, 0] = -(tmp[a, 3] * e1[0] + tmp[a, 4] * e1[1] + tmp[a, 5] * e1[2])
        g[a, 1] = -(tmp[a, 3] * e2[0] + tmp[a, 4] * e2[1] + tmp[a, 5] * e2[2])
    for a in range(3):
        g[3 + a, 0] += e1[a]
        g[3 + a, 1] += e2[a]
    t2 = tilt_sd * tilt_sd
    for a in range(6):
        for b in range(6):
            cov[a, b] += t2 * (g[a, 0] * g[b, 0] + g[a, 1] * g[b, 1])


@jit()
def _averaged_bound(cov, gain, tags, anchors, swk, pos, rot, has_prior, prior, ws6, ws3, q):
    """
    Add what the CRLB averaged over cov's 12 sigma points exceeds the CRLB (gain) by.

    Nothing is added where a sigma point's rotation reaches pi (the points then do not
    represent the distribution on SO(3)) or where the bound is not defined at every point.
    """
    info, low, inv, mean, scratch = ws6[0], ws6[1], ws6[2], ws6[3], ws6[4]
    pt, tp, rp = ws6[5, 0], ws3[0, 0], ws3[1]
    vals, vecs = eigh(cov, cov.shape[0])
    for a in range(6):
        for b in range(6):
            mean[a, b] = 0.0
    for s in range(12):
        _sigma_point(vals, vecs, s, pt)
        if not pt[3] * pt[3] + pt[4] * pt[4] + pt[5] * pt[5] < math.pi * math.pi:
            return
        for a in range(3):
            tp[a] = pos[a] + pt[a]
        exp_left(pt[3:], rot, rp)
        information_at(tags, anchors, swk, tp, rp, q, info)
        if has_prior:
            for a in range(6):
                for b in range(6):
                    info[a, b] += prior[a, b]
        if not (finite(info) and information_inverse(info, info.shape[0], low, inv)):
            return
        for a in range(6):
            for b in range(6):
                mean[a, b] += inv[a, b]
    for a in range(6):
        for b in range(6):
            mean[a, b] = mean[a, b] * (1.0 / 12.0) - gain[a, b]
    add_positive_part(cov, mean, low, scratch)


@jit()
def _orbit_chart(cov, pos, center, ws6, ws3):
    """
    Add what the orbit chart's unscented second moment about the estimate exceeds cov by.

    In the chart xi = (s, a1, a2, psi): t = c + exp(a) v (1 + s/rho), C = exp(a) exp(psi) C_hat
    (v = t_hat - c, rho = |v|, a = a1 e1 + a2 e2 about the two axes across the line of sight
    u = v / rho). Its differential at xi = 0 is dt = s u + rho (a2 e1 - a1 e2),
    dtheta = a + psi, whose inverse is closed form: s = u.dt, a1 = -e2.dt / rho,
    a2 = e1.dt / rho, psi = dtheta - a. cov is mapped into the chart, its sigma points are
    mapped back exactly; nothing is added where the chart covariance is not positive
    semi-definite or a sigma point turns by pi or more (outside the chart).
    """
    minv, p_xi, moment, tmp, low = ws6[0], ws6[1], ws6[2], ws6[3], ws6[4]
    pt, err = ws6[5, 0], ws6[5, 1]
    v, u, e1, e2, turn_vec = ws3[0, 0], ws3[0, 1], ws3[0, 2], ws3[1, 0], ws3[1, 1]
    for a in range(3):
        v[a] = pos[a] - center[a]
    rho = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if not rho > ORBIT_MIN_RADIUS:
        return                  # at the host array's centre the chart has no bearing
    for a in range(3):
        u[a] = v[a] / rho
    # e1 = u x (z if |u_z| < 0.9 else x), normalised; e2 = u x e1 (u, e1, e2 right-handed).
    if abs(u[2]) < 0.9:
        e1[0], e1[1], e1[2] = u[1], -u[0], 0.0
    else:
        e1[0], e1[1], e1[2] = 0.0, u[2], -u[1]
    norm_e1 = math.sqrt(e1[0] * e1[0] + e1[1] * e1[1] + e1[2] * e1[2])
    for a in range(3):
        e1[a] = e1[a] / norm_e1
    e2[0], e2[1], e2[2] = (u[1] * e1[2] - u[2] * e1[1], u[2] * e1[0] - u[0] * e1[2],
                           u[0] * e1[1] - u[1] * e1[0])
    for a in range(6):
        for b in range(6):
            minv[a, b] = 0.0
    for b in range(3):
        minv[0, b] = u[b]
        minv[1, b] = -e2[b] / rho
        minv[2, b] = e1[b] / rho
        minv[3 + b, 3 + b] = 1.0
        for c in range(3):
            minv[3 + c, b] = -(e1[c] * minv[1, b] + e2[c] * minv[2, b])
    sandwich(minv, cov, p_xi, tmp)
    symmetrize(p_xi, p_xi.shape[0])
    if not finite(p_xi):
        return
    vals, vecs = eigh(p_xi, p_xi.shape[0])
    for k in range(6):
        if not vals[k] > -1e-12 * max(abs(vals[0]), abs(vals[5])):
            return
    for a in range(6):
        for b in range(6):
            moment[a, b] = 0.0
    turn, psi_rot, rel, eye = ws3[2], ws3[3], ws3[4], ws3[5]
    for a in range(3):
        for b in range(3):
            eye[a, b] = 1.0 if a == b else 0.0
    for s in range(12):
        _sigma_point(vals, vecs, s, pt)
        a1, a2 = pt[1], pt[2]
        if not (a1 * a1 + a2 * a2 < math.pi * math.pi
                and pt[3] * pt[3] + pt[4] * pt[4] + pt[5] * pt[5] < math.pi * math.pi):
            return
        for a in range(3):
            turn_vec[a] = e1[a] * a1 + e2[a] * a2
        exp_left(turn_vec, eye, turn)
        exp_left(pt[3:], eye, psi_rot)
        grow = 1.0 + pt[0] / rho
        for a in range(3):
            err[a] = (turn[a, 0] * v[0] + turn[a, 1] * v[1] + turn[a, 2] * v[2]) * grow - v[a]
        for a in range(3):
            for b in range(3):
                rel[a, b] = (turn[a, 0] * psi_rot[0, b] + turn[a, 1] * psi_rot[1, b]
                             + turn[a, 2] * psi_rot[2, b])
        log(rel, err[3:])
        for a in range(6):
            for b in range(6):
                moment[a, b] += err[a] * err[b]
    for a in range(6):
        for b in range(6):
            moment[a, b] = moment[a, b] * (1.0 / 12.0) - cov[a, b]
    add_positive_part(cov, moment, low, tmp)


@jit()
def _declare(cov, basis, use_basis, p, bad, vecs, unobs_var, wvals, wvecs, dirn):
    """
    Declare unobs_var along the unobservable directions and the weak rotations of cov.

    The unobservable directions are B times the reduced eigenvectors without information;
    a rotation direction whose variance exceeds WEAK_ROTATION_VARIANCE gets unobs_var too
    (its variance and direction go into wvals (3,) and the columns of wvecs (3, 3), NaN
    where none was declared). The observable part keeps its value.
    """
    for j in range(3):
        wvals[j] = math.nan
    nbad = 0
    for c in range(p):
        if not bad[c]:
            continue
        nbad += 1
        for a in range(6):
            s = 0.0
            if use_basis:
                for i in range(p):
                    s += basis[a, i] * vecs[i, c]
            else:
                s = vecs[a, c]
            dirn[a] = s
        for a in range(6):
            for b in range(6):
                cov[a, b] += unobs_var * dirn[a] * dirn[b]
    if nbad:
        symmetrize(cov, cov.shape[0])
    # A rotation variance above WEAK_ROTATION_VARIANCE needs the block's trace above it, so
    # only those epochs need the eigenvalues; NaN counts as weak and declares nothing.
    if cov[3, 3] + cov[4, 4] + cov[5, 5] <= WEAK_ROTATION_VARIANCE:
        return
    block = np.empty((3, 3))
    for a in range(3):
        for b in range(3):
            block[a, b] = cov[3 + a, 3 + b]
    if not finite(block):
        return
    rv, rvec = eigh(block, block.shape[0])
    for j in range(3):
        if not WEAK_ROTATION_VARIANCE < rv[j] < 0.5 * unobs_var:
            continue                        # not weak, or already declared unobservable
        for a in range(3):
            for b in range(3):
                cov[3 + a, 3 + b] += (unobs_var - rv[j]) * rvec[a, j] * rvec[b, j]
            wvecs[a, j] = rvec[a, j]
        wvals[j] = rv[j]


# ----------------------------------------------------------------------------- one epoch
@jit()
def _epoch(kk, model, terms, out, ws6, ws3, q):
    """
    Write epoch kk's CRLB, observability and published covariance; return True if flagged.

    model: (jac, sw, use_basis, basis, has_prior, prior); terms: (has_bias, bias, has_tilt,
    tilt_sd, has_pose, tags, anchors, pos, rot, center, unobs_var); out: (crlb, cov, bad, vecs,
    wvals, wvecs). Flagged: an unobservable or a declared weak direction (the caller names those).
    """
    jac, sw, use_basis, basis, has_prior, prior = model
    has_bias, bias, has_tilt, tilt_sd, has_pose, tags, anchors, pos, rot, center, \
        unobs_var = terms
    out_crlb, out_cov, out_bad, out_vecs, out_wvals, out_wvecs = out
    # One compiled version for 6-DOF and reduced problems (a 3-D stand-in basis for 6-DOF):
    # the basis only enters outside the hot loops.
    p = basis.shape[2] if use_basis else 6
    bas = basis[kk] if use_basis else basis[0]
    info, red, low, red_inv, gain, tmp = ws6[0], ws6[1], ws6[2], ws6[3], ws6[4], ws6[5]
    cov = out_cov[kk]
    # Information J^T W J (+ prior) and its reduction B^T H B to the free directions.
    information(jac[kk], sw[kk], info)
    if has_prior:
        for a in range(6):
            for b in range(6):
                info[a, b] += prior[kk, a, b]
    reduce(info, bas, use_basis, p, red, tmp)
    bad = out_bad[kk]
    for i in range(6):
        bad[i] = False
    observable = finite_block(red, p) and information_inverse(red, p, low, red_inv)
    if not observable:
        # The pseudo-inverse over the directions the eigenvalues hold.
        observable = pseudo_inverse(red, p, red_inv, bad, out_vecs[kk]) == 0
    expand(red_inv, bas, use_basis, p, gain, tmp)
    copy_block(gain, out_crlb[kk], 6)
    copy_block(gain, cov, 6)
    if has_bias:
        _consider_bias(gain, jac[kk], sw[kk], bias[kk], ws6[6], red, tmp, cov)
    if has_tilt and use_basis:
        _consider_tilt(gain, info, bas[3:, 3], tilt_sd, tmp, ws6[6], cov)
    if observable and has_pose and not use_basis and finite(cov):
        _averaged_bound(cov, gain, tags, anchors, sw[kk], pos[kk], rot[kk], has_prior,
                        prior[kk if has_prior else 0], ws6[6:], ws3, q)
        _orbit_chart(cov, pos[kk], center, ws6[6:], ws3)
    symmetrize(cov, cov.shape[0])
    if unobs_var > 0.0:
        _declare(cov, bas, use_basis, p, bad, out_vecs[kk], unobs_var, out_wvals[kk],
                 out_wvecs[kk], ws6[5, 0])
    else:
        for j in range(3):
            out_wvals[kk, j] = math.nan
    flagged = False
    for j in range(6):
        flagged = flagged or bad[j]
    for j in range(3):
        flagged = flagged or not math.isnan(out_wvals[kk, j])
    return flagged


@jit()
def _epoch_range(lo, hi, model, terms, out):
    """Write the covariances of epochs lo..hi-1; return how many are flagged."""
    ws6, ws3 = np.zeros((15, 6, 6)), np.zeros((6, 3, 3))
    q = np.zeros((model[1].shape[1], 3))
    flagged = 0
    for kk in range(lo, hi):
        flagged += 1 if _epoch(kk, model, terms, out, ws6, ws3, q) else 0
    return flagged


@jit(parallel=True)
def _epochs_parallel(n_chunks, model, terms, out):
    """Run _epoch_range over `n_chunks` contiguous blocks, one block per thread at a time."""
    k = len(model[1])
    flagged = 0
    for b in prange(n_chunks):
        flagged += _epoch_range(b * k // n_chunks, (b + 1) * k // n_chunks, model, terms, out)
    return flagged


# Stand-ins for absent arguments (never written): one argument type for every call.
_DUMMY3, _DUMMY6, _DUMMY_POINTS = np.zeros((1, 3, 3)), np.zeros((1, 6, 6)), np.zeros((1, 3))


def pose_covariance(jac, sw, basis: Optional[np.ndarray] = None,
                    info_prior: Optional[np.ndarray] = None,
                    bias_sd: Optional[np.ndarray] = None, tilt_sd: Optional[float] = None,
                    pose: Optional[tuple] = None, unobs_var: Optional[float] = None,
                    parallel: Optional[bool] = None):
    """
    Return (crlb, cov, bad, vecs, wvals, wvecs, flagged) for K epochs (see core.covariance).

    jac (K, m, n, 6), sw (K, m, n); basis None (6-DOF) or (K, 6, p); info_prior (K, 6, 6);
    bias_sd (K, m, n); tilt_sd (4-DOF); pose: (positions, rotations, host centre, tags,
    anchors) for the averaged bound and the orbit chart (6-DOF). bad (K, 6): the reduced
    directions without information (columns of vecs (K, p, p), the reduced information's
    eigenvectors; both only filled where an epoch has a bad direction). unobs_var: None, or
    the variance declared along bad directions and rotations weaker than
    WEAK_ROTATION_VARIANCE (added to cov); wvals (K, 3) the declared weak rotations' variances
    (NaN where none) and wvecs (K, 3, 3) their directions (columns). flagged: how many epochs
    have a bad or a declared weak direction. parallel: as in kernels.lm.levenberg_marquardt.
    """
    f64 = kernel_array
    jac, sw = f64(jac), f64(sw)
    k = len(sw)
    use_basis = basis is not None
    has_pose = pose is not None
    if has_pose:
        pos, rot, center, tags, anchors = (f64(pose[0]), f64(pose[1]), f64(pose[2]),
                                           f64(pose[3]), f64(pose[4]))
    else:
        pos, rot, center, tags, anchors = (_DUMMY_POINTS, _DUMMY3, _DUMMY_POINTS[0],
                                           _DUMMY_POINTS, _DUMMY_POINTS)
    out = (np.empty((k, 6, 6)), np.empty((k, 6, 6)), np.zeros((k, 6), np.bool_),
           np.empty((k, 6, 6)), np.empty((k, 3)), np.empty((k, 3, 3)))
    model = (jac, sw, use_basis, f64(basis) if use_basis else _DUMMY6, info_prior is not None,
             _DUMMY6 if info_prior is None else f64(info_prior))
    terms = (bias_sd is not None, sw if bias_sd is None else f64(bias_sd),
             tilt_sd is not None, 0.0 if tilt_sd is None else float(tilt_sd), has_pose, tags,
             anchors, pos, rot, center, 0.0 if unobs_var is None else float(unobs_var))
    if use_parallel(k, parallel) and PARALLEL_LOCK.acquire(blocking=False):
        try:
            flagged = _epochs_parallel(chunks(), model, terms, out)
        finally:
            PARALLEL_LOCK.release()
    else:
        flagged = _epoch_range(0, k, model, terms, out)
    return out + (flagged,)


# The compiled functions the Python wrappers above call: what the cache must hold for this
# module (kernels.warmup checks them).
ENTRY_POINTS = {'serial': _epoch_range, 'parallel': _epochs_parallel}
