"""
Per-link range calibration from a recorded session at known poses.

    python -m uwb_relpose.tools.calibrate --layout LAYOUT.yaml (--ranges R.csv | --bag BAG)
        (--truth T.csv | --pose X Y Z QX QY QZ QW) --out CAL.yaml [--strict]

With --bag the truth may be the bag's uwb/ground_truth topic (--topic truth=NAME).

Each range is compared with the true range at its own time (the truth interpolated there, or a
static surveyed pose); uwb_relpose.tracking.calibration.estimate_calibration gives every link's
bias and sigma. The output is a ROS params file (`/**: ros__parameters:`) for the nodes and for
`uwb_relpose.tools.evaluate --calibration` (format: doc/recorded_data.md).
"""

import argparse
import datetime
from pathlib import Path
import sys
from typing import Optional, Sequence

import numpy as np

from uwb_relpose.core.layout import Layout, LayoutError
from uwb_relpose.data.layout_io import load_layout
from uwb_relpose.data.recording import (constant_truth, interpolate_truth, range_matrix,
                                        RangeRecording, RecordingError, TruthRecording)
from uwb_relpose.tools.cli import OneLineParser, run_main, UsageError
from uwb_relpose.tools.evaluate import (add_input_arguments, check_output_path, EXIT_INTERRUPTED,
                                        read_inputs)
from uwb_relpose.tracking.calibration import (calibration_yaml, estimate_calibration,
                                              layout_fingerprint, LinkCalibration,
                                              MIN_SAMPLES_FOR_SIGMA)

PROG = 'uwb_relpose calibrate'


def calibrate(layout: Layout, ranges: RangeRecording, truth: TruthRecording):
    """
    Return (LinkCalibration, counts dict) from ranges and the truth at each range's time.

    Rows outside the truth's time span and NaN / inf / negative ranges are not used (counted);
    so are, from a bag, ranges outside their message's [min_range, max_range] and frame ids
    of no layout link (the estimator rejects both).
    """
    pos, rot, valid = interpolate_truth(ranges.stamp_ns, truth)
    d, i, j = range_matrix(layout, ranges)
    value = ranges.range
    usable = np.isfinite(value) & (value >= 0.0) & (i >= 0) & (j >= 0)
    if ranges.min_range is not None:
        usable &= (value >= ranges.min_range) & (value <= ranges.max_range)
    ok = valid & usable
    counts = {'rows': len(ranges), 'used': int(ok.sum()),
              'outside_truth': int((~valid).sum()), 'unusable_range': int((valid & ~usable).sum())}
    if not ok.any():
        return None, counts
    return estimate_calibration(layout, d[ok], pos[ok], rot[ok]), counts


def table(layout: Layout, cal: LinkCalibration) -> str:
    """Return the per-link table: samples, bias, its standard error, sigma."""
    lines = [f'{"link":<12}{"samples":>8}{"bias [m]":>11}{"std err [m]":>13}{"sigma [m]":>11}']
    for i, tag in enumerate(layout.tag_ids):
        for j, anchor in enumerate(layout.anchor_ids):
            n = int(cal.samples[i, j])
            se, sg = cal.bias_stderr[i, j], cal.sigma[i, j]
            lines.append(f'{tag + ":" + anchor:<12}{n:>8d}{cal.bias[i, j]:>+11.4f}'
                         + (f'{se:>13.4f}' if np.isfinite(se) else f'{"-":>13}')
                         + (f'{sg:>11.4f}' if np.isfinite(sg) else f'{"-":>11}'))
    return '\n'.join(lines)


def build_parser() -> argparse.ArgumentParser:
    """Return the command-line parser."""
    p = OneLineParser(prog=PROG, description='Estimate per-link range bias and sigma from '
                      'ranges recorded at known poses (format: doc/recorded_data.md).')
    p.add_argument('--layout', required=True, metavar='LAYOUT.yaml', help='layout params file')
    add_input_arguments(p)
    src = p.add_mutually_exclusive_group()
    src.add_argument('--truth', metavar='T.csv', help='ground truth: t,x,y,z,qx,qy,qz,qw '
                     "(with --bag, default: the bag's uwb/ground_truth)")
    src.add_argument('--pose', nargs=7, type=float, metavar=('X', 'Y', 'Z', 'QX', 'QY', 'QZ',
                                                             'QW'),
                     help='static session: the surveyed pose of FB in FG for every range')
    p.add_argument('--out', required=True, metavar='CAL.yaml', help='calibration params file')
    return p


def run(args) -> int:
    """Run the calibration for parsed arguments; return the exit code."""
    check_output_path('--out', args.out)
    layout = load_layout(args.layout)
    if not args.bag and not args.truth and args.pose is None:
        raise UsageError('give --truth T.csv or --pose X Y Z QX QY QZ QW (the true poses)')
    inp = read_inputs(PROG, args, layout, truth=args.pose is None, imu=False, prior=False)
    ranges = inp.ranges
    if args.pose is not None:
        truth = constant_truth(args.pose[:3], args.pose[3:])
        source = 'static pose ' + ' '.join(f'{v:.9g}' for v in args.pose)
    elif inp.truth is None:
        raise UsageError(f'{args.bag}: no uwb/ground_truth messages; give --truth T.csv, '
                         '--pose or --topic truth=NAME')
    else:
        truth, source = inp.truth, inp.truth.path
    cal, counts = calibrate(layout, ranges, truth)
    where = inp.source()
    if cal is None:
        raise UsageError(f"{where}: no range inside the truth's time span with a finite "
                         f'value ({counts["outside_truth"]} outside, {counts["unusable_range"]} '
                         'NaN/inf/negative/unknown link); check that both use the same clock')
    if inp.interrupted:
        print(f'{PROG}: interrupted (Ctrl-C): the figures below cover the messages read so '
              f'far; {args.out} not written')
    print(f'{PROG}: {counts["used"]} of {counts["rows"]} ranges used '
          f'({counts["outside_truth"]} outside the truth\'s time span, '
          f'{counts["unusable_range"]} NaN/inf/negative/out of interval/unknown link, '
          f'{inp.skipped()} bad rows skipped)')
    print(table(layout, cal))
    missing = [f'{layout.tag_ids[i]}:{layout.anchor_ids[j]}'
               for i, j in zip(*np.nonzero(cal.samples == 0))]
    few = [f'{layout.tag_ids[i]}:{layout.anchor_ids[j]}'
           for i, j in zip(*np.nonzero((cal.samples > 0)
                                       & (cal.samples < MIN_SAMPLES_FOR_SIGMA)))]
    if missing:
        print(f'{PROG}: warning: no sample for {", ".join(missing)}: bias 0, sigma not '
              'calibrated (the estimator uses the message variance / range_sigma)',
              file=sys.stderr)
    if few:
        print(f'{PROG}: warning: fewer than {MIN_SAMPLES_FOR_SIGMA} samples for '
              f'{", ".join(few)}: sigma not calibrated', file=sys.stderr)
    if inp.interrupted:
        # A calibration of part of a session must not pass for the whole one.
        return EXIT_INTERRUPTED
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime('%Y-%m-%d %H:%M UTC')
    comment = ('Per-link range calibration made by `python -m uwb_relpose.tools.calibrate` '
               f'on {stamp}\n'
               f'from {where} ({counts["used"]} ranges) and {source};\n'
               f'layout {args.layout} (fingerprint {layout_fingerprint(layout)}: refused by '
               'another layout).\n'
               'link_biases are subtracted from the measured ranges; link_sigmas replace '
               "the radio's\nvariance (0: not calibrated).")
    Path(args.out).write_text(calibration_yaml(layout, cal, comment))
    print(f'wrote {args.out}')
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Parse the command line, run, and map bad input to one line on stderr and exit 2."""
    return run_main(PROG, build_parser, run, (UsageError, LayoutError, RecordingError), argv)


if __name__ == '__main__':
    sys.exit(main())
