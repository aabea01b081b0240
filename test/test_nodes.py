"""In-process node tests: private rclpy context, real publishers and subscribers over DDS."""

from typing import Optional

import numpy as np
import pytest

import ros_helpers  # noqa: F401 (first: the network-safe env, and a skip without rclpy)

from diagnostic_msgs.msg import DiagnosticArray  # noqa: I100
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from rclpy.parameter import Parameter
from sensor_msgs.msg import Range

from uwb_relpose import Layout
from uwb_relpose.core import geometry
from uwb_relpose.core.model import predict_ranges
from uwb_relpose.ros import node_common as nc
from uwb_relpose.ros.estimator_node import EstimatorNode
from uwb_relpose.ros.sim_ranges_node import SimRangesNode

LAYOUT = Layout.regular(2.5, 2.5)
TRUE_POS = np.array([9.0, 3.0, 1.5])
TRUE_ROT = geometry.so3_exp(np.array([0.1, -0.2, 0.8]))


def layout_params(layout=LAYOUT):
    return [Parameter(k, value=v) for k, v in layout.to_parameters().items()]


class Feeder:
    """A test node that publishes ranges and records poses and diagnostics."""

    def __init__(self, ros):
        self.node = ros.add(rclpy_node(ros, 'feeder'))
        self.pub = self.node.create_publisher(Range, 'uwb/ranges', nc.ranges_qos(LAYOUT))
        self.poses = []
        self.diags = []
        self.node.create_subscription(PoseWithCovarianceStamped, 'uwb/pose',
                                      self.poses.append, 100)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self.diags.append, 100)

    def now(self):
        return self.node.get_clock().now().nanoseconds * 1e-9

    def send(self, frame_id, value, stamp: Optional[float] = None, variance=0.0, lo=0.0,
             hi=100.0):
        msg = Range()
        nc.from_seconds(msg.header.stamp, self.now() if stamp is None else stamp)
        msg.header.frame_id = frame_id
        msg.range, msg.variance, msg.min_range, msg.max_range = value, variance, lo, hi
        self.pub.publish(msg)

    def send_epoch(self, pos=TRUE_POS, rot=TRUE_ROT, stamp: Optional[float] = None, noise=0.0,
                   rng: Optional[np.random.Generator] = None):
        d = predict_ranges(LAYOUT.tags, LAYOUT.anchors, pos, rot)
        if noise:
            d = d + rng.normal(size=d.shape) * noise
        t = self.now() if stamp is None else stamp
        for i, tag in enumerate(LAYOUT.tag_ids):
            for j, anc in enumerate(LAYOUT.anchor_ids):
                self.send(f'{tag}:{anc}', float(d[i, j]), stamp=t)
        return t


def rclpy_node(ros, name):
    from rclpy.node import Node
    return Node(name, context=ros.context)


def make_estimator(ros, **params):
    over = layout_params() + [Parameter(k, value=v) for k, v in params.items()]
    return ros.add(EstimatorNode(context=ros.context, parameter_overrides=over))


def wait_connected(ros, feeder, est):
    assert ros.spin_until(lambda: feeder.pub.get_subscription_count() > 0
                          and est.pub_pose.get_subscription_count() > 0, 10.0)


def test_each_bad_message_is_rejected_counted_and_the_node_keeps_publishing(ros):
    est = make_estimator(ros)
    feeder = Feeder(ros)
    wait_connected(ros, feeder, est)
    now = feeder.now()
    bad = [('t0a0', 10.0, {}, 'malformed_frame_id'), ('t7:a0', 10.0, {}, 'unknown_tag'),
           ('t0:zz', 10.0, {}, 'unknown_anchor'), ('t0:a0', float('nan'), {}, 'nan_range'),
           ('t0:a0', float('inf'), {}, 'inf_range'), ('t0:a0', -1.0, {}, 'negative_range'),
           ('t0:a0', 500.0, {}, 'out_of_interval'),
           ('t0:a0', 10.0, {'variance': -1.0}, 'bad_variance'),
           ('t0:a0', 10.0, {'stamp': now + 100.0}, 'future_stamp')]
    for frame_id, value, kw, _ in bad:
        feeder.send(frame_id, value, **kw)
    feeder.send_epoch()
    assert ros.spin_until(lambda: len(feeder.poses) >= 1 and sum(
        est.buffer.rejected.values()) >= len(bad), 5.0)
    for *_, reason in bad:
        assert est.buffer.rejected[reason] >= 1, reason
    feeder.send_epoch()
    assert ros.spin_until(lambda: len(feeder.poses) >= 2, 5.0), 'stopped publishing'
    # The counts are reported by reason on /diagnostics.
    assert ros.spin_until(lambda: any(
        kv.key == 'rejected_nan_range' for d in feeder.diags for s in d.status
        for kv in s.values), 3.0)
    # And the last pose's single-fault protection: the paper layout's 12 ranges leave a
    # fault the test would miss that moves the pose far beyond 3 sigma (test_faults).
    assert ros.spin_until(lambda: any(
        kv.key == 'fault_protected' and kv.value == 'False' for d in feeder.diags
        for s in d.status for kv in s.values), 3.0)


def test_estimator_reinitialises_after_a_gap_and_a_clock_reset(ros):
    est = make_estimator(ros, warm_start_timeout=0.5)
    feeder = Feeder(ros)
    wait_connected(ros, feeder, est)
    feeder.send_epoch()
    assert ros.spin_until(lambda: len(feeder.poses) == 1, 5.0)
    far_pos, far_rot = np.array([-4.0, 7.0, -1.0]), geometry.so3_exp(np.array([2.0, 0.5, 0.0]))
    ros.spin_for(0.7)                                  # longer than warm_start_timeout
    feeder.send_epoch(far_pos, far_rot)
    assert ros.spin_until(lambda: len(feeder.poses) == 2, 5.0)
    pos, rot = nc.pose_arrays(feeder.poses[1].pose.pose)
    assert np.allclose(pos, far_pos, atol=1e-4)
    # A publisher restart with an older clock: the buffer starts over and solving resumes.
    feeder.send_epoch(stamp=feeder.now() - 30.0)
    assert ros.spin_until(lambda: len(feeder.poses) == 3, 5.0)
    assert est.buffer.clock_resets == 1
    assert np.allclose(nc.pose_arrays(feeder.poses[2].pose.pose)[0], TRUE_POS, atol=1e-4)


def _two_tag_epoch(ros, **params):
    """Start an estimator and send one epoch of two tags' ranges; return (est, feeder)."""
    est = make_estimator(ros, epoch_mode='timer', rate=20.0, **params)
    feeder = Feeder(ros)
    wait_connected(ros, feeder, est)
    d = predict_ranges(LAYOUT.tags, LAYOUT.anchors, TRUE_POS, TRUE_ROT)
    # Two tags only: rotation about their line is unobservable (paper III.C).
    for i in range(2):
        for j, anc in enumerate(LAYOUT.anchor_ids):
            feeder.send(f'{LAYOUT.tag_ids[i]}:{anc}', float(d[i, j]))
    return est, feeder


def test_unobservable_epoch_is_withheld_when_publish_unobservable_is_off(ros):
    est, feeder = _two_tag_epoch(ros, publish_unobservable=False)
    assert ros.spin_until(lambda: est.skips['unobservable'] >= 1, 5.0)
    assert not feeder.poses
    assert ros.spin_until(lambda: any(
        kv.key == 'skipped_unobservable' for d in feeder.diags for s in d.status
        for kv in s.values), 3.0)


def test_unobservable_epoch_is_published_with_the_declared_variance_and_named(ros):
    _, feeder = _two_tag_epoch(ros, unobservable_variance=1e5)
    assert ros.spin_until(lambda: len(feeder.poses) >= 1, 5.0)
    cov = np.array(feeder.poses[0].pose.covariance).reshape(6, 6)
    # The rotation about the tag line carries the declared variance (a mixture of minima
    # along that line may spread it over their slightly different axes: half at least).
    assert np.linalg.eigvalsh(cov)[-1] >= 0.5e5
    assert ros.spin_until(lambda: any(
        kv.key == 'unobservable' and 'unobservable direction' in kv.value
        for d in feeder.diags for s in d.status for kv in s.values), 3.0)


@pytest.mark.parametrize('name, value, needle', [
    ('tag_positions', [0.0, 1.0, 0.0, 1.0], 'tag_positions'),
    ('tag_ids', ['t0', 't1'], 'tag_ids'),
    ('anchor_ids', ['a0', 'a0', 'a2', 'a3'], 'duplicate'),
    ('tag_positions', [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 2.0, 0.0, 0.0], 'collinear'),
    ('tag_positions', [float('nan')] + [0.0] * 8, 'NaN'),
    ('epoch_mode', 'sometimes', 'epoch_mode'),
    ('loss', 'l1', 'loss'),
    ('range_sigma', -1.0, 'range_sigma'),
    ('max_residual_rms', 0.0, 'max_residual_rms'),
])
def test_bad_parameters_fail_at_startup_with_one_line_naming_them(ros, name, value, needle):
    over = [p for p in layout_params() if p.name != name] + [Parameter(name, value=value)]
    with pytest.raises(nc.StartupError) as err:
        EstimatorNode(context=ros.context, parameter_overrides=over)
    text = str(err.value)
    assert needle in text and '\n' not in text


def test_missing_layout_fails_at_startup_naming_the_params_file(ros):
    with pytest.raises(nc.StartupError, match='tag_ids: not set'):
        SimRangesNode(context=ros.context)


def test_sim_ranges_publishes_one_range_per_pair_per_epoch_with_the_conventions(ros):
    over = layout_params() + [Parameter('schedule', value='burst'),
                              Parameter('motion', value='static'),
                              Parameter('rate', value=20.0), Parameter('seed', value=3)]
    sim = ros.add(SimRangesNode(context=ros.context, parameter_overrides=over))
    rec = ros.add(rclpy_node(ros, 'recorder'))
    ranges, truth = [], []
    rec.create_subscription(Range, 'uwb/ranges', ranges.append, nc.ranges_qos(LAYOUT))
    rec.create_subscription(PoseStamped, 'uwb/ground_truth', truth.append, 10)
    assert ros.spin_until(lambda: len(ranges) >= 36 and truth, 10.0)
    stamp = ranges[-1].header.stamp
    epoch = [r for r in ranges if r.header.stamp == stamp]
    want = {f'{t}:{a}' for t in LAYOUT.tag_ids for a in LAYOUT.anchor_ids}
    assert sorted(r.header.frame_id for r in epoch) == sorted(want)
    pos, rot = nc.pose_arrays(truth[-1].pose)
    assert truth[-1].header.frame_id == 'host'
    d = predict_ranges(LAYOUT.tags, LAYOUT.anchors, pos, rot)
    for r in epoch:
        i, j = (LAYOUT.tag_index(r.header.frame_id.split(':')[0]),
                LAYOUT.anchor_index(r.header.frame_id.split(':')[1]))
        assert r.variance == pytest.approx(0.05 ** 2)
        assert r.min_range == 0.0 and r.max_range == 100.0 and r.radiation_type == 0
        # 6 sigma: a false failure over 12 ranges has probability ~2e-8.
        assert abs(r.range - d[i, j]) < 6 * 0.05
    assert sim.sent >= 36


def test_prior_in_another_frame_is_rejected_and_counted(ros):
    est = make_estimator(ros)
    node = ros.add(rclpy_node(ros, 'prior_pub'))
    pub = node.create_publisher(PoseWithCovarianceStamped, 'uwb/prior', 10)
    assert ros.spin_until(lambda: pub.get_subscription_count() > 0, 10.0)
    for frame in ('map', 'host'):
        msg = PoseWithCovarianceStamped()
        msg.header.frame_id = frame
        msg.pose.pose.orientation.w = 1.0
        msg.pose.covariance = list(np.eye(6).ravel())
        pub.publish(msg)
    assert ros.spin_until(lambda: est.tracker.prior is not None, 5.0)
    assert est.tracker.rejected_inputs['prior_wrong_frame'] == 1


def test_odometry_makes_the_window_and_the_service_saves_the_learnt_calibration(ros, tmp_path):
    """host/odom and tracked/odom in: fused poses; ~/save_calibration writes a loadable file."""
    from nav_msgs.msg import Odometry
    from std_srvs.srv import Trigger
    from uwb_relpose.tracking.calibration import load_calibration_file
    out = tmp_path / 'learnt.yaml'
    est = make_estimator(ros, calibration_output=str(out))
    feeder = Feeder(ros)
    odom = {r: feeder.node.create_publisher(Odometry, f'{r}/odom', 10)
            for r in ('host', 'tracked')}
    client = feeder.node.create_client(Trigger, '/estimator/save_calibration')
    wait_connected(ros, feeder, est)
    assert ros.spin_until(lambda: all(p.get_subscription_count() for p in odom.values())
                          and client.service_is_ready(), 10.0)
    for k in range(6):
        stamp = feeder.now()        # the node's clock: never ahead of it (max_future)
        # Both robots at rest at their odometry origins: the relative pose holds still.
        for pub in odom.values():
            msg = Odometry()
            nc.from_seconds(msg.header.stamp, stamp)
            msg.pose.pose.orientation.w = 1.0
            pub.publish(msg)
        # The odometry before the epoch's ranges, whatever the order topics arrive in: the
        # next epoch is only sent once this one has its pose.
        assert ros.spin_until(lambda: est.tracker.fusion.odometry['tracked'].newest_stamp()
                              == nc.to_nanoseconds(msg.header.stamp), 5.0)
        feeder.send_epoch(stamp=stamp)
        assert ros.spin_until(lambda: len(feeder.poses) == k + 1, 5.0), k
    assert est.tracker.stats['fused'] == 5            # the first epoch starts the window
    assert est.tracker.fusion_state.startswith('window: 6 epochs')
    for msg in feeder.poses:
        assert np.allclose(nc.pose_arrays(msg.pose.pose)[0], TRUE_POS, atol=1e-4)
    future = client.call_async(Trigger.Request())
    assert ros.spin_until(future.done, 10.0)
    assert future.result().success, future.result().message
    learnt = load_calibration_file(LAYOUT, out)
    # Noise-free ranges: nothing to learn, the biases stay at their prior's zero.
    assert np.abs(learnt.bias).max() < 1e-3
    assert ros.spin_until(lambda: any(
        kv.key == 'fusion' and kv.value.startswith('window') for d in feeder.diags
        for s in d.status for kv in s.values), 5.0)


def test_diagnostics_name_a_silent_link():
    """A link missing from two epochs in a row is listed in /diagnostics' silent_links."""
    from uwb_relpose.ros.estimator_node import tracker_diagnostics
    from uwb_relpose.tracking.tracker import Tracker
    tr = Tracker(LAYOUT)
    d = predict_ranges(LAYOUT.tags, LAYOUT.anchors, TRUE_POS, TRUE_ROT)
    frames = [(i, j, f'{t}:{a}') for i, t in enumerate(LAYOUT.tag_ids)
              for j, a in enumerate(LAYOUT.anchor_ids)]
    listed = []
    for c in range(4):
        for k, (i, j, frame) in enumerate(frames):
            if k == 5 and c >= 1:                       # silent from the second cycle on
                continue
            stamp = 10**10 + c * 10**8 + k * 10**6
            tr.add_range_all_pairs(frame, float(d[i, j]), 0.0, 0.0, 100.0, stamp, None)
        level, message, values = tracker_diagnostics(tr, 10.0)
        listed.append((values['silent_links'], level))
    assert listed[0] == listed[1] == ('none', nc.OK), listed
    assert listed[3] == (frames[5][2], nc.WARN), listed
