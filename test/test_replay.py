"""Recorded data: CSV formats, offline evaluation, calibration and the replay_ranges node."""

import os
from pathlib import Path
import subprocess
import sys
import time
from typing import Optional

import numpy as np
from numpy.typing import ArrayLike
import pytest

from uwb_relpose import Layout
from uwb_relpose.core import geometry
from uwb_relpose.core.layout import LayoutError
from uwb_relpose.core.model import predict_ranges
from uwb_relpose.data.layout_io import load_layout, parameters_from_yaml, save_layout
from uwb_relpose.data.recording import (constant_truth, interpolate_truth, read_gravity_csv,
                                        read_ranges_csv, read_truth_csv, RecordingError,
                                        STANDARD_GRAVITY, TruthRecording, write_gravity_csv,
                                        write_ranges_csv, write_truth_csv)
from uwb_relpose.data.sim import gravity_up, Motion, MotionConfig, RangeSimulator
from uwb_relpose.tools import calibrate, evaluate
from uwb_relpose.tracking.calibration import LinkCalibration
from uwb_relpose.tracking.tracker import Tracker, TrackerConfig

# doc/design.md network safety, before any test imports rclpy (ros_helpers sets it too).
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'

ROOT = Path(__file__).resolve().parents[1]
LAYOUT = Layout.regular(2.5, 2.5)
SIGMA = 0.05
S = 1_000_000_000       # ns per second


# ----------------------------------------------------------------------------- helpers
def simulate(motion: MotionConfig, epochs: int, rate: float = 10.0, seed: int = 1,
             bias: Optional[ArrayLike] = None, t0: float = 0.0):
    """Return (t (K,), positions, rotations, ranges (K, m, n)): a burst schedule."""
    m = Motion(motion, seed=0)
    t = t0 + np.arange(epochs) / rate
    poses = [m.pose(tk - t0) for tk in t]
    pos = np.array([p for p, _ in poses])
    rot = np.array([r for _, r in poses])
    d = RangeSimulator(LAYOUT, SIGMA, seed=seed).ranges(pos, rot)
    if bias is not None:
        d = d + bias
    return t, pos, rot, d


def burst_rows(t, d):
    """Return the CSV rows of a burst schedule: every pair at each epoch's t, tag-major."""
    k, i, j = (a.ravel() for a in np.meshgrid(np.arange(len(t)), np.arange(LAYOUT.m),
                                              np.arange(LAYOUT.n), indexing='ij'))
    return (t[k], [LAYOUT.tag_ids[x] for x in i], [LAYOUT.anchor_ids[x] for x in j],
            d[k, i, j])


def write_session(tmp_path, t, pos, rot, d, sigma: Optional[ArrayLike] = None, name='s'):
    """Write layout.yaml, <name>_ranges.csv and <name>_truth.csv; return their paths."""
    layout = tmp_path / 'layout.yaml'
    save_layout(LAYOUT, layout)
    ranges, truth = tmp_path / f'{name}_ranges.csv', tmp_path / f'{name}_truth.csv'
    rt, tags, anchors, values = burst_rows(t, d)
    write_ranges_csv(ranges, rt, tags, anchors, values, sigma=sigma, comment='simulated')
    write_truth_csv(truth, t, pos, geometry.rotation_to_quaternion(rot))
    return layout, ranges, truth


def read_epochs(path):
    """Return the per-epoch CSV as a dict of float columns."""
    lines = Path(path).read_text().splitlines()
    cols = lines[0].split(',')
    data = np.array([[float(v) for v in line.split(',')] for line in lines[1:]]).reshape(
        -1, len(cols))
    return {c: data[:, k] for k, c in enumerate(cols)}


def run_cli(capsys, module, *argv):
    """Run a CLI main(); return (exit code, stdout, stderr)."""
    code = module.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


HELIX = MotionConfig(motion='helix', radius=4.0)


# ----------------------------------------------------------------------------- evaluation
def test_csv_round_trip_evaluation_equals_a_direct_tracker_and_meets_the_crlb(tmp_path, capsys):
    t, pos, rot, d = simulate(HELIX, 200)
    layout, ranges, truth = write_session(tmp_path, t, pos, rot, d, sigma=SIGMA)
    out = tmp_path / 'epochs.csv'
    code, text, err = run_cli(capsys, evaluate, '--layout', layout, '--ranges', ranges,
                              '--truth', truth, '--out', out)
    assert code == 0, err
    assert 'NEES' in text and 'RMSE' in text and 'rejected ranges: none' in text

    # The same stream fed straight into a Tracker, the way the node feeds it (with the layout
    # as read from its file: layout_yaml rounds positions to the micrometre).
    tracker = Tracker(load_layout(layout), TrackerConfig())
    direct = []
    for k, tk in enumerate(t):
        ns = int(round(tk * S))
        for i, tag in enumerate(LAYOUT.tag_ids):
            for j, anchor in enumerate(LAYOUT.anchor_ids):
                assert tracker.add_range(f'{tag}:{anchor}', float(d[k, i, j]), SIGMA ** 2,
                                         0.0, 100.0, ns, None) is None     # offline
                if tracker.complete():
                    o = tracker.solve()
                    if o.publish:
                        direct.append(o)
    ep = read_epochs(out)
    assert len(direct) == len(ep['t']) == 200
    assert np.array_equal(np.round(ep['t'] * S).astype(np.int64), [o.stamp for o in direct])
    # The CSV holds repr() floats, so the tracker sees bit-identical inputs; the per-epoch file
    # prints 9 significant digits, which bounds the comparison.
    want_pos = np.array([o.result.position for o in direct])
    want_q = np.array([o.result.quaternion for o in direct])
    assert np.allclose(np.stack([ep['x'], ep['y'], ep['z']], 1), want_pos, rtol=1e-8,
                       atol=1e-9)
    assert np.allclose(np.stack([ep[c] for c in ('qx', 'qy', 'qz', 'qw')], 1), want_q,
                       atol=1e-8)
    # And at full precision through the library call the CLI makes.
    ev = evaluate.run_tracker(load_layout(layout), read_ranges_csv(ranges))
    assert np.allclose(ev.position, want_pos, rtol=0.0, atol=1e-9)
    assert np.allclose(ev.rotation, [o.result.rotation for o in direct], rtol=0.0, atol=1e-9)

    # Consistency with the CRLB at 4 m (the ML estimator is efficient there; at 10 m with
    # these 2.5 m simplices the rotation error is visibly non-Gaussian: NEES 7-9).
    # 200 independent epochs: the RMSE / CRLB ratio has a sampling std of ~4 % (an MSE of ~2
    # dominant axes), so [0.8, 1.2] is ~5 sigma; the mean NEES of chi-square(6) draws has
    # std sqrt(12 / 200) = 0.24, so 6 +- 1.2 is 5 sigma; the fraction inside the 95 % bound
    # has std 1.5 %, so >= 0.89 is 4 sigma. The seeds are fixed: the test is deterministic.
    # The simulated links are unbiased: no bias consider term (the default assumes 0.12 m).
    ev = evaluate.run_tracker(load_layout(layout), read_ranges_csv(ranges),
                              TrackerConfig(link_bias_sigma=0.0))
    stats = evaluate.statistics(ev, evaluate.score(ev, read_truth_csv(truth)))
    assert stats['scored'] == 200
    assert 0.8 < stats['pos_rmse'] / stats['crlb_pos_rms_scored'] < 1.2
    assert 0.8 < stats['rot_rmse'] / stats['crlb_rot_rms_scored'] < 1.2
    assert abs(stats['nees_mean'] - 6.0) < 1.2
    assert stats['nees_within'] >= 0.89
    assert np.allclose(ep['err_pos'], evaluate.score(ev, read_truth_csv(truth)).err_pos,
                       rtol=1e-8)


def test_poses_outside_the_truth_span_are_not_scored(tmp_path):
    t, pos, rot, d = simulate(HELIX, 30)
    layout, ranges, truth = write_session(tmp_path, t, pos, rot, d)
    write_truth_csv(truth, t[10:20], pos[10:20], geometry.rotation_to_quaternion(rot[10:20]))
    ev = evaluate.run_tracker(LAYOUT, read_ranges_csv(ranges))
    sc = evaluate.score(ev, read_truth_csv(truth))
    # Integer-ns comparison: the poses stamped exactly at the first and last truth rows count.
    assert sc.scored.sum() == 10
    assert np.all(np.isnan(sc.err_pos[~sc.scored])) and np.all(np.isnan(sc.nees[~sc.scored]))


def test_truth_interpolation_is_linear_in_position_and_geodesic_in_rotation():
    t = np.array([0.0, 1.0, 2.5])
    v, w = np.array([1.0, -2.0, 0.5]), np.array([0.3, -0.1, 0.8])
    r0 = geometry.so3_exp(np.array([0.2, 0.4, -1.0]))
    pos = np.array([3.0, 1.0, 0.0]) + t[:, None] * v
    rot = geometry.so3_exp(t[:, None] * w) @ r0
    truth = read_truth_like(t, pos, rot)
    q = np.array([0.0, 0.25, 1.0, 1.7, 2.5, -0.1, 2.6])
    p_i, r_i, valid = interpolate_truth(q, truth)
    assert valid.tolist() == [True] * 5 + [False] * 2
    # Constant velocity and constant angular rate: interpolation is exact (to rounding).
    assert np.allclose(p_i[:5], np.array([3.0, 1.0, 0.0]) + q[:5, None] * v, atol=1e-12)
    want = geometry.so3_exp(q[:5, None] * w) @ r0
    assert np.all(geometry.rotation_error(want, r_i[:5]) < 1e-12)
    assert np.all(np.isnan(p_i[5:]))
    # Integer nanoseconds select the same rows exactly.
    _, _, valid_ns = interpolate_truth(np.round(q * S).astype(np.int64), truth)
    assert valid_ns.tolist() == valid.tolist()
    # A static surveyed pose holds at every time.
    static = constant_truth([1.0, 2.0, 3.0], [0.0, 0.0, 0.0, 2.0])
    p_s, r_s, v_s = interpolate_truth(np.array([-1e9, 0.0, 1e9]), static)
    assert v_s.all() and np.allclose(p_s, [1.0, 2.0, 3.0]) and np.allclose(r_s, np.eye(3))


def read_truth_like(t, pos, rot):
    """Return a TruthRecording of arrays (without a file)."""
    return TruthRecording('mem', t, np.round(t * S).astype(np.int64), pos,
                          geometry.rotation_to_quaternion(rot), np.arange(len(t)))


def test_timer_mode_solves_at_the_rate_with_fresh_ranges(tmp_path):
    t, pos, rot, d = simulate(HELIX, 30)
    _, ranges, _ = write_session(tmp_path, t, pos, rot, d)
    rec = read_ranges_csv(ranges)
    ev = evaluate.run_tracker(LAYOUT, rec, epoch_mode='timer', rate=10.0)
    # A tick at a burst's stamp comes before that burst, so each tick solves the previous
    # burst: 29 ticks inside the file plus the ones after its end while the last is fresh.
    stamps = set(np.round(t * S).astype(np.int64).tolist())
    assert set(ev.stamp_ns.tolist()) <= stamps
    assert len(set(ev.stamp_ns.tolist())) == 30
    ev2 = evaluate.run_tracker(LAYOUT, rec, epoch_mode='timer', rate=5.0)
    assert 14 <= len(ev2) <= 19


def test_gravity_rows_reach_the_tracker_low_passed_as_the_node_does(tmp_path, capsys):
    t, pos, rot, d = simulate(HELIX, 30)
    layout, ranges, truth = write_session(tmp_path, t, pos, rot, d)
    imu = tmp_path / 'G.csv'
    ups = [gravity_up(r, 0.0, None) for r in rot]
    write_gravity_csv(imu, np.repeat(t, 2), ['host', 'tracked'] * len(t),
                      np.array(ups).reshape(-1, 3))
    rec, grav = read_ranges_csv(ranges), read_gravity_csv(imu)
    plain = evaluate.run_tracker(LAYOUT, rec)
    with_g = evaluate.run_tracker(LAYOUT, rec, gravity=grav, imu_lowpass=1.0)
    assert with_g.tracker.last_priors == 'gravity' and plain.tracker.last_priors == 'none'
    # Gain 1: no low-pass, the tracker holds the last row's direction exactly.
    stamp, up = with_g.tracker.gravity['tracked']
    assert stamp == int(round(t[-1] * S)) and np.allclose(up, ups[-1][1], atol=1e-15)
    # Gravity observes roll and pitch (gravity_sigma 0.03 rad vs ~0.06 rad from the ranges at
    # 4 m), yaw stays range-only: sqrt(trace) of the rotation bound drops from 0.087 to 0.044.
    assert evaluate.statistics(with_g)['crlb_rot_rms'] < 0.6 * \
        evaluate.statistics(plain)['crlb_rot_rms']
    code, text, err = run_cli(capsys, evaluate, '--layout', layout, '--ranges', ranges,
                              '--truth', truth, '--imu', imu)
    assert code == 0, err
    assert '60 gravity rows' in text


def test_estimator_params_file_maps_onto_the_tracker_config(tmp_path, capsys):
    params = tmp_path / 'estimator.yaml'
    params.write_text('estimator:\n  ros__parameters:\n    range_sigma: 1\n    dof: 6\n'
                      '    loss: huber\n    epoch_mode: all_pairs\n    host_frame: host\n')
    cfg = evaluate.config_from_parameters(parameters_from_yaml(params))
    assert cfg.range_sigma == 1.0 and isinstance(cfg.range_sigma, float)
    assert cfg.loss == 'huber' and cfg.dof == 6
    bad = tmp_path / 'bad.yaml'
    bad.write_text('estimator:\n  ros__parameters:\n    dof: 5\n')
    t, pos, rot, d = simulate(HELIX, 3)
    layout, ranges, _ = write_session(tmp_path, t, pos, rot, d)
    code, _, err = run_cli(capsys, evaluate, '--layout', layout, '--ranges', ranges,
                           '--params', bad)
    assert code == 2 and 'dof' in err and err.count('\n') == 1


def test_plot_needs_matplotlib_and_says_so_in_one_line(tmp_path, capsys, monkeypatch):
    t, pos, rot, d = simulate(HELIX, 20)
    layout, ranges, truth = write_session(tmp_path, t, pos, rot, d)
    png = tmp_path / 'errors.png'
    monkeypatch.setattr(evaluate, 'have_matplotlib', lambda: False)
    code, _, err = run_cli(capsys, evaluate, '--layout', layout, '--ranges', ranges,
                           '--truth', truth, '--plot', png)
    assert code == 2 and 'matplotlib' in err and err.count('\n') == 1 and not png.exists()
    monkeypatch.undo()
    if evaluate.have_matplotlib():
        code, _, err = run_cli(capsys, evaluate, '--layout', layout, '--ranges', ranges,
                               '--truth', truth, '--plot', png)
        assert code == 0 and png.stat().st_size > 1000


# ----------------------------------------------------------------------------- calibration
BIAS = np.zeros((3, 4))
BIAS[0, 1], BIAS[1, 3], BIAS[2, 0] = 0.2, -0.2, 0.2


@pytest.mark.parametrize('source', ['pose', 'truth'])
def test_calibration_recovers_injected_biases_and_round_trips(tmp_path, capsys, source):
    epochs = 200
    if source == 'pose':
        motion = MotionConfig(motion='static', position=(6.0, 2.0, 1.0), rpy=(0.1, 0.0, 0.5))
    else:
        motion = HELIX
    t, pos, rot, d = simulate(motion, epochs, seed=7, bias=BIAS)
    layout, ranges, truth = write_session(tmp_path, t, pos, rot, d)
    out = tmp_path / 'cal.yaml'
    where = (['--pose', *pos[0], *geometry.rotation_to_quaternion(rot[0])]
             if source == 'pose' else ['--truth', truth])
    code, text, err = run_cli(capsys, calibrate, '--layout', layout, '--ranges', ranges,
                              *where, '--out', out)
    assert code == 0, err
    assert 't0:a1' in text and 'std err' in text
    cal = LinkCalibration.from_parameters(LAYOUT, parameters_from_yaml(out))
    # The bias is a sample median: standard error SIGMA sqrt(pi / (2 N)). 4 of them per link:
    # a false failure over 12 links has probability ~1e-3.
    stderr = SIGMA * np.sqrt(np.pi / (2 * epochs))
    assert np.all(np.abs(cal.bias - BIAS) < 4 * stderr), cal.bias - BIAS
    # sigma = 1.4826 MAD of 200 draws has a relative std of 1.1664 / sqrt(200) = 8.2% (the
    # MAD's efficiency is 37% of the std's): 4 of them.
    assert np.all(np.abs(cal.sigma / SIGMA - 1.0) < 0.33)
    # The file holds what the estimate was (to the micrometre it is rounded to).
    direct, _ = calibrate.calibrate(LAYOUT, read_ranges_csv(ranges),
                                    constant_truth(pos[0], geometry.rotation_to_quaternion(
                                        rot[0])) if source == 'pose' else
                                    read_truth_csv(truth))
    assert np.allclose(cal.bias, direct.bias, atol=1e-6)
    assert np.allclose(cal.sigma, direct.sigma, atol=1e-6)
    # Another layout's file is refused, by the library and by evaluate (one line, exit 2).
    other = Layout.regular(3.0, 2.5)
    with pytest.raises(LayoutError, match='another layout'):
        LinkCalibration.from_parameters(other, parameters_from_yaml(out))
    other_path = tmp_path / 'other.yaml'
    save_layout(other, other_path)
    code, _, err = run_cli(capsys, evaluate, '--layout', other_path, '--ranges', ranges,
                           '--calibration', out)
    assert code == 2 and 'another layout' in err and err.count('\n') == 1
    # With the calibration the biased session is estimated accurately and consistently again.
    # (Without it the adaptive sigma widens the covariance to cover the biases, so the NEES
    # alone does not show the difference; the error and the bound's size do.)
    ev_raw = evaluate.run_tracker(LAYOUT, read_ranges_csv(ranges))
    ev_cal = evaluate.run_tracker(LAYOUT, read_ranges_csv(ranges), calibration=cal)
    tr = constant_truth(pos[0], geometry.rotation_to_quaternion(rot[0])) \
        if source == 'pose' else read_truth_csv(truth)
    raw = evaluate.statistics(ev_raw, evaluate.score(ev_raw, tr))
    fixed = evaluate.statistics(ev_cal, evaluate.score(ev_cal, tr))
    # The mean of N chi-square(6) draws has a standard error of sqrt(12 / N) (0.245 for the
    # ~200 epochs here): a band of 4 of them about 6. Measured 6.49 (static) and 6.38 (helix).
    assert abs(fixed['nees_mean'] - 6.0) < 4.0 * np.sqrt(12.0 / fixed['scored'])
    assert fixed['pos_rmse'] < 0.6 * raw['pos_rmse']
    assert fixed['crlb_pos_rms'] < 0.6 * raw['crlb_pos_rms']


def test_calibration_describes_the_gaussian_part_of_links_with_nlos_excesses():
    # Links of 0.09 m noise with 3% one-sided excesses of mean 0.6 m (non-line-of-sight):
    # the std of such errors is about 0.17 m and their mean 2 cm high. The estimator's robust
    # loss down-weights the excesses, so the calibration must give the Gaussian part.
    from uwb_relpose.tracking.calibration import estimate_calibration
    rng = np.random.default_rng(3)
    n, sigma = 2000, 0.09
    pos = np.tile([6.0, 2.0, 1.0], (n, 1))
    rot = np.tile(np.eye(3), (n, 1, 1))
    true = predict_ranges(LAYOUT.tags, LAYOUT.anchors, pos, rot)
    excess = (rng.random(true.shape) < 0.03) * rng.exponential(0.6, true.shape)
    ranges = true + BIAS + sigma * rng.standard_normal(true.shape) + excess
    cal = estimate_calibration(LAYOUT, ranges, pos, rot)
    # The excesses shift the median by about 0.03 / (2 x 0.40) sigma = 3 mm (0.40: the
    # normal density at 0); its standard error sigma sqrt(pi / 2N) is 2.5 mm. 4 of them plus
    # the shift bound each link; the mean would be 18 mm high.
    assert np.all(np.abs(cal.bias - BIAS) < 0.004 + 4 * sigma * np.sqrt(np.pi / (2 * n)))
    # MAD-based sigma: relative standard error 1.1664 / sqrt(N) = 2.6% (4 of them 10%), and
    # the excesses widen it by a few percent; the sample std would read about 0.17 m (+90%).
    assert np.all(np.abs(cal.sigma / sigma - 1.0) < 0.15), cal.sigma
    assert np.allclose(cal.bias_stderr, cal.sigma * np.sqrt(np.pi / (2 * n)))


def test_a_layout_file_is_not_taken_for_a_calibration(tmp_path, capsys):
    t, pos, rot, d = simulate(HELIX, 3)
    layout, ranges, _ = write_session(tmp_path, t, pos, rot, d)
    code, _, err = run_cli(capsys, evaluate, '--layout', layout, '--ranges', ranges,
                           '--calibration', layout)
    assert code == 2 and 'not a calibration file' in err and err.count('\n') == 1


# ----------------------------------------------------------------------------- bad input
RANGES_OK = 't,tag_id,anchor_id,range,sigma\n# a comment\n0.0,t0,a0,10.0,\n\n0.1,t0,a1,10.5,0.1\n'


@pytest.mark.parametrize('row, message', [
    ('0.2,t0,a0', '3 columns'),
    ('0.2,t0,a0,10.0,0.05,7', '6 columns'),
    ('0.2,t0,a0,ten,', "range: 'ten' is not a number"),
    ('zero,t0,a0,10.0,', "t: 'zero' is not a number"),
    ('nan,t0,a0,10.0,', 'not a finite time'),
    ('0.2,t0,a0,10.0,x', "sigma: 'x' is not a number"),
    ('0.2,t0,a0,10.0,-0.1', 'sigma'),
    ('0.2,t9,a0,10.0,', "unknown id 't9'"),
    ('0.2,t0,a7,10.0,', "unknown id 'a7'"),
    ('0.2,t0:x,a0,10.0,', 'not a valid id'),
    ('0.05,t0,a2,10.0,', 'time going backwards'),
])
def test_each_bad_ranges_row_is_skipped_with_file_and_line_or_refused_in_strict(
        tmp_path, row, message):
    path = tmp_path / 'R.csv'
    path.write_text(RANGES_OK + row + '\n0.3,t1,a0,11.0,\n')
    rec = read_ranges_csv(path, LAYOUT.tag_ids, LAYOUT.anchor_ids)
    assert len(rec) == 3 and rec.line.tolist() == [3, 5, 7]
    assert len(rec.problems) == 1
    text = str(rec.problems[0])
    assert text.startswith(f'{path}:6: ') and message in text and 'skipped' in text
    with pytest.raises(RecordingError, match=f'R.csv:6: .*{message[:8]}'):
        read_ranges_csv(path, LAYOUT.tag_ids, LAYOUT.anchor_ids, strict=True)


def test_range_rows_keep_nan_for_the_estimator_to_reject_and_blank_sigma_means_default(
        tmp_path):
    path = tmp_path / 'R.csv'
    path.write_text(RANGES_OK + '0.2,t0,a2,nan,\n0.2,t0,a3,10.0,0\n')
    rec = read_ranges_csv(path)
    assert np.isnan(rec.range[2]) and not rec.problems
    assert rec.variance().tolist() == [0.0, pytest.approx(0.01), 0.0, 0.0]
    ev = evaluate.run_tracker(LAYOUT, rec)
    assert ev.tracker.buffer.rejected['nan_range'] == 1


@pytest.mark.parametrize('reader, header, row, message', [
    (read_truth_csv, 't,x,y,z,qx,qy,qz,qw', '0.2,1,2,3,0,0,0', '7 columns'),
    (read_truth_csv, 't,x,y,z,qx,qy,qz,qw', '0.2,1,2,3,0,0,0,0', 'zero quaternion'),
    (read_truth_csv, 't,x,y,z,qx,qy,qz,qw', '0.2,1,y,3,0,0,0,1', "y: 'y' is not a number"),
    (read_truth_csv, 't,x,y,z,qx,qy,qz,qw', '0.1,1,2,3,0,0,0,1', 'time going backwards'),
    (read_gravity_csv, 't,frame,gx,gy,gz', '0.2,base,0,0,1', "frame: 'base'"),
    (read_gravity_csv, 't,frame,gx,gy,gz', '0.2,host,0,0', '4 columns'),
    (read_gravity_csv, 't,frame,gx,gy,gz', '0.2,host,0,0,0', 'zero vector'),
    (read_gravity_csv, 't,frame,gx,gy,gz', '0.05,host,0,0,1', 'time going backwards'),
])
def test_each_bad_truth_or_gravity_row_is_skipped_with_file_and_line(tmp_path, reader,
                                                                     header, row, message):
    ok = {'t,x,y,z,qx,qy,qz,qw': ['0.0,1,2,3,0,0,0,1', '0.1,1,2,3,0,0,0,1'],
          't,frame,gx,gy,gz': ['0.0,host,0,0,1', '0.1,tracked,0.1,0,1']}[header]
    path = tmp_path / 'T.csv'
    path.write_text('\n'.join([header] + ok + [row]) + '\n')
    rec = reader(path)
    assert len(rec) == 2 and len(rec.problems) == 1
    assert str(rec.problems[0]).startswith(f'{path}:4: ') and message in str(rec.problems[0])
    with pytest.raises(RecordingError, match=r'T\.csv:4: '):
        reader(path, strict=True)


@pytest.mark.parametrize('text, message', [
    ('', ':1: empty file'),
    ('# only a comment\n\n', ':1: empty file'),
    ('0.0,t0,a0,10.0\n', ':1: missing header'),
    ('time,tag,anchor,range\n0.0,t0,a0,10.0\n', ":1: wrong header 'time,tag,anchor,range'"),
    ('# recorded\nt,tag_id,anchor_id,range\n', 'no data row'),
    ('t,tag_id,anchor_id,range\n0.0,t0,a0\n', 'no valid row'),
])
def test_a_file_without_header_or_valid_rows_is_refused_in_one_line(tmp_path, capsys,
                                                                    text, message):
    path = tmp_path / 'R.csv'
    path.write_text(text)
    with pytest.raises(RecordingError, match=message) as exc:
        read_ranges_csv(path)
    assert '\n' not in str(exc.value) and 'R.csv' in str(exc.value)
    layout = tmp_path / 'layout.yaml'
    save_layout(LAYOUT, layout)
    code, _, err = run_cli(capsys, evaluate, '--layout', layout, '--ranges', path)
    assert code == 2 and message in err and err.count('\n') == 1


def test_cli_warns_about_bad_rows_and_strict_refuses_them(tmp_path, capsys):
    t, pos, rot, d = simulate(HELIX, 10)
    layout, ranges, truth = write_session(tmp_path, t, pos, rot, d)
    lines = ranges.read_text().splitlines()
    lines.insert(5, '0.0,t0,a0,abc')                       # becomes line 6 of the file
    ranges.write_text('\n'.join(lines) + '\n')
    code, text, err = run_cli(capsys, evaluate, '--layout', layout, '--ranges', ranges,
                              '--truth', truth)
    assert code == 0
    assert f"warning: {ranges}:6: range: 'abc' is not a number; row skipped" in err
    assert 'bad rows skipped: 1' in text
    code, _, err = run_cli(capsys, evaluate, '--layout', layout, '--ranges', ranges,
                           '--strict')
    assert code == 2 and f'{ranges}:6:' in err and err.count('\n') == 1


def test_writers_round_trip_exact_stamps_and_values(tmp_path):
    path = tmp_path / 'R.csv'
    stamps = [1_712_345_678_123_456_789, 1_712_345_678_223_456_789]
    write_ranges_csv(path, stamps, ['t0', 't1'], ['a0', 'a3'], [10.123456789012345, 0.1],
                     sigma=[np.nan, 0.07])
    rec = read_ranges_csv(path)
    assert rec.stamp_ns.tolist() == stamps                 # to the nanosecond
    assert rec.range.tolist() == [10.123456789012345, 0.1]
    assert np.isnan(rec.sigma[0]) and rec.sigma[1] == 0.07
    g = tmp_path / 'G.csv'
    write_gravity_csv(g, [0.0, 0.5], ['host', 'tracked'], [[0.0, 0.0, 9.8], [0.1, 0.0, 1.0]])
    grav = read_gravity_csv(g)
    assert np.allclose(np.linalg.norm(grav.up, axis=1), 1.0) and grav.frame == ['host',
                                                                                'tracked']


# ----------------------------------------------------------------------------- replay node


def make_replay(ros, **params):
    from rclpy.parameter import Parameter
    from uwb_relpose.ros.replay_ranges_node import ReplayRangesNode
    over = [Parameter(k, value=str(v) if isinstance(v, Path) else v) for k, v in params.items()]
    return ros.add(ReplayRangesNode(context=ros.context, parameter_overrides=over))


def test_replay_into_the_estimator_node_gives_the_offline_poses(tmp_path, ros):
    from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Imu
    from uwb_relpose.ros import node_common as nc
    from uwb_relpose.ros.estimator_node import EstimatorNode
    from uwb_relpose.data.sim import rpy_to_rotation

    # DDS does not order the IMU topics against uwb/ranges, so which gravity sample is the
    # latest at a solve depends on arrival order (a loaded machine once gave 3.7 mm). Made
    # order-free: the tracked robot drives the helix with a fixed tilt (yaw only changes), so
    # each robot's noise-free up vector is the same in every sample and any arrival order
    # leaves the same gravity state; the node holds it before the first range (sent below,
    # waited for by state), and imu_timeout covers the whole session on both sides, so no
    # sample is ever too old.
    t, pos, rot, _ = simulate(MotionConfig(motion='helix', radius=4.0, tilt_amplitude=0.0), 40,
                              t0=100.0)
    rot = rot @ rpy_to_rotation(0.15, -0.1, 0.0)
    d = RangeSimulator(LAYOUT, SIGMA, seed=1).ranges(pos, rot)
    _, ranges, truth = write_session(tmp_path, t, pos, rot, d)
    ups = np.array([gravity_up(r, 0.0, None) for r in rot])      # (epoch, host/tracked, 3)
    assert np.allclose(ups, ups[0], atol=1e-12)                  # the same every epoch
    assert ups[0, 1] @ ups[0, 0] < np.cos(0.1)                   # and the tracked one tilted
    imu = tmp_path / 'gravity.csv'
    write_gravity_csv(imu, np.repeat(t - 0.05, 2), ['host', 'tracked'] * len(t),
                      ups.reshape(-1, 3))
    offline = evaluate.run_tracker(LAYOUT, read_ranges_csv(ranges),
                                   TrackerConfig(imu_timeout=60.0),
                                   gravity=read_gravity_csv(imu))
    assert offline.tracker.last_priors == 'gravity'
    over = [Parameter(k, value=v) for k, v in LAYOUT.to_parameters().items()]
    over.append(Parameter('imu_timeout', value=60.0))
    est = ros.add(EstimatorNode(context=ros.context, parameter_overrides=over))
    rec = ros.add(Node('pose_recorder', context=ros.context))
    poses, truths = [], []
    rec.create_subscription(PoseWithCovarianceStamped, 'uwb/pose', poses.append, 100)
    rec.create_subscription(PoseStamped, 'uwb/ground_truth', truths.append, 100)
    imu_pubs = {robot: rec.create_publisher(Imu, f'{robot}/imu', qos_profile_sensor_data)
                for robot in ('host', 'tracked')}
    assert ros.spin_until(lambda: all(p.get_subscription_count() for p in imu_pubs.values()),
                          10.0)
    seeds = {}
    for robot, up in zip(('host', 'tracked'), ups[0]):
        seeds[robot] = msg = Imu()
        nc.from_seconds(msg.header.stamp, t[0] - 0.05)
        (msg.linear_acceleration.x, msg.linear_acceleration.y,
         msg.linear_acceleration.z) = (float(v) for v in STANDARD_GRAVITY * up)   # as the file
        msg.orientation_covariance[0] = -1.0                  # no orientation: use the force
    for _ in range(100):                      # best effort: send again until both arrived
        for robot, pub in imu_pubs.items():
            pub.publish(seeds[robot])
        if ros.spin_until(lambda: {'host', 'tracked'} <= set(est.tracker.gravity), 0.1):
            break
    assert {'host', 'tracked'} <= set(est.tracker.gravity), 'seed gravity not received'
    replay = make_replay(ros, ranges_file=ranges, truth_file=truth, imu_file=imu,
                         restamp=False, rate_scale=1.0, wait_for_subscribers=1,
                         start_delay=0.5)
    assert ros.spin_until(lambda: replay.played, 15.0), 'replay did not finish'
    assert ros.spin_until(lambda: len(poses) >= len(offline) and len(truths) == len(t), 3.0)
    assert est.tracker.last_priors == 'gravity'
    want = {int(s): k for k, s in enumerate(offline.stamp_ns)}
    got = {nc.to_nanoseconds(m.header.stamp): m for m in poses}
    # Best-effort ranges could in principle drop a message; here nothing is lost, and every
    # pose carries the stamp (restamp false: the file's own ns) of its offline twin.
    assert set(got) == set(want)
    for ns, msg in got.items():
        k = want[ns]
        p, r = nc.pose_arrays(msg.pose.pose)
        # Range.range is float32: each range is rounded by up to 2^-24 * 8 m ~ 5e-7 m, which
        # moves the fit by ~(CRLB / sigma) * 5e-7 ~ 1e-6 m or rad at 4 m; the solver stops
        # once a step is below 1e-4 CRLB standard deviations (~3e-6 m here). 1e-5 bounds both
        # and is 1e-3 of the pose's own uncertainty; a solve without the gravity prior
        # differs by 1.4 mm and 2.5 mrad or more at every epoch (measured).
        assert np.allclose(p, offline.position[k], atol=1e-5)
        assert geometry.rotation_error(offline.rotation[k], r) < 1e-5
        cov = np.array(msg.pose.covariance).reshape(6, 6)
        assert np.allclose(cov, offline.covariance[k], rtol=1e-3, atol=1e-9)
    assert truths[0].header.frame_id == 'host'
    assert nc.to_nanoseconds(truths[0].header.stamp) == 100 * S


def test_replay_publishes_ranges_and_gravity_restamped_at_the_file_pace(tmp_path, ros):
    from rclpy.node import Node
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Imu, Range
    from uwb_relpose.ros import node_common as nc

    ranges, imu = tmp_path / 'R.csv', tmp_path / 'G.csv'
    ranges.write_text('t,tag_id,anchor_id,range,sigma\n50.0,t0,a0,10.0,0.1\n'
                      '50.2,t0,a1,11.0,\n50.3,t9,a1,11.0,\n')
    write_gravity_csv(imu, [50.1, 50.1], ['host', 'tracked'], [[0.0, 0.0, 2.0], [0.0, 1.0, 1.0]])
    rec = ros.add(Node('recorder', context=ros.context))
    got, imus = [], {'host': [], 'tracked': []}
    rec.create_subscription(Range, 'uwb/ranges', got.append, qos_profile_sensor_data)
    for frame, out in imus.items():
        rec.create_subscription(Imu, f'{frame}/imu', out.append, qos_profile_sensor_data)
    replay = make_replay(ros, ranges_file=ranges, imu_file=imu, max_range=50.0,
                         wait_for_subscribers=1, start_delay=0.5, tracked_frame='robot2')
    assert ros.spin_until(lambda: replay.played, 10.0)
    assert ros.spin_until(lambda: len(got) == 3 and all(imus.values()), 2.0)
    assert [m.header.frame_id for m in got] == ['t0:a0', 't0:a1', 't9:a1']   # no layout given
    assert got[0].variance == pytest.approx(0.01) and got[1].variance == 0.0
    assert got[0].min_range == 0.0 and got[0].max_range == 50.0 and got[0].radiation_type == 0
    stamps = [nc.to_nanoseconds(m.header.stamp) for m in got]
    # restamp: start + (t - t0) exactly (rate_scale 1), and the start is the node's now.
    assert [s - stamps[0] for s in stamps] == [0, 200_000_000, 300_000_000]
    now = replay.get_clock().now().nanoseconds
    assert 0 < now - stamps[0] < 5 * S
    host, tracked = imus['host'][0], imus['tracked'][0]
    assert nc.to_nanoseconds(host.header.stamp) - stamps[0] == 100_000_000
    assert host.header.frame_id == 'host' and tracked.header.frame_id == 'robot2'
    a = tracked.linear_acceleration
    up = np.array([0.0, 1.0, 1.0]) / np.sqrt(2.0)
    assert np.allclose([a.x, a.y, a.z], STANDARD_GRAVITY * up)
    assert host.linear_acceleration.z == pytest.approx(STANDARD_GRAVITY)
    assert host.orientation_covariance[0] == -1.0
    assert host.angular_velocity_covariance[0] == -1.0


def test_replay_loops_with_increasing_stamps(tmp_path, ros):
    from rclpy.node import Node
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Range
    from uwb_relpose.ros import node_common as nc

    ranges = tmp_path / 'R.csv'
    ranges.write_text('t,tag_id,anchor_id,range\n0.0,t0,a0,10.0\n0.1,t0,a0,10.1\n')
    rec = ros.add(Node('recorder', context=ros.context))
    got = []
    rec.create_subscription(Range, 'uwb/ranges', got.append, qos_profile_sensor_data)
    replay = make_replay(ros, ranges_file=ranges, loop=True, rate_scale=5.0,
                         wait_for_subscribers=1, start_delay=0.3)
    assert ros.spin_until(lambda: len(got) >= 6, 5.0)
    assert replay.loops >= 2 and not replay.played
    stamps = [nc.to_nanoseconds(m.header.stamp) for m in got]
    assert all(b > a for a, b in zip(stamps, stamps[1:]))


def test_replay_node_refuses_a_bad_file_at_startup_in_one_line(tmp_path, ros):
    from uwb_relpose.ros import node_common as nc
    path = tmp_path / 'R.csv'
    path.write_text('0.0,t0,a0,10.0\n')
    with pytest.raises(nc.StartupError, match='R.csv:1: missing header'):
        make_replay(ros, ranges_file=path)
    path.write_text('t,tag_id,anchor_id,range\n0.0,t0,a0,10.0\n0.1,t0,a0\n')
    with pytest.raises(nc.StartupError, match='R.csv:3: '):
        make_replay(ros, ranges_file=path, strict=True)
    with pytest.raises(nc.StartupError, match='ranges_file: not set'):
        make_replay(ros)


def test_replay_executable_exits_0_at_the_end_of_file_and_2_on_a_bad_file(tmp_path, ros):
    from ros_helpers import DOMAIN_ID
    ranges = tmp_path / 'R.csv'
    ranges.write_text('t,tag_id,anchor_id,range\n0.0,t0,a0,10.0\n0.2,t0,a0,10.1\n')
    env = dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN_ID + 5),
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get('PYTHONPATH', '')]))
    cmd = [sys.executable, '-m', 'uwb_relpose.ros.replay_ranges_node', '--ros-args', '-p']
    t0 = time.monotonic()
    out = subprocess.run(cmd + [f'ranges_file:={ranges}'], env=env, capture_output=True,
                         text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    assert 'end of file: 2 ranges' in out.stderr + out.stdout
    assert time.monotonic() - t0 < 30
    bad = tmp_path / 'bad.csv'
    bad.write_text('')
    out = subprocess.run(cmd + [f'ranges_file:={bad}'], env=env, capture_output=True,
                         text=True, timeout=30)
    assert out.returncode == 2
    assert out.stderr.strip().count('\n') == 0 and 'bad.csv:1: empty file' in out.stderr


def test_a_calibration_file_with_a_non_number_is_refused_in_one_line(tmp_path):
    from uwb_relpose.tracking.calibration import load_calibration_file
    bad = tmp_path / 'cal.yaml'
    bad.write_text("/**:\n  ros__parameters:\n    link_ids: ['t0:a0']\n"
                   '    link_biases: [abc]\n    link_sigmas: [0.1]\n')
    with pytest.raises(LayoutError, match='not numbers') as err:
        load_calibration_file(LAYOUT, bad)
    assert '\n' not in str(err.value)


def test_replay_publishes_the_prior_file_on_uwb_prior_in_the_host_frame(tmp_path, ros):
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.node import Node
    from uwb_relpose.ros import node_common as nc

    ranges, prior = tmp_path / 'R.csv', tmp_path / 'P.csv'
    ranges.write_text('t,tag_id,anchor_id,range\n20.0,t0,a0,10.0\n20.1,t0,a1,10.0\n')
    prior.write_text('t,x,y,z,qx,qy,qz,qw,var_x,var_y,var_z,var_rx,var_ry,var_rz\n'
                     '20.000000001,0,0,1.5,0,0,0,2,1e12,1e12,0.18,1e12,1e12,1e12\n'
                     '20.05,0,0,1.4,0,0,0,1,1e12,1e12,0.18,1e12,1e12,1e12\n'
                     '20.07,0,0,1.4,0,0,0,1,1e12,1e12,-1,1e12,1e12,1e12\n')   # bad: skipped
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Range
    rec = ros.add(Node('recorder', context=ros.context))
    got, ranges_got = [], []
    rec.create_subscription(PoseWithCovarianceStamped, 'uwb/prior', got.append, 10)
    rec.create_subscription(Range, 'uwb/ranges', ranges_got.append, qos_profile_sensor_data)
    # wait_for_subscribers counts uwb/ranges; start_delay gives the prior subscription the
    # same time to match as the replay tests above give host/imu.
    replay = make_replay(ros, ranges_file=ranges, prior_file=prior, restamp=False,
                         host_frame='deck', wait_for_subscribers=1, start_delay=0.5)
    assert replay.pub_prior.topic_name == '/uwb/prior'
    assert ros.spin_until(lambda: replay.played, 10.0)
    assert ros.spin_until(lambda: len(got) == 2, 3.0)
    assert replay.skipped_rows == 1 and replay.sent == {0: 0, 1: 0, 2: 2, 3: 2}
    first = got[0]
    assert first.header.frame_id == 'deck'
    assert nc.to_nanoseconds(first.header.stamp) == 20 * S + 1      # the row's own t (exact)
    assert first.pose.pose.position.z == 1.5 and first.pose.pose.orientation.w == 1.0
    cov = np.array(first.pose.covariance).reshape(6, 6)
    assert np.array_equal(cov, np.diag([1e12, 1e12, 0.18, 1e12, 1e12, 1e12]))
    assert nc.to_nanoseconds(got[1].header.stamp) == 20 * S + 50_000_000
