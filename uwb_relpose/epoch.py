"""Range intake for the estimator: validation, rejection counting and epoch assembly (pure).

The estimator node converts each sensor_msgs/Range into plain values and hands them here, so
the whole policy (what is rejected and why, when an epoch is complete, what is stale) is
testable without ROS.
"""

from collections import Counter
from dataclasses import dataclass
import math

import numpy as np

from uwb_relpose.layout import Layout

REJECT_REASONS = (
    'malformed_frame_id', 'unknown_tag', 'unknown_anchor', 'nan_range', 'inf_range',
    'negative_range', 'out_of_interval', 'bad_interval', 'bad_variance', 'future_stamp',
    'stamp_backwards',
)


@dataclass
class Epoch:
    """One set of ranges ready to solve."""

    ranges: np.ndarray      # (m, n) metres, NaN where missing or stale
    sigma: np.ndarray       # (m, n) metres (filled with the default where missing)
    stamp: float            # seconds: mean measurement time of the used ranges
    newest: float           # seconds: the newest used range's measurement time
    used: int               # number of usable pairs
    stale: int              # pairs dropped because older than max_range_age


class RangeBuffer:
    """Latest range per tag-anchor pair, with the rejection policy of DESIGN.md."""

    def __init__(self, layout: Layout, default_sigma: float, max_range_age: float = 0.5,
                 max_future: float = 1.0, clock_reset: float = 2.0):
        self.layout = layout
        self.default_sigma = float(default_sigma)
        self.max_range_age = float(max_range_age)
        self.max_future = float(max_future)
        self.clock_reset = float(clock_reset)
        self.rejected = Counter()
        self.accepted = 0
        self.clock_resets = 0
        self.clear()

    def clear(self) -> None:
        """Forget every stored range (after a clock reset)."""
        shape = (self.layout.m, self.layout.n)
        self._range = np.full(shape, np.nan)
        self._sigma = np.full(shape, self.default_sigma)
        self._stamp = np.full(shape, -np.inf)
        self._fresh = np.zeros(shape, bool)   # updated since the last take()

    def add(self, frame_id: str, value: float, variance: float, min_range: float,
            max_range: float, stamp: float, now: float):
        """Store one range; return None if accepted, else the rejection reason (counted)."""
        reason, ij = self._validate(frame_id, value, variance, min_range, max_range, stamp, now)
        if reason is None and stamp <= self._stamp[ij]:
            if self._stamp[ij] - stamp > self.clock_reset:
                # A jump back of seconds is a restarted clock (a replayed log, a rebooted
                # driver): keeping the old ranges would mix two timelines, so start over.
                self.clock_resets += 1
                self.clear()
            else:
                reason = 'stamp_backwards'
        if reason is not None:
            self.rejected[reason] += 1
            return reason
        self._range[ij] = value
        self._sigma[ij] = math.sqrt(variance) if variance > 0.0 else self.default_sigma
        self._stamp[ij] = stamp
        self._fresh[ij] = True
        self.accepted += 1
        return None

    def _validate(self, frame_id, value, variance, min_range, max_range, stamp, now):
        parts = frame_id.split(':') if isinstance(frame_id, str) else []
        if len(parts) != 2 or not parts[0] or not parts[1]:
            return 'malformed_frame_id', None
        i = self.layout.tag_index(parts[0])
        if i < 0:
            return 'unknown_tag', None
        j = self.layout.anchor_index(parts[1])
        if j < 0:
            return 'unknown_anchor', None
        if math.isnan(value):
            return 'nan_range', None
        if math.isinf(value):
            return 'inf_range', None
        if value < 0.0:
            return 'negative_range', None
        if not (math.isfinite(min_range) and math.isfinite(max_range)) or max_range <= min_range:
            return 'bad_interval', None
        if not min_range <= value <= max_range:
            return 'out_of_interval', None
        if not math.isfinite(variance) or variance < 0.0:
            return 'bad_variance', None
        if stamp > now + self.max_future:
            return 'future_stamp', None
        return None, (i, j)

    def complete(self) -> bool:
        """Return True when every pair has a new range since the last take()."""
        return bool(self._fresh.all())

    def newest_stamp(self) -> float:
        """Return the newest stored measurement time (-inf if none)."""
        return float(self._stamp.max())

    def take(self, now: float = None) -> Epoch:
        """Return the current epoch: ranges younger than max_range_age (vs `now` or newest)."""
        ref = self.newest_stamp() if now is None else now
        ok = np.isfinite(self._range) & (ref - self._stamp <= self.max_range_age)
        stale = int(np.sum(np.isfinite(self._range) & ~ok))
        self._fresh[:] = False
        ranges = np.where(ok, self._range, np.nan)
        # A pose fitted to ranges spread over the epoch is the pose at about their mean time
        # (least squares averages them), so that is its stamp, not the newest range's.
        stamp = float(self._stamp[ok].mean()) if ok.any() else self.newest_stamp()
        newest = float(self._stamp[ok].max()) if ok.any() else self.newest_stamp()
        return Epoch(ranges, self._sigma.copy(), stamp, newest, int(ok.sum()), stale)
