"""
Compiled Levenberg-Marquardt kernel (numba): eq. 2-9 for K problems, one problem per loop.

The solver's only LM. The free directions are a `basis` (None for 6-DOF, or (K, 6, p) columns
spanning each problem's free directions). The 6x6 normal equations are accumulated range by
range in closed form (no per-pair temporaries), so the cost is the arithmetic, not the
interpreter. test/lm_reference.py states the same iteration with numpy array operations (the
same loss weights, priors, damping, Newton fallback after a rejected step, stopping rules and
constants) and test_lm_kernel checks that the two agree problem for problem.
"""

import math
import os
import stat
import tempfile
import threading
from typing import Optional
import warnings

import numba
from numba import njit, prange, types
from numba.extending import intrinsic
from numba.np.arrayobj import make_array
import numpy as np

# The LM's constants and status codes, in one place (the solver re-exports them). numba
# freezes module globals at compile time, so a change here needs a fresh compile (the cache
# notices the source changed).
# Convergence: stop when the step is below STEP_TOL standard deviations (Mahalanobis length
# in the metric of the information matrix, so one test serves metres and radians at any
# distance), the accepted step lowers the cost by less than FTOL relative, or the gradient of
# the normalised cost is below GTOL. A ten-thousandth of a sigma is far below any noise that
# matters (it changes the error variance by ~1e-8 relative).
STEP_TOL = 1e-4
FTOL = 1e-12
GTOL = 1e-10
MAX_ITERATIONS = 100
LAMBDA_INIT = 1e-3
LAMBDA_MAX = 1e12
# Gauss-Newton steps for at most this many iterations; Newton's after them (where its
# Hessian is positive definite), as after a rejected step.
NEWTON_AFTER = 5
# A step whose turn about the host array's centre exceeds this (rad) is taken straight (see
# _retract): near the centre the turn of a small displacement is no longer small.
ORBIT_MAX_STEP = 0.5
STATUS_CONVERGED = 0
STATUS_MAX_ITER = 1
STATUS_STALLED = 2
STATUS_TEXT = {STATUS_CONVERGED: 'converged', STATUS_MAX_ITER: 'iteration cap reached',
               STATUS_STALLED: 'stalled (damping overflow or a non-finite cost)'}

# The state's directions in the (t, left dtheta) chart, wire order.
FREE_6DOF = (0, 1, 2, 3, 4, 5)
FREE_4DOF = (0, 1, 2, 5)        # x, y, z, yaw: roll and pitch held at the given tilt

LOSS_LINEAR = 0
LOSS_HUBER = 1
LOSS_CAUCHY = 2
LOSS_CODES = {'linear': LOSS_LINEAR, 'huber': LOSS_HUBER, 'cauchy': LOSS_CAUCHY}


# ----------------------------------------------------------------------------- compile cache
def _private_cache_dir():
    """Return a cache directory only this user can write (made if missing), or None."""
    path = os.path.join(tempfile.gettempdir(), f'uwb_relpose-numba-{os.getuid()}')
    try:
        os.makedirs(path, mode=0o700, exist_ok=True)
        st = os.lstat(path)
    except OSError:
        return None
    # Cached code is loaded and run: never use a directory someone else could have filled.
    if st.st_uid != os.getuid() or not stat.S_ISDIR(st.st_mode) or st.st_mode & 0o022:
        return None
    return path


def _jit(**options):
    """
    Return njit(cache=True, ...), keeping the cache where numba finds no place for it.

    numba caches beside the source when that directory is writable, else in the user's cache
    directory (~/.cache/numba); with neither (a read-only install run by a user without a
    home) it refuses cache=True at import. Then a private temporary directory serves, and
    failing that the kernel compiles in every process (slow start, but it runs).
    """
    def decorate(fn):
        try:
            return njit(cache=True, **options)(fn)
        except RuntimeError:
            if not numba.config.CACHE_DIR:
                numba.config.CACHE_DIR = _private_cache_dir() or ''
            if numba.config.CACHE_DIR:
                try:
                    return njit(cache=True, **options)(fn)
                except RuntimeError:
                    pass
            warnings.warn('uwb_relpose.kernels.lm: no writable numba cache directory (set '
                          'NUMBA_CACHE_DIR); compiling the LM kernel in this process')
            return njit(cache=False, **options)(fn)
    return decorate


# ----------------------------------------------------------------------------- references
# numba counts references to every array a compiled function binds: an argument, a view, an
# element of a tuple. Where its pruning pass cannot pair them up (large functions with loops
# and branches, like the per-problem bodies here) each binding costs an atomic increment and
# decrement at run time, about 8 ns each uncontended; threads that share an input array also
# share its counter, whose cache line then bounces between cores. The per-problem LM body binds
# about sixty arrays: with their counts, its fixed cost per problem was 0.95 us and each
# iteration 1.05 us; without, 0.38 and 0.84 us, and the second core adds more. So the
# per-chunk entry points take borrowed views (_borrowed) of their arrays once, and everything
# below them runs without reference counts.
@intrinsic
def _borrowed(typingctx, arr):
    """
    Return a view of arr that holds no reference to its memory (its counter is not touched).

    Only for arrays that outlive every use of the view: a kernel's arguments (its caller
    holds them for the whole call), or a local array kept alive by _keep_alive after the
    view's last use. Views of a borrowed view are borrowed too.
    """
    if not isinstance(arr, types.Array):
        return None

    def codegen(context, builder, signature, args):
        src = make_array(arr)(context, builder, value=args[0])
        out = make_array(arr)(context, builder)
        context.populate_array(out, data=src.data, shape=src.shape, strides=src.strides,
                               itemsize=src.itemsize, meminfo=None)
        return out._getvalue()
    return arr(arr), codegen


@_jit()
def _keep_alive(owner):
    """
    Do nothing with owner: a call after the last use of its borrowed views keeps it alive.

    numba frees a local array after its last use in the code; its borrowed views do not
    count as uses, so the owner must be used once more after them.
    """
    return owner is None


# ----------------------------------------------------------------------------- SO(3)
@_jit()
def _exp_left(phi, c, out):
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


@_jit()
def _log(m, out):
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


@_jit()
def _exp_batch(phi, out):
    """Write exp([phi_k]x) into out[k] for (N, 3) rotation vectors."""
    eye = np.eye(3)
    for k in range(phi.shape[0]):
        _exp_left(phi[k], eye, out[k])


@_jit()
def _log_batch(rot, out):
    """Write the rotation vector of rot[k] into out[k] for (N, 3, 3) matrices."""
    for k in range(rot.shape[0]):
        _log(rot[k], out[k])


@_jit()
def _procrustes_batch(cov, out):
    """
    Write the proper rotation R maximising tr(R^T cov_k) into out[k] for (N, 3, 3) cov.

    Horn's closed form: R's unit quaternion is the top eigenvector of a symmetric 4x4 matrix
    of cov's entries (one small eigen-decomposition instead of an SVD and a determinant; the
    same rotation, which is unique where the top eigenvalue is simple).
    """
    owner = np.empty((3, 4, 4))
    ws = _borrowed(owner)
    nm, vecs, vec = ws[0], ws[1], ws[2]
    vals, scratch = vec[0], vec[1]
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
        _eigh_into(nm, 4, vals, scratch, vecs)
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
    _keep_alive(owner)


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


@_jit()
def _rotation_checks(rot):
    """Return (smallest |det|, smallest det, largest |R R^T - I| entry) over K matrices."""
    min_abs, min_det, dev = np.inf, np.inf, 0.0
    for k in range(rot.shape[0]):
        r = rot[k]
        det = (r[0, 0] * (r[1, 1] * r[2, 2] - r[1, 2] * r[2, 1])
               - r[0, 1] * (r[1, 0] * r[2, 2] - r[1, 2] * r[2, 0])
               + r[0, 2] * (r[1, 0] * r[2, 1] - r[1, 1] * r[2, 0]))
        min_abs = min(min_abs, abs(det))
        min_det = min(min_det, det)
        for a in range(3):
            for b in range(3):
                g = r[a, 0] * r[b, 0] + r[a, 1] * r[b, 1] + r[a, 2] * r[b, 2]
                dev = max(dev, abs(g - (1.0 if a == b else 0.0)))
    return min_abs, min_det, dev


def rotation_checks(rot: np.ndarray):
    """
    Return (smallest |det|, smallest det, largest deviation of R R^T from I) of (K, 3, 3).

    One compiled pass instead of a dozen array calls: the solver checks every warm start and
    held tilt with it. rot must be finite.
    """
    return _rotation_checks(kernel_array(rot))


@_jit()
def _start_checks(pos, rot):
    """Return (all finite, then _rotation_checks of rot) for starts pos (K, 3), rot (K, 3, 3)."""
    for k in range(pos.shape[0]):
        for a in range(3):
            if not math.isfinite(pos[k, a]):
                return False, 0.0, 0.0, 0.0
            for b in range(3):
                if not math.isfinite(rot[k, a, b]):
                    return False, 0.0, 0.0, 0.0
    min_abs, min_det, dev = _rotation_checks(rot)
    return True, min_abs, min_det, dev


def start_checks(pos: np.ndarray, rot: np.ndarray):
    """
    Return (finite, smallest |det|, smallest det, largest |R R^T - I| entry) of K starts.

    pos (K, 3), rot (K, 3, 3); the rotation figures are 0 where something is not finite.
    """
    return _start_checks(kernel_array(pos), kernel_array(rot))


@_jit()
def _prepare_ranges(d, d0, sw, used):
    """
    Split ranges (K, m, n) into d0 (0 where NaN) and the mask sw (1 where present, else 0).

    used (K,) gets the present pairs per epoch. Returns (how many values are negative or
    infinite, the fewest present pairs of an epoch).
    """
    bad = 0
    fewest = d.shape[1] * d.shape[2]
    for k in range(d.shape[0]):
        count = 0
        for i in range(d.shape[1]):
            for j in range(d.shape[2]):
                x = d[k, i, j]
                if math.isnan(x):
                    d0[k, i, j] = 0.0
                    sw[k, i, j] = 0.0
                    continue
                if not (x >= 0.0 and x < math.inf):
                    bad += 1
                d0[k, i, j] = x
                sw[k, i, j] = 1.0
                count += 1
        used[k] = count
        fewest = min(fewest, count)
    return bad, fewest


def prepare_ranges(d: np.ndarray):
    """
    Return (bad, fewest, d0, sw, used) for K epochs of ranges d (K, m, n), NaN where missing.

    d0: the ranges with 0 where missing; sw: 1 where present, 0 where missing (the caller
    scales it to the weights 1/sigma); used
    (K,): present pairs per epoch; fewest: their minimum; bad: how many values are negative or
    infinite (the caller refuses those). One compiled pass over the ranges.
    """
    d = kernel_array(d)
    d0, sw, used = np.empty(d.shape), np.empty(d.shape), np.empty(d.shape[0], np.int64)
    bad, fewest = _prepare_ranges(d, d0, sw, used)
    return bad, fewest, d0, sw, used


@_jit()
def _grid_stats(a):
    """Return (all finite, smallest, largest) of a 1-D array (0, 0 when empty)."""
    if a.size == 0:
        return True, 0.0, 0.0
    lo, hi = math.inf, -math.inf
    for x in a:
        if not math.isfinite(x):
            return False, 0.0, 0.0
        lo = min(lo, x)
        hi = max(hi, x)
    return True, lo, hi


def grid_stats(a) -> tuple:
    """Return (all finite, smallest, largest) of the values of an array (one compiled pass)."""
    return _grid_stats(kernel_array(np.ravel(a)))


@_jit()
def _in_metres(res, sw, out):
    """Write res / sw into out where sw > 0, NaN elsewhere (normalised residuals to metres)."""
    flat_r, flat_w, flat_o = res.reshape(-1), sw.reshape(-1), out.reshape(-1)
    for i in range(flat_r.size):
        flat_o[i] = flat_r[i] / flat_w[i] if flat_w[i] > 0.0 else math.nan


def residuals_in_metres(res: np.ndarray, sw: np.ndarray) -> np.ndarray:
    """Return normalised residuals res (..., m, n) in metres: res / sw, NaN where sw is 0."""
    res, sw = kernel_array(res), kernel_array(sw)
    out = np.empty(res.shape)
    _in_metres(res, sw, out)
    return out


# ----------------------------------------------------------------------------- small copies
# Loops, not slice assignments: each slice assignment builds views and runs a generic copy.
@_jit()
def _zero66(a):
    """Set a (6, 6) to zero."""
    for i in range(6):
        for j in range(6):
            a[i, j] = 0.0


@_jit()
def _copy_block(src, dst, p):
    """Copy the leading p x p block of src into dst."""
    for i in range(p):
        for j in range(p):
            dst[i, j] = src[i, j]


# ----------------------------------------------------------------------------- model
@_jit()
def _evaluate(tags, anchors, dk, swk, t, c, loss, scale, q, f, jac, r, wr, wc):
    """
    Fill q = C p_i, ranges f, Jacobian, normalised residuals r and the loss weights.

    Returns the range part of the cost, sum rho(s) over s = r^2. wr = rho'(s) scales the
    gradient (and the Gauss-Newton normal matrix: IRLS); wc = max(rho'(s) + 2 s rho''(s), 0)
    is rho's curvature along r, which scales J^T J in Newton steps (an outlier on Huber's
    linear part pulls with a bounded force but adds no curvature). Jacobian rows are
    [u, q x u], the left (host-frame) rotation perturbation of model.ranges_and_jacobian.
    """
    m, n = dk.shape
    c2 = scale * scale
    cost = 0.0
    for i in range(m):
        for a in range(3):
            q[i, a] = c[a, 0] * tags[i, 0] + c[a, 1] * tags[i, 1] + c[a, 2] * tags[i, 2]
        q0, q1, q2 = q[i, 0], q[i, 1], q[i, 2]
        for j in range(n):
            d0 = t[0] + q0 - anchors[j, 0]
            d1 = t[1] + q1 - anchors[j, 1]
            d2 = t[2] + q2 - anchors[j, 2]
            fij = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            inv = 1.0 / max(fij, 1e-12)
            u0, u1, u2 = d0 * inv, d1 * inv, d2 * inv
            f[i, j] = fij
            jac[i, j, 0] = u0
            jac[i, j, 1] = u1
            jac[i, j, 2] = u2
            jac[i, j, 3] = q1 * u2 - q2 * u1
            jac[i, j, 4] = q2 * u0 - q0 * u2
            jac[i, j, 5] = q0 * u1 - q1 * u0
            rij = (dk[i, j] - fij) * swk[i, j]
            r[i, j] = rij
            r2 = rij * rij
            if loss == LOSS_LINEAR:
                wr[i, j] = 1.0
                wc[i, j] = 1.0
                cost += r2
            elif loss == LOSS_HUBER:
                if r2 > c2:
                    ra = math.sqrt(r2)
                    wr[i, j] = scale / max(ra, 1e-300)
                    wc[i, j] = 0.0
                    cost += 2.0 * scale * ra - c2
                else:
                    wr[i, j] = 1.0
                    wc[i, j] = 1.0
                    cost += r2
            else:
                qc = 1.0 / (1.0 + r2 / c2)
                wr[i, j] = qc
                wc[i, j] = max(qc * qc * (1.0 - r2 / c2), 0.0)
                cost += c2 * math.log1p(r2 / c2)
    return cost


@_jit()
def _prior_terms(t, c, has_pose, t0, c0, info, has_grav, up_g, up_b, gw, ph, pg, rel, e, jr):
    """
    Fill the prior information ph (6, 6) and descent vector pg (6,); return its cost.

    Priors.terms for one problem: pose prior on [t - t0, log(C C0^T)] and the gravity residual
    (C u_B - u_G) / sigma with Jacobian -[C u_B]x / sigma (left perturbation). rel (3, 3),
    e (6,) and jr (3, 3) are scratch.
    """
    ph[:, :] = 0.0
    pg[:] = 0.0
    cost = 0.0
    if has_pose:
        for a in range(3):
            for b in range(3):
                rel[a, b] = c[a, 0] * c0[b, 0] + c[a, 1] * c0[b, 1] + c[a, 2] * c0[b, 2]
        e[0], e[1], e[2] = t[0] - t0[0], t[1] - t0[1], t[2] - t0[2]
        _log(rel, e[3:])
        for a in range(6):
            ie = 0.0
            for b in range(6):
                ie += info[a, b] * e[b]
                ph[a, b] += info[a, b]
            cost += e[a] * ie
            pg[a] -= ie
    if has_grav:
        cu0 = c[0, 0] * up_b[0] + c[0, 1] * up_b[1] + c[0, 2] * up_b[2]
        cu1 = c[1, 0] * up_b[0] + c[1, 1] * up_b[1] + c[1, 2] * up_b[2]
        cu2 = c[2, 0] * up_b[0] + c[2, 1] * up_b[1] + c[2, 2] * up_b[2]
        res = ((cu0 - up_g[0]) * gw, (cu1 - up_g[1]) * gw, (cu2 - up_g[2]) * gw)
        cost += res[0] * res[0] + res[1] * res[1] + res[2] * res[2]
        jr[:, :] = 0.0          # -[C u_B]x / sigma
        jr[0, 1], jr[0, 2] = cu2 * gw, -cu1 * gw
        jr[1, 0], jr[1, 2] = -cu2 * gw, cu0 * gw
        jr[2, 0], jr[2, 1] = cu1 * gw, -cu0 * gw
        for a in range(3):
            s = 0.0
            for b in range(3):
                s += jr[b, a] * res[b]
                hab = 0.0
                for e3 in range(3):
                    hab += jr[e3, a] * jr[e3, b]
                ph[3 + a, 3 + b] += hab
            pg[3 + a] -= s
    return cost


@_jit()
def _curvature(q, f, jac, r, swk, wr, out, sq):
    """
    Write sum_ij w_ij r_ij Hess(f_ij) (6, 6) into out, for one problem.

    Hess f = A^T (I - u u^T) A / f + [0, 0; 0, (u q^T + q u^T)/2 - (u.q) I] with
    A = [I, -[q]x]; the weighted residual is r sw wr (r already carries one sw). sq (3, 3) is
    scratch.
    """
    m, n = f.shape
    _zero66(out)
    for a in range(3):
        for b in range(3):
            sq[a, b] = 0.0
    sdotq = 0.0
    for i in range(m):
        q0, q1, q2 = q[i, 0], q[i, 1], q[i, 2]
        csum = 0.0
        s0 = s1 = s2 = 0.0
        for j in range(n):
            if swk[i, j] == 0.0:
                continue
            wres = r[i, j] * swk[i, j] * wr[i, j]
            cij = wres / max(f[i, j], 1e-12)
            csum += cij
            for a in range(6):              # the upper triangle (mirrored below)
                ja = cij * jac[i, j, a]
                for b in range(a, 6):
                    out[a, b] -= ja * jac[i, j, b]
            s0 += wres * jac[i, j, 0]
            s1 += wres * jac[i, j, 1]
            s2 += wres * jac[i, j, 2]
        # csum * A^T A with A^T A = [I, -[q]x; [q]x, -[q]x^2].
        qq = q0 * q0 + q1 * q1 + q2 * q2
        for a in range(3):
            out[a, a] += csum
        out[0, 4] += csum * q2
        out[0, 5] -= csum * q1
        out[1, 3] -= csum * q2
        out[1, 5] += csum * q0
        out[2, 3] += csum * q1
        out[2, 4] -= csum * q0
        out[4, 0] += csum * q2
        out[5, 0] -= csum * q1
        out[3, 1] -= csum * q2
        out[5, 1] += csum * q0
        out[3, 2] += csum * q1
        out[4, 2] -= csum * q0
        qv = (q0, q1, q2)
        sv = (s0, s1, s2)
        for a in range(3):
            out[3 + a, 3 + a] += csum * qq
            for b in range(3):
                out[3 + a, 3 + b] -= csum * qv[a] * qv[b]
                sq[a, b] += sv[a] * qv[b]
            sdotq += sv[a] * qv[a]
    for a in range(3):
        for b in range(3):
            out[3 + a, 3 + b] += 0.5 * (sq[a, b] + sq[b, a])
        out[3 + a, 3 + a] -= sdotq
    # Every term is symmetric: the lower triangle is the upper one's mirror image.
    for a in range(6):
        for b in range(a + 1, 6):
            out[b, a] = out[a, b]


@_jit()
def _curvature_batch(q, f, jac, r, sw, wr, out):
    """Write _curvature of every problem k into out[k] (K, 6, 6)."""
    sq = np.empty((3, 3))
    for k in range(q.shape[0]):
        _curvature(q[k], f[k], jac[k], r[k], sw[k], wr[k], out[k], sq)


def residual_curvature(tags: np.ndarray, rot: np.ndarray, f: np.ndarray, jac: np.ndarray,
                       r: np.ndarray, sw: np.ndarray) -> np.ndarray:
    """
    Return sum_ij r_ij sw_ij Hess(f_ij) (K, 6, 6) at K poses (the LM's own Newton term).

    r: normalised residuals (K, m, n) (d - f) sw; sw: 1/sigma, 0 where a range is missing.
    """
    q = np.ascontiguousarray(np.swapaxes(rot @ np.asarray(tags, float).T, -1, -2))
    out = np.empty((len(rot), 6, 6))
    arrays = [np.array(a, float, order='C') for a in (f, jac, r, sw)]
    _curvature_batch(q, *arrays, np.ones(arrays[0].shape), out)
    return out


# ----------------------------------------------------------------------------- linear algebra
@_jit()
def _norm2(x, y):
    """Return sqrt(x^2 + y^2): the plain formula, or math.hypot where it would over/underflow."""
    r = math.sqrt(x * x + y * y)
    if 1e-150 < r < 1e150:
        return r
    return math.hypot(x, y)


@_jit()
def _eigh(a, n):
    """Return (eigenvalues ascending (n,), eigenvectors (n, n) as columns): see _eigh_into."""
    d = np.empty(n)
    v = np.empty((n, n))
    _eigh_into(a, n, d, np.empty(n), v)
    return d, v


@_jit()
def _eigh_into(a, n, d, e, v):
    """
    Write a symmetric a[:n, :n]'s eigenvalues (ascending) into d, its eigenvectors into v.

    v[:n, :n] holds them as columns; e (n,) is scratch.

    Householder reduction to tridiagonal form, then the implicit QL iteration with Wilkinson
    shifts (the tred2/tql2 pair of EISPACK): 1.3 against 3.5 us for LAPACK's driver on these
    6x6 matrices, where the driver's set-up (copies, workspace queries) is most of the cost.
    a must be finite.
    """
    for i in range(n):
        for j in range(n):
            v[i, j] = a[i, j]
    for j in range(n):
        d[j] = v[n - 1, j]
    for i in range(n - 1, 0, -1):
        scale = 0.0
        h = 0.0
        for k in range(i):
            scale += abs(d[k])
        if scale == 0.0:
            e[i] = d[i - 1]
            for j in range(i):
                d[j] = v[i - 1, j]
                v[i, j] = 0.0
                v[j, i] = 0.0
        else:
            for k in range(i):
                d[k] /= scale
                h += d[k] * d[k]
            f = d[i - 1]
            g = math.sqrt(h)
            if f > 0:
                g = -g
            e[i] = scale * g
            h = h - f * g
            d[i - 1] = f - g
            for j in range(i):
                e[j] = 0.0
            for j in range(i):
                f = d[j]
                v[j, i] = f
                g = e[j] + v[j, j] * f
                for k in range(j + 1, i):
                    g += v[k, j] * d[k]
                    e[k] += v[k, j] * f
                e[j] = g
            f = 0.0
            for j in range(i):
                e[j] /= h
                f += e[j] * d[j]
            hh = f / (h + h)
            for j in range(i):
                e[j] -= hh * d[j]
            for j in range(i):
                f = d[j]
                g = e[j]
                for k in range(j, i):
                    v[k, j] -= (f * e[k] + g * d[k])
                d[j] = v[i - 1, j]
                v[i, j] = 0.0
        d[i] = h
    for i in range(n - 1):
        v[n - 1, i] = v[i, i]
        v[i, i] = 1.0
        h = d[i + 1]
        if h != 0.0:
            for k in range(i + 1):
                d[k] = v[k, i + 1] / h
            for j in range(i + 1):
                g = 0.0
                for k in range(i + 1):
                    g += v[k, i + 1] * v[k, j]
                for k in range(i + 1):
                    v[k, j] -= g * d[k]
        for k in range(i + 1):
            v[k, i + 1] = 0.0
    for j in range(n):
        d[j] = v[n - 1, j]
        v[n - 1, j] = 0.0
    v[n - 1, n - 1] = 1.0
    e[0] = 0.0
    # tql2
    for i in range(1, n):
        e[i - 1] = e[i]
    e[n - 1] = 0.0
    f = 0.0
    tst1 = 0.0
    eps = 2.0 ** -52
    for lo in range(n):
        tst1 = max(tst1, abs(d[lo]) + abs(e[lo]))
        m = lo
        while m < n - 1:
            if abs(e[m]) <= eps * tst1:
                break
            m += 1
        if m > lo:
            for it in range(100):
                g = d[lo]
                p = (d[lo + 1] - g) / (2.0 * e[lo])
                r = _norm2(p, 1.0)
                if p < 0:
                    r = -r
                d[lo] = e[lo] / (p + r)
                d[lo + 1] = e[lo] * (p + r)
                dl1 = d[lo + 1]
                h = g - d[lo]
                for i in range(lo + 2, n):
                    d[i] -= h
                f += h
                p = d[m]
                c = 1.0
                c2 = c
                c3 = c
                el1 = e[lo + 1]
                s = 0.0
                s2 = 0.0
                for i in range(m - 1, lo - 1, -1):
                    c3 = c2
                    c2 = c
                    s2 = s
                    g = c * e[i]
                    h = c * p
                    r = _norm2(p, e[i])
                    e[i + 1] = s * r
                    s = e[i] / r
                    c = p / r
                    p = c * d[i] - s * g
                    d[i + 1] = h + s * (c * g + s * d[i])
                    for k in range(n):
                        h = v[k, i + 1]
                        v[k, i + 1] = s * v[k, i] + c * h
                        v[k, i] = c * v[k, i] - s * h
                p = -s * s2 * c3 * el1 * e[lo] / dl1
                e[lo] = s * p
                d[lo] = c * p
                if not abs(e[lo]) > eps * tst1:
                    break
        d[lo] = d[lo] + f
        e[lo] = 0.0
    for i in range(n - 1):
        k = i
        p = d[i]
        for j in range(i + 1, n):
            if d[j] < p:
                k = j
                p = d[j]
        if k != i:
            d[k] = d[i]
            d[i] = p
            for j in range(n):
                t = v[j, i]
                v[j, i] = v[j, k]
                v[j, k] = t


@_jit()
def _cholesky_ok(a, p, low):
    """
    Return True if the leading p x p block of a is positive definite (Cholesky succeeds).

    low (6, 6) is scratch for the factor.
    """
    for j in range(p):
        s = a[j, j]
        for k in range(j):
            s -= low[j, k] * low[j, k]
        if not s > 0.0:               # also catches NaN
            return False
        low[j, j] = math.sqrt(s)
        for i in range(j + 1, p):
            s = a[i, j]
            for k in range(j):
                s -= low[i, k] * low[j, k]
            low[i, j] = s / low[j, j]
    return True


@_jit()
def _solve_linear(m, v, p, x):
    """
    Solve m[:p, :p] x = v[:p] by Gaussian elimination with partial pivoting (as LAPACK).

    m and v are overwritten (the caller's scratch).
    """
    for col in range(p):
        piv = col
        for i in range(col + 1, p):
            if abs(m[i, col]) > abs(m[piv, col]):
                piv = i
        if piv != col:
            for k in range(p):
                m[col, k], m[piv, k] = m[piv, k], m[col, k]
            v[col], v[piv] = v[piv], v[col]
        for i in range(col + 1, p):
            fac = m[i, col] / m[col, col]
            for k in range(col + 1, p):
                m[i, k] -= fac * m[col, k]
            v[i] -= fac * v[col]
    for i in range(p - 1, -1, -1):
        s = v[i]
        for k in range(i + 1, p):
            s -= m[i, k] * x[k]
        x[i] = s / m[i, i]


@_jit()
def _solve_spd(m, v, p, x, low):
    """
    Solve m[:p, :p] x = v[:p] for a symmetric positive definite m by its Cholesky factor.

    Half the arithmetic of elimination; where the factor fails (m not numerically positive
    definite) Gaussian elimination solves instead. m and v are overwritten, low (6, 6) is
    scratch.
    """
    if not _cholesky_ok(m, p, low):
        _solve_linear(m, v, p, x)
        return
    for i in range(p):                  # L y = v
        s = v[i]
        for k in range(i):
            s -= low[i, k] * x[k]
        x[i] = s / low[i, i]
    for i in range(p - 1, -1, -1):      # L^T x = y
        s = x[i]
        for k in range(i + 1, p):
            s -= low[k, i] * x[k]
        x[i] = s / low[i, i]


@_jit()
def _reduce(full, bas, use_basis, p, out, tmp):
    """Write B^T full B (p, p) into out (full itself for 6-DOF); tmp (6, 6) is scratch."""
    if not use_basis:
        _copy_block(full, out, 6)
        return
    for a in range(6):
        for k in range(p):
            s = 0.0
            for b in range(6):
                s += full[a, b] * bas[b, k]
            tmp[a, k] = s
    for i in range(p):
        for k in range(p):
            s = 0.0
            for a in range(6):
                s += bas[a, i] * tmp[a, k]
            out[i, k] = s


@_jit()
def _retract(t, c, full, center, straight, t_new, c_new, turn, ra, tmp):
    """
    Write the pose reached by the step full = (dt, dtheta) from (t, c) into (t_new, c_new).

    6-DOF steps move along the orbit about the host array's centre: the step is split into a
    change of distance s = u.dt, a turn a = v x dt / |v|^2 about the centre (v = t - centre;
    a x v is the across part of dt) and the rest of the rotation psi = dtheta - a, then
    t_new = centre + exp(a) v (1 + s/|v|) and C_new = exp(a) exp(psi) C. To first order this
    is the straight step t + dt, exp(dtheta) C; beyond it, it follows the valley of two small
    arrays' ranges, which is an arc about the host (the tracked robot turning with its
    bearing) that straight steps cut across and then crawl back along. Straight steps in
    4-DOF (straight=True: the tilt is held, the turn would change it) and where the turn
    would exceed ORBIT_MAX_STEP (near the centre). turn (3,), ra, tmp (3, 3) are scratch.
    """
    v0, v1, v2 = t[0] - center[0], t[1] - center[1], t[2] - center[2]
    rho2 = v0 * v0 + v1 * v1 + v2 * v2
    if not straight and rho2 > 0.0:
        turn[0] = (v1 * full[2] - v2 * full[1]) / rho2
        turn[1] = (v2 * full[0] - v0 * full[2]) / rho2
        turn[2] = (v0 * full[1] - v1 * full[0]) / rho2
        size = math.sqrt(turn[0] * turn[0] + turn[1] * turn[1] + turn[2] * turn[2])
        if size <= ORBIT_MAX_STEP:
            grow = 1.0 + (v0 * full[0] + v1 * full[1] + v2 * full[2]) / rho2
            for a in range(3):
                for b in range(3):
                    tmp[a, b] = 1.0 if a == b else 0.0
            _exp_left(turn, tmp, ra)
            for a in range(3):
                t_new[a] = center[a] + grow * (ra[a, 0] * v0 + ra[a, 1] * v1 + ra[a, 2] * v2)
                turn[a] = full[3 + a] - turn[a]
            _exp_left(turn, c, tmp)
            for a in range(3):
                for b in range(3):
                    c_new[a, b] = ra[a, 0] * tmp[0, b] + ra[a, 1] * tmp[1, b] + \
                        ra[a, 2] * tmp[2, b]
            return
    for a in range(3):
        t_new[a] = t[a] + full[a]
    turn[0], turn[1], turn[2] = full[3], full[4], full[5]
    _exp_left(turn, c, c_new)


# ----------------------------------------------------------------------------- one problem
@_jit()
def _solve_one(kk, tags, anchors, d, sw, pos, rot, basis, loss, scale, has_pose, pt0, pc0,
               pinfo, has_grav, up_g, up_b, gw, max_iterations, out_pos, out_rot, out_cost,
               out_iter, out_status, out_jac, out_res, ws):
    """
    Run LM for problem kk and write its outputs (the per-problem body of the numpy LM).

    ws: the workspace of _workspace, reused from problem to problem (no allocation here).
    """
    # A basis (K, 6, p) for reduced problems, the 2-D stand-in _NO_BASIS for 6-DOF: an array's
    # ndim is part of its numba type, so use_basis is a compile-time constant and each case
    # compiles on its own, the 6-DOF one with p = 6 fixed and no basis branches left in its
    # loops (a quarter faster per iteration than one body testing a flag at run time).
    use_basis = basis.ndim == 3
    m, n = d.shape[1], d.shape[2]
    p = basis.shape[2] if use_basis else 6
    bas = basis[kk] if use_basis else basis
    dk, swk = d[kk], sw[kk]
    # kk - kk, not 0: a prange index is unsigned, and numba unifies uint64 with int64 as float.
    kp = kk if has_pose else kk - kk
    kg = kk if has_grav else kk - kk
    has_prior = has_pose or has_grav
    robust = loss != LOSS_LINEAR
    # State (current) and trial buffers, swapped on acceptance, then scratch.
    ws_mn, ws_jac, ws_q, ws66, ws6, ws33 = ws
    f, r, wr, wc = ws_mn[0], ws_mn[1], ws_mn[2], ws_mn[3]
    f_new, r_new, wr_new, wc_new = ws_mn[4], ws_mn[5], ws_mn[6], ws_mn[7]
    jac, jac_new, q, q_new = ws_jac[0], ws_jac[1], ws_q[0], ws_q[1]
    ph, ph_new, h, h_use = ws66[0], ws66[1], ws66[2], ws66[3]
    damped, red, curv, tmp66, h_curv = ws66[4], ws66[5], ws66[6], ws66[7], ws66[8]
    pg, pg_new, g, jb, step = ws6[0], ws6[1], ws6[2], ws6[3], ws6[4]
    full, diag, rhs, e6, t, t_new = ws6[5], ws6[6], ws6[7], ws6[8], ws6[9], ws6[10]
    c, c_new, rel, jr, sq = ws33[0], ws33[1], ws33[2], ws33[3], ws33[4]
    for a in range(3):
        t[a] = pos[kk, a]
        for b in range(3):
            c[a, b] = rot[kk, a, b]
    center = ws6[11]
    center[0] = center[1] = center[2] = 0.0
    for j in range(n):
        for a in range(3):
            center[a] += anchors[j, a] / n

    cost = _evaluate(tags, anchors, dk, swk, t, c, loss, scale, q, f, jac, r, wr, wc)
    if has_prior:
        cost += _prior_terms(t, c, has_pose, pt0[kp], pc0[kp], pinfo[kp], has_grav, up_g[kg],
                             up_b[kg], gw[kg], ph, pg, rel, e6, jr)
    lam = LAMBDA_INIT
    newton = False
    newton_used = False
    rejected = False
    status = STATUS_MAX_ITER
    iters = 0
    for it in range(1, max_iterations + 1):
        iters = it
        # After a rejected step the state is the same, so are its normal equations and the
        # Newton decision (once Newton is on): only the damping changes. About a quarter of
        # the iterations from far starts are rejected steps.
        if not (rejected and newton == newton_used):
            newton_used = newton
            # Normal equations J^T W J and J^T W r, one range at a time.
            for a in range(6):
                g[a] = 0.0
                for b in range(6):
                    h[a, b] = 0.0
            # Newton's normal matrix takes each residual's curvature weight (see _evaluate); with
            # the linear loss that weight is 1 and it is h itself.
            own_curv = newton and robust
            if own_curv:
                _zero66(h_curv)
            for i in range(m):
                for j in range(n):
                    s = swk[i, j]
                    if s == 0.0:
                        continue
                    if use_basis:
                        for a in range(p):
                            acc = 0.0
                            for b in range(6):
                                acc += jac[i, j, b] * bas[b, a]
                            jb[a] = acc * s
                    else:
                        for a in range(6):
                            jb[a] = jac[i, j, a] * s
                    w = wr[i, j]
                    rij = r[i, j]
                    for a in range(p):
                        ja = jb[a] * w
                        g[a] += ja * rij
                        for b in range(a + 1):
                            h[a, b] += ja * jb[b]
                    if own_curv:
                        w = wc[i, j]
                        for a in range(p):
                            ja = jb[a] * w
                            for b in range(a + 1):
                                h_curv[a, b] += ja * jb[b]
            for a in range(p):
                for b in range(a):
                    h[b, a] = h[a, b]
                    if own_curv:
                        h_curv[b, a] = h_curv[a, b]
            if has_prior:
                _reduce(ph, bas, use_basis, p, red, tmp66)
                for a in range(p):
                    for b in range(p):
                        h[a, b] += red[a, b]
                        if own_curv:
                            h_curv[a, b] += red[a, b]
                if use_basis:
                    for a in range(p):
                        acc = 0.0
                        for b in range(6):
                            acc += bas[b, a] * pg[b]
                        g[a] += acc
                else:
                    for a in range(6):
                        g[a] += pg[a]
            for a in range(p):
                diag[a] = max(h[a, a], 1e-12)
            _copy_block(h, h_use, p)
            if newton:
                # Newton where its Hessian is positive definite, Gauss-Newton elsewhere.
                _curvature(q, f, jac, r, swk, wr, curv, sq)
                _reduce(curv, bas, use_basis, p, red, tmp66)
                for a in range(p):
                    for b in range(p):
                        red[a, b] = (h_curv[a, b] if own_curv else h[a, b]) - red[a, b]
                if _cholesky_ok(red, p, tmp66):
                    _copy_block(red, h_use, p)
        _copy_block(h_use, damped, p)
        for a in range(p):
            damped[a, a] += lam * diag[a]
        for a in range(6):
            rhs[a] = g[a]
        _solve_spd(damped, rhs, p, step, tmp66)
        if use_basis:
            for a in range(6):
                acc = 0.0
                for b in range(p):
                    acc += bas[a, b] * step[b]
                full[a] = acc
        else:
            for a in range(6):
                full[a] = step[a]
        _retract(t, c, full, center, use_basis, t_new, c_new, e6, rel, jr)
        cost_new = _evaluate(tags, anchors, dk, swk, t_new, c_new, loss, scale, q_new, f_new,
                             jac_new, r_new, wr_new, wc_new)
        if has_prior:
            cost_new += _prior_terms(t_new, c_new, has_pose, pt0[kp], pc0[kp], pinfo[kp],
                                     has_grav, up_g[kg], up_b[kg], gw[kg], ph_new, pg_new, rel,
                                     e6, jr)
        accept = cost_new <= cost
        rejected = not accept
        if not accept or it >= NEWTON_AFTER:
            # A rejected Gauss-Newton step: its quadratic model is poor here (the curved
            # valley of a weakly observed rotation), so this problem continues with Newton.
            # So does one still running after NEWTON_AFTER steps: Gauss-Newton converges
            # only linearly where the residuals' curvature is large against J^T W J, and
            # crawls along such a valley without a step ever being rejected.
            newton = True
        shs = 0.0
        gmax = 0.0
        for a in range(p):
            hs = 0.0
            for b in range(p):
                hs += h[a, b] * step[b]
            shs += step[a] * hs
            gmax = max(gmax, abs(g[a]))
        conv = (shs <= STEP_TOL * STEP_TOL) or (accept and cost - cost_new <= FTOL * cost) \
            or gmax <= GTOL
        lam = max(lam * 0.1, 1e-15) if accept else lam * 10.0
        if accept:
            # Copy rather than swap references (which would need reference counts), in
            # loops: each slice assignment builds views and a generic copy (about 30 ns).
            for a in range(3):
                t[a] = t_new[a]
                for b in range(3):
                    c[a, b] = c_new[a, b]
            for i in range(m):
                for a in range(3):
                    q[i, a] = q_new[i, a]
                for j in range(n):
                    f[i, j] = f_new[i, j]
                    r[i, j] = r_new[i, j]
                    wr[i, j] = wr_new[i, j]
                    wc[i, j] = wc_new[i, j]
                    for a in range(6):
                        jac[i, j, a] = jac_new[i, j, a]
            if has_prior:
                _copy_block(ph_new, ph, 6)
                for a in range(6):
                    pg[a] = pg_new[a]
            cost = cost_new
        stalled = lam > LAMBDA_MAX
        if conv:
            status = STATUS_CONVERGED
            break
        if stalled:
            status = STATUS_STALLED
            break
    if iters == 0:
        status = STATUS_MAX_ITER
    if not math.isfinite(cost):
        # A NaN or infinite fit (ranges that overflow, a start at infinity) is no solution,
        # whatever the step tests said.
        status = STATUS_STALLED
    for a in range(3):
        out_pos[kk, a] = t[a]
        for b in range(3):
            out_rot[kk, a, b] = c[a, b]
    out_cost[kk] = cost
    out_iter[kk] = iters
    out_status[kk] = status
    for i in range(m):
        for j in range(n):
            out_res[kk, i, j] = r[i, j]
            for a in range(6):
                out_jac[kk, i, j, a] = jac[i, j, a]


@_jit()
def _workspace(m, n):
    """Return the buffers of one running problem (see _solve_one for their roles)."""
    return (np.zeros((8, m, n)), np.zeros((2, m, n, 6)), np.zeros((2, m, 3)),
            np.zeros((9, 6, 6)), np.zeros((12, 6)), np.zeros((5, 3, 3)))


@_jit()
def _lm_range(lo, hi, tags, anchors, d, sw, pos, rot, basis, loss, scale, has_pose, pt0, pc0,
              pinfo, has_grav, up_g, up_b, gw, max_iterations, out_pos, out_rot, out_cost,
              out_iter, out_status, out_jac, out_res):
    """Solve problems lo..hi-1 with one workspace (borrowed views: see _borrowed)."""
    owner = _workspace(d.shape[1], d.shape[2])
    b = _borrowed
    ws = (b(owner[0]), b(owner[1]), b(owner[2]), b(owner[3]), b(owner[4]), b(owner[5]))
    tags, anchors, d, sw, pos, rot, basis = (b(tags), b(anchors), b(d), b(sw), b(pos), b(rot),
                                             b(basis))
    pt0, pc0, pinfo, up_g, up_b, gw = b(pt0), b(pc0), b(pinfo), b(up_g), b(up_b), b(gw)
    out_pos, out_rot, out_cost, out_iter = b(out_pos), b(out_rot), b(out_cost), b(out_iter)
    out_status, out_jac, out_res = b(out_status), b(out_jac), b(out_res)
    for kk in range(lo, hi):
        _solve_one(kk, tags, anchors, d, sw, pos, rot, basis, loss, scale, has_pose, pt0,
                   pc0, pinfo, has_grav, up_g, up_b, gw, max_iterations, out_pos, out_rot,
                   out_cost, out_iter, out_status, out_jac, out_res, ws)
    _keep_alive(owner)


@_jit(parallel=True)
def _lm_parallel(chunks, tags, anchors, d, sw, pos, rot, basis, loss, scale, has_pose, pt0,
                 pc0, pinfo, has_grav, up_g, up_b, gw, max_iterations, out_pos, out_rot,
                 out_cost, out_iter, out_status, out_jac, out_res):
    """Solve the problems in `chunks` contiguous blocks, one block per thread at a time."""
    k = len(pos)
    for b in prange(chunks):
        _lm_range(b * k // chunks, (b + 1) * k // chunks, tags, anchors, d, sw, pos, rot,
                  basis, loss, scale, has_pose, pt0, pc0, pinfo, has_grav, up_g, up_b, gw,
                  max_iterations, out_pos, out_rot, out_cost, out_iter, out_status, out_jac,
                  out_res)


# ----------------------------------------------------------------------------- Python entry
# Stand-ins for absent arguments (the kernels never write to them): one argument type for
# every call of a kind, so two compiled signatures: 6-DOF (the 2-D _NO_BASIS) and reduced by a
# basis (see _solve_one).
_NO_BASIS = np.zeros((6, 6))
_NO_POSE = (np.zeros((1, 3)), np.zeros((1, 3, 3)), np.zeros((1, 6, 6)))
_NO_GRAVITY = (np.zeros((1, 3)), np.zeros((1, 3)), np.zeros(1))


_F64 = np.dtype(np.float64)


def kernel_array(a) -> np.ndarray:
    """
    Return a as a writable, aligned, C-ordered float64 array (itself when it is one already).

    numba types a read-only array (e.g. a Layout's tags) differently from a writable one, and
    each new type costs a full compile: every kernel argument goes through here.
    """
    if type(a) is np.ndarray and a.dtype is _F64 and a.flags.carray:   # C, aligned, writable
        return a
    return np.require(a, np.float64, ['C', 'A', 'W'])


# Batches of at least this many problems are spread over numba's threads by default: below
# it the threads' start-up costs more than they save.
PARALLEL_MIN_PROBLEMS = 64


# One threaded kernel at a time per process: numba's workqueue threading layer (the one left
# where neither TBB nor OpenMP is installed) must not be entered from two Python threads at
# once, so a call that finds the threads busy runs serially instead.
_PARALLEL_LOCK = threading.Lock()


def use_parallel(k: int, parallel: Optional[bool]) -> bool:
    """Return whether a batch of k problems runs on numba's threads (None: by its size)."""
    if parallel is None:
        parallel = k >= PARALLEL_MIN_PROBLEMS
    return bool(parallel) and k > 1 and numba.get_num_threads() > 1


def levenberg_marquardt(tags, anchors, d, sw, pos, rot, basis: Optional[np.ndarray] = None,
                        loss='linear', loss_scale=1.345, prior: Optional[tuple] = None,
                        max_iterations=MAX_ITERATIONS, parallel: Optional[bool] = None):
    """
    Solve K problems of eq. 2-9 at once (the solver's LM; one problem per loop).

    d: (K, m, n) ranges with 0 where missing; sw: (K, m, n) 1/sigma, 0 where missing.
    pos (K, 3), rot (K, 3, 3): starts. basis: None (6-DOF) or (K, 6, p) free directions in
    (t, left dtheta). prior: None or an object with `pose` (t0 (K, 3), C0 (K, 3, 3), info
    (K, 6, 6)) and `gravity` (up_G (K, 3), up_B (K, 3), 1/sigma (K,)) tuples, each None if
    absent (solver.Priors). parallel: spread the problems over numba's threads (True, False,
    or None: for batches of PARALLEL_MIN_PROBLEMS or more; the first parallel call in a fresh
    cache compiles a second kernel, NUMBA_NUM_THREADS caps the threads, and a call made while
    another thread runs a threaded kernel runs serially; numba's OpenMP layer is not safe
    across fork(), so a process that forks after a threaded call should pass parallel=False
    in its children). Returns pos,
    rot, cost, iterations, status, the Jacobian (K, m, n, 6) and the normalised residuals.
    """
    if loss not in LOSS_CODES:
        raise ValueError(f"loss: must be 'linear', 'huber' or 'cauchy', got {loss!r}")
    f64 = kernel_array
    tags, anchors, d, sw, pos, rot = f64(tags), f64(anchors), f64(d), f64(sw), f64(pos), f64(rot)
    k = len(pos)
    use_basis = basis is not None
    basis = f64(basis) if use_basis else _NO_BASIS
    if use_basis and (basis.ndim != 3 or basis.shape[0] != k or basis.shape[1] != 6
                      or not 1 <= basis.shape[2] <= 6):
        raise ValueError(f'basis: must be None or (K={k}, 6, p) with 1 <= p <= 6, got '
                         f'{basis.shape}')
    pose = None if prior is None else prior.pose
    grav = None if prior is None else prior.gravity
    pt0, pc0, pinfo = _NO_POSE if pose is None else (f64(pose[0]), f64(pose[1]), f64(pose[2]))
    up_g, up_b, gw = _NO_GRAVITY if grav is None else \
        (f64(grav[0]), f64(grav[1]), f64(grav[2]))
    out_pos, out_rot = np.empty((k, 3)), np.empty((k, 3, 3))
    out_cost, out_iter = np.empty(k), np.zeros(k, np.int64)
    out_status = np.empty(k, np.int64)
    out_status[:] = STATUS_MAX_ITER
    out_jac, out_res = np.empty(d.shape + (6,)), np.empty(d.shape)
    args = (tags, anchors, d, sw, pos, rot, basis, LOSS_CODES[loss],
            float(loss_scale), pose is not None, pt0, pc0, pinfo, grav is not None, up_g, up_b,
            gw, int(max_iterations), out_pos, out_rot, out_cost, out_iter, out_status, out_jac,
            out_res)
    if use_parallel(k, parallel) and _PARALLEL_LOCK.acquire(blocking=False):
        try:
            _lm_parallel(4 * numba.get_num_threads(), *args)
        finally:
            _PARALLEL_LOCK.release()
    else:
        _lm_range(0, k, *args)
    return out_pos, out_rot, out_cost, out_iter, out_status, out_jac, out_res


def free_basis(free, k: int) -> np.ndarray:
    """Return the (K, 6, p) basis of unit columns for an index tuple of free directions."""
    return np.broadcast_to(np.eye(6)[:, list(free)], (k, 6, len(free))).copy()


def yaw_basis(up) -> np.ndarray:
    """Return the 4-DOF basis (K, 6, 4): e_x, e_y, e_z and a rotation about the unit axis up."""
    up = np.atleast_2d(np.asarray(up, float))
    up = up / np.linalg.norm(up, axis=-1, keepdims=True)
    out = np.zeros((len(up), 6, 4))
    out[:, 0, 0] = out[:, 1, 1] = out[:, 2, 2] = 1.0
    out[:, 3:, 3] = up
    return out


def warm_up() -> float:
    """
    Compile (or load from the cache) the serial kernel; return the seconds it took.

    levenberg_marquardt has two signatures, 6-DOF and reduced by a basis (absent priors are
    passed as dummy arrays of the same types), so one tiny solve of each readies it for every
    call, and one call each readies the SO(3) maps and rotation checks: run it at start-up or
    after installing, not inside the first epoch.
    """
    import time
    start = time.perf_counter()
    tags = np.eye(3)
    anchors = np.vstack([np.zeros(3), np.eye(3)]) * 2.0
    d = np.linalg.norm(tags[:, None] + [10.0, 0.0, 0.0] - anchors, axis=-1)[None]
    pos, rot = np.array([[10.0, 0.0, 0.0]]), np.eye(3)[None]
    out = levenberg_marquardt(tags, anchors, d, np.ones_like(d), pos, rot)
    levenberg_marquardt(tags, anchors, d, np.ones_like(d), pos, rot, yaw_basis([0.0, 0.0, 1.0]))
    residual_curvature(tags, rot, d, out[5], out[6], np.ones_like(d))
    # The SO(3) maps and the rotation checks every node uses (geometry calls them).
    so3_log(so3_exp(np.zeros((1, 3))))
    procrustes_rotations(np.eye(3)[None])
    rotation_checks(rot)
    start_checks(pos, rot)
    residuals_in_metres(out[6], prepare_ranges(d)[3])
    grid_stats(d)
    return time.perf_counter() - start
