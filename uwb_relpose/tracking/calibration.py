"""
Per-link range calibration: constant bias and noise std of every tag-anchor pair (pure).

Real UWB links carry constant offsets of tens of centimetres (antenna delays, cables) and a
noise larger than the radio reports. Recorded ranges at known relative poses (or a static
session at a surveyed pose) give both; the estimator subtracts the bias and uses the sigma,
sim_ranges simulates them. The parameters live in a ROS params file beside the layout.
"""

from dataclasses import dataclass
import hashlib

import numpy as np

from uwb_relpose.core.layout import Layout, LayoutError, parameters_from_yaml
from uwb_relpose.core.model import predict_ranges
import yaml

# Below this many samples a link's sigma is not estimated (its bias still is).
MIN_SAMPLES_FOR_SIGMA = 5
# The median absolute deviation of a Gaussian is 0.6745 sigma: sigma = 1.4826 MAD.
MAD_TO_SIGMA = 1.4826


def layout_fingerprint(layout: Layout) -> str:
    """Return a short hash of the ids and positions (mm) that a calibration belongs to."""
    text = '|'.join([','.join(layout.tag_ids), ','.join(layout.anchor_ids),
                     ','.join(f'{v:.3f}' for v in layout.tags.ravel()),
                     ','.join(f'{v:.3f}' for v in layout.anchors.ravel())])
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass
class LinkCalibration:
    """Bias (m, n) and sigma (m, n) per link in metres; NaN sigma means 'not calibrated'."""

    bias: np.ndarray
    sigma: np.ndarray
    samples: np.ndarray = None
    bias_stderr: np.ndarray = None

    @classmethod
    def zero(cls, layout: Layout) -> 'LinkCalibration':
        """Return the identity calibration (no bias, no sigma override)."""
        shape = (layout.m, layout.n)
        return cls(np.zeros(shape), np.full(shape, np.nan))

    def to_parameters(self, layout: Layout) -> dict:
        """Return the calibration as flat ROS parameters (read by both nodes)."""
        links = [f'{t}:{a}' for t in layout.tag_ids for a in layout.anchor_ids]
        return {
            'calibration_layout': layout_fingerprint(layout),
            'link_ids': links,
            'link_biases': [float(v) for v in self.bias.ravel()],
            'link_sigmas': [float(v) if np.isfinite(v) else 0.0 for v in self.sigma.ravel()],
            # The bias' standard error: what is left of each link's bias after calibration,
            # carried into the published covariance (0: not known, the default is used).
            'link_bias_stderrs': [float(v) if self.bias_stderr is not None and np.isfinite(v)
                                  else 0.0 for v in (self.bias_stderr if self.bias_stderr
                                                     is not None else self.bias).ravel()],
        }

    @classmethod
    def from_parameters(cls, layout: Layout, params: dict) -> 'LinkCalibration':
        """Build from flat parameters, refusing a calibration made for another layout."""
        fp = params.get('calibration_layout', '')
        if fp and fp != layout_fingerprint(layout):
            raise LayoutError('calibration_layout: this calibration was made for another '
                              f'layout ({fp} != {layout_fingerprint(layout)}); recalibrate '
                              'with `python -m uwb_relpose.tools.calibrate` for this layout')
        ids = list(params.get('link_ids', []))
        biases = list(params.get('link_biases', []))
        sigmas = list(params.get('link_sigmas', [])) or [0.0] * len(ids)
        stderrs = list(params.get('link_bias_stderrs', [])) or [0.0] * len(ids)
        if not (len(ids) == len(biases) == len(sigmas) == len(stderrs)):
            raise LayoutError(f'link_ids/link_biases/link_sigmas/link_bias_stderrs: lengths '
                              f'{len(ids)}, {len(biases)}, {len(sigmas)}, {len(stderrs)} '
                              'differ; give one value per link')
        cal = cls.zero(layout)
        cal.bias_stderr = np.full(cal.bias.shape, np.nan)
        for link, b, s, se in zip(ids, biases, sigmas, stderrs):
            try:
                se = float(se)
            except (TypeError, ValueError):
                raise LayoutError(f'link_bias_stderrs: {link}: {se!r} is not a number '
                                  '(metres)') from None
            if not np.isfinite(se) or se < 0.0:
                raise LayoutError(f'link_bias_stderrs: bad value for {link} ({se})')
            parts = str(link).split(':')
            i = layout.tag_index(parts[0]) if len(parts) == 2 else -1
            j = layout.anchor_index(parts[1]) if len(parts) == 2 else -1
            if i < 0 or j < 0:
                raise LayoutError(f'link_ids: {link!r} is not a <tag_id>:<anchor_id> pair of '
                                  'this layout; the calibration belongs to another layout')
            try:
                b, s = float(b), float(s)
            except (TypeError, ValueError):
                raise LayoutError(f'link_biases/link_sigmas: {link}: {b!r}, {s!r} are not '
                                  'numbers (metres)') from None
            if not np.isfinite(b) or not np.isfinite(s) or s < 0.0:
                raise LayoutError(f'link_biases/link_sigmas: bad value for {link} ({b}, {s})')
            cal.bias[i, j] = b
            cal.sigma[i, j] = s if s > 0.0 else np.nan
            cal.bias_stderr[i, j] = se if se > 0.0 else np.nan
        return cal


def estimate_calibration(layout: Layout, ranges: np.ndarray, positions: np.ndarray,
                         rotations: np.ndarray) -> LinkCalibration:
    """
    Estimate per-link bias and sigma from ranges (K, m, n; NaN missing) at known poses.

    A link's errors (measured - true range) are Gaussian noise about a constant bias plus
    rare one-sided excesses (non-line-of-sight paths). The estimator's robust loss
    down-weights the excesses, so the calibration describes the Gaussian part, by robust
    statistics: bias = the median error; sigma = MAD_TO_SIGMA x the median absolute deviation
    from it (from MIN_SAMPLES_FOR_SIGMA samples on); the bias' standard error is the sample
    median's, sigma sqrt(pi / (2 samples)). A mean and a std would carry the excesses: 3% of
    0.6 m excesses on 0.09 m noise double the std and move the mean by 2 cm. Links with no
    sample keep bias 0 and no sigma.
    """
    ranges = np.asarray(ranges, float)
    if ranges.ndim != 3 or ranges.shape[1:] != (layout.m, layout.n):
        raise ValueError(f'ranges: must have shape (K, {layout.m}, {layout.n}), got '
                         f'{ranges.shape}')
    true = predict_ranges(layout.tags, layout.anchors, np.asarray(positions, float),
                          np.asarray(rotations, float))
    err = ranges - true
    count = np.isfinite(err).sum(0)
    seen = count > 0
    bias = np.zeros(count.shape)
    mad = np.full(count.shape, np.nan)
    if seen.any():
        bias[seen] = np.nanmedian(err[:, seen], 0)
        mad[seen] = np.nanmedian(np.abs(err[:, seen] - bias[seen]), 0)
    sigma = np.where(count >= MIN_SAMPLES_FOR_SIGMA, MAD_TO_SIGMA * mad, np.nan)
    with np.errstate(invalid='ignore', divide='ignore'):
        stderr = np.where(count > 1, MAD_TO_SIGMA * mad * np.sqrt(np.pi / (2.0 * count)),
                          np.nan)
    return LinkCalibration(bias, sigma, count, stderr)


def calibration_yaml(layout: Layout, cal: LinkCalibration, comment: str = '') -> str:
    """Return the calibration as a params file text under `/**` (read by both nodes)."""
    params = cal.to_parameters(layout)
    # Micrometres: readable files, far below any UWB accuracy.
    for key in ('link_biases', 'link_sigmas', 'link_bias_stderrs'):
        params[key] = [round(v, 6) + 0.0 for v in params[key]]
    head = ''.join(f'# {line}\n' for line in comment.splitlines())
    return head + yaml.safe_dump({'/**': {'ros__parameters': params}}, default_flow_style=None,
                                 sort_keys=False, width=99)


def load_calibration_file(layout: Layout, path) -> LinkCalibration:
    """Read a calibration params file made by `uwb_relpose.tools.calibrate` for this layout."""
    params = parameters_from_yaml(path)
    if 'link_ids' not in params:
        raise LayoutError(f'{path}: no link_ids parameter, not a calibration file; make one '
                          'with `python -m uwb_relpose.tools.calibrate`')
    try:
        return LinkCalibration.from_parameters(layout, params)
    except LayoutError as exc:
        raise LayoutError(f'{path}: {exc}') from None
