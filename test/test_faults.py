"""
Field-fault battery in deterministic form: one injected fault per test, through the Tracker.

The benchmark (benchmark/bench_faults.py) injects these faults into running nodes and scores
poses per second and NEES; here each is fed to uwb_relpose.tracking.tracker.Tracker directly
(pure Python, no ROS, no clock): noise-free or fixed-seed ranges, integer-nanosecond stamps.
"""

import itertools
import math

import numpy as np
import pytest
from scipy.stats import chi2

from uwb_relpose import estimate_pose, Layout
from uwb_relpose.core import geometry
from uwb_relpose.core.model import predict_ranges
from uwb_relpose.core.stats import detectable_noncentrality
from uwb_relpose.tracking.integrity import DETECTION_POWER
from uwb_relpose.tracking.tracker import STANDARD_GRAVITY, Tracker, TrackerConfig

S = 1_000_000_000               # ns per second
PERIOD = S // 10                # the radios' 10 Hz cycle
T0 = 100 * S                    # first cycle: far enough from 0 for a stamp 5 s stale
UP = np.array([0.0, 0.0, 1.0])
# The "3 sigma" of a 6-dof pose: chi-square(6) at the two-sided 3-sigma probability 0.9973
# (20.06), the bound bench_faults.py scores poses against.
NEES_3SIGMA = float(chi2.ppf(math.erf(3.0 / math.sqrt(2.0)), 6))
# Noise-free ranges are fitted exactly up to the solver's stopping rule (steps below 1e-4
# sigma of ~0.1 m and ~0.05 rad, as in test_realdata): 1e-4 m / rad is well above it, and a
# pose built from two cycles (0.1 m and 0.05 rad apart here) misses it by three decades.
EXACT = 1e-4


def pairs(layout):
    """Return [(i, j, frame_id)] of every tag-anchor pair in the radios' order."""
    return [(i, j, f'{t}:{a}') for i, t in enumerate(layout.tag_ids)
            for j, a in enumerate(layout.anchor_ids)]


def truth(cycle):
    """Return the true (position, rotation) of a cycle: 0.11 m and 0.05 rad further each."""
    return (np.array([9.0 - 0.1 * cycle, 3.0 + 0.05 * cycle, 1.5]),
            geometry.so3_exp(np.array([0.1, -0.2, 0.8 + 0.05 * cycle])))


def nees(res, pos, rot):
    """Return e^T P^-1 e of a result against a truth, e = [t_hat - t, log(C_hat C^T)]."""
    e = np.concatenate([res.position - pos, geometry.so3_log(res.rotation @ rot.T)])
    return float(e @ np.linalg.solve(res.covariance, e))


def run_cycles(tr, fault, cycles=20, burst=False):
    """
    Feed `cycles` radio cycles under all_pairs, one fault(...) range after the 7th range each.

    fault(d, cycle, now) returns (frame_id, value, stamp) of the faulty copy (d: the cycle's
    true ranges, now: the node's clock). Every good range must be accepted. Returns (the
    outputs of each cycle, the faulty ranges' reasons).
    """
    layout, outs, reasons = tr.layout, [], []
    for c in range(cycles):
        d = predict_ranges(layout.tags, layout.anchors, *truth(c))
        cycle_outs = []
        for k, (i, j, frame) in enumerate(pairs(layout)):
            # burst: a cycle's ranges share one stamp; spread: one after another.
            stamp = T0 + c * PERIOD + (0 if burst else k * PERIOD // 12)
            now = stamp + 2_000_000                 # the node receives each 2 ms later
            reason, o = tr.add_range_all_pairs(frame, float(d[i, j]), 0.0, 0.0, 100.0, stamp,
                                               now)
            assert reason is None, (c, frame, reason)
            cycle_outs += o
            if k == 6:
                f_frame, value, f_stamp = fault(d, c, now)
                reason, o = tr.add_range_all_pairs(f_frame, value, 0.0, 0.0, 100.0, f_stamp,
                                                   now)
                reasons.append(reason)
                cycle_outs += o
        outs.append(cycle_outs)
    return outs, reasons


def feed_cycles(tr, cycles, lost=lambda c, k: False, cycle=PERIOD, spacing=PERIOD // 12):
    """
    Feed noise-free cycles under all_pairs, the ranges lost(c, k) left out; yield per range.

    Cycle c starts at T0 + c cycle, its k-th range `spacing` ns after the one before (0: a
    burst); the node receives each 2 ms later. Every range fed must be accepted. Yields
    (cycle, index in it, the outputs that range solved).
    """
    layout = tr.layout
    for c in range(cycles):
        d = predict_ranges(layout.tags, layout.anchors, *truth(c))
        for k, (i, j, frame) in enumerate(pairs(layout)):
            if lost(c, k):
                continue
            stamp = T0 + c * cycle + k * spacing
            reason, outs = tr.add_range_all_pairs(frame, float(d[i, j]), 0.0, 0.0, 100.0,
                                                  stamp, stamp + 2_000_000)
            assert reason is None, (c, frame, reason)
            yield c, k, outs


def assert_one_complete_pose_per_cycle(tr, outs):
    """Assert each cycle gave one pose, solved from all its pairs, exact, none cut short."""
    n = tr.layout.m * tr.layout.n
    assert [len(o) for o in outs] == [1] * len(outs)        # poses per cycle: 1, as if clean
    for c, (out,) in enumerate(outs):
        assert out.publish, (c, out.reason)
        assert out.epoch.used == n and out.result.used_ranges == n, c
        pos, rot = truth(c)
        assert np.linalg.norm(out.result.position - pos) < EXACT, c
        assert geometry.rotation_error(rot, out.result.rotation) < EXACT, c
    assert tr.stats['incomplete_epochs'] == 0 and tr.buffer.clock_resets == 0


def copy_of_turning_pair(layout, make):
    """Return a fault(d, c, now) sending make(d[i, j], now) for pair c mod (m n)."""
    def fault(d, c, now):
        i, j, frame = pairs(layout)[c % (layout.m * layout.n)]
        return (frame, *make(float(d[i, j]), now))
    return fault


@pytest.mark.parametrize('burst', [False, True], ids=['spread', 'burst'])
@pytest.mark.parametrize('kind, reason', [('nan', 'nan_range'), ('unset', 'unset_stamp')])
def test_nan_or_unset_stamp_mid_epoch_is_rejected_and_never_cuts_the_epoch(paper_layout, kind,
                                                                           reason, burst):
    """
    Fault: once per cycle, mid-epoch, a NaN range (stamped now) or a copy stamped 0 (unset).

    Must hold over 20 cycles: each is rejected with its reason, and the cycle still gives one
    pose from all 12 ranges (no epoch cut short, no clock reset: the clean rate).
    """
    make = {'nan': lambda v, now: (math.nan, now), 'unset': lambda v, now: (v, 0)}[kind]
    tr = Tracker(paper_layout)
    outs, reasons = run_cycles(tr, copy_of_turning_pair(paper_layout, make), burst=burst)
    assert reasons == [reason] * 20 and tr.buffer.rejected[reason] == 20
    assert_one_complete_pose_per_cycle(tr, outs)


@pytest.mark.parametrize('burst', [False, True], ids=['spread', 'burst'])
@pytest.mark.parametrize('value', [-0.0, 1e6])
def test_a_wild_second_range_of_a_pair_never_splits_the_epoch(paper_layout, value, burst):
    """
    Fault: once per cycle, a wild second range (-0.0 or 1e6 m) of a pair already measured.

    It comes after the 7th range, inside the radio's interval [0, 1e7], stamped now. Before,
    it was accepted as the pair's next measurement: it closed the epoch early (7 of 12
    ranges), and the rest of the cycle plus the wild range made a second short epoch. Must
    hold: it is refused ('range_jump': farther from the pair's first range than the
    robots could move), and every cycle gives one pose from all its 12 ranges, exact.
    """
    def fault(d, c, now):
        i, j, frame = pairs(paper_layout)[c % 7]
        return frame, value, now
    tr = Tracker(paper_layout, TrackerConfig(max_range_age=0.5))
    layout_max = 1e7
    outs, reasons = [], []
    for c in range(20):
        d = predict_ranges(paper_layout.tags, paper_layout.anchors, *truth(c))
        cycle_outs = []
        for k, (i, j, frame) in enumerate(pairs(paper_layout)):
            stamp = T0 + c * PERIOD + (0 if burst else k * PERIOD // 12)
            now = stamp + 2_000_000
            reason, o = tr.add_range_all_pairs(frame, float(d[i, j]), 0.0, 0.0, layout_max,
                                               stamp, now)
            assert reason is None, (c, frame, reason)
            cycle_outs += o
            if k == 6:
                f_frame, v, f_stamp = fault(d, c, now)
                reason, o = tr.add_range_all_pairs(f_frame, v, 0.0, 0.0, layout_max,
                                                   f_stamp, now)
                reasons.append(reason)
                cycle_outs += o
        outs.append(cycle_outs)
    assert reasons == ['range_jump'] * 20 and tr.buffer.rejected['range_jump'] == 20
    assert_one_complete_pose_per_cycle(tr, outs)


@pytest.mark.parametrize('burst', [False, True], ids=['spread', 'burst'])
def test_a_resent_range_stamped_now_never_cuts_the_epoch(paper_layout, burst):
    """
    Fault: once per cycle, a re-sent range: a copy of a pair measured in this cycle.

    It comes after the 7th range, stamped now, as from a driver re-sending its latest.
    Before, the repeated pair was taken as the next cycle's start: it closed the epoch early
    and left two short ones (9 of 10 poses through the node). Must hold: the repeat is held
    until the epoch completes and then dropped ('repeated_range'), so every cycle gives one
    pose from all 12 of its ranges, exact.
    """
    def fault(d, c, now):
        i, j, frame = pairs(paper_layout)[c % 7]
        return frame, float(d[i, j]), now
    tr = Tracker(paper_layout)
    outs, reasons = run_cycles(tr, fault, burst=burst)
    assert reasons == [None] * 20
    assert_one_complete_pose_per_cycle(tr, outs)
    assert tr.buffer.rejected['repeated_range'] == 20


def test_two_repeats_still_start_the_next_cycle_after_a_lost_range(paper_layout):
    """
    A lost message: cycle 2 misses its 5th range, so cycle 3's first two ranges repeat pairs.

    Must hold: the first repeat is held, the second closes cycle 2 (11 ranges, counted
    incomplete) and the held range opens cycle 3, which completes with all 12 of its own
    ranges; every other cycle is whole. Exact poses throughout.
    """
    tr = Tracker(paper_layout)
    per_cycle = {}
    for _, _, outs in feed_cycles(tr, 6, lambda c, k: (c, k) == (2, 4)):
        for out in outs:
            per_cycle.setdefault((out.epoch.stamp - T0) // PERIOD, []).append(out)
    assert sorted(per_cycle) == list(range(6)) and all(len(v) == 1 for v in per_cycle.values())
    for c, (out,) in per_cycle.items():
        assert out.publish and out.epoch.used == (11 if c == 2 else 12), c
        pos, rot = truth(c)
        assert np.linalg.norm(out.result.position - pos) < EXACT, c
    assert tr.stats['incomplete_epochs'] == 1 and not tr.buffer.rejected


@pytest.mark.parametrize('age, reason', [(5.0, 'stamp_jump'), (1.0, 'stamp_backwards')])
def test_a_stale_copy_each_cycle_is_rejected_and_never_shortens_an_epoch(
        paper_layout, age, reason):
    """
    Fault: once per cycle, a copy of one pair's range stamped `age` s before the clock.

    The code rejects it: 5 s (beyond clock_reset) is a vote for a new timeline, withdrawn by
    the pair's next range, so 20 of them never reset the buffer; 1 s is older than the pair's
    stored range. Must hold: every cycle still solves from all 12 of its own ranges, exactly.
    """
    tr = Tracker(paper_layout)
    outs, reasons = run_cycles(tr, copy_of_turning_pair(
        paper_layout, lambda v, now: (v, now - int(age * S))))
    assert reasons == [reason] * 20
    assert_one_complete_pose_per_cycle(tr, outs)


@pytest.mark.parametrize('fault', ['first range lost', 'started within a cycle'])
def test_a_slow_cycle_that_loses_its_start_keeps_publishing_every_cycle(paper_layout, fault):
    """
    Fault: a 1 Hz radio (12 ranges 1 ms apart, then a gap) whose cycle start goes missing.

    The first range of cycle 2 is lost, or the node starts at a cycle's 8th range. The epoch
    then opens late in a cycle, and its older part would be a second old (beyond
    max_range_age, 0.5 s) by the time the next cycle completes it: before, every later
    epoch lost that part and was skipped (too few fresh ranges), one lost message stopping
    the poses for good. Must hold: the short epoch is solved before the next cycle's first
    range, and every later cycle gives one pose from its own 12 ranges, exact.
    """
    def lost(c, k):
        return (fault == 'first range lost' and (c, k) == (2, 0)) or \
            (fault == 'started within a cycle' and c == 0 and k < 7)
    tr = Tracker(paper_layout)
    per_cycle = {}
    for c, _, outs in feed_cycles(tr, 6, lost, cycle=S, spacing=1_000_000):
        per_cycle.setdefault(c, []).extend(outs)
    for c in range(3, 6):
        # The cycle's last range completes it (the one before it was solved at its start).
        done = [o for o in per_cycle[c] if o.epoch.used == 12]
        assert len(done) == 1 and done[0].publish, (c, [(o.epoch.used, o.reason)
                                                        for o in per_cycle[c]])
        pos, rot = truth(c)
        assert np.linalg.norm(done[0].result.position - pos) < EXACT, c
    # Only the start's 5-range epoch is too short to solve (8 are needed).
    assert tr.skips['too_few_fresh_ranges'] == (1 if fault == 'started within a cycle' else 0)


@pytest.mark.parametrize('burst', [False, True], ids=['spread', 'burst'])
def test_a_dead_link_costs_no_cycle_of_latency_and_is_reported(paper_layout, burst):
    """
    Fault: one tag-anchor link goes silent (a dead radio or antenna) from cycle 3 to 9.

    Before, no epoch could be complete by count any more, so each waited for the next
    cycle's first range (starts_new_cycle or starts_new_burst): one cycle late, every
    time, and counted as incomplete. Must hold: after SILENT_AFTER epochs without it, every
    cycle is solved by its own last range, from its 11 ranges, exact; the link is reported
    silent while it is; and once it speaks again, epochs wait for it as before (12 ranges).
    """
    from uwb_relpose.tracking.epoch import SILENT_AFTER
    # Ranges older than 1.5 cycles stale: the dead link's last range (of cycle 2, from
    # another pose) is then out of every later epoch, which must be exact from 11 ranges.
    tr = Tracker(paper_layout, TrackerConfig(max_range_age=0.15, max_future=0.1))
    dead = pairs(paper_layout)[4]
    solved_by, silent = {}, {}
    last = len(pairs(paper_layout)) - 1
    for c, k, outs in feed_cycles(tr, 14, lambda c, k: k == 4 and 3 <= c < 10,
                                  spacing=0 if burst else PERIOD // 12):
        for out in outs:
            # Which cycle's range solved it, and at which range of that cycle.
            solved_by[out.stamp // PERIOD - T0 // PERIOD] = (c, k, out)
        if k == last:
            silent[c] = tr.buffer.silent_links()
    for c in range(3 + SILENT_AFTER, 10):
        by_cycle, k, out = solved_by[c]
        assert (by_cycle, k) == (c, 11), (c, by_cycle, k)      # its own last range
        assert out.publish and out.epoch.used == 11, (c, out.reason, out.epoch.used)
        assert np.linalg.norm(out.result.position - truth(c)[0]) < EXACT, c
        assert silent[c] == [dead[2]], (c, silent[c])
    for c in range(11, 14):                 # spoken again: waited for, 12 ranges each
        by_cycle, k, out = solved_by[c]
        assert (by_cycle, k) == (c, 11) and out.epoch.used == 12, (c, by_cycle, k)
        assert silent[c] == [], c
    assert silent[2] == []


def test_a_range_stamped_in_the_future_is_rejected_and_its_pair_carries_on(paper_layout):
    """
    Fault: once per cycle, a copy stamped 0.9 s ahead of the node's clock (max_future 0.2).

    Must hold: it is rejected as 'future_stamp'; the pair's following good ranges (stamped
    before it, in this cycle or the next) are all accepted, not 'stamp_backwards' (run_cycles
    asserts that), and every cycle gives its one complete pose.
    """
    tr = Tracker(paper_layout)
    future = copy_of_turning_pair(paper_layout, lambda v, now: (v, now + 9 * S // 10))
    outs, reasons = run_cycles(tr, future)
    assert reasons == ['future_stamp'] * 20
    assert_one_complete_pose_per_cycle(tr, outs)
    # The control: had it been accepted, its pair's next ranges would have been refused.
    # (A copy of a pair not measured yet in the cycle: a repeat would be held and dropped.)

    def ahead(d, c, now):
        i, j, frame = pairs(paper_layout)[7 + c]
        return frame, float(d[i, j]), now + 9 * S // 10
    lax = Tracker(paper_layout, TrackerConfig(max_future=1.0, max_range_age=1.0))
    with pytest.raises(AssertionError, match='stamp_backwards'):
        run_cycles(lax, ahead, cycles=2)


# (acceleration, reasons accepted): 3.4e38 (float32 max) is finite in float64, 5.9e38 m/s^2
# from g; 1e300's norm overflows to inf, which the code names as a NaN (either name rejects).
# A finite acceleration far from g, however large, is not gravity; only NaN / inf is 'nan'.
POISON = [([3.4e38] * 3, {'imu_not_gravity'}), ([1e300] * 3, {'imu_not_gravity'}),
          ([math.nan, 0.0, 9.8], {'imu_nan'}), ([0.0, 0.0, 30.0], {'imu_not_gravity'})]


@pytest.mark.parametrize('acceleration, reasons', POISON)
def test_a_poisoned_imu_sample_changes_no_state_and_the_next_good_one_is_used(acceleration,
                                                                              reasons):
    """
    Fault: one Imu linear_acceleration far from g (or NaN) between good gravity samples.

    Must hold: rejected with its reason and counted; the stored gravity and the low-pass
    state are bit-identical to before; the next good sample is accepted and moves them.
    """
    tr = Tracker(Layout.regular(2.5, 2.5))
    good = STANDARD_GRAVITY * np.array([0.1, -0.05, 1.0]) / np.linalg.norm([0.1, -0.05, 1.0])
    assert tr.add_imu('tracked', S, acceleration=good) is None
    assert tr.add_imu('tracked', S + PERIOD, acceleration=good + [0.3, 0.0, 0.0]) is None
    stored, lowpass = tr.gravity['tracked'], tr._lowpass['tracked']
    # _lowpass is private, but it is the state a poisoned sample would corrupt for every
    # later sample (the gravity is recomputed from it), so the test reads it.
    snapshot = (stored[0], stored[1].tobytes(), lowpass.tobytes())
    reason = tr.add_imu('tracked', S + 2 * PERIOD, acceleration=acceleration)
    assert reason in reasons and tr.rejected_inputs == {reason: 1}
    assert tr.gravity['tracked'] is stored and tr._lowpass['tracked'] is lowpass
    assert (stored[0], stored[1].tobytes(), lowpass.tobytes()) == snapshot
    assert tr.add_imu('tracked', S + 3 * PERIOD, acceleration=good) is None
    assert tr.gravity['tracked'][0] == S + 3 * PERIOD
    assert tr._lowpass['tracked'].tobytes() != snapshot[2]


@pytest.mark.parametrize('glitch_deg', [15.0, 90.0])
def test_one_imu_orientation_glitch_is_never_the_gravity_an_epoch_uses(paper_layout,
                                                                       glitch_deg):
    """
    Fault: of a 50 Hz IMU's orientations, the last before an epoch is 15 or 90 deg off.

    A quaternion is taken as it comes (no low-pass), and a per-epoch fit believes its
    gravity at 1 deg: the 12-range paper layout sees the tilt to about 6 deg only, so a 15 deg
    glitch put every such pose beyond 3 sigma, unflagged. Must hold: the epoch's gravity is
    the medoid of the last three fresh directions, so the pose is bit-identical to the clean
    run's.
    """
    pos, rot = truth(0)
    d = predict_ranges(paper_layout.tags, paper_layout.anchors, pos, rot)

    def solve(glitch):
        tr = Tracker(paper_layout)
        for k in range(5):                      # 50 Hz, the last one 1 ms before the ranges
            up_b = rot.T @ UP
            if glitch and k == 4:
                up_b = geometry.so3_exp(np.array([math.radians(glitch_deg), 0.0, 0.0])) @ up_b
            q = geometry.rotation_to_quaternion(geometry.align_vectors(up_b, UP))
            assert tr.add_imu('tracked', T0 - (4 - k) * 20_000_000 - 1_000_000, q) is None
            assert tr.add_imu('host', T0 - (4 - k) * 20_000_000 - 1_000_000,
                              [0.0, 0.0, 0.0, 1.0]) is None
        for i, j, frame in pairs(paper_layout):
            tr.add_range(frame, float(d[i, j]), 0.0, 0.0, 100.0, T0, None)
        out = tr.solve()
        assert out.publish and tr.last_priors == 'gravity'
        return out.result

    clean, faulty = solve(False), solve(True)
    assert np.array_equal(clean.position, faulty.position)
    assert np.array_equal(clean.rotation, faulty.rotation)
    assert np.array_equal(clean.covariance, faulty.covariance)


def test_poisoned_imu_samples_do_not_move_the_solved_rotation(paper_layout):
    """
    Fault: the four poisoned Imu samples, one per cycle, between good gravity of both robots.

    Must hold: every epoch's rotation equals (1e-9 rad) that of a twin tracker fed the same
    good samples only. The control: gravity that did take a poisoned direction (three times
    in a row, so that the epoch's medoid of the last three is it) moves it.
    """
    trackers = [Tracker(paper_layout) for _ in range(3)]    # clean, poisoned, control
    for c in range(8):
        pos, rot = truth(c)
        stamp = T0 + c * PERIOD
        d = predict_ranges(paper_layout.tags, paper_layout.anchors, pos, rot)
        for n, tr in enumerate(trackers):
            assert tr.add_imu('host', stamp, acceleration=STANDARD_GRAVITY * UP) is None
            assert tr.add_imu('tracked', stamp, acceleration=STANDARD_GRAVITY * rot.T @ UP) \
                is None
            if 2 <= c < 6 and n == 1:
                tr.add_imu('tracked', stamp + 1, acceleration=POISON[c - 2][0])
            if c == 4 and n == 2:               # three in a row: the medoid takes it
                for late in (1, 2, 3):
                    tr.add_gravity('tracked', [1.0, 1.0, 1.0], stamp + late)
            for i, j, frame in pairs(paper_layout):
                assert tr.add_range(frame, float(d[i, j]), 0.0, 0.0, 100.0, stamp, stamp) \
                    is None
        outs = [tr.solve() for tr in trackers]
        assert outs[0].publish and outs[1].publish and trackers[0].last_priors == 'gravity'
        # The same inputs reach the solver, so the same rotation to rounding: 1e-9 rad is far
        # below its stopping step (~1e-4 of a ~0.05 rad std), while gravity 0.96 rad off (32
        # gravity_sigma) moves the rotation or fails the epoch, as the control shows.
        err = geometry.rotation_error(outs[0].result.rotation, outs[1].result.rotation)
        assert err < 1e-9, (c, err)
        if c == 4:
            control = outs[2]
            assert not control.publish or geometry.rotation_error(
                outs[0].result.rotation, control.result.rotation) > 1e-6
    assert sum(trackers[1].rejected_inputs.values()) == 4


def test_each_bad_prior_covariance_is_rejected_and_the_stored_prior_kept():
    """
    Fault: a uwb/prior whose covariance is 1e300, NaN, infinite or not positive definite.

    Must hold: each rejected with its reason and counted; the stored prior is the same
    object as before each rejection; a good prior then replaces it.
    """
    tr = Tracker(Layout.regular(2.5, 2.5))
    pos, rot = np.array([9.0, 3.0, 1.5]), np.eye(3)
    assert tr.add_prior(pos, rot, 0.01 * np.eye(6), S) is None
    kept = tr.prior
    nan, inf, indefinite = np.eye(6), np.eye(6), np.eye(6)
    nan[2, 3] = nan[3, 2] = math.nan
    inf[0, 0] = math.inf
    indefinite[0, 1] = indefinite[1, 0] = 2.0          # eigenvalues -1 and 3
    cases = [(1e300 * np.eye(6), 'prior_bad_covariance'),
             (np.full((6, 6), 1e300) + np.eye(6), 'prior_bad_covariance'),
             (nan, 'prior_nan'), (inf, 'prior_nan'),
             (indefinite, 'prior_not_positive_definite'),
             (np.diag([1.0, 1.0, 0.0, 1.0, 1.0, 1.0]), 'prior_not_positive_definite')]
    for n, (cov, reason) in enumerate(cases):
        assert tr.add_prior(pos, rot, cov, S + (n + 1) * PERIOD) == reason
        assert tr.prior is kept, reason
    assert tr.rejected_inputs == {'prior_bad_covariance': 2, 'prior_nan': 2,
                                  'prior_not_positive_definite': 2}
    assert tr.add_prior(pos + 1.0, rot, 0.02 * np.eye(6), 2 * S) is None
    assert tr.prior[0] == 2 * S


# Four tags and four anchors, each a regular tetrahedron of 2.5 m: 16 ranges for 6 unknowns,
# enough that one wrong range is detectable on every link at 5 m (the checks with the gate
# off below show it). The paper's 12 are not: there a 1 m error on some links is absorbed.
TETRAS = Layout(['t0', 't1', 't2', 't3'], geometry.regular_tetrahedron(2.5),
                ['a0', 'a1', 'a2', 'a3'], geometry.regular_tetrahedron(2.5))
RAIM_POSE = (np.array([5.0, 2.0, 1.0]), geometry.so3_exp(np.array([0.1, -0.2, 0.8])))


@pytest.mark.parametrize('gate_sigma', [4.0, 1e9], ids=['defaults', 'gate_off'])
@pytest.mark.parametrize('wrong', [+1.0, -0.0], ids=['plus_1m', 'zero'])
def test_one_wrong_but_valid_range_is_excluded_or_withheld_never_published_unflagged(
        wrong, gate_sigma):
    """
    Fault: one range on one link wrong but inside [min_range 0, max_range]: +1 m, or -0.0.

    Ranges with Gaussian noise of range_sigma (3 seeds), each of the 16 links faulted in
    turn. Must hold for each: the epoch is withheld, or it is published with that link
    removed (the residual gate's or the integrity test's count names it) and with the pose
    within 3 sigma of its published covariance (NEES below chi-square(6) at 0.9973).
    """
    pos, rot = RAIM_POSE
    d0 = predict_ranges(TETRAS.tags, TETRAS.anchors, pos, rot)
    wrongly = []
    for seed in range(3):
        # Noise of the configured range_sigma (0.05 m), so the stated noise is the real one.
        d_seed = d0 + np.random.default_rng(seed).normal(size=d0.shape) * 0.05
        for fi, fj, link in [(None, None, 'none')] + pairs(TETRAS):
            d = d_seed.copy()
            if fi is not None:
                d[fi, fj] = (d[fi, fj] + wrong) if wrong else wrong    # -0.0 as sent
            tr = Tracker(TETRAS, TrackerConfig(gate_sigma=gate_sigma))
            for i, j, frame in pairs(TETRAS):
                assert tr.add_range(frame, float(d[i, j]), 0.0, 0.0, 100.0, S, S) is None
            out = tr.solve()
            # The control: the same noise without the fault is covered (a fault-free epoch
            # exceeds the bound with probability 0.27%; fixed seeds make it deterministic).
            if fi is None:
                assert out.publish and nees(out.result, pos, rot) <= NEES_3SIGMA, seed
            elif out.publish:
                flagged = link in tr.gated or link in tr.excluded
                n = nees(out.result, pos, rot)
                if not flagged or n > NEES_3SIGMA:
                    wrongly.append((seed, link, round(n, 1), tr.last_integrity,
                                    dict(tr.gated), dict(tr.excluded)))
    assert not wrongly, wrongly


def test_a_huge_range_is_out_of_interval_or_at_worst_withheld(paper_layout):
    """
    Fault: a range of 1e6 m on one link (the radio's garbage value).

    Must hold: rejected as 'out_of_interval' under max_range 100 m; under max_range 1e7 m
    (accepted by the interval checks) the epoch is withheld, or covered by its covariance.
    """
    pos, rot = truth(0)
    d = predict_ranges(paper_layout.tags, paper_layout.anchors, pos, rot)
    tr = Tracker(paper_layout)
    assert tr.add_range('t1:a2', 1e6, 0.0, 0.0, 100.0, S, S) == 'out_of_interval'
    assert tr.buffer.rejected['out_of_interval'] == 1 and tr.buffer.accepted == 0
    d[1, 2] = 1e6
    for i, j, frame in pairs(paper_layout):
        assert tr.add_range(frame, float(d[i, j]), 0.0, 0.0, 1e7, S, S) is None
    out = tr.solve()
    assert not out.publish or nees(out.result, pos, rot) <= NEES_3SIGMA


@pytest.mark.parametrize('tick', range(1, 13))
def test_a_timer_tick_within_a_cycle_publishes_only_covered_poses(paper_layout, tick):
    """
    Fault: the timer fires after `tick` of a cycle's 12 ranges, the pose moving.

    The other ranges are still the last cycle's, 0.1 s old: within max_range_age of `now`,
    so solve(now) uses them with the new ones.

    Must hold for every tick position: the pose is withheld, or covered by its covariance
    (NEES below the 3-sigma bound) against the truth at its stamp, the mean time of the
    ranges used (the time it claims); the stamp lies between the two cycles.
    """
    # The simulator's estimator settings (config/sim_estimator.yaml): bias-free ranges, so no
    # bias consider term to hide the blend in. The relative motion: 1.1 m/s and 0.5 rad/s.
    tr = Tracker(paper_layout, TrackerConfig(link_bias_sigma=0.0, range_correlation_time=0.0))
    vel, omega = np.array([-1.0, 0.5, 0.0]), np.array([0.0, 0.0, 0.5])

    def at(ns):
        t = (ns - T0) * 1e-9
        return truth(0)[0] + vel * t, geometry.so3_exp(np.array([0.1, -0.2, 0.8]) + omega * t)

    for c, count in enumerate((12, tick)):
        stamp = T0 + c * PERIOD
        d = predict_ranges(paper_layout.tags, paper_layout.anchors, *at(stamp))
        for i, j, frame in pairs(paper_layout)[:count]:
            assert tr.add_range(frame, float(d[i, j]), 0.0, 0.0, 100.0, stamp, stamp) is None
        out = tr.solve(now=stamp + 1_000_000)
        assert out.epoch.used == 12 and out.epoch.stale == 0
    assert T0 <= out.stamp <= T0 + PERIOD
    if out.publish:
        n = nees(out.result, *at(out.stamp))
        assert n <= NEES_3SIGMA, (tick, n, tr.last_integrity)


# Three poses 8-10 m from the host, turned every way (as test_batch's three robots).
FIRST_TICK_POSES = [(np.array([9.0, 3.0, 1.5]), np.array([0.1, -0.2, 0.8])),
                    (np.array([-6.0, 5.0, 0.5]), np.array([0.0, 0.1, 2.5])),
                    (np.array([2.0, -8.0, 2.0]), np.array([-0.1, 0.0, -1.2]))]


@pytest.mark.parametrize('count', range(1, 13))
def test_a_first_timer_tick_that_sees_part_of_an_epoch_publishes_only_covered_poses(
        paper_layout, count):
    """
    Fault: the node's first timer tick comes after `count` of an epoch's 12 ranges.

    There is no previous cycle and no previous pose: the tick solves those ranges alone, from
    the uninformed starts. Every subset of `count` pairs, at each of three poses, noise-free.
    Must hold: the pose is withheld (too few spare ranges, or the fit fails its tests), or
    covered by its covariance (NEES within the 3-sigma bound), or flagged ambiguous; and with
    every range there, it is exact. A partial epoch's fit can have a second minimum that the
    complete epoch has not (a tag with one or two ranges is met on both sides of the line
    through two others): 10 of the 1,485 8-range subsets published such a pose, unflagged,
    before the solver started from turns about that line (starts.quarter_turn_starts).
    """
    withheld = published = 0
    for pos, phi in FIRST_TICK_POSES:
        rot = geometry.so3_exp(phi)
        d = predict_ranges(paper_layout.tags, paper_layout.anchors, pos, rot)
        for subset in itertools.combinations(pairs(paper_layout), count):
            tr = Tracker(paper_layout, TrackerConfig(link_bias_sigma=0.0))
            for i, j, frame in subset:
                assert tr.add_range(frame, float(d[i, j]), 0.0, 0.0, 100.0, T0, T0) is None
            out = tr.solve(now=T0 + 1_000_000)
            if not out.publish:
                withheld += 1
                continue
            published += 1
            n = nees(out.result, pos, rot)
            assert n <= NEES_3SIGMA or out.result.ambiguous, ([f for _, _, f in subset], n)
            if count == 12:
                assert np.linalg.norm(out.result.position - pos) < EXACT
    # Two spare ranges are needed (min_redundancy): 7 ranges or fewer are never solved.
    assert (published == 0) == (count <= 7), (count, published, withheld)


def test_a_partial_epoch_warm_started_in_its_other_basin_still_finds_its_pose(paper_layout):
    """
    Fault: an epoch of 8 of 12 ranges, warm-started half a turn about its second minimum.

    A partial epoch's second minimum lies about the line through its two best-ranged tags;
    a warm start there (a track that took the wrong one, a fast turn) converges to it, and
    its fit passes the plausibility test, so nothing would look further. Every 8-of-12
    subset at three poses, noise-free. Must hold: the pose is covered by its covariance
    (NEES within the 3-sigma bound) or flagged ambiguous (or, with a tag left without
    ranges, its free turn declared unobservable). Measured: 194 of the 1,485 failed
    before partial epochs tried every hypothesis (solver: the warm path), none since.
    """
    sigma = TrackerConfig().range_sigma
    for pos, phi in FIRST_TICK_POSES:
        rot = geometry.so3_exp(phi)
        d = predict_ranges(paper_layout.tags, paper_layout.anchors, pos, rot)
        for subset in itertools.combinations(np.ndindex(d.shape), 8):
            ranges = np.full(d.shape, np.nan)
            for ij in subset:
                ranges[ij] = d[ij]
            two = np.argsort(-np.isfinite(ranges).sum(1), kind='stable')[:2]
            a, b = paper_layout.tags[two[0]], paper_layout.tags[two[1]]
            turned = rot @ geometry.so3_exp(np.pi * (b - a) / np.linalg.norm(b - a))
            res = estimate_pose(paper_layout, ranges, sigma,
                                initial=(pos + (rot - turned) @ a, turned))
            assert res.converged, subset
            if res.covariance is None:          # a tag without ranges: a free turn, named
                assert res.unobservable, subset
                continue
            assert nees(res, pos, rot) <= NEES_3SIGMA or res.ambiguous, subset


@pytest.mark.parametrize('pose', range(3))
def test_undetected_fault_nees_is_what_a_fault_the_test_would_miss_does(paper_layout, pose):
    """
    The single-fault protection (Baarda's external reliability) against the solver itself.

    A 1 mm fault on each link in turn, noise-free, fitted by plain least squares: its pose
    shift's NEES in the clean pose's covariance and its test statistic (the sum of squared
    standardised residuals: noise-free, exactly the fault's noncentrality) both grow with the
    fault squared, so the fault the test detects with DETECTION_POWER gives NEES x
    lambda0 / statistic. The worst link's must be the Tracker's figure, which is linear in
    the fault: to 1%. The fit's own nonlinearity over a 1 mm fault bends the rotation's
    shift by up to 0.4% (1.4-4% at 1 cm: it grows with the fault, measured at 9.5 m).
    """
    pos, phi = FIRST_TICK_POSES[pose]
    rot = geometry.so3_exp(phi)
    d = predict_ranges(paper_layout.tags, paper_layout.anchors, pos, rot)
    tr = Tracker(paper_layout, TrackerConfig(link_bias_sigma=0.0, loss='linear'))
    for i, j, frame in pairs(paper_layout):
        assert tr.add_range(frame, float(d[i, j]), 0.0, 0.0, 100.0, T0, T0) is None
    out = tr.solve()
    assert out.publish and not out.result.ambiguous
    sigma = tr.config.range_sigma
    lam0 = detectable_noncentrality(tr.config.integrity_false_alarm, 12 - 6, DETECTION_POWER)
    clean = out.result
    worst = (0.0, '')
    for i, j, frame in pairs(paper_layout):
        faulty = d.copy()
        faulty[i, j] += 0.001
        res = estimate_pose(paper_layout, faulty, sigma, loss='linear',
                            initial=(clean.position, clean.rotation))
        statistic = float(np.sum((res.residuals / sigma) ** 2))
        e = np.concatenate([res.position - clean.position,
                            geometry.so3_log(res.rotation @ clean.rotation.T)])
        shift = float(e @ np.linalg.solve(clean.covariance, e))
        worst = max(worst, (shift * lam0 / statistic, frame))
    assert out.undetected_fault_nees == pytest.approx(worst[0], rel=0.01)
    assert tr.last_protection[1] == worst[1]
    # The paper's 12 ranges leave every pose unprotected (its worst fault: NEES 97-455 from
    # 1 to 12 m, doc/solver.md).
    assert out.undetected_fault_nees > NEES_3SIGMA


def test_a_prior_50_m_off_is_left_out_and_counted_the_epoch_still_published(paper_layout):
    """Fault: a pose prior 50 m from the truth. Must hold: the pose from the ranges, counted."""
    tr = Tracker(paper_layout)
    pos, rot = truth(0)
    assert tr.add_prior(pos + [50.0, 0.0, 0.0], rot, np.eye(6) * 0.01, T0) is None
    d = predict_ranges(paper_layout.tags, paper_layout.anchors, pos, rot)
    for i, j, frame in pairs(paper_layout):
        tr.add_range(frame, float(d[i, j]), 0.0, 0.0, 100.0, T0, T0)
    out = tr.solve()
    assert out.publish and tr.rejected_inputs['prior_inconsistent'] == 1
    assert np.abs(out.result.position - pos).max() < EXACT
    assert sum(tr.skips.values()) == 0 and 'prior' not in tr.last_priors


@pytest.mark.parametrize('cov, reason', [(np.eye(6) * 1e-300, 'prior_bad_covariance'),
                                         (np.eye(6) * 1e-14, 'prior_bad_covariance')])
def test_a_prior_claiming_sub_micrometre_certainty_is_refused(cov, reason):
    """Fault: a covariance scaled by 1e-300. Must hold: refused, the stored prior kept."""
    tr = Tracker(Layout.regular(2.5, 2.5))
    assert tr.add_prior(np.zeros(3), np.eye(3), np.eye(6), T0) is None
    kept = tr.prior
    assert tr.add_prior(np.zeros(3), np.eye(3), cov, T0) == reason
    assert tr.add_prior([1e30, 0.0, 0.0], np.eye(3), np.eye(6), T0) == 'prior_out_of_range'
    assert tr.prior is kept
