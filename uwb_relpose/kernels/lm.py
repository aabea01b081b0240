"""
The Levenberg-Marquardt kernel: eq. 2-9 for K problems, one problem per loop.

The solver's only LM. The free directions are a `basis` (None for 6-DOF, or (K, 6, p) columns
spanning each problem's free directions). The 6x6 normal equations are accumulated range by
range (no per-pair temporaries), so the cost is the arithmetic, not the interpreter.
test/lm_reference.py states the same iteration with numpy array operations (the same loss
weights, priors, damping, Newton fallback after a rejected step, stopping rules and
constants) and test_lm_kernel checks that the two agree problem for problem.
"""

import math
from typing import Optional

from numba import prange
import numpy as np

from uwb_relpose.kernels.compile import chunks, jit, kernel_array, PARALLEL_LOCK, use_parallel
from uwb_relpose.kernels.linalg import cholesky_ok, copy_block, reduce, solve_spd, zero
from uwb_relpose.kernels.rangemodel import (curvature, evaluate, LOSS_CODES, LOSS_LINEAR,
                                            prior_terms)
from uwb_relpose.kernels.so3 import exp_left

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
# Marquardt's damping: start small (nearly Gauss-Newton), divide by 10 after an accepted
# step and multiply by 10 after a rejected one (Marquardt 1963); beyond LAMBDA_MAX the step
# is nil to double precision and the problem has stalled.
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


# ----------------------------------------------------------------------------- one step
@jit()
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
            exp_left(turn, tmp, ra)
            for a in range(3):
                t_new[a] = center[a] + grow * (ra[a, 0] * v0 + ra[a, 1] * v1 + ra[a, 2] * v2)
                turn[a] = full[3 + a] - turn[a]
            exp_left(turn, c, tmp)
            for a in range(3):
                for b in range(3):
                    c_new[a, b] = ra[a, 0] * tmp[0, b] + ra[a, 1] * tmp[1, b] + \
                        ra[a, 2] * tmp[2, b]
            return
    for a in range(3):
        t_new[a] = t[a] + full[a]
    turn[0], turn[1], turn[2] = full[3], full[4], full[5]
    exp_left(turn, c, c_new)


@jit()
def _normal_equations(jac, r, wr, wc, swk, bas, use_basis, p, own_curv, jb, g, h, h_curv):
    """
    Write the reduced J^T W J (h) and J^T W r (g), one range at a time.

    own_curv: also the Newton normal matrix with each residual's curvature weight wc (a
    robust loss in Newton steps; with the linear loss that weight is 1 and it is h itself).
    """
    zero(h, h.shape[0])
    for a in range(6):
        g[a] = 0.0
    if own_curv:
        zero(h_curv, h_curv.shape[0])
    m, n = swk.shape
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


@jit()
def _add_prior(ph, pg, bas, use_basis, p, own_curv, h, h_curv, g, red, tmp):
    """Add the reduced prior information ph and descent vector pg to the normal equations."""
    reduce(ph, bas, use_basis, p, red, tmp)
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


@jit()
def _damped_step(h_use, diag, lam, g, p, bas, use_basis, damped, rhs, step, full, low):
    """Solve (h_use + lam diag) step = g and map the step to the 6 directions (full)."""
    copy_block(h_use, damped, p)
    for a in range(p):
        damped[a, a] += lam * diag[a]
    for a in range(6):
        rhs[a] = g[a]
    solve_spd(damped, rhs, p, step, low)
    if use_basis:
        for a in range(6):
            acc = 0.0
            for b in range(p):
                acc += bas[a, b] * step[b]
            full[a] = acc
    else:
        for a in range(6):
            full[a] = step[a]


@jit()
def _small_step(h, step, g, p):
    """Return (step^T h step, the largest |g|): the step's Mahalanobis length, the gradient."""
    shs = 0.0
    gmax = 0.0
    for a in range(p):
        hs = 0.0
        for b in range(p):
            hs += h[a, b] * step[b]
        shs += step[a] * hs
        gmax = max(gmax, abs(g[a]))
    return shs, gmax


@jit()
def _cost(problem, priors, kk, side, ws):
    """Evaluate side `side` of the state (ranges, Jacobian, loss weights, priors): its cost."""
    tags, anchors, d, sw, _, _, loss, scale = problem
    has_pose, pt0, pc0, pinfo, has_grav, up_g, up_b, gw = priors
    mn, jacs, qs, ts, cs, phs, pgs, s33, s6 = ws[0], ws[1], ws[2], ws[3], ws[4], ws[5], ws[6], \
        ws[9], ws[8]
    cost = evaluate(tags, anchors, d[kk], sw[kk], ts[side], cs[side], loss, scale, qs[side],
                    mn[side, 0], jacs[side], mn[side, 1], mn[side, 2], mn[side, 3])
    if has_pose or has_grav:
        # kk - kk, not 0: a prange index is unsigned, and numba unifies uint64 with int64
        # as float.
        kp = kk if has_pose else kk - kk
        kg = kk if has_grav else kk - kk
        cost += prior_terms(ts[side], cs[side], has_pose, pt0[kp], pc0[kp], pinfo[kp],
                            has_grav, up_g[kg], up_b[kg], gw[kg], phs[side], pgs[side],
                            s33[0], s6[8], s33[1])
    return cost


# ----------------------------------------------------------------------------- one problem
@jit()
def _solve_one(kk, problem, basis, priors, max_iterations, out, ws):
    """
    Run LM for problem kk from its start and write its outputs.

    problem: (tags, anchors, d, sw, pos, rot, loss, scale); basis: (K, 6, p) or the 6-DOF
    stand-in (a separate argument: its ndim must be known when the function is typed);
    priors: (has_pose, t0, C0, information, has_grav, up_G, up_B, 1/sigma); out: (pos, rot,
    cost, iterations, status, Jacobian, residuals); ws: _workspace(m, n), reused from problem
    to problem. The state is held twice (sides 0 and 1 of ws): a trial step fills the other
    side, and acceptance swaps the sides.
    """
    tags, anchors, d, sw, pos, rot, loss, _ = problem
    has_prior = priors[0] or priors[4]
    # A basis (K, 6, p) for reduced problems, the 2-D stand-in _NO_BASIS for 6-DOF: an array's
    # ndim is part of its numba type, so use_basis is a compile-time constant and each case
    # compiles on its own, the 6-DOF one with p = 6 fixed and no basis branches left in its
    # loops (a quarter faster per iteration than one body testing a flag at run time).
    use_basis = basis.ndim == 3
    p = basis.shape[2] if use_basis else 6
    bas = basis[kk] if use_basis else basis
    swk = sw[kk]
    robust = loss != LOSS_LINEAR
    mn, jacs, qs, ts, cs, phs, pgs, s66, s6, s33 = ws
    h, h_use, damped, red, curv, tmp, h_curv = s66[0], s66[1], s66[2], s66[3], s66[4], \
        s66[5], s66[6]
    g, jb, step, full, diag, rhs, center = s6[0], s6[1], s6[2], s6[3], s6[4], s6[5], s6[6]
    cur = 0
    for a in range(3):
        ts[cur, a] = pos[kk, a]
        for b in range(3):
            cs[cur, a, b] = rot[kk, a, b]
    n = anchors.shape[0]
    for a in range(3):
        center[a] = 0.0
    for j in range(n):
        for a in range(3):
            center[a] += anchors[j, a] / n
    cost = _cost(problem, priors, kk, cur, ws)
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
            own_curv = newton and robust
            _normal_equations(jacs[cur], mn[cur, 1], mn[cur, 2], mn[cur, 3], swk, bas,
                              use_basis, p, own_curv, jb, g, h, h_curv)
            if has_prior:
                _add_prior(phs[cur], pgs[cur], bas, use_basis, p, own_curv, h, h_curv, g, red,
                           tmp)
            for a in range(p):
                diag[a] = max(h[a, a], 1e-12)
            copy_block(h, h_use, p)
            if newton:
                # Newton where its Hessian is positive definite, Gauss-Newton elsewhere.
                curvature(qs[cur], mn[cur, 0], jacs[cur], mn[cur, 1], swk, mn[cur, 2], curv,
                          s33[2])
                reduce(curv, bas, use_basis, p, red, tmp)
                for a in range(p):
                    for b in range(p):
                        red[a, b] = (h_curv[a, b] if own_curv else h[a, b]) - red[a, b]
                if cholesky_ok(red, p, tmp):
                    copy_block(red, h_use, p)
        _damped_step(h_use, diag, lam, g, p, bas, use_basis, damped, rhs, step, full, tmp)
        nxt = 1 - cur
        _retract(ts[cur], cs[cur], full, center, use_basis, ts[nxt], cs[nxt], s6[7], s33[3],
                 s33[4])
        cost_new = _cost(problem, priors, kk, nxt, ws)
        accept = cost_new <= cost
        rejected = not accept
        if not accept or it >= NEWTON_AFTER:
            # A rejected Gauss-Newton step: its quadratic model is poor here (the curved
            # valley of a weakly observed rotation), so this problem continues with Newton.
            # So does one still running after NEWTON_AFTER steps: Gauss-Newton converges
            # only linearly where the residuals' curvature is large against J^T W J, and
            # crawls along such a valley without a step ever being rejected.
            newton = True
        shs, gmax = _small_step(h, step, g, p)
        conv = (shs <= STEP_TOL * STEP_TOL) or (accept and cost - cost_new <= FTOL * cost) \
            or gmax <= GTOL
        lam = max(lam * 0.1, 1e-15) if accept else lam * 10.0
        if accept:
            cur = nxt
            cost = cost_new
        if conv:
            status = STATUS_CONVERGED
            break
        if lam > LAMBDA_MAX:
            status = STATUS_STALLED
            break
    if iters == 0:
        status = STATUS_MAX_ITER
    if not math.isfinite(cost):
        # A NaN or infinite fit (ranges that overflow, a start at infinity) is no solution,
        # whatever the step tests said.
        status = STATUS_STALLED
    out_pos, out_rot, out_cost, out_iter, out_status, out_jac, out_res = out
    for a in range(3):
        out_pos[kk, a] = ts[cur, a]
        for b in range(3):
            out_rot[kk, a, b] = cs[cur, a, b]
    out_cost[kk] = cost
    out_iter[kk] = iters
    out_status[kk] = status
    for i in range(swk.shape[0]):
        for j in range(swk.shape[1]):
            out_res[kk, i, j] = mn[cur, 1, i, j]
            for a in range(6):
                out_jac[kk, i, j, a] = jacs[cur, i, j, a]


@jit()
def _workspace(m, n):
    """Return the buffers of one running problem: two sides of the state, then scratch."""
    return (np.zeros((2, 4, m, n)),        # f, r, wr, wc
            np.zeros((2, m, n, 6)),        # Jacobian
            np.zeros((2, m, 3)),           # q = C p_i
            np.zeros((2, 3)), np.zeros((2, 3, 3)),        # t, C
            np.zeros((2, 6, 6)), np.zeros((2, 6)),        # prior information, descent
            np.zeros((7, 6, 6)), np.zeros((9, 6)), np.zeros((5, 3, 3)))


@jit()
def _lm_range(lo, hi, problem, basis, priors, max_iterations, out):
    """Solve problems lo..hi-1 with one workspace."""
    ws = _workspace(problem[2].shape[1], problem[2].shape[2])
    for kk in range(lo, hi):
        _solve_one(kk, problem, basis, priors, max_iterations, out, ws)


@jit(parallel=True)
def _lm_parallel(n_chunks, problem, basis, priors, max_iterations, out):
    """Solve the problems in `n_chunks` contiguous blocks, one block per thread at a time."""
    k = len(problem[4])
    for b in prange(n_chunks):
        _lm_range(b * k // n_chunks, (b + 1) * k // n_chunks, problem, basis, priors,
                  max_iterations, out)


# ----------------------------------------------------------------------------- Python entry
# Stand-ins for absent arguments (the kernels never write to them): one argument type for
# every call of a kind, so two compiled signatures: 6-DOF (the 2-D _NO_BASIS) and reduced by a
# basis (see _solve_one).
_NO_BASIS = np.zeros((6, 6))
_NO_POSE = (np.zeros((1, 3)), np.zeros((1, 3, 3)), np.zeros((1, 6, 6)))
_NO_GRAVITY = (np.zeros((1, 3)), np.zeros((1, 3)), np.zeros(1))


def levenberg_marquardt(tags, anchors, d, sw, pos, rot, basis: Optional[np.ndarray] = None,
                        loss='linear', loss_scale=1.345, prior: Optional[tuple] = None,
                        max_iterations=MAX_ITERATIONS, parallel: Optional[bool] = None):
    """
    Solve K problems of eq. 2-9 at once (the solver's LM; one problem per loop).

    d: (K, m, n) ranges with 0 where missing; sw: (K, m, n) 1/sigma, 0 where missing.
    pos (K, 3), rot (K, 3, 3): starts. basis: None (6-DOF) or (K, 6, p) free directions in
    (t, left dtheta). prior: None or an object with `pose` (t0 (K, 3), C0 (K, 3, 3), info
    (K, 6, 6)) and `gravity` (up_G (K, 3), up_B (K, 3), 1/sigma (K,)) tuples, each None if
    absent (core.priors.Priors). parallel: spread the problems over numba's threads (True,
    False, or None: for batches of PARALLEL_MIN_PROBLEMS or more; the first parallel call in a
    fresh cache compiles a second kernel, NUMBA_NUM_THREADS caps the threads, and a call made
    while another thread runs a threaded kernel runs serially; numba's OpenMP layer is not
    safe across fork(), so a process that forks after a threaded call should pass
    parallel=False in its children). Returns pos, rot, cost, iterations, status, the Jacobian
    (K, m, n, 6) and the normalised residuals.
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
    out = (np.empty((k, 3)), np.empty((k, 3, 3)), np.empty(k), np.zeros(k, np.int64),
           np.full(k, STATUS_MAX_ITER, np.int64), np.empty(d.shape + (6,)), np.empty(d.shape))
    problem = (tags, anchors, d, sw, pos, rot, LOSS_CODES[loss], float(loss_scale))
    priors = (pose is not None, pt0, pc0, pinfo, grav is not None, up_g, up_b, gw)
    if use_parallel(k, parallel) and PARALLEL_LOCK.acquire(blocking=False):
        try:
            _lm_parallel(chunks(), problem, basis, priors, int(max_iterations), out)
        finally:
            PARALLEL_LOCK.release()
    else:
        _lm_range(0, k, problem, basis, priors, int(max_iterations), out)
    return out


# The compiled functions the Python wrappers above call: what the cache must hold for this
# module (kernels.warmup checks them).
ENTRY_POINTS = {'serial': _lm_range, 'parallel': _lm_parallel}
