"""NLLS pose solver (eq. 2-9): batched Levenberg-Marquardt on SE(3) with a global start.

Every public call goes through one LM, the compiled kernel `lm_kernel.levenberg_marquardt`: a
single solve is a batch of one, and the uninformed start is a batch of hypotheses per epoch, so
there is one implementation of the iteration and its convergence tests.
"""

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from uwb_relpose import geometry
from uwb_relpose.crlb import (AXIS_NAMES, UNOBSERVABLE_RCOND, UnobservableError,
                              describe_direction, sigma_grid)
from uwb_relpose.layout import Layout
from uwb_relpose.lm_kernel import (FTOL, GTOL, LAMBDA_INIT, LAMBDA_MAX,  # noqa: F401
                                   levenberg_marquardt, MAX_ITERATIONS, STATUS_CONVERGED,
                                   STATUS_MAX_ITER, STATUS_STALLED, STATUS_TEXT as _LM_TEXT,
                                   STEP_TOL)

FREE_6DOF = (0, 1, 2, 3, 4, 5)
FREE_4DOF = (0, 1, 2, 5)        # x, y, z, yaw: roll and pitch held at the given tilt

# Alternative start hypotheses get this many iterations before only the competitive ones are
# finished. A start that ends on the global minimum is often still far above it after a few
# iterations, so a short screen drops it: at the paper's setup (8,000 epochs each, 3x4 layout,
# d = 10 m, sigma = 5 cm) 6 iterations missed the best of 50 random restarts in 0.18% of level
# and 0.08% of randomly oriented epochs, 25 in 0.01% of each (same as finishing every start).
SCREEN_ITERATIONS = 25
# Two minima closer than this in chi-square are not told apart by the data: a likelihood ratio
# below e^(4/2) ~ 7 is weak evidence, so such a pair is reported as an ambiguity.
AMBIGUITY_CHI2 = 4.0
# A mirror twin is not called ruled out before its cost is this much higher (likelihood ratio
# e^(9/2) ~ 90): once ruled out, continuity carries that choice on, so weak evidence (a
# slight tilt against gravity) must not make it. Up to it the twin stays in the mixture.
MIRROR_CHI2 = 9.0

_EYE3 = np.eye(3)


@dataclass
class PoseResult:
    """One epoch's estimate: pose of FB in FG, CRLB at it and solver diagnostics."""

    position: np.ndarray
    rotation: np.ndarray
    covariance: Optional[np.ndarray]
    converged: bool
    iterations: int
    cost: float
    residuals: np.ndarray
    status: str = 'converged'
    used_ranges: int = 0
    dof: int = 6
    ambiguous: bool = False
    alternatives: list = field(default_factory=list)
    unobservable: list = field(default_factory=list)
    resolution: str = ''        # how a mirror twin was ruled out: half_space, continuity,
    #                             prior or data ('' when none was: no twin, or unresolved)
    crlb: Optional[np.ndarray] = None   # the pure bound (range + prior information)^-1
    twin_exact: bool = False    # the layout gives every pose a twin with identical ranges

    @property
    def quaternion(self) -> np.ndarray:
        """Return the rotation as a unit quaternion (x, y, z, w), w >= 0."""
        return geometry.rotation_to_quaternion(self.rotation)

    @property
    def residual_rms(self) -> float:
        """Return the RMS of the range residuals in metres over the used pairs."""
        r = self.residuals[np.isfinite(self.residuals)]
        return float(np.sqrt(np.mean(r * r))) if r.size else float('nan')


@dataclass
class BatchResult:
    """K epochs' estimates as arrays (leading axis K); covariance NaN where unobservable."""

    position: np.ndarray
    rotation: np.ndarray
    covariance: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray
    cost: np.ndarray
    ambiguous: np.ndarray
    crlb: Optional[np.ndarray] = None

    @property
    def quaternion(self) -> np.ndarray:
        """Return rotations as (K, 4) quaternions (x, y, z, w)."""
        return geometry.rotation_to_quaternion(self.rotation)

    def __len__(self) -> int:
        """Return the number of epochs."""
        return len(self.cost)

    def __getitem__(self, k: int) -> dict:
        """Return epoch k as a dict of its fields."""
        return {name: getattr(self, name)[k] for name in
                ('position', 'rotation', 'covariance', 'converged', 'iterations', 'cost',
                 'ambiguous')}


# ----------------------------------------------------------------------------- inputs
def _check_ranges(layout: Layout, ranges, batched: bool) -> np.ndarray:
    d = np.array(ranges, dtype=float)
    want = (layout.m, layout.n)
    if (batched and (d.ndim != 3 or d.shape[1:] != want)) or (not batched and d.shape != want):
        shape = '(K, %d, %d)' % want if batched else '%r' % (want,)
        raise ValueError(f'ranges: must have shape {shape} (tags x anchors, NaN for a missing '
                         f'pair), got {d.shape}')
    if np.any(np.isinf(d)) or np.any(d[np.isfinite(d)] < 0.0):
        raise ValueError('ranges: contains negative or infinite values; ranges are metres >= 0 '
                         '(use NaN for a missing pair)')
    return d


def _check_initial(initial, k: int):
    try:
        pos, rot = initial
        pos = np.broadcast_to(np.asarray(pos, float), (k, 3)).copy()
        rot = np.broadcast_to(np.asarray(rot, float), (k, 3, 3)).copy()
    except (TypeError, ValueError):
        raise ValueError('initial: must be None or (position (3,), rotation (3, 3)) (batched: '
                         '(K, 3), (K, 3, 3))') from None
    if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(rot))):
        raise ValueError('initial: contains NaN or infinite values')
    if np.any(np.abs(np.linalg.det(rot)) < 0.5):
        raise ValueError('initial: the rotation is not a rotation matrix (determinant far from '
                         '1); pass a proper 3x3 rotation')
    # A warm start that drifted from SO(3) (e.g. a quaternion off the wire) is projected back.
    if np.abs(rot @ np.swapaxes(rot, -1, -2) - np.eye(3)).max() > 1e-9 or np.any(
            np.linalg.det(rot) < 0.0):
        rot = geometry.orthonormalize(rot)
    return pos, rot


def _check_tilt(tilt, k: int) -> np.ndarray:
    if tilt is None:
        return np.broadcast_to(_EYE3, (k, 3, 3))
    rot = np.asarray(tilt, float)
    if rot.shape not in ((3, 3), (k, 3, 3)) or not np.all(np.isfinite(rot)):
        raise ValueError('tilt: must be a finite rotation (3, 3) (or (K, 3, 3)) giving the known '
                         'roll and pitch of FB in FG')
    return np.broadcast_to(geometry.orthonormalize(rot), (k, 3, 3))


# ----------------------------------------------------------------------------- priors (MAP)
@dataclass
class Priors:
    """Prior information added to the range likelihood (MAP), arrays with leading K.

    pose: (mean position (K, 3), mean rotation (K, 3, 3), information (K, 6, 6)) on the error
    [t - t0, log(C C0^T)] (wire ordering, left rotation error). gravity: (up in FG (K, 3), up
    in FB (K, 3), 1/sigma (K,)) for the residual (C u_B - u_G) / sigma: both robots' gravity
    directions fix relative roll and pitch, not yaw.
    """

    pose: tuple = None
    gravity: tuple = None

    def select(self, idx) -> 'Priors':
        """Return the priors of the problems idx."""
        pick = (lambda tup: None if tup is None else tuple(a[idx] for a in tup))
        return Priors(pick(self.pose), pick(self.gravity))

    def information(self, rot: np.ndarray) -> np.ndarray:
        """Return the prior information (K, 6, 6) at rotations rot (for the posterior bound)."""
        return self.terms(np.zeros((len(rot), 3)), rot, cost_only=False, at_mean=True)[1]

    def terms(self, t, c, cost_only=False, at_mean=False):
        """Return (cost (K,), information (K, 6, 6), descent vector (K, 6)) at (t, c)."""
        k = len(t)
        cost = np.zeros(k)
        h = np.zeros((k, 6, 6))
        g = np.zeros((k, 6))
        if self.pose is not None:
            t0, c0, info = self.pose
            if not at_mean:
                e = np.concatenate([t - t0, geometry.so3_log(c @ np.swapaxes(c0, -1, -2))], -1)
                cost += np.einsum('ki,kij,kj->k', e, info, e)
                g -= np.einsum('kij,kj->ki', info, e)
            h += info
        if self.gravity is not None:
            up_g, up_b, w = self.gravity
            cu = np.einsum('kab,kb->ka', c, up_b)
            res = (cu - up_g) * w[:, None]
            jr = -geometry.skew(cu) * w[:, None, None]        # d res / d(left dtheta)
            if not at_mean:
                cost += np.sum(res * res, -1)
                g[:, 3:] -= np.einsum('kai,ka->ki', jr, res)
            h[:, 3:, 3:] += np.swapaxes(jr, 1, 2) @ jr
        return cost, h, g


def make_priors(k: int, prior=None, gravity=None):
    """Return Priors for K epochs from the public prior / gravity arguments (or None)."""
    if prior is None and gravity is None:
        return None
    pose = grav = None
    if prior is not None:
        try:
            pos, rot, cov = prior
            pos = np.broadcast_to(np.asarray(pos, float), (k, 3))
            rot = geometry.orthonormalize(np.broadcast_to(np.asarray(rot, float), (k, 3, 3)))
            cov = np.broadcast_to(np.asarray(cov, float), (k, 6, 6))
        except (TypeError, ValueError):
            raise ValueError('prior: must be (position (3,), rotation (3, 3), covariance '
                             '(6, 6)), batched with a leading K') from None
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(cov))):
            raise ValueError('prior: contains NaN or infinite values; give a large variance '
                             '(e.g. 1e12) for an unknown degree of freedom')
        vals, vecs = np.linalg.eigh(0.5 * (cov + np.swapaxes(cov, 1, 2)))
        if np.any(vals <= 0.0):
            raise ValueError('prior: covariance must be positive definite (large variance '
                             'for an unknown degree of freedom)')
        # Variances of 1e9 or more (m^2 or rad^2) carry no information: dropped exactly.
        inv = np.where(vals >= 1e9, 0.0, 1.0 / vals)
        pose = (pos.copy(), rot, np.einsum('kab,kb,kcb->kac', vecs, inv, vecs))
    if gravity is not None:
        try:
            up_g, up_b, sig = gravity
            up_g = np.broadcast_to(np.asarray(up_g, float), (k, 3))
            up_b = np.broadcast_to(np.asarray(up_b, float), (k, 3))
            sig = np.broadcast_to(np.asarray(sig, float), (k,))
        except (TypeError, ValueError):
            raise ValueError('gravity: must be (up in host frame (3,), up in tracked frame '
                             '(3,), sigma in rad)') from None
        ng, nb = np.linalg.norm(up_g, axis=-1), np.linalg.norm(up_b, axis=-1)
        if not (np.all(np.isfinite(ng)) and np.all(np.isfinite(nb))) or np.any(ng < 1e-9) \
                or np.any(nb < 1e-9):
            raise ValueError('gravity: up vectors must be finite and non-zero')
        if not np.all(np.isfinite(sig)) or np.any(sig <= 0.0):
            raise ValueError('gravity: sigma must be a positive angle in radians')
        grav = (up_g / ng[:, None], up_b / nb[:, None], 1.0 / sig)
    return Priors(pose, grav)


# ----------------------------------------------------------------------------- the LM core
def _reduce(h: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """Return B^T H B (K, p, p): a (K, 6, 6) matrix restricted to the free directions."""
    return np.swapaxes(basis, 1, 2) @ h @ basis


def _residual_curvature(tags, rot, f, jac, wres):
    """Return sum_ij w_ij r_ij Hess(f_ij) (K, 6, 6) in the (t, left dtheta) chart.

    With v = t + exp(dtheta) q_i - a_j, A_i = dv/d(t, dtheta) = [I, -[q_i]x] and u = v/|v|:
    Hess f = A^T (I - u u^T) A / f + [0, 0; 0, (u q^T + q u^T)/2 - (u.q) I]. Adding this
    curvature to J^T W J gives Newton's Hessian, which converges quadratically where the
    Gauss-Newton model is poor: the weakly observed rotation at long range (paper Remark 3).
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


# ----------------------------------------------------------------------------- starts
def multilaterate(anchors: np.ndarray, d: np.ndarray, w: np.ndarray):
    """Return per-tag positions in FG from ranges to the anchors (section III.C, eq. 2-8 start).

    d, w: (K, m, n) ranges and weights (0 where missing). Linear closed form on
    |y|^2 - 2 b_j.y + |b_j|^2 = d_j^2 about the weighted anchor centroid. Returns
    (points (K, m, 3), mirror (K, m, 3), ok (K, m)): `mirror` is the solution reflected about the
    anchors' weakest direction (the plane of coplanar anchors), the twin that the ranges may not
    tell apart; ok is False for a tag with fewer than 3 ranges.
    """
    wsum = w.sum(-1)
    ok = (w > 0).sum(-1) >= 3
    wn = w / np.maximum(wsum, 1e-300)[..., None]
    centroid = np.einsum('kmn,na->kma', wn, anchors)
    b = anchors - centroid[..., None, :]                            # (K, m, n, 3)
    b2 = np.einsum('kmna,kmna->kmn', b, b)
    rho2 = np.einsum('kmn,kmn->km', wn, d * d - b2)
    rhs = d * d - b2 - rho2[..., None]                               # = -2 b_j . y
    bw = b * wn[..., None]
    normal = np.einsum('kmna,kmnb->kmab', bw, b)                     # B^T W B
    vals, vecs = np.linalg.eigh(normal)
    proj = np.einsum('kmna,kmn->kma', bw, -0.5 * rhs)               # B^T W g
    coef = np.einsum('kmab,kma->kmb', vecs, proj)
    # Directions the anchors do not span (coplanar anchors) come from the sphere |y| = rho.
    strong = vals > 1e-6 * vals[..., -1:]
    coef = np.where(strong, coef / np.where(strong, vals, 1.0), 0.0)
    y_in = np.einsum('kmab,kmb->kma', vecs, coef)
    weak_dir = vecs[..., 0]                                          # weakest eigenvector
    along_ls = np.einsum('kma,kma->km', y_in, weak_dir)
    y_perp = y_in - along_ls[..., None] * weak_dir
    out = np.sqrt(np.maximum(rho2 - np.einsum('kma,kma->km', y_perp, y_perp), 0.0))
    along = np.where(strong[..., 0], along_ls, out)
    point = centroid + y_perp + along[..., None] * weak_dir
    mirror = centroid + y_perp - along[..., None] * weak_dir
    return point, mirror, ok


def _tag_plane_turn(layout: Layout) -> np.ndarray:
    """Return the half-turn about an in-plane axis through the tag centroid (tags turned over).

    The axis is taken from the tag farthest from the centroid's normal line, so a tag that sits
    on the centroid (a cross with its centre tag listed first) cannot make it vanish.
    """
    _, normal, cen = geometry.planar_thickness(layout.tags)
    axes = np.cross(normal, layout.tags - cen)
    norms = np.linalg.norm(axes, axis=-1)
    j = int(np.argmax(norms))
    if norms[j] < 1e-12:
        return np.eye(3)
    return geometry.so3_exp(np.pi * axes[j] / norms[j])


def _kabsch_starts(layout: Layout, d: np.ndarray, w: np.ndarray, free, tilt: np.ndarray,
                   level: Optional[np.ndarray] = None):
    """Return start hypotheses (K, S, 3), (K, S, 3, 3) from multilateration + alignment.

    Order: the multilateration start, its mirror twin about the anchors' flattest direction,
    then both again with the tag plane turned over (6-DOF) or the yaw turned by pi (4-DOF).
    level: (K, 3, 3) rotations taking the host's up axis to +z (4-DOF yaw axis; None = +z).
    """
    point, mirror, ok = multilaterate(layout.anchors, d, w)
    wt = ok.astype(float) + 1e-9
    starts_t, starts_c = [], []
    for host in (point, mirror):
        if len(free) == 6:
            t, c = geometry.kabsch(layout.tags, host, wt)
        else:
            t, c = _yaw_align(layout.tags, host, wt, tilt, level)
        starts_t.append(t)
        starts_c.append(c)
    cen = layout.tags.mean(0)
    if len(free) == 6:
        # The tag triangle seen from its other side: the start a noisy multilateration misses.
        turn = _tag_plane_turn(layout)
        for t, c in list(zip(starts_t, starts_c)):
            c2 = c @ turn
            starts_t.append(t + (c - c2) @ cen)
            starts_c.append(c2)
    else:
        half = _yaw_rotation(np.full(len(d), np.pi), level)
        for t, c in list(zip(starts_t, starts_c)):
            c2 = half @ c
            starts_t.append(t + (c - c2) @ cen)
            starts_c.append(c2)
    return np.stack(starts_t, 1), np.stack(starts_c, 1)


def _yaw_rotation(yaw: np.ndarray, level: Optional[np.ndarray]) -> np.ndarray:
    """Return rotations by yaw (K,) about the host's up axis (L^T Rz(yaw) L; +z if no level)."""
    rz = geometry.so3_exp(np.stack([0 * yaw, 0 * yaw, yaw], -1))
    if level is None:
        return rz
    return np.swapaxes(level, -1, -2) @ rz @ level


def _yaw_align(tags, host, w, tilt, level=None):
    """Return (t, C = R_up(yaw) tilt) aligning tags to host points about the host's up axis."""
    if level is not None:
        # Work in a host frame turned so that its up axis is +z; turn the answer back.
        host = np.einsum('kab,kmb->kma', level, host)
        tilt = level @ tilt
    body = np.einsum('kab,mb->kma', tilt, tags)
    wn = w / w.sum(-1, keepdims=True)
    cb = np.einsum('km,kma->ka', wn, body)
    ch = np.einsum('km,kma->ka', wn, host)
    b = body - cb[:, None]
    h = host - ch[:, None]
    s = np.einsum('km,km->k', wn, b[..., 0] * h[..., 1] - b[..., 1] * h[..., 0])
    cc = np.einsum('km,km->k', wn, b[..., 0] * h[..., 0] + b[..., 1] * h[..., 1])
    rz = _yaw_rotation(np.arctan2(s, cc), None)
    t, rot = ch - np.einsum('kab,kb->ka', rz, cb), rz @ tilt
    if level is None:
        return t, rot
    back = np.swapaxes(level, -1, -2)
    return np.einsum('kab,kb->ka', back, t), back @ rot


def _level_rotations(up: np.ndarray) -> np.ndarray:
    """Return (K, 3, 3) rotations L with L up = +z (the smallest such rotation)."""
    z = np.array([0.0, 0.0, 1.0])
    return np.stack([geometry.align_vectors(u, z) for u in up])


# ----------------------------------------------------------------------------- public API
HALF_SPACES = ('auto', 'above', 'below')
STATUS_HALF_SPACE = 3
STATUS_TEXT = {**_LM_TEXT, STATUS_HALF_SPACE: 'no converged solution on the half_space side'}


def estimate_pose_batch(layout: Layout, ranges, sigma=0.05, initial=None, dof: int = 6,
                        tilt=None, loss: str = 'linear', loss_scale: float = 1.345,
                        prior=None, gravity=None, half_space: str = 'auto',
                        max_iterations: int = MAX_ITERATIONS, *, link_bias_sigma=0.0,
                        carry_resolution=False, unobservable_variance: Optional[float] = None,
                        up=None, tilt_sigma=0.0) -> BatchResult:
    """Solve K epochs at once (vectorised); same answers as K calls of estimate_pose.

    ranges: (K, m, n) metres, NaN where a pair is missing; sigma: scalar, (m, n) or (K, m, n);
    initial, prior, gravity, tilt, up, link_bias_sigma, carry_resolution: as in estimate_pose,
    with an optional leading K.
    """
    d = _check_ranges(layout, ranges, batched=True)
    sol = _solve(layout, d, sigma, initial, dof, tilt, loss, loss_scale, prior, gravity,
                 half_space, max_iterations, False, link_bias_sigma, carry_resolution,
                 unobservable_variance, up, tilt_sigma)
    return BatchResult(sol['pos'], sol['rot'], sol['cov'], sol['status'] == STATUS_CONVERGED,
                       sol['iters'], sol['cost'], sol['ambiguous'], sol['crlb'])


def estimate_pose(layout: Layout, ranges, sigma=0.05, initial=None, dof: int = 6, tilt=None,
                  loss: str = 'linear', loss_scale: float = 1.345, prior=None, gravity=None,
                  half_space: str = 'auto', max_iterations: int = MAX_ITERATIONS, *,
                  link_bias_sigma=0.0, carry_resolution: bool = False,
                  unobservable_variance: Optional[float] = None, up=None,
                  tilt_sigma: float = 0.0) -> PoseResult:
    """Return the NLLS pose (eq. 2-9) of FB in FG from one epoch of ranges, with its covariance.

    ranges: (m, n) metres, NaN where missing. sigma: scalar or (m, n) metres. initial: None
    (uninformed: closed-form multilateration starts and their mirror twins, best minimum kept)
    or (position, rotation) warm start; a warm start whose fit fails the chi-square test is
    retried uninformed. dof: 6, or 4 for (x, y, z, yaw) with roll/pitch given by `tilt`
    (identity by default) and the yaw turning about `up` (the host's up axis in FG, +z by
    default; give the host's gravity direction when the host is tilted). tilt_sigma: the std
    (rad) of that tilt in 4-DOF, carried into the covariance (0: taken as exact).
    loss: 'linear' (Gaussian ML), 'huber' or 'cauchy' (scale in sigmas).
    prior: (position, rotation, covariance 6x6) on the pose (MAP; variance >= 1e9 = unknown).
    gravity: (up in FG, up in FB, sigma rad) from both robots' IMUs (relative roll/pitch).
    half_space: 'above'/'below' keeps only solutions on that side of the anchors' plane
    (normal towards +z of FG); only for (near-)coplanar anchors, whose mirror twin it rules out.
    carry_resolution: the warm start's mirror twin was ruled out before (by a prior, the
    half-space or the data), so a twin that fits as well does not replace it (continuity);
    without it an exact twin of flat arrays stays `ambiguous`.
    link_bias_sigma: std (m) of the unmodelled constant bias of each link, scalar or (m, n):
    added to the covariance as a consider term (the pose absorbs such biases, so the residuals
    cannot show them). unobservable_variance: None (covariance None when some direction is
    unobservable) or the variance declared for unobservable directions, and for rotations
    weaker than a radian, so such epochs still get an honest covariance.
    result.crlb is the pure bound (range + prior information)^-1; result.covariance adds the
    bias and tilt consider terms and, for an unresolved twin, covers every twin about the
    returned pose.
    """
    d = _check_ranges(layout, ranges, batched=False)[None]
    sol = _solve(layout, d, sigma, initial, dof, tilt, loss, loss_scale, prior, gravity,
                 half_space, max_iterations, True, link_bias_sigma, carry_resolution,
                 unobservable_variance, up, tilt_sigma)
    status = int(sol['status'][0])
    unobs = sol['unobs'][0]
    missing = bool(unobs) and unobservable_variance is None
    return PoseResult(position=sol['pos'][0], rotation=sol['rot'][0],
                      covariance=None if missing else sol['cov'][0],
                      converged=status == STATUS_CONVERGED, iterations=int(sol['iters'][0]),
                      cost=float(sol['cost'][0]), residuals=sol['res'][0],
                      status=STATUS_TEXT[status], used_ranges=int(sol['used'][0]), dof=dof,
                      ambiguous=bool(sol['ambiguous'][0]), alternatives=sol['alts'][0],
                      unobservable=unobs, resolution=sol['resolution'][0],
                      crlb=None if missing else sol['crlb'][0],
                      twin_exact=layout_twin_exact(layout))


# Anchors thinner than this fraction of their spread count as near-coplanar for half_space:
# their mirror twin is then a separate minimum close in cost, which the choice of side rules
# out; for anchors that span 3-D there is no twin and the "plane" is arbitrary.
NEAR_COPLANAR_RATIO = 0.1


def anchors_nearly_coplanar(layout: Layout) -> bool:
    """Return True if the anchors' thickness is at most NEAR_COPLANAR_RATIO of their spread."""
    cache = layout._index
    if 'near_coplanar' not in cache:
        thick, _, cen = geometry.planar_thickness(layout.anchors)
        spread = float(np.max(np.linalg.norm(layout.anchors - cen, axis=-1)))
        cache['near_coplanar'] = layout.checked_coplanar() or thick <= NEAR_COPLANAR_RATIO * \
            2.0 * spread
    return cache['near_coplanar']


def layout_twin_exact(layout: Layout) -> bool:
    """Return True if every pose has a mirror twin with identical ranges (flat tags and anchors).

    Coplanar anchors reflect the tags about their plane; the reflection of a flat tag set is
    the same set turned (a rigid motion), so the twin is exact and no data can tell it apart.
    """
    return bool(layout.checked_coplanar() and layout.tags_coplanar())


def _check_bias(link_bias_sigma, shape) -> Optional[np.ndarray]:
    """Return the per-link bias std broadcast to shape (None when all zero)."""
    if isinstance(link_bias_sigma, (str, bytes)) or link_bias_sigma is None:
        raise ValueError(f'link_bias_sigma: must be a number of metres >= 0 or an (m, n) '
                         f'array, got {link_bias_sigma!r}')
    b = np.asarray(link_bias_sigma, float)
    try:
        b = np.broadcast_to(b, shape)
    except ValueError:
        raise ValueError(f'link_bias_sigma: must be a scalar or shaped {shape[-2:]} (tags x '
                         f'anchors), got shape {np.shape(link_bias_sigma)}') from None
    if not np.all(np.isfinite(b)) or np.any(b < 0.0):
        raise ValueError('link_bias_sigma: must be finite and >= 0 (metres)')
    return None if not np.any(b > 0.0) else b


def _solve(layout, d, sigma, initial, dof, tilt, loss, loss_scale, prior, gravity, half_space,
           max_iterations, detail=False, link_bias_sigma=0.0, carry_resolution=False,
           unobservable_variance=None, up=None, tilt_sigma=0.0):
    if dof not in (4, 6):
        raise ValueError(f'dof: must be 6 or 4 (x, y, z, yaw), got {dof!r}')
    if loss not in ('linear', 'huber', 'cauchy'):
        raise ValueError(f"loss: must be 'linear', 'huber' or 'cauchy', got {loss!r}")
    if not np.isfinite(loss_scale) or loss_scale <= 0.0:
        raise ValueError(f'loss_scale: must be a positive number of sigmas, got {loss_scale!r}')
    if half_space not in HALF_SPACES:
        raise ValueError(f'half_space: must be one of {HALF_SPACES}, got {half_space!r}')
    if half_space != 'auto' and not anchors_nearly_coplanar(layout):
        raise ValueError(f'half_space: {half_space!r} needs (near-)coplanar anchors, whose '
                         'mirror twin it rules out; these anchors span 3-D, so there is no '
                         "twin and no plane to choose a side of: use 'auto'")
    if unobservable_variance is not None and not (np.isfinite(unobservable_variance)
                                                  and unobservable_variance > 0.0):
        raise ValueError('unobservable_variance: must be a positive variance (m^2 / rad^2) or '
                         f'None, got {unobservable_variance!r}')
    if not (np.isfinite(tilt_sigma) and tilt_sigma >= 0.0):
        raise ValueError(f'tilt_sigma: must be a std in radians >= 0, got {tilt_sigma!r}')
    layout.checked(dof)
    k = len(d)
    valid = np.isfinite(d)
    used = valid.reshape(k, -1).sum(-1)
    need = 6 if dof == 6 else 4
    if np.any(used < need):
        raise ValueError(f'ranges: {int(used.min())} usable ranges in an epoch, at least {need} '
                         f'are needed for {dof}-DOF; wait for more pairs')
    if sigma is None or isinstance(sigma, (str, bytes)):
        raise ValueError(f'sigma: must be a positive number of metres or an (m, n) array, got '
                         f'{sigma!r}')
    if np.ndim(sigma) == 0:
        sigma = float(sigma)
        if not np.isfinite(sigma) or sigma <= 0.0:
            raise ValueError(f'sigma: must be a positive finite number of metres, got {sigma!r}')
        sw = valid * (1.0 / sigma)
    else:
        sw = np.where(valid, 1.0 / sigma_grid(sigma, d.shape), 0.0)
    bias_sd = _check_bias(link_bias_sigma, d.shape)
    carry = np.broadcast_to(np.asarray(carry_resolution, bool), (k,))
    d0 = np.where(valid, d, 0.0)
    free = FREE_6DOF if dof == 6 else FREE_4DOF
    tilt_k = _check_tilt(tilt, k)
    basis = level = None
    if dof == 4:
        u = _check_up(up, k)
        level = _level_rotations(u)
        basis = np.zeros((k, 6, 4))
        basis[:, [0, 1, 2], [0, 1, 2]] = 1.0
        basis[:, 3:, 3] = u
    elif up is not None:
        raise ValueError('up: the yaw axis is only used in 4-DOF mode (dof=4)')
    priors = make_priors(k, prior, gravity)
    mirror_always = layout.checked_coplanar()

    def run(t0, c0, idx, cap=max_iterations):
        pk = None if priors is None else priors.select(idx)
        bk = None if basis is None else basis[idx]
        return levenberg_marquardt(layout.tags, layout.anchors, d0[idx], sw[idx], t0, c0, bk,
                                   loss, loss_scale, pk, min(cap, max_iterations))

    ar = np.arange(k)
    warm = initial is not None
    if not warm:
        # Stage 1: the multilateration start and, with coplanar anchors, its mirror twin.
        t0, c0 = _kabsch_starts(layout, d0, sw ** 2, free, tilt_k, level)
        first = 2 if mirror_always else 1
        sols = _run_hypotheses(run, ar, t0[:, :first], c0[:, :first])
        retry, t_more, c_more = ar, t0[:, first:], c0[:, first:]
    else:
        # Stage 1: the warm start (and, with coplanar anchors, its exact mirror twin, so the
        # ambiguity is examined every epoch); a lost start (fit outside the chi-square bulk)
        # is retried from every hypothesis.
        t0, c0 = _check_initial(initial, k)
        c0 = _project_yaw(c0, tilt_k, level) if dof == 4 else c0
        t0, c0 = t0[:, None], c0[:, None]
        if mirror_always:
            tm, cm = _mirror_pose(layout, t0[:, 0], c0[:, 0], free, tilt_k, level)
            t0, c0 = np.concatenate([t0, tm[:, None]], 1), np.concatenate([c0, cm[:, None]], 1)
        sols = _run_hypotheses(run, ar, t0, c0)
        retry = np.flatnonzero(~_fit_plausible(_best_cost(sols), used, len(free)))
        if retry.size:
            t_more, c_more = _kabsch_starts(layout, d0[retry], sw[retry] ** 2, free,
                                            tilt_k[retry], None if level is None else
                                            level[retry])
    # Stage 2: the other hypotheses, screened (see SCREEN_ITERATIONS).
    if retry.size and t_more.shape[1]:
        more = _screen_hypotheses(run, retry, t_more, c_more, _best_cost(sols)[retry])
        s = more[0].shape[1]
        sols = [np.concatenate([a, np.repeat(a[:, :1], s, 1)], 1) for a in sols]
        for a, b in zip(sols, more):
            a[retry, -s:] = b
        # Epochs that did not retry hold copies of hypothesis 0: count its iterations once.
        rest = np.setdiff1d(ar, retry)
        sols[3][rest, -s:] = 0
        sols[4][rest, -s:] = STATUS_MAX_ITER
    pos_s, rot_s, cost_s, it_s, stat_s, jac_s, res_s = sols
    cost_s = np.where(np.isfinite(cost_s), cost_s, np.inf)     # a NaN fit never ranks first
    conv_s = stat_s == STATUS_CONVERGED
    # The allowed side of the anchor plane first, then converged solutions, then the cost.
    allowed = _half_space_mask(layout, pos_s, half_space)
    best = np.lexsort((cost_s, ~conv_s, ~allowed), axis=-1)[:, 0]
    if mirror_always:
        # On the anchors' plane the ranges' gradient across it vanishes by symmetry, so a start
        # there (a multilateration whose sphere missed, a track through equal heights) can stop
        # on that saddle. A start lifted off the plane descends to the minima on either side.
        normal, centroid = layout.anchor_plane()
        height = (pos_s[ar, best] - centroid) @ normal
        flat = np.flatnonzero(np.abs(height) < 1e-3)
        if flat.size:
            lift = np.maximum(0.05 * np.linalg.norm(pos_s[flat, best[flat]] - centroid, axis=-1),
                              0.05)
            t_l = pos_s[flat, best[flat]] + lift[:, None] * normal
            more = _run_hypotheses(run, flat, t_l[:, None], rot_s[flat, best[flat]][:, None])
            sols = [pos_s, rot_s, cost_s, it_s, stat_s, jac_s, res_s]
            sols = [np.concatenate([a, a[:, :1]], 1) for a in sols]
            for a, b in zip(sols, more):
                a[flat, -1:] = b
            sols[3][:, -1] = np.where(np.isin(ar, flat), sols[3][:, -1], 0)
            sols[4][:, -1] = np.where(np.isin(ar, flat), sols[4][:, -1], STATUS_MAX_ITER)
            pos_s, rot_s, cost_s, it_s, stat_s, jac_s, res_s = sols
            cost_s = np.where(np.isfinite(cost_s), cost_s, np.inf)
            conv_s = stat_s == STATUS_CONVERGED
            allowed = _half_space_mask(layout, pos_s, half_space)
            best = np.lexsort((cost_s, ~conv_s, ~allowed), axis=-1)[:, 0]
    exact = layout_twin_exact(layout)
    if exact:
        # Flat tags over flat anchors: the best's mirror image fits the ranges exactly as well.
        # The twin is that image re-solved with its height across the plane held, every other
        # direction free: what the priors still hold against it then is the evidence (a
        # rotation that gravity dislikes is free to turn; an altitude prior is not satisfied
        # on the wrong side whatever the rest does). A free re-solve could drift back across
        # a flat valley and pass for evidence that is not there.
        tm, cm = _mirror_pose(layout, pos_s[ar, best], rot_s[ar, best], free, tilt_k, level)
        # Apart in the data's own metric: the quadratic cost of the step to the mirror image
        # (off^T I off) beyond the ambiguity band. A mirror image within the best's own
        # uncertainty (the twins merged near the anchors' plane) raises no twin question.
        jn = (jac_s[ar, best] * sw[..., None]).reshape(k, -1, 6)
        info_b = np.swapaxes(jn, 1, 2) @ jn
        if priors is not None:
            info_b = info_b + priors.information(rot_s[ar, best])
        off = np.concatenate([tm - pos_s[ar, best],
                              geometry.so3_log(cm @ np.swapaxes(rot_s[ar, best], 1, 2))], -1)
        apart = np.einsum('ki,kij,kj->k', off, info_b, off) > AMBIGUITY_CHI2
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
        more = [a[:, None] for a in more]
        sols = [np.concatenate([a, b], 1) for a, b in
                zip([pos_s, rot_s, cost_s, it_s, stat_s, jac_s, res_s], more)]
        pos_s, rot_s, cost_s, it_s, stat_s, jac_s, res_s = sols
        cost_s = np.where(np.isfinite(cost_s), cost_s, np.inf)
        conv_s = stat_s == STATUS_CONVERGED
        allowed = _half_space_mask(layout, pos_s, half_space)
    twin, close = _twins(pos_s, rot_s, cost_s, best, jac_s, sw,
                         strict=layout.anchor_plane() if mirror_always else None)
    twin &= conv_s
    cand = twin & close
    resolution = [''] * k
    if mirror_always:
        # The mirror twin of flat anchors was solved. Flat tags too: the twin is exact, so only
        # a twin minimum that the priors made clearly worse is evidence (one that merged with
        # the best, near the anchors' plane, tells nothing). 3-D tags: a twin that fits clearly
        # worse, or fell back onto the best, is ruled out by the priors or by the data.
        if exact:
            # The last column is the height-held twin: ruled out where it fits clearly worse.
            ruled = apart & (priors is not None) & conv_s[:, -1] & ~close[:, -1]
        else:
            ruled = np.ones(k, bool)
        # Other minima on the same side (a weakly held tilt) are ambiguities of their own, not
        # the mirror twin's: only a candidate across the plane keeps the twin open.
        normal, centroid = layout.anchor_plane()
        side = np.sign((pos_s - centroid) @ normal)
        across = cand & (side != side[ar, best][:, None])
        if exact:
            # Ruled out by the re-solved twin: its image (which may sit in the band) goes too.
            cand &= ~(across & ruled[:, None])
            across &= ~ruled[:, None]
        for kk in np.flatnonzero(ruled & ~across.any(1)):
            resolution[kk] = 'prior' if priors is not None else 'data'
    excluded = (cand & ~allowed).any(1)
    for kk in np.flatnonzero(excluded):
        resolution[kk] = 'half_space'
    cand &= allowed
    if warm:
        # Continuity: once a twin was ruled out, one that fits no better than the tracked
        # solution does not replace it. Only the caller knows whether the track was resolved.
        keep = carry & cand.any(1) & (cand[:, 0] | (best == 0)) & conv_s[:, 0] & allowed[:, 0]
        best = np.where(keep, 0, best)
        for kk in np.flatnonzero(keep):
            resolution[kk] = 'continuity'
        cand[keep] = False
    pos, rot, cost = pos_s[ar, best], rot_s[ar, best], cost_s[ar, best]
    iters, status = it_s.sum(1), stat_s[ar, best].copy()
    status[~allowed[ar, best]] = STATUS_HALF_SPACE
    cov_args = dict(bias_sd=bias_sd, tilt_sd=None if dof == 6 else tilt_sigma,
                    unobs_var=unobservable_variance)
    info_prior = None if priors is None else priors.information(rot)
    center = layout.anchors.mean(0)
    # The orbit chart turns the tracked robot about axes across the line of sight: a 6-DOF
    # chart (in 4-DOF the pose stays on the given tilt).
    orbit = (lambda p_, r_: (p_, r_, center)) if dof == 6 else (lambda p_, r_: None)
    curv = None
    if dof == 6:
        # The residuals' own curvature at the estimate (the observed information's difference
        # from the expected one), for the covariance below.
        r_b = res_s[ar, best]
        with np.errstate(divide='ignore', invalid='ignore'):
            f_b = np.where(sw > 0.0, d0 - r_b / np.where(sw > 0.0, sw, 1.0), 1.0)
        curv = _residual_curvature(layout.tags, rot, f_b, jac_s[ar, best], r_b * sw)
    crlb, cov, unobs = _pose_covariance(jac_s[ar, best], sw, basis, info_prior,
                                        pose=orbit(pos, rot), curvature=curv, **cov_args)
    amb = cand.any(1)
    alts = [[] for _ in range(k)]
    pairs = [(kk, _distinct(pos_s[kk], rot_s[kk], np.flatnonzero(cand[kk])))
             for kk in np.flatnonzero(amb)]
    if pairs:
        # Each twin's own covariance, at its own pose, for the mixture below.
        kk_all = np.concatenate([np.full(len(tw), kk) for kk, tw in pairs])
        jj_all = np.concatenate([tw for _, tw in pairs])
        tw_prior = None if priors is None else priors.select(kk_all).information(
            rot_s[kk_all, jj_all])
        _, tw_cov, _ = _pose_covariance(
            jac_s[kk_all, jj_all], sw[kk_all], None if basis is None else basis[kk_all],
            tw_prior, pose=orbit(pos_s[kk_all, jj_all], rot_s[kk_all, jj_all]), bias_sd=None if bias_sd is None else bias_sd[kk_all],
            tilt_sd=cov_args['tilt_sd'], unobs_var=unobservable_variance)
        at = 0
        for kk, tw in pairs:
            if detail:
                alts[kk] = [{'position': pos_s[kk, j], 'rotation': rot_s[kk, j],
                             'cost': float(cost_s[kk, j])} for j in tw]
            covs = tw_cov[at:at + len(tw)]
            # A twin without a finite covariance of its own (unobservable there) borrows the
            # best's: its offset still enters, which is what keeps the bound honest.
            covs = np.where(np.isfinite(covs).all((-1, -2))[:, None, None], covs, cov[kk])
            if np.all(np.isfinite(cov[kk])):
                cov[kk] = _mixture_covariance(pos_s[kk], rot_s[kk], cost_s[kk], best[kk], tw,
                                              cov[kk], covs)
            at += len(tw)
    res = None
    if detail:
        with np.errstate(divide='ignore', invalid='ignore'):
            res = np.where(valid, res_s[ar, best] / sw, np.nan)
    return {'pos': pos, 'rot': rot, 'cost': cost, 'iters': iters, 'status': status,
            'ambiguous': amb, 'cov': cov, 'crlb': crlb, 'alts': alts, 'unobs': unobs,
            'used': used, 'res': res, 'resolution': resolution}


def _check_up(up, k: int) -> np.ndarray:
    """Return the host's unit up axis (K, 3) (default +z)."""
    if up is None:
        return np.broadcast_to(np.array([0.0, 0.0, 1.0]), (k, 3))
    u = np.asarray(up, float)
    if u.shape not in ((3,), (k, 3)) or not np.all(np.isfinite(u)):
        raise ValueError("up: must be the host's up axis in FG, finite, shaped (3,) (or (K, 3))")
    u = np.broadcast_to(u, (k, 3))
    n = np.linalg.norm(u, axis=-1)
    if np.any(n < 1e-9):
        raise ValueError('up: must be a non-zero vector (the host gravity direction, up)')
    return u / n[:, None]


def _height_held_basis(layout: Layout, k: int) -> np.ndarray:
    """Return (K, 6, 5): every direction but translation across the anchors' plane."""
    normal, _ = layout.anchor_plane()
    e1 = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    b = np.zeros((6, 5))
    b[:3, 0], b[:3, 1] = e1, e2
    b[3:, 2:] = np.eye(3)
    return np.broadcast_to(b, (k, 6, 5)).copy()


def _half_space_mask(layout, pos_s, half_space):
    """Return (K, S) True where a solution lies on the wanted side of the anchors' plane."""
    if half_space == 'auto':
        return np.ones(pos_s.shape[:2], bool)
    normal, centroid = layout.anchor_plane()
    normal = normal if normal[2] >= 0.0 else -normal      # "above" is towards +z of FG
    side = (pos_s - centroid) @ normal
    return side >= 0.0 if half_space == 'above' else side <= 0.0


def mirror_pose(layout: Layout, position: np.ndarray, rotation: np.ndarray):
    """Return the mirror twin(s) (K, 3), (K, 3, 3) of poses about the anchors' plane."""
    position = np.atleast_2d(np.asarray(position, float))
    rotation = np.asarray(rotation, float).reshape(-1, 3, 3)
    return _mirror_pose(layout, position, rotation, FREE_6DOF, None)


def _mirror_pose(layout, t, c, free, tilt, level=None):
    """Return the pose whose tags are the mirror images of (t, c)'s about the anchor plane."""
    normal, centroid = layout.anchor_plane()
    host = t[:, None, :] + np.einsum('kab,mb->kma', c, layout.tags)
    off = (host - centroid) @ normal
    mirrored = host - 2.0 * off[..., None] * normal
    w = np.ones(host.shape[:2])
    if len(free) == 6:
        return geometry.kabsch(layout.tags, mirrored, w)
    return _yaw_align(layout.tags, mirrored, w, tilt, level)


def _twins(pos_s, rot_s, cost_s, best, jac_s, sw, strict=None):
    """Return ((K, S) minima distinct from the best, (K, S) within AMBIGUITY_CHI2 of it).

    Distinct means farther than 5 sigma of the best's CRLB in position or rotation (the
    loosest direction's sigma, capped at 1 m and 0.5 rad). strict: None, or the anchors'
    plane (normal, point) of coplanar anchors: a minimum on its other side is a mirror twin,
    distinct if it is a different minimum at all.
    """
    k, s = cost_s.shape
    if s == 1:
        return np.zeros((k, s), bool), np.zeros((k, s), bool)
    ar = np.arange(k)
    dpos = np.linalg.norm(pos_s - pos_s[ar, best][:, None], axis=-1)
    drot = geometry.rotation_error(rot_s[ar, best][:, None], rot_s)
    jn = (jac_s[ar, best] * sw[..., None]).reshape(k, -1, 6)
    info = np.swapaxes(jn, 1, 2) @ jn
    with np.errstate(all='ignore'):
        vals = np.linalg.eigvalsh(info)
    # The loosest direction bounds both blocks: a conservative sigma for "distinct".
    sig = 1.0 / np.sqrt(np.maximum(vals[:, 0], 1e-300))
    lim_p = np.broadcast_to(np.minimum(5.0 * sig, 1.0)[:, None], (k, s)).copy()
    lim_r = np.broadcast_to(np.minimum(5.0 * sig, 0.5)[:, None], (k, s)).copy()
    if strict is not None:
        # A minimum on the other side of the anchors' plane is the mirror twin: a separate
        # pose however near, which the published covariance must cover or a prior rule out.
        normal, centroid = strict
        side = np.sign((pos_s - centroid) @ normal)
        other = side != side[ar, best][:, None]
        lim_p[other] = lim_r[other] = 1e-4
    distinct = (dpos > lim_p + 1e-6) | (drot > lim_r + 1e-6)
    band = np.full((k, s), AMBIGUITY_CHI2)
    if strict is not None:
        band[other] = MIRROR_CHI2
    close = (cost_s - cost_s[ar, best][:, None]) <= band
    return distinct, close


def _distinct(pos, rot, idx):
    """Return idx without hypotheses that converged to the same minimum as an earlier one."""
    keep = []
    for j in idx:
        if all(np.linalg.norm(pos[j] - pos[i]) > 1e-4 or
               geometry.rotation_error(rot[i], rot[j]) > 1e-4 for i in keep):
            keep.append(j)
    return np.array(keep, int)


def _mixture_covariance(pos, rot, cost, best, twins, cov, twin_covs):
    """Return the covariance about the best minimum of the mixture of it and its twins.

    Weights are the likelihood ratios exp(-cost/2). The error of the returned pose is the
    chosen twin's own error plus its offset from the best (position offset, left rotation
    offset), so sum_i w_i (P_i + off_i off_i^T): it covers every twin the data cannot tell
    apart about the pose that is published, not about the mixture's mean.
    """
    idx = np.concatenate([[best], twins])
    w = np.exp(-0.5 * (cost[idx] - cost[best]))
    w = w / w.sum()
    off = np.concatenate([pos[idx] - pos[best], geometry.so3_log(rot[idx] @ rot[best].T)], -1)
    covs = np.concatenate([cov[None], twin_covs], 0)
    return np.einsum('k,kij->ij', w, covs) + np.einsum('k,ki,kj->ij', w, off, off)


def _run_hypotheses(run, idx, t0, c0, cap=MAX_ITERATIONS):
    """Run LM from S hypotheses for each epoch in idx; return arrays shaped (len(idx), S, ...)."""
    s = t0.shape[1]
    out = run(t0.reshape(-1, 3), c0.reshape(-1, 3, 3), np.repeat(idx, s), cap)
    return [a.reshape((len(idx), s) + a.shape[1:]) for a in out]


def _best_cost(sols) -> np.ndarray:
    """Return the lowest converged cost per epoch of hypothesis arrays (inf if none converged)."""
    return np.min(np.where(sols[4] == STATUS_CONVERGED, sols[2], np.inf), axis=1)


def _screen_hypotheses(run, idx, t0, c0, reference):
    """Run hypotheses for SCREEN_ITERATIONS, then finish those that can still compete.

    A hypothesis still running after the screen continues only if its cost is already within
    AMBIGUITY_CHI2 of the reference (the stage-1 minimum). This is a heuristic: a start that
    ends on a lower minimum may still be far above the reference after a short screen, which
    is why the screen is 25 iterations long (see SCREEN_ITERATIONS for the measured misses).
    """
    sols = _run_hypotheses(run, idx, t0, c0, SCREEN_ITERATIONS)
    go = (sols[4] != STATUS_CONVERGED) & (sols[2] < reference[:, None] + AMBIGUITY_CHI2)
    kk, ss = np.nonzero(go)
    if kk.size:
        more = run(sols[0][kk, ss], sols[1][kk, ss], idx[kk])
        for a, b in zip(sols, more):
            if a is sols[3]:
                a[kk, ss] += b
            else:
                a[kk, ss] = b
    return sols


def _project_yaw(rot, tilt, level=None):
    """Return R_up(yaw) tilt with the yaw (about the host's up axis) closest to rot's."""
    rel = rot @ np.swapaxes(tilt, -1, -2)
    if level is not None:
        rel = level @ rel @ np.swapaxes(level, -1, -2)
    yaw = np.arctan2(rel[:, 1, 0], rel[:, 0, 0])
    return _yaw_rotation(yaw, level) @ tilt


def _fit_plausible(cost, used, p, z=3.72):
    """Return True where a chi-square fit cost is below its upper z-quantile (Wilson-Hilferty).

    The default z is the 1e-4 point: a warm start that tracked the pose fits like the noise;
    one that lost it (a jump, a restart, a wrong minimum) costs far more, and only then is it
    worth solving again from every start hypothesis.
    """
    dof = np.maximum(used - p, 1)
    a = 2.0 / (9.0 * dof)
    return cost <= dof * (1.0 - a + z * np.sqrt(a)) ** 3


# A rotation direction whose variance exceeds this (rad^2, a std of one radian) is not
# determined by the data in any useful sense: on SO(3) the local Gaussian model of the CRLB
# means nothing there, and its tails would make the published covariance overconfident.
WEAK_ROTATION_VARIANCE = 1.0


def _pose_covariance(jac, sw, basis, info_prior=None, bias_sd=None, tilt_sd=None,
                     unobs_var=None, pose=None, curvature=None):
    """Return (pure CRLB (K, 6, 6), published covariance (K, 6, 6), direction texts per K).

    The CRLB is (B^T (J^T W J + prior) B)^-1 mapped back by B (the 4-DOF basis, or I): a
    pseudo-inverse over the observable directions, NaN-free. The published covariance adds:
    - the consider term of constant link biases b ~ N(0, diag(bias_sd^2)): the estimate moves
      by A b with A = B H^-1 B^T J^T W, so + A Sigma_b A^T;
    - in 4-DOF, the error of the roll/pitch taken as known (std tilt_sd about two axes
      perpendicular to the yaw axis): its own variance and what it drags into the estimated
      directions, G Sigma_t G^T with G = B_t - B H^-1 B^T I B_t;
    - curvature (6-DOF): sum_ij r_ij Hess(f_ij) at the estimate. Where the observed
      information (J^T W J - curvature + prior) is positive definite and its inverse exceeds
      the CRLB, the excess is added (Efron and Hinkley: the observed information measures
      the estimate's own spread better where the expected one, at a noisy estimate, is off);
    - pose = (positions, rotations, host array centre): the bend of the likelihood's valley
      (see _orbit_covariance), for the observable epochs;
    - with unobs_var, that variance along each unobservable direction and along rotation
      directions weaker than WEAK_ROTATION_VARIANCE (the observable part keeps its value).
    Without unobs_var the covariance of an epoch with an unobservable direction is NaN.
    """
    k = len(jac)
    jn = (jac * sw[..., None]).reshape(k, -1, 6)
    info = np.swapaxes(jn, 1, 2) @ jn
    if info_prior is not None:
        info = info + info_prior
    b = np.broadcast_to(np.eye(6), (k, 6, 6)) if basis is None else basis
    p = b.shape[-1]
    red = _reduce(info, b)
    vals, vecs = np.linalg.eigh(red)
    finite = np.all(np.isfinite(vals), -1)
    vals = np.where(finite[:, None], vals, 0.0)
    vecs = np.where(finite[:, None, None], vecs, np.eye(p))
    bad = ~(vals > UNOBSERVABLE_RCOND * np.maximum(vals[:, -1:], 0.0)) | ~finite[:, None]
    inv = np.where(bad, 0.0, 1.0 / np.where(bad, 1.0, vals))
    red_inv = (vecs * inv[:, None, :]) @ np.swapaxes(vecs, 1, 2)
    gain = b @ red_inv @ np.swapaxes(b, 1, 2)                      # B H^-1 B^T, (K, 6, 6)
    crlb = gain.copy()
    cov = gain.copy()
    if bias_sd is not None:
        jb = (jac * (sw * sw * bias_sd)[..., None]).reshape(k, -1, 6)   # J^T W diag(sb), T
        sens = gain @ np.swapaxes(jb, 1, 2)                             # (K, 6, N)
        cov += sens @ np.swapaxes(sens, 1, 2)
    if tilt_sd is not None and basis is not None:
        up = basis[:, 3:, 3]
        e1 = np.cross(up, np.where(np.abs(up[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]]))
        e1 /= np.linalg.norm(e1, axis=-1, keepdims=True)
        e2 = np.cross(up, e1)
        bt = np.zeros((k, 6, 2))
        bt[:, 3:, 0], bt[:, 3:, 1] = e1, e2
        g = bt - gain @ info @ bt
        cov += tilt_sd ** 2 * (g @ np.swapaxes(g, 1, 2))
    if curvature is not None and basis is None:
        h_obs = info - curvature
        with np.errstate(all='ignore'):
            ev = np.linalg.eigvalsh(h_obs)
        pd = np.all(np.isfinite(ev), -1) & (ev[:, 0] > UNOBSERVABLE_RCOND * ev[:, -1]) & \
            ~bad.any(-1)
        if pd.any():
            extra = np.linalg.inv(h_obs[pd]) - gain[pd]
            dv, dvec = np.linalg.eigh(0.5 * (extra + np.swapaxes(extra, 1, 2)))
            cov[pd] += (dvec * np.maximum(dv, 0.0)[:, None, :]) @ np.swapaxes(dvec, 1, 2)
    if pose is not None:
        ok = ~bad.any(-1)
        if ok.any():
            cov[ok] = _orbit_covariance(cov[ok], pose[0][ok], pose[1][ok], pose[2])
    texts = [[] for _ in range(k)]
    names = AXIS_NAMES
    for kk in np.flatnonzero(bad.any(-1)):
        dirs = (b[kk] @ vecs[kk][:, bad[kk]]).T
        texts[kk] = [str(UnobservableError(dirs, names))]
        if unobs_var is not None:
            cov[kk] += unobs_var * (dirs.T @ dirs)
    if unobs_var is not None:
        rvals, rvecs = np.linalg.eigh(cov[:, 3:, 3:])
        weak = rvals > WEAK_ROTATION_VARIANCE
        for kk in np.flatnonzero(weak.any(-1)):
            for j in np.flatnonzero(weak[kk]):
                if rvals[kk, j] >= 0.5 * unobs_var:
                    continue                        # already declared unobservable
                v = np.zeros(6)
                v[3:] = rvecs[kk, :, j]
                cov[kk] += (unobs_var - rvals[kk, j]) * np.outer(v, v)
                texts[kk].append(f'pose: weak rotation {describe_direction(v, names)} (CRLB '
                                 f'std {np.sqrt(rvals[kk, j]):.2f} rad): declared unobservable')
    else:
        nan = bad.any(-1)
        cov[nan] = np.nan
        crlb[nan] = np.nan
    return crlb, 0.5 * (cov + np.swapaxes(cov, 1, 2)), texts


# The orbit chart's sigma points turn about the host by at most this much (rad).
ORBIT_MAX_TURN = np.pi / 2


def _orbit_covariance(cov: np.ndarray, pos: np.ndarray, rot: np.ndarray,
                      center: np.ndarray) -> np.ndarray:
    """Return the second moment about the estimate of an error Gaussian in the orbit chart.

    Ranges between two small arrays fix the distance and the robots' relative bearings well,
    not where on the circle about the host the tracked robot sits: the likelihood's valley is
    an arc (a banana), the tracked robot turning with its bearing. A Cartesian covariance of
    that arc's width says nothing of its bend, so an error along it looks like tens of sigma
    radially. In the chart xi = (s, a1, a2, psi) with t = c + exp(a) (t_hat - c) (1 + s/rho)
    and C = exp(a) exp(psi) C_hat (a about the two axes across the line of sight) the valley
    is straight: the linear covariance is mapped into that chart, its unscented sigma points
    are mapped back exactly, and what their second moment about the estimate adds to cov is
    added (nothing where the bend is negligible).
    """
    k = len(cov)
    v = pos - center
    rho = np.maximum(np.linalg.norm(v, axis=-1), 1e-9)
    u = v / rho[:, None]
    e1 = np.cross(u, np.where(np.abs(u[:, 2:]) < 0.9, [[0.0, 0, 1]], [[1.0, 0, 0]]))
    e1 /= np.linalg.norm(e1, axis=-1, keepdims=True)
    e2 = np.cross(u, e1)
    perp = np.stack([e1, e2], -1)                                       # (K, 3, 2)
    # d(pose) = M d(xi) at xi = 0 (left rotation error, wire order).
    m = np.zeros((k, 6, 6))
    m[:, :3, 0] = u
    m[:, :3, 1:3] = -geometry.skew(v) @ perp
    m[:, 3:, 1:3] = perp
    m[:, 3:, 3:] = np.eye(3)
    minv = np.linalg.inv(m)
    p_xi = minv @ cov @ np.swapaxes(minv, 1, 2)
    p_xi = 0.5 * (p_xi + np.swapaxes(p_xi, 1, 2))
    vals, vecs = np.linalg.eigh(p_xi)
    use = np.all(vals > -1e-12 * np.abs(vals).max(-1, keepdims=True), -1)
    if not use.any():
        return cov
    n = 6
    root = vecs[use] * np.sqrt(np.maximum(vals[use], 0.0) * n)[:, None, :]
    pts = np.concatenate([np.swapaxes(root, 1, 2), -np.swapaxes(root, 1, 2)], 1)  # (K, 12, 6)
    s_, a, psi = pts[..., 0], pts[..., 1:3], pts[..., 3:]
    # A bearing the data hardly hold (two flat arrays near equal heights) reaches at most a
    # quarter turn: the arc's end, where the tracked robot would sit straight above the host.
    norm_a = np.linalg.norm(a, axis=-1, keepdims=True)
    a = a * np.minimum(1.0, ORBIT_MAX_TURN / np.maximum(norm_a, 1e-300))
    turn_vec = np.einsum('kab,ksb->ksa', perp[use], a)
    turn = geometry.so3_exp(turn_vec)                                   # (K, 12, 3, 3)
    vu, rhou = v[use], rho[use]
    scaled = vu[:, None, :] * (1.0 + s_ / rhou[:, None])[..., None]
    t_pts = np.einsum('ksab,ksb->ksa', turn, scaled) - vu[:, None, :]     # t - t_hat
    r_pts = turn @ geometry.so3_exp(psi)                                # C C_hat^T
    err = np.concatenate([t_pts, geometry.so3_log(r_pts)], -1)          # (K, 12, 6)
    moment = np.einsum('ksi,ksj->kij', err, err) / (2 * n)
    # Only what the bend adds is taken (the positive part of moment - cov): the sigma points'
    # small losses elsewhere would otherwise claim better than the bound.
    dv, dvec = np.linalg.eigh(moment - cov[use])
    out = cov.copy()
    out[use] += (dvec * np.maximum(dv, 0.0)[:, None, :]) @ np.swapaxes(dvec, 1, 2)
    return out
