"""
The ambiguity / twin policy: which other minima are twins, which were ruled out, and how.

Coplanar anchors give every pose a mirror twin about their plane; flat tags over them make it
exact (identical ranges). Here: the masks that tell a twin from the best minimum and from its
own copies, the height-held re-solve of an exact twin (what the priors hold against it is the
evidence), the decision per epoch (ruled out by a prior, the data, the half-space or
continuity, or left open), and the mixture covariance that covers an open twin.
"""

import math
from typing import Optional

import numpy as np

from uwb_relpose.core import geometry
from uwb_relpose.core.layout import Layout
from uwb_relpose.core.starts import _mirror_pose
from uwb_relpose.kernels.covariance import _finite, _information
from uwb_relpose.kernels.lm import (_borrowed, _eigh_into, _jit, _keep_alive, _log, kernel_array,
                                    levenberg_marquardt, STATUS_CONVERGED)


# Two minima closer than this in chi-square are not told apart by the data: a likelihood ratio
# below e^(4/2) ~ 7 is weak evidence, so such a pair is reported as an ambiguity.
AMBIGUITY_CHI2 = 4.0


# A mirror twin is not called ruled out before its cost is this much higher (likelihood ratio
# e^(9/2) ~ 90): once ruled out, continuity carries that choice on, so weak evidence (a
# slight tilt against gravity) must not make it. Up to it the twin stays in the mixture.
MIRROR_CHI2 = 9.0


# A minimum within this many metres of the anchors' plane sits on it (the solver lifts a
# start off the plane when its best lands this close, see solver._solve).
ON_PLANE = 1e-3


# Anchors thinner than this fraction of their spread count as near-coplanar for half_space:
# their mirror twin is then a separate minimum close in cost, which the choice of side rules
# out; for anchors that span 3-D there is no twin and the "plane" is arbitrary.
NEAR_COPLANAR_RATIO = 0.1


def anchors_nearly_coplanar(layout: Layout) -> bool:
    """Return True if the anchors' thickness is at most NEAR_COPLANAR_RATIO of their spread."""
    def near():
        thick, _, cen = geometry.planar_thickness(layout.anchors)
        spread = float(np.max(np.linalg.norm(layout.anchors - cen, axis=-1)))
        return layout.checked_coplanar() or thick <= NEAR_COPLANAR_RATIO * 2.0 * spread
    return layout._once('near_coplanar', near)


def layout_twin_exact(layout: Layout) -> bool:
    """
    Return True if every pose has a mirror twin with identical ranges (flat tags and anchors).

    Coplanar anchors reflect the tags about their plane; the reflection of a flat tag set is
    the same set turned (a rigid motion), so the twin is exact and no data can tell it apart.
    """
    return bool(layout.checked_coplanar() and layout.checked_tags_coplanar())


def _height_held_basis(layout: Layout, k: int) -> np.ndarray:
    """Return (K, 6, 5): every direction but translation across the anchors' plane."""
    def held():
        normal, _ = layout.anchor_plane()
        e1 = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(normal, e1)
        b = np.zeros((6, 5))
        b[:3, 0], b[:3, 1] = e1, e2
        b[3:, 2:] = np.eye(3)
        return b
    return np.repeat(layout._once('height_held', held)[None], k, 0)


def _half_space_mask(layout, pos_s, half_space):
    """Return (K, S) True where a solution lies on the wanted side of the anchors' plane."""
    if half_space == 'auto':
        return np.ones(pos_s.shape[:2], bool)
    normal, centroid = layout.anchor_plane()
    normal = normal if normal[2] >= 0.0 else -normal      # "above" is towards +z of FG
    side = (pos_s - centroid) @ normal
    return side >= 0.0 if half_space == 'above' else side <= 0.0


@_jit()
def _side(pos, normal, centroid):
    """Return the side (+1, -1; 0 within ON_PLANE, NaN if undefined) of pos about a plane."""
    h = (pos[0] - centroid[0]) * normal[0] + (pos[1] - centroid[1]) * normal[1] + \
        (pos[2] - centroid[2]) * normal[2]
    if abs(h) < ON_PLANE:
        return 0.0
    return 1.0 if h > 0.0 else -1.0 if h < 0.0 else math.nan


@_jit()
def _twin_row(pos_s, rot_s, cost_s, kk, b, jac_b, sw_k, strict, normal, centroid, distinct,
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
    _information(jac_b, sw_k, info)
    lam = math.nan
    if _finite(info):
        _eigh_into(info, 6, vals, scratch, vecs)
        lam = vals[0]
    sig = 1.0 / math.sqrt(lam if lam != lam or lam > 1e-300 else 1e-300)
    lim_p0 = 5.0 * sig if not 5.0 * sig > 1.0 else 1.0
    lim_r0 = 5.0 * sig if not 5.0 * sig > 0.5 else 0.5
    side_b = _side(pos_s[kk, b], normal, centroid) if strict else 0.0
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
        _log(rel, phi)
        drot = math.sqrt(phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2])
        lim_p, lim_r, band = lim_p0, lim_r0, AMBIGUITY_CHI2
        if strict:
            side = _side(pos_s[kk, j], normal, centroid)
            if side != side_b and side != 0.0 and side_b != 0.0:
                lim_p = lim_r = 1e-4
                band = MIRROR_CHI2
        distinct[j] = dpos > lim_p + 1e-6 or drot > lim_r + 1e-6
        close[j] = cost_s[kk, j] - cost_s[kk, b] <= band


@_jit()
def _times_transpose(r, r0, out):
    """Write r r0^T (3x3) into out: the left rotation offset of r from r0, before its log."""
    for a in range(3):
        for c in range(3):
            out[a, c] = r[a, 0] * r0[c, 0] + r[a, 1] * r0[c, 1] + r[a, 2] * r0[c, 2]


# How decide() says a mirror twin was ruled out (its kernel's codes, in order).
RESOLUTIONS = ('', 'prior', 'data', 'half_space', 'continuity')


@_jit()
def _plane_sign(pos, normal, centroid):
    """Return the sign (+1, -1, 0; NaN if undefined) of pos's height above a plane."""
    h = (pos[0] - centroid[0]) * normal[0] + (pos[1] - centroid[1]) * normal[1] + \
        (pos[2] - centroid[2]) * normal[2]
    return 1.0 if h > 0.0 else -1.0 if h < 0.0 else 0.0 if h == 0.0 else math.nan


@_jit()
def _decide_epochs(pos_s, rot_s, cost_s, conv_s, jac_s, hyp_major, sw, best, allowed, apart,
                   exact, has_priors, carry, has_carry, mirror, normal, centroid, cand, code):
    """
    Run decide() per epoch: best (updated in place), cand (K, S), resolution codes (K,).

    jac_s: the Jacobians (K, S, m, n, 6), or (S, K, m, n, 6) where hyp_major (the layout in
    which a warm batch appends its few retried epochs' hypotheses).
    """
    k, s = cost_s.shape
    owner = np.empty((4, 6, 6))
    ws = _borrowed(owner)
    info, vecs, rel, vec = ws[0], ws[1], ws[2], ws[3]
    phi, vals, scratch = vec[0], vec[1], vec[2]
    rows = np.empty((2, s), np.bool_)
    wr = _borrowed(rows)
    distinct, close = wr[0], wr[1]
    for kk in range(k):
        b = best[kk]
        # Only an epoch with a converged minimum besides the best can have a twin (the others
        # hold unconverged copies).
        other = False
        for j in range(s):
            other = other or (conv_s[kk, j] and j != b)
        if other:
            _twin_row(pos_s, rot_s, cost_s, kk, b, jac_s[b, kk] if hyp_major else jac_s[kk, b],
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
            side_b = _plane_sign(pos_s[kk, b], normal, centroid)
            across = False
            for j in range(s):
                acr = cand[kk, j] and _plane_sign(pos_s[kk, j], normal, centroid) != side_b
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
    _keep_alive(owner)
    _keep_alive(rows)


@_jit()
def _twin_set(pos_s, rot_s, cand, keep):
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


def twin_set(pos_s, rot_s, cand) -> np.ndarray:
    """Return (K, S): the open twins cand without copies of the same minimum (see _twin_set)."""
    keep = np.empty(cand.shape, np.bool_)
    _twin_set(kernel_array(pos_s), kernel_array(rot_s), _flags(cand, 0), keep)
    return keep


@_jit()
def _mixture_epochs(pos_s, rot_s, cost_s, best, rows, cols, cov, twin_cov):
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
    owner = np.empty((3, 6, 6))
    ws = _borrowed(owner)
    acc, rel = ws[0], ws[1, :3, :3]
    off = ws[2, 0]
    pos_s, rot_s, cost_s, best = _borrowed(pos_s), _borrowed(rot_s), _borrowed(cost_s), \
        _borrowed(best)
    rows, cols, cov, twin_cov = _borrowed(rows), _borrowed(cols), _borrowed(cov), \
        _borrowed(twin_cov)
    t = len(rows)
    at = 0
    while at < t:
        kk = rows[at]
        end = at
        while end < t and rows[end] == kk:
            end += 1
        b = best[kk]
        if _finite(cov[kk]):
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
                own = _finite(twin_cov[tw])
                # The twin's offset from the best: position, then the left rotation offset.
                for a in range(3):
                    off[a] = pos_s[kk, j, a] - pos_s[kk, b, a]
                _times_transpose(rot_s[kk, j], rot_s[kk, b], rel)
                _log(rel, off[3:])
                for a in range(6):
                    for c in range(6):
                        acc[a, c] += w * ((twin_cov[tw, a, c] if own else cov[kk, a, c])
                                          + off[a] * off[c])
            for a in range(6):
                for c in range(6):
                    cov[kk, a, c] = acc[a, c]
        at = end
    _keep_alive(owner)


def mixture_covariances(pos_s, rot_s, cost_s, best, rows, cols, cov, twin_cov) -> None:
    """Widen cov (K, 6, 6) in place to each epoch's twin mixture (see _mixture_epochs)."""
    f64 = kernel_array
    if not (type(cov) is np.ndarray and cov.dtype == np.float64 and cov.flags.carray):
        raise ValueError('cov: must be a writable C-ordered float64 array (written in place)')
    _mixture_epochs(f64(pos_s), f64(rot_s), f64(cost_s), np.ascontiguousarray(best, np.int64),
                    np.ascontiguousarray(rows, np.int64), np.ascontiguousarray(cols, np.int64),
                    cov, f64(twin_cov))


@_jit()
def _apart_epochs(jac_b, sw, has_prior, prior_info, pos_m, pos_b, rot_m, rot_b, apart):
    """
    Fill apart (K,): the step from each best to its mirror image costs more than the band.

    The cost of the step off = (position offset, left rotation offset) in the best's own
    information (ranges and prior): off^T I off > AMBIGUITY_CHI2.
    """
    owner = np.empty((2, 6, 6))
    ws = _borrowed(owner)
    info, rel = ws[0], ws[1, :3, :3]
    off = ws[1, 3]
    for kk in range(len(apart)):
        _information(jac_b[kk], sw[kk], info)
        if has_prior:
            for a in range(6):
                for c in range(6):
                    info[a, c] += prior_info[kk, a, c]
        for a in range(3):
            off[a] = pos_m[kk, a] - pos_b[kk, a]
        _times_transpose(rot_m[kk], rot_b[kk], rel)
        _log(rel, off[3:])
        q = 0.0
        for a in range(6):
            row = 0.0
            for c in range(6):
                row += info[a, c] * off[c]
            q += row * off[a]
        apart[kk] = q > AMBIGUITY_CHI2
    _keep_alive(owner)


_NO_INFO = np.zeros((1, 6, 6))


def exact_twin(layout: Layout, pos_b, rot_b, jac_b, d0, sw, free, tilt, level, basis, loss,
               loss_scale, priors, max_iterations, image: Optional[tuple] = None):
    """
    Return (the exact twin's LM outputs, each (K, 1, ...), apart (K,)) for the best minima.

    Flat tags over flat anchors: the best's mirror image fits the ranges exactly as well. The
    twin is that image re-solved with its height across the plane held, every other direction
    free: what the priors still hold against it then is the evidence (a rotation that gravity
    dislikes is free to turn; an altitude prior is not satisfied on the wrong side whatever
    the rest does). A free re-solve could drift back across a flat valley and pass for
    evidence that is not there. apart: the image is farther from the best than the ambiguity
    band in the data's own metric. image: the best's mirror image (_mirror_pose's answer for
    the same arguments) when the caller has it already.
    """
    k = len(pos_b)
    tm, cm = _mirror_pose(layout, pos_b, rot_b, free, tilt, level) if image is None else image
    # Apart in the data's own metric: the quadratic cost of the step to the mirror image
    # (off^T I off) beyond the ambiguity band. A mirror image within the best's own
    # uncertainty (the twins merged near the anchors' plane) cannot be ruled out: it stays a
    # candidate, whose small offset hardly widens the mixture.
    apart = np.empty(k, np.bool_)
    f64 = kernel_array
    _apart_epochs(f64(jac_b), f64(sw), priors is not None,
                  f64(priors.information(rot_b)) if priors is not None else _NO_INFO,
                  f64(tm), f64(pos_b), f64(cm), f64(rot_b), apart)
    held = _height_held_basis(layout, k) if basis is None else None
    if held is None:
        # 4-DOF: the image as it is. No iterations: the kernel evaluates the cost, Jacobian
        # and residuals there.
        more = list(levenberg_marquardt(layout.tags, layout.anchors, d0, sw, tm, cm, basis,
                                        loss, loss_scale, priors, 0))
        more[4] = np.full(k, STATUS_CONVERGED)
    else:
        more = levenberg_marquardt(layout.tags, layout.anchors, d0, sw, tm, cm, held, loss,
                                   loss_scale, priors, max_iterations)
    return [a[:, None] for a in more], apart


def decide(layout: Layout, pos_s, rot_s, cost_s, conv_s, jac_s, sw, best, allowed, apart,
           has_priors: bool, carry):
    """
    Return (best (K,), open twins (K, S) of the best, resolution text per epoch).

    The solutions (K, S, ...) of every hypothesis; with an exact twin (apart not None, from
    exact_twin) its column is the last. allowed: (K, S) on the half_space side. carry: None
    (uninformed) or (K,) whether the warm start's twin was ruled out before (continuity).
    """
    k = len(best)
    mirror_always = layout.checked_coplanar()
    if cost_s.shape[1] == 1 and not mirror_always:
        return best, np.zeros((k, 1), bool), [''] * k          # one minimum: nothing to decide
    # Per epoch (compiled, one pass):
    # - Twins: converged minima distinct from the best (_twin_row) within its band.
    # - Flat anchors (their mirror twin was solved): with flat tags the twin is exact, so only
    #   a twin minimum that the priors made clearly worse is evidence (one that merged with
    #   the best, near the anchors' plane, tells nothing): the last column, the height-held
    #   twin, is ruled out where it fits clearly worse, and its image goes with it. 3-D tags:
    #   a twin that fits clearly worse, or fell back onto the best, is ruled out by the
    #   priors or by the data. Other minima on the same side (a weakly held tilt) are
    #   ambiguities of their own, not the mirror twin's: only a candidate across the plane
    #   keeps the twin open.
    # - Twins outside the allowed half-space are ruled out by it.
    # - Continuity: once a twin was ruled out, one that fits no better than the tracked
    #   solution does not replace it. Only the caller knows whether the track was resolved.
    exact = apart is not None
    normal, centroid = layout.anchor_plane() if mirror_always else (_ZERO3, _ZERO3)
    out_best = np.array(best, np.int64)
    cand = np.empty(cost_s.shape, np.bool_)
    code = np.empty(k, np.int64)
    f64 = kernel_array
    # A warm batch's Jacobians may be laid out hypothesis-major (solver._append_hypotheses):
    # read them so rather than copy them (a warm batch of 10,000 spent 57 ms copying).
    hyp_major = not jac_s.flags.c_contiguous and np.moveaxis(jac_s, 1, 0).flags.c_contiguous
    jac = np.moveaxis(jac_s, 1, 0) if hyp_major else jac_s
    _decide_epochs(f64(pos_s), f64(rot_s), f64(cost_s), _flags(conv_s, k), f64(jac), hyp_major,
                   f64(sw), out_best, _flags(allowed, k), _flags(apart, k), exact,
                   bool(has_priors), _flags(carry, k), carry is not None, mirror_always,
                   f64(normal), f64(centroid), cand, code)
    return out_best, cand, [RESOLUTIONS[c] for c in code.tolist()]


_ZERO3 = np.zeros(3)


def _flags(a, k: int) -> np.ndarray:
    """Return a writable C-ordered bool array of a (None: K False; a bool: K copies of it)."""
    if type(a) is np.ndarray and a.dtype == np.bool_ and a.flags.c_contiguous and \
            a.flags.writeable:
        return a
    out = np.empty(np.shape(a) if a is not None and np.ndim(a) else (k,), np.bool_)
    out[...] = False if a is None else a
    return out


def warm_up() -> float:
    """Compile (or load from the cache) the twin kernels; return the seconds it took."""
    import time
    start = time.perf_counter()
    k, s, m, n = 1, 2, 3, 3
    cand, code = np.empty((k, s), np.bool_), np.empty(k, np.int64)
    flags = np.ones((k, s), np.bool_)
    _decide_epochs(np.zeros((k, s, 3)), np.tile(np.eye(3), (k, s, 1, 1)), np.zeros((k, s)),
                   flags, np.ones((k, s, m, n, 6)), False, np.ones((k, m, n)),
                   np.zeros(k, np.int64),
                   flags, flags[:, 0].copy(), True, True, flags[:, 0].copy(), True, True,
                   np.array([0.0, 0.0, 1.0]), np.zeros(3), cand, code)
    pos, rot = np.zeros((k, s, 3)), np.tile(np.eye(3), (k, s, 1, 1))
    twin_set(pos, rot, flags)
    _apart_epochs(np.ones((k, m, n, 6)), np.ones((k, m, n)), True, np.ones((k, 6, 6)),
                  pos[:, 0].copy(), pos[:, 1].copy(), rot[:, 0].copy(), rot[:, 1].copy(),
                  np.empty(k, np.bool_))
    mixture_covariances(pos, rot, np.zeros((k, s)), np.zeros(k, np.int64), np.zeros(1, np.int64),
                        np.ones(1, np.int64), np.ones((k, 6, 6)), np.ones((1, 6, 6)))
    return time.perf_counter() - start
