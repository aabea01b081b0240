"""The compiled covariance kernel reproduces the numpy reference covariance epoch for epoch."""

import zlib

import numpy as np
import pytest

from uwb_relpose import Layout
from uwb_relpose.core import geometry, solver
from uwb_relpose.core.covariance import _pose_covariance
from uwb_relpose.core.model import ranges_and_jacobian
from uwb_relpose.kernels import covariance as covariance_kernel, lm as lm_kernel

import covariance_reference  # noqa: I100 (the tests' own modules, after the package's)
import lm_reference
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
    basis = None if dof == 6 else lm_kernel.free_basis(solver.FREE_4DOF, k)
    out = lm_kernel.levenberg_marquardt(layout.tags, layout.anchors, d, sw, pos0, rot0, basis,
                                        loss, 1.345, priors)
    return out[0], out[1], out[5], out[6], d, sw, basis


def reference_curvature(tags, rot, jac, res, d, sw):
    """Return the residual curvature (K, 6, 6) by the numpy reference."""
    with np.errstate(divide='ignore', invalid='ignore'):
        f = np.where(sw > 0.0, d - res / np.where(sw > 0.0, sw, 1.0), 1.0)
    return lm_reference._residual_curvature(tags, rot, f, jac, res * sw)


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
    curv = (layout.tags, res, d, rot) if dof == 6 else None
    ours = _pose_covariance(jac, sw, basis, info_prior, bias, tilt_sd, pose=pose,
                            curvature=curv)
    ref = covariance_reference.pose_covariance(
        jac, sw, basis, info_prior, bias, tilt_sd, pose=pose,
        curvature=None if dof == 4 else reference_curvature(layout.tags, rot, jac, res, d, sw))
    assert_cov_close(ours[0], ref[0], 'crlb')
    assert_cov_close(ours[1], ref[1], 'covariance')
    # The same epochs are unobservable (flat arrays at equal heights: a null space of several
    # directions, whose basis each eigen-solver picks its own way; the spans are compared in
    # test_unobservable_directions_match).
    assert [len(t) for t in ours[2]] == [len(t) for t in ref[2]]
    # The terms beyond the CRLB are not idle here: what they add is far above the tolerance
    # in most epochs, so the comparison resolves them.
    assert np.nanmedian(added(ours[1], ours[0])) > 100 * TOL


def added(cov, crlb):
    """Return per epoch the largest entry of cov - crlb in correlation units of cov."""
    d = np.sqrt(np.abs(np.diagonal(cov, 0, 1, 2)))
    return (np.abs(cov - crlb) / (d[:, :, None] * d[:, None, :])).reshape(len(cov), -1).max(-1)


def test_each_6dof_term_matches_alone():
    """The observed information, averaged bound and orbit chart each agree on their own."""
    layout = LAYOUTS['paper']
    k = 40
    pos, rot, jac, res, d, sw, _ = solved(layout, k, 5, 6)
    center = layout.anchors.mean(0)
    pose = (pos, rot, center, layout.tags, layout.anchors)
    curv = reference_curvature(layout.tags, rot, jac, res, d, sw)
    for name, kw_ours, kw_ref in (
            ('observed information', {'curvature': (layout.tags, res, d, rot)},
             {'curvature': curv}),
            ('averaged bound + orbit', {'pose': pose}, {'pose': pose})):
        ours = _pose_covariance(jac, sw, None, **kw_ours)
        ref = covariance_reference.pose_covariance(jac, sw, None, **kw_ref)
        assert_cov_close(ours[1], ref[1], name)
        assert np.nanmedian(added(ours[1], ours[0])) > 100 * TOL, f'{name}: added nothing'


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
    ours = _pose_covariance(jac, sw, None, unobs_var=unobs_var)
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
    ours = _pose_covariance(jac, sw, None, unobs_var=1e6)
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
        vals, vecs = covariance_kernel._eigh(a, n)
        scale = np.abs(np.linalg.eigvalsh(a)).max()
        # Backward-stable solvers: errors of a few float64 eps of the largest eigenvalue.
        assert np.abs(vals - np.linalg.eigvalsh(a)).max() <= 1e-13 * scale, t
        assert np.abs(vecs @ np.diag(vals) @ vecs.T - a).max() <= 1e-13 * scale, t
        assert np.abs(vecs.T @ vecs - np.eye(n)).max() <= 1e-13, t


def test_sigma_lanes_match_the_model_and_the_one_matrix_inverse():
    """Each lane's information is the model's; its inverse is _spd_inverse's, bit for bit."""
    ck = covariance_kernel
    rng = np.random.default_rng(9)
    layout = LAYOUTS['paper']
    tags, anchors = layout.tags, layout.anchors
    n_lanes = ck.SIGMA_LANES
    for trial in range(20):
        lanes = np.zeros(ck._L_ROWS * n_lanes)
        pos = rng.normal([10.0, 0.0, 1.0], 2.0, (n_lanes, 3))
        rot = geometry.so3_exp(rng.normal(0.0, 1.0, (n_lanes, 3)))
        sw = rng.uniform(5.0, 30.0, (len(tags), len(anchors)))
        sw[rng.uniform(size=sw.shape) < 0.2] = 0.0           # missing ranges are skipped
        prior = np.diag(rng.uniform(0.0, 1e2, 6)) if trial % 2 else np.zeros((6, 6))
        lanes.reshape(ck._L_ROWS, n_lanes)[ck._L_POS:ck._L_POS + 3] = pos.T
        lanes.reshape(ck._L_ROWS, n_lanes)[ck._L_ROT:ck._L_ROT + 9] = rot.reshape(-1, 9).T
        ck._lane_information(tags, anchors, sw, lanes, prior, bool(trial % 2))
        rows = lanes.reshape(ck._L_ROWS, n_lanes)
        info = rows[ck._L_INFO:ck._L_INFO + 36].T.reshape(n_lanes, 6, 6)
        _, jac = ranges_and_jacobian(tags, anchors, pos, rot)
        jw = (jac * sw[..., None]).reshape(n_lanes, -1, 6)
        ref = np.swapaxes(jw, 1, 2) @ jw + prior
        # The numpy model's information (sums in another order): rounding of its largest
        # entries, ~1e-16 relative, times the dozen terms of each sum.
        scale = np.abs(ref).max(axis=(1, 2), keepdims=True)
        assert (np.abs(info - ref) <= 1e-13 * scale).all(), trial
        # The inverse on these and on harder matrices: near-singular (status 1 or 0 by the
        # eigenvalues), indefinite (2), not finite (2).
        hard = info.copy()
        v = rng.standard_normal((n_lanes, 6))
        hard[1] = np.outer(v[1], v[1]) * 1e6 + np.eye(6) * 1e-9
        hard[2] = np.diag([1.0, 2.0, -1e-3, 4.0, 5.0, 6.0])
        hard[3, 0, 0] = np.nan
        hard[4] = np.diag(10.0 ** np.arange(0, 12, 2))
        for m in (info, hard):
            rows[ck._L_INFO:ck._L_INFO + 36] = m.reshape(n_lanes, 36).T
            ck._lane_inverse(lanes)
            inv = rows[ck._L_INV:ck._L_INV + 36].T.reshape(n_lanes, 6, 6)
            for s in range(n_lanes):
                low, out = np.empty((6, 6)), np.empty((6, 6))
                status = ck._spd_inverse(m[s].copy(), 6, low, out)
                assert rows[ck._L_STATUS, s] == status, (trial, s)
                if status != 2:
                    assert np.array_equal(inv[s], out), (trial, s)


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


def lane_eigh(mats):
    """Run the eigen lanes on up to EIGEN_LANES (6, 6) matrices; return (vals, vecs) each."""
    ck = covariance_kernel
    eig = np.zeros(ck._E_ROWS * ck.EIGEN_LANES)
    for s, a in enumerate(mats):
        ck._eig_load(eig, s, a)
    ck._lane_eigh(eig, len(mats))
    rows = eig.reshape(ck._E_ROWS, ck.EIGEN_LANES)
    vals = np.array([[rows[ck._E_A + 7 * i, s] for i in range(6)] for s in range(len(mats))])
    vecs = rows[ck._E_V:ck._E_V + 36, :len(mats)].T.reshape(-1, 6, 6)
    return vals, vecs


def test_eigen_lanes_match_lapack():
    """The Jacobi eigen lanes against numpy's LAPACK, 16 hard matrices at a time."""
    rng = np.random.default_rng(5)
    for t in range(200):
        mats = [hard_symmetric(rng, (t + s) % 4) for s in range(16)]
        vals, vecs = lane_eigh(mats)
        for a, d, v in zip(mats, vals, vecs):
            ref = np.linalg.eigvalsh(a)
            scale = np.abs(ref).max()
            # As for the QL solver: a few float64 eps of the largest eigenvalue (the worst
            # seen is about 2e-14).
            assert np.abs(np.sort(d) - ref).max() <= 1e-13 * scale, t
            assert np.abs(v @ np.diag(d) @ v.T - a).max() <= 1e-13 * scale, t
            assert np.abs(v.T @ v - np.eye(6)).max() <= 1e-13, t


def test_an_eigen_lane_does_not_depend_on_the_other_lanes():
    """A converged lane is frozen exactly, so its result is its own, whatever its block."""
    rng = np.random.default_rng(6)
    target = hard_symmetric(rng, 1)
    alone = lane_eigh([target])
    for ns in (2, 5, 16):
        mats = [hard_symmetric(rng, s % 4) for s in range(ns)]
        mats[ns // 2] = target
        vals, vecs = lane_eigh(mats)
        assert np.array_equal(vals[ns // 2], alone[0][0])
        assert np.array_equal(vecs[ns // 2], alone[1][0])


def test_epochs_alone_and_in_a_block_agree():
    """Calls of fewer than EIGEN_LANES_MIN_EPOCHS use the QL solver, larger ones the lanes."""
    layout = LAYOUTS['paper']
    k = covariance_kernel.EIGEN_LANES_MIN_EPOCHS + 4
    pos, rot, jac, res, d, sw, _ = solved(layout, k, 14, 6)
    pose = (pos, rot, layout.anchors.mean(0), layout.tags, layout.anchors)
    block = covariance_kernel.pose_covariance(jac, sw, None, None, None, None,
                                              (layout.tags, res, d, rot), pose)
    for kk in range(k):
        one = slice(kk, kk + 1)
        alone = covariance_kernel.pose_covariance(
            jac[one], sw[one], None, None, None, None, (layout.tags, res[one], d[one], rot[one]),
            (pos[one], rot[one]) + pose[2:])
        assert_cov_close(alone[1], block[1][one], f'epoch {kk}')


def test_parallel_kernel_gives_the_serial_answers():
    """Threads split the epochs, not the arithmetic: the answers are bit for bit the same."""
    layout = LAYOUTS['paper']
    k = 100
    pos, rot, jac, res, d, sw, _ = solved(layout, k, 12, 6)
    pose = (pos, rot, layout.anchors.mean(0), layout.tags, layout.anchors)
    curv = (layout.tags, res, d, rot)
    serial = covariance_kernel.pose_covariance(jac, sw, None, None, None, None, curv, pose,
                                               parallel=False)
    threaded = covariance_kernel.pose_covariance(jac, sw, None, None, None, None, curv, pose,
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
    crlb, cov, texts = _pose_covariance(jac, sw, None, np.eye(6)[None] * 1e-2,
                                        pose=(pos, rot, center, layout.tags, layout.anchors))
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
