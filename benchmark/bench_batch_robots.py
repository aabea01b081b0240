"""
Time N robots' epochs solved in one batch against N estimate_pose calls.

    python benchmark/bench_batch_robots.py [--robots 3] [--repeat 200]

The estimator node solves each robot with its own Tracker (estimate_pose per epoch). Robots
whose tags have the same geometry could share one estimate_pose_batch call when their epochs
complete together; this times both ways on the same warm-started epochs (paper and hexagon
layouts, d as in the node benchmark), with the robust loss the node uses. It then times the
node's timer tick: N Trackers (default settings, the robots' own tag ids on one geometry) fed
the same noisy epochs, solved by N Tracker.solve calls or by one batch.solve_trackers
(--ticks 100 ticks).
"""

import argparse
import time

import numpy as np

from uwb_relpose import Layout
from uwb_relpose.core import geometry
from uwb_relpose.core.model import predict_ranges
from uwb_relpose.core.solver import estimate_pose, estimate_pose_batch
from uwb_relpose.tracking.batch import solve_trackers
from uwb_relpose.tracking.tracker import Tracker


def layouts() -> dict:
    """Return the two benchmark layouts: the paper's and the flat 6 x 6 hexagon."""
    ang = np.arange(6) * np.pi / 3
    hexa = np.stack([0.32 * np.cos(ang), 0.32 * np.sin(ang), 0 * ang], -1)
    return {'paper': (Layout.regular(2.5, 2.5), 10.0),
            'hexagon': (Layout([f't{i}' for i in range(6)], hexa,
                               [f'a{i}' for i in range(6)], hexa), 4.0)}


def tick_times(lay: Layout, pos: np.ndarray, rot: np.ndarray, ticks: int, rng) -> tuple:
    """Return (ms per tick solved robot by robot, ms per batched tick, largest difference)."""
    k = len(pos)
    robots = [Layout([f'r{r}{t}' for t in lay.tag_ids], lay.tags, lay.anchor_ids, lay.anchors)
              for r in range(k)]
    ways = {'single': [Tracker(r) for r in robots], 'batch': [Tracker(r) for r in robots]}
    spent = {'single': 0.0, 'batch': 0.0}
    gap = 0.0
    for n in range(ticks + 1):
        stamp = 10**9 + n * 10**8
        d = np.stack([predict_ranges(lay.tags, lay.anchors, p, r) for p, r in zip(pos, rot)])
        d = d + rng.normal(size=d.shape) * 0.05
        out = {}
        for way, trackers in ways.items():
            for tr, dk in zip(trackers, d):
                for i, j in np.ndindex(dk.shape):
                    tr.add_range(f'{tr.layout.tag_ids[i]}:{tr.layout.anchor_ids[j]}',
                                 float(dk[i, j]), 0.0, 0.0, 100.0, stamp, stamp)
            t0 = time.perf_counter()
            if way == 'single':
                out[way] = [tr.solve(stamp) for tr in trackers]
            else:
                out[way] = solve_trackers([(tr, stamp) for tr in trackers])
            if n:                        # tick 0 is the uninformed start: not timed
                spent[way] += time.perf_counter() - t0
        for a, b in zip(out['single'], out['batch']):
            if (a.result is None) != (b.result is None) or a.reason != b.reason:
                gap = float('inf')       # the two ways disagree on what was solved
            elif a.result is not None:
                gap = max(gap, float(np.abs(a.result.position - b.result.position).max()))
    return spent['single'] / ticks * 1e3, spent['batch'] / ticks * 1e3, gap


def main() -> int:
    """Time N single solves against one batch of N, per layout."""
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument('--robots', type=int, default=3)
    ap.add_argument('--repeat', type=int, default=200)
    ap.add_argument('--ticks', type=int, default=100)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    kw = {'loss': 'huber', 'loss_scale': 1.345}
    for name, (lay, radius) in layouts().items():
        k = args.robots
        ang = 2 * np.pi * np.arange(k) / k
        pos = np.stack([radius * np.cos(ang), radius * np.sin(ang), np.ones(k)], -1)
        rot = geometry.so3_exp(np.stack([np.zeros(k), np.zeros(k), ang + 1.5], -1))
        d = np.stack([predict_ranges(lay.tags, lay.anchors, p, r) for p, r in zip(pos, rot)])
        d = d + rng.normal(size=d.shape) * 0.05
        # Warm starts a little off the truth, as the previous epoch's estimate would be.
        init_p = pos + rng.normal(size=pos.shape) * 0.05
        init_r = geometry.so3_exp(rng.normal(size=(k, 3)) * 0.02) @ rot
        t0 = time.perf_counter()
        for _ in range(args.repeat):
            single = [estimate_pose(lay, d[i], 0.05, initial=(init_p[i], init_r[i]), **kw)
                      for i in range(k)]
        t1 = time.perf_counter()
        for _ in range(args.repeat):
            batch = estimate_pose_batch(lay, d, 0.05, initial=(init_p, init_r), **kw)
        t2 = time.perf_counter()
        gap = max(np.abs(s.position - b).max() for s, b in zip(single, batch.position))
        a, b = (t1 - t0) / args.repeat * 1e3, (t2 - t1) / args.repeat * 1e3
        print(f'{name:8s}: {k} x estimate_pose {a:6.2f} ms, one estimate_pose_batch {b:6.2f} ms '
              f'({a / b:.1f}x); largest position difference {gap:.1e} m')
        a, b, gap = tick_times(lay, pos, rot, args.ticks, rng)
        print(f'{name:8s}: timer tick of {k} robots: {k} x Tracker.solve {a:6.2f} ms, one '
              f'solve_trackers {b:6.2f} ms ({a / b:.1f}x); largest position difference '
              f'{gap:.1e} m')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
