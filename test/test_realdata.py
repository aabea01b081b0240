"""Real-radio effects: priors (MAP), mirror ambiguity, robust estimation, simulator realism."""

import numpy as np
import pytest

from uwb_relpose import crlb_covariance, estimate_pose, fisher_information, Layout
from uwb_relpose.core import geometry
from uwb_relpose.core.model import predict_ranges
from uwb_relpose.core.solver import make_priors
from uwb_relpose.data.sim import RangeSimulator
from uwb_relpose.tracking.tracker import Tracker, TrackerConfig

UP = np.array([0.0, 0.0, 1.0])


def hexagon_layout():
    """Return the flat hexagon of the public data set: 6 radios per robot, 0.32 m radius."""
    ang = np.arange(6) * np.pi / 3
    hexa = np.stack([0.32 * np.cos(ang), 0.32 * np.sin(ang), 0 * ang], -1)
    return Layout([f't{i}' for i in range(6)], hexa, [f'a{i}' for i in range(6)], hexa)


def coplanar_layout():
    """Return a paper-sized layout whose 4 anchors lie in the host's z = 0 plane."""
    anchors = np.array([[1.5, 0, 0], [-1.5, 0, 0], [0, 1.5, 0], [0, -1.5, 0.0]])
    return Layout(['t0', 't1', 't2'], geometry.regular_triangle(2.5), ['a0', 'a1', 'a2', 'a3'],
                  anchors)


def random_poses(rng, n, d_lo=2.0, d_hi=10.0, z_lo=0.3, z_hi=1.5, tilt=0.05):
    dist = rng.uniform(d_lo, d_hi, n)
    az = rng.uniform(0, 2 * np.pi, n)
    pos = np.stack([dist * np.cos(az), dist * np.sin(az), rng.uniform(z_lo, z_hi, n)], -1)
    rv = np.stack([rng.normal(size=n) * tilt, rng.normal(size=n) * tilt,
                   rng.uniform(-np.pi, np.pi, n)], -1)
    return pos, geometry.so3_exp(rv)


def run_tracker(layout, poses, sim, config, altitude_sigma=0.05):
    """Feed one independent epoch per pose (gravity, altitude prior, ranges); return errors."""
    tr = Tracker(layout, config)
    et, er = [], []
    for k, (pos, rot) in enumerate(zip(*poses)):
        stamp = (k + 1) * 10**9
        tr.add_gravity('host', UP, stamp)
        tr.add_gravity('tracked', rot.T @ UP, stamp)
        tr.add_prior(np.array([0.0, 0.0, pos[2]]), np.eye(3),
                     np.diag([1e12, 1e12, altitude_sigma ** 2, 1e12, 1e12, 1e12]), stamp)
        d = sim.ranges(pos, rot)
        for i, tag in enumerate(layout.tag_ids):
            for j, anc in enumerate(layout.anchor_ids):
                tr.add_range(f'{tag}:{anc}', float(d[i, j]), 0.0, 0.0, 100.0, stamp, stamp)
        out = tr.solve()
        assert out.result is not None, out.reason
        et.append(np.linalg.norm(out.result.position - pos))
        er.append(geometry.rotation_error(rot, out.result.rotation))
    return np.array(et), np.array(er), tr


def test_robust_tracker_stays_within_1_2x_of_the_outlier_free_error_at_3_percent_nlos():
    layout = hexagon_layout()
    rng = np.random.default_rng(0)
    poses = random_poses(rng, 120)
    # Independent epochs (no warm start) so every epoch is a fresh, honest trial.
    clean = run_tracker(layout, poses, RangeSimulator(layout, 0.05, seed=1),
                        TrackerConfig(loss='linear', gate_sigma=1e9, warm_start_timeout=0.0,
                                      max_residual_rms=100.0))
    dirty_sim = RangeSimulator(layout, 0.05, seed=1, nlos_probability=0.03, nlos_mean=2.0)
    robust = run_tracker(layout, poses, dirty_sim,
                         TrackerConfig(warm_start_timeout=0.0, max_residual_rms=100.0))
    rmse = (lambda e: np.sqrt(np.mean(e ** 2)))
    # Measured 1.05 on 200 epochs: 1.2 is the bar; both runs share poses and noise seed.
    assert rmse(robust[0]) <= 1.2 * rmse(clean[0])
    assert rmse(robust[1]) <= 1.2 * rmse(clean[1])
    assert sum(robust[2].gated.values()) > 0        # the gate did drop outliers, per link


def test_gravity_prior_shrinks_the_rotation_error_as_the_posterior_bound_predicts():
    layout = Layout.regular(2.5, 2.5)
    pos, rot = np.array([10.0, 0.0, 1.0]), geometry.so3_exp(np.array([0.05, -0.03, 1.0]))
    sigma_g = 0.02
    gravity = (UP, rot.T @ UP, sigma_g)
    pri = make_priors(1, gravity=gravity)
    post = np.linalg.inv(fisher_information(layout, pos, rot, 0.05)
                         + pri.information(rot[None])[0])
    plain = crlb_covariance(layout, pos, rot, 0.05)
    rng = np.random.default_rng(3)
    trials = 600
    err_with, err_without = [], []
    d0 = predict_ranges(layout.tags, layout.anchors, pos, rot)
    for _ in range(trials):
        d = d0 + rng.normal(size=d0.shape) * 0.05
        # Gravity measured with noise sigma_g on the tracked robot's up vector.
        up_b = geometry.so3_exp(rng.normal(size=3) * sigma_g / np.sqrt(2)) @ (rot.T @ UP)
        up_g = geometry.so3_exp(rng.normal(size=3) * sigma_g / np.sqrt(2)) @ UP
        r1 = estimate_pose(layout, d, 0.05, initial=(pos, rot), gravity=(up_g, up_b, sigma_g))
        r0 = estimate_pose(layout, d, 0.05, initial=(pos, rot))
        err_with.append(geometry.so3_log(r1.rotation @ rot.T))
        err_without.append(geometry.so3_log(r0.rotation @ rot.T))
    mse_with = np.mean(np.sum(np.square(err_with), -1))
    mse_without = np.mean(np.sum(np.square(err_without), -1))
    bound_with, bound_without = np.trace(post[3:, 3:]), np.trace(plain[3:, 3:])
    assert bound_with < 0.5 * bound_without          # the prior removes roll/pitch variance
    # E|e|^2 estimated from 600 trials: relative standard error sqrt(2/(3*600))~3.3% for a
    # 3-dof Gaussian; 4 standard errors plus 5% for the MAP's small nonlinearity bias.
    assert mse_with == pytest.approx(bound_with, rel=4 * 0.033 + 0.05)
    assert mse_with < 0.6 * mse_without


def test_coplanar_anchors_without_help_flag_the_twin_and_cover_it_in_the_covariance():
    layout = coplanar_layout()
    pos, rot = np.array([6.0, 2.0, 1.5]), geometry.so3_exp(np.array([0.1, 0.0, 0.7]))
    d = predict_ranges(layout.tags, layout.anchors, pos, rot)
    res = estimate_pose(layout, d, 0.05)
    assert res.ambiguous and res.alternatives
    twin = res.alternatives[0]['position']
    assert twin[2] == pytest.approx(-pos[2], abs=1e-3)        # reflected about z = 0
    # Not over-confident: the z std covers the twin's distance (mixture of both).
    assert np.sqrt(res.covariance[2, 2]) >= 0.9 * abs(pos[2])


@pytest.mark.parametrize('mechanism', ['half_space', 'prior', 'continuity', 'gravity'])
def test_each_mechanism_resolves_the_mirror_twin(mechanism):
    layout = coplanar_layout()
    pos = np.array([6.0, 2.0, 1.5])
    rot = geometry.so3_exp(np.array([0.1, 0.0, 0.7]))
    d = predict_ranges(layout.tags, layout.anchors, pos, rot)
    if mechanism == 'half_space':
        res = estimate_pose(layout, d, 0.05, half_space='above')
        low = estimate_pose(layout, d, 0.05, half_space='below')
        assert low.position[2] < 0 and not low.ambiguous
    elif mechanism == 'prior':
        cov = np.diag([1e12, 1e12, 0.3 ** 2, 1e12, 1e12, 1e12])    # an altimeter's altitude
        res = estimate_pose(layout, d, 0.05, prior=(np.array([0, 0, 1.5]), np.eye(3), cov))
        assert res.resolution == 'prior'
    elif mechanism == 'continuity':
        # Continuity carries a resolution that an earlier epoch made; it makes none itself.
        res = estimate_pose(layout, d, 0.05, initial=(pos + 0.2, rot), carry_resolution=True)
        assert res.resolution == 'continuity'
        fresh = estimate_pose(layout, d, 0.05, initial=(pos + 0.2, rot))
        assert fresh.ambiguous and fresh.resolution == ''
    else:
        # A tilted tracked robot: its twin is tilted the other way, which gravity rules out.
        rot = geometry.so3_exp(np.array([0.6, 0.0, 0.7]))
        d = predict_ranges(layout.tags, layout.anchors, pos, rot)
        res = estimate_pose(layout, d, 0.05, gravity=(UP, rot.T @ UP, 0.02))
        assert res.resolution == 'prior'
    assert not res.ambiguous
    assert np.allclose(res.position, pos, atol=1e-3)


def test_tracker_rejects_and_counts_bad_imu_and_prior_inputs():
    tr = Tracker(Layout.regular(2.5, 2.5))
    assert tr.add_gravity('tracked', [np.nan, 0, 1], 1) == 'imu_nan'
    assert tr.add_gravity('host', [0, 0, 0], 1) == 'imu_zero_norm'
    assert tr.add_gravity('elsewhere', [0, 0, 1], 1) == 'imu_unknown_robot'
    assert tr.add_prior(np.zeros(3), np.eye(3), -np.eye(6), 1) == 'prior_not_positive_definite'
    assert tr.add_prior(np.full(3, np.nan), np.eye(3), np.eye(6), 1) == 'prior_nan'
    assert sum(tr.rejected_inputs.values()) == 5
    assert tr.add_gravity('host', [0, 0, 9.8], 1) is None


def test_stale_gravity_is_not_used_and_is_counted():
    layout = Layout.regular(2.5, 2.5)
    tr = Tracker(layout, TrackerConfig(imu_timeout=0.5))
    pos, rot = np.array([8.0, 1.0, 1.0]), np.eye(3)
    tr.add_gravity('host', UP, 0)
    tr.add_gravity('tracked', UP, 0)
    d = predict_ranges(layout.tags, layout.anchors, pos, rot)
    stamp = 2 * 10**9                                   # 2 s after the gravity
    for i, tag in enumerate(layout.tag_ids):
        for j, anc in enumerate(layout.anchor_ids):
            tr.add_range(f'{tag}:{anc}', float(d[i, j]), 0.0, 0.0, 100.0, stamp, stamp)
    out = tr.solve()
    assert out.publish and tr.last_priors == 'none' and tr.stats['gravity_stale'] == 1


def test_simulator_biases_one_sided_outliers_and_dropouts_have_their_rates():
    layout = Layout.regular(2.5, 2.5)
    bias = np.zeros((3, 4))
    bias[0, 1], bias[2, 3] = 0.18, -0.19
    sim = RangeSimulator(layout, 0.05, seed=4, bias=bias, nlos_probability=0.03, nlos_mean=2.0,
                         dropout_probability=0.1)
    pos = np.broadcast_to([9.0, 0.0, 1.0], (20000, 3))
    rot = np.broadcast_to(np.eye(3), (20000, 3, 3))
    err = sim.ranges(pos, rot) - predict_ranges(layout.tags, layout.anchors, pos, rot)
    lost = np.isnan(err)
    # 240,000 draws: binomial standard errors 0.0006 (dropout) and 0.0004 (NLOS); 5 SE bounds.
    assert lost.mean() == pytest.approx(0.1, abs=0.003)
    e = err - bias
    big = np.abs(e[~lost]) > 0.5
    assert (e[~lost] > 0.5).mean() == pytest.approx(0.03 * np.exp(-0.5 / 2.0), abs=0.002)
    assert (e[~lost][big] < 0).mean() < 0.001          # outliers are one-sided (longer)
    med = np.nanmedian(err, axis=0)
    assert med[0, 1] == pytest.approx(0.18, abs=0.01)
    assert med[2, 3] == pytest.approx(-0.19, abs=0.01)


@pytest.mark.parametrize('stated, real', [(0.086, 0.24), (0.05, 0.05)])
def test_understated_radio_noise_is_measured_and_the_covariance_stays_consistent(stated, real):
    layout = Layout.regular(2.5, 2.5)
    rng = np.random.default_rng(11)
    # Unbiased links: the test is about the noise scale alone (no bias consider term).
    tr = Tracker(layout, TrackerConfig(range_sigma=stated, max_residual_rms=100.0,
                                       link_bias_sigma=0.0))
    pos, rot = np.array([5.0, 2.0, 1.0]), geometry.so3_exp(np.array([0.0, 0.0, 0.5]))
    d0 = predict_ranges(layout.tags, layout.anchors, pos, rot)
    errs, traces = [], []
    for k in range(300):
        d = d0 + rng.normal(size=d0.shape) * real
        stamp = (k + 1) * 10**8
        for i, tag in enumerate(layout.tag_ids):
            for j, anc in enumerate(layout.anchor_ids):
                tr.add_range(f'{tag}:{anc}', float(d[i, j]), 0.0, 0.0, 100.0, stamp, stamp)
        out = tr.solve()
        assert out.publish, out.reason
        if k >= 100:
            res = out.result
            errs.append(np.sum((res.position - pos) ** 2))
            traces.append(np.trace(res.covariance[:3, :3]))
    # The scale is a median over 50 epochs of 6-dof fits: ~10% noise, so 20% bounds; below the
    # 1.2 dead band it stays exactly 1.
    want = real / stated if real / stated > 1.2 else 1.0
    assert tr.sigma_scale == pytest.approx(want, rel=0.2)
    # The published position covariance matches the real error: the MSE over 200 epochs of a
    # 3-dof Gaussian has a relative standard error sqrt(2/600) ~ 6%; 4 SE = 25%. Unadapted,
    # the ratio would be (0.24/0.086)^2 ~ 7.8. (Rotation at 0.24 m noise is too non-Gaussian
    # for a mean-NEES test: its tails, not the scale, would dominate.)
    assert np.mean(errs) / np.mean(traces) == pytest.approx(1.0, abs=0.25)


def test_robust_default_keeps_gaussian_efficiency_within_1_05():
    # Clean Gaussian ranges, paper layout at 5 m (a unimodal likelihood), the tracker's
    # defaults (Huber 1.345 sigma + 4-sigma gate + adaptive sigma): 12 poses, 125 epochs each
    # of fresh noise, tracked with warm starts as the node does.
    layout = Layout.regular(2.5, 2.5)
    rng = np.random.default_rng(21)
    poses = 12
    ang = rng.uniform(0, 2 * np.pi, poses)
    pos = np.stack([5 * np.cos(ang), 5 * np.sin(ang), rng.uniform(0.5, 2.0, poses)], -1)
    rot = geometry.so3_exp(np.stack([0 * ang, 0 * ang, rng.uniform(-np.pi, np.pi, poses)], -1))
    sim = RangeSimulator(layout, 0.05, seed=22)
    tr = Tracker(layout)
    sq, tr_cov = [], []
    stamp = 0
    for p in range(poses):
        bound = np.trace(crlb_covariance(layout, pos[p], rot[p], 0.05)[:3, :3])
        for _ in range(125):
            d = sim.ranges(pos[p], rot[p])
            stamp += 10**8
            for i, tag in enumerate(layout.tag_ids):
                for j, anc in enumerate(layout.anchor_ids):
                    tr.add_range(f'{tag}:{anc}', float(d[i, j]), 0.0, 0.0, 100.0, stamp,
                                 stamp)
            res = tr.solve().result
            sq.append(np.sum((res.position - pos[p]) ** 2))
            tr_cov.append(bound)
    efficiency = np.sqrt(np.mean(sq) / np.mean(tr_cov))
    # Huber at 1.345 sigma has ~95% Gaussian efficiency (RMSE ratio ~1.025); the MC estimate
    # of the ratio over 1,500 epochs has a relative standard error of ~sqrt(1/(6 * 1500)) ~
    # 1.1%, so the 1.05 bound sits about 2 standard errors above the expected value.
    assert efficiency <= 1.05, efficiency
    assert tr.sigma_scale == 1.0


def test_four_dof_tracker_takes_roll_and_pitch_from_gravity():
    # Two tags suffice in 4-DOF; a tilted tracked robot is solved with its measured tilt.
    layout = Layout(['t0', 't1'], [[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]], ['a0', 'a1', 'a2', 'a3'],
                    geometry.regular_tetrahedron(2.5))
    tilt = geometry.so3_exp(np.array([0.15, -0.1, 0.0]))
    rot = geometry.so3_exp(np.array([0.0, 0.0, 0.8])) @ tilt
    pos = np.array([6.0, 2.0, 1.0])
    tr = Tracker(layout, TrackerConfig(dof=4))
    tr.add_gravity('host', UP, 10**9)
    tr.add_gravity('tracked', rot.T @ UP, 10**9)
    d = predict_ranges(layout.tags, layout.anchors, pos, rot)
    for i, tag in enumerate(layout.tag_ids):
        for j, anc in enumerate(layout.anchor_ids):
            tr.add_range(f'{tag}:{anc}', float(d[i, j]), 0.0, 0.0, 100.0, 10**9, 10**9)
    res = tr.solve().result
    # Noise-free: exact up to the solver's stopping rule (1e-4 sigma of ~0.1 m).
    assert np.allclose(res.position, pos, atol=1e-4)
    assert geometry.rotation_error(rot, res.rotation) < 1e-4
    # Without gravity the level assumption is wrong by the tilt (0.18 rad): so is the fit.
    level = Tracker(layout, TrackerConfig(dof=4, max_residual_rms=100.0))
    for i, tag in enumerate(layout.tag_ids):
        for j, anc in enumerate(layout.anchor_ids):
            level.add_range(f'{tag}:{anc}', float(d[i, j]), 0.0, 0.0, 100.0, 10**9, 10**9)
    assert geometry.rotation_error(rot, level.solve().result.rotation) > 0.1
