"""
Partial epochs and single faulty ranges through the Tracker, per epoch: honesty and protection.

    python benchmark/bench_partial_faults.py [--poses 400] [--seed 5]

The paper layout (3 tags x 4 anchors, 2.5 m edges) at random poses 4-12 m from the host,
turned every way, ranges with 0.05 m of noise and the simulator's estimator settings
(unbiased links). Two tables:

1. Partial epochs: a random subset of k of the 12 ranges, solved cold (no previous pose: a
   first timer tick, a restart) or warm (one complete epoch before it). For each k: poses
   published, inside the 95% bound, and beyond the 3-sigma bound (NEES > 20.06) without an
   `ambiguous` flag. min_redundancy is set to 1 here so that 7-range epochs are solved too.
2. One faulty range: every epoch complete, one range off by a fixed amount. For each
   amount: poses published, beyond the 3-sigma bound, flagged ambiguous (no protection
   figure), and the share of the others not protected against one faulty range
   (Tracker.protection, Baarda's reliability), with the median of its figure.
"""

import argparse
from collections import defaultdict

import numpy as np

from uwb_relpose import Layout
from uwb_relpose.core import geometry
from uwb_relpose.core.model import predict_ranges
from uwb_relpose.tracking.integrity import NEES_3SIGMA
from uwb_relpose.tracking.tracker import Tracker, TrackerConfig

S = 10**9                     # ns per second
SIGMA = 0.05                  # m, the simulated noise (config/sim_ranges.yaml)
CHI2_6_95 = 12.592            # chi-square(6) at 0.95: "inside the 95% bound"
FAULTS = (0.0, 0.1, 0.2, 0.3, 0.5, 1.0, 2.0)   # m added to one range


def random_pose(rng):
    """Return a pose 4-12 m away, up to 2 m above or 1 m below, turned every way in yaw."""
    dist, az = rng.uniform(4.0, 12.0), rng.uniform(0.0, 2.0 * np.pi)
    pos = np.array([dist * np.cos(az), dist * np.sin(az), rng.uniform(-1.0, 2.0)])
    return pos, geometry.so3_exp(rng.normal(size=3) * [0.1, 0.1, 2.0])


def feed(tr, layout, d, pairs, stamp):
    for i, j in pairs:
        tr.add_range(f'{layout.tag_ids[i]}:{layout.anchor_ids[j]}', float(d[i, j]),
                     SIGMA ** 2, 0.0, 100.0, stamp, None)


def nees(res, pos, rot) -> float:
    e = np.concatenate([res.position - pos, geometry.so3_log(res.rotation @ rot.T)])
    return float(e @ np.linalg.solve(res.covariance, e))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument('--poses', type=int, default=400)
    ap.add_argument('--seed', type=int, default=5)
    args = ap.parse_args()
    layout = Layout.regular(2.5, 2.5)
    pairs = [(i, j) for i in range(layout.m) for j in range(layout.n)]
    rng = np.random.default_rng(args.seed)
    config = TrackerConfig(range_sigma=SIGMA, link_bias_sigma=0.0, fusion='epoch',
                           min_redundancy=1)
    partial = defaultdict(list)          # (k, start) -> [(nees, ambiguous) or None]
    faulty = defaultdict(list)           # fault -> [(nees, protection nees) or None]
    for _ in range(args.poses):
        pos, rot = random_pose(rng)
        d0 = predict_ranges(layout.tags, layout.anchors, pos, rot)
        for k in range(7, len(pairs) + 1):
            subset = [pairs[q] for q in rng.permutation(len(pairs))[:k]]
            for start in ('cold', 'warm'):
                tr = Tracker(layout, config)
                stamp = S
                if start == 'warm':
                    feed(tr, layout, d0 + rng.normal(size=d0.shape) * SIGMA, pairs, stamp)
                    tr.solve()
                    stamp += S // 10
                feed(tr, layout, d0 + rng.normal(size=d0.shape) * SIGMA, subset, stamp)
                out = tr.solve(fresh_only=True)
                partial[k, start].append((nees(out.result, pos, rot), out.result.ambiguous)
                                         if out.publish else None)
        for fault in FAULTS:
            tr = Tracker(layout, TrackerConfig(range_sigma=SIGMA, link_bias_sigma=0.0,
                                               fusion='epoch'))
            d = d0 + rng.normal(size=d0.shape) * SIGMA
            d[pairs[rng.integers(len(pairs))]] += fault
            feed(tr, layout, d, pairs, S)
            out = tr.solve()
            faulty[fault].append((nees(out.result, pos, rot), out.undetected_fault_nees)
                                 if out.publish else None)
    print(f'paper layout, {args.poses} random poses 4-12 m away, noise {SIGMA} m, seed '
          f'{args.seed}')
    print('\npartial epochs (k of 12 ranges), per epoch:')
    print(f'{"k":>3} {"start":>5} {"published":>10} {"inside 95%":>11} '
          f'{">3 sigma unflagged":>19} {"largest NEES":>13}')
    for (k, start), rows in sorted(partial.items()):
        pub = [r for r in rows if r is not None]
        n2 = np.array([r[0] for r in pub])
        amb = np.array([r[1] for r in pub], bool)
        print(f'{k:>3} {start:>5} {len(pub):>4} / {len(rows):<4} '
              f'{np.mean(n2 <= CHI2_6_95):>11.3f} '
              f'{np.mean((n2 > NEES_3SIGMA) & ~amb):>19.3f} {n2.max():>13.0f}')
    print('\none faulty range in a complete epoch:')
    print(f'{"fault m":>7} {"published":>10} {">3 sigma":>9} {"ambiguous":>10} '
          f'{"not protected":>14} {"median missed-fault NEES":>25}')
    for fault, rows in sorted(faulty.items()):
        pub = [r for r in rows if r is not None]
        n2 = np.array([r[0] for r in pub])
        prot = np.array([r[1] for r in pub])
        known = prot[~np.isnan(prot)]
        print(f'{fault:>7.1f} {len(pub):>4} / {len(rows):<4} {np.mean(n2 > NEES_3SIGMA):>9.3f} '
              f'{np.mean(np.isnan(prot)):>10.3f} {np.mean(known > NEES_3SIGMA):>14.3f} '
              f'{np.median(known):>25.1f}')


if __name__ == '__main__':
    main()
