"""
Check that the published covariance is honest.

The link-bias consider term, the twin policy, unobservable epochs, and the 4-DOF and
half-space defects.
"""

import numpy as np
import pytest

from uwb_relpose import estimate_pose, Layout
from uwb_relpose.core import geometry
from uwb_relpose.core.model import predict_ranges
from uwb_relpose.tracking.tracker import Tracker, TrackerConfig

from test_realdata import coplanar_layout, hexagon_layout, UP  # noqa: I100 (the test dir)


def feed(tr, layout, d, stamp):
    """Add one epoch of ranges (variance 0: the tracker's range_sigma) and solve it."""
    for i, tag in enumerate(layout.tag_ids):
        for j, anc in enumerate(layout.anchor_ids):
            tr.add_range(f'{tag}:{anc}', float(d[i, j]), 0.0, 0.0, 100.0, stamp, stamp)
    return tr.solve()


# ----------------------------------------------------------------------------- link biases
def test_link_bias_consider_term_makes_the_covariance_match_biased_errors():
    # Paper layout at 3 m (a near-linear regime), each trial with fresh constant link biases
    # of std 4 cm on top of 2 cm noise. The pure CRLB ignores the biases (its NEES would be
    # ~6 (1 + 0.04^2/0.02^2) = 30); with the consider term the mean NEES is the DOF. 2,000
    # trials: the mean of a chi-square(6) has a standard error of sqrt(12/2000) = 0.08; the
    # band is 5 of those plus 3% for the estimator's small nonlinearity.
    layout = Layout.regular(2.5, 2.5)
    pos, rot = np.array([2.4, 1.8, 1.0]), geometry.so3_exp(np.array([0.1, -0.1, 0.8]))
    d0 = predict_ranges(layout.tags, layout.anchors, pos, rot)
    rng = np.random.default_rng(5)
    nees, nees_pure = [], []
    for _ in range(2000):
        d = d0 + 0.04 * rng.standard_normal(d0.shape) + 0.02 * rng.standard_normal(d0.shape)
        res = estimate_pose(layout, d, 0.02, initial=(pos, rot), link_bias_sigma=0.04)
        e = np.concatenate([res.position - pos, geometry.so3_log(res.rotation @ rot.T)])
        nees.append(e @ np.linalg.solve(res.covariance, e))
        nees_pure.append(e @ np.linalg.solve(res.crlb, e))
    assert np.mean(nees) == pytest.approx(6.0, abs=5 * 0.08 + 0.18)
    assert np.mean(nees_pure) > 20.0


def test_calibration_replaces_the_default_bias_sigma_by_each_links_standard_error():
    from uwb_relpose.tracking.calibration import LinkCalibration
    layout = Layout.regular(2.5, 2.5)
    se = np.full((3, 4), 0.004)
    se[0, 0] = np.nan                                  # that link was not calibrated
    cal = LinkCalibration(np.zeros((3, 4)), np.full((3, 4), np.nan), np.full((3, 4), 50), se)
    tr = Tracker(layout, TrackerConfig(link_bias_sigma=0.12), calibration=cal)
    assert tr.bias_sigma[0, 0] == 0.12 and np.all(tr.bias_sigma.ravel()[1:] == 0.004)


# ----------------------------------------------------------------------------- mirror twin
def test_flat_arrays_stay_ambiguous_until_a_prior_resolves_and_continuity_carries_it():
    layout = hexagon_layout()
    tr = Tracker(layout, TrackerConfig(link_bias_sigma=0.0, range_sigma=0.02,
                                       prior_timeout=0.5))
    pos, rot = np.array([4.0, 1.0, 1.2]), geometry.so3_exp(np.array([0.0, 0.0, 0.4]))
    d = predict_ranges(layout.tags, layout.anchors, pos, rot)
    # Gravity holds the flat tag array's tilt (otherwise a weakly held direction of its own).
    tr.add_gravity('host', UP, 0)
    tr.add_gravity('tracked', rot.T @ UP, 0)
    tr.config.imu_timeout = 100.0
    outs = [feed(tr, layout, d, (k + 1) * 10**9) for k in range(3)]
    # No prior: an exact twin at z = -1.2, never called resolved by continuity.
    assert all(o.publish and o.result.ambiguous and o.result.resolution == '' for o in outs)
    assert tr.twin_unresolved_seconds() == pytest.approx(2.0)
    # One altitude prior resolves it; continuity then carries it after the prior went stale.
    tr.add_prior(np.array([0, 0, 1.0]), np.eye(3),
                 np.diag([1e12, 1e12, 0.3 ** 2, 1e12, 1e12, 1e12]), 4 * 10**9)
    res = feed(tr, layout, d, 4 * 10**9).result
    assert res.resolution == 'prior' and not res.ambiguous and res.position[2] > 0
    later = [feed(tr, layout, d, (k + 5) * 10**9).result for k in range(2)]
    assert all(r.resolution == 'continuity' and not r.ambiguous for r in later)
    assert tr.twin_unresolved_seconds() == 0.0


def test_ambiguous_covariance_covers_the_twin_about_the_published_pose():
    layout = coplanar_layout()
    pos, rot = np.array([5.0, 1.0, 2.0]), geometry.so3_exp(np.array([0.1, 0.0, 0.7]))
    d = predict_ranges(layout.tags, layout.anchors, pos, rot)
    res = estimate_pose(layout, d, 0.05)
    twin = res.alternatives[0]
    off = np.concatenate([twin['position'] - res.position,
                          geometry.so3_log(twin['rotation'] @ res.rotation.T)])
    # The other twin, 4 m away, is inside the published covariance's 1.5-sigma ellipsoid
    # (equal weights: its offset alone has Mahalanobis distance^2 below 2).
    assert off @ np.linalg.solve(res.covariance, off) < 2.0
    assert res.crlb[2, 2] < 0.1


# ----------------------------------------------------------------------------- unobservable
@pytest.mark.parametrize('publish', [True, False])
def test_equal_height_flat_arrays_are_published_with_the_declared_variance(publish):
    layout = hexagon_layout()
    tr = Tracker(layout, TrackerConfig(publish_unobservable=publish, link_bias_sigma=0.0,
                                       unobservable_variance=1e4))
    pos, rot = np.array([5.0, 0.0, 0.0]), geometry.so3_exp(np.array([0.0, 0.0, 0.3]))
    out = feed(tr, layout, predict_ranges(layout.tags, layout.anchors, pos, rot), 10**9)
    if not publish:                                   # today's behaviour, behind the flag
        assert not out.publish and out.reason == 'unobservable'
        return
    res = out.result
    assert out.publish and res.unobservable and 'unobservable' in res.unobservable[0]
    vals, vecs = np.linalg.eigh(res.covariance)
    # The out-of-plane directions carry the declared variance; the observable ones keep
    # theirs (in-plane position at 5 m: centimetres, not metres).
    assert vals[-1] >= 1e4 * 0.99
    assert np.sqrt(res.covariance[0, 0]) < 0.5 and np.sqrt(res.covariance[1, 1]) < 0.5


# ----------------------------------------------------------------------------- 4-DOF (D1, D4)
def _two_tag_layout():
    return Layout(['t0', 't1'], [[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]], ['a0', 'a1', 'a2', 'a3'],
                  geometry.regular_tetrahedron(2.5))


def test_4dof_with_a_tilted_host_turns_the_yaw_about_the_hosts_up():
    layout = _two_tag_layout()
    host_up = geometry.so3_exp(np.array([0.2, 0.0, 0.0])) @ UP       # host tilted 0.2 rad
    rot = geometry.so3_exp(np.array([0.05, 0.1, 1.1]))
    pos = np.array([6.0, 2.0, 1.0])
    tr = Tracker(layout, TrackerConfig(dof=4, link_bias_sigma=0.0))
    tr.add_gravity('host', host_up, 10**9)
    tr.add_gravity('tracked', rot.T @ host_up, 10**9)
    res = feed(tr, layout, predict_ranges(layout.tags, layout.anchors, pos, rot), 10**9).result
    # Noise-free: exact up to the stopping rule (a tilted-host yaw about +z was 0.19 rad off).
    assert res.converged and geometry.rotation_error(rot, res.rotation) < 1e-5
    assert np.allclose(res.position, pos, atol=1e-4)


def test_4dof_covariance_carries_the_tilt_error_into_every_block():
    # Noise-free ranges, the tilt taken as known but wrong by N(0, 0.03^2) about x and y:
    # the 4-DOF estimate's error covariance over 1,000 draws is the consider term. Its
    # variances have a relative standard error of sqrt(2/1000) = 4.5%: 20% bounds.
    layout = _two_tag_layout()
    rot, pos = geometry.so3_exp(np.array([0.0, 0.0, 0.9])), np.array([5.0, 1.0, 1.5])
    d = predict_ranges(layout.tags, layout.anchors, pos, rot)
    rng = np.random.default_rng(9)
    errs = []
    for _ in range(1000):
        tilt_err = geometry.so3_exp(np.r_[rng.normal(0, 0.03, 2), 0.0])
        res = estimate_pose(layout, d, 0.05, initial=(pos, rot), dof=4, tilt=tilt_err,
                            tilt_sigma=0.03)
        errs.append(np.concatenate([res.position - pos,
                                    geometry.so3_log(res.rotation @ rot.T)]))
    errs = np.array(errs)
    cov = estimate_pose(layout, d, 0.05, initial=(pos, rot), dof=4, tilt_sigma=0.03).covariance
    mc = errs.T @ errs / len(errs)
    consider = cov - estimate_pose(layout, d, 0.05, initial=(pos, rot), dof=4).covariance
    assert cov[3, 3] == pytest.approx(0.03 ** 2, rel=0.01)          # roll: the tilt's own
    assert cov[4, 4] == pytest.approx(0.03 ** 2, rel=0.01)          # pitch
    assert np.abs(mc - consider).max() <= 0.2 * np.abs(consider).max()
    assert np.abs(consider[[0, 1, 2, 5]][:, [0, 1, 2, 5]]).max() > 1e-6  # it reaches x, y, z, yaw


# ----------------------------------------------------------------------------- starts (D2)
def test_a_cross_with_its_centre_tag_first_solves_uninformed():
    tags = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0]]
    layout = Layout([f't{i}' for i in range(5)], tags, ['a0', 'a1', 'a2', 'a3'],
                    geometry.regular_tetrahedron(2.5))
    pos, rot = np.array([6.0, -2.0, 1.0]), geometry.so3_exp(np.array([0.2, 0.1, 2.0]))
    res = estimate_pose(layout, predict_ranges(layout.tags, layout.anchors, pos, rot), 0.05)
    assert res.converged and np.allclose(res.position, pos, atol=1e-5)


# ----------------------------------------------------------------------------- half_space (D5)
def test_half_space_is_refused_for_anchors_that_span_3d():
    layout = Layout.regular(2.5, 2.5)
    d = predict_ranges(layout.tags, layout.anchors, np.array([8.0, 0, 1]), np.eye(3))
    with pytest.raises(ValueError, match='^half_space:.*coplanar'):
        estimate_pose(layout, d, 0.05, half_space='above')
    with pytest.raises(ValueError, match='^half_space:.*coplanar'):
        Tracker(layout, TrackerConfig(half_space='below'))          # refused at start-up


def test_half_space_never_returns_the_wrong_side_as_converged():
    # A prior that holds the pose 20 sigma below the anchors, half_space 'above': no converged
    # minimum is left above, so the answer must say so instead of returning the one below.
    layout = coplanar_layout()
    pos, rot = np.array([5.0, 1.0, -1.5]), geometry.so3_exp(np.array([0.0, 0.0, 0.5]))
    d = predict_ranges(layout.tags, layout.anchors, pos, rot)
    prior = (np.array([0.0, 0.0, -1.5]), np.eye(3),
             np.diag([1e12, 1e12, 0.05 ** 2, 1e12, 1e12, 1e12]))
    res = estimate_pose(layout, d, 0.05, prior=prior, half_space='above')
    assert not res.converged or res.position[2] >= 0.0
    if not res.converged:
        assert res.status == 'no converged solution on the half_space side'


def test_inputs_that_would_be_silently_ignored_or_crash_are_refused():
    layout = Layout.regular(2.5, 2.5)
    d = predict_ranges(layout.tags, layout.anchors, np.array([8.0, 0, 1]), np.eye(3))
    with pytest.raises(ValueError, match='^tilt/tilt_sigma'):
        estimate_pose(layout, d, 0.05, tilt=np.eye(3))            # 6-DOF takes no held tilt
    with pytest.raises(ValueError, match='^max_iterations'):
        estimate_pose(layout, d, 0.05, max_iterations=-5)
    # A finite prior covariance whose symmetrisation overflows is a counted rejection (the
    # eigen-solver would raise inside the node's callback).
    tr = Tracker(layout)
    assert tr.add_prior(np.zeros(3), np.eye(3), np.full((6, 6), 1e308), 1) == \
        'prior_bad_covariance'
    assert tr.rejected_inputs['prior_bad_covariance'] == 1
