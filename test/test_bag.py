"""rosbag2 in and out: a bag gives the poses and calibration its CSV twin gives (no ROS)."""

import builtins
from pathlib import Path
import shutil
import sys

import numpy as np
import pytest

from uwb_relpose import Layout
from uwb_relpose.data import bag, recording
from uwb_relpose.data.layout_io import load_layout, save_layout
from uwb_relpose.data.recording import (gravity_as_imu, PriorRecording, RangeRecording,
                                        read_gravity_csv, read_prior_csv, read_ranges_csv,
                                        RecordingError, write_ranges_csv)
from uwb_relpose.tools import calibrate, convert, evaluate, sim_bag

ROOT = Path(__file__).resolve().parents[1]
LAYOUT_FILE = ROOT / 'config/layout.yaml'
S = 1_000_000_000
# The largest final step the LM may or may not take (STEP_TOL = 1e-4 sigma; sigma of these
# fits is centimetres): fits whose inputs differ by rounding agree to this, in m and rad.
FINAL_STEP = 1e-5

pytest.importorskip('rosbags', reason='rosbag2 support needs pip install rosbags '
                    '(tools/requirements-venv.txt installs it)')


def run_cli(capsys, module, *argv):
    """Run a CLI main(); return (exit code, stdout, stderr)."""
    code = module.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def sim_params(tmp_path, **extra) -> Path:
    """Write a sim_ranges params file: a 6 m helix with gravity at 5 Hz (and extras)."""
    p = {'motion': 'helix', 'radius': 6.0, 'imu_rate': 5.0, 'link_bias_sigma': 0.05, **extra}
    path = tmp_path / 'sim.yaml'
    body = ''.join(f'    {k}: {v!r}\n' for k, v in p.items()).replace("'", '')
    path.write_text('sim_ranges:\n  ros__parameters:\n' + body)
    return path


@pytest.fixture(scope='module')
def sim_session(tmp_path_factory):
    """Make a 20 s simulated bag (sqlite3) and its CSV twin with the sim_bag tool."""
    tmp = tmp_path_factory.mktemp('sim')
    (tmp / 'csv').mkdir()
    code = sim_bag.main(['--layout', str(LAYOUT_FILE), '--params', str(sim_params(tmp)),
                         '--duration', '20', '--out', str(tmp / 'bag'), '--csv-dir',
                         str(tmp / 'csv')])
    assert code == 0
    return tmp


def summary_figures(text: str):
    """Return the summary lines that hold figures (not the input's name)."""
    return [line for line in text.splitlines()
            if not line.startswith(('uwb_relpose', 'wrote'))]


def test_a_simulated_bag_gives_the_figures_of_its_csv_twin_in_evaluate_and_calibrate(
        sim_session, capsys):
    tmp = sim_session
    csv = tmp / 'csv'
    code, bag_out, err = run_cli(capsys, evaluate, '--layout', LAYOUT_FILE, '--bag',
                                 tmp / 'bag', '--out', tmp / 'bag_epochs.csv')
    assert code == 0, err
    code, csv_out, err = run_cli(capsys, evaluate, '--layout', LAYOUT_FILE, '--ranges',
                                 csv / 'ranges.csv', '--truth', csv / 'truth.csv', '--imu',
                                 csv / 'gravity.csv', '--out', tmp / 'csv_epochs.csv')
    assert code == 0, err
    assert '2400 ranges and 200 gravity rows' in bag_out and 'NEES' in bag_out
    assert summary_figures(bag_out) == summary_figures(csv_out)
    # The gravity of the two differs by rounding (see the next test): the epoch files agree
    # to the final sub-STEP_TOL step that rounding can decide.
    a, b = (np.genfromtxt(tmp / f, delimiter=',', skip_header=1)
            for f in ('bag_epochs.csv', 'csv_epochs.csv'))
    assert a.shape == b.shape and np.allclose(a, b, rtol=0, atol=FINAL_STEP, equal_nan=True)

    code, bag_cal, err = run_cli(capsys, calibrate, '--layout', LAYOUT_FILE, '--bag',
                                 tmp / 'bag', '--out', tmp / 'bag_cal.yaml')
    assert code == 0, err
    code, csv_cal, err = run_cli(capsys, calibrate, '--layout', LAYOUT_FILE, '--ranges',
                                 csv / 'ranges.csv', '--truth', csv / 'truth.csv', '--out',
                                 tmp / 'csv_cal.yaml')
    assert code == 0, err
    assert summary_figures(bag_cal) == summary_figures(csv_cal)

    def body(p):
        return [x for x in p.read_text().splitlines() if not x.startswith('#')]
    assert body(tmp / 'bag_cal.yaml') == body(tmp / 'csv_cal.yaml')
    # The simulated link biases (sigma 5 cm) are what calibrate finds: 200 samples of 5 cm
    # noise give a standard error of 3.5 mm per link, so 2 cm is over 5 of them.
    cal = evaluate.load_calibration(load_layout(LAYOUT_FILE), tmp / 'bag_cal.yaml')
    rng = np.random.default_rng(0 + 2)                 # sim_ranges' bias seed: seed + 2
    want = rng.normal(size=(3, 4)) * 0.05
    assert np.abs(cal.bias - want).max() < 0.02


def test_bag_poses_are_bit_identical_to_the_csv_twin_through_the_library(sim_session):
    layout = load_layout(LAYOUT_FILE)
    csv = sim_session / 'csv'
    session = bag.read_bag(sim_session / 'bag')
    assert session.topics == {'ranges': '/uwb/ranges', 'truth': '/uwb/ground_truth',
                              'host_imu': '/host/imu', 'tracked_imu': '/tracked/imu'}
    from_bag = evaluate.run_tracker(layout, session.ranges, gravity=session.imu)
    from_csv = evaluate.run_tracker(layout, read_ranges_csv(csv / 'ranges.csv'),
                                    gravity=read_gravity_csv(csv / 'gravity.csv'))
    assert len(from_bag) == 200 and from_bag.tracker.last_priors == 'gravity'
    assert np.array_equal(from_bag.stamp_ns, from_csv.stamp_ns)
    # The gravity CSV holds unit directions, the bag 9.80665 * that direction: the low-pass
    # of the two differs by rounding (~1e-16). That can decide whether a final step below the
    # LM's STEP_TOL is taken, so the fits agree to such a step (FINAL_STEP), not to the bit.
    assert np.allclose(from_bag.position, from_csv.position, rtol=0, atol=FINAL_STEP)
    # Without gravity both give the estimator the very same bits.
    a = evaluate.run_tracker(layout, session.ranges)
    b = evaluate.run_tracker(layout, read_ranges_csv(csv / 'ranges.csv'))
    assert np.array_equal(a.position, b.position) and np.array_equal(a.covariance, b.covariance)


def float32_session(tmp_path):
    """Write a CSV session whose ranges are float32 numbers (what a Range message holds)."""
    layout = Layout.regular(2.5, 2.5)
    ranges, truth, imu, _ = sim_bag.simulate_session(layout, {'motion': 'helix', 'radius': 5.0,
                                                              'schedule': 'burst',
                                                              'imu_rate': 10.0}, 5.0, 7 * S)
    save_layout(layout, tmp_path / 'layout.yaml')
    write_ranges_csv(tmp_path / 'R.csv', ranges.stamp_ns, ranges.tag_id, ranges.anchor_id,
                     ranges.range)
    return load_layout(tmp_path / 'layout.yaml'), read_ranges_csv(tmp_path / 'R.csv')


@pytest.mark.parametrize('storage', bag.STORAGES)
def test_csv_to_bag_gives_the_same_poses_with_stamps_exact_to_the_nanosecond(
        tmp_path, storage):
    layout, ranges = float32_session(tmp_path)
    # Odd nanoseconds survive: the bag holds sec + nanosec, never a float time.
    ranges.stamp_ns = ranges.stamp_ns + 123
    n = bag.write_bag(tmp_path / 'b', ranges, storage=storage)
    assert n == len(ranges)
    session = bag.read_bag(tmp_path / 'b')
    assert np.array_equal(session.ranges.stamp_ns, ranges.stamp_ns)
    assert np.array_equal(session.ranges.range, ranges.range)
    assert session.ranges.frame_ids() == ranges.frame_ids()
    assert np.all(session.ranges.min_range == 0.0) and np.all(session.ranges.max_range == 100.0)
    a = evaluate.run_tracker(layout, ranges)
    b = evaluate.run_tracker(layout, session.ranges)
    assert len(a) == 50
    assert np.array_equal(a.stamp_ns, b.stamp_ns) and np.array_equal(a.position, b.position)
    # A bag file given directly (not its folder) is read too.
    inner = next((tmp_path / 'b').glob('*.db3' if storage == 'sqlite3' else '*.mcap'))
    assert len(bag.read_bag(inner).ranges) == len(ranges)
    # A rosbag2 folder named like a ROS 1 bag is still a rosbag2 (a general reader would not
    # open it).
    bag.write_bag(tmp_path / 'session.bag', ranges, storage=storage)
    assert len(bag.read_bag(tmp_path / 'session.bag').ranges) == len(ranges)


def test_bad_range_messages_reach_the_tracker_and_are_counted_as_live(tmp_path):
    layout, ranges = float32_session(tmp_path)
    k = len(ranges)
    frame = ranges.frame_ids()
    frame[0], frame[1] = 'garbage', 't9:a0'
    value = ranges.range.copy()
    value[2], value[3] = np.nan, 150.0
    var = np.zeros(k)
    var[4] = -1.0
    bad = RangeRecording('x', ranges.t, ranges.stamp_ns, ranges.tag_id, ranges.anchor_id, value,
                         ranges.sigma, ranges.line, [], frame, np.zeros(k), np.full(k, 100.0),
                         var)
    bag.write_bag(tmp_path / 'b', bad)
    ev = evaluate.run_tracker(layout, bag.read_bag(tmp_path / 'b').ranges)
    assert ev.tracker.buffer.rejected == {'malformed_frame_id': 1, 'unknown_tag': 1,
                                          'nan_range': 1, 'out_of_interval': 1,
                                          'bad_variance': 1}


def test_imu_and_prior_messages_round_trip_and_go_through_the_tracker(tmp_path):
    layout, ranges = float32_session(tmp_path)
    stamps = np.unique(ranges.stamp_ns)
    k = len(stamps)
    # Half the Imu messages carry an orientation (used as is), half only an acceleration.
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (2 * k, 1))
    quat[::2] = np.nan
    imu = recording.ImuRecording('i', np.repeat(stamps, 2), ['host', 'tracked'] * k, quat,
                                 np.tile([0.0, 0.0, 9.8], (2 * k, 1)), np.arange(2 * k))
    var = np.diag([1e12, 1e12, 0.18, 1e12, 1e12, 1e12])
    cov = np.tile(var, (k, 1, 1))
    cov[:, 0, 1] = cov[:, 1, 0] = 1.0                   # off-diagonal: kept in the bag
    prior = PriorRecording('p', stamps * 1e-9, stamps, np.tile([5.0, 0.0, 1.0], (k, 1)),
                           np.tile([0.0, 0.0, 0.0, 2.0], (k, 1)), cov, [''] * (k - 1) + ['map'],
                           np.arange(k))
    bag.write_bag(tmp_path / 'b', ranges, imu=imu, prior=prior, host_frame='base')
    s = bag.read_bag(tmp_path / 'b')
    assert np.array_equal(s.imu.stamp_ns, imu.stamp_ns) and s.imu.frame == imu.frame
    assert np.array_equal(np.isnan(s.imu.orientation), np.isnan(quat))
    assert np.array_equal(s.prior.covariance, cov)
    assert s.prior.frame_id == ['base'] * (k - 1) + ['map']      # '' is the host frame
    ev = evaluate.run_tracker(layout, s.ranges, gravity=s.imu, prior=s.prior, host_frame='base')
    assert ev.inputs == {'imu_accepted': 2 * k, 'prior_accepted': k - 1, 'prior_rejected': 1}
    assert ev.tracker.rejected_inputs == {'prior_wrong_frame': 1}
    assert ev.tracker.last_priors == 'gravity+prior'


def test_topics_are_found_under_a_namespace_and_remapped_by_role(tmp_path, capsys):
    layout, ranges = float32_session(tmp_path)
    bag.write_bag(tmp_path / 'b', ranges)
    # Rename the topic in the bag's database: as recorded from a namespaced robot.
    import sqlite3
    db = next((tmp_path / 'b').glob('*.db3'))
    with sqlite3.connect(db) as con:
        con.execute("UPDATE topics SET name = '/robot1/uwb/ranges'")
    meta = tmp_path / 'b' / 'metadata.yaml'
    meta.write_text(meta.read_text().replace('/uwb/ranges', '/robot1/uwb/ranges'))
    assert bag.read_bag(tmp_path / 'b').topics == {'ranges': '/robot1/uwb/ranges'}
    shutil.copytree(tmp_path / 'b', tmp_path / 'c')
    assert len(bag.read_bag(tmp_path / 'c', {'ranges': 'robot1/uwb/ranges'}).ranges) == 600
    code, out, err = run_cli(capsys, evaluate, '--layout', tmp_path / 'layout.yaml', '--bag',
                             tmp_path / 'b', '--topic', 'ranges=/robot2/uwb/ranges')
    assert code == 2 and 'no such topic' in err and '/robot1/uwb/ranges' in err
    code, out, err = run_cli(capsys, evaluate, '--layout', tmp_path / 'layout.yaml', '--bag',
                             tmp_path / 'b', '--topic', 'truth=/robot1/uwb/ranges')
    assert code == 2 and 'has type sensor_msgs/msg/Range' in err
    code, out, err = run_cli(capsys, evaluate, '--layout', tmp_path / 'layout.yaml', '--bag',
                             tmp_path / 'b', '--topic', 'pose=x')
    assert code == 2 and "unknown role 'pose'" in err
    code, out, err = run_cli(capsys, evaluate, '--layout', tmp_path / 'layout.yaml', '--bag',
                             tmp_path / 'nothing')
    assert code == 2 and 'no such bag' in err and len(err.strip().splitlines()) == 1


def test_the_converter_goes_csv_to_bag_and_back_with_the_same_rows(tmp_path, capsys):
    layout, ranges = float32_session(tmp_path)
    prior = tmp_path / 'P.csv'
    prior.write_text('t,x,y,z,qx,qy,qz,qw,var_x,var_y,var_z,var_rx,var_ry,var_rz\n'
                     '7.000000001,5,0,1,0,0,0,1,1e12,1e12,0.18,1e12,1e12,1e12\n')
    grav = tmp_path / 'G.csv'
    grav.write_text('t,frame,gx,gy,gz\n7.0,host,0,0,1\n7.0,tracked,0,0.6,0.8\n')
    code, out, err = run_cli(capsys, convert, 'to-bag', '--ranges', tmp_path / 'R.csv',
                             '--imu', grav, '--prior', prior, '--out', tmp_path / 'b',
                             '--storage', 'mcap')
    assert code == 0, err
    (tmp_path / 'out').mkdir()
    code, out, err = run_cli(capsys, convert, 'to-csv', '--bag', tmp_path / 'b', '--out-dir',
                             tmp_path / 'out')
    assert code == 0, err
    back = read_ranges_csv(tmp_path / 'out/ranges.csv')
    assert np.array_equal(back.stamp_ns, ranges.stamp_ns)
    assert np.array_equal(back.range, ranges.range) and back.tag_id == ranges.tag_id
    g = read_gravity_csv(tmp_path / 'out/gravity.csv')
    assert np.allclose(g.up, [[0, 0, 1], [0, 0.6, 0.8]], atol=1e-15)
    p = read_prior_csv(tmp_path / 'out/prior.csv')
    assert p.stamp_ns[0] == 7 * S + 1 and p.variance[0, 2] == 0.18
    # The converted files again: the same poses as the originals.
    a = evaluate.run_tracker(layout, ranges, prior=read_prior_csv(prior))
    b = evaluate.run_tracker(layout, back, prior=p)
    assert np.array_equal(a.position, b.position)
    code, out, err = run_cli(capsys, convert, 'to-bag', '--ranges', tmp_path / 'R.csv',
                             '--out', tmp_path / 'b')
    assert code == 2 and 'already exists' in err
    code, out, err = run_cli(capsys, convert, 'to-csv', '--bag', tmp_path / 'b', '--out-dir',
                             tmp_path / 'out')
    assert code == 2 and 'already exists' in err


def test_without_rosbags_a_bag_is_refused_in_one_line_naming_the_install(tmp_path, capsys,
                                                                         monkeypatch):
    real_import = builtins.__import__

    def no_rosbags(name, *args, **kwargs):
        if name.startswith('rosbags'):
            raise ImportError(f'No module named {name!r}')
        return real_import(name, *args, **kwargs)
    for mod in [m for m in sys.modules if m.startswith('rosbags')]:
        monkeypatch.delitem(sys.modules, mod)
    monkeypatch.setattr(builtins, '__import__', no_rosbags)
    code, out, err = run_cli(capsys, evaluate, '--layout', LAYOUT_FILE, '--bag', tmp_path)
    assert code == 2 and 'pip install rosbags' in err and len(err.strip().splitlines()) == 1
    # The CSV path does not need it.
    layout, ranges = float32_session(tmp_path)
    code, out, err = run_cli(capsys, evaluate, '--layout', tmp_path / 'layout.yaml',
                             '--ranges', tmp_path / 'R.csv')
    assert code == 0, err


def test_ctrl_c_prints_the_summary_so_far_and_exits_130(tmp_path, capsys, monkeypatch):
    layout, ranges = float32_session(tmp_path)

    class InterruptAt:
        """A progress reporter whose call at event 300 is where the user pressed Ctrl-C."""

        def __init__(self, *args, **kwargs):
            pass

        def __call__(self, done, total):
            if done == 300:
                raise KeyboardInterrupt

        def close(self):
            pass
    ev = evaluate.run_tracker(layout, ranges, progress=InterruptAt())
    # 300 ranges of a 12-pair burst schedule: 25 epochs solved before the interrupt.
    assert ev.interrupted and len(ev) == 25
    monkeypatch.setattr(evaluate, 'Progress', InterruptAt)
    code, out, err = run_cli(capsys, evaluate, '--layout', tmp_path / 'layout.yaml',
                             '--ranges', tmp_path / 'R.csv')
    assert code == evaluate.EXIT_INTERRUPTED == 130
    assert 'interrupted (Ctrl-C)' in out and '25 poses published' in out


def test_the_sim_bag_tool_writes_mcap_with_exact_stamps_and_refuses_bad_params(
        tmp_path, capsys):
    code, out, err = run_cli(capsys, sim_bag, '--layout', LAYOUT_FILE, '--params',
                             sim_params(tmp_path, schedule='burst', rate=5.0), '--duration',
                             '2', '--start', '3.5', '--out', tmp_path / 'm', '--storage',
                             'mcap')
    assert code == 0, err
    s = bag.read_bag(tmp_path / 'm')
    # Burst at 5 Hz from 3.5 s: 10 epochs of 12 pairs at exactly 3.5 + k / 5 s.
    assert len(s.ranges) == 120 and len(s.truth) == 10
    assert list(np.unique(s.ranges.stamp_ns)) == [3_500_000_000 + k * 200_000_000
                                                  for k in range(10)]
    assert np.allclose(s.ranges.sigma, 0.05, rtol=1e-7)        # float32 variance
    code, out, err = run_cli(capsys, sim_bag, '--layout', LAYOUT_FILE, '--params',
                             sim_params(tmp_path, schedule='zigzag'), '--out', tmp_path / 'z')
    assert code == 2 and 'schedule' in err and not (tmp_path / 'z').exists()
    # --params repeats; a later file overrides an earlier one, key by key.
    first = sim_params(tmp_path, schedule='burst', rate=5.0).rename(tmp_path / 'first.yaml')
    second = tmp_path / 'second.yaml'
    second.write_text('/**/sim_ranges:\n  ros__parameters:\n    rate: 2.0\n')
    code, out, err = run_cli(capsys, sim_bag, '--layout', LAYOUT_FILE, '--params', first,
                             '--params', second, '--duration', '2', '--out', tmp_path / 'two')
    assert code == 0, err
    s = bag.read_bag(tmp_path / 'two')
    assert len(s.truth) == 4 and len(np.unique(s.ranges.stamp_ns)) == 4   # burst at 2 Hz


def test_gravity_rows_become_the_imu_messages_replay_publishes(tmp_path):
    path = tmp_path / 'G.csv'
    path.write_text('t,frame,gx,gy,gz\n1.0,host,0,0,2\n')
    imu = gravity_as_imu(read_gravity_csv(path))
    assert np.isnan(imu.orientation).all()
    assert np.allclose(imu.acceleration, [[0.0, 0.0, recording.STANDARD_GRAVITY]])
    with pytest.raises(RecordingError, match='role=name'):
        bag.parse_topics(['ranges'])


def test_reading_a_bag_and_evaluating_it_does_not_import_rclpy(sim_session):
    import subprocess
    code = ('import sys; from uwb_relpose import bag, evaluate; '
            'from uwb_relpose.data.layout_io import load_layout; '
            f's = bag.read_bag({str(sim_session / "bag")!r}); '
            f'ev = evaluate.run_tracker(load_layout({str(LAYOUT_FILE)!r}), s.ranges); '
            'assert len(ev) > 0; '
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('rclpy', 'rosbag2_py')))")
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == '[]'


def test_messages_recorded_out_of_stamp_order_are_used_in_stamp_order_and_counted(tmp_path):
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import get_typestore, Stores
    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    # Arrival (log time) order 0, 2, 1: the stamp of the third message is before the second's.
    stamps = [5 * S, 5 * S + 200, 5 * S + 100]
    with Writer(tmp_path / 'b', version=9) as w:
        c = w.add_connection('/uwb/ranges', 'sensor_msgs/msg/Range', typestore=ts)
        for k, ns in enumerate(stamps):
            msg = T['sensor_msgs/msg/Range'](
                header=T['std_msgs/msg/Header'](
                    stamp=T['builtin_interfaces/msg/Time'](sec=ns // S, nanosec=ns % S),
                    frame_id=f't0:a{k}'),
                radiation_type=0, field_of_view=0.0, min_range=0.0, max_range=50.0,
                range=float(k + 1), variance=0.0)
            w.write(c, 6 * S + k, ts.serialize_cdr(msg, 'sensor_msgs/msg/Range'))
    s = bag.read_bag(tmp_path / 'b')
    assert s.reordered == 1
    assert list(s.ranges.stamp_ns) == sorted(stamps)
    assert s.ranges.frame_ids() == ['t0:a0', 't0:a2', 't0:a1']
    assert list(s.ranges.range) == [1.0, 3.0, 2.0] and np.all(s.ranges.max_range == 50.0)
    assert np.isnan(s.ranges.sigma).all() and np.all(s.ranges.variance() == 0.0)
