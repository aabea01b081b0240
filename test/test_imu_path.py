"""One Imu-to-gravity path: the estimator node and the offline tools both use Tracker.add_imu."""

import os

import numpy as np
import pytest

from uwb_relpose import Layout
from uwb_relpose.data.recording import ImuRecording, RangeRecording
from uwb_relpose.tools import evaluate
from uwb_relpose.tracking.tracker import Tracker, TrackerConfig

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
LAYOUT = Layout.regular(2.5, 2.5)
S = 1_000_000_000
NAN4 = [np.nan] * 4
# (robot, orientation or NaN, acceleration): accelerations of changing size and direction
# (the low-pass is on the raw vector), orientations, and inputs the tracker must reject.
SEQUENCE = [
    ('host', NAN4, [0.0, 0.0, 9.8]),
    ('tracked', NAN4, [0.5, 0.0, 9.7]),
    ('host', NAN4, [1.0, -0.5, 12.0]),
    ('tracked', [0.0, 0.0, 0.38268343, 0.92387953], [0.0, 0.0, 0.0]),   # orientation wins
    ('tracked', [0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 9.8]),                 # bad orientation
    ('host', NAN4, [np.nan, 0.0, 9.8]),                                 # NaN: rejected
    ('host', NAN4, [0.0, 0.0, 0.0]),                                    # zero: rejected
    ('host', NAN4, [0.2, 0.3, 9.0]),
    ('tracked', NAN4, [0.0, 1.0, 9.8]),
    ('tracked', [0.1, 0.0, 0.0, 0.99498744], NAN4[:3]),
]


def imu_message(robot, orientation, acceleration, stamp):
    """Return the sensor_msgs/Imu a driver would send for one SEQUENCE entry."""
    from sensor_msgs.msg import Imu
    from uwb_relpose.ros import node_common as nc
    msg = Imu()
    nc.from_nanoseconds(msg.header.stamp, stamp)
    msg.header.frame_id = robot
    if np.isnan(orientation).all():
        msg.orientation_covariance[0] = -1.0         # no orientation estimate
    else:
        msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w = (
            float(v) for v in orientation)
    msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z = (
        float(v) for v in acceleration)
    return msg


def test_the_node_and_the_offline_path_give_the_same_up_vectors(ros):
    from rclpy.parameter import Parameter
    from uwb_relpose.ros.estimator_node import EstimatorNode

    over = [Parameter(k, value=v) for k, v in LAYOUT.to_parameters().items()]
    over.append(Parameter('imu_lowpass', value=0.3))
    node = ros.add(EstimatorNode(context=ros.context, parameter_overrides=over))
    offline = Tracker(LAYOUT, evaluate.config_from_parameters({'imu_lowpass': 0.3}))
    stamps = [S + k * S // 10 for k in range(len(SEQUENCE))]
    for (robot, quat, acc), ns in zip(SEQUENCE, stamps):
        msg = imu_message(robot, quat, acc, ns)
        if robot == 'host':
            node._on_host_imu(msg)
        else:
            node._on_tracked_imu(node.tracks[0], msg)
        q = np.array(quat, float)
        offline.add_imu(robot, ns, None if np.isnan(q).all() else q, acc)
        # After every message both hold the same (stamp, up) per robot, to the bit.
        assert node.tracker.gravity.keys() == offline.gravity.keys()
        for r, (t, up) in offline.gravity.items():
            assert node.tracker.gravity[r][0] == t
            assert np.array_equal(node.tracker.gravity[r][1], up)
    assert node.tracker.rejected_inputs == offline.rejected_inputs == {
        'imu_bad_orientation': 1, 'imu_nan': 1, 'imu_not_gravity': 1}
    # The low-pass really acted (gain 0.3, not 1): the host's up is not its last sample's.
    last = np.array([0.2, 0.3, 9.0]) / np.linalg.norm([0.2, 0.3, 9.0])
    assert not np.allclose(offline.gravity['host'][1], last, atol=1e-3)

    # evaluate.run_tracker feeds an ImuRecording (a bag's messages) the same way.
    ns = np.array(stamps, np.int64)
    imu = ImuRecording('seq', ns, [s[0] for s in SEQUENCE], np.array([s[1] for s in SEQUENCE]),
                       np.array([s[2] for s in SEQUENCE], float), np.arange(len(ns)))
    one = np.array([stamps[-1] + 1], np.int64)
    ranges = RangeRecording('r', one * 1e-9, one, ['t0'], ['a0'], np.array([5.0]),
                            np.array([np.nan]), np.array([1]))
    ev = evaluate.run_tracker(LAYOUT, ranges, TrackerConfig(imu_lowpass=0.3), gravity=imu)
    assert ev.inputs == {'imu_accepted': 7, 'imu_rejected': 3}
    for r, (t, up) in offline.gravity.items():
        assert ev.tracker.gravity[r][0] == t and np.array_equal(ev.tracker.gravity[r][1], up)


def test_imu_lowpass_is_a_validated_tracker_setting():
    assert TrackerConfig().imu_lowpass == 0.1          # the node's documented default
    for bad in (0.0, -0.1, 1.5, float('nan')):
        with pytest.raises(ValueError, match='imu_lowpass'):
            Tracker(LAYOUT, TrackerConfig(imu_lowpass=bad))
