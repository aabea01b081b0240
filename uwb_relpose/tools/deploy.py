"""
Deployment study numerics: pose sets (eq. 4-3), Monte Carlo RMSE, sweeps, fits, planning.

Pure numpy (no rclpy): `uwb_relpose.tools.plan` is the command line around it. Sizes are the edge
lengths of the regular simplices of `Layout.regular` (anchors: tetrahedron with its base on the
host deck; tags: triangle in the tracked robot's z = 0 plane): the paper's appendix shows the
regular shape maximises the altitudes for a given circumradius or volume.
"""

from dataclasses import dataclass, field, replace
import math
import time
from typing import Callable, Iterator, Optional, Sequence

import numpy as np

from uwb_relpose.core import geometry
from uwb_relpose.core.crlb import (crlb_covariance, crlb_errors, orientation_error_approx,
                                   position_error_approx, smallest_singular_value,
                                   UnobservableError)
from uwb_relpose.core.layout import Layout
from uwb_relpose.core.model import predict_ranges
from uwb_relpose.core.solver import estimate_pose_batch

DEFAULT_SIGMA = 0.05                 # paper section IV: 5 cm range noise
DEFAULT_TRIALS = 50                  # paper section IV: 50 Monte Carlo runs per pose
DEFAULT_AZIMUTHS = 12                # 30 degrees apart: 4 samples per 120-degree anchor symmetry
DEFAULT_ALTITUDES = (-1.0, 0.0, 1.0, 2.0, 3.0)
# Identity + 4 random rotations: on the layouts checked (L_a, L_t from 1.5 to 4 m, d 4-10 m) the
# worst CRLB over them equals that over identity + 8, at half the Monte Carlo cost, which keeps
# the default sweep with the uninformed start (about 1,400 solves/s at 10 m) near a minute.
DEFAULT_RANDOM_ORIENTATIONS = 4
# The random orientation set is drawn from its own fixed seed so that every run (and every
# --seed, which only drives the range noise) evaluates the same poses.
ORIENTATION_SEED = 20240607
# Solves per call of the batched solver: large enough for its vectorisation to pay off
# (throughput is flat from ~5k up), small enough for progress and Ctrl-C to stay responsive.
MC_BATCH = 10000
# Rounds of "verification missed, enlarge and verify again" before plan_layout gives up.
MAX_REFINEMENTS = 4
FACTORS = ('distance', 'anchor_size', 'tag_size', 'altitude')
Progress = Optional[Callable[[int], None]]


class PlanError(ValueError):
    """Targets that no size in the allowed range meets; the message names the option to change."""


@dataclass(frozen=True)
class Study:
    """Pose set (eq. 4-3) and Monte Carlo settings shared by sweep, plan and bound."""

    sigma: float = DEFAULT_SIGMA
    trials: int = DEFAULT_TRIALS
    azimuths: int = DEFAULT_AZIMUTHS
    altitudes: tuple = DEFAULT_ALTITUDES
    orientations: str = 'random'
    random_orientations: int = DEFAULT_RANDOM_ORIENTATIONS
    start: str = 'uninformed'
    crlb_only: bool = False
    seed: int = 0

    def rotations(self) -> np.ndarray:
        """Return the orientation set (R, 3, 3) of the tracked robot."""
        return orientation_set(self.orientations, self.random_orientations)

    def poses(self, distance: float, altitudes: Optional[Sequence[float]] = None):
        """Return the poses at one horizontal distance: positions (K, 3), rotations (K, 3, 3)."""
        alts = self.altitudes if altitudes is None else altitudes
        return pose_set(distance, alts, self.azimuths, self.rotations())

    def describe(self, altitudes: Optional[Sequence[float]] = None) -> str:
        """Return a one-line text of the pose set and noise settings."""
        alts = list(self.altitudes if altitudes is None else altitudes)
        n_rot = len(self.rotations())
        text = (f'{self.azimuths} azimuths x {len(alts)} altitudes {_fmt_list(alts)} m x '
                f'{n_rot} orientations ({self.orientations}) = '
                f'{self.azimuths * len(alts) * n_rot} poses; sigma {self.sigma:g} m')
        if self.crlb_only:
            return text + '; CRLB only (no Monte Carlo)'
        return text + f'; {self.trials} trials per pose, {self.start} start, seed {self.seed}'


def _fmt_list(values) -> str:
    return '[' + ', '.join(f'{v:g}' for v in values) + ']'


# ----------------------------------------------------------------------------- pose set
def orientation_set(kind: str = 'random', count: int = DEFAULT_RANDOM_ORIENTATIONS) -> np.ndarray:
    """Return tracked-robot rotations: 'level' (4 yaws) or 'random' (identity + count random)."""
    if kind == 'level':
        # Ground robots on one floor: roll = pitch = 0, the yaw turns the tag triangle.
        yaws = np.deg2rad([0.0, 90.0, 180.0, 270.0])
        return geometry.so3_exp(np.stack([0 * yaws, 0 * yaws, yaws], -1))
    if kind == 'random':
        # Imported here: scipy.spatial takes about 0.6 s to import, and `evaluate` (which
        # imports this module for its plots) never needs it.
        from scipy.spatial.transform import Rotation
        rand = Rotation.random(count, random_state=ORIENTATION_SEED).as_matrix().reshape(-1, 3, 3)
        return np.concatenate([np.eye(3)[None], rand])
    raise ValueError(f"orientations: must be 'level' or 'random', got {kind!r}")


def pose_set(distance: float, altitudes: Sequence[float], azimuths: int,
             rotations: np.ndarray):
    """
    Return every (azimuth, altitude, rotation) pose at horizontal distance d (eq. 4-3, Fig. 6).

    The tracked origin is at (d cos a, d sin a, z) in FG for a = 0, 360/azimuths, ... degrees.
    """
    az = 2.0 * np.pi * np.arange(azimuths) / azimuths
    alts = np.asarray(altitudes, float)
    rots = np.asarray(rotations, float)
    ia, iz, ir = (g.ravel() for g in np.meshgrid(np.arange(len(az)), np.arange(len(alts)),
                                                 np.arange(len(rots)), indexing='ij'))
    pos = np.stack([distance * np.cos(az[ia]), distance * np.sin(az[ia]), alts[iz]], -1)
    return pos, rots[ir]


# ----------------------------------------------------------------------------- errors
def crlb_pose_errors(layout: Layout, positions, rotations, sigma: float):
    """
    Return sqrt(trace) of the CRLB position and rotation blocks per pose (eq. 2-6).

    A pose whose Fisher information is singular gets inf (no finite bound) instead of raising.
    """
    positions = np.asarray(positions, float)
    rotations = np.asarray(rotations, float)
    try:
        return crlb_errors(crlb_covariance(layout, positions, rotations, sigma))
    except UnobservableError:
        pass
    et = np.full(len(positions), np.inf)
    ephi = np.full(len(positions), np.inf)
    for k in range(len(positions)):
        try:
            et[k], ephi[k] = crlb_errors(crlb_covariance(layout, positions[k], rotations[k],
                                                         sigma))
        except UnobservableError:
            continue
    return et, ephi


@dataclass
class MonteCarlo:
    """Per-pose Monte Carlo RMSE of eq. 4-1 (metres) and eq. 4-2 (radians)."""

    translation: np.ndarray
    rotation: np.ndarray
    converged: float


def monte_carlo_errors(layout: Layout, positions, rotations, sigma: float, trials: int,
                       rng: np.random.Generator, start: str = 'uninformed',
                       progress: Progress = None) -> MonteCarlo:
    """
    Return the per-pose RMSE over `trials` noisy range sets, solving all of them batched.

    start: 'uninformed' (the estimator as deployed) or 'truth' (warm start at the true pose,
    which measures the estimator's local accuracy only and runs several times faster).
    """
    if start not in ('uninformed', 'truth'):
        raise ValueError(f"start: must be 'uninformed' or 'truth', got {start!r}")
    pos = np.asarray(positions, float)
    rot = np.asarray(rotations, float)
    k = len(pos)
    clean = predict_ranges(layout.tags, layout.anchors, pos, rot)          # (K, m, n)
    # All noise is drawn up front so the result does not depend on MC_BATCH.
    noise = sigma * rng.standard_normal((k, trials) + clean.shape[1:])
    # A radio never reports a negative range (the solver rejects them); at the distances of a
    # deployment study this clip never binds.
    ranges = np.maximum(clean[:, None] + noise, 0.0).reshape((-1,) + clean.shape[1:])
    pos_rep = np.repeat(pos, trials, axis=0)
    rot_rep = np.repeat(rot, trials, axis=0)
    et2 = np.empty(len(ranges))
    ephi2 = np.empty(len(ranges))
    converged = 0
    for lo in range(0, len(ranges), MC_BATCH):
        sl = slice(lo, lo + MC_BATCH)
        init = None if start == 'uninformed' else (pos_rep[sl], rot_rep[sl])
        res = estimate_pose_batch(layout, ranges[sl], sigma, initial=init)
        et2[sl] = np.sum((res.position - pos_rep[sl]) ** 2, axis=-1)               # eq. 4-1
        ephi2[sl] = geometry.rotation_error(rot_rep[sl], res.rotation) ** 2         # eq. 4-2
        converged += int(np.count_nonzero(res.converged))
        if progress is not None:
            progress(len(res.cost))
    return MonteCarlo(np.sqrt(et2.reshape(k, trials).mean(1)),
                      np.sqrt(ephi2.reshape(k, trials).mean(1)),
                      converged / max(len(ranges), 1))


# ----------------------------------------------------------------------------- one point
def layout_geometry(layout: Layout) -> dict:
    """Return z_a, h_1 (Remarks 1 and 3) and the circumradii of the anchor and tag simplices."""
    return {'z_a': layout.anchor_shortest_altitude(), 'h_1': layout.tag_shortest_altitude(),
            'anchor_circumradius': circumradius(layout.anchors),
            'tag_circumradius': circumradius(layout.tags)}


def circumradius(points: np.ndarray) -> float:
    """Return the circumradius of a triangle or tetrahedron (NaN for other point counts)."""
    p = np.asarray(points, float)
    if len(p) == 3:
        a, b, c = (np.linalg.norm(p[i] - p[(i + 1) % 3]) for i in range(3))
        area = 0.5 * np.linalg.norm(np.cross(p[1] - p[0], p[2] - p[0]))
        return float(a * b * c / (4.0 * area)) if area > 0.0 else math.inf
    if len(p) == 4:
        lhs = 2.0 * (p[1:] - p[0])
        rhs = np.sum(p[1:] ** 2, axis=1) - np.sum(p[0] ** 2)
        try:
            centre = np.linalg.solve(lhs, rhs)
        except np.linalg.LinAlgError:
            return math.inf
        return float(np.linalg.norm(centre - p[0]))
    return math.nan


def evaluate_layout(layout: Layout, distance: float, study: Study, rng: np.random.Generator,
                    altitudes: Optional[Sequence[float]] = None,
                    progress: Progress = None) -> dict:
    """
    Return the maxima over the pose set at distance d (eq. 4-3) of MC RMSE and CRLB errors.

    Also the Remark 1 / Remark 3 approximations at d (worst-axis standard deviations, so they
    sit below the sqrt(trace) figures).
    """
    t0 = time.perf_counter()
    pos, rot = study.poses(distance, altitudes)
    geo = layout_geometry(layout)
    crlb_t, crlb_phi = crlb_pose_errors(layout, pos, rot, study.sigma)
    row = {'distance': float(distance), **geo, 'poses': len(pos),
           'trials': 0 if study.crlb_only else study.trials,
           'mc_translation_rmse': math.nan, 'mc_rotation_rmse': math.nan,
           'crlb_translation': float(crlb_t.max()), 'crlb_rotation': float(crlb_phi.max()),
           'approx_translation': float(position_error_approx(study.sigma, distance,
                                                             geo['z_a'])),
           'approx_rotation': float(orientation_error_approx(study.sigma, distance, geo['z_a'],
                                                             geo['h_1'])),
           'converged_fraction': math.nan}
    if not study.crlb_only:
        mc = monte_carlo_errors(layout, pos, rot, study.sigma, study.trials, rng, study.start,
                                progress)
        row.update(mc_translation_rmse=float(mc.translation.max()),
                   mc_rotation_rmse=float(mc.rotation.max()),
                   converged_fraction=mc.converged)
    row['seconds'] = time.perf_counter() - t0
    return row


def evaluate_regular(anchor_edge: float, tag_edge: float, distance: float, study: Study,
                     rng: np.random.Generator,
                     altitudes: Optional[Sequence[float]] = None,
                     progress: Progress = None) -> dict:
    """Return evaluate_layout of Layout.regular(anchor_edge, tag_edge) with the edges added."""
    row = {'anchor_edge': float(anchor_edge), 'tag_edge': float(tag_edge)}
    row.update(evaluate_layout(Layout.regular(anchor_edge, tag_edge), distance, study, rng,
                               altitudes, progress))
    return row


def errors_of(row: dict, crlb_only: bool):
    """Return (E_t, E_phi) of a row: the Monte Carlo maxima, or the CRLB ones in CRLB-only mode."""
    if crlb_only:
        return row['crlb_translation'], row['crlb_rotation']
    return row['mc_translation_rmse'], row['mc_rotation_rmse']


# ----------------------------------------------------------------------------- sweep
def sweep(factor: str, values: Sequence[float], study: Study, distance: float = 10.0,
          anchor_edge: float = 1.5, tag_edge: float = 1.5,
          progress: Progress = None) -> Iterator[dict]:
    """
    Yield one evaluated row per value of `factor`, the others fixed (paper Fig. 7 and 8).

    factor: 'distance' (d), 'anchor_size' (L_a), 'tag_size' (L_t) or 'altitude' (z: the pose
    set then uses that one altitude). A generator, so a caller keeps the rows done so far when
    the user interrupts.
    """
    if factor not in FACTORS:
        raise ValueError(f'factor: must be one of {FACTORS}, got {factor!r}')
    for i, value in enumerate(values):
        d, la, lt, alts = distance, anchor_edge, tag_edge, None
        if factor == 'distance':
            d = value
        elif factor == 'anchor_size':
            la = value
        elif factor == 'tag_size':
            lt = value
        else:
            alts = (value,)
        # One noise stream per point: a point's result does not depend on the others.
        rng = np.random.default_rng([study.seed, i])
        row = {'factor': factor, 'value': float(value)}
        row.update(evaluate_regular(la, lt, d, study, rng, alts, progress))
        yield row


@dataclass
class Fit:
    """Least-squares line y = slope x + intercept and Pearson's r."""

    slope: float
    intercept: float
    r: float


def fit_line(x, y) -> Fit:
    """Return the least-squares line through (x, y) and its Pearson correlation coefficient."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    if len(x) < 2 or np.ptp(x) == 0.0:
        return Fit(math.nan, math.nan, math.nan)
    slope, intercept = np.polyfit(x, y, 1)
    r = float(np.corrcoef(x, y)[0, 1]) if np.ptp(y) > 0.0 else math.nan
    return Fit(float(slope), float(intercept), r)


def _x_d(row):
    return row['distance']


def _x_inv_za(row):
    return 1.0 / row['z_a']


def _x_inv_za_h1(row):
    return 1.0 / (row['z_a'] * row['h_1'])


# The paper's linear relations per swept factor: (error, x label, x of a row). Remark 1:
# E_t ~ C1 sigma d / z_a + D1; Remark 3: E_phi ~ C2 sigma d / (z_a h_1) + D2. The tag size
# has no translation relation (Fig. 7: E_t does not depend on it) and the altitude none.
RELATIONS = {
    'distance': (('translation', 'd', _x_d), ('rotation', 'd', _x_d)),
    'anchor_size': (('translation', '1/z_a', _x_inv_za),
                    ('rotation', '1/(z_a h_1)', _x_inv_za_h1)),
    'tag_size': (('rotation', '1/(z_a h_1)', _x_inv_za_h1),),
    'altitude': (),
}


def sweep_fits(factor: str, rows: Sequence[dict]) -> list:
    """Return the paper's line fits of a sweep for the MC and the CRLB series (dicts)."""
    out = []
    if len(rows) < 3:
        return out          # two points always give r = +-1: no evidence of linearity
    for error, label, xfn in RELATIONS[factor]:
        x = [xfn(r) for r in rows]
        unit = 'm' if error == 'translation' else 'rad'
        series = [('crlb', f'crlb_{error}')]
        if rows and not all(math.isnan(r[f'mc_{error}_rmse']) for r in rows):
            series.insert(0, ('mc', f'mc_{error}_rmse'))
        for name, key in series:
            fit = fit_line(x, [r[key] for r in rows])
            out.append({'series': name, 'error': error, 'unit': unit, 'x': label,
                        'slope': fit.slope, 'intercept': fit.intercept, 'r': fit.r,
                        'points': len(rows)})
    return out


# ----------------------------------------------------------------------------- plan
@dataclass
class PlanResult:
    """Section IV.C's answer: edges, the two steps' evaluated rows and the verification."""

    anchor_edge: float
    tag_edge: float
    met: bool
    anchor_rows: list = field(default_factory=list)
    tag_rows: list = field(default_factory=list)
    verification: list = field(default_factory=list)
    notes: list = field(default_factory=list)


def size_grid(min_size: float, max_size: float, step: float) -> np.ndarray:
    """Return min_size, min_size + step, ... up to and including max_size."""
    count = int(math.floor((max_size - min_size) / step + 1e-9))
    grid = min_size + step * np.arange(count + 1)
    return grid if math.isclose(grid[-1], max_size) else np.append(grid, max_size)


def interpolate_size(lo: float, err_lo: float, hi: float, err_hi: float, target: float) -> float:
    """
    Return the size where the error crosses target, linear in 1/size between two sizes.

    For the regular shapes z_a = L_a sqrt(2/3) and h_1 = L_t sqrt(3)/2, so 1/size is the paper's
    1/z_a (step i) and, with z_a fixed, 1/(z_a h_1) (step ii): the coordinates in which
    Remarks 1 and 3 make the error linear (Fig. 9).
    """
    if err_lo == err_hi:
        return hi
    u = (target - err_lo) / (err_hi - err_lo)
    x = 1.0 / lo + min(max(u, 0.0), 1.0) * (1.0 / hi - 1.0 / lo)
    return 1.0 / x


def round_up(size: float, resolution: float) -> float:
    """Return size rounded up to a multiple of resolution (the tolerance of mounting radios)."""
    return round(math.ceil(size / resolution - 1e-6) * resolution, 9)


def _smallest_size(sizes, rows, index, target, study, run_mc):
    """
    Return (size, note): the smallest size whose error (index 0: E_t, 1: E_phi) <= target.

    The CRLB is computed for every size first (cheap); it is a lower bound of the RMSE, so the
    Monte Carlo runs start at the first size the CRLB admits, jump up to the first size that
    passes and walk down to the last one that fails, then interpolate between those two.
    """
    crlb = np.array([errors_of(r, True)[index] for r in rows])
    admitted = np.flatnonzero(crlb <= target)
    if not admitted.size:
        return None, None
    err = {}

    def error(i):
        if i not in err:
            if not study.crlb_only:
                run_mc(i)
            err[i] = errors_of(rows[i], study.crlb_only)[index]
        return err[i]

    i = int(admitted[0])
    while error(i) > target:
        # MC RMSE runs above the CRLB by a ratio that changes slowly with size: jump to the
        # first size whose CRLB times this ratio meets the target (at least one step on).
        nxt = np.flatnonzero(crlb * (err[i] / crlb[i]) <= target)
        i = max(i + 1, int(nxt[0]) if nxt.size else len(sizes) - 1)
        if i >= len(sizes):
            return None, None
    j = i - 1
    while j >= 0 and error(j) <= target:
        i, j = j, j - 1
    if j < 0:
        return float(sizes[0]), 'the smallest size in the grid already meets the target'
    return interpolate_size(sizes[j], err[j], sizes[i], err[i], target), None


def _best(rows, index) -> str:
    """Return 'best MC x' over the sizes the Monte Carlo ran, else 'best CRLB x'."""
    mc = [errors_of(r, False)[index] for r in rows]
    mc = [e for e in mc if not math.isnan(e)]
    if mc:
        return f'best Monte Carlo {min(mc):.3g}'
    return f'best CRLB {min(errors_of(r, True)[index] for r in rows):.3g}'


def plan_layout(d_max: float, translation_bound: float, rotation_bound: float, study: Study,
                min_size: float = 0.25, max_size: float = 5.0, size_step: float = 0.25,
                step1_tag_edge: float = 1.5, resolution: float = 0.01,
                progress: Progress = None,
                result: Optional[PlanResult] = None) -> PlanResult:
    """
    Find the smallest L_a, then L_t, meeting E_t and E_phi at d_max (section IV.C).

    Step (i): tags fixed at step1_tag_edge (E_t barely depends on them, Fig. 7), sweep L_a.
    Step (ii): L_a fixed at its answer, sweep L_t. Both by interpolation on the sweep; then the
    chosen layout is verified by Monte Carlo with fresh noise and enlarged (up to
    MAX_REFINEMENTS times) if the verification misses a bound. Pass `result` to keep the rows
    evaluated so far if the caller is interrupted. Raises PlanError for impossible targets.
    """
    res = result if result is not None else PlanResult(math.nan, math.nan, False)
    sizes = size_grid(min_size, max_size, size_step)
    lt1 = min(step1_tag_edge, max_size)
    screen = replace(study, crlb_only=True)

    def rows_for(stage, edges):
        rows = []
        for la, lt in edges:
            row = {'stage': stage}
            row.update(evaluate_regular(la, lt, d_max, screen, None))
            rows.append(row)
        return rows

    def mc_runner(rows, stage_key):
        def run(i):
            rng = np.random.default_rng([study.seed, stage_key, i])
            la, lt = rows[i]['anchor_edge'], rows[i]['tag_edge']
            rows[i].update(evaluate_regular(la, lt, d_max, study, rng, None, progress))
        return run

    def step(stage, rows, col, bound, option, unit, what):
        """Return the smallest size for this step, rounded up, or raise PlanError."""
        size, note = _smallest_size(sizes, rows, col, bound, study, mc_runner(rows, col + 1))
        if size is None:
            raise PlanError(f'{option} {bound:g} {unit}: not met at d_max = {d_max:g} m by any '
                            f'{what} up to --max-size {max_size:g} m ({_best(rows, col)} '
                            f'{unit}); raise --max-size or loosen {option}')
        if note:
            res.notes.append(f'{stage}s: {note}')
        return round_up(size, resolution)

    # Step (i): anchors, tags fixed at step1_tag_edge.
    res.anchor_rows = rows_for('anchor', [(s, lt1) for s in sizes])
    la = step('anchor', res.anchor_rows, 0, translation_bound, '--translation-bound', 'm',
              'anchor size')
    # Step (ii): tags, with the anchors fixed.
    res.tag_rows = rows_for('tag', [(la, s) for s in sizes])
    lt = step('tag', res.tag_rows, 1, rotation_bound, '--rotation-bound', 'rad',
              f'tag size with anchors of {la:g} m')
    # Verification with fresh noise (stream 3), enlarging what missed.
    for attempt in range(MAX_REFINEMENTS + 1):
        rng = np.random.default_rng([study.seed, 3, attempt])
        row = {'stage': 'verify'}
        row.update(evaluate_regular(la, lt, d_max, study, rng, None, progress))
        res.verification.append(row)
        res.anchor_edge, res.tag_edge = la, lt
        e_t, e_phi = errors_of(row, study.crlb_only)
        if e_t <= translation_bound and e_phi <= rotation_bound:
            res.met = True
            break
        # E ~ a / size + b: scaling the size by E / bound is the first-order correction.
        if e_t > translation_bound:
            la = round_up(max(la * e_t / translation_bound, la + resolution), resolution)
        if e_phi > rotation_bound:
            lt = round_up(max(lt * e_phi / rotation_bound, lt + resolution), resolution)
        if max(la, lt) > max_size + 1e-9 or attempt == MAX_REFINEMENTS:
            res.notes.append('verification missed a bound and enlarging stops at --max-size '
                             f'{max_size:g} m or after {MAX_REFINEMENTS} refinements')
            break
        res.notes.append(f'verification {attempt + 1} missed (E_t {e_t:.3f} m, E_phi '
                         f'{e_phi:.3f} rad): enlarged to L_a {la:g} m, L_t {lt:g} m')
    return res


# ----------------------------------------------------------------------------- bound
def bound_pose(layout: Layout, position, rotation, sigma: float) -> dict:
    """Return the CRLB figures of one pose: errors, per-axis std, s_6 and Remarks 1 and 3."""
    position = np.asarray(position, float)
    rotation = np.asarray(rotation, float)
    geo = layout_geometry(layout)
    dist = float(np.linalg.norm(position))
    row = {'x': position[0], 'y': position[1], 'z': position[2], 'distance': dist, **geo}
    try:
        cov = crlb_covariance(layout, position, rotation, sigma)
        et, ephi = crlb_errors(cov)
        std = np.sqrt(np.diag(cov))
        row['unobservable'] = ''
    except UnobservableError as exc:
        et = ephi = math.inf
        std = np.full(6, math.inf)
        row['unobservable'] = str(exc)
    s6 = smallest_singular_value(layout, position, rotation)
    row.update({'crlb_translation': float(et), 'crlb_rotation': float(ephi),
                **{f'std_{n}': float(s) for n, s in zip(('x', 'y', 'z', 'rx', 'ry', 'rz'), std)},
                'smallest_singular_value': s6,
                # Section II.B: the CRLB's largest eigenvalue is sigma^2 / s_6^2.
                'largest_std': sigma / s6 if s6 > 0.0 else math.inf,
                'approx_translation': float(position_error_approx(sigma, dist, geo['z_a'])),
                'approx_rotation': float(orientation_error_approx(sigma, dist, geo['z_a'],
                                                                  geo['h_1']))})
    return row


def bound_distance(layout: Layout, distance: float, study: Study) -> dict:
    """Return the worst CRLB figures over the pose set at a horizontal distance (eq. 4-3)."""
    pos, rot = study.poses(distance)
    rows = [bound_pose(layout, p, r, study.sigma) for p, r in zip(pos, rot)]
    out = dict(rows[0])
    for key in ('crlb_translation', 'crlb_rotation', 'largest_std') + tuple(
            f'std_{n}' for n in ('x', 'y', 'z', 'rx', 'ry', 'rz')):
        out[key] = max(r[key] for r in rows)
    out['smallest_singular_value'] = min(r['smallest_singular_value'] for r in rows)
    out.update(x=math.nan, y=math.nan, z=math.nan, distance=float(distance),
               unobservable=next((r['unobservable'] for r in rows if r['unobservable']), ''))
    geo = layout_geometry(layout)
    out['approx_translation'] = float(position_error_approx(study.sigma, distance, geo['z_a']))
    out['approx_rotation'] = float(orientation_error_approx(study.sigma, distance, geo['z_a'],
                                                            geo['h_1']))
    return out


def heat_map(layout: Layout, half_width: float, altitude: float, rotations: np.ndarray,
             sigma: float, cells: int = 41):
    """
    Return (xs, ys, E_t, E_phi): worst CRLB over rotations at each (x, y) of a square grid.

    Cells closer than the sum of the two circumradii to the host's origin are NaN: there the
    robots would overlap and the far-field analysis does not apply.
    """
    xs = np.linspace(-half_width, half_width, cells)
    gx, gy = np.meshgrid(xs, xs)
    rots = np.asarray(rotations, float)
    geo = layout_geometry(layout)
    near = np.hypot(gx, gy) < (np.nan_to_num(geo['anchor_circumradius'])
                               + np.nan_to_num(geo['tag_circumradius']))
    pos = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, float(altitude))], -1)[~near.ravel()]
    p_rep = np.repeat(pos, len(rots), axis=0)
    r_rep = np.tile(rots, (len(pos), 1, 1))
    et, ephi = crlb_pose_errors(layout, p_rep, r_rep, sigma)
    out_t = np.full(gx.size, np.nan)
    out_phi = np.full(gx.size, np.nan)
    out_t[~near.ravel()] = et.reshape(len(pos), -1).max(1)
    out_phi[~near.ravel()] = ephi.reshape(len(pos), -1).max(1)
    return xs, xs, out_t.reshape(gx.shape), out_phi.reshape(gx.shape)
