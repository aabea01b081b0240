"""
Compiled covariance kernel (numba): the published covariance of K estimates, one per loop.

The arithmetic of uwb_relpose.core.covariance (which documents what each term means and why it is
there): the CRLB over the observable directions, the link-bias and tilt consider terms, the
observed-information excess, the bound averaged over the estimate's sigma points and the
orbit chart's bend. One epoch is a few dozen 6x6 products, inverses and symmetric
eigen-decompositions; as numpy array calls each costs its interpreter overhead, here it costs
its arithmetic. test/covariance_reference.py states the same steps with numpy array
operations and test_covariance_kernel checks that the two agree epoch for epoch.

Inverses of information matrices go through a Cholesky factor, with the eigenvalue test of
the reference (smallest eigenvalue above UNOBSERVABLE_RCOND times the largest) decided by a
bound first: lambda_min >= 1 / tr(H^-1) and lambda_max <= tr(H), so when
1 / (tr(H) tr(H^-1)) exceeds the threshold the test passes without an eigen-decomposition;
otherwise the eigenvalues decide, as in the reference.
"""

import math
from typing import Optional

import numba
from numba import prange
import numpy as np

from uwb_relpose.core.crlb import UNOBSERVABLE_RCOND
from uwb_relpose.kernels.lm import (_borrowed, _cholesky_ok, _curvature, _eigh, _eigh_into,
                                    _exp_left, _jit, _keep_alive, _log, _PARALLEL_LOCK, _reduce,
                                    kernel_array as _f64, use_parallel)

# The orbit chart's sigma points turn about the host by at most this much (rad).
ORBIT_MAX_TURN = math.pi / 2
# The orbit chart is not taken closer than this to the host array's centre (m): the bearing
# it turns about is undefined there.
ORBIT_MIN_RADIUS = 1e-6
# A rotation direction whose variance exceeds this (rad^2, a std of one radian) is not
# determined by the data in any useful sense: on SO(3) the local Gaussian model of the CRLB
# means nothing there, and its tails would make the published covariance overconfident.
WEAK_ROTATION_VARIANCE = 1.0
# Sigma points of the averaged bound turn by at most this much about each axis (rad).
AVERAGED_MAX_TURN = 1.0


# ----------------------------------------------------------------------------- 6x6 algebra
@_jit()
def _spd_inverse(a, p, low, out):
    """
    Invert the leading p x p block of a symmetric a into out via Cholesky; return status.

    0: positive definite and well conditioned by the trace bound (see the module's text);
    1: positive definite, the bound inconclusive (the caller asks the eigenvalues);
    2: not positive definite (out is undefined).
    """
    if not _cholesky_ok(a, p, low):
        return 2
    # out = L^-T L^-1: first L^-1 into the strict upper part of low's transpose, via out.
    for j in range(p):
        out[j, j] = 1.0 / low[j, j]
        for i in range(j + 1, p):
            s = 0.0
            for k in range(j, i):
                s -= low[i, k] * out[k, j]
            out[i, j] = s / low[i, i]
    # out[i, j] (i >= j) now holds L^-1; form (L^-1)^T L^-1 in place, row by row from the top.
    for i in range(p):
        for j in range(i, p):
            s = 0.0
            for k in range(j, p):
                s += out[k, i] * out[k, j]
            low[i, j] = s
    trace_a = 0.0
    trace_inv = 0.0
    for i in range(p):
        trace_a += a[i, i]
        for j in range(i, p):
            out[i, j] = low[i, j]
            out[j, i] = low[i, j]
        trace_inv += out[i, i]
    if trace_inv * trace_a * UNOBSERVABLE_RCOND < 1.0:
        return 0
    return 1


@_jit()
def _well_conditioned(a, p):
    """Return True where the eigenvalues of a[:p, :p] pass the reference's rcond test."""
    vals, _ = _eigh(a, p)
    return bool(vals[0] > UNOBSERVABLE_RCOND * vals[p - 1])


@_jit()
def _information_inverse(a, p, low, out):
    """Return True (and a[:p, :p]^-1 in out) where a passes the rcond test, else False."""
    status = _spd_inverse(a, p, low, out)
    if status == 2:
        return False
    return status == 0 or _well_conditioned(a, p)


@_jit()
def _finite(a):
    """Return True if every entry of the 2-D array a is finite."""
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            if not math.isfinite(a[i, j]):
                return False
    return True


@_jit()
def _symmetrize(a):
    """Replace a (6, 6) by its symmetric part (a + a^T) / 2, in place."""
    for i in range(6):
        for j in range(i + 1, 6):
            s = 0.5 * (a[i, j] + a[j, i])
            a[i, j] = s
            a[j, i] = s


@_jit()
def _positive_part_begin(cov, extra, low, neg, eig, slot):
    """
    Start adding the positive part of the symmetric part of extra (6, 6) to cov.

    Definite cases are done here without an eigen-decomposition: a positive definite extra
    is its own positive part (added now), a negative definite one has none (a Cholesky
    factor decides each); a non-finite one adds nothing. Otherwise extra goes into eigen
    lane `slot` and True is returned: _positive_part_end adds it after the lanes are solved.
    low and neg (6, 6) are scratch.
    """
    _symmetrize(extra)
    if not _finite(extra):
        return False
    if _cholesky_ok(extra, 6, low):
        for i in range(6):
            for j in range(6):
                cov[i, j] += extra[i, j]
        return False
    for i in range(6):
        for j in range(6):
            neg[i, j] = -extra[i, j]
    if _cholesky_ok(neg, 6, low):
        return False
    _eig_load(eig, slot, extra)
    return True


@_jit()
def _positive_part_end(cov, eig, slot):
    """Add the eigen-components of eigen lane `slot` with positive eigenvalues to cov."""
    S = EIGEN_LANES
    for k in range(6):
        val = eig[(_E_A + 7 * k) * S + slot]
        if val > 0.0:
            for i in range(6):
                vi = val * eig[(_E_V + 6 * i + k) * S + slot]
                for j in range(6):
                    cov[i, j] += vi * eig[(_E_V + 6 * j + k) * S + slot]


@_jit()
def _sandwich(a, m, out, tmp):
    """Write a m a^T into out (6x6 each); tmp is scratch."""
    for i in range(6):
        for j in range(6):
            s = 0.0
            for k in range(6):
                s += a[i, k] * m[k, j]
            tmp[i, j] = s
    for i in range(6):
        for j in range(6):
            s = 0.0
            for k in range(6):
                s += tmp[i, k] * a[j, k]
            out[i, j] = s


@_jit()
def _inverse_general(a, out, tmp):
    """
    Invert a (6, 6) by Gauss-Jordan with partial pivoting into out; return False if singular.

    tmp is scratch.
    """
    for i in range(6):
        for j in range(6):
            tmp[i, j] = a[i, j]
            out[i, j] = 1.0 if i == j else 0.0
    for col in range(6):
        piv = col
        for i in range(col + 1, 6):
            if abs(tmp[i, col]) > abs(tmp[piv, col]):
                piv = i
        if not tmp[piv, col] != 0.0:           # also NaN: the chart is undefined here
            return False
        if piv != col:
            for k in range(6):
                tmp[col, k], tmp[piv, k] = tmp[piv, k], tmp[col, k]
                out[col, k], out[piv, k] = out[piv, k], out[col, k]
        inv = 1.0 / tmp[col, col]
        for k in range(6):
            tmp[col, k] *= inv
            out[col, k] *= inv
        for i in range(6):
            if i != col:
                fac = tmp[i, col]
                if fac != 0.0:
                    for k in range(6):
                        tmp[i, k] -= fac * tmp[col, k]
                        out[i, k] -= fac * out[col, k]
    return True


# ----------------------------------------------------------------------------- the model
@_jit()
def _information(jac, sw, out):
    """Write J^T W J = sum_ij (sw_ij g_ij)(sw_ij g_ij)^T of one epoch (jac (m, n, 6)) into out."""
    out[:, :] = 0.0
    for i in range(sw.shape[0]):
        for j in range(sw.shape[1]):
            w = sw[i, j]
            if w == 0.0:
                continue
            for a in range(6):
                ga = jac[i, j, a] * w
                for b in range(6):
                    out[a, b] += ga * jac[i, j, b] * w


# ----------------------------------------------------------------------------- sigma lanes
# The averaged bound's 12 sigma points are 12 independent copies of the same arithmetic: the
# range information at a pose and its inverse. They run side by side in SIMD lanes. One flat
# array (`lanes`) holds every quantity as rows of SIGMA_LANES values, lane s of row r at
# r * SIGMA_LANES + s: the positions (3 rows), rotations (9), then (6, 6) matrices of 36 rows
# each, row-major. Everything in one array at fixed offsets lets the compiler see that the
# rows do not overlap; the lane loops run to a count read at run time (the array's length),
# since a constant count of 12 is unrolled into scalar code instead. Each lane's inverse does
# _spd_inverse's operations in its order, so it is the same to the bit.
# Four spare lanes make 16, four vectors of four: with 12 the compiled lane loops ran partly
# in their scalar remainder (the inverse took 1.4 instead of 1.0 us).
SIGMA_LANES = 16
_L_POS, _L_ROT, _L_INFO, _L_LOW, _L_LINV, _L_INV = 0, 3, 12, 48, 84, 120
_L_STATUS = 156
_L_ROWS = 157


@_jit(error_model='numpy')
def _lane_information(tags, anchors, swk, lanes, prior, has_prior):
    """
    Write each lane's range information (+ prior) into its _L_INFO matrix (see above).

    The lanes' poses are rows _L_POS (t) and _L_ROT (C, row-major); per lane the
    information is sum_ij sw_ij^2 g_ij g_ij^T with g = [u, q x u], q = C p_i (u the unit
    vector from anchor j to tag i), its upper triangle summed and then mirrored.
    """
    ns = lanes.shape[0] // _L_ROWS
    S = SIGMA_LANES
    m, n = swk.shape
    for r in range(36 * S):
        lanes[_L_INFO * S + r] = 0.0
    for i in range(m):
        p0, p1, p2 = tags[i, 0], tags[i, 1], tags[i, 2]
        for j in range(n):
            w = swk[i, j]
            if w == 0.0:
                continue
            b0, b1, b2 = anchors[j, 0], anchors[j, 1], anchors[j, 2]
            for s in range(ns):
                R, T, H = _L_ROT * S + s, _L_POS * S + s, _L_INFO * S + s
                q0 = lanes[R] * p0 + lanes[R + S] * p1 + lanes[R + 2 * S] * p2
                q1 = lanes[R + 3 * S] * p0 + lanes[R + 4 * S] * p1 + lanes[R + 5 * S] * p2
                q2 = lanes[R + 6 * S] * p0 + lanes[R + 7 * S] * p1 + lanes[R + 8 * S] * p2
                d0 = lanes[T] + q0 - b0
                d1 = lanes[T + S] + q1 - b1
                d2 = lanes[T + 2 * S] + q2 - b2
                r = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
                inv = 1.0 / (1e-12 if 1e-12 > r else r)         # max(r, 1e-12), NaN kept
                u0, u1, u2 = d0 * inv, d1 * inv, d2 * inv
                g0, g1, g2 = u0 * w, u1 * w, u2 * w
                g3 = (q1 * u2 - q2 * u1) * w
                g4 = (q2 * u0 - q0 * u2) * w
                g5 = (q0 * u1 - q1 * u0) * w
                lanes[H + 0 * S] += g0 * g0
                lanes[H + 1 * S] += g0 * g1
                lanes[H + 2 * S] += g0 * g2
                lanes[H + 3 * S] += g0 * g3
                lanes[H + 4 * S] += g0 * g4
                lanes[H + 5 * S] += g0 * g5
                lanes[H + 7 * S] += g1 * g1
                lanes[H + 8 * S] += g1 * g2
                lanes[H + 9 * S] += g1 * g3
                lanes[H + 10 * S] += g1 * g4
                lanes[H + 11 * S] += g1 * g5
                lanes[H + 14 * S] += g2 * g2
                lanes[H + 15 * S] += g2 * g3
                lanes[H + 16 * S] += g2 * g4
                lanes[H + 17 * S] += g2 * g5
                lanes[H + 21 * S] += g3 * g3
                lanes[H + 22 * S] += g3 * g4
                lanes[H + 23 * S] += g3 * g5
                lanes[H + 28 * S] += g4 * g4
                lanes[H + 29 * S] += g4 * g5
                lanes[H + 35 * S] += g5 * g5
    for a in range(6):
        for b in range(a):
            H, src = (_L_INFO + 6 * a + b) * S, (_L_INFO + 6 * b + a) * S
            for s in range(ns):
                lanes[H + s] = lanes[src + s]
    if has_prior:
        for a in range(6):
            for b in range(6):
                H, pab = (_L_INFO + 6 * a + b) * S, prior[a, b]
                for s in range(ns):
                    lanes[H + s] += pab


@_jit(error_model='numpy')
def _lane_inverse(lanes):
    """
    Invert each lane's _L_INFO matrix into _L_INV as _spd_inverse does; status in _L_STATUS.

    The status is _spd_inverse's (0 conditioned by the trace bound, 1 bound inconclusive,
    2 not positive definite: _L_INV undefined). A lane that fails carries NaN through
    instead of stopping, and is marked.
    """
    ns = lanes.shape[0] // _L_ROWS
    S = SIGMA_LANES
    A, L, V, X, ST = _L_INFO * S, _L_LOW * S, _L_LINV * S, _L_INV * S, _L_STATUS * S
    for s in range(ns):
        lanes[ST + s] = 0.0
    # Each entry below takes its terms in _spd_inverse's order; the loops are ordered so
    # that consecutive lane loops update different entries (independent chains).
    # The Cholesky factor L (_cholesky_ok), a lane whose pivot is not positive marked 2.
    for j in range(6):
        for i in range(j, 6):
            ij = (6 * i + j) * S
            for s in range(ns):
                lanes[L + ij + s] = lanes[A + ij + s]
        for k in range(j):
            jk = (6 * j + k) * S
            for i in range(j, 6):
                ij, ik = (6 * i + j) * S, (6 * i + k) * S
                for s in range(ns):
                    lanes[L + ij + s] -= lanes[L + ik + s] * lanes[L + jk + s]
        jj = 7 * j * S
        for s in range(ns):
            piv = lanes[L + jj + s]
            if not piv > 0.0:
                lanes[ST + s] = 2.0
            lanes[L + jj + s] = math.sqrt(piv)
        for i in range(j + 1, 6):
            ij = (6 * i + j) * S
            for s in range(ns):
                lanes[L + ij + s] = lanes[L + ij + s] / lanes[L + jj + s]
    # L^-1 (lower triangle of V), row by row, all columns of a row together.
    for i in range(6):
        ii = 7 * i * S
        for s in range(ns):
            lanes[V + ii + s] = 1.0 / lanes[L + ii + s]
        for j in range(i):
            ij = (6 * i + j) * S
            for s in range(ns):
                lanes[V + ij + s] = 0.0
        for k in range(i):
            ik = (6 * i + k) * S
            for j in range(k + 1):
                ij, kj = (6 * i + j) * S, (6 * k + j) * S
                for s in range(ns):
                    lanes[V + ij + s] -= lanes[L + ik + s] * lanes[V + kj + s]
        for j in range(i):
            ij = (6 * i + j) * S
            for s in range(ns):
                lanes[V + ij + s] = lanes[V + ij + s] / lanes[L + ii + s]
    # (L^-1)^T L^-1 into the upper triangle of X, then mirrored.
    for r in range(36 * S):
        lanes[X + r] = 0.0
    for k in range(6):
        for j in range(k + 1):
            kj = (6 * k + j) * S
            for i in range(j + 1):
                ij, ki = (6 * i + j) * S, (6 * k + i) * S
                for s in range(ns):
                    lanes[X + ij + s] += lanes[V + ki + s] * lanes[V + kj + s]
    for i in range(6):
        for j in range(i + 1, 6):
            ij, ji = (6 * i + j) * S, (6 * j + i) * S
            for s in range(ns):
                lanes[X + ji + s] = lanes[X + ij + s]
    # The trace bound, with _spd_inverse's sums in its order.
    for s in range(ns):
        trace_a = 0.0
        trace_inv = 0.0
        for i in range(6):
            trace_a += lanes[A + 7 * i * S + s]
        for i in range(6):
            trace_inv += lanes[X + 7 * i * S + s]
        if lanes[ST + s] == 0.0 and not trace_inv * trace_a * UNOBSERVABLE_RCOND < 1.0:
            lanes[ST + s] = 1.0


# ----------------------------------------------------------------------------- eigen lanes
# Each epoch's published covariance takes five symmetric 6x6 eigen-decompositions, one after
# the other (each needs the result of the one before). A block of up to EIGEN_LANES epochs
# goes through them stage by stage, so each stage's decompositions are independent and run
# side by side in SIMD lanes: cyclic Jacobi rotations, whose arithmetic does not branch on
# the data (the QL iteration's does). Layout as for the sigma lanes: row r, lane s at
# r * EIGEN_LANES + s; the matrix's upper triangle in rows _E_A.. (the eigenvalues end on its
# diagonal), the eigenvectors as the columns of rows _E_V.. (row-major). A lane that has
# converged is frozen (its rotations are exactly the identity), so each lane's result
# depends only on its own matrix: not on the other epochs of its block, nor on the threads.
# One lane alone runs in scalar code at 4x the QL solver's time, so calls of fewer than
# EIGEN_LANES_MIN_EPOCHS epochs (a single solve, a Tracker's pose and twin) use the QL solver.
EIGEN_LANES = 16
EIGEN_LANES_MIN_EPOCHS = 16
_E_A, _E_V, _E_C, _E_S, _E_ACTIVE, _E_TURNED = 0, 36, 72, 73, 74, 75
_E_ROWS = 76
_E_SWEEPS = 40
_E_EPS2 = (2.0 ** -53) ** 2


@_jit()
def _eig_load(eig, slot, a):
    """Put the symmetric a (6, 6) into eigen lane `slot` (the upper triangle is read)."""
    S = EIGEN_LANES
    for i in range(6):
        for j in range(i, 6):
            eig[(_E_A + 6 * i + j) * S + slot] = a[i, j]


@_jit(error_model='numpy')
def _lane_eigh(eig, ns):
    """
    Diagonalise the matrices of eigen lanes 0..ns-1 by cyclic Jacobi rotations.

    A rotation (p, q) is skipped where a_pq^2 <= eps^2 |a_pp a_qq| (eps = 2^-53: relative to
    the diagonal, so small eigenvalues keep their accuracy); a lane with a sweep of skipped
    rotations has converged and is frozen.
    """
    S = EIGEN_LANES
    for r in range(36):
        one = 1.0 if r // 6 == r % 6 else 0.0
        for s in range(ns):
            eig[(_E_V + r) * S + s] = one
    for s in range(ns):
        eig[_E_ACTIVE * S + s] = 1.0
    for _ in range(_E_SWEEPS):
        for s in range(ns):
            eig[_E_TURNED * S + s] = 0.0
        for p in range(5):
            for q in range(p + 1, 6):
                PQ, PP, QQ = (_E_A + 6 * p + q) * S, (_E_A + 7 * p) * S, (_E_A + 7 * q) * S
                for s in range(ns):
                    apq = eig[PQ + s]
                    app = eig[PP + s]
                    aqq = eig[QQ + s]
                    turn = apq * apq > _E_EPS2 * abs(app * aqq) and \
                        eig[_E_ACTIVE * S + s] != 0.0
                    dif = aqq - app
                    num = 2.0 * apq if dif >= 0.0 else -2.0 * apq
                    t = num / (abs(dif) + math.sqrt(dif * dif + 4.0 * apq * apq))
                    t = t if turn else 0.0
                    c = 1.0 / math.sqrt(t * t + 1.0)
                    eig[_E_C * S + s] = c
                    eig[_E_S * S + s] = t * c
                    eig[PP + s] = app - t * apq
                    eig[QQ + s] = aqq + t * apq
                    eig[PQ + s] = 0.0 if turn else apq
                    eig[_E_TURNED * S + s] += 1.0 if turn else 0.0
                for r in range(6):
                    if r == p or r == q:
                        continue
                    RP = (_E_A + 6 * min(r, p) + max(r, p)) * S
                    RQ = (_E_A + 6 * min(r, q) + max(r, q)) * S
                    for s in range(ns):
                        c, sn = eig[_E_C * S + s], eig[_E_S * S + s]
                        arp, arq = eig[RP + s], eig[RQ + s]
                        eig[RP + s] = c * arp - sn * arq
                        eig[RQ + s] = sn * arp + c * arq
                for r in range(6):
                    RP, RQ = (_E_V + 6 * r + p) * S, (_E_V + 6 * r + q) * S
                    for s in range(ns):
                        c, sn = eig[_E_C * S + s], eig[_E_S * S + s]
                        vrp, vrq = eig[RP + s], eig[RQ + s]
                        eig[RP + s] = c * vrp - sn * vrq
                        eig[RQ + s] = sn * vrp + c * vrq
        active = 0
        for s in range(ns):
            if eig[_E_TURNED * S + s] == 0.0:
                eig[_E_ACTIVE * S + s] = 0.0
            active += 1 if eig[_E_ACTIVE * S + s] != 0.0 else 0
        if active == 0:
            break


@_jit()
def _eig_solve(eig, ns, lanes, need, ws6):
    """
    Diagonalise eigen lanes 0..ns-1 (where need): side by side (lanes) or by the QL solver.

    Either way the eigenvalues end on the lanes' diagonals and the eigenvectors in their
    _E_V rows (unsorted). Side by side, every lane is diagonalised (those not needed hold
    finite leftovers of an earlier stage: no extra time in SIMD lanes). ws6[12:15] are
    scratch.
    """
    if lanes:
        _lane_eigh(eig, ns)
        return
    a, d, e, v = ws6[14], ws6[12, 0], ws6[12, 1], ws6[13]
    S = EIGEN_LANES
    for s in range(ns):
        if not need[s]:
            continue
        for i in range(6):
            for j in range(i, 6):
                a[i, j] = eig[(_E_A + 6 * i + j) * S + s]
                a[j, i] = a[i, j]
        _eigh_into(a, 6, d, e, v)
        for i in range(6):
            eig[(_E_A + 7 * i) * S + s] = d[i]
            for j in range(6):
                eig[(_E_V + 6 * i + j) * S + s] = v[i, j]


@_jit()
def _eig_sigma_point(eig, slot, s, pt):
    """Write the unscented sigma point s (0..11) of eigen lane `slot` into pt."""
    S = EIGEN_LANES
    j = s % 6
    scale = math.sqrt(max(eig[(_E_A + 7 * j) * S + slot], 0.0) * 6.0)
    if s >= 6:
        scale = -scale
    for i in range(6):
        pt[i] = scale * eig[(_E_V + 6 * i + j) * S + slot]


@_jit()
def _averaged_bound(cov, gain, tags, anchors, swk, pos, rot, has_prior, prior, ws6, ws3,
                    lanes, eig, slot):
    """
    Start adding what the bound averaged over cov's 12 sigma points exceeds gain (the CRLB) by.

    Eigen lane `slot` holds cov's eigen-decomposition; the excess goes into it in turn when
    its positive part needs one (returns True: see _positive_part_begin).
    """
    info, low = ws6[0], ws6[1]
    mean, pt = ws6[3], ws6[5, 1]
    rp = ws3[0]
    S = SIGMA_LANES
    for s in range(12):
        _eig_sigma_point(eig, slot, s, pt)
        for a in range(3):
            pt[3 + a] = min(max(pt[3 + a], -AVERAGED_MAX_TURN), AVERAGED_MAX_TURN)
            lanes[(_L_POS + a) * S + s] = pos[a] + pt[a]
        _exp_left(pt[3:], rot, rp)
        for a in range(3):
            for b in range(3):
                lanes[(_L_ROT + 3 * a + b) * S + s] = rp[a, b]
    for r in range(_L_INFO):            # the spare lanes repeat the first ones (unread)
        for s in range(12, S):
            lanes[r * S + s] = lanes[r * S + s - 12]
    _lane_information(tags, anchors, swk, lanes, prior, has_prior)
    _lane_inverse(lanes)
    for s in range(12):
        status = lanes[_L_STATUS * S + s]
        if status == 0.0:
            continue
        if status == 2.0:
            return False
        for a in range(6):
            for b in range(6):
                info[a, b] = lanes[(_L_INFO + 6 * a + b) * S + s]
        if not _well_conditioned(info, 6):
            return False
    for a in range(6):              # the upper triangle: the inverses are symmetric
        for b in range(a, 6):
            acc = 0.0
            row = (_L_INV + 6 * a + b) * S
            for s in range(12):
                acc += lanes[row + s]
            mean[a, b] = acc * (1.0 / 12.0) - gain[a, b]
            mean[b, a] = mean[a, b]
    return _positive_part_begin(cov, mean, low, info, eig, slot)


@_jit()
def _orbit_chart(cov, pos, center, ws6, geo, eig, slot):
    """
    Map cov into the orbit chart (see covariance.py) and put it into eigen lane `slot`.

    Returns False where the chart is undefined (nothing is added then). geo (4, 3) receives
    what _orbit_moment needs: v = pos - center, e1, e2, and rho in geo[3, 0].
    """
    m, minv, p_xi, tmp = ws6[0], ws6[1], ws6[2], ws6[4]
    v, u, e1, e2 = geo[0], ws6[7, 0, :3], geo[1], geo[2]
    for a in range(3):
        v[a] = pos[a] - center[a]
    rho = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if not rho > ORBIT_MIN_RADIUS:
        return False                # at the host array's centre the chart has no bearing
    geo[3, 0] = rho
    for a in range(3):
        u[a] = v[a] / rho
    # e1 = u x (z if |u_z| < 0.9 else x), normalised; e2 = u x e1.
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
            m[a, b] = 0.0
    for a in range(3):
        m[a, 0] = u[a]
        m[3 + a, 1] = e1[a]
        m[3 + a, 2] = e2[a]
        m[3 + a, 3 + a] = 1.0
    # -[v]x e = e x v
    m[0, 1], m[1, 1], m[2, 1] = (e1[1] * v[2] - e1[2] * v[1], e1[2] * v[0] - e1[0] * v[2],
                                 e1[0] * v[1] - e1[1] * v[0])
    m[0, 2], m[1, 2], m[2, 2] = (e2[1] * v[2] - e2[2] * v[1], e2[2] * v[0] - e2[0] * v[2],
                                 e2[0] * v[1] - e2[1] * v[0])
    if not _inverse_general(m, minv, tmp):
        return False
    _sandwich(minv, cov, p_xi, tmp)
    _symmetrize(p_xi)
    if not _finite(p_xi):
        return False
    _eig_load(eig, slot, p_xi)
    return True


@_jit()
def _orbit_moment(cov, geo, ws6, ws3, eig, slot):
    """
    Start adding what the orbit chart's sigma points' second moment exceeds cov by.

    Eigen lane `slot` holds the chart covariance's eigen-decomposition (see _orbit_chart);
    returns True where the excess goes into it in turn (see _positive_part_begin).
    """
    m, minv, moment = ws6[0], ws6[1], ws6[3]
    vec = ws6[6]
    pt, turn_vec, err = vec[1], vec[2], vec[3]
    v, e1, e2, rho = geo[0], geo[1], geo[2], geo[3, 0]
    S = EIGEN_LANES
    big = 0.0
    for k in range(6):
        big = max(big, abs(eig[(_E_A + 7 * k) * S + slot]))
    for k in range(6):
        if not eig[(_E_A + 7 * k) * S + slot] > -1e-12 * big:
            return False
    rel, eye = ws3[0], ws3[1]
    for a in range(3):
        for b in range(3):
            eye[a, b] = 1.0 if a == b else 0.0
    for a in range(6):
        for b in range(6):
            moment[a, b] = 0.0
    for s in range(12):
        _eig_sigma_point(eig, slot, s, pt)
        if s < 6:
            a1, a2 = pt[1], pt[2]
            norm_a = math.sqrt(a1 * a1 + a2 * a2)
            shrink = min(1.0, ORBIT_MAX_TURN / max(norm_a, 1e-300))
            a1 *= shrink
            a2 *= shrink
            for a in range(3):
                turn_vec[a] = e1[a] * a1 + e2[a] * a2
            turn, psi_rot = ws3[4 + s], ws3[10 + s]
            _exp_left(turn_vec, eye, turn)
            _exp_left(pt[3:], eye, psi_rot)
        else:
            # Point s is minus point s - 6 (clipped alike): its rotations are the transposes,
            # exp(-phi) = exp(phi)^T to the bit in the quaternion route.
            turn, psi_rot = ws3[2], ws3[3]
            for a in range(3):
                for b in range(3):
                    turn[a, b] = ws3[4 + s - 6][b, a]
                    psi_rot[a, b] = ws3[10 + s - 6][b, a]
        grow = 1.0 + pt[0] / rho
        for a in range(3):
            err[a] = (turn[a, 0] * v[0] + turn[a, 1] * v[1] + turn[a, 2] * v[2]) * grow - v[a]
        for a in range(3):
            for b in range(3):
                rel[a, b] = (turn[a, 0] * psi_rot[0, b] + turn[a, 1] * psi_rot[1, b]
                             + turn[a, 2] * psi_rot[2, b])
        _log(rel, err[3:])
        for a in range(6):              # the upper triangle of the symmetric second moment
            for b in range(a, 6):
                moment[a, b] += err[a] * err[b]
    for a in range(6):
        for b in range(a, 6):
            moment[a, b] = moment[a, b] * (1.0 / 12.0) - cov[a, b]
            moment[b, a] = moment[a, b]
    return _positive_part_begin(cov, moment, m, minv, eig, slot)


# ----------------------------------------------------------------------------- one epoch
@_jit()
def _epoch_head(kk, jac, sw, basis, use_basis, has_prior, prior, has_bias, bias, has_tilt,
                tilt_sd, has_curv, tags, res, d0, rot, out_crlb, out_cov, out_bad, out_vecs,
                ws6, ws3, wq, wmn, eig, slot):
    """
    Write epoch kk's CRLB, observability and covariance up to its pose terms.

    Returns 0 if the epoch is not observable, else 1, + 2 where the curvature term's positive
    part waits in eigen lane `slot` (see _positive_part_begin).
    """
    m, n = sw.shape[1], sw.shape[2]
    p = basis.shape[2] if use_basis else 6
    info, red, low, red_inv, gain, tmp = ws6[0], ws6[1], ws6[2], ws6[3], ws6[4], ws6[5]
    cov = out_cov[kk]
    # Information J^T W J (+ prior) and its reduction B^T H B to the free directions.
    _information(jac[kk], sw[kk], info)
    if has_prior:
        for a in range(6):
            for b in range(6):
                info[a, b] += prior[kk, a, b]
    _reduce(info, basis[kk if use_basis else 0], use_basis, p, red, tmp)
    observable = False
    for i in range(6):
        out_bad[kk, i] = False
    if _finite(red[:p, :p]):
        observable = _information_inverse(red, p, low, red_inv)
    if not observable:
        # The pseudo-inverse over the directions the eigenvalues hold (the reference's route).
        for i in range(6):
            for j in range(6):
                out_vecs[kk, i, j] = 1.0 if i == j else 0.0
        red_inv[:, :] = 0.0
        if _finite(red[:p, :p]):
            vals, vecs = _eigh(red, p)
            top = max(vals[p - 1], 0.0)
            for c in range(p):
                out_bad[kk, c] = not vals[c] > UNOBSERVABLE_RCOND * top
                for i in range(p):
                    out_vecs[kk, i, c] = vecs[i, c]
                if not out_bad[kk, c]:
                    for i in range(p):
                        for j in range(p):
                            red_inv[i, j] += vecs[i, c] * vecs[j, c] / vals[c]
        else:
            for c in range(p):
                out_bad[kk, c] = True
        observable = True
        for c in range(p):
            observable = observable and not out_bad[kk, c]
    # gain = B red_inv B^T (6, 6).
    if use_basis:
        for a in range(6):
            for c in range(p):
                s = 0.0
                for i in range(p):
                    s += basis[kk, a, i] * red_inv[i, c]
                tmp[a, c] = s
        for a in range(6):
            for b in range(6):
                s = 0.0
                for c in range(p):
                    s += tmp[a, c] * basis[kk, b, c]
                gain[a, b] = s
    else:
        gain[:, :] = red_inv[:6, :6]
    out_crlb[kk] = gain
    cov[:, :] = gain
    if has_bias:
        # + A Sigma_b A^T with A = gain J^T W: gain (sum_ij (sw^2 sb)^2 g g^T) gain.
        sb = ws6[6]
        sb[:, :] = 0.0
        for i in range(m):
            for j in range(n):
                w = sw[kk, i, j] * sw[kk, i, j] * bias[kk, i, j]
                if w == 0.0:
                    continue
                for a in range(6):
                    ga = jac[kk, i, j, a] * w
                    for b in range(6):
                        sb[a, b] += ga * jac[kk, i, j, b] * w
        _sandwich(gain, sb, red, tmp)
        for a in range(6):
            for b in range(6):
                cov[a, b] += red[a, b]
    if has_tilt and use_basis:
        # G = B_t - gain info B_t for two rotation directions across the yaw axis.
        up0, up1, up2 = basis[kk, 3, 3], basis[kk, 4, 3], basis[kk, 5, 3]
        if abs(up0) < 0.9:
            e1 = np.array([0.0, up2, -up1])
        else:
            e1 = np.array([-up2, 0.0, up0])
        e1 /= math.sqrt(e1[0] * e1[0] + e1[1] * e1[1] + e1[2] * e1[2])
        e2 = np.array([up1 * e1[2] - up2 * e1[1], up2 * e1[0] - up0 * e1[2],
                       up0 * e1[1] - up1 * e1[0]])
        for a in range(6):
            for c in range(6):
                s = 0.0
                for b in range(6):
                    s += gain[a, b] * info[b, c]
                tmp[a, c] = s
        g = np.empty((6, 2))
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
    if observable and has_curv and not use_basis:
        # The observed information's excess: where H - curvature is positive definite, what
        # its inverse exceeds the CRLB by.
        q, f, ones = wq, wmn[0], wmn[1]
        for i in range(m):
            for a in range(3):
                q[i, a] = rot[kk, a, 0] * tags[i, 0] + rot[kk, a, 1] * tags[i, 1] + \
                    rot[kk, a, 2] * tags[i, 2]
            for j in range(n):
                w = sw[kk, i, j]
                f[i, j] = d0[kk, i, j] - res[kk, i, j] / w if w > 0.0 else 1.0
        curv = ws6[6]
        _curvature(q, f, jac[kk], res[kk], sw[kk], ones, curv, ws3[0])
        for a in range(6):
            for b in range(6):
                tmp[a, b] = info[a, b] - curv[a, b]
        if _finite(tmp) and _information_inverse(tmp, 6, low, red):
            for a in range(6):
                for b in range(6):
                    red[a, b] -= gain[a, b]
            if _positive_part_begin(cov, red, low, curv, eig, slot):
                return 3
    return 1 if observable else 0


@_jit()
def _epoch_tail(kk, basis, use_basis, unobs_var, out_cov, out_bad, out_vecs, out_wvals,
                out_wvecs, ws6, ws3):
    """
    Finish epoch kk's published covariance: the declared unobservable and weak directions.

    unobs_var > 0: that variance is declared along the unobservable directions and along
    rotations weaker than WEAK_ROTATION_VARIANCE (their variances and directions go into
    out_wvals (3,) and the columns of out_wvecs (3, 3), NaN where none was declared); 0: none
    is declared (the caller makes such an epoch NaN).
    """
    p = basis.shape[2] if use_basis else 6
    cov = out_cov[kk]
    _symmetrize(cov)
    for j in range(3):
        out_wvals[kk, j] = math.nan
    if not unobs_var > 0.0:
        return
    # The unobservable directions (B times the reduced eigenvectors without information).
    nbad = 0
    for c in range(p):
        if not out_bad[kk, c]:
            continue
        nbad += 1
        dirn = ws6[7, 0]
        for a in range(6):
            s = 0.0
            if use_basis:
                for i in range(p):
                    s += basis[kk, a, i] * out_vecs[kk, i, c]
            else:
                s = out_vecs[kk, a, c]
            dirn[a] = s
        for a in range(6):
            for b in range(6):
                cov[a, b] += unobs_var * dirn[a] * dirn[b]
    if nbad:
        _symmetrize(cov)
    # A rotation variance above WEAK_ROTATION_VARIANCE needs the block's trace above it, so
    # only those epochs need the eigenvalues; NaN counts as weak and declares nothing.
    if cov[3, 3] + cov[4, 4] + cov[5, 5] <= WEAK_ROTATION_VARIANCE:
        return
    block = ws3[0]
    for a in range(3):
        for b in range(3):
            block[a, b] = cov[3 + a, 3 + b]
    if not _finite(block):
        return
    vals, vecs = _eigh(block, 3)
    for j in range(3):
        if not WEAK_ROTATION_VARIANCE < vals[j] < 0.5 * unobs_var:
            continue                        # not weak, or already declared unobservable
        for a in range(3):
            for b in range(3):
                cov[3 + a, 3 + b] += (unobs_var - vals[j]) * vecs[a, j] * vecs[b, j]
            out_wvecs[kk, a, j] = vecs[a, j]
        out_wvals[kk, j] = vals[j]


@_jit()
def _positive_parts(eig, ns, use_lanes, need, out_cov, b0, ws6):
    """Solve eigen lanes 0..ns-1, then add lane i's positive part to epoch b0 + i where need."""
    _eig_solve(eig, ns, use_lanes, need, ws6)
    for i in range(ns):
        if need[i]:
            _positive_part_end(out_cov[b0 + i], eig, i)


@_jit()
def _epoch_range(lo, hi, jac, sw, basis, use_basis, has_prior, prior, has_bias, bias, has_tilt,
                 tilt_sd, has_curv, tags, res, d0, has_pose, pos, rot, center, anchors,
                 unobs_var, out_crlb, out_cov, out_bad, out_vecs, out_wvals, out_wvecs,
                 use_lanes):
    """
    Write the covariances of epochs lo..hi-1, in blocks of up to EIGEN_LANES epochs.

    Each block goes through the stages between its five eigen-decompositions together (see
    the eigen lanes); use_lanes: solve those side by side, else one by one (QL). Returns how
    many epochs have an unobservable or a declared weak direction (the caller names those).
    """
    own6, own3 = np.zeros((15, 6, 6)), np.zeros((16, 3, 3))
    own_q, own_mn = np.zeros((sw.shape[1], 3)), np.ones((2, sw.shape[1], sw.shape[2]))
    own_lanes = np.zeros(_L_ROWS * SIGMA_LANES)
    own_eig = np.zeros(_E_ROWS * EIGEN_LANES)
    own_geo = np.zeros((EIGEN_LANES, 4, 3))
    own_state = np.zeros(EIGEN_LANES, np.int64)
    own_need = np.zeros(EIGEN_LANES, np.bool_)
    b = _borrowed                     # no reference counting below (see lm_kernel._borrowed)
    ws6, ws3, wq, wmn, lanes = b(own6), b(own3), b(own_q), b(own_mn), b(own_lanes)
    eig, geo, state, need = b(own_eig), b(own_geo), b(own_state), b(own_need)
    jac, sw, basis, prior, bias, tags = b(jac), b(sw), b(basis), b(prior), b(bias), b(tags)
    res, d0, pos, rot, center, anchors = b(res), b(d0), b(pos), b(rot), b(center), b(anchors)
    out_crlb, out_cov, out_bad, out_vecs = b(out_crlb), b(out_cov), b(out_bad), b(out_vecs)
    out_wvals, out_wvecs = b(out_wvals), b(out_wvecs)
    S = EIGEN_LANES
    flagged = 0
    for b0 in range(lo, hi, S):
        ns = min(S, hi - b0)
        # Stage 1: CRLB, consider terms, the curvature excess; then its positive part.
        wait = False
        for i in range(ns):
            state[i] = _epoch_head(b0 + i, jac, sw, basis, use_basis, has_prior, prior,
                                   has_bias, bias, has_tilt, tilt_sd, has_curv, tags, res, d0,
                                   rot, out_crlb, out_cov, out_bad, out_vecs, ws6, ws3, wq, wmn,
                                   eig, i)
            need[i] = state[i] >= 2
            wait = wait or need[i]
        if wait:
            _positive_parts(eig, ns, use_lanes, need, out_cov, b0, ws6)
        if has_pose:
            # Stage 2: the bound averaged over each covariance's sigma points; its excess's
            # positive part.
            wait = False
            for i in range(ns):
                need[i] = state[i] != 0 and _finite(out_cov[b0 + i])
                if need[i]:
                    _eig_load(eig, i, out_cov[b0 + i])
                    wait = True
            if wait:
                _eig_solve(eig, ns, use_lanes, need, ws6)
                wait = False
                for i in range(ns):
                    kk = b0 + i
                    if need[i]:
                        need[i] = _averaged_bound(
                            out_cov[kk], out_crlb[kk], tags, anchors, sw[kk], pos[kk], rot[kk],
                            has_prior, prior[kk if has_prior else 0], ws6[7:], ws3, lanes, eig,
                            i)
                        wait = wait or need[i]
                if wait:
                    _positive_parts(eig, ns, use_lanes, need, out_cov, b0, ws6)
            # Stage 3: the orbit chart's sigma points; their excess's positive part.
            wait = False
            for i in range(ns):
                need[i] = state[i] != 0 and _orbit_chart(out_cov[b0 + i], pos[b0 + i], center,
                                                         ws6[7:], geo[i], eig, i)
                wait = wait or need[i]
            if wait:
                _eig_solve(eig, ns, use_lanes, need, ws6)
                wait = False
                for i in range(ns):
                    if need[i]:
                        need[i] = _orbit_moment(out_cov[b0 + i], geo[i], ws6[7:], ws3, eig, i)
                        wait = wait or need[i]
                if wait:
                    _positive_parts(eig, ns, use_lanes, need, out_cov, b0, ws6)
        # Stage 4: the declared unobservable and weak directions.
        for i in range(ns):
            kk = b0 + i
            _epoch_tail(kk, basis, use_basis, unobs_var, out_cov, out_bad, out_vecs, out_wvals,
                        out_wvecs, ws6, ws3)
            bad = False
            for j in range(6):
                bad = bad or out_bad[kk, j]
            for j in range(3):
                bad = bad or not math.isnan(out_wvals[kk, j])
            flagged += 1 if bad else 0
    _keep_alive((own6, own3, own_q, own_mn, own_lanes, own_eig, own_geo, own_state, own_need))
    return flagged


@_jit(parallel=True)
def _epochs_parallel(chunks, jac, sw, basis, use_basis, has_prior, prior, has_bias, bias,
                     has_tilt, tilt_sd, has_curv, tags, res, d0, has_pose, pos, rot, center,
                     anchors, unobs_var, out_crlb, out_cov, out_bad, out_vecs, out_wvals,
                     out_wvecs, use_lanes):
    """Run _epoch_range over `chunks` contiguous blocks, one block per thread at a time."""
    k = len(sw)
    flagged = 0
    for b in prange(chunks):
        flagged += _epoch_range(b * k // chunks, (b + 1) * k // chunks, jac, sw, basis,
                                use_basis, has_prior, prior, has_bias, bias, has_tilt, tilt_sd,
                                has_curv, tags, res, d0, has_pose, pos, rot, center, anchors,
                                unobs_var, out_crlb, out_cov, out_bad, out_vecs, out_wvals,
                                out_wvecs, use_lanes)
    return flagged


# Stand-ins for absent arguments (never written): one argument type for every call.
_DUMMY3, _DUMMY6, _DUMMY_POINTS = np.zeros((1, 3, 3)), np.zeros((1, 6, 6)), np.zeros((1, 3))


def pose_covariance(jac, sw, basis: Optional[np.ndarray] = None,
                    info_prior: Optional[np.ndarray] = None,
                    bias_sd: Optional[np.ndarray] = None, tilt_sd: Optional[float] = None,
                    curvature: Optional[tuple] = None, pose: Optional[tuple] = None,
                    unobs_var: Optional[float] = None, parallel: Optional[bool] = None):
    """
    Return (crlb, cov, bad, vecs, wvals, wvecs, flagged) for K epochs (see covariance).

    jac (K, m, n, 6), sw (K, m, n); basis None (6-DOF) or (K, 6, p); info_prior (K, 6, 6);
    bias_sd (K, m, n); tilt_sd (4-DOF); curvature: (tags, residuals (K, m, n) normalised,
    ranges (K, m, n) with 0 where missing, rotations (K, 3, 3)) for the observed information
    (6-DOF); pose: (positions, rotations, host centre, tags, anchors) for the averaged bound
    and the orbit chart; the rotations of curvature and pose must be the same (the estimates).
    bad (K, 6): the reduced directions without information (columns of
    vecs (K, p, p), the reduced information's eigenvectors; both only filled where an epoch
    has a bad direction). unobs_var: None, or the variance declared along bad directions and
    rotations weaker than WEAK_ROTATION_VARIANCE (added to cov); wvals (K, 3) the declared
    weak rotations' variances (NaN where none) and wvecs (K, 3, 3) their directions (columns).
    flagged: how many epochs have a bad or a declared weak direction.
    parallel: as in lm_kernel.levenberg_marquardt.
    """
    jac, sw = _f64(jac), _f64(sw)
    k = len(sw)
    dummy3, dummy6 = _DUMMY3, _DUMMY6
    use_basis = basis is not None
    has_curv = curvature is not None and not use_basis
    has_pose = pose is not None
    tags = _f64(curvature[0] if has_curv else pose[3] if has_pose else _DUMMY_POINTS)
    res, d0, rot = (_f64(curvature[1]), _f64(curvature[2]), _f64(curvature[3])) if has_curv \
        else (sw, sw, dummy3)
    if has_pose:
        pos, rot, center, anchors = _f64(pose[0]), _f64(pose[1]), _f64(pose[2]), _f64(pose[4])
    else:
        pos, center, anchors = _DUMMY_POINTS, _DUMMY_POINTS[0], _DUMMY_POINTS
    out = (np.empty((k, 6, 6)), np.empty((k, 6, 6)), np.zeros((k, 6), np.bool_),
           np.empty((k, 6, 6)), np.empty((k, 3)), np.empty((k, 3, 3)))
    args = (jac, sw, _f64(basis) if use_basis else dummy6, use_basis, info_prior is not None,
            dummy6 if info_prior is None else _f64(info_prior), bias_sd is not None,
            sw if bias_sd is None else _f64(bias_sd), tilt_sd is not None,
            0.0 if tilt_sd is None else float(tilt_sd), has_curv, tags, res, d0, has_pose,
            pos, rot, center, anchors, 0.0 if unobs_var is None else float(unobs_var)) + out + \
        (k >= EIGEN_LANES_MIN_EPOCHS,)
    if use_parallel(k, parallel) and _PARALLEL_LOCK.acquire(blocking=False):
        try:
            flagged = _epochs_parallel(4 * numba.get_num_threads(), *args)
        finally:
            _PARALLEL_LOCK.release()
    else:
        flagged = _epoch_range(0, k, *args)
    return out + (flagged,)


def warm_up() -> float:
    """
    Compile (or load from the cache) the kernel; return the seconds it took.

    Every call passes the same argument types (absent terms as dummy arrays and False flags),
    so one small call readies it for all of them.
    """
    import time
    start = time.perf_counter()
    tags = np.eye(3)
    anchors = np.vstack([np.zeros(3), np.eye(3)]) * 2.0
    pos, rot = np.array([[10.0, 0.0, 0.0]]), np.eye(3)[None]
    q = tags[:, None] + pos[0] - anchors
    dist = np.linalg.norm(q, axis=-1)
    jac = np.concatenate([q / dist[..., None], np.cross(tags[:, None], q / dist[..., None])],
                         -1)[None]
    sw = np.ones((1, 3, 4))
    pose_covariance(jac, sw, None, np.eye(6)[None], sw, None, (tags, 0.0 * sw, dist[None], rot),
                    (pos, rot, anchors.mean(0), tags, anchors))
    return time.perf_counter() - start
