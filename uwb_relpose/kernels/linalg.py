"""
Small dense linear algebra for the kernels: symmetric matrices of one epoch or one window.

An epoch's are 6 x 6; the window estimator's normal equations have about 100 unknowns.

One implementation of each operation: a Cholesky factor (which also tells positive
definiteness), a linear solve by it with Gaussian elimination as the fallback, the inverse of
an information matrix with the observability test, and the symmetric eigen-decomposition
(kernels.eigen). Every kernel that needs one of these calls it from here, so a
single solve and a batch give the same bits.
"""

import math

import numpy as np

from uwb_relpose.kernels.compile import jit
from uwb_relpose.kernels.eigen import eigh

# An information eigenvalue below this fraction of the largest is numerically zero: inverting
# it would amplify rounding noise of about 1e-16 relative into the covariance (a margin of a
# million over double precision's 2e-16).
UNOBSERVABLE_RCOND = 1e-10


@jit()
def zero(a, p):
    """Set the leading p x p block of a to zero."""
    for i in range(p):
        for j in range(p):
            a[i, j] = 0.0


@jit()
def copy_block(src, dst, p):
    """Copy the leading p x p block of src into dst."""
    for i in range(p):
        for j in range(p):
            dst[i, j] = src[i, j]


@jit()
def finite(a):
    """Return True if every entry of the 2-D array a is finite."""
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            if not math.isfinite(a[i, j]):
                return False
    return True


@jit()
def finite_block(a, p):
    """Return True if every entry of the leading p x p block of a is finite."""
    for i in range(p):
        for j in range(p):
            if not math.isfinite(a[i, j]):
                return False
    return True


@jit()
def symmetrize(a, p):
    """Replace the leading p x p block of a by its symmetric part (a + a^T) / 2, in place."""
    for i in range(p):
        for j in range(i + 1, p):
            s = 0.5 * (a[i, j] + a[j, i])
            a[i, j] = s
            a[j, i] = s


@jit()
def sandwich(a, m, out, tmp):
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


@jit()
def reduce(full, bas, use_basis, p, out, tmp):
    """Write B^T full B (p, p) into out (full itself without a basis); tmp (6, 6) is scratch."""
    if not use_basis:
        copy_block(full, out, full.shape[0])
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


@jit()
def expand(red, bas, use_basis, p, out, tmp):
    """Write B red B^T (6, 6) into out (red itself without a basis); tmp (6, 6) is scratch."""
    if not use_basis:
        copy_block(red, out, red.shape[0])
        return
    for a in range(6):
        for c in range(p):
            s = 0.0
            for i in range(p):
                s += bas[a, i] * red[i, c]
            tmp[a, c] = s
    for a in range(6):
        for b in range(6):
            s = 0.0
            for c in range(p):
                s += tmp[a, c] * bas[b, c]
            out[a, b] = s


@jit()
def cholesky_ok(a, p, low):
    """
    Return True if the leading p x p block of a is positive definite (Cholesky succeeds).

    low (6, 6) receives the lower factor.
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


@jit()
def solve_linear(m, v, p, x):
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


@jit()
def cholesky_substitute(low, v, p, x):
    """Solve (L L^T) x = v[:p] with the lower factor L in low[:p, :p] (x may be v)."""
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


@jit()
def solve_spd(m, v, p, x, low):
    """
    Solve m[:p, :p] x = v[:p] for a symmetric positive definite m by its Cholesky factor.

    Half the arithmetic of elimination; where the factor fails (m not numerically positive
    definite) Gaussian elimination solves instead. m and v are overwritten, low (at least
    p x p) is scratch. Returns True where the Cholesky factor in low is valid.
    """
    if not cholesky_ok(m, p, low):
        solve_linear(m, v, p, x)
        return False
    cholesky_substitute(low, v, p, x)
    return True


@jit()
def spd_block(a, p, k0, size, low, out):
    """
    Write the (k0:k0+size) diagonal block of a[:p, :p]^-1 into out (False: a is not PD).

    Solves for the block's `size` columns through a's Cholesky factor (in low): p^3/6 + size
    p^2 operations, where the whole inverse would take p^3/2.
    """
    if not cholesky_ok(a, p, low):
        return False
    e = np.empty(p)
    for col in range(size):
        for i in range(p):
            e[i] = 0.0
        e[k0 + col] = 1.0
        cholesky_substitute(low, e, p, e)
        for r in range(size):
            out[r, col] = e[k0 + r]
    for r in range(size):
        for col in range(r):
            mean = 0.5 * (out[r, col] + out[col, r])
            out[r, col] = mean
            out[col, r] = mean
    return True


@jit()
def spd_inverse(a, p, low, out):
    """
    Invert the leading p x p block of a symmetric a into out via Cholesky; return status.

    0: positive definite and well conditioned by the trace bound: lambda_min >= 1 / tr(a^-1)
    and lambda_max <= tr(a), so 1 / (tr(a) tr(a^-1)) above UNOBSERVABLE_RCOND passes the
    observability test without an eigen-decomposition;
    1: positive definite, the bound inconclusive (the caller asks the eigenvalues);
    2: not positive definite (out is undefined).
    """
    if not cholesky_ok(a, p, low):
        return 2
    # L^-1 into the lower triangle of out, column by column.
    for j in range(p):
        out[j, j] = 1.0 / low[j, j]
        for i in range(j + 1, p):
            s = 0.0
            for k in range(j, i):
                s -= low[i, k] * out[k, j]
            out[i, j] = s / low[i, i]
    # (L^-1)^T L^-1 into the upper triangle of low, then mirrored into out.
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


@jit()
def information_inverse(a, p, low, out):
    """
    Return True (and a[:p, :p]^-1 in out) where a is positive definite and observable.

    Observable: the smallest eigenvalue above UNOBSERVABLE_RCOND times the largest, decided by
    the trace bound where it suffices (spd_inverse), by the eigenvalues where it does not.
    """
    status = spd_inverse(a, p, low, out)
    if status == 2:
        return False
    if status == 0:
        return True
    vals, _ = eigh(a, p)
    return bool(vals[0] > UNOBSERVABLE_RCOND * vals[p - 1])


@jit()
def pseudo_inverse(a, p, out, bad, vecs):
    """
    Write the inverse of a[:p, :p] over its observable eigen-directions into out.

    bad (p,): True for the directions without information (eigenvalue at most
    UNOBSERVABLE_RCOND of the largest, or every direction of a non-finite a); vecs (p, p): the
    eigenvectors as columns (the identity for a non-finite a). Returns how many are bad.
    """
    zero(out, p)
    if not finite_block(a, p):
        for c in range(p):
            bad[c] = True
            for i in range(p):
                vecs[i, c] = 1.0 if i == c else 0.0
        return p
    vals, v = eigh(a, p)
    top = max(vals[p - 1], 0.0)
    nbad = 0
    for c in range(p):
        bad[c] = not vals[c] > UNOBSERVABLE_RCOND * top
        nbad += 1 if bad[c] else 0
        for i in range(p):
            vecs[i, c] = v[i, c]
        if not bad[c]:
            for i in range(p):
                for j in range(p):
                    out[i, j] += v[i, c] * v[j, c] / vals[c]
    return nbad


@jit()
def add_positive_part(cov, extra, low, scratch):
    """
    Add the positive part of the symmetric part of extra (6, 6) to cov; extra is overwritten.

    A positive definite extra is its own positive part, a negative definite one has none (a
    Cholesky factor decides each, without an eigen-decomposition); a non-finite one adds
    nothing. low and scratch (6, 6) are scratch.
    """
    n = extra.shape[0]
    symmetrize(extra, n)
    if not finite(extra):
        return
    if cholesky_ok(extra, n, low):
        for i in range(6):
            for j in range(6):
                cov[i, j] += extra[i, j]
        return
    for i in range(6):
        for j in range(6):
            scratch[i, j] = -extra[i, j]
    if cholesky_ok(scratch, n, low):
        return
    vals, vecs = eigh(extra, n)
    for k in range(6):
        if vals[k] > 0.0:
            for i in range(6):
                vi = vals[k] * vecs[i, k]
                for j in range(6):
                    cov[i, j] += vi * vecs[j, k]


# ----------------------------------------------------------------------------- bases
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
