"""
Recorded sessions as CSV: ranges, truth, gravity, priors, odometry (pure; see recorded_data.md).

Five plain CSV formats, each with a required header line, `#` comment lines and blank lines
allowed, no quoting (ids contain no commas or colons), times `t` in seconds of any epoch:

    t,tag_id,anchor_id,range[,sigma]    one tag-anchor range (m); blank or 0 sigma: range_sigma
    t,x,y,z,qx,qy,qz,qw                 pose of the tracked frame FB in the host frame FG
    t,frame,gx,gy,gz                    up direction (what an accelerometer at rest reads) in
                                        the `host` or `tracked` robot's own frame
    t,x,y,z,qx,qy,qz,qw,var_x,var_y,var_z,var_rx,var_ry,var_rz
                                        a prior on the pose of FB in FG (uwb/prior): diagonal
                                        variances in m^2 / rad^2, >= 1e9 = that DOF unknown
    t,frame,x,y,z,qx,qy,qz,qw           the `host` or `tracked` robot's own body pose in its
                                        own odometry frame (rotation body -> odom)

A bad row (wrong column count, a value that is not a number, an unknown id, a time before the
previous row's) is skipped and reported as a RowProblem ('R.csv:17: ...'); with strict=True it
raises RecordingError instead. A file without its header, without any valid row, or that cannot
be read raises RecordingError: one line that names the file and the line.

`python -m uwb_relpose.tools.convert` converts a session between these files and a rosbag2.
"""

from dataclasses import dataclass, field
import decimal
import math
from pathlib import Path
from typing import Iterable, List, Optional, Sequence

import numpy as np
from numpy.typing import ArrayLike

from uwb_relpose.core import geometry

RANGES_HEADER = ('t', 'tag_id', 'anchor_id', 'range')
RANGES_HEADER_SIGMA = RANGES_HEADER + ('sigma',)
TRUTH_HEADER = ('t', 'x', 'y', 'z', 'qx', 'qy', 'qz', 'qw')
GRAVITY_HEADER = ('t', 'frame', 'gx', 'gy', 'gz')
GRAVITY_FRAMES = ('host', 'tracked')
PRIOR_HEADER = TRUTH_HEADER + ('var_x', 'var_y', 'var_z', 'var_rx', 'var_ry', 'var_rz')
ODOMETRY_HEADER = ('t', 'frame', 'x', 'y', 'z', 'qx', 'qy', 'qz', 'qw')
ODOMETRY_FRAMES = GRAVITY_FRAMES
UNKNOWN_VARIANCE = 1e9          # a prior variance at least this large: that DOF is unknown
STANDARD_GRAVITY = 9.80665      # m/s^2: an accelerometer at rest reads this, pointing up

_NS = 10 ** 9


class RecordingError(ValueError):
    """A file that cannot be used at all (or a bad row in strict mode): one line."""


@dataclass(frozen=True)
class RowProblem:
    """One skipped row: where it is and what is wrong with it."""

    path: str
    line: int
    message: str

    def __str__(self) -> str:
        """Return 'file:line: message', the compiler-style location editors jump to."""
        return f'{self.path}:{self.line}: {self.message}'


@dataclass
class RangeRecording:
    """Range rows in file order (non-decreasing t)."""

    path: str
    t: np.ndarray               # (K,) float seconds
    stamp_ns: np.ndarray        # (K,) int64 nanoseconds, parsed exactly from the text of t
    tag_id: List[str]
    anchor_id: List[str]
    # The name is the CSV column's and sensor_msgs/Range's, so it shadows the builtin here.
    range: np.ndarray  # noqa: A003  (K,) metres (NaN / inf are kept: the estimator rejects them)
    sigma: np.ndarray           # (K,) metres, NaN where blank or 0 (use range_sigma)
    line: np.ndarray            # (K,) line number of each row in the file
    problems: List[RowProblem] = field(default_factory=list)
    # From a bag, each message's own fields (None from a CSV: the readers' defaults apply).
    frame_id: Optional[List[str]] = None       # raw header.frame_id, malformed ones kept
    min_range: Optional[np.ndarray] = None     # (K,) Range.min_range
    max_range: Optional[np.ndarray] = None     # (K,) Range.max_range
    msg_variance: Optional[np.ndarray] = None  # (K,) Range.variance as sent

    def __len__(self) -> int:
        """Return the number of valid rows."""
        return len(self.t)

    def frame_ids(self) -> List[str]:
        """Return the sensor_msgs/Range frame_id of each row ('<tag_id>:<anchor_id>')."""
        if self.frame_id is not None:
            return list(self.frame_id)
        return [f'{a}:{b}' for a, b in zip(self.tag_id, self.anchor_id)]

    def variance(self) -> np.ndarray:
        """Return sigma^2 per row, 0 where sigma is blank (the Range message convention)."""
        if self.msg_variance is not None:
            return self.msg_variance
        return np.where(np.isfinite(self.sigma), self.sigma ** 2, 0.0)


@dataclass
class TruthRecording:
    """Ground-truth poses of FB in FG (strictly increasing t)."""

    path: str
    t: np.ndarray               # (K,) float seconds
    stamp_ns: np.ndarray        # (K,) int64 nanoseconds
    position: np.ndarray        # (K, 3) metres
    quaternion: np.ndarray      # (K, 4) unit (x, y, z, w)
    line: np.ndarray
    problems: List[RowProblem] = field(default_factory=list)
    static: bool = False        # one pose valid at every time (constant_truth)

    def __len__(self) -> int:
        """Return the number of valid rows."""
        return len(self.t)

    @property
    def rotation(self) -> np.ndarray:
        """Return the rotations FB -> FG (K, 3, 3)."""
        return geometry.quaternion_to_rotation(self.quaternion)


@dataclass
class GravityRecording:
    """Measured up directions of the host and tracked robots (non-decreasing t)."""

    path: str
    t: np.ndarray               # (K,) float seconds
    stamp_ns: np.ndarray        # (K,) int64 nanoseconds
    frame: List[str]            # 'host' or 'tracked' per row
    up: np.ndarray              # (K, 3) unit vectors in that robot's frame
    line: np.ndarray
    problems: List[RowProblem] = field(default_factory=list)

    def __len__(self) -> int:
        """Return the number of valid rows."""
        return len(self.t)


@dataclass
class ImuRecording:
    """
    sensor_msgs/Imu inputs of the host and tracked robots as the estimator takes them.

    orientation is NaN on the rows without one (orientation_covariance[0] < 0 on the wire);
    nothing is validated here: the Tracker rejects and counts bad values as it does live.
    """

    path: str
    stamp_ns: np.ndarray        # (K,) int64 nanoseconds
    frame: List[str]            # 'host' or 'tracked' per row
    orientation: np.ndarray     # (K, 4) (x, y, z, w), NaN rows: no orientation
    acceleration: np.ndarray    # (K, 3) linear_acceleration (m/s^2)
    line: np.ndarray            # (K,) row or message number
    problems: List[RowProblem] = field(default_factory=list)

    def __len__(self) -> int:
        """Return the number of rows."""
        return len(self.stamp_ns)

    @property
    def t(self) -> np.ndarray:
        """Return the stamps in float seconds."""
        return self.stamp_ns * 1e-9


@dataclass
class PriorRecording:
    """Priors on the pose of FB in FG (uwb/prior), in time order."""

    path: str
    t: np.ndarray               # (K,) float seconds
    stamp_ns: np.ndarray        # (K,) int64 nanoseconds
    position: np.ndarray        # (K, 3) metres
    quaternion: np.ndarray      # (K, 4) (x, y, z, w); from a bag as sent (not normalised)
    covariance: np.ndarray      # (K, 6, 6) wire ordering x, y, z, rot_x, rot_y, rot_z
    frame_id: List[str]         # header.frame_id ('' from a CSV: the host frame)
    line: np.ndarray
    problems: List[RowProblem] = field(default_factory=list)

    def __len__(self) -> int:
        """Return the number of valid rows."""
        return len(self.t)

    @property
    def variance(self) -> np.ndarray:
        """Return the diagonal variances (K, 6)."""
        return np.diagonal(self.covariance, axis1=-2, axis2=-1)


@dataclass
class OdometryRecording:
    """
    Both robots' odometry (nav_msgs/Odometry): each robot's pose in its own odometry frame.

    Row k is the body pose of the `frame[k]` robot ('host' or 'tracked') in that robot's own
    odometry frame: position in metres and the rotation body -> odom. Rows are in time order
    per robot (t never decreases within one robot's rows; the two robots' rows may interleave).
    """

    path: str
    t_ns: np.ndarray            # (N,) int64 nanoseconds, parsed exactly from the text of t
    frame: List[str]            # 'host' or 'tracked' per row
    position: np.ndarray        # (N, 3) metres, in that robot's odometry frame
    quaternion: np.ndarray      # (N, 4) unit (x, y, z, w), body -> odom
    # (N, 6, 6) pose covariance as sent (row-major nav_msgs order x, y, z, rot_x, rot_y,
    # rot_z); None when none was given (a CSV, or a bag whose covariances are all zero).
    covariance: Optional[np.ndarray]
    problems: List[RowProblem] = field(default_factory=list)

    def __len__(self) -> int:
        """Return the number of valid rows."""
        return len(self.t_ns)

    @property
    def stamp_ns(self) -> np.ndarray:
        """Return the stamps in int64 nanoseconds (t_ns, by the other recordings' name)."""
        return self.t_ns

    @property
    def t(self) -> np.ndarray:
        """Return the stamps in float seconds."""
        return self.t_ns * 1e-9

    @property
    def rotation(self) -> np.ndarray:
        """Return the rotations body -> odom (N, 3, 3)."""
        return geometry.quaternion_to_rotation(self.quaternion)


class _BadRow(Exception):
    """Raised inside a row parser; the reader turns it into a RowProblem."""


# ----------------------------------------------------------------------------- parsing
def _parse_time(text: str):
    """Return (float seconds, int nanoseconds) of a time field, exact to the nanosecond."""
    try:
        value = decimal.Decimal(text)
    except decimal.InvalidOperation:
        raise _BadRow(f't: {text!r} is not a number') from None
    if not value.is_finite():
        raise _BadRow(f't: {text!r} is not a finite time')
    # Decimal, not float: 1712345678.123456789 as a float is off by ~100 ns, so a recorded
    # stamp would not reach the estimator unchanged.
    ns = int((value * _NS).to_integral_value(decimal.ROUND_HALF_EVEN))
    return float(value), ns


def _parse_float(name: str, text: str, finite: bool = True) -> float:
    try:
        value = float(text)
    except ValueError:
        raise _BadRow(f'{name}: {text!r} is not a number') from None
    if finite and not math.isfinite(value):
        raise _BadRow(f'{name}: {text!r} is not a finite number')
    return value


def _check_id(name: str, text: str, known: Optional[Sequence[str]]) -> str:
    if not text or ':' in text or any(c.isspace() for c in text):
        raise _BadRow(f'{name}: {text!r} is not a valid id (non-empty, no spaces or colons)')
    if known is not None and text not in known:
        raise _BadRow(f'{name}: unknown id {text!r} (the layout has {", ".join(known)})')
    return text


def _lines(path: Path):
    """Yield (line number, stripped text) of the non-blank, non-comment lines."""
    try:
        text = path.read_text(encoding='utf-8-sig')   # -sig: a spreadsheet's BOM is harmless
    except OSError as exc:
        raise RecordingError(f'{path}: cannot read ({exc.strerror})') from None
    except UnicodeDecodeError:
        raise RecordingError(f'{path}: not a UTF-8 text file') from None
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if line and not line.startswith('#'):
            yield number, line


def _read(path, headers: Iterable[tuple], parse_row, strict: bool):
    """Parse a CSV: check the header, parse each row, collect problems; return rows, etc."""
    path = Path(path)
    name = str(path)
    headers = list(headers)
    want = ' or '.join(','.join(h) for h in headers)
    lines = _lines(path)
    first = next(lines, None)
    if first is None:
        raise RecordingError(f'{name}:1: empty file; the first line must be the header {want}')
    number, text = first
    header = tuple(c.strip().lower() for c in text.split(','))
    if header not in headers:
        what = 'missing header' if _looks_numeric(header[0]) else f'wrong header {text!r}'
        raise RecordingError(f'{name}:{number}: {what}; the first line must be {want}')
    rows, problems = [], []
    for number, text in lines:
        cells = [c.strip() for c in text.split(',')]
        try:
            if len(cells) != len(header):
                raise _BadRow(f'{len(cells)} columns, the header {",".join(header)} has '
                              f'{len(header)}')
            rows.append((number,) + parse_row(cells, rows))
        except _BadRow as exc:
            problem = RowProblem(name, number, f'{exc}; row skipped')
            if strict:
                raise RecordingError(f'{name}:{number}: {exc} (strict mode: file refused)') \
                    from None
            problems.append(problem)
    if not rows:
        raise RecordingError(f'{name}: no valid row after the header ({len(problems)} bad; '
                             f'first: {problems[0].message})' if problems else
                             f'{name}: no data row after the header')
    return header, rows, problems


def _looks_numeric(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _not_backwards(t_ns: int, rows, strict_increase: bool) -> None:
    if rows:
        last = rows[-1][2]
        if t_ns < last or (strict_increase and t_ns == last):
            word = 'not after' if strict_increase else 'before'
            raise _BadRow(f"t: {_format_ns(t_ns)} is {word} the previous row's "
                          f'{_format_ns(last)} (time going backwards; sort the file by t)')


def read_ranges_csv(path, tag_ids: Optional[Sequence[str]] = None,
                    anchor_ids: Optional[Sequence[str]] = None,
                    strict: bool = False) -> RangeRecording:
    """Read a ranges CSV; ids outside tag_ids / anchor_ids (when given) are bad rows."""
    tags = None if tag_ids is None else list(tag_ids)
    anchors = None if anchor_ids is None else list(anchor_ids)

    def parse(cells, rows):
        t, ns = _parse_time(cells[0])
        tag = _check_id('tag_id', cells[1], tags)
        anchor = _check_id('anchor_id', cells[2], anchors)
        # NaN / inf ranges are a radio's 'no measurement': kept, so that the estimator rejects
        # and counts them (nan_range, inf_range) exactly as it does live.
        value = _parse_float('range', cells[3], finite=False)
        sigma = math.nan
        if len(cells) == 5 and cells[4]:
            sigma = _parse_float('sigma', cells[4])
            if sigma < 0.0:
                raise _BadRow(f'sigma: {cells[4]!r} is negative')
            sigma = sigma if sigma > 0.0 else math.nan
        _not_backwards(ns, rows, strict_increase=False)
        return t, ns, tag, anchor, value, sigma

    _, rows, problems = _read(path, (RANGES_HEADER, RANGES_HEADER_SIGMA), parse, strict)
    cols = list(zip(*rows))
    return RangeRecording(str(path), np.array(cols[1], float), np.array(cols[2], np.int64),
                          list(cols[3]), list(cols[4]), np.array(cols[5], float),
                          np.array(cols[6], float), np.array(cols[0], int), problems)


def read_truth_csv(path, strict: bool = False) -> TruthRecording:
    """Read a ground-truth CSV (quaternions are normalised; a zero quaternion is a bad row)."""
    def parse(cells, rows):
        t, ns = _parse_time(cells[0])
        values = [_parse_float(n, c) for n, c in zip(TRUTH_HEADER[1:], cells[1:])]
        q = np.array(values[3:])
        norm = float(np.linalg.norm(q))
        if norm < 1e-6:
            raise _BadRow('qx,qy,qz,qw: zero quaternion; give a unit (x, y, z, w)')
        _not_backwards(ns, rows, strict_increase=True)
        return t, ns, values[:3], q / norm

    _, rows, problems = _read(path, (TRUTH_HEADER,), parse, strict)
    cols = list(zip(*rows))
    return TruthRecording(str(path), np.array(cols[1], float), np.array(cols[2], np.int64),
                          np.array(cols[3], float).reshape(-1, 3),
                          np.array(cols[4], float).reshape(-1, 4), np.array(cols[0], int),
                          problems)


def read_gravity_csv(path, strict: bool = False) -> GravityRecording:
    """Read a gravity (up direction) CSV; the vectors are normalised (only directions count)."""
    def parse(cells, rows):
        t, ns = _parse_time(cells[0])
        frame = cells[1].lower()
        if frame not in GRAVITY_FRAMES:
            raise _BadRow(f'frame: {cells[1]!r} is not one of {", ".join(GRAVITY_FRAMES)}')
        g = np.array([_parse_float(n, c) for n, c in zip(GRAVITY_HEADER[2:], cells[2:])])
        norm = float(np.linalg.norm(g))
        if norm < 1e-6:
            raise _BadRow('gx,gy,gz: zero vector; give the up direction')
        _not_backwards(ns, rows, strict_increase=False)
        return t, ns, frame, g / norm

    _, rows, problems = _read(path, (GRAVITY_HEADER,), parse, strict)
    cols = list(zip(*rows))
    return GravityRecording(str(path), np.array(cols[1], float), np.array(cols[2], np.int64),
                            list(cols[3]), np.array(cols[4], float).reshape(-1, 3),
                            np.array(cols[0], int), problems)


def read_prior_csv(path, strict: bool = False) -> PriorRecording:
    """
    Read a prior CSV: a pose of FB in FG and its diagonal covariance per row.

    Variances are m^2 / rad^2 in wire order; one >= UNKNOWN_VARIANCE leaves that DOF free. A
    zero quaternion or a variance that is not a positive number is a bad row.
    """
    def parse(cells, rows):
        t, ns = _parse_time(cells[0])
        values = [_parse_float(n, c) for n, c in zip(PRIOR_HEADER[1:], cells[1:])]
        q = np.array(values[3:7])
        norm = float(np.linalg.norm(q))
        if norm < 1e-6:
            raise _BadRow('qx,qy,qz,qw: zero quaternion; give a unit (x, y, z, w)')
        for name, v in zip(PRIOR_HEADER[8:], values[7:]):
            if v <= 0.0:
                raise _BadRow(f'{name}: {v!r} is not a positive variance (give '
                              f'{UNKNOWN_VARIANCE:g} or more for an unknown DOF)')
        _not_backwards(ns, rows, strict_increase=False)
        return t, ns, values[:3], q / norm, values[7:]

    _, rows, problems = _read(path, (PRIOR_HEADER,), parse, strict)
    cols = list(zip(*rows))
    var = np.array(cols[5], float).reshape(-1, 6)
    return PriorRecording(str(path), np.array(cols[1], float), np.array(cols[2], np.int64),
                          np.array(cols[3], float).reshape(-1, 3),
                          np.array(cols[4], float).reshape(-1, 4),
                          var[:, :, None] * np.eye(6), [''] * len(var), np.array(cols[0], int),
                          problems)


def read_odometry_csv(path, strict: bool = False) -> OdometryRecording:
    """
    Read an odometry CSV: each robot's body pose in its own odometry frame per row.

    Quaternions are normalised (a zero quaternion is a bad row); frame must be host or
    tracked; t never decreases within one robot's rows. The CSV has no covariance (None).
    """
    last = {}                   # robot -> stamp of its previous valid row

    def parse(cells, rows):
        t, ns = _parse_time(cells[0])
        frame = cells[1].lower()
        if frame not in ODOMETRY_FRAMES:
            raise _BadRow(f'frame: {cells[1]!r} is not one of {", ".join(ODOMETRY_FRAMES)}')
        values = [_parse_float(n, c) for n, c in zip(ODOMETRY_HEADER[2:], cells[2:])]
        q = np.array(values[3:])
        norm = float(np.linalg.norm(q))
        if norm < 1e-6:
            raise _BadRow('qx,qy,qz,qw: zero quaternion; give a unit (x, y, z, w)')
        if frame in last and ns < last[frame]:
            raise _BadRow(f"t: {_format_ns(ns)} is before the previous {frame} row's "
                          f'{_format_ns(last[frame])} (time going backwards; sort the file by '
                          't)')
        last[frame] = ns
        return t, ns, frame, values[:3], q / norm

    _, rows, problems = _read(path, (ODOMETRY_HEADER,), parse, strict)
    cols = list(zip(*rows))
    return OdometryRecording(str(path), np.array(cols[2], np.int64), list(cols[3]),
                             np.array(cols[4], float).reshape(-1, 3),
                             np.array(cols[5], float).reshape(-1, 4), None, problems)


def gravity_as_imu(gravity: GravityRecording) -> ImuRecording:
    """Return gravity rows as the Imu messages replay_ranges publishes: 9.80665 * up."""
    k = len(gravity)
    return ImuRecording(gravity.path, gravity.stamp_ns, list(gravity.frame),
                        np.full((k, 4), np.nan), STANDARD_GRAVITY * gravity.up, gravity.line,
                        list(gravity.problems))


# ----------------------------------------------------------------------------- writing
def _format_ns(ns: int) -> str:
    """Return integer nanoseconds as exact decimal seconds."""
    sign = '-' if ns < 0 else ''
    sec, frac = divmod(abs(int(ns)), _NS)
    return f'{sign}{sec}.{frac:09d}'


def format_time(t) -> str:
    """Return a time for a CSV: exact ns for an int (nanoseconds), shortest repr for a float."""
    if isinstance(t, (int, np.integer)):
        return _format_ns(int(t))
    return repr(float(t))


def _number(v: float) -> str:
    # repr is the shortest text that reads back as the same float: a written file replays
    # bit-identically.
    return repr(float(v))


def write_ranges_csv(path, t, tag_ids: Sequence[str], anchor_ids: Sequence[str], ranges,
                     sigma: Optional[ArrayLike] = None, comment: str = '') -> None:
    """Write range rows; t: float seconds or int nanoseconds per row; sigma NaN/None: blank."""
    n = len(tag_ids)
    ranges = np.asarray(ranges, float).reshape(n)
    sig = None if sigma is None else np.broadcast_to(np.asarray(sigma, float), (n,))
    out = [f'# {c}\n' for c in comment.splitlines()]
    out.append(','.join(RANGES_HEADER if sig is None else RANGES_HEADER_SIGMA) + '\n')
    for k in range(n):
        row = [format_time(t[k]), str(tag_ids[k]), str(anchor_ids[k]), _number(ranges[k])]
        if sig is not None:
            row.append(_number(sig[k]) if np.isfinite(sig[k]) else '')
        out.append(','.join(row) + '\n')
    Path(path).write_text(''.join(out))


def write_truth_csv(path, t, positions, quaternions, comment: str = '') -> None:
    """Write ground-truth rows: t (seconds or int ns), positions (K, 3), quaternions (K, 4)."""
    pos = np.asarray(positions, float).reshape(-1, 3)
    quat = np.asarray(quaternions, float).reshape(-1, 4)
    out = [f'# {c}\n' for c in comment.splitlines()]
    out.append(','.join(TRUTH_HEADER) + '\n')
    for k in range(len(pos)):
        out.append(','.join([format_time(t[k])] + [_number(v) for v in pos[k]]
                            + [_number(v) for v in quat[k]]) + '\n')
    Path(path).write_text(''.join(out))


def write_gravity_csv(path, t, frames: Sequence[str], up, comment: str = '') -> None:
    """Write gravity rows: t, frame ('host' / 'tracked') and the up vector (K, 3) per row."""
    up = np.asarray(up, float).reshape(-1, 3)
    out = [f'# {c}\n' for c in comment.splitlines()]
    out.append(','.join(GRAVITY_HEADER) + '\n')
    for k in range(len(up)):
        out.append(','.join([format_time(t[k]), frames[k]] + [_number(v) for v in up[k]])
                   + '\n')
    Path(path).write_text(''.join(out))


def write_prior_csv(path, t, positions, quaternions, variances, comment: str = '') -> None:
    """Write prior rows: t, positions (K, 3), quaternions (K, 4), variances (K, 6)."""
    pos = np.asarray(positions, float).reshape(-1, 3)
    quat = np.asarray(quaternions, float).reshape(-1, 4)
    var = np.asarray(variances, float).reshape(-1, 6)
    out = [f'# {c}\n' for c in comment.splitlines()]
    out.append(','.join(PRIOR_HEADER) + '\n')
    for k in range(len(pos)):
        out.append(','.join([format_time(t[k])] + [_number(v) for v in pos[k]]
                            + [_number(v) for v in quat[k]] + [_number(v) for v in var[k]])
                   + '\n')
    Path(path).write_text(''.join(out))


def write_odometry_csv(path, t, frames: Sequence[str], positions, quaternions,
                       comment: str = '') -> None:
    """Write odometry rows: t, frame ('host' / 'tracked'), positions (K, 3), quaternions (K, 4)."""
    pos = np.asarray(positions, float).reshape(-1, 3)
    quat = np.asarray(quaternions, float).reshape(-1, 4)
    out = [f'# {c}\n' for c in comment.splitlines()]
    out.append(','.join(ODOMETRY_HEADER) + '\n')
    for k in range(len(pos)):
        out.append(','.join([format_time(t[k]), frames[k]] + [_number(v) for v in pos[k]]
                            + [_number(v) for v in quat[k]]) + '\n')
    Path(path).write_text(''.join(out))


# ----------------------------------------------------------------------------- truth
def constant_truth(position, quaternion, path: str = '--pose') -> TruthRecording:
    """Return a truth that holds one pose at every time (a static, surveyed session)."""
    q = np.asarray(quaternion, float).reshape(4)
    norm = float(np.linalg.norm(q))
    if not np.isfinite(norm) or norm < 1e-6:
        raise RecordingError(f'{path}: the quaternion must be finite and non-zero')
    pos = np.asarray(position, float).reshape(1, 3)
    if not np.all(np.isfinite(pos)):
        raise RecordingError(f'{path}: the position must be finite')
    return TruthRecording(path, np.zeros(1), np.zeros(1, np.int64), pos, (q / norm)[None],
                          np.zeros(1, int), static=True)


def interpolate_truth(times, truth: TruthRecording):
    """
    Return (positions (K, 3), rotations (K, 3, 3), valid (K,)) of the truth at times.

    times: float seconds, or integer nanoseconds (compared exactly with the truth's stamps, so
    a pose stamped at the last truth row is inside the span; float seconds may miss it by an
    ulp). Linear in position, geodesic (constant angular rate) in rotation between the two
    truth rows around each time. Times outside the truth's span are not valid (NaN pose):
    extrapolating a motion is a guess, not a ground truth. A constant_truth() is valid always.
    """
    times = np.asarray(times).reshape(-1)
    rots = truth.rotation
    k = len(times)
    if truth.static:
        return np.repeat(truth.position, k, 0), np.repeat(rots, k, 0), np.ones(k, bool)
    if np.issubdtype(times.dtype, np.integer):
        # Differences of int64 nanoseconds are exact; only the ratio is rounded.
        tt = truth.stamp_ns
        base = int(tt[0])
        x, tx = (times - base).astype(float), (tt - base).astype(float)
        valid = (times >= tt[0]) & (times <= tt[-1])
    else:
        x, tx = times.astype(float), truth.t
        valid = (x >= tx[0]) & (x <= tx[-1])
    if len(tx) == 1:
        pos, rot = np.repeat(truth.position, k, 0), np.repeat(rots, k, 0)
    else:
        k1 = np.clip(np.searchsorted(tx, x, side='right'), 1, len(tx) - 1)
        k0 = k1 - 1
        a = np.clip((x - tx[k0]) / (tx[k1] - tx[k0]), 0.0, 1.0)
        pos = truth.position[k0] + a[:, None] * (truth.position[k1] - truth.position[k0])
        r0 = rots[k0]
        rel = geometry.so3_log(rots[k1] @ np.swapaxes(r0, -1, -2))
        rot = geometry.so3_exp(a[:, None] * rel) @ r0
    pos = np.where(valid[:, None], pos, np.nan)
    rot = np.where(valid[:, None, None], rot, np.nan)
    return pos, rot, valid


def range_matrix(layout, recording: RangeRecording):
    """
    Return per-row (K, m, n) ranges, NaN but for the row's own pair, and the pair indices.

    Rows with an id outside the layout get index -1 and an all-NaN matrix.
    """
    i = np.array([layout.tag_index(x) for x in recording.tag_id], int)
    j = np.array([layout.anchor_index(x) for x in recording.anchor_id], int)
    out = np.full((len(recording), layout.m, layout.n), np.nan)
    ok = (i >= 0) & (j >= 0)
    rows = np.flatnonzero(ok)
    out[rows, i[ok], j[ok]] = recording.range[ok]
    return out, i, j


def report_problems(problems: Sequence[RowProblem], stream, limit: int = 10) -> None:
    """Print the first `limit` problems of a file as warnings, then how many more there are."""
    for p in problems[:limit]:
        print(f'warning: {p}', file=stream)
    if len(problems) > limit:
        print(f'warning: {problems[0].path}: {len(problems) - limit} more bad rows skipped',
              file=stream)


def event_order(*stamps) -> tuple:
    """
    Return (stream, row, stamp) arrays that visit the rows of several streams in time order.

    stamps: one int64 ns array per stream. At equal stamps the earlier stream comes first
    (the replay node publishes truth and gravity before the ranges of the same instant) and
    within a stream the file order is kept.
    """
    t = np.concatenate([np.asarray(s, np.int64) for s in stamps])
    stream = np.concatenate([np.full(len(s), k) for k, s in enumerate(stamps)])
    row = np.concatenate([np.arange(len(s)) for s in stamps])
    order = np.lexsort((row, stream, t))
    return stream[order], row[order], t[order]
