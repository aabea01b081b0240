"""
The window estimator (tracking.window and its kernels) against numpy references.

The reference states each factor from its definition with whole-array numpy, scipy's rotation
log and the tests' own range model, sharing no arithmetic with the kernels: ranges with the
link biases, odometry T(k+1) = dA^-1 T(k) dB, gravity, a pose prior and the marginal prior.
"""

from conftest import reference_ranges, rodrigues
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from uwb_relpose import Layout
from uwb_relpose.tracking.odometry import Increment, OdometryNoise
from uwb_relpose.tracking.tracker import TrackerConfig
from uwb_relpose.tracking.window import EpochFactors, PoseWindow

LAYOUT = Layout.regular(2.5, 2.5)           # 3 tags x 4 anchors: 12 links
SIGMA = 0.05
NOISE = OdometryNoise.from_config(TrackerConfig())
BIAS_SIGMA = np.full((LAYOUT.m, LAYOUT.n), 0.1)


def log(r):
    """Return the rotation vector of r (scipy)."""
    return Rotation.from_matrix(r).as_rotvec()


def track(k: int, seed: int):
    """Return a true track: relative poses and both robots' increments between them."""
    rng = np.random.default_rng(seed)
    t = [np.array([8.0, 1.0, 1.5])]
    c = [rodrigues([0.05, -0.03, 0.4])]
    host, tracked = [None], [None]
    for _ in range(k - 1):
        steps = []
        for _robot in range(2):
            rot = rodrigues(rng.normal(0.0, [0.01, 0.01, 0.2]))
            dp = rng.normal(0.0, [0.5, 0.2, 0.1])
            steps.append(Increment(1.0, dp, rot, NOISE.covariance(dp, 1.0)))
        a, b = steps
        # T(k+1) = dA^-1 T(k) dB, written out.
        t.append(a.rotation.T @ (t[-1] + c[-1] @ b.translation - a.translation))
        c.append(a.rotation.T @ c[-1] @ b.rotation)
        host.append(a)
        tracked.append(b)
    return np.array(t), np.array(c), host, tracked


def make_window(k: int, seed: int = 0, noise: float = 0.0, bias=None, length: int = 20,
                walk: float = 0.0, priors: bool = True):
    """Return (window with k epochs at the truth, truth t, truth C, true biases)."""
    t, c, host, tracked = track(k, seed)
    rng = np.random.default_rng(seed + 100)
    bias = np.zeros((LAYOUT.m, LAYOUT.n)) if bias is None else bias
    win = PoseWindow(LAYOUT.tags, LAYOUT.anchors, BIAS_SIGMA, length, walk, loss_scale=1e6)
    for i in range(k):
        d = reference_ranges(LAYOUT.tags, LAYOUT.anchors, t[i], c[i]) + bias + \
            rng.normal(0.0, noise, (LAYOUT.m, LAYOUT.n))
        gravity = prior = None
        if priors:
            up = np.array([0.0, 0.0, 1.0])
            gravity = (up, c[i].T @ up, 1.0 / 0.02)
            altitude = np.diag([0.0, 0.0, 1.0 / 0.04 ** 2, 0.0, 0.0, 0.0])
            prior = (t[i].copy(), c[i], altitude)
        e = EpochFactors(10**9 * (i + 1), d, np.full(d.shape, 1.0 / SIGMA), gravity, prior,
                         host[i], tracked[i])
        win.add(e, t[i], c[i])
    return win, t, c, bias


def reference_cost(win: PoseWindow, t, c, b) -> float:
    """Return the window's cost at (t, c, b) from each factor's definition."""
    bias = b.reshape(win.m, win.n)
    total = 0.0
    for k, e in enumerate(win.epochs):
        z = (e.d0 - bias - reference_ranges(LAYOUT.tags, LAYOUT.anchors, t[k], c[k])) * e.sw
        a = np.abs(z[e.sw > 0])
        s = win.loss_scale
        total += float(np.sum(np.where(a <= s, a * a, 2.0 * s * a - s * s)))
        if e.gravity is not None:
            up_g, up_b, w = e.gravity
            total += float(np.sum(((c[k] @ up_b - up_g) * w) ** 2))
        if e.prior is not None:
            t0, c0, info = e.prior
            r = np.concatenate([t[k] - t0, log(c[k] @ c0.T)])
            total += float(r @ info @ r)
        if k > 0:
            a_, b_ = e.host, e.tracked
            tp = a_.rotation.T @ (t[k - 1] + c[k - 1] @ b_.translation - a_.translation)
            cp = a_.rotation.T @ c[k - 1] @ b_.rotation
            r = np.concatenate([t[k] - tp, log(c[k] @ cp.T)])
            total += float(r @ win.odometry_information(k) @ r)
    if win.marg_at is None:
        delta = np.concatenate([np.zeros(6), b - win.marg_b])
    else:
        tm, cm = win.marg_at
        delta = np.concatenate([t[0] - tm, log(c[0] @ cm.T), b - win.marg_b])
    return total + float(delta @ win.marg_info @ delta + 2.0 * win.marg_grad @ delta)


def retract(win: PoseWindow, x: np.ndarray, t, c, b):
    """Return the state moved by x in the window's chart (left rotation perturbations)."""
    k = len(t)
    d = x[:6 * k].reshape(k, 6)
    return (t + d[:, :3], np.array([rodrigues(d[i, 3:]) @ c[i] for i in range(k)]),
            b + x[6 * k:])


def with_marginal_prior(win: PoseWindow, seed: int) -> None:
    """Give the window a non-trivial marginal prior (random information, offset, gradient)."""
    rng = np.random.default_rng(seed)
    n = 6 + win.nb
    a = rng.normal(size=(n, n))
    win.marg_info = a @ a.T / n + np.eye(n)
    win.marg_grad = rng.normal(size=n)
    win.marg_at = (win.t[0] + rng.normal(0.0, 0.05, 3), rodrigues(rng.normal(0.0, 0.02, 3))
                   @ win.c[0])
    win.marg_b = rng.normal(0.0, 0.05, win.nb)


def test_the_window_cost_is_the_sum_of_its_factors():
    """Kernel cost == the reference's, at a state away from the optimum, Huber active too."""
    win, t, c, _ = make_window(4, seed=1, noise=0.05)
    with_marginal_prior(win, 2)
    win.loss_scale = 1.345                   # some of the 0.05 m errors pass the Huber knee
    rng = np.random.default_rng(3)
    x = rng.normal(0.0, 0.02, 6 * 4 + win.nb)
    tt, cc, bb = retract(win, x, win.t, win.c, win.b)
    ours = win.system(tt, cc, bb, want_system=False)[0]
    # Both sum the same ~100 terms in double precision: agreement to 1e-10 relative.
    assert ours == pytest.approx(reference_cost(win, tt, cc, bb), rel=1e-10)


def test_the_window_gradient_is_half_the_cost_derivative():
    """The half-gradient g is 1/2 d cost / dx (central differences of the reference)."""
    win, t, c, _ = make_window(4, seed=4, noise=0.05)
    with_marginal_prior(win, 5)
    x0 = np.random.default_rng(6).normal(0.0, 1e-3, 6 * 4 + win.nb)
    tt, cc, bb = retract(win, x0, win.t, win.c, win.b)
    _, _, g = win.system(tt, cc, bb)
    h = 1e-6
    num = np.empty(len(g))
    for i in range(len(g)):
        e = np.zeros(len(g))
        e[i] = h
        plus = reference_cost(win, *retract(win, e, tt, cc, bb))
        minus = reference_cost(win, *retract(win, -e, tt, cc, bb))
        num[i] = 0.25 * (plus - minus) / h
    # The rotation residuals' Jacobians are taken to first order (the identity for the
    # epoch's own rotation): exact at a zero residual, off by |phi| / 2 relative for a
    # residual phi. The marginal prior's 0.02 rad offset bounds that at ~1e-2 of its terms.
    assert np.allclose(g, num, rtol=2e-2, atol=2e-2 * np.abs(num).max())


def test_the_window_information_is_the_cost_hessian_at_exact_data():
    """H == 1/2 the reference cost's Hessian where every residual is zero (Gauss-Newton exact)."""
    win, t, c, _ = make_window(3, seed=7)
    cost, hess, g = win.system()
    assert cost == pytest.approx(0.0, abs=1e-18) and np.abs(g).max() < 1e-9
    n = len(g)
    h = 1e-4
    num = np.empty((n, n))
    for i in range(n):
        for j in range(i, n):
            ei, ej = np.zeros(n), np.zeros(n)
            ei[i], ej[j] = h, h
            f = [reference_cost(win, *retract(win, si * ei + sj * ej, win.t, win.c, win.b))
                 for si, sj in ((1, 1), (1, -1), (-1, 1), (-1, -1))]
            num[i, j] = num[j, i] = 0.125 * (f[0] - f[1] - f[2] + f[3]) / (h * h)
    # Second differences at step 1e-4: truncation ~h^2 times the fourth derivative (1e-8 of
    # the largest entry), rounding ~1e-16 / h^2 of a cost near zero.
    assert np.allclose(hess, num, rtol=1e-5, atol=1e-6 * np.abs(hess).max())


def test_noise_free_data_are_recovered_from_a_perturbed_start():
    """LM on the window returns the true poses and biases from a start 0.3 m / 0.1 rad off."""
    bias = np.random.default_rng(8).normal(0.0, 0.05, (LAYOUT.m, LAYOUT.n))
    win, t, c, _ = make_window(6, seed=9, bias=bias)
    win.marg_b = bias.ravel().copy()     # the biases' prior mean at the truth: cost 0 there
    rng = np.random.default_rng(10)
    win.t = win.t + rng.normal(0.0, 0.3, win.t.shape)
    win.c = np.array([rodrigues(rng.normal(0.0, 0.1, 3)) @ r for r in win.c])
    cost = win.solve(max_iterations=50)
    # Exact data: the optimum is the truth at cost 0, to the solver's step tolerance.
    assert cost < 1e-8
    assert np.abs(win.t - t).max() < 1e-5
    assert max(np.linalg.norm(log(a @ b.T)) for a, b in zip(win.c, c)) < 1e-5
    assert np.abs(win.b - bias.ravel()).max() < 1e-5


def test_newest_covariance_is_the_block_of_the_inverse_information():
    """newest_covariance and bias_sigma == blocks of numpy's inverse of the window's H."""
    win, _, _, _ = make_window(5, seed=11, noise=0.05)
    win.solve()
    full = np.linalg.inv(win.information())
    # A 72-unknown inverse through two factorisations: agreement to 1e-9 relative.
    assert np.allclose(win.newest_covariance(), full[24:30, 24:30], rtol=1e-9, atol=1e-15)
    assert np.allclose(win.bias_sigma().ravel(), np.sqrt(np.diag(full)[30:]), rtol=1e-9)


def test_marginalising_the_oldest_epochs_keeps_the_newest_marginal_exactly():
    """A window of 3 sliding over 7 epochs == one window of all 7, at the same linearisation."""
    win, t, c, _ = make_window(7, seed=12)
    full = win.copy()
    slide = PoseWindow(LAYOUT.tags, LAYOUT.anchors, BIAS_SIGMA, 3, 0.0, loss_scale=1e6)
    for k, e in enumerate(win.epochs):
        slide.add(e, t[k], c[k])
        slide.solve()
        if len(slide) > 3:
            slide.marginalize_oldest()
    full.solve()
    # Exact data: both sit at the truth, where every linearisation is the same, so the
    # Schur complements are exact; the difference is rounding (1e-9 relative).
    assert np.allclose(slide.newest_covariance(), full.newest_covariance(), rtol=1e-9,
                       atol=1e-14)
    assert np.allclose(slide.bias_sigma(), full.bias_sigma(), rtol=1e-9)
    # The folded factors cost nothing at the truth, and the kept cost says so.
    assert slide.total_cost() == pytest.approx(0.0, abs=1e-12)


def test_the_bias_random_walk_adds_its_variance_to_the_marginalised_biases():
    """After marginalising with a walk q per s, the biases' covariance grows by exactly q dt."""
    walk = 0.01
    win, _, _, _ = make_window(3, seed=13, walk=walk)
    win.solve()
    # The marginal prior's covariance on [pose 1, biases] before the walk: the Schur
    # complement of pose 0 in the folded factors, which is what a walk of zero gives.
    still = win.copy()
    still.bias_walk = 0.0
    still.marginalize_oldest()
    win.marginalize_oldest()
    before = np.linalg.inv(still.marg_info)
    after = np.linalg.inv(win.marg_info)
    grown = before.copy()
    grown[6:, 6:] += walk ** 2 * 1.0 * np.eye(win.nb)     # epochs 1 s apart
    assert np.allclose(after, grown, rtol=1e-8, atol=1e-12)


def test_the_warm_up_readies_the_very_versions_the_window_calls():
    """kernels.window.warm and a real window: one compiled version of each entry point."""
    from uwb_relpose.kernels import linalg, window as kernel_window
    kernel_window.warm()
    win, _, _, _ = make_window(4, seed=14, noise=0.05, length=3, walk=0.002)
    win.solve()
    win.marginalize_oldest()
    win.newest_covariance()
    win.bias_sigma()
    win.total_cost()
    # Another argument type (a read-only, strided or differently typed array) would have
    # compiled a second version at run time: the cost a warm cache is there to avoid.
    for fn in (kernel_window.window_lm, linalg.spd_block, linalg.spd_inverse):
        assert len(fn.signatures) == 1, (fn.__name__, fn.signatures)


def test_an_odometry_information_kept_for_another_epoch_object_is_not_reused():
    # The window keeps each epoch's odometry information by the epoch's id. A copy whose
    # newest epoch was replaced (the twin's reopening does this) kept an entry under the old
    # object's id; once that object was freed, Python could place a new epoch at the same
    # address, and the stale information was used for it: the twin's solve then depended on
    # memory layout. Here the stale entry is planted directly under the new epoch's id.
    win, *_ = make_window(4, seed=3)
    expected = win.odometry_information(3).copy()
    newest = win.epochs[3]
    replaced = EpochFactors(**newest.__dict__)
    win.epochs[3] = replaced
    win._odom_w[id(replaced)] = (newest, np.full((6, 6), 7.0))
    assert np.array_equal(win.odometry_information(3), expected)
