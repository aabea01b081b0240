"""
Recorded sessions as rosbag2 (sqlite3 or MCAP), read and written without ROS.

The topics are the estimator's own: uwb/ranges (sensor_msgs/Range),
uwb/ground_truth (PoseStamped), host/imu and tracked/imu (Imu), uwb/prior
(PoseWithCovarianceStamped), and host/odom and tracked/odom (nav_msgs/Odometry). A bag is
read into the recordings of uwb_relpose.data.recording, so the offline tools treat a bag and
its CSV twin alike (doc/recorded_data.md). Messages keep what the live estimator sees: raw
frame ids, each Range's min_range / max_range / variance, Imu orientations and
accelerations, prior frames and full covariances, odometry poses and covariances; bad values
are left for the Tracker to reject and count as it does live. Stamps are header stamps, in
integer nanoseconds end to end.

Uses the pure-Python `rosbags` package, imported only when a bag is read or written, so the
rest of uwb_relpose (and the nodes) does not need it.
"""

from dataclasses import dataclass, field
import math
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np

from uwb_relpose.data.recording import (ImuRecording, OdometryRecording, PriorRecording,
                                        RangeRecording, RecordingError, RowProblem,
                                        TruthRecording)

# role -> (default topic, message type)
ROLES = {
    'ranges': ('uwb/ranges', 'sensor_msgs/msg/Range'),
    'truth': ('uwb/ground_truth', 'geometry_msgs/msg/PoseStamped'),
    'host_imu': ('host/imu', 'sensor_msgs/msg/Imu'),
    'tracked_imu': ('tracked/imu', 'sensor_msgs/msg/Imu'),
    'prior': ('uwb/prior', 'geometry_msgs/msg/PoseWithCovarianceStamped'),
    'host_odom': ('host/odom', 'nav_msgs/msg/Odometry'),
    'tracked_odom': ('tracked/odom', 'nav_msgs/msg/Odometry'),
}
IMU_ROLES = {'host_imu': 'host', 'tracked_imu': 'tracked'}
ODOM_ROLES = {'host_odom': 'host', 'tracked_odom': 'tracked'}
STORAGES = ('sqlite3', 'mcap')
_NS = 10 ** 9


def require_rosbags():
    """Return (Reader, Writer, StoragePlugin, typestore); one line naming the fix if absent."""
    try:
        # rosbag2's own reader, not AnyReader: that one takes a folder named *.bag for ROS 1.
        from rosbags.rosbag2 import Reader, StoragePlugin, Writer
        from rosbags.typesys import get_typestore, Stores
    except ImportError:
        raise RecordingError('rosbag2 support needs the rosbags package: pip install rosbags') \
            from None
    return Reader, Writer, StoragePlugin, get_typestore(Stores.ROS2_JAZZY)


def parse_topics(items: Optional[Sequence[str]]) -> Dict[str, str]:
    """Parse --topic role=name options into {role: name}; RecordingError on a bad one."""
    out = {}
    for item in items or ():
        role, sep, name = item.partition('=')
        role = role.strip()
        if not sep or not name.strip():
            raise RecordingError(f'--topic {item}: give role=name, e.g. ranges=/robot1/uwb/ranges')
        if role not in ROLES:
            raise RecordingError(f'--topic {item}: unknown role {role!r}; one of '
                                 f'{", ".join(ROLES)}')
        out[role] = name.strip()
    return out


@dataclass
class BagSession:
    """What a bag holds for the offline tools: recordings by role (None when absent)."""

    path: str
    ranges: RangeRecording
    truth: Optional[TruthRecording]
    imu: Optional[ImuRecording]
    prior: Optional[PriorRecording]
    topics: Dict[str, str]                       # role -> topic read
    reordered: int = 0                           # messages whose stamp went backwards (sorted)
    interrupted: bool = False                    # Ctrl-C while reading: the messages so far
    problems: List[RowProblem] = field(default_factory=list)
    # Last, so that positional construction as before still works.
    odometry: Optional[OdometryRecording] = None  # host/odom and tracked/odom


def _norm(topic: str) -> str:
    return topic.strip('/')


def _resolve_topics(path: str, connections, override: Dict[str, str]) -> Dict[str, object]:
    """Return {role: [connections]} for the roles present; RecordingError when unusable."""
    by_topic = {}
    for c in connections:
        by_topic.setdefault(_norm(c.topic), []).append(c)
    have = ', '.join(sorted('/' + t for t in by_topic)) or 'none'
    out = {}
    for role, (default, msgtype) in ROLES.items():
        if role in override:
            name = _norm(override[role])
            if name not in by_topic:
                raise RecordingError(f'--topic {role}={override[role]}: no such topic in {path} '
                                     f'(it has {have})')
        elif default in by_topic:
            name = default
        else:
            # A namespaced robot (/robot1/uwb/ranges): the one topic ending in the name.
            found = [t for t in by_topic if t.endswith('/' + default)]
            if len(found) > 1:
                raise RecordingError(f'{path}: several topics end in {default} '
                                     f'({", ".join("/" + t for t in found)}); choose one with '
                                     f'--topic {role}=NAME')
            if not found:
                continue
            name = found[0]
        conns = by_topic[name]
        wrong = [c.msgtype for c in conns if c.msgtype != msgtype]
        if wrong:
            raise RecordingError(f'{path}: topic /{name} has type {wrong[0]}, {role} needs '
                                 f'{msgtype} (remap with --topic {role}=NAME)')
        out[role] = conns
    if 'ranges' not in out:
        raise RecordingError(f'{path}: no {ROLES["ranges"][0]} topic (it has {have}); name it '
                             'with --topic ranges=NAME')
    return out


def _stamp(header) -> int:
    return int(header.stamp.sec) * _NS + int(header.stamp.nanosec)


def _open_reader(Reader, path: Path):
    if not path.exists():
        raise RecordingError(f'{path}: no such bag (give a rosbag2 folder, .db3 or .mcap file)')
    try:
        return Reader(path)
    except Exception as exc:             # rosbags raises its own error types per storage
        raise RecordingError(f'{path}: not a readable rosbag2 ({exc})') from None


def read_bag(path, topics: Optional[Dict[str, str]] = None, strict: bool = False,
             progress: Optional[Callable[[int, int], None]] = None) -> BagSession:
    """
    Read a rosbag2 folder, .db3 or .mcap file into recordings (see the module docstring).

    topics: role -> topic name overrides (ROLES). A message that cannot be decoded, or a pose
    with a zero quaternion or a NaN on uwb/ground_truth, host/odom or tracked/odom, is a
    problem (skipped; strict: RecordingError). Messages are put in header-stamp order per
    topic (the count of those that were not is `reordered`). progress(done, total) is called
    per message; Ctrl-C stops the reading and returns the messages read so far with
    interrupted set.
    """
    Reader, _, _, typestore = require_rosbags()
    path = Path(path)
    name = str(path)
    reader = _open_reader(Reader, path)
    rows = {role: [] for role in ROLES}
    problems = []
    interrupted = False
    try:
        with reader:
            roles = _resolve_topics(name, reader.connections, topics or {})
            role_of = {c.id: role for role, conns in roles.items() for c in conns}
            conns = [c for cs in roles.values() for c in cs]
            total = sum(c.msgcount for c in conns)
            try:
                for done, (conn, _, raw) in enumerate(reader.messages(connections=conns)):
                    if progress is not None:
                        progress(done, total)
                    role = role_of[conn.id]
                    where = f'{conn.topic} message {len(rows[role]) + 1}'
                    try:
                        msg = typestore.deserialize_cdr(raw, conn.msgtype)
                    except Exception as exc:
                        problem = RowProblem(name, done + 1, f'{where}: cannot be decoded '
                                             f'({exc}); message skipped')
                        if strict:
                            raise RecordingError(f'{problem} (strict mode: bag refused)') \
                                from None
                        problems.append(problem)
                        continue
                    rows[role].append((done + 1, msg))
            except KeyboardInterrupt:
                interrupted = True
    except RecordingError:
        raise
    except Exception as exc:
        raise RecordingError(f'{name}: reading failed ({type(exc).__name__}: {exc})') from None
    used = {role: conns[0].topic for role, conns in roles.items()}
    ranges, n1 = _ranges(name, used['ranges'], rows['ranges'])
    truth, n2 = _truth(name, used.get('truth'), rows['truth'], problems, strict)
    imu, n3 = _imu(name, used, rows)
    prior, n4 = _prior(name, used.get('prior'), rows['prior'])
    odometry, n5 = _odometry(name, used, rows, problems, strict)
    return BagSession(name, ranges, truth, imu, prior, used, n1 + n2 + n3 + n4 + n5,
                      interrupted, problems, odometry)


def _order(stamps: List[int]):
    """Return a stable stamp order and how many items were behind an earlier one."""
    s = np.asarray(stamps, np.int64)
    back = int(np.sum(s[1:] < np.maximum.accumulate(s)[:-1])) if len(s) > 1 else 0
    return np.argsort(s, kind='stable'), back


def _ranges(name: str, topic: str, rows):
    if not rows:
        raise RecordingError(f'{name}: no message on {topic}')
    stamps = [_stamp(m.header) for _, m in rows]
    order, back = _order(stamps)
    rows = [rows[k] for k in order]
    ns = np.array([stamps[k] for k in order], np.int64)
    frame = [m.header.frame_id for _, m in rows]
    split = [f.partition(':') for f in frame]
    raw = np.array([float(m.variance) for _, m in rows])
    good = np.isfinite(raw) & (raw > 0.0)
    sigma = np.where(good, np.sqrt(np.where(good, raw, 1.0)), np.nan)
    # sigma^2, not the raw value: a CSV twin holds sigma, so both give the estimator the same
    # bits (sqrt(v)^2 is v to 1 ulp); bad values stay raw for the estimator to reject.
    var = np.where(good, sigma * sigma, raw)
    rec = RangeRecording(
        f'{name}:{topic}', ns * 1e-9, ns, [s[0] for s in split], [s[2] for s in split],
        np.array([float(m.range) for _, m in rows]), sigma,
        np.array([k for k, _ in rows], int), [], frame,
        np.array([float(m.min_range) for _, m in rows]),
        np.array([float(m.max_range) for _, m in rows]), var)
    return rec, back


def _truth(name: str, topic: Optional[str], rows, problems, strict: bool):
    if topic is None or not rows:
        return None, 0
    stamps = [_stamp(m.header) for _, m in rows]
    order, back = _order(stamps)
    keep, last = [], None
    for k in order:
        number, msg = rows[k]
        p, o = msg.pose.position, msg.pose.orientation
        q = np.array([o.x, o.y, o.z, o.w], float)
        values = np.array([p.x, p.y, p.z, *q])
        why = None
        if not np.all(np.isfinite(values)):
            why = 'a NaN or infinite value'
        elif np.linalg.norm(q) < 1e-6:
            why = 'a zero quaternion'
        elif last is not None and stamps[k] == last:
            why = 'the same stamp as the previous pose'
        if why:
            problem = RowProblem(name, number, f'{topic}: {why}; message skipped')
            if strict:
                raise RecordingError(f'{problem} (strict mode: bag refused)')
            problems.append(problem)
            continue
        last = stamps[k]
        keep.append((number, stamps[k], values[:3], q / np.linalg.norm(q)))
    if not keep:
        return None, back
    ns = np.array([r[1] for r in keep], np.int64)
    return TruthRecording(f'{name}:{topic}', ns * 1e-9, ns, np.array([r[2] for r in keep]),
                          np.array([r[3] for r in keep]), np.array([r[0] for r in keep], int),
                          []), back


def _per_robot(roles: Dict[str, str], rows):
    """
    Return ((stamp, robot, number, msg) of both robots' topics in time order, backward steps).

    A stamp going back is counted within each robot's own topic (the two interleave freely).
    """
    items = [(_stamp(msg.header), robot, number, msg)
             for role, robot in roles.items() for number, msg in rows[role]]
    back = sum(_order([i[0] for i in items if i[1] == r])[1] for r in roles.values())
    items.sort(key=lambda i: (i[0], i[2]))
    return items, back


def _imu(name: str, used: Dict[str, str], rows):
    items, back = _per_robot(IMU_ROLES, rows)
    if not items:
        return None, 0
    orient, accel = [], []
    for _, _, _, m in items:
        o, a = m.orientation, m.linear_acceleration
        # sensor_msgs/Imu: orientation_covariance[0] = -1 means "no orientation estimate".
        has = float(m.orientation_covariance[0]) >= 0.0
        orient.append([o.x, o.y, o.z, o.w] if has else [math.nan] * 4)
        accel.append([a.x, a.y, a.z])
    ns = np.array([i[0] for i in items], np.int64)
    topics = ' and '.join(used[r] for r in IMU_ROLES if r in used)
    return ImuRecording(f'{name}:{topics}', ns, [i[1] for i in items],
                        np.array(orient, float), np.array(accel, float),
                        np.array([i[2] for i in items], int), []), back


def _prior(name: str, topic: Optional[str], rows):
    if topic is None or not rows:
        return None, 0
    stamps = [_stamp(m.header) for _, m in rows]
    order, back = _order(stamps)
    rows = [rows[k] for k in order]
    ns = np.array([stamps[k] for k in order], np.int64)
    pos = [[m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z]
           for _, m in rows]
    quat = [[m.pose.pose.orientation.x, m.pose.pose.orientation.y, m.pose.pose.orientation.z,
             m.pose.pose.orientation.w] for _, m in rows]
    cov = np.array([np.asarray(m.pose.covariance, float).reshape(6, 6) for _, m in rows])
    return PriorRecording(f'{name}:{topic}', ns * 1e-9, ns, np.array(pos, float),
                          np.array(quat, float), cov, [m.header.frame_id for _, m in rows],
                          np.array([k for k, _ in rows], int), []), back


def _odometry(name: str, used: Dict[str, str], rows, problems, strict: bool):
    items, back = _per_robot(ODOM_ROLES, rows)
    if not items:
        return None, 0
    keep = []
    for ns, robot, number, msg in items:
        p, o = msg.pose.pose.position, msg.pose.pose.orientation
        q = np.array([o.x, o.y, o.z, o.w], float)
        values = np.array([p.x, p.y, p.z, *q])
        why = None
        if not np.all(np.isfinite(values)):
            why = 'a NaN or infinite value'
        elif np.linalg.norm(q) < 1e-6:
            why = 'a zero quaternion'
        if why:
            topic = used[f'{robot}_odom']
            problem = RowProblem(name, number, f'{topic}: {why}; message skipped')
            if strict:
                raise RecordingError(f'{problem} (strict mode: bag refused)')
            problems.append(problem)
            continue
        keep.append((ns, robot, values[:3], q / np.linalg.norm(q),
                     np.asarray(msg.pose.covariance, float).reshape(6, 6)))
    if not keep:
        return None, back
    cov = np.array([k[4] for k in keep])
    topics = ' and '.join(used[r] for r in ODOM_ROLES if r in used)
    return OdometryRecording(f'{name}:{topics}', np.array([k[0] for k in keep], np.int64),
                             [k[1] for k in keep], np.array([k[2] for k in keep]),
                             np.array([k[3] for k in keep]),
                             cov if np.any(cov != 0.0) else None, []), back


# ----------------------------------------------------------------------------- writing
TRUTH, IMU, ODOM, PRIOR, RANGE = 0, 1, 2, 3, 4     # at equal stamps: the replay node's order


def write_bag(path, ranges: RangeRecording, truth: Optional[TruthRecording] = None,
              imu: Optional[ImuRecording] = None, prior: Optional[PriorRecording] = None,
              storage: str = 'sqlite3', min_range: float = 0.0, max_range: float = 100.0,
              host_frame: str = 'host', tracked_frame: str = 'tracked',
              odometry: Optional[OdometryRecording] = None) -> int:
    """
    Write the recordings to a new rosbag2 folder as the replay node publishes them.

    Each message's log time is its header stamp; at equal stamps truth, Imu, odometry and
    priors come before the ranges. CSV ranges get Range.min_range / max_range from the
    arguments (the offline tools' defaults) and variance = sigma^2 (0 where blank). Range
    fields are float32 on the wire, so a range is rounded to float32 here as it is live.
    Odometry rows go on host/odom and tracked/odom (nav_msgs/Odometry: header.frame_id
    '<frame>_odom', child_frame_id the robot's frame, the row's pose, its covariance or zeros,
    a zero twist). Return the number of messages written.
    """
    _, Writer, StoragePlugin, ts = require_rosbags()
    if storage not in STORAGES:
        raise RecordingError(f'storage: must be one of {STORAGES}, got {storage!r}')
    path = Path(path)
    if path.exists():
        raise RecordingError(f'{path}: already exists; rosbag2 writes a new folder (remove it '
                             'or choose another name)')
    if not path.resolve().parent.is_dir():
        raise RecordingError(f'{path}: directory {path.parent} does not exist')
    T = ts.types
    Header, Time = T['std_msgs/msg/Header'], T['builtin_interfaces/msg/Time']
    Point, Quat = T['geometry_msgs/msg/Point'], T['geometry_msgs/msg/Quaternion']
    Pose, Vector3 = T['geometry_msgs/msg/Pose'], T['geometry_msgs/msg/Vector3']

    def header(ns: int, frame: str):
        if ns < 0:
            raise RecordingError(f'{path}: a stamp before 0 ({ns} ns) cannot be a ROS time; '
                                 'shift the times of the files')
        sec, nsec = divmod(int(ns), _NS)
        return Header(stamp=Time(sec=sec, nanosec=nsec), frame_id=frame)

    def pose(p, q):
        return Pose(position=Point(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                    orientation=Quat(x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                     w=float(q[3])))

    events = []          # (stamp, kind, row, topic, msgtype, message)
    fids, var = ranges.frame_ids(), ranges.variance()
    lo = np.broadcast_to(min_range if ranges.min_range is None else ranges.min_range,
                         (len(ranges),))
    hi = np.broadcast_to(max_range if ranges.max_range is None else ranges.max_range,
                         (len(ranges),))
    Range = T['sensor_msgs/msg/Range']
    for i in range(len(ranges)):
        ns = int(ranges.stamp_ns[i])
        events.append((ns, RANGE, i, ROLES['ranges'], Range(
            header=header(ns, fids[i]), radiation_type=0, field_of_view=0.0,
            min_range=float(lo[i]), max_range=float(hi[i]), range=float(ranges.range[i]),
            variance=float(var[i]))))
    if truth is not None:
        Stamped = T['geometry_msgs/msg/PoseStamped']
        for i in range(len(truth)):
            ns = int(truth.stamp_ns[i])
            events.append((ns, TRUTH, i, ROLES['truth'], Stamped(
                header=header(ns, host_frame),
                pose=pose(truth.position[i], truth.quaternion[i]))))
    if imu is not None:
        Imu = T['sensor_msgs/msg/Imu']
        for i in range(len(imu)):
            ns = int(imu.stamp_ns[i])
            q = imu.orientation[i]
            has = not np.isnan(q).all()
            oc = np.zeros(9)
            oc[0] = 0.0 if has else -1.0       # -1: no orientation estimate
            avc = np.zeros(9)
            avc[0] = -1.0                      # no angular rate either
            a = imu.acceleration[i]
            robot = imu.frame[i]
            events.append((ns, IMU, i, ROLES[f'{robot}_imu'], Imu(
                header=header(ns, host_frame if robot == 'host' else tracked_frame),
                orientation=Quat(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))
                if has else Quat(x=0.0, y=0.0, z=0.0, w=1.0),
                orientation_covariance=oc,
                angular_velocity=Vector3(x=0.0, y=0.0, z=0.0),
                angular_velocity_covariance=avc,
                linear_acceleration=Vector3(x=float(a[0]), y=float(a[1]), z=float(a[2])),
                linear_acceleration_covariance=np.zeros(9))))
    if prior is not None:
        PWC = T['geometry_msgs/msg/PoseWithCovarianceStamped']
        PoseCov = T['geometry_msgs/msg/PoseWithCovariance']
        for i in range(len(prior)):
            ns = int(prior.stamp_ns[i])
            events.append((ns, PRIOR, i, ROLES['prior'], PWC(
                header=header(ns, prior.frame_id[i] or host_frame),
                pose=PoseCov(pose=pose(prior.position[i], prior.quaternion[i]),
                             covariance=np.asarray(prior.covariance[i], float).reshape(36)))))
    if odometry is not None:
        Odometry = T['nav_msgs/msg/Odometry']
        PoseCov = T['geometry_msgs/msg/PoseWithCovariance']
        TwistCov = T['geometry_msgs/msg/TwistWithCovariance']
        Twist = T['geometry_msgs/msg/Twist']
        for i in range(len(odometry)):
            ns = int(odometry.t_ns[i])
            robot = odometry.frame[i]
            if robot not in ODOM_ROLES.values():
                raise RecordingError(f'{odometry.path}: odometry row {i + 1}: frame {robot!r} '
                                     'is not host or tracked')
            child = host_frame if robot == 'host' else tracked_frame
            cov = np.zeros(36) if odometry.covariance is None else \
                np.asarray(odometry.covariance[i], float).reshape(36)
            events.append((ns, ODOM, i, ROLES[f'{robot}_odom'], Odometry(
                header=header(ns, f'{child}_odom'), child_frame_id=child,
                pose=PoseCov(pose=pose(odometry.position[i], odometry.quaternion[i]),
                             covariance=cov),
                twist=TwistCov(twist=Twist(linear=Vector3(x=0.0, y=0.0, z=0.0),
                                           angular=Vector3(x=0.0, y=0.0, z=0.0)),
                               covariance=np.zeros(36)))))
    events.sort(key=lambda e: (e[0], e[1], e[2]))
    plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        conns = {}
        for ns, _, _, (topic, msgtype), msg in events:
            if topic not in conns:
                conns[topic] = writer.add_connection('/' + topic, msgtype, typestore=ts)
            writer.write(conns[topic], ns, ts.serialize_cdr(msg, msgtype))
    return len(events)


# ----------------------------------------------------------------------------- bag to CSV
CSV_NAMES = {'ranges': 'ranges.csv', 'truth': 'truth.csv', 'imu': 'gravity.csv',
             'prior': 'prior.csv', 'odometry': 'odometry.csv'}


def write_csv(session: BagSession, out_dir, host_frame: str = 'host') -> List[str]:
    """
    Write a bag's recordings as the CSV files of uwb_relpose.data.recording; return notes.

    What a CSV cannot hold is left out and said in a note: ranges with a malformed frame id,
    Imu messages without a usable direction, priors in another frame or with a non-positive
    variance; the off-diagonal prior covariance, the odometry covariance and each message's
    min_range / max_range (the tools' --min-range / --max-range give them) are not kept. An
    Imu becomes its up direction: from the orientation when it has one, else the normalised
    acceleration.
    """
    from uwb_relpose.core import geometry
    from uwb_relpose.data.recording import (write_gravity_csv, write_odometry_csv,
                                            write_prior_csv, write_ranges_csv, write_truth_csv)
    out = Path(out_dir)
    if not out.is_dir():
        raise RecordingError(f'{out}: not a directory (create it first)')
    targets = {k: out / v for k, v in CSV_NAMES.items()}
    recs = {'ranges': session.ranges, 'truth': session.truth, 'imu': session.imu,
            'prior': session.prior, 'odometry': session.odometry}
    clash = [str(p) for k, p in targets.items() if p.exists() and recs[k] is not None]
    if clash:
        raise RecordingError(f'{clash[0]}: already exists; choose an empty --out-dir')
    notes = []
    r = session.ranges
    fids = r.frame_ids()
    ok = np.array([t != '' and a != '' and ':' not in a and f.count(':') == 1
                   for t, a, f in zip(r.tag_id, r.anchor_id, fids)], bool)
    if (~ok).any():
        notes.append(f'{int((~ok).sum())} ranges with a malformed frame_id left out')
    idx = np.flatnonzero(ok)
    sigma = r.sigma[idx]
    write_ranges_csv(targets['ranges'], [int(r.stamp_ns[k]) for k in idx],
                     [r.tag_id[k] for k in idx], [r.anchor_id[k] for k in idx], r.range[idx],
                     sigma=sigma if np.isfinite(sigma).any() else None,
                     comment=f'converted from {session.path} ({r.path})')
    if r.min_range is not None and len(idx):
        lo, hi = np.unique(r.min_range[idx]), np.unique(r.max_range[idx])
        if len(lo) > 1 or len(hi) > 1 or lo[0] != 0.0 or hi[0] != 100.0:
            notes.append(f'the bag\'s Range.min_range {", ".join(f"{v:g}" for v in lo)} and '
                         f'max_range {", ".join(f"{v:g}" for v in hi)} are not in the CSV: '
                         'pass them as --min-range / --max-range (replay_ranges: min_range, '
                         'max_range)')
    if session.truth is not None:
        tr = session.truth
        write_truth_csv(targets['truth'], [int(v) for v in tr.stamp_ns], tr.position,
                        tr.quaternion, comment=f'converted from {tr.path}')
    if session.imu is not None:
        imu = session.imu
        ups, keep = [], []
        for k in range(len(imu)):
            q = imu.orientation[k]
            if not np.isnan(q).all():
                try:
                    up = geometry.quaternion_to_rotation(q)[2, :]
                except ValueError:
                    continue
            else:
                up = imu.acceleration[k]
            n = float(np.linalg.norm(up))
            if np.isfinite(n) and n > 1e-6:
                keep.append(k)
                ups.append(up / n)
        if len(keep) < len(imu):
            notes.append(f'{len(imu) - len(keep)} Imu messages without a usable up direction '
                         'left out')
        if keep:
            write_gravity_csv(targets['imu'], [int(imu.stamp_ns[k]) for k in keep],
                              [imu.frame[k] for k in keep], np.array(ups),
                              comment=f'converted from {imu.path}')
    if session.prior is not None:
        pr = session.prior
        var = pr.variance
        keep = [k for k in range(len(pr)) if pr.frame_id[k] in ('', host_frame)
                and np.all(np.isfinite(var[k])) and np.all(var[k] > 0.0)
                and np.linalg.norm(pr.quaternion[k]) > 1e-6]
        if len(keep) < len(pr):
            notes.append(f'{len(pr) - len(keep)} priors in another frame than {host_frame!r} '
                         'or with a bad variance or quaternion left out')
        off = sum(bool(np.any(pr.covariance[k] - np.diag(var[k]))) for k in keep)
        if off:
            notes.append(f'{off} priors have off-diagonal covariance terms; the CSV keeps '
                         'the diagonal')
        if keep:
            q = pr.quaternion[keep]
            write_prior_csv(targets['prior'], [int(pr.stamp_ns[k]) for k in keep],
                            pr.position[keep], q / np.linalg.norm(q, axis=1, keepdims=True),
                            var[keep], comment=f'converted from {pr.path}')
    if session.odometry is not None:
        od = session.odometry
        if od.covariance is not None:
            notes.append(f'{int(np.sum(np.any(od.covariance != 0.0, axis=(1, 2))))} odometry '
                         'messages have a covariance; the CSV does not keep it')
        write_odometry_csv(targets['odometry'], [int(v) for v in od.t_ns], od.frame,
                           od.position, od.quaternion, comment=f'converted from {od.path}')
    return notes
