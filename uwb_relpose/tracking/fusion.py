"""
Fusion over time for one tracked robot: odometry in, window hypotheses, the twin's evidence.

The Tracker hands every epoch here while fusion is on. With both robots' odometry covering the
step from the window's last epoch, the epoch joins the window (tracking.window), which is
solved and gives the published pose; otherwise the epoch is solved alone by the Tracker and the
window starts over from that solution (a first epoch, a gap, stale or missing odometry).

The mirror twin. With coplanar anchors a pose's reflection through their plane may fit the
ranges as well (exactly, for flat tags), and for robots moving in the plane it fits the
odometry as well too. When an epoch's own fit leaves the twin open, a second window follows the
twin from its mirror image; each hypothesis keeps the cost of all its evidence (the window's
plus what it marginalised), and their difference is twice the log-likelihood ratio. It
accumulates: a prior, a tilt or a change of relative height seen through the odometry makes it
grow, and once it exceeds MIRROR_CHI2 (a likelihood ratio of about 90) the losing hypothesis
is dropped. Until then the pose is flagged ambiguous and its covariance is the two
hypotheses' mixture about the published pose. With one hypothesis left, a pose estimated so
close to the plane that its covariance does not establish the side is flagged ambiguous too,
and is solved again from its mirror image (a distinct minimum there reopens the twin).
"""

from collections import Counter
from dataclasses import dataclass, replace
import math
from typing import List, Optional

import numpy as np

from uwb_relpose.core import geometry
from uwb_relpose.core.priors import make_priors
from uwb_relpose.core.starts import flat_mirror_jacobian, mirror_pose
from uwb_relpose.core.stats import chi2_limit
from uwb_relpose.core.twins import MIRROR_CHI2
from uwb_relpose.tracking.odometry import (OdometryBuffer, OdometryNoise, predict,
                                           rotation_from_quaternion)
from uwb_relpose.tracking.window import EpochFactors, PoseWindow


@dataclass
class FusedEpoch:
    """What the window made of an epoch (the newest pose of the leading hypothesis)."""

    position: np.ndarray
    rotation: np.ndarray
    covariance: np.ndarray
    residuals: np.ndarray             # (m, n) metres, NaN where not used
    cost: float
    iterations: int
    ambiguous: bool
    alternatives: list
    integrity: str                    # 'ok', 'excluded' or 'failed'
    gated: list                       # (i, j) of the ranges the window's gate dropped


class Fusion:
    """Both robots' odometry buffers and the window hypotheses of one tracked robot."""

    def __init__(self, layout, config, bias_sigma: np.ndarray):
        self.layout = layout
        self.config = config
        self.bias_sigma = np.asarray(bias_sigma, float)
        self.odometry = {robot: OdometryBuffer(
            timeout=config.odom_timeout, max_acceleration=config.odom_max_acceleration,
            max_angular_acceleration=config.odom_max_angular_acceleration)
            for robot in ('host', 'tracked')}
        self.noise = OdometryNoise.from_config(config)
        self.hypotheses: List[PoseWindow] = []
        # The window's loss is Huber's (a redescending Cauchy loss would make its LM's cost
        # non-convex in the biases); 'linear' is the Gaussian likelihood, no knee at all.
        self.loss_scale = math.inf if config.loss == 'linear' else config.loss_scale
        self.has_twin = layout.checked_coplanar()
        self.state = 'window: waiting for odometry'
        self.restarts = 0
        self.reopened = 0             # times the twin was found again near the plane
        self.odometry_rejected = 0    # odometry steps that disagreed with the ranges
        # Epochs that left out their pose prior or gravity (it fit no hypothesis), by the
        # Tracker's reasons: prior_inconsistent, gravity_inconsistent.
        self.dropped = Counter()
        self.merged = 0               # times both hypotheses ran into one minimum

    # ------------------------------------------------------------------ inputs
    def add_odometry(self, robot: str, stamp: int, position, orientation_xyzw,
                     covariance=None) -> Optional[str]:
        """Store a robot's odometry pose; return None or why it was rejected."""
        if robot not in self.odometry:
            return 'odom_unknown_robot'
        rot = rotation_from_quaternion(orientation_xyzw)
        if rot is None:
            return 'odom_bad_orientation'
        if self.config.odom_covariance != 'message':
            covariance = None                   # the parameters' model: never read
        buf = self.odometry[robot]
        reason = buf.add(int(stamp), position, rot, covariance)
        while buf.moved_after:
            self._redo_increments(robot, buf.moved_after.pop())
        return reason

    def _redo_increments(self, robot: str, after: int) -> None:
        """
        Recompute a robot's increments into the window's epochs that a taken-back sample moved.

        The sample lay after the stamp `after` (the sample before it), so it changed the
        interpolated or continued pose at every stamp after that: the increments into epochs
        stamped later. Each window solves with the new ones from its next update on.
        """
        own = self.config.odom_covariance == 'message'
        buf = self.odometry[robot]
        for win in self.hypotheses:
            for k in range(1, len(win.epochs)):
                e0, e1 = win.epochs[k - 1], win.epochs[k]
                if e1.stamp <= after:
                    continue
                inc = buf.increment(e0.stamp, e1.stamp, self.noise, own)
                if inc is not None:
                    win.set_increment(k, robot, inc)

    def increments(self, stamp: int):
        """Return (host, tracked) increments from the window's last epoch to stamp, or None."""
        if not self.hypotheses:
            return None
        prev = self.hypotheses[0].epochs[-1].stamp
        if not 0 < stamp - prev <= self.config.window_max_gap * 1e9:
            return None
        own = self.config.odom_covariance == 'message'
        host = self.odometry['host'].increment(prev, stamp, self.noise, own)
        tracked = self.odometry['tracked'].increment(prev, stamp, self.noise, own)
        return None if host is None or tracked is None else (host, tracked)

    def factors(self, epoch, kw: dict, used: np.ndarray, prev: Optional[int]) -> EpochFactors:
        """
        Return an epoch's window factors: its used ranges and priors.

        Each range is weighed by the long-run variance of errors correlated over time
        (TrackerConfig.range_correlation_time): (1 + rho) / (1 - rho) times its own, rho the
        correlation at the epochs' spacing.
        """
        c = self.config
        inflation = 1.0
        if c.range_correlation_time > 0.0 and prev is not None:
            rho = math.exp(-max(epoch.stamp - prev, 0) * 1e-9 / c.range_correlation_time)
            inflation = math.sqrt((1.0 + rho) / (1.0 - rho)) if rho < 1.0 else 1e3
        sw = np.where(used, 1.0 / (epoch.sigma * inflation), 0.0)
        d0 = np.where(used, epoch.ranges, 0.0)
        gravity = prior = None
        priors = make_priors(1, kw.get('prior'), kw.get('gravity'))
        if priors is not None and priors.gravity is not None:
            gravity = tuple(a[0] for a in priors.gravity)
        if priors is not None and priors.pose is not None:
            prior = tuple(a[0] for a in priors.pose)
        return EpochFactors(epoch.stamp, d0, sw, gravity, prior)

    # ------------------------------------------------------------------ the window
    def start(self, epoch, kw: dict, result) -> None:
        """
        Start the window over at an epoch from its own fit (the twin too, if left open).

        The previous hypotheses are dropped: this is called when the window could not take
        the epoch (no window yet, a gap, odometry missing or stale).
        """
        c = self.config
        had = bool(self.hypotheses)
        have = [r for r in ('host', 'tracked') if len(self.odometry[r])]
        if len(have) < 2:
            missing = ' and '.join(sorted({'host', 'tracked'} - set(have)))
            self.state = f'epoch: no odometry of {missing}'
            self.hypotheses = []
            return
        stale = [r for r in ('host', 'tracked')
                 if self.odometry[r].pose_at(epoch.stamp) is None]
        if stale:
            # A window started here could not take the next epoch either: the odometry
            # must cover both ends of a step.
            ages = ', '.join(
                f'{r} {(epoch.stamp - self.odometry[r].newest_stamp()) * 1e-9:.1f} s'
                for r in stale)
            self.state = f'epoch: odometry stale (newest before the epoch: {ages})'
            self.hypotheses = []
            return
        used = np.isfinite(result.residuals)
        poses = [(result.position, result.rotation)]
        if result.ambiguous and result.alternatives:
            alt = result.alternatives[0]
            poses.append((alt['position'], alt['rotation']))
        self.hypotheses = []
        for pos, rot in poses:
            win = PoseWindow(self.layout.tags, self.layout.anchors, self.bias_sigma,
                             c.window_length, c.link_bias_walk, self.loss_scale)
            win.add(self.factors(epoch, kw, used, None), pos, rot)
            self.hypotheses.append(win)
        self.state = 'window: started' if not had else 'window: started over (odometry ' \
            'stale, a gap, or an epoch the window could not take)'
        self.restarts += had

    def reset(self) -> None:
        """Forget the odometry and the window (the ranges' clock went back: a new timeline)."""
        for buf in self.odometry.values():
            buf.clear()
        self.hypotheses = []
        self.state = 'window: waiting for odometry (the clock went back)'

    def update(self, epoch, kw: dict, steps) -> Optional[FusedEpoch]:
        """
        Add an epoch to every hypothesis, solve them, weigh the twin; return the result.

        None where the odometry's step disagrees with the ranges (_odometry_agrees): the epoch
        is then taken back out, for the Tracker to solve alone and start the window over.
        """
        c = self.config
        host, tracked = steps
        used = np.isfinite(epoch.ranges)
        prev = self.hypotheses[0].epochs[-1].stamp
        first = self.factors(epoch, kw, used, prev)
        first.host, first.tracked = host, tracked
        # Made once; each hypothesis gets its own copy, made before any is solved: its gate
        # and its prior check take ranges and the prior out of it.
        factors = [first] + [replace(first) for _ in self.hypotheses[1:]]
        outs, starts = [], []
        for win, f in zip(self.hypotheses, factors):
            win.add(f)
            starts.append(_start_of(win, f))
            outs.append(self._solve(win, f, starts[-1]))
        # A prior or gravity that fits no hypothesis is a faulty message (as a faulty range
        # is): every hypothesis takes the epoch again without it, from where it started.
        unfit = [name for name, fits in (('prior', self._prior_fits),
                                         ('gravity', self._gravity_fits))
                 if getattr(first, name) is not None and not any(
                     getattr(f, name) is None or fits(win, f)
                     for win, f in zip(self.hypotheses, factors))]
        if unfit:
            for k, (win, f) in enumerate(zip(self.hypotheses, factors)):
                for name in unfit:
                    setattr(f, name, None)
                _restart(win, f, starts[k])
                outs[k] = self._solve(win, f, starts[k])
            self.dropped.update(f'{name}_inconsistent' for name in unfit)
        if not any(self._odometry_agrees(win) for win in self.hypotheses):
            self.drop_newest()
            self.odometry_rejected += 1
            return None
        if len(self.hypotheses) == 2 and not self._apart(*self.hypotheses):
            # Both starts have run into one minimum: there is no second hypothesis left.
            keep = int(self.hypotheses[1].total_cost() < self.hypotheses[0].total_cost())
            self.hypotheses, outs = [self.hypotheses[keep]], [outs[keep]]
            self.merged += 1
        if len(self.hypotheses) == 1 and self.has_twin:
            self._reopen_twin(outs)
        # The twin's evidence: total costs (twice the negative log-likelihood, up to a shared
        # constant); the lower one leads, a decisive difference drops the other.
        costs = [w.total_cost() for w in self.hypotheses]
        order = np.argsort(costs)
        self.hypotheses = [self.hypotheses[i] for i in order]
        outs = [outs[i] for i in order]
        costs = [costs[i] for i in order]
        if len(costs) > 1 and costs[1] - costs[0] > MIRROR_CHI2:
            self.hypotheses, outs, costs = self.hypotheses[:1], outs[:1], costs[:1]
        best = self.hypotheses[0]
        # The newest pose's marginal is the same before and after the oldest epoch is folded
        # in (an exact Schur complement): taken from the solve's own information.
        cov = best.newest_covariance()
        alternatives = []
        if len(self.hypotheses) > 1:
            twin = self.hypotheses[1]
            alternatives = [{'position': twin.t[-1].copy(), 'rotation': twin.c[-1].copy(),
                             'cost': costs[1]}]
            cov = _mixture(best, twin, costs, cov)
        elif self.has_twin:
            alternatives = self._mirror_in_reach(best, cov)
        residuals = best.newest_residuals()
        for win in self.hypotheses:
            if len(win) > c.window_length:
                win.marginalize_oldest()
        self.state = f'window: {len(best)} epochs' + (', twin open' if len(
            self.hypotheses) > 1 else ', near the mirror plane' if alternatives else '')
        integrity, gated = outs[0]
        return FusedEpoch(best.t[-1].copy(), best.c[-1].copy(), cov, residuals, costs[0],
                          best.iterations, bool(alternatives), alternatives, integrity, gated)

    def _side_evidence(self, win: PoseWindow, cov: np.ndarray) -> float:
        """
        Return (h / sigma_h)^2 of the newest position's height h above the anchors' plane.

        Below MIRROR_CHI2 the published position does not establish which side of the plane
        the robot is on, at the level that rules a twin out.
        """
        normal, centroid = self.layout.anchor_plane()
        h = float(normal @ (win.t[-1] - centroid))
        var = float(normal @ cov[:3, :3] @ normal)
        return h * h / var if var > 0.0 else math.inf

    def _fits(self, z: np.ndarray, noise: np.ndarray, h: np.ndarray, win: PoseWindow) -> bool:
        """
        Return whether a factor's residual z at the solution fits (chi-square, len(z) dof).

        In a linear Gaussian model the residual of a factor z = y - H x (noise covariance
        `noise`, H its Jacobian on the newest pose) at the solution has the covariance noise -
        H P H^T (P the newest pose's covariance, the factor in it): z^T (that)^-1 z is tested
        at integrity_false_alarm. Where the factor is all the window knows of a direction
        (that covariance not positive) it cannot be tested, and fits.
        """
        cov = noise - h @ win.newest_covariance() @ h.T
        try:
            chol = np.linalg.cholesky(0.5 * (cov + cov.T))
        except np.linalg.LinAlgError:
            return True
        w = np.linalg.solve(chol, z)
        return float(w @ w) <= chi2_limit(self.config.integrity_false_alarm, len(z))

    def _prior_fits(self, win: PoseWindow, f: EpochFactors) -> bool:
        """
        Return whether the newest epoch's pose prior fits the solved window (_fits).

        In the directions it informs (U, information diag(lam) there): z = U^T [t - t0,
        log(C C0^T)], noise diag(1 / lam), H = U^T. A flat array sees the relative height
        poorly, so a wrong altitude prior leaves the ranges' residuals as they were: only its
        own residual, against what the earlier epochs say through the odometry, shows it.
        """
        t0, c0, info = f.prior
        lam, vecs = np.linalg.eigh(info)
        keep = lam > 1e-12 * max(float(lam[-1]), 1e-300)
        if not keep.any():
            return True
        u, lam = vecs[:, keep], lam[keep]
        z = u.T @ np.concatenate([win.t[-1] - t0, geometry.so3_log(win.c[-1] @ c0.T)])
        return self._fits(z, np.diag(1.0 / lam), u.T, win)

    def _gravity_fits(self, win: PoseWindow, f: EpochFactors) -> bool:
        """
        Return whether the newest epoch's gravity fits the solved window (_fits).

        The factor's residual C u_B - u_G (sigma per tangent axis), in a basis B (3, 2) of
        the plane normal to C u_B: z = B^T (C u_B - u_G), noise sigma^2 I, H = B^T [0, -[C
        u_B]x] (a left turn dtheta moves C u_B by dtheta x C u_B). One IMU orientation a few
        degrees off, believed at its 1 deg, would pull the track's roll and pitch.
        """
        up_g, up_b, inv_sigma = f.gravity
        v = win.c[-1] @ up_b
        basis = np.linalg.svd(v[None])[2][1:].T          # (3, 2), orthonormal, normal to v
        h = np.zeros((2, 6))
        h[:, 3:] = -basis.T @ geometry.skew(v)
        return self._fits(basis.T @ (v - up_g), np.eye(2) / inv_sigma ** 2, h, win)

    def _odometry_agrees(self, win: PoseWindow) -> bool:
        """
        Return whether the newest odometry step fits the solved window (a chi-square test).

        The step's residual at the solution, e^T W e with W its information, against the
        chi-square(6) quantile at integrity_false_alarm: one faulty odometry message (a jump,
        a wrong stamp) fails it, as one faulty range fails the ranges' test.
        """
        if len(win) < 2:
            return True
        e = win.epochs[-1]
        t_pred, c_pred = predict(win.t[-2], win.c[-2], e.host, e.tracked)
        err = np.concatenate([win.t[-1] - t_pred, geometry.so3_log(win.c[-1] @ c_pred.T)])
        chi2 = float(err @ win.odometry_information(len(win) - 1) @ err)
        return chi2 <= chi2_limit(self.config.integrity_false_alarm, 6)

    @staticmethod
    def _apart(a: PoseWindow, b: PoseWindow, cov: Optional[np.ndarray] = None) -> bool:
        """Return whether two hypotheses' newest poses are distinct: over 1 sigma apart."""
        cov = a.newest_covariance() if cov is None else cov
        off = np.concatenate([b.t[-1] - a.t[-1], geometry.so3_log(b.c[-1] @ a.c[-1].T)])
        try:
            return float(off @ np.linalg.solve(cov, off)) > 1.0
        except np.linalg.LinAlgError:
            return False

    def _reopen_twin(self, outs: list) -> None:
        """
        Look for the twin again while the one hypothesis left is near the anchors' plane.

        Near the plane a track and its mirror image nearly coincide, so the estimate may cross
        to the other side, or the truth may, and the twin ruled out long ago is a question
        again. The hypothesis is solved once more from its mirror image (_mirrored); a minimum
        distinct from the first (more than 1 sigma apart) and within MIRROR_CHI2 of its total
        cost becomes the second hypothesis. The search runs while the pose's height above the
        plane is within 2 sqrt(MIRROR_CHI2) of its sigma (twice the height that flags it):
        farther out the twin cannot have come within reach since the last epoch, and the
        extra solve is saved.
        """
        best = self.hypotheses[0]
        cov = best.newest_covariance()
        if self._side_evidence(best, cov) >= 4.0 * MIRROR_CHI2:
            return
        alt = self._mirrored(best)
        f = replace(alt.epochs[-1])
        alt.epochs[-1] = f
        out = self._solve(alt, f, _start_of(alt, f))
        if self._apart(best, alt, cov) and alt.total_cost() - best.total_cost() <= MIRROR_CHI2:
            self.hypotheses.append(alt)
            outs.append(out)
            self.reopened += 1

    def _mirrored(self, win: PoseWindow) -> PoseWindow:
        """
        Return a copy of a hypothesis mirrored through the anchors' plane.

        With flat tags the whole track is mirrored: every pose, and the marginal prior moved
        with it (its information and linear term through the mirror's Jacobian), as if the
        epochs that left the window had seen the mirror image alike. That holds for their
        ranges (an exact twin) and for level motion, so the reopened twin is judged again on
        the evidence from here on. Otherwise only the newest pose starts from its image.
        """
        alt = win.copy()
        if not self.layout.checked_tags_coplanar():
            pos, rot = mirror_pose(self.layout, win.t[-1], win.c[-1])
            alt.t[-1], alt.c[-1] = pos[0], rot[0]
            return alt
        alt.t, alt.c = (np.ascontiguousarray(a) for a in mirror_pose(self.layout, win.t, win.c))
        if alt.marg_at is not None:
            tm, cm = alt.marg_at
            jac = flat_mirror_jacobian(self.layout, cm)
            pos, rot = mirror_pose(self.layout, tm, cm)
            alt.marg_at = (pos[0], rot[0])
            full = np.eye(len(alt.marg_info))
            full[:6, :6] = np.linalg.inv(jac)
            alt.marg_info = full.T @ alt.marg_info @ full
            alt.marg_grad = full.T @ alt.marg_grad
        return alt

    def _mirror_in_reach(self, best: PoseWindow, cov: np.ndarray) -> list:
        """
        Return the newest pose's mirror image as an alternative when its covariance reaches it.

        Once one hypothesis is left, the mirrored track is ruled out; but a pose estimated
        close to the anchors' plane may still sit on the wrong side of it. Where its height
        above the plane is within sqrt(MIRROR_CHI2) of its own sigma, the published
        covariance does not establish the side, and the pose is flagged ambiguous.
        """
        if self._side_evidence(best, cov) >= MIRROR_CHI2:
            return []
        pos, rot = mirror_pose(self.layout, best.t[-1], best.c[-1])
        return [{'position': pos[0], 'rotation': rot[0], 'cost': math.nan}]

    def _solve(self, win: PoseWindow, f: EpochFactors, start: tuple):
        """
        Solve a hypothesis with its new epoch and check it; without its pose prior if need be.

        An epoch that fails the integrity test with a pose prior and passes without it had a
        faulty prior (a single bad message, as a faulty range is): the prior is dropped for
        that epoch and counted. start: where the solve starts (_start_of).
        """
        integrity, gated = self._solve_checked(win, f)
        if integrity == 'failed' and f.prior is not None:
            # Again from where this epoch's solve started, not where the prior pulled it.
            f.prior = None
            _restart(win, f, start)
            integrity, gated = self._solve_checked(win, f)
            if integrity != 'failed':
                self.dropped['prior_inconsistent'] += 1
        return integrity, gated

    def _solve_checked(self, win: PoseWindow, f: EpochFactors):
        """
        Solve a hypothesis with its new epoch; gate and check that epoch (RAIM).

        Ranges beyond gate_sigma in the window's fit are dropped one at a time, the worst
        first, re-solving after each (as the epoch fit's gate: one gross range must not make
        good ones look bad and go with it). The epoch's squared residuals are then tested
        against the chi-square quantile of its spare ranges at integrity_false_alarm, and a
        failure excludes the worst range once. Returns (integrity, gated ranges).
        """
        c = self.config
        need = 6 + c.min_redundancy
        win.solve()
        gated = []
        while int(np.count_nonzero(f.sw)) > need:
            z = np.abs(win.newest_residuals()) * f.sw
            z = np.where(np.isfinite(z), z, -1.0)
            i, j = np.unravel_index(int(np.argmax(z)), z.shape)
            if not z[i, j] > c.gate_sigma:
                break
            gated.append((int(i), int(j)))
            self._drop(f, i, j)
            win.solve()
        spare = int(np.count_nonzero(f.sw)) - 6
        if spare < 1:
            return 'unchecked', gated
        for excluded in range(2):
            z = np.abs(win.newest_residuals()) * f.sw
            z2 = np.where(np.isfinite(z), z * z, 0.0)
            if float(z2.sum()) <= chi2_limit(c.integrity_false_alarm, spare - excluded):
                return ('ok' if excluded == 0 else 'excluded'), gated
            if excluded or spare < 2:
                break
            i, j = np.unravel_index(int(np.argmax(z2)), z2.shape)
            gated.append((int(i), int(j)))
            self._drop(f, i, j)
            win.solve()
        return 'failed', gated

    @staticmethod
    def _drop(f: EpochFactors, i: int, j: int) -> None:
        """Take range (i, j) out of an epoch's factors (new arrays: hypotheses share none)."""
        f.sw = f.sw.copy()
        f.d0 = f.d0.copy()
        f.sw[i, j] = 0.0
        f.d0[i, j] = 0.0

    def drop_newest(self) -> None:
        """Take the newest epoch back out of every hypothesis (it failed the integrity test)."""
        for win in self.hypotheses:
            win.drop_newest()

    def learned_biases(self):
        """Return (bias (m, n), std (m, n)) of the leading hypothesis, or None."""
        if not self.hypotheses or len(self.hypotheses[0]) < 2:
            return None
        win = self.hypotheses[0]
        return win.b.reshape(win.m, win.n).copy(), win.bias_sigma()


def _start_of(win: PoseWindow, f: EpochFactors) -> tuple:
    """Return where a hypothesis's solve of its new epoch f starts: its state and f's ranges."""
    return win.t.copy(), win.c.copy(), win.b.copy(), f.sw, f.d0


def _restart(win: PoseWindow, f: EpochFactors, start: tuple) -> None:
    """Put a hypothesis and its new epoch's ranges back where its solve started (_start_of)."""
    win.t, win.c, win.b = (a.copy() for a in start[:3])
    f.sw, f.d0 = start[3:]


def _mixture(best: PoseWindow, twin: PoseWindow, costs, cov_best) -> np.ndarray:
    """
    Return the two hypotheses' mixture covariance about the best's newest pose.

    Weights exp(-cost / 2) (normalised); the twin's offset from the best (position, left
    rotation) enters as w off off^T beside each hypothesis's own covariance.
    """
    w_twin = 1.0 / (1.0 + math.exp(0.5 * (costs[1] - costs[0])))
    off = np.concatenate([twin.t[-1] - best.t[-1],
                          geometry.so3_log(twin.c[-1] @ best.c[-1].T)])
    cov = (1.0 - w_twin) * cov_best + w_twin * (twin.newest_covariance() + np.outer(off, off))
    return 0.5 * (cov + cov.T)
