"""
The twin policy's compiled passes: per-epoch decisions over all hypotheses of a batch.

uwb_relpose.core.twins holds the policy and says what each pass decides; these are its
arithmetic, one pass over a call's epochs each (two dozen small numpy operations per epoch
before). The tests keep the numpy forms as their references.
"""

import math

import numpy as np

from uwb_relpose.kernels.compile import jit
from uwb_relpose.kernels.eigen import eigh_into
from uwb_relpose.kernels.linalg import finite
from uwb_relpose.kernels.rangemodel import information
from uwb_relpose.kernels.so3 import log, times_transpose

# Two minima closer than this in chi-square are not told apart by the data: a likelihood ratio
# below e^(4/2) ~ 7 is weak evidence, so such a pair is reported as an ambiguity.
AMBIGUITY_CHI2 = 4.0


# A mirror twin is not called ruled out before its cost is this much higher (likelihood ratio
# e^(9/2) ~ 90): once ruled out, continuity carries that choice on, so weak evidence (a
# slight tilt against gravity) must not make it. Up to it the twin stays in the mixture.
MIRROR_CHI2 = 9.0


# A minimum within this many metres of the anchors' plane sits on it (the solver lifts a
# start off the plane when its best lands this close, see solver.solve_arrays).
ON_PLANE = 1e-3


@jit()
def plane_side(pos, normal, centroid):
    """Return the side (+1, -1; 0 within ON_PLANE, NaN if undefined) of pos about a plane."""
    h = (pos[0] - centroid[0]) * normal[0] + (pos[1] - centroid[1]) * normal[1] + \
        (pos[2] - centroid[2]) * normal[2]
    if abs(h) < ON_PLANE:
        return 0.0
    return 1.0 if h > 0.0 else -1.0 if h < 0.0 else math.nan


@jit()
def twin_row(pos_s, rot_s, cost_s, kk, b, jac_b, sw_k, strict, normal, centroid, distinct,
             close, info, vecs, phi, vals, scratch, rel):
    """
    Fill one epoch's masks (S,): minima distinct from its best b, and within AMBIGUITY_CHI2.

    jac_b (m, n, 6): the Jacobian at the best (only its information is used). Distinct means
    farther than 5 sigma of the best's CRLB in position or rotation (the loosest direction's
    sigma, capped at 1 m and 0.5 rad). strict: the anchors are coplanar, with the plane
    (normal, centroid): a minimum on its other side is a mirror twin, distinct if it is a
    different minimum at all (and only MIRROR_CHI2 of cost from the best keeps it close). A
    minimum on the plane itself (within ON_PLANE) is its own mirror image: its neighbours are
    told apart by the ordinary test. NaN compares as numpy's does.
    """
    s = cost_s.shape[1]
    # The loosest direction of the best's information bounds both blocks.
    information(jac_b, sw_k, info)
    lam = math.nan
    if finite(info):
        eigh_into(info, info.shape[0], vals, scratch, vecs)
        lam = vals[0]
    sig = 1.0 / math.sqrt(lam if lam != lam or lam > 1e-300 else 1e-300)
    lim_p0 = 5.0 * sig if not 5.0 * sig > 1.0 else 1.0
    lim_r0 = 5.0 * sig if not 5.0 * sig > 0.5 else 0.5
    side_b = plane_side(pos_s[kk, b], normal, centroid) if strict else 0.0
    for j in range(s):
        d0 = pos_s[kk, j, 0] - pos_s[kk, b, 0]
        d1 = pos_s[kk, j, 1] - pos_s[kk, b, 1]
        d2 = pos_s[kk, j, 2] - pos_s[kk, b, 2]
        dpos = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        for a in range(3):
            for c in range(3):
                rel[a, c] = rot_s[kk, b, 0, a] * rot_s[kk, j, 0, c] + \
                    rot_s[kk, b, 1, a] * rot_s[kk, j, 1, c] + \
                    rot_s[kk, b, 2, a] * rot_s[kk, j, 2, c]
        log(rel, phi)
        drot = math.sqrt(phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2])
        lim_p, lim_r, band = lim_p0, lim_r0, AMBIGUITY_CHI2
        if strict:
            side = plane_side(pos_s[kk, j], normal, centroid)
            if side != side_b and side != 0.0 and side_b != 0.0:
                lim_p = lim_r = 1e-4
                band = MIRROR_CHI2
        distinct[j] = dpos > lim_p + 1e-6 or drot > lim_r + 1e-6
        close[j] = cost_s[kk, j] - cost_s[kk, b] <= band


@jit()
def plane_sign(pos, normal, centroid):
    """Return the sign (+1, -1, 0; NaN if undefined) of pos's height above a plane."""
    h = (pos[0] - centroid[0]) * normal[0] + (pos[1] - centroid[1]) * normal[1] + \
        (pos[2] - centroid[2]) * normal[2]
    return 1.0 if h > 0.0 else -1.0 if h < 0.0 else 0.0 if h == 0.0 else math.nan


@jit()
def decide_epochs(pos_s, rot_s, cost_s, conv_s, jac_s, hyp_major, sw, best, allowed, apart,
                  exact, has_priors, carry, has_carry, mirror, normal, centroid, cand, code):
    """
    Run decide() per epoch: best (updated in place), cand (K, S), resolution codes (K,).

    jac_s: the Jacobians (K, S, m, n, 6), or (S, K, m, n, 6) where hyp_major (the layout in
    which a warm batch appends its few retried epochs' hypotheses).
    """
    k, s = cost_s.shape
    ws = np.empty((4, 6, 6))
    info, vecs, rel, vec = ws[0], ws[1], ws[2], ws[3]
    phi, vals, scratch = vec[0], vec[1], vec[2]
    wr = np.empty((2, s), np.bool_)
    distinct, close = wr[0], wr[1]
    for kk in range(k):
        b = best[kk]
        # Only an epoch with a converged minimum besides the best can have a twin (the others
        # hold unconverged copies).
        other = False
        for j in range(s):
            other = other or (conv_s[kk, j] and j != b)
        if other:
            twin_row(pos_s, rot_s, cost_s, kk, b, jac_s[b, kk] if hyp_major else jac_s[kk, b],
                     sw[kk], mirror, normal, centroid, distinct, close, info, vecs, phi, vals,
                     scratch, rel)
        else:
            for j in range(s):
                distinct[j] = False
                close[j] = j == b                          # the best is within its own band
        for j in range(s):
            cand[kk, j] = distinct[j] and conv_s[kk, j] and close[j]
        c = 0
        if mirror:
            # The last column is the height-held twin (exact): ruled out where it fits clearly
            # worse. Only a candidate across the plane keeps the mirror twin open.
            ruled = (apart[kk] and has_priors and conv_s[kk, s - 1] and not close[s - 1]) \
                if exact else True
            side_b = plane_sign(pos_s[kk, b], normal, centroid)
            across = False
            for j in range(s):
                acr = cand[kk, j] and plane_sign(pos_s[kk, j], normal, centroid) != side_b
                if exact:
                    # Ruled out by the re-solved twin: its image (maybe in the band) goes too.
                    if acr and ruled:
                        cand[kk, j] = False
                    acr = acr and not ruled
                across = across or acr
            if ruled and not across:
                c = 1 if has_priors else 2
        excluded = False
        for j in range(s):
            excluded = excluded or (cand[kk, j] and not allowed[kk, j])
            cand[kk, j] = cand[kk, j] and allowed[kk, j]
        if excluded:
            c = 3
        if has_carry:
            some = False
            for j in range(s):
                some = some or cand[kk, j]
            if carry[kk] and some and (cand[kk, 0] or b == 0) and conv_s[kk, 0] and \
                    allowed[kk, 0]:
                best[kk] = 0
                c = 4
                for j in range(s):
                    cand[kk, j] = False
        code[kk] = c


@jit()
def twin_set(pos_s, rot_s, cand, keep):
    """
    Fill keep (K, S): the candidates that are not the same minimum as an earlier kept one.

    The same minimum: within 1e-4 m and 1e-4 rad (the angle of R_i^T R_j from its trace, good
    to ~1e-8 rad there) of it.
    """
    k, s = cand.shape
    for kk in range(k):
        for j in range(s):
            new = cand[kk, j]
            i = 0
            while new and i < j:
                if keep[kk, i]:
                    d0 = pos_s[kk, j, 0] - pos_s[kk, i, 0]
                    d1 = pos_s[kk, j, 1] - pos_s[kk, i, 1]
                    d2 = pos_s[kk, j, 2] - pos_s[kk, i, 2]
                    tr = 0.0
                    for a in range(3):
                        for b in range(3):
                            tr += rot_s[kk, i, a, b] * rot_s[kk, j, a, b]
                    c = 0.5 * (tr - 1.0)
                    c = -1.0 if c < -1.0 else 1.0 if c > 1.0 else c       # NaN stays NaN
                    new = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) > 1e-4 or math.acos(c) > 1e-4
                i += 1
            keep[kk, j] = new


@jit()
def mixture_epochs(pos_s, rot_s, cost_s, best, rows, cols, cov, twin_cov):
    """
    Replace cov[kk] by its twins' mixture covariance about the best, for each epoch in rows.

    rows, cols (T,): the twins (epoch, hypothesis), grouped by epoch; twin_cov (T, 6, 6) their
    own covariances. Weights are the likelihood ratios exp(-cost/2). The error of the returned
    pose is the chosen twin's own error plus its offset from the best (position offset, left
    rotation offset), so sum_i w_i (P_i + off_i off_i^T): it covers every twin the data
    cannot tell apart about the pose that is published, not about the mixture's mean. A twin
    without a finite covariance of its own (unobservable there) borrows the best's: its
    offset still enters, which is what keeps the bound honest. An epoch whose own covariance
    is not finite keeps it.
    """
    ws = np.empty((3, 6, 6))
    acc, rel = ws[0], ws[1, :3, :3]
    off = ws[2, 0]
    t = len(rows)
    at = 0
    while at < t:
        kk = rows[at]
        end = at
        while end < t and rows[end] == kk:
            end += 1
        b = best[kk]
        if finite(cov[kk]):
            # The weights of the best and its twins, normalised (the best's is 1, or NaN for
            # an infinite cost, as numpy's form gave).
            own_w = math.exp(-0.5 * (cost_s[kk, b] - cost_s[kk, b]))
            total = own_w
            for tw in range(at, end):
                total += math.exp(-0.5 * (cost_s[kk, cols[tw]] - cost_s[kk, b]))
            w = own_w / total
            for a in range(6):
                for c in range(6):
                    acc[a, c] = w * cov[kk, a, c]
            for tw in range(at, end):
                j = cols[tw]
                w = math.exp(-0.5 * (cost_s[kk, j] - cost_s[kk, b])) / total
                own = finite(twin_cov[tw])
                # The twin's offset from the best: position, then the left rotation offset.
                for a in range(3):
                    off[a] = pos_s[kk, j, a] - pos_s[kk, b, a]
                times_transpose(rot_s[kk, j], rot_s[kk, b], rel)
                log(rel, off[3:])
                for a in range(6):
                    for c in range(6):
                        acc[a, c] += w * ((twin_cov[tw, a, c] if own else cov[kk, a, c])
                                          + off[a] * off[c])
            for a in range(6):
                for c in range(6):
                    cov[kk, a, c] = acc[a, c]
        at = end


@jit()
def apart_epochs(jac_b, sw, has_prior, prior_info, pos_m, pos_b, rot_m, rot_b, apart):
    """
    Fill apart (K,): the step from each best to its mirror image costs more than the band.

    The cost of the step off = (position offset, left rotation offset) in the best's own
    information (ranges and prior): off^T I off > AMBIGUITY_CHI2.
    """
    ws = np.empty((2, 6, 6))
    info, rel = ws[0], ws[1, :3, :3]
    off = ws[1, 3]
    for kk in range(len(apart)):
        information(jac_b[kk], sw[kk], info)
        if has_prior:
            for a in range(6):
                for c in range(6):
                    info[a, c] += prior_info[kk, a, c]
        for a in range(3):
            off[a] = pos_m[kk, a] - pos_b[kk, a]
        times_transpose(rot_m[kk], rot_b[kk], rel)
        log(rel, off[3:])
        q = 0.0
        for a in range(6):
            row = 0.0
            for c in range(6):
                row += info[a, c] * off[c]
            q += row * off[a]
        apart[kk] = q > AMBIGUITY_CHI2
