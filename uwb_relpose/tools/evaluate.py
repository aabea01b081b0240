"""
Offline evaluation of a recorded session: the estimator's poses from a ranges CSV, scored.

    python -m uwb_relpose.tools.evaluate --layout LAYOUT.yaml (--ranges R.csv | --bag BAG)
        [--truth T.csv] [--imu G.csv] [--prior P.csv] [--topic ROLE=NAME]
        [--calibration CAL.yaml] [--params ESTIMATOR.yaml]
        [--epoch-mode timer --rate 10] [--out per_epoch.csv] [--plot errors.png] [--strict]

The ranges (and gravity and prior rows) go through the estimator node's own logic
(uwb_relpose.tracking.tracker.Tracker) in time order, each with now = its own stamp, so the poses
are the ones the live node publishes for the same stream (see doc/recorded_data.md). No ROS.
"""

import argparse
from collections import Counter
from dataclasses import dataclass, field, fields, replace
import math
from pathlib import Path
import sys
from typing import List, Optional, TextIO, Union

import numpy as np

from uwb_relpose.core import geometry
from uwb_relpose.core.crlb import AXIS_NAMES, crlb_errors
from uwb_relpose.core.layout import Layout, LayoutError
from uwb_relpose.core.solver import mirror_pose
from uwb_relpose.core.stats import chi2_quantile
from uwb_relpose.data.layout_io import load_layout, parameters_from_yaml
from uwb_relpose.data.recording import (event_order, format_time, gravity_as_imu, GravityRecording,
                                        ImuRecording, interpolate_truth, OdometryRecording,
                                        PriorRecording, RangeRecording, read_gravity_csv,
                                        read_odometry_csv, read_prior_csv, read_ranges_csv,
                                        read_truth_csv, RecordingError, report_problems,
                                        TruthRecording)
from uwb_relpose.tools.cli import (have_matplotlib, nonnegative, OneLineParser, positive, run_main,
                                   UsageError)
from uwb_relpose.tools.plotting import plot_errors  # noqa: F401 (its home is the plotting module)
from uwb_relpose.tools.progress import Progress
from uwb_relpose.tracking.calibration import (calibration_yaml, LinkCalibration,
                                              load_calibration_file as load_calibration)
from uwb_relpose.tracking.tracker import Tracker, TrackerConfig

PROG = 'uwb_relpose evaluate'
EXIT_NO_POSE = 1        # the run published no pose
EXIT_INTERRUPTED = 130  # Ctrl-C: the summary so far was printed (the shell's 128 + SIGINT)
EPOCH_MODES = ('all_pairs', 'timer')
DEFAULT_MIN_RANGE = 0.0     # the replay_ranges node's defaults: the same stream offline and live
DEFAULT_MAX_RANGE = 100.0
# Event kinds; at equal stamps in this order (as replayed).
IMU, ODOM, PRIOR, RANGE = 0, 1, 2, 3
NEES_LEVEL = 0.95
EPOCH_COLUMNS = (['t', 'x', 'y', 'z', 'qx', 'qy', 'qz', 'qw']
                 + [f'var_{a}' for a in AXIS_NAMES] + ['err_pos', 'err_rot', 'nees', 'ambiguous'])


@dataclass
class Evaluation:
    """The published poses of a run, in order, and the tracker that made them."""

    stamp_ns: np.ndarray        # (K,) int64
    position: np.ndarray        # (K, 3)
    rotation: np.ndarray        # (K, 3, 3)
    covariance: np.ndarray      # (K, 6, 6) the published covariance (crlb: the pure bound)
    ambiguous: np.ndarray       # (K,) bool
    tracker: Tracker
    solves: int                 # epochs handed to the solver or skipped (TrackOutputs)
    inputs: Counter = field(default_factory=Counter)   # imu/prior rows accepted, rejected
    interrupted: bool = False   # stopped by Ctrl-C: the poses up to there
    crlb: Optional[np.ndarray] = None            # (K, 6, 6) the pure bound of each pose
    twin_unresolved: Optional[np.ndarray] = None  # (K,) s the mirror twin was unresolved
    unobservable: Optional[np.ndarray] = None    # (K,) bool: published with a declared variance

    def __len__(self) -> int:
        """Return the number of published poses."""
        return len(self.stamp_ns)

    @property
    def t(self) -> np.ndarray:
        """Return the pose stamps in float seconds."""
        return self.stamp_ns * 1e-9

    @property
    def quaternion(self) -> np.ndarray:
        """Return the rotations as (K, 4) quaternions (x, y, z, w)."""
        return geometry.rotation_to_quaternion(self.rotation)


@dataclass
class Scores:
    """Per-pose errors against the truth; NaN where the pose is outside the truth's span."""

    scored: np.ndarray          # (K,) bool
    err_pos: np.ndarray         # (K,) metres, |t_hat - t|
    err_rot: np.ndarray         # (K,) radians, |log(C^T C_hat)| (eq. 4-2)
    nees: np.ndarray            # (K,) normalised estimation error squared
    dof: np.ndarray             # (K,) degrees of freedom of each NEES (axes with a variance)
    wrong_twin: Optional[np.ndarray] = None   # (K,) on the truth's mirror twin (flat anchors)


# ----------------------------------------------------------------------------- core
def config_from_parameters(params: dict) -> TrackerConfig:
    """
    Return the TrackerConfig of an estimator params dict (fields that exist; others kept).

    Types follow the defaults: a YAML `1` for a float setting is 1.0, `6.0` for dof is refused.
    """
    base = TrackerConfig()
    kw = {}
    for f in fields(TrackerConfig):
        if f.name not in params:
            continue
        default, value = getattr(base, f.name), params[f.name]
        kw[f.name] = _coerce(f.name, value, default)
    config = TrackerConfig(**kw)
    config.validate()
    return config


def _coerce(name: str, value, default):
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ValueError(f'{name}: must be true or false, got {value!r}')
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f'{name}: must be an integer, got {value!r}')
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f'{name}: must be a number, got {value!r}')
        return float(value)
    if isinstance(default, str) and not isinstance(value, str):
        raise ValueError(f'{name}: must be a string, got {value!r}')
    return value


def feed_prior(tracker: Tracker, frame_id: str, position, quaternion, covariance,
               stamp: int, host_frame: str = 'host'):
    """
    Give one uwb/prior message to the tracker as the node's `_on_prior` does.

    Return None if accepted, else the reason (counted in tracker.rejected_inputs).
    """
    # A prior is a relative pose of FB in FG: one in another frame (a map) is refused.
    if frame_id not in ('', host_frame):
        reason = 'prior_wrong_frame'
    else:
        try:
            rot = geometry.quaternion_to_rotation(np.asarray(quaternion, float))
        except ValueError:
            reason = 'prior_bad_orientation'
        else:
            return tracker.add_prior(position, rot, covariance, stamp)
    tracker.rejected_inputs[reason] += 1
    return reason


def run_tracker(layout: Layout, ranges: RangeRecording, config: Optional[TrackerConfig] = None,
                calibration: Optional[LinkCalibration] = None, epoch_mode: str = 'all_pairs',
                rate: float = 10.0, min_range: float = DEFAULT_MIN_RANGE,
                max_range: float = DEFAULT_MAX_RANGE,
                gravity: Optional[Union[GravityRecording, ImuRecording]] = None,
                imu_lowpass: Optional[float] = None, prior: Optional[PriorRecording] = None,
                host_frame: str = 'host', progress: Optional[Progress] = None,
                odometry: Optional[OdometryRecording] = None) -> Evaluation:
    """
    Feed the rows to a Tracker as the estimator node does; return the published poses.

    Rows are visited in time order, gravity and priors before the ranges of the same stamp
    (the order the replay node publishes them in). all_pairs: each range goes through
    Tracker.add_range_all_pairs with now = its stamp, exactly the node's `_on_range`.
    timer: a solve at now = t_first + k / rate for every tick up to each row's stamp, before
    that row (a range measured at the tick has not arrived yet); ticks go on after the last
    row until its ranges are stale. gravity: a GravityRecording (each row what replay_ranges
    publishes, 9.80665 * up without orientation) or an ImuRecording (a bag's Imu messages);
    both go through Tracker.add_imu as the node's `_on_imu` does. imu_lowpass, when given,
    overrides config.imu_lowpass. prior: uwb/prior messages, through feed_prior. odometry:
    both robots' odometry, through Tracker.add_odometry as host/odom and tracked/odom. A Range row
    from a bag carries its own min_range / max_range; CSV rows use the arguments.
    progress: called as progress(done, total) per event. Ctrl-C stops the run: the poses so
    far are returned with interrupted set.
    """
    if epoch_mode not in EPOCH_MODES:
        raise ValueError(f'epoch_mode: must be one of {EPOCH_MODES}, got {epoch_mode!r}')
    if not math.isfinite(rate) or rate <= 0.0:
        raise ValueError(f'rate: must be a positive number of Hz, got {rate!r}')
    config = config or TrackerConfig()
    if imu_lowpass is not None:
        config = replace(config, imu_lowpass=float(imu_lowpass))
    tracker = Tracker(layout, config, calibration=calibration)
    if isinstance(gravity, GravityRecording):
        gravity = gravity_as_imu(gravity)
    timer = epoch_mode == 'timer'
    period = max(int(round(1e9 / rate)), 1)
    frame_ids = ranges.frame_ids()
    variance = ranges.variance()
    lo = np.broadcast_to(min_range if ranges.min_range is None else ranges.min_range,
                         (len(ranges),))
    hi = np.broadcast_to(max_range if ranges.max_range is None else ranges.max_range,
                         (len(ranges),))
    kinds = [k for k, rec in ((IMU, gravity), (ODOM, odometry), (PRIOR, prior))
             if rec is not None] + [RANGE]
    recs = {IMU: gravity, ODOM: odometry, PRIOR: prior, RANGE: ranges}
    stream, row, stamps = event_order(*(recs[k].stamp_ns for k in kinds))
    kind = np.array(kinds)[stream] if len(stamps) else np.zeros(0, int)
    inputs = Counter()
    outputs = []

    def tick(now):
        if tracker.buffer.newest_stamp() is not None:
            outputs.append(tracker.solve(now))

    next_tick = int(stamps[0]) + period if len(stamps) else 0
    interrupted = False
    try:
        for k in range(len(stamps)):
            if progress is not None:
                progress(k, len(stamps))
            ns, i = int(stamps[k]), int(row[k])
            while timer and next_tick <= ns:
                tick(next_tick)
                next_tick += period
            if kind[k] == IMU:
                quat = gravity.orientation[i]
                reason = tracker.add_imu(gravity.frame[i], ns,
                                         None if np.isnan(quat).all() else quat,
                                         gravity.acceleration[i])
                inputs['imu_rejected' if reason else 'imu_accepted'] += 1
                continue
            if kind[k] == ODOM:
                reason = tracker.add_odometry(
                    odometry.frame[i], ns, odometry.position[i], odometry.quaternion[i],
                    covariance=None if odometry.covariance is None else odometry.covariance[i])
                inputs['odom_rejected' if reason else 'odom_accepted'] += 1
                continue
            if kind[k] == PRIOR:
                reason = feed_prior(tracker, prior.frame_id[i], prior.position[i],
                                    prior.quaternion[i], prior.covariance[i], ns, host_frame)
                inputs['prior_rejected' if reason else 'prior_accepted'] += 1
                continue
            # now=None: a recording has no live clock (no future-stamp test, no node clock).
            args = (frame_ids[i], float(ranges.range[i]), float(variance[i]), float(lo[i]),
                    float(hi[i]), ns, None)
            if timer:
                tracker.add_range(*args)
            else:
                outputs.extend(tracker.add_range_all_pairs(*args)[1])
        if timer and len(ranges):
            end = int(ranges.stamp_ns[-1]) + int(tracker.config.max_range_age * 1e9)
            while next_tick <= end:
                tick(next_tick)
                next_tick += period
    except KeyboardInterrupt:
        # A long run stopped by the user still reports what it has (the summary so far).
        interrupted = True
    pub = [o for o in outputs if o.publish]
    n = len(pub)
    return Evaluation(
        np.array([o.stamp for o in pub], np.int64),
        np.array([o.result.position for o in pub], float).reshape(n, 3),
        np.array([o.result.rotation for o in pub], float).reshape(n, 3, 3),
        np.array([o.result.covariance for o in pub], float).reshape(n, 6, 6),
        np.array([o.result.ambiguous for o in pub], bool), tracker, len(outputs),
        inputs, interrupted,
        np.array([o.result.crlb for o in pub], float).reshape(n, 6, 6),
        np.array([o.twin_unresolved for o in pub], float),
        np.array([bool(o.result.unobservable) for o in pub], bool))


def score(evaluation: Evaluation, truth: TruthRecording) -> Scores:
    """
    Return the errors and NEES of each pose against the truth interpolated at its stamp.

    NEES uses the error [t_hat - t, log(C_hat C^T)] (the left rotation error of doc/design.md) and
    the published covariance over the axes that have a variance (all six from the tracker).
    """
    pos, rot, valid = interpolate_truth(evaluation.stamp_ns, truth)
    k = len(evaluation)
    err = np.full((k, 6), np.nan)
    if k:
        err[:, :3] = evaluation.position - pos
        err[valid, 3:] = geometry.so3_log(evaluation.rotation[valid]
                                          @ np.swapaxes(rot[valid], -1, -2))
    cov = evaluation.covariance
    free = np.diagonal(cov, axis1=-2, axis2=-1) > 0.0
    # Masked quadratic form: identity on the axes that are not estimated, zero error there.
    pair = free[:, :, None] & free[:, None, :]
    eye = np.broadcast_to(np.eye(6, dtype=bool), cov.shape)
    cov_m = np.where(pair, cov, np.where(eye, 1.0, 0.0))
    err_m = np.where(free, err, 0.0)
    nees = np.full(k, np.nan)
    if valid.any():
        sol = np.linalg.solve(cov_m[valid], err_m[valid][..., None])[..., 0]
        nees[valid] = np.einsum('ki,ki->k', err_m[valid], sol)
    err_rot = np.full(k, np.nan)
    err_rot[valid] = np.linalg.norm(err[valid, 3:], axis=-1)
    err_pos = np.linalg.norm(err[:, :3], axis=-1)
    wrong = None
    if evaluation.tracker.has_twin and k:
        wrong = np.zeros(k, bool)
        if valid.any():
            wrong[valid] = on_wrong_twin(evaluation.tracker.layout, evaluation.position[valid],
                                         pos[valid], rot[valid])
    return Scores(valid, err_pos, err_rot, nees, free.sum(-1), wrong)


def on_wrong_twin(layout: Layout, estimate: np.ndarray, position: np.ndarray,
                  rotation: np.ndarray, apart: float = 0.3) -> np.ndarray:
    """
    Return (K,) True where an estimate sits on the truth's mirror twin.

    That is: clearly nearer the mirror image of the true pose about the anchors' plane than
    the truth (within half the distance), where the two are more than `apart` metres apart
    (an estimate on the plane, halfway, is on neither).
    """
    twin, _ = mirror_pose(layout, position, rotation)
    sep = np.linalg.norm(twin - position, axis=-1)
    near_twin = np.linalg.norm(estimate - twin, axis=-1)
    return (sep > apart) & (near_twin < 0.5 * np.linalg.norm(estimate - position, axis=-1))


def statistics(evaluation: Evaluation, scores: Optional[Scores] = None) -> dict:
    """Return the summary figures of a run (errors only where scored)."""
    out = {'poses': len(evaluation)}
    if len(evaluation):
        c_pos, c_rot = crlb_errors(evaluation.covariance)
        out['crlb_pos_rms'] = float(np.sqrt(np.mean(c_pos ** 2)))
        out['crlb_rot_rms'] = float(np.sqrt(np.mean(c_rot ** 2)))
        if evaluation.crlb is not None:
            finite = np.all(np.isfinite(evaluation.crlb), (-1, -2)) & ~evaluation.unobservable
            if finite.any():
                p_pos, p_rot = crlb_errors(evaluation.crlb[finite])
                out['pure_crlb_pos_rms'] = float(np.sqrt(np.mean(p_pos ** 2)))
                out['pure_crlb_rot_rms'] = float(np.sqrt(np.mean(p_rot ** 2)))
            out['unobservable_published'] = int(evaluation.unobservable.sum())
        if evaluation.twin_unresolved is not None and evaluation.tracker.has_twin:
            # NaN where the twin was ruled out; else seconds it has been open.
            open_ = np.isfinite(evaluation.twin_unresolved)
            out['twin_unresolved_share'] = float(np.mean(open_))
            out['twin_unresolved_max_s'] = float(np.max(evaluation.twin_unresolved[open_])) \
                if open_.any() else 0.0
    if scores is None:
        return out
    s = scores.scored
    out['scored'] = int(s.sum())
    if not s.any():
        return out
    for name, e in (('pos', scores.err_pos[s]), ('rot', scores.err_rot[s])):
        out[f'{name}_median'] = float(np.median(e))
        out[f'{name}_rmse'] = float(np.sqrt(np.mean(e ** 2)))
        out[f'{name}_p95'] = float(np.percentile(e, 95))
    c_pos, c_rot = crlb_errors(evaluation.covariance[s])
    out['crlb_pos_rms_scored'] = float(np.sqrt(np.mean(c_pos ** 2)))
    out['crlb_rot_rms_scored'] = float(np.sqrt(np.mean(c_rot ** 2)))
    if scores.wrong_twin is not None:
        wrong = scores.wrong_twin[s]
        out['wrong_twin'] = float(np.mean(wrong))
        out['wrong_twin_unflagged'] = float(np.mean(wrong & ~evaluation.ambiguous[s]))
    nees, dof = scores.nees[s], scores.dof[s]
    out['nees_mean'] = float(np.mean(nees))
    out['nees_dof'] = int(np.max(dof))
    out['nees_bound'] = float(chi2_quantile(NEES_LEVEL, out['nees_dof']))
    out['nees_within'] = float(np.mean(nees <= chi2_quantile(NEES_LEVEL, dof)))
    return out


def write_epochs_csv(path, evaluation: Evaluation, scores: Optional[Scores] = None) -> None:
    """Write one row per published pose (columns EPOCH_COLUMNS; NaN where not scored)."""
    k = len(evaluation)
    nan = np.full(k, np.nan)
    err_pos = nan if scores is None else np.where(scores.scored, scores.err_pos, np.nan)
    err_rot = nan if scores is None else scores.err_rot
    nees = nan if scores is None else scores.nees
    var = np.diagonal(evaluation.covariance, axis1=-2, axis2=-1)
    quat = evaluation.quaternion
    lines = [','.join(EPOCH_COLUMNS) + '\n']
    for i in range(k):
        values = list(evaluation.position[i]) + list(quat[i]) + list(var[i]) + \
            [err_pos[i], err_rot[i], nees[i]]
        lines.append(','.join([format_time(int(evaluation.stamp_ns[i]))]
                              + [f'{v:.9g}' for v in values]
                              + [str(int(evaluation.ambiguous[i]))]) + '\n')
    Path(path).write_text(''.join(lines))


# ----------------------------------------------------------------------------- CLI helpers
def read_recording(reader, path, strict: bool, stream: Optional[TextIO] = None, **kw):
    """Read a CSV with `reader`, print its skipped rows as warnings; RecordingError if unusable."""
    rec = reader(path, strict=strict, **kw)
    report_problems(rec.problems, stream or sys.stderr)
    return rec


def check_output_path(option: str, path) -> None:
    """Refuse an output path whose directory does not exist (before a long run, not after)."""
    if path is not None and not Path(path).resolve().parent.is_dir():
        raise UsageError(f'{option} {path}: directory {Path(path).parent} does not exist')


def counts_text(counter) -> str:
    """Return 'a 3, b 1' for a Counter (largest first), or 'none'."""
    items = sorted(counter.items(), key=lambda kv: (-kv[1], kv[0]))
    return ', '.join(f'{k} {v}' for k, v in items if v) or 'none'


def add_input_arguments(p: argparse.ArgumentParser) -> None:
    """Add the recorded-session inputs: --ranges CSV or --bag, and their options."""
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument('--ranges', metavar='R.csv', help='ranges: t,tag_id,anchor_id,range[,sigma]')
    src.add_argument('--bag', metavar='BAG', help='rosbag2 folder, .db3 or .mcap file with '
                     'uwb/ranges (and uwb/ground_truth, host/imu, tracked/imu, uwb/prior); '
                     'needs pip install rosbags')
    p.add_argument('--topic', action='append', default=[], metavar='ROLE=NAME',
                   help='bag topic of a role (ranges, truth, host_imu, tracked_imu, prior); '
                   'default: the estimator topic names, also under a namespace')
    p.add_argument('--strict', action='store_true',
                   help='refuse the files at their first bad row (default: skip it, warn)')


@dataclass
class Inputs:
    """A session read from CSV files or a bag (a CSV option replaces the bag's topic)."""

    ranges: RangeRecording
    truth: Optional[TruthRecording] = None
    gravity: Optional[object] = None        # GravityRecording (CSV) or ImuRecording (bag)
    prior: Optional[PriorRecording] = None
    odometry: Optional[OdometryRecording] = None
    bag: Optional[object] = None            # the BagSession, when read from a bag
    interrupted: bool = False

    def skipped(self) -> int:
        """Return the number of bad rows / messages skipped while reading."""
        recs = (self.ranges, self.truth, self.gravity, self.prior, self.odometry)
        n = sum(len(r.problems) for r in recs if r is not None)
        return n + (len(self.bag.problems) if self.bag is not None else 0)

    def source(self) -> str:
        """Return the ranges' origin for the summary."""
        return self.bag.path if self.bag is not None else self.ranges.path


def read_inputs(prog: str, args, layout: Layout, truth: bool = True, imu: bool = True,
                prior: bool = True) -> Inputs:
    """Read --ranges/--bag and the optional --truth/--imu/--prior of a parsed command line."""
    if args.topic and not args.bag:
        raise UsageError('--topic: only with --bag')
    want_truth = truth and getattr(args, 'truth', None)
    if args.bag:
        from uwb_relpose.data import bag as bagio  # needs rosbags: imported only for a bag
        topics = bagio.parse_topics(args.topic)
        progress = Progress(prog, 'bag messages read')
        try:
            session = bagio.read_bag(args.bag, topics, args.strict, progress)
        finally:
            progress.close()
        report_problems(session.problems, sys.stderr)
        if session.reordered:
            print(f'{prog}: note: {session.reordered} bag messages had a stamp before the '
                  'previous one on their topic; they are used in stamp order', file=sys.stderr)
        if session.interrupted:
            print(f'{prog}: interrupted while reading {args.bag}: using the messages read so '
                  'far', file=sys.stderr)
        inp = Inputs(session.ranges, session.truth if truth else None,
                     session.imu if imu else None, session.prior if prior else None,
                     session.odometry if imu else None, session, session.interrupted)
    else:
        inp = Inputs(read_recording(read_ranges_csv, args.ranges, args.strict,
                                    tag_ids=layout.tag_ids, anchor_ids=layout.anchor_ids))
    if want_truth:
        inp.truth = read_recording(read_truth_csv, args.truth, args.strict)
    if imu and getattr(args, 'imu', None):
        inp.gravity = read_recording(read_gravity_csv, args.imu, args.strict)
    if prior and getattr(args, 'prior', None):
        inp.prior = read_recording(read_prior_csv, args.prior, args.strict)
    if imu and getattr(args, 'odom', None):
        inp.odometry = read_recording(read_odometry_csv, args.odom, args.strict)
    return inp


def build_parser() -> argparse.ArgumentParser:
    """Return the command-line parser."""
    p = OneLineParser(prog=PROG, description='Run the estimator over a recorded session '
                      '(ranges CSV or rosbag2) and score it against the ground truth (format: '
                      'doc/recorded_data.md).')
    p.add_argument('--layout', required=True, metavar='LAYOUT.yaml',
                   help='layout params file (as config/layout.yaml)')
    add_input_arguments(p)
    p.add_argument('--truth', metavar='T.csv', help='ground truth: t,x,y,z,qx,qy,qz,qw')
    p.add_argument('--imu', metavar='G.csv', help='gravity: t,frame,gx,gy,gz (the estimator '
                   'takes the relative roll/pitch from it, as from host/imu and tracked/imu)')
    p.add_argument('--prior', metavar='P.csv', help='priors on the pose, as on uwb/prior: '
                   't,x,y,z,qx,qy,qz,qw,var_x,var_y,var_z,var_rx,var_ry,var_rz (>= 1e9: '
                   'unknown)')
    p.add_argument('--odom', metavar='O.csv', help="both robots' odometry: "
                   't,frame,x,y,z,qx,qy,qz,qw (frame host or tracked: its pose in its own '
                   'odometry frame), as on host/odom and tracked/odom; fusion window ties the '
                   'epochs with it')
    p.add_argument('--calibration', metavar='CAL.yaml',
                   help='per-link calibration made by `python -m uwb_relpose.tools.calibrate` '
                   "(default: the params file's calibration_file, if any)")
    p.add_argument('--save-calibration', metavar='CAL.yaml',
                   help='write the link calibration the window learnt (the biases and their '
                   'standard errors) at the end, for the next session')
    p.add_argument('--link-bias-sigma', type=nonnegative, default=None, metavar='M',
                   help="std (m) of the uncalibrated links' constant bias, carried into the "
                   'covariance (default: the params file, else 0.12; a calibration replaces it '
                   'per link)')
    p.add_argument('--params', metavar='ESTIMATOR.yaml', action='append', default=[],
                   help='estimator params file (as config/estimator.yaml); repeat it to layer '
                   'files, later ones winning as with --params-file (default: the defaults)')
    p.add_argument('--epoch-mode', choices=EPOCH_MODES, default=None,
                   help='override the params file (default all_pairs)')
    p.add_argument('--rate', type=positive, default=None, metavar='HZ',
                   help='solve rate in timer mode (default: params file, else 10)')
    p.add_argument('--min-range', type=nonnegative, default=DEFAULT_MIN_RANGE, metavar='M',
                   help=f'Range.min_range of every CSV row (default {DEFAULT_MIN_RANGE:g}; a '
                   "bag's messages carry their own)")
    p.add_argument('--max-range', type=positive, default=DEFAULT_MAX_RANGE, metavar='M',
                   help=f'Range.max_range of every CSV row (default {DEFAULT_MAX_RANGE:g})')
    p.add_argument('--out', metavar='per_epoch.csv', help='write one row per published pose')
    p.add_argument('--plot', metavar='errors.png', help='write errors over time (matplotlib)')
    return p


def _setup(args):
    """Read the layout, the estimator settings and the calibration; return them."""
    layout = load_layout(args.layout)
    params = {}
    for path in args.params:
        params.update(parameters_from_yaml(path))
    where = '--params ' + ' '.join(args.params)
    try:
        config = config_from_parameters(params)
    except ValueError as exc:
        raise UsageError(f'{where}: {exc}') from None
    if getattr(args, 'link_bias_sigma', None) is not None:
        config = replace(config, link_bias_sigma=args.link_bias_sigma)
    mode = args.epoch_mode or params.get('epoch_mode', 'all_pairs')
    if mode not in EPOCH_MODES:
        raise UsageError(f'{where}: epoch_mode: must be one of {EPOCH_MODES}, got {mode!r}')
    rate = args.rate or params.get('rate', 10.0)
    if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not 0.0 < rate < math.inf:
        raise UsageError(f'{where}: rate: must be a positive number, got {rate!r}')
    host_frame = params.get('host_frame', 'host')
    if not isinstance(host_frame, str):
        raise UsageError(f'{where}: host_frame: must be a string, got {host_frame!r}')
    # As the node: the calibration_file parameter, unless the command line names one.
    cal_path = args.calibration or params.get('calibration_file') or None
    cal = load_calibration(layout, cal_path) if cal_path else None
    if args.max_range <= args.min_range:
        raise UsageError('--max-range: must exceed --min-range')
    return layout, config, mode, float(rate), host_frame, cal


def _print_summary(ev: Evaluation, inp: Inputs, stats: dict, mode: str) -> None:
    tr = ev.tracker
    ranges, truth, gravity = inp.ranges, inp.truth, inp.gravity
    grav = f' and {len(gravity)} gravity rows' if gravity is not None else ''
    print(f'{PROG}: {len(ranges)} ranges{grav} from {inp.source()}, epoch mode {mode}: '
          f'{ev.solves} epochs, {tr.stats["solves"]} solved, {len(ev)} poses published '
          f'({tr.stats["ambiguous"]} ambiguous, {tr.stats["uninformed_starts"]} uninformed '
          'starts)')
    if ev.interrupted or inp.interrupted:
        print('interrupted (Ctrl-C): the figures below cover the data processed so far')
    if len(ev):
        print(f'CRLB 1-sigma (rms of sqrt trace): translation {stats["crlb_pos_rms"]:.4f} m, '
              f'rotation {stats["crlb_rot_rms"]:.4f} rad')
    if truth is None:
        print('errors: not scored (no --truth)')
    elif not stats.get('scored'):
        print(f"errors: no pose inside the truth's time span ({truth.path})")
    else:
        print(f'{"":16}{"median":>9}{"RMSE":>9}{"p95":>9}{"CRLB":>9}')
        print(f'{"translation [m]":16}{stats["pos_median"]:9.4f}{stats["pos_rmse"]:9.4f}'
              f'{stats["pos_p95"]:9.4f}{stats["crlb_pos_rms_scored"]:9.4f}')
        print(f'{"rotation [rad]":16}{stats["rot_median"]:9.4f}{stats["rot_rmse"]:9.4f}'
              f'{stats["rot_p95"]:9.4f}{stats["crlb_rot_rms_scored"]:9.4f}')
        dof = stats['nees_dof']
        print(f'NEES: mean {stats["nees_mean"]:.2f} ({dof} if consistent), '
              f'{100.0 * stats["nees_within"]:.1f}% within the chi-square({dof}) '
              f'{100 * NEES_LEVEL:.0f}% bound {stats["nees_bound"]:.2f}')
        print(f'scored: {stats["scored"]} of {len(ev)} poses (the others are outside the '
              "truth's time span)")
    if 'pure_crlb_pos_rms' in stats:
        print(f'pure CRLB 1-sigma (without the bias, tilt, twin and bend terms): translation '
              f'{stats["pure_crlb_pos_rms"]:.4f} m, rotation {stats["pure_crlb_rot_rms"]:.4f} '
              'rad')
    if stats.get('unobservable_published'):
        print(f'published with an unobservable direction (declared variance): '
              f'{stats["unobservable_published"]} poses')
    if 'twin_unresolved_share' in stats:
        line = (f'mirror twin unresolved: {100.0 * stats["twin_unresolved_share"]:.1f}% of poses'
                f', longest run {stats["twin_unresolved_max_s"]:.1f} s')
        if 'wrong_twin' in stats:
            line += (f'; on the wrong twin {100.0 * stats["wrong_twin"]:.1f}%, of them '
                     f'unflagged {100.0 * stats["wrong_twin_unflagged"]:.1f}% of poses')
        print(line)
    if inp.prior is not None:
        rejected = {k: v for k, v in tr.rejected_inputs.items() if k.startswith('prior_')}
        print(f'prior rows: {ev.inputs["prior_accepted"]} used, '
              f'{ev.inputs["prior_rejected"]} rejected'
              + (f' ({counts_text(rejected)})' if rejected else '')
              + f'; epochs with a stale prior: {tr.stats["prior_stale"]}')
    print(f'rejected ranges: {counts_text(tr.buffer.rejected)}'
          + (f' (clock resets {tr.buffer.clock_resets})' if tr.buffer.clock_resets else ''))
    if tr.gated:
        print(f'gated ranges (residual > {tr.config.gate_sigma:g} sigma): '
              f'{counts_text(tr.gated)}')
    if tr.rejected_inputs:
        print(f'rejected gravity/prior inputs: {counts_text(tr.rejected_inputs)}')
    if tr.stats['gravity_stale']:
        print(f'epochs with stale gravity: {tr.stats["gravity_stale"]}')
    print(f'skipped epochs: {counts_text(tr.skips)}')
    print(f'fusion: {tr.fusion_state} at the end; {tr.stats["fused"]} poses from the window')
    print(f'bad rows skipped: {inp.skipped() or "none"}')


def run(args) -> int:
    """Run the evaluation for parsed arguments; return the exit code."""
    check_output_path('--out', args.out)
    check_output_path('--plot', args.plot)
    check_output_path('--save-calibration', args.save_calibration)
    if args.plot and not have_matplotlib():
        raise UsageError('--plot: matplotlib is not installed; pip install matplotlib or drop '
                         '--plot')
    layout, config, mode, rate, host_frame, cal = _setup(args)
    for w in layout.check(config.dof):
        print(f'{PROG}: warning: {w}', file=sys.stderr)
    inp = read_inputs(PROG, args, layout)
    progress = Progress(PROG, 'events processed')
    try:
        ev = run_tracker(layout, inp.ranges, config, cal, mode, rate, args.min_range,
                         args.max_range, inp.gravity, prior=inp.prior, host_frame=host_frame,
                         progress=progress, odometry=inp.odometry)
    finally:
        progress.close()
    scores = score(ev, inp.truth) if inp.truth is not None else None
    stats = statistics(ev, scores)
    _print_summary(ev, inp, stats, mode)
    if args.out:
        write_epochs_csv(args.out, ev, scores)
        print(f'wrote {args.out} ({len(ev)} rows)')
    if args.plot and len(ev):
        plot_errors(args.plot, ev, scores)
        print(f'wrote {args.plot}')
    if args.save_calibration:
        learned = ev.tracker.learned_calibration()
        if learned is None:
            print(f'{PROG}: --save-calibration: nothing learnt (the window never ran: it needs '
                  'the odometry of both robots and fusion window)', file=sys.stderr)
        else:
            Path(args.save_calibration).write_text(calibration_yaml(
                layout, learned, f'learnt online by `{PROG}` from {inp.source()}'))
            print(f'wrote {args.save_calibration}')
    if ev.interrupted or inp.interrupted:
        return EXIT_INTERRUPTED
    if not len(ev):
        print(f'{PROG}: no pose published (see skipped epochs / rejected ranges)',
              file=sys.stderr)
        return EXIT_NO_POSE
    return 0


def main(argv: Optional[List[str]] = None) -> int:
    """Parse the command line, run, and map bad input to one line on stderr and exit 2."""
    return run_main(PROG, build_parser, run, (UsageError, LayoutError, RecordingError), argv)


if __name__ == '__main__':
    sys.exit(main())
