"""
Fusion over time through the Tracker: odometry in, the window's poses, the twin, the biases.

Sessions are simulated: two robots with flat hexagons of six radios (the arrays whose single
epoch is weakest), both driving, with odometry from the package's simulator.
"""

import math

import numpy as np
import pytest
from scipy.stats import chi2

from uwb_relpose import Layout
from uwb_relpose.core import geometry
from uwb_relpose.core.model import predict_ranges
from uwb_relpose.data.sim import noisy_odometry, OdometryConfig
from uwb_relpose.tools.evaluate import on_wrong_twin
from uwb_relpose.tracking.batch import solve_trackers
from uwb_relpose.tracking.calibration import calibration_yaml, load_calibration_file
from uwb_relpose.tracking.odometry import OdometryBuffer
from uwb_relpose.tracking.tracker import Tracker, TrackerConfig

S = 10**9
SIGMA = 0.05
ODOMETRY = OdometryConfig(translation_noise=0.02, rotation_noise=0.0035)
UP = np.array([0.0, 0.0, 1.0])


def hexagon_layout() -> Layout:
    """Return both robots' flat hexagons (0.32 m radius): 36 links."""
    ang = np.arange(6) * np.pi / 3
    h = np.stack([0.32 * np.cos(ang), 0.32 * np.sin(ang), 0 * ang], -1)
    return Layout([f't{i}' for i in range(6)], h, [f'a{i}' for i in range(6)], h)


LAYOUT = hexagon_layout()


def session(k: int, seed: int, height=lambda t: 1.0 + 0 * t):
    """Return a session: relative poses, both robots' odometry, 1 s apart."""
    rng = np.random.default_rng(seed)
    t = np.arange(k, dtype=float)
    az = rng.uniform(0, 2 * np.pi) + 0.3 * np.sin(t / 15.0)
    dist = 6.0 + 2.0 * np.sin(t / 23.0)
    pos = np.stack([dist * np.cos(az), dist * np.sin(az), height(t)], -1)
    rot = geometry.so3_exp(np.stack([0 * t, 0 * t, rng.uniform(0, 6) + 0.1 * t], -1))
    yaw = np.cumsum(rng.normal(0.0, 0.2, k))
    h_pos = np.cumsum(np.stack([0.5 * np.cos(yaw), 0.5 * np.sin(yaw), 0 * yaw], -1), 0)
    h_rot = geometry.so3_exp(np.stack([0 * yaw, 0 * yaw, yaw], -1))
    odom = {'host': noisy_odometry(t, h_pos, h_rot, ODOMETRY, rng),
            'tracked': noisy_odometry(t, h_pos + np.einsum('kij,kj->ki', h_rot, pos),
                                      h_rot @ rot, ODOMETRY, rng)}
    return pos, rot, odom, rng


def run(tracker: Tracker, pos, rot, odom, rng, bias=0.0, gravity=True, altitude=True,
        odom_until=math.inf, altitude_fault=None, gravity_fault=None):
    """
    Feed a session epoch by epoch; return the published outputs (None where none).

    altitude_fault: (epoch, metres) added to that epoch's altitude prior; gravity_fault:
    (epoch, rad) of a tilt of that epoch's tracked gravity about x.
    """
    outs = []
    for k in range(len(pos)):
        stamp = (k + 1) * S
        if gravity:
            tilt = gravity_fault[1] if gravity_fault and gravity_fault[0] == k else 0.0
            tracker.add_gravity('host', UP, stamp)
            tracker.add_gravity('tracked', geometry.so3_exp(np.array([tilt, 0.0, 0.0]))
                                @ rot[k].T @ UP, stamp)
        if altitude:
            wrong = altitude_fault[1] if altitude_fault and altitude_fault[0] == k else 0.0
            tracker.add_prior([0.0, 0.0, pos[k, 2] + wrong + rng.normal() * 0.04], np.eye(3),
                              np.diag([1e12, 1e12, 0.04 ** 2, 1e12, 1e12, 1e12]), stamp)
        if k < odom_until:
            for robot, (p, r) in odom.items():
                tracker.add_odometry(robot, stamp, p[k], geometry.rotation_to_quaternion(r[k]))
        d = predict_ranges(LAYOUT.tags, LAYOUT.anchors, pos[k], rot[k]) + bias + \
            rng.normal(0.0, SIGMA, (LAYOUT.m, LAYOUT.n))
        for i, tag in enumerate(LAYOUT.tag_ids):
            for j, anc in enumerate(LAYOUT.anchor_ids):
                tracker.add_range(f'{tag}:{anc}', float(d[i, j]), 0.0, 0.0, 100.0, stamp, None)
        out = tracker.solve()
        outs.append(out if out.publish else None)
    return outs


def config(**kw) -> TrackerConfig:
    """Return the config of these sessions: white noise, unbiased links unless told."""
    kw.setdefault('link_bias_sigma', 0.0)
    return TrackerConfig(range_sigma=SIGMA, range_correlation_time=0.0, **kw)


def errors(outs, pos, rot, skip: int = 5):
    """Return the published poses' position error in metres and NEES, after `skip` epochs."""
    err, nees = [], []
    for k, o in enumerate(outs):
        if o is None or k < skip:
            continue
        e = np.concatenate([o.result.position - pos[k],
                            geometry.so3_log(o.result.rotation @ rot[k].T)])
        err.append(np.linalg.norm(e[:3]))
        nees.append(float(e @ np.linalg.solve(o.result.covariance, e)))
    return np.array(err), np.array(nees)


def test_the_window_is_more_accurate_than_the_epoch_and_honest_both_sides():
    """Window vs epoch on the same sessions: smaller errors, NEES shaped like chi-square(6)."""
    err = {'epoch': [], 'window': []}
    nees = []
    for seed in range(3):
        pos, rot, odom, _ = session(80, seed)
        for fusion in err:
            outs = run(Tracker(LAYOUT, config(fusion=fusion)), pos, rot, odom,
                       np.random.default_rng(seed + 10))
            assert sum(o is not None for o in outs) == 80, fusion
            e, n = errors(outs, pos, rot)
            err[fusion].extend(e)
            if fusion == 'window':
                nees.extend(n)
    rms = {f: float(np.sqrt(np.mean(np.square(e)))) for f, e in err.items()}
    # The window averages ~10 epochs tied by odometry: measured 0.4x; 0.7x leaves room for
    # the seeds' spread without letting a window no better than an epoch pass.
    assert rms['window'] < 0.7 * rms['epoch'], rms
    nees = np.array(nees)
    inside = float(np.mean(nees <= chi2.ppf(0.95, 6)))
    ratio = float(np.median(nees) / chi2.median(6))
    # 225 poses, correlated over a window (~10 epochs): ~25 independent looks. The bands
    # are the two-sided targets, widened by 2 binomial standard errors of 25 looks
    # on the share (0.04 each side) so that a calibrated window passes with 95% confidence.
    assert 0.86 <= inside <= 1.0, inside
    assert 0.5 <= ratio <= 1.5, ratio


def test_stale_odometry_falls_back_to_epochs_and_says_so():
    """Odometry stopping: every epoch still published, solved alone, the state says why."""
    pos, rot, odom, rng = session(30, 3)
    tr = Tracker(LAYOUT, config())
    outs = run(tr, pos, rot, odom, rng, odom_until=15)
    assert all(o is not None for o in outs)
    fused = tr.stats['fused']
    # Epoch 1 starts the window, 2..15 are fused; 16.. have no odometry after them.
    assert fused == 14, fused
    assert tr.fusion_state.startswith('epoch: odometry stale'), tr.fusion_state
    assert 'host' in tr.fusion_state and 'tracked' in tr.fusion_state


def test_without_any_odometry_the_tracker_runs_per_epoch_and_says_so():
    """No odometry at all: the epoch estimator, named in the state."""
    pos, rot, odom, rng = session(5, 4)
    tr = Tracker(LAYOUT, config())
    run(tr, pos, rot, {}, rng)
    assert tr.stats['fused'] == 0 and tr.stats['published'] == 5
    assert tr.fusion_state == 'epoch: no odometry of host and tracked'


def test_a_change_of_relative_height_seen_through_odometry_settles_the_twin():
    """Flat arrays, ranges and gravity only: the twin stays open until the height changes."""
    flat = session(40, 5, height=lambda t: 1.0 + 0 * t)
    climb = session(40, 5, height=lambda t: 1.0 + 1.5 * np.clip((t - 10) / 20, 0, 1))
    # Through the plane: from 1 m above to 1 m below (the mirror image would climb instead).
    cross = session(40, 5, height=lambda t: 1.0 - 2.0 * np.clip((t - 10) / 20, 0, 1))
    verdict = {}
    for name, (pos, rot, odom, rng) in {'flat': flat, 'climb': climb, 'cross': cross}.items():
        tr = Tracker(LAYOUT, config())
        outs = run(tr, pos, rot, odom, rng, altitude=False)
        est = np.array([o.result.position for o in outs])
        wrong = on_wrong_twin(LAYOUT, est, pos, rot)
        flagged = np.array([o.result.ambiguous for o in outs])
        assert not np.any(wrong & ~flagged), name         # never the wrong twin unflagged
        verdict[name] = flagged
    # Level robots driving at one relative height: the mirrored track fits the ranges and
    # the odometry alike, so the twin stays open.
    assert verdict['flat'][-10:].all()
    # Climbing 1.5 m (the mirror image would have to descend): settled, and on the truth.
    assert not verdict['climb'][-10:].any()


def test_the_learnt_link_biases_match_the_truth_and_round_trip_as_a_calibration(tmp_path):
    """Biased links, a moving pair: the window learns each link's bias online, honestly."""
    pos, rot, odom, rng = session(120, 6)
    bias = np.random.default_rng(7).normal(0.0, 0.1, (LAYOUT.m, LAYOUT.n))
    tr = Tracker(LAYOUT, config(link_bias_sigma=0.15, link_bias_walk=0.0))
    run(tr, pos, rot, odom, rng, bias=bias)
    cal = tr.learned_calibration()
    err = cal.bias - bias
    stderr = np.asarray(cal.bias_stderr)
    # The links' differences are seen by every epoch's geometry: measured 0.005 m RMS
    # against the 0.1 m spread of the biases; 0.01 fails a window that did not learn them.
    assert np.sqrt(np.mean((err - err.mean()) ** 2)) < 0.01
    # Their common part trades against the distance and is seen only through the pair's
    # turning: it is as uncertain as the window says. The mean's std is at most the mean of
    # the links' stds (Cauchy-Schwarz), so 3 of those bound it at 3 sigma or more.
    assert abs(err.mean()) < 3.0 * stderr.mean(), (err.mean(), stderr.mean())
    assert np.all((stderr > 0.0) & (stderr < 0.15 / 3))     # learnt: well below the prior
    path = tmp_path / 'cal.yaml'
    path.write_text(calibration_yaml(LAYOUT, cal, 'learnt online'))
    back = load_calibration_file(LAYOUT, path)
    # The file keeps micrometres.
    assert np.allclose(back.bias, cal.bias, atol=1e-6)
    assert np.allclose(back.bias_stderr, cal.bias_stderr, atol=1e-6)


def test_a_batch_of_window_trackers_gives_what_each_tracker_gives_alone():
    """solve_trackers with window trackers: the same poses as each tracker's own solve."""
    sessions = [session(12, 20 + r) for r in range(3)]
    outs = {}
    for mode in ('alone', 'batch'):
        trackers = [Tracker(LAYOUT, config()) for _ in sessions]
        outs[mode] = []
        for k in range(12):
            stamp = (k + 1) * S
            for tr, (pos, rot, odom, _) in zip(trackers, sessions):
                for robot, (p, r) in odom.items():
                    tr.add_odometry(robot, stamp, p[k], geometry.rotation_to_quaternion(r[k]))
                d = predict_ranges(LAYOUT.tags, LAYOUT.anchors, pos[k], rot[k])
                for i, tag in enumerate(LAYOUT.tag_ids):
                    for j, anc in enumerate(LAYOUT.anchor_ids):
                        tr.add_range(f'{tag}:{anc}', float(d[i, j]), 0.0, 0.0, 100.0, stamp,
                                     None)
            tick = [tr.solve() for tr in trackers] if mode == 'alone' else \
                solve_trackers([(tr, None) for tr in trackers])
            outs[mode].append(tick)
        assert all(tr.stats['fused'] == 11 for tr in trackers), mode
    for a_tick, b_tick in zip(outs['alone'], outs['batch']):
        for a, b in zip(a_tick, b_tick):
            assert a.publish and b.publish
            assert np.array_equal(a.result.position, b.result.position)
            assert np.array_equal(a.result.covariance, b.result.covariance)


@pytest.mark.parametrize('position, orientation, reason', [
    ([np.nan, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0], 'odom_nan'),
    ([0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], 'odom_bad_orientation'),
    ([0.0, 0.0, 0.0], [np.inf, 0.0, 0.0, 1.0], 'odom_bad_orientation'),
    ([0.0, 0.0, 1e308 * 10], [0.0, 0.0, 0.0, 1.0], 'odom_nan'),
])
def test_a_bad_odometry_message_is_rejected_counted_and_changes_nothing(
        position, orientation, reason):
    """NaN, zero or infinite quaternions: rejected with a reason, the buffer unchanged."""
    tr = Tracker(LAYOUT, config())
    assert tr.add_odometry('host', S, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]) is None
    buf = tr.fusion.odometry['host']
    assert tr.add_odometry('host', 2 * S, position, orientation) == reason
    assert tr.rejected_inputs[reason] == 1 and len(buf) == 1
    assert tr.add_odometry('host', 0, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]) == \
        'odom_unset_stamp'
    assert tr.add_odometry('elsewhere', S, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]) == \
        'odom_unknown_robot'


def test_odometry_is_interpolated_between_samples_and_extrapolated_up_to_the_timeout():
    """A constant turn and speed: interpolated and extrapolated poses are exact."""
    buf = OdometryBuffer(timeout=0.5)
    for k in range(5):
        yaw = 0.1 * k
        buf.add(k * S, [0.5 * k, 0.0, 0.0], geometry.so3_exp(np.array([0.0, 0.0, yaw])))
    for when in (1.25, 3.5, 4.0, 4.4):
        p, r = buf.pose_at(int(when * S))
        assert np.allclose(p, [0.5 * when, 0.0, 0.0], atol=1e-12)
        assert np.allclose(r, geometry.so3_exp(np.array([0.0, 0.0, 0.1 * when])), atol=1e-12)
    assert buf.pose_at(int(4.6 * S)) is None and buf.pose_at(-1) is None
    assert buf.add(3 * S, [0.0, 0.0, 0.0], np.eye(3)) == 'odom_stamp_backwards'


def test_one_odometry_jump_is_refused_by_the_window_and_the_epoch_still_published():
    """Fault: one tracked/odom 5 m off. Must hold: that epoch solved alone, counted."""
    pos, rot, odom, rng = session(20, 8)
    p, r = odom['tracked']
    p = p.copy()
    p[12] += [5.0, 0.0, 0.0]                         # one message, a plausible value
    tr = Tracker(LAYOUT, config())
    outs = run(tr, pos, rot, {'host': odom['host'], 'tracked': (p, r)}, rng)
    assert all(o is not None for o in outs)
    assert tr.rejected_inputs['odom_inconsistent'] >= 1
    err = [np.linalg.norm(o.result.position - pos[k]) for k, o in enumerate(outs)]
    # The epochs around the jump are solved alone (an epoch's own error, ~0.3 m here), never
    # pulled 5 m by the window.
    assert max(err) < 1.0, max(err)


def circling(t, speed, rate, yaw0, centre):
    """Return the (position, rotation) at times t of a robot driving a circle in the plane."""
    yaw = yaw0 + rate * t
    r = speed / rate
    pos = np.stack([centre[0] + r * (np.sin(yaw) - np.sin(yaw0)),
                    centre[1] - r * (np.cos(yaw) - np.cos(yaw0)), 0 * t + centre[2]], -1)
    return pos, geometry.so3_exp(np.stack([0 * t, 0 * t, yaw], -1))


def run_10hz_odometry(tr, poison=None, epochs=16, lead=0.5):
    """
    Feed epochs 1 s apart with both robots' odometry at 10 Hz, between the epochs' stamps.

    Both robots drive circles (smooth, so interpolating 10 Hz samples is exact to 0.1 mm);
    every epoch's stamp lies half-way between two odometry samples. poison: (robot, sample
    index, position offset, rotation) of one faulty sample. lead: the odometry fed before
    each epoch reaches this far (s) past its stamp. Returns the published outputs.
    """
    host = lambda t: circling(t, 0.5, 0.1, 0.0, (0.0, 0.0, 0.0))        # noqa: E731
    tracked = lambda t: circling(t, 0.4, -0.05, 1.0, (6.0, 2.0, 1.0))   # noqa: E731
    ts = np.arange(0, epochs * 10 + 1) * 0.1 + 0.05
    samples = {'host': host(ts), 'tracked': tracked(ts)}
    rng = np.random.default_rng(3)
    outs, n = [], 0
    for k in range(1, epochs):
        while ts[n] < k + lead:                 # the samples up to `lead` past it
            for robot, (p, r) in samples.items():
                pk, rk = p[n], r[n]
                if poison is not None and (robot, n) == poison[:2]:
                    pk, rk = pk + poison[2], poison[3] @ rk
                tr.add_odometry(robot, int(round(ts[n] * S)), pk,
                                geometry.rotation_to_quaternion(rk))
            n += 1
        (hp,), (hr,) = host(np.array([float(k)]))
        (bp,), (br,) = tracked(np.array([float(k)]))
        pos, rot = hr.T @ (bp - hp), hr.T @ br
        tr.add_gravity('host', UP, k * S)
        tr.add_gravity('tracked', rot.T @ UP, k * S)
        tr.add_prior([0.0, 0.0, pos[2] + rng.normal() * 0.04], np.eye(3),
                     np.diag([1e12, 1e12, 0.04 ** 2, 1e12, 1e12, 1e12]), k * S)
        d = predict_ranges(LAYOUT.tags, LAYOUT.anchors, pos, rot) + \
            rng.normal(0.0, SIGMA, (LAYOUT.m, LAYOUT.n))
        for i, tag in enumerate(LAYOUT.tag_ids):
            for j, anc in enumerate(LAYOUT.anchor_ids):
                tr.add_range(f'{tag}:{anc}', float(d[i, j]), 0.0, 0.0, 100.0, k * S, None)
        out = tr.solve()
        outs.append((out.result.position.copy(), out.result.covariance.copy(), pos)
                    if out.publish else None)
    return outs


@pytest.mark.parametrize('offset, turn, harm', [(5.0, 0.0, 0.1), (0.0, 1.0, 0.1),
                                                (0.3, 0.0, 0.1), (0.0, 0.45, 0.02)],
                         ids=['5 m', '1 rad', '0.3 m, within the bound', '0.45 rad, within'])
def test_one_poisoned_odometry_sample_is_refused_and_changes_no_pose(offset, turn, harm):
    """
    Fault: one tracked/odom sample 5 m or 1 rad off, next to an epoch's stamp (10 Hz odometry).

    0.3 m and 0.45 rad lie within the jump test's bounds (0.4 m, 0.6 rad at 10 Hz): such a
    sample is stored, and the good one after it fails the test against the continuation
    through it. Before, that good one was refused (and the faulty one used: 9-43 of 300
    poses beyond 3 sigma in a flat-array session with ten of them); now the faulty one is
    the odd one out and is taken back, counted as 'odom_jump' (OdometryBuffer._odd_one_out).

    Without the jump test the epoch's odometry is interpolated half-way to it: its step
    carries half the fault, and the window either refuses the step and starts over (here:
    the track's information lost, poses 0.2 m apart) or, where the ranges see the pose less
    well, publishes a pose far off with a confident covariance. Must hold: the sample is
    refused as
    'odom_jump', once, and every pose is the clean run's, up to the interpolation over the
    0.2 s gap the refused sample leaves (a circle's sagitta over 8 cm of it: 1e-4 m, and the
    window's stopping rule: 1e-3 m and 1% of a sigma are ample, 50x below the range noise);
    with the test switched off (inf) the same sample does harm (so the scenario tests
    something): poses `harm` or more from the clean run's (0.45 rad: 0.05 m, this layout
    sees the rotation well), 20x the tolerance above at least.
    """
    poison = ('tracked', 60, np.array([offset, 0.0, 0.0]),
              geometry.so3_exp(np.array([0.0, 0.0, turn])))   # sample at 6.05 s
    clean = run_10hz_odometry(Tracker(LAYOUT, config()))
    tr = Tracker(LAYOUT, config())
    faulty = run_10hz_odometry(tr, poison)
    assert tr.rejected_inputs['odom_jump'] == 1 and tr.fusion.odometry['tracked'].restarts == 0
    assert sum(o is not None for o in clean) == len(clean) == len(faulty)
    for a, b in zip(clean, faulty):
        assert np.linalg.norm(a[0] - b[0]) < 1e-3
        assert np.allclose(np.sqrt(np.diag(a[1])), np.sqrt(np.diag(b[1])), rtol=1e-2)
    off = Tracker(LAYOUT, config(odom_max_acceleration=math.inf,
                                 odom_max_angular_acceleration=math.inf))
    harmed = run_10hz_odometry(off, poison)
    assert max(np.linalg.norm(a[0] - b[0]) for a, b in zip(clean, harmed)) > harm


def test_a_sample_taken_back_after_an_epoch_used_it_is_taken_out_of_the_window():
    """
    A 0.45 rad tracked/odom sample within the jump bound is the newest when an epoch is solved.

    Odometry fed only to 0.06 s past each epoch: the faulty sample at 6.05 s shapes epoch 6's
    increment, and only the next one (6.15 s, fed before epoch 7) shows it was the odd one
    out. Must hold: it is taken back ('odom_jump', once), and the window's increments into
    its epochs after the sample before it are computed again (Fusion._redo_increments), so
    from epoch 7 on every pose is within 0.02 m of the clean run's (the same feed without
    the fault; position sigmas about 0.1 m), the gap shrinking. Not to 1e-3 m as above: the
    epoch folded into the marginal prior at epoch 6 was linearised at the state the faulty
    step had pulled (0.015 m at epoch 7, 0.003 m at 16, decaying as it fades). Without the
    recomputation epoch 6 keeps the faulty step: 0.16-0.23 m off from epoch 7 to 16.
    """
    poison = ('tracked', 60, np.zeros(3), geometry.so3_exp(np.array([0.0, 0.0, 0.45])))
    clean = run_10hz_odometry(Tracker(LAYOUT, config()), lead=0.06)
    tr = Tracker(LAYOUT, config())
    faulty = run_10hz_odometry(tr, poison, lead=0.06)
    assert tr.rejected_inputs['odom_jump'] == 1
    assert tr.fusion.odometry['tracked'].retracted == 1
    assert sum(o is not None for o in clean) == len(clean) == len(faulty)
    gap = [float(np.linalg.norm(a[0] - b[0])) for a, b in zip(clean, faulty)][6:]
    assert max(gap) < 0.02 and gap[-1] < gap[0], gap


def test_odometry_that_starts_over_is_followed_after_three_samples():
    """
    A real jump: the odometry resets to its origin and drives on (a restarted driver).

    Must hold: the first two samples of the new frame are refused ('odom_jump' votes), the
    third agrees with them and the buffer starts over from those three (one restart); a
    smooth drive at the acceleration bound's scale is never refused.
    """
    buf = OdometryBuffer(timeout=0.5, max_acceleration=20.0, max_angular_acceleration=50.0)
    ts = 1.0 + np.arange(30) * 0.1
    # Braking hard: 0.5 g from 3 m/s, and a turn rate changing by 4 rad/s^2: never refused.
    x = 3.0 * (ts - 1.0) - 0.5 * 4.9 * (ts - 1.0) ** 2
    yaw = 2.0 * (ts - 1.0) ** 2
    for t, xi, y in zip(ts[:20], x, yaw):
        assert buf.add(int(round(t * S)), [xi, 0.0, 0.0],
                       geometry.so3_exp(np.array([0.0, 0.0, y]))) is None
    # Reset: the next samples start again at the origin, moving on at 1 m/s.
    reasons = [buf.add(int(round(t * S)), [1.0 * (t - ts[20]), 0.0, 0.0], np.eye(3))
               for t in ts[20:25]]
    assert reasons == ['odom_jump', 'odom_jump', None, None, None], reasons
    assert buf.restarts == 1 and len(buf) == 5
    p, _ = buf.pose_at(int(round(3.35 * S)))
    assert np.allclose(p, [0.35, 0.0, 0.0], atol=1e-9)
    # The bound itself: 0.1 s gaps allow 0.2 m + 20 m/s^2 x 0.01 s^2 = 0.4 m off the
    # continuation, 0.1 rad + 50 rad/s^2 x 0.01 s^2 = 0.6 rad.
    for off, rot, ok in [(0.39, 0.0, True), (0.41, 0.0, False), (0.0, 0.59, True),
                         (0.0, 0.61, False)]:
        b = OdometryBuffer(max_acceleration=20.0, max_angular_acceleration=50.0)
        b.add(S, [0.0, 0.0, 0.0], np.eye(3))
        b.add(int(1.1 * S), [0.1, 0.0, 0.0], np.eye(3))
        got = b.add(int(1.2 * S), [0.2, off, 0.0], geometry.so3_exp(np.array([rot, 0, 0])))
        assert (got is None) == ok, (off, rot, got)


@pytest.mark.parametrize('kind, fault, check', [
    ('prior', {'altitude_fault': (12, 0.5)}, '_prior_fits'),
    ('gravity', {'gravity_fault': (12, math.radians(30.0))}, '_gravity_fits')],
    ids=['altitude 0.5 m off', 'gravity 30 deg off'])
def test_one_wrong_altitude_prior_or_gravity_is_left_out_by_the_window(monkeypatch, kind,
                                                                       fault, check):
    """
    Fault: one altitude prior 0.5 m off, or one tracked gravity 30 deg off, in the window.

    That is 12 sigma of the prior's stated 0.04 m, 30 sigma of the gravity's 1 deg. Flat
    arrays see the relative height and tilt poorly, so the ranges' residuals do not show it:
    only its own residual against the track does. Without that test the epoch is published
    far beyond its sigma. Must hold: it is left out of that epoch (counted
    <kind>_inconsistent, once), whose pose stays within its 3-sigma bound; the clean run
    leaves none out.
    """
    from uwb_relpose.tracking.fusion import Fusion
    bound = chi2.ppf(0.9973, 6)
    reason = f'{kind}_inconsistent'

    def run_12(**kw):
        pos, rot, odom, rng = session(20, 8)
        tr = Tracker(LAYOUT, config())
        outs = run(tr, pos, rot, odom, rng, **kw)
        e = np.concatenate([outs[12].result.position - pos[12],
                            geometry.so3_log(outs[12].result.rotation @ rot[12].T)])
        return tr, float(e @ np.linalg.solve(outs[12].result.covariance, e))

    tr, nees12 = run_12()
    assert tr.rejected_inputs['prior_inconsistent'] == 0 == tr.rejected_inputs[
        'gravity_inconsistent']
    tr, nees12 = run_12(**fault)
    assert tr.rejected_inputs[reason] == 1 and nees12 < bound, nees12
    monkeypatch.setattr(Fusion, check, lambda self, win, f: True)
    tr, nees12 = run_12(**fault)
    assert tr.rejected_inputs[reason] == 0 and nees12 > bound, nees12


def test_odometry_message_covariance_gives_the_steps_covariance_where_it_grows():
    """
    odom_covariance 'message': a step's covariance is the growth of the poses' covariances.

    A robot driving along x with yaw 90 deg (its body x is the odometry frame's y): the
    poses' covariance grows by diag(4, 1, 0, 0, 0, 9) e-4 per second. The step over 2 s must
    be that growth turned into the body frame (x and y swap), plus the model's standing floor
    (odom_translation_floor^2 dt, odom_rotation_noise^2 dt); a constant covariance (a driver
    sending a fixed one) gives the parameters' model instead, counted.
    """
    from uwb_relpose.tracking.odometry import OdometryNoise
    noise = OdometryNoise.from_config(config())
    yaw = geometry.so3_exp(np.array([0.0, 0.0, np.pi / 2]))
    rate = np.diag([4.0, 1.0, 0.0, 0.0, 0.0, 9.0]) * 1e-4
    grown, fixed = OdometryBuffer(), OdometryBuffer()
    for k in range(4):
        pos = [0.0, 0.5 * k, 0.0]
        assert grown.add((k + 1) * S, pos, yaw, (np.eye(6) * 1e-6 + rate * k).ravel()) is None
        assert fixed.add((k + 1) * S, pos, yaw, np.eye(6) * 1e-3) is None
    inc = grown.increment(S, 3 * S, noise, from_messages=True)
    c = config()
    want = np.diag([1.0, 4.0, 0.0, 0.0, 0.0, 9.0]) * 2e-4 + np.diag(
        [c.odom_translation_floor ** 2] * 3 + [c.odom_rotation_noise ** 2] * 3) * 2.0
    assert np.allclose(inc.covariance, want, rtol=1e-12, atol=1e-15)
    assert grown.covariance_unusable == 0
    model = fixed.increment(S, 3 * S, noise, from_messages=False)
    assert np.array_equal(fixed.increment(S, 3 * S, noise, from_messages=True).covariance,
                          model.covariance) and fixed.covariance_unusable == 1
    # A covariance that is not finite makes the message unusable in that mode, refused;
    # the parameters' mode never reads it.
    tr = Tracker(LAYOUT, config(odom_covariance='message'))
    bad = np.full(36, np.nan)
    assert tr.add_odometry('host', S, [0.0, 0.0, 0.0], [0, 0, 0, 1.0], covariance=bad) == \
        'odom_bad_covariance'
    tr = Tracker(LAYOUT, config())
    assert tr.add_odometry('host', S, [0.0, 0.0, 0.0], [0, 0, 0, 1.0], covariance=bad) is None


def test_a_window_that_raises_starts_over_and_never_stays_broken(monkeypatch):
    """
    A window solve that raises (here forced: LinAlgError at epoch 10) must cost one epoch.

    Must hold: that epoch is published all the same (solved alone), counted window_errors;
    the window starts over from it and the later epochs come from the window again.
    """
    from uwb_relpose.tracking.window import PoseWindow
    pos, rot, odom, rng = session(16, 8)
    tr = Tracker(LAYOUT, config())
    real = PoseWindow.solve

    def flaky(self, *a, **kw):
        if tr.stats['fused'] == 8 and not tr.stats['window_errors']:
            raise np.linalg.LinAlgError('Singular matrix')
        return real(self, *a, **kw)
    monkeypatch.setattr(PoseWindow, 'solve', flaky)
    outs = run(tr, pos, rot, odom, rng)
    assert all(o is not None for o in outs)
    assert tr.stats['window_errors'] == 1
    assert tr.stats['fused'] == len(outs) - 2          # all but the first and the failed one
    assert tr.learned_calibration() is not None


def test_odometry_refuses_absurd_future_and_backward_stamps_without_clearing():
    """Odometry x = 1e30, 0.9 s ahead of the clock, or 90 s back: refused; history kept."""
    tr = Tracker(LAYOUT, config())
    q = [0.0, 0.0, 0.0, 1.0]
    assert tr.add_odometry('host', 100 * S, [0.0, 0.0, 0.0], q, now=100 * S) is None
    assert tr.add_odometry('host', 101 * S, [1e30, 0.0, 0.0], q) == 'odom_out_of_range'
    assert tr.add_odometry('host', int(101.9 * S), [0.0, 0.0, 0.0], q, now=101 * S) == \
        'odom_future_stamp'
    assert tr.add_odometry('host', 10 * S, [0.0, 0.0, 0.0], q) == 'odom_stamp_backwards'
    assert len(tr.fusion.odometry['host']) == 1
    assert tr.add_odometry('host', 101 * S, [0.5, 0.0, 0.0], q, now=101 * S) is None


def test_a_clock_reset_of_the_ranges_starts_the_odometry_over():
    """The ranges' timeline restarts (every pair jumps back): the odometry's history goes."""
    pos, rot, odom, rng = session(6, 9)
    tr = Tracker(LAYOUT, config())
    run(tr, pos, rot, odom, rng)
    assert tr.stats['fused'] == 5
    d = predict_ranges(LAYOUT.tags, LAYOUT.anchors, pos[0], rot[0])
    for i, tag in enumerate(LAYOUT.tag_ids):
        for j, anc in enumerate(LAYOUT.anchor_ids):
            tr.add_range(f'{tag}:{anc}', float(d[i, j]), 0.0, 0.0, 100.0, S // 2, None)
    assert tr.buffer.clock_resets == 1
    out = tr.solve()
    assert out.publish and tr.stats['fused'] == 5          # solved alone, not in the window
    assert all(len(b) == 0 for b in tr.fusion.odometry.values())


def test_each_open_hypothesis_gates_its_own_copy_of_the_epoch(monkeypatch):
    # With the twin open both hypotheses take the same epoch. One gross range is gated by
    # each hypothesis's own fit: every hypothesis must start from the whole epoch, never from
    # what another hypothesis's gate left of it.
    from uwb_relpose.tracking import fusion
    pos, rot, odom, rng = session(12, 5)
    tr = Tracker(LAYOUT, config())
    run(tr, pos[:10], rot[:10], odom, rng, altitude=False)
    assert len(tr.fusion.hypotheses) == 2                    # level and flat: the twin is open
    seen = []
    solve = fusion.Fusion._solve

    def recording(self, win, f, start):
        seen.append((id(f), int(np.count_nonzero(f.sw))))
        return solve(self, win, f, start)

    monkeypatch.setattr(fusion.Fusion, '_solve', recording)
    k, stamp = 10, 11 * S
    tr.add_gravity('host', UP, stamp)
    tr.add_gravity('tracked', rot[k].T @ UP, stamp)
    for robot, (p, r) in odom.items():
        tr.add_odometry(robot, stamp, p[k], geometry.rotation_to_quaternion(r[k]))
    d = predict_ranges(LAYOUT.tags, LAYOUT.anchors, pos[k], rot[k])
    d[0, 0] += 1.5                                           # 30 sigma: gated by either fit
    for i, tag in enumerate(LAYOUT.tag_ids):
        for j, anc in enumerate(LAYOUT.anchor_ids):
            tr.add_range(f'{tag}:{anc}', float(d[i, j]), 0.0, 0.0, 100.0, stamp, None)
    before = tr.gated['t0:a0']
    out = tr.solve()
    assert out.publish and tr.gated['t0:a0'] == before + 1
    assert len(seen) >= 2 and len({i for i, _ in seen[:2]}) == 2, seen
    assert [n for _, n in seen[:2]] == [LAYOUT.m * LAYOUT.n] * 2, seen
