"""
The range model in the kernels: d_ij = |t + C p_i - a_j| (eq. 2-3), its Jacobian and priors.

`range_row` is the package's one statement of a range and its Jacobian row
[u_ij, (C p_i) x u_ij] (eq. 3-2, 3-11/3-12 written for the left, host-frame rotation
perturbation of doc/design.md); the LM's evaluation, the information at a pose and the
batched `ranges_and_jacobian` (what uwb_relpose.core.model exposes) all call it. Also: the
information J^T W J of a Jacobian, the residuals' curvature (the Newton term) and the prior
terms (pose prior and both robots' gravity).
"""

import math

import numpy as np

from uwb_relpose.kernels.compile import jit, kernel_array
from uwb_relpose.kernels.linalg import zero
from uwb_relpose.kernels.so3 import log

LOSS_LINEAR = 0
LOSS_HUBER = 1
LOSS_CAUCHY = 2
LOSS_CODES = {'linear': LOSS_LINEAR, 'huber': LOSS_HUBER, 'cauchy': LOSS_CAUCHY}


@jit()
def range_row(t, q0, q1, q2, anchor):
    """
    Return (f, g0, .., g5): the range from anchor to the tag at t + q (q = C p_i) and its row.

    g = [u, q x u] with u the unit vector from the anchor to the tag; a range of zero (the
    tag on the anchor) takes the direction of a 1e-12 m one, and NaN stays NaN.
    """
    d0 = t[0] + q0 - anchor[0]
    d1 = t[1] + q1 - anchor[1]
    d2 = t[2] + q2 - anchor[2]
    f = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    inv = 1.0 / max(f, 1e-12)
    u0, u1, u2 = d0 * inv, d1 * inv, d2 * inv
    return f, u0, u1, u2, q1 * u2 - q2 * u1, q2 * u0 - q0 * u2, q0 * u1 - q1 * u0


@jit()
def tag_offsets(tags, c, q):
    """Write q_i = C p_i (m, 3) for the tags p_i (m, 3)."""
    for i in range(tags.shape[0]):
        for a in range(3):
            q[i, a] = c[a, 0] * tags[i, 0] + c[a, 1] * tags[i, 1] + c[a, 2] * tags[i, 2]


@jit()
def evaluate(tags, anchors, dk, swk, t, c, loss, scale, q, f, jac, r, wr, wc):
    """
    Fill q = C p_i, ranges f, Jacobian, normalised residuals r and the loss weights.

    Returns the range part of the cost, sum rho(s) over s = r^2. wr = rho'(s) scales the
    gradient (and the Gauss-Newton normal matrix: IRLS); wc = max(rho'(s) + 2 s rho''(s), 0)
    is rho's curvature along r, which scales J^T J in Newton steps (an outlier on Huber's
    linear part pulls with a bounded force but adds no curvature).
    """
    m, n = dk.shape
    c2 = scale * scale
    cost = 0.0
    tag_offsets(tags, c, q)
    for i in range(m):
        q0, q1, q2 = q[i, 0], q[i, 1], q[i, 2]
        for j in range(n):
            fij, g0, g1, g2, g3, g4, g5 = range_row(t, q0, q1, q2, anchors[j])
            f[i, j] = fij
            jac[i, j, 0] = g0
            jac[i, j, 1] = g1
            jac[i, j, 2] = g2
            jac[i, j, 3] = g3
            jac[i, j, 4] = g4
            jac[i, j, 5] = g5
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


@jit()
def information(jac, sw, out):
    """Write J^T W J = sum_ij (sw_ij g_ij)(sw_ij g_ij)^T of one epoch (jac (m, n, 6)) into out."""
    zero(out, out.shape[0])
    for i in range(sw.shape[0]):
        for j in range(sw.shape[1]):
            w = sw[i, j]
            if w == 0.0:
                continue
            for a in range(6):
                ga = jac[i, j, a] * w
                for b in range(a, 6):
                    out[a, b] += ga * jac[i, j, b] * w
    for a in range(6):
        for b in range(a):
            out[a, b] = out[b, a]


@jit()
def _information_batch(jac, sw, out):
    """Write information() of every epoch k into out[k] (K, 6, 6)."""
    for k in range(jac.shape[0]):
        information(jac[k], sw[k], out[k])


def fisher_information(jac, sw) -> np.ndarray:
    """Return J^T W J (..., 6, 6) of Jacobians (..., m, n, 6) with weights 1/sigma (..., m, n)."""
    jac = np.asarray(jac, float)
    lead = jac.shape[:-3]
    sw = np.broadcast_to(np.asarray(sw, float), jac.shape[:-1])
    out = np.empty((int(np.prod(lead, dtype=int)), 6, 6))
    _information_batch(kernel_array(jac.reshape((-1,) + jac.shape[-3:])),
                       kernel_array(sw.reshape((-1,) + sw.shape[-2:])), out)
    return out.reshape(lead + (6, 6))


@jit()
def information_at(tags, anchors, sw, t, c, q, out):
    """Write the range information J^T W J at the pose (t, c) into out; q (m, 3) is scratch."""
    zero(out, out.shape[0])
    tag_offsets(tags, c, q)
    for i in range(sw.shape[0]):
        q0, q1, q2 = q[i, 0], q[i, 1], q[i, 2]
        for j in range(sw.shape[1]):
            w = sw[i, j]
            if w == 0.0:
                continue
            _, g0, g1, g2, g3, g4, g5 = range_row(t, q0, q1, q2, anchors[j])
            g = (g0 * w, g1 * w, g2 * w, g3 * w, g4 * w, g5 * w)
            for a in range(6):
                for b in range(a, 6):
                    out[a, b] += g[a] * g[b]
    for a in range(6):
        for b in range(a):
            out[a, b] = out[b, a]


@jit()
def _ranges_and_jacobian(tags, anchors, pos, rot, f, jac):
    """Write the ranges (K, m, n) and Jacobians (K, m, n, 6) at K poses."""
    q = np.empty((tags.shape[0], 3))
    for k in range(pos.shape[0]):
        tag_offsets(tags, rot[k], q)
        for i in range(tags.shape[0]):
            for j in range(anchors.shape[0]):
                row = range_row(pos[k], q[i, 0], q[i, 1], q[i, 2], anchors[j])
                f[k, i, j] = row[0]
                for a in range(6):
                    jac[k, i, j, a] = row[1 + a]


def ranges_and_jacobian(tags, anchors, position, rotation):
    """Return (f (..., m, n), J (..., m, n, 6)) at poses (..., 3), (..., 3, 3) (see range_row)."""
    tags, anchors = kernel_array(tags), kernel_array(anchors)
    position = np.asarray(position, float)
    rotation = np.asarray(rotation, float)
    lead = np.broadcast_shapes(position.shape[:-1], rotation.shape[:-2])
    pos = kernel_array(np.broadcast_to(position, lead + (3,)).reshape(-1, 3))
    rot = kernel_array(np.broadcast_to(rotation, lead + (3, 3)).reshape(-1, 3, 3))
    m, n = len(tags), len(anchors)
    f, jac = np.empty((len(pos), m, n)), np.empty((len(pos), m, n, 6))
    _ranges_and_jacobian(tags, anchors, pos, rot, f, jac)
    return f.reshape(lead + (m, n)), jac.reshape(lead + (m, n, 6))


@jit()
def prior_terms(t, c, has_pose, t0, c0, info, has_grav, up_g, up_b, gw, ph, pg, rel, e, jr):
    """
    Fill the prior information ph (6, 6) and descent vector pg (6,); return its cost.

    Priors.terms for one problem: pose prior on [t - t0, log(C C0^T)] and the gravity residual
    (C u_B - u_G) / sigma with Jacobian -[C u_B]x / sigma (left perturbation). rel (3, 3),
    e (6,) and jr (3, 3) are scratch.
    """
    zero(ph, ph.shape[0])
    for a in range(6):
        pg[a] = 0.0
    cost = 0.0
    if has_pose:
        for a in range(3):
            for b in range(3):
                rel[a, b] = c[a, 0] * c0[b, 0] + c[a, 1] * c0[b, 1] + c[a, 2] * c0[b, 2]
        e[0], e[1], e[2] = t[0] - t0[0], t[1] - t0[1], t[2] - t0[2]
        log(rel, e[3:])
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
        zero(jr, jr.shape[0])   # -[C u_B]x / sigma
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


@jit()
def curvature(q, f, jac, r, swk, wr, out, sq):
    """
    Write sum_ij w_ij r_ij Hess(f_ij) (6, 6) into out, for one problem.

    Hess f = A^T (I - u u^T) A / f + [0, 0; 0, (u q^T + q u^T)/2 - (u.q) I] with
    A = [I, -[q]x]; the weighted residual is r sw wr (r already carries one sw). sq (3, 3) is
    scratch.
    """
    m, n = f.shape
    zero(out, out.shape[0])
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


@jit()
def _prior_information(rot, has_pose, pinfo, has_grav, up_b, gw, out):
    """Write the prior information (K, 6, 6) at the rotations (prior_terms, at the mean)."""
    t, e6, pg = np.zeros(3), np.zeros(6), np.zeros(6)
    rel, jr = np.zeros((3, 3)), np.zeros((3, 3))
    for k in range(rot.shape[0]):
        kp = k if has_pose else 0
        kg = k if has_grav else 0
        # The pose prior's information does not depend on where it is taken: its mean is
        # passed as the point itself (t, C), so its residual is zero.
        prior_terms(t, rot[k], has_pose, t, rot[k], pinfo[kp], has_grav, up_b[kg], up_b[kg],
                    gw[kg], out[k], pg, rel, e6, jr)


def prior_information(rot, pose_information=None, gravity=None) -> np.ndarray:
    """
    Return the prior information (K, 6, 6) at rotations (K, 3, 3) (prior_terms' matrix).

    pose_information: (K, 6, 6) of a pose prior, or None; gravity: (up in FG (K, 3), up in FB
    (K, 3), 1/sigma (K,)), or None. The gravity term's information depends on the rotation
    only (its residual's Jacobian is -[C u_B]x / sigma).
    """
    rot = kernel_array(rot)
    out = np.empty((len(rot), 6, 6))
    pinfo = kernel_array(pose_information) if pose_information is not None else _NO_INFO
    up_b, gw = (kernel_array(gravity[1]), kernel_array(gravity[2])) if gravity is not None \
        else (_NO_UP, _NO_WEIGHT)
    _prior_information(rot, pose_information is not None, pinfo, gravity is not None, up_b, gw,
                       out)
    return out


_NO_INFO, _NO_UP, _NO_WEIGHT = np.zeros((1, 6, 6)), np.zeros((1, 3)), np.zeros(1)


# The compiled functions the Python wrappers above call: what the cache must hold for this
# module (kernels.warmup checks them).
ENTRY_POINTS = {'ranges_and_jacobian': _ranges_and_jacobian,
                'prior_information': _prior_information}
