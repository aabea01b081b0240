"""
The symmetric eigen-decomposition of the kernels' small matrices (6x6 and smaller).

Householder reduction to tridiagonal form, then the implicit QL iteration with Wilkinson
shifts (the tred2/tql2 pair of EISPACK). The package's one eigen-solver: the covariance, the
observability tests, the twins' metric and the Kabsch rotation all call it.
"""

import math

import numpy as np

from uwb_relpose.kernels.compile import jit


@jit()
def norm2(x, y):
    """Return sqrt(x^2 + y^2): the plain formula, or math.hypot where it would over/underflow."""
    r = math.sqrt(x * x + y * y)
    if 1e-150 < r < 1e150:
        return r
    return math.hypot(x, y)


@jit()
def eigh(a, n):
    """Return (eigenvalues ascending (n,), eigenvectors (n, n) as columns): see eigh_into."""
    d = np.empty(n)
    v = np.empty((n, n))
    eigh_into(a, n, d, np.empty(n), v)
    return d, v


@jit()
def eigh_into(a, n, d, e, v):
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
                r = norm2(p, 1.0)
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
                    r = norm2(p, e[i])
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
