"""Benchmark the installed estimator node: throughput, latency and CPU at 100 epochs/s.

Run inside the built environment (tools/env.sh sourced):

    python benchmark/bench_estimator_node.py [--seconds 20] [--rate 100]

It starts install/uwb_relpose/lib/uwb_relpose/estimator with the installed layout and
estimator params (as `ros2 run` would), feeds it `rate` epochs/s of 12 ranges (burst, noisy,
from a slowly moving pose) and measures the achieved pose rate, the latency from publishing the
last range of an epoch to receiving its pose (both in this process, over DDS on loopback), and
the estimator's CPU share from /proc. Goal: 100 epochs/s sustained, p99 latency <= 5 ms.
"""

import argparse
import os
from pathlib import Path
import signal
import subprocess
import sys
import time

import numpy as np

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', str(150 + os.getpid() % 50))

import rclpy  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import PoseWithCovarianceStamped  # noqa: E402
from sensor_msgs.msg import Range  # noqa: E402

from uwb_relpose import Layout, geometry  # noqa: E402
from uwb_relpose import node_common as nc  # noqa: E402
from uwb_relpose.layout_io import load_layout  # noqa: E402
from uwb_relpose.model import predict_ranges  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def cpu_seconds(pid: int) -> float:
    """Return utime + stime of a process in seconds."""
    fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def main() -> int:
    """Run the benchmark and print its figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--seconds', type=float, default=20.0)
    ap.add_argument('--rate', type=float, default=100.0)
    ap.add_argument('--install', default=str(ROOT / 'install'))
    ap.add_argument('--profile', metavar='FILE', help='run the estimator under cProfile, '
                    'writing its stats to FILE (for finding where the time goes)')
    args = ap.parse_args()
    install = Path(args.install)
    exe = install / 'uwb_relpose/lib/uwb_relpose/estimator'
    share = install / 'uwb_relpose/share/uwb_relpose/config'
    if not exe.exists():
        print(f'error: {exe} not found; build first (source tools/env.sh)', file=sys.stderr)
        return 2
    layout: Layout = load_layout(share / 'layout.yaml')
    wrap = [sys.executable, '-m', 'cProfile', '-o', args.profile] if args.profile else []
    proc = subprocess.Popen(wrap + [str(exe), '--ros-args',
                                    '--params-file', str(share / 'layout.yaml'),
                                    '--params-file', str(share / 'estimator.yaml'),
                                    '--log-level', 'warn'])
    rclpy.init()
    node = rclpy.create_node('bench_feeder')
    pub = node.create_publisher(Range, 'uwb/ranges', nc.ranges_qos(layout))
    sent_at = {}
    latencies = []
    received = [0]

    def on_pose(msg):
        t = time.perf_counter()
        key = nc.to_nanoseconds(msg.header.stamp)
        if key in sent_at:
            latencies.append(t - sent_at.pop(key))
        received[0] += 1

    node.create_subscription(PoseWithCovarianceStamped, 'uwb/pose', on_pose, 1000)
    diag = {}

    def on_diag(msg):
        for s in msg.status:
            if s.name.endswith(': estimator'):
                diag.update({kv.key: kv.value for kv in s.values})

    node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, 10)
    ex = nc.make_executor()
    ex.add_node(node)
    rng = np.random.default_rng(0)
    frame_ids = [f'{t}:{a}' for t in layout.tag_ids for a in layout.anchor_ids]
    msgs = [Range(min_range=0.0, max_range=100.0, variance=0.0025) for _ in frame_ids]
    for m, f in zip(msgs, frame_ids):
        m.header.frame_id = f
    try:
        deadline = time.monotonic() + 15.0
        while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
        if pub.get_subscription_count() == 0:
            print('error: the estimator did not subscribe within 15 s', file=sys.stderr)
            return 1
        period = 1.0 / args.rate
        n_epochs = int(args.seconds * args.rate)
        warm = int(args.rate)                          # 1 s of warm-up is not measured
        cpu0 = wall0 = None
        t_next = time.perf_counter()
        for k in range(n_epochs + warm):
            if k == warm:
                cpu0, wall0, recv0 = cpu_seconds(proc.pid), time.perf_counter(), received[0]
                latencies.clear()
            ang = 0.1 * k * period
            pos = np.array([10 * np.cos(ang), 10 * np.sin(ang), 1.0])
            rot = geometry.so3_exp(np.array([0.0, 0.0, ang + 1.5]))
            d = predict_ranges(layout.tags, layout.anchors, pos, rot).ravel()
            d = d + rng.normal(size=d.shape) * 0.05
            stamp = node.get_clock().now().nanoseconds
            for m, v in zip(msgs, d):
                nc.from_nanoseconds(m.header.stamp, stamp)
                m.range = float(v)
                pub.publish(m)
            sent_at[stamp] = time.perf_counter()
            t_next += period
            while True:
                left = t_next - time.perf_counter()
                if left <= 0:
                    break
                ex.spin_once(timeout_sec=min(left, 0.002))
        wall = time.perf_counter() - wall0          # the feeding time, not the drain below
        cpu = cpu_seconds(proc.pid) - cpu0
        t_end = time.perf_counter() + 1.5          # late poses and one more /diagnostics
        while time.perf_counter() < t_end:
            ex.spin_once(timeout_sec=0.01)
        got = received[0] - recv0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
    lat = np.array(latencies) * 1e3
    print(f'fed {n_epochs} epochs x {len(frame_ids)} ranges at {args.rate:g} epochs/s '
          f'for {args.seconds:g} s')
    print(f'pose rate      : {got / wall:7.1f} poses/s  (goal {args.rate:g}; '
          f'{got}/{n_epochs} epochs -> pose)')
    if lat.size:
        print(f'latency p50    : {np.percentile(lat, 50):7.2f} ms  (last range sent -> pose '
              'received)')
        print(f'latency p99    : {np.percentile(lat, 99):7.2f} ms  (goal <= 5 ms)')
        print(f'latency max    : {lat.max():7.2f} ms')
    print(f'estimator CPU  : {100.0 * cpu / wall:7.1f} % of one core')
    if 'latency_ms_p99' in diag:
        print(f'in-node latency: p50 {float(diag["latency_ms_p50"]):.2f} ms, p99 '
              f'{float(diag["latency_ms_p99"]):.2f} ms (last range taken -> pose published, '
              'from /diagnostics: the part the estimator controls)')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
