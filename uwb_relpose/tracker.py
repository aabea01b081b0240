"""Epoch-by-epoch pose tracking: the estimator node's logic without ROS (pure).

The estimator node feeds a Tracker from its subscriptions; the offline evaluator feeds the same
Tracker from CSV files, so a recorded session gives the same poses offline as live.
"""

from collections import Counter
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from uwb_relpose.epoch import Epoch, RangeBuffer
from uwb_relpose.layout import Layout
from uwb_relpose.solver import PoseResult, estimate_pose

LOSSES = ('linear', 'huber', 'cauchy')


@dataclass
class TrackerConfig:
    """Estimator settings (the estimator node's parameters of the same names)."""

    range_sigma: float = 0.05
    max_range_age: float = 0.5
    max_future: float = 1.0
    warm_start_timeout: float = 1.0
    dof: int = 6
    loss: str = 'linear'
    loss_scale: float = 1.345
    max_residual_rms: float = 1.0

    def validate(self) -> None:
        """Raise ValueError naming the first bad setting."""
        if self.dof not in (4, 6):
            raise ValueError(f'dof: must be 4 or 6, got {self.dof!r}')
        if self.loss not in LOSSES:
            raise ValueError(f'loss: must be one of {LOSSES}, got {self.loss!r}')
        for name in ('range_sigma', 'max_range_age', 'loss_scale'):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0.0:
                raise ValueError(f'{name}: must be a positive number, got {v!r}')


@dataclass
class TrackOutput:
    """What one solve produced: a result to publish, or the reason why not."""

    stamp: int                          # ns, the epoch's stamp
    result: Optional[PoseResult]        # None when nothing could be solved
    publish: bool                       # True if the pose is fit to publish
    reason: str = ''                    # why not, when publish is False
    epoch: Optional[Epoch] = field(default=None, repr=False)


class Tracker:
    """Range intake, epoch assembly, warm-started solving and the publish decision."""

    def __init__(self, layout: Layout, config: TrackerConfig = None, calibration=None):
        self.layout = layout
        self.config = config or TrackerConfig()
        self.config.validate()
        self.warnings = layout.check(self.config.dof)
        c = self.config
        self.buffer = RangeBuffer(layout, c.range_sigma, c.max_range_age, c.max_future,
                                  calibration=calibration)
        self.last = None          # (stamp ns, position, rotation) of the last published pose
        self.stats = Counter()
        self.skips = Counter()
        self.last_result: Optional[PoseResult] = None
        self.last_skip = ''

    def add_range(self, frame_id: str, value: float, variance: float, min_range: float,
                  max_range: float, stamp: int, now: int):
        """Store one range (stamps in ns); return None if accepted, else the reason."""
        return self.buffer.add(frame_id, value, variance, min_range, max_range, stamp, now)

    def complete(self) -> bool:
        """Return True when every pair has a new range (the all_pairs epoch trigger)."""
        return self.buffer.complete()

    def _skip(self, stamp: int, why: str, res=None, epoch=None) -> TrackOutput:
        self.skips[why] += 1
        self.last_skip = why
        return TrackOutput(stamp, res, False, why, epoch)

    def solve(self, now: int = None) -> TrackOutput:
        """Solve the current epoch (ranges younger than max_range_age vs now or the newest)."""
        c = self.config
        epoch = self.buffer.take(now)
        need = 6 if c.dof == 6 else 4
        if epoch.used < need:
            return self._skip(epoch.stamp, 'too_few_fresh_ranges', epoch=epoch)
        initial = None
        if self.last is not None and 0 <= epoch.stamp - self.last[0] <= \
                c.warm_start_timeout * 1e9:
            initial = (self.last[1], self.last[2])
        else:
            self.stats['uninformed_starts'] += 1
        try:
            res = estimate_pose(self.layout, epoch.ranges, epoch.sigma, initial=initial,
                                dof=c.dof, loss=c.loss, loss_scale=c.loss_scale)
        except ValueError:                    # defensive: the buffer only passes valid data
            return self._skip(epoch.stamp, 'solver_input_error', epoch=epoch)
        self.stats['solves'] += 1
        self.last_result = res
        if not res.converged:
            return self._skip(epoch.stamp, 'not_converged', res, epoch)
        if res.covariance is None:
            return self._skip(epoch.stamp, 'unobservable', res, epoch)
        if res.residual_rms > c.max_residual_rms:
            return self._skip(epoch.stamp, 'residual_too_large', res, epoch)
        if res.ambiguous:
            self.stats['ambiguous'] += 1
        self.stats['published'] += 1
        self.last = (epoch.stamp, res.position, res.rotation)
        return TrackOutput(epoch.stamp, res, True, '', epoch)
