"""
Range intake for the estimator: validation, rejection counting and epoch assembly (pure).

The estimator node converts each sensor_msgs/Range into plain values and hands them here, so
the whole policy (what is rejected and why, when an epoch is complete, what is stale) is
testable without ROS.
"""

from collections import Counter
from dataclasses import dataclass
import math
from typing import Optional

import numpy as np

from uwb_relpose.core.layout import Layout
from uwb_relpose.kernels.buffer import take as take_usable
from uwb_relpose.tracking.calibration import LinkCalibration

_NEVER = np.iinfo(np.int64).min
MIN_VARIANCE = 1e-8          # m^2: (0.1 mm)^2, the smallest range_sigma accepted too
# A message's variance is taken as at least (1 cm)^2: no UWB two-way ranging is that precise
# (the radios' datasheets state about 10 cm of accuracy; links measure 2-10 cm of noise). A
# lower claim on one range, believed, pins the fit to it: ten messages stated at (1 mm)^2
# or (0.1 mm)^2 in a flat-array window session put 3 poses beyond 3 sigma of their
# covariance (1 of them not flagged by the single-fault protection), none at (1 cm)^2.
# Floored ranges are counted (variance_floored).
VARIANCE_FLOOR = 1e-4        # m^2
# A pair missing from this many epochs in a row is taken as silent (a dead radio, antenna or
# link): an all_pairs epoch is then complete without it, instead of waiting a whole cycle for
# the next one's first range every time. Two, not one: a single lost message (common on a
# radio) must not change the policy, and two in a row from a live link at a loss rate p
# happen with p^2. Its next accepted range makes it live again at once.
SILENT_AFTER = 2
# A second range of a pair within one epoch that lies farther from the first than two robots
# could move in between (RANGE_RATE_MAX: two robots at 10 m/s head on; RANGE_JUMP_FLOOR for a
# link's noise and multipath excess, with margin) is no measurement of the next cycle, which
# would close the epoch early and split it in two short ones: one of the two is wrong (a
# radio's 0 or 1e6, valid for the interval). It is refused ('range_jump'); the fit's gate
# then judges the first. A pair's ranges across epochs are never compared.
RANGE_RATE_MAX = 20.0        # m/s
RANGE_JUMP_FLOOR = 2.0       # m

REJECT_REASONS = (
    'malformed_frame_id', 'unknown_tag', 'unknown_anchor', 'nan_range', 'inf_range',
    'negative_range', 'out_of_interval', 'bad_interval', 'bad_variance', 'unset_stamp',
    'future_stamp', 'stamp_backwards', 'stamp_jump', 'range_jump', 'repeated_range',
)


@dataclass
class Epoch:
    """One set of ranges ready to solve."""

    ranges: np.ndarray      # (m, n) metres, NaN where missing or stale
    sigma: np.ndarray       # (m, n) metres (filled with the default where missing)
    stamp: int              # nanoseconds: mean measurement time of the used ranges
    newest: int             # nanoseconds: the newest used range's measurement time
    used: int               # number of usable pairs
    stale: int              # pairs dropped because older than max_range_age


class RangeBuffer:
    """
    Latest range per tag-anchor pair, with the rejection policy of doc/design.md.

    Intake is two steps: check() decides whether a range is accepted and changes nothing;
    commit() then stores it (or counts its rejection). A rejected range therefore never
    touches the stored ranges, their stamps or the epoch in assembly. Times are integer
    nanoseconds (as in builtin_interfaces/Time), so a stamp passes through unchanged: float
    seconds since 1970 would round it by ~0.2 microseconds. Durations given to the
    constructor are seconds.

    Clock resets need agreement: a range stamped more than clock_reset before the newest
    stored one is rejected ('stamp_jump') and kept as a vote for a new timeline; the buffer
    starts over only once more than half of the pairs have voted for one timeline, their
    stamps within clock_reset of each other (a replayed log looping, a restarted driver:
    every pair jumps), with the voting ranges as its first ones, or when the node's own clock
    jumps back (observe_clock). One message is never enough, and a pair that carries on in
    the old timeline withdraws its vote.
    """

    def __init__(self, layout: Layout, default_sigma: float, max_range_age: float = 0.5,
                 max_future: float = 0.2, clock_reset: float = 2.0,
                 calibration: Optional[LinkCalibration] = None):
        self.layout = layout
        # Per-link calibration (calibration.LinkCalibration): the bias is subtracted from each
        # accepted range and a calibrated sigma replaces the radio's reported one.
        shape = (layout.m, layout.n)
        self.bias = np.zeros(shape) if calibration is None else np.asarray(calibration.bias)
        self.sigma_override = np.full(shape, np.nan) if calibration is None else \
            np.asarray(calibration.sigma)
        self.default_sigma = float(default_sigma)
        self._pair_of = {}              # frame_id -> (tag, anchor) index, once parsed
        self.max_range_age = int(max_range_age * 1e9)
        self.max_future = int(max_future * 1e9)
        self.clock_reset = int(clock_reset * 1e9)
        # Votes for a new timeline (see the class text): more than half of the pairs.
        self.reset_votes_needed = max(2, layout.m * layout.n // 2 + 1)
        self.rejected = Counter()
        self.accepted = 0
        self.variance_floored = 0       # accepted ranges whose variance was below the floor
        self.clock_resets = 0
        self._last_now = None
        self.clear()

    def clear(self) -> None:
        """Forget every stored range (after a clock reset)."""
        shape = (self.layout.m, self.layout.n)
        self._range = np.full(shape, np.nan)
        self._sigma = np.full(shape, self.default_sigma)
        self._stamp = np.full(shape, _NEVER, dtype=np.int64)
        self._fresh = np.zeros(shape, bool)   # updated since the last take()
        self._votes = {}                      # pair -> its range that voted for a reset
        # Per-range bookkeeping in Python numbers (each range pays for it, so no numpy):
        # the newest stored stamp, how many pairs are fresh, and the stamp they all share
        # (None once two differ).
        self._newest = _NEVER
        self._fresh_count = 0
        self._burst_stamp = None
        self._oldest_fresh = None             # the oldest stamp new in this epoch
        # Epochs in a row each pair was missing from, and how many pairs are live (missing
        # from fewer than SILENT_AFTER): an epoch is complete when all of those are fresh.
        self._missed = np.zeros(shape, np.int64)
        self._live_count = self._fresh.size
        self._held = None                     # a repeated pair's range on hold (hold())

    def observe_clock(self, now: Optional[int]) -> None:
        """Start over if the node's clock jumped back by more than clock_reset (ns)."""
        if now is None:
            return
        if self._last_now is not None and now < self._last_now - self.clock_reset:
            self.clock_resets += 1
            self.clear()
        self._last_now = now

    def check(self, frame_id: str, value: float, variance: float, min_range: float,
              max_range: float, stamp: int, now: Optional[int]):
        """
        Return (None, (tag, anchor)) if the range is accepted, else (reason, pair or None).

        Changes nothing. now: the node's clock (ns) for the live stamp tests (a stamp of 0, a
        header nobody filled in; one in the future); None offline, where a recording's own
        times (which may start at 0) are taken as they are.
        """
        reason, ij = self._validate(frame_id, value, variance, min_range, max_range)
        if reason is not None:
            return reason, ij
        if now is not None:
            if stamp == 0:
                return 'unset_stamp', ij
            if stamp > now + self.max_future:
                return 'future_stamp', ij
        if self._newest != _NEVER and stamp < self._newest - self.clock_reset:
            return 'stamp_jump', ij
        last = int(self._stamp[ij])
        if last != _NEVER and stamp <= last:
            return 'stamp_backwards', ij
        if self._fresh[ij] and not abs(value - self.bias[ij] - self._range[ij]) <= \
                RANGE_JUMP_FLOOR + RANGE_RATE_MAX * (stamp - last) * 1e-9:
            return 'range_jump', ij
        return None, ij

    def commit(self, reason: Optional[str], ij, value: float, variance: float,
               stamp: int) -> Optional[str]:
        """Store an accepted range, or count a rejected one (a stamp jump votes); return why."""
        if reason == 'stamp_jump':
            self._votes[ij] = (value, variance, stamp)
            # Agreement on one new timeline: only the votes within clock_reset of this one
            # count (two faulty sources jumping back by different amounts are no timeline).
            votes = {p: v for p, v in self._votes.items()
                     if abs(v[2] - stamp) <= self.clock_reset}
            if len(votes) < self.reset_votes_needed:
                self.rejected[reason] += 1
                return reason
            # The voting ranges were of the new timeline; they start it, this one last (and
            # are counted accepted instead of rejected).
            self.clock_resets += 1
            self.clear()
            self.rejected[reason] -= len(votes) - 1
            for pair, (v, var, st) in votes.items():
                if pair != ij:
                    self._store(pair, v, var, st)
            reason = None
        if reason is not None:
            self.rejected[reason] += 1
            return reason
        self._votes.pop(ij, None)               # this pair carries on in the timeline
        self._store(ij, value, variance, stamp)
        return None

    def _store(self, ij, value: float, variance: float, stamp: int) -> None:
        self._range[ij] = value - self.bias[ij]
        override = float(self.sigma_override[ij])
        if math.isfinite(override):
            self._sigma[ij] = override
        else:
            if variance <= 0.0:
                self._sigma[ij] = self.default_sigma
            elif variance < VARIANCE_FLOOR:
                self._sigma[ij] = math.sqrt(VARIANCE_FLOOR)
                self.variance_floored += 1
            else:
                self._sigma[ij] = math.sqrt(variance)
        self._stamp[ij] = stamp
        if self._missed[ij]:
            if self._missed[ij] >= SILENT_AFTER:
                self._live_count += 1           # a silent link speaks again
            self._missed[ij] = 0
        if not self._fresh[ij]:
            self._fresh[ij] = True
            self._fresh_count += 1
            if self._fresh_count == 1:
                self._burst_stamp = stamp
                self._oldest_fresh = stamp
            elif stamp < self._oldest_fresh:
                self._oldest_fresh = stamp
        if self._burst_stamp is not None and stamp != self._burst_stamp:
            self._burst_stamp = None
        if stamp > self._newest:
            self._newest = stamp
        self.accepted += 1

    def add(self, frame_id: str, value: float, variance: float, min_range: float,
            max_range: float, stamp: int, now: Optional[int]):
        """Check and store one range (stamp, now in ns); return None if accepted, else why."""
        self.observe_clock(now)
        reason, ij = self.check(frame_id, value, variance, min_range, max_range, stamp, now)
        return self.commit(reason, ij, value, variance, stamp)

    def pair(self, frame_id: str):
        """Return the (tag, anchor) index of a known frame_id, else None."""
        ij = self._pair_of.get(frame_id)
        return ij if ij is not None else self._validate(frame_id, 0.0, 0.0, 0.0, 1.0)[1]

    def _validate(self, frame_id, value, variance, min_range, max_range):
        ij = self._pair_of.get(frame_id) if isinstance(frame_id, str) else None
        if ij is None:
            parts = frame_id.split(':') if isinstance(frame_id, str) else []
            if len(parts) != 2 or not parts[0] or not parts[1]:
                return 'malformed_frame_id', None
            i = self.layout.tag_index(parts[0])
            if i < 0:
                return 'unknown_tag', None
            j = self.layout.anchor_index(parts[1])
            if j < 0:
                return 'unknown_anchor', None
            ij = self._pair_of[frame_id] = (i, j)      # at most m x n known frame ids
        if math.isnan(value):
            return 'nan_range', ij
        if math.isinf(value):
            return 'inf_range', ij
        if value < 0.0:
            return 'negative_range', ij
        if not (math.isfinite(min_range) and math.isfinite(max_range)) or max_range <= min_range:
            return 'bad_interval', ij
        if not min_range <= value <= max_range:
            return 'out_of_interval', ij
        # A positive variance below (0.1 mm)^2 claims a precision no UWB radio has; taken at
        # face value it would make that one range dominate (or overflow) the whole fit.
        if not math.isfinite(variance) or variance < 0.0 or 0.0 < variance < MIN_VARIANCE:
            return 'bad_variance', ij
        return None, ij

    def complete(self) -> bool:
        """Return True when every live pair has a new range since the last take()."""
        return self._fresh_count >= self._live_count

    def silent_links(self) -> list:
        """Return the frame ids of the pairs taken as silent (SILENT_AFTER), in pair order."""
        lay = self.layout
        return [f'{lay.tag_ids[i]}:{lay.anchor_ids[j]}'
                for i, j in zip(*np.nonzero(self._missed >= SILENT_AFTER))]

    def starts_new_burst(self, stamp: int) -> bool:
        """
        Return True if this stamp is newer than that of a burst still being filled.

        A burst: two or more new ranges that share one stamp (burst ranging stamps every pair
        of a cycle at one instant). A newer stamp then starts the next burst, even when the
        ranges that went missing were those at the start of the cycle, which a repeated pair
        (starts_new_cycle) cannot show. Spread ranging never gives two ranges one stamp.
        """
        return self._fresh_count >= 2 and self._burst_stamp is not None and \
            stamp > self._burst_stamp

    def outlives_epoch(self, stamp: int) -> bool:
        """
        Return True if a range at stamp would leave this epoch's oldest new range stale.

        Then the epoch so far must be solved first: taken with this range, its older part
        would be older than max_range_age and left out. That happens when the epoch did
        not open with the radio's first pair (that pair's message was lost, or the node
        started within a cycle) and the cycle is longer than max_range_age: every later
        epoch would straddle two cycles and lose the older one, one pose or none each time.
        """
        return self._fresh_count > 0 and stamp - self._oldest_fresh > self.max_range_age

    def starts_new_cycle(self, ij, stamp: int) -> bool:
        """
        Return True if a range of pair ij at stamp re-measures a pair new in this epoch.

        Then the radio has started its next cycle before every pair of this one arrived (a
        lost message): the epoch so far should be solved before this range joins the next.
        """
        return bool(self._fresh[ij]) and stamp > self._stamp[ij]

    def hold(self, ij, value: float, variance: float, stamp: int) -> None:
        """
        Keep an accepted range that looks like the next cycle's first aside, unstored.

        One range is no proof that the next cycle began (a pair measured again, or a newer
        stamp within a burst): a driver that re-sends a range stamped now looks the same. If
        a second such range follows, the next cycle is under way, and release() after
        solving this epoch makes the held range its first. If the epoch completes instead,
        it was a repeat within this cycle: release() drops it ('repeated_range'), and its
        pair keeps its first range of the epoch.
        """
        self._held = (ij, value, variance, stamp)

    def holds(self) -> bool:
        """Return True if a range is on hold."""
        return self._held is not None

    def release(self) -> None:
        """Store the range on hold, or count it as a repeat if its pair is new in the epoch."""
        if self._held is None:
            return
        ij, value, variance, stamp = self._held
        self._held = None
        self.commit('repeated_range' if self._fresh[ij] else None, ij, value, variance, stamp)

    def any_fresh(self) -> bool:
        """Return True if some pair has a new range since the last take()."""
        return self._fresh_count > 0

    def newest_stamp(self):
        """Return the newest stored measurement time in ns (None if nothing is stored)."""
        return None if self._newest == _NEVER else int(self._newest)

    def take(self, now: Optional[int] = None, fresh_only: bool = False) -> Epoch:
        """
        Return the current epoch: ranges younger than max_range_age (vs `now` or newest).

        fresh_only keeps only the ranges new since the last take (one measurement cycle).
        """
        newest = int(self._stamp.max())          # the array's, once an epoch
        newest = None if newest == _NEVER else newest
        ref = newest if now is None else now
        # Young enough: ref - stamp <= max_range_age. A pair never set (stamp _NEVER) lies
        # below any such bound; with nothing stored (ref None) nothing is young enough.
        oldest = _NEVER if ref is None else max(ref - self.max_range_age, _NEVER + 1)
        if self._fresh_count:                    # one epoch more for the pairs not in it
            self._missed += ~self._fresh
            self._live_count = int(np.count_nonzero(self._missed < SILENT_AFTER))
        ranges = np.empty(self._range.shape)
        n_ok, stored, base, last, total = take_usable(self._range, self._stamp, self._fresh,
                                                      ref is not None, oldest,
                                                      bool(fresh_only), ranges)
        self._fresh_count = 0                    # take_usable cleared every fresh flag
        self._burst_stamp = None
        if n_ok:
            # A pose fitted to ranges spread over the epoch is the pose at about their mean
            # time (least squares averages them), so that is its stamp, not the newest
            # range's: the mean offset from the oldest (an exact integer sum, one division).
            stamp = base + int(round(total / n_ok))
            newest = last
        else:
            stamp = newest = newest or 0
        return Epoch(ranges, self._sigma.copy(), stamp, newest, n_ok, stored - n_ok)
