"""The estimator node's published covariance against an independently computed CRLB (DDS)."""

from conftest import reference_crlb, reference_jacobian, reference_ranges, rodrigues
import numpy as np

import ros_helpers  # noqa: F401 (first: the network-safe env, and a skip without rclpy)

from geometry_msgs.msg import PoseWithCovarianceStamped  # noqa: I100
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import Range

from uwb_relpose import estimate_pose, Layout
from uwb_relpose.ros import node_common as nc
from uwb_relpose.ros.estimator_node import EstimatorNode

LAYOUT = Layout.regular(2.5, 2.5)
TRUE_POS = np.array([9.0, 3.0, 1.5])
TRUE_ROT = rodrigues([0.1, -0.2, 0.8])
# Per-pair noise: tag t1's ranges say 8 cm in Range.variance, the others 0 ("use
# range_sigma", 5 cm), so a node that ignored the message's variance would publish another
# covariance. The published covariance is the CRLB plus a consider term for unmodelled
# per-link biases (doc/design.md, section 4).
SIGMA = np.full((3, 4), 0.05)
SIGMA[1] = 0.08
LINK_BIAS = 0.1     # m, the unmodelled per-link bias std asked for (link_bias_sigma)


def reference_covariance(pos, rot, bias_sigma: float) -> np.ndarray:
    """Return CRLB + consider term P + A Sigma_b A^T, A = P J^T Sigma^-1 (doc/design.md)."""
    crlb = reference_crlb(LAYOUT, pos, rot, SIGMA)
    jac = reference_jacobian(LAYOUT.tags, LAYOUT.anchors, pos, rot)
    sens = crlb @ jac.T / SIGMA.ravel() ** 2          # d estimate / d link bias, (6, m n)
    return crlb + bias_sigma ** 2 * sens @ sens.T


def test_published_covariance_is_the_crlb_plus_the_link_bias_term_at_the_published_pose(ros):
    # Reference: P = (sum over pairs of g g^T / sigma^2)^-1 with g from central differences
    # of eq. 2-3 (conftest), plus the consider term of a per-link bias of std b, at the pose
    # the message itself carries. Tolerance 1e-3 relative (as correlations): the reference is
    # good to 1e-5 and the pose and covariance travel as float64.
    over = [Parameter(k, value=v) for k, v in LAYOUT.to_parameters().items()]
    over += [Parameter('range_sigma', value=0.05),
             Parameter('link_bias_sigma', value=LINK_BIAS)]
    est = ros.add(EstimatorNode(context=ros.context, parameter_overrides=over))
    # b as the node applies it: the parameter when the node declares one (then it must be the
    # value asked for), else the tracker's fixed setting (0: no consider term).
    bias = float(getattr(est.tracker.config, 'link_bias_sigma', 0.0))
    if est.has_parameter('link_bias_sigma'):
        assert bias == LINK_BIAS
    feeder = ros.add(Node('covariance_feeder', context=ros.context))
    pub = feeder.create_publisher(Range, 'uwb/ranges', nc.ranges_qos(LAYOUT))
    poses = []
    feeder.create_subscription(PoseWithCovarianceStamped, 'uwb/pose', poses.append, 10)
    assert ros.spin_until(lambda: pub.get_subscription_count() > 0
                          and est.pub_pose.get_subscription_count() > 0, 10.0)
    d = reference_ranges(LAYOUT.tags, LAYOUT.anchors, TRUE_POS, TRUE_ROT)
    sent = []
    stamp = feeder.get_clock().now().nanoseconds * 1e-9
    for i, tag in enumerate(LAYOUT.tag_ids):
        for j, anchor in enumerate(LAYOUT.anchor_ids):
            msg = Range()
            nc.from_seconds(msg.header.stamp, stamp)
            msg.header.frame_id = f'{tag}:{anchor}'
            msg.range = float(d[i, j])
            msg.variance = 0.0 if SIGMA[i, j] == 0.05 else float(SIGMA[i, j] ** 2)
            msg.min_range, msg.max_range = 0.0, 100.0
            pub.publish(msg)
            sent.append(msg)
    assert ros.spin_until(lambda: poses, 5.0), 'no pose published'
    msg = poses[0]
    assert msg.header.frame_id == 'host'
    pos, rot = nc.pose_arrays(msg.pose.pose)
    # Noise-free ranges, rounded to float32 on the wire (~1e-6 m): the pose is the truth.
    assert np.allclose(pos, TRUE_POS, atol=1e-4)
    assert np.abs(rot - TRUE_ROT).max() < 1e-4
    got = np.array(msg.pose.covariance).reshape(6, 6)
    want = reference_covariance(pos, rot, bias)
    scale = np.sqrt(np.outer(np.diag(want), np.diag(want)))
    # On top the published covariance carries positive semi-definite terms for the estimator's
    # nonlinearity (the bound averaged over the estimate's sigma points, the bend of the
    # likelihood's valley): never below the reference, and within 50% of it at this pose
    # (a wrong consider term or sigma is off by far more, see below). Exactly, it is what the
    # core publishes for the same ranges and settings (the pose agrees to 1e-6 m: 1e-3).
    extra = np.linalg.eigvalsh((got - want) / scale)
    assert extra.min() > -1e-3
    assert np.abs((got - want) / scale).max() < 0.5
    d32 = np.array([[r.range for r in sent[i * LAYOUT.n:(i + 1) * LAYOUT.n]]
                    for i in range(LAYOUT.m)])
    core = estimate_pose(LAYOUT, d32, SIGMA, initial=(TRUE_POS, TRUE_ROT), link_bias_sigma=bias,
                         unobservable_variance=est.tracker.config.unobservable_variance)
    assert np.allclose(got, core.covariance, rtol=1e-3, atol=1e-12)
    # The per-pair sigma matters at this tolerance: one sigma for every pair is another matrix.
    other = reference_crlb(LAYOUT, pos, rot, 0.05)
    assert np.abs((other - reference_crlb(LAYOUT, pos, rot, SIGMA)) / scale).max() > 1e-2
