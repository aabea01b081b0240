"""NLLS pose solver (eq. 2-9): recovery, batching, global optimum, ambiguity, 4-DOF, inputs."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from uwb_relpose import (crlb_covariance, crlb_covariance_4dof, estimate_pose, estimate_pose_batch,
                         Layout, multilaterate, predict_ranges)
from uwb_relpose.core import geometry
from uwb_relpose.kernels import lm as lm_kernel

SIGMA = 0.05
# Noise-free ranges have an exact zero-cost solution; Gauss-Newton converges quadratically on a
# zero-residual problem, so the answer is exact to rounding (observed ~1e-14). 1e-9 leaves
# five orders of margin and still catches any early stop (the step test is 1e-4 sigma).
EXACT = 1e-9


def _poses(k, seed, distance=10.0, level=False, altitude=(-2.0, 4.0)):
    """Return k poses: random azimuth at `distance` horizontal, random altitude and rotation."""
    rng = np.random.default_rng(seed)
    az = rng.uniform(0.0, 2 * np.pi, k)
    dist = np.broadcast_to(distance, (k,)) if np.ndim(distance) == 0 else distance
    pos = np.stack([dist * np.cos(az), dist * np.sin(az), rng.uniform(*altitude, k)], -1)
    if level:
        yaw = rng.uniform(-np.pi, np.pi, k)
        rot = geometry.so3_exp(np.stack([0 * yaw, 0 * yaw, yaw], -1))
    else:
        rot = Rotation.random(k, random_state=seed).as_matrix()
    return pos, rot


def _ranges(layout, pos, rot, sigma=0.0, seed=0):
    f = predict_ranges(layout.tags, layout.anchors, pos, rot)
    return f + sigma * np.random.default_rng(seed).standard_normal(f.shape)


def _assert_pose(pos_hat, rot_hat, pos, rot, tol=EXACT):
    assert np.abs(pos_hat - pos).max() < tol
    assert np.max(geometry.rotation_error(rot, rot_hat)) < tol


# ----------------------------------------------------------------------------- recovery
def test_noise_free_ranges_recover_random_poses_from_the_uninformed_start(paper_layout):
    rng = np.random.default_rng(1)
    pos, rot = _poses(16, seed=1, distance=rng.uniform(3.0, 30.0, 16))
    pos_l, rot_l = _poses(8, seed=2, level=True)
    for p, c in zip(np.concatenate([pos, pos_l]), np.concatenate([rot, rot_l])):
        res = estimate_pose(paper_layout, _ranges(paper_layout, p, c), SIGMA)
        assert res.converged and res.cost < 1e-12
        _assert_pose(res.position, res.rotation, p, c)


def test_noise_free_ranges_recover_random_poses_batched(paper_layout):
    rng = np.random.default_rng(3)
    pos, rot = _poses(800, seed=3, distance=rng.uniform(3.0, 30.0, 800))
    res = estimate_pose_batch(paper_layout, _ranges(paper_layout, pos, rot), SIGMA)
    assert res.converged.all()
    assert len(res) == 800 and res.quaternion.shape == (800, 4)
    _assert_pose(res.position, res.rotation, pos, rot)


def test_noise_free_recovery_from_a_warm_start_off_by_0_3m_and_0_1rad(paper_layout):
    # A warm start has one hypothesis, so it ends on the stopping rule (a step below
    # STEP_TOL = 1e-4 sigma) rather than on the best of several: the error left is the
    # quadratic remainder of that step, observed <= 1.2e-8 m / 8e-9 rad over 5,000 poses
    # (sigma ~ 0.2 m, 0.15 rad). 1e-7 bounds it and still fails any premature stop.
    pos, rot = _poses(50, seed=4)
    rng = np.random.default_rng(4)
    off = rng.standard_normal((50, 3))
    start_pos = pos + 0.3 * off / np.linalg.norm(off, axis=1, keepdims=True)
    axis = rng.standard_normal((50, 3))
    start_rot = geometry.so3_exp(0.1 * axis / np.linalg.norm(axis, axis=1, keepdims=True)) @ rot
    res = estimate_pose_batch(paper_layout, _ranges(paper_layout, pos, rot), SIGMA,
                              initial=(start_pos, start_rot))
    _assert_pose(res.position, res.rotation, pos, rot, tol=1e-7)
    single = estimate_pose(paper_layout, _ranges(paper_layout, pos[0], rot[0]), SIGMA,
                           initial=(start_pos[0], start_rot[0]))
    _assert_pose(single.position, single.rotation, pos[0], rot[0], tol=1e-7)


def test_missing_pairs_are_skipped_and_reported_as_nan_residuals(paper_layout):
    pos, rot = np.array([8.0, 5.0, 1.0]), geometry.so3_exp(np.array([0.4, -0.3, 2.0]))
    d = _ranges(paper_layout, pos, rot)
    d[0, 1] = d[1, 3] = d[2, 0] = np.nan
    res = estimate_pose(paper_layout, d, SIGMA)
    _assert_pose(res.position, res.rotation, pos, rot)
    assert res.used_ranges == 9
    assert np.array_equal(np.isnan(res.residuals), np.isnan(d))


def test_result_fields_are_consistent_with_the_model_and_the_crlb(paper_layout):
    # cost = chi-square of the residuals (metres / sigma), residual = measured - predicted,
    # covariance = CRLB at the estimate (doc/design.md), quaternion (x, y, z, w) of the rotation.
    pos, rot = np.array([10.0, 0.0, 1.0]), geometry.so3_exp(np.array([0.0, -1.5, 0.3]))
    sigma = np.full((3, 4), SIGMA)
    sigma[1] = 0.08
    d = _ranges(paper_layout, pos, rot, sigma, seed=5)
    res = estimate_pose(paper_layout, d, sigma)
    predicted = predict_ranges(paper_layout.tags, paper_layout.anchors, res.position,
                               res.rotation)
    assert np.allclose(res.residuals, d - predicted, atol=1e-12)
    assert res.cost == pytest.approx(np.sum((res.residuals / sigma) ** 2), rel=1e-12)
    assert res.residual_rms == pytest.approx(np.sqrt(np.mean(res.residuals ** 2)))
    assert np.allclose(res.crlb, crlb_covariance(paper_layout, res.position,
                                                 res.rotation, sigma), rtol=1e-9)
    # The published covariance adds the bend of the likelihood's valley (orbit chart): never
    # below the bound, and at the paper's 10 m within a few percent of it.
    extra = np.linalg.eigvalsh(res.covariance - res.crlb)
    assert extra.min() > -1e-9 * np.abs(res.crlb).max()
    assert np.trace(res.covariance) == pytest.approx(np.trace(res.crlb), rel=0.1)
    assert np.allclose(geometry.quaternion_to_rotation(res.quaternion), res.rotation,
                       atol=1e-12)
    assert res.quaternion[3] >= 0.0
    assert res.converged and res.status == 'converged' and res.iterations > 0
    assert res.dof == 6 and not res.ambiguous and res.unobservable == []


@pytest.mark.parametrize('warm', [False, True], ids=['uninformed', 'warm'])
def test_iteration_cap_is_respected_and_reported_as_not_converged(paper_layout, warm):
    # Every hypothesis (the screened ones included) stops at max_iterations.
    pos, rot = np.array([10.0, 0.0, 1.0]), np.eye(3)
    start = (pos + [2.0, -2.0, 1.0], geometry.so3_exp(np.array([0.0, 0.0, 1.0])))
    d = _ranges(paper_layout, pos, rot, SIGMA)
    res = estimate_pose(paper_layout, d, SIGMA, initial=start if warm else None,
                        max_iterations=1)
    assert not res.converged and res.status == 'iteration cap reached'
    # At most the warm start + 4 hypotheses x (screen + finish), one iteration each.
    assert res.iterations <= 9


# ----------------------------------------------------------------------------- batching
@pytest.mark.parametrize('warm', [False, True], ids=['uninformed', 'warm'])
def test_batched_solve_equals_single_calls(paper_layout, warm):
    pos_r, rot_r = _poses(12, seed=6)
    pos_l, rot_l = _poses(12, seed=7, level=True)
    pos, rot = np.concatenate([pos_r, pos_l]), np.concatenate([rot_r, rot_l])
    d = _ranges(paper_layout, pos, rot, SIGMA, seed=6)
    d[3, 1, 2] = np.nan
    # Per-epoch sigma: the batch accepts (K, m, n).
    sigma = np.where(np.arange(24)[:, None, None] % 2 == 0, 0.05, 0.07) * np.ones_like(d)
    initial = None
    if warm:
        initial = (pos + 0.3, geometry.so3_exp(np.full((24, 3), 0.06)) @ rot)
    batch = estimate_pose_batch(paper_layout, d, sigma, initial=initial)
    for k in range(24):
        init = None if initial is None else (initial[0][k], initial[1][k])
        one = estimate_pose(paper_layout, d[k], sigma[k], initial=init)
        # Same arithmetic per epoch, so ~1e-9 is generous (observed bit-identical).
        assert np.abs(one.position - batch.position[k]).max() < 1e-9
        assert np.abs(one.rotation - batch.rotation[k]).max() < 1e-9
        assert one.cost == pytest.approx(batch.cost[k], rel=1e-9, abs=1e-12)
        assert np.allclose(one.covariance, batch.covariance[k], rtol=1e-9, atol=1e-15)
        assert one.converged == batch.converged[k] and one.ambiguous == batch.ambiguous[k]
        assert one.iterations == batch.iterations[k]
        assert batch[k]['cost'] == batch.cost[k]


# ----------------------------------------------------------------------------- global optimum
def test_uninformed_start_reaches_the_best_of_50_random_restarts(paper_layout):
    # Requirement: >= 99.9% of epochs end no worse (1e-6 in chi-square) than the best of 50
    # random restarts. 2,000 epochs (1,000 level robots with random yaw, 1,000 uniformly
    # random orientations; paper setup, d = 10 m, altitude -2..4 m, sigma = 5 cm), so at most
    # 2 may miss. Restarts: uniform rotations on SO(3), positions within +/-3 m of the truth,
    # all in one batched LM call; their lowest cost (converged or not) is a cost some pose
    # attains, so it bounds the global minimum from above.
    k, restarts = 2000, 50
    pos_l, rot_l = _poses(k // 2, seed=20, level=True)
    pos_r, rot_r = _poses(k // 2, seed=21)
    pos, rot = np.concatenate([pos_l, pos_r]), np.concatenate([rot_l, rot_r])
    d = _ranges(paper_layout, pos, rot, SIGMA, seed=22)
    res = estimate_pose_batch(paper_layout, d, SIGMA)

    rng = np.random.default_rng(23)
    start_pos = pos[:, None] + rng.uniform(-3.0, 3.0, (k, restarts, 3))
    start_rot = Rotation.random(k * restarts, random_state=24).as_matrix()
    out = lm_kernel.levenberg_marquardt(
        paper_layout.tags, paper_layout.anchors, np.repeat(d, restarts, 0),
        np.full((k * restarts,) + d.shape[1:], 1.0 / SIGMA), start_pos.reshape(-1, 3),
        start_rot)
    best = out[2].reshape(k, restarts).min(axis=1)
    worse = np.flatnonzero(res.cost > best + 1e-6)
    assert len(worse) <= 2, (f'{len(worse)} of {k} epochs above the best restart: '
                             f'{list(zip(res.cost[worse].round(3), best[worse].round(3)))}')


# ----------------------------------------------------------------------------- ambiguity
def _coplanar_layout():
    square = [[1.5, 0.0, 0.0], [-1.5, 0.0, 0.0], [0.0, 1.5, 0.0], [0.0, -1.5, 0.0]]
    return Layout(['t0', 't1', 't2'], geometry.regular_triangle(1.0),
                  ['a0', 'a1', 'a2', 'a3'], square)


def test_coplanar_anchors_report_the_mirror_twin_as_an_ambiguity():
    # Paper III.A: anchors in z = 0 cannot tell a pose from its reflection about that plane.
    lay = _coplanar_layout()
    mirror = np.diag([1.0, 1.0, -1.0])
    pos, rot = np.array([3.0, 2.0, 2.5]), geometry.so3_exp(np.array([0.3, -0.2, 1.0]))
    res = estimate_pose(lay, _ranges(lay, pos, rot), SIGMA)
    assert res.ambiguous and len(res.alternatives) >= 1
    host_true = pos + lay.tags @ rot.T                  # tags in FG
    host_twin = host_true @ mirror                      # reflected about z = 0

    def host(p, c):
        return p + lay.tags @ c.T

    found = [host(res.position, res.rotation)]
    found += [host(a['position'], a['rotation']) for a in res.alternatives]
    # One answer is the truth, another its mirror twin; both fit exactly (noise-free).
    assert any(np.abs(h - host_true).max() < 1e-6 for h in found)
    assert any(np.abs(h - host_twin).max() < 1e-6 for h in found)
    assert all(a['cost'] < 1e-9 for a in res.alternatives)
    # The twin is a proper pose: position reflected, rotation M C M for tags in body z = 0.
    twin = [a for a in [{'position': res.position, 'rotation': res.rotation}] + res.alternatives
            if np.abs(host(a['position'], a['rotation']) - host_twin).max() < 1e-6][0]
    assert np.allclose(twin['position'], mirror @ pos, atol=1e-6)
    assert np.linalg.det(twin['rotation']) == pytest.approx(1.0)
    assert np.allclose(twin['rotation'], mirror @ rot @ mirror, atol=1e-6)


def test_half_space_resolves_the_mirror_twin_and_unresolved_covariance_spans_both():
    lay = _coplanar_layout()
    pos, rot = np.array([3.0, 2.0, 2.5]), geometry.so3_exp(np.array([0.3, -0.2, 1.0]))
    d = _ranges(lay, pos, rot)
    above = estimate_pose(lay, d, SIGMA, half_space='above')
    below = estimate_pose(lay, d, SIGMA, half_space='below')
    assert not above.ambiguous and above.resolution == 'half_space'
    assert np.allclose(above.position, pos, atol=EXACT)
    assert np.allclose(below.position, pos * [1.0, 1.0, -1.0], atol=EXACT)
    assert np.allclose(above.crlb, crlb_covariance(lay, above.position, above.rotation,
                                                   SIGMA), rtol=1e-9)
    # Unresolved: exact twins (3 tags are flat) fit equally, w = 1/2 each. About the published
    # twin the other sits 5 m away in z, so the z variance is 1/2 * 5^2 plus the twins' own
    # (0.085^2 m^2 here): 12.5, not the 6.25 of the spread about the twins' mean.
    auto = estimate_pose(lay, d, SIGMA)
    assert auto.ambiguous
    own = 0.5 * (auto.crlb[2, 2] + crlb_covariance(lay, *(
        (a['position'], a['rotation']) for a in auto.alternatives[:1]).__next__(), SIGMA)[2, 2])
    assert auto.covariance[2, 2] == pytest.approx(0.5 * 5.0 ** 2 + own, rel=0.02)


def test_coplanar_ambiguity_is_flagged_in_batches_too():
    lay = _coplanar_layout()
    pos, rot = _poses(20, seed=8, distance=6.0, altitude=(1.0, 4.0))
    res = estimate_pose_batch(lay, _ranges(lay, pos, rot), SIGMA)
    assert res.ambiguous.all()


def test_non_coplanar_anchors_give_no_ambiguity_for_a_clear_pose(paper_layout):
    pos, rot = np.array([10.0, 0.0, 1.0]), geometry.so3_exp(np.array([0.0, -1.5, 0.0]))
    res = estimate_pose(paper_layout, _ranges(paper_layout, pos, rot), SIGMA)
    assert not res.ambiguous and res.alternatives == []


# ----------------------------------------------------------------------------- 4-DOF
def _two_tag_layout():
    return Layout(['t0', 't1'], [[0.9, 0.1, 0.05], [-0.8, -0.2, 0.0]],
                  [f'a{j}' for j in range(4)], geometry.regular_tetrahedron(2.5))


@pytest.mark.parametrize('tilt_vec', [None, [0.15, -0.1, 0.0]], ids=['level', 'tilted'])
def test_4dof_recovers_position_and_yaw_noise_free_with_two_tags(tilt_vec):
    lay = _two_tag_layout()
    tilt = None if tilt_vec is None else geometry.so3_exp(np.array(tilt_vec))
    rng = np.random.default_rng(9)
    for _ in range(10):
        az, yaw = rng.uniform(-np.pi, np.pi, 2)
        dist = rng.uniform(4.0, 20.0)
        pos = np.array([dist * np.cos(az), dist * np.sin(az), rng.uniform(-2.0, 4.0)])
        rot = geometry.so3_exp(np.array([0.0, 0.0, yaw])) @ (np.eye(3) if tilt is None else tilt)
        res = estimate_pose(lay, _ranges(lay, pos, rot), SIGMA, dof=4, tilt=tilt)
        assert res.converged and res.dof == 4
        _assert_pose(res.position, res.rotation, pos, rot)
        # Roll and pitch are given, not estimated: zero rows/columns in the 6x6 covariance
        # (to rounding: an ambiguous epoch's mixture covariance adds yaw-only offsets).
        assert np.abs(res.covariance[3:5]).max() < 1e-15
        assert np.abs(res.covariance[:, 3:5]).max() < 1e-15
        if not res.ambiguous:      # else the covariance is the twins' mixture, not the CRLB
            sel = [0, 1, 2, 5]
            assert np.allclose(res.covariance[np.ix_(sel, sel)],
                               crlb_covariance_4dof(lay, res.position, res.rotation, SIGMA),
                               rtol=1e-9)


def test_4dof_batch_recovers_noise_free_poses():
    lay = _two_tag_layout()
    pos, _ = _poses(200, seed=10)
    yaw = np.random.default_rng(10).uniform(-np.pi, np.pi, 200)
    rot = geometry.so3_exp(np.stack([0 * yaw, 0 * yaw, yaw], -1))
    res = estimate_pose_batch(lay, _ranges(lay, pos, rot), SIGMA, dof=4)
    _assert_pose(res.position, res.rotation, pos, rot)


# ----------------------------------------------------------------------------- unobservable
def _six_anchor_layout():
    anchors = np.array([[1.5, 0, 0], [-1, 1.4, 0.1], [-0.9, -1.3, 0], [0.1, 0.2, 2.0],
                        [0.6, -0.5, 1.1], [-0.4, 0.3, 0.9]])
    return Layout(['t0', 't1', 't2'], geometry.regular_triangle(1.5),
                  [f'a{j}' for j in range(6)], anchors)


def test_ranges_from_one_tag_only_leave_the_rotation_unobservable():
    lay = _six_anchor_layout()
    pos, rot = np.array([5.0, 2.0, 1.0]), geometry.so3_exp(np.array([0.2, 0.3, 1.0]))
    d = _ranges(lay, pos, rot)
    d[1:] = np.nan                                   # tags t1 and t2 silent: 6 ranges left
    res = estimate_pose(lay, d, SIGMA)
    assert res.covariance is None
    assert len(res.unobservable) == 1
    text = res.unobservable[0]
    assert text.startswith('pose: unobservable direction(s)') and 'rot_' in text
    assert text.count('(') >= 3                       # three directions named
    # The one tag that ranged is still placed exactly.
    assert np.allclose(res.position + res.rotation @ lay.tags[0], pos + rot @ lay.tags[0],
                       atol=1e-6)
    batch = estimate_pose_batch(lay, d[None], SIGMA)
    assert np.isnan(batch.covariance[0]).all()


# ----------------------------------------------------------------------------- bad input
def _ok_ranges(layout):
    return _ranges(layout, np.array([10.0, 0.0, 1.0]), np.eye(3))


def _with(values, **changes):
    d = values.copy()
    for key, v in changes.items():
        i, j = int(key[1]), int(key[2])
        d[i, j] = v
    return d


BAD_CALLS = [
    ('ranges transposed', lambda lay, d: estimate_pose(lay, d.T, SIGMA), 'ranges'),
    ('ranges flat', lambda lay, d: estimate_pose(lay, d.ravel(), SIGMA), 'ranges'),
    ('batch ranges without K', lambda lay, d: estimate_pose_batch(lay, d, SIGMA), 'ranges'),
    ('negative range', lambda lay, d: estimate_pose(lay, _with(d, r01=-0.5), SIGMA), 'ranges'),
    ('infinite range', lambda lay, d: estimate_pose(lay, _with(d, r12=np.inf), SIGMA),
     'ranges'),
    ('minus infinite range', lambda lay, d: estimate_pose(lay, _with(d, r12=-np.inf), SIGMA),
     'ranges'),
    ('5 usable ranges for 6-DOF',
     lambda lay, d: estimate_pose(lay, np.where(np.arange(12).reshape(3, 4) < 5, d, np.nan),
                                  SIGMA), 'ranges'),
    ('one batch epoch with 5 usable ranges',
     lambda lay, d: estimate_pose_batch(
         lay, np.stack([d, np.where(np.arange(12).reshape(3, 4) < 5, d, np.nan)]), SIGMA),
     'ranges'),
    ('zero sigma', lambda lay, d: estimate_pose(lay, d, 0.0), 'sigma'),
    ('negative sigma', lambda lay, d: estimate_pose(lay, d, -0.05), 'sigma'),
    ('NaN sigma', lambda lay, d: estimate_pose(lay, d, np.nan), 'sigma'),
    ('infinite sigma', lambda lay, d: estimate_pose(lay, d, np.inf), 'sigma'),
    ('sigma of the wrong shape', lambda lay, d: estimate_pose(lay, d, np.full((4, 3), SIGMA)),
     'sigma'),
    ('a zero in a sigma grid',
     lambda lay, d: estimate_pose(lay, d, _with(np.full((3, 4), SIGMA), r20=0.0)), 'sigma'),
    ('a NaN in a sigma grid',
     lambda lay, d: estimate_pose(lay, d, _with(np.full((3, 4), SIGMA), r20=np.nan)), 'sigma'),
    ('initial without rotation',
     lambda lay, d: estimate_pose(lay, d, SIGMA, initial=(np.zeros(3),)), 'initial'),
    ('initial position of length 2',
     lambda lay, d: estimate_pose(lay, d, SIGMA, initial=(np.zeros(2), np.eye(3))), 'initial'),
    ('initial rotation 2x2',
     lambda lay, d: estimate_pose(lay, d, SIGMA, initial=(np.zeros(3), np.eye(2))), 'initial'),
    ('initial with NaN',
     lambda lay, d: estimate_pose(lay, d, SIGMA, initial=([np.nan, 0, 0], np.eye(3))),
     'initial'),
    ('initial a number', lambda lay, d: estimate_pose(lay, d, SIGMA, initial=5), 'initial'),
    ('dof 5', lambda lay, d: estimate_pose(lay, d, SIGMA, dof=5), 'dof'),
    ('dof 3', lambda lay, d: estimate_pose(lay, d, SIGMA, dof=3), 'dof'),
    ('unknown loss', lambda lay, d: estimate_pose(lay, d, SIGMA, loss='l1'), 'loss'),
    ('zero loss scale',
     lambda lay, d: estimate_pose(lay, d, SIGMA, loss='huber', loss_scale=0.0), 'loss_scale'),
    ('unknown half space',
     lambda lay, d: estimate_pose(lay, d, SIGMA, half_space='up'), 'half_space'),
    ('tilt of the wrong shape',
     lambda lay, d: estimate_pose(lay, d, SIGMA, dof=4, tilt=np.eye(2)), 'tilt'),
]


@pytest.mark.parametrize('what,call,argument', BAD_CALLS, ids=[c[0] for c in BAD_CALLS])
def test_bad_input_raises_value_error_naming_the_argument(paper_layout, what, call, argument):
    with pytest.raises(ValueError) as info:
        call(paper_layout, _ok_ranges(paper_layout))
    text = str(info.value)
    assert text.startswith(argument + ':'), text
    assert '\n' not in text


def test_4dof_needs_four_usable_ranges():
    lay = _two_tag_layout()
    d = _ranges(lay, np.array([8.0, 3.0, 1.0]), np.eye(3))
    d[1] = np.nan
    d[0, 3] = np.nan                                  # 3 left
    with pytest.raises(ValueError, match='^ranges: 3 usable ranges'):
        estimate_pose(lay, d, SIGMA, dof=4)


@pytest.mark.parametrize('loss', ['huber', 'cauchy'])
def test_robust_loss_resists_a_3m_outlier_far_better_than_linear(paper_layout, loss):
    # Sanity: one +3 m (60 sigma) range among 12, 30 epochs at the paper's setup. Displacement
    # of each estimate from the same loss's estimate on the clean ranges. Linear least squares
    # moves ~4.5 m (median); Huber ~0.2 m, Cauchy ~0.1 m. Compare medians (a few epochs land
    # on another minimum from the uninformed start, see the report); require 5x better.
    k = 30
    pos, rot = _poses(k, seed=30)
    d = _ranges(paper_layout, pos, rot, SIGMA, seed=30)
    rng = np.random.default_rng(31)
    bad = d.copy()
    bad[np.arange(k), rng.integers(0, 3, k), rng.integers(0, 4, k)] += 3.0

    def shift(name):
        clean = estimate_pose_batch(paper_layout, d, SIGMA, loss=name)
        dirty = estimate_pose_batch(paper_layout, bad, SIGMA, loss=name)
        return np.linalg.norm(dirty.position - clean.position, axis=1)

    linear, robust = shift('linear'), shift(loss)
    assert np.median(linear) > 1.0
    assert np.median(robust) < 0.2 * np.median(linear)
    assert np.mean(robust < linear) >= 0.9


# ----------------------------------------------------------------------------- multilateration
def test_multilateration_places_each_tag_exactly_from_non_coplanar_anchors(paper_layout):
    pos, rot = _poses(5, seed=40)
    d = _ranges(paper_layout, pos, rot)
    w = np.ones_like(d)
    point, _, ok = multilaterate(paper_layout.anchors, d, w)
    assert ok.all()
    assert np.allclose(point, pos[:, None] + np.einsum('kab,mb->kma', rot, paper_layout.tags),
                       atol=1e-8)


def test_multilateration_with_coplanar_anchors_returns_the_point_and_its_mirror():
    lay = _coplanar_layout()
    pos, rot = _poses(5, seed=41, distance=5.0, altitude=(1.0, 3.0))
    d = _ranges(lay, pos, rot)
    point, mirror, ok = multilaterate(lay.anchors, d, np.ones_like(d))
    truth = pos[:, None] + np.einsum('kab,mb->kma', rot, lay.tags)
    flipped = truth * [1.0, 1.0, -1.0]
    both = np.stack([point, mirror])
    assert np.all(np.min(np.abs(both - truth).max(-1), axis=0) < 1e-6)
    assert np.all(np.min(np.abs(both - flipped).max(-1), axis=0) < 1e-6)
    # A tag with only two ranges cannot be placed.
    w = np.ones_like(d)
    w[:, 1, 2:] = 0.0
    assert not multilaterate(lay.anchors, d, w)[2][:, 1].any()


def test_flat_tag_mirror_in_closed_form_is_the_fit_of_the_mirrored_tags():
    """Flat tags over flat anchors: the closed-form mirror pose is Kabsch's fit of the images."""
    ang = np.arange(6) * np.pi / 3
    hexa = np.stack([0.32 * np.cos(ang), 0.32 * np.sin(ang), 0.1 + 0 * ang], -1)
    layout = Layout([f't{i}' for i in range(6)], hexa, [f'a{i}' for i in range(5)],
                    np.array([[0, 0, 0.2], [1, 0, 0.2], [0, 1, 0.2], [1, 1, 0.2], [2, 1, 0.2]]))
    pos, rot = _poses(40, 8)
    from uwb_relpose.core.starts import mirror_image
    t_m, c_m = mirror_image(layout, pos, rot, lm_kernel.FREE_6DOF, None)
    normal, centroid = layout.anchor_plane()
    host = pos[:, None] + np.einsum('kab,mb->kma', rot, layout.tags)
    images = host - 2.0 * ((host - centroid) @ normal)[..., None] * normal
    t_k, c_k = geometry.kabsch(layout.tags, images, np.ones(images.shape[:2]))
    # Both are exact for a rigid image: they agree to rounding (~1e-15 m at 10 m).
    assert np.abs(t_m - t_k).max() <= 1e-12 and np.abs(c_m - c_k).max() <= 1e-12
    assert np.allclose(np.linalg.det(c_m), 1.0)
