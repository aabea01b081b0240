"""
Deployment planner CLI: sweep, plan and bound (paper section IV, Fig. 7-9, IV.C).

`python -m uwb_relpose.tools.plan {sweep,plan,bound} ...` (`ros2 run uwb_relpose plan ...`). The
numerics live in `uwb_relpose.tools.deploy`; this module parses, reports, writes files and plots.
"""

import argparse
import csv
from dataclasses import asdict
import json
import math
from pathlib import Path
import sys
import textwrap
import time
from typing import Optional, Sequence, TextIO, Tuple

import numpy as np
from scipy.spatial.transform import Rotation

from uwb_relpose.core.layout import Layout, LayoutError
from uwb_relpose.data.layout_io import load_layout, save_layout
from uwb_relpose.tools import deploy
from uwb_relpose.tools.cli import (count, EXIT_USAGE, finite, have_matplotlib, OneLineParser,
                                   positive, UsageError)
from uwb_relpose.tools.plotting import FACTOR_LABEL, plot_bound, plot_plan, plot_sweep

PROG = 'uwb_relpose plan'

EXIT_UNVERIFIED = 1     # plan: the verifying Monte Carlo missed a bound
EXIT_INTERRUPTED = 130  # Ctrl-C: partial results printed and written
FACTOR_NAMES = {'d': 'distance', 'distance': 'distance', 'la': 'anchor_size',
                'anchor-size': 'anchor_size', 'lt': 'tag_size', 'tag-size': 'tag_size',
                'z': 'altitude', 'altitude': 'altitude'}
DEFAULT_VALUES = {'distance': (2.0, 4.0, 6.0, 8.0, 10.0),
                  'anchor_size': (1.0, 1.5, 2.0, 2.5, 3.0),
                  'tag_size': (1.5, 2.0, 2.5, 3.0, 3.5),
                  'altitude': (-1.0, 0.0, 1.0, 2.0, 3.0)}
SIZE_HELP = ('Sizes are edge lengths of regular simplices (anchors: tetrahedron, base on the '
             'host deck z = 0, apex up; tags: triangle in the tracked z = 0 plane), the optimal '
             'shape for a given circumradius or volume (paper appendix); circumradius = '
             'edge*sqrt(3/8) (tetrahedron), edge/sqrt(3) (triangle)')
GEOMETRY_COLUMNS = ['anchor_edge', 'tag_edge', 'anchor_circumradius', 'tag_circumradius', 'z_a',
                    'h_1', 'distance', 'poses', 'trials', 'mc_translation_rmse',
                    'crlb_translation', 'approx_translation', 'mc_rotation_rmse',
                    'crlb_rotation', 'approx_rotation', 'converged_fraction', 'seconds']
SWEEP_COLUMNS = ['factor', 'value'] + GEOMETRY_COLUMNS
PLAN_COLUMNS = ['stage'] + GEOMETRY_COLUMNS
BOUND_COLUMNS = ['label', 'x', 'y', 'z', 'roll_deg', 'pitch_deg', 'yaw_deg', 'distance',
                 'crlb_translation', 'crlb_rotation', 'std_x', 'std_y', 'std_z', 'std_rx',
                 'std_ry', 'std_rz', 'smallest_singular_value', 'largest_std', 'z_a', 'h_1',
                 'anchor_circumradius', 'tag_circumradius', 'approx_translation',
                 'approx_rotation', 'unobservable']


# ----------------------------------------------------------------------------- arguments
def _study_options(p: argparse.ArgumentParser, monte_carlo: bool = True) -> None:
    g = p.add_argument_group('pose set (eq. 4-3) and noise')
    g.add_argument('--sigma', type=positive, default=deploy.DEFAULT_SIGMA,
                   help='range noise standard deviation in m (default %(default)s)')
    g.add_argument('--azimuths', type=count, default=deploy.DEFAULT_AZIMUTHS,
                   help='tracked positions per circle of horizontal distance d (default '
                        '%(default)s, i.e. every 30 deg)')
    g.add_argument('--altitudes', type=finite, nargs='+', default=deploy.DEFAULT_ALTITUDES,
                   metavar='Z', help='tracked altitudes z in m (default -1 0 1 2 3)')
    g.add_argument('--orientations', choices=('random', 'level'), default='random',
                   help='tracked rotations: random = identity + N uniformly random ones from a '
                        'fixed seed; level = yaw 0/90/180/270 deg, no roll/pitch (default '
                        '%(default)s)')
    g.add_argument('--random-orientations', type=count,
                   default=deploy.DEFAULT_RANDOM_ORIENTATIONS, metavar='N',
                   help='N for --orientations random (default %(default)s)')
    if monte_carlo:
        g.add_argument('--trials', type=count, default=deploy.DEFAULT_TRIALS,
                       help='Monte Carlo trials per pose (default %(default)s)')
        g.add_argument('--start', choices=('uninformed', 'truth'), default='uninformed',
                       help='solver start: uninformed = the real estimator; truth = warm start '
                            'at the true pose, several times faster, local accuracy only '
                            '(default %(default)s)')
        g.add_argument('--crlb-only', action='store_true',
                       help='skip the Monte Carlo; report and plan with the CRLB (fast)')
        g.add_argument('--seed', type=int, default=0,
                       help='seed of the range noise (default %(default)s)')
    o = p.add_argument_group('output')
    o.add_argument('--out', metavar='FILE', help='write results as .csv or .json')
    o.add_argument('--plot', metavar='FILE.png', help='write plots (needs matplotlib)')
    o.add_argument('--heatmap-altitude', type=finite, default=0.0, metavar='Z',
                   help='altitude of the CRLB heat map in the plot, m (default %(default)s)')
    o.add_argument('--quiet', action='store_true', help='no progress on stderr')


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of the three subcommands."""
    p = OneLineParser(prog=PROG, description='Plan UWB anchor/tag deployments from the CRLB '
                      'and Monte Carlo RMSE of the relative 6-DOF pose (paper section IV). '
                      + SIZE_HELP)
    sub = p.add_subparsers(dest='command', required=True, parser_class=OneLineParser)
    s = sub.add_parser('sweep', help='error versus one factor, the others fixed (Fig. 7, 8)',
                       description='Max over the pose set of MC RMSE and sqrt(trace CRLB) '
                       'versus one factor, with Remarks 1/3 and line fits. ' + SIZE_HELP)
    s.add_argument('--factor', required=True, choices=sorted(FACTOR_NAMES),
                   help='d/distance, la/anchor-size, lt/tag-size or z/altitude')
    s.add_argument('--values', type=finite, nargs='+', metavar='V',
                   help='factor values (default: d 2..10 m, L_a 1..3 m, L_t 1.5..3.5 m, '
                        'z -1..3 m)')
    s.add_argument('--distance', type=positive, default=10.0, help='fixed d in m (10)')
    s.add_argument('--anchor-size', type=positive, default=1.5, help='fixed L_a in m (1.5)')
    s.add_argument('--tag-size', type=positive, default=1.5, help='fixed L_t in m (1.5)')
    _study_options(s)
    q = sub.add_parser('plan', help='smallest L_a then L_t meeting E_t and E_phi (IV.C)',
                       description='Section IV.C: smallest anchor size meeting E_t at d_max, '
                       'then smallest tag size meeting E_phi, verified by Monte Carlo. '
                       + SIZE_HELP)
    q.add_argument('--d-max', type=positive, required=True, help='largest horizontal '
                   'distance between the robots, m')
    q.add_argument('--translation-bound', type=positive, required=True,
                   help='E_t: max RMSE of the position, m')
    q.add_argument('--rotation-bound', type=positive, required=True,
                   help='E_phi: max RMSE of the rotation, rad')
    q.add_argument('--min-size', type=positive, default=0.25, help='smallest edge, m (0.25)')
    q.add_argument('--max-size', type=positive, default=5.0, help='largest edge, m (5)')
    q.add_argument('--size-step', type=positive, default=0.25, help='sweep grid step, m')
    q.add_argument('--step1-tag-size', type=positive, default=1.5,
                   help='L_t during step (i), m (1.5 as in the paper; E_t barely depends on it)')
    q.add_argument('--resolution', type=positive, default=0.01,
                   help='answers are rounded up to this, m (0.01)')
    q.add_argument('--layout-out', default='uwb_layout.yaml', metavar='FILE.yaml',
                   help='layout params file for the nodes (default %(default)s)')
    _study_options(q)
    b = sub.add_parser('bound', help='CRLB, s_6, altitudes and Remarks 1/3 for a layout file',
                       description='CRLB figures of a layout YAML at given poses or at the '
                       'worst pose of a distance (eq. 4-3).')
    b.add_argument('--layout', required=True, metavar='FILE.yaml', help='layout params file')
    b.add_argument('--pose', type=finite, nargs='+', action='append', default=[],
                   metavar='V', help='X Y Z [ROLL PITCH YAW]: m and degrees (fixed-axis '
                   'x-y-z, as ROS RPY); repeatable')
    b.add_argument('--distance', type=positive, action='append', default=[],
                   help='horizontal distance d: worst CRLB over the pose set; repeatable')
    _study_options(b, monte_carlo=False)
    return p


def study_from_args(args) -> deploy.Study:
    """Return the Study of the parsed options."""
    return deploy.Study(sigma=args.sigma, trials=getattr(args, 'trials', deploy.DEFAULT_TRIALS),
                        azimuths=args.azimuths, altitudes=tuple(args.altitudes),
                        orientations=args.orientations,
                        random_orientations=args.random_orientations,
                        start=getattr(args, 'start', 'uninformed'),
                        crlb_only=getattr(args, 'crlb_only', True),
                        seed=getattr(args, 'seed', 0))


def _check_output_paths(args) -> None:
    for option, path, exts in (('--out', args.out, ('.csv', '.json')),
                               ('--plot', args.plot, ('.png', '.pdf', '.svg')),
                               ('--layout-out', getattr(args, 'layout_out', None), None)):
        if path is None:
            continue
        p = Path(path)
        if exts and p.suffix.lower() not in exts:
            raise UsageError(f'{option} {path}: unknown extension; use one of '
                             f'{", ".join(exts)}')
        if not p.parent.is_dir():
            raise UsageError(f'{option} {path}: directory {p.parent} does not exist; create it '
                             'or choose another path')
    if args.plot and not have_matplotlib():
        raise UsageError('--plot: matplotlib is not installed; pip install matplotlib or '
                         'drop --plot')


# ----------------------------------------------------------------------------- reporting
class ProgressReport:
    """Count finished solves and show progress on stderr (in place on a terminal)."""

    def __init__(self, total: int = 0, quiet: bool = False, stream: Optional[TextIO] = None):
        """Start the clock; total is the expected number of solves (0: unknown)."""
        self.total, self.done, self.quiet = total, 0, quiet
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, 'isatty') and self.stream.isatty()
        self.t0 = self.last = time.monotonic()

    def __call__(self, solves: int) -> None:
        """Record that `solves` more poses were estimated."""
        self.done += solves
        now = time.monotonic()
        # In place twice a second on a terminal; a line every 10 s into a log file.
        if self.quiet or now - self.last < (0.5 if self.tty else 10.0):
            return
        self.last = now
        self.stream.write(f'\r  {self._status(now)}   ' if self.tty
                          else f'  {self._status(now)}\n')
        self.stream.flush()

    def _status(self, now) -> str:
        elapsed = now - self.t0
        text = f'{self.done} solves, {elapsed:.0f} s'
        if self.total and self.done:
            eta = elapsed * (self.total - self.done) / self.done
            text += f', {100.0 * self.done / self.total:.0f}% (ETA {eta:.0f} s)'
        return text

    def line(self, text: str) -> None:
        """Print a finished step as its own line."""
        if not self.quiet:
            status = self._status(time.monotonic())
            self.stream.write(('\r' if self.tty else '') + f'{text}  [{status}]\n')
            self.stream.flush()

    @property
    def elapsed(self) -> float:
        """Return seconds since start."""
        return time.monotonic() - self.t0


def _cell(value, width=10, digits=4) -> str:
    if isinstance(value, str):
        return value.rjust(width)
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return '-'.rjust(width)
    if isinstance(value, (int, np.integer)):
        return str(value).rjust(width)
    return f'{value:.{digits}g}'.rjust(width)


ROW_FORMAT = [('L_a', 'anchor_edge'), ('L_t', 'tag_edge'), ('z_a', 'z_a'), ('h_1', 'h_1'),
              ('MC E_t', 'mc_translation_rmse'), ('CRLB E_t', 'crlb_translation'),
              ('Rem.1', 'approx_translation'), ('MC E_phi', 'mc_rotation_rmse'),
              ('CRLB Ephi', 'crlb_rotation'), ('Rem.3', 'approx_rotation')]


def format_rows(rows, first: Optional[Tuple[str, str]] = None) -> str:
    """Return a fixed-width table of evaluated rows (errors in m and rad)."""
    cols = ([first] if first else []) + ROW_FORMAT
    lines = [''.join(_cell(h) for h, _ in cols) + _cell('conv %')]
    for r in rows:
        conv = r.get('converged_fraction', math.nan)
        lines.append(''.join(_cell(r.get(k, math.nan)) for _, k in cols)
                     + _cell(100.0 * conv, digits=4))
    return '\n'.join(lines)


def format_fits(fits) -> str:
    """Return one line per fitted relation."""
    out = []
    for f in fits:
        name = 'MC  ' if f['series'] == 'mc' else 'CRLB'
        err = 'E_t  ' if f['error'] == 'translation' else 'E_phi'
        sign = '-' if f['intercept'] < 0.0 else '+'
        out.append(f'  {name} {err} = {f["slope"]:.5g} * {f["x"]} {sign} '
                   f'{abs(f["intercept"]):.4g} {f["unit"]}   r = {f["r"]:.4f}  '
                   f'({f["points"]} points)')
    return '\n'.join(out)


def _regular_text(la: float, lt: float) -> str:
    lay = Layout.regular(la, lt)
    g = deploy.layout_geometry(lay)
    return (f'anchors: regular tetrahedron, edge {la:g} m (circumradius '
            f'{g["anchor_circumradius"]:.3f} m, z_a {g["z_a"]:.3f} m); tags: regular triangle, '
            f'edge {lt:g} m (circumradius {g["tag_circumradius"]:.3f} m, h_1 {g["h_1"]:.3f} m)')


def _jsonable(obj):
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def write_out(path: str, payload: dict, rows, columns) -> None:
    """Write rows as CSV (one line per row) or the whole payload as JSON, by extension."""
    p = Path(path)
    if p.suffix.lower() == '.json':
        p.write_text(json.dumps(_jsonable(payload), indent=2, allow_nan=False) + '\n')
        return
    with p.open('w', newline='') as fh:
        w = csv.DictWriter(fh, fieldnames=columns, extrasaction='ignore')
        w.writeheader()
        for r in rows:
            w.writerow({k: (f'{v:.9g}' if isinstance(v, float) else v) for k, v in r.items()})


# ----------------------------------------------------------------------------- commands
def run_sweep(args, study) -> int:
    """Run the sweep subcommand."""
    factor = FACTOR_NAMES[args.factor]
    values = list(args.values) if args.values else list(DEFAULT_VALUES[factor])
    if factor != 'altitude' and min(values) <= 0.0:
        raise UsageError(f'--values: sizes and distances must be positive (got '
                         f'{min(values):g}); give lengths in metres > 0')
    alts = [values[0]] if factor == 'altitude' else None
    trials = 0 if study.crlb_only else study.trials
    per_point = len(study.poses(args.distance, alts)[0]) * trials
    prog = ProgressReport(per_point * len(values), args.quiet)
    print(f'sweep of {FACTOR_LABEL[factor]}; fixed: d {args.distance:g} m, L_a '
          f'{args.anchor_size:g} m, L_t {args.tag_size:g} m')
    print(f'pose set: {study.describe(alts)}')
    rows, interrupted = [], False
    try:
        for row in deploy.sweep(factor, values, study, args.distance, args.anchor_size,
                                args.tag_size, prog):
            rows.append(row)
            prog.line(f'  {FACTOR_LABEL[factor]} = {row["value"]:g}: done')
    except KeyboardInterrupt:
        interrupted = True
    fits = deploy.sweep_fits(factor, rows)
    # The L_a / L_t columns already show an anchor or tag size factor.
    sized = factor in ('anchor_size', 'tag_size')
    print(format_rows(rows, None if sized else (FACTOR_LABEL[factor], 'value')))
    print('errors: max over the pose set (eq. 4-3) of the Monte Carlo RMSE (eq. 4-1, 4-2) and '
          'of sqrt(trace CRLB); Rem.1/Rem.3: worst-axis approximations')
    if fits:
        print('fits (the linear relations of Remarks 1 and 3):')
        print(format_fits(fits))
    solves = sum(r['poses'] * r['trials'] for r in rows)
    print(f'{len(rows)} of {len(values)} points, {solves} solves in {prog.elapsed:.1f} s')
    payload = {'command': 'sweep', 'factor': factor, 'values': values,
               'fixed': {'distance': args.distance, 'anchor_edge': args.anchor_size,
                         'tag_edge': args.tag_size},
               'study': asdict(study), 'rows': rows, 'fits': fits,
               'interrupted': interrupted, 'elapsed_seconds': prog.elapsed}
    _finish(args, payload, rows, SWEEP_COLUMNS, lambda: plot_sweep(
        args.plot, study, factor, rows, fits, args.distance, args.anchor_size, args.tag_size,
        args.heatmap_altitude))
    if interrupted:
        print(f'{PROG}: interrupted: {len(rows)} of {len(values)} points kept', file=sys.stderr)
        return EXIT_INTERRUPTED
    return 0


def run_plan(args, study) -> int:
    """Run the plan subcommand."""
    if args.min_size >= args.max_size:
        raise UsageError(f'--min-size {args.min_size:g}: must be below --max-size '
                         f'{args.max_size:g}; lower it or raise --max-size')
    prog = ProgressReport(0, args.quiet)
    print(f'plan: d_max {args.d_max:g} m, E_t <= {args.translation_bound:g} m, E_phi <= '
          f'{args.rotation_bound:g} rad; sizes {args.min_size:g}..{args.max_size:g} m step '
          f'{args.size_step:g}')
    print(f'pose set: {study.describe()}')
    result = deploy.PlanResult(math.nan, math.nan, False)
    interrupted = False
    try:
        deploy.plan_layout(args.d_max, args.translation_bound, args.rotation_bound, study,
                           args.min_size, args.max_size, args.size_step, args.step1_tag_size,
                           args.resolution, prog, result)
    except KeyboardInterrupt:
        interrupted = True
    rows = result.anchor_rows + result.tag_rows + result.verification
    for title, part in (('step (i): anchors, L_t fixed', result.anchor_rows),
                        ('step (ii): tags, L_a fixed', result.tag_rows),
                        ('verification (fresh noise)', result.verification)):
        if not study.crlb_only and title.startswith('step'):
            # Every size has its CRLB (in --out); the table shows those the MC evaluated.
            part = [r for r in part if not math.isnan(r['mc_translation_rmse'])]
        if part:
            print(f'{title}, errors at d = {args.d_max:g} m:')
            print(format_rows(part))
    for note in result.notes:
        print(f'note: {note}')
    answer = None
    if result.verification and not interrupted:
        v = result.verification[-1]
        e_t, e_phi = deploy.errors_of(v, study.crlb_only)
        how = 'CRLB' if study.crlb_only else 'Monte Carlo'
        answer = {'anchor_edge': result.anchor_edge, 'tag_edge': result.tag_edge,
                  'anchor_circumradius': v['anchor_circumradius'],
                  'tag_circumradius': v['tag_circumradius'], 'z_a': v['z_a'], 'h_1': v['h_1'],
                  'translation': e_t, 'rotation': e_phi, 'met': result.met, 'verified_by': how}
        print(f'answer: {_regular_text(result.anchor_edge, result.tag_edge)}')
        print(f'  verified ({how}, max over {v["poses"]} poses at d = {args.d_max:g} m): E_t '
              f'{e_t:.4f} m (bound {args.translation_bound:g}), E_phi {e_phi:.4f} rad (bound '
              f'{args.rotation_bound:g}): {"met" if result.met else "NOT met"}')
    print(f'done in {prog.elapsed:.1f} s')
    payload = {'command': 'plan', 'd_max': args.d_max,
               'translation_bound': args.translation_bound,
               'rotation_bound': args.rotation_bound, 'study': asdict(study), 'answer': answer,
               'notes': result.notes, 'rows': rows, 'interrupted': interrupted,
               'elapsed_seconds': prog.elapsed}
    if answer and result.met:
        lay = Layout.regular(result.anchor_edge, result.tag_edge)
        save_layout(lay, args.layout_out, _plan_comment(args, study, answer))
        print(f'layout written to {args.layout_out}')
    _finish(args, payload, rows, PLAN_COLUMNS,
            lambda: answer is not None and plot_plan(
                args.plot, study, result, args.d_max, args.translation_bound,
                args.rotation_bound, args.heatmap_altitude))
    if interrupted:
        print(f'{PROG}: interrupted: {len(rows)} evaluated rows kept', file=sys.stderr)
        return EXIT_INTERRUPTED
    if not result.met:
        print(f'{PROG}: the verifying {answer["verified_by"]} missed a bound; no layout '
              'written; raise --max-size or loosen the bounds', file=sys.stderr)
        return EXIT_UNVERIFIED
    return 0


def _plan_comment(args, study, answer) -> str:
    shape = _regular_text(answer['anchor_edge'], answer['tag_edge'])
    text = (f'Planned by `python -m uwb_relpose.tools.plan plan --d-max {args.d_max:g} '
            f'--translation-bound {args.translation_bound:g} --rotation-bound '
            f'{args.rotation_bound:g}` (paper '
            f'section IV.C) for horizontal distances up to {args.d_max:g} m at sigma '
            f'{study.sigma:g} m. '
            f'{shape[:1].upper()}{shape[1:]}. '
            f'Verified by {answer["verified_by"]}: E_t {answer["translation"]:.4f} m, E_phi '
            f'{answer["rotation"]:.4f} rad (max over the pose set: {study.describe()}). '
            'Anchor positions in the host frame FG (base on its deck, z = 0), tag positions '
            'in the tracked frame FB.')
    return textwrap.fill(text, 97)


def run_bound(args, study) -> int:
    """Run the bound subcommand."""
    if not args.pose and not args.distance:
        raise UsageError('--pose/--distance: give at least one pose (--pose X Y Z [R P Y]) or '
                         'horizontal distance (--distance D)')
    try:
        layout = load_layout(args.layout)
        warnings = layout.check(6)
    except LayoutError as exc:
        hint = '' if 'config/layout.yaml' in str(exc) else '; see config/layout.yaml'
        raise UsageError(f'--layout: {exc}{hint}') from None
    for w in warnings:
        print(f'{PROG}: warning: {w}', file=sys.stderr)
    rows = []
    for k, pose in enumerate(args.pose):
        if len(pose) not in (3, 6):
            raise UsageError(f'--pose {" ".join(f"{v:g}" for v in pose)}: give 3 numbers (X Y '
                             'Z, m) or 6 (X Y Z ROLL PITCH YAW, m and degrees)')
        rpy = list(pose[3:]) or [0.0, 0.0, 0.0]
        rot = Rotation.from_euler('xyz', rpy, degrees=True).as_matrix()
        row = {'label': f'pose {k + 1}', 'roll_deg': rpy[0], 'pitch_deg': rpy[1],
               'yaw_deg': rpy[2]}
        row.update(deploy.bound_pose(layout, pose[:3], rot, study.sigma))
        rows.append(row)
    for d in args.distance:
        row = {'label': f'worst at d={d:g}', 'roll_deg': math.nan, 'pitch_deg': math.nan,
               'yaw_deg': math.nan}
        row.update(deploy.bound_distance(layout, d, study))
        rows.append(row)
    g = deploy.layout_geometry(layout)
    print(f'layout {args.layout}: {layout.m} tags, {layout.n} anchors; z_a {g["z_a"]:.4f} m, '
          f'h_1 {g["h_1"]:.4f} m; circumradius anchors {g["anchor_circumradius"]:.4f} m, tags '
          f'{g["tag_circumradius"]:.4f} m; sigma {study.sigma:g} m')
    if args.distance:
        print(f'pose set for --distance: {study.describe()}')
    cols = [('', 'label'), ('dist', 'distance'), ('CRLB E_t', 'crlb_translation'),
            ('CRLB Ephi', 'crlb_rotation'), ('s_6', 'smallest_singular_value'),
            ('sigma/s_6', 'largest_std'), ('Rem.1', 'approx_translation'),
            ('Rem.3', 'approx_rotation')]
    print(''.join(_cell(h, 14 if k == 'label' else 10) for h, k in cols))
    for r in rows:
        print(''.join(_cell(r[k], 14 if k == 'label' else 10) for _, k in cols))
        if r['unobservable']:
            print(f'  {r["unobservable"]}')
    print('E_t, E_phi: sqrt(trace) of the CRLB position / rotation blocks (m, rad); s_6: '
          'smallest singular value of J (eq. 2-7); Rem.1/3: worst-axis approximations at |t| '
          '(--pose) or d (--distance)')
    payload = {'command': 'bound', 'layout': str(args.layout), 'study': asdict(study),
               'rows': rows}
    _finish(args, payload, rows, BOUND_COLUMNS, lambda: plot_bound(
        args.plot, study, layout, rows, Path(args.layout).name, args.distance,
        args.heatmap_altitude))
    return 0


def _finish(args, payload, rows, columns, plot) -> None:
    if args.out:
        write_out(args.out, payload, rows, columns)
        print(f'results written to {args.out}')
    if args.plot:
        if plot() is not False:
            print(f'plot written to {args.plot}')


# ----------------------------------------------------------------------------- main
def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the planner command line; return the exit status."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:           # --help (0) or a usage error (2, already printed)
        return exc.code if isinstance(exc.code, int) else 0
    try:
        _check_output_paths(args)
        study = study_from_args(args)
        return {'sweep': run_sweep, 'plan': run_plan, 'bound': run_bound}[args.command](
            args, study)
    except (UsageError, deploy.PlanError) as exc:
        print(f'{PROG} {args.command}: error: {exc}', file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:
        print(f'{PROG} {args.command}: error: {exc.filename}: {exc.strerror}', file=sys.stderr)
        return EXIT_USAGE


if __name__ == '__main__':
    sys.exit(main())
