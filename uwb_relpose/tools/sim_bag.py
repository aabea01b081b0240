"""
Simulate a session straight into a rosbag2: ranges, ground truth, Imu, odometry, no ROS needed.

    python -m uwb_relpose.tools.sim_bag --layout config/layout.yaml --params config/sim_ranges.yaml
        --duration 60 --out sim_bag [--storage mcap] [--csv-dir DIR] [--start 100]

The session is what the sim_ranges node publishes for the same params file (uwb_relpose.data.sim:
motion, noise, NLOS outliers, dropouts, link biases, a calibration file's biases and sigmas,
burst or spread schedule, simulated gravity at imu_rate, both robots' odometry at odom_rate),
but written in seconds instead of played in real time, with exact integer-nanosecond stamps
from --start on. Range values are float32, as in a sensor_msgs/Range. --csv-dir also writes
the bag's CSV twin (ranges.csv, truth.csv, gravity.csv, odometry.csv) by converting the bag,
so both hold the same data.
"""

import argparse
from dataclasses import dataclass
from pathlib import Path
import sys
from typing import List, Optional, Sequence

import numpy as np

from uwb_relpose.core import geometry
from uwb_relpose.core.layout import Layout, LayoutError
from uwb_relpose.data.layout_io import load_layout, parameters_from_yaml
from uwb_relpose.data.recording import (ImuRecording, OdometryRecording, RangeRecording,
                                        RecordingError, STANDARD_GRAVITY, TruthRecording)
from uwb_relpose.data.sim import (gravity_up, host_pose, Motion, MotionConfig, noisy_odometry,
                                  ODOMETRY_PARAMETERS, OdometryConfig, RangeSimulator,
                                  SCHEDULES)
from uwb_relpose.tools.cli import finite, OneLineParser, positive, run_main, UsageError
from uwb_relpose.tracking.calibration import load_calibration_file

PROG = 'uwb_relpose sim_bag'
_NS = 10 ** 9
# The sim_ranges node's parameters and defaults (config/sim_ranges.yaml documents them).
DEFAULTS = {'rate': 10.0, 'schedule': 'spread', 'range_sigma': 0.05, 'min_range': 0.0,
            'max_range': 100.0, 'seed': 0, 'nlos_probability': 0.0, 'nlos_mean': 1.0,
            'dropout_probability': 0.0, 'link_bias_sigma': 0.0, 'calibration_file': '',
            'imu_rate': 0.0, 'imu_noise': 0.01, 'host_frame': 'host',
            'tracked_frame': 'tracked'}
DEFAULTS.update({k: getattr(OdometryConfig(), f) for k, f in ODOMETRY_PARAMETERS.items()})
MOTION_KEYS = ('motion', 'position', 'rpy', 'radius', 'angular_speed', 'altitude',
               'z_amplitude', 'z_period', 'tilt_amplitude', 'walk_speed', 'walk_time_constant',
               'min_distance', 'max_distance')


@dataclass
class SimulatedSession:
    """What simulate() returns: the recordings of a simulated session."""

    ranges: RangeRecording
    truth: TruthRecording                   # T, the pose of FB in FG, one per epoch
    imu: Optional[ImuRecording]             # None without imu_rate
    odometry: Optional[OdometryRecording]   # None without odom_rate
    unknown: List[str]                      # params that are no sim_ranges parameters


def simulate_session(layout: Layout, params: dict, duration: float, start_ns: int = 0):
    """Return (ranges, truth, imu or None, unknown params) of simulate() (without odometry)."""
    s = simulate(layout, params, duration, start_ns)
    return s.ranges, s.truth, s.imu, s.unknown


def simulate(layout: Layout, params: dict, duration: float,
             start_ns: int = 0) -> SimulatedSession:
    """
    Return the recordings of a simulated session (SimulatedSession).

    params: sim_ranges parameters (missing ones take the node's defaults). As the node: one
    truth pose per epoch (at its first slot), a lost range (dropout) or one beyond
    [min_range, max_range] is not sent, and each Range carries variance = range_sigma^2.
    With odom_rate > 0 both robots' odometry is simulated at that rate from the first stamp:
    the host's world pose A (host_motion), the tracked robot's B = A T with T the same
    relative motion as without odometry, and each robot's noisy_odometry (its own random
    stream, seed + 4: the ranges, truth and Imu do not change; a random walk does, as with
    imu_rate, since it advances with the stamps it is asked for).
    """
    unknown = set(params) - set(DEFAULTS) - set(MOTION_KEYS)
    p = {**DEFAULTS, **{k: v for k, v in params.items() if k in DEFAULTS}}
    if p['schedule'] not in SCHEDULES:
        raise ValueError(f"schedule: must be one of {SCHEDULES}, got {p['schedule']!r}")
    if not p['rate'] > 0.0 or not p['imu_rate'] >= 0.0:
        raise ValueError('rate, imu_rate: must be positive (imu_rate 0: no Imu)')
    if p['max_range'] <= p['min_range']:
        raise ValueError('max_range: must exceed min_range')
    odom = OdometryConfig.from_parameters(p)
    mc = {k: (tuple(params[k]) if isinstance(params[k], list) else params[k])
          for k in MOTION_KEYS if k in params}
    motion = Motion(MotionConfig(**mc), seed=int(p['seed']))
    rng = np.random.default_rng(int(p['seed']) + 2)
    bias = rng.normal(size=(layout.m, layout.n)) * p['link_bias_sigma']
    sigma = float(p['range_sigma'])
    extra = None
    if p['calibration_file']:
        cal = load_calibration_file(layout, p['calibration_file'])
        bias = cal.bias
        extra = np.sqrt(np.maximum(np.nan_to_num(cal.sigma, nan=sigma) ** 2 - sigma ** 2, 0.0))
    sim = RangeSimulator(layout, sigma, seed=int(p['seed']) + 1, bias=bias,
                         nlos_probability=p['nlos_probability'], nlos_mean=p['nlos_mean'],
                         dropout_probability=p['dropout_probability'])
    imu_rng = np.random.default_rng(int(p['seed']) + 3)
    pairs = sim.pair_order()
    period = int(round(_NS / p['rate']))
    epochs = int(np.floor(duration * p['rate'] + 1e-9))
    slots = 1 if p['schedule'] == 'burst' else len(pairs)
    # Every (epoch, slot) stamp in order; a burst measures all pairs at the epoch's stamp.
    offsets = [(s * period) // slots for s in range(slots)]
    # Every stamp of the session in time order (Motion.pose needs monotone time for the
    # random walk): range slots (a burst measures all pairs at its epoch's stamp) and Imu.
    events = [(start_ns + e * period + offsets[s], 1, s) for e in range(epochs)
              for s in range(slots)]
    if p['imu_rate'] > 0.0:
        iperiod = int(round(_NS / p['imu_rate']))
        events += [(start_ns + k * iperiod, 0, 0)
                   for k in range(int(np.floor(duration * p['imu_rate'] + 1e-9)))]
    if odom.rate > 0.0:
        operiod = int(round(_NS / odom.rate))
        events += [(start_ns + k * operiod, 2, 0)
                   for k in range(int(np.floor(duration * odom.rate + 1e-9)))]
    events.sort()
    rows, truth, imu_rows, odom_rows = [], [], [], []
    for ns, kind, s in events:
        pos, rot = motion.pose((ns - start_ns) / _NS)
        if kind == 2:
            odom_rows.append((ns, pos, rot))
            continue
        if kind == 0:
            ups = gravity_up(rot, p['imu_noise'], imu_rng)
            # An accelerometer at rest reads +g along up.
            imu_rows += [(ns, r, STANDARD_GRAVITY * u) for r, u in zip(('host', 'tracked'), ups)]
            continue
        d = sim.ranges(pos, rot)
        if s == 0:
            truth.append((ns, pos, rot))
        for k in (range(len(pairs)) if slots == 1 else (s,)):
            i, j = pairs[k]
            value = d[i, j]
            if not np.isfinite(value):
                continue                                # dropout: nothing is sent
            if extra is not None:
                value = abs(value + imu_rng.normal() * extra[i, j])
            value = float(np.float32(value))           # Range.range is float32
            if not p['min_range'] <= value <= p['max_range']:
                continue                                # out of the radio's reach
            rows.append((ns, layout.tag_ids[i], layout.anchor_ids[j], value))
    if not rows:
        raise ValueError('no range simulated: raise --duration or check min_range/max_range')
    ns = np.array([r[0] for r in rows], np.int64)
    var = np.full(len(rows), np.float32(sigma * sigma), float)
    ranges = RangeRecording(
        'simulated', ns * 1e-9, ns, [r[1] for r in rows], [r[2] for r in rows],
        np.array([r[3] for r in rows]), np.where(var > 0, np.sqrt(var), np.nan),
        np.arange(1, len(rows) + 1), [], None, np.full(len(rows), float(p['min_range'])),
        np.full(len(rows), float(p['max_range'])), var)
    tns = np.array([t[0] for t in truth], np.int64)
    truth_rec = TruthRecording('simulated', tns * 1e-9, tns, np.array([t[1] for t in truth]),
                               geometry.rotation_to_quaternion(np.array([t[2] for t in truth])),
                               np.arange(1, len(truth) + 1))
    imu = None
    if imu_rows:
        imu = ImuRecording('simulated', np.array([r[0] for r in imu_rows], np.int64),
                           [r[1] for r in imu_rows], np.full((len(imu_rows), 4), np.nan),
                           np.array([r[2] for r in imu_rows]), np.arange(1, len(imu_rows) + 1))
    odometry = _odometry(odom_rows, odom, start_ns, int(p['seed'])) if odom_rows else None
    return SimulatedSession(ranges, truth_rec, imu, odometry, sorted(unknown))


def _odometry(rows, cfg: OdometryConfig, start_ns: int, seed: int) -> OdometryRecording:
    """Return both robots' odometry at the stamps of rows ((ns, T position, T rotation))."""
    ns = np.array([r[0] for r in rows], np.int64)
    t = (ns - start_ns) / _NS
    a_pos, a_rot = host_pose(cfg, t)
    # The tracked robot's world pose B = A T.
    b_pos = a_pos + np.einsum('kij,kj->ki', a_rot, np.array([r[1] for r in rows]))
    b_rot = a_rot @ np.array([r[2] for r in rows])
    rng = np.random.default_rng(seed + 4)
    h_pos, h_rot = noisy_odometry(t, a_pos, a_rot, cfg, rng)
    k_pos, k_rot = noisy_odometry(t, b_pos, b_rot, cfg, rng)
    # Rows in time order, the host's before the tracked robot's at each stamp.
    return OdometryRecording('simulated', np.repeat(ns, 2), ['host', 'tracked'] * len(ns),
                             np.stack([h_pos, k_pos], 1).reshape(-1, 3),
                             geometry.rotation_to_quaternion(
                                 np.stack([h_rot, k_rot], 1).reshape(-1, 3, 3)), None)


def build_parser() -> argparse.ArgumentParser:
    """Return the command-line parser."""
    p = OneLineParser(prog=PROG, description='Simulate a session (as the sim_ranges node) '
                      'straight into a rosbag2 for evaluate and calibrate --bag.')
    p.add_argument('--layout', required=True, metavar='LAYOUT.yaml', help='layout params file')
    p.add_argument('--params', metavar='SIM.yaml', action='append', default=[],
                   help='sim_ranges params file (as config/sim_ranges.yaml; repeatable, later '
                   'files override earlier ones); default: defaults')
    p.add_argument('--duration', type=positive, default=60.0, metavar='S',
                   help='seconds of session (default 60)')
    p.add_argument('--start', type=finite, default=100.0, metavar='S',
                   help='stamp of the first message in seconds (default 100)')
    p.add_argument('--out', required=True, metavar='BAG', help='new rosbag2 folder')
    p.add_argument('--storage', choices=('sqlite3', 'mcap'), default='sqlite3')
    p.add_argument('--csv-dir', metavar='DIR', help='also write the CSV twin of the bag here')
    return p


def run(args) -> int:
    """Simulate and write the bag for parsed arguments; return the exit code."""
    from uwb_relpose.data import bag as bagio
    bagio.require_rosbags()                # the one-line install hint before any work
    layout = load_layout(args.layout)
    params = {}
    for path in args.params:
        params.update(parameters_from_yaml(path))
    if args.start < 0:
        raise UsageError('--start: ROS stamps cannot be negative')
    if args.csv_dir and not Path(args.csv_dir).is_dir():
        raise UsageError(f'--csv-dir {args.csv_dir}: not a directory (create it first)')
    try:
        session = simulate(layout, params, args.duration, int(round(args.start * _NS)))
    except (ValueError, TypeError) as exc:
        raise UsageError(f'--params {" ".join(args.params)}: {exc}') from None
    ranges, truth, imu, odometry = session.ranges, session.truth, session.imu, session.odometry
    for name in session.unknown:
        if name not in ('tag_ids', 'tag_positions', 'anchor_ids', 'anchor_positions'):
            print(f'{PROG}: warning: --params: {name} is not a sim_ranges parameter; ignored',
                  file=sys.stderr)
    host = params.get('host_frame', 'host')
    n = bagio.write_bag(args.out, ranges, truth, imu, None, args.storage, host_frame=host,
                        tracked_frame=params.get('tracked_frame', 'tracked'),
                        odometry=odometry)
    odom = '' if odometry is None else f', {len(odometry)} odometry messages'
    print(f'{PROG}: wrote {args.out} ({args.storage}): {len(ranges)} ranges, {len(truth)} '
          f'truth poses, {0 if imu is None else len(imu)} Imu messages{odom} ({n} in all) '
          f'over {args.duration:g} s')
    if args.csv_dir:
        session = bagio.read_bag(args.out)
        for note in bagio.write_csv(session, args.csv_dir, host):
            print(f'{PROG}: note: {note}', file=sys.stderr)
        print(f'{PROG}: wrote its CSV twin in {args.csv_dir}')
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Parse the command line, run, and map bad input to one line on stderr and exit 2."""
    return run_main(PROG, build_parser, run, (UsageError, LayoutError, RecordingError), argv)


if __name__ == '__main__':
    sys.exit(main())
