"""
Convert a recorded session between CSV files and a rosbag2 (formats: doc/recorded_data.md).

    python -m uwb_relpose.tools.convert to-bag --ranges R.csv [--truth T.csv] [--imu G.csv]
        [--prior P.csv] [--odom O.csv] --out BAG [--storage sqlite3|mcap]
    python -m uwb_relpose.tools.convert to-csv --bag BAG --out-dir DIR [--topic ROLE=NAME]

Needs the rosbags package (imported only by uwb_relpose.data.bag, only when a bag is touched).
"""

import sys
from typing import Optional, Sequence

from uwb_relpose.data.bag import (CSV_NAMES, parse_topics, read_bag, require_rosbags, STORAGES,
                                  write_bag, write_csv)
from uwb_relpose.data.recording import (gravity_as_imu, read_gravity_csv, read_odometry_csv,
                                        read_prior_csv, read_ranges_csv, read_truth_csv,
                                        RecordingError, report_problems)
from uwb_relpose.tools.cli import nonnegative, OneLineParser, positive, run_main

PROG = 'uwb_relpose convert'


def build_parser():
    """Return the converter's command-line parser (to-bag, to-csv)."""
    p = OneLineParser(prog=PROG, description='Convert a recorded session between CSV files '
                      'and a rosbag2 (format: doc/recorded_data.md).')
    sub = p.add_subparsers(dest='command', required=True, metavar='{to-bag,to-csv}')
    b = sub.add_parser('to-bag', help='CSV files to a new rosbag2 folder')
    b.add_argument('--ranges', required=True, metavar='R.csv')
    b.add_argument('--truth', metavar='T.csv')
    b.add_argument('--imu', metavar='G.csv', help='gravity CSV: Imu without orientation')
    b.add_argument('--prior', metavar='P.csv')
    b.add_argument('--odom', metavar='O.csv',
                   help='odometry CSV: nav_msgs/Odometry on host/odom and tracked/odom')
    b.add_argument('--out', required=True, metavar='BAG', help='new rosbag2 folder')
    b.add_argument('--storage', choices=STORAGES, default='sqlite3')
    b.add_argument('--min-range', type=nonnegative, default=0.0, metavar='M',
                   help='Range.min_range of every message (default 0, as evaluate assumes)')
    b.add_argument('--max-range', type=positive, default=100.0, metavar='M',
                   help='Range.max_range of every message (default 100)')
    b.add_argument('--host-frame', default='host')
    b.add_argument('--tracked-frame', default='tracked')
    b.add_argument('--strict', action='store_true', help='refuse a file with a bad row')
    c = sub.add_parser('to-csv', help='a rosbag2 to CSV files in a directory')
    c.add_argument('--bag', required=True, metavar='BAG')
    c.add_argument('--out-dir', required=True, metavar='DIR',
                   help=f'writes {", ".join(CSV_NAMES.values())} (those the bag has)')
    c.add_argument('--topic', action='append', default=[], metavar='ROLE=NAME')
    c.add_argument('--host-frame', default='host', help='frame of the priors kept')
    c.add_argument('--strict', action='store_true', help='refuse a bag with a bad message')
    return p


def run(args) -> int:
    """Run a conversion for parsed arguments; return the exit code."""
    if args.command == 'to-bag':
        if args.max_range <= args.min_range:
            raise RecordingError('--max-range: must exceed --min-range')
        require_rosbags()                  # the one-line install hint before reading any file
        recs = []
        for reader, name in ((read_ranges_csv, args.ranges), (read_truth_csv, args.truth),
                             (read_gravity_csv, args.imu), (read_prior_csv, args.prior),
                             (read_odometry_csv, args.odom)):
            rec = reader(name, strict=args.strict) if name else None
            if rec is not None:
                report_problems(rec.problems, sys.stderr)
            recs.append(rec)
        ranges, truth, gravity, prior, odometry = recs
        n = write_bag(args.out, ranges, truth, gravity_as_imu(gravity) if gravity else None,
                      prior, args.storage, args.min_range, args.max_range, args.host_frame,
                      args.tracked_frame, odometry)
        print(f'wrote {args.out} ({args.storage}): {n} messages')
        return 0
    session = read_bag(args.bag, parse_topics(args.topic), args.strict)
    report_problems(session.problems, sys.stderr)
    for note in write_csv(session, args.out_dir, args.host_frame):
        print(f'{PROG}: note: {note}', file=sys.stderr)
    made = [f'{CSV_NAMES[k]} ({len(r)} rows from {r.path})' for k, r in
            (('ranges', session.ranges), ('truth', session.truth), ('imu', session.imu),
             ('prior', session.prior), ('odometry', session.odometry)) if r is not None]
    print(f'wrote in {args.out_dir}: ' + '; '.join(made))
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Parse the command line, convert, and map bad input to one line on stderr and exit 2."""
    return run_main(PROG, build_parser, run, (RecordingError,), argv)


if __name__ == '__main__':
    sys.exit(main())
