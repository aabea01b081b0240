#!/usr/bin/env python3
"""
Benchmark the core solver: speed vs scipy and GTSAM, global-optimum rate, efficiency.

Problems (one set, measured in one run): the paper's layout (3 tags x 4 anchors, regular,
2.5 m edges), tracked robot at 10 m horizontal distance, random azimuth, altitude in
[-2, 4] m, range noise sigma = 5 cm, and two orientation sets: (a) level robots with a random
yaw, (b) uniformly random orientations; batched rates are the best of three interleaved
passes, all printed. Besides: a flat 6-antenna array on both robots (the
public data set's hexagon, 36 ranges) through the Tracker with its defaults (best of three
runs of the same epochs), a cProfile of a warm single solve and of a hexagon Tracker epoch
(where the time goes), and the start-up time of a fresh process. Prints figures and the
targets beside them; asserts nothing except the correctness of the scipy baseline's Jacobian.

GTSAM (the `gtsam` wheel, optional, benchmark-only) is a second baseline: the same epochs from
the same warm start, one Pose3 with RangeFactorWithTransform3D per range (tag offsets as the
body-to-sensor transform, anchors held fixed), Levenberg-Marquardt with GTSAM's defaults.
Without the wheel that section is skipped with a note.

The solver's arithmetic runs in compiled kernels (numba: uwb_relpose.kernels). The LM is
measured alone too (one problem, a batch serial and parallel), and the kernels' start-up in a
fresh process from the warm cache. Cold and read-only starts are bench_faults.py's.

    python benchmark/bench_core.py            # default run (about 2-4 minutes)
    python benchmark/bench_core.py --quick    # small sizes, a smoke test
"""

import argparse
import cProfile
from importlib import metadata
import io
import os
import platform
import pstats
import subprocess
import sys
import time
from typing import List, Optional

import numpy as np
import scipy
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

import uwb_relpose
from uwb_relpose import (crlb_covariance, estimate_pose, estimate_pose_batch, Layout,
                         predict_ranges, ranges_and_jacobian)
from uwb_relpose.core import geometry, solver
from uwb_relpose.core.stats import chi2_quantile
from uwb_relpose.data.sim import Motion, MotionConfig, RangeSimulator
from uwb_relpose.kernels import lm as lm_kernel
from uwb_relpose.kernels.compile import PARALLEL_MIN_PROBLEMS
from uwb_relpose.tracking.tracker import Tracker

try:                      # optional baseline: pip install gtsam (not a package dependency)
    import gtsam
except ImportError as exc:
    gtsam = None
    GTSAM_MISSING = str(exc)

SIGMA = 0.05
DISTANCE = 10.0
ALTITUDE = (-2.0, 4.0)
WARM_OFFSET = (0.3, 0.1)          # metres, radians: the warm start's distance from the truth
OPTIMUM_TOL = 1e-6                # chi-square slack for "landed on the best restart's cost"
GTSAM_REL_TOL = 1e-9              # "ours at least as good as GTSAM": cost <= GTSAM's (1 + tol)
HEX_RATE = 10.0                   # Hz, epoch rate of the simulated hexagon run
HEX_REPEATS = 3                   # hexagon runs; the best rate is the figure
BATCH_PASSES = 3                  # batched passes of each kind; the best rate is the figure


# ----------------------------------------------------------------------------- problems
def make_problems(layout, k, rng, level):
    """Return truth (pos, rot), noisy ranges and a warm start 0.3 m / 0.1 rad off."""
    az = rng.uniform(0.0, 2 * np.pi, k)
    pos = np.stack([DISTANCE * np.cos(az), DISTANCE * np.sin(az), rng.uniform(*ALTITUDE, k)],
                   -1)
    if level:
        yaw = rng.uniform(-np.pi, np.pi, k)
        rot = geometry.so3_exp(np.stack([0 * yaw, 0 * yaw, yaw], -1))
    else:
        rot = Rotation.random(k, random_state=rng.integers(2 ** 31)).as_matrix()
    f = predict_ranges(layout.tags, layout.anchors, pos, rot)
    d = f + SIGMA * rng.standard_normal(f.shape)
    off = _unit(rng.standard_normal((k, 3))) * WARM_OFFSET[0]
    turn = geometry.so3_exp(_unit(rng.standard_normal((k, 3))) * WARM_OFFSET[1])
    return {'pos': pos, 'rot': rot, 'd': d, 'warm': (pos + off, turn @ rot)}


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def first_start(layout, d):
    """Return the solver's first uninformed start (multilateration + Kabsch): (K,3), (K,3,3)."""
    w = np.full(d.shape, 1.0 / SIGMA ** 2)
    t0, c0 = solver.kabsch_starts(layout, d, w, solver.FREE_6DOF,
                                  np.broadcast_to(np.eye(3), (len(d), 3, 3)))
    return t0[:, 0], c0[:, 0]


# ----------------------------------------------------------------------------- scipy baseline
def left_jacobian(phi):
    """Return J_l(phi) of SO(3): d/dphi exp(phi) v = -[exp(phi) v]x J_l(phi)."""
    theta = np.linalg.norm(phi)
    k = geometry.skew(phi)
    if theta < 1e-5:        # series: I + K/2 + K^2/6, error O(theta^3) < 1e-15
        return np.eye(3) + 0.5 * k + k @ k / 6.0
    return (np.eye(3) + (1.0 - np.cos(theta)) / theta ** 2 * k
            + (theta - np.sin(theta)) / theta ** 3 * (k @ k))


class ScipyProblem:
    """Eq. 2-9 for scipy: x = [t, phi], C = exp(phi) C0, residuals (d - f) / sigma."""

    def __init__(self, layout, d, rot0):
        self.tags, self.anchors = layout.tags, layout.anchors
        self.d, self.rot0 = d, rot0

    def residuals(self, x):
        f = predict_ranges(self.tags, self.anchors, x[:3], geometry.so3_exp(x[3:]) @ self.rot0)
        return ((self.d - f) / SIGMA).ravel()

    def jacobian(self, x):
        # The model's rotation columns are the left (host-frame) perturbation; chain them
        # through exp: d(exp(phi) C0 p)/dphi = -[exp(phi) C0 p]x J_l(phi), so J_phi = J_left J_l.
        _, jac = ranges_and_jacobian(self.tags, self.anchors, x[:3],
                                     geometry.so3_exp(x[3:]) @ self.rot0)
        jac = jac.reshape(-1, 6)
        out = np.empty_like(jac)
        out[:, :3] = jac[:, :3]
        out[:, 3:] = jac[:, 3:] @ left_jacobian(x[3:])
        return -out / SIGMA

    def solve(self, pos0):
        res = least_squares(self.residuals, np.concatenate([pos0, np.zeros(3)]),
                            jac=self.jacobian, method='lm')
        rot = geometry.so3_exp(res.x[3:]) @ self.rot0
        return res.x[:3], rot, float(res.fun @ res.fun)


def check_scipy_jacobian(layout, rng):
    """Assert the phi-parameterised Jacobian against central differences (large angles)."""
    h = 1e-6
    for _ in range(20):
        rot0 = Rotation.random(random_state=rng.integers(2 ** 31)).as_matrix()
        d = rng.uniform(5.0, 15.0, (layout.m, layout.n))
        prob = ScipyProblem(layout, d, rot0)
        x = np.concatenate([rng.uniform(-10, 10, 3), _unit(rng.standard_normal(3))
                            * rng.uniform(0.0, 3.0)])
        x[3:] *= 1.0 if rng.uniform() < 0.8 else 1e-7 / max(np.linalg.norm(x[3:]), 1e-300)
        num = np.stack([(prob.residuals(x + h * e) - prob.residuals(x - h * e)) / (2 * h)
                        for e in np.eye(6)], -1)
        # Central differences: truncation ~h^2, rounding ~eps*|r|/h ~ 1e-16*300/1e-6 = 3e-8
        # in units of the normalised residual (entries up to ~1/sigma*lever ~ 50).
        err = np.abs(num - prob.jacobian(x)).max()
        assert err < 1e-5, f'scipy baseline Jacobian off by {err:.2e}'


# ----------------------------------------------------------------------------- GTSAM baseline
class GtsamProblem:
    """
    Eq. 2-9 as a GTSAM factor graph: one Pose3 (FB in FG), anchors fixed, one range factor each.

    RangeFactorWithTransform3D(pose, anchor, d_ij, sigma, body_T_sensor = tag i's offset)
    measures |pose * p_i - a_j|; the anchors are Point3 variables held by NonlinearEquality, so
    the problem is exactly ours (same residuals, same weights), solved by GTSAM's LM.
    """

    def __init__(self, layout, sigma):
        self.tags, self.anchors = layout.tags, layout.anchors
        self.noise = gtsam.noiseModel.Isotropic.Sigma(1, sigma)
        self.offsets = [gtsam.Pose3(gtsam.Rot3(), p) for p in layout.tags]
        self.pose_key = gtsam.symbol('x', 0)
        self.anchor_keys = [gtsam.symbol('a', j) for j in range(len(layout.anchors))]
        self.params = gtsam.LevenbergMarquardtParams()       # GTSAM's defaults

    def solve(self, d, pos0, rot0):
        """Return (position, rotation) from the warm start, building the graph per epoch."""
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        values.insert(self.pose_key, gtsam.Pose3(gtsam.Rot3(rot0), pos0))
        for key, a in zip(self.anchor_keys, self.anchors):
            values.insert(key, a)
            graph.add(gtsam.NonlinearEqualityPoint3(key, a))
        for i, offset in enumerate(self.offsets):
            for j, key in enumerate(self.anchor_keys):
                if np.isfinite(d[i, j]):
                    graph.add(gtsam.RangeFactorWithTransform3D(self.pose_key, key, d[i, j],
                                                               self.noise, offset))
        out = gtsam.LevenbergMarquardtOptimizer(graph, values, self.params).optimize()
        pose = out.atPose3(self.pose_key)
        return np.asarray(pose.translation()), np.asarray(pose.rotation().matrix())


def chi_square(layout, d, sigma, pos, rot):
    """Return sum ((d - f) / sigma)^2 over the finite ranges: one metric for both solvers."""
    r = (d - predict_ranges(layout.tags, layout.anchors, pos, rot)) / sigma
    return float(np.nansum(r * r))


def compare_gtsam(layout, prob, n):
    """Time ours vs GTSAM on the first n epochs from the same warm start; compare their costs."""
    d, (wp, wr) = prob['d'], prob['warm']
    gt = GtsamProblem(layout, SIGMA)
    ours, theirs = [None] * n, [None] * n

    def run_ours(i):
        res = estimate_pose(layout, d[i], SIGMA, initial=(wp[i], wr[i]))
        ours[i] = (res.position, res.rotation)

    def run_gtsam(i):
        theirs[i] = gt.solve(d[i], wp[i], wr[i])

    for fn in (run_ours, run_gtsam):          # one untimed pass: first-call costs aside
        fn(0)
    t_ours = time_singles(run_ours, n)
    t_gtsam = time_singles(run_gtsam, n)
    c_ours = np.array([chi_square(layout, d[i], SIGMA, *ours[i]) for i in range(n)])
    c_gtsam = np.array([chi_square(layout, d[i], SIGMA, *theirs[i]) for i in range(n)])
    return {'ours': t_ours, 'gtsam': t_gtsam, 'n': n,
            'as_good': float(np.mean(c_ours <= c_gtsam * (1.0 + GTSAM_REL_TOL))),
            'median_rel': float(np.median((c_ours - c_gtsam) / c_gtsam))}


# ----------------------------------------------------------------------------- hexagon
def hexagon_layout():
    """Return the public data set's flat array: 6 radios per robot on a 0.32 m circle, z = 0."""
    ang = np.arange(6) * np.pi / 3
    hexa = np.stack([0.32 * np.cos(ang), 0.32 * np.sin(ang), 0 * ang], -1)
    return Layout([f't{i}' for i in range(6)], hexa, [f'a{i}' for i in range(6)], hexa)


def hexagon_epochs(layout, n, seed):
    """Return n epochs (stamp ns, truth pos, truth rot, ranges (6, 6)) along the default circle."""
    motion = Motion(MotionConfig(), seed=seed)
    sim = RangeSimulator(layout, SIGMA, seed=seed)
    out = []
    for k in range(n):
        pos, rot = motion.pose(k / HEX_RATE)
        out.append((int((k + 1) * 1e9 / HEX_RATE), pos, rot, sim.ranges(pos, rot)))
    return out


def feed(tracker, layout, epoch):
    """Feed one epoch's ranges to the Tracker as the node would, and solve it."""
    stamp, _, _, d = epoch
    for i, tag in enumerate(layout.tag_ids):
        for j, anchor in enumerate(layout.anchor_ids):
            tracker.add_range(f'{tag}:{anchor}', float(d[i, j]), 0.0, 0.0, 100.0, stamp, stamp)
    return tracker.solve()


def hexagon_rate(n, seed, repeats=HEX_REPEATS):
    """
    Return hexagon Tracker figures: epochs/s, published share, GTSAM warm solve of the same.

    The run is repeated with a fresh Tracker (the same epochs, so the same work) and the best
    rate is the figure: on a shared machine a slow spell only ever lowers a rate; all of them
    are returned too.
    """
    layout = hexagon_layout()
    epochs = hexagon_epochs(layout, n + 1, seed)
    rates = []
    for _ in range(repeats):
        tracker = Tracker(layout)
        feed(tracker, layout, epochs[0])    # the first epoch is uninformed: not in the rate
        warm = []
        t = time.perf_counter()
        published = 0
        for ep in epochs[1:]:
            warm.append(tracker.last)
            published += feed(tracker, layout, ep).publish
        rates.append(n / (time.perf_counter() - t))
    out = {'rate': max(rates), 'rates': rates, 'published': published / n, 'n': n,
           'stats': dict(tracker.stats)}
    if gtsam is not None:
        gt = GtsamProblem(layout, SIGMA)
        picks = [k for k in range(n) if warm[k] is not None]
        m = min(len(picks), 50)
        out['gtsam'] = time_singles(
            lambda i: gt.solve(epochs[picks[i] + 1][3], warm[picks[i]][1], warm[picks[i]][2]),
            m)
        out['gtsam_n'] = m
    return out


# ----------------------------------------------------------------------------- profile
def profile_text(fn, top):
    """Return the cProfile top functions (by own time) of fn() as text."""
    prof = cProfile.Profile()
    prof.enable()
    fn()
    prof.disable()
    buf = io.StringIO()
    stats = pstats.Stats(prof, stream=buf).sort_stats('tottime')
    stats.print_stats(top)
    lines = buf.getvalue().splitlines()
    start = next(i for i, line in enumerate(lines) if line.lstrip().startswith('ncalls'))
    total = next(line for line in lines if 'function calls' in line).strip()
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__))) + os.sep
    return [total] + [line.replace(root, '').replace(sys.prefix + os.sep, '<env>/')
                      for line in lines[start:] if line.strip()]


def profiles(layout, prob, n, top):
    """Profile n warm single solves of the paper layout and n hexagon Tracker epochs."""
    d, (wp, wr) = prob['d'], prob['warm']
    warm = profile_text(lambda: [estimate_pose(layout, d[i], SIGMA, initial=(wp[i], wr[i]))
                                 for i in range(n)], top)
    hexa = hexagon_layout()
    epochs = hexagon_epochs(hexa, n + 1, 7)
    tracker = Tracker(hexa)
    feed(tracker, hexa, epochs[0])
    tracked = profile_text(lambda: [feed(tracker, hexa, ep) for ep in epochs[1:]], top)
    return warm, tracked


# ----------------------------------------------------------------------------- start-up
STARTUP_SCRIPT = """
import time
t0 = time.perf_counter()
import numpy as np
from uwb_relpose import Layout, estimate_pose
t1 = time.perf_counter()
lay = Layout.regular(2.5, 2.5)
d = np.full((3, 4), 10.0) + np.arange(12).reshape(3, 4) * 0.01
estimate_pose(lay, d, 0.05)
t2 = time.perf_counter()
print(t1 - t0, t2 - t1)
"""


def child_env(**extra) -> dict:
    """
    Return an environment in which a fresh `python -c` imports this process's uwb_relpose.

    Run from a checkout, `python -c` would put the working directory first on its path and
    import the source tree instead of the installed copy measured here; so the children run
    in / with the measured copy's directory first on PYTHONPATH.
    """
    env = dict(os.environ, **extra)
    here = os.path.dirname(os.path.dirname(os.path.abspath(uwb_relpose.__file__)))
    env['PYTHONPATH'] = here + os.pathsep + env.get('PYTHONPATH', '')
    return env


def startup():
    """Return (import s, first uninformed solve s, process wall s) of a fresh interpreter."""
    t = time.perf_counter()
    out = subprocess.run([sys.executable, '-c', STARTUP_SCRIPT], capture_output=True,
                         text=True, check=True, env=child_env(), cwd='/')
    wall = time.perf_counter() - t
    imp, first = (float(v) for v in out.stdout.split())
    return imp, first, wall


# ----------------------------------------------------------------------------- LM kernel
KERNEL_STARTUP = """
import sys, time
t0 = time.perf_counter()
import numpy as np
from uwb_relpose import estimate_pose_batch, Layout
from uwb_relpose.core import solver
t1 = time.perf_counter()
solver.warm_up()
t2 = time.perf_counter()
if sys.argv[1] == 'parallel':
    lay = Layout.regular(2.5, 2.5)
    d = np.linalg.norm(lay.tags[:, None] + [10.0, 0.0, 0.0] - lay.anchors, axis=-1)
    estimate_pose_batch(lay, np.repeat(d[None], 64, 0), 0.05,
                        initial=(np.array([10.0, 0.0, 0.0]), np.eye(3)))
print(t1 - t0, t2 - t1, time.perf_counter() - t2)
"""


def kernel_startup(parallel=True):
    """
    Return (import s, both kernels' serial warm-up s, their first parallel batch s).

    Fresh process, the measured copy's own cache; the serial warm-up is solver.warm_up (what
    the estimator runs at start), the parallel one a batch of 64 epochs (both kernels'
    threaded versions).
    """
    out = subprocess.run([sys.executable, '-c', KERNEL_STARTUP,
                          'parallel' if parallel else 'serial'], capture_output=True,
                         text=True, check=True, env=child_env(), cwd='/')
    return tuple(float(v) for v in out.stdout.split())


def kernel_figures(layout, prob, sizes):
    """Measure the kernel alone (one problem, a batch) and its start-up in fresh processes."""
    out = {'warm_cache': kernel_startup()}
    d, (wp, wr) = prob['d'], prob['warm']
    sw = np.full(d.shape, 1.0 / SIGMA)
    args = (layout.tags, layout.anchors)
    n1 = sizes['single']
    lm_kernel.levenberg_marquardt(*args, d[:100], sw[:100], wp[:100], wr[:100], parallel=True)
    out['k1_kernel'] = time_singles(lambda i: lm_kernel.levenberg_marquardt(
        *args, d[i:i + 1], sw[i:i + 1], wp[i:i + 1], wr[i:i + 1]), n1)
    k = len(d)
    out['k'] = k
    out['kb_serial'] = min(time_once(lambda: lm_kernel.levenberg_marquardt(
        *args, d, sw, wp, wr, parallel=False))[0] for _ in range(3))
    out['kb_parallel'] = min(time_once(lambda: lm_kernel.levenberg_marquardt(
        *args, d, sw, wp, wr, parallel=True))[0] for _ in range(3))
    out['threads'] = numba_threads()
    return out


def numba_threads():
    """Return numba's thread count and threading layer (after a parallel call)."""
    import numba
    try:
        layer = numba.threading_layer()
    except ValueError:
        layer = 'not initialised'
    return f'{numba.get_num_threads()} threads, {layer} layer'


def report_kernel(kf, single_warm):
    """Print the kernel section."""
    def us(s):
        return f'{1e6 * s:9.1f} us'

    print('=== compiled kernels (numba): the LM alone, paper layout, warm '
          '0.3 m/0.1 rad, set (b) ===')
    print(f'  K = 1:  {us(kf["k1_kernel"])} of the warm single estimate_pose\'s '
          f'{us(single_warm)} ({100 * kf["k1_kernel"] / single_warm:.0f}%; the rest is the '
          'pipeline around it)')
    k = kf['k']
    print(f'  K = {k:,} batch: serial {k / kf["kb_serial"]:10,.0f} solves/s   parallel '
          f'{k / kf["kb_parallel"]:10,.0f}/s ({kf["threads"]})')
    w = kf['warm_cache']
    print('  start-up of the compiled kernels in a fresh process, warm cache (solver.warm_up, '
          'then a first batch of 64 on the threads):')
    print(f'  import {w[0]:.2f} s, load serial {w[1]:.2f} s, parallel {w[2]:.2f} s (cold and '
          'read-only starts: bench_faults.py)')
    print()


# ----------------------------------------------------------------------------- measurements
def time_singles(fn, n):
    """Return the median wall time (s) of fn(i) for i < n."""
    times = np.empty(n)
    for i in range(n):
        t = time.perf_counter()
        fn(i)
        times[i] = time.perf_counter() - t
    return float(np.median(times))


def time_once(fn):
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def restart_best(layout, d, pos, restarts, rng):
    """
    Return the lowest cost of `restarts` LM runs per epoch from random starts (one batch).

    Starts: rotations uniform on SO(3), positions within +/-3 m of the truth `pos` per axis
    (as in test_solver). The lowest cost, converged or not, is attained by some pose, so it
    bounds the global minimum from above.
    """
    k = len(d)
    start_pos = pos[:, None] + rng.uniform(-3.0, 3.0, (k, restarts, 3))
    start_rot = Rotation.random(k * restarts, random_state=rng.integers(2 ** 31)).as_matrix()
    out = lm_kernel.levenberg_marquardt(layout.tags, layout.anchors,
                                        np.repeat(d, restarts, 0),
                                        np.full((k * restarts,) + d.shape[1:], 1.0 / SIGMA),
                                        start_pos.reshape(-1, 3), start_rot)
    return out[2].reshape(k, restarts).min(axis=1)


def efficiency(layout, prob, pos, rot):
    """Return RMSE / sqrt(mean trace CRLB at truth) for translation and rotation."""
    cov = crlb_covariance(layout, prob['pos'], prob['rot'], SIGMA)
    et = np.sum((pos - prob['pos']) ** 2, -1)
    er = geometry.rotation_error(prob['rot'], rot) ** 2
    pt = np.trace(cov[:, :3, :3], axis1=1, axis2=2)
    pr = np.trace(cov[:, 3:, 3:], axis1=1, axis2=2)
    return np.sqrt(et.mean() / pt.mean()), np.sqrt(er.mean() / pr.mean())


def honesty(prob, res):
    """
    Return (share inside the chi-square(6) 95% bound, median NEES / chi-square(6) median).

    The published covariance judged two-sided: too small gives a share under 0.95 and a
    ratio over 1, too wide a share over 0.95 and a ratio under 1.
    """
    e = np.concatenate([res.position - prob['pos'],
                        geometry.so3_log(res.rotation @ np.swapaxes(prob['rot'], 1, 2))], -1)
    nees = np.einsum('ki,ki->k', e, np.linalg.solve(res.covariance, e[..., None])[..., 0])
    return float(np.mean(nees <= chi2_quantile(0.95, 6))), \
        float(np.median(nees) / chi2_quantile(0.5, 6))


def run_set(layout, name, prob, sizes, rng):
    """Measure one orientation set; return a dict of figures."""
    k_batch = len(prob['d'])
    out = {'name': name}
    d, warm = prob['d'], prob['warm']
    # Single solves, the public API one epoch at a time.
    n1 = sizes['single']
    out['single_cold'] = time_singles(lambda i: estimate_pose(layout, d[i], SIGMA), n1)
    out['single_warm'] = time_singles(
        lambda i: estimate_pose(layout, d[i], SIGMA, initial=(warm[0][i], warm[1][i])), n1)
    # Batched, all K at once. Batches this large run on numba's threads: a first batch of the
    # threshold's size loads (or, in a fresh cache, compiles) those kernels before the clock.
    n_par = PARALLEL_MIN_PROBLEMS
    estimate_pose_batch(layout, d[:n_par], SIGMA)
    estimate_pose_batch(layout, d[:n_par], SIGMA, initial=(warm[0][:n_par], warm[1][:n_par]))
    # BATCH_PASSES passes of each, interleaved; the best is the figure (a slow spell of a
    # shared machine only ever lowers a rate) and every pass is printed.
    passes = {'cold': [], 'warm': []}
    for _ in range(BATCH_PASSES):
        t, cold = time_once(lambda: estimate_pose_batch(layout, d, SIGMA))
        passes['cold'].append(t / k_batch)
        t, warm_res = time_once(lambda: estimate_pose_batch(layout, d, SIGMA, initial=warm))
        passes['warm'].append(t / k_batch)
    out['batch_cold'], out['batch_warm'] = min(passes['cold']), min(passes['warm'])
    out['batch_passes'] = passes
    # scipy baseline from the same starts: the solver's first uninformed hypothesis, or the
    # same warm start. One start only (no alternative hypotheses).
    t0, c0 = first_start(layout, d)
    ns = sizes['scipy']
    sc_cold = [None] * ns

    def scipy_cold(i):
        sc_cold[i] = ScipyProblem(layout, d[i], c0[i]).solve(t0[i])

    def scipy_warm(i):
        ScipyProblem(layout, d[i], warm[1][i]).solve(warm[0][i])

    out['scipy_single_cold'] = time_singles(scipy_cold, min(n1, ns))
    out['scipy_single_warm'] = time_singles(scipy_warm, min(n1, ns))
    t, _ = time_once(lambda: [scipy_cold(i) for i in range(ns)])
    out['scipy_loop_cold'] = t / ns
    t, _ = time_once(lambda: [scipy_warm(i) for i in range(ns)])
    out['scipy_loop_warm'] = t / ns
    # Global optimum vs the best of R random restarts (first n_opt epochs of the same set).
    n_opt = sizes['optimum']
    best = restart_best(layout, d[:n_opt], prob['pos'][:n_opt], sizes['restarts'], rng)
    out['optimum'] = np.mean(cold.cost[:n_opt] <= best + OPTIMUM_TOL)
    out['optimum_n'] = n_opt
    sc_cost = np.array([c for _, _, c in sc_cold[:min(ns, n_opt)]])
    out['scipy_optimum'] = np.mean(sc_cost <= best[:len(sc_cost)] + OPTIMUM_TOL)
    out['scipy_optimum_n'] = len(sc_cost)
    # Statistical efficiency (uninformed and warm) on all K epochs.
    out['eff_cold'] = efficiency(layout, prob, cold.position, cold.rotation)
    out['eff_warm'] = efficiency(layout, prob, warm_res.position, warm_res.rotation)
    out['honest'] = honesty(prob, cold)
    out['converged'] = cold.converged.mean()
    if gtsam is not None:
        out['gtsam'] = compare_gtsam(layout, prob, n1)
    out['k'] = k_batch
    out['scipy_n'] = ns
    out['single_n'] = n1
    return out


# ----------------------------------------------------------------------------- report
def report(results, extra, sizes, elapsed):
    def ms(s):
        return f'{1e3 * s:8.3f} ms'

    def rate(s):
        return f'{1.0 / s:10,.0f} solves/s'

    print()
    for r in results:
        print(f'=== {r["name"]} ===')
        print(f'single estimate_pose, median of {r["single_n"]} (scipy baseline: median of '
              f'{min(r["single_n"], r["scipy_n"])}):')
        for mode in ('cold', 'warm'):
            ours, base = r[f'single_{mode}'], r[f'scipy_single_{mode}']
            label = 'uninformed' if mode == 'cold' else 'warm 0.3 m/0.1 rad'
            print(f'  {label:20s} {ms(ours)}   scipy lm {ms(base)}   speed-up '
                  f'{base / ours:6.2f}x   (target >= 5x)')
        print(f'estimate_pose_batch, K = {r["k"]:,} (scipy: loop over {r["scipy_n"]:,} of the '
              'same problems):')
        for mode in ('cold', 'warm'):
            ours, base = r[f'batch_{mode}'], r[f'scipy_loop_{mode}']
            label = 'uninformed' if mode == 'cold' else 'warm 0.3 m/0.1 rad'
            target = '20,000' if mode == 'cold' else '100,000'
            every = ', '.join(f'{1 / t:,.0f}' for t in r['batch_passes'][mode])
            print(f'  {label:20s} {rate(ours)}   scipy lm {rate(base)}   speed-up '
                  f'{base / ours:6.1f}x   (target >= {target} solves/s; best of {every})')
        if 'gtsam' in r:
            g = r['gtsam']
            print(f'GTSAM warm single solve (RangeFactorWithTransform3D, LM defaults, graph built '
                  f'per epoch), median of {g["n"]}, same epochs and warm starts:')
            print(f'  estimate_pose {ms(g["ours"])}   GTSAM {ms(g["gtsam"])}   ours / GTSAM '
                  f'{g["ours"] / g["gtsam"]:6.2f}x   (target <= 0.5x)')
            print(f"  ours at least as good (chi-square <= GTSAM's x (1 + {GTSAM_REL_TOL:g})): "
                  f'{100 * g["as_good"]:.1f}% of {g["n"]}   (target >= 99%); median '
                  f'(ours - GTSAM) / GTSAM = {g["median_rel"]:.2e}')
        print(f'global optimum (uninformed, cost <= best of {sizes["restarts"]} random restarts '
              f'+ {OPTIMUM_TOL:g}):')
        print(f'  estimate_pose        {100 * r["optimum"]:7.2f}% of {r["optimum_n"]:,}'
              '   (target >= 99.9%)')
        print(f'  scipy lm, 1st start  {100 * r["scipy_optimum"]:7.2f}% of '
              f'{r["scipy_optimum_n"]:,}')
        print(f'statistical efficiency RMSE / sqrt(mean trace CRLB at truth), K = {r["k"]:,}:')
        (tc, rc), (tw, rw) = r['eff_cold'], r['eff_warm']
        print(f'  uninformed           translation {tc:6.3f}   rotation {rc:6.3f}'
              '   (target <= 1.05)')
        print(f'  warm 0.3 m/0.1 rad   translation {tw:6.3f}   rotation {rw:6.3f}')
        print(f'  converged (uninformed): {100 * r["converged"]:.2f}%')
        inside, ratio = r['honest']
        print(f'published covariance (uninformed), K = {r["k"]:,}: {100 * inside:.1f}% inside '
              f'the chi-square(6) 95% bound (target 90-99%), median NEES / chi-square median '
              f'{ratio:.2f} (target 0.5-1.5)')
        print()
    hexa = extra['hexagon']
    print('=== flat hexagon (6 tags, 6 anchors, 0.32 m radius, z = 0; 36 ranges) through the '
          'Tracker, defaults ===')
    print(f'  default circle motion (10 m radius) at {HEX_RATE:g} Hz, {hexa["n"]} warm epochs: '
          f'{hexa["rate"]:8.1f} epochs/s   (target >= 1,000; best of '
          f'{", ".join(f"{r:.0f}" for r in hexa["rates"])}), published '
          f'{100 * hexa["published"]:.1f}%')
    print(f'  tracker counters: {hexa["stats"]}')
    if 'gtsam' in hexa:
        print(f"  GTSAM warm solve of the same epochs (36 ranges, from the Tracker's warm start),"
              f' median of {hexa["gtsam_n"]}: {ms(hexa["gtsam"])} = '
              f'{1.0 / hexa["gtsam"]:8.1f} solves/s')
    print()
    imp, first, wall = extra['startup']
    print('=== start-up of a fresh interpreter (core only; the node adds rclpy) ===')
    print(f'  import uwb_relpose {imp:6.3f} s, first uninformed solve {first:6.3f} s, process '
          f'wall {wall:6.3f} s   (target: first pose within 3 s of start)')
    print()
    for title, lines in (('warm single estimate_pose, paper layout', extra['profile'][0]),
                         ('hexagon Tracker epoch (default pipeline)', extra['profile'][1])):
        print(f'=== profile: {title}, {sizes["profile"]} calls, top {sizes["top"]} by own '
              'time (cProfile inflates Python-call overhead) ===')
        for line in lines:
            print('  ' + line)
        print()
    report_kernel(extra['kernel'], results[-1]['single_warm'])
    figures_table(results, hexa, extra['startup'], extra['kernel'])
    print(f'total benchmark time {elapsed:.1f} s')


def figures_table(results, hexa, start, kf):
    """Print each target beside its measured value."""
    rows = []
    for r in results:
        tag = r['name'][:3]
        if 'gtsam' in r:
            g = r['gtsam']
            rows.append((f'{tag} warm single solve / GTSAM', '<= 0.5x',
                         f'{g["ours"] / g["gtsam"]:.2f}x ({1e3 * g["ours"]:.3f} vs '
                         f'{1e3 * g["gtsam"]:.3f} ms)'))
            rows.append((f'{tag} optimum at least as good as GTSAM', '>= 99%',
                         f'{100 * g["as_good"]:.1f}%'))
        else:
            rows.append((f'{tag} warm single solve / GTSAM', '<= 0.5x', 'skipped (no gtsam)'))
        rows.append((f'{tag} batched warm solves/s', '>= 100,000', f'{1 / r["batch_warm"]:,.0f}'))
        rows.append((f'{tag} batched uninformed solves/s', '>= 20,000',
                     f'{1 / r["batch_cold"]:,.0f}'))
        rows.append((f'{tag} inside 95% / median NEES ratio', '0.90-0.99 / 0.5-1.5',
                     f'{r["honest"][0]:.3f} / {r["honest"][1]:.2f}'))
    gt = f' (GTSAM one warm solve {1e3 * hexa["gtsam"]:.3f} ms)' if 'gtsam' in hexa else ''
    rows.append(('hexagon Tracker epochs/s', '>= 1,000', f'{hexa["rate"]:,.1f}{gt}'))
    rows.append(('start-up: import + first solve', '<= 3 s (node)',
                 f'{start[0] + start[1]:.2f} s (process {start[2]:.2f} s)'))
    rows.append(('kernels start-up, warm cache (import + warm-up)', '<= 3 s (node)',
                 f'{kf["warm_cache"][0] + kf["warm_cache"][1]:.2f} s'))
    width = max(len(r[0]) for r in rows)
    print('=== figures vs targets ===')
    print(f'  {"figure":{width}s}  {"target":19s}  measured')
    for name, target, value in rows:
        print(f'  {name:{width}s}  {target:19s}  {value}')


def main(argv: Optional[List[str]] = None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--quick', action='store_true', help='small sizes (smoke test)')
    parser.add_argument('--seed', type=int, default=1, help='random seed (default 1)')
    args = parser.parse_args(argv)
    sizes = ({'batch': 300, 'single': 20, 'scipy': 50, 'optimum': 100, 'restarts': 50,
              'hexagon': 30, 'profile': 20, 'top': 12}
             if args.quick else
             {'batch': 10000, 'single': 200, 'scipy': 1000, 'optimum': 1000, 'restarts': 50,
              'hexagon': 300, 'profile': 100, 'top': 15})
    rng = np.random.default_rng(args.seed)
    layout = Layout.regular(2.5, 2.5)
    start = time.perf_counter()
    check_scipy_jacobian(layout, rng)
    try:
        load = ' load average %.2f %.2f %.2f' % os.getloadavg()
    except OSError:
        load = ''
    print(f'uwb_relpose core benchmark: python {platform.python_version()}, numpy '
          f'{np.__version__}, scipy {scipy.__version__}, {os.cpu_count()} CPUs,{load}')
    print(f'OPENBLAS_CORETYPE={os.environ.get("OPENBLAS_CORETYPE", "(unset)")}, seed '
          f'{args.seed}{", quick" if args.quick else ""}')
    print(f'problems: paper layout (3 tags x 4 anchors, 2.5 m edges), d = {DISTANCE:g} m '
          f'horizontal, altitude {ALTITUDE[0]:g}..{ALTITUDE[1]:g} m, sigma = {SIGMA * 100:g} cm')
    print("scipy baseline: least_squares(method='lm'), analytic Jacobian, x = [t, phi], "
          'C = exp(phi) C0 (Jacobian checked against finite differences: ok);')
    print("  started from the solver's first uninformed hypothesis (multilateration + Kabsch) "
          'or the same warm start: one start, no alternative hypotheses')
    if gtsam is None:
        print(f'GTSAM baseline skipped: {GTSAM_MISSING} (pip install gtsam; benchmark-only)')
    else:
        print(f'GTSAM baseline: gtsam {metadata.version("gtsam")}, one Pose3 and '
              'RangeFactorWithTransform3D per range, anchors fixed, LM defaults')
    results = []
    for name, level in (('(a) level robots, random yaw', True),
                        ('(b) uniformly random orientations', False)):
        prob = make_problems(layout, sizes['batch'], rng, level)
        results.append(run_set(layout, name, prob, sizes, rng))
    extra = {'hexagon': hexagon_rate(sizes['hexagon'], args.seed),
             'startup': startup(),
             'profile': profiles(layout, prob, sizes['profile'], sizes['top']),
             'kernel': kernel_figures(layout, prob, sizes)}
    report(results, extra, sizes, time.perf_counter() - start)
    return 0


if __name__ == '__main__':
    sys.exit(main())
