"""
The window estimator in the kernels: its factors, its normal equations and its LM.

The arithmetic of uwb_relpose.tracking.window, which says what each factor is. The factor
kernels (ranges, priors, odometry of K epochs) accumulate their contributions to the window's
normal equations (information blocks and half-gradients J^T W r) and return their cost, from the
package's one range row (rangemodel.range_row) and prior terms (rangemodel.prior_terms); pass
size-0 output arrays for the cost alone. window_system assembles them with the marginal prior
into the dense system of the unknowns [pose 0, ..., pose K-1, link biases]; window_lm runs the
Levenberg-Marquardt iterations on it. Compiled, the window solves without Python or BLAS in its
loop: a threaded BLAS on a busy 2-core computer can take 50 ms for one 96 x 96 solve.
"""

import math

import numpy as np

from uwb_relpose.kernels.compile import jit
from uwb_relpose.kernels.linalg import cholesky_substitute, solve_spd, spd_block, spd_inverse
from uwb_relpose.kernels.rangemodel import prior_terms, range_row, tag_offsets
from uwb_relpose.kernels.so3 import exp_left, log, times_transpose


@jit()
def window_ranges(tags, anchors, t, c, b, d0, sw, scale, h_pp, h_pb, h_bb, g_p, g_b):
    """
    Write the range factors of K epochs of a window into its normal equations; return cost.

    Residual z = (d0 - b - f(T_k)) sw per used range (sw > 0), Huber at `scale` (IRLS weight
    w = min(1, scale / |z|), cost z^2 or 2 scale |z| - scale^2); the Jacobian rows are
    -sw [u, q x u] for the pose (range_row) and -sw for the link's bias. Accumulated:
    h_pp (K, 6, 6), h_pb (K, 6, B), h_bb (B,), and the half-gradients g_p (K, 6), g_b (B,)
    (J^T w z). want no system: pass size-0 arrays for the outputs (h_pp.shape[0] == 0).
    """
    kk = d0.shape[0]
    m, n = tags.shape[0], anchors.shape[0]
    want = h_pp.shape[0] > 0
    q = np.empty((m, 3))
    cost = 0.0
    if want:
        h_pp[:, :, :] = 0.0
        h_pb[:, :, :] = 0.0
        h_bb[:] = 0.0
        g_p[:, :] = 0.0
        g_b[:] = 0.0
    for k in range(kk):
        tag_offsets(tags, c[k], q)
        for i in range(m):
            for j in range(n):
                s = sw[k, i, j]
                if s == 0.0:
                    continue
                row = range_row(t[k], q[i, 0], q[i, 1], q[i, 2], anchors[j])
                link = i * n + j
                z = (d0[k, i, j] - b[link] - row[0]) * s
                a = abs(z)
                if a > scale:
                    cost += 2.0 * scale * a - scale * scale
                    w = scale / a
                else:
                    cost += z * z
                    w = 1.0
                if not want:
                    continue
                ws2 = w * s * s
                r_m = z / s                               # the residual in metres
                for p in range(6):
                    gp = row[1 + p] * ws2
                    for q2 in range(p, 6):
                        h_pp[k, p, q2] += gp * row[1 + q2]
                    h_pb[k, p, link] += gp
                    g_p[k, p] -= gp * r_m
                h_bb[link] += ws2
                g_b[link] -= ws2 * r_m
        if want:
            for p in range(6):
                for q2 in range(p):
                    h_pp[k, p, q2] = h_pp[k, q2, p]
    return cost


@jit()
def window_priors(t, c, grav, up_g, up_b, gw, pose, t0, c0, info, h_pp, g_p):
    """
    Write K epochs' gravity and pose priors into the normal equations; return their cost.

    grav (K,) / pose (K,) flag the epochs that have each prior; their arrays are (K, ...)
    (rows of epochs without one are not read).
    """
    kk = t.shape[0]
    want = h_pp.shape[0] > 0
    ph, pg = np.empty((6, 6)), np.empty(6)
    rel, e, jr = np.empty((3, 3)), np.empty(6), np.empty((3, 3))
    cost = 0.0
    for k in range(kk):
        if not (grav[k] or pose[k]):
            if want:
                for a in range(6):
                    g_p[k, a] = 0.0
                    for b in range(6):
                        h_pp[k, a, b] = 0.0
            continue
        cost += prior_terms(t[k], c[k], pose[k], t0[k], c0[k], info[k], grav[k], up_g[k],
                            up_b[k], gw[k], ph, pg, rel, e, jr)
        if want:
            for a in range(6):
                g_p[k, a] = -pg[a]
                for b in range(6):
                    h_pp[k, a, b] = ph[a, b]
    return cost


@jit()
def window_odometry(t, c, ra_t, ta, rb, tb, w, jk, err):
    """
    Write the odometry residuals into epochs 1..K-1 (err (K-1, 6)) and Jacobians; return cost.

    The residual into epoch k: [t_k - t_pred, log(C_k C_pred^T)] with t_pred, C_pred =
    dA^-1 T_{k-1} dB (ra_t = dA's rotation transposed, ta its translation, rb, tb dB's);
    jk (K-1, 6, 6): its Jacobian with respect to epoch k-1 (the identity for epoch k); w the
    factors' information. A size-0 jk: the cost alone.
    """
    want = jk.shape[0] > 0
    cdb, tp = np.empty(3), np.empty(3)
    cp, tmp, rel = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    cost = 0.0
    for k in range(1, t.shape[0]):
        i = k - 1
        for a in range(3):
            cdb[a] = c[i, a, 0] * tb[i, 0] + c[i, a, 1] * tb[i, 1] + c[i, a, 2] * tb[i, 2]
        for a in range(3):
            s = 0.0
            for b in range(3):
                s += ra_t[i, a, b] * (t[i, b] + cdb[b] - ta[i, b])
            tp[a] = s
            for b in range(3):
                tmp[a, b] = c[i, a, 0] * rb[i, 0, b] + c[i, a, 1] * rb[i, 1, b] + \
                    c[i, a, 2] * rb[i, 2, b]
        for a in range(3):
            for b in range(3):
                cp[a, b] = ra_t[i, a, 0] * tmp[0, b] + ra_t[i, a, 1] * tmp[1, b] + \
                    ra_t[i, a, 2] * tmp[2, b]
        for a in range(3):
            for b in range(3):
                rel[a, b] = c[k, a, 0] * cp[b, 0] + c[k, a, 1] * cp[b, 1] + \
                    c[k, a, 2] * cp[b, 2]
            err[i, a] = t[k, a] - tp[a]
        log(rel, err[i, 3:])
        for a in range(6):
            s = 0.0
            for b in range(6):
                s += w[i, a, b] * err[i, b]
            cost += err[i, a] * s
        if want:
            for a in range(6):
                for b in range(6):
                    jk[i, a, b] = 0.0
            # -R_A^T on the position and rotation, R_A^T [C dB_t]x across.
            for a in range(3):
                for b in range(3):
                    jk[i, a, b] = -ra_t[i, a, b]
                    jk[i, 3 + a, 3 + b] = -ra_t[i, a, b]
                jk[i, a, 3] = ra_t[i, a, 1] * cdb[2] - ra_t[i, a, 2] * cdb[1]
                jk[i, a, 4] = ra_t[i, a, 2] * cdb[0] - ra_t[i, a, 0] * cdb[2]
                jk[i, a, 5] = ra_t[i, a, 0] * cdb[1] - ra_t[i, a, 1] * cdb[0]
    return cost


@jit()
def window_system(tags, anchors, t, c, b, d0, sw, scale, grav, up_g, up_b, gw, pose, t0, c0,
                  info, ra_t, ta, rb, tb, w_odo, marg_info, marg_grad, marg_t, marg_c, marg_b,
                  has_marg, want, h, g):
    """
    Return the window's cost at (t, c, b); with want, its normal equations in h (N, N), g (N,).

    N = 6 K + B: the K poses' [dt, dtheta] (left chart) then the B link biases. The factors:
    ranges and priors of every epoch, odometry into epochs 1..K-1 (ra_t, ta, rb, tb, w_odo
    (K-1, ...)), and the marginal prior on [pose 0, biases]: cost delta^T M delta + 2 m^T delta
    with delta = [t_0 - marg_t, log(C_0 marg_c^T), b - marg_b] (its pose part zero without
    has_marg), information M = marg_info and linear term m = marg_grad.
    """
    kk = t.shape[0]
    nb = b.shape[0]
    nb0 = 6 * kk
    size = kk if want else 0
    h_pp, h_pb = np.empty((size, 6, 6)), np.empty((size, 6, nb))
    h_bb, g_p, g_b = np.empty(nb), np.empty((size, 6)), np.empty(nb)
    cost = window_ranges(tags, anchors, t, c, b, d0, sw, scale, h_pp, h_pb, h_bb, g_p, g_b)
    ph, pg = np.empty((size, 6, 6)), np.empty((size, 6))
    cost += window_priors(t, c, grav, up_g, up_b, gw, pose, t0, c0, info, ph, pg)
    nodo = max(kk - 1, 0)
    jk, err = np.empty((nodo if want else 0, 6, 6)), np.empty((nodo, 6))
    cost += window_odometry(t, c, ra_t, ta, rb, tb, w_odo, jk, err)
    nm = 6 + nb
    delta, md = np.empty(nm), np.empty(nm)
    for a in range(6):
        delta[a] = 0.0
    if has_marg:
        rel = np.empty((3, 3))
        for a in range(3):
            delta[a] = t[0, a] - marg_t[a]
        times_transpose(c[0], marg_c, rel)
        log(rel, delta[3:6])
    for a in range(nb):
        delta[6 + a] = b[a] - marg_b[a]
    for a in range(nm):
        s = 0.0
        for q in range(nm):
            s += marg_info[a, q] * delta[q]
        md[a] = s
        cost += delta[a] * (s + 2.0 * marg_grad[a])
    if not want:
        return cost
    n = nb0 + nb
    for i in range(n):
        g[i] = 0.0
        for j in range(n):
            h[i, j] = 0.0
    for k in range(kk):
        o = 6 * k
        for p in range(6):
            g[o + p] = g_p[k, p] + pg[k, p]
            for q in range(6):
                h[o + p, o + q] = h_pp[k, p, q] + ph[k, p, q]
            for link in range(nb):
                h[o + p, nb0 + link] = h_pb[k, p, link]
                h[nb0 + link, o + p] = h_pb[k, p, link]
    jw = np.empty((6, 6))
    for i in range(nodo):            # the factor between poses i and i + 1
        o, o1 = 6 * i, 6 * (i + 1)
        for p in range(6):
            for q in range(6):
                s = 0.0
                for r in range(6):
                    s += jk[i, r, p] * w_odo[i, r, q]
                jw[p, q] = s                               # J^T W
        for p in range(6):
            sg, sg1 = 0.0, 0.0
            for q in range(6):
                s = 0.0
                for r in range(6):
                    s += jw[p, r] * jk[i, r, q]
                h[o + p, o + q] += s
                h[o1 + p, o1 + q] += w_odo[i, p, q]
                h[o + p, o1 + q] += jw[p, q]
                h[o1 + q, o + p] += jw[p, q]
                sg += jw[p, q] * err[i, q]
                sg1 += w_odo[i, p, q] * err[i, q]
            g[o + p] += sg
            g[o1 + p] += sg1
    for link in range(nb):
        h[nb0 + link, nb0 + link] += h_bb[link]
        g[nb0 + link] += g_b[link]
    for a in range(nm):
        ia = a if a < 6 else nb0 + a - 6
        g[ia] += md[a] + marg_grad[a]
        for q in range(nm):
            h[ia, q if q < 6 else nb0 + q - 6] += marg_info[a, q]
    return cost


@jit()
def _quadratic(x, h, n):
    """Return x^T h x over the leading n entries."""
    total = 0.0
    for i in range(n):
        s = 0.0
        for j in range(n):
            s += h[i, j] * x[j]
        total += x[i] * s
    return total


@jit()
def window_lm(tags, anchors, t, c, b, d0, sw, scale, grav, up_g, up_b, gw, pose, t0, c0, info,
              ra_t, ta, rb, tb, w_odo, marg_info, marg_grad, marg_t, marg_c, marg_b, has_marg,
              max_iterations, lam, step_tol2, cost_tol, h, g):
    """
    Run Levenberg-Marquardt on the window from (t, c, b); return (cost, linearisations).

    Marquardt's damping (H + lam diag(H)) step = -g, each accepted step dividing lam by 10, each
    rejected one multiplying it by 10. Converged when a step's length in the window's
    information (step^T H step) is below step_tol2, or when the next step, estimated with the
    last factorisation (a chord step: one substitution, no new factor), is, or when an
    accepted step lowered the cost (chi-square units) by less than cost_tol. t, c, b end at the
    solution, h and g at its normal equations. With max_iterations 0: the cost, h and g at
    (t, c, b), which stay as they are.
    """
    kk = t.shape[0]
    nb = b.shape[0]
    n = 6 * kk + nb
    cost = window_system(tags, anchors, t, c, b, d0, sw, scale, grav, up_g, up_b, gw, pose,
                         t0, c0, info, ra_t, ta, rb, tb, w_odo, marg_info, marg_grad, marg_t,
                         marg_c, marg_b, has_marg, True, h, g)
    a, low = np.empty((n, n)), np.empty((n, n))
    v, step = np.empty(n), np.empty(n)
    t1, c1, b1 = np.empty_like(t), np.empty_like(c), np.empty_like(b)
    h1, g1 = np.empty_like(h), np.empty_like(g)
    count = 0
    while count < max_iterations:
        count += 1
        for i in range(n):
            for j in range(n):
                a[i, j] = h[i, j]
            a[i, i] += lam * max(h[i, i], 1e-12)
            v[i] = -g[i]
        factored = solve_spd(a, v, n, step, low)
        ok = True
        for i in range(n):
            if not math.isfinite(step[i]):
                ok = False
        if not ok:
            lam *= 10.0
            if lam > 1e8:
                break
            continue
        small = _quadratic(step, h, n) < step_tol2
        for k in range(kk):
            for q in range(3):
                t1[k, q] = t[k, q] + step[6 * k + q]
            exp_left(step[6 * k + 3:6 * k + 6], c[k], c1[k])
        for q in range(nb):
            b1[q] = b[q] + step[6 * kk + q]
        new_cost = window_system(tags, anchors, t1, c1, b1, d0, sw, scale, grav, up_g, up_b,
                                 gw, pose, t0, c0, info, ra_t, ta, rb, tb, w_odo, marg_info,
                                 marg_grad, marg_t, marg_c, marg_b, has_marg, True, h1, g1)
        if new_cost <= cost:
            t[:, :] = t1
            c[:, :, :] = c1
            b[:] = b1
            h[:, :] = h1
            g[:] = g1
            gain = cost - new_cost
            cost = new_cost
            lam = max(lam * 0.1, 1e-12)
            if small or gain < cost_tol:
                break
            if factored:
                for i in range(n):
                    v[i] = -g[i]
                cholesky_substitute(low, v, n, step)
                if _quadratic(step, h, n) < step_tol2:
                    break
        else:
            lam *= 10.0
            if lam > 1e8:
                break
    return cost, count


def warm() -> None:
    """
    Run the window's kernels once on a two-epoch problem (readying their compiled code).

    With the argument types the window estimator passes (uwb_relpose.tracking.window), so
    that the versions compiled or loaded here are the ones it calls.
    """
    kk, m, n = 2, 3, 3
    nb = m * n
    tags = np.eye(3)
    anchors = 2.0 * np.eye(3)
    t = np.tile([5.0, 0.0, 0.0], (kk, 1))
    c = np.tile(np.eye(3), (kk, 1, 1))
    d0 = np.full((kk, m, n), 5.0)
    flags = np.ones(kk, np.bool_)
    priors = (flags, np.zeros((kk, 3)), np.zeros((kk, 3)), np.ones(kk), flags.copy(),
              np.zeros((kk, 3)), c.copy(), np.tile(np.eye(6), (kk, 1, 1)))
    odom = (np.tile(np.eye(3), (kk - 1, 1, 1)), np.zeros((kk - 1, 3)),
            np.tile(np.eye(3), (kk - 1, 1, 1)), np.zeros((kk - 1, 3)),
            np.tile(np.eye(6), (kk - 1, 1, 1)))
    size = 6 * kk + nb
    h, g = np.empty((size, size)), np.empty(size)
    args = (tags, anchors, t, c, np.zeros(nb), d0, np.ones((kk, m, n)), 1.345, *priors,
            *odom, np.eye(6 + nb), np.zeros(6 + nb), np.zeros(3), np.eye(3), np.zeros(nb),
            True)
    window_lm(*args, 10, 1e-4, 1e-4, 1e-3, h, g)
    low, out = np.empty((size, size)), np.empty((6, 6))
    spd_block(h, size, 6, 6, low, out)
    spd_inverse(np.eye(nb), nb, np.empty((nb, nb)), np.empty((nb, nb)))
