"""Batched solving of many robots' epochs: the same answers as one estimate_pose per epoch."""

import numpy as np
import pytest

from uwb_relpose import estimate_pose, Layout
from uwb_relpose.core import geometry
from uwb_relpose.core.model import predict_ranges
from uwb_relpose.tracking import batch
from uwb_relpose.tracking.batch import estimate_pose_list, solve_trackers
from uwb_relpose.tracking.tracker import Tracker, TrackerConfig

PAPER = Layout.regular(2.5, 2.5)
ROBOTS = ('r1', 'r2', 'r3')
POSES = {'r1': (np.array([9.0, 3.0, 1.5]), geometry.so3_exp(np.array([0.1, -0.2, 0.8]))),
         'r2': (np.array([-6.0, 5.0, 0.5]), geometry.so3_exp(np.array([0.0, 0.1, 2.5]))),
         'r3': (np.array([2.0, -8.0, 2.0]), geometry.so3_exp(np.array([-0.1, 0.0, -1.2])))}
UP = np.array([0.0, 0.0, 1.0])
# Batched and single solves run the same floating-point operations per epoch, except that
# numpy may block a stacked matrix product differently: 1e-9 (m, rad, m^2) leaves room for
# that rounding and is far below any difference of solution (the noise is 5 cm).
TOL = 1e-9


def robot_layout(r: str) -> Layout:
    """Return robot r's layout: the paper's geometry under ids of its own."""
    return Layout([f'{r}t{i}' for i in range(3)], PAPER.tags, PAPER.anchor_ids, PAPER.anchors)


def make_trackers() -> dict:
    # Warm starts survive the 1.5 s gap of the last tick; gravity and the prior do not.
    cfg = {'warm_start_timeout': 2.0, 'imu_timeout': 0.5, 'prior_timeout': 1.0}
    return {r: Tracker(robot_layout(r), TrackerConfig(**cfg)) for r in ROBOTS}


def feed(tracker: Tracker, r: str, stamp: int, rng, pairs=None, outlier=False) -> None:
    """Add one noisy epoch of robot r (only `pairs` of them when given) at stamp (ns)."""
    lay = tracker.layout
    d = predict_ranges(lay.tags, lay.anchors, *POSES[r]) + rng.normal(size=(lay.m, lay.n)) * 0.05
    if outlier:
        d[0, 0] += 2.0                   # an NLOS-like range the residual gate must drop
    for n, (i, j) in enumerate(np.ndindex(lay.m, lay.n)):
        if pairs is None or n < pairs:
            tracker.add_range(f'{lay.tag_ids[i]}:{lay.anchor_ids[j]}', float(d[i, j]), 0.0,
                              0.0, 100.0, stamp, stamp)


def ticks():
    """Yield (stamp, what to feed per robot, extra inputs) for four timer ticks."""
    s = 10**9
    # 1: r1, r2 uninformed without priors (one batch); r3 too few ranges (skipped).
    yield s, {'r1': {}, 'r2': {}, 'r3': {'pairs': 5}}, {}
    # 2: r1, r2 warm with gravity (one batch); r3 uninformed with gravity.
    yield s + 10**8, {r: {} for r in ROBOTS}, {'gravity': True}
    # 3: r2 warm with gravity and a pose prior; r1, r3 warm with gravity, r3 with an outlier.
    yield s + 2 * 10**8, {'r1': {}, 'r2': {}, 'r3': {'outlier': True}}, {
        'gravity': True, 'prior': 'r2'}
    # 4: 1.5 s later: gravity and prior are stale, every robot warm without priors (one batch).
    yield s + 17 * 10**8, {r: {} for r in ROBOTS}, {}


def run(solve) -> tuple:
    """Run the ticks on fresh trackers with solve(trackers, now); return outputs, trackers."""
    trackers = make_trackers()
    rng = {r: np.random.default_rng(k) for k, r in enumerate(ROBOTS)}
    outputs = []
    for stamp, what, extra in ticks():
        for r, kw in what.items():
            feed(trackers[r], r, stamp, rng[r], **kw)
            if extra.get('gravity'):
                trackers[r].add_gravity('host', UP, stamp)
                trackers[r].add_gravity('tracked', POSES[r][1].T @ UP, stamp)
            if extra.get('prior') == r:
                trackers[r].add_prior(POSES[r][0] + 0.1, POSES[r][1],
                                      np.diag([0.04, 0.04, 0.01, 1e12, 1e12, 1e12]), stamp)
        outputs.append(solve(trackers, stamp + 10**7))
    return outputs, trackers


def same_result(a, b, where: str) -> None:
    if a is None or b is None:
        assert a is None and b is None, where
        return
    for name in ('position', 'rotation', 'covariance', 'crlb', 'residuals'):
        x, y = getattr(a, name), getattr(b, name)
        assert np.allclose(x, y, rtol=0.0, atol=TOL, equal_nan=True), (where, name)
    for name in ('converged', 'iterations', 'status', 'used_ranges', 'ambiguous',
                 'resolution', 'unobservable', 'twin_exact'):
        assert getattr(a, name) == getattr(b, name), (where, name)
    assert len(a.alternatives) == len(b.alternatives), where
    assert abs(a.cost - b.cost) <= TOL * max(1.0, abs(a.cost)), where


def test_solve_trackers_gives_what_separate_tracker_solves_give():
    solo, solo_trackers = run(lambda trs, now: [trs[r].solve(now) for r in ROBOTS])
    batched, batch_trackers = run(lambda trs, now: solve_trackers([(trs[r], now)
                                                                  for r in ROBOTS]))
    reasons = [[o.reason for o in tick] for tick in solo]
    # The scenario holds what it claims: a skipped bad epoch, then every robot published.
    assert reasons[0] == ['', '', 'too_few_fresh_ranges'], reasons
    assert all(r == ['', '', ''] for r in reasons[1:]), reasons
    assert solo_trackers['r3'].gated, 'the outlier was not gated: the gate path is untested'
    # Uninformed once each (r3's skipped epoch never got as far as choosing a start).
    assert [solo_trackers[r].stats['uninformed_starts'] for r in ROBOTS] == [1, 1, 1]
    for t, (s_tick, b_tick) in enumerate(zip(solo, batched)):
        for r, s, b in zip(ROBOTS, s_tick, b_tick):
            where = f'tick {t + 1} {r}'
            assert (s.stamp, s.publish, s.reason) == (b.stamp, b.publish, b.reason), where
            same_result(s.result, b.result, where)
    for r in ROBOTS:
        s, b = solo_trackers[r], batch_trackers[r]
        assert s.stats == b.stats and s.skips == b.skips and s.gated == b.gated, r
        assert s.last[0] == b.last[0], r
        assert np.allclose(s.last[1], b.last[1], atol=TOL), r
        assert np.allclose(s.last[2], b.last[2], atol=TOL), r
        assert (s.twin_resolved, s.twin_unresolved_since, s.last_priors, s.last_skip) == \
            (b.twin_resolved, b.twin_unresolved_since, b.last_priors, b.last_skip), r
        assert abs(s.sigma_scale - b.sigma_scale) <= TOL, r
        assert np.allclose(list(s._scale_samples), list(b._scale_samples), atol=TOL), r


@pytest.fixture
def solve_sizes(monkeypatch):
    """Return the list of batch sizes that every batched solve_arrays call appends to."""
    sizes = []
    solve = batch.solve_arrays

    def counting(layout, d, *args):
        sizes.append(len(d))
        return solve(layout, d, *args)

    monkeypatch.setattr(batch, 'solve_arrays', counting)
    return sizes


def test_robots_that_share_a_geometry_share_one_solver_call(solve_sizes):
    sizes = solve_sizes
    run(lambda trs, now: solve_trackers([(trs[r], now) for r in ROBOTS]))
    # Tick 1 pairs r1 and r2; tick 2 r1 and r2 (r3 starts uninformed); tick 3 r1 and r3
    # (r2 has a prior); tick 4 all three. Single-epoch groups go through estimate_pose.
    assert sizes == [2, 2, 2, 3], sizes


def test_estimate_pose_list_matches_estimate_pose_in_4dof_with_tilt_and_link_biases():
    rng = np.random.default_rng(3)
    requests = []
    for k in range(4):
        pos, _ = POSES[ROBOTS[k % 3]]
        tilt = geometry.so3_exp(np.array([0.05 * k, -0.03, 0.0]))
        rot = geometry.so3_exp(np.array([0.0, 0.0, 0.7 * k])) @ tilt
        d = predict_ranges(PAPER.tags, PAPER.anchors, pos, rot) + rng.normal(size=(3, 4)) * 0.05
        requests.append({'ranges': d, 'sigma': np.full((3, 4), 0.05 + 0.01 * k), 'dof': 4,
                         'tilt': tilt, 'up': UP, 'tilt_sigma': 0.03, 'loss': 'huber',
                         'link_bias_sigma': rng.uniform(0.05, 0.15, (3, 4)),
                         'initial': (pos + 0.05, rot), 'carry_resolution': bool(k % 2),
                         'unobservable_variance': 1e6})
    for request, got in zip(requests, estimate_pose_list(PAPER, requests)):
        same_result(estimate_pose(PAPER, **request), got, 'dof 4')


def test_estimate_pose_list_keeps_each_epochs_twin_resolution_on_flat_arrays():
    # Flat tags over flat anchors (a hexagon of radius 0.32 m): every pose has an exact mirror
    # twin, so carry_resolution decides per epoch between continuity and an open ambiguity.
    ang = np.arange(6) * np.pi / 3
    hexa = np.stack([0.32 * np.cos(ang), 0.32 * np.sin(ang), 0 * ang], -1)
    lay = Layout([f't{i}' for i in range(6)], hexa, [f'a{i}' for i in range(6)], hexa)
    rng = np.random.default_rng(0)
    requests = []
    for k in range(4):
        pos = np.array([3.0 - k, 1.0 + 0.5 * k, 0.8])
        rot = geometry.so3_exp(np.array([0.1, 0.0, 1.0 + 0.3 * k]))
        d = predict_ranges(lay.tags, lay.anchors, pos, rot) + rng.normal(size=(6, 6)) * 0.05
        requests.append({'ranges': d, 'sigma': 0.05, 'initial': (pos, rot), 'loss': 'huber',
                         'carry_resolution': k % 2 == 1, 'unobservable_variance': 1e6,
                         'link_bias_sigma': 0.12})
    got = estimate_pose_list(lay, requests)
    for request, res in zip(requests, got):
        same_result(estimate_pose(lay, **request), res, 'flat')
    # The epochs did differ in what carry_resolution makes of the twin.
    assert [r.resolution for r in got][1::2] == ['continuity'] * 2
    assert all(r.ambiguous for r in got[0::2])


def test_a_bad_request_fails_alone_with_its_own_error():
    d = predict_ranges(PAPER.tags, PAPER.anchors, *POSES['r1'])
    few = np.where(np.arange(12).reshape(3, 4) < 5, d, np.nan)
    requests = [{'ranges': d}, {'ranges': few}, {'ranges': d, 'sigma': -1.0}]
    out = estimate_pose_list(PAPER, requests, errors='return')
    same_result(estimate_pose(PAPER, d), out[0], 'good')
    for k, request in ((1, requests[1]), (2, requests[2])):
        with pytest.raises(ValueError) as own:
            estimate_pose(PAPER, **request)
        assert isinstance(out[k], ValueError) and str(out[k]) == str(own.value), k
    with pytest.raises(ValueError, match='usable ranges'):
        estimate_pose_list(PAPER, requests)
    with pytest.raises(ValueError, match='unknown estimate_pose argument'):
        estimate_pose_list(PAPER, [{'ranges': d, 'sigmas': 0.05}])


def test_a_tracker_listed_twice_is_refused():
    tr = make_trackers()['r1']
    with pytest.raises(ValueError, match='appears twice'):
        solve_trackers([(tr, 1), (tr, 1)])


@pytest.fixture
def fleet():
    """Return test_multi_robot's three-robot node helpers and a private ROS session."""
    # Imported here so the core tests above run where rclpy is missing (ros_helpers skips).
    from ros_helpers import RosSession
    import test_multi_robot as mr
    session = RosSession()
    yield mr, session
    session.close()


def test_timer_mode_publishes_every_robots_pose(fleet):
    mr, ros = fleet
    # The timer is held while the ranges arrive and started again once all are in: a tick
    # between two of a robot's ranges would solve a part of its epoch, and on a loaded machine
    # the rest could then age past max_range_age before the next tick (a timing-dependent
    # pose). The ticks that follow are the timer's own; the ranges stay fresh for a minute
    # however long the machine takes to deliver them.
    est, feeder = mr.start(ros, epoch_mode='timer', rate=20.0, max_range_age=60.0,
                           clock_reset=120.0)
    est.solve_timer.cancel()
    for r in mr.ROBOTS:
        feeder.send_epoch(r)
    trackers = [t.tracker for t in est.tracks]
    assert ros.spin_until(lambda: all(t.buffer.accepted == 12 for t in trackers), 10.0)
    assert not any(feeder.poses[r] for r in mr.ROBOTS)      # nothing solved while held
    est.solve_timer.reset()
    # Every range taken by a tick (none fresh left), and a pose out for every robot.
    assert ros.spin_until(lambda: not any(t.buffer.any_fresh() for t in trackers), 10.0)
    assert ros.spin_until(lambda: all(feeder.poses[r] for r in mr.ROBOTS), 5.0), \
        {r: len(v) for r, v in feeder.poses.items()}
    for r in mr.ROBOTS:
        pos, rot = mr.nc.pose_arrays(feeder.poses[r][-1].pose.pose)
        # Noise-free ranges rounded to float32 on the wire (see test_nodes): 1e-4 m / rad.
        assert np.allclose(pos, mr.POSES[r][0], atol=1e-4), r
        assert geometry.rotation_error(mr.POSES[r][1], rot) < 1e-4, r


def test_one_timer_tick_solves_the_three_robots_in_one_batch(fleet, solve_sizes):
    mr, ros = fleet
    sizes = solve_sizes
    # Ranges stay fresh for a minute, and the tick is called here (its timer stopped), so
    # the test does not depend on when the timer fires on a loaded machine.
    est, feeder = mr.start(ros, epoch_mode='timer', rate=1.0, max_range_age=60.0,
                           clock_reset=120.0)
    est.solve_timer.cancel()
    for r in mr.ROBOTS:
        feeder.send_epoch(r)
    assert ros.spin_until(lambda: all(t.tracker.buffer.accepted == 12 for t in est.tracks),
                          10.0)
    est._on_timer()
    assert sizes == [3], sizes
    assert ros.spin_until(lambda: all(feeder.poses[r] for r in mr.ROBOTS), 5.0)
    for r, track in zip(mr.ROBOTS, est.tracks):
        assert track.tracker.stats['published'] == 1, r
        msg = feeder.poses[r][-1]
        pos, _ = mr.nc.pose_arrays(msg.pose.pose)
        assert np.allclose(pos, mr.POSES[r][0], atol=1e-4), r
        # The published covariance is what estimate_pose gives this robot's epoch alone (the
        # noise-free ranges as float32 on the wire, the tracker's defaults, no gating).
        c = TrackerConfig()
        d = predict_ranges(PAPER.tags, PAPER.anchors, *mr.POSES[r]).astype(np.float32)
        want = estimate_pose(track.tracker.layout, d.astype(float), c.range_sigma,
                             loss=c.loss, loss_scale=c.loss_scale,
                             link_bias_sigma=c.link_bias_sigma,
                             unobservable_variance=c.unobservable_variance).covariance
        assert np.allclose(np.array(msg.pose.covariance).reshape(6, 6), 0.5 * (want + want.T),
                           rtol=0.0, atol=TOL), r
