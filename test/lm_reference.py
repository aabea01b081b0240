"""
Reference Levenberg-Marquardt in numpy: what the compiled kernel (kernels.lm) must reproduce.

The solver used this batched numpy iteration before the kernel replaced it; it stays here, in
the tests only, as an independent statement of the same algorithm (the same loss weights,
priors, damping, Newton fallback after a rejected step, stopping rules and constants), written
with whole-array operations instead of per-range loops, so the two share no arithmetic.
"""

from typing import Optional

import numpy as np

from uwb_relpose.core import geometry
from uwb_relpose.kernels.lm import (FTOL, GTOL, LAMBDA_INIT, LAMBDA_MAX, MAX_ITERATIONS,
                                    NEWTON_AFTER, ORBIT_MAX_STEP, STATUS_CONVERGED,
                                    STATUS_MAX_ITER, STATUS_STALLED, STEP_TOL)


def ranges_and_jacobian(tags, anchors, position, rotation):
    """Return the ranges (..., m, n) and Jacobian rows [u, C p x u] (..., m, n, 6), in numpy."""
    q = np.einsum('...ab,mb->...ma', rotation, tags)                  # C p_i
    diff = (position[..., None, :] + q)[..., :, None, :] - anchors     # (..., m, n, 3)
    f = np.linalg.norm(diff, axis=-1)
    u = diff / np.maximum(f, 1e-12)[..., None]
    return f, np.concatenate([u, np.cross(np.broadcast_to(q[..., :, None, :], u.shape), u)], -1)


def prior_terms(priors, t, c):
    """Return the priors' (cost (K,), information (K, 6, 6), descent vector (K, 6)) at (t, c)."""
    k = len(t)
    cost = np.zeros(k)
    h = np.zeros((k, 6, 6))
    g = np.zeros((k, 6))
    if priors.pose is not None:
        t0, c0, info = priors.pose
        e = np.concatenate([t - t0, geometry.so3_log(c @ np.swapaxes(c0, -1, -2))], -1)
        cost += np.einsum('ki,kij,kj->k', e, info, e)
        g -= np.einsum('kij,kj->ki', info, e)
        h += info
    if priors.gravity is not None:
        up_g, up_b, w = priors.gravity
        cu = np.einsum('kab,kb->ka', c, up_b)
        res = (cu - up_g) * w[:, None]
        jr = -geometry.skew(cu) * w[:, None, None]        # d res / d(left dtheta)
        cost += np.sum(res * res, -1)
        g[:, 3:] -= np.einsum('kai,ka->ki', jr, res)
        h[:, 3:, 3:] += np.swapaxes(jr, 1, 2) @ jr
    return cost, h, g


def _retract(t, c, full, center, straight):
    """
    Return the poses reached by steps full = (dt, dtheta) (K, 6) from (t, c).

    6-DOF: along the orbit about the host array's centre (distance change, turn about the
    centre, the rest of the rotation), straight where the turn exceeds ORBIT_MAX_STEP; 4-DOF
    straight (t + dt, exp(dtheta) C). The kernel's _retract, in whole-array form.
    """
    t_s, c_s = t + full[:, :3], geometry.so3_exp(full[:, 3:]) @ c
    if straight:
        return t_s, c_s
    v = t - center
    rho2 = np.sum(v * v, -1)
    with np.errstate(divide='ignore', invalid='ignore'):
        turn = np.cross(v, full[:, :3]) / rho2[:, None]
        grow = 1.0 + np.sum(v * full[:, :3], -1) / rho2
    orbit = (rho2 > 0.0) & (np.linalg.norm(turn, axis=-1) <= ORBIT_MAX_STEP)
    turn = np.where(orbit[:, None], turn, 0.0)
    ra = geometry.so3_exp(turn)
    t_o = center + np.where(orbit, grow, 1.0)[:, None] * np.einsum('kab,kb->ka', ra, v)
    c_o = ra @ geometry.so3_exp(full[:, 3:] - turn) @ c
    return np.where(orbit[:, None], t_o, t_s), np.where(orbit[:, None, None], c_o, c_s)


def _loss(r2: np.ndarray, loss: str, scale: float):
    """
    Return (rho(s), weights (..., 2)) for normalised squared residuals s = r^2.

    rho(s) = s for 'linear'. The weights are rho'(s), which scales the gradient, and
    max(rho'(s) + 2 s rho''(s), 0), the curvature of rho along r that scales J^T J: an outlier
    on Huber's linear part pulls with a bounded force but adds no curvature. Gauss-Newton
    steps weight the normal matrix by rho' (iteratively reweighted least squares: robust far
    from a minimum, but a majoriser that can crawl along a weakly observed valley for hundreds
    of iterations); Newton steps, taken once a step was rejected, use the true curvature.
    """
    if loss == 'linear':
        return r2, np.ones(r2.shape + (2,))
    c2 = scale * scale
    if loss == 'huber':
        big = r2 > c2
        r = np.sqrt(r2)
        grad = np.where(big, scale / np.maximum(r, 1e-300), 1.0)
        return np.where(big, 2.0 * scale * r - c2, r2), np.stack([grad, 1.0 * ~big], -1)
    if loss == 'cauchy':
        q = 1.0 / (1.0 + r2 / c2)
        return c2 * np.log1p(r2 / c2), np.stack([q, np.maximum(q * q * (1.0 - r2 / c2), 0.0)],
                                                -1)
    raise ValueError(f"loss: must be 'linear', 'huber' or 'cauchy', got {loss!r}")


def _reduce(h: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """Return B^T H B (K, p, p): a (K, 6, 6) matrix restricted to the free directions."""
    return np.swapaxes(basis, 1, 2) @ h @ basis


def _residual_curvature(tags, rot, f, jac, wres):
    """
    Return sum_ij w_ij r_ij Hess(f_ij) (K, 6, 6) in the (t, left dtheta) chart.

    With v = t + exp(dtheta) q_i - a_j, A_i = dv/d(t, dtheta) = [I, -[q_i]x] and u = v/|v|:
    Hess f = A^T (I - u u^T) A / f + [0, 0; 0, (u q^T + q u^T)/2 - (u.q) I]. Adding this
    curvature to J^T W J gives Newton's Hessian, which converges quadratically where the
    Gauss-Newton model is poor: the weakly observed rotation at long range (paper Remark 3).
    The package computes it in the kernel (kernels.rangemodel.curvature); this numpy form is the
    reference the kernel is tested against.
    """
    k = len(rot)
    q = np.swapaxes(rot @ tags.T, -1, -2)                          # (K, m, 3)
    u = jac[..., :3]
    c = wres / np.maximum(f, 1e-12)                                 # (K, m, n)
    csum = c.sum(-1)                                                # (K, m)
    qx = geometry.skew(q)                                           # (K, m, 3, 3)
    ata = np.zeros(q.shape[:2] + (6, 6))
    ata[..., :3, :3] = np.eye(3)
    ata[..., :3, 3:] = -qx
    ata[..., 3:, :3] = qx
    ata[..., 3:, 3:] = -(qx @ qx)
    out = np.einsum('km,kmab->kab', csum, ata)
    jr = jac.reshape(k, -1, 6)
    out -= np.swapaxes(jr * c.reshape(k, -1, 1), 1, 2) @ jr
    s = np.einsum('kmn,kmna->kma', wres, u)                         # (K, m, 3)
    sq = np.einsum('kma,kmb->kab', s, q)
    out[:, 3:, 3:] += 0.5 * (sq + np.swapaxes(sq, 1, 2)) - np.einsum('kma,kma->k', s, q)[
        :, None, None] * np.eye(3)
    return out


def levenberg_marquardt(tags: np.ndarray, anchors: np.ndarray, d: np.ndarray, sw: np.ndarray,
                        pos: np.ndarray, rot: np.ndarray, basis: Optional[np.ndarray] = None,
                        loss: str = 'linear', loss_scale: float = 1.345,
                        prior=None,
                        max_iterations: int = MAX_ITERATIONS):
    """
    Solve K problems of eq. 2-9 at once.

    d: (K, m, n) ranges with 0 where missing; sw: (K, m, n) 1/sigma, 0 where missing.
    pos (K, 3), rot (K, 3, 3): starts. basis: None (6-DOF) or (K, 6, p) columns spanning the
    free directions of each problem in the (t, left dtheta) chart (4-DOF: x, y, z and the yaw
    about the host's up axis). prior: None or a Priors with leading K. Returns pos, rot, cost,
    iterations, status, the range Jacobian (K, m, n, 6) and the normalised residuals (K, m, n)
    at the solution, each with leading K. Problems leave the working set as soon as they stop,
    so the arrays shrink as the batch converges.
    """
    k_all = len(pos)
    all_free = basis is None
    p = 6 if all_free else basis.shape[-1]
    bk = basis
    robust = loss != 'linear'
    pos = pos.copy()
    rot = rot.copy()
    out_cost = np.empty(k_all)
    out_iter = np.zeros(k_all, int)
    out_status = np.full(k_all, STATUS_MAX_ITER)
    out_jac = np.empty(d.shape + (6,))
    out_res = np.empty(d.shape)

    def evaluate(dk, swk, t, c, pk):
        f, jac = ranges_and_jacobian(tags, anchors, t, c)
        r = (dk - f) * swk
        r2 = r * r
        if robust:
            rho, wr = _loss(r2, loss, loss_scale)
        else:
            rho, wr = r2, None
        cost = rho.reshape(len(t), -1).sum(-1)
        e = None
        if pk is not None:
            pcost, ph, pg = prior_terms(pk, t, c)
            cost = cost + pcost
            e = (ph, pg)
        return cost, r, wr, jac, e, f

    act = np.arange(k_all)
    dk, swk, pk = d, sw, prior
    sw3 = swk[..., None]
    t, c = pos, rot
    cost, r, wr, jac, e, f = evaluate(dk, swk, t, c, pk)
    lam = np.full(k_all, LAMBDA_INIT)
    newton = np.zeros(k_all, bool)
    eye = np.eye(p)
    for it in range(1, max_iterations + 1):
        nk = len(act)
        jf = jac if all_free else np.einsum('kmna,kap->kmnp', jac, bk)
        jn = (jf * sw3).reshape(nk, -1, p)
        # Gauss-Newton weights the normal matrix by rho' (IRLS), robust far from a minimum.
        jg = np.swapaxes(jn if wr is None else jn * wr[..., 0].reshape(nk, -1, 1), 1, 2)
        h = jg @ jn
        g = (jg @ r.reshape(nk, -1, 1))[..., 0]
        if pk is not None:
            h = h + (e[0] if all_free else _reduce(e[0], bk))
            g = g + (e[1] if all_free else np.einsum('kap,ka->kp', bk, e[1]))
        diag = np.maximum(np.einsum('kii->ki', h), 1e-12)
        h_use = h
        nm = np.flatnonzero(newton)
        if nm.size:
            # Newton where its Hessian is positive definite, Gauss-Newton elsewhere (far from
            # a minimum). One batched Cholesky answers the common all-definite case.
            wres = (r * swk if wr is None else r * swk * wr[..., 0])[nm]
            curv = _residual_curvature(tags, c[nm], f[nm], jac[nm], wres)
            hn = h[nm]
            if wr is not None:
                # Newton's Hessian takes each residual's true curvature along r (see _loss).
                jnn = jn[nm]
                hn = np.swapaxes(jnn * wr[nm][..., 1].reshape(nm.size, -1, 1), 1, 2) @ jnn
                if pk is not None:
                    hn = hn + (e[0][nm] if all_free else _reduce(e[0][nm], bk[nm]))
            hn = hn - (curv if all_free else _reduce(curv, bk[nm]))
            try:
                np.linalg.cholesky(hn)
                pd = np.ones(nm.size, bool)
            except np.linalg.LinAlgError:
                pd = np.linalg.eigvalsh(hn)[:, 0] > 1e-9 * diag[nm].max(-1)
            h_use = h.copy()
            h_use[nm[pd]] = hn[pd]
        damped = h_use + (lam[:, None] * diag)[..., None] * eye
        step = np.linalg.solve(damped, g[..., None])[..., 0]
        full = step if all_free else np.einsum('kap,kp->ka', bk, step)
        t_new, c_new = _retract(t, c, full, anchors.mean(0), not all_free)
        cost_new, r_new, wr_new, jac_new, e_new, f_new = evaluate(dk, swk, t_new, c_new, pk)
        accept = cost_new <= cost
        # A rejected Gauss-Newton step means its quadratic model is poor here (the curved
        # valley of a weakly observed rotation): that problem continues with Newton steps, as
        # does one still running after NEWTON_AFTER steps.
        newton |= ~accept | (it >= NEWTON_AFTER)
        # Stopping tests on the step just tried.
        conv = ((np.einsum('ki,kij,kj->k', step, h, step) <= STEP_TOL * STEP_TOL)
                | (accept & (cost - cost_new <= FTOL * cost))
                | (np.abs(g).max(-1) <= GTOL))
        lam = np.where(accept, np.maximum(lam * 0.1, 1e-15), lam * 10.0)
        if accept.all():
            t, c, cost, r, wr, jac, e, f = (t_new, c_new, cost_new, r_new, wr_new, jac_new,
                                            e_new, f_new)
        else:
            a1, a2, a3 = accept[:, None], accept[:, None, None], accept[:, None, None, None]
            t = np.where(a1, t_new, t)
            c = np.where(a2, c_new, c)
            cost = np.where(accept, cost_new, cost)
            r = np.where(a2, r_new, r)
            f = np.where(a2, f_new, f)
            jac = np.where(a3, jac_new, jac)
            if wr is not None:
                wr = np.where(a3, wr_new, wr)
            if e is not None:
                e = (np.where(a2, e_new[0], e[0]), np.where(a1, e_new[1], e[1]))
        stalled = lam > LAMBDA_MAX
        done = conv | stalled
        if it == max_iterations:
            done[:] = True
        if done.any():
            ids = act[done]
            pos[ids], rot[ids], out_cost[ids], out_iter[ids] = t[done], c[done], cost[done], it
            out_jac[ids] = jac[done]
            out_res[ids] = r[done]
            out_status[ids] = np.where(conv[done] & np.isfinite(cost[done]), STATUS_CONVERGED,
                                       np.where(stalled[done] | ~np.isfinite(cost[done]),
                                                STATUS_STALLED, STATUS_MAX_ITER))
            keep = ~done
            if not keep.any():
                break
            act = act[keep]
            t, c, cost, r, jac, lam = t[keep], c[keep], cost[keep], r[keep], jac[keep], lam[keep]
            f, newton = f[keep], newton[keep]
            dk, swk, sw3 = dk[keep], swk[keep], sw3[keep]
            if bk is not None:
                bk = bk[keep]
            if wr is not None:
                wr = wr[keep]
            if pk is not None:
                pk = pk.select(keep)
                e = (e[0][keep], e[1][keep])
    return pos, rot, out_cost, out_iter, out_status, out_jac, out_res
