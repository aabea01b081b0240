"""
replay_ranges: publish a recorded ranges CSV (and its truth, gravity, ...) as live topics.

    ros2 run uwb_relpose replay_ranges --ros-args -p ranges_file:=R.csv \
        [-p truth_file:=T.csv] [-p imu_file:=G.csv] [-p prior_file:=P.csv] \
        [-p odom_file:=O.csv] [-p rate_scale:=2.0] [-p loop:=true] [-p restamp:=false]

Each ranges row becomes one sensor_msgs/Range on uwb/ranges (doc/design.md conventions), each
truth row a PoseStamped on uwb/ground_truth, each gravity row a sensor_msgs/Imu on host/imu
or tracked/imu, each prior row a PoseWithCovarianceStamped on uwb/prior (frame host_frame,
diagonal covariance) and each odometry row a nav_msgs/Odometry on host/odom or tracked/odom
(frame '<robot frame>_odom', child the robot's frame), at the file's pace (scaled by
rate_scale). The node exits with 0 at the end of the files unless `loop` is set. Formats:
doc/recorded_data.md.
"""

import copy
from typing import List, Optional

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
import numpy as np
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import Imu, Range

from uwb_relpose.data.recording import (event_order, read_gravity_csv, read_odometry_csv,
                                        read_prior_csv, read_ranges_csv, read_truth_csv,
                                        RecordingError, STANDARD_GRAVITY)
from uwb_relpose.ros import node_common as nc

TICK = 0.001            # s: publishing timer period; the stamps do not depend on it
LINGER = 0.5            # s: keep spinning after the last message so DDS delivers it
MAX_WARNINGS = 10       # bad rows logged per file (all are counted)
TRUTH, IMU, PRIOR, RANGE, ODOM = 0, 1, 2, 3, 4   # event kinds (keys of ReplayRangesNode.sent)
ORDER = (TRUTH, IMU, ODOM, PRIOR, RANGE)   # at equal stamps: truth, gravity, odometry, priors


class ReplayRangesNode(Node):
    """Replay recorded UWB ranges, ground truth, gravity, priors and odometry on time."""

    NODE_NAME = 'replay_ranges'

    def __init__(self, **kwargs):
        super().__init__(self.NODE_NAME, **kwargs)
        d = nc.declare
        p = {
            'ranges_file': d(self, 'ranges_file', '', 'Ranges CSV t,tag_id,anchor_id,range'
                             '[,sigma] (doc/recorded_data.md).'),
            'truth_file': d(self, 'truth_file', '', 'Ground-truth CSV t,x,y,z,qx,qy,qz,qw '
                            'published on uwb/ground_truth (empty: none).'),
            'imu_file': d(self, 'imu_file', '', 'Gravity CSV t,frame,gx,gy,gz published as '
                          'sensor_msgs/Imu on host/imu and tracked/imu (empty: none).'),
            'prior_file': d(self, 'prior_file', '', 'Prior CSV t,x,y,z,qx,qy,qz,qw,var_x,..,'
                            'var_rz published on uwb/prior in host_frame (empty: none).'),
            'odom_file': d(self, 'odom_file', '', 'Odometry CSV t,frame,x,y,z,qx,qy,qz,qw '
                           'published as nav_msgs/Odometry on host/odom and tracked/odom '
                           '(empty: none).'),
            'rate_scale': d(self, 'rate_scale', 1.0, 'Playback speed: 2.0 = twice as fast as '
                            'recorded.', lo=0.01, hi=1000.0),
            'loop': d(self, 'loop', False, 'Start over at the end of the files instead of '
                      'exiting.'),
            'restamp': d(self, 'restamp', True, 'true: stamp = start time + (t - t0) / '
                         "rate_scale (the receivers' clock); false: the file's own t."),
            'host_frame': d(self, 'host_frame', 'host', nc.DESCRIPTIONS['host_frame']),
            'tracked_frame': d(self, 'tracked_frame', 'tracked',
                               nc.DESCRIPTIONS['tracked_frame']),
            'min_range': d(self, 'min_range', 0.0, 'Range.min_range sent (m).', lo=0.0,
                           hi=1e4),
            'max_range': d(self, 'max_range', 100.0, 'Range.max_range sent (m).', lo=0.0,
                           hi=1e4),
            'strict': d(self, 'strict', False, 'Refuse a file with any bad row (default: skip '
                        'the row with a warning).'),
            'wait_for_subscribers': d(self, 'wait_for_subscribers', 0, 'Start once uwb/ranges '
                                      'has this many subscribers (0: at once).', lo=0, hi=1000,
                                      integer=True),
            'start_delay': d(self, 'start_delay', 0.0, 'Seconds to wait before the first '
                             'message (after wait_for_subscribers).', lo=0.0, hi=3600.0),
        }
        ids = self._declare_ids()
        if not p['ranges_file']:
            raise nc.StartupError('ranges_file: not set; pass -p ranges_file:=R.csv')
        if p['max_range'] <= p['min_range']:
            raise nc.StartupError('max_range: must exceed min_range')
        try:
            self.ranges = read_ranges_csv(p['ranges_file'], *ids, strict=p['strict'])
            self.truth = read_truth_csv(p['truth_file'], strict=p['strict']) \
                if p['truth_file'] else None
            self.gravity = read_gravity_csv(p['imu_file'], strict=p['strict']) \
                if p['imu_file'] else None
            self.prior = read_prior_csv(p['prior_file'], strict=p['strict']) \
                if p['prior_file'] else None
            self.odometry = read_odometry_csv(p['odom_file'], strict=p['strict']) \
                if p['odom_file'] else None
        except RecordingError as exc:
            raise nc.StartupError(str(exc)) from None
        self.p = p
        self.skipped_rows = 0
        for rec in (self.ranges, self.truth, self.gravity, self.prior, self.odometry):
            if rec is not None:
                self._warn_problems(rec.problems)
        self._schedule()
        if not p['restamp'] and self.stamps[0] < 0:
            raise nc.StartupError('restamp: false needs times t >= 0 (ROS stamps cannot be '
                                  'negative); use restamp: true')
        self.add_on_set_parameters_callback(nc.reject_changes)
        # A burst of every pair at one stamp must not overflow a best-effort history: 4 epochs
        # of the file's distinct pairs, as nc.ranges_qos does for a layout.
        qos = copy.copy(qos_profile_sensor_data)
        qos.depth = max(qos.depth, 4 * len(set(self.frame_ids)))
        self.pub_range = self.create_publisher(Range, 'uwb/ranges', qos)
        self.pub_truth = self.create_publisher(PoseStamped, 'uwb/ground_truth', 10) \
            if self.truth is not None else None
        self.pub_imu = {}
        if self.gravity is not None:
            for frame in sorted(set(self.gravity.frame)):
                self.pub_imu[frame] = self.create_publisher(Imu, f'{frame}/imu',
                                                            qos_profile_sensor_data)
        self.pub_odom = {}
        if self.odometry is not None:
            for frame in sorted(set(self.odometry.frame)):
                self.pub_odom[frame] = self.create_publisher(Odometry, f'{frame}/odom',
                                                             qos_profile_sensor_data)
        # A prior is state, not a sensor stream: reliable, as the estimator subscribes.
        self.pub_prior = self.create_publisher(PoseWithCovarianceStamped, 'uwb/prior', 10) \
            if self.prior is not None else None
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.sent = {TRUTH: 0, IMU: 0, PRIOR: 0, RANGE: 0}
        if self.odometry is not None:      # a key only with an odometry file
            self.sent[ODOM] = 0
        self.loops = 0
        self.played = False
        self._finished_at = None
        self._start = None              # node-clock ns of the first event of this loop
        self._wait_since = None
        self._next = 0
        self.timer = self.create_timer(TICK, self._on_tick)
        self.diag_timer = self.create_timer(1.0, self._on_diagnostics)
        span = (self.stamps[-1] - self.stamps[0]) * 1e-9
        self.get_logger().info(
            f'replaying {len(self.ranges)} ranges'
            + (f', {len(self.truth)} truth poses' if self.truth is not None else '')
            + (f', {len(self.gravity)} gravity rows' if self.gravity is not None else '')
            + (f', {len(self.prior)} priors' if self.prior is not None else '')
            + (f', {len(self.odometry)} odometry rows' if self.odometry is not None else '')
            + f' over {span:.1f} s at x{p["rate_scale"]:g}'
            + (' (restamped)' if p['restamp'] else ' (file stamps)')
            + (', looping' if p['loop'] else ''))

    def _declare_ids(self):
        """Declare the optional layout ids: when given, rows with other ids are skipped."""
        out = []
        for name in ('tag_ids', 'anchor_ids'):
            try:
                value = self.declare_parameter(name, Parameter.Type.STRING_ARRAY, nc.descriptor(
                    name, nc.DESCRIPTIONS[name] + ' Optional here: rows with other ids are '
                    'skipped (without it they are published and the estimator rejects them).')
                ).value
            except Exception as exc:
                raise nc.StartupError(f'{name}: {exc}; give a list (see config/layout.yaml)') \
                    from None
            out.append(None if value is None else list(value))
        return out

    def _warn_problems(self, problems) -> None:
        self.skipped_rows += len(problems)
        for prob in problems[:MAX_WARNINGS]:
            self.get_logger().warning(f'{prob}')
        if len(problems) > MAX_WARNINGS:
            self.get_logger().warning(f'{problems[0].path}: {len(problems) - MAX_WARNINGS} '
                                      'more bad rows skipped')

    def _schedule(self) -> None:
        """Merge the files into one event list ordered by stamp (file order within a kind)."""
        streams = {TRUTH: self.truth, IMU: self.gravity, PRIOR: self.prior, RANGE: self.ranges,
                   ODOM: self.odometry}
        kinds = [k for k in ORDER if streams[k] is not None]
        stream, self.index, self.stamps = event_order(*(streams[k].stamp_ns for k in kinds))
        self.kinds = np.array(kinds)[stream]
        self.frame_ids = self.ranges.frame_ids()
        self.variance = self.ranges.variance()
        n = len(self.stamps)
        span = int(self.stamps[-1] - self.stamps[0])
        # Between loops: one mean event spacing, so the last and first events do not coincide.
        self._loop_gap = span // (n - 1) if n > 1 and span > 0 else 100_000_000

    # ------------------------------------------------------------------ playback
    def _now(self) -> int:
        return self.get_clock().now().nanoseconds

    def _scaled(self, dt_ns) -> int:
        return int(round(dt_ns / self.p['rate_scale']))

    def finished(self, linger: float = LINGER) -> bool:
        """Return True once the files are played and `linger` seconds have passed."""
        return self.played and self._now() - self._finished_at >= linger * 1e9

    def _ready(self, now: int) -> bool:
        """Return True when the start conditions (subscribers, start_delay) are met."""
        if self.pub_range.get_subscription_count() < self.p['wait_for_subscribers']:
            return False
        if self._wait_since is None:
            self._wait_since = now
        return now - self._wait_since >= self.p['start_delay'] * 1e9

    def _on_tick(self) -> None:
        if self.played:
            return
        now = self._now()
        if self._start is None:
            if not self._ready(now):
                return
            self._start = now
        t0 = int(self.stamps[0])
        while self._next < len(self.stamps):
            k = self._next
            due = self._start + self._scaled(int(self.stamps[k]) - t0)
            if due > now:
                return
            stamp = due if self.p['restamp'] else int(self.stamps[k])
            self._publish(int(self.kinds[k]), int(self.index[k]), stamp)
            self._next += 1
        if self.p['loop']:
            self.loops += 1
            self._next = 0
            self._start += self._scaled(int(self.stamps[-1]) - t0 + self._loop_gap)
            return
        self.played = True
        self._finished_at = now
        self.timer.cancel()
        odom = f', {self.sent[ODOM]} odometry messages' if ODOM in self.sent else ''
        self.get_logger().info(
            f'end of file: {self.sent[RANGE]} ranges, {self.sent[TRUTH]} truth poses, '
            f'{self.sent[IMU]} gravity messages, {self.sent[PRIOR]} priors{odom} published')

    def _publish(self, kind: int, i: int, stamp: int) -> None:
        if kind == RANGE:
            msg = Range()
            msg.header.frame_id = self.frame_ids[i]
            msg.radiation_type = 0
            msg.field_of_view = 0.0
            msg.min_range = float(self.p['min_range'])
            msg.max_range = float(self.p['max_range'])
            msg.range = float(self.ranges.range[i])
            msg.variance = float(self.variance[i])
            pub = self.pub_range
        elif kind == TRUTH:
            msg = PoseStamped()
            msg.header.frame_id = self.p['host_frame']
            pos, q = self.truth.position[i], self.truth.quaternion[i]
            msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v)
                                                                             for v in pos)
            (msg.pose.orientation.x, msg.pose.orientation.y, msg.pose.orientation.z,
             msg.pose.orientation.w) = (float(v) for v in q)
            pub = self.pub_truth
        elif kind == PRIOR:
            msg = PoseWithCovarianceStamped()
            msg.header.frame_id = self.p['host_frame']
            pos, q = self.prior.position[i], self.prior.quaternion[i]
            pose = msg.pose.pose
            pose.position.x, pose.position.y, pose.position.z = (float(v) for v in pos)
            (pose.orientation.x, pose.orientation.y, pose.orientation.z,
             pose.orientation.w) = (float(v) for v in q)
            msg.pose.covariance = [float(v) for v in self.prior.covariance[i].ravel()]
            pub = self.pub_prior
        elif kind == ODOM:
            robot = self.odometry.frame[i]
            frame = self.p['host_frame' if robot == 'host' else 'tracked_frame']
            msg = Odometry()
            msg.header.frame_id = f'{frame}_odom'
            msg.child_frame_id = frame
            pos, q = self.odometry.position[i], self.odometry.quaternion[i]
            pose = msg.pose.pose
            pose.position.x, pose.position.y, pose.position.z = (float(v) for v in pos)
            (pose.orientation.x, pose.orientation.y, pose.orientation.z,
             pose.orientation.w) = (float(v) for v in q)
            pub = self.pub_odom[robot]
        else:
            frame = self.gravity.frame[i]
            msg = Imu()
            msg.header.frame_id = self.p['host_frame' if frame == 'host' else 'tracked_frame']
            # At rest an accelerometer reads the reaction to gravity: +g along the up axis.
            g = STANDARD_GRAVITY * self.gravity.up[i]
            (msg.linear_acceleration.x, msg.linear_acceleration.y,
             msg.linear_acceleration.z) = (float(v) for v in g)
            # sensor_msgs/Imu: element 0 = -1 means "no estimate" (orientation, angular rate).
            msg.orientation_covariance[0] = -1.0
            msg.angular_velocity_covariance[0] = -1.0
            pub = self.pub_imu[frame]
        nc.from_nanoseconds(msg.header.stamp, stamp)
        pub.publish(msg)
        self.sent[kind] += 1

    # ------------------------------------------------------------------ diagnostics
    def _on_diagnostics(self) -> None:
        n = len(self.stamps)
        values = {'ranges_sent': self.sent[RANGE], 'truth_sent': self.sent[TRUTH],
                  'imu_sent': self.sent[IMU], 'prior_sent': self.sent[PRIOR],
                  'odom_sent': self.sent.get(ODOM, 0),
                  'progress': self._next / n if n else 1.0,
                  'loops': self.loops, 'bad_rows_skipped': self.skipped_rows,
                  'rate_scale': self.p['rate_scale'], 'restamp': self.p['restamp']}
        level, message = nc.OK, 'replaying'
        if self._start is None:
            message = 'waiting for subscribers'
        elif self.played:
            message = 'end of file'
        if self.skipped_rows:
            level, message = nc.WARN, f'{message}; {self.skipped_rows} bad rows skipped'
        self.pub_diag.publish(nc.diagnostic_array(
            self, f'{self.get_fully_qualified_name()}: replay', level, message, values,
            hardware_id='uwb_relpose_replay'))


def main(args: Optional[List[str]] = None) -> int:
    """Run the replay node until the end of the files (or Ctrl-C); 2 on a start-up error."""
    return nc.run_node(ReplayRangesNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
