"""The compiled helpers of a solve's bookkeeping give what the numpy forms they replace give."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from uwb_relpose.core import geometry, twins
from uwb_relpose.core.crlb import AXIS_NAMES, describe_direction
from uwb_relpose.core.stats import RunningMedian
from uwb_relpose.kernels import checks, twins as twin_kernels


def test_prepare_ranges_splits_present_and_missing_pairs_and_counts_bad_values():
    rng = np.random.default_rng(3)
    d = rng.uniform(0.0, 20.0, (5, 3, 4))
    d[rng.random(d.shape) < 0.3] = np.nan
    bad, fewest, d0, sw, used = checks.prepare_ranges(d)
    valid = np.isfinite(d)
    assert bad == 0
    np.testing.assert_array_equal(d0, np.where(valid, d, 0.0))
    np.testing.assert_array_equal(sw, valid * 1.0)
    np.testing.assert_array_equal(used, valid.reshape(5, -1).sum(-1))
    assert fewest == used.min()
    d[0, 0, 0], d[1, 2, 3], d[4, 1, 1] = -0.1, np.inf, -np.inf
    assert checks.prepare_ranges(d)[0] == 3


def test_residuals_in_metres_are_nan_where_a_pair_is_missing():
    rng = np.random.default_rng(4)
    res = rng.standard_normal((2, 3, 4))
    sw = np.where(rng.random((2, 3, 4)) < 0.3, 0.0, 20.0)
    with np.errstate(divide='ignore', invalid='ignore'):
        want = np.where(sw > 0.0, res / sw, np.nan)
    np.testing.assert_array_equal(checks.residuals_in_metres(res, sw), want)


def test_start_checks_find_non_finite_starts_and_report_the_rotation_figures():
    rot = Rotation.random(4, random_state=5).as_matrix()
    pos = np.ones((4, 3))
    finite, *figures = checks.start_checks(pos, rot)
    assert finite
    assert figures == pytest.approx(list(checks.rotation_checks(rot)), abs=0.0)
    for arr in (pos, rot):
        bad = arr.copy()
        bad.reshape(-1)[-1] = np.nan
        assert not checks.start_checks(*((bad, rot) if arr is pos else (pos, bad)))[0]


def _twins_numpy(pos_s, rot_s, cost_s, best, jac_s, sw, strict=None):
    """Return the masks of kernels.twins.twin_row for K epochs by numpy array operations."""
    k, s = cost_s.shape
    ar = np.arange(k)
    dpos = np.linalg.norm(pos_s - pos_s[ar, best][:, None], axis=-1)
    drot = geometry.rotation_error(rot_s[ar, best][:, None], rot_s)
    jn = (jac_s[ar, best] * sw[..., None]).reshape(k, -1, 6)
    vals = np.linalg.eigvalsh(np.swapaxes(jn, 1, 2) @ jn)
    sig = 1.0 / np.sqrt(np.maximum(vals[:, 0], 1e-300))
    lim_p = np.broadcast_to(np.minimum(5.0 * sig, 1.0)[:, None], (k, s)).copy()
    lim_r = np.broadcast_to(np.minimum(5.0 * sig, 0.5)[:, None], (k, s)).copy()
    band = np.full((k, s), twins.AMBIGUITY_CHI2)
    if strict is not None:
        normal, centroid = strict
        height = (pos_s - centroid) @ normal
        side = np.sign(np.where(np.abs(height) < twins.ON_PLANE, 0.0, height))
        side_best = side[ar, best][:, None]
        other = (side != side_best) & (side != 0.0) & (side_best != 0.0)
        lim_p[other] = lim_r[other] = 1e-4
        band[other] = twins.MIRROR_CHI2
    distinct = (dpos > lim_p + 1e-6) | (drot > lim_r + 1e-6)
    return distinct, (cost_s - cost_s[ar, best][:, None]) <= band


@pytest.mark.parametrize('strict', [False, True])
def test_twin_masks_match_the_numpy_form(strict):
    # Hypotheses spread from identical copies of the best to far minima, on both sides of
    # the plane and on it, with costs around both bands: both masks take both values.
    rng = np.random.default_rng(6 + strict)
    k, s, m, n = 400, 4, 3, 4
    best = rng.integers(0, s, k)
    base = rng.uniform(-3.0, 3.0, (k, 1, 3))
    scale = 10.0 ** rng.uniform(-6, 0, (k, s, 1))
    pos = base + scale * rng.standard_normal((k, s, 3))
    pos[rng.random((k, s)) < 0.1, 2] = 0.0                       # on the plane itself
    rot = Rotation.random(k, random_state=8).as_matrix()[:, None].repeat(s, 1)
    turn = geometry.so3_exp(scale * rng.standard_normal((k, s, 3)))
    rot = turn @ rot
    cost = rng.uniform(0.0, 14.0, (k, s))
    jac = rng.standard_normal((k, s, m, n, 6)) * 10.0 ** rng.uniform(-3, 0, (k, 1, 1, 1, 1))
    sw = np.where(rng.random((k, m, n)) < 0.1, 0.0, 20.0)
    plane = (np.array([0.0, 0.0, 1.0]), np.zeros(3)) if strict else None
    normal, centroid = plane if strict else (np.zeros(3), np.zeros(3))
    got = np.zeros((2, k, s), bool)
    ws = np.empty((4, 6, 6))
    for kk in range(k):
        twin_kernels.twin_row(pos, rot, cost, kk, best[kk], jac[kk, best[kk]], sw[kk], strict,
                              normal, centroid, got[0, kk], got[1, kk], ws[0], ws[1], ws[3, 0],
                              ws[3, 1], ws[3, 2], ws[2])
    want = _twins_numpy(pos, rot, cost, best, jac, sw, plane)
    for g, w in zip(got, want):
        assert 0 < w.sum() < w.size                 # not idle: both values occur
        np.testing.assert_array_equal(g, w)


def _decide_numpy(mirror, plane, pos_s, rot_s, cost_s, conv_s, jac_s, sw, best, allowed, apart,
                  has_priors, carry):
    """Return twins.decide's answer by numpy array operations (the replaced form)."""
    k = len(best)
    ar = np.arange(k)
    exact = apart is not None
    others = conv_s.copy()
    others[ar, best] = False
    rows = np.flatnonzero(others.any(1))
    twin, close = np.zeros(cost_s.shape, bool), np.zeros(cost_s.shape, bool)
    close[ar, best] = True
    if rows.size:
        twin[rows], close[rows] = _twins_numpy(pos_s[rows], rot_s[rows], cost_s[rows],
                                               best[rows], jac_s[rows], sw[rows],
                                               plane if mirror else None)
    twin &= conv_s
    cand = twin & close
    resolution = [''] * k
    if mirror:
        ruled = apart & has_priors & conv_s[:, -1] & ~close[:, -1] if exact else np.ones(k, bool)
        normal, centroid = plane
        side = np.sign((pos_s - centroid) @ normal)
        across = cand & (side != side[ar, best][:, None])
        if exact:
            cand &= ~(across & ruled[:, None])
            across &= ~ruled[:, None]
        for kk in np.flatnonzero(ruled & ~across.any(1)):
            resolution[kk] = 'prior' if has_priors else 'data'
    for kk in np.flatnonzero((cand & ~allowed).any(1)):
        resolution[kk] = 'half_space'
    cand &= allowed
    if carry is not None:
        keep = carry & cand.any(1) & (cand[:, 0] | (best == 0)) & conv_s[:, 0] & allowed[:, 0]
        best = np.where(keep, 0, best)
        for kk in np.flatnonzero(keep):
            resolution[kk] = 'continuity'
        cand[keep] = False
    return best, cand, resolution


class _FlatLayout:
    """The two facts of a layout decide() reads: coplanar anchors and their plane."""

    def __init__(self, mirror):
        self.mirror = mirror

    def checked_coplanar(self):
        return self.mirror

    def anchor_plane(self):
        return np.array([0.0, 0.0, 1.0]), np.zeros(3)


@pytest.mark.parametrize('mirror', [False, True])
@pytest.mark.parametrize('exact', [False, True])
@pytest.mark.parametrize('has_priors', [False, True])
@pytest.mark.parametrize('carry', ['none', 'array'])
def test_decide_matches_the_numpy_form(mirror, exact, has_priors, carry):
    # Random hypotheses around the band edges, on both sides of the plane and on it, some
    # unconverged, some outside the half-space: every resolution that the case allows occurs.
    rng = np.random.default_rng(12 + 8 * mirror + 4 * exact + 2 * has_priors + (carry == 'none'))
    k, s, m, n = 600, 3, 3, 4
    best = rng.integers(0, s, k)
    base = rng.uniform(-3.0, 3.0, (k, 1, 3))
    scale = 10.0 ** rng.uniform(-6, 0, (k, s, 1))
    pos = base + scale * rng.standard_normal((k, s, 3))
    flip = rng.random((k, s)) < 0.4
    pos[..., 2] = np.where(flip, -pos[..., 2], pos[..., 2])          # mirror-like twins
    pos[rng.random((k, s)) < 0.05, 2] = 0.0                           # on the plane itself
    rot = Rotation.random(k, random_state=13).as_matrix()[:, None].repeat(s, 1)
    rot = geometry.so3_exp(scale * rng.standard_normal((k, s, 3))) @ rot
    cost = rng.uniform(0.0, 14.0, (k, s))
    conv = rng.random((k, s)) < 0.8
    jac = rng.standard_normal((k, s, m, n, 6)) * 10.0 ** rng.uniform(-3, 0, (k, 1, 1, 1, 1))
    sw = np.where(rng.random((k, m, n)) < 0.1, 0.0, 20.0)
    allowed = rng.random((k, s)) < 0.9
    apart = rng.random(k) < 0.5 if exact else None
    carry_k = rng.random(k) < 0.5 if carry == 'array' else None
    plane = (np.array([0.0, 0.0, 1.0]), np.zeros(3))
    got = twins.decide(_FlatLayout(mirror), pos, rot, cost, conv, jac, sw, best, allowed, apart,
                       has_priors, carry_k)
    want = _decide_numpy(mirror, plane, pos, rot, cost, conv, jac, sw, best, allowed, apart,
                         has_priors, carry_k)
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])
    assert got[2] == want[2]
    # The same Jacobians laid out hypothesis-major (as a warm batch's retries append them).
    hyp_major = np.moveaxis(np.ascontiguousarray(np.moveaxis(jac, 1, 0)), 0, 1)
    again = twins.decide(_FlatLayout(mirror), pos, rot, cost, conv, hyp_major, sw, best,
                         allowed, apart, has_priors, carry_k)
    np.testing.assert_array_equal(again[0], want[0])
    np.testing.assert_array_equal(again[1], want[1])
    assert again[2] == want[2]
    assert 0 < want[1].sum() < want[1].size                  # not idle: open twins and none
    seen = set(want[2])
    assert 'half_space' in seen and '' in seen
    if mirror and not (exact and not has_priors):
        assert ('prior' if has_priors else 'data') in seen
    if carry == 'array':
        assert 'continuity' in seen and np.any(want[0] != best)


def _twin_set_python(pos_s, rot_s, cand):
    """Return twins.twin_set's mask by Python loops and exact rotation angles."""
    keep = np.zeros(cand.shape, bool)
    for kk in range(len(cand)):
        kept = []
        for j in np.flatnonzero(cand[kk]):
            if all(np.linalg.norm(pos_s[kk, j] - pos_s[kk, i]) > 1e-4
                   or geometry.rotation_error(rot_s[kk, i], rot_s[kk, j]) > 1e-4 for i in kept):
                kept.append(j)
        keep[kk, kept] = True
    return keep


def test_twin_set_keeps_each_minimum_once():
    # Hypotheses that copy an earlier one to within a position step or a turn below the 1e-4
    # threshold, or differ by more: steps are at most half the threshold or at least twice it,
    # so the trace angle's ~1e-8 rad error cannot flip a decision.
    rng = np.random.default_rng(21)
    k, s = 800, 4
    pos = rng.uniform(-3.0, 3.0, (k, s, 3))
    rot = Rotation.random(k * s, random_state=22).as_matrix().reshape(k, s, 3, 3)
    for j in range(1, s):
        src = rng.integers(0, j, k)
        copy = rng.random(k) < 0.6
        step = np.where(rng.random(k) < 0.5, 0.5e-4, 2e-4)[:, None]
        turn = np.where(rng.random(k) < 0.5, 0.5e-4, 2e-4)[:, None]
        u, v = rng.standard_normal((2, k, 3))
        u /= np.linalg.norm(u, axis=-1, keepdims=True)
        v /= np.linalg.norm(v, axis=-1, keepdims=True)
        near_p = pos[np.arange(k), src] + step * u
        near_r = geometry.so3_exp(turn * v) @ rot[np.arange(k), src]
        pos[copy, j] = near_p[copy]
        rot[copy, j] = near_r[copy]
    cand = rng.random((k, s)) < 0.8
    got = twins.twin_set(pos, rot, cand)
    want = _twin_set_python(pos, rot, cand)
    np.testing.assert_array_equal(got, want)
    assert 0 < (cand & ~want).sum() < cand.sum()          # not idle: copies dropped and kept


def _mixture_numpy(pos, rot, cost, best, tw, cov, twin_covs):
    """Return one epoch's mixture covariance by numpy array operations (the replaced form)."""
    idx = np.concatenate([[best], tw])
    w = np.exp(-0.5 * (cost[idx] - cost[best]))
    w = w / w.sum()
    off = np.concatenate([pos[idx] - pos[best], geometry.so3_log(rot[idx] @ rot[best].T)], -1)
    twin_covs = np.where(np.isfinite(twin_covs).all((-1, -2))[:, None, None], twin_covs, cov)
    covs = np.concatenate([cov[None], twin_covs], 0)
    return np.tensordot(w, covs, 1) + (off.T * w) @ off


def test_mixture_covariances_match_the_numpy_form():
    # One to three twins per epoch, some epochs without any; some twins without a finite
    # covariance of their own (they borrow the best's) and some epochs without one (kept).
    rng = np.random.default_rng(23)
    k, s = 300, 4
    pos = rng.uniform(-3.0, 3.0, (k, s, 3))
    rot = Rotation.random(k * s, random_state=24).as_matrix().reshape(k, s, 3, 3)
    cost = rng.uniform(0.0, 12.0, (k, s))
    best = rng.integers(0, s, k)
    a = rng.standard_normal((k, 6, 6)) * 10.0 ** rng.uniform(-4, 1, (k, 1, 1))
    cov = a @ np.swapaxes(a, 1, 2)
    cov[rng.random(k) < 0.05, 2, 3] = np.nan
    rows, cols = [], []
    for kk in range(k):
        others = [j for j in range(s) if j != best[kk] and rng.random() < 0.5]
        rows += [kk] * len(others)
        cols += others
    rows, cols = np.array(rows), np.array(cols)
    b = rng.standard_normal((len(rows), 6, 6))
    twin_cov = b @ np.swapaxes(b, 1, 2)
    twin_cov[rng.random(len(rows)) < 0.1, 0, 0] = np.inf
    want = cov.copy()
    for kk in range(k):
        sel = rows == kk
        if sel.any() and np.all(np.isfinite(cov[kk])):
            want[kk] = _mixture_numpy(pos[kk], rot[kk], cost[kk], best[kk], cols[sel], cov[kk],
                                      twin_cov[sel])
    got = cov.copy()
    twins.mixture_covariances(pos, rot, cost, best, rows, cols, got, twin_cov)
    # The same sums in another order: a few roundings of each epoch's largest entry.
    scale = np.nanmax(np.abs(want), axis=(1, 2))[:, None, None]
    err = np.abs(np.nan_to_num(got - want)) / scale
    assert err.max() < 1e-13, err.max()
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    changed = ~np.isclose(want, cov, equal_nan=True).all((1, 2))
    assert 0 < changed.sum() < k                              # not idle: widened and kept


@pytest.mark.parametrize('with_prior', [False, True])
def test_mirror_image_apart_matches_the_numpy_form(with_prior):
    # Offsets scaled so that the step's cost off^T I off spreads over both sides of the band.
    rng = np.random.default_rng(25 + with_prior)
    k, m, n = 500, 3, 4
    jac = rng.standard_normal((k, m, n, 6))
    sw = np.where(rng.random((k, m, n)) < 0.1, 0.0, 2.0)
    pos_b = rng.uniform(-3.0, 3.0, (k, 3))
    rot_b = Rotation.random(k, random_state=27).as_matrix()
    size = 10.0 ** rng.uniform(-2.5, 0.0, (k, 1))
    pos_m = pos_b + size * rng.standard_normal((k, 3))
    rot_m = geometry.so3_exp(size * rng.standard_normal((k, 3))) @ rot_b
    a = rng.standard_normal((k, 6, 6)) * 3.0              # as strong as the ranges
    prior = a @ np.swapaxes(a, 1, 2) if with_prior else None
    jn = (jac * sw[..., None]).reshape(k, -1, 6)
    info = np.swapaxes(jn, 1, 2) @ jn + (prior if with_prior else 0.0)
    off = np.concatenate([pos_m - pos_b, geometry.so3_log(rot_m @ np.swapaxes(rot_b, 1, 2))], -1)
    q = np.sum((info @ off[..., None])[..., 0] * off, -1)
    got = np.empty(k, bool)
    twin_kernels.apart_epochs(jac, sw, with_prior, prior if with_prior else np.zeros((1, 6, 6)),
                              pos_m, pos_b, rot_m, rot_b, got)
    # Another summation order moves q by a few roundings: compare away from the band's edge.
    clear = np.abs(q - twins.AMBIGUITY_CHI2) > 1e-9 * twins.AMBIGUITY_CHI2
    np.testing.assert_array_equal(got[clear], (q > twins.AMBIGUITY_CHI2)[clear])
    assert clear.sum() > 0.99 * k and 0.2 < got.mean() < 0.8      # not idle: both sides


def test_describe_direction_matches_its_numpy_form():
    rng = np.random.default_rng(11)
    for _ in range(200):
        vec = rng.standard_normal(6) * (rng.random(6) < 0.7)
        v = vec * np.sign(vec[np.argmax(np.abs(vec))])
        want = '(' + ' '.join(f'{x:+.2f} {n}' for x, n in zip(v, AXIS_NAMES)
                              if abs(x) >= 0.05).lstrip('+') + ')'
        assert describe_direction(vec) == want
        # A rotation direction named by its rotation components alone (how weak rotations are).
        rot = [0.0, 0.0, 0.0] + list(vec[3:])
        assert describe_direction(vec[3:].tolist(), AXIS_NAMES[3:]) == describe_direction(rot)


@pytest.mark.parametrize('window', [1, 2, 7, 50])
def test_running_median_is_the_windows_numpy_median(window):
    # Values with repeats, signed zeros, infinities and NaNs passing through the window.
    rng = np.random.default_rng(33 + window)
    values = rng.choice([0.0, -0.0, 1.0, 2.5, np.inf, np.nan], 400).tolist() + \
        rng.standard_normal(400).tolist()
    rng.shuffle(values)
    run = RunningMedian(window)
    nan_seen = finite_seen = False
    for i, v in enumerate(values):
        run.append(v)
        win = values[max(0, i + 1 - window):i + 1]
        assert list(run) == win or np.array_equal(list(run), win, equal_nan=True)
        want = float(np.median(win))
        got = run.median()
        assert got == want or (np.isnan(got) and np.isnan(want)), (i, win)
        nan_seen |= np.isnan(want)
        finite_seen |= np.isfinite(want)
    assert nan_seen and finite_seen                          # not idle


def test_nan_gives_no_direction():
    assert describe_direction(np.array([1.0, np.nan, 0.0, 0.0, 0.0, 0.0])) == '()'


def test_input_errors_keep_their_order_bad_ranges_first_then_options_then_too_few_ranges():
    from uwb_relpose import estimate_pose, Layout
    lay = Layout.regular(2.5, 2.5)
    d = np.full((3, 4), 10.0)
    d[0, 0] = -1.0
    with pytest.raises(ValueError, match='negative or infinite'):
        estimate_pose(lay, d, 0.05, dof=5)
    with pytest.raises(ValueError, match='dof'):
        estimate_pose(lay, np.full((3, 4), 10.0), 0.05, dof=5)
    with pytest.raises(ValueError, match='0 usable ranges'):
        estimate_pose(lay, np.full((3, 4), np.nan), float('nan'))
