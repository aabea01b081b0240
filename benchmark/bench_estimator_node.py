"""
Benchmark the installed estimator node: throughput, latency and CPU, one or N robots.

Run inside the built environment (tools/env.sh sourced):

    python benchmark/bench_estimator_node.py                       # paper layout, 100 epochs/s
    python benchmark/bench_estimator_node.py --layout hexagon --rate 25 --robots 3 --compare
    python benchmark/bench_estimator_node.py --fastdds-profile config/fastdds_discovery.xml
    python benchmark/bench_estimator_node.py --seconds 2 --join-after 1   # start-up only

It starts install/uwb_relpose/lib/uwb_relpose/estimator with a generated layout file and the
installed estimator params (as `ros2 run` would), feeds it `rate` epochs/s per robot (burst,
noisy, from poses on a slow circle, robot k a third of a turn from robot k-1) and measures:
the pose rate and poses received vs epochs sent, the latency from publishing an epoch's last
range to receiving its pose (in this process, over DDS on loopback), the in-node latency (last
range taken -> pose published, from /diagnostics) and the estimators' CPU share from /proc.

Layouts: `paper` (4 anchors x 3 tags: 12 ranges per epoch) and `hexagon` (the flat 6 x 6
hexagon of radius 0.32 m of a public data set: 36 ranges). With --robots N the N robots are
tracked by one estimator node (the multi-robot layout); --compare also runs N single-robot
nodes (one per robot, each in its own namespace) on the same feed and prints both CPU figures.
--odometry adds both robots' odometry, so the estimators run the window over time:

    python benchmark/bench_estimator_node.py --layout hexagon --rate 10 --robots 3 --odometry
"""

import argparse
import os
from pathlib import Path
import signal
import subprocess
import sys
import tempfile
import time
from typing import Optional

import numpy as np
import yaml

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', str(150 + os.getpid() % 50))

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402, I100
from geometry_msgs.msg import PoseWithCovarianceStamped  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
import rclpy  # noqa: E402
from sensor_msgs.msg import Range  # noqa: E402

from uwb_relpose import Layout  # noqa: E402
from uwb_relpose.core import geometry  # noqa: E402
from uwb_relpose.core.model import predict_ranges  # noqa: E402
from uwb_relpose.ros import node_common as nc  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def paper_layout(prefix: str = '') -> Layout:
    """Return the reference paper's layout (tetrahedron of anchors, triangle of tags)."""
    base = Layout.regular(2.5, 2.5)
    return Layout([prefix + t for t in base.tag_ids], base.tags, base.anchor_ids, base.anchors)


def hexagon_layout(prefix: str = '') -> Layout:
    """Return the flat hexagon of the public data set: 6 radios per robot, 0.32 m radius."""
    ang = np.arange(6) * np.pi / 3
    hexa = np.stack([0.32 * np.cos(ang), 0.32 * np.sin(ang), 0 * ang], -1)
    return Layout([f'{prefix}t{i}' for i in range(6)], hexa, [f'a{i}' for i in range(6)], hexa)


LAYOUTS = {'paper': (paper_layout, 10.0), 'hexagon': (hexagon_layout, 4.0)}   # radius (m)


def cpu_seconds(pid: int) -> float:
    """Return utime + stime of a process in seconds."""
    fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def write_params(path: Path, layouts: dict, fleet: bool) -> None:
    """Write a layout params file: the multi-robot layout, or one robot's single layout."""
    first = next(iter(layouts.values()))
    params = {'anchor_ids': list(first.anchor_ids),
              'anchor_positions': [float(v) for v in first.anchors.ravel()]}
    if fleet:
        params['robots'] = list(layouts)
        for name, lay in layouts.items():
            params[name] = {'tag_ids': list(lay.tag_ids),
                            'tag_positions': [float(v) for v in lay.tags.ravel()]}
    else:
        params.update(first.to_parameters())
    path.write_text(yaml.safe_dump({'/**': {'ros__parameters': params}}))


def start_estimators(install: Path, layouts: dict, fleet: bool, tmp: Path,
                     profile: Optional[str] = None):
    """Start one N-robot estimator, or one single-robot estimator per robot (namespaced)."""
    exe = install / 'uwb_relpose/lib/uwb_relpose/estimator'
    share = install / 'uwb_relpose/share/uwb_relpose/config'
    wrap = [sys.executable, '-m', 'cProfile', '-o', profile] if profile else []
    procs = []
    groups = [layouts] if fleet else [{k: v} for k, v in layouts.items()]
    for n, group in enumerate(groups):
        f = tmp / f'layout_{"fleet" if fleet else n}.yaml'
        write_params(f, group, fleet and len(layouts) > 1)
        ns = [] if fleet and len(layouts) > 1 else ['-r', f'__ns:=/{next(iter(group))}']
        procs.append(subprocess.Popen(wrap + [str(exe), '--ros-args', '--params-file', str(f),
                                              '--params-file', str(share / 'estimator.yaml'),
                                              '--params-file',
                                              str(share / 'sim_estimator.yaml'),
                                              '--log-level', 'warn', *ns]))
    return procs


def run(args, install: Path, fleet: bool) -> dict:
    """Feed the estimator(s) for args.seconds and return the measured figures."""
    make, radius = LAYOUTS[args.layout]
    names = [f'robot{k + 1}' for k in range(args.robots)]
    layouts = {name: make(f'r{k + 1}') for k, name in enumerate(names)}
    tmp = Path(tempfile.mkdtemp(prefix='bench_est_'))
    one_topic = fleet and args.robots > 1
    # One robot in "fleet" mode is the classic single-robot node, namespaced like the rest.
    if args.join_after > 0:
        # The estimators join a running system: this process's participant exists first.
        rclpy.init()
        node = rclpy.create_node('bench_feeder')
        time.sleep(args.join_after)
    t_start = time.perf_counter()
    procs = start_estimators(install, layouts, fleet, tmp, args.profile)
    if args.join_after <= 0:
        rclpy.init()
        node = rclpy.create_node('bench_feeder')
    qos = nc.ranges_qos(sum(lay.m * lay.n for lay in layouts.values()))
    if one_topic:
        shared = node.create_publisher(Range, 'uwb/ranges', qos)
        pubs = {name: shared for name in names}
    else:
        pubs = {name: node.create_publisher(Range, f'{name}/uwb/ranges', qos)
                for name in names}
    odom_pubs = {}                  # (name, 'host' | 'tracked') -> publisher
    if args.odometry:
        for name in names:
            host = 'host/odom' if one_topic else f'{name}/host/odom'
            odom_pubs[(name, 'host')] = node.create_publisher(Odometry, host, 10)
            odom_pubs[(name, 'tracked')] = node.create_publisher(Odometry,
                                                                 f'{name}/tracked/odom', 10)
    odom_msg = Odometry()
    first = {}                      # name -> the relative pose at the first epoch
    sent_at, latencies, received = {}, [], {name: 0 for name in names}
    first_pose = []

    def on_pose(name, msg):
        t = time.perf_counter()
        if not first_pose:
            first_pose.append(t - t_start)
        # The pose is stamped with its ranges' mean time. An epoch that lost a range at the
        # start straddles two bursts ever after (the ranges of one burst, the rest of the
        # next: all_pairs completes it when every pair is new), so its stamp lies between
        # them: the burst that completed it is the first one sent at or after that stamp.
        stamp = nc.to_nanoseconds(msg.header.stamp)
        sent = [st for (n, st) in sent_at if n == name and st >= stamp]
        if sent:
            latencies.append(t - sent_at[(name, min(sent))])
            for key in [k for k in sent_at if k[0] == name and k[1] <= min(sent)]:
                del sent_at[key]
        received[name] += 1

    for name in names:
        node.create_subscription(PoseWithCovarianceStamped, f'{name}/uwb/pose',
                                 lambda m, name=name: on_pose(name, m), 1000)
    diag = {}

    def on_diag(msg):
        for s in msg.status:
            diag[s.name] = {kv.key: kv.value for kv in s.values}

    node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, 10)
    ex = nc.make_executor()
    ex.add_node(node)
    rng = np.random.default_rng(0)
    msgs = {}
    for name, lay in layouts.items():
        frame_ids = [f'{t}:{a}' for t in lay.tag_ids for a in lay.anchor_ids]
        msgs[name] = [Range(min_range=0.0, max_range=100.0, variance=0.0025) for _ in frame_ids]
        for m, f in zip(msgs[name], frame_ids):
            m.header.frame_id = f
    figures = {}
    try:
        deadline = time.monotonic() + 20.0
        every = list(pubs.values()) + list(odom_pubs.values())
        while time.monotonic() < deadline and not all(
                p.get_subscription_count() > 0 for p in every):
            ex.spin_once(timeout_sec=0.05)
        if not all(p.get_subscription_count() > 0 for p in every):
            raise RuntimeError('the estimator(s) did not subscribe within 20 s')
        t_ready = time.perf_counter() - t_start
        period = 1.0 / args.rate
        n_epochs = int(args.seconds * args.rate)
        warm = int(args.rate)                          # 1 s of warm-up is not measured
        cpu0 = wall0 = None
        t_next = time.perf_counter()
        for k in range(n_epochs + warm):
            if k == warm:
                cpu0 = sum(cpu_seconds(p.pid) for p in procs)
                wall0 = time.perf_counter()
                recv0 = dict(received)
                latencies.clear()
            stamp = node.get_clock().now().nanoseconds
            for n, (name, lay) in enumerate(layouts.items()):
                ang = 0.1 * k * period + 2.0 * np.pi * n / args.robots
                pos = np.array([radius * np.cos(ang), radius * np.sin(ang), 1.0])
                rot = geometry.so3_exp(np.array([0.0, 0.0, ang + 1.5]))
                if args.odometry:
                    # The host stands at its odometry origin, the tracked robot's odometry
                    # is its motion since the first epoch: exactly the relative motion.
                    p0, r0 = first.setdefault(name, (pos, rot))
                    for robot, (p, r) in (('host', (np.zeros(3), np.eye(3))),
                                          ('tracked', (r0.T @ (pos - p0), r0.T @ rot))):
                        nc.from_nanoseconds(odom_msg.header.stamp, stamp)
                        q = geometry.rotation_to_quaternion(r)
                        o = odom_msg.pose.pose
                        o.position.x, o.position.y, o.position.z = (float(v) for v in p)
                        (o.orientation.x, o.orientation.y, o.orientation.z,
                         o.orientation.w) = (float(v) for v in q)
                        odom_pubs[(name, robot)].publish(odom_msg)
                d = predict_ranges(lay.tags, lay.anchors, pos, rot).ravel()
                d = np.abs(d + rng.normal(size=d.shape) * 0.05)
                for m, v in zip(msgs[name], d):
                    nc.from_nanoseconds(m.header.stamp, stamp)
                    m.range = float(v)
                    pubs[name].publish(m)
                sent_at[(name, stamp)] = time.perf_counter()
            t_next += period
            while True:
                left = t_next - time.perf_counter()
                if left <= 0:
                    break
                ex.spin_once(timeout_sec=min(left, 0.002))
        wall = time.perf_counter() - wall0          # the feeding time, not the drain below
        cpu = sum(cpu_seconds(p.pid) for p in procs) - cpu0
        t_end = time.perf_counter() + 2.5          # late poses and one more /diagnostics
        while time.perf_counter() < t_end:
            ex.spin_once(timeout_sec=0.01)
        got = sum(received[n] - recv0[n] for n in names)
        in_node = [float(v['latency_ms_p99']) for s, v in diag.items()
                   if s.endswith(': estimator') and 'latency_ms_p99' in v]
        # Where lost epochs went: ranges that never reached a tracker (transport) vs epochs
        # solved but not published (skipped, by reason), summed over the robots' statuses.
        robot_status = [v for v in diag.values() if 'ranges_accepted' in v]
        accepted = sum(int(v['ranges_accepted']) for v in robot_status)
        skipped = {}
        for v in robot_status:
            for key, val in v.items():
                if key.startswith('skipped_') or key == 'incomplete_epochs':
                    skipped[key] = skipped.get(key, 0) + int(val)
        figures = {'sent': n_epochs * args.robots, 'got': got, 'wall': wall, 'cpu': cpu,
                   'ranges_sent': (n_epochs + warm) * sum(lay.m * lay.n
                                                          for lay in layouts.values()),
                   'ranges_accepted': accepted, 'skipped': skipped,
                   'latency_ms': np.array(latencies) * 1e3, 'in_node_p99': in_node,
                   'processes': len(procs), 'ready_s': t_ready,
                   'fused': sum(int(v.get('fused', 0)) for v in robot_status),
                   'fusion': sorted({v.get('fusion', '?') for v in robot_status}),
                   'first_pose_s': first_pose[0] if first_pose else float('nan')}
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        for p in procs:
            p.send_signal(signal.SIGINT)
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
    return figures


def report(label: str, f: dict, args) -> None:
    """Print one configuration's figures."""
    lat = f['latency_ms']
    print(f'{label}: {f["processes"]} estimator process(es)')
    print(f'  poses          : {f["got"]}/{f["sent"]} epochs -> pose '
          f'({f["got"] / f["wall"]:.1f} poses/s, goal {args.rate * args.robots:g})')
    print(f'  ranges         : {f["ranges_accepted"]}/{f["ranges_sent"]} accepted (incl. the '
          f'warm-up); not published: {f["skipped"] or "none"}')
    if lat.size:
        print(f'  range-to-pose  : p50 {np.percentile(lat, 50):.2f} ms, p99 '
              f'{np.percentile(lat, 99):.2f} ms, max {lat.max():.2f} ms (last range sent -> '
              'pose received)')
    if f['in_node_p99']:
        print(f'  in-node p99    : {max(f["in_node_p99"]):.2f} ms (last range taken -> pose '
              'published, /diagnostics; worst node)')
    print(f'  estimator CPU  : {100.0 * f["cpu"] / f["wall"]:.1f} % of one core (all '
          'estimator processes)')
    print(f'  fusion         : {", ".join(f["fusion"])}; {f["fused"]} poses from the window')
    print(f'  start-up       : subscribed {f["ready_s"]:.2f} s, first pose '
          f'{f["first_pose_s"]:.2f} s after the process was started (target: first pose '
          'within 3 s on a warm cache)')


def main() -> int:
    """Run the benchmark and print its figures."""
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument('--seconds', type=float, default=20.0)
    ap.add_argument('--rate', type=float, default=100.0, help='epochs/s per robot')
    ap.add_argument('--layout', choices=sorted(LAYOUTS), default='paper')
    ap.add_argument('--odometry', action='store_true', help="also publish both robots' "
                    'odometry before each epoch: the estimators then run their window '
                    '(fusion: window, the default) instead of solving every epoch alone')
    ap.add_argument('--robots', type=int, default=1)
    ap.add_argument('--compare', action='store_true', help='also run one single-robot node '
                    'per robot and compare the CPU')
    ap.add_argument('--install', default=str(ROOT / 'install'))
    ap.add_argument('--profile', metavar='FILE', help='run the estimator under cProfile, '
                    'writing its stats to FILE (for finding where the time goes)')
    ap.add_argument('--join-after', type=float, default=0.0, metavar='SECONDS',
                    help="start the estimator(s) this long after this process's DDS "
                    'participant (a node joining a running system); default 0: both at once, '
                    'as a launch file does')
    ap.add_argument('--fastdds-profile', metavar='XML', help='a Fast DDS profiles file for '
                    'every process of the run (this one and the estimators), e.g. the '
                    "package's config/fastdds_discovery.xml")
    args = ap.parse_args()
    if args.fastdds_profile:
        if not Path(args.fastdds_profile).is_file():
            print(f'error: --fastdds-profile: no file {args.fastdds_profile}', file=sys.stderr)
            return 2
        # Read when a participant is created (rclpy.init below); the estimators inherit it.
        os.environ['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(Path(args.fastdds_profile).resolve())
    if args.robots < 1:
        print('error: --robots must be >= 1', file=sys.stderr)
        return 2
    install = Path(args.install)
    if not (install / 'uwb_relpose/lib/uwb_relpose/estimator').exists():
        print(f'error: no estimator under {install}; build first (source tools/env.sh)',
              file=sys.stderr)
        return 2
    lay = LAYOUTS[args.layout][0]()
    print(f'{args.layout} layout: {lay.m * lay.n} ranges per epoch, {args.rate:g} epochs/s '
          f'per robot, {args.robots} robot(s), {args.seconds:g} s, Fast DDS profile: '
          f'{args.fastdds_profile or "none (defaults)"}'
          + (f', estimators started {args.join_after:g} s after the feeder'
             if args.join_after > 0 else ''))
    try:
        one = run(args, install, fleet=True)
        report('one node for all robots' if args.robots > 1 else 'single-robot node', one,
               args)
        if args.compare and args.robots > 1:
            many = run(args, install, fleet=False)
            report(f'{args.robots} single-robot nodes', many, args)
            print(f'CPU, one {args.robots}-robot node vs {args.robots} single-robot nodes: '
                  f'{100.0 * one["cpu"] / one["wall"]:.1f} % vs '
                  f'{100.0 * many["cpu"] / many["wall"]:.1f} % of one core')
    except RuntimeError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 1
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
