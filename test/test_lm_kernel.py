"""The compiled LM kernel reproduces the numpy reference LM problem for problem."""

import os
import zlib

import numpy as np
import pytest

from uwb_relpose import Layout
from uwb_relpose.core import geometry, solver
from uwb_relpose.core.model import predict_ranges, ranges_and_jacobian
from uwb_relpose.kernels import compile as kernel_compile, linalg, lm as lm_kernel, rangemodel
from uwb_relpose.kernels import so3
from uwb_relpose.kernels.warmup import warm_up

import lm_reference  # noqa: I100 (the tests' own module, after the package's)

# Both implementations run the same iteration in float64; they differ only in the order of
# additions (BLAS vs scalar loops), ~1e-15 relative per step. 1e-9 leaves six orders of
# magnitude for that to grow over ~10-100 iterations without hiding a wrong formula (a wrong
# term changes a step by far more than 1e-9).
TOL = 1e-9
SIGMA = 0.05
UP = np.array([0.0, 0.0, 1.0])


def hexagon_layout():
    """Return the public data set's flat array: 6 radios per robot, 0.32 m radius, z = 0."""
    ang = np.arange(6) * np.pi / 3
    hexa = np.stack([0.32 * np.cos(ang), 0.32 * np.sin(ang), 0 * ang], -1)
    return Layout([f't{i}' for i in range(6)], hexa, [f'a{i}' for i in range(6)], hexa)


LAYOUTS = {'paper': Layout.regular(2.5, 2.5), 'hexagon': hexagon_layout()}


def problems(layout, k, seed, dof=6, missing=0.0, outliers=0.0):
    """
    Return K warm-start problems at 3-12 m: d, sw, starts 0.3 m / 0.1 rad off, truth.

    missing: share of pairs dropped (weight 0, range 0, as solve_arrays passes them);
    outliers: share of ranges made 1-3 m too long (so a robust loss has work to do).
    """
    rng = np.random.default_rng(seed)
    dist = rng.uniform(3.0, 12.0, k)
    az = rng.uniform(0.0, 2 * np.pi, k)
    pos = np.stack([dist * np.cos(az), dist * np.sin(az), rng.uniform(-1.0, 2.0, k)], -1)
    tilt = rng.normal(size=(k, 3)) * 0.1 * (dof == 6)
    yaw = rng.uniform(-np.pi, np.pi, k)
    rot = geometry.so3_exp(np.stack([tilt[:, 0], tilt[:, 1], yaw], -1))
    d = predict_ranges(layout.tags, layout.anchors, pos, rot)
    d = d + SIGMA * rng.standard_normal(d.shape)
    d = d + (rng.random(d.shape) < outliers) * rng.uniform(1.0, 3.0, d.shape)
    sw = np.full(d.shape, 1.0 / SIGMA)
    drop = rng.random(d.shape) < missing
    drop[:, 0, 0] = False                     # keep every problem well posed
    sw[drop] = 0.0
    d[drop] = 0.0
    pos0 = pos + rng.normal(size=(k, 3)) * 0.3 / np.sqrt(3)
    if dof == 6:
        rot0 = geometry.so3_exp(rng.normal(size=(k, 3)) * 0.1 / np.sqrt(3)) @ rot
    else:                                     # roll and pitch held: start at the true tilt
        rot0 = geometry.so3_exp(np.outer(rng.normal(size=k) * 0.1, UP)) @ rot
    return d, sw, pos0, rot0, pos, rot


def priors_for(k, pos, rot, seed):
    """Return Priors with a pose prior (altitude only, as the Tracker's) and gravity."""
    rng = np.random.default_rng(seed)
    cov = np.diag([1e12, 1e12, 0.05 ** 2, 0.2 ** 2, 0.2 ** 2, 1e12])
    up_b = np.einsum('kba,b->ka', rot, UP) + rng.normal(size=(k, 3)) * 0.01
    return solver.make_priors(k, prior=(pos + rng.normal(size=(k, 3)) * 0.05,
                                        geometry.so3_exp(rng.normal(size=(k, 3)) * 0.05) @ rot,
                                        cov),
                              gravity=(UP, up_b, 0.03))


def last_step_rounding(ours, ref, sw, info_prior=None):
    """
    Return (K,) True where two results differ by no more than one final, sub-STEP_TOL step.

    Both stop once a step is shorter than STEP_TOL sigma. A final step that changes the cost
    by less than its rounding (~1e-13 of ~1e3) is accepted by one implementation and rejected
    by the other as their sums round differently: the iterates then differ by that step, up
    to STEP_TOL in the information metric (1e-7..1e-6 m on the hexagon), while the cost,
    iterations and status agree. Measured with the range information (and the prior's) at
    the reference; the factor 2 covers the robust weights the solver's metric includes.
    """
    dx = np.concatenate([ours[0] - ref[0],
                         geometry.so3_log(ours[1] @ np.swapaxes(ref[1], 1, 2))], -1)
    jn = (ref[5] * sw[..., None]).reshape(len(dx), -1, 6)
    info = np.swapaxes(jn, 1, 2) @ jn + (0.0 if info_prior is None else info_prior)
    step2 = np.einsum('ki,kij,kj->k', dx, info, dx)
    same_cost = np.abs(ours[2] - ref[2]) <= 1e-12 * np.abs(ref[2])
    return (step2 <= (2.0 * solver.STEP_TOL) ** 2) & same_cost & (ours[3] == ref[3])


def assert_same(ours, ref, what, sw, info_prior=None, check_share=True):
    """
    Assert every output array of the kernel matches the numpy LM's; return the exceptions.

    Iterations and status must agree everywhere; the arrays to TOL, except (1) in problems
    whose only difference is the accept decision on a final step below the stopping
    tolerance (see last_step_rounding), (2) in problems cut off by the iteration cap: these
    crawl along a flat valley (outliers fitted by the linear loss on the hexagon at 10 m),
    where each step's rounding is amplified and the paths part by ~1e-6 after 100 steps; the
    cost must still agree to 1e-6 relative there.
    """
    for name, a, b in zip(('iterations', 'status'), ours[3:5], ref[3:5]):
        bad = np.flatnonzero(a != b)
        assert bad.size == 0, f'{what}: {name} differs in problems {bad[:10]}'
    names = ('pos', 'rot', 'cost', 'iterations', 'status', 'jacobian', 'residuals')
    off = np.zeros(len(ref[0]), bool)
    for a, b in zip(ours, ref):
        assert a.shape == b.shape, f'{what}: shapes {a.shape} vs {b.shape}'
        scale = np.maximum(np.abs(b), 1.0)       # relative for costs and residuals > 1
        off |= (np.abs(a - b) / scale).reshape(len(a), -1).max(-1) > TOL
    capped = (ref[4] == solver.STATUS_MAX_ITER) & (ref[3] >= solver.MAX_ITERATIONS)
    assert np.all(np.abs(ours[2] - ref[2])[capped] <= 1e-6 * ref[2][capped]), \
        f'{what}: capped problems end at different costs'
    explained = last_step_rounding(ours, ref, sw, info_prior) | capped
    bad = np.flatnonzero(off & ~explained)
    if bad.size:
        kk = bad[0]
        errs = {n: float(np.max(np.abs(a[kk] - b[kk]))) for n, a, b in zip(names, ours, ref)}
        raise AssertionError(f'{what}: problem {kk} differs beyond {TOL:g}: {errs}')
    # The rounding-decided final step must stay the exception, not the rule. Newton's steps
    # (after NEWTON_AFTER iterations) converge quadratically, so the final step is often far
    # below STEP_TOL and its cost change below rounding: up to 27% of 60 problems were seen.
    assert not check_share or np.mean(off) <= 0.4, f'{what}: {np.mean(off):.0%} differ'
    return int(off.sum())


@pytest.mark.parametrize('layout_name', ['paper', 'hexagon'])
@pytest.mark.parametrize('dof', [6, 4])
@pytest.mark.parametrize('loss', ['linear', 'huber'])
@pytest.mark.parametrize('with_priors', [False, True])
def test_kernel_matches_numpy_lm(layout_name, dof, loss, with_priors):
    layout = LAYOUTS[layout_name]
    k = 60
    seed = zlib.crc32(f'{layout_name} {dof} {loss} {with_priors}'.encode())
    d, sw, pos0, rot0, pos, rot = problems(layout, k, seed, dof, missing=0.1, outliers=0.05)
    pri = priors_for(k, pos, rot, seed + 1) if with_priors else None
    basis = None if dof == 6 else linalg.free_basis(solver.FREE_4DOF, k)
    ref = lm_reference.levenberg_marquardt(layout.tags, layout.anchors, d, sw, pos0, rot0, basis,
                                           loss, 1.345, pri)
    for parallel in (False, True):
        ours = lm_kernel.levenberg_marquardt(layout.tags, layout.anchors, d, sw, pos0, rot0,
                                             basis, loss, 1.345, pri, parallel=parallel)
        assert_same(ours, ref, f'{layout_name} {dof}-DOF {loss} priors={with_priors} '
                    f'parallel={parallel}', sw,
                    None if pri is None else pri.information(ref[1]))


def test_kernel_matches_numpy_lm_one_problem_at_a_time_with_cauchy_and_a_short_cap():
    # One problem per call (the warm single solve) and an iteration cap that stops some
    # problems before convergence (status "iteration cap reached" must agree too).
    layout = LAYOUTS['hexagon']
    d, sw, pos0, rot0, _, _ = problems(layout, 12, 5, outliers=0.1)
    n_off = 0
    for cap in (3, solver.MAX_ITERATIONS):
        for i in range(len(d)):
            sl = slice(i, i + 1)
            args = (layout.tags, layout.anchors, d[sl], sw[sl], pos0[sl], rot0[sl])
            ref = lm_reference.levenberg_marquardt(*args, None, 'cauchy', 2.0, None, cap)
            ours = lm_kernel.levenberg_marquardt(*args, None, 'cauchy', 2.0, None, cap)
            n_off += assert_same(ours, ref, f'problem {i} cap {cap}', sw[sl], check_share=False)
    assert n_off <= 0.25 * 2 * len(d)


def test_uninformed_starts_far_from_the_solution_agree():
    # Random starts +/-3 m and any orientation: long runs, rejected steps and the Newton
    # fallback, on the paper layout where the numpy LM's batch Cholesky test is per problem.
    layout = LAYOUTS['paper']
    rng = np.random.default_rng(11)
    d, sw, _, _, pos, _ = problems(layout, 40, 12)
    pos0 = pos + rng.uniform(-3.0, 3.0, pos.shape)
    rot0 = geometry.so3_exp(rng.normal(size=(40, 3)) * 2.0)
    n_off = 0
    for i in range(40):
        sl = slice(i, i + 1)
        args = (layout.tags, layout.anchors, d[sl], sw[sl], pos0[sl], rot0[sl])
        n_off += assert_same(lm_kernel.levenberg_marquardt(*args),
                             lm_reference.levenberg_marquardt(*args), f'problem {i}', sw[sl],
                             check_share=False)
    assert n_off <= 0.25 * 40


def test_steps_near_the_host_centre_agree_where_the_orbit_turn_is_refused():
    # Robots 0.2-1 m from the anchors' centre, starts 0.6 m off: many steps would turn more
    # than ORBIT_MAX_STEP about the centre and are taken straight instead.
    layout = LAYOUTS['paper']
    rng = np.random.default_rng(17)
    k = 30
    center = layout.anchors.mean(0)
    pos = center + _unit(rng.normal(size=(k, 3))) * rng.uniform(0.2, 1.0, (k, 1))
    rot = geometry.so3_exp(rng.normal(size=(k, 3)))
    d = predict_ranges(layout.tags, layout.anchors, pos, rot) + rng.normal(size=(k, 3, 4)) * SIGMA
    sw = np.full(d.shape, 1.0 / SIGMA)
    pos0 = pos + _unit(rng.normal(size=(k, 3))) * 0.6
    rot0 = geometry.so3_exp(rng.normal(size=(k, 3)) * 0.2) @ rot
    # The case is what it claims: first steps whose turn exceeds the limit.
    v = pos0 - center
    assert np.mean(np.linalg.norm(np.cross(v, pos - pos0), axis=-1)
                   / np.sum(v * v, -1) > lm_kernel.ORBIT_MAX_STEP) > 0.2
    args = (layout.tags, layout.anchors, d, sw, pos0, rot0)
    assert_same(lm_kernel.levenberg_marquardt(*args), lm_reference.levenberg_marquardt(*args),
                'near the centre', sw, check_share=False)


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_residual_curvature_matches_the_numpy_one():
    layout = LAYOUTS['hexagon']
    d, sw, pos0, rot0, _, _ = problems(layout, 5, 3, missing=0.2)
    f, jac = ranges_and_jacobian(layout.tags, layout.anchors, pos0, rot0)
    r = (d - f) * sw
    wr = np.random.default_rng(0).uniform(0.2, 1.0, d.shape)
    ref = lm_reference._residual_curvature(layout.tags, rot0, f, jac, r * sw * wr)
    out, sq = np.empty((6, 6)), np.empty((3, 3))
    for k in range(5):
        q = rot0[k] @ layout.tags.T
        rangemodel.curvature(np.ascontiguousarray(q.T), f[k], jac[k], r[k], sw[k], wr[k], out,
                             sq)
        err = np.abs(out - ref[k]).max() / np.abs(ref[k]).max()
        assert err < 1e-12, f'curvature off by {err:.2e} (relative)'


def test_so3_exp_and_log_match_scipy():
    """The compiled exp and log against scipy's Rotation (an independent implementation)."""
    from scipy.spatial.transform import Rotation
    rng = np.random.default_rng(4)
    out, vec = np.empty((3, 3)), np.empty(3)
    for scale in (1e-6, 1e-3, 0.5, 3.0):
        for _ in range(20):
            phi = rng.normal(size=3)
            phi *= scale / np.linalg.norm(phi)
            c = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
            so3.exp_left(phi, c, out)
            # The same quaternion route: a few float64 eps of a unit matrix.
            assert np.abs(out - Rotation.from_rotvec(phi).as_matrix() @ c).max() < 1e-14
            so3.log(c, vec)
            assert np.abs(vec - Rotation.from_matrix(c).as_rotvec()).max() < 1e-14


def test_yaw_basis_about_a_tilted_up_axis_finds_the_rotated_4dof_solution():
    # The same 4-DOF problem written in a host frame turned by R: up becomes R e_z, and the
    # solution must be the turned solution of the axis-aligned problem. The damping differs
    # (diag of the normal matrix is frame-dependent), so the paths differ; both stop within
    # STEP_TOL = 1e-4 sigma of the same minimum, ~1e-6 m here.
    layout = LAYOUTS['paper']
    k = 30
    d, sw, pos0, rot0, _, _ = problems(layout, k, 21, dof=4)
    ref = lm_reference.levenberg_marquardt(layout.tags, layout.anchors, d, sw, pos0, rot0,
                                           linalg.free_basis(solver.FREE_4DOF, k))
    turn = geometry.so3_exp(np.array([0.4, -0.3, 0.2]))
    ours = lm_kernel.levenberg_marquardt(
        layout.tags, layout.anchors @ turn.T, d, sw, pos0 @ turn.T, turn @ rot0,
        linalg.yaw_basis(np.tile(turn @ UP, (k, 1))))
    assert np.all(ours[4] == solver.STATUS_CONVERGED)
    assert np.abs(ours[0] - ref[0] @ turn.T).max() < 1e-5
    assert np.abs(ours[1] - turn @ ref[1]).max() < 1e-5
    assert np.abs(ours[2] - ref[2]).max() < 1e-6 * ref[2].max()


def test_yaw_basis_about_z_is_the_free_index_basis():
    assert np.array_equal(linalg.yaw_basis(np.tile(UP, (3, 1))),
                          linalg.free_basis(solver.FREE_4DOF, 3))


@pytest.mark.parametrize('loss', ['linear', 'huber'])
def test_a_non_finite_cost_ends_stalled_never_converged(loss):
    # A range of 1e200 squares to inf, a NaN range makes the cost NaN: every step test is
    # meaningless then, and the kernel may not call that a solution. (The reference's numpy
    # linear algebra raises on such input, so only the kernel is run.)
    layout = LAYOUTS['paper']
    d, sw, pos0, rot0, _, _ = problems(layout, 3, 2)
    d[1, 0, 0] = 1e200
    d[2, 1, 1] = np.nan
    out = lm_kernel.levenberg_marquardt(layout.tags, layout.anchors, d, sw, pos0, rot0,
                                        loss=loss)
    assert out[4][0] == lm_kernel.STATUS_CONVERGED
    assert list(out[4][1:]) == [lm_kernel.STATUS_STALLED] * 2


def test_robust_newton_steps_use_the_curvature_weight():
    # Huber outliers on the linear part add no curvature in Newton mode: a kernel that kept
    # rho' there (the IRLS weight) takes different Newton steps than the reference. Far starts
    # force rejected steps, hence Newton mode, in most problems.
    layout = LAYOUTS['hexagon']
    rng = np.random.default_rng(31)
    d, sw, _, _, pos, _ = problems(layout, 30, 32, outliers=0.2)
    pos0 = pos + rng.uniform(-2.0, 2.0, pos.shape)
    rot0 = geometry.so3_exp(rng.normal(size=(30, 3)))
    # Runs of 40-100 Newton steps through Huber's kinks amplify rounding: a few paths part
    # after many steps (~1e-8 m, or one iteration more), so this test asks that most problems
    # agree to TOL and every one ends with the same status at the same cost (1e-6 relative);
    # rho' in place of the curvature weight changes the steps of nearly every problem.
    same = 0
    for i in range(30):
        sl = slice(i, i + 1)
        args = (layout.tags, layout.anchors, d[sl], sw[sl], pos0[sl], rot0[sl], None, 'huber')
        ours = lm_kernel.levenberg_marquardt(*args)
        ref = lm_reference.levenberg_marquardt(*args)
        assert ours[4][0] == ref[4][0], f'problem {i}: status {ours[4][0]} vs {ref[4][0]}'
        assert abs(ours[2][0] - ref[2][0]) <= 1e-6 * ref[2][0], f'problem {i}: cost'
        same += all(np.allclose(a, b, rtol=TOL, atol=TOL) for a, b in zip(ours, ref))
    assert same >= 24, f'only {same} of 30 problems agree to {TOL:g}'


def test_bad_arguments_are_refused_with_a_reason():
    layout = LAYOUTS['paper']
    d, sw, pos0, rot0, _, _ = problems(layout, 2, 0)
    with pytest.raises(ValueError, match='loss'):
        lm_kernel.levenberg_marquardt(layout.tags, layout.anchors, d, sw, pos0, rot0,
                                      loss='l2')
    with pytest.raises(ValueError, match='basis'):
        lm_kernel.levenberg_marquardt(layout.tags, layout.anchors, d, sw, pos0, rot0,
                                      basis=np.zeros((2, 3, 4)))


def test_private_cache_dir_is_made_private_and_refuses_one_others_can_write(tmp_path,
                                                                            monkeypatch):
    # Cached machine code is loaded and run, so the read-only-install fallback must never
    # adopt a directory another user could have filled.
    monkeypatch.setattr(kernel_compile.tempfile, 'gettempdir', lambda: str(tmp_path))
    path = kernel_compile.private_cache_dir()
    assert path is not None and (os.stat(path).st_mode & 0o777) == 0o700
    os.chmod(path, 0o777)
    assert kernel_compile.private_cache_dir() is None


def test_warm_up_leaves_each_kernel_compiled_once_for_every_call_a_solve_makes():
    # No timing asserted (the cache may be cold or warm): every compiled function a solve
    # calls must be ready after it, with one signature per problem kind, so that no call of
    # the kinds readied compiles again.
    warm_up((6, 4))
    from uwb_relpose.kernels import buffer, checks, covariance, twins
    kinds = {lm_kernel._lm_range: 2}          # 6-DOF and reduced by a basis
    plain = (so3._exp_batch, so3._log_batch, so3._procrustes_batch, checks._rotation_checks,
             checks._start_checks, checks._prepare_ranges, checks._in_metres,
             rangemodel._prior_information, covariance._epoch_range,
             twins.decide_epochs, twins.twin_set, twins.mixture_epochs, twins.apart_epochs,
             buffer.take)
    before = {fn: len(fn.signatures) for fn in (*kinds, *plain)}
    assert all(before[fn] == kinds.get(fn, 1) for fn in before), before
    layout = LAYOUTS['paper']
    for dof in (4, 6):
        d, sw, pos0, rot0, pos, rot = problems(layout, 2, 8, dof=dof)
        basis = linalg.free_basis(solver.FREE_4DOF, 2) if dof == 4 else None
        lm_kernel.levenberg_marquardt(layout.tags, layout.anchors, d, sw, pos0, rot0, basis,
                                      'huber', 1.345, priors_for(2, pos, rot, 9))
        solver.estimate_pose(layout, d[0], 1.0 / sw[0].max(), dof=dof, link_bias_sigma=0.1,
                             gravity=(UP, UP, 0.03), unobservable_variance=1e6)
    geometry.so3_log(geometry.so3_exp(np.ones((4, 2, 3))))
    assert {fn: len(fn.signatures) for fn in before} == before
