"""CRLB (eq. 2-6), its structure, the paper's Remarks 1/3, and Monte Carlo agreement."""

from typing import Optional

from conftest import reference_crlb
import numpy as np
from numpy.typing import ArrayLike
import pytest
from scipy.spatial.transform import Rotation

from uwb_relpose import (crlb_covariance, crlb_covariance_4dof, estimate_pose_batch,
                         fisher_information, Layout, orientation_error_approx,
                         position_error_approx, predict_ranges, smallest_singular_value,
                         UnobservableError)
from uwb_relpose.core import geometry

SIGMA = 0.05           # the paper's range noise (section IV)
# Facing: the body z axis (the tag triangle's normal) points back at the host from (10, 0, 1),
# so all three rotations are well observed and the CRLB is tight at sigma = 5 cm (see below).
PAPER_POS = np.array([10.0, 0.0, 1.0])
PAPER_FACING = geometry.so3_exp(np.array([0.0, -np.pi / 2, 0.0]))


def _harder_layout():
    """Return an irregular 4-tag (non-coplanar) x 5-anchor layout."""
    tags = np.array([[1.6, 0.1, 0.0], [-1.0, 1.4, 0.3], [-0.9, -1.5, -0.2], [0.2, 0.0, 1.2]])
    anchors = np.array([[1.5, 0.0, 0.0], [-0.9, 1.6, 0.2], [-1.1, -1.3, 0.0],
                        [0.2, 0.1, 2.2], [0.5, -0.4, 1.0]])
    return Layout([f't{i}' for i in range(4)], tags, [f'a{j}' for j in range(5)], anchors)


def _harder_sigma():
    """Return per-pair noise 3-6 cm (heteroscedastic) for the harder layout."""
    return 0.03 + 0.03 * np.random.default_rng(2).uniform(size=(4, 5))


def _random_poses(k, seed, distance=10.0):
    rng = np.random.default_rng(seed)
    az = rng.uniform(0.0, 2 * np.pi, k)
    pos = np.stack([distance * np.cos(az), distance * np.sin(az), rng.uniform(-2, 4, k)], -1)
    return pos, Rotation.random(k, random_state=seed).as_matrix()


# ----------------------------------------------------------------------------- structure
def test_crlb_equals_an_independent_finite_difference_reference_with_sigma_and_mask():
    # Reference (conftest): ranges pair by pair as eq. 2-3 reads, a central-difference
    # Jacobian of the left perturbation, sum_ij g g^T / sigma_ij^2 over the used pairs,
    # inverted. Nothing of uwb_relpose's model is reused. 1e-5 relative: see FD_STEP.
    lay = _harder_layout()
    sigma = _harder_sigma()
    mask = np.ones((4, 5), bool)
    mask[2, 4] = mask[0, 1] = False
    pos, rot = np.array([12.0, -4.0, 2.0]), geometry.so3_exp(np.array([0.3, 1.0, -2.0]))
    want = reference_crlb(lay, pos, rot, sigma, mask)
    got = crlb_covariance(lay, pos, rot, sigma, mask)
    scale = np.sqrt(np.outer(np.diag(want), np.diag(want)))     # compare as correlations
    assert np.abs((got - want) / scale).max() < 1e-5
    assert np.allclose(fisher_information(lay, pos, rot, sigma, mask) @ want, np.eye(6),
                       atol=1e-5)
    # The mask and the per-pair sigma matter at this precision: ignoring either is caught.
    assert np.abs((crlb_covariance(lay, pos, rot, sigma) - want) / scale).max() > 1e-3
    assert np.abs((crlb_covariance(lay, pos, rot, sigma.mean(), mask) - want)
                  / scale).max() > 1e-3


def test_crlb_is_symmetric_positive_definite_and_scales_with_sigma_squared(paper_layout):
    cov = crlb_covariance(paper_layout, PAPER_POS, PAPER_FACING, SIGMA)
    assert cov.shape == (6, 6)
    assert np.allclose(cov, cov.T, atol=1e-15)
    assert np.linalg.eigvalsh(cov)[0] > 0.0
    cov2 = crlb_covariance(paper_layout, PAPER_POS, PAPER_FACING, 2 * SIGMA)
    assert np.allclose(cov2, 4.0 * cov, rtol=1e-10, atol=0.0)


def test_largest_crlb_eigenvalue_is_sigma_squared_over_smallest_singular_value(paper_layout):
    # Paper section II.B: the i-th largest CRLB eigenvalue is sigma^2 / s_(7-i)^2.
    pos, rot = _random_poses(10, seed=3)
    for k in range(10):
        cov = crlb_covariance(paper_layout, pos[k], rot[k], SIGMA)
        s6 = smallest_singular_value(paper_layout, pos[k], rot[k])
        assert np.linalg.eigvalsh(cov)[-1] == pytest.approx(SIGMA ** 2 / s6 ** 2, rel=1e-9)


def test_crlb_rotates_with_the_host_frame(paper_layout):
    # Lemma 1 with the left (host-frame) error: moving the host frame by R maps the 6x6
    # covariance to B cov B^T with B = diag(R, R); no other change.
    lay = paper_layout
    r = geometry.so3_exp(np.array([0.4, -1.1, 2.3]))
    shift = np.array([1.0, -2.0, 0.5])
    pos, rot = np.array([9.0, 3.0, 1.5]), geometry.so3_exp(np.array([1.0, 0.2, -0.6]))
    moved = Layout(lay.tag_ids, lay.tags, lay.anchor_ids, lay.anchors @ r.T + shift)
    cov = crlb_covariance(lay, pos, rot, SIGMA)
    cov_moved = crlb_covariance(moved, r @ pos + shift, r @ rot, SIGMA)
    b = np.zeros((6, 6))
    b[:3, :3] = b[3:, 3:] = r
    assert np.allclose(cov_moved, b @ cov @ b.T, rtol=1e-8, atol=1e-12)


def test_crlb_does_not_depend_on_the_body_frame_choice(paper_layout):
    # Re-expressing the tags in a rotated body frame (p' = R p, C' = C R^T) leaves every range
    # and every host-frame perturbation unchanged, so the (host-frame) CRLB is identical.
    lay = paper_layout
    r = geometry.so3_exp(np.array([-0.7, 0.5, 1.9]))
    turned = Layout(lay.tag_ids, lay.tags @ r.T, lay.anchor_ids, lay.anchors)
    pos, rot = np.array([-6.0, 8.0, 2.0]), geometry.so3_exp(np.array([0.3, 0.3, 0.3]))
    assert np.allclose(crlb_covariance(turned, pos, rot @ r.T, SIGMA),
                       crlb_covariance(lay, pos, rot, SIGMA), rtol=1e-8, atol=1e-12)


def test_crlb_batched_over_poses_equals_single_calls(paper_layout):
    pos, rot = _random_poses(7, seed=4)
    batch = crlb_covariance(paper_layout, pos, rot, SIGMA)
    assert batch.shape == (7, 6, 6)
    for k in range(7):
        assert np.allclose(batch[k], crlb_covariance(paper_layout, pos[k], rot[k], SIGMA),
                           rtol=1e-12, atol=0.0)


def test_singular_fim_raises_unobservable_error_naming_directions():
    anchors = np.array([[1.5, 0, 0], [-1, 1.4, 0.1], [-0.9, -1.3, 0], [0.1, 0.2, 2.0],
                        [0.6, -0.5, 1.1], [-0.4, 0.3, 0.9]])
    lay = Layout(['t0', 't1', 't2'], geometry.regular_triangle(1.5),
                 [f'a{j}' for j in range(6)], anchors)
    mask = np.zeros((3, 6), bool)
    mask[0] = True                               # only tag 0 ranges: it can spin about itself
    pos, rot = np.array([5.0, 2.0, 1.0]), geometry.so3_exp(np.array([0.2, 0.3, 1.0]))
    with pytest.raises(UnobservableError) as info:
        crlb_covariance(lay, pos, rot, SIGMA, mask)
    assert isinstance(info.value, ValueError)
    text = str(info.value)
    assert text.startswith('pose: unobservable direction(s)') and '\n' not in text
    assert 'rot_' in text
    assert info.value.directions.shape == (3, 6)          # three free rotations about tag 0


def test_collinear_tags_leave_rotation_about_their_line_unobservable():
    tags = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [1.5, 0.0, 0.0]])
    lay = Layout(['t0', 't1', 't2'], tags, [f'a{j}' for j in range(4)],
                 geometry.regular_tetrahedron(2.5))
    rot = geometry.so3_exp(np.array([0.1, 0.2, 0.9]))
    with pytest.raises(UnobservableError) as info:
        crlb_covariance(lay, np.array([8.0, 1.0, 0.0]), rot, SIGMA)
    (direction,) = info.value.directions
    # Rotating about the tag line through the body origin: a pure host-frame rotation along
    # C x_body with no translation.
    axis = rot @ np.array([1.0, 0.0, 0.0])
    assert np.linalg.norm(direction[:3]) < 1e-6
    assert abs(direction[3:] @ axis) == pytest.approx(1.0, abs=1e-6)


def test_4dof_crlb_inverts_the_information_of_x_y_z_yaw_and_beats_the_6dof_bound(
        paper_layout):
    pos, rot = np.array([7.0, -7.0, 0.5]), geometry.so3_exp(np.array([0.0, 0.0, 0.8]))
    info = fisher_information(paper_layout, pos, rot, SIGMA)
    sel = [0, 1, 2, 5]
    cov4 = crlb_covariance_4dof(paper_layout, pos, rot, SIGMA)
    assert np.allclose(cov4 @ info[np.ix_(sel, sel)], np.eye(4), atol=1e-9)
    # Knowing roll and pitch can only help: cov6[sel, sel] - cov4 is positive semi-definite.
    cov6 = crlb_covariance(paper_layout, pos, rot, SIGMA)
    assert np.linalg.eigvalsh(cov6[np.ix_(sel, sel)] - cov4)[0] > -1e-12


# ----------------------------------------------------------------------------- Remarks 1, 3
@pytest.mark.parametrize('distance', [10.0, 20.0, 40.0])
def test_remark_1_predicts_the_worst_axis_position_std(paper_layout, distance):
    # Remark 1: the worst-axis position std is about sigma d / (3 z_a / 2); it is the minimum
    # over poses (the bound of eq. 2-10 with the altitude-limited column). Over 300 random
    # poses at this distance the CRLB's worst axis stays within -2% / +25% of it (measured
    # -0.5% / +15% at d = 10 m).
    pos, rot = _random_poses(300, seed=5, distance=distance)
    cov = crlb_covariance(paper_layout, pos, rot, SIGMA)
    worst = np.sqrt(np.linalg.eigvalsh(cov[:, :3, :3])[:, -1])
    approx = position_error_approx(SIGMA, distance, paper_layout.anchor_shortest_altitude())
    assert approx == pytest.approx(2 * SIGMA * distance / (3 * 2.5 * np.sqrt(2 / 3)))
    assert 0.98 * approx <= worst.min() and worst.max() <= 1.25 * approx


@pytest.mark.parametrize('distance', [10.0, 20.0, 40.0])
def test_remark_3_predicts_the_worst_axis_rotation_std_within_a_factor_1_5(
        paper_layout, distance):
    # Remark 3 is an order-of-magnitude rule (sigma d / (h_1 sqrt(3) z_a / 2)); the CRLB's
    # worst rotation axis over random orientations spans 0.85x-1.41x of it (measured).
    pos, rot = _random_poses(300, seed=6, distance=distance)
    cov = crlb_covariance(paper_layout, pos, rot, SIGMA)
    worst = np.sqrt(np.linalg.eigvalsh(cov[:, 3:, 3:])[:, -1])
    approx = orientation_error_approx(SIGMA, distance, paper_layout.anchor_shortest_altitude(),
                                      paper_layout.tag_shortest_altitude())
    assert approx / 1.5 <= worst.min() and worst.max() <= 1.5 * approx


def test_crlb_grows_linearly_with_distance(paper_layout):
    # Section IV.A: translation error ~ linear in d (when d >> platform size): doubling d from
    # 20 m to 40 m doubles the worst-axis std to within 5%.
    pos, rot = _random_poses(50, seed=7, distance=20.0)
    near = crlb_covariance(paper_layout, pos, rot, SIGMA)
    far = crlb_covariance(paper_layout, pos * [2.0, 2.0, 1.0], rot, SIGMA)
    ratio = np.sqrt(np.linalg.eigvalsh(far[:, :3, :3])[:, -1]
                    / np.linalg.eigvalsh(near[:, :3, :3])[:, -1])
    assert np.all(np.abs(ratio - 2.0) < 0.1)


# ----------------------------------------------------------------------------- Monte Carlo
def _monte_carlo(layout, pos, rot, sigma, trials, seed, warm,
                 mask: Optional[ArrayLike] = None, dof=6):
    """
    Return per-trial (|e_t|^2, |e_rot|^2, e^T P^-1 e / p) normalised by the CRLB at truth.

    e = [t_hat - t, log(C_hat C^T)]: the left (host-frame) error of the covariance ordering.
    """
    rng = np.random.default_rng(seed)
    f = predict_ranges(layout.tags, layout.anchors, pos, rot)
    d = f + np.broadcast_to(sigma, f.shape) * rng.standard_normal((trials,) + f.shape)
    if mask is not None:
        d[:, ~mask] = np.nan
    res = estimate_pose_batch(layout, d, sigma, initial=(pos, rot) if warm else None, dof=dof)
    e = np.concatenate([res.position - pos, geometry.so3_log(res.rotation @ rot.T)], -1)
    if dof == 6:
        cov = crlb_covariance(layout, pos, rot, sigma, mask)
    else:
        cov = crlb_covariance_4dof(layout, pos, rot, sigma, mask)
        assert np.abs(e[:, 3:5]).max() < 1e-12            # roll and pitch held at the tilt
        e = e[:, [0, 1, 2, 5]]
    p = len(cov)
    et = np.sum(e[:, :3] ** 2, -1) / np.trace(cov[:3, :3])
    er = np.sum(e[:, 3:] ** 2, -1) / np.trace(cov[3:, 3:])
    maha = np.einsum('ki,ij,kj->k', e, np.linalg.inv(cov), e) / p
    return {'translation': et, 'rotation': er, 'mahalanobis': maha}


def _assert_efficient(stats, bias):
    """
    Assert each mean ratio is 1 within 4 Monte Carlo standard errors plus the bias term.

    Tolerance = 4 * std(x)/sqrt(N) (the MC standard error of the mean of x, so a correct CRLB
    fails with probability ~6e-5 per statistic) + `bias`, the O(sigma^2) excess of the ML
    estimator's MSE over the first-order bound (second-order terms of the range model; the
    CRLB is exact only as sigma -> 0). Each call site states its measured value.
    """
    for name, x in stats.items():
        tol = 4.0 * x.std() / np.sqrt(len(x)) + bias
        assert abs(x.mean() - 1.0) <= tol, f'{name}: E/CRLB = {x.mean():.4f}, tol {tol:.4f}'


def test_crlb_matches_monte_carlo_at_papers_setup_local_estimator(paper_layout):
    # Local efficiency: the ML estimate warm-started at the truth (the basin of the true
    # minimum) has covariance = CRLB at the truth. 10,000 trials: MC standard errors 1.0% (t),
    # 1.4% (rot), 0.6% (Mahalanobis).
    # Bias measured with 40,000 trials: -0.5% (t), +1.5% (rot), +1.1% (Mahalanobis); 0.03.
    stats = _monte_carlo(paper_layout, PAPER_POS, PAPER_FACING, SIGMA, 10000, seed=10,
                         warm=True)
    _assert_efficient(stats, bias=0.03)


def test_crlb_matches_monte_carlo_at_papers_setup_uninformed_estimator(paper_layout):
    # The full estimator from the uninformed start, at a pose where the tag triangle faces the
    # host (CRLB tight; at edge-on orientations the ML rotation error has a heavier tail than
    # the bound, ~1-2% of epochs on a distinct minimum). 3,000 trials: MC standard errors 1.8%
    # (t), 2.6% (rot), 1.1% (Mahalanobis).
    # Bias measured with 40,000 trials: +0.3% (t), +0.6% (rot), +1.5% (Mahalanobis); 0.03.
    stats = _monte_carlo(paper_layout, PAPER_POS, PAPER_FACING, SIGMA, 3000, seed=11,
                         warm=False)
    _assert_efficient(stats, bias=0.03)


HARDER_POS = np.array([20.0, 0.0, 1.0])
HARDER_ROT = geometry.so3_exp(np.array([2.0, 0.5, -0.7]))


def _harder_mask():
    mask = np.ones((4, 5), bool)
    mask[2, 4] = False                               # one pair never ranges
    return mask


@pytest.mark.parametrize('warm,trials,seed', [(True, 10000, 12), (False, 2000, 13)],
                         ids=['local', 'uninformed'])
def test_crlb_matches_monte_carlo_on_an_irregular_layout_at_20m(warm, trials, seed):
    # Harder: irregular 4x5 layout, 20 m, per-pair sigma 3-6 cm, one missing pair (CRLB
    # position std 0.31 m, rotation 0.17 rad). MC standard errors at 10,000 (2,000) trials:
    # 1.0% (2.3%) t, 1.5% (3.3%) rot, 0.6% (1.4%) Mahalanobis. Bias measured with 20,000
    # trials: -0.3% (t), +2.6% (rot), +3.3% (Mahalanobis) warm; -0.1%, +2.2%, +3.1%
    # uninformed; allow 0.06 (rotation std 0.17 rad, so the O(sigma^2) excess is about twice
    # that at the paper's 0.12 rad).
    stats = _monte_carlo(_harder_layout(), HARDER_POS, HARDER_ROT, _harder_sigma(), trials,
                         seed=seed, warm=warm, mask=_harder_mask())
    _assert_efficient(stats, bias=0.06)


def _two_tag_layout():
    return Layout(['t0', 't1'], [[1.25, 0.0, 0.0], [-1.25, 0.0, 0.0]],
                  [f'a{j}' for j in range(4)], geometry.regular_tetrahedron(2.5))


@pytest.mark.parametrize('warm,trials,seed', [(True, 5000, 14), (False, 2000, 15)],
                         ids=['local', 'uninformed'])
def test_4dof_crlb_matches_monte_carlo_with_two_tags(warm, trials, seed):
    # 4-DOF (x, y, z, yaw), level robot, tag line across the line of sight (yaw well observed).
    # MC standard errors at 5,000 (2,000) trials: 1.4% (2.2%) t, 2.0% (3.4%) yaw, 1.1% (1.7%)
    # Mahalanobis.
    # Bias measured with 20,000 trials: +0.4% (t), +1.5% (yaw), +2.8% (Mahalanobis; the
    # lateral position's range curvature, sigma_lat^2 / (2 d) ~ 2 mm vs sigma = 5 cm); 0.05.
    rot = geometry.so3_exp(np.array([0.0, 0.0, 1.5]))
    stats = _monte_carlo(_two_tag_layout(), PAPER_POS, rot, SIGMA, trials, seed=seed,
                         warm=warm, dof=4)
    _assert_efficient(stats, bias=0.05)
