"""
estimator: relative pose of FB in FG from UWB ranges, published with an honest covariance.

One node tracks one robot (the single-robot layout: `tag_ids`, `tag_positions`) or N robots
against the same host (`robots: [...]`, each with its own tags and tracked_frame; see
uwb_relpose.tracking.fleet). Every robot has its own Tracker; the ranges of all of them arrive
on the one `uwb/ranges` topic and are routed by tag id. The covariance on `uwb/pose` is the
CRLB plus what it leaves out (doc/design.md section 4); /diagnostics carries the pure CRLB
beside it.
In 4-DOF mode (`dof: 4`) the yaw turns about the host's up axis: roll and pitch come from both
robots' gravity when it is fresh (a tilted host included), else level robots are assumed.
"""

from collections import Counter, deque
from dataclasses import fields
from functools import partial
import math
from pathlib import Path
import time
from typing import List, Optional

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
import numpy as np
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import Imu, Range
from std_srvs.srv import Trigger

from uwb_relpose.core.crlb import AXIS_NAMES
from uwb_relpose.ros import markers, node_common as nc
from uwb_relpose.ros.tf_pose import pose_transform
from uwb_relpose.tracking.batch import solve_trackers
from uwb_relpose.tracking.calibration import calibration_yaml
from uwb_relpose.tracking.fleet import Robot
from uwb_relpose.tracking.integrity import NEES_3SIGMA
from uwb_relpose.tracking.tracker import LOSSES, Tracker, TrackerConfig
from visualization_msgs.msg import MarkerArray

EPOCH_MODES = ('all_pairs', 'timer')
# Defaults of the node's own parameters (the tracker's are TrackerConfig's): declared from here
# only, and documented from the declarations (doc/parameters.md, tools/param_docs.py).
NODE_DEFAULTS = {
    'host_frame': 'host',
    'tracked_frame': 'tracked',
    'epoch_mode': 'all_pairs',
    'rate': 10.0,
    'calibration_file': '',
    'diagnostics_period': 1.0,
    'publish_markers': True,
    'marker_rate': 2.0,
    'publish_tf': False,
    'calibration_output': '',
}

# Every TrackerConfig field is a node parameter of the same name, shared by all robots:
# name -> (description, range keywords of node_common.declare). The default is the field's.
TRACKER_PARAMETERS = {
    'range_sigma': ('Range std (m) used where a message has variance 0 (and no calibration).',
                    {'lo': 1e-4, 'hi': 10.0}),
    'max_range_age': ('Ranges older than this (s, vs the newest) are stale and not used.',
                      {'lo': 0.001, 'hi': 60.0}),
    'max_future': ('Reject ranges stamped more than this (s) ahead of the node clock (at '
                   'most max_range_age).', {'lo': 0.0, 'hi': 60.0}),
    'clock_reset': ('A range stamped this much (s) before the newest is a jump in time: a '
                    'vote for a new timeline, taken once more than half of the pairs agree '
                    '(or when the node clock jumps back).', {'lo': 0.002, 'hi': 3600.0}),
    'warm_start_timeout': ('Warm-start from the last pose if it is younger than this (s); '
                           'else solve uninformed.', {'lo': 0.0, 'hi': 3600.0}),
    'dof': ("6 (full pose) or 4 (x, y, z and yaw about the host's up; roll and pitch from "
            'both gravity directions when fresh, else level, their error in the covariance).',
            {'lo': 4, 'hi': 6, 'integer': True}),
    'loss': (f'Range loss: {LOSSES} (robust ones in sigmas).', {}),
    'loss_scale': ('Robust loss scale (in sigmas).', {'lo': 0.1, 'hi': 100.0}),
    'max_residual_rms': ('Do not publish a fit whose range residual RMS exceeds this (m).',
                         {'lo': 1e-4, 'hi': 100.0}),
    'gate_sigma': ('Drop ranges whose residual exceeds this many sigmas and re-solve.',
                   {'lo': 1.0, 'hi': 1000.0}),
    'half_space': ("Mirror ambiguity of flat anchor layouts: 'above'/'below' the anchors' "
                   "plane (+z up), or 'auto' (priors and continuity).", {}),
    'gravity_sigma': ('Combined tilt std (rad) of the host/imu and tracked/imu gravity '
                      'directions.', {'lo': 1e-4, 'hi': 1.0}),
    'imu_timeout': ('Gravity older than this (s) is not used.', {'lo': 0.001, 'hi': 60.0}),
    'prior_timeout': ('A uwb/prior older than this (s) is not used.',
                      {'lo': 0.001, 'hi': 3600.0}),
    'adaptive_sigma_window': ('Epochs whose fit costs estimate the real range noise (0: trust '
                              'the stated sigma).', {'lo': 0, 'hi': 100000, 'integer': True}),
    'adaptive_sigma_threshold': ('Scale sigma up only when real/stated noise exceeds this '
                                 'ratio.', {'lo': 1.0, 'hi': 100.0}),
    'imu_lowpass': ('Low-pass gain for gravity from linear_acceleration when an Imu has no '
                    'orientation.', {'lo': 0.001, 'hi': 1.0}),
    'link_bias_sigma': ('Std (m) of the constant range bias of each uncalibrated link, '
                        'carried into the published covariance (0.12: an uncalibrated radio; '
                        "a calibration_file replaces it by each link's bias std error).",
                        {'lo': 0.0, 'hi': 10.0}),
    'publish_unobservable': ('Publish epochs with an unobservable direction, with '
                             'unobservable_variance along it (false: withhold them).', {}),
    'unobservable_variance': ('Variance (m^2, rad^2) published along unobservable '
                              'directions and rotations weaker than one radian.',
                              {'lo': 1.0, 'hi': 1e12}),
    'level_sigma': ('4-DOF without fresh gravity: std (rad) of the level-robots assumption, '
                    'carried into the covariance.', {'lo': 1e-4, 'hi': 1.0}),
    'imu_max_acceleration_error': ('An Imu acceleration whose magnitude differs from g by '
                                   'more than this fraction of g is rejected (not gravity).',
                                   {'lo': 0.01, 'hi': 0.99}),
    'integrity_false_alarm': ('False-alarm probability of the integrity (chi-square) test of '
                              'each fit; a failed fit has its worst range excluded, else it '
                              'is not published.', {'lo': 1e-12, 'hi': 0.5}),
    'min_redundancy': ('Spare ranges an epoch needs beyond its DOF to be solved (0: solve '
                       'exactly determined epochs, which cannot be checked; 1: a fault is '
                       'detected, but cannot be excluded).',
                       {'lo': 0, 'hi': 1000, 'integer': True}),
    'fusion': ('"window": tie the last window_length epochs together with both robots\u2019 '
               'odometry (host/odom, tracked/odom) and learn the link biases (per epoch while '
               'the odometry is missing or stale); "epoch": every epoch alone.', {}),
    'window_length': ('Epochs in the window; older ones are marginalised into a prior.',
                      {'lo': 2, 'hi': 1000, 'integer': True}),
    'odom_timeout': ('Odometry older than this (s) at an epoch is stale: that epoch is '
                     'solved alone and the window starts over.', {'lo': 0.001, 'hi': 60.0}),
    'window_max_gap': ('Epochs further apart than this (s) are not tied by odometry.',
                       {'lo': 0.001, 'hi': 3600.0}),
    'odom_translation_noise': ("Std of each axis of an odometry increment's position error, "
                               'as a fraction of the distance travelled.',
                               {'lo': 0.0, 'hi': 10.0}),
    'odom_rotation_noise': ("Random walk of an odometry increment's rotation error (rad per "
                            'sqrt(s), each axis).', {'lo': 0.0, 'hi': 10.0}),
    'odom_yaw_drift': ('Slow yaw-rate error of each odometry (rad/s).', {'lo': 0.0, 'hi': 1.0}),
    'odom_translation_floor': ("Random walk of an odometry increment's position error at "
                               'rest (m per sqrt(s)).', {'lo': 0.0, 'hi': 10.0}),
    'odom_covariance': ('"parameters": each odometry step\u2019s covariance from the odom_* noise '
                        'parameters; "message": from the growth of the Odometry messages\u2019 '
                        'pose covariances between its ends (plus the standing floor), where '
                        'they grow (else the parameters\u2019, counted).', {}),
    'odom_max_acceleration': ('An odometry sample leaving the constant-velocity continuation '
                              'of the two before it by more than this acceleration allows '
                              '(m/s^2, plus 0.2 m) is refused as a jump (odom_jump); three '
                              'refused in a row that agree restart the odometry.',
                              {'lo': 0.001, 'hi': 1e9}),
    'odom_max_angular_acceleration': ('The same for the rotation (rad/s^2, plus 0.1 rad).',
                                      {'lo': 0.001, 'hi': 1e9}),
    'link_bias_walk': ('Random walk of the learnt link biases (m per sqrt(s)).',
                       {'lo': 0.0, 'hi': 10.0}),
    'range_correlation_time': ("Correlation time (s) of one link's range errors: each range "
                               'is weighed by the long-run variance of such errors in the '
                               'window (0: independent errors).', {'lo': 0.0, 'hi': 3600.0}),
}


def declare_tracker_config(node: Node) -> TrackerConfig:
    """Declare one parameter per TrackerConfig field (see TRACKER_PARAMETERS) and build it."""
    defaults = TrackerConfig()          # the defaults live in one place
    missing = [f.name for f in fields(TrackerConfig) if f.name not in TRACKER_PARAMETERS]
    if missing:                          # a new field without a description is a bug here
        raise RuntimeError(f'TRACKER_PARAMETERS: no description for {missing}')
    values = {}
    for name, (text, kw) in TRACKER_PARAMETERS.items():
        values[name] = nc.declare(node, name, getattr(defaults, name), text, **kw)
    return TrackerConfig(**values)


def tracker_diagnostics(tracker: Tracker, pose_rate: float) -> tuple:
    """Return (level, message, values) of one robot's tracker: counts, solver state, health."""
    buffer = tracker.buffer
    values = {'ranges_accepted': buffer.accepted,
              'ranges_rejected': sum(buffer.rejected.values()),
              'ranges_variance_floored': buffer.variance_floored,
              'clock_resets': buffer.clock_resets,
              # Links missing from the last epochs (a dead radio): epochs no longer wait.
              'silent_links': ','.join(buffer.silent_links()) or 'none'}
    for reason, n in sorted(buffer.rejected.items()):
        values[f'rejected_{reason}'] = n
    for why, n in sorted(tracker.skips.items()):
        values[f'skipped_{why}'] = n
    for reason, n in sorted(tracker.rejected_inputs.items()):
        values[f'rejected_{reason}'] = n
    for link, n in sorted(tracker.gated.items()):
        values[f'gated_{link}'] = n
    for link, n in sorted(tracker.excluded.items()):
        values[f'excluded_{link}'] = n
    values['integrity'] = tracker.last_integrity or 'none yet'
    nees, link = tracker.last_protection
    if not math.isnan(nees):
        # The worst single-range fault the integrity test would miss, as the NEES it would
        # give the last pose (Tracker.protection); protected: within the 3-sigma bound.
        values['undetected_fault_nees'] = nees
        values['undetected_fault_link'] = link
        values['fault_protected'] = bool(nees <= NEES_3SIGMA)
    values['priors_used'] = tracker.last_priors or 'none'
    values['fusion'] = tracker.fusion_state
    if tracker.fusion is not None:
        # Jumps three refused odometry samples agreed on (a reset, a relocalisation).
        values['odometry_restarts'] = sum(b.restarts for b in tracker.fusion.odometry.values())
        if tracker.config.odom_covariance == 'message':
            values['odometry_covariance_unusable'] = sum(
                b.covariance_unusable for b in tracker.fusion.odometry.values())
    learned = tracker.learned_calibration()
    if learned is not None:
        # The biases the window learnt, with their standard errors (mm are plenty).
        for i, tag in enumerate(tracker.layout.tag_ids):
            for j, anc in enumerate(tracker.layout.anchor_ids):
                values[f'bias_{tag}:{anc}'] = (f'{learned.bias[i, j]:+.3f} +- '
                                               f'{learned.bias_stderr[i, j]:.3f} m')
    values['sigma_scale'] = tracker.sigma_scale
    values.update(sorted(tracker.stats.items()))
    level, message = nc.OK, 'tracking'
    res = tracker.last_result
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
        if res.crlb is not None and np.all(np.isfinite(res.crlb)):
            # The pure bound beside the published (honest) covariance.
            values['crlb_position_sigma'] = float(np.sqrt(np.trace(res.crlb[:3, :3])))
            values['crlb_rotation_sigma'] = float(np.sqrt(np.trace(res.crlb[3:, 3:])))
        if res.covariance is not None:
            values['position_sigma'] = float(np.sqrt(np.trace(res.covariance[:3, :3])))
            values['rotation_sigma'] = float(np.sqrt(np.trace(res.covariance[3:, 3:])))
        if res.unobservable:
            values['unobservable'] = '; '.join(res.unobservable)
        values['ambiguity_resolution'] = res.resolution or ('unresolved' if res.ambiguous
                                                            else 'none needed')
        if tracker.has_twin:
            values['twin_unresolved_s'] = tracker.twin_unresolved_seconds()
        if res.ambiguous:
            level, message = nc.WARN, ('mirror ambiguity unresolved: a twin pose fits as '
                                       'well (covariance covers both); set half_space or '
                                       'give a prior')
    if values['silent_links'] != 'none' and level == nc.OK:
        level, message = nc.WARN, (f'links silent (a dead radio?): {values["silent_links"]}; '
                                   'solving without them')
    if pose_rate == 0.0:
        level = nc.WARN
        message = f'no pose published: {tracker.last_skip or "waiting for ranges"}'
    if tracker.last_skip:
        values['last_skip_reason'] = tracker.last_skip
    return level, message, values


def make_tf_broadcaster(node: Node):
    """Return a tf2_ros TransformBroadcaster, or None where tf2_ros cannot be imported."""
    try:
        from tf2_ros import TransformBroadcaster
    except ImportError:
        return None
    return TransformBroadcaster(node)


class RobotTrack:
    """One tracked robot inside the node: its Tracker, pose publisher, timing and inputs."""

    def __init__(self, robot: Robot, tracker: Tracker, pub_pose):
        self.robot = robot
        self.tracker = tracker
        self.pub_pose = pub_pose
        self.solve_times = deque(maxlen=1000)
        self.latencies = deque(maxlen=1000)
        self.diag_counts = (0, 0)          # (accepted, published) at the last diagnostics
        self.new_pose = None               # (stamp, result) published since the markers


class EstimatorNode(Node):
    """Subscribe to uwb/ranges, solve eq. 2-9 per robot and epoch, publish poses and health."""

    NODE_NAME = 'estimator'

    def __init__(self, **kwargs):
        super().__init__(self.NODE_NAME, **kwargs)

        def d(name, text, **kw):
            return nc.declare(self, name, NODE_DEFAULTS[name], text, **kw)

        p = {
            'host_frame': d('host_frame', nc.DESCRIPTIONS['host_frame']),
            'tracked_frame': d('tracked_frame',
                               nc.DESCRIPTIONS['tracked_frame'] + ' Single-robot layout '
                               'only: with `robots`, each has <name>.tracked_frame.'),
        }
        self.fleet = nc.declare_fleet(self, p['tracked_frame'])
        config = declare_tracker_config(self)
        p.update({
            'epoch_mode': d('epoch_mode', "'all_pairs': solve as soon as "
                            "every pair has a new range; 'timer': solve at `rate` with the "
                            'ranges younger than max_range_age.'),
            'rate': d('rate', 'Solve rate (Hz) in timer mode.', lo=0.1, hi=1000.0),
            'calibration_file': d('calibration_file', 'Optional link calibration '
                                  'params file (per-link bias and sigma); single-robot layout '
                                  'only.'),
            'diagnostics_period': d('diagnostics_period', 'Seconds between '
                                    '/diagnostics messages.', lo=0.05, hi=60.0),
            'publish_markers': d('publish_markers', 'Publish uwb/markers for rviz: '
                                 'anchors, tags at the estimate, 1-sigma ellipsoid, the '
                                 'mirror twin while ambiguous.'),
            'marker_rate': d('marker_rate', 'Rate (Hz) of uwb/markers.', lo=0.1,
                             hi=100.0),
            'publish_tf': d('publish_tf', 'Broadcast host_frame -> tracked_frame '
                            'on /tf at each pose (needs tf2_ros, from a system ROS 2).'),
            'calibration_output': d('calibration_output', 'Where the link calibration the '
                                    'window learnt is written: by the ~/save_calibration '
                                    'service (std_srvs/Trigger) and when the node stops '
                                    "('': nowhere; the service then refuses)."),
        })
        if p['epoch_mode'] not in EPOCH_MODES:
            raise nc.StartupError(f'epoch_mode: must be one of {EPOCH_MODES}, got '
                                  f"{p['epoch_mode']!r}")
        if p['calibration_file'] and not self.fleet.single:
            raise nc.StartupError('calibration_file: a link calibration is per robot and not '
                                  'supported with `robots` yet; leave it empty')
        self.p = p
        self.tracks = []
        for robot in self.fleet.robots:
            calibration = nc.load_calibration(robot.layout, p['calibration_file'])
            try:
                # One config object per tracker: a Tracker may keep state in it.
                tracker = Tracker(robot.layout, TrackerConfig(**vars(config)), calibration)
            except ValueError as exc:
                raise nc.StartupError(str(exc)) from None
            for w in tracker.warnings:
                self.get_logger().warning(f'{robot.label()}: {w}' if robot.name else w)
            pub = self.create_publisher(PoseWithCovarianceStamped, robot.topic('uwb/pose'), 10)
            self.tracks.append(RobotTrack(robot, tracker, pub))
        self.add_on_set_parameters_callback(nc.reject_changes)
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        # Ready the compiled LM before the first range arrives (a cold compile inside the first
        # epoch would hold the callbacks for seconds).
        self.kernel_ready_s = nc.ready_kernels(self, (config.dof,))
        # Every callback is guarded: an exception in one is caught, counted and reported in
        # /diagnostics (callback_errors), and the node keeps running.
        guard = self.guard = nc.CallbackGuard(self)
        self.sub = self.create_subscription(Range, 'uwb/ranges', guard(self._on_range),
                                            nc.ranges_qos(self.fleet))
        self.create_subscription(Imu, 'host/imu', guard(self._on_host_imu),
                                 qos_profile_sensor_data)
        for track in self.tracks:
            self.create_subscription(Imu, track.robot.topic('tracked/imu'),
                                     guard(partial(self._on_tracked_imu, track), 'tracked_imu'),
                                     qos_profile_sensor_data)
            # Best effort takes reliable publishers too (the reverse would not match).
            self.create_subscription(PoseWithCovarianceStamped, track.robot.topic('uwb/prior'),
                                     guard(partial(self._on_prior, track), 'prior'),
                                     qos_profile_sensor_data)
            self.create_subscription(Odometry, track.robot.topic('tracked/odom'),
                                     guard(partial(self._on_odom, 'tracked', [track]),
                                           'tracked_odom'), qos_profile_sensor_data)
        self.create_subscription(Odometry, 'host/odom',
                                 guard(partial(self._on_odom, 'host', self.tracks), 'host_odom'),
                                 qos_profile_sensor_data)
        self.create_service(Trigger, '~/save_calibration', guard(self._on_save_calibration))
        if p['epoch_mode'] == 'timer':
            self.solve_timer = self.create_timer(1.0 / p['rate'], guard(self._on_timer))
        self.diag_timer = self.create_timer(p['diagnostics_period'],
                                            guard(self._on_diagnostics))
        self.pub_markers = None
        if p['publish_markers']:
            self.pub_markers = self.create_publisher(MarkerArray, 'uwb/markers', 10)
            self.marker_timer = self.create_timer(1.0 / p['marker_rate'],
                                                  guard(self._on_markers))
        self.tf_broadcaster = make_tf_broadcaster(self) if p['publish_tf'] else None
        if p['publish_tf'] and self.tf_broadcaster is None:
            self.get_logger().warning(
                'publish_tf: tf2_ros cannot be imported (it comes with a system ROS 2, not with '
                'the PyPI wheels); going on without TF')
        self.unrouted = Counter()          # ranges no robot could take, by reason
        self._diag_t = time.monotonic()
        self._warn_t = -10**18
        robots = '' if self.fleet.single else \
            f'{len(self.fleet)} robots ({", ".join(r.name for r in self.fleet.robots)}), '
        first = self.fleet.robots[0].layout
        self.get_logger().info(
            f'{robots}{first.m} tags x {first.n} anchors, {config.dof}-DOF, '
            f'epoch mode {p["epoch_mode"]}, loss {config.loss}; compiled kernels ready in '
            f'{self.kernel_ready_s:.2f} s')

    # The first robot's state (the only robot of the single-robot layout).
    @property
    def tracker(self) -> Tracker:
        """Return the first robot's Tracker."""
        return self.tracks[0].tracker

    @property
    def layout(self):
        """Return the first robot's Layout."""
        return self.tracks[0].robot.layout

    @property
    def buffer(self):
        """Return the first robot's RangeBuffer."""
        return self.tracks[0].tracker.buffer

    @property
    def pub_pose(self):
        """Return the first robot's pose publisher."""
        return self.tracks[0].pub_pose

    @property
    def stats(self):
        """Return the first robot's counters (solves, published, ...)."""
        return self.tracker.stats

    @property
    def skips(self):
        """Return the first robot's counts of epochs not published, by reason."""
        return self.tracker.skips

    # ------------------------------------------------------------------ inputs
    def _now(self) -> int:
        return self.get_clock().now().nanoseconds

    def _warn(self, now: int, text: str) -> None:
        if now - self._warn_t > 5e9:            # throttled: one warning per 5 s
            self._warn_t = now
            self.get_logger().warning(text)

    def _on_range(self, msg: Range) -> None:
        now = self._now()
        frame_id = msg.header.frame_id
        if self.fleet.single:
            track = self.tracks[0]               # its buffer rejects unknown ids itself
        else:
            k, reason = self.fleet.route(frame_id)
            if k is None:
                self.unrouted[reason] += 1
                why = 'its tag belongs to no robot' if reason == 'unknown_tag' else \
                    "frame_id must be '<tag>:<anchor>'"
                self._warn(now, f'rejected range frame_id={frame_id!r}: {reason} ({why}; '
                                f'known tags: {self.fleet.tag_list()}; counts in /diagnostics)')
                return
            track = self.tracks[k]
        args = (frame_id, float(msg.range), float(msg.variance), float(msg.min_range),
                float(msg.max_range), nc.to_nanoseconds(msg.header.stamp), now)
        tracker = track.tracker
        if self.p['epoch_mode'] == 'all_pairs':
            t0 = time.perf_counter()
            reason, outputs = tracker.add_range_all_pairs(*args)
            for out in outputs:
                self._emit(track, out, t0)
        else:
            reason = tracker.add_range(*args)
        if reason is not None:
            who = f' ({track.robot.name})' if track.robot.name else ''
            self._warn(now, f'rejected range{who} frame_id={frame_id!r} range={msg.range!r}: '
                            f'{reason} (counts in /diagnostics)')

    @staticmethod
    def _imu_args(msg: Imu) -> dict:
        """Return Tracker.add_imu's keywords for an Imu message."""
        if msg.orientation_covariance[0] >= 0.0:
            o = msg.orientation
            return {'orientation_xyzw': (o.x, o.y, o.z, o.w)}
        a = msg.linear_acceleration
        return {'acceleration': (a.x, a.y, a.z)}

    def _on_host_imu(self, msg: Imu) -> None:
        args = self._imu_args(msg)
        for track in self.tracks:                # the host's gravity serves every robot
            track.tracker.add_imu('host', nc.to_nanoseconds(msg.header.stamp), **args)

    def _on_tracked_imu(self, track: RobotTrack, msg: Imu) -> None:
        track.tracker.add_imu('tracked', nc.to_nanoseconds(msg.header.stamp),
                              **self._imu_args(msg))

    def _on_odom(self, robot: str, tracks, msg: Odometry) -> None:
        o, q = msg.pose.pose.position, msg.pose.pose.orientation
        stamp = nc.to_nanoseconds(msg.header.stamp)
        now = self.get_clock().now().nanoseconds
        for track in tracks:                     # the host's odometry serves every robot
            track.tracker.add_odometry(robot, stamp, (o.x, o.y, o.z), (q.x, q.y, q.z, q.w),
                                       now, msg.pose.covariance)

    def save_calibration(self) -> str:
        """Write the learnt link calibration to calibration_output; return what was done."""
        path = self.p['calibration_output']
        if not path:
            raise ValueError('calibration_output: not set; give the file to write')
        if not self.fleet.single:
            raise ValueError('a learnt calibration is per robot: only with the single-robot '
                             'layout')
        learned = self.tracker.learned_calibration()
        if learned is None:
            raise ValueError('nothing learnt yet: the window needs the odometry of both '
                             'robots (fusion window)')
        Path(path).write_text(calibration_yaml(self.layout, learned,
                                               'learnt online by the uwb_relpose estimator'))
        return f'wrote {path}'

    def _on_save_calibration(self, request, response):
        try:
            response.message = self.save_calibration()
            response.success = True
        except (OSError, ValueError) as exc:
            response.success, response.message = False, str(exc)
        return response

    def destroy_node(self):
        """Write the learnt calibration (if calibration_output is set), then destroy."""
        if self.p.get('calibration_output'):
            try:
                self.get_logger().info(self.save_calibration())
            except (OSError, ValueError) as exc:
                self.get_logger().warning(f'calibration_output: not written: {exc}')
        return super().destroy_node()

    def _on_prior(self, track: RobotTrack, msg: PoseWithCovarianceStamped) -> None:
        # A prior is a relative pose of FB in FG: one in another frame (a map) is refused.
        tracker = track.tracker
        if msg.header.frame_id not in ('', self.p['host_frame']):
            tracker.rejected_inputs['prior_wrong_frame'] += 1
            return
        try:
            pos, rot = nc.pose_arrays(msg.pose.pose)
        except ValueError:
            tracker.rejected_inputs['prior_bad_orientation'] += 1
            return
        tracker.add_prior(pos, rot, np.array(msg.pose.covariance),
                          nc.to_nanoseconds(msg.header.stamp))

    def _on_timer(self) -> None:
        now = self._now()
        tracks = [t for t in self.tracks if t.tracker.buffer.newest_stamp() is not None]
        if not tracks:
            return
        # Every robot is solved at this tick, so the robots whose epochs can share a batched
        # solve get one (same answers as one solve each). A robot's solve time is then the
        # tick's, from its start to that robot's result: what its pose waited for.
        t0 = time.perf_counter()
        outputs = solve_trackers([(t.tracker, now) for t in tracks])
        for track, out in zip(tracks, outputs):
            self._emit(track, out, t0)

    # ------------------------------------------------------------------ outputs
    def _emit(self, track: RobotTrack, out, t0: float) -> None:
        """Publish a solved epoch (if fit to publish) and record the timing."""
        if out.result is None and not out.publish and out.reason == 'no_new_ranges':
            return
        track.solve_times.append(time.perf_counter() - t0)
        if out.publish:
            self._publish(track, out.stamp, out.result)
            # In-node latency: from taking the epoch's last range (or the tick) to publishing.
            track.latencies.append(time.perf_counter() - t0)

    def _publish(self, track: RobotTrack, stamp: int, res) -> None:
        msg = PoseWithCovarianceStamped()
        nc.from_nanoseconds(msg.header.stamp, stamp)
        msg.header.frame_id = self.p['host_frame']
        nc.fill_pose(msg.pose.pose, res.position, res.rotation)
        cov = 0.5 * (res.covariance + res.covariance.T)
        msg.pose.covariance = [float(v) for v in cov.ravel()]
        track.pub_pose.publish(msg)
        track.new_pose = (stamp, res)
        if self.tf_broadcaster is not None:
            self.tf_broadcaster.sendTransform(pose_transform(
                stamp, self.p['host_frame'], track.robot.tracked_frame, res.position,
                res.rotation))

    def _on_markers(self) -> None:
        frame = self.p['host_frame']
        # Robot markers live three marker periods: a robot that stops being tracked fades out
        # instead of standing still at its last pose.
        lifetime = 3.0 / self.p['marker_rate']
        arr = MarkerArray()
        arr.markers.append(markers.anchor_marker(self.layout.anchors, frame,
                                                 self.get_clock().now().to_msg()))
        for track in self.tracks:
            if track.new_pose is None:
                continue
            stamp, res = track.new_pose
            track.new_pose = None
            arr.markers.extend(markers.robot_markers(
                res, track.robot.layout.tags, track.robot.name, frame,
                markers.marker_stamp(stamp), lifetime))
        self.pub_markers.publish(arr)

    # ------------------------------------------------------------------ diagnostics
    def _on_diagnostics(self) -> None:
        t = time.monotonic()
        dt = max(t - self._diag_t, 1e-9)
        self._diag_t = t
        fqn = self.get_fully_qualified_name()
        statuses = []
        for track in self.tracks:
            accepted = track.tracker.buffer.accepted
            published = track.tracker.stats['published']
            in_rate = (accepted - track.diag_counts[0]) / dt
            pose_rate = (published - track.diag_counts[1]) / dt
            track.diag_counts = (accepted, published)
            level, message, tv = tracker_diagnostics(track.tracker, pose_rate)
            values = {'input_rate_hz': in_rate, 'pose_rate_hz': pose_rate}
            if track.robot.name:
                values['tracked_frame'] = track.robot.tracked_frame
            values.update(tv)
            if track.solve_times:
                st = np.array(track.solve_times) * 1e3
                values['solve_time_ms_median'] = float(np.median(st))
                values['solve_time_ms_max'] = float(st.max())
            if track.latencies:
                lat = np.array(track.latencies) * 1e3
                values['latency_ms_p50'] = float(np.percentile(lat, 50))
                values['latency_ms_p99'] = float(np.percentile(lat, 99))
            name = f'{fqn}: estimator' + (f' {track.robot.name}' if track.robot.name else '')
            statuses.append(nc.diagnostic_status(name, level, message, values,
                                                 hardware_id='uwb_relpose'))
        if self.guard.errors:
            # Exceptions caught in callbacks: the node's own status says so, per callback.
            values = {f'callback_errors_{k}': n for k, n in sorted(self.guard.errors.items())}
            values['last_callback_error'] = self.guard.last_error
            statuses.insert(0, nc.diagnostic_status(f'{fqn}: estimator callbacks', nc.ERROR,
                                                    f'{sum(self.guard.errors.values())} '
                                                    'exceptions caught in callbacks', values,
                                                    hardware_id='uwb_relpose'))
        if not self.fleet.single:
            # The node's own status: the ranges that reached no robot, and the whole fleet's
            # in-node latency (the figure a benchmark compares with single-robot nodes).
            values = {'robots': len(self.fleet),
                      'ranges_unrouted': sum(self.unrouted.values())}
            for reason, n in sorted(self.unrouted.items()):
                values[f'rejected_{reason}'] = n
            lat = np.concatenate([np.array(tr.latencies) for tr in self.tracks]) * 1e3
            if lat.size:
                values['latency_ms_p50'] = float(np.percentile(lat, 50))
                values['latency_ms_p99'] = float(np.percentile(lat, 99))
            worst = max(s.level[0] for s in statuses)
            level = nc.WARN if self.unrouted else nc.OK
            level = max(level, worst)
            message = (f'{len(self.fleet)} robots; ' + (
                f'{sum(self.unrouted.values())} ranges of unknown tags' if self.unrouted
                else 'every range routed'))
            statuses.insert(0, nc.diagnostic_status(f'{fqn}: estimator', level, message,
                                                    values, hardware_id='uwb_relpose'))
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        arr.status = statuses
        self.pub_diag.publish(arr)


def main(args: Optional[List[str]] = None) -> int:
    """Run the estimator node."""
    return nc.run_node(EstimatorNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
