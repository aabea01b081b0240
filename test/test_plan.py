"""Tests of the deployment planner: tools.deploy (numerics) and tools.plan (its command line)."""

import csv
import json
import math
from pathlib import Path
import subprocess
import sys
from typing import Optional

from conftest import reference_crlb, reference_jacobian, reference_ranges, rodrigues
import numpy as np
import pytest

from uwb_relpose import crlb_covariance, Layout
from uwb_relpose.core import geometry
from uwb_relpose.core.crlb import crlb_errors
from uwb_relpose.data.layout_io import load_layout, save_layout
from uwb_relpose.tools import deploy, plan

REPO = Path(__file__).resolve().parents[1]
# A small pose set (3 azimuths x 2 altitudes x 4 level yaws = 24 poses) keeps the Monte Carlo
# tests to a few thousand solves; the numerics are the same as for the default 540 poses.
SMALL = {'azimuths': 3, 'altitudes': (0.0, 2.0), 'orientations': 'level'}
SMALL_CLI = ['--azimuths', '3', '--altitudes', '0', '2', '--orientations', 'level']


def small_study(**kw) -> deploy.Study:
    return deploy.Study(**{**SMALL, **kw})


def run_cli(capsys, *argv):
    code = plan.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


# ----------------------------------------------------------------------------- pose set
def test_pose_set_lies_at_the_horizontal_distance_of_eq_4_3():
    rots = deploy.orientation_set('random', 8)
    pos, rot = deploy.pose_set(7.0, (-1.0, 0.0, 3.0), 12, rots)
    assert pos.shape == (12 * 3 * 9, 3) and rot.shape == (12 * 3 * 9, 3, 3)
    np.testing.assert_allclose(np.hypot(pos[:, 0], pos[:, 1]), 7.0, rtol=1e-12)
    assert set(np.round(pos[:, 2], 12)) == {-1.0, 0.0, 3.0}
    np.testing.assert_allclose(rot @ np.swapaxes(rot, 1, 2), np.broadcast_to(np.eye(3),
                                                                             rot.shape),
                               atol=1e-12)


def test_orientation_sets_are_fixed_and_documented():
    rand = deploy.orientation_set('random', 8)
    assert len(rand) == 9
    np.testing.assert_array_equal(rand[0], np.eye(3))
    # Fixed seed: the same set on every call (and for every --seed, which drives noise only).
    np.testing.assert_array_equal(rand, deploy.orientation_set('random', 8))
    level = deploy.orientation_set('level')
    assert len(level) == 4
    np.testing.assert_allclose(level[:, 2], np.broadcast_to([0.0, 0.0, 1.0], (4, 3)),
                               atol=1e-12)  # roll = pitch = 0: body z stays vertical
    with pytest.raises(ValueError, match='orientations'):
        deploy.orientation_set('tumbling')


def test_circumradius_of_regular_simplices_matches_geometry():
    # Exact formulas on both sides; 1e-12 is rounding.
    assert deploy.circumradius(geometry.regular_tetrahedron(2.0)) == pytest.approx(
        geometry.tetrahedron_circumradius(2.0), rel=1e-12)
    assert deploy.circumradius(geometry.regular_triangle(3.0)) == pytest.approx(
        geometry.triangle_circumradius(3.0), rel=1e-12)


# ----------------------------------------------------------------------------- CRLB
def _level_pose_set(distance):
    """Return SMALL's pose set written out from eq. 4-3: 3 azimuths x z in {0, 2} x 4 yaws."""
    poses = []
    for az in (0.0, 2 * np.pi / 3, 4 * np.pi / 3):
        for z in SMALL['altitudes']:
            for yaw in (0.0, np.pi / 2, np.pi, 3 * np.pi / 2):
                poses.append((np.array([distance * np.cos(az), distance * np.sin(az), z]),
                              rodrigues([0.0, 0.0, yaw])))
    return poses


def _reference_errors(cov):
    return np.sqrt(np.trace(cov[:3, :3])), np.sqrt(np.trace(cov[3:, 3:]))


def test_crlb_only_sweep_is_the_worst_independent_crlb_over_the_pose_set():
    # Reference: the pose set of eq. 4-3 written out here, each pose's CRLB from the
    # finite-difference reference (conftest, 1e-5 relative), the max over poses; Remarks 1
    # and 3 from the closed-form altitudes of the regular simplices, z_a = L_a sqrt(2/3) and
    # h_1 = L_t sqrt(3)/2.
    study = small_study(crlb_only=True)
    la, lt = 2.0, 2.5
    layout = Layout.regular(la, lt)
    za, h1 = la * np.sqrt(2.0 / 3.0), lt * np.sqrt(3.0) / 2.0
    rows = list(deploy.sweep('distance', [4.0, 8.0], study, anchor_edge=la, tag_edge=lt))
    for row, d in zip(rows, [4.0, 8.0]):
        errs = np.array([_reference_errors(reference_crlb(layout, p, r, study.sigma))
                         for p, r in _level_pose_set(d)])
        assert row['poses'] == 24
        assert row['crlb_translation'] == pytest.approx(errs[:, 0].max(), rel=1e-5)
        assert row['crlb_rotation'] == pytest.approx(errs[:, 1].max(), rel=1e-5)
        assert (row['z_a'], row['h_1']) == pytest.approx((za, h1), rel=1e-12)
        assert row['approx_translation'] == pytest.approx(2 * 0.05 * d / (3 * za), rel=1e-12)
        assert row['approx_rotation'] == pytest.approx(
            2 * 0.05 * d / (np.sqrt(3.0) * za * h1), rel=1e-12)
        assert math.isnan(row['mc_translation_rmse']) and row['trials'] == 0


def test_bound_pose_matches_the_independent_crlb_jacobian_and_section_2b():
    layout = Layout.regular(2.5, 2.5)
    pos, rot = np.array([6.0, -3.0, 1.0]), rodrigues([0.1, -0.2, 0.7])
    row = deploy.bound_pose(layout, pos, rot, 0.05)
    ref = reference_crlb(layout, pos, rot, 0.05)      # finite differences, 1e-5 relative
    assert (row['crlb_translation'], row['crlb_rotation']) == pytest.approx(
        _reference_errors(ref), rel=1e-5)
    np.testing.assert_allclose([row[f'std_{n}'] for n in ('x', 'y', 'z', 'rx', 'ry', 'rz')],
                               np.sqrt(np.diag(ref)), rtol=1e-5)
    # s_6 of the unweighted Jacobian (eq. 2-7), from the reference Jacobian's SVD.
    s = np.linalg.svd(reference_jacobian(layout.tags, layout.anchors, pos, rot),
                      compute_uv=False)
    assert row['smallest_singular_value'] == pytest.approx(s[-1], rel=1e-6)
    # Section II.B: with one sigma for all pairs the CRLB's largest eigenvalue is sigma^2/s_6^2.
    assert row['largest_std'] == pytest.approx(np.sqrt(np.linalg.eigvalsh(ref)[-1]), rel=1e-5)
    assert row['distance'] == pytest.approx(np.sqrt(36.0 + 9.0 + 1.0), rel=1e-12)


def test_crlb_sweeps_are_monotonic_and_linear_in_the_papers_coordinates():
    study = small_study(crlb_only=True)
    # Remarks 1 and 3 are first-order in size/d; the neglected terms are O((size/d)^2), a few
    # per cent at d = 3..12 m with 2-2.5 m simplices, which keeps Pearson's r above 0.999
    # (measured: 0.9997 worst). A wrong Jacobian or pose set breaks the line far below that.
    cases = [('distance', [3.0, 6.0, 9.0, 12.0], +1, ('translation', 'rotation')),
             ('anchor_size', [1.0, 1.5, 2.0, 2.5, 3.0], -1, ('translation', 'rotation')),
             ('tag_size', [1.0, 1.5, 2.0, 2.5, 3.0], -1, ('rotation',))]
    for factor, values, sign, errors in cases:
        rows = list(deploy.sweep(factor, values, study, distance=10.0, anchor_edge=2.0,
                                 tag_edge=2.5))
        for err in errors:
            y = np.array([r[f'crlb_{err}'] for r in rows])
            assert np.all(sign * np.diff(y) > 0.0), (factor, err, y)
        fits = deploy.sweep_fits(factor, rows)
        assert {f['error'] for f in fits} == set(errors)
        for f in fits:
            assert f['r'] > 0.999, (factor, f)
            assert f['slope'] > 0.0     # error grows with d, 1/z_a and 1/(z_a h_1)


def test_heat_map_is_the_worst_independent_crlb_and_blanks_the_overlap_disc():
    layout = Layout.regular(1.5, 1.5)
    yaws = (0.0, np.pi / 2, np.pi, 3 * np.pi / 2)
    xs, ys, et, ephi = deploy.heat_map(layout, 10.0, 1.0, deploy.orientation_set('level'),
                                       0.05, cells=5)
    np.testing.assert_allclose(xs, [-10.0, -5.0, 0.0, 5.0, 10.0], atol=1e-12)
    for iy, ix in ((0, 4), (3, 1)):              # rows are y, columns x (meshgrid 'xy')
        pos = np.array([xs[ix], ys[iy], 1.0])
        errs = np.array([_reference_errors(reference_crlb(layout, pos, rodrigues([0, 0, a]),
                                                          0.05)) for a in yaws])
        assert et[iy, ix] == pytest.approx(errs[:, 0].max(), rel=1e-5)
        assert ephi[iy, ix] == pytest.approx(errs[:, 1].max(), rel=1e-5)
    # Closer than R_a + R_t (L sqrt(3/8) + L / sqrt(3) = 1.78 m) the robots would overlap.
    xs, ys, et, _ = deploy.heat_map(layout, 2.0, 0.0, deploy.orientation_set('level'), 0.05,
                                    cells=5)
    gx, gy = np.meshgrid(xs, ys)
    reach = 1.5 * np.sqrt(3.0 / 8.0) + 1.5 / np.sqrt(3.0)
    np.testing.assert_array_equal(np.isnan(et), np.hypot(gx, gy) < reach)
    assert np.isnan(et).sum() == 9                # (0, 0), (+-1, 0), (0, +-1), (+-1, +-1)


# ----------------------------------------------------------------------------- Monte Carlo
def test_monte_carlo_rmse_matches_crlb_where_the_estimator_is_efficient():
    # At 3 m with 2.5 m simplices the problem is nearly linear, so the ML estimate is efficient
    # and E[E_t^2] = trace of the CRLB position block. With 200 trials the mean square of each
    # pose has a relative std of at most sqrt(2/200) = 10% (5% in RMSE); averaged over the 4
    # poses 2.5%, so a 10% tolerance is 4 standard deviations.
    layout = Layout.regular(2.5, 2.5)
    pos, rot = deploy.pose_set(3.0, (0.5,), 4, np.eye(3)[None])
    mc = deploy.monte_carlo_errors(layout, pos, rot, 0.05, 200, np.random.default_rng(1))
    et, ephi = deploy.crlb_pose_errors(layout, pos, rot, 0.05)
    assert np.mean(mc.translation / et) == pytest.approx(1.0, abs=0.10)
    assert np.mean(mc.rotation / ephi) == pytest.approx(1.0, abs=0.10)
    assert mc.converged == 1.0


def test_monte_carlo_sweep_is_monotonic_and_linear_in_distance():
    study = small_study(trials=20, seed=0)
    rows = list(deploy.sweep('distance', [3.0, 6.0, 9.0, 12.0], study, anchor_edge=2.0,
                             tag_edge=2.5))
    for err in ('translation', 'rotation'):
        y = np.array([r[f'mc_{err}_rmse'] for r in rows])
        assert np.all(np.diff(y) > 0.0), (err, y)
        # The max over 24 poses of 20-trial RMSEs is at or above the CRLB, up to its ~7%
        # sampling noise (measured over 8 seeds); 0.85 leaves two noise widths.
        assert np.all(y >= 0.85 * np.array([r[f'crlb_{err}'] for r in rows]))
    # Over 8 seeds this grid gave r = 0.975 ... 0.9998 (the ~7% noise per point on a 4x
    # range); 0.97 passes every correct run, while errors that do not grow like d fail it.
    for f in deploy.sweep_fits('distance', rows):
        if f['series'] == 'mc':
            assert f['r'] > 0.97, f


def test_monte_carlo_is_reproducible_with_seed():
    layout = Layout.regular(1.5, 1.5)
    pos, rot = deploy.pose_set(8.0, (1.0,), 2, deploy.orientation_set('random', 1))
    a = deploy.monte_carlo_errors(layout, pos, rot, 0.05, 5, np.random.default_rng(7))
    b = deploy.monte_carlo_errors(layout, pos, rot, 0.05, 5, np.random.default_rng(7))
    c = deploy.monte_carlo_errors(layout, pos, rot, 0.05, 5, np.random.default_rng(8))
    np.testing.assert_array_equal(a.translation, b.translation)
    np.testing.assert_array_equal(a.rotation, b.rotation)
    assert not np.array_equal(a.translation, c.translation)


def test_monte_carlo_truth_start_warms_each_trial_at_its_own_pose(monkeypatch):
    # start='truth' must hand every trial its own true pose (trials are grouped by pose): a
    # spy on the batched solver checks the warm starts line up with the noisy ranges.
    layout = Layout.regular(2.5, 2.5)
    pos, rot = deploy.pose_set(3.0, (0.5,), 4, np.eye(3)[None])
    trials, calls = 200, []
    real = deploy.estimate_pose_batch

    def spy(lay, ranges, sigma, initial: Optional[tuple] = None, **kw):
        calls.append((ranges, initial))
        return real(lay, ranges, sigma, initial=initial, **kw)
    monkeypatch.setattr(deploy, 'estimate_pose_batch', spy)
    mc = deploy.monte_carlo_errors(layout, pos, rot, 0.05, trials, np.random.default_rng(1),
                                   start='truth')
    (ranges, (p0, r0)), = calls
    np.testing.assert_array_equal(p0, np.repeat(pos, trials, axis=0))
    np.testing.assert_array_equal(r0, np.repeat(rot, trials, axis=0))
    clean = np.stack([reference_ranges(layout.tags, layout.anchors, p, r)
                      for p, r in zip(p0, r0)])
    assert np.abs(ranges - clean).max() < 6 * 0.05        # 2,400 draws: 6 sigma never seen
    # Started at the truth the estimator is efficient here: RMSE / CRLB = 1 within the 10%
    # of the uninformed test above (4 standard errors of the 4-pose mean).
    et, ephi = deploy.crlb_pose_errors(layout, pos, rot, 0.05)
    assert np.mean(mc.translation / et) == pytest.approx(1.0, abs=0.10)
    assert np.mean(mc.rotation / ephi) == pytest.approx(1.0, abs=0.10)


def test_fit_line_recovers_a_line_and_pearson_r():
    x = np.array([1.0, 2.0, 4.0, 7.0])
    f = deploy.fit_line(x, 0.3 * x + 0.1)
    assert (f.slope, f.intercept, f.r) == pytest.approx((0.3, 0.1, 1.0), abs=1e-12)
    y = np.array([0.2, 0.1, 0.5, 0.4])
    assert deploy.fit_line(x, y).r == pytest.approx(np.corrcoef(x, y)[0, 1], abs=1e-12)
    assert math.isnan(deploy.fit_line([1.0, 1.0], [2.0, 3.0]).r)


# ----------------------------------------------------------------------------- plan
def test_interpolate_size_is_exact_for_errors_linear_in_inverse_size():
    def err(s):
        return 0.6 / s + 0.05
    size = deploy.interpolate_size(1.0, err(1.0), 2.0, err(2.0), err(1.37))
    assert size == pytest.approx(1.37, rel=1e-12)
    assert deploy.round_up(1.2301, 0.01) == pytest.approx(1.24)
    assert deploy.round_up(1.23, 0.01) == pytest.approx(1.23)


def test_plan_meets_its_targets_in_its_verifying_monte_carlo():
    study = small_study(trials=20, seed=3)
    res = deploy.plan_layout(8.0, 0.4, 0.4, study, min_size=0.5, max_size=5.0, size_step=0.5)
    assert res.met
    v = res.verification[-1]
    assert v['mc_translation_rmse'] <= 0.4 and v['mc_rotation_rmse'] <= 0.4
    assert (v['anchor_edge'], v['tag_edge']) == (res.anchor_edge, res.tag_edge)
    assert 0.5 <= res.anchor_edge <= 5.0 and 0.5 <= res.tag_edge <= 5.0
    # Monte Carlo ran only near the crossings: the CRLB screened the rest of the grid.
    assert sum(not math.isnan(r['mc_translation_rmse']) for r in res.anchor_rows) <= 4


def test_crlb_plan_picks_near_smallest_sizes():
    study = small_study(crlb_only=True)
    res = deploy.plan_layout(10.0, 0.45, 0.35, study)
    assert res.met
    la, lt = res.anchor_edge, res.tag_edge
    fine = np.arange(0.5, 5.0, 0.01)

    def worst(a, t):
        pos, rot = study.poses(10.0)
        errors = deploy.crlb_pose_errors(Layout.regular(a, t), pos, rot, 0.05)
        return [x.max() for x in errors]
    la_min = next(a for a in fine if worst(a, lt)[0] <= 0.45)
    lt_min = next(t for t in fine if worst(la, t)[1] <= 0.35)
    # Interpolation in 1/size is near-exact (the relation is linear to O((size/d)^2)); the
    # answer is rounded up to 1 cm and a refinement adds at most a few per cent.
    assert la_min - 0.01 <= la <= 1.03 * la_min + 0.01
    assert lt_min - 0.01 <= lt <= 1.03 * lt_min + 0.01


def test_plan_cli_writes_a_layout_the_nodes_can_load(capsys, tmp_path):
    yaml_path = tmp_path / 'layout.yaml'
    out = tmp_path / 'plan.json'
    code, text, err = run_cli(capsys, 'plan', '--d-max', 10, '--translation-bound', 0.5,
                              '--rotation-bound', 0.3, '--crlb-only', '--layout-out', yaml_path,
                              '--out', out, '--quiet', *SMALL_CLI)
    assert code == 0, err
    assert 'answer: anchors: regular tetrahedron, edge' in text and 'circumradius' in text
    data = json.loads(out.read_text())
    ans = data['answer']
    assert ans['met'] and ans['verified_by'] == 'CRLB'
    assert ans['translation'] <= 0.5 and ans['rotation'] <= 0.3
    loaded = load_layout(yaml_path)
    want = Layout.regular(ans['anchor_edge'], ans['tag_edge'])
    # layout_io writes the params file to the micrometre: within half a micrometre.
    assert np.abs(loaded.anchors - want.anchors).max() <= 5e-7
    assert np.abs(loaded.tags - want.tags).max() <= 5e-7
    assert loaded.tag_ids == want.tag_ids and loaded.anchor_ids == want.anchor_ids
    assert yaml_path.read_text().startswith('# Planned by')
    assert ans['anchor_circumradius'] == pytest.approx(
        geometry.tetrahedron_circumradius(ans['anchor_edge']))


# ----------------------------------------------------------------------------- outputs
def test_sweep_csv_and_json_schema(capsys, tmp_path):
    for ext in ('csv', 'json'):
        path = tmp_path / f'sweep.{ext}'
        code, text, err = run_cli(capsys, 'sweep', '--factor', 'la', '--values', 1, 2, 3,
                                  '--crlb-only', '--out', path, '--quiet', *SMALL_CLI)
        assert code == 0, err
        assert 'r = ' in text
    with (tmp_path / 'sweep.csv').open() as fh:
        reader = csv.DictReader(fh)
        assert reader.fieldnames == plan.SWEEP_COLUMNS
        rows = list(reader)
    assert [float(r['value']) for r in rows] == [1.0, 2.0, 3.0]
    assert all(r['factor'] == 'anchor_size' and r['mc_translation_rmse'] == 'nan' for r in rows)
    assert float(rows[0]['anchor_circumradius']) == pytest.approx(
        geometry.tetrahedron_circumradius(1.0), rel=1e-8)
    # Strict JSON: NaN (no Monte Carlo) is written as null.
    data = json.loads((tmp_path / 'sweep.json').read_text(),
                      parse_constant=lambda c: pytest.fail(f'non-JSON constant {c}'))
    assert data['command'] == 'sweep' and data['factor'] == 'anchor_size'
    assert data['interrupted'] is False
    assert set(plan.SWEEP_COLUMNS) <= set(data['rows'][0])
    assert data['rows'][0]['mc_translation_rmse'] is None
    assert data['study']['crlb_only'] is True and data['study']['azimuths'] == 3
    fits = {(f['series'], f['error']): f for f in data['fits']}
    assert set(fits) == {('crlb', 'translation'), ('crlb', 'rotation')}
    assert fits['crlb', 'translation']['x'] == '1/z_a'
    assert set(fits['crlb', 'rotation']) >= {'slope', 'intercept', 'r', 'points'}


def test_bound_cli_reports_crlb_figures_as_csv(capsys, tmp_path):
    layout_path = tmp_path / 'layout.yaml'
    save_layout(Layout.regular(2.5, 2.5), layout_path)
    out = tmp_path / 'bound.csv'
    code, text, err = run_cli(capsys, 'bound', '--layout', layout_path, '--pose', 10, 0, 1,
                              '--pose', 5, 5, 0, 0, 0, 45, '--distance', 10, '--out', out,
                              *SMALL_CLI)
    assert code == 0, err
    assert 'z_a 2.0412 m' in text and 'h_1 2.1651 m' in text
    with out.open() as fh:
        reader = csv.DictReader(fh)
        assert reader.fieldnames == plan.BOUND_COLUMNS
        rows = list(reader)
    assert [r['label'] for r in rows] == ['pose 1', 'pose 2', 'worst at d=10']
    layout = Layout.regular(2.5, 2.5)
    et, _ = crlb_errors(crlb_covariance(layout, [10.0, 0.0, 1.0], np.eye(3), 0.05))
    assert float(rows[0]['crlb_translation']) == pytest.approx(et, rel=1e-8)  # 9 digits in CSV


def test_plots_are_written_when_matplotlib_is_present(capsys, tmp_path):
    pytest.importorskip('matplotlib')
    layout_path = tmp_path / 'layout.yaml'
    save_layout(Layout.regular(2.0, 2.0), layout_path)
    runs = {'sweep.png': ['sweep', '--factor', 'd', '--values', 4, 8, '--crlb-only'],
            'plan.png': ['plan', '--d-max', 8, '--translation-bound', 0.5, '--rotation-bound',
                         0.5, '--crlb-only', '--layout-out', tmp_path / 'l.yaml'],
            'bound.png': ['bound', '--layout', layout_path, '--pose', 6, 2, 0]}
    for name, argv in runs.items():
        code, text, err = run_cli(capsys, *argv, '--plot', tmp_path / name, '--quiet',
                                  *SMALL_CLI)
        assert code == 0, err
        assert (tmp_path / name).read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
        assert f'plot written to {tmp_path / name}' in text


def test_plot_without_matplotlib_is_a_one_line_error(capsys, monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, 'matplotlib', None)     # import matplotlib -> ImportError
    code, text, err = run_cli(capsys, 'sweep', '--factor', 'd', '--crlb-only', '--plot',
                              tmp_path / 'x.png')
    assert code == 2 and text == ''
    assert err.count('\n') == 1 and '--plot' in err and 'pip install matplotlib' in err


def test_interrupt_keeps_and_writes_partial_results(capsys, monkeypatch, tmp_path):
    real = deploy.evaluate_regular
    calls = []

    def interrupted_on_third(*args, **kw):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(*args, **kw)
    monkeypatch.setattr(deploy, 'evaluate_regular', interrupted_on_third)
    out = tmp_path / 'partial.json'
    code, text, err = run_cli(capsys, 'sweep', '--factor', 'd', '--values', 2, 4, 6, 8,
                              '--crlb-only', '--out', out, '--quiet', *SMALL_CLI)
    assert code == plan.EXIT_INTERRUPTED
    data = json.loads(out.read_text())
    assert data['interrupted'] is True and [r['value'] for r in data['rows']] == [2.0, 4.0]
    assert 'interrupted: 2 of 4 points kept' in err


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize('argv, names', [
    (['plan', '--d-max', '-10', '--translation-bound', '0.5', '--rotation-bound', '0.3'],
     '--d-max'),
    (['plan', '--d-max', '10', '--translation-bound', '0', '--rotation-bound', '0.3'],
     '--translation-bound'),
    (['sweep', '--factor', 'la', '--anchor-size', '0'], '--anchor-size'),
    (['sweep', '--factor', 'd', '--values', '5', '0', '--crlb-only'], '--values'),
    (['sweep', '--factor', 'la', '--tag-size', 'abc'], '--tag-size'),
    (['sweep', '--factor', 'd', '--trials', '0'], '--trials'),
    (['sweep', '--factor', 'd', '--crlb-only', '--out', 'x.xlsx'], '--out'),
    (['sweep', '--factor', 'd', '--crlb-only', '--out', '/no/such/dir/x.csv'], '--out'),
    (['plan', '--d-max', '10', '--translation-bound', '0.001', '--rotation-bound', '0.3',
      '--crlb-only'], '--translation-bound'),
    (['plan', '--d-max', '10', '--translation-bound', '0.5', '--rotation-bound', '0.001',
      '--crlb-only'], '--rotation-bound'),
    (['plan', '--d-max', '10', '--translation-bound', '0.5', '--rotation-bound', '0.3',
      '--min-size', '6'], '--min-size'),
    (['bound', '--layout', '/no/such/layout.yaml', '--distance', '5'], '--layout'),
    (['bound', '--layout', 'LAYOUT', '--pose', '1', '2', '3', '4'], '--pose'),
    (['bound', '--layout', 'LAYOUT'], '--pose'),
    (['bound', '--layout', 'BROKEN', '--distance', '5'], '--layout'),
])
def test_bad_input_is_one_line_naming_the_argument(capsys, tmp_path, argv, names):
    good = tmp_path / 'good.yaml'
    save_layout(Layout.regular(1.0, 1.0), good)
    broken = tmp_path / 'broken.yaml'
    broken.write_text('/**:\n  ros__parameters:\n    tag_ids: [t0, t1, t2]\n'
                      '    tag_positions: [0, 0, 0, 1, 0, 0, 2, 0, 0]\n'
                      '    anchor_ids: [a0]\n    anchor_positions: [0, 0]\n')
    argv = [str(good) if a == 'LAYOUT' else str(broken) if a == 'BROKEN' else a for a in argv]
    code, text, err = run_cli(capsys, *argv, '--quiet')
    assert code == 2
    assert err.count('\n') == 1, err
    assert names in err and 'Traceback' not in err


def test_impossible_targets_name_the_fix(capsys):
    code, text, err = run_cli(capsys, 'plan', '--d-max', 10, '--translation-bound', 0.001,
                              '--rotation-bound', 0.3, '--crlb-only', '--max-size', 3)
    assert code == 2
    assert 'not met' in err and 'raise --max-size or loosen --translation-bound' in err
    assert 'best CRLB' in err
    # Admitted by the CRLB (1.25 m: 0.48 m) but not by the Monte Carlo up to 1.3 m.
    code, text, err = run_cli(capsys, 'plan', '--d-max', 10, '--translation-bound', 0.5,
                              '--rotation-bound', 0.3, '--max-size', 1.3, '--trials', 5,
                              '--quiet', *SMALL_CLI)
    assert code == 2 and err.count('\n') == 1
    assert 'best Monte Carlo' in err and '--max-size 1.3 m' in err


def test_help_says_sizes_are_edges_of_regular_simplices(capsys):
    for cmd in ('sweep', 'plan'):
        code, text, _ = run_cli(capsys, cmd, '--help')
        assert code == 0
        flat = ' '.join(text.split())
        assert 'edge lengths of regular simplices' in flat and 'circumradius' in flat


def test_module_runs_as_a_program_without_traceback(tmp_path):
    layout_path = tmp_path / 'layout.yaml'
    save_layout(Layout.regular(2.0, 2.0), layout_path)
    env_cmd = [sys.executable, '-m', 'uwb_relpose.tools.plan', 'bound', '--layout']
    ok = subprocess.run(env_cmd + [str(layout_path), '--pose', '8', '0', '1'], cwd=REPO,
                        capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0, ok.stderr
    assert 'CRLB E_t' in ok.stdout
    bad = subprocess.run(env_cmd + [str(tmp_path / 'missing.yaml'), '--distance', '5'],
                         cwd=REPO, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2
    assert bad.stderr.count('\n') == 1 and 'Traceback' not in bad.stderr
