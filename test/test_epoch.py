"""Range intake policy of the estimator (pure, no ROS)."""

import numpy as np
import pytest

from uwb_relpose import Layout
from uwb_relpose.tracking.epoch import RangeBuffer, REJECT_REASONS


@pytest.fixture
def buf():
    return RangeBuffer(Layout.regular(2.5, 2.5), default_sigma=0.05, max_range_age=0.5,
                       max_future=1.0)


S = 1_000_000_000   # ns per second


def fill(buf, t, value=10.0):
    for tag in buf.layout.tag_ids:
        for anc in buf.layout.anchor_ids:
            ns = int(t * S)
            assert buf.add(f'{tag}:{anc}', value, 0.0, 0.0, 100.0, ns, ns) is None


def test_epoch_completes_only_when_every_pair_is_new(buf):
    fill(buf, 1.0)
    assert buf.complete()
    epoch = buf.take()
    assert epoch.used == 12 and not buf.complete()
    assert buf.add('t0:a0', 10.0, 0.0, 0.0, 100.0, int(1.1 * S), int(1.1 * S)) is None
    assert not buf.complete()


@pytest.mark.parametrize('frame_id, value, var, lo, hi, stamp, reason', [
    ('t0a0', 10.0, 0.0, 0.0, 100.0, 1.0, 'malformed_frame_id'),
    ('t0:a0:x', 10.0, 0.0, 0.0, 100.0, 1.0, 'malformed_frame_id'),
    (':a0', 10.0, 0.0, 0.0, 100.0, 1.0, 'malformed_frame_id'),
    ('t9:a0', 10.0, 0.0, 0.0, 100.0, 1.0, 'unknown_tag'),
    ('t0:a9', 10.0, 0.0, 0.0, 100.0, 1.0, 'unknown_anchor'),
    ('t0:a0', float('nan'), 0.0, 0.0, 100.0, 1.0, 'nan_range'),
    ('t0:a0', float('inf'), 0.0, 0.0, 100.0, 1.0, 'inf_range'),
    ('t0:a0', -float('inf'), 0.0, 0.0, 100.0, 1.0, 'inf_range'),
    ('t0:a0', -0.5, 0.0, 0.0, 100.0, 1.0, 'negative_range'),
    ('t0:a0', 150.0, 0.0, 0.0, 100.0, 1.0, 'out_of_interval'),
    ('t0:a0', 0.1, 0.0, 0.2, 100.0, 1.0, 'out_of_interval'),
    ('t0:a0', 10.0, 0.0, 0.0, 0.0, 1.0, 'bad_interval'),
    ('t0:a0', 10.0, -1.0, 0.0, 100.0, 1.0, 'bad_variance'),
    ('t0:a0', 10.0, float('nan'), 0.0, 100.0, 1.0, 'bad_variance'),
    ('t0:a0', 10.0, 1e-30, 0.0, 100.0, 1.0, 'bad_variance'),
    ('t0:a0', 10.0, 0.0, 0.0, 100.0, 5.0, 'future_stamp'),
])
def test_each_bad_range_is_rejected_with_its_reason_and_counted(buf, frame_id, value, var, lo,
                                                                hi, stamp, reason):
    assert buf.add(frame_id, value, var, lo, hi, int(stamp * S), now=S) == reason
    assert reason in REJECT_REASONS          # the documented list names every reason
    assert buf.rejected[reason] == 1
    assert buf.accepted == 0


def test_stamp_going_backwards_is_rejected_and_one_jump_back_never_resets(buf):
    fill(buf, 10.0)
    reason = buf.add('t0:a0', 10.0, 0.0, 0.0, 100.0, int(9.9 * S), int(10.0 * S))
    assert reason == 'stamp_backwards'
    # A jump back of more than clock_reset seconds from one pair, even repeated: a vote for a
    # new timeline, never enough alone; the stored ranges stay.
    for _ in range(3):
        assert buf.add('t0:a0', 10.0, 0.0, 0.0, 100.0, int(3.0 * S), None) == 'stamp_jump'
    assert buf.clock_resets == 0 and buf.rejected['stamp_jump'] == 3
    assert buf.take().used == 12


def test_a_clock_reset_takes_more_than_half_of_the_pairs(buf):
    fill(buf, 10.0)
    pairs = [f'{t}:{a}' for t in buf.layout.tag_ids for a in buf.layout.anchor_ids]
    need = buf.reset_votes_needed
    assert need == 7                              # of 12 pairs
    for k, pair in enumerate(pairs[:need - 1]):
        assert buf.add(pair, 10.0, 0.0, 0.0, 100.0, int((3.0 + 0.01 * k) * S), None) == \
            'stamp_jump'
    # A pair that carries on in the old timeline withdraws its vote.
    assert buf.add(pairs[0], 10.0, 0.0, 0.0, 100.0, int(10.1 * S), None) is None
    assert buf.add(pairs[need - 1], 10.0, 0.0, 0.0, 100.0, int(3.1 * S), None) == 'stamp_jump'
    assert buf.clock_resets == 0
    # The vote that makes the majority starts the new timeline: the voting ranges are its
    # first ones (pair 0 withdrew), counted accepted, no longer rejected.
    rejected, accepted = buf.rejected['stamp_jump'], buf.accepted
    assert buf.add(pairs[need], 10.0, 0.0, 0.0, 100.0, int(3.2 * S), None) is None
    assert buf.clock_resets == 1
    assert buf.take().used == need and buf.newest_stamp() == int(3.2 * S)
    assert buf.rejected['stamp_jump'] == rejected - (need - 1)
    assert buf.accepted == accepted + need


def test_the_node_clock_jumping_back_resets_at_once(buf):
    fill(buf, 10.0)
    assert buf.add('t0:a0', 10.0, 0.0, 0.0, 100.0, int(10.1 * S), int(10.2 * S)) is None
    assert buf.add('t0:a1', 10.0, 0.0, 0.0, 100.0, int(3.0 * S), int(3.0 * S)) is None
    assert buf.clock_resets == 1 and buf.take().used == 1


def test_an_unset_stamp_is_rejected_with_its_own_reason_and_changes_nothing(buf):
    fill(buf, 10.0)
    before = buf.take(fresh_only=False)
    assert buf.add('t0:a0', 10.0, 0.0, 0.0, 100.0, 0, int(10.0 * S)) == 'unset_stamp'
    assert buf.clock_resets == 0 and buf.newest_stamp() == before.newest


def test_stale_pairs_are_dropped_from_the_epoch(buf):
    fill(buf, 1.0)
    for anc in buf.layout.anchor_ids:
        buf.add(f't0:{anc}', 10.0, 0.0, 0.0, 100.0, int(2.0 * S), int(2.0 * S))
    epoch = buf.take()
    assert epoch.used == 4 and epoch.stale == 8
    assert np.isnan(epoch.ranges[1:]).all() and np.isfinite(epoch.ranges[0]).all()


def test_variance_from_message_sets_sigma_and_zero_means_default(buf):
    buf.add('t0:a0', 10.0, 0.01, 0.0, 100.0, int(1.0 * S), int(1.0 * S))
    buf.add('t0:a1', 10.0, 0.0, 0.0, 100.0, int(1.0 * S), int(1.0 * S))
    ep = buf.take()
    assert ep.sigma[0, 0] == pytest.approx(0.1) and ep.sigma[0, 1] == pytest.approx(0.05)


def test_a_variance_below_a_centimetre_is_taken_as_one(buf):
    """
    Fault: one message claims (1 mm)^2, a precision no UWB radio has (epoch.VARIANCE_FLOOR).

    Believed, that one range would pin the fit. Must hold: it is accepted with sigma 1 cm and
    counted (variance_floored); (2 cm)^2 is taken as sent; below (0.1 mm)^2 the claim is no
    variance at all and the range is refused (bad_variance, as in the table above).
    """
    buf.add('t0:a0', 10.0, 1e-6, 0.0, 100.0, int(1.0 * S), int(1.0 * S))
    buf.add('t0:a1', 10.0, 4e-4, 0.0, 100.0, int(1.0 * S), int(1.0 * S))
    ep = buf.take()
    assert ep.sigma[0, 0] == pytest.approx(0.01) and ep.sigma[0, 1] == pytest.approx(0.02)
    assert buf.variance_floored == 1 and buf.accepted == 2


def test_epoch_stamp_is_the_mean_measurement_time(buf):
    for k, anc in enumerate(buf.layout.anchor_ids):
        buf.add(f't0:{anc}', 10.0, 0.0, 0.0, 100.0, int((1.0 + 0.01 * k) * S), int(2.0 * S))
    ep = buf.take()
    assert ep.stamp == 1_015_000_000 and ep.newest == 1_030_000_000


def burst_stamps(lost, bursts=4):
    """Feed `bursts` bursts of ranges (the pairs `lost` missing from burst 1) to all_pairs."""
    from uwb_relpose.core.model import predict_ranges
    from uwb_relpose.tracking.tracker import Tracker
    layout = Layout.regular(2.5, 2.5)
    tr = Tracker(layout)
    d = predict_ranges(layout.tags, layout.anchors, np.array([8.0, 1.0, 1.0]), np.eye(3))
    stamps = []
    for burst in range(bursts):
        ns = (burst + 1) * S
        for i, tag in enumerate(layout.tag_ids):
            for j, anc in enumerate(layout.anchor_ids):
                if burst == 1 and (i, j) in lost:
                    continue
                _, outs = tr.add_range_all_pairs(f'{tag}:{anc}', float(d[i, j]), 0.0, 0.0,
                                                 100.0, ns, ns)
                stamps += [o.stamp for o in outs if o.publish]
    return stamps, tr


def test_a_lost_message_does_not_leave_later_epochs_straddling_two_cycles():
    stamps, tr = burst_stamps([(1, 2)])
    # Each burst gives one epoch stamped with its own time (the lossy one with 11 ranges,
    # solved when the next cycle starts): none mixes two bursts.
    assert stamps == [1 * S, 2 * S, 3 * S, 4 * S]
    assert tr.stats['incomplete_epochs'] == 1


@pytest.mark.parametrize('lost', [[(0, 0)], [(0, 0), (0, 1), (0, 2), (0, 3)]])
def test_ranges_lost_at_the_start_of_a_burst_do_not_leave_epochs_straddling(lost):
    # The first pairs of a cycle lost (or the estimator started within a burst): no pair is
    # measured twice before the epoch fills, so only the burst's shared stamp shows the cut.
    stamps, tr = burst_stamps(lost)
    assert stamps == [1 * S, 2 * S, 3 * S, 4 * S]
    assert tr.stats['incomplete_epochs'] == 1


def test_spread_ranging_is_never_cut_as_a_burst():
    # Every range with its own stamp (pairs ranged one after another): complete epochs only.
    from uwb_relpose.core.model import predict_ranges
    from uwb_relpose.tracking.tracker import Tracker
    layout = Layout.regular(2.5, 2.5)
    tr = Tracker(layout)
    d = predict_ranges(layout.tags, layout.anchors, np.array([8.0, 1.0, 1.0]), np.eye(3))
    used, ns = [], S
    for _ in range(3):
        for i, tag in enumerate(layout.tag_ids):
            for j, anc in enumerate(layout.anchor_ids):
                ns += S // 100
                _, outs = tr.add_range_all_pairs(f'{tag}:{anc}', float(d[i, j]), 0.0, 0.0,
                                                 100.0, ns, ns)
                used += [o.epoch.used for o in outs]
    assert used == [12, 12, 12] and tr.stats['incomplete_epochs'] == 0


def test_an_epoch_cut_short_uses_only_its_own_cycle():
    from uwb_relpose.core.model import predict_ranges
    from uwb_relpose.tracking.tracker import Tracker
    layout = Layout.regular(2.5, 2.5)
    tr = Tracker(layout)
    d = predict_ranges(layout.tags, layout.anchors, np.array([8.0, 1.0, 1.0]), np.eye(3))
    used = []
    for burst in range(3):
        ns = (burst + 1) * S // 10
        for i, tag in enumerate(layout.tag_ids):
            for j, anc in enumerate(layout.anchor_ids):
                if burst == 1 and (i, j) == (2, 3):
                    continue
                _, outs = tr.add_range_all_pairs(f'{tag}:{anc}', float(d[i, j]), 0.0, 0.0,
                                                 100.0, ns, ns)
                used += [o.epoch.used for o in outs]
    # The lossy cycle is solved from its own 11 ranges, not padded with the previous cycle's.
    assert used == [12, 11, 12]


def _take_numpy(rng, stamp, fresh, now, max_age, fresh_only):
    """Return take()'s (ranges, stamp, newest, used, stale) by numpy array operations."""
    never = np.iinfo(np.int64).min
    newest = None if int(stamp.max()) == never else int(stamp.max())
    ref = newest if now is None else now
    stored = np.isfinite(rng)
    ok = np.zeros_like(stored) if ref is None else stored & (stamp >= max(ref - max_age,
                                                                          never + 1))
    if fresh_only:
        ok &= fresh
    used = stamp[ok]
    if used.size:
        base = int(used.min())
        t, last = base + int(round(float(np.mean(used - base)))), int(used.max())
    else:
        t = last = newest or 0
    return np.where(ok, rng, np.nan), t, last, int(ok.sum()), int(stored.sum() - ok.sum())


@pytest.mark.parametrize('fresh_only', [False, True])
def test_take_matches_the_numpy_form(buf, fresh_only):
    # Random buffers: missing, stale, never-set and fresh pairs, stamps over two seconds.
    rng = np.random.default_rng(31 + fresh_only)
    m, n = buf.layout.m, buf.layout.n
    kinds = set()
    for trial in range(300):
        buf.clear()
        buf._range[:] = np.where(rng.random((m, n)) < 0.2, np.nan, rng.uniform(1, 20, (m, n)))
        buf._stamp[:] = rng.integers(0, 2 * S, (m, n))
        buf._stamp[rng.random((m, n)) < 0.1] = np.iinfo(np.int64).min
        buf._range[buf._stamp == np.iinfo(np.int64).min] = np.nan
        buf._fresh[:] = rng.random((m, n)) < 0.5
        now = None if trial % 3 else int(rng.integers(0, 3 * S))
        want = _take_numpy(buf._range.copy(), buf._stamp.copy(), buf._fresh.copy(), now,
                           buf.max_range_age, fresh_only)
        ep = buf.take(now, fresh_only)
        np.testing.assert_array_equal(ep.ranges, want[0])
        assert (ep.stamp, ep.newest, ep.used, ep.stale) == want[1:]
        assert not buf._fresh.any()
        kinds.add((ep.used > 0, ep.stale > 0))
    assert {(True, True), (False, True)} <= kinds                    # not idle


def test_votes_for_two_different_timelines_do_not_reset_the_clock(buf):
    """Half the pairs 5 s back and half 60 s back: no one timeline has a majority."""
    fill(buf, 100.0)
    pairs = [f'{t}:{a}' for t in buf.layout.tag_ids for a in buf.layout.anchor_ids]
    for k, pair in enumerate(pairs):
        back = 5.0 if k % 2 else 60.0
        assert buf.add(pair, 10.0, 0.0, 0.0, 100.0, int((100.0 - back) * S), None) == \
            'stamp_jump'
    assert buf.clock_resets == 0 and buf.take(fresh_only=False).used == 12
