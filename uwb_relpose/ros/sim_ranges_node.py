"""
sim_ranges: publish simulated UWB ranges (one sensor_msgs/Range per pair) and the true pose.

Optionally also both robots' gravity (host/imu, tracked/imu at imu_rate) and odometry
(host/odom, tracked/odom at odom_rate: each robot's pose in its own odometry frame, the
host moving in the world as host_motion says, the relative motion unchanged).
"""

from typing import List, Optional

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
import numpy as np
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import Imu, Range

from uwb_relpose.core import geometry
from uwb_relpose.data.sim import (gravity_up, HOST_MOTIONS, host_pose, Motion, MotionConfig,
                                  MOTIONS, noisy_odometry, OdometryConfig, RangeSimulator,
                                  SCHEDULES)
from uwb_relpose.ros import node_common as nc


class SimRangesNode(Node):
    """Simulated two-way ranging between the tracked robot's tags and the host's anchors."""

    NODE_NAME = 'sim_ranges'

    def __init__(self, **kwargs):
        super().__init__(self.NODE_NAME, **kwargs)
        p = {}
        p['host_frame'] = nc.declare(self, 'host_frame', 'host', nc.DESCRIPTIONS['host_frame'])
        p['tracked_frame'] = nc.declare(self, 'tracked_frame', 'tracked',
                                        nc.DESCRIPTIONS['tracked_frame'])
        self.fleet = nc.declare_fleet(self, p['tracked_frame'])
        p['rate'] = nc.declare(self, 'rate', 10.0, 'Ranging epochs per second (Hz): every '
                               'tag-anchor pair is measured once per epoch.', lo=0.1, hi=1000.0)
        p['range_sigma'] = nc.declare(self, 'range_sigma', 0.05, 'Std of the Gaussian range '
                                      'noise (m); also sent as variance = sigma^2.', lo=0.0,
                                      hi=10.0)
        p['min_range'] = nc.declare(self, 'min_range', 0.0, 'Range.min_range sent (m).', lo=0.0,
                                    hi=1e4)
        p['max_range'] = nc.declare(self, 'max_range', 100.0, 'Range.max_range sent (m); '
                                    'longer true ranges are not published (out of radio '
                                    'reach).', lo=0.0, hi=1e4)
        p['schedule'] = nc.declare(self, 'schedule', 'spread', "'burst': all pairs at the epoch "
                                   "time; 'spread': pairs one after another over the epoch, "
                                   'as a two-way-ranging schedule does.')
        p['seed'] = nc.declare(self, 'seed', 0, 'Random seed (noise and random walk).', lo=0,
                               hi=2**31 - 1, integer=True)
        p['nlos_probability'] = nc.declare(self, 'nlos_probability', 0.0, 'Probability that a '
                                           'range is a non-line-of-sight outlier (longer).',
                                           lo=0.0, hi=1.0)
        p['nlos_mean'] = nc.declare(self, 'nlos_mean', 1.0, 'Mean extra length (m) of an NLOS '
                                    'outlier (exponential, one-sided).', lo=0.001, hi=100.0)
        p['dropout_probability'] = nc.declare(self, 'dropout_probability', 0.0, 'Probability '
                                              'that a range is not delivered.', lo=0.0, hi=1.0)
        p['link_bias_sigma'] = nc.declare(self, 'link_bias_sigma', 0.0, 'Std (m) of random '
                                          'constant per-link biases drawn from the seed.',
                                          lo=0.0, hi=10.0)
        p['calibration_file'] = nc.declare(self, 'calibration_file', '', 'Optional link '
                                           'calibration params file: its biases and sigmas '
                                           'are simulated (overrides link_bias_sigma).')
        p['imu_rate'] = nc.declare(self, 'imu_rate', 0.0, 'Rate (Hz) of simulated host/imu and '
                                   'tracked/imu (0: none).', lo=0.0, hi=1000.0)
        p['imu_noise'] = nc.declare(self, 'imu_noise', 0.01, 'Tilt noise (rad) of each '
                                    'simulated gravity direction.', lo=0.0, hi=1.0)
        oc = OdometryConfig()
        p['odom_rate'] = nc.declare(self, 'odom_rate', oc.rate, 'Rate (Hz) of simulated '
                                    'host/odom and tracked/odom (nav_msgs/Odometry: each '
                                    "robot's pose in its own odometry frame; 0: none).",
                                    lo=0.0, hi=1000.0)
        p['odom_translation_noise'] = nc.declare(
            self, 'odom_translation_noise', oc.translation_noise, 'Std of each axis of an '
            "odometry increment's position error, as a fraction of the distance travelled in "
            'it.', lo=0.0, hi=1.0)
        p['odom_rotation_noise'] = nc.declare(
            self, 'odom_rotation_noise', oc.rotation_noise, 'Std of each axis of an odometry '
            "increment's rotation error (rad per sqrt(s): 0.0035 is 0.2 deg over 1 s).",
            lo=0.0, hi=1.0)
        p['odom_yaw_drift'] = nc.declare(self, 'odom_yaw_drift', oc.yaw_drift, 'Constant '
                                         "yaw-rate error (rad/s) of each robot's odometry "
                                         'about its body z axis.', lo=-1.0, hi=1.0)
        p['host_motion'] = nc.declare(self, 'host_motion', oc.host_motion, 'World motion of '
                                      f'the host seen by the odometry: {HOST_MOTIONS} (the '
                                      'relative motion stays the same).')
        p['host_radius'] = nc.declare(self, 'host_radius', oc.host_radius, 'Radius (m) of the '
                                      "host's circle (host_motion circle).", lo=0.1, hi=1e4)
        p['host_speed'] = nc.declare(self, 'host_speed', oc.host_speed, 'Speed (m/s) of the '
                                     'host along its circle (negative: clockwise).', lo=-100.0,
                                     hi=100.0)
        mc = MotionConfig()
        p['motion'] = nc.declare(self, 'motion', mc.motion, f'True relative motion: {MOTIONS}.')
        texts = {
            'position': 'Static pose position / random-walk start [x, y, z] (m) in FG.',
            'rpy': 'Static orientation [roll, pitch, yaw] (rad) of FB in FG.',
            'radius': 'Circle/helix horizontal radius (m).',
            'angular_speed': 'Circle/helix angular speed about the host (rad/s).',
            'altitude': 'Circle/helix mean altitude (m) in FG.',
            'z_amplitude': 'Helix altitude swing (m); random walk altitude band is twice it.',
            'z_period': 'Helix altitude period (s).',
            'tilt_amplitude': 'Roll/pitch swing of the tracked robot (rad).',
            'walk_speed': 'Random walk typical speed (m/s).',
            'walk_time_constant': 'Random walk velocity correlation time (s).',
            'min_distance': 'Random walk minimum horizontal distance (m).',
            'max_distance': 'Random walk maximum horizontal distance (m).',
        }
        # With N robots, robot k follows the same motion turned by 2 pi k / N about the
        # host's z axis, so the robots are spread around the host instead of colliding.
        fields = {}
        for name, text in texts.items():
            default = getattr(mc, name)
            if isinstance(default, tuple):
                default = [float(v) for v in default]
            fields[name] = nc.declare(self, name, default, text)
        for name in ('position', 'rpy'):
            fields[name] = tuple(fields[name])
        if p['schedule'] not in SCHEDULES:
            raise nc.StartupError(f"schedule: must be one of {SCHEDULES}, got {p['schedule']!r}")
        if p['max_range'] <= p['min_range']:
            raise nc.StartupError('max_range: must exceed min_range')
        try:
            self.odom_cfg = OdometryConfig.from_parameters(p)
        except ValueError as exc:
            raise nc.StartupError(str(exc)) from None
        if p['calibration_file'] and not self.fleet.single:
            raise nc.StartupError('calibration_file: a link calibration is per robot and not '
                                  'supported with `robots` yet; leave it empty')
        self.robots = []
        n_robots = len(self.fleet)
        try:
            for k, robot in enumerate(self.fleet.robots):
                self.robots.append(SimRobot(self, robot, k, n_robots, p, fields))
        except ValueError as exc:
            raise nc.StartupError(str(exc)) from None
        self.p = p
        for robot in self.fleet.robots:
            for w in robot.layout.check(6):
                self.get_logger().warning(f'{robot.name}: {w}' if robot.name else w)
        self.add_on_set_parameters_callback(nc.reject_changes)
        self.pub_range = self.create_publisher(Range, 'uwb/ranges', nc.ranges_qos(self.fleet))
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.imu_rng = np.random.default_rng(p['seed'] + 3)
        if p['imu_rate'] > 0.0:
            self.pub_host_imu = self.create_publisher(Imu, 'host/imu', qos_profile_sensor_data)
            self.imu_timer = self.create_timer(1.0 / p['imu_rate'], self._on_imu)
        self.odom_sent = 0
        if p['odom_rate'] > 0.0:
            self.odom_rng = np.random.default_rng(p['seed'] + 4)
            self.host_odom = OdometryTrack()
            self.pub_host_odom = self.create_publisher(Odometry, 'host/odom',
                                                       qos_profile_sensor_data)
            self.odom_timer = self.create_timer(1.0 / p['odom_rate'], self._on_odom)
        # Spread schedule: the pairs of every robot one after another over the epoch, as one
        # two-way-ranging schedule shared by the robots would measure them.
        self.slots = [(r, k) for r in self.robots for k in range(len(r.pairs))]
        self.t0 = self._now()
        self.sent = 0
        self.out_of_reach = 0
        self.dropped = 0
        self._slot = 0
        period = 1.0 / p['rate']
        if p['schedule'] == 'burst':
            self.timer = self.create_timer(period, self._on_burst)
        else:
            self.timer = self.create_timer(period / len(self.slots), self._on_slot)
        self.diag_timer = self.create_timer(1.0, self._on_diagnostics)
        who = '' if self.fleet.single else f' for {n_robots} robots'
        odom = '' if p['odom_rate'] <= 0.0 else (f", odometry at {p['odom_rate']:g} Hz (host "
                                                 f"{p['host_motion']})")
        self.get_logger().info(
            f"publishing {len(self.slots)} ranges per epoch{who} at {p['rate']:g} Hz "
            f"({p['schedule']}), motion {p['motion']}, sigma {p['range_sigma']:g} m{odom}")

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _on_burst(self) -> None:
        now = self._now()
        for robot in self.robots:
            pos, rot = robot.pose(now - self.t0)
            d = robot.sim.ranges(pos, rot)
            self._publish_truth(robot, now, pos, rot)
            for k, (i, j) in enumerate(robot.pairs):
                self._publish_range(robot, k, d[i, j], now)

    def _on_slot(self) -> None:
        # One pair per slot: its range comes from the pose at its own measurement time.
        now = self._now()
        robot, k = self.slots[self._slot]
        self._slot = (self._slot + 1) % len(self.slots)
        pos, rot = robot.pose(now - self.t0)
        i, j = robot.pairs[k]
        d = robot.sim.ranges(pos, rot)
        if k == 0:
            self._publish_truth(robot, now, pos, rot)
        self._publish_range(robot, k, d[i, j], now)

    def _on_imu(self) -> None:
        now = self._now()
        for n, robot in enumerate(self.robots):
            _, rot = robot.pose(now - self.t0)
            host_up, tracked_up = gravity_up(rot, self.p['imu_noise'], self.imu_rng)
            if n == 0:                      # the host is level: one host/imu for all robots
                self._publish_imu(self.pub_host_imu, self.p['host_frame'], host_up, now)
            self._publish_imu(robot.pub_imu, robot.robot.tracked_frame, tracked_up, now)

    def _publish_imu(self, pub, frame: str, up, now: float) -> None:
        msg = Imu()
        nc.from_seconds(msg.header.stamp, now)
        msg.header.frame_id = frame
        msg.orientation_covariance[0] = -1.0           # no orientation: gravity only
        a = 9.80665 * up                               # an accelerometer at rest reads +g up
        msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z = (
            float(v) for v in a)
        var = (9.80665 * self.p['imu_noise']) ** 2
        msg.linear_acceleration_covariance = [var, 0.0, 0.0, 0.0, var, 0.0, 0.0, 0.0, var]
        pub.publish(msg)

    def _on_odom(self) -> None:
        # The host's world pose A, each tracked robot's B = A T: their odometry steps.
        now = self._now()
        t = now - self.t0
        a_pos, a_rot = host_pose(self.odom_cfg, t)
        pose = self.host_odom.step(t, a_pos, a_rot, self.odom_cfg, self.odom_rng)
        self._publish_odom(self.pub_host_odom, self.p['host_frame'], pose, now)
        for robot in self.robots:
            pos, rot = robot.pose(t)
            pose = robot.odom.step(t, a_pos + a_rot @ pos, a_rot @ rot, self.odom_cfg,
                                   self.odom_rng)
            self._publish_odom(robot.pub_odom, robot.robot.tracked_frame, pose, now)

    def _publish_odom(self, pub, frame: str, pose, now: float) -> None:
        msg = Odometry()
        nc.from_seconds(msg.header.stamp, now)
        msg.header.frame_id = f'{frame}_odom'
        msg.child_frame_id = frame
        nc.fill_pose(msg.pose.pose, *pose)
        pub.publish(msg)
        self.odom_sent += 1

    def _publish_range(self, robot: 'SimRobot', k: int, value: float, stamp: float) -> None:
        if not np.isfinite(value):
            self.dropped += 1
            return
        if robot.extra_sigma is not None:
            i, j = robot.pairs[k]
            value = abs(value + self.imu_rng.normal() * robot.extra_sigma[i, j])
        if not self.p['min_range'] <= value <= self.p['max_range']:
            self.out_of_reach += 1
            return
        msg = Range()
        nc.from_seconds(msg.header.stamp, stamp)
        msg.header.frame_id = robot.frame_ids[k]
        msg.radiation_type = 0
        msg.field_of_view = 0.0
        msg.min_range = float(self.p['min_range'])
        msg.max_range = float(self.p['max_range'])
        msg.range = float(value)
        msg.variance = float(self.p['range_sigma']) ** 2
        self.pub_range.publish(msg)
        self.sent += 1

    def _publish_truth(self, robot: 'SimRobot', stamp: float, pos, rot) -> None:
        msg = PoseStamped()
        nc.from_seconds(msg.header.stamp, stamp)
        msg.header.frame_id = self.p['host_frame']
        nc.fill_pose(msg.pose, pos, rot)
        robot.pub_truth.publish(msg)

    def _on_diagnostics(self) -> None:
        values = {'ranges_sent': self.sent, 'out_of_reach': self.out_of_reach,
                  'dropped': self.dropped,
                  'rate_hz': self.p['rate'], 'motion': self.p['motion'],
                  'range_sigma_m': self.p['range_sigma']}
        if self.p['odom_rate'] > 0.0:
            values['odom_sent'] = self.odom_sent
        self.pub_diag.publish(nc.diagnostic_array(
            self, f'{self.get_fully_qualified_name()}: simulation', nc.OK, 'simulating',
            values, hardware_id='uwb_relpose_sim'))


class SimRobot:
    """One simulated tracked robot: its motion, range simulator and per-robot publishers."""

    def __init__(self, node: Node, robot, index: int, count: int, p: dict, fields: dict):
        self.robot = robot
        layout = robot.layout
        seed = p['seed'] + 10 * index           # robot 0 keeps the single-robot seeds
        self.motion = Motion(MotionConfig(motion=p['motion'], **fields), seed=seed)
        self.turn = geometry.so3_exp(np.array([0.0, 0.0, 2.0 * np.pi * index / count]))
        rng = np.random.default_rng(seed + 2)
        bias = rng.normal(size=(layout.m, layout.n)) * p['link_bias_sigma']
        sigma = p['range_sigma']
        self.extra_sigma = None
        cal = nc.load_calibration(layout, p['calibration_file'])
        if cal is not None:
            bias = cal.bias
            # A calibrated link sigma is simulated by adding the missing variance.
            self.extra_sigma = np.sqrt(np.maximum(np.nan_to_num(cal.sigma, nan=sigma) ** 2
                                                  - sigma ** 2, 0.0))
        self.sim = RangeSimulator(layout, sigma, seed=seed + 1, bias=bias,
                                  nlos_probability=p['nlos_probability'],
                                  nlos_mean=p['nlos_mean'],
                                  dropout_probability=p['dropout_probability'])
        self.pairs = self.sim.pair_order()
        self.frame_ids = [f'{layout.tag_ids[i]}:{layout.anchor_ids[j]}' for i, j in self.pairs]
        self.pub_truth = node.create_publisher(PoseStamped, robot.topic('uwb/ground_truth'), 10)
        self.pub_imu = None
        if p['imu_rate'] > 0.0:
            self.pub_imu = node.create_publisher(Imu, robot.topic('tracked/imu'),
                                                 qos_profile_sensor_data)
        self.odom = OdometryTrack()
        self.pub_odom = None
        if p['odom_rate'] > 0.0:
            self.pub_odom = node.create_publisher(Odometry, robot.topic('tracked/odom'),
                                                  qos_profile_sensor_data)

    def pose(self, t: float):
        """Return the true (position, rotation) of this robot in FG at time t."""
        pos, rot = self.motion.pose(t)
        return self.turn @ pos, self.turn @ rot


class OdometryTrack:
    """One robot's simulated odometry, step by step: its last true world pose and odometry."""

    def __init__(self):
        self.t = None
        self.world = None               # (position, rotation) at t
        self.pose = (np.zeros(3), np.eye(3))   # in the odometry frame (its first pose)

    def step(self, t: float, position, rotation, cfg: OdometryConfig, rng):
        """Advance to the true world pose at t; return the odometry pose (position, rotation)."""
        if self.t is not None:
            t = max(t, self.t)          # a clock that steps back: an increment of dt = 0
            # Pose 1 of a two-pose odometry from the identity is the noisy increment.
            d_pos, d_rot = noisy_odometry([self.t, t], [self.world[0], position],
                                          [self.world[1], rotation], cfg, rng)
            p, r = self.pose
            self.pose = (p + r @ d_pos[1], r @ d_rot[1])
        self.t, self.world = t, (np.asarray(position, float), np.asarray(rotation, float))
        return self.pose


def main(args: Optional[List[str]] = None) -> int:
    """Run the sim_ranges node."""
    return nc.run_node(SimRangesNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
