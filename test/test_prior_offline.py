"""Offline priors (evaluate --prior): the CSV format and the same Tracker path as uwb/prior."""

from pathlib import Path

import numpy as np
import pytest

from uwb_relpose import Layout
from uwb_relpose.data.layout_io import save_layout
from uwb_relpose.data.recording import (PriorRecording, RangeRecording, read_prior_csv,
                                        RecordingError, UNKNOWN_VARIANCE, write_prior_csv,
                                        write_ranges_csv)
from uwb_relpose.data.sim import RangeSimulator, rpy_to_rotation
from uwb_relpose.tools import evaluate
from uwb_relpose.tracking.tracker import TrackerConfig

HEADER = 't,x,y,z,qx,qy,qz,qw,var_x,var_y,var_z,var_rx,var_ry,var_rz\n'
# Four anchors in one plane (z = 0): every pose has a mirror twin at -z with the same ranges.
FLAT = Layout(['t0', 't1', 't2'], [[0.5, 0.0, 0.0], [-0.5, 0.4, 0.0], [0.0, -0.6, 0.3]],
              ['a0', 'a1', 'a2', 'a3'],
              [[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 3.0, 0.0], [3.0, 3.0, 0.0]])
TRUE_POS = np.array([4.0, 2.0, 1.5])
TRUE_ROT = rpy_to_rotation(0.1, -0.05, 0.7)
EPOCHS = 20
S = 1_000_000_000
SIGMA_BARO = 0.3


def flat_session(epochs: int = EPOCHS):
    """Return a burst-schedule RangeRecording of a static pose above the flat anchors."""
    d = RangeSimulator(FLAT, 0.05, seed=3).ranges(np.repeat(TRUE_POS[None], epochs, 0),
                                                  np.repeat(TRUE_ROT[None], epochs, 0))
    rows = [(S + k * S // 10, FLAT.tag_ids[i], FLAT.anchor_ids[j], d[k, i, j])
            for k in range(epochs) for i in range(FLAT.m) for j in range(FLAT.n)]
    ns = np.array([r[0] for r in rows], np.int64)
    return RangeRecording('flat', ns * 1e-9, ns, [r[1] for r in rows], [r[2] for r in rows],
                          np.array([r[3] for r in rows]), np.full(len(rows), np.nan),
                          np.arange(len(rows)))


def altitude_prior(stamps, z: float, frame: str = '') -> PriorRecording:
    """Return barometric relative-altitude priors: z known (2 sigma_baro^2), the rest unknown."""
    k = len(stamps)
    var = np.array([1e12, 1e12, 2 * SIGMA_BARO ** 2, 1e12, 1e12, 1e12])
    ns = np.asarray(stamps, np.int64)
    return PriorRecording('p', ns * 1e-9, ns, np.tile([0.0, 0.0, z], (k, 1)),
                          np.tile([0.0, 0.0, 0.0, 1.0], (k, 1)), np.tile(np.diag(var), (k, 1, 1)),
                          [frame] * k, np.arange(k))


# Every epoch starts uninformed, so each one meets the twin afresh (no continuity).
COLD = TrackerConfig(warm_start_timeout=1e-3)


def test_prior_csv_reads_diagonal_covariances_and_exact_stamps(tmp_path):
    path = tmp_path / 'P.csv'
    path.write_text('# barometers\n' + HEADER
                    + '1712345678.123456789,0,0,1.2,0,0,0,2,1e12,1e12,0.18,1e12,1e12,1e12\n'
                    + '1712345678.2,0.5,0,1.1,0,0,0,1,1e12,1e12,0.18,1e12,1e12,1e12\n')
    rec = read_prior_csv(path)
    assert len(rec) == 2 and not rec.problems
    assert rec.stamp_ns[0] == 1712345678123456789            # exact ns, not via a float
    assert np.allclose(rec.quaternion[0], [0.0, 0.0, 0.0, 1.0])   # normalised
    assert rec.covariance.shape == (2, 6, 6)
    assert np.array_equal(rec.covariance[1], np.diag([1e12, 1e12, 0.18, 1e12, 1e12, 1e12]))
    assert rec.frame_id == ['', '']
    assert rec.variance[0, 2] == 0.18 and rec.variance[0, 0] >= UNKNOWN_VARIANCE


@pytest.mark.parametrize('row, words', [
    ('1.0,0,0,1,0,0,0,1,1,1,1,1,1', '13 columns'),
    ('1.0,0,0,1,0,0,0,0,1,1,1,1,1,1', 'zero quaternion'),
    ('1.0,0,0,1,0,0,0,1,1,1,0,1,1,1', 'var_z: 0.0 is not a positive variance'),
    ('1.0,0,0,1,0,0,0,1,1,1,-1,1,1,1', 'var_z'),
    ('1.0,0,0,1,0,0,0,1,1,1,nan,1,1,1', 'var_z'),
    ('x,0,0,1,0,0,0,1,1,1,1,1,1,1', "t: 'x' is not a number"),
    ('0.5,0,0,1,0,0,0,1,1,1,1,1,1,1', 'time going backwards'),
])
def test_each_bad_prior_row_is_skipped_with_file_and_line_or_refused_in_strict(tmp_path, row,
                                                                               words):
    path = tmp_path / 'P.csv'
    path.write_text(HEADER + '0.9,0,0,1,0,0,0,1,1,1,1,1,1,1\n' + row + '\n'
                    + '2.0,0,0,1,0,0,0,1,1,1,1,1,1,1\n')
    rec = read_prior_csv(path)
    assert len(rec) == 2 and len(rec.problems) == 1
    assert str(rec.problems[0]).startswith(f'{path}:3: ') and words in str(rec.problems[0])
    with pytest.raises(RecordingError, match='strict mode'):
        read_prior_csv(path, strict=True)


def test_prior_writer_round_trips_exact_stamps_and_values(tmp_path):
    path = tmp_path / 'P.csv'
    var = [[1e12, 1e12, 0.18, 1e12, 1e12, 1e12], [0.01, 0.02, 0.03, 0.04, 0.05, 0.06]]
    write_prior_csv(path, [7 * S + 1, 8 * S], [[0.1, 0.2, 0.3], [1.0, 2.0, 3.0]],
                    [[0, 0, 0, 1.0], [0, 0, 1.0, 0]], var)
    rec = read_prior_csv(path)
    assert list(rec.stamp_ns) == [7 * S + 1, 8 * S]
    assert np.array_equal(rec.variance, var)


def test_an_altitude_prior_resolves_the_mirror_twin_of_flat_anchors_offline():
    ranges = flat_session()
    without = evaluate.run_tracker(FLAT, ranges, COLD)
    # Without a prior the ranges cannot tell z from -z: every pose is flagged ambiguous.
    assert len(without) == EPOCHS and without.ambiguous.all()
    stamps = np.unique(ranges.stamp_ns)
    # Barometers say the tracked robot is ~1.5 m above the host (the measurement 0.2 m off,
    # within 2 sigma of the difference of two 0.3 m barometers).
    ev = evaluate.run_tracker(FLAT, ranges, COLD, prior=altitude_prior(stamps, 1.7))
    assert ev.inputs['prior_accepted'] == EPOCHS and ev.inputs['prior_rejected'] == 0
    assert ev.tracker.last_priors == 'prior'
    assert ev.tracker.last_result.resolution == 'prior'
    assert len(ev) == EPOCHS and not ev.ambiguous.any()
    # Right side of the anchor plane; 0.3 m bounds the z error (CRLB of z here ~0.1 m, and the
    # prior only picks the side: it is 1e3 times weaker than the ranges in z).
    assert np.all(ev.position[:, 2] > 0.0)
    assert np.all(np.abs(ev.position - TRUE_POS).max(axis=1) < 0.3)


def test_priors_in_another_frame_or_with_a_bad_pose_are_rejected_and_counted_as_live():
    ranges = flat_session(4)
    stamps = np.unique(ranges.stamp_ns)
    prior = altitude_prior(stamps, 1.5)
    prior.frame_id[:2] = ['map', 'host']         # a map-frame prior is not a relative pose
    prior.quaternion[2] = 0.0                    # no rotation: the node's bad orientation
    prior.covariance[3] = -prior.covariance[3]   # not positive definite
    ev = evaluate.run_tracker(FLAT, ranges, COLD, prior=prior, host_frame='host')
    assert ev.inputs == {'prior_accepted': 1, 'prior_rejected': 3}
    assert ev.tracker.rejected_inputs == {'prior_wrong_frame': 1, 'prior_bad_orientation': 1,
                                          'prior_not_positive_definite': 1}
    # host_frame is the estimator's parameter: with another one, 'host' is a foreign frame.
    ev = evaluate.run_tracker(FLAT, ranges, COLD, prior=prior, host_frame='base_link')
    assert ev.tracker.rejected_inputs['prior_wrong_frame'] == 2


def test_a_prior_stamped_with_the_ranges_is_used_by_that_epoch():
    # At equal stamps priors come before ranges (as replayed), so even the first epoch has it.
    ranges = flat_session(1)
    ev = evaluate.run_tracker(FLAT, ranges, COLD, prior=altitude_prior(ranges.stamp_ns[:1], 1.5))
    assert len(ev) == 1 and not ev.ambiguous[0] and ev.position[0, 2] > 0.0


def test_evaluate_cli_takes_a_prior_csv_and_reports_rows_used_and_rejected(tmp_path, capsys):
    layout = tmp_path / 'layout.yaml'
    save_layout(FLAT, layout)
    r = flat_session()
    rpath, ppath = tmp_path / 'R.csv', tmp_path / 'P.csv'
    write_ranges_csv(rpath, r.stamp_ns, r.tag_id, r.anchor_id, r.range)
    stamps = np.unique(r.stamp_ns)
    pr = altitude_prior(stamps, 1.7)
    write_prior_csv(ppath, stamps, pr.position, pr.quaternion, pr.variance)
    with ppath.open('a') as f:
        f.write('99,0,0,1,0,0,0,1,1,1,-1,1,1,1\n')          # one bad row: skipped, counted
    params = tmp_path / 'est.yaml'
    params.write_text('estimator:\n  ros__parameters:\n    warm_start_timeout: 0.001\n')
    code = evaluate.main(['--layout', str(layout), '--ranges', str(rpath), '--prior',
                          str(ppath), '--params', str(params)])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert f'prior rows: {EPOCHS} used, 0 rejected' in out
    assert '(0 ambiguous' in out and 'bad rows skipped: 1' in out
    assert f'{ppath}:{EPOCHS + 2}: var_z' in err
    code = evaluate.main(['--layout', str(layout), '--ranges', str(rpath), '--prior',
                          str(ppath), '--strict'])
    out, err = capsys.readouterr()
    # The layout's coplanar warning, then one line for the refusal.
    assert code == 2 and err.strip().splitlines()[-1].endswith('(strict mode: file refused)')
    code = evaluate.main(['--layout', str(layout), '--ranges', str(rpath), '--params',
                          str(params)])
    out, err = capsys.readouterr()
    assert f'({EPOCHS} ambiguous' in out and 'prior rows' not in out
    assert Path(ppath).exists()
