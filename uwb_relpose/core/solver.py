"""
NLLS pose solver (eq. 2-9): the public API and the orchestration of one solve.

Every public call goes through one LM, the compiled kernel `kernels.lm.levenberg_marquardt`: a
single solve is a batch of one, and the uninformed start is a batch of hypotheses per epoch, so
there is one implementation of the iteration and its convergence tests. The parts live in
their own modules: start hypotheses (starts), priors (priors), the ambiguity / twin policy
(twins) and the covariance (covariance); this module checks the inputs, runs the hypotheses
and puts the answer together.
"""

from dataclasses import dataclass, field
import math
from typing import Optional

import numpy as np

from uwb_relpose.core import geometry, twins
from uwb_relpose.core.covariance import EmptyLists, published_covariance
from uwb_relpose.core.crlb import broadcast_grid, sigma_grid
from uwb_relpose.core.layout import Layout
from uwb_relpose.core.priors import make_priors, Priors  # noqa: F401
from uwb_relpose.core.starts import (kabsch_starts, level_rotations, mirror_image,  # noqa: F401
                                     mirror_pose, multilaterate, partial_epochs, project_yaw)
from uwb_relpose.core.twins import (AMBIGUITY_CHI2, anchors_nearly_coplanar,  # noqa: F401
                                    half_space_mask, layout_twin_exact)
from uwb_relpose.kernels import checks
from uwb_relpose.kernels.lm import (FREE_4DOF, FREE_6DOF, levenberg_marquardt,  # noqa: F401
                                    MAX_ITERATIONS, STATUS_CONVERGED, STATUS_MAX_ITER,
                                    STATUS_TEXT as _LM_TEXT, STEP_TOL)
from uwb_relpose.kernels.warmup import warm_up as _warm_up

# Alternative start hypotheses get this many iterations before only the competitive ones are
# finished. A start that ends on the global minimum is often still far above it after a few
# iterations, so a short screen drops it: at the paper's setup (8,000 epochs each, 3x4 layout,
# d = 10 m, sigma = 5 cm) 6 iterations missed the best of 50 random restarts in 0.18% of level
# and 0.08% of randomly oriented epochs, 25 in 0.01% of each (same as finishing every start).
SCREEN_ITERATIONS = 25

_EYE3 = np.eye(3)
_NONE, _FIRST = np.zeros(0, int), np.zeros(1, int)     # epoch index lists (read only)
_NONE.flags.writeable = _FIRST.flags.writeable = False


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
        """Return the rotation as a unit quaternion in (x, y, z, w) order, w >= 0."""
        return geometry.rotation_to_quaternion(self.rotation)

    @property
    def residual_rms(self) -> float:
        """Return the RMS of the range residuals in metres over the used pairs."""
        r = self.residuals[np.isfinite(self.residuals)]
        return math.sqrt(float(r @ r) / r.size) if r.size else float('nan')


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
_BAD_RANGES = ('ranges: contains negative or infinite values; ranges are metres >= 0 (use NaN '
               'for a missing pair)')


def check_ranges(layout: Layout, ranges, batched: bool, values: bool = True) -> np.ndarray:
    """
    Return ranges as a float array of the layout's shape; refuse a wrong shape or value.

    values=False leaves the values to solve_arrays, which refuses them first, in its one pass
    over the ranges (the public calls; batch.py checks each request's values on intake).
    """
    d = np.array(ranges, dtype=float)
    want = (layout.m, layout.n)
    if (batched and (d.ndim != 3 or d.shape[1:] != want)) or (not batched and d.shape != want):
        shape = '(K, %d, %d)' % want if batched else '%r' % (want,)
        raise ValueError(f'ranges: must have shape {shape} (tags x anchors, NaN for a missing '
                         f'pair), got {d.shape}')
    if values and checks.prepare_ranges(d.reshape((-1,) + want))[0]:
        raise ValueError(_BAD_RANGES)
    return d


def _check_initial(initial, k: int):
    try:
        pos, rot = initial
        pos = np.array(pos, float)
        rot = np.array(rot, float)
        if pos.shape == (3,) and rot.shape == (3, 3) and k == 1:
            pos, rot = pos[None], rot[None]
        elif pos.shape != (k, 3) or rot.shape != (k, 3, 3):
            pos = np.broadcast_to(pos, (k, 3)).copy()
            rot = np.broadcast_to(rot, (k, 3, 3)).copy()
    except (TypeError, ValueError):
        raise ValueError('initial: must be None or (position (3,), rotation (3, 3)) (batched: '
                         '(K, 3), (K, 3, 3))') from None
    finite, min_abs_det, min_det, deviation = checks.start_checks(pos, rot)
    if not finite:
        raise ValueError('initial: contains NaN or infinite values')
    if min_abs_det < 0.5:
        raise ValueError('initial: the rotation is not a rotation matrix (determinant far from '
                         '1); pass a proper 3x3 rotation')
    # A warm start that drifted from SO(3) (e.g. a quaternion off the wire) is projected back.
    if min_det < 0.0 or deviation > 1e-9:
        rot = geometry.orthonormalize(rot)
    return pos, rot


def _check_tilt(tilt, k: int) -> np.ndarray:
    if tilt is None:
        return np.repeat(_EYE3[None], k, 0)
    rot = np.asarray(tilt, float)
    if rot.shape not in ((3, 3), (k, 3, 3)) or not np.all(np.isfinite(rot)):
        raise ValueError('tilt: must be a finite rotation (3, 3) (or (K, 3, 3)) giving the known '
                         'roll and pitch of FB in FG')
    return np.broadcast_to(geometry.orthonormalize(rot), (k, 3, 3))


# ----------------------------------------------------------------------------- public API
HALF_SPACES = ('auto', 'above', 'below')
STATUS_HALF_SPACE = 3
STATUS_TEXT = {**_LM_TEXT, STATUS_HALF_SPACE: 'no converged solution on the half_space side'}


def estimate_pose_batch(layout: Layout, ranges, sigma=0.05, initial: Optional[tuple] = None,
                        dof: int = 6, tilt: Optional[np.ndarray] = None, loss: str = 'linear',
                        loss_scale: float = 1.345, prior: Optional[tuple] = None,
                        gravity: Optional[tuple] = None, half_space: str = 'auto',
                        max_iterations: int = MAX_ITERATIONS, *, link_bias_sigma=0.0,
                        carry_resolution=False, unobservable_variance: Optional[float] = None,
                        up: Optional[np.ndarray] = None, tilt_sigma=0.0) -> BatchResult:
    """
    Solve K epochs at once (vectorised); same answers as K calls of estimate_pose.

    ranges: (K, m, n) metres, NaN where a pair is missing; sigma: scalar, (m, n) or (K, m, n);
    initial, prior, gravity, tilt, up, link_bias_sigma, carry_resolution: as in estimate_pose,
    with an optional leading K.
    """
    d = check_ranges(layout, ranges, batched=True, values=False)
    sol = solve_arrays(layout, d, sigma, initial, dof, tilt, loss, loss_scale, prior, gravity,
                       half_space, max_iterations, False, link_bias_sigma, carry_resolution,
                       unobservable_variance, up, tilt_sigma)
    return BatchResult(sol['pos'], sol['rot'], sol['cov'], sol['status'] == STATUS_CONVERGED,
                       sol['iters'], sol['cost'], sol['ambiguous'], sol['crlb'])


def estimate_pose(layout: Layout, ranges, sigma=0.05, initial: Optional[tuple] = None,
                  dof: int = 6, tilt: Optional[np.ndarray] = None, loss: str = 'linear',
                  loss_scale: float = 1.345, prior: Optional[tuple] = None,
                  gravity: Optional[tuple] = None, half_space: str = 'auto',
                  max_iterations: int = MAX_ITERATIONS, *, link_bias_sigma=0.0,
                  carry_resolution: bool = False, unobservable_variance: Optional[float] = None,
                  up: Optional[np.ndarray] = None, tilt_sigma: float = 0.0) -> PoseResult:
    """
    Return the NLLS pose (eq. 2-9) of FB in FG from one epoch of ranges, with its covariance.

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
    d = check_ranges(layout, ranges, batched=False, values=False)[None]
    sol = solve_arrays(layout, d, sigma, initial, dof, tilt, loss, loss_scale, prior, gravity,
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
                      twin_exact=sol['exact'])


def _check_bias(link_bias_sigma, shape) -> Optional[np.ndarray]:
    """Return the per-link bias std broadcast to shape (None when all zero)."""
    if isinstance(link_bias_sigma, (str, bytes)) or link_bias_sigma is None:
        raise ValueError(f'link_bias_sigma: must be a number of metres >= 0 or an (m, n) '
                         f'array, got {link_bias_sigma!r}')
    if isinstance(link_bias_sigma, (int, float)) and link_bias_sigma == 0.0:
        return None                                     # the default: no consider term
    b = np.asarray(link_bias_sigma, float)
    try:
        b = broadcast_grid(b, shape)
    except ValueError:
        raise ValueError(f'link_bias_sigma: must be a scalar or shaped {shape[-2:]} (tags x '
                         f'anchors), got shape {np.shape(link_bias_sigma)}') from None
    finite, lowest, highest = checks.grid_stats(b)
    if not finite or lowest < 0.0:
        raise ValueError('link_bias_sigma: must be finite and >= 0 (metres)')
    return b if highest > 0.0 else None


def solve_arrays(layout, d, sigma, initial, dof, tilt, loss, loss_scale, prior, gravity,
                 half_space, max_iterations, detail=False, link_bias_sigma=0.0,
                 carry_resolution=False, unobservable_variance: Optional[float] = None,
                 up: Optional[np.ndarray] = None, tilt_sigma=0.0):
    """
    Solve K epochs given as arrays (d (K, m, n)); return the solution's arrays as a dict.

    What estimate_pose and estimate_pose_batch do after checking their arguments, and what
    tracking.batch calls for the epochs of many trackers at once; the arguments are theirs.
    """
    # One pass over the ranges: refused values (named before any other error), present pairs,
    # d0 (0 where missing) and sw, 1 where present and 0 where missing (the weights 1/sigma
    # once sigma is checked).
    bad, fewest, d0, sw, used = checks.prepare_ranges(d)
    if bad:
        raise ValueError(_BAD_RANGES)
    if dof not in (4, 6):
        raise ValueError(f'dof: must be 6 or 4 (x, y, z, yaw), got {dof!r}')
    if loss not in ('linear', 'huber', 'cauchy'):
        raise ValueError(f"loss: must be 'linear', 'huber' or 'cauchy', got {loss!r}")
    if not math.isfinite(loss_scale) or loss_scale <= 0.0:
        raise ValueError(f'loss_scale: must be a positive number of sigmas, got {loss_scale!r}')
    if half_space not in HALF_SPACES:
        raise ValueError(f'half_space: must be one of {HALF_SPACES}, got {half_space!r}')
    if half_space != 'auto' and not anchors_nearly_coplanar(layout):
        raise ValueError(f'half_space: {half_space!r} needs (near-)coplanar anchors, whose '
                         'mirror twin it rules out; these anchors span 3-D, so there is no '
                         "twin and no plane to choose a side of: use 'auto'")
    if unobservable_variance is not None and not (math.isfinite(unobservable_variance)
                                                  and unobservable_variance > 0.0):
        raise ValueError('unobservable_variance: must be a positive variance (m^2 / rad^2) or '
                         f'None, got {unobservable_variance!r}')
    if not (math.isfinite(tilt_sigma) and tilt_sigma >= 0.0):
        raise ValueError(f'tilt_sigma: must be a std in radians >= 0, got {tilt_sigma!r}')
    if dof == 6 and (tilt is not None or tilt_sigma != 0.0):
        raise ValueError('tilt/tilt_sigma: the held roll and pitch are only used in 4-DOF mode '
                         '(dof=4); in 6-DOF give gravity instead')
    if isinstance(max_iterations, bool) or not isinstance(max_iterations, (int, np.integer)) \
            or max_iterations < 1:
        raise ValueError(f'max_iterations: must be a whole number >= 1, got {max_iterations!r}')
    layout.checked(dof)
    k = len(d)
    need = 6 if dof == 6 else 4
    if fewest < need:
        raise ValueError(f'ranges: {fewest} usable ranges in an epoch, at least {need} are '
                         f'needed for {dof}-DOF; wait for more pairs')
    if sigma is None or isinstance(sigma, (str, bytes)):
        raise ValueError(f'sigma: must be a positive number of metres or an (m, n) array, got '
                         f'{sigma!r}')
    if isinstance(sigma, (int, float)) or np.ndim(sigma) == 0:
        sigma = float(sigma)
        if not math.isfinite(sigma) or sigma <= 0.0:
            raise ValueError(f'sigma: must be a positive finite number of metres, got {sigma!r}')
        sw *= 1.0 / sigma
    else:
        sw /= sigma_grid(sigma, d.shape)
    bias_sd = _check_bias(link_bias_sigma, d.shape)
    carry = carry_resolution if isinstance(carry_resolution, bool) else \
        np.broadcast_to(np.asarray(carry_resolution, bool), (k,))
    free = FREE_6DOF if dof == 6 else FREE_4DOF
    tilt_k = _check_tilt(tilt, k) if dof == 4 else None      # 6-DOF: no tilt is held
    basis = level = None
    if dof == 4:
        u = _check_up(up, k)
        level = level_rotations(u)
        basis = np.zeros((k, 6, 4))
        basis[:, [0, 1, 2], [0, 1, 2]] = 1.0
        basis[:, 3:, 3] = u
    elif up is not None:
        raise ValueError('up: the yaw axis is only used in 4-DOF mode (dof=4)')
    priors = make_priors(k, prior, gravity)
    mirror_always = layout.checked_coplanar()
    tags, anchors, center = layout.kernel_arrays()

    def run(t0, c0, idx, cap=max_iterations):
        pk = None if priors is None else priors.select(idx)
        bk = None if basis is None else basis[idx]
        every = len(idx) == k and (k == 1 or np.array_equal(idx, ar))
        return levenberg_marquardt(tags, anchors, d0 if every else d0[idx],
                                   sw if every else sw[idx], t0, c0, bk, loss, loss_scale, pk,
                                   min(cap, max_iterations))

    ar = np.arange(k)
    warm = initial is not None
    # Flat tags over flat anchors in 6-DOF without priors: the mirror twin of a solution fits
    # exactly as well (identical ranges), so stage 1 solves one start and takes the twin as
    # the mirror image of its solution instead of solving it again. A prior (gravity, an
    # altitude) breaks the symmetry: then the twin is solved, and where it goes is evidence.
    exact = layout_twin_exact(layout)
    copy_twin = mirror_always and dof == 6 and priors is None and exact
    if not warm:
        # Stage 1: the multilateration start and, with coplanar anchors, its mirror twin.
        t0, c0 = kabsch_starts(layout, d0, sw ** 2, free, tilt_k, level)
        first = 2 if mirror_always else 1
        solved = 1 if copy_twin else first
        sols = _run_hypotheses(run, ar, t0[:, :solved], c0[:, :solved])
        retry, t_more, c_more = ar, t0[:, first:], c0[:, first:]
    else:
        # Stage 1: the warm start (and, with coplanar anchors, its exact mirror twin, so the
        # ambiguity is examined every epoch); a lost start (fit outside the chi-square bulk)
        # is retried from every hypothesis.
        t0, c0 = _check_initial(initial, k)
        c0 = project_yaw(c0, tilt_k, level) if dof == 4 else c0
        t0, c0 = t0[:, None], c0[:, None]
        if mirror_always and not copy_twin:
            tm, cm = mirror_image(layout, t0[:, 0], c0[:, 0], free, tilt_k, level)
            t0, c0 = np.concatenate([t0, tm[:, None]], 1), np.concatenate([c0, cm[:, None]], 1)
        sols = _run_hypotheses(run, ar, t0, c0)
    image = None
    if copy_twin:
        sols, image = _with_mirror_image(run, layout, sols, ar)
    if warm:
        retry = _lost(sols, used, len(free))
        if len(free) == 6:
            # A partial epoch (a tag with fewer than three ranges) may have a second minimum
            # about the line of two other tags (starts.quarter_turn_starts), which a warm
            # start near the last pose does not see: every hypothesis is tried as well.
            partial = np.flatnonzero(partial_epochs(sw))
            if partial.size:
                retry = np.union1d(retry, partial)
        if retry.size:
            t_more, c_more = kabsch_starts(layout, d0[retry], sw[retry] ** 2, free,
                                           None if tilt_k is None else tilt_k[retry],
                                           None if level is None else level[retry])
    # Stage 2: the other hypotheses, screened (see SCREEN_ITERATIONS).
    if retry.size and t_more.shape[1]:
        more = _screen_hypotheses(run, retry, t_more, c_more, _best_cost(sols)[retry])
        s = more[0].shape[1]
        # Epochs that did not retry hold copies of hypothesis 0 (unset Jacobians and residuals,
        # the last two of sols; see _append_hypotheses): count its iterations once.
        sols = [_append_hypotheses(a, b, retry, copy=i < len(sols) - 2)
                for i, (a, b) in enumerate(zip(sols, more))]
        rest = np.ones(k, bool)
        rest[retry] = False
        sols[3][rest, -s:] = 0
        sols[4][rest, -s:] = STATUS_MAX_ITER
    pos_s, rot_s, cost_s, it_s, stat_s, jac_s, res_s = sols
    cost_s[np.isnan(cost_s)] = np.inf                          # a NaN fit never ranks first
    conv_s = stat_s == STATUS_CONVERGED
    # The allowed side of the anchor plane first, then converged solutions, then the cost.
    allowed = half_space_mask(layout, pos_s, half_space)
    best = np.zeros(k, int) if cost_s.shape[1] == 1 else \
        np.lexsort((cost_s, ~conv_s, ~allowed), axis=-1)[:, 0]
    if mirror_always:
        # On the anchors' plane the ranges' gradient across it vanishes by symmetry, so a start
        # there (a multilateration whose sphere missed, a track through equal heights) can stop
        # on that saddle. A start lifted off the plane descends to the minima on either side.
        normal, centroid = layout.anchor_plane()
        height = (pos_s[ar, best] - centroid) @ normal
        flat = np.flatnonzero(np.abs(height) < twins.ON_PLANE)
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
            allowed = half_space_mask(layout, pos_s, half_space)
            best = np.lexsort((cost_s, ~conv_s, ~allowed), axis=-1)[:, 0]
    apart = None
    if exact:
        # Where every best is the first solution, its mirror image was made above already.
        more, apart = twins.exact_twin(layout, pos_s[ar, best], rot_s[ar, best], jac_s[ar, best],
                                       d0, sw, free, tilt_k, level, basis, loss, loss_scale,
                                       priors, max_iterations,
                                       None if image is None or best.any() else image)
        sols = [np.concatenate([a, b], 1) for a, b in
                zip([pos_s, rot_s, cost_s, it_s, stat_s, jac_s, res_s], more)]
        pos_s, rot_s, cost_s, it_s, stat_s, jac_s, res_s = sols
        cost_s = np.where(np.isfinite(cost_s), cost_s, np.inf)
        conv_s = stat_s == STATUS_CONVERGED
        allowed = half_space_mask(layout, pos_s, half_space)
    best, cand, resolution = twins.decide(layout, pos_s, rot_s, cost_s, conv_s, jac_s, sw, best,
                                          allowed, apart, priors is not None,
                                          carry if warm else None)
    if cost_s.shape[1] == 1:
        def pick(a):
            return a[:, 0]
    else:
        def pick(a):
            return a[ar, best]
    pos, rot, cost = pick(pos_s), pick(rot_s), pick(cost_s)
    iters, status = it_s.sum(1), pick(stat_s).copy()
    if half_space != 'auto':
        status[~pick(allowed)] = STATUS_HALF_SPACE
    cov_args = {'bias_sd': bias_sd, 'tilt_sd': None if dof == 6 else tilt_sigma,
                'unobs_var': unobservable_variance}
    info_prior = None if priors is None else priors.information(rot)
    # The orbit chart turns the tracked robot about axes across the line of sight: a 6-DOF
    # chart (in 4-DOF the pose stays on the given tilt).
    orbit = (lambda p_, r_: (p_, r_, center, tags, anchors)) if dof == 6 \
        else (lambda p_, r_: None)
    crlb, cov, unobs = published_covariance(pick(jac_s), sw, basis, info_prior,
                                            pose=orbit(pos, rot), **cov_args)
    amb = cand.any(1)
    alts = EmptyLists(k)
    if cand.shape[1] > 1 and amb.any():
        # The open twins, each minimum once, and each twin's own covariance at its own pose,
        # for the mixture that widens the best's to cover them (twins.mixture_covariances).
        kk_all, jj_all = np.nonzero(twins.twin_set(pos_s, rot_s, cand))
        tw_prior = None if priors is None else priors.select(kk_all).information(
            rot_s[kk_all, jj_all])
        _, tw_cov, _ = published_covariance(
            jac_s[kk_all, jj_all], sw[kk_all], None if basis is None else basis[kk_all],
            tw_prior, pose=orbit(pos_s[kk_all, jj_all], rot_s[kk_all, jj_all]),
            bias_sd=None if bias_sd is None else bias_sd[kk_all], tilt_sd=cov_args['tilt_sd'],
            unobs_var=unobservable_variance, want_texts=False)
        if detail:
            for kk, j in zip(kk_all.tolist(), jj_all.tolist()):
                alts[kk].append({'position': pos_s[kk, j], 'rotation': rot_s[kk, j],
                                 'cost': float(cost_s[kk, j])})
        twins.mixture_covariances(pos_s, rot_s, cost_s, best, kk_all, jj_all, cov, tw_cov)
    res = None
    if detail:
        res = checks.residuals_in_metres(pick(res_s), sw)
    return {'pos': pos, 'rot': rot, 'cost': cost, 'iters': iters, 'status': status,
            'ambiguous': amb, 'cov': cov, 'crlb': crlb, 'alts': alts, 'unobs': unobs,
            'used': used, 'res': res, 'resolution': resolution, 'exact': exact}


def warm_up(dofs=(6, 4), parallel: bool = False) -> float:
    """
    Compile (or load from their caches) the compiled kernels; return the seconds it took.

    Run at start-up (the estimator does) or after installing, not inside the first epoch: a
    cold compile takes tens of seconds, a warm cache well under one. dofs: the problem kinds
    to ready (6, 4); parallel: also the threaded versions for large batches.
    """
    return _warm_up(dofs, parallel)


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


def _run_hypotheses(run, idx, t0, c0, cap: Optional[int] = None):
    """
    Run LM from S hypotheses for each epoch in idx; return arrays shaped (len(idx), S, ...).

    cap: an iteration cap below the call's max_iterations (None: max_iterations itself).
    """
    s = t0.shape[1]
    args = (t0.reshape(-1, 3), c0.reshape(-1, 3, 3), np.repeat(idx, s))
    out = run(*args) if cap is None else run(*args, cap)
    return [a.reshape((len(idx), s) + a.shape[1:]) for a in out]


def _with_mirror_image(run, layout, sols, idx):
    """
    Return one-hypothesis solutions (K, 1, ...) with the exact mirror image as a second.

    The image of each solution about the anchors' plane (flat tags: a rigid motion, see
    starts.mirror_image) fits the ranges exactly as well; a zero-iteration run evaluates its
    Jacobian and residuals there. It keeps the solution's status, and no iterations of its own.
    Also returns the image pose (positions, rotations) as mirror_image made it.
    """
    tm, cm = mirror_image(layout, sols[0][:, 0], sols[1][:, 0], FREE_6DOF, None)
    image = list(_run_hypotheses(run, idx, tm[:, None], cm[:, None], 0))
    image[3] = np.zeros_like(sols[3])
    image[4] = sols[4].copy()
    return [np.concatenate([a, b], 1) for a, b in zip(sols, image)], (tm, cm)


def _append_hypotheses(a, b, rows, copy: bool) -> np.ndarray:
    """
    Return a (K, S, ...) with the hypotheses b (len(rows), s, ...) as new columns in rows.

    The other rows' new columns are copies of column 0 (copy=True), which rank behind it (the
    caller marks them unconverged, and ties keep the first), so they are never picked; or
    left unset (copy=False), for the Jacobians and residuals, which are only read at a picked
    or a converged hypothesis. Those are laid out hypothesis-major, so that when few epochs
    retry the rest's new columns are never written: copying column 0 into every row cost a
    warm batch of 20,000 epochs 50 ms, about 14% of its time, and zero-filling them (np.zeros)
    cost a 10,000-epoch batch 10-28 ms on a machine slow to hand out fresh pages.
    """
    k, s0 = a.shape[:2]
    if len(rows) == k:                      # every epoch retried (uninformed): in one copy
        return np.concatenate([a, b[np.argsort(rows)]], 1)
    if copy:
        out = np.empty((k, s0 + b.shape[1]) + a.shape[2:], a.dtype)
        out[:, s0:] = a[:, :1]
    else:
        out = np.moveaxis(np.empty((s0 + b.shape[1], k) + a.shape[2:], a.dtype), 0, 1)
    out[:, :s0] = a
    out[rows, s0:] = b
    return out


def _best_cost(sols) -> np.ndarray:
    """Return the lowest converged cost per epoch of hypothesis arrays (inf if none converged)."""
    return np.min(np.where(sols[4] == STATUS_CONVERGED, sols[2], np.inf), axis=1)


def _screen_hypotheses(run, idx, t0, c0, reference):
    """
    Run hypotheses for SCREEN_ITERATIONS, then finish those that can still compete.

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


# The upper standard-normal point of the warm fit's plausibility test (1e-4, see _fit_plausible).
PLAUSIBLE_Z = 3.72


def _fit_plausible(cost, used, p, z=PLAUSIBLE_Z):
    """
    Return True where a chi-square fit cost is below its upper z-quantile (Wilson-Hilferty).

    The default z is the 1e-4 point: a warm start that tracked the pose fits like the noise;
    one that lost it (a jump, a restart, a wrong minimum) costs far more, and only then is it
    worth solving again from every start hypothesis.
    """
    dof = np.maximum(used - p, 1)
    a = 2.0 / (9.0 * dof)
    return cost <= dof * (1.0 - a + z * np.sqrt(a)) ** 3


def _lost(sols, used, p) -> np.ndarray:
    """Return the epochs whose best converged fit is implausible (see _fit_plausible)."""
    if len(used) == 1:                                  # one epoch: scalar maths
        dof = max(int(used[0]) - p, 1)
        a = 2.0 / (9.0 * dof)
        costs = [c for c, s in zip(sols[2][0].tolist(), sols[4][0].tolist())
                 if s == STATUS_CONVERGED]
        # As _best_cost: the lowest converged cost (NaN if one is NaN, inf if none converged).
        fits = bool(costs) and not any(math.isnan(c) for c in costs) and \
            min(costs) <= dof * (1.0 - a + PLAUSIBLE_Z * math.sqrt(a)) ** 3
        return _NONE if fits else _FIRST
    return np.flatnonzero(~_fit_plausible(_best_cost(sols), used, p))
