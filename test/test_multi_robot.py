"""One estimator node, three robots: routing by tag, per-robot outputs, markers and TF."""

from dataclasses import fields
import importlib.util

import numpy as np
import pytest

import ros_helpers  # noqa: F401 (first: the network-safe env, and a skip without rclpy)

from diagnostic_msgs.msg import DiagnosticArray  # noqa: I100
from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.parameter import Parameter
from sensor_msgs.msg import Range

from uwb_relpose import crlb_covariance, estimate_pose, Layout
from uwb_relpose.core import geometry
from uwb_relpose.core.model import predict_ranges
from uwb_relpose.ros import node_common as nc
from uwb_relpose.ros.estimator_node import EstimatorNode, TRACKER_PARAMETERS
from uwb_relpose.tracking.tracker import TrackerConfig
from visualization_msgs.msg import Marker, MarkerArray

PAPER = Layout.regular(2.5, 2.5)
ROBOTS = ('r1', 'r2', 'r3')
LAYOUTS = {r: Layout([f'{r}t{i}' for i in range(3)], PAPER.tags, PAPER.anchor_ids,
                     PAPER.anchors) for r in ROBOTS}
POSES = {'r1': (np.array([9.0, 3.0, 1.5]), geometry.so3_exp(np.array([0.1, -0.2, 0.8]))),
         'r2': (np.array([-6.0, 5.0, 0.5]), geometry.so3_exp(np.array([0.0, 0.1, 2.5]))),
         'r3': (np.array([2.0, -8.0, 2.0]), geometry.so3_exp(np.array([-0.1, 0.0, -1.2])))}


def fleet_params(**extra):
    p = {'anchor_ids': list(PAPER.anchor_ids),
         'anchor_positions': [float(v) for v in PAPER.anchors.ravel()], 'robots': list(ROBOTS)}
    for r in ROBOTS:
        p[f'{r}.tag_ids'] = list(LAYOUTS[r].tag_ids)
        p[f'{r}.tag_positions'] = [float(v) for v in PAPER.tags.ravel()]
    p.update(extra)
    return [Parameter(k, value=v) for k, v in p.items()]


class Feeder:
    """Publish every robot's ranges on the one uwb/ranges; record each robot's poses."""

    def __init__(self, ros):
        from rclpy.node import Node
        self.node = ros.add(Node('fleet_feeder', context=ros.context))
        self.pub = self.node.create_publisher(Range, 'uwb/ranges', nc.ranges_qos(36))
        self.poses = {r: [] for r in ROBOTS}
        for r in ROBOTS:
            self.node.create_subscription(PoseWithCovarianceStamped, f'{r}/uwb/pose',
                                          self.poses[r].append, 100)
        self.diags = []
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self.diags.append, 100)
        self.markers = []
        self.node.create_subscription(MarkerArray, 'uwb/markers', self.markers.append, 10)

    def send(self, frame_id, value, stamp):
        msg = Range()
        nc.from_seconds(msg.header.stamp, stamp)
        msg.header.frame_id = frame_id
        msg.range, msg.variance, msg.min_range, msg.max_range = value, 0.0, 0.0, 100.0
        self.pub.publish(msg)

    def send_epoch(self, robot, garble=False):
        pos, rot = POSES[robot]
        lay = LAYOUTS[robot]
        d = predict_ranges(lay.tags, lay.anchors, pos, rot)
        t = self.node.get_clock().now().nanoseconds * 1e-9
        for i, tag in enumerate(lay.tag_ids):
            for j, anc in enumerate(lay.anchor_ids):
                self.send(f'{tag}:{anc}', float('nan') if garble else float(d[i, j]), t)


def start(ros, **extra):
    est = ros.add(EstimatorNode(context=ros.context, parameter_overrides=fleet_params(**extra)))
    feeder = Feeder(ros)
    assert ros.spin_until(lambda: feeder.pub.get_subscription_count() > 0 and all(
        t.pub_pose.get_subscription_count() > 0 for t in est.tracks), 10.0)
    return est, feeder


def statuses(feeder):
    return {s.name.split(': ', 1)[1]: {kv.key: kv.value for kv in s.values}
            for d in feeder.diags for s in d.status}


def test_each_robot_gets_its_own_pose_from_the_shared_ranges_topic(ros):
    est, feeder = start(ros)
    for r in ROBOTS:
        feeder.send_epoch(r)
    assert ros.spin_until(lambda: all(feeder.poses[r] for r in ROBOTS), 5.0), \
        {r: len(v) for r, v in feeder.poses.items()}
    for r in ROBOTS:
        msg = feeder.poses[r][0]
        assert msg.header.frame_id == 'host'
        pos, rot = nc.pose_arrays(msg.pose.pose)
        # Noise-free ranges rounded to float32 on the wire (see test_nodes): 1e-4 m / rad.
        assert np.allclose(pos, POSES[r][0], atol=1e-4), r
        assert geometry.rotation_error(POSES[r][1], rot) < 1e-4, r
        cov = np.array(msg.pose.covariance).reshape(6, 6)
        # Each robot's covariance is its own layout's: the core's published covariance with
        # the tracker's settings (the pose agrees to 1e-6 m, so 1e-3 relative); another
        # robot's layout or a bare CRLB would be off by far more.
        d = predict_ranges(LAYOUTS[r].tags, LAYOUTS[r].anchors, *POSES[r])
        c = TrackerConfig()
        want = estimate_pose(LAYOUTS[r], d, 0.05, initial=POSES[r],
                             link_bias_sigma=c.link_bias_sigma,
                             unobservable_variance=c.unobservable_variance).covariance
        assert np.allclose(cov, want, rtol=1e-3, atol=1e-9), r
        assert not np.allclose(cov, crlb_covariance(LAYOUTS[r], pos, rot, 0.05), rtol=0.1)
    assert [t.robot.tracked_frame for t in est.tracks] == list(ROBOTS)


def test_one_robots_bad_data_and_unknown_tags_never_stall_the_others(ros):
    est, feeder = start(ros)
    t = feeder.node.get_clock().now().nanoseconds * 1e-9
    for k in range(3):
        feeder.send_epoch('r2', garble=True)           # every range of r2 is NaN
        feeder.send('zz:a0', 5.0, t)                    # a tag of no robot
        feeder.send('r1t0a0', 5.0, t)                   # malformed
        feeder.send_epoch('r1')
        feeder.send_epoch('r3')
        assert ros.spin_until(lambda: len(feeder.poses['r1']) > k
                              and len(feeder.poses['r3']) > k, 5.0), k
    assert not feeder.poses['r2']
    assert est.tracks[1].tracker.buffer.rejected['nan_range'] == 36
    assert est.tracks[0].tracker.buffer.rejected['nan_range'] == 0
    assert est.unrouted == {'unknown_tag': 3, 'malformed_frame_id': 3}
    # Reported: per robot, and the ranges no robot could take in the node's own status.
    assert ros.spin_until(lambda: {'estimator', 'estimator r2'} <= set(statuses(feeder))
                          and 'rejected_unknown_tag' in statuses(feeder)['estimator'], 4.0)
    st = statuses(feeder)
    assert st['estimator']['rejected_unknown_tag'] == '3'
    assert st['estimator r2']['rejected_nan_range'] == '36'
    assert 'rejected_nan_range' not in st['estimator r1']


def test_a_tag_given_to_two_robots_is_refused_at_startup(ros):
    over = fleet_params(**{'r3.tag_ids': ['r3t0', 'r1t1', 'r3t2']})
    with pytest.raises(nc.StartupError, match="r3.tag_ids: tag 'r1t1' also belongs to robot "
                       "'r1'"):
        EstimatorNode(context=ros.context, parameter_overrides=over)


def test_markers_are_namespaced_per_robot_in_the_host_frame(ros):
    est, feeder = start(ros, marker_rate=10.0)
    for r in ROBOTS:
        feeder.send_epoch(r)

    def seen():
        names = {m.ns for a in feeder.markers for m in a.markers if m.action == Marker.ADD}
        return {'anchors', 'r1/tags', 'r2/tags', 'r3/ellipsoid'} <= names
    assert ros.spin_until(seen, 5.0)
    ms = [m for a in feeder.markers for m in a.markers]
    assert all(m.header.frame_id == 'host' for m in ms)
    r2 = next(m for m in ms if m.ns == 'r2/tags')
    pos, rot = POSES['r2']
    got = np.array([[p.x, p.y, p.z] for p in r2.points])
    assert np.allclose(got, PAPER.tags @ rot.T + pos, atol=1e-4)   # the estimate, as above


def test_every_tracker_setting_is_one_described_parameter_shared_by_the_robots(ros):
    est = ros.add(EstimatorNode(context=ros.context, parameter_overrides=fleet_params(
        gate_sigma=7.0)))
    names = [f.name for f in fields(TrackerConfig)]
    assert set(TRACKER_PARAMETERS) == set(names)
    for d in est.describe_parameters(names):
        assert d.description, d.name
    assert all(t.tracker.config.gate_sigma == 7.0 for t in est.tracks)


@pytest.mark.skipif(importlib.util.find_spec('tf2_ros') is not None,
                    reason='tf2_ros is installed: the broadcast test below runs instead')
def test_publish_tf_without_tf2_ros_starts_and_goes_on_without_tf(ros):
    est, feeder = start(ros, publish_tf=True)
    assert est.tf_broadcaster is None
    feeder.send_epoch('r1')
    assert ros.spin_until(lambda: feeder.poses['r1'], 5.0)


def test_publish_tf_broadcasts_host_to_each_tracked_frame_where_tf2_ros_exists(ros):
    pytest.importorskip('tf2_ros')
    from tf2_msgs.msg import TFMessage
    est, feeder = start(ros, publish_tf=True)
    got = []
    feeder.node.create_subscription(TFMessage, '/tf', got.append, 100)
    ros.spin_for(0.5)
    feeder.send_epoch('r2')
    assert ros.spin_until(lambda: got and feeder.poses['r2'], 5.0)
    tf = got[0].transforms[0]
    assert (tf.header.frame_id, tf.child_frame_id) == ('host', 'r2')
    assert tf.header.stamp == feeder.poses['r2'][0].header.stamp
    tr = tf.transform.translation
    assert np.allclose([tr.x, tr.y, tr.z], POSES['r2'][0], atol=1e-4)


@pytest.mark.parametrize('name, value, needle', [
    ('robots', ['r1', 'r-2'], "robots: 'r-2' is not a valid name"),
    ('r2.tag_positions', [0.0, 1.0], 'r2.tag_positions'),
    ('tag_ids', ['x', 'y', 'z'], 'tag_ids: set at the top level'),
    ('calibration_file', '/tmp/cal.yaml', 'calibration_file: a link calibration is per robot'),
])
def test_bad_fleet_parameters_fail_at_startup_with_one_line_naming_them(ros, name, value,
                                                                        needle):
    over = [p for p in fleet_params() if p.name != name] + [Parameter(name, value=value)]
    with pytest.raises(nc.StartupError) as err:
        EstimatorNode(context=ros.context, parameter_overrides=over)
    assert needle in str(err.value) and '\n' not in str(err.value)
