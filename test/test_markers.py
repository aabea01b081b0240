"""rviz markers and the TF transform: content checked against the estimate (no DDS)."""

import numpy as np
import pytest

from uwb_relpose import estimate_pose, Layout
from uwb_relpose.core import geometry

pytest.importorskip('visualization_msgs')       # the message wheels (or a sourced ROS 2)
from uwb_relpose.core.model import predict_ranges  # noqa: E402
from uwb_relpose.ros.markers import (anchor_marker, ellipsoid_axes, marker_stamp,  # noqa: E402
                                     robot_markers, TWIN_COLOR)
from uwb_relpose.ros.tf_pose import pose_transform  # noqa: E402
from visualization_msgs.msg import Marker  # noqa: E402

PAPER = Layout.regular(2.5, 2.5)
# Four anchors in the host's z = 0 plane: every pose has a mirror twin below the plane.
FLAT = Layout(['t0', 't1', 't2'], geometry.regular_triangle(2.5), ['a0', 'a1', 'a2', 'a3'],
              np.array([[1.5, 0, 0], [-1.5, 0, 0], [0, 1.5, 0], [0, -1.5, 0.0]]))
POS = np.array([6.0, 2.0, 1.0])
ROT = geometry.so3_exp(np.array([0.1, 0.0, 0.5]))


def solve(layout, **kw):
    d = predict_ranges(layout.tags, layout.anchors, POS, ROT)
    return estimate_pose(layout, d, 0.05, **kw)


def quat_rotation(q):
    return geometry.quaternion_to_rotation(np.array([q.x, q.y, q.z, q.w]))


def points(marker):
    return np.array([[p.x, p.y, p.z] for p in marker.points])


def by_ns(markers):
    return {(m.ns, m.id): m for m in markers}


def test_ellipsoid_axes_rebuild_the_covariance_with_a_proper_rotation():
    rng = np.random.default_rng(4)
    for _ in range(20):
        a = rng.normal(size=(3, 3))
        cov = a @ a.T + 1e-3 * np.eye(3)
        d, axes = ellipsoid_axes(cov)
        assert np.linalg.det(axes) == pytest.approx(1.0, abs=1e-12)
        # (d/2)^2 are the eigenvalues: rebuilt to rounding (1e-12 relative).
        assert np.allclose(axes @ np.diag((d / 2) ** 2) @ axes.T, cov, rtol=1e-10, atol=1e-12)


def test_ellipsoid_axes_refuse_a_non_finite_covariance():
    with pytest.raises(ValueError, match='covariance'):
        ellipsoid_axes(np.full((3, 3), np.nan))


def test_anchor_marker_holds_every_anchor_in_the_host_frame():
    m = anchor_marker(PAPER.anchors, 'host', marker_stamp(5))
    assert m.header.frame_id == 'host' and m.type == Marker.SPHERE_LIST and m.ns == 'anchors'
    assert np.allclose(points(m), PAPER.anchors)
    assert m.lifetime.sec == 0 and m.lifetime.nanosec == 0        # stays: the anchors are fixed


def test_robot_markers_show_tags_at_the_estimate_and_the_covariance_ellipsoid():
    res = solve(PAPER)
    stamp = marker_stamp(1_700_000_000_123_456_789)
    ms = by_ns(robot_markers(res, PAPER.tags, 'robot2', 'host', stamp))
    tags = ms[('robot2/tags', 0)]
    assert tags.header.frame_id == 'host'
    assert (tags.header.stamp.sec, tags.header.stamp.nanosec) == (1_700_000_000, 123_456_789)
    want = PAPER.tags @ res.rotation.T + res.position
    assert np.allclose(points(tags), want, atol=1e-9)
    ell = ms[('robot2/ellipsoid', 0)]
    assert ell.type == Marker.SPHERE and ell.header.frame_id == 'host'
    p = ell.pose.position
    assert np.allclose([p.x, p.y, p.z], res.position)
    # The SPHERE's axes (its rotation's columns) scaled by the radii rebuild the position
    # block of the published covariance; the quaternion is float64, so 1e-9 relative.
    rot = quat_rotation(ell.pose.orientation)
    radii = np.array([ell.scale.x, ell.scale.y, ell.scale.z]) / 2
    block = res.covariance[:3, :3]
    assert np.allclose(rot @ np.diag(radii ** 2) @ rot.T, block, rtol=1e-9, atol=1e-15)
    vals = np.linalg.eigvalsh(block)
    assert np.allclose(np.sort(radii), np.sqrt(vals), rtol=1e-9)
    # Not ambiguous: every twin slot is a DELETE, so no stale twin stays on screen.
    twins = [m for (ns, _), m in ms.items() if ns == 'robot2/twin']
    assert twins and all(m.action == Marker.DELETE for m in twins)


def test_the_mirror_twin_is_drawn_in_another_colour_while_the_epoch_is_ambiguous():
    res = solve(FLAT)
    assert res.ambiguous, 'flat anchors without half_space: the twin must be unresolved'
    ms = by_ns(robot_markers(res, FLAT.tags, '', 'host', marker_stamp(0)))
    twin = ms[('twin', 0)]
    assert twin.action == Marker.ADD
    assert (twin.color.r, twin.color.g, twin.color.b) == pytest.approx(TWIN_COLOR[:3])
    assert (twin.color.r, twin.color.g, twin.color.b) != \
        pytest.approx((ms[('tags', 0)].color.r, ms[('tags', 0)].color.g,
                       ms[('tags', 0)].color.b))
    # The twin is the reflection through the anchors' plane z = 0: tags at z -> -z.
    mirror = points(ms[('tags', 0)]) * np.array([1.0, 1.0, -1.0])
    got = points(twin)
    assert np.allclose(got, mirror, atol=1e-4)     # noise-free ranges, solver tolerance
    resolved = solve(FLAT, half_space='above')
    assert not resolved.ambiguous
    ms = by_ns(robot_markers(resolved, FLAT.tags, '', 'host', marker_stamp(0)))
    assert ms[('twin', 0)].action == Marker.DELETE


def test_pose_transform_maps_tracked_coordinates_into_the_host_frame():
    res = solve(PAPER)
    tf = pose_transform(1_234_000_000_005, 'host', 'robot1', res.position, res.rotation)
    assert tf.header.frame_id == 'host' and tf.child_frame_id == 'robot1'
    assert (tf.header.stamp.sec, tf.header.stamp.nanosec) == (1234, 5)
    tr = tf.transform.translation
    rot = quat_rotation(tf.transform.rotation)
    # Applying the transform to the tags' body positions gives their host-frame positions.
    host = PAPER.tags @ rot.T + np.array([tr.x, tr.y, tr.z])
    d = np.linalg.norm(host[:, None, :] - PAPER.anchors[None], axis=-1)
    assert np.allclose(d, predict_ranges(PAPER.tags, PAPER.anchors, POS, ROT), atol=1e-6)


@pytest.mark.parametrize('host, tracked', [('host', 'host'), ('', 'tracked'), ('host', '')])
def test_pose_transform_refuses_equal_or_empty_frames(host, tracked):
    with pytest.raises(ValueError, match='host_frame/tracked_frame'):
        pose_transform(0, host, tracked, np.zeros(3), np.eye(3))
