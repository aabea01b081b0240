"""
Benchmark the installed estimator under faults, beside sim_ranges' clean 10 Hz stream.

Run inside a built and sourced environment (the install whose setup.bash is sourced is used;
--install names another):

    python benchmark/bench_faults.py                  # every family: about 20 min on 2 cores
    python benchmark/bench_faults.py --quick          # 8 s windows, fewer messages: ~15 min
    python benchmark/bench_faults.py --only nan,imu   # some families (see --list)
    python benchmark/bench_faults.py --odometry       # every run with both odometries on

Both include one cold start (a fresh numba cache: 1.5-4 minutes of compiling on a 2-core
machine). The read-only install of family 11 needs `unshare -m` and `mount` (root); without
them that part is skipped with the reason.

Every family starts the installed sim_ranges (config/layout.yaml + config/sim_ranges.yaml) and
the installed estimator (config/layout.yaml + config/estimator.yaml + config/sim_estimator.yaml)
in fresh processes, waits for the first pose and a short warm-up, then measures a window during
which a fault-injector node in this process publishes the family's faults. Each pose received
in the window is scored against sim_ranges' uwb/ground_truth interpolated at the pose's stamp:
e = [position error, log(R_est R_true^T)] (the left, host-frame error of doc/design.md) and the
Mahalanobis distance sqrt(e^T P^-1 e) in the pose's published covariance P; a pose beyond the
3-sigma equivalent has e^T P^-1 e > 20.06 (chi-square(6) at 0.9973). Poses/s are set beside a
clean run of the same length measured in the same invocation, and the estimator's /diagnostics
counters (rejections by reason, skipped epochs, gated and excluded ranges, clock resets,
exceptions caught in callbacks) are read before and after the window.

Families (--only takes the names or the numbers):

  1 nan          NaN ranges on valid pairs (stamp now) at 120/s, and at 500/s
  2 fuzz         >= 12,000 mixed hostile ranges at 500/s, each one fault of the Range contract
  3 stamp0_cycle a copy of one pair's range stamped 0, every 0.1 s
  4 stamp_once   one copy stamped 0, and separately one stamped 5 s stale, once a second;
                 a probe: bursts of 7 stale copies voting for two different timelines
  5 future       one copy stamped 0.9 s in the future, once a second
  6 imu          IMU on (imu_rate 50): one tracked/imu with linear_acceleration (3.4e38, 0, 0),
                 separately one with 1e300; the rotation error and sigma of the following window
  7 wrong        plausible but wrong ranges accepted by the interval checks: -0.0 and 1e6 m
                 (min_range 0, max_range 1e7), once a second; and a control: a correct extra
                 range (a copy of the pair's latest, stamped now), once a second
  8 topic_fuzz   >= 10,000 random messages on each input topic (uwb/ranges, host/imu,
                 tracked/imu, uwb/prior, host/odom, tracked/odom), each with at least one
                 hostile field (the odometry ones with sim odometry on: the fusion window)
  9 load         10x the nominal rate (sim rate 100) for 60 s: RSS growth, in-node p99, lost
  10 restart     kill (SIGKILL) or stop (SIGINT) and restart sim_ranges, then the estimator
  11 startup     first pose after start: warm cache writable install, read-only install
                 (private mount namespace) with HOME writable / read-only; cold compile
  12 probes      once a second: a uwb/prior 50 m off, or with a 1e-300 covariance; a
                 tracked/odom with x = 1e30 m, stamped 0.9 s ahead, or 5 m off in x
                 (a copy of the latest, stamped now; sim odometry on)

Without odometry the estimator solves each epoch alone (the window needs both robots'
odometry); --odometry turns the simulator's odometry on in every run, clean ones included, so
the families then test the window, the default fusion.

Simulator and estimator settings are changed by an extra params file, not `-p`: the shipped
files key their sections /**/<node>, which outranks a `-p` override, so `-p imu_rate:=50.0`
beside config/sim_ranges.yaml is silently ignored.

Network safety: every process runs with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and a private
ROS_DOMAIN_ID (150-170); no ros2 daemon is started; every process started is stopped by its
pid, also on errors. A benchmark: it prints figures and asserts nothing.
"""

import argparse
import copy
import math
import os
from pathlib import Path
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from typing import Optional

import numpy as np
from scipy.spatial.transform import Rotation
import yaml


def _private_domain() -> str:
    """Return ROS_DOMAIN_ID if it is private (150-170), else one picked from the pid."""
    try:
        current = int(os.environ.get('ROS_DOMAIN_ID', ''))
    except ValueError:
        current = -1
    return str(current if 150 <= current <= 170 else 150 + os.getpid() % 21)


os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ['ROS_DOMAIN_ID'] = _private_domain()
os.environ.pop('ROS_DISCOVERY_SERVER', None)
os.environ.pop('ROS_STATIC_PEERS', None)
os.environ['RCUTILS_LOGGING_BUFFERED_STREAM'] = '0'
LOG_ROOT = Path(tempfile.mkdtemp(prefix='bench_faults_'))
os.environ['ROS_LOG_DIR'] = str(LOG_ROOT / 'roslog')

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402, I100
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
import rclpy  # noqa: E402
from rclpy.qos import qos_profile_sensor_data  # noqa: E402
from sensor_msgs.msg import Imu, Range  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CHI2_6_3SIGMA = 20.06        # chi-square(6) quantile at 0.9973, the 3-sigma equivalent
GRAVITY = 9.80665
SIM_SIGMA = 0.05             # config/sim_ranges.yaml range_sigma: the sim sends sigma^2
SIM_MAX_RANGE = 100.0
NS = 1_000_000_000
INT32_MIN, INT32_MAX, UINT32_MAX = -2 ** 31, 2 ** 31 - 1, 2 ** 32 - 1
IMU_ON = {'imu_rate': 50.0}       # sim_ranges with host/imu and tracked/imu at 50 Hz
ODOM_ON = {'odom_rate': 20.0}     # sim_ranges with host/odom and tracked/odom at 20 Hz


# ----------------------------------------------------------------------------- installation
def find_install() -> Path:
    """Return the sourced install (AMENT_PREFIX_PATH) holding the estimator, else ./install."""
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        p = Path(prefix)
        if p.name == 'uwb_relpose' and (p / 'lib/uwb_relpose/estimator').exists():
            return p.parent
        if (p / 'uwb_relpose/lib/uwb_relpose/estimator').exists():
            return p
    return ROOT / 'install'


class Install:
    """An install's executables and its configuration files (share/uwb_relpose/config)."""

    def __init__(self, base: Path):
        self.base = Path(base)
        self.prefix = self.base / 'uwb_relpose'
        self.config = self.prefix / 'share/uwb_relpose/config'
        self.base_sim = {}          # sim_ranges parameters of every run (--odometry)

    def exe(self, name: str) -> str:
        """Return the path of an installed executable."""
        return str(self.prefix / 'lib/uwb_relpose' / name)

    @staticmethod
    def overrides(node: str, params: dict) -> list:
        """
        Return the arguments that set `params` on a node over the shipped config files.

        A params file, not `-p name:=value`: the shipped files key their sections
        /**/<node>, and a node-specific key outranks a `-p` override (which applies to /**),
        so `-p imu_rate:=50.0` beside config/sim_ranges.yaml is silently ignored.
        """
        if not params:
            return []
        path = LOG_ROOT / f'{node}_{"_".join(f"{k}-{v}" for k, v in sorted(params.items()))}.yaml'
        path.write_text(yaml.safe_dump({f'/**/{node}': {'ros__parameters': dict(params)}}))
        return ['--params-file', str(path)]

    def sim_command(self, params: Optional[dict] = None) -> list:
        """Return the sim_ranges command line (the paper layout, config/sim_ranges.yaml)."""
        return [self.exe('sim_ranges'), '--ros-args', '--params-file',
                str(self.config / 'layout.yaml'), '--params-file',
                str(self.config / 'sim_ranges.yaml')] + self.overrides(
                    'sim_ranges', {**self.base_sim, **(params or {})})

    def estimator_command(self, params: Optional[dict] = None) -> list:
        """Return the estimator command line (estimator.yaml + sim_estimator.yaml)."""
        return [self.exe('estimator'), '--ros-args', '--params-file',
                str(self.config / 'layout.yaml'), '--params-file',
                str(self.config / 'estimator.yaml'), '--params-file',
                str(self.config / 'sim_estimator.yaml')] + self.overrides('estimator', params)

    def environment(self, like: 'Install') -> dict:
        """Return os.environ with every path of the install `like` pointing into this one."""
        env = dict(os.environ)
        old, new = str(like.base), str(self.base)
        for key in ('PYTHONPATH', 'AMENT_PREFIX_PATH', 'COLCON_PREFIX_PATH', 'PATH',
                    'LD_LIBRARY_PATH', 'CMAKE_PREFIX_PATH'):
            if key in env:
                env[key] = env[key].replace(old, new)
        return env


def read_pairs(install: Install) -> list:
    """Return the layout's '<tag>:<anchor>' frame ids (config/layout.yaml)."""
    doc = yaml.safe_load((install.config / 'layout.yaml').read_text())
    params = next(iter(doc.values()))['ros__parameters']
    return [f'{t}:{a}' for t in params['tag_ids'] for a in params['anchor_ids']]


# ----------------------------------------------------------------------------- processes
def rss_kb(pid: int) -> float:
    """Return a process's VmRSS in kB (NaN if it is gone)."""
    try:
        for line in Path(f'/proc/{pid}/status').read_text().splitlines():
            if line.startswith('VmRSS:'):
                return float(line.split()[1])
    except OSError:
        pass
    return math.nan


def cpu_seconds(pid: int) -> float:
    """Return utime + stime of a process in seconds (NaN if it is gone)."""
    try:
        fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    except OSError:
        return math.nan
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


class Processes:
    """The processes a run started (by pid), each with a log file; stop() ends them all."""

    def __init__(self, tag: str):
        self.tag = tag
        self.procs = []
        self.logs = {}

    def start(self, name: str, cmd: list, env: Optional[dict] = None) -> subprocess.Popen:
        """Start one process with its stdout and stderr in a log file."""
        log = LOG_ROOT / f'{self.tag}_{name}_{len(self.procs)}.log'
        with open(log, 'w') as f:
            proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, cwd='/',
                                    env=env if env is not None else dict(os.environ))
        proc.name = name
        self.procs.append(proc)
        self.logs[proc.pid] = log
        return proc

    def log(self, proc: subprocess.Popen) -> str:
        """Return what a process wrote so far."""
        try:
            return self.logs[proc.pid].read_text(errors='replace')
        except OSError:
            return ''

    @staticmethod
    def end(proc: subprocess.Popen, sig=signal.SIGINT, timeout: float = 10.0) -> Optional[int]:
        """End one process (sig, then SIGKILL after the timeout); return its exit code."""
        if proc.poll() is None:
            try:
                proc.send_signal(sig)
                proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=timeout)
        return proc.returncode

    def stop(self) -> dict:
        """End every process still running (SIGINT first); return pid -> exit code."""
        for p in self.procs:
            if p.poll() is None:
                try:
                    p.send_signal(signal.SIGINT)
                except OSError:
                    pass
        codes = {}
        for p in self.procs:
            codes[p.pid] = self.end(p)
        return codes


# ----------------------------------------------------------------------------- messages
def set_stamp(header, ns: int) -> None:
    """Set a header's stamp from integer nanoseconds (any int32 second, normalised)."""
    sec, nsec = divmod(int(ns), NS)
    header.stamp.sec = max(INT32_MIN, min(INT32_MAX, sec))
    header.stamp.nanosec = nsec


def stamp_ns(header) -> int:
    """Return a header's stamp as integer nanoseconds."""
    return header.stamp.sec * NS + header.stamp.nanosec


def range_msg(frame_id: str, value: float, stamp: int, variance: float = SIM_SIGMA ** 2,
              lo: float = 0.0, hi: float = SIM_MAX_RANGE) -> Range:
    """Return a sensor_msgs/Range with the simulator's fields unless told otherwise."""
    m = Range()
    m.header.frame_id = frame_id
    set_stamp(m.header, stamp)
    m.range, m.variance, m.min_range, m.max_range = (float(value), float(variance), float(lo),
                                                     float(hi))
    return m


def imu_msg(accel, stamp: int, frame: str = 'tracked') -> Imu:
    """Return an Imu as sim_ranges sends it: no orientation, gravity in linear_acceleration."""
    m = Imu()
    m.header.frame_id = frame
    set_stamp(m.header, stamp)
    m.orientation_covariance[0] = -1.0
    m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z = (
        float(v) for v in accel)
    var = (GRAVITY * 0.01) ** 2
    m.linear_acceleration_covariance = [var, 0.0, 0.0, 0.0, var, 0.0, 0.0, 0.0, var]
    return m


def ranges_qos(pairs: int):
    """Return the estimator's uwb/ranges QoS: sensor data, 4 epochs of history."""
    qos = copy.copy(qos_profile_sensor_data)
    qos.depth = max(qos_profile_sensor_data.depth, 4 * pairs)
    return qos


class Recorder:
    """The benchmark's node: poses, truth, diagnostics in; fault messages out."""

    def __init__(self, node, pairs: list, copy_ranges: bool = False, copy_imu: bool = False,
                 copy_odom: bool = False):
        self.node = node
        self.pairs = set(pairs)
        self.poses = []        # (received, stamp ns, position, quaternion xyzw, covariance)
        self.truth = []        # (stamp ns, position, quaternion xyzw, received)
        self.diag = []         # (received, values) of the estimator's status
        self.callback_errors = {}
        self.sim_diag = {}
        self.latest_range = {}     # frame_id -> the simulator's latest Range
        self.latest_imu = {}       # 'host' / 'tracked' -> the simulator's latest Imu
        self.latest_odom = {}      # 'host' / 'tracked' -> the simulator's latest Odometry
        self.first_range = None    # when the first range arrived (monotonic)
        node.create_subscription(PoseWithCovarianceStamped, 'uwb/pose', self._on_pose, 1000)
        node.create_subscription(PoseStamped, 'uwb/ground_truth', self._on_truth, 1000)
        node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 100)
        qos = ranges_qos(len(pairs))
        self.pub = {'ranges': node.create_publisher(Range, 'uwb/ranges', qos),
                    'host_imu': node.create_publisher(Imu, 'host/imu', qos_profile_sensor_data),
                    'tracked_imu': node.create_publisher(Imu, 'tracked/imu',
                                                         qos_profile_sensor_data),
                    'prior': node.create_publisher(PoseWithCovarianceStamped, 'uwb/prior',
                                                   qos_profile_sensor_data),
                    'host_odom': node.create_publisher(Odometry, 'host/odom',
                                                       qos_profile_sensor_data),
                    'tracked_odom': node.create_publisher(Odometry, 'tracked/odom',
                                                          qos_profile_sensor_data)}
        if copy_ranges:
            node.create_subscription(Range, 'uwb/ranges', self._on_range, qos)
        if copy_imu:
            node.create_subscription(Imu, 'host/imu', lambda m: self._on_imu('host', m),
                                     qos_profile_sensor_data)
            node.create_subscription(Imu, 'tracked/imu', lambda m: self._on_imu('tracked', m),
                                     qos_profile_sensor_data)
        if copy_odom:
            for robot in ('host', 'tracked'):
                node.create_subscription(Odometry, f'{robot}/odom',
                                         lambda m, r=robot: self._on_odom(r, m),
                                         qos_profile_sensor_data)

    def now(self) -> int:
        """Return the node clock in ns (the system clock every process stamps with)."""
        return self.node.get_clock().now().nanoseconds

    def _on_pose(self, msg) -> None:
        p, o = msg.pose.pose.position, msg.pose.pose.orientation
        self.poses.append((time.monotonic(), stamp_ns(msg.header), (p.x, p.y, p.z),
                           (o.x, o.y, o.z, o.w), tuple(msg.pose.covariance)))

    def _on_truth(self, msg) -> None:
        p, o = msg.pose.position, msg.pose.orientation
        self.truth.append((stamp_ns(msg.header), (p.x, p.y, p.z), (o.x, o.y, o.z, o.w),
                           time.monotonic()))

    def _on_diag(self, msg) -> None:
        t = time.monotonic()
        for s in msg.status:
            values = {kv.key: kv.value for kv in s.values}
            if s.name.endswith(': estimator'):
                self.diag.append((t, values))
            elif s.name.endswith(': estimator callbacks'):
                self.callback_errors = values
            elif s.name.endswith(': simulation'):
                self.sim_diag = values

    def _on_range(self, msg) -> None:
        if self.first_range is None:
            self.first_range = time.monotonic()
        # This process's own fault messages come back on the topic: keep only those that
        # look like the simulator's (every fault differs from them in at least one field).
        if msg.header.frame_id in self.pairs and abs(msg.variance - SIM_SIGMA ** 2) < 1e-9 \
                and msg.min_range == 0.0 and msg.max_range == SIM_MAX_RANGE \
                and 0.0 <= msg.range <= SIM_MAX_RANGE \
                and abs(stamp_ns(msg.header) - self.now()) < 0.3 * NS:
            self.latest_range[msg.header.frame_id] = msg

    def _on_imu(self, robot: str, msg) -> None:
        a = msg.linear_acceleration
        norm = math.sqrt(a.x * a.x + a.y * a.y + a.z * a.z)
        if msg.orientation_covariance[0] == -1.0 and abs(norm - GRAVITY) < 0.5 * GRAVITY \
                and abs(stamp_ns(msg.header) - self.now()) < 0.3 * NS:
            self.latest_imu[robot] = msg

    def _on_odom(self, robot: str, msg) -> None:
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        v = (p.x, p.y, p.z, q.x, q.y, q.z, q.w)
        if all(math.isfinite(x) for x in v) and max(abs(x) for x in v[:3]) < 1e4 \
                and abs(math.sqrt(sum(x * x for x in v[3:])) - 1.0) < 1e-6 \
                and abs(stamp_ns(msg.header) - self.now()) < 0.3 * NS:
            self.latest_odom[robot] = msg

    def last_diag(self, before: Optional[float] = None) -> dict:
        """Return the latest estimator status (received before `before`, if given)."""
        for t, values in reversed(self.diag):
            if before is None or t <= before:
                return values
        return {}

    def first_diag(self, after: float) -> dict:
        """Return the first estimator status received after `after` (else the latest)."""
        for t, values in self.diag:
            if t >= after:
                return values
        return self.last_diag()

    def copy_of(self, pair: str) -> Optional[Range]:
        """Return a copy of the simulator's latest range of a pair (None before the first)."""
        m = self.latest_range.get(pair)
        if m is None:
            return None
        out = Range()
        out.header.frame_id = m.header.frame_id
        out.header.stamp = m.header.stamp
        out.range, out.variance, out.min_range, out.max_range = (m.range, m.variance,
                                                                 m.min_range, m.max_range)
        return out

    def truth_pose(self):
        """Return the latest true (position, quaternion) or None."""
        return (self.truth[-1][1], self.truth[-1][2]) if self.truth else None


# ----------------------------------------------------------------------------- faults
class Faults:
    """A schedule of fault messages: `rate` bursts of `burst` per second, `count` in all."""

    def __init__(self, rate: float, count: int, make, needs=(), burst: int = 1):
        self.rate = rate
        self.burst = int(burst)
        self.count = int(count)
        self.make = make           # (k, recorder, now ns, rng) -> (topic, msg, label) or None
        self.needs = needs         # 'ranges' / 'imu' / 'truth': copies needed before the start

    @property
    def seconds(self) -> float:
        """Return how long the schedule takes."""
        return self.count / self.burst / self.rate


def nan_faults(pairs, rate, seconds):
    """Return NaN ranges on valid pairs, stamped now."""
    def make(k, rec, now, rng):
        return 'ranges', range_msg(pairs[k % len(pairs)], math.nan, now), 'nan_range'
    return Faults(rate, round(rate * seconds), make)


def copy_faults(pair, rate, seconds, stamp_of, label):
    """Return copies of one pair's latest simulated range with another stamp."""
    def make(k, rec, now, rng):
        m = rec.copy_of(pair)
        if m is None:
            return None
        set_stamp(m.header, stamp_of(now))
        return 'ranges', m, label
    return Faults(rate, round(rate * seconds), make, needs=('ranges',))


def vote_faults(pairs, seconds):
    """
    Return bursts of stale copies on 7 distinct pairs, once a second (clock-reset votes).

    4 of them are stamped 5 s back and 3 at 1000 s after the epoch: two different "new
    timelines", so no more than half of the pairs agree on one.
    """
    n = len(pairs) // 2 + 1
    offsets = [lambda now: now - 5 * NS] * (n - 3) + [lambda now: 1000 * NS] * 3

    def make(k, rec, now, rng):
        m = rec.copy_of(pairs[k % n])
        if m is None:
            return None
        set_stamp(m.header, offsets[k % n](now))
        return 'ranges', m, 'stamp_jump'
    return Faults(1.0, n * round(seconds), make, needs=('ranges',), burst=n)


def prior_faults(seconds, offset=0.0, scale=1.0):
    """Return one uwb/prior a second at the latest truth + offset (m, x), covariance x scale."""
    cov = np.diag([0.25, 0.25, 0.04, 0.05, 0.05, 0.05]) * scale

    def make(k, rec, now, rng):
        truth = rec.truth_pose()
        if truth is None:
            return None
        m = PoseWithCovarianceStamped()
        m.header.frame_id = 'host'
        set_stamp(m.header, now)
        p, o = m.pose.pose.position, m.pose.pose.orientation
        p.x, p.y, p.z = (float(v) for v in truth[0])
        p.x += offset
        o.x, o.y, o.z, o.w = (float(v) for v in truth[1])
        m.pose.covariance = [float(v) for v in cov.ravel()]
        return 'prior', m, 'prior'
    return Faults(1.0, round(seconds), make, needs=('truth',))


def wrong_faults(pair, value, seconds):
    """Return a plausible but wrong range on a valid pair (it passes the interval checks)."""
    def make(k, rec, now, rng):
        return 'ranges', range_msg(pair, value, now, lo=0.0, hi=1e7), 'accepted'
    return Faults(1.0, round(seconds), make)


def extra_copy_faults(pair, seconds):
    """Return a correct extra range: a copy of a pair's latest range, stamped now (control)."""
    def make(k, rec, now, rng):
        m = rec.copy_of(pair)
        if m is None:
            return None
        set_stamp(m.header, now)
        return 'ranges', m, 'accepted'
    return Faults(1.0, round(seconds), make, needs=('ranges',))


def imu_fault(value):
    """One tracked/imu whose linear_acceleration is (value, 0, 0), stamped now."""
    def make(k, rec, now, rng):
        base = rec.latest_imu.get('tracked')
        m = copy.deepcopy(base) if base is not None else imu_msg((0.0, 0.0, GRAVITY), now)
        set_stamp(m.header, now)
        m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z = (
            value, 0.0, 0.0)
        return 'tracked_imu', m, 'imu_rejected'
    return Faults(1.0, 1, make, needs=('imu',))


MALFORMED_IDS = ('', ':', 't0', 'a0', 't0:a0:a1', ':a0', 't0:', 'x' * 300, 't0;a0', 't0 a0')
UNKNOWN_TAGS = ('t9:a0', 'T0:a0', ' t0:a0', 'a0:t0', 'tä:a1', 't00:a2', 'robot1/t0:a0')
UNKNOWN_ANCHORS = ('t0:a9', 't1:A0', 't2:a0 ', 't0:t1', 't1:ä', 't2:a33')


def hostile_range_categories(pairs):
    """
    Return [(label, expected reason, build(recorder, now, rng) -> Range)]: one fault each.

    The fields not at fault are those of the simulator's latest range of a real pair (or
    10 m before the first), stamped now: each message breaks exactly one rule of the Range
    contract (doc/design.md section 5).
    """
    def base(rec, rng, now):
        pair = pairs[int(rng.integers(len(pairs)))]
        m = rec.copy_of(pair) or range_msg(pair, 10.0, now)
        set_stamp(m.header, now)
        return m

    def field(name, value):
        def build(rec, now, rng):
            m = base(rec, rng, now)
            setattr(m, name, value(rng) if callable(value) else value)
            return m
        return build

    def frame(ids):
        def build(rec, now, rng):
            m = base(rec, rng, now)
            m.header.frame_id = ids[int(rng.integers(len(ids)))]
            return m
        return build

    def stamp(offset_ns):
        def build(rec, now, rng):
            m = base(rec, rng, now)
            set_stamp(m.header, offset_ns(now))
            return m
        return build

    def interval(lo, hi):
        def build(rec, now, rng):
            m = base(rec, rng, now)
            m.min_range, m.max_range = lo, hi
            return m
        return build

    return [
        ('NaN', 'nan_range', field('range', math.nan)),
        ('+inf', 'inf_range', field('range', math.inf)),
        ('-inf', 'inf_range', field('range', -math.inf)),
        ('negative', 'negative_range', field('range', lambda r: -float(r.exponential(5.0)))),
        ('beyond max_range', 'out_of_interval',
         field('range', lambda r: SIM_MAX_RANGE + 1.0 + float(r.exponential(100.0)))),
        ('malformed frame_id', 'malformed_frame_id', frame(MALFORMED_IDS)),
        ('unknown tag', 'unknown_tag', frame(UNKNOWN_TAGS)),
        ('unknown anchor', 'unknown_anchor', frame(UNKNOWN_ANCHORS)),
        ('variance < 0', 'bad_variance', field('variance', -SIM_SIGMA ** 2)),
        ('variance NaN', 'bad_variance', field('variance', math.nan)),
        ('variance tiny (1e-12)', 'bad_variance', field('variance', 1e-12)),
        ('stamp 0', 'unset_stamp', stamp(lambda now: 0)),
        ('stamp 0.9 s future', 'future_stamp', stamp(lambda now: now + int(0.9 * NS))),
        ('stamp 5 s stale', 'stamp_jump', stamp(lambda now: now - 5 * NS)),
        ('stamp far past (1000 s)', 'stamp_jump', stamp(lambda now: 1000 * NS)),
        ('min_range >= max_range', 'bad_interval', interval(SIM_MAX_RANGE, SIM_MAX_RANGE)),
        ('min_range > max_range', 'bad_interval', interval(50.0, 10.0)),
    ]


def fuzz_faults(pairs, count, rate=500.0):
    """Mixed hostile ranges, one contract fault each, the categories in a random order."""
    cats = hostile_range_categories(pairs)

    def make(k, rec, now, rng):
        label, reason, build = cats[int(rng.integers(len(cats)))]
        return 'ranges', build(rec, now, rng), f'{label} -> {reason}'
    return Faults(rate, count, make, needs=('ranges',))


# Random hostile field values for the topic fuzz (family 8). Every message gets 1-3 of them;
# the other fields are those of a valid message (the simulator's latest, or the truth).
def _pick(rng, values):
    return values[int(rng.integers(len(values)))]


def _rand_stamp(rng, now):
    return _pick(rng, [0, 1, now + int(0.9 * NS), now - 5 * NS, now - 3600 * NS,
                       INT32_MIN * NS, INT32_MAX * NS, now + 10 * 365 * 86400 * NS,
                       now + (UINT32_MAX - NS)])


def _rand_bad_float(rng):
    return _pick(rng, [math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 1e300, -1e300,
                       -float(rng.exponential(10.0)), 0.0])


def fuzz_range_topic(pairs):
    """Random hostile ranges: 1-3 bad fields of frame_id, range, variance, interval, stamp."""
    ids = MALFORMED_IDS + UNKNOWN_TAGS + UNKNOWN_ANCHORS

    def rand_id(rng):
        if rng.random() < 0.3:
            n = int(rng.integers(0, 40))
            return ''.join(chr(int(c)) for c in rng.integers(33, 0x2FF, n))
        return _pick(rng, ids)

    def make(k, rec, now, rng):
        pair = _pick(rng, pairs)
        m = rec.copy_of(pair) or range_msg(pair, 10.0, now)
        set_stamp(m.header, now)
        for f in rng.choice(5, size=int(rng.integers(1, 4)), replace=False):
            if f == 0:
                name = rand_id(rng)
                m.header.frame_id = name if name not in pairs else 'x' + name
            elif f == 1:
                m.range = _pick(rng, [math.nan, math.inf, -math.inf, -3.4e38, -1e-30,
                                      -float(rng.exponential(10.0)),
                                      SIM_MAX_RANGE + float(rng.exponential(1e3)), 3.4e38])
            elif f == 2:
                m.variance = _pick(rng, [math.nan, math.inf, -math.inf, -1.0, -3.4e38, 1e-12,
                                         3e-9, -float(rng.exponential(1.0))])
            elif f == 3:
                m.min_range, m.max_range = _pick(rng, [
                    (100.0, 100.0), (50.0, 10.0), (math.nan, 100.0), (0.0, math.nan),
                    (0.0, math.inf), (-math.inf, 100.0), (3.4e38, -3.4e38),
                    (m.range + 1.0, m.range + 2.0), (0.0, 0.5 * m.range)])
            else:
                set_stamp(m.header, _rand_stamp(rng, now))
        return 'ranges', m, 'random'
    return make


def fuzz_imu_topic(robot):
    """Random hostile Imu messages (orientation path or acceleration path, or stamp)."""
    def make(k, rec, now, rng):
        base = rec.latest_imu.get(robot)
        m = copy.deepcopy(base) if base is not None else imu_msg((0.0, 0.0, GRAVITY), now,
                                                                 robot)
        set_stamp(m.header, now)
        m.header.frame_id = _pick(rng, [robot, '', 'map', 'x' * 100])
        what = int(rng.integers(3))
        if what == 0:          # an orientation that cannot be a rotation
            m.orientation_covariance[0] = _pick(rng, [0.0, 1e-3, 1.0, math.inf])
            q = _pick(rng, [(0.0, 0.0, 0.0, 0.0), (math.nan, 0.0, 0.0, 1.0),
                            (0.0, math.inf, 0.0, 0.0), (0.0, 0.0, 1e300, 1e300),
                            (1e-12, 0.0, 0.0, 1e-12), (-math.inf, math.nan, 0.0, 1.0)])
            m.orientation.x, m.orientation.y, m.orientation.z, m.orientation.w = q
        elif what == 1:        # an acceleration that cannot be gravity
            m.orientation_covariance[0] = _pick(rng, [-1.0, -math.inf, -1e300])
            a = _pick(rng, [(math.nan, 0.0, GRAVITY), (0.0, math.inf, 0.0),
                            (-math.inf, 0.0, 0.0), (1e300, 0.0, 0.0), (3.4e38, 0.0, 0.0),
                            (0.0, 0.0, 0.0), (0.0, 0.0, 0.2 * GRAVITY),
                            (0.0, 3.0 * GRAVITY, 0.0), (1e300, 1e300, 1e300)])
            m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z = a
        else:                  # an unset stamp (other stamps age out: not rejected)
            set_stamp(m.header, 0)
        if rng.random() < 0.3:
            m.linear_acceleration_covariance = [_rand_bad_float(rng) for _ in range(9)]
        return f'{robot}_imu', m, 'random'
    return make


def fuzz_odom_topic(robot):
    """Random hostile Odometry (1-3 bad fields of position, orientation, stamp)."""
    def make(k, rec, now, rng):
        base = rec.latest_odom.get(robot)
        if base is None:
            return None
        m = copy.deepcopy(base)
        set_stamp(m.header, now)
        p, o = m.pose.pose.position, m.pose.pose.orientation
        for f in rng.choice(3, size=int(rng.integers(1, 4)), replace=False):
            if f == 0:
                setattr(p, 'xyz'[int(rng.integers(3))],
                        _pick(rng, [math.nan, math.inf, -math.inf, 1e30, -1e300]))
            elif f == 1:
                o.x, o.y, o.z, o.w = _pick(rng, [(0.0, 0.0, 0.0, 0.0), (math.nan, 0, 0, 1),
                                                 (0.0, math.inf, 0.0, 1.0),
                                                 (1e300, 1e300, 0.0, 0.0),
                                                 (1e-12, 0.0, 0.0, 0.0)])
            else:
                set_stamp(m.header, _pick(rng, [0, 1, now - 3600 * NS, INT32_MIN * NS,
                                                now + int(0.9 * NS), INT32_MAX * NS]))
        if rng.random() < 0.3:
            m.pose.covariance = [_rand_bad_float(rng) for _ in range(36)]
        return f'{robot}_odom', m, 'random'
    return make


def fuzz_prior_topic():
    """Random hostile uwb/prior messages around the true pose (1-3 bad fields)."""
    base_cov = np.diag([0.25, 0.25, 0.04, 0.05, 0.05, 0.05])

    def make(k, rec, now, rng):
        truth = rec.truth_pose()
        pos, quat = truth if truth is not None else ((10.0, 0.0, 1.0), (0.0, 0.0, 0.0, 1.0))
        m = PoseWithCovarianceStamped()
        m.header.frame_id = 'host'
        set_stamp(m.header, now)
        cov = base_cov.copy()
        p, o = m.pose.pose.position, m.pose.pose.orientation
        p.x, p.y, p.z = (float(v) for v in pos)
        o.x, o.y, o.z, o.w = (float(v) for v in quat)
        for f in rng.choice(5, size=int(rng.integers(1, 4)), replace=False):
            if f == 0:
                m.header.frame_id = _pick(rng, ['map', 'tracked', 'odom', 'host ', 'HOST',
                                                'x' * 200])
            elif f == 1:
                v = _pick(rng, [math.nan, math.inf, -math.inf, 1e300, -1e300, 1e30])
                setattr(p, 'xyz'[int(rng.integers(3))], v)
            elif f == 2:
                o.x, o.y, o.z, o.w = _pick(rng, [(0.0, 0.0, 0.0, 0.0), (math.nan, 0, 0, 1),
                                                 (0.0, math.inf, 0.0, 1.0),
                                                 (1e300, 1e300, 0.0, 0.0),
                                                 (1e-12, 0.0, 0.0, 0.0)])
            elif f == 3:
                kind = int(rng.integers(8))
                if kind == 0:
                    cov[int(rng.integers(6)), int(rng.integers(6))] = math.nan
                elif kind == 1:
                    cov[int(rng.integers(6)), int(rng.integers(6))] = math.inf
                elif kind == 2:
                    cov[int(rng.integers(6)), int(rng.integers(6))] = -1.0
                    cov = 0.5 * (cov + cov.T)
                elif kind == 3:
                    cov = np.zeros((6, 6))
                elif kind == 4:
                    cov = -base_cov
                elif kind == 5:
                    cov = base_cov * 1e31
                elif kind == 6:
                    cov = base_cov * 1e-300    # positive definite, absurdly certain
                else:
                    cov = np.full((6, 6), 1.0)        # rank one: not positive definite
            else:
                set_stamp(m.header, _pick(rng, [0, 1, now - 3600 * NS, INT32_MIN * NS,
                                                now + 10 * NS, INT32_MAX * NS]))
        m.pose.covariance = [float(v) for v in cov.ravel()]
        return 'prior', m, 'random'
    return make


# ----------------------------------------------------------------------------- scoring
def interpolate_truth(stamps, pos, rots, t: int):
    """Return the truth (position, Rotation) at stamp t, or None outside / across a gap."""
    k = int(np.searchsorted(stamps, t))
    if k == 0 or k >= len(stamps):
        return None
    t0, t1 = stamps[k - 1], stamps[k]
    if t1 - t0 > 0.3 * NS:           # a gap (a restarted simulator): nothing to interpolate
        return None
    a = (t - t0) / max(t1 - t0, 1)
    r0, r1 = rots[k - 1], rots[k]
    rot = Rotation.from_rotvec(a * (r1 * r0.inv()).as_rotvec()) * r0
    return pos[k - 1] + a * (pos[k] - pos[k - 1]), rot


def score(rec: Recorder, t0: float, t1: float, stamp_after: int = 0) -> dict:
    """Score the poses received in [t0, t1] (and stamped after stamp_after) against truth."""
    poses = [p for p in rec.poses if t0 <= p[0] <= t1 and p[1] > stamp_after]
    truth = sorted(rec.truth)
    out = {'n': len(poses), 'seconds': t1 - t0, 'sigma': [], 'rot_err_deg': [],
           'rot_sigma_deg': [], 'pos_err': [], 'no_truth': 0, 'bad_cov': 0, 'bad_pose': 0,
           'worst': None}
    if not truth:
        out['no_truth'] = len(poses)
        return out
    stamps = np.array([t[0] for t in truth], dtype=np.int64)
    tpos = np.array([t[1] for t in truth])
    trot = [Rotation.from_quat(t[2]) for t in truth]
    for recv, st, p, q, c in poses:
        ref = interpolate_truth(stamps, tpos, trot, st)
        if ref is None:
            out['no_truth'] += 1
            continue
        cov = np.array(c).reshape(6, 6)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))) or \
                abs(np.linalg.norm(q) - 1.0) > 1e-6:
            out['bad_pose'] += 1
            continue
        rot = Rotation.from_quat(q)
        e = np.concatenate([np.array(p) - ref[0], (rot * ref[1].inv()).as_rotvec()])
        try:
            if not np.all(np.isfinite(cov)) or np.linalg.eigvalsh(cov).min() <= 0.0:
                raise np.linalg.LinAlgError
            m2 = float(e @ np.linalg.solve(cov, e))
        except np.linalg.LinAlgError:
            out['bad_cov'] += 1
            continue
        out['sigma'].append(math.sqrt(max(m2, 0.0)))
        out['pos_err'].append(float(np.linalg.norm(e[:3])))
        out['rot_err_deg'].append(math.degrees(float(np.linalg.norm(e[3:]))))
        out['rot_sigma_deg'].append(math.degrees(math.sqrt(max(np.trace(cov[3:, 3:]), 0.0))))
        if out['worst'] is None or out['sigma'][-1] > out['worst'][0]:
            out['worst'] = (out['sigma'][-1], st, e, np.sqrt(np.diag(cov)), recv)
    s = np.array(out['sigma'])
    out['max_sigma'] = float(s.max()) if s.size else math.nan
    out['beyond'] = int(np.sum(s ** 2 > CHI2_6_3SIGMA))
    out['scored'] = int(s.size)
    return out


def numeric(values: dict) -> dict:
    """Return the integer-valued entries of a diagnostics dict."""
    out = {}
    for k, v in values.items():
        try:
            out[k] = int(v)
        except (TypeError, ValueError):
            pass
    return out


COUNTER_PREFIXES = ('rejected_', 'skipped_', 'gated_', 'excluded_')
COUNTERS = ('ranges_accepted', 'ranges_rejected', 'clock_resets', 'incomplete_epochs',
            'uninformed_starts', 'integrity_exclusions', 'gated_resolves', 'gravity_stale',
            'prior_stale', 'published', 'solves')


def counter_delta(before: dict, after: dict) -> dict:
    """Return the changes of the estimator's counters between two diagnostics."""
    b, a = numeric(before), numeric(after)
    out = {}
    for k, v in a.items():
        if k.startswith(COUNTER_PREFIXES) or k in COUNTERS:
            d = v - b.get(k, 0)
            if d:
                out[k] = d
    return out


# ----------------------------------------------------------------------------- one run
class Bench:
    """The benchmark's rclpy context, install and options shared by the runs."""

    def __init__(self, args, install: Install):
        self.args = args
        self.install = install
        self.pairs = read_pairs(install)
        self.rng = np.random.default_rng(args.seed)
        self.results = {}
        self.rows = []
        self.clean_seconds = args.seconds
        self.run_count = 0

    def executor(self, node):
        """Return the executor of the benchmark's node (the events executor if available)."""
        try:
            from rclpy.experimental import EventsExecutor
            ex = EventsExecutor()
        except ImportError:
            from rclpy.executors import SingleThreadedExecutor
            ex = SingleThreadedExecutor()
        ex.add_node(node)
        return ex

    def session(self, name, copy_ranges=False, copy_imu=False, copy_odom=False):
        """Return (node, recorder, executor) of a fresh benchmark node."""
        self.run_count += 1
        node = rclpy.create_node(f'bench_faults_{self.run_count}')
        rec = Recorder(node, self.pairs, copy_ranges, copy_imu, copy_odom)
        return node, rec, self.executor(node)

    @staticmethod
    def close(node, ex) -> None:
        """Destroy a benchmark node and its executor."""
        ex.remove_node(node)
        ex.shutdown(timeout_sec=1.0)
        node.destroy_node()

    @staticmethod
    def spin(ex, seconds: float, until=None) -> bool:
        """Spin for `seconds`, or until until() is true; return until()'s last value."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if until is not None and until():
                return True
            ex.spin_once(timeout_sec=0.01)
        return bool(until()) if until is not None else False

    def stream(self, name: str, seconds: float, faults: Optional[Faults] = None,
               sim_params=None, est_params=None, warm: float = 2.0) -> dict:
        """Run sim_ranges + estimator, inject `faults` during a window; return its figures."""
        needs = faults.needs if faults else ()
        procs = Processes(name)
        node, rec, ex = self.session(name, 'ranges' in needs, 'imu' in needs, 'odom' in needs)
        out = {'name': name, 'error': None}
        try:
            procs.start('sim_ranges', self.install.sim_command(sim_params))
            est = procs.start('estimator', self.install.estimator_command(est_params))
            t_start = time.monotonic()
            if not self.spin(ex, 90.0, lambda: rec.poses or est.poll() is not None):
                raise RuntimeError('no pose within 90 s')
            if est.poll() is not None:
                raise RuntimeError(f'estimator exited with {est.returncode} before the first '
                                   'pose')
            out['first_pose_s'] = rec.poses[0][0] - t_start
            self.spin(ex, warm)
            if 'ranges' in needs:
                self.spin(ex, 5.0, lambda: len(rec.latest_range) == len(self.pairs))
            if 'imu' in needs:
                self.spin(ex, 5.0, lambda: 'tracked' in rec.latest_imu)
            if 'odom' in needs:
                self.spin(ex, 5.0, lambda: len(rec.latest_odom) == 2)
            t0 = time.monotonic()
            d0 = rec.last_diag()
            rss0, cpu0 = rss_kb(est.pid), cpu_seconds(est.pid)
            sent, skipped, labels = self.inject(ex, rec, faults, t0, t0 + seconds)
            t1 = time.monotonic()
            out.update(alive=est.poll() is None, rss0=rss0, rss1=rss_kb(est.pid),
                       fault_times=list(self.fault_times), load=os.getloadavg()[0],
                       cpu=(cpu_seconds(est.pid) - cpu0) / (t1 - t0), sent=sent,
                       not_sent=skipped, labels=labels)
            lat = [float(v['latency_ms_p99']) for t, v in rec.diag
                   if t0 + 1.5 <= t <= t1 + 0.5 and 'latency_ms_p99' in v]
            # Late poses of the window, and a /diagnostics with the window's last counts.
            self.spin(ex, 2.5)
            out['diag_delta'] = counter_delta(d0, rec.first_diag(t1))
            out['priors_used'] = sorted({v.get('priors_used', '') for t, v in rec.diag
                                         if t0 <= t <= t1})
            out['fusion'] = sorted({re.sub(r'\d+', 'N', v.get('fusion', '?'))
                                    for t, v in rec.diag if t0 <= t <= t1})
            out['latency_p99'] = lat
            out['callback_errors'] = dict(rec.callback_errors)
            out['truth_epochs'] = sum(1 for t in rec.truth if t0 <= t[3] <= t1)
            out['score'] = score(rec, t0, t1)
            out['sim'] = dict(rec.sim_diag)
        except RuntimeError as exc:
            out['error'] = str(exc)
        finally:
            self.close(node, ex)
            codes = procs.stop()
            out['exit_codes'] = {p.name: codes[p.pid] for p in procs.procs}
            est_log = procs.log(procs.procs[1]) if len(procs.procs) > 1 else ''
            out['log_errors'] = [ln for ln in est_log.splitlines()
                                 if 'Traceback' in ln or 'callback ' in ln or 'Error' in ln][:5]
        return out

    def inject(self, ex, rec: Recorder, faults: Optional[Faults], t0: float, t1: float):
        """Publish the faults due between t0 and t1 while spinning; return the counts."""
        sent = skipped = 0
        labels = {}
        self.fault_times = []
        k = 0
        while True:
            now = time.monotonic()
            if now >= t1:
                break
            if faults is not None:
                due = min(faults.count, (int((now - t0) * faults.rate) + 1) * faults.burst)
                while k < due:
                    item = faults.make(k, rec, rec.now(), self.rng)
                    k += 1
                    if item is None:
                        skipped += 1
                        continue
                    topic, msg, label = item
                    rec.pub[topic].publish(msg)
                    self.fault_times.append(time.monotonic())
                    sent += 1
                    labels[label] = labels.get(label, 0) + 1
            ex.spin_once(timeout_sec=0.002)
        return sent, skipped, labels


# ----------------------------------------------------------------------------- the families
def clean_row(bench, key):
    """Return the clean reference run `key` ('clean' / 'clean_imu'), running it once."""
    if key not in bench.results:
        a = bench.args
        if key == 'clean':
            seconds = bench.clean_seconds
            print(f'--- reference: clean stream, {seconds:g} s', flush=True)
            bench.results[key] = bench.stream('clean', seconds)
        elif key == 'clean_imu':
            print(f'--- reference: clean stream with IMU (imu_rate 50), {a.seconds:g} s',
                  flush=True)
            bench.results[key] = bench.stream('clean_imu', a.seconds,
                                              sim_params=IMU_ON)
        else:
            # The fusion window's kernels are not among those the compile command readies:
            # a first run with odometry may compile them (stalling); this one takes that.
            w = start_once(bench, 'odom_warmup', bench.install.estimator_command(),
                           dict(os.environ), timeout=300.0, sim_params=ODOM_ON, follow=5.0)
            times = w.get('pose_times', [])
            print(f'--- warm-up with odometry: first pose {w["first_pose_s"]:.2f} s, then '
                  f'{max(len(times) - 1, 0)} poses in 5 s')
            seconds = max(a.seconds, a.topic_fuzz_count / 500.0)
            print(f'--- reference: clean stream with odometry (odom_rate 20), {seconds:g} s',
                  flush=True)
            bench.results[key] = bench.stream('clean_odom', seconds, sim_params=ODOM_ON)
        report_stream(bench.results[key])
        r = bench.results[key]
        if not r.get('error'):
            print(f'  fusion         : {r["fusion"]}; priors used {r["priors_used"]}')
    return bench.results[key]


def fmt_num(v: float) -> str:
    """Return a sigma figure: two decimals, or three digits with an exponent when huge."""
    return f'{v:.2f}' if abs(v) < 1e4 else f'{v:.3g}'


def fmt_sigma(s: dict) -> str:
    """Return the largest error in sigma units of a score (n/a without a scored pose)."""
    if not s or not s.get('scored'):
        return 'n/a'
    return fmt_num(s['max_sigma'])


def report_stream(r: dict, clean: Optional[dict] = None) -> None:
    """Print one stream run's figures."""
    if r.get('error'):
        print(f'  ERROR: {r["error"]}')
        for line in r.get('log_errors', []):
            print(f'    log: {line[:160]}')
        return
    s = r['score']
    rate = s['n'] / s['seconds']
    ref = ''
    if clean and not clean.get('error'):
        cs = clean['score']
        cr = cs['n'] / cs['seconds']
        ref = f' (clean {cr:.2f}' + (f': {100 * rate / cr:.1f}%)' if cr > 0 else ')')
    print(f'  poses          : {s["n"]} in {s["seconds"]:.1f} s = {rate:.2f}/s{ref}; truth '
          f'epochs {r["truth_epochs"]}; first pose {r["first_pose_s"]:.2f} s after start')
    if s.get('scored'):
        print(f'  error / sigma  : max {fmt_num(s["max_sigma"])}, median '
              f'{fmt_num(float(np.median(s["sigma"])))}; beyond 3-sigma (e^T P^-1 e > '
              f'{CHI2_6_3SIGMA}) {s["beyond"]} of {s["scored"]}'
              + (f'; clean max {fmt_num(clean["score"]["max_sigma"])}, beyond '
                 f'{clean["score"]["beyond"]} of {clean["score"]["scored"]}'
                 if clean and not clean.get('error') and clean['score'].get('scored') else ''))
        w = s['worst']
        before = [t for t in r.get('fault_times', []) if t <= w[4]]
        after = f', received {w[4] - before[-1]:.3f} s after a fault' if before else ''
        print(f'  worst pose     : e = [{", ".join(f"{v:+.3f}" for v in w[2])}] (m, rad), '
              f'published sigmas [{", ".join(f"{v:.3f}" for v in w[3])}]{after}')
    if s['no_truth'] or s['bad_cov'] or s['bad_pose']:
        print(f'  unscored       : {s["no_truth"]} without truth, {s["bad_cov"]} with a '
              f'covariance not positive definite or not finite, {s["bad_pose"]} non-finite '
              'or non-unit poses')
    if r['sent'] or r['not_sent']:
        print(f'  faults sent    : {r["sent"]} ({r["not_sent"]} not built: no copy yet)')
        if len(r['labels']) > 1:
            print('  by category    : ' + ', '.join(f'{k} {v}' for k, v in
                                                    sorted(r['labels'].items())))
    d = r['diag_delta']
    print('  estimator diag : ' + (', '.join(f'{k} {v:+d}' for k, v in sorted(d.items()))
                                   or 'no counter changed'))
    cb = r['callback_errors']
    print(f'  estimator      : alive at the window end: {r["alive"]}; exit codes '
          f'{r["exit_codes"]}; callback errors: {cb or "none"}; CPU {100 * r["cpu"]:.0f}% '
          f'of a core; RSS {r["rss0"] / 1024:.1f} -> {r["rss1"] / 1024:.1f} MiB; machine load '
          f'average {r["load"]:.1f}')
    if r['log_errors']:
        for line in r['log_errors']:
            print(f'    log: {line[:200]}')


def rejected_total(d: dict, prefix: str = 'rejected_') -> int:
    """Return the sum of the rejection counters in a diagnostics delta."""
    return sum(v for k, v in d.items() if k.startswith(prefix) and k != 'gated_resolves')


def add_row(bench, family, r, clean, extra):
    """Keep a table row for the summary."""
    bench.rows.append((family, r, clean, extra))


def fam_nan(bench):
    """Family 1: NaN ranges on valid pairs at 120/s and 500/s."""
    a = bench.args
    clean = clean_row(bench, 'clean')
    for rate in (120.0, 500.0):
        print(f'--- 1 nan: NaN ranges on valid pairs at {rate:g}/s, {a.seconds:g} s', flush=True)
        r = bench.stream(f'nan{rate:g}', a.seconds, nan_faults(bench.pairs, rate, a.seconds))
        report_stream(r, clean)
        extra = ''
        if not r.get('error'):
            extra = (f'rejected nan_range {r["diag_delta"].get("rejected_nan_range", 0)}'
                     f'/{r["sent"]}')
        add_row(bench, f'nan {rate:g}/s', r, clean, extra)


def fam_fuzz(bench):
    """Family 2: a fuzz of mixed hostile ranges at 500/s."""
    a = bench.args
    clean = clean_row(bench, 'clean')
    f = fuzz_faults(bench.pairs, a.fuzz_count)
    print(f'--- 2 fuzz: {f.count} mixed hostile ranges at {f.rate:g}/s ({f.seconds:g} s)',
          flush=True)
    r = bench.stream('fuzz', f.seconds, f)
    report_stream(r, clean)
    extra = ''
    if not r.get('error'):
        expected = {}
        for label, n in r['labels'].items():
            reason = label.split(' -> ')[1]
            expected[reason] = expected.get(reason, 0) + n
        d = r['diag_delta']
        print('  reason: sent -> counted rejected in /diagnostics')
        for reason in sorted(expected):
            print(f'    {reason:20s} {expected[reason]:6d} -> {d.get("rejected_" + reason, 0)}')
        got = rejected_total(d)
        extra = (f'rejected {got}/{r["sent"]}, clock resets {d.get("clock_resets", 0)}, '
                 f'alive {r["alive"]}')
    add_row(bench, 'fuzz ranges 500/s', r, clean, extra)


def fam_stamp0_cycle(bench):
    """Family 3: one pair's range copied with stamp 0, every 0.1 s."""
    a = bench.args
    clean = clean_row(bench, 'clean')
    print(f'--- 3 stamp0_cycle: a copy of {bench.pairs[0]} stamped 0 every 0.1 s', flush=True)
    r = bench.stream('stamp0_cycle', a.seconds,
                     copy_faults(bench.pairs[0], 10.0, a.seconds, lambda now: 0, 'unset_stamp'))
    report_stream(r, clean)
    extra = '' if r.get('error') else \
        f'rejected unset_stamp {r["diag_delta"].get("rejected_unset_stamp", 0)}/{r["sent"]}'
    add_row(bench, 'stamp 0 every cycle', r, clean, extra)


def fam_stamp_once(bench):
    """Family 4: one range stamped 0, separately one 5 s stale, once a second."""
    a = bench.args
    clean = clean_row(bench, 'clean')
    pair = bench.pairs[5]
    for label, fn, reason in (('stamp 0', lambda now: 0, 'unset_stamp'),
                              ('5 s stale', lambda now: now - 5 * NS, 'stamp_jump')):
        print(f'--- 4 stamp_once: a copy of {pair} {label}, once a second', flush=True)
        r = bench.stream(f'once_{reason}', a.seconds,
                         copy_faults(pair, 1.0, a.seconds, fn, reason))
        report_stream(r, clean)
        extra = '' if r.get('error') else \
            f'rejected {reason} {r["diag_delta"].get("rejected_" + reason, 0)}/{r["sent"]}'
        add_row(bench, f'{label} 1/s', r, clean, extra)
    n = len(bench.pairs) // 2 + 1
    print(f'--- 4 stamp_once (probe): a burst of {n} stale copies on {n} distinct pairs once a '
          'second, 4 stamped 5 s back and 3 at 1000 s (votes for two different timelines)',
          flush=True)
    r = bench.stream('votes', a.seconds, vote_faults(bench.pairs, a.seconds))
    report_stream(r, clean)
    extra = '' if r.get('error') else \
        (f'clock resets {r["diag_delta"].get("clock_resets", 0)} for {round(a.seconds)} '
         'bursts of disagreeing votes')
    add_row(bench, f'{n} mixed stale votes 1/s', r, clean, extra)


def fam_future(bench):
    """Family 5: one range stamped 0.9 s in the future, once a second."""
    a = bench.args
    clean = clean_row(bench, 'clean')
    pair = bench.pairs[7]
    print(f'--- 5 future: a copy of {pair} stamped 0.9 s ahead, once a second', flush=True)
    r = bench.stream('future', a.seconds, copy_faults(pair, 1.0, a.seconds,
                                                      lambda now: now + int(0.9 * NS),
                                                      'future_stamp'))
    report_stream(r, clean)
    extra = '' if r.get('error') else \
        f'rejected future_stamp {r["diag_delta"].get("rejected_future_stamp", 0)}/{r["sent"]}'
    add_row(bench, '0.9 s future 1/s', r, clean, extra)


def rotation_summary(s: dict) -> str:
    """Return the rotation error and sigma figures of a score."""
    if not s.get('scored'):
        return 'no scored pose'
    e, g = np.array(s['rot_err_deg']), np.array(s['rot_sigma_deg'])
    return (f'rotation error median {np.median(e):.2f} deg, max {e.max():.2f} deg; published '
            f'rotation sigma median {np.median(g):.2f} deg, max {g.max():.2f} deg')


def fam_imu(bench):
    """Family 6: one absurd tracked/imu acceleration (3.4e38, then 1e300), IMU on."""
    a = bench.args
    clean = clean_row(bench, 'clean_imu')
    if not clean.get('error'):
        print(f'  clean with IMU : {rotation_summary(clean["score"])}; priors used '
              f'{clean["priors_used"]}')
    for value in (3.4e38, 1e300):
        print(f'--- 6 imu: one tracked/imu linear_acceleration ({value:g}, 0, 0), then '
              f'{a.seconds:g} s', flush=True)
        r = bench.stream(f'imu{value:g}', a.seconds, imu_fault(value),
                         sim_params=IMU_ON)
        report_stream(r, clean)
        extra = ''
        if not r.get('error'):
            print(f'  rotation       : {rotation_summary(r["score"])}; priors used '
                  f'{r["priors_used"]}')
            series = per_second(r)
            if series:
                print(f'  per 2 s        : max rotation error (deg) {series}')
            s = r['score']
            extra = (f'rejected imu {rejected_total(r["diag_delta"], "rejected_imu")}/'
                     f'{r["sent"]}; rot err max {max(s["rot_err_deg"] or [math.nan]):.2f} '
                     f'deg, sigma max {max(s["rot_sigma_deg"] or [math.nan]):.2f} deg')
        add_row(bench, f'imu accel {value:g}', r, clean, extra)


def per_second(r) -> str:
    """Return the largest rotation error of each 2 s of the window (from the score)."""
    s = r['score']
    if not s.get('scored'):
        return ''
    n = len(s['rot_err_deg'])
    bins = max(1, int(round(s['seconds'] / 2)))
    parts = np.array_split(np.array(s['rot_err_deg']), min(bins, n))
    return ' '.join(f'{p.max():.1f}' for p in parts if p.size)


def fam_wrong(bench):
    """Family 7: ranges -0.0 and 1e6 m on a valid pair (min 0, max 1e7), once a second."""
    a = bench.args
    clean = clean_row(bench, 'clean')
    pair = bench.pairs[3]
    for value in (-0.0, 1e6, None):
        if value is None:
            print(f'--- 7 wrong (control): a correct extra range on {pair} (a copy of its '
                  'latest, stamped now), once a second', flush=True)
            r = bench.stream('extra_copy', a.seconds, extra_copy_faults(pair, a.seconds))
        else:
            print(f'--- 7 wrong: range {value!r} m on {pair} (min_range 0, max_range 1e7), '
                  'once a second', flush=True)
            r = bench.stream(f'wrong{value:g}', a.seconds, wrong_faults(pair, value, a.seconds))
        report_stream(r, clean)
        extra = ''
        if not r.get('error'):
            d = r['diag_delta']
            extra = (f'rejected {rejected_total(d)}, gated {rejected_total(d, "gated_")}, '
                     f'excluded {rejected_total(d, "excluded_")}, skipped '
                     f'{rejected_total(d, "skipped_")}')
        add_row(bench, 'correct extra range 1/s' if value is None else f'range {value!r} 1/s',
                r, clean, extra)


def fam_topic_fuzz(bench):
    """Family 8: random hostile messages on each input topic."""
    a = bench.args
    count, rate = a.topic_fuzz_count, 500.0
    specs = (('uwb/ranges', fuzz_range_topic(bench.pairs), ('ranges',), (), 'clean'),
             ('host/imu', fuzz_imu_topic('host'), ('imu',), IMU_ON, 'clean_imu'),
             ('tracked/imu', fuzz_imu_topic('tracked'), ('imu',), IMU_ON,
              'clean_imu'),
             ('uwb/prior', fuzz_prior_topic(), ('truth',), (), 'clean'),
             ('host/odom', fuzz_odom_topic('host'), ('odom',), ODOM_ON, 'clean_odom'),
             ('tracked/odom', fuzz_odom_topic('tracked'), ('odom',), ODOM_ON, 'clean_odom'))
    for topic, make, needs, sim_params, ref in specs:
        clean = clean_row(bench, ref)
        f = Faults(rate, count, make, needs)
        print(f'--- 8 topic_fuzz: {count} random hostile messages on {topic} at {rate:g}/s'
              + (f' (sim {sim_params})' if sim_params else ''), flush=True)
        r = bench.stream(f'fuzz_{topic.replace("/", "_")}', max(a.seconds, f.seconds), f,
                         sim_params=sim_params)
        report_stream(r, clean)
        extra = ''
        if not r.get('error'):
            if 'odom' in topic:
                print(f'  fusion         : {r["fusion"]}')
            d = r['diag_delta']
            extra = f'rejected {rejected_total(d)}/{r["sent"]}, alive {r["alive"]}'
            if r['callback_errors']:
                extra += f', callback errors {r["callback_errors"]}'
        add_row(bench, f'fuzz {topic}', r, clean, extra)


def fam_load(bench):
    """Family 9: 10x the nominal rate: RSS growth, in-node p99, poses lost."""
    a = bench.args
    seconds = a.load_seconds
    print(f'--- 9 load: sim_ranges at 100 epochs/s for {seconds:g} s (warm-up 5 s)', flush=True)
    r = bench.stream('load', seconds, sim_params={'rate': 100.0}, warm=5.0)
    report_stream(r)
    extra = ''
    if not r.get('error'):
        s = r['score']
        lat = r['latency_p99']
        lost = r['truth_epochs'] - s['n']
        print(f'  load           : {s["n"]} poses for {r["truth_epochs"]} simulated epochs '
              f'({r["truth_epochs"] / s["seconds"]:.1f}/s of the nominal 100) '
              f'({lost} lost); in-node latency p99 (/diagnostics) last '
              f'{lat[-1] if lat else math.nan:.2f} ms, max {max(lat or [math.nan]):.2f} ms; '
              f'RSS growth {(r["rss1"] - r["rss0"]) / 1024:+.2f} MiB over {seconds:g} s')
        extra = (f'RSS {(r["rss1"] - r["rss0"]) / 1024:+.1f} MiB, p99 '
                 f'{max(lat or [math.nan]):.2f} ms, lost {lost}/{r["truth_epochs"]}')
    # Beside the epochs the simulator managed to send (on 2 slow cores it falls short of 100).
    sim_rate = r['truth_epochs'] / r['score']['seconds'] if not r.get('error') else 0.0
    add_row(bench, 'load 100 Hz', r, {'nominal': sim_rate}, extra)


def wait_pose_after(ex, rec, stamp: int, timeout: float, proc=None) -> float:
    """Spin until a pose stamped after `stamp` arrives; return when (monotonic) or NaN."""
    def seen():
        return any(p[1] > stamp for p in rec.poses[-50:])
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if seen():
            return next(p[0] for p in rec.poses if p[1] > stamp)
        if proc is not None and proc.poll() is not None:
            return math.nan
        ex.spin_once(timeout_sec=0.01)
    return math.nan


def fam_restart(bench):
    """Family 10: kill / stop and restart sim_ranges, then the estimator; time to a pose."""
    a = bench.args
    procs = Processes('restart')
    node, rec, ex = bench.session('restart')
    times = {}
    after = []
    try:
        sim = procs.start('sim_ranges', bench.install.sim_command())
        est = procs.start('estimator', bench.install.estimator_command())
        if not bench.spin(ex, 90.0, lambda: bool(rec.poses)):
            raise RuntimeError('no first pose within 90 s')
        for rep in range(a.restart_reps):
            for who in ('sim_ranges', 'estimator'):
                for sig in (signal.SIGKILL, signal.SIGINT):
                    bench.spin(ex, 3.0)
                    old = sim if who == 'sim_ranges' else est
                    t_kill = time.monotonic()
                    Processes.end(old, sig)
                    t_restart = time.monotonic()
                    stamp = rec.now()
                    if who == 'sim_ranges':
                        sim = procs.start('sim_ranges', bench.install.sim_command())
                        proc = sim
                    else:
                        est = procs.start('estimator', bench.install.estimator_command())
                        proc = est
                    t = wait_pose_after(ex, rec, stamp, 30.0,
                                        est if who == 'sim_ranges' else proc)
                    key = f'{who} {signal.Signals(sig).name}'
                    times.setdefault(key, []).append((t - t_restart, t - t_kill))
                    # The poses of the next 3 s against the (restarted) truth.
                    t_score = time.monotonic()
                    bench.spin(ex, 3.0)
                    after.append(score(rec, t_score, time.monotonic(), stamp))
                    tr, tk = times[key][-1]
                    print(f'  {key:20s}: first pose {tr:.2f} s after the restart ({tk:.2f} s '
                          f'after the {signal.Signals(sig).name}); poses of the next 3 s: '
                          f'max sigma {fmt_sigma(after[-1])}', flush=True)
        alive = est.poll() is None
    except RuntimeError as exc:
        print(f'  ERROR: {exc}')
        alive = False
    finally:
        bench.close(node, ex)
        procs.stop()
    sig = [s for s in after if s.get('scored')]
    r = {'name': 'restart', 'error': None if times else 'no restart measured',
         'score': {'n': None, 'seconds': 1.0, 'scored': sum(s['scored'] for s in sig),
                   'max_sigma': max([s['max_sigma'] for s in sig] or [math.nan]),
                   'beyond': sum(s['beyond'] for s in sig)}, 'alive': alive}
    for n, (key, vals) in enumerate(times.items()):
        add_row(bench, f'restart {key}', r if n == 0 else {'name': key, 'error': None}, None,
                'first pose ' + '/'.join(f'{v[0]:.2f}' for v in vals) + ' s after restart'
                + (' (sigma columns: the 3 s after every restart)' if n == 0 else ''))


def readonly_probe(ro: Path) -> Optional[str]:
    """Return None if a private mount namespace can remount `ro` read-only, else why not."""
    script = ('mount --bind "$0" "$0" && mount -o remount,bind,ro "$0" && '
              'if touch "$0/.probe" 2>/dev/null; then echo writable; else echo ro; fi')
    try:
        out = subprocess.run(['unshare', '-m', 'sh', '-c', script, str(ro)],
                             capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f'unshare: {exc}'
    if out.returncode != 0 or out.stdout.strip() != 'ro':
        return (out.stderr.strip().splitlines() or [out.stdout.strip() or 'failed'])[-1]
    return None


def start_once(bench, tag: str, est_cmd: list, env: dict, timeout: float = 60.0,
               sim_params: Optional[dict] = None, follow: float = 0.0) -> dict:
    """
    Start sim_ranges and an estimator together; return the first pose time and the log.

    follow: keep receiving poses this long after the first one (their times: 'pose_times').
    """
    procs = Processes(tag)
    node, rec, ex = bench.session(tag, copy_ranges=True)
    out = {'first_pose_s': math.nan, 'first_range_s': math.nan, 'ready_s': math.nan}
    try:
        t0, wall0 = time.monotonic(), time.time()
        procs.start('sim_ranges', bench.install.sim_command(sim_params))
        est = procs.start('estimator', est_cmd, env)
        bench.spin(ex, timeout, lambda: bool(rec.poses) or est.poll() is not None)
        if rec.poses:
            out['first_pose_s'] = rec.poses[0][0] - t0
            if follow > 0.0:
                bench.spin(ex, follow)
                out['pose_times'] = [p[0] - t0 for p in rec.poses]
                out['window_s'] = follow
        if rec.first_range is not None:
            out['first_range_s'] = rec.first_range - t0
        out['exit'] = est.poll()
    finally:
        bench.close(node, ex)
        procs.stop()
        out['log'] = procs.log(procs.procs[-1]) if procs.procs else ''
    # The estimator's "compiled kernels ready" log line is stamped with the wall clock.
    m = re.search(r'\[(\d+\.\d+)\] \[estimator\]: .*compiled kernels ready', out['log'])
    if m:
        out['ready_s'] = float(m.group(1)) - wall0
    return out


def log_line(log: str, pattern: str) -> str:
    """Return the first log line matching a regular expression, trimmed, or ''."""
    for line in log.splitlines():
        if re.search(pattern, line):
            return line.split(']: ', 1)[-1].strip()[:220]
    return ''


def fam_startup(bench):
    """Family 11: first pose after start: warm writable, read-only installs, cold compile."""
    a = bench.args
    inst = bench.install
    results = {}

    def record(key, res):
        results.setdefault(key, []).append(res['first_pose_s'])
        ready = log_line(res['log'], r'compiled kernels ready in')
        ready = re.search(r'ready in ([0-9.]+) s', ready)
        note = (f' (first sim range {res["first_range_s"]:.2f} s, estimator node ready '
                f'{res["ready_s"]:.2f} s'
                + (f' of which kernels {ready.group(1)} s' if ready else '') + ')')
        if math.isnan(res['first_pose_s']):
            note += f'; no pose (exit {res.get("exit")}): ' + \
                (res['log'].strip().splitlines() or [''])[-1][:200]
        print(f'  {key:38s}: first pose {res["first_pose_s"]:.2f} s{note}; load average '
              f'{os.getloadavg()[0]:.1f}', flush=True)

    print('--- 11 startup: first pose after start, warm cache, writable install', flush=True)
    for _ in range(a.startup_reps):
        res = start_once(bench, 'start_rw', inst.estimator_command(), dict(os.environ))
        record('warm, writable install', res)
    top = Path(tempfile.mkdtemp(prefix='bench_faults_ro_'))
    try:
        ro = top / 'ro'
        shutil.copytree(inst.base, ro / 'install', symlinks=True)
        (ro / 'home').mkdir()
        why = readonly_probe(ro)
        if why is not None:
            print(f'  read-only install: skipped ({why})')
            results['read-only'] = [math.nan]
        else:
            copy_inst = Install(ro / 'install')
            wrap = ['unshare', '-m', 'sh', '-c', 'mount --bind "$0" "$0" && '
                    'mount -o remount,bind,ro "$0" && cd / && exec "$@"', str(ro)]
            cmd = wrap + copy_inst.estimator_command()
            home_a = top / 'home_rw'
            home_a.mkdir()
            env_a = copy_inst.environment(inst)
            env_a.pop('XDG_CACHE_HOME', None)
            env_a.pop('NUMBA_CACHE_DIR', None)
            env_a['HOME'] = str(home_a)
            print('--- 11 startup: read-only install (private mount namespace), HOME a '
                  'writable temp dir', flush=True)
            for k in range(max(2, a.startup_reps)):
                key = 'read-only, HOME writable: ' + (f'start {k + 1}' if k else '1st start')
                record(key, start_once(bench, 'start_ro_a', cmd, env_a))
            cached = list((home_a / '.cache').rglob('*.nbi')) if (home_a / '.cache').exists() \
                else []
            print(f'  (the user cache under HOME holds {len(cached)} numba index files)')
            print('--- 11 startup: read-only install, HOME read-only (inside the mount)',
                  flush=True)
            tmp_b = top / 'tmp_b'
            tmp_b.mkdir()
            env_b = dict(env_a, HOME=str(ro / 'home'), TMPDIR=str(tmp_b))
            env_b.pop('ROS_LOG_DIR', None)
            res = start_once(bench, 'start_ro_b0', cmd, env_b, timeout=20.0)
            record('read-only, HOME read-only, no ROS_LOG_DIR', res)
            env_b['ROS_LOG_DIR'] = str(top / 'roslog_b')
            for k in range(max(2, a.startup_reps)):
                key = 'read-only, HOME read-only: ' + (f'start {k + 1}' if k else '1st start')
                record(key, start_once(bench, 'start_ro_b', cmd, env_b))
            private = list(tmp_b.rglob('*.nbi'))
            print(f'  (the private TMPDIR cache holds {len(private)} numba index files)')
    finally:
        shutil.rmtree(top, ignore_errors=True)
    # The default sim (no odometry: the estimator's fusion runs per epoch); and, beside it,
    # sim odometry on, where the fusion window runs and uses kernels of its own.
    # One cold start, with sim odometry on: its log times the announced compile (the first
    # pose comes right after it, solved per epoch) and the poses after the first show what
    # the fusion window's own kernels cost when they are not compiled yet.
    for key, sim_params in (('cold cache, sim odometry on', ODOM_ON),):
        print(f'--- 11 startup: {key} (NUMBA_CACHE_DIR an empty temp dir, writable install)',
              flush=True)
        cache = Path(tempfile.mkdtemp(prefix='bench_faults_numba_'))
        try:
            env = dict(os.environ, NUMBA_CACHE_DIR=str(cache))
            follow = 15.0 if a.quick else 45.0
            res = start_once(bench, 'start_cold', inst.estimator_command(), env, timeout=600.0,
                             sim_params=sim_params, follow=follow)
            record(key, res)
            announced = log_line(res['log'], r'compiling the numerical kernels')
            done = log_line(res['log'], r'kernels compiled in')
            print(f'  announced      : {announced or "(no announcement in the log)"}')
            print(f'  reported       : {done or "(no completion line in the log)"}')
            times = res.get('pose_times', [])
            if times:
                gaps = np.diff(times)
                print(f'  after the first: {len(times) - 1} more poses in {follow:g} s '
                      f'({(len(times) - 1) / follow:.2f}/s), longest gap between poses '
                      f'{gaps.max() if gaps.size else math.nan:.2f} s')
            m_ann = re.search(r'about (\d+) s', announced)
            m_done = re.search(r'compiled in (\d+) s', done)
            results[f'detail {key}'] = (m_ann.group(1) if m_ann else '?',
                                        m_done.group(1) if m_done else '?')
        finally:
            shutil.rmtree(cache, ignore_errors=True)
    rows = {}
    for key, vals in results.items():
        if key.startswith('detail '):
            rows[key[7:]] += f'; compile announced {vals[0]} s, took {vals[1]} s (log)'
            continue
        # Starts that share a key but for the first one (1st start, start 2, ...) share a row.
        short = re.sub(r': (1st )?start( \d+)?$', '', key)
        text = '/'.join(f'{v:.2f}' for v in vals)
        rows[short] = (rows[short] + ' / ' + text) if short in rows else \
            f'first pose {text} s after start'
    for key, text in rows.items():
        add_row(bench, key.replace('read-only', 'ro').replace('HOME', 'home')
                .replace(', no ROS_LOG_DIR', ' no LOG_DIR'), {'name': key, 'error': None},
                None, text)


def odom_faults(robot, seconds, x=None, ahead=0.0, dx=0.0, dyaw=0.0):
    """Return one copy of the latest odometry a second: x set, moved, turned or stamped ahead."""
    def make(k, rec, now, rng):
        base = rec.latest_odom.get(robot)
        if base is None:
            return None
        m = copy.deepcopy(base)
        set_stamp(m.header, now + int(ahead * NS))
        if x is not None:
            m.pose.pose.position.x = x
        m.pose.pose.position.x += dx
        if dyaw:
            o = m.pose.pose.orientation           # turned by dyaw about the odometry's z
            c, s = math.cos(dyaw / 2.0), math.sin(dyaw / 2.0)
            o.x, o.y, o.z, o.w = (c * o.x - s * o.y, c * o.y + s * o.x, c * o.z + s * o.w,
                                  c * o.w - s * o.z)
        return f'{robot}_odom', m, 'odom'
    return Faults(1.0, round(seconds), make, needs=('odom',))


def fam_probes(bench):
    """Family 12 (probes): plausible but wrong priors and odometry, once a second."""
    a = bench.args
    clean = clean_row(bench, 'clean')
    for label, kw in (('50 m off in x', {'offset': 50.0}),
                      ('at the truth, covariance x 1e-300', {'scale': 1e-300})):
        print(f'--- 12 probes: one uwb/prior a second, {label} (sigmas 0.5, 0.5, 0.2 m, '
              '0.22 rad otherwise)', flush=True)
        r = bench.stream('prior_probe', a.seconds, prior_faults(a.seconds, **kw))
        report_stream(r, clean)
        extra = ''
        if not r.get('error'):
            d = r['diag_delta']
            extra = (f'prior rejected {rejected_total(d, "rejected_prior")}/{r["sent"]}, '
                     f'skipped {rejected_total(d, "skipped_")}')
        add_row(bench, 'prior 50 m off 1/s' if 'offset' in kw else 'prior cov x 1e-300 1/s', r,
                clean, extra)
    clean = clean_row(bench, 'clean_odom')
    for label, kw in (('x = 1e30 m', {'x': 1e30}), ('stamped 0.9 s ahead', {'ahead': 0.9}),
                      ('5 m off in x, stamped now', {'dx': 5.0}),
                      ('turned 0.15 rad, stamped now', {'dyaw': 0.15}),
                      ('turned 0.4 rad, stamped now', {'dyaw': 0.4})):
        print(f'--- 12 probes: one tracked/odom a second (a copy of the latest), {label}; sim '
              'odometry on (the fusion window)', flush=True)
        r = bench.stream('odom_probe', a.seconds, odom_faults('tracked', a.seconds, **kw),
                         sim_params=ODOM_ON)
        report_stream(r, clean)
        extra = ''
        if not r.get('error'):
            d = r['diag_delta']
            extra = (f'odometry rejected {rejected_total(d, "rejected_odom")}, callback errors '
                     f'{sum(numeric(r["callback_errors"]).values()) or 0}, unscored (bad '
                     f'covariance) {r["score"]["bad_cov"]}')
        add_row(bench, {'x': 'odom x=1e30 1/s', 'ahead': 'odom 0.9 s ahead 1/s',
                        'dx': 'odom 5 m off 1/s',
                        'dyaw': f'odom turned {kw.get("dyaw")} rad 1/s'}[next(iter(kw))],
                r, clean, extra)


FAMILIES = [
    ('nan', fam_nan), ('fuzz', fam_fuzz), ('stamp0_cycle', fam_stamp0_cycle),
    ('stamp_once', fam_stamp_once), ('future', fam_future), ('imu', fam_imu),
    ('wrong', fam_wrong), ('topic_fuzz', fam_topic_fuzz), ('load', fam_load),
    ('restart', fam_restart), ('startup', fam_startup), ('probes', fam_probes),
]


# ----------------------------------------------------------------------------- the table
def table(bench) -> None:
    """Print the summary table."""
    print()
    print('=' * 122)
    head = (f'{"family":28s} {"poses/s vs clean":>19s} {"of epochs":>9s} '
            f'{"max sigma (clean)":>17s} {"> 3 sigma (clean)":>18s}  extra')
    print(head)
    print('-' * 122)
    for family, r, clean, extra in bench.rows:
        if r.get('error'):
            print(f'{family:28s} ERROR: {r["error"]}')
            continue
        s = r.get('score', {})
        rate = sigma = beyond = share = '-'
        if 'truth_epochs' in r and s.get('n') is not None:
            share = f'{s["n"]}/{r["truth_epochs"]}'
        cs = clean.get('score') if isinstance(clean, dict) and not clean.get('error') else None
        if s.get('n') is not None and s.get('seconds'):
            v = s['n'] / s['seconds']
            if cs:
                cv = cs['n'] / cs['seconds']
                rate = f'{v:.2f}/{cv:.2f}' + (f' {100 * v / cv:3.0f}%' if cv > 0 else ' -')
            elif isinstance(clean, dict) and 'nominal' in clean:
                rate = f'{v:.2f}/{clean["nominal"]:.2f} {100 * v / clean["nominal"]:3.0f}%'
            else:
                rate = f'{v:.2f}'
        if s.get('scored'):
            sigma = fmt_num(s['max_sigma'])
            if cs and cs.get('scored'):
                sigma += f' ({cs["max_sigma"]:.1f})'
            beyond = f'{s["beyond"]}/{s["scored"]}'
            if cs and cs.get('scored'):
                beyond += f' ({cs["beyond"]}/{cs["scored"]})'
        print(f'{family:28s} {rate:>19s} {share:>9s} {sigma:>17s} {beyond:>18s}  {extra}')
    print('=' * 122)
    print('poses/s vs clean: this window and the clean run of the same length beside it; of '
          'epochs: poses received / ground-truth epochs the simulator published in the window; '
          'max sigma: the largest sqrt(e^T P^-1 e) of a pose; > 3 sigma: poses with e^T P^-1 e '
          f'> {CHI2_6_3SIGMA} (chi-square(6) at 0.9973), of the poses scored.')


def main() -> int:
    """Run the chosen families and print their figures and the summary table."""
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument('--only', metavar='NAME[,NAME]', help='families by name or number (see '
                    '--list)')
    ap.add_argument('--list', action='store_true', help='list the families and exit')
    ap.add_argument('--seconds', type=float, help='window per family (default 20, quick 8)')
    ap.add_argument('--quick', action='store_true', help='shorter windows and counts')
    ap.add_argument('--fuzz-count', type=int, help='family 2 (default 12000, quick 4000)')
    ap.add_argument('--topic-fuzz-count', type=int, help='family 8, per topic (default '
                    '10000, quick 3000)')
    ap.add_argument('--load-seconds', type=float, help='family 9 (default 60, quick 20)')
    ap.add_argument('--install', help='the colcon install to test (default: the sourced '
                    'one)')
    ap.add_argument('--odometry', action='store_true',
                    help='every run with both odometries (the estimator then runs its window, '
                    'the default fusion, instead of solving each epoch alone)')
    ap.add_argument('--seed', type=int, default=1)
    args = ap.parse_args()
    if args.list:
        for k, (name, fn) in enumerate(FAMILIES, 1):
            print(f'{k:2d} {name:14s} {fn.__doc__}')
        return 0
    q = args.quick
    args.seconds = args.seconds or (8.0 if q else 20.0)
    args.fuzz_count = args.fuzz_count or (4000 if q else 12000)
    args.topic_fuzz_count = args.topic_fuzz_count or (3000 if q else 10000)
    args.load_seconds = args.load_seconds or (20.0 if q else 60.0)
    args.restart_reps = 1 if q else 2
    args.startup_reps = 2 if q else 3
    chosen = []
    for item in (args.only.split(',') if args.only else [n for n, _ in FAMILIES]):
        item = item.strip()
        match = [f for k, f in enumerate(FAMILIES, 1) if item in (f[0], str(k))]
        if not match:
            print(f'error: --only: no family {item!r} (see --list)', file=sys.stderr)
            return 2
        chosen += [m for m in match if m not in chosen]
    install = Install(Path(args.install) if args.install else find_install())
    if args.odometry:
        install.base_sim = dict(ODOM_ON)
    if not Path(install.exe('estimator')).exists():
        print(f'error: no estimator under {install.base}; build and source an install',
              file=sys.stderr)
        return 2
    rclpy.init()
    bench = Bench(args, install)
    # The clean reference is as long as the longest window that is set beside it.
    bench.clean_seconds = max([args.seconds]
                              + ([args.fuzz_count / 500.0] if ('fuzz', fam_fuzz) in chosen
                                 else [])
                              + ([args.topic_fuzz_count / 500.0]
                                 if ('topic_fuzz', fam_topic_fuzz) in chosen else []))
    print(f'install {install.base}; ROS_DOMAIN_ID {os.environ["ROS_DOMAIN_ID"]} (localhost '
          f'only); window {args.seconds:g} s; logs in {LOG_ROOT}')
    t_all = time.monotonic()
    try:
        for name, fn in chosen:
            t = time.monotonic()
            fn(bench)
            print(f'  ({name}: {time.monotonic() - t:.0f} s)', flush=True)
    except KeyboardInterrupt:
        print('interrupted: the table so far')
    finally:
        table(bench)
        print(f'total {time.monotonic() - t_all:.0f} s')
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
