"""estimator: relative pose of FB in FG from UWB ranges, published with its CRLB covariance."""

from collections import Counter, deque
import time

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import Range

from uwb_relpose import node_common as nc
from uwb_relpose.crlb import AXIS_NAMES
from uwb_relpose.epoch import RangeBuffer
from uwb_relpose.solver import estimate_pose

EPOCH_MODES = ('all_pairs', 'timer')
LOSSES = ('linear', 'huber', 'cauchy')


class EstimatorNode(Node):
    """Subscribe to uwb/ranges, solve eq. 2-9 per epoch, publish uwb/pose and diagnostics."""

    NODE_NAME = 'estimator'

    def __init__(self, **kwargs):
        super().__init__(self.NODE_NAME, **kwargs)
        self.layout = nc.declare_layout(self)
        d = nc.declare
        p = {
            'host_frame': d(self, 'host_frame', 'host', nc.DESCRIPTIONS['host_frame']),
            'tracked_frame': d(self, 'tracked_frame', 'tracked',
                               nc.DESCRIPTIONS['tracked_frame']),
            'range_sigma': d(self, 'range_sigma', 0.05, 'Range std (m) used where a message '
                             'has variance 0.', lo=1e-4, hi=10.0),
            'epoch_mode': d(self, 'epoch_mode', 'all_pairs', "'all_pairs': solve as soon as "
                            "every pair has a new range; 'timer': solve at `rate` with the "
                            'ranges younger than max_range_age.'),
            'rate': d(self, 'rate', 10.0, 'Solve rate (Hz) in timer mode.', lo=0.1, hi=1000.0),
            'max_range_age': d(self, 'max_range_age', 0.5, 'Ranges older than this (s, vs the '
                               'newest) are stale and not used.', lo=0.001, hi=60.0),
            'max_future': d(self, 'max_future', 1.0, 'Reject ranges stamped more than this (s) '
                            'ahead of the node clock.', lo=0.0, hi=3600.0),
            'warm_start_timeout': d(self, 'warm_start_timeout', 1.0, 'Warm-start from the '
                                    'last pose if it is younger than this (s); else solve '
                                    'uninformed.', lo=0.0, hi=3600.0),
            'dof': d(self, 'dof', 6, '6 (full pose) or 4 (x, y, z, yaw; roll = pitch = 0).',
                     lo=4, hi=6, integer=True),
            'loss': d(self, 'loss', 'linear', f'Range loss: {LOSSES} (robust ones in sigmas).'),
            'loss_scale': d(self, 'loss_scale', 1.345, 'Robust loss scale (in sigmas).', lo=0.1,
                            hi=100.0),
            'max_residual_rms': d(self, 'max_residual_rms', 1.0, 'Do not publish a fit whose '
                                  'range residual RMS exceeds this (m).', lo=0.0, hi=100.0),
            'diagnostics_period': d(self, 'diagnostics_period', 1.0, 'Seconds between '
                                    '/diagnostics messages.', lo=0.05, hi=60.0),
        }
        if p['epoch_mode'] not in EPOCH_MODES:
            raise nc.StartupError(f"epoch_mode: must be one of {EPOCH_MODES}, got "
                                  f"{p['epoch_mode']!r}")
        if p['loss'] not in LOSSES:
            raise nc.StartupError(f"loss: must be one of {LOSSES}, got {p['loss']!r}")
        if p['dof'] not in (4, 6):
            raise nc.StartupError(f"dof: must be 4 or 6, got {p['dof']!r}")
        try:
            warnings = self.layout.check(p['dof'])
        except ValueError as exc:
            raise nc.StartupError(str(exc)) from None
        for w in warnings:
            self.get_logger().warning(w)
        self.p = p
        self.buffer = RangeBuffer(self.layout, p['range_sigma'], p['max_range_age'],
                                  p['max_future'])
        self.add_on_set_parameters_callback(nc.reject_changes)
        self.pub_pose = self.create_publisher(PoseWithCovarianceStamped, 'uwb/pose', 10)
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.sub = self.create_subscription(Range, 'uwb/ranges', self._on_range,
                                            nc.ranges_qos(self.layout))
        if p['epoch_mode'] == 'timer':
            self.solve_timer = self.create_timer(1.0 / p['rate'], self._on_timer)
        self.diag_timer = self.create_timer(p['diagnostics_period'], self._on_diagnostics)
        self.last = None            # (stamp, position, rotation) of the last published pose
        self.stats = Counter()
        self.skips = Counter()
        self.solve_times = deque(maxlen=1000)
        self.last_result = None
        self.last_skip = ''
        self._diag_t = time.monotonic()
        self._diag_counts = (0, 0)
        self._warn_t = -10**18
        self.get_logger().info(
            f'{self.layout.m} tags x {self.layout.n} anchors, {p["dof"]}-DOF, '
            f'epoch mode {p["epoch_mode"]}, loss {p["loss"]}')

    # ------------------------------------------------------------------ inputs
    def _now(self) -> int:
        return self.get_clock().now().nanoseconds

    def _on_range(self, msg: Range) -> None:
        now = self._now()
        reason = self.buffer.add(msg.header.frame_id, float(msg.range), float(msg.variance),
                                 float(msg.min_range), float(msg.max_range),
                                 nc.to_nanoseconds(msg.header.stamp), now)
        if reason is not None:
            if now - self._warn_t > 5e9:            # throttled: one warning per 5 s
                self._warn_t = now
                self.get_logger().warning(
                    f'rejected range frame_id={msg.header.frame_id!r} range={msg.range!r}: '
                    f'{reason} (counts in /diagnostics)')
            return
        if self.p['epoch_mode'] == 'all_pairs' and self.buffer.complete():
            self._solve(now)

    def _on_timer(self) -> None:
        if self.buffer.newest_stamp() is not None:
            self._solve(self._now())

    # ------------------------------------------------------------------ solving
    def _skip(self, why: str) -> None:
        self.skips[why] += 1
        self.last_skip = why

    def _solve(self, now: int) -> None:
        ref = now if self.p['epoch_mode'] == 'timer' else None
        epoch = self.buffer.take(ref)
        need = 6 if self.p['dof'] == 6 else 4
        if epoch.used < need:
            self._skip('too_few_fresh_ranges')
            return
        initial = None
        if self.last is not None and 0 <= epoch.stamp - self.last[0] <= \
                self.p['warm_start_timeout'] * 1e9:
            initial = (self.last[1], self.last[2])
        else:
            self.stats['uninformed_starts'] += 1
        t0 = time.perf_counter()
        try:
            res = estimate_pose(self.layout, epoch.ranges, epoch.sigma, initial=initial,
                                dof=self.p['dof'], loss=self.p['loss'],
                                loss_scale=self.p['loss_scale'])
        except ValueError as exc:            # defensive: the buffer only passes valid data
            self._skip('solver_input_error')
            self.get_logger().error(f'solver refused the epoch: {exc}')
            return
        self.solve_times.append(time.perf_counter() - t0)
        self.stats['solves'] += 1
        self.last_result = res
        if not res.converged:
            self._skip('not_converged')
            return
        if res.covariance is None:
            self._skip('unobservable')
            return
        if res.residual_rms > self.p['max_residual_rms']:
            self._skip('residual_too_large')
            return
        if res.ambiguous:
            self.stats['ambiguous'] += 1
        self._publish(epoch.stamp, res)

    def _publish(self, stamp: int, res) -> None:
        msg = PoseWithCovarianceStamped()
        nc.from_nanoseconds(msg.header.stamp, stamp)
        msg.header.frame_id = self.p['host_frame']
        nc.fill_pose(msg.pose.pose, res.position, res.rotation)
        cov = 0.5 * (res.covariance + res.covariance.T)
        msg.pose.covariance = [float(v) for v in cov.ravel()]
        self.pub_pose.publish(msg)
        self.stats['published'] += 1
        self.last = (stamp, res.position, res.rotation)

    # ------------------------------------------------------------------ diagnostics
    def _on_diagnostics(self) -> None:
        t = time.monotonic()
        dt = max(t - self._diag_t, 1e-9)
        accepted, published = self.buffer.accepted, self.stats['published']
        in_rate = (accepted - self._diag_counts[0]) / dt
        pose_rate = (published - self._diag_counts[1]) / dt
        self._diag_t, self._diag_counts = t, (accepted, published)
        values = {'input_rate_hz': in_rate, 'pose_rate_hz': pose_rate,
                  'ranges_accepted': accepted,
                  'ranges_rejected': sum(self.buffer.rejected.values()),
                  'clock_resets': self.buffer.clock_resets}
        for reason, n in sorted(self.buffer.rejected.items()):
            values[f'rejected_{reason}'] = n
        for why, n in sorted(self.skips.items()):
            values[f'skipped_{why}'] = n
        values.update({k: v for k, v in sorted(self.stats.items())})
        if self.solve_times:
            st = np.array(self.solve_times) * 1e3
            values['solve_time_ms_median'] = float(np.median(st))
            values['solve_time_ms_max'] = float(st.max())
        level, message = nc.OK, 'tracking'
        res = self.last_result
        if res is not None:
            values['iterations'] = res.iterations
            values['residual_rms_m'] = res.residual_rms
            values['converged'] = res.converged
            values['ambiguous'] = res.ambiguous
            if res.covariance is not None:
                vals, vecs = np.linalg.eigh(res.covariance)
                values['worst_sigma'] = float(np.sqrt(vals[-1]))
                weak = vecs[:, -1]
                values['worst_direction'] = ' '.join(
                    f'{c:+.2f}{n}' for c, n in zip(weak, AXIS_NAMES) if abs(c) >= 0.1)
            if res.unobservable:
                values['unobservable'] = res.unobservable[0]
            if res.ambiguous:
                level, message = nc.WARN, 'mirror ambiguity: a second pose fits as well'
        if pose_rate == 0.0:
            level = nc.WARN
            message = f'no pose published: {self.last_skip or "waiting for ranges"}'
        if self.last_skip:
            values['last_skip_reason'] = self.last_skip
        self.pub_diag.publish(nc.diagnostic_array(
            self, f'{self.get_fully_qualified_name()}: estimator', level, message, values,
            hardware_id='uwb_relpose'))


def main(args=None) -> int:
    """Run the estimator node."""
    return nc.run_node(EstimatorNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
