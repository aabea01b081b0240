"""
The window estimator's factors in the kernels: ranges, priors and odometry of K epochs.

The arithmetic of uwb_relpose.tracking.window, which says what each factor is; each kernel
accumulates its factors' contributions to the window's normal equations (information blocks and
half-gradients J^T W r) and returns their cost, from the package's one range row
(rangemodel.range_row) and prior terms (rangemodel.prior_terms). Pass size-0 output arrays for
the cost alone.
"""

import numpy as np

from uwb_relpose.kernels.compile import jit
from uwb_relpose.kernels.rangemodel import prior_terms, range_row, tag_offsets
from uwb_relpose.kernels.so3 import log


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
