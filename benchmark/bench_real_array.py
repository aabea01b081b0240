#!/usr/bin/env python3
"""
Benchmark the estimator on a simulated session built like recorded flat-array data.

The setup imitates recorded UWB data of two ground robots that each carry a flat hexagon of six
radios (0.32 m radius): 36 ranges per 1-s epoch, robots 2-10 m apart, the tracked robot 0.2-2.0
m above or below the host. The radio is what the recorded arrays measured: a constant bias per
link (mean +0.04 m, spread 0.11 m across links), a range noise of about 0.09 m per link (each
link's own level varying about it) correlated over time (autocorrelation 0.52 at 1 s: an AR(1)
of time constant 1.53 s), 3% one-sided NLOS outliers, and a stated sigma of 0.086 m. Both
robots drive (the host wanders at about 0.5 m/s and turns), and both have odometry of wheel or
visual-inertial quality: 2% of the distance and 0.2 deg per 1-s step of noise, plus a slow yaw
drift. Each configuration feeds the estimator's own Tracker epoch by epoch, as `evaluate` does,
and scores the published poses against the truth:

- fusion epoch (every epoch alone) and fusion window (the default), each with ranges only,
  + gravity (both robots' IMUs, 1 deg), + gravity + an altitude prior (0.04 m);
- epoch alone again with a link calibration made on a different session.

Printed per configuration: position median / mean, heading (relative yaw) mean, the share of
published poses inside the chi-square 95% bound of their covariance and the median NEES over
the chi-square median (two-sided honesty), the shares published, on the wrong mirror twin and
flagged ambiguous, and the time per epoch through the Tracker (the sensor messages made before
the clock runs, after an untimed first pass that loads the kernels). For the window: the learnt
link biases against a calibration made from the truth of the same session (RMS, after 120 s
and at the end), and GTSAM's batch LM on the same windows (pip install gtsam; the reference
optimum and time: RangeFactorWithTransform3D, BetweenFactorPose3 at the window's
linearisation, AttitudeFactorPose3, PoseTranslationPrior3D). A between factor holds each
odometry step's relative motion fixed at the start's poses, where ours moves it with the pose
it starts from; where the start's rotations are poor (ranges only) the two graphs' optima
differ, so each optimum is printed in its own graph and ours in GTSAM's too. The targets are
printed beside; nothing is asserted.

    python benchmark/bench_real_array.py                # 600 epochs per configuration
    python benchmark/bench_real_array.py --epochs 1200 --seed 11
"""

import argparse
import math
import time

import numpy as np

from uwb_relpose import Layout
from uwb_relpose.core import geometry
from uwb_relpose.core.model import predict_ranges
from uwb_relpose.core.stats import chi2_quantile
from uwb_relpose.data.sim import noisy_odometry, OdometryConfig, rpy_to_rotation
from uwb_relpose.tools.evaluate import on_wrong_twin
from uwb_relpose.tracking.calibration import estimate_calibration
from uwb_relpose.tracking.odometry import predict
from uwb_relpose.tracking.tracker import Tracker, TrackerConfig

try:                      # optional baseline: pip install gtsam (not a package dependency)
    import gtsam
except ImportError:
    gtsam = None

RADIUS = 0.32
STATED_SIGMA = 0.086
REAL_SIGMA = 0.09            # per link, once its constant bias is removed
NOISE_TIME = -1.0 / math.log(0.52)   # s: autocorrelation 0.52 at 1 s
BIAS_MEAN, BIAS_SPREAD = 0.04, 0.11
NLOS_P, NLOS_MEAN = 0.03, 0.6
IMU_TILT_NOISE = math.radians(1.0)   # rad, each robot's gravity direction error
ALTITUDE_SIGMA = 0.04        # m, an altitude prior
DISTANCE = (2.0, 10.0)
HEIGHT = (0.2, 2.0)          # |z| of the tracked robot in the host frame
UP = np.array([0.0, 0.0, 1.0])
ODOMETRY = OdometryConfig(translation_noise=0.02, rotation_noise=math.radians(0.2),
                          yaw_drift=math.radians(0.05))
BIAS_AFTER = 120             # s of motion before the learnt biases are scored
WARMUP_EPOCHS = 30           # epochs of a first, untimed pass per configuration
TARGETS = {'pos_mean': 0.20, 'heading_mean_deg': 5.0, 'inside': (0.90, 0.99),
           'nees_ratio': (0.5, 1.5), 'bias_rms': 0.03, 'ms_per_epoch': 2.0,
           'gtsam_ratio': 0.5}


def hexagon() -> np.ndarray:
    """Return the six radio positions of the flat hexagon in its z = 0 plane."""
    ang = np.arange(6) * np.pi / 3
    return np.stack([RADIUS * np.cos(ang), RADIUS * np.sin(ang), 0 * ang], -1)


def make_layout() -> Layout:
    """Return the 6-tag x 6-anchor flat-hexagon layout of both robots."""
    h = hexagon()
    return Layout([f't{i}' for i in range(6)], h, [f'a{i}' for i in range(6)], h)


def trajectory(k: int, rng):
    """Return k relative poses 1 s apart: slow random relative motion of two ground robots."""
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


def host_motion(k: int, rng):
    """Return the host's world poses 1 s apart: a ground robot wandering at ~0.5 m/s."""
    t = np.arange(k, dtype=float)
    yaw = np.cumsum(rng.normal(0.0, 0.25, k)) + 0.3 * np.sin(t / 20.0)
    speed = 0.5 + 0.3 * np.sin(t / 37.0)
    pos = np.cumsum(np.stack([speed * np.cos(yaw), speed * np.sin(yaw), 0 * yaw], -1), 0)
    return pos, geometry.so3_exp(np.stack([0 * yaw, 0 * yaw, yaw], -1))


class Radio:
    """The links of one robot pair: fixed biases and noise levels, correlated noise per call."""

    def __init__(self, layout: Layout, rng):
        shape = (layout.m, layout.n)
        self.layout = layout
        self.bias = BIAS_MEAN + BIAS_SPREAD * rng.standard_normal(shape)
        self.sigma = REAL_SIGMA * np.exp(0.25 * rng.standard_normal(shape))

    def ranges(self, pos, rot, rng) -> np.ndarray:
        """Return noisy (K, m, n) ranges at the poses, 1 s apart."""
        d = predict_ranges(self.layout.tags, self.layout.anchors, pos, rot)
        rho = math.exp(-1.0 / NOISE_TIME)
        e = np.empty(d.shape)
        x = rng.standard_normal(d.shape[1:])
        for k in range(len(d)):
            x = rho * x + math.sqrt(1.0 - rho * rho) * rng.standard_normal(d.shape[1:])
            e[k] = x
        out = d + self.bias + self.sigma * e
        hit = rng.random(d.shape) < NLOS_P
        return np.abs(out + hit * rng.exponential(NLOS_MEAN, d.shape))


class Session:
    """One simulated session: truth, ranges, both robots' odometry."""

    def __init__(self, layout, radio, k, rng):
        self.pos, self.rot = trajectory(k, rng)
        self.d = radio.ranges(self.pos, self.rot, rng)
        hp, hr = host_motion(k, rng)
        tp = hp + np.einsum('kij,kj->ki', hr, self.pos)
        tr = hr @ self.rot
        t = np.arange(k, dtype=float)
        self.odom = {'host': noisy_odometry(t, hp, hr, ODOMETRY, rng),
                     'tracked': noisy_odometry(t, tp, tr, ODOMETRY, rng)}
        relative_speed = np.linalg.norm(np.diff(self.pos, axis=0), axis=-1)
        self.relative_speed = (float(np.median(relative_speed)),
                               float(np.percentile(relative_speed, 90)))

    def head(self, k: int) -> 'Session':
        """Return the session's first k epochs."""
        out = object.__new__(Session)
        out.pos, out.rot, out.d = self.pos[:k], self.rot[:k], self.d[:k]
        out.odom = {robot: (p[:k], r[:k]) for robot, (p, r) in self.odom.items()}
        out.relative_speed = self.relative_speed
        return out


def run_session(layout, s: Session, rng, config, calibration=None, gravity=True,
                altitude=True, odometry=True, snapshot=None):
    """Feed a session to a Tracker as `evaluate` does; return (outputs, tracker, seconds)."""
    tr = Tracker(layout, config, calibration=calibration)
    links = [(i, j, f'{tag}:{anc}') for i, tag in enumerate(layout.tag_ids)
             for j, anc in enumerate(layout.anchor_ids)]
    # The sensors' messages are made before the clock runs: only the Tracker is timed.
    ups, alts = [], []
    for k in range(len(s.pos)):
        if gravity:
            tilt = geometry.so3_exp(rng.normal(size=(2, 3)) * IMU_TILT_NOISE)
            ups.append((tilt[0] @ UP, tilt[1] @ (s.rot[k].T @ UP)))
        if altitude:
            alts.append(np.array([0.0, 0.0, s.pos[k, 2] + rng.normal() * ALTITUDE_SIGMA]))
    alt_cov = np.diag([1e12, 1e12, ALTITUDE_SIGMA ** 2, 1e12, 1e12, 1e12])
    odom = {robot: (p, geometry.rotation_to_quaternion(r)) for robot, (p, r) in s.odom.items()}
    outs, busy = [], 0.0
    for k in range(len(s.pos)):
        stamp = (k + 1) * 10**9
        t0 = time.perf_counter()
        if gravity:
            tr.add_gravity('host', ups[k][0], stamp)
            tr.add_gravity('tracked', ups[k][1], stamp)
        if altitude:
            tr.add_prior(alts[k], np.eye(3), alt_cov, stamp)
        if odometry:
            for robot, (p, q) in odom.items():
                tr.add_odometry(robot, stamp, p[k], q[k])
        epoch_out = []
        for n, (i, j, link) in enumerate(links):
            t = stamp + n * 10**6                            # 36 ranges over 36 ms
            _, solved = tr.add_range_all_pairs(link, float(s.d[k, i, j]), STATED_SIGMA ** 2,
                                               0.0, 100.0, t, None)
            epoch_out.extend(solved)
        busy += time.perf_counter() - t0
        outs.append(epoch_out[-1] if epoch_out else None)
        if snapshot is not None:
            snapshot(k, tr)
    return outs, tr, busy


def heading(rot) -> np.ndarray:
    """Return the yaw angle of rotations (..., 3, 3) about the host's z."""
    return np.arctan2(rot[..., 1, 0], rot[..., 0, 0])


def score(layout, s: Session, outs):
    """Return the figures of one configuration."""
    ep, eh, nees, ratio, inside, amb, wrong = [], [], [], [], [], [], []
    for k, o in enumerate(outs):
        if o is None or not o.publish:
            continue
        r = o.result
        e = np.concatenate([r.position - s.pos[k], geometry.so3_log(r.rotation @ s.rot[k].T)])
        cov = r.covariance
        # Directions declared unknown (a variance of unobservable_variance) carry no claim.
        free = np.diagonal(cov) < 1e5
        sub = cov[np.ix_(free, free)]
        q = float(e[free] @ np.linalg.solve(sub, e[free]))
        dof = int(free.sum())
        nees.append(q)
        ratio.append(q / float(chi2_quantile(0.5, dof)))
        inside.append(q <= float(chi2_quantile(0.95, dof)))
        ep.append(np.linalg.norm(e[:3]))
        dh = heading(r.rotation) - heading(s.rot[k])
        eh.append(abs((dh + np.pi) % (2 * np.pi) - np.pi))
        amb.append(bool(r.ambiguous))
        wrong.append(bool(on_wrong_twin(layout, r.position[None], s.pos[k][None],
                                        s.rot[k][None])[0]))
    if not ep:
        return {'published': 0.0}
    ep, eh, amb, wrong = map(np.array, (ep, eh, amb, wrong))
    return {
        'published': len(ep) / len(outs),
        'pos_median': float(np.median(ep)), 'pos_mean': float(np.mean(ep)),
        'heading_mean': float(np.degrees(np.mean(eh))),
        'inside': float(np.mean(inside)), 'nees_ratio': float(np.median(ratio)),
        'wrong': float(np.mean(wrong)), 'ambiguous': float(np.mean(amb)),
        'wrong_unflagged': float(np.mean(wrong & ~amb)),
    }


def bias_rms(learned, truth_cal) -> float:
    """Return the RMS difference (m) of a learnt link calibration and the truth's."""
    if learned is None:
        return float('nan')
    return float(np.sqrt(np.mean((learned.bias - truth_cal.bias) ** 2)))


# ----------------------------------------------------------------------------- GTSAM
def window_graph(tracker, win):
    """
    Return (graph, initial values, keys) of a window of the tracker in GTSAM's terms.

    The same factors as the window with its biases held at their estimates: ranges less the
    bias (RangeFactorWithTransform3D, Huber at the window's scale), the odometry between
    consecutive poses (BetweenFactorPose3 measuring T(k)^-1 dA^-1 T(k) dB at the window's own
    linearisation, its covariance mapped to GTSAM's [rotation, translation] body tangent),
    gravity (AttitudeFactorPose3) and the altitude prior (PoseTranslationPrior3D). The marginal
    prior of the epochs that left the window is not carried (GTSAM's batch solve starts
    clean), so the graph is the window's last epochs alone. The one approximation: our
    odometry factor's relative motion depends on the pose it starts from, a GTSAM between
    factor's is fixed (here at the start), so the two optima differ by a little.
    """
    layout = tracker.layout
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    keys = [gtsam.symbol('x', k) for k in range(len(win))]
    anchor_keys = [gtsam.symbol('a', j) for j in range(layout.n)]
    for key, a in zip(anchor_keys, layout.anchors):
        values.insert(key, a)
        graph.add(gtsam.NonlinearEqualityPoint3(key, a))
    offsets = [gtsam.Pose3(gtsam.Rot3(), p) for p in layout.tags]
    bias = win.b.reshape(win.m, win.n)
    huber = gtsam.noiseModel.mEstimator.Huber.Create(win.loss_scale)
    for k, e in enumerate(win.epochs):
        values.insert(keys[k], gtsam.Pose3(gtsam.Rot3(win.c[k]), win.t[k]))
        for i in range(win.m):
            for j in range(win.n):
                if e.sw[i, j] > 0.0:
                    noise = gtsam.noiseModel.Robust.Create(
                        huber, gtsam.noiseModel.Isotropic.Sigma(1, 1.0 / e.sw[i, j]))
                    graph.add(gtsam.RangeFactorWithTransform3D(
                        keys[k], anchor_keys[j], float(e.d0[i, j] - bias[i, j]), noise,
                        offsets[i]))
        if e.gravity is not None:
            up_g, up_b, gw = e.gravity
            graph.add(gtsam.AttitudeFactorPose3(keys[k], gtsam.Unit3(up_g),
                                                gtsam.noiseModel.Isotropic.Sigma(2, 1.0 / gw),
                                                gtsam.Unit3(up_b)))
        if e.prior is not None:
            # The bench's pose prior is an altitude prior (no rotation information), which
            # GTSAM states on the translation alone (a Pose3 prior's SE(3) log would mix the
            # unknown rotation into the translation).
            t0, c0, info = e.prior
            diag = np.diag(info)[:3]
            var_t = np.where(diag > 0.0, 1.0 / np.maximum(diag, 1e-300), 1e12)
            graph.add(gtsam.PoseTranslationPrior3D(keys[k], t0,
                                                   gtsam.noiseModel.Diagonal.Sigmas(
                                                       np.sqrt(var_t))))
        if k > 0:
            w = win.odometry_information(k)
            tp = win.t[k - 1]
            ra_t = e.host.rotation.T
            t_next = ra_t @ (tp + win.c[k - 1] @ e.tracked.translation - e.host.translation)
            c_next = ra_t @ win.c[k - 1] @ e.tracked.rotation
            prev = gtsam.Pose3(gtsam.Rot3(win.c[k - 1]), win.t[k - 1])
            rel = prev.between(gtsam.Pose3(gtsam.Rot3(c_next), t_next))
            # Our residual is in the left (host-frame) [dt, dtheta] chart of pose k; GTSAM's
            # error is [dtheta, dt] in pose k's body frame (a right perturbation): to first
            # order dtheta_body = C^T dtheta, dt_body = C^T dt.
            c = win.c[k]
            m = np.zeros((6, 6))
            m[:3, 3:] = c.T
            m[3:, :3] = c.T
            cov = m @ np.linalg.inv(w) @ m.T
            graph.add(gtsam.BetweenFactorPose3(keys[k - 1], keys[k], rel,
                                               gtsam.noiseModel.Gaussian.Covariance(
                                                   0.5 * (cov + cov.T))))
    return graph, values, keys


def compare_gtsam(tracker, repeats: int = 3):
    """
    Time GTSAM's batch LM and our window solve on the tracker's window; compare optima.

    GTSAM's graph holds the window's epochs with the biases fixed at the window's estimate and
    without the marginal prior (window_graph); ours solves that same problem (the biases held by
    a 1-um prior, the marginal prior dropped) for the like-for-like time and optimum, and its
    own full problem (biases estimated, the marginal prior in) for its time in the Tracker.
    """
    win = tracker.fusion.hypotheses[0]
    # Both start where a new epoch's solve starts: the window's estimate, with its newest
    # pose predicted from the one before by the odometry.
    start = win.copy()
    e = start.epochs[-1]
    start.t[-1], start.c[-1] = predict(start.t[-2], start.c[-2], e.host, e.tracked)
    same = start.copy()
    same.marg_info = np.zeros_like(start.marg_info)
    same.marg_info[6:, 6:] = np.eye(start.nb) * 1e12
    same.marg_grad = np.zeros_like(start.marg_grad)
    same.marg_b = start.b.copy()
    same.marg_at = None
    graph, values, keys = window_graph(tracker, start)
    t_g = t_s = t_o = math.inf
    own = math.nan
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = gtsam.LevenbergMarquardtOptimizer(graph, values,
                                                gtsam.LevenbergMarquardtParams()).optimize()
        t_g = min(t_g, time.perf_counter() - t0)
        ours = same.copy()
        t0 = time.perf_counter()
        own = ours.solve(max_iterations=100)    # GTSAM's default budget: both to convergence
        t_s = min(t_s, time.perf_counter() - t0)
        full = start.copy()
        t0 = time.perf_counter()
        full.solve()
        t_o = min(t_o, time.perf_counter() - t0)
    theirs = gtsam.Values()
    for k, key in enumerate(keys):
        theirs.insert(key, gtsam.Pose3(gtsam.Rot3(ours.c[k]), ours.t[k]))
    for j in range(tracker.layout.n):
        theirs.insert(gtsam.symbol('a', j), tracker.layout.anchors[j])
    apart = max(float(np.linalg.norm(out.atPose3(key).translation() - ours.t[k]))
                for k, key in enumerate(keys))
    # GTSAM's error is half a chi-square, as our cost is one.
    return {'gtsam_s': t_g, 'ours_s': t_s, 'ours_full_s': t_o, 'gtsam_error': graph.error(out),
            'ours_error': 0.5 * own, 'ours_error_in_gtsam': graph.error(theirs),
            'apart_m': apart}


# ----------------------------------------------------------------------------- main
CONFIGS = [('ranges only', False, False), ('+ gravity', True, False),
           ('+ gravity + altitude', True, True)]


def main() -> None:
    """Run every configuration and print the table and the targets."""
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument('--epochs', type=int, default=600, help='epochs per session (1 s each)')
    ap.add_argument('--seed', type=int, default=7)
    ap.add_argument('--only', default='', help='comma-separated configuration labels to run')
    args = ap.parse_args()
    layout = make_layout()
    rng = np.random.default_rng(args.seed)
    radio = Radio(layout, rng)
    # A calibration from another session of the same links (another path, other noise).
    other = Session(layout, radio, max(args.epochs, 600), rng)
    cal = estimate_calibration(layout, other.d, other.pos, other.rot)
    s = Session(layout, radio, args.epochs, rng)
    truth_cal = estimate_calibration(layout, s.d, s.pos, s.rot)
    print(f'session: {args.epochs} epochs, relative motion median {s.relative_speed[0]:.2f} '
          f'm/s, p90 {s.relative_speed[1]:.2f} m/s')
    only = [x.strip() for x in args.only.split(',') if x.strip()]
    rows = []
    for fusion in ('epoch', 'window'):
        for calibrated in ((False, True) if fusion == 'epoch' else (False,)):
            for name, grav, alt in CONFIGS:
                label = f'{fusion}: {name}' + (' + calibration' if calibrated else '')
                if only and label not in only:
                    continue
                config = TrackerConfig(range_sigma=STATED_SIGMA, fusion=fusion)
                snap = {}

                def snapshot(k, tr, snap=snap):
                    if k == BIAS_AFTER - 1:
                        snap['bias_early'] = tr.learned_calibration()
                    if gtsam is not None and fusion == 'window' and k > 20 and k % 60 == 0 \
                            and tr.fusion is not None and tr.fusion.hypotheses:
                        snap.setdefault('gtsam', []).append(compare_gtsam(tr))

                # Timed at the steady state: a first short pass loads the compiled kernels
                # this configuration uses from the cache (a once-per-process cost).
                run_session(layout, s.head(WARMUP_EPOCHS), np.random.default_rng(0), config,
                            cal if calibrated else None, grav, alt)
                outs, tr, busy = run_session(layout, s, np.random.default_rng(args.seed + 1),
                                             config, cal if calibrated else None, grav, alt,
                                             snapshot=snapshot)
                fig = score(layout, s, outs)
                fig['ms_per_epoch'] = 1e3 * busy / len(outs)
                if fusion == 'window':
                    fig['bias_early'] = bias_rms(snap.get('bias_early'), truth_cal)
                    fig['bias_end'] = bias_rms(tr.learned_calibration(), truth_cal)
                    fig['gtsam'] = snap.get('gtsam', [])
                rows.append((label, fig))
                print_row(label, fig)
    print_targets(rows)


HEADER = (f'{"configuration":40s}{"pos med/mean [m]":>17}{"head [deg]":>11}{"pub":>7}'
          f'{"in95":>7}{"NEES/med":>9}{"wrong":>7}{"amb":>6}{"unfl":>6}{"ms/ep":>7}'
          f'{"bias@120s/end":>15}')
_printed = []


def print_row(label: str, f: dict) -> None:
    """Print one configuration's figures (the header before the first)."""
    if not _printed:
        print(HEADER)
        _printed.append(True)
    if not f.get('published'):
        print(f'{label:40s} nothing published', flush=True)
        return
    bias = f'{f["bias_early"]:.3f}/{f["bias_end"]:.3f}' if 'bias_end' in f else ''
    print(f'{label:40s}{f["pos_median"]:>8.3f}/{f["pos_mean"]:<8.3f}{f["heading_mean"]:>11.2f}'
          f'{f["published"]:>7.1%}{f["inside"]:>7.1%}{f["nees_ratio"]:>9.2f}'
          f'{f["wrong"]:>7.1%}{f["ambiguous"]:>6.0%}{f["wrong_unflagged"]:>6.1%}'
          f'{f["ms_per_epoch"]:>7.2f}{bias:>15}', flush=True)


def print_targets(rows) -> None:
    """Print each target beside the figure it judges."""
    t = TARGETS
    print()
    print(f'targets: every configuration inside 95% in [{t["inside"][0]:.2f}, '
          f'{t["inside"][1]:.2f}]'
          f', median NEES / chi-square median in [{t["nees_ratio"][0]}, {t["nees_ratio"][1]}], '
          'no wrong twin unflagged; window with gravity + altitude: position mean <= '
          f'{t["pos_mean"]} m, heading mean <= {t["heading_mean_deg"]} deg, learnt biases '
          f'after {BIAS_AFTER} s <= {t["bias_rms"]} m RMS, <= {t["ms_per_epoch"]} ms per epoch '
          f'and <= {t["gtsam_ratio"]}x GTSAM\'s batch solve of the same window')
    for label, f in rows:
        if not f.get('published'):
            continue
        miss = []
        if not t['inside'][0] <= f['inside'] <= t['inside'][1]:
            miss.append(f'inside {f["inside"]:.3f}')
        if not t['nees_ratio'][0] <= f['nees_ratio'] <= t['nees_ratio'][1]:
            miss.append(f'NEES ratio {f["nees_ratio"]:.2f}')
        if f['wrong_unflagged'] > 0.0:
            miss.append('wrong twin unflagged')
        if label == 'window: + gravity + altitude':
            if f['pos_mean'] > t['pos_mean']:
                miss.append('position')
            if f['heading_mean'] > t['heading_mean_deg']:
                miss.append('heading')
            if not f['bias_early'] <= t['bias_rms']:
                miss.append(f'bias {f["bias_early"]:.3f} m')
            if f['ms_per_epoch'] > t['ms_per_epoch']:
                miss.append(f'{f["ms_per_epoch"]:.2f} ms per epoch')
        print(f'  {label:40s} ' + ('all targets met' if not miss else 'MISSED: ' +
                                   ', '.join(miss)))
        for g in f.get('gtsam', []):
            ratio = g['ours_s'] / g['gtsam_s']
            print(f'      same window: ours {g["ours_s"] * 1e3:.2f} ms vs GTSAM batch LM '
                  f'{g["gtsam_s"] * 1e3:.2f} ms ({ratio:.2f}x; target <= '
                  f'{t["gtsam_ratio"]}x); optimum, each in its own graph: ours '
                  f'{g["ours_error"]:.2f}, GTSAM {g["gtsam_error"]:.2f}; ours in GTSAM\'s graph '
                  f'{g["ours_error_in_gtsam"]:.2f}, poses {g["apart_m"]:.3f} m apart at most; '
                  f'our full problem {g["ours_full_s"] * 1e3:.2f} ms')


if __name__ == '__main__':
    main()
