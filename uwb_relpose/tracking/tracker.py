"""
Epoch-by-epoch pose tracking: the estimator node's logic without ROS (pure).

The estimator node feeds a Tracker from its subscriptions; the offline evaluator feeds the same
Tracker from CSV files, so a recorded session gives the same poses offline as live.
"""

from collections import Counter, deque
from dataclasses import dataclass, field, replace
from functools import cache, partial
import math
from typing import Callable, Optional, Sequence

import numpy as np

from uwb_relpose.core import geometry
from uwb_relpose.core.layout import Layout
from uwb_relpose.core.solver import (anchors_nearly_coplanar, estimate_pose,
                                     layout_twin_exact, PoseResult)
from uwb_relpose.core.stats import chi2_limit, chi2_median, RunningMedian
from uwb_relpose.tracking.calibration import LinkCalibration
from uwb_relpose.tracking.config import FUSIONS, LOSSES, TrackerConfig  # noqa: F401 (public)
from uwb_relpose.tracking.epoch import Epoch, RangeBuffer
from uwb_relpose.tracking.fusion import Fusion
from uwb_relpose.tracking.integrity import undetected_fault, worst_range
from uwb_relpose.tracking.odometry import MAX_POSITION

STANDARD_GRAVITY = 9.80665      # m/s^2 (CGPM 1901): what an accelerometer at rest reads
# A prior claiming a standard deviation below a micrometre (or microradian) in any direction
# is no measurement a robot has: refused, so that one such message cannot pin a pose.
MIN_PRIOR_VARIANCE = 1e-12
# An epoch's gravity is each robot's newest direction, unless, of its last three within
# imu_timeout, the one nearest the other two (their medoid) is nearer by over gravity_sigma:
# one poisoned IMU sample (an orientation glitch) is never the one used, and a smooth stream
# (a low-pass, a steady orientation) gives its newest, as before, without lag.
GRAVITY_VOTES = 3


def _norm(v: np.ndarray) -> float:
    """Return |v| of a finite vector without overflow (inf only where |v| itself is)."""
    scale = float(np.abs(v).max())
    if scale == 0.0:
        return 0.0
    with np.errstate(over='ignore'):
        return scale * float(np.linalg.norm(v / scale))


@dataclass
class TrackOutput:
    """What one solve produced: a result to publish, or the reason why not."""

    stamp: int                          # ns, the epoch's stamp
    result: Optional[PoseResult]        # None when nothing could be solved
    publish: bool                       # True if the pose is fit to publish
    reason: str = ''                    # why not, when publish is False
    epoch: Optional[Epoch] = field(default=None, repr=False)
    twin_unresolved: float = float('nan')   # s the mirror twin has been open (NaN: ruled out)
    # Tracker.protection of this pose, computed when first asked (a pose not asked pays
    # nothing); None when nothing was published.
    protection: Optional[Callable[[], tuple]] = field(default=None, repr=False, compare=False)

    @property
    def undetected_fault_nees(self) -> float:
        """NEES of the worst single-range fault the test would miss (NaN: not published)."""
        return self.protection()[0] if self.protection is not None else float('nan')


@dataclass
class SolveRequest:
    """One epoch ready for estimate_pose: its arguments and what finish() needs besides."""

    epoch: Epoch
    kw: dict                            # estimate_pose keywords shared with the gate re-solve
    need: int                           # fewest ranges the DOF needs
    initial: Optional[tuple] = None     # warm start (position, rotation), None: uninformed
    carry_resolution: bool = False

    @property
    def arguments(self) -> dict:
        """Return estimate_pose's arguments for this epoch (all but the layout)."""
        return dict(ranges=self.epoch.ranges, sigma=self.epoch.sigma, initial=self.initial,
                    carry_resolution=self.carry_resolution, **self.kw)


class Tracker:
    """Range intake, epoch assembly, warm-started solving and the publish decision."""

    def __init__(self, layout: Layout, config: Optional[TrackerConfig] = None,
                 calibration: Optional[LinkCalibration] = None):
        self.layout = layout
        self.config = config or TrackerConfig()
        self.config.validate()
        self.warnings = layout.check(self.config.dof)
        if self.config.half_space != 'auto' and not anchors_nearly_coplanar(layout):
            raise ValueError(f'half_space: {self.config.half_space!r} needs (near-)coplanar '
                             'anchors, whose mirror twin it rules out; these anchors span 3-D: '
                             "use 'auto'")
        c = self.config
        self.buffer = RangeBuffer(layout, c.range_sigma, c.max_range_age, c.max_future,
                                  c.clock_reset, calibration)
        self.last = None          # (stamp ns, position, rotation) of the last published pose
        self.stats = Counter()
        self.skips = Counter()
        self.last_result: Optional[PoseResult] = None
        self.last_skip = ''
        self._ups = {}             # robot -> its last GRAVITY_VOTES (stamp ns, unit up)
        self.prior = None          # (stamp ns, position, rotation, covariance)
        self.gated = Counter()     # link id -> ranges dropped by the residual gate
        self.excluded = Counter()  # link id -> ranges excluded by the integrity test
        self.last_integrity = ''   # the last solve's integrity verdict
        self._last_protection = None   # the last published pose's TrackOutput.protection
        self.rejected_inputs = Counter()   # imu_* / prior_* rejections
        self.last_priors = ''      # which priors the last solve used
        self._scale_samples = RunningMedian(self.config.adaptive_sigma_window)
        self.sigma_scale = 1.0     # factor applied to every range sigma (adaptive_sigma_*)
        # Per-link std of the bias left in the ranges: the calibration's standard error where
        # a link was calibrated, else the configured link_bias_sigma.
        self.bias_sigma = np.full((layout.m, layout.n), self.config.link_bias_sigma)
        if calibration is not None and calibration.bias_stderr is not None:
            se = np.asarray(calibration.bias_stderr, float)
            self.bias_sigma = np.where(np.isfinite(se), se, self.bias_sigma)
        self.calibration = calibration
        # The window estimates the full pose: a 4-DOF tracker runs per epoch (and says so).
        self.fusion = Fusion(layout, c, self.bias_sigma) if c.fusion == 'window' and \
            c.dof == 6 else None
        self.has_twin = layout.checked_coplanar()
        self.twin_resolved = False         # the tracked pose's mirror twin was ruled out
        self.twin_unresolved_since = None  # ns stamp since when it is not (None: resolved)
        self._lowpass = {}         # robot -> low-passed linear_acceleration (add_imu)
        self._clock_resets = 0     # the range buffer's clock resets the fusion has seen

    def add_imu(self, robot: str, stamp: int, orientation_xyzw: Optional[Sequence[float]] = None,
                acceleration: Optional[Sequence[float]] = None):
        """
        Store a robot's up direction from an Imu; return None or a reason.

        orientation_xyzw: the Imu's orientation when it has one (orientation_covariance[0] >= 0
        on the wire); else acceleration, the specific force, low-passed with gain imu_lowpass
        (at rest an accelerometer reads +g along up). The IMU frame is the robot frame. Every
        check runs before the sample touches any state: a rejected sample leaves the low-pass
        and the stored gravity as they were.
        """
        if robot not in ('host', 'tracked'):
            reason = 'imu_unknown_robot'
        elif stamp == 0:
            reason = 'imu_unset_stamp'
        elif orientation_xyzw is not None:
            try:
                rot = geometry.quaternion_to_rotation(np.asarray(orientation_xyzw, float))
            except ValueError:
                reason = 'imu_bad_orientation'
            else:
                return self.add_gravity(robot, rot[2, :], stamp)       # R^T e_z
        else:
            up = np.asarray(acceleration, float)
            if up.shape != (3,) or not np.all(np.isfinite(up)):
                reason = 'imu_nan'
            elif abs(_norm(up) - STANDARD_GRAVITY) > \
                    self.config.imu_max_acceleration_error * STANDARD_GRAVITY:
                reason = 'imu_not_gravity'
            else:
                prev = self._lowpass.get(robot)
                k = self.config.imu_lowpass
                up = up if prev is None else (1.0 - k) * prev + k * up
                self._lowpass[robot] = up
                return self.add_gravity(robot, up, stamp)
        self.rejected_inputs[reason] += 1
        return reason

    def add_gravity(self, robot: str, up, stamp: int):
        """Store a robot's measured up direction (in its own frame); return None or a reason."""
        up = np.asarray(up, float)
        norm = float(np.linalg.norm(up)) if up.shape == (3,) else float('nan')
        if robot not in ('host', 'tracked'):
            reason = 'imu_unknown_robot'
        elif not np.isfinite(norm):
            reason = 'imu_nan'
        elif norm < 1e-6:
            reason = 'imu_zero_norm'
        else:
            self._ups.setdefault(robot, deque(maxlen=GRAVITY_VOTES)).append(
                (int(stamp), up / norm))
            return None
        self.rejected_inputs[reason] += 1
        return reason

    def add_prior(self, position, rotation, covariance, stamp: int):
        """Store a pose prior (covariance in wire ordering); return None or a reason."""
        cov = np.asarray(covariance, float).reshape(6, 6)
        pos = np.asarray(position, float)
        rot = np.asarray(rotation, float)
        with np.errstate(over='ignore', invalid='ignore'):
            sym = 0.5 * (cov + cov.T)
        if not (np.all(np.isfinite(cov)) and np.all(np.isfinite(pos))
                and np.all(np.isfinite(rot))):
            reason = 'prior_nan'
        elif np.abs(pos).max() > MAX_POSITION:
            reason = 'prior_out_of_range'
        elif not np.all(np.isfinite(sym)) or np.abs(sym).max() > 1e30:
            # Beyond 1e30 the eigen-solver overflows; 1e9 already means "unknown".
            reason = 'prior_bad_covariance'
        elif (low := float(np.linalg.eigvalsh(sym).min())) <= 0.0:
            reason = 'prior_not_positive_definite'
        elif low < MIN_PRIOR_VARIANCE:
            reason = 'prior_bad_covariance'
        else:
            self.prior = (int(stamp), pos, rot, sym)
            return None
        self.rejected_inputs[reason] += 1
        return reason

    def _priors_for(self, stamp: int):
        """Return (prior, gravity) arguments fresh enough for an epoch at stamp."""
        c = self.config
        used = []
        gravity = None
        if 'host' in self._ups and 'tracked' in self._ups:
            fresh = {r: [u for t, u in self._ups[r] if abs(stamp - t) <= c.imu_timeout * 1e9]
                     for r in ('host', 'tracked')}
            if fresh['host'] and fresh['tracked']:
                # The newest, unless it is over gravity_sigma further from the other fresh
                # ones (of the last GRAVITY_VOTES) than their medoid.
                uh, ut = (np.array(u)[geometry.medoid_direction(np.array(u), c.gravity_sigma)]
                          for u in fresh.values())
                gravity = (uh, ut, c.gravity_sigma)
                used.append('gravity')
            else:
                self.stats['gravity_stale'] += 1
        prior = None
        if self.prior is not None:
            tp, pos, rot, cov = self.prior
            if abs(stamp - tp) <= c.prior_timeout * 1e9:
                prior = (pos, rot, cov)
                used.append('prior')
            else:
                self.stats['prior_stale'] += 1
        self.last_priors = '+'.join(used) or 'none'
        return prior, gravity

    def add_odometry(self, robot: str, stamp: int, position, orientation_xyzw,
                     now: Optional[int] = None, covariance=None):
        """
        Store a robot's odometry pose (its body in its own odometry frame); None or why.

        now: the node's clock (ns; None offline): a pose stamped more than max_future ahead
        of it is refused, as a range would be. covariance: the message's (6, 6) pose
        covariance, read where odom_covariance is 'message'.
        """
        if self.fusion is None:
            self.stats['odometry_unused'] += 1          # fusion 'epoch' does not use it
            return None
        if stamp != 0 and now is not None and stamp > now + self.config.max_future * 1e9:
            reason = 'odom_future_stamp'
        else:
            buf = self.fusion.odometry.get(robot)
            taken_back = buf.retracted if buf is not None else 0
            reason = self.fusion.add_odometry(robot, stamp, position, orientation_xyzw,
                                              covariance)
            if buf is not None and buf.retracted != taken_back:
                self.rejected_inputs['odom_jump'] += 1   # the sample before it, taken back
        if reason is not None:
            self.rejected_inputs[reason] += 1
        return reason

    @property
    def gravity(self) -> dict:
        """Return each robot's newest accepted gravity: robot -> (stamp ns, unit up vector)."""
        return {robot: ups[-1] for robot, ups in self._ups.items()}

    @property
    def fusion_state(self) -> str:
        """Return what the fusion does now ('epoch', 'window: 10 epochs', ...)."""
        if self.fusion is None:
            return 'epoch' if self.config.fusion == 'epoch' else 'epoch (the window needs dof 6)'
        return self.fusion.state

    def add_range(self, frame_id: str, value: float, variance: float, min_range: float,
                  max_range: float, stamp: int, now: Optional[int]):
        """Store one range (stamps in ns; now None offline); return None or the reason."""
        return self.buffer.add(frame_id, value, variance, min_range, max_range, stamp, now)

    def add_range_all_pairs(self, frame_id: str, value: float, variance: float,
                            min_range: float, max_range: float, stamp: int,
                            now: Optional[int]):
        """
        Add a range under the all_pairs epoch policy; return (reason, solved outputs).

        An epoch is solved as soon as every pair has a new range, or, when two ranges show
        the next cycle before that (a pair measured again, or a newer stamp after a burst of
        ranges with one stamp: a message was lost, or the node started within a burst), or
        when a range would make the epoch's oldest one stale (a cycle longer than
        max_range_age that the epoch did not open at its start), just before the new cycle's
        first range, so one lost message does not leave every later epoch straddling two
        cycles. The first range that looks like a new cycle is held (RangeBuffer.hold): a
        driver re-sending one range stamped now must not cut the epoch short. Only an
        accepted range can do any of this: it is checked first.
        """
        outputs = []
        buf = self.buffer
        buf.observe_clock(now)
        reason, ij = buf.check(frame_id, value, variance, min_range, max_range, stamp, now)
        if reason is None and buf.any_fresh():
            new_cycle = buf.starts_new_cycle(ij, stamp) or buf.starts_new_burst(stamp)
            if buf.outlives_epoch(stamp) or (new_cycle and buf.holds()):
                outputs.append(self.solve(None, fresh_only=True))
                self.stats['incomplete_epochs'] += 1
                buf.release()                 # the held range opens the next epoch
            elif new_cycle:
                buf.hold(ij, value, variance, stamp)
                return None, outputs
        reason = buf.commit(reason, ij, value, variance, stamp)
        if reason is None and buf.complete():
            buf.release()                     # a repeat within the cycle: dropped
            outputs.append(self.solve(None))
        return reason, outputs

    def complete(self) -> bool:
        """Return True when every pair has a new range (the all_pairs epoch trigger)."""
        return self.buffer.complete()

    def _skip(self, stamp: int, why: str, res: Optional[PoseResult] = None,
              epoch: Optional[Epoch] = None) -> TrackOutput:
        self.skips[why] += 1
        self.last_skip = why
        return TrackOutput(stamp, res, False, why, epoch)

    def solve(self, now: Optional[int] = None, fresh_only: bool = False) -> TrackOutput:
        """
        Solve the current epoch (ranges younger than max_range_age vs now or the newest).

        fresh_only: only this cycle's ranges (an epoch cut short by a lost message), so the
        pose is not a blend of two cycles.
        """
        request = self.prepare(now, fresh_only)
        if isinstance(request, TrackOutput):
            return request
        try:
            result = estimate_pose(self.layout, **request.arguments)
        except ValueError:                    # defensive: the buffer only passes valid data
            result = None
        return self.finish(request, result)

    def prepare(self, now: Optional[int] = None, fresh_only: bool = False):
        """
        Take the current epoch and return its SolveRequest, or a TrackOutput saying why not.

        The request holds estimate_pose's arguments, so a caller may solve many trackers'
        requests together (uwb_relpose.tracking.batch) and hand each result back to finish().
        """
        c = self.config
        if now is not None and not self.buffer.any_fresh():
            # A timer tick with nothing new: solving again would republish the same pose with
            # the same stamp, so there is nothing to do (and nothing to count as skipped).
            return TrackOutput(self.buffer.newest_stamp() or 0, None, False, 'no_new_ranges')
        epoch = self.buffer.take(now, fresh_only)
        need = (6 if c.dof == 6 else 4) + c.min_redundancy
        if epoch.used < need:
            return self._skip(epoch.stamp, 'too_few_fresh_ranges', epoch=epoch)
        initial = None
        if self.last is not None and 0 <= epoch.stamp - self.last[0] <= \
                c.warm_start_timeout * 1e9:
            initial = (self.last[1], self.last[2])
        else:
            self.stats['uninformed_starts'] += 1
            # A lost track (a gap, a restarted clock) knows nothing of its twin any more.
            self.twin_resolved = False
            self.twin_unresolved_since = None
        if self.sigma_scale != 1.0:
            epoch.sigma = epoch.sigma * self.sigma_scale
        prior, gravity = self._priors_for(epoch.stamp)
        kw = {'dof': c.dof, 'loss': c.loss, 'loss_scale': c.loss_scale, 'prior': prior,
              'gravity': gravity, 'half_space': c.half_space,
              'link_bias_sigma': self.bias_sigma,
              'unobservable_variance': c.unobservable_variance if c.publish_unobservable
              else None}
        if c.dof == 4:
            # 4-DOF takes roll and pitch as known: from the gravity directions when fresh
            # (the rotation taking the tracked robot's up onto the host's, the yaw turning
            # about the host's up), else level; their error is carried into the covariance.
            kw['gravity'] = None
            if gravity is not None:
                kw.update(tilt=geometry.align_vectors(gravity[1], gravity[0]), up=gravity[0],
                          tilt_sigma=c.gravity_sigma)
            else:
                kw['tilt_sigma'] = c.level_sigma
        if self.fusion is not None:
            if self.buffer.clock_resets != self._clock_resets:
                self._clock_resets = self.buffer.clock_resets
                self.fusion.reset()               # a new timeline: the odometry's too
            steps = self.fusion.increments(epoch.stamp)
            if steps is not None:
                out = self._fused_output(epoch, kw, steps)
                if out is not None:
                    return out
        return SolveRequest(epoch, kw, need, initial,
                            initial is not None and self.twin_resolved)

    def finish(self, request: 'SolveRequest', result: Optional[PoseResult]) -> TrackOutput:
        """
        Gate the request's result, decide whether to publish it and update the track.

        result: estimate_pose's answer to request.arguments, or None if it refused them.
        """
        c = self.config
        epoch = request.epoch
        if result is None:
            return self._skip(epoch.stamp, 'solver_input_error', epoch=epoch)
        try:
            res = self._gate(epoch, result, request.kw, request.need, request.carry_resolution)
        except ValueError:                    # defensive: the buffer only passes valid data
            return self._skip(epoch.stamp, 'solver_input_error', epoch=epoch)
        self.stats['solves'] += 1
        self.last_result = res
        if not res.converged:
            return self._without_prior(request) or \
                self._skip(epoch.stamp, 'not_converged', res, epoch)
        # The noise scale learns from every converged fit, published or not: an epoch held
        # back by the integrity test because the stated noise is too low must still teach it.
        self._update_sigma_scale(res, epoch, c.dof)
        res, integrity = self._integrity(epoch, res, request.kw, request.carry_resolution)
        self.last_integrity = integrity
        if integrity == 'failed':
            return self._without_prior(request) or \
                self._skip(epoch.stamp, 'integrity_failed', res, epoch)
        if res.covariance is None:
            return self._skip(epoch.stamp, 'unobservable', res, epoch)
        if res.residual_rms > c.max_residual_rms:
            return self._without_prior(request) or \
                self._skip(epoch.stamp, 'residual_too_large', res, epoch)
        if self.fusion is not None:
            self.fusion.start(epoch, request.kw, res)
        if res.unobservable:
            self.stats['unobservable_published'] += 1
        return self._publish(epoch, res, epoch.sigma ** 2 + self.bias_sigma ** 2)

    def _publish(self, epoch: Epoch, res: PoseResult, test_var: np.ndarray) -> TrackOutput:
        """
        Count a pose as published, make it the track's last, and return it.

        test_var: each range's error variance in the integrity test (for its protection).
        """
        if res.ambiguous:
            self.stats['ambiguous'] += 1
        self.stats['published'] += 1
        self.last = (epoch.stamp, res.position, res.rotation)
        self._update_twin(res, epoch.stamp)
        open_ = self.has_twin and not self.twin_resolved
        self._last_protection = cache(partial(self.protection, epoch, res, test_var))
        return TrackOutput(epoch.stamp, res, True, '', epoch,
                           self.twin_unresolved_seconds(epoch.stamp) if open_ else float('nan'),
                           self._last_protection)

    @property
    def last_protection(self) -> tuple:
        """Return protection() of the last published pose, (NaN, '') before any."""
        return (math.nan, '') if self._last_protection is None else self._last_protection()

    def protection(self, epoch: Epoch, res: PoseResult, test_var: np.ndarray):
        """
        Return (NEES, link) of the worst single-range fault the integrity test would miss.

        Baarda's external reliability (integrity.undetected_fault): above
        integrity.NEES_3SIGMA the pose is not protected against one faulty range, the
        geometry leaving the test blind to a fault that matters. inf with no spare range (no
        test); NaN without a bound, and for an ambiguous pose (flagged already: its
        covariance is the twins' mixture).
        """
        if res.ambiguous:
            return math.nan, ''
        nees, ij = undetected_fault(self.layout, res, epoch.sigma, test_var,
                                    6 if self.config.dof == 6 else 4,
                                    self.config.integrity_false_alarm)
        if ij is None:
            return nees, ''
        return nees, f'{self.layout.tag_ids[ij[0]]}:{self.layout.anchor_ids[ij[1]]}'

    def _without_prior(self, request: 'SolveRequest') -> Optional[TrackOutput]:
        """
        Solve a failed epoch again without its pose prior; its output if it then publishes.

        An epoch that fails with a prior and passes without it had a faulty prior (one bad
        message, as a faulty range is): the prior is left out of that epoch and counted
        ('prior_inconsistent'). None where there was no prior or the epoch fails anyway.
        """
        if request.kw.get('prior') is None:
            return None
        retry = replace(request, kw=dict(request.kw, prior=None))
        try:
            result = estimate_pose(self.layout, **retry.arguments)
        except ValueError:
            return None
        out = self.finish(retry, result)
        if not out.publish:
            self.skips[out.reason] -= 1           # the caller counts the epoch's one skip
            return None
        self.rejected_inputs['prior_inconsistent'] += 1
        self.last_priors = self.last_priors.replace('+prior', '').replace('prior', '') or 'none'
        return out

    def _fused_output(self, epoch: Epoch, kw: dict, steps) -> Optional[TrackOutput]:
        """
        Solve an epoch in the window (the odometry covers its step) and publish its pose.

        None where the odometry's step disagreed with the ranges, or the epoch failed the
        integrity test in the window: the epoch is to be solved alone (and the window starts
        over from it if it passes).
        """
        c = self.config
        dropped = Counter(self.fusion.dropped)
        try:
            fused = self.fusion.update(epoch, kw, steps)
        except (np.linalg.LinAlgError, ValueError, FloatingPointError) as exc:
            # A window that cannot be solved (a state no check caught) must not stay broken,
            # failing every later epoch: it starts over from this one, solved alone.
            self.fusion.hypotheses = []
            self.fusion.state = f'window: started over after {type(exc).__name__}: {exc}'
            self.stats['window_errors'] += 1
            return None
        self.rejected_inputs.update(self.fusion.dropped - dropped)   # priors it left out
        if fused is None:
            self.rejected_inputs['odom_inconsistent'] += 1
            return None
        for i, j in fused.gated:
            self.gated[f'{self.layout.tag_ids[i]}:{self.layout.anchor_ids[j]}'] += 1
        self.stats['solves'] += 1
        if fused.integrity == 'failed':
            # The window cannot take this epoch: a faulty range it could not exclude, or a
            # faulty odometry step it could not tell apart. Solved alone, the epoch is tested
            # again on its own ranges, and if it passes the window starts over from it.
            self.fusion.drop_newest()
            self.stats['window_integrity_failed'] += 1
            return None
        self.last_integrity = fused.integrity
        used = np.isfinite(fused.residuals)
        res = PoseResult(position=fused.position, rotation=fused.rotation,
                         covariance=fused.covariance, converged=True,
                         iterations=fused.iterations, cost=fused.cost,
                         residuals=fused.residuals, used_ranges=int(used.sum()), dof=6,
                         ambiguous=fused.ambiguous, alternatives=fused.alternatives,
                         resolution='' if fused.ambiguous or not self.has_twin else 'window',
                         crlb=fused.covariance, twin_exact=layout_twin_exact(self.layout))
        self.last_result = res
        # The noise scale from the window's residuals (the biases are estimated there).
        self._scale_from(fused.residuals, epoch.sigma / self.sigma_scale,
                         int(used.sum()) - 6, 0.0)
        if res.residual_rms > c.max_residual_rms:
            return self._skip(epoch.stamp, 'residual_too_large', res, epoch)
        self.stats['fused'] += 1
        # The window tests the epoch's residuals with its biases estimated: the noise alone.
        return self._publish(epoch, res, epoch.sigma ** 2)

    def learned_calibration(self) -> Optional[LinkCalibration]:
        """
        Return the link calibration the window has learnt (None before it has one).

        Bias: the calibration in use (if any) plus the window's estimate; its standard error:
        the window's marginal std; sigma: the calibration's, else the stated range_sigma
        scaled by the measured noise scale.
        """
        try:
            learned = None if self.fusion is None else self.fusion.learned_biases()
        except np.linalg.LinAlgError:            # a broken window: started over at the next epoch
            learned = None
        if learned is None:
            return None
        shape = (self.layout.m, self.layout.n)
        base = np.zeros(shape) if self.calibration is None else \
            np.asarray(self.calibration.bias, float)
        sigma = np.full(shape, self.config.range_sigma * self.sigma_scale)
        if self.calibration is not None:
            sigma = np.where(np.isfinite(self.calibration.sigma), self.calibration.sigma, sigma)
        return LinkCalibration(base + learned[0], sigma, bias_stderr=learned[1])

    def _update_twin(self, res: PoseResult, stamp: int) -> None:
        """Track whether the published pose's mirror twin is ruled out, and since when not."""
        if not self.has_twin:
            return
        self.twin_resolved = res.resolution in ('half_space', 'prior', 'data', 'continuity',
                                                'window')
        if self.twin_resolved:
            self.twin_unresolved_since = None
        elif self.twin_unresolved_since is None:
            self.twin_unresolved_since = stamp

    def twin_unresolved_seconds(self, stamp: Optional[int] = None) -> float:
        """Return how long (s, up to stamp or the last pose) the mirror twin is unresolved."""
        if self.twin_unresolved_since is None:
            return 0.0
        ref = stamp if stamp is not None else (self.last[0] if self.last else 0)
        return max(ref - self.twin_unresolved_since, 0) * 1e-9

    def _update_sigma_scale(self, res: PoseResult, epoch: Epoch, dof: int) -> None:
        """Track the ratio of real to stated range noise from an epoch's own fit."""
        free = res.used_ranges - (6 if dof == 6 else 4)
        # The residuals hold the noise and the part of the link biases the pose did not
        # absorb (about free/used of their energy): that part is in the covariance already
        # (the consider term), so it is taken out here instead of inflating sigma for it.
        self._scale_from(res.residuals, epoch.sigma / self.sigma_scale, free, 1.0)

    def _scale_from(self, residuals: np.ndarray, stated: np.ndarray, free: int,
                    bias_share: float) -> None:
        """
        Add one fit's evidence on the noise scale and update sigma_scale.

        Each epoch's sum of squared residuals in stated-sigma units over its chi-square
        median estimates the variance ratio; the median over the window ignores the epochs
        that outliers spoil. bias_share: how much of the link biases' energy (their consider
        std) is left in the residuals, per spare range (1: an epoch's own fit; 0: a fit that
        estimates them).
        """
        window = self.config.adaptive_sigma_window
        if window <= 0 or free < 1:
            return
        z = residuals / stated
        used = np.isfinite(z)
        bias = 0.0
        if bias_share:
            bu = (self.bias_sigma / stated)[used]
            bias = float(bu @ bu) * free / max(int(np.count_nonzero(used)), 1) * bias_share
        zu = z[~np.isnan(z)]                       # as a NaN-sum: an infinite residual counts
        self._scale_samples.append(max(float(zu @ zu) - bias, 0.0) / chi2_median(int(free)))
        if len(self._scale_samples) < min(10, window):
            return
        ratio = math.sqrt(self._scale_samples.median())
        self.sigma_scale = ratio if ratio > self.config.adaptive_sigma_threshold else 1.0

    def _integrity(self, epoch: Epoch, res: PoseResult, kw: dict, carry: bool):
        """
        Test the fit for a faulty range (RAIM); return (result, 'ok' | 'excluded' | 'failed').

        The global test: the squared residuals, each over its range's total error variance
        (noise plus the link bias left in it), against the chi-square quantile of the
        redundancy at integrity_false_alarm. A fit that fails it has its range with the
        largest standardised residual w = r / (sigma sqrt(1 - h)) excluded (Baarda's data
        snooping: h is the range's leverage, J P J^T W, so a range the pose absorbs is not
        missed) and is solved again; it passes only if the new fit passes the test with one
        redundancy less. 'unchecked': no spare range to test with.
        """
        c = self.config
        p = 6 if c.dof == 6 else 4
        for excluded in range(2):
            used = np.isfinite(res.residuals)
            redundancy = int(used.sum()) - p
            if redundancy < 1:
                return res, ('unchecked' if excluded == 0 else 'failed')
            var = epoch.sigma ** 2 + self.bias_sigma ** 2
            z2 = np.where(used, res.residuals ** 2 / var, 0.0)
            if float(z2.sum()) <= chi2_limit(c.integrity_false_alarm, redundancy):
                if excluded:
                    self.stats['integrity_exclusions'] += 1
                return res, ('ok' if excluded == 0 else 'excluded')
            if excluded or res.crlb is None or not np.all(np.isfinite(res.crlb)):
                return res, 'failed'
            i, j, _ = worst_range(self.layout, res, epoch.sigma, var)
            self.excluded[f'{self.layout.tag_ids[i]}:{self.layout.anchor_ids[j]}'] += 1
            ranges = np.where(used, epoch.ranges, np.nan)
            ranges[i, j] = np.nan
            res = estimate_pose(self.layout, ranges, epoch.sigma,
                                initial=(res.position, res.rotation), carry_resolution=carry,
                                **kw)
            if not res.converged:
                return res, 'failed'
        return res, 'failed'

    def _gate(self, epoch: Epoch, res: PoseResult, kw: dict, need: int,
              carry: bool) -> PoseResult:
        """
        Drop ranges beyond gate_sigma one at a time, the worst first, re-solving after each.

        The robust loss already bounds an outlier's pull; removing it as well makes the fit
        and its CRLB those of the clean ranges. One at a time because one gross range pulls
        the first fit off, so that good ranges look bad beside it: dropping every range
        beyond the gate at once would drop those too and could leave a wrong fit that the
        rest agree with. The worst by its standardised residual w (worst_range) goes first,
        then the fit is judged again (Baarda's iterated data snooping). Dropped ranges are
        counted per link.
        """
        ranges = epoch.ranges
        while int(np.isfinite(res.residuals).sum()) > need:
            i, j, w = worst_range(self.layout, res, epoch.sigma, epoch.sigma ** 2)
            if not w > self.config.gate_sigma:
                break
            self.gated[f'{self.layout.tag_ids[i]}:{self.layout.anchor_ids[j]}'] += 1
            ranges = np.where(np.isfinite(res.residuals), ranges, np.nan)
            ranges[i, j] = np.nan
            # Warm from the estimate: if the outlier had pulled it into a wrong basin, the
            # clean fit fails the chi-square test and estimate_pose retries from every
            # hypothesis. The track's own resolution state carries over, not the first
            # fit's: a twin that fit worse only because of the dropped range is judged again.
            res = estimate_pose(self.layout, ranges, epoch.sigma,
                                initial=(res.position, res.rotation), carry_resolution=carry,
                                **kw)
            self.stats['gated_resolves'] += 1
            if not res.converged:
                break
        return res
