"""The compiled covariance kernel reproduces the numpy reference covariance epoch for epoch."""

import zlib

import numpy as np
import pytest

from uwb_relpose import Layout
from uwb_relpose.core import geometry, solver
from uwb_relpose.core.covariance import published_covariance
from uwb_relpose.core.model import ranges_and_jacobian
from uwb_relpose.kernels import covariance as covariance_kernel, eigen, linalg, lm as lm_kernel

import covariance_reference  # noqa: I100 (the tests' own modules, after the package's)
from test_lm_kernel import LAYOUTS, priors_for, problems

# The two differ in how they invert (Cholesky factors vs eigen-decompositions) and in the
# order of their sums: float64 rounding (~1e-16) amplified by the information matrices'
# condition numbers (up to ~1e8 for small arrays at 10 m) gives ~1e-8 of each entry's scale.
# Entries are compared in units of sqrt(c_ii c_jj) (the correlation scale), so metres and
# radians weigh alike; 1e-6 leaves two orders for that while a wrong or missing term moves
# the covariance by far more (each term adds percent to tens of percent at these ranges).
TOL = 1e-6


def assert_cov_close(ours, ref, what):
    """Assert two (K, 6, 6) covariances agree to TOL in correlation units (NaN alike)."""
    assert ours.shape == ref.shape, f'{what}: shapes {ours.shape} vs {ref.shape}'
    nan_o, nan_r = np.isnan(ours), np.isnan(ref)
    assert np.array_equal(nan_o, nan_r), f'{what}: NaN in different places'
    d = np.sqrt(np.abs(np.diagonal(ref, 0, 1, 2)))
    scale = np.maximum(d[:, :, None] * d[:, None, :], 1e-300)
    err = np.where(nan_r, 0.0, np.abs(ours - ref) / scale)
    worst = np.unravel_index(np.argmax(err), err.shape)
    assert err.max() <= TOL, f'{what}: epoch {worst[0]} entry {worst[1:]} off by ' \
        f'{err.max():.2e} of its scale'


def solved(layout, k, seed, dof, priors=None, loss='linear'):
    """Return LM solutions (pos, rot, jac, res) of K warm problems, and d, sw, basis."""
    d, sw, pos0, rot0, pos, rot = problems(layout, k, seed, dof, missing=0.1)
    basis = None if dof == 6 else linalg.free_basis(solver.FREE_4DOF, k)
    out = lm_kernel.levenberg_marquardt(layout.tags, layout.anchors, d, sw, pos0, rot0, basis,
                                        loss, 1.345, priors)
    return out[0], out[1], out[5], out[6], d, sw, basis


@pytest.mark.parametrize('layout_name', ['paper', 'hexagon'])
@pytest.mark.parametrize('dof', [6, 4])
@pytest.mark.parametrize('with_priors', [False, True])
@pytest.mark.parametrize('with_bias', [False, True])
def test_kernel_matches_reference(layout_name, dof, with_priors, with_bias):
    layout = LAYOUTS[layout_name]
    k = 40
    seed = zlib.crc32(f'cov {layout_name} {dof} {with_priors} {with_bias}'.encode())
    d, sw, pos0, rot0, pos_t, rot_t = problems(layout, k, seed, dof, missing=0.1)
    pri = priors_for(k, pos_t, rot_t, seed + 1) if with_priors else None
    pos, rot, jac, res, d, sw, basis = solved(layout, k, seed, dof, pri)
    info_prior = None if pri is None else pri.information(rot)
    bias = np.random.default_rng(seed).uniform(0.0, 0.2, d.shape) if with_bias else None
    tilt_sd = 0.02 if dof == 4 else None
    center = layout.anchors.mean(0)
    pose = (pos, rot, center, layout.tags, layout.anchors) if dof == 6 else None
    ours = published_covariance(jac, sw, basis, info_prior, bias, tilt_sd, pose=pose)
    ref = covariance_reference.pose_covariance(jac, sw, basis, info_prior, bias, tilt_sd,
                                               pose=pose)
    assert_cov_close(ours[0], ref[0], 'crlb')
    assert_cov_close(ours[1], ref[1], 'covariance')
    # The same epochs are unobservable (flat arrays at equal heights: a null space of several
    # directions, whose basis each eigen-solver picks its own way; the spans are compared in
    # test_unobservable_directions_match).
    assert [len(t) for t in ours[2]] == [len(t) for t in ref[2]]
    # The terms beyond the CRLB are not idle here: what they add is far above the tolerance
    # in most epochs, so the comparison resolves them. (Without priors the hexagons' rotation
    # at these ranges is weak, beyond the averaged bound's and the chart's reach, and
    # without bias or tilt nothing else adds: those cases check the CRLB alone.)
    if layout_name == 'paper' or with_priors or with_bias or dof == 4:
        assert np.nanmedian(added(ours[1], ours[0])) > 100 * TOL


def added(cov, crlb):
    """Return per epoch the largest entry of cov - crlb in correlation units of cov."""
    d = np.sqrt(np.abs(np.diagonal(cov, 0, 1, 2)))
    return (np.abs(cov - crlb) / (d[:, :, None] * d[:, None, :])).reshape(len(cov), -1).max(-1)


def test_each_6dof_term_matches_alone_and_adds_where_it_should():
    """The averaged bound and the orbit chart each agree with the reference on their own."""
    layout = LAYOUTS['paper']
    k = 40
    pos, rot, jac, res, d, sw, _ = solved(layout, k, 5, 6)
    center = layout.anchors.mean(0)
    crlb = published_covariance(jac, sw, None)[0]
    ok = np.isfinite(crlb).all((1, 2))             # the observable epochs (most of them)
    assert ok.mean() > 0.8
    pos, rot, jac, sw, crlb = pos[ok], rot[ok], jac[ok], sw[ok], crlb[ok]
    averaged = covariance_reference.averaged_bound(crlb, crlb, sw, None, pos, rot, layout.tags,
                                                   layout.anchors)
    both = covariance_reference.orbit_covariance(averaged, pos, rot, center)
    ours = published_covariance(jac, sw, None, pose=(pos, rot, center, layout.tags,
                                                     layout.anchors))
    assert_cov_close(ours[1], both, 'averaged bound + orbit chart')
    # Each of the two adds in most epochs (at 10 m the bound and the arc both matter), so the
    # comparison resolves each of them.
    assert np.median(added(averaged, crlb)) > 100 * TOL
    assert np.median(added(both, averaged)) > 100 * TOL


def collinear_case(k, seed):
    """Return jac, sw of K epochs whose tags lie on one line (a rotation unobservable)."""
    rng = np.random.default_rng(seed)
    tags = np.array([[-0.5, 0.0, 0.0], [0.0, 0.0, 0.0], [0.7, 0.0, 0.0]])
    anchors = Layout.regular(2.5, 2.5).anchors
    pos = rng.normal(size=(k, 3)) * 3.0 + [8.0, 0.0, 0.0]
    rot = geometry.so3_exp(rng.normal(size=(k, 3)))
    _, jac = ranges_and_jacobian(tags, anchors, pos, rot)
    return jac, np.full(jac.shape[:-1], 20.0)


@pytest.mark.parametrize('unobs_var', [None, 1e6])
def test_unobservable_directions_match(unobs_var):
    jac, sw = collinear_case(12, 3)
    ours = published_covariance(jac, sw, None, unobs_var=unobs_var)
    ref = covariance_reference.pose_covariance(jac, sw, None, unobs_var=unobs_var)
    assert all(t and 'unobservable' in t[0] for t in ours[2])
    assert ours[2] == ref[2]
    assert_cov_close(ours[0], ref[0], 'crlb')
    assert_cov_close(ours[1], ref[1], 'covariance')


def test_weak_rotation_is_declared_as_the_reference_does():
    # 10 cm arrays at 60 m: the rotation about the line of sight is far weaker than a radian.
    tags = np.array([[0.1, 0.0, 0.0], [0.0, 0.1, 0.0], [0.0, 0.0, 0.1], [0.0, 0.0, 0.0]])
    anchors = tags.copy()
    rng = np.random.default_rng(9)
    pos = rng.normal(size=(10, 3)) + [60.0, 0.0, 0.0]
    rot = geometry.so3_exp(rng.normal(size=(10, 3)))
    _, jac = ranges_and_jacobian(tags, anchors, pos, rot)
    sw = np.full(jac.shape[:-1], 20.0)
    ours = published_covariance(jac, sw, None, unobs_var=1e6)
    ref = covariance_reference.pose_covariance(jac, sw, None, unobs_var=1e6)
    assert any('weak rotation' in ' '.join(t) for t in ours[2])
    assert ours[2] == ref[2]
    assert_cov_close(ours[1], ref[1], 'covariance')


def test_symmetric_eigen_solver_matches_lapack():
    """The kernel's tridiagonal QL eigen-solver against numpy's LAPACK on hard cases."""
    rng = np.random.default_rng(4)
    for t in range(3000):
        n = 6 if t % 3 else int(rng.integers(1, 7))
        a = hard_symmetric(rng, t % 4, n)
        vals, vecs = eigen.eigh(a, n)
        scale = np.abs(np.linalg.eigvalsh(a)).max()
        # Backward-stable solvers: errors of a few float64 eps of the largest eigenvalue.
        assert np.abs(vals - np.linalg.eigvalsh(a)).max() <= 1e-13 * scale, t
        assert np.abs(vecs @ np.diag(vals) @ vecs.T - a).max() <= 1e-13 * scale, t
        assert np.abs(vecs.T @ vecs - np.eye(n)).max() <= 1e-13, t


def hard_symmetric(rng, kind, n=6):
    """Return a symmetric test matrix of one of four hard kinds (see the eigen-solver tests)."""
    if kind == 0:                                   # indefinite
        a = rng.standard_normal((n, n))
        return a + a.T
    if kind == 1:                                   # 14 decades of spread, both signs
        q, _ = np.linalg.qr(rng.standard_normal((n, n)))
        return q @ np.diag(10 ** rng.uniform(-10, 4, n) * rng.choice([-1, 1], n)) @ q.T
    if kind == 2:                                   # information matrices, m vs rad
        x = rng.standard_normal((12, n))
        x[:, :n // 2] *= 1e3
        return x.T @ x
    a = np.diag(rng.standard_normal(n))             # (nearly) diagonal
    a[0, -1] = a[-1, 0] = 1e-20
    return a


def test_an_epoch_alone_and_in_a_batch_get_the_same_bits():
    """One implementation of every step: an epoch's covariance does not depend on its batch."""
    layout = LAYOUTS['paper']
    k = 20
    pos, rot, jac, res, d, sw, _ = solved(layout, k, 14, 6)
    pose = (pos, rot, layout.anchors.mean(0), layout.tags, layout.anchors)
    batch = covariance_kernel.pose_covariance(jac, sw, None, None, None, None, pose, 1e6)
    for kk in range(k):
        one = slice(kk, kk + 1)
        alone = covariance_kernel.pose_covariance(jac[one], sw[one], None, None, None, None,
                                                  (pos[one], rot[one]) + pose[2:], 1e6)
        assert np.array_equal(alone[0], batch[0][one]) and \
            np.array_equal(alone[1], batch[1][one]), kk


def test_parallel_kernel_gives_the_serial_answers():
    """Threads split the epochs, not the arithmetic: the answers are bit for bit the same."""
    layout = LAYOUTS['paper']
    k = 100
    pos, rot, jac, res, d, sw, _ = solved(layout, k, 12, 6)
    pose = (pos, rot, layout.anchors.mean(0), layout.tags, layout.anchors)
    serial = covariance_kernel.pose_covariance(jac, sw, None, None, None, None, pose,
                                               parallel=False)
    threaded = covariance_kernel.pose_covariance(jac, sw, None, None, None, None, pose,
                                                 parallel=True)
    for a, b in zip(serial[:2], threaded[:2]):
        assert np.array_equal(a, b)
    assert serial[-1] == threaded[-1]


def test_a_pose_at_the_host_centre_gets_a_covariance_not_an_error():
    """The orbit chart has no bearing at the host array's centre: the term is skipped there."""
    layout = LAYOUTS['paper']
    center = layout.anchors.mean(0)
    pos, rot = center[None].copy(), np.eye(3)[None]
    _, jac = ranges_and_jacobian(layout.tags, layout.anchors, pos, rot)
    sw = np.full(jac.shape[:-1], 20.0)
    crlb, cov, texts = published_covariance(jac, sw, None, np.eye(6)[None] * 1e-2,
                                            pose=(pos, rot, center, layout.tags,
                                                  layout.anchors))
    assert np.all(np.isfinite(cov)) and np.all(np.linalg.eigvalsh(cov - crlb) > -1e-12)


def test_empty_lists_behave_as_a_list_of_lists():
    from uwb_relpose.core.covariance import EmptyLists
    texts = EmptyLists(3)
    assert len(texts) == 3 and texts == [[], [], []]
    texts[1].append('a')                 # a read list persists
    texts[-1] = ['b']
    assert texts == [[], ['a'], ['b']] and texts[2] is texts[-1]
    assert [len(t) for t in texts] == [0, 1, 1] and texts[:2] == [[], ['a']]
    with pytest.raises(IndexError):
        texts[3]
    with pytest.raises(IndexError):
        texts[-4] = []
