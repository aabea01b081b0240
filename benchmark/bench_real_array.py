#!/usr/bin/env python3
"""
Benchmark the honesty of the published pose on a realistic flat-array session (simulated).

The setup imitates recorded UWB data of two ground robots that each carry a flat hexagon of six
radios (0.32 m radius): 36 ranges per 1-s epoch, robots 2-10 m apart, the tracked robot about
1 m higher or lower than the host (0.2-2.0 m), a constant bias per link (mean +0.04 m, spread
0.11 m across links, the same in every session), 3% one-sided NLOS outliers, and a real noise
(about 0.17 m, per link) twice the 0.086 m that the radio states. Each configuration feeds the
estimator's own Tracker, epoch by epoch, exactly as `evaluate` does, and scores the published
poses against the truth:

- ranges only, + gravity (both robots' IMUs), + gravity + an altitude prior (two barometers);
- each of those again with a link calibration made on a *different* simulated session.

Printed per configuration: translation and rotation median / mean, the share of published poses
inside the chi-square(6) 95% bound of the published covariance, the mean NEES, the share of
epochs published, on the wrong mirror twin (evaluate's definition: clearly nearer the truth's
mirror image than the truth), flagged ambiguous, and on the wrong twin without the flag. The
targets are printed beside them; nothing is asserted.

    python benchmark/bench_real_array.py               # 600 epochs per configuration
    python benchmark/bench_real_array.py --epochs 3000
"""

import argparse
import time

import numpy as np
from scipy.stats import chi2

from uwb_relpose import Layout
from uwb_relpose.core import geometry
from uwb_relpose.core.model import predict_ranges
from uwb_relpose.data.sim import rpy_to_rotation
from uwb_relpose.tools.evaluate import on_wrong_twin
from uwb_relpose.tracking.calibration import estimate_calibration
from uwb_relpose.tracking.tracker import Tracker, TrackerConfig

RADIUS = 0.32
STATED_SIGMA = 0.086
REAL_SIGMA = 0.17            # median over links; each link's own sigma varies about it
BIAS_MEAN, BIAS_SPREAD = 0.04, 0.11
NLOS_P, NLOS_MEAN = 0.03, 0.6
IMU_TILT_NOISE = 0.01        # rad, each robot's gravity direction error
ALTITUDE_SIGMA = 0.3         # m, the difference of two barometers
DISTANCE = (2.0, 10.0)
HEIGHT = (0.2, 2.0)          # |z| of the tracked robot in the host frame
UP = np.array([0.0, 0.0, 1.0])
TARGETS = {'inside': 0.85, 'nees': 2.0, 'wrong_unflagged': 0.0,
           'best_pos_mean': 0.20, 'best_rot_mean_deg': 7.0}


def hexagon() -> np.ndarray:
    """Return the six radio positions of the flat hexagon in its z = 0 plane."""
    ang = np.arange(6) * np.pi / 3
    return np.stack([RADIUS * np.cos(ang), RADIUS * np.sin(ang), 0 * ang], -1)


def make_layout() -> Layout:
    """Return the 6-tag x 6-anchor flat-hexagon layout of both robots."""
    h = hexagon()
    return Layout([f't{i}' for i in range(6)], h, [f'a{i}' for i in range(6)], h)


def trajectory(k: int, rng):
    """Return k poses 1 s apart: slow random relative motion of two ground robots."""
    t = np.arange(k, dtype=float)
    ph = rng.uniform(0, 2 * np.pi, 4)
    mid, amp = np.mean(DISTANCE), 0.5 * np.diff(DISTANCE)[0]
    dist = mid + amp * np.sin(2 * np.pi * t / 97.0 + ph[0])
    az = ph[1] + 0.4 * t / 60.0 + 0.8 * np.sin(2 * np.pi * t / 151.0)
    hmid, hamp = np.mean(HEIGHT), 0.5 * np.diff(HEIGHT)[0]
    sign = np.where(rng.random() < 0.5, 1.0, -1.0)      # the tracked robot above or below
    z = sign * (hmid + hamp * np.sin(2 * np.pi * t / 73.0 + ph[2]))
    pos = np.stack([dist * np.cos(az), dist * np.sin(az), z], -1)
    yaw = ph[3] + np.cumsum(rng.normal(0.0, 0.15, k))
    roll = 0.02 * np.sin(0.31 * t) + rng.normal(0, 0.005, k)
    pitch = 0.02 * np.cos(0.23 * t) + rng.normal(0, 0.005, k)
    rot = np.stack([rpy_to_rotation(r, p, y) for r, p, y in zip(roll, pitch, yaw)])
    return pos, rot


class Radio:
    """The links of one robot pair: fixed biases and noise levels, fresh noise per call."""

    def __init__(self, layout: Layout, rng):
        shape = (layout.m, layout.n)
        self.layout = layout
        self.bias = BIAS_MEAN + BIAS_SPREAD * rng.standard_normal(shape)
        self.sigma = REAL_SIGMA * np.exp(0.25 * rng.standard_normal(shape))

    def ranges(self, pos, rot, rng) -> np.ndarray:
        """Return noisy (K, m, n) ranges at the poses."""
        d = predict_ranges(self.layout.tags, self.layout.anchors, pos, rot)
        out = d + self.bias + self.sigma * rng.standard_normal(d.shape)
        hit = rng.random(d.shape) < NLOS_P
        return np.abs(out + hit * rng.exponential(NLOS_MEAN, d.shape))


def run_session(layout, pos, rot, d, rng, config, calibration, gravity, altitude):
    """Feed a session to a Tracker as `evaluate` does; return per-epoch outputs."""
    tr = Tracker(layout, config, calibration=calibration)
    links = [(i, j, f'{tag}:{anc}') for i, tag in enumerate(layout.tag_ids)
             for j, anc in enumerate(layout.anchor_ids)]
    outs = []
    for k in range(len(pos)):
        stamp = (k + 1) * 10**9
        if gravity:
            tilt = geometry.so3_exp(rng.normal(size=(2, 3)) * IMU_TILT_NOISE)
            tr.add_gravity('host', tilt[0] @ UP, stamp)
            tr.add_gravity('tracked', tilt[1] @ (rot[k].T @ UP), stamp)
        if altitude:
            z = pos[k, 2] + rng.normal() * ALTITUDE_SIGMA
            tr.add_prior(np.array([0.0, 0.0, z]), np.eye(3),
                         np.diag([1e12, 1e12, ALTITUDE_SIGMA ** 2, 1e12, 1e12, 1e12]), stamp)
        epoch_out = []
        for n, (i, j, link) in enumerate(links):
            t = stamp + n * 10**6                            # 36 ranges over 36 ms
            _, solved = tr.add_range_all_pairs(link, float(d[k, i, j]), STATED_SIGMA ** 2, 0.0,
                                               100.0, t, None)
            epoch_out.extend(solved)
        outs.append(epoch_out[-1] if epoch_out else None)
    return outs, tr


def score(layout, pos, rot, outs):
    """Return the figures of one configuration."""
    ep, er, nees, amb, wrong, dof, bound = [], [], [], [], [], [], []
    for k, o in enumerate(outs):
        if o is None or not o.publish:
            continue
        r = o.result
        e = np.concatenate([r.position - pos[k], geometry.so3_log(r.rotation @ rot[k].T)])
        cov = r.covariance
        free = np.diagonal(cov) > 0.0
        sub = cov[np.ix_(free, free)]
        nees.append(float(e[free] @ np.linalg.solve(sub, e[free])))
        dof.append(int(free.sum()))
        ep.append(np.linalg.norm(e[:3]))
        if r.crlb is not None and np.all(np.isfinite(r.crlb)) and not r.unobservable:
            bound.append(np.sqrt(np.trace(r.crlb[:3, :3])))
        er.append(np.linalg.norm(e[3:]))
        amb.append(bool(r.ambiguous))
        wrong.append(bool(on_wrong_twin(layout, r.position[None], pos[k][None],
                                        rot[k][None])[0]))
    ep, er, nees, amb, wrong, dof = map(np.array, (ep, er, nees, amb, wrong, dof))
    n = len(ep)
    if not n:
        return {'published': 0.0}
    return {
        'published': n / len(outs),
        'pos_median': float(np.median(ep)), 'pos_mean': float(np.mean(ep)),
        'rot_median': float(np.degrees(np.median(er))), 'rot_mean': float(np.degrees(np.mean(er))),
        'inside': float(np.mean(nees <= chi2.ppf(0.95, dof))),
        'nees_mean': float(np.mean(nees)), 'nees_median': float(np.median(nees)),
        'dof': int(dof.max()),
        'wrong': float(np.mean(wrong)), 'ambiguous': float(np.mean(amb)),
        'wrong_unflagged': float(np.mean(wrong & ~amb)),
        # What even an efficient single-epoch estimate cannot beat: the pure CRLB's position
        # sigma (observable epochs), beside the errors.
        'crlb_pos_median': float(np.median(bound)) if bound else float('nan'),
    }


def main() -> None:
    """Run every configuration and print the table."""
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument('--epochs', type=int, default=600, help='epochs per session (1 s each)')
    ap.add_argument('--seed', type=int, default=7)
    ap.add_argument('--only', default='', help='comma-separated configuration names to run')
    args = ap.parse_args()
    layout = make_layout()
    rng = np.random.default_rng(args.seed)
    radio = Radio(layout, rng)
    # The calibration comes from another session of the same robots (same links, other path).
    cpos, crot = trajectory(max(args.epochs, 600), rng)
    cal = estimate_calibration(layout, radio.ranges(cpos, crot, rng), cpos, crot)
    pos, rot = trajectory(args.epochs, rng)
    d = radio.ranges(pos, rot, rng)
    config = TrackerConfig(range_sigma=STATED_SIGMA)
    rows = []
    names = [('ranges only', False, False), ('+ gravity', True, False),
             ('+ gravity + altitude', True, True)]
    only = [s.strip() for s in args.only.split(',') if s.strip()]
    for calibrated in (False, True):
        for name, grav, alt in names:
            label = name + (' + calibration' if calibrated else '')
            if only and label not in only:
                continue
            t0 = time.perf_counter()
            outs, _ = run_session(layout, pos, rot, d, np.random.default_rng(args.seed + 1),
                                  config, cal if calibrated else None, grav, alt)
            s = score(layout, pos, rot, outs)
            s['seconds'] = time.perf_counter() - t0
            rows.append((label, s))
            print_row(label, s, flush=True)
    print()
    print(f'targets: inside 95% bound >= {TARGETS["inside"]:.0%}, mean NEES <= '
          f'{TARGETS["nees"]:g} x DOF, wrong twin without the flag = 0; with gravity + altitude '
          f'+ calibration: mean position <= {TARGETS["best_pos_mean"]} m, mean rotation <= '
          f'{TARGETS["best_rot_mean_deg"]} deg')
    for label, s in rows:
        if not s.get('published'):
            continue
        miss = []
        if s['inside'] < TARGETS['inside']:
            miss.append('inside')
        if s['nees_mean'] > TARGETS['nees'] * s['dof']:
            miss.append('NEES')
        if s['wrong_unflagged'] > TARGETS['wrong_unflagged']:
            miss.append('unflagged twin')
        if label == '+ gravity + altitude + calibration':
            if s['pos_mean'] > TARGETS['best_pos_mean']:
                miss.append('position')
            if s['rot_mean'] > TARGETS['best_rot_mean_deg']:
                miss.append('rotation')
        print(f'  {label:38s} ' + ('all targets met' if not miss else
                                   'MISSED: ' + ', '.join(miss)))


HEADER = (f'{"configuration":38s}{"pos med/mean [m]":>18}{"rot med/mean [deg]":>20}'
          f'{"published":>10}{"inside95":>9}{"NEES mean/med":>15}{"wrong":>7}{"flagged":>8}'
          f'{"wrong&unfl":>11}{"CRLB pos med":>13}{"s":>6}')
_printed = []


def print_row(label: str, s: dict, flush: bool = False) -> None:
    """Print one configuration's figures (the header before the first)."""
    if not _printed:
        print(HEADER)
        _printed.append(True)
    if not s.get('published'):
        print(f'{label:38s} nothing published')
        return
    print(f'{label:38s}{s["pos_median"]:>9.3f}/{s["pos_mean"]:<8.3f}'
          f'{s["rot_median"]:>10.2f}/{s["rot_mean"]:<9.2f}{s["published"]:>10.1%}'
          f'{s["inside"]:>9.1%}{s["nees_mean"]:>9.1f}/{s["nees_median"]:<5.1f}'
          f'{s["wrong"]:>7.1%}{s["ambiguous"]:>8.1%}{s["wrong_unflagged"]:>11.1%}'
          f'{s["crlb_pos_median"]:>13.3f}{s["seconds"]:>6.0f}', flush=flush)


if __name__ == '__main__':
    main()
