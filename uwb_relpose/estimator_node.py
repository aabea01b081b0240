"""estimator: relative pose of FB in FG from UWB ranges, published with its CRLB covariance."""

from collections import deque
from functools import partial
import time

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
import numpy as np
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import Imu, Range

from uwb_relpose import node_common as nc
from uwb_relpose.crlb import AXIS_NAMES
from uwb_relpose.tracker import LOSSES, Tracker, TrackerConfig

EPOCH_MODES = ('all_pairs', 'timer')


class EstimatorNode(Node):
    """Subscribe to uwb/ranges, solve eq. 2-9 per epoch, publish uwb/pose and diagnostics."""

    NODE_NAME = 'estimator'

    def __init__(self, **kwargs):
        super().__init__(self.NODE_NAME, **kwargs)
        self.layout = nc.declare_layout(self)
        d = nc.declare
        tc = TrackerConfig()          # the defaults live in one place
        p = {
            'host_frame': d(self, 'host_frame', 'host', nc.DESCRIPTIONS['host_frame']),
            'tracked_frame': d(self, 'tracked_frame', 'tracked',
                               nc.DESCRIPTIONS['tracked_frame']),
            'range_sigma': d(self, 'range_sigma', tc.range_sigma, 'Range std (m) used where a '
                             'message has variance 0 (and no calibration).', lo=1e-4, hi=10.0),
            'epoch_mode': d(self, 'epoch_mode', 'all_pairs', "'all_pairs': solve as soon as "
                            "every pair has a new range; 'timer': solve at `rate` with the "
                            'ranges younger than max_range_age.'),
            'rate': d(self, 'rate', 10.0, 'Solve rate (Hz) in timer mode.', lo=0.1, hi=1000.0),
            'max_range_age': d(self, 'max_range_age', 0.5, 'Ranges older than this (s, vs the '
                               'newest) are stale and not used.', lo=0.001, hi=60.0),
            'max_future': d(self, 'max_future', 1.0, 'Reject ranges stamped more than this (s) '
                            'ahead of the node clock.', lo=0.0, hi=3600.0),
            'warm_start_timeout': d(self, 'warm_start_timeout', tc.warm_start_timeout,
                                    'Warm-start from the '
                                    'last pose if it is younger than this (s); else solve '
                                    'uninformed.', lo=0.0, hi=3600.0),
            'dof': d(self, 'dof', 6, '6 (full pose) or 4 (x, y, z, yaw; roll = pitch = 0).',
                     lo=4, hi=6, integer=True),
            'loss': d(self, 'loss', tc.loss, f'Range loss: {LOSSES} (robust ones in sigmas).'),
            'loss_scale': d(self, 'loss_scale', tc.loss_scale, 'Robust loss scale (in sigmas).',
                            lo=0.1, hi=100.0),
            'gate_sigma': d(self, 'gate_sigma', tc.gate_sigma, 'Drop ranges whose residual '
                            'exceeds this many sigmas and re-solve.', lo=1.0, hi=1000.0),
            'half_space': d(self, 'half_space', tc.half_space, "Mirror ambiguity of flat "
                            "anchor layouts: 'above'/'below' the anchors' plane (+z up), or "
                            "'auto' (priors and continuity)."),
            'gravity_sigma': d(self, 'gravity_sigma', tc.gravity_sigma, 'Combined tilt std '
                               '(rad) of the host/imu and tracked/imu gravity directions.',
                               lo=1e-4, hi=1.0),
            'imu_timeout': d(self, 'imu_timeout', tc.imu_timeout, 'Gravity older than this (s) '
                             'is not used.', lo=0.001, hi=60.0),
            'prior_timeout': d(self, 'prior_timeout', tc.prior_timeout, 'A uwb/prior older '
                               'than this (s) is not used.', lo=0.001, hi=3600.0),
            'adaptive_sigma_window': d(self, 'adaptive_sigma_window', tc.adaptive_sigma_window,
                                       'Epochs whose fit costs estimate the real range noise '
                                       '(0: trust the stated sigma).', lo=0, hi=100000,
                                       integer=True),
            'adaptive_sigma_threshold': d(self, 'adaptive_sigma_threshold',
                                          tc.adaptive_sigma_threshold, 'Scale sigma up only '
                                          'when real/stated noise exceeds this ratio.', lo=1.0,
                                          hi=100.0),
            'imu_lowpass': d(self, 'imu_lowpass', tc.imu_lowpass, 'Low-pass gain for gravity '
                             'from linear_acceleration when an Imu has no orientation.',
                             lo=0.001, hi=1.0),
            'calibration_file': d(self, 'calibration_file', '', 'Optional link calibration '
                                  'params file (per-link bias and sigma).'),
            'max_residual_rms': d(self, 'max_residual_rms', tc.max_residual_rms, 'Do not publish '
                                  'a fit whose range residual RMS exceeds this (m).', lo=1e-4,
                                  hi=100.0),
            'diagnostics_period': d(self, 'diagnostics_period', 1.0, 'Seconds between '
                                    '/diagnostics messages.', lo=0.05, hi=60.0),
        }
        if p['epoch_mode'] not in EPOCH_MODES:
            raise nc.StartupError(f"epoch_mode: must be one of {EPOCH_MODES}, got "
                                  f"{p['epoch_mode']!r}")
        config = TrackerConfig(**{k: p[k] for k in (
            'range_sigma', 'max_range_age', 'max_future', 'warm_start_timeout', 'dof', 'loss',
            'loss_scale', 'max_residual_rms', 'gate_sigma', 'half_space', 'gravity_sigma',
            'imu_timeout', 'prior_timeout', 'adaptive_sigma_window',
            'adaptive_sigma_threshold', 'imu_lowpass')})
        calibration = nc.load_calibration(self.layout, p['calibration_file'])
        try:
            self.tracker = Tracker(self.layout, config, calibration)
        except ValueError as exc:
            raise nc.StartupError(str(exc)) from None
        for w in self.tracker.warnings:
            self.get_logger().warning(w)
        self.p = p
        self.buffer = self.tracker.buffer
        self.add_on_set_parameters_callback(nc.reject_changes)
        self.pub_pose = self.create_publisher(PoseWithCovarianceStamped, 'uwb/pose', 10)
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.sub = self.create_subscription(Range, 'uwb/ranges', self._on_range,
                                            nc.ranges_qos(self.layout))
        for robot in ('host', 'tracked'):
            self.create_subscription(Imu, f'{robot}/imu', partial(self._on_imu, robot),
                                     qos_profile_sensor_data)
        self.create_subscription(PoseWithCovarianceStamped, 'uwb/prior', self._on_prior, 10)
        if p['epoch_mode'] == 'timer':
            self.solve_timer = self.create_timer(1.0 / p['rate'], self._on_timer)
        self.diag_timer = self.create_timer(p['diagnostics_period'], self._on_diagnostics)
        self.solve_times = deque(maxlen=1000)
        self.latencies = deque(maxlen=1000)
        self._diag_t = time.monotonic()
        self._diag_counts = (0, 0)
        self._warn_t = -10**18
        self.get_logger().info(
            f'{self.layout.m} tags x {self.layout.n} anchors, {p["dof"]}-DOF, '
            f'epoch mode {p["epoch_mode"]}, loss {p["loss"]}')

    @property
    def stats(self):
        """Return the tracker's counters (solves, published, ...)."""
        return self.tracker.stats

    @property
    def skips(self):
        """Return the tracker's counts of epochs not published, by reason."""
        return self.tracker.skips

    # ------------------------------------------------------------------ inputs
    def _now(self) -> int:
        return self.get_clock().now().nanoseconds

    def _on_range(self, msg: Range) -> None:
        now = self._now()
        args = (msg.header.frame_id, float(msg.range), float(msg.variance),
                float(msg.min_range), float(msg.max_range), nc.to_nanoseconds(msg.header.stamp),
                now)
        if self.p['epoch_mode'] == 'all_pairs':
            t0 = time.perf_counter()
            reason, outputs = self.tracker.add_range_all_pairs(*args)
            for out in outputs:
                self._emit(out, t0)
        else:
            reason = self.tracker.add_range(*args)
        if reason is not None:
            if now - self._warn_t > 5e9:            # throttled: one warning per 5 s
                self._warn_t = now
                self.get_logger().warning(
                    f'rejected range frame_id={msg.header.frame_id!r} range={msg.range!r}: '
                    f'{reason} (counts in /diagnostics)')
            return

    def _on_imu(self, robot: str, msg: Imu) -> None:
        # Orientation when the Imu has one, else its specific force (Tracker.add_imu).
        a, o = msg.linear_acceleration, msg.orientation
        quat = [o.x, o.y, o.z, o.w] if msg.orientation_covariance[0] >= 0.0 else None
        self.tracker.add_imu(robot, nc.to_nanoseconds(msg.header.stamp), quat,
                             [a.x, a.y, a.z])

    def _on_prior(self, msg: PoseWithCovarianceStamped) -> None:
        # A prior is a relative pose of FB in FG: one in another frame (a map) is refused.
        if msg.header.frame_id not in ('', self.p['host_frame']):
            self.tracker.rejected_inputs['prior_wrong_frame'] += 1
            return
        try:
            pos, rot = nc.pose_arrays(msg.pose.pose)
        except ValueError:
            self.tracker.rejected_inputs['prior_bad_orientation'] += 1
            return
        self.tracker.add_prior(pos, rot, np.array(msg.pose.covariance),
                               nc.to_nanoseconds(msg.header.stamp))

    def _on_timer(self) -> None:
        if self.buffer.newest_stamp() is not None:
            self._solve(self._now())

    # ------------------------------------------------------------------ solving
    def _solve(self, now) -> None:
        t0 = time.perf_counter()
        self._emit(self.tracker.solve(now), t0)

    def _emit(self, out, t0: float) -> None:
        """Publish a solved epoch (if fit to publish) and record the timing."""
        if out.result is None and not out.publish and out.reason == 'no_new_ranges':
            return
        self.solve_times.append(time.perf_counter() - t0)
        if out.publish:
            self._publish(out.stamp, out.result)
            # In-node latency: from taking the epoch's last range (or the tick) to publishing.
            self.latencies.append(time.perf_counter() - t0)

    def _publish(self, stamp: int, res) -> None:
        msg = PoseWithCovarianceStamped()
        nc.from_nanoseconds(msg.header.stamp, stamp)
        msg.header.frame_id = self.p['host_frame']
        nc.fill_pose(msg.pose.pose, res.position, res.rotation)
        cov = 0.5 * (res.covariance + res.covariance.T)
        msg.pose.covariance = [float(v) for v in cov.ravel()]
        self.pub_pose.publish(msg)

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
        for reason, n in sorted(self.tracker.rejected_inputs.items()):
            values[f'rejected_{reason}'] = n
        for link, n in sorted(self.tracker.gated.items()):
            values[f'gated_{link}'] = n
        values['priors_used'] = self.tracker.last_priors or 'none'
        values['sigma_scale'] = self.tracker.sigma_scale
        values.update({k: v for k, v in sorted(self.stats.items())})
        if self.solve_times:
            st = np.array(self.solve_times) * 1e3
            values['solve_time_ms_median'] = float(np.median(st))
            values['solve_time_ms_max'] = float(st.max())
        if self.latencies:
            lat = np.array(self.latencies) * 1e3
            values['latency_ms_p50'] = float(np.percentile(lat, 50))
            values['latency_ms_p99'] = float(np.percentile(lat, 99))
        level, message = nc.OK, 'tracking'
        res = self.tracker.last_result
        last_skip = self.tracker.last_skip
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
            values['ambiguity_resolution'] = res.resolution or ('unresolved' if res.ambiguous
                                                                else 'none needed')
            if res.ambiguous:
                level, message = nc.WARN, ('mirror ambiguity unresolved: a twin pose fits as '
                                           'well (covariance covers both); set half_space or '
                                           'give a prior')
        if pose_rate == 0.0:
            level = nc.WARN
            message = f'no pose published: {last_skip or "waiting for ranges"}'
        if last_skip:
            values['last_skip_reason'] = last_skip
        self.pub_diag.publish(nc.diagnostic_array(
            self, f'{self.get_fully_qualified_name()}: estimator', level, message, values,
            hardware_id='uwb_relpose'))


def main(args=None) -> int:
    """Run the estimator node."""
    return nc.run_node(EstimatorNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
