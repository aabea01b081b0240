"""Both robots' odometry: the CSV, the bag topics, the converter, the simulation and the nodes."""

import importlib.util
import os
from pathlib import Path

import numpy as np
import pytest

from uwb_relpose import Layout
from uwb_relpose.core import geometry
from uwb_relpose.data import bag
from uwb_relpose.data.recording import (OdometryRecording, RangeRecording, read_odometry_csv,
                                        RecordingError, write_odometry_csv, write_ranges_csv)
from uwb_relpose.data.sim import (host_pose, Motion, MotionConfig, noisy_odometry,
                                  OdometryConfig)
from uwb_relpose.tools import convert, sim_bag

# doc/design.md network safety, before any test imports rclpy (ros_helpers sets it too).
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'

ROOT = Path(__file__).resolve().parents[1]
LAYOUT = Layout.regular(2.5, 2.5)
S = 1_000_000_000       # ns per second
HEADER = 't,frame,x,y,z,qx,qy,qz,qw'
needs_rosbags = pytest.mark.skipif(importlib.util.find_spec('rosbags') is None,
                                   reason='rosbag2 support needs pip install rosbags')


def run_cli(capsys, module, *argv):
    """Run a CLI main(); return (exit code, stdout, stderr)."""
    code = module.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def compose(p_a, r_a, p_b, r_b):
    """Return the poses A B (positions (..., 3), rotations (..., 3, 3))."""
    return p_a + np.einsum('...ij,...j->...i', r_a, p_b), r_a @ r_b


def inverse(p, r):
    """Return the inverse poses A^-1."""
    rt = np.swapaxes(r, -1, -2)
    return -np.einsum('...ij,...j->...i', rt, p), rt


def random_walk_poses(k: int, rng, dt_range=(0.05, 0.2)):
    """Return (t, positions, rotations) of a robot driving k poses of random body increments."""
    dt = rng.uniform(*dt_range, size=k - 1)
    t = np.concatenate([[0.0], np.cumsum(dt)])
    # Body-frame velocities up to ~1 m/s and angular rates up to ~0.5 rad/s.
    d_pos = rng.uniform(-1.0, 1.0, size=(k - 1, 3)) * dt[:, None]
    d_rot = geometry.so3_exp(rng.uniform(-0.5, 0.5, size=(k - 1, 3)) * dt[:, None])
    pos, rot = [np.array([3.0, -2.0, 0.5])], [geometry.so3_exp(np.array([0.1, -0.2, 1.0]))]
    for dp, dr in zip(d_pos, d_rot):
        p, r = compose(pos[-1], rot[-1], dp, dr)
        pos.append(p)
        # Re-orthonormalised: a product of thousands of rotations drifts from SO(3) by ~K eps,
        # which the truth must not do (its increments would no longer telescope exactly).
        rot.append(geometry.orthonormalize(r))
    return t, np.array(pos), np.array(rot)


def sample_odometry(path: Path) -> OdometryRecording:
    """Write a small odometry CSV: exact odd ns, interleaved robots, a non-unit quaternion."""
    t = [7 * S + 1, 7 * S + 1, 7 * S + 100_000_001, 7 * S + 50_000_000]
    frames = ['host', 'tracked', 'host', 'tracked']
    pos = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.1, 0.0123456789012345, -0.5], [1.0, 2.0, 3.0]]
    quat = [[0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.6, 0.8],
            [0.0, 0.0, 0.0, 2.0]]
    write_odometry_csv(path, t, frames, pos, quat, comment='two robots\nsecond line')
    return read_odometry_csv(path)


# ----------------------------------------------------------------------------- CSV
def test_odometry_csv_round_trips_exact_stamps_and_values(tmp_path):
    path = tmp_path / 'O.csv'
    rec = sample_odometry(path)
    lines = path.read_text().splitlines()
    assert lines[:3] == ['# two robots', '# second line', HEADER]
    # The tracked row at 7.05 s after the host's at 7.1 s: time runs per robot, so it is kept.
    assert len(rec) == 4 and not rec.problems and rec.covariance is None
    assert rec.t_ns.dtype == np.int64
    assert rec.t_ns.tolist() == [7 * S + 1, 7 * S + 1, 7 * S + 100_000_001, 7 * S + 50_000_000]
    assert rec.stamp_ns is rec.t_ns and np.allclose(rec.t, rec.t_ns * 1e-9)
    assert rec.frame == ['host', 'tracked', 'host', 'tracked']
    assert rec.position[2].tolist() == [0.1, 0.0123456789012345, -0.5]     # repr: exact
    # Quaternions are normalised on reading (0, 0, 0, 2 is the identity).
    assert np.array_equal(rec.quaternion[3], [0.0, 0.0, 0.0, 1.0])
    assert np.allclose(rec.rotation[2], geometry.so3_exp(np.array([0.0, 0.0, 2 * np.arctan2(
        0.6, 0.8)])), atol=1e-15)
    # Written again from what was read: the same file.
    write_odometry_csv(tmp_path / 'again.csv', [int(v) for v in rec.t_ns], rec.frame,
                       rec.position, rec.quaternion, comment='two robots\nsecond line')
    again = read_odometry_csv(tmp_path / 'again.csv')
    assert np.array_equal(again.position, rec.position)
    assert np.array_equal(again.quaternion, rec.quaternion)
    assert np.array_equal(again.t_ns, rec.t_ns)


def test_comments_blank_lines_and_case_are_accepted_and_float_times_are_exact(tmp_path):
    path = tmp_path / 'O.csv'
    path.write_text('# recorded\n\nT,Frame,X,Y,Z,QX,QY,QZ,QW\n'
                    '1712345678.123456789, HOST ,1,2,3,0,0,0,1\n# mid-file comment\n\n'
                    '1712345678.2,tracked,0,0,0,0,0,1,0\n')
    rec = read_odometry_csv(path)
    assert rec.t_ns.tolist() == [1_712_345_678_123_456_789, 1_712_345_678_200_000_000]
    assert rec.frame == ['host', 'tracked'] and not rec.problems


OK_ROWS = ['0.0,host,0,0,0,0,0,0,1', '0.1,tracked,0,0,0,0,0,0,1']


@pytest.mark.parametrize('row, message', [
    ('0.2,host,0,0,0,0,0,1', '8 columns'),
    ('0.2,host,0,0,0,0,0,0,1,9', '10 columns'),
    ('0.2,host,x0,0,0,0,0,0,1', "x: 'x0' is not a number"),
    ('0.2,host,0,0,inf,0,0,0,1', "z: 'inf' is not a finite number"),
    ('zero,host,0,0,0,0,0,0,1', "t: 'zero' is not a number"),
    ('nan,host,0,0,0,0,0,0,1', 'not a finite time'),
    ('0.2,base,0,0,0,0,0,0,1', "frame: 'base' is not one of host, tracked"),
    ('0.2,host,0,0,0,0,0,0,0', 'zero quaternion'),
    ('0.05,tracked,0,0,0,0,0,0,1', 'time going backwards'),
])
def test_each_bad_odometry_row_is_skipped_with_file_and_line_or_refused_in_strict(
        tmp_path, row, message):
    path = tmp_path / 'O.csv'
    path.write_text('\n'.join([HEADER] + OK_ROWS + [row, '0.3,host,1,0,0,0,0,0,1']) + '\n')
    rec = read_odometry_csv(path)
    assert len(rec) == 3 and rec.frame == ['host', 'tracked', 'host']
    assert len(rec.problems) == 1
    text = str(rec.problems[0])
    assert text.startswith(f'{path}:4: ') and message in text and 'skipped' in text
    with pytest.raises(RecordingError, match=r'O\.csv:4: .*strict mode'):
        read_odometry_csv(path, strict=True)


def test_a_skipped_row_does_not_move_its_robots_clock(tmp_path):
    # The bad row's t (5.0) is never the robot's previous time: 1.0 after it is still fine.
    path = tmp_path / 'O.csv'
    path.write_text(f'{HEADER}\n0.5,host,0,0,0,0,0,0,1\n5.0,host,0,0,0,0,0,0,0\n'
                    '1.0,host,0,0,0,0,0,0,1\n0.7,host,0,0,0,0,0,0,1\n')
    rec = read_odometry_csv(path)
    assert rec.t_ns.tolist() == [S // 2, S]
    assert [p.line for p in rec.problems] == [3, 5]


@pytest.mark.parametrize('text, message', [
    ('', ':1: empty file'),
    ('0.0,host,0,0,0,0,0,0,1\n', ':1: missing header'),
    ('t,frame,gx,gy,gz\n0.0,host,0,0,1\n', ":1: wrong header 't,frame,gx,gy,gz'"),
    (f'{HEADER}\n', 'no data row'),
    (f'{HEADER}\n0.0,host,0,0,0\n', 'no valid row'),
])
def test_an_odometry_file_without_header_or_valid_rows_is_refused_in_one_line(tmp_path, text,
                                                                              message):
    path = tmp_path / 'O.csv'
    path.write_text(text)
    with pytest.raises(RecordingError, match=message) as exc:
        read_odometry_csv(path)
    assert '\n' not in str(exc.value) and 'O.csv' in str(exc.value)


# ----------------------------------------------------------------------------- bag
def ranges_at(stamps) -> RangeRecording:
    """Return one range per stamp (a bag needs its ranges topic)."""
    ns = np.asarray(stamps, np.int64)
    k = len(ns)
    return RangeRecording('r', ns * 1e-9, ns, ['t0'] * k, ['a0'] * k, np.full(k, 5.0),
                          np.full(k, np.nan), np.arange(k))


def raw_messages(path: Path):
    """Return [(topic, log time, message)] of a bag, in the bag's order."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import get_typestore, Stores
    ts = get_typestore(Stores.ROS2_JAZZY)
    with Reader(path) as reader:
        return [(c.topic, t, ts.deserialize_cdr(raw, c.msgtype))
                for c, t, raw in reader.messages()]


@needs_rosbags
@pytest.mark.parametrize('storage', bag.STORAGES)
def test_odometry_goes_into_a_bag_as_nav_msgs_odometry_and_back(tmp_path, storage):
    odom = sample_odometry(tmp_path / 'O.csv')
    bag.write_bag(tmp_path / 'b', ranges_at([7 * S + 1]), storage=storage, host_frame='deck',
                  tracked_frame='robot2', odometry=odom)
    msgs = raw_messages(tmp_path / 'b')
    odo = [(topic, t, m) for topic, t, m in msgs if topic.endswith('/odom')]
    assert len(odo) == 4
    for topic, t, m in odo:
        robot = topic.split('/')[1]
        child = 'deck' if robot == 'host' else 'robot2'
        assert topic in ('/host/odom', '/tracked/odom')
        assert m.header.frame_id == f'{child}_odom' and m.child_frame_id == child
        assert t == m.header.stamp.sec * S + m.header.stamp.nanosec      # log time = stamp
        assert not np.any(m.pose.covariance) and not np.any(m.twist.covariance)
    # At an equal stamp the odometry comes before the ranges (as the replay publishes them).
    assert [topic for topic, t, _ in msgs if t == 7 * S + 1][-1] == '/uwb/ranges'
    s = bag.read_bag(tmp_path / 'b')
    assert s.topics == {'ranges': '/uwb/ranges', 'host_odom': '/host/odom',
                        'tracked_odom': '/tracked/odom'}
    back = s.odometry
    # Read in stamp order (host before tracked at an equal stamp, the bag's order).
    order = np.lexsort((np.arange(4), odom.t_ns))
    assert back.t_ns.tolist() == odom.t_ns[order].tolist()
    assert back.frame == [odom.frame[k] for k in order]
    assert np.array_equal(back.position, odom.position[order])
    assert np.array_equal(back.quaternion, odom.quaternion[order])
    assert back.covariance is None            # every covariance zero: none was given


@needs_rosbags
def test_an_odometry_covariance_round_trips_row_major_and_bad_poses_are_skipped(tmp_path):
    odom = sample_odometry(tmp_path / 'O.csv')
    cov = np.arange(4 * 36, dtype=float).reshape(4, 6, 6)      # not symmetric: order shows
    odom.covariance = cov
    odom.quaternion = odom.quaternion.copy()
    odom.quaternion[3] = 0.0                                    # skipped on reading
    bag.write_bag(tmp_path / 'b', ranges_at([7 * S]), odometry=odom)
    m = next(m for topic, _, m in raw_messages(tmp_path / 'b') if topic == '/tracked/odom')
    assert np.array_equal(np.asarray(m.pose.covariance).reshape(6, 6), cov[1])
    s = bag.read_bag(tmp_path / 'b')
    assert len(s.odometry) == 3 and np.array_equal(s.odometry.covariance, cov[[0, 1, 2]])
    assert len(s.problems) == 1 and 'zero quaternion' in str(s.problems[0])
    with pytest.raises(RecordingError, match='zero quaternion.*strict mode'):
        bag.read_bag(tmp_path / 'b', strict=True)


@needs_rosbags
def test_the_converter_takes_odometry_to_a_bag_and_back_to_odometry_csv(tmp_path, capsys):
    odom = sample_odometry(tmp_path / 'O.csv')
    write_ranges_csv(tmp_path / 'R.csv', [7 * S], ['t0'], ['a0'], [5.0])
    code, out, err = run_cli(capsys, convert, 'to-bag', '--ranges', tmp_path / 'R.csv',
                             '--odom', tmp_path / 'O.csv', '--out', tmp_path / 'b',
                             '--host-frame', 'deck')
    assert code == 0, err
    assert 'wrote' in out and '5 messages' in out
    assert {m.header.frame_id for t, _, m in raw_messages(tmp_path / 'b')
            if t == '/host/odom'} == {'deck_odom'}
    (tmp_path / 'out').mkdir()
    code, out, err = run_cli(capsys, convert, 'to-csv', '--bag', tmp_path / 'b', '--out-dir',
                             tmp_path / 'out')
    assert code == 0, err
    assert 'odometry.csv (4 rows' in out and not err
    back = read_odometry_csv(tmp_path / 'out/odometry.csv')
    order = np.lexsort((np.arange(4), odom.t_ns))
    assert back.t_ns.tolist() == odom.t_ns[order].tolist()
    assert back.frame == [odom.frame[k] for k in order]
    assert np.array_equal(back.position, odom.position[order])
    assert np.array_equal(back.quaternion, odom.quaternion[order])
    # A bag's covariance does not fit the CSV: a note says so.
    odom.covariance = np.tile(np.eye(6), (4, 1, 1))
    bag.write_bag(tmp_path / 'c', ranges_at([7 * S]), odometry=odom)
    (tmp_path / 'out2').mkdir()
    code, out, err = run_cli(capsys, convert, 'to-csv', '--bag', tmp_path / 'c', '--out-dir',
                             tmp_path / 'out2')
    assert code == 0 and '4 odometry messages have a covariance' in err


# ----------------------------------------------------------------------------- simulation
def test_host_pose_is_the_identity_when_static_and_a_level_circle_driven_along_its_heading():
    p, r = host_pose(OdometryConfig(), 12.3)
    assert np.array_equal(p, np.zeros(3)) and np.array_equal(r, np.eye(3))
    cfg = OdometryConfig(host_motion='circle', host_radius=4.0, host_speed=0.8)
    t = np.linspace(0.0, 60.0, 601)
    p, r = host_pose(cfg, t)
    assert p.shape == (601, 3) and r.shape == (601, 3, 3)
    # The world frame is the host's pose at t = 0; the circle's centre is at (0, R).
    assert np.allclose(p[0], 0.0, atol=0.0) and np.allclose(r[0], np.eye(3), atol=1e-15)
    assert np.allclose(np.hypot(p[:, 0], p[:, 1] - 4.0), 4.0, atol=1e-12)
    assert np.all(p[:, 2] == 0.0) and np.allclose(r[:, 2], [0.0, 0.0, 1.0], atol=1e-15)
    # Speed and heading from central differences (step 1 ms: truncation ~ v h^2 / R^2 ~ 1e-8).
    h = 1e-3
    v = (host_pose(cfg, t + h)[0] - host_pose(cfg, t - h)[0]) / (2 * h)
    assert np.allclose(np.linalg.norm(v, axis=1), 0.8, atol=1e-7)
    assert np.allclose(v / 0.8, r[:, :, 0], atol=1e-7)         # body x along the velocity


@pytest.mark.parametrize('params, message', [
    ({'odom_rate': -1.0}, 'odom_rate'), ({'host_motion': 'figure8'}, 'host_motion'),
    ({'host_radius': 0.0}, 'host_radius'), ({'odom_translation_noise': -0.1},
                                            'odom_translation_noise'),
    ({'odom_yaw_drift': float('nan')}, 'odom_yaw_drift'),
])
def test_odometry_parameters_are_validated_by_their_parameter_names(params, message):
    with pytest.raises(ValueError, match=f'^{message}:'):
        OdometryConfig.from_parameters(params)
    assert OdometryConfig.from_parameters({'rate': 5.0}) == OdometryConfig()   # not a param


def test_noisy_odometry_without_noise_is_the_true_motion_seen_from_the_first_pose():
    rng = np.random.default_rng(11)
    t, pos, rot = random_walk_poses(2000, rng)
    cfg = OdometryConfig(translation_noise=0.0, rotation_noise=0.0)
    o_pos, o_rot = noisy_odometry(t, pos, rot, cfg, np.random.default_rng(0))
    want_pos, want_rot = compose(*inverse(pos[0], rot[0]), pos, rot)      # A_0^-1 A_k
    assert o_pos.shape == (2000, 3) and o_rot.shape == (2000, 3, 3)
    assert np.array_equal(o_pos[0], np.zeros(3)) and np.array_equal(o_rot[0], np.eye(3))
    # Rounding only: each of the 2000 increments A_k^-1 A_{k+1} rounds by ~eps, and their
    # product accumulates that at most linearly, 2000 eps = 4.4e-13 rad, times lever arms of
    # ~5 m: 2.2e-12 m (the doubling product itself adds log2(2000) = 11 levels of rounding).
    # Measured 1.4e-13 rad and 6e-13 m. 1e-11 is 5 times the bound, while one increment left
    # out or applied twice would move a pose by ~0.1 m.
    assert np.abs(o_pos - want_pos).max() < 1e-11
    assert np.abs(o_rot - want_rot).max() < 1e-11
    # Edge cases: one pose is the identity; no pose is empty; times must not go back.
    one = noisy_odometry(t[:1], pos[:1], rot[:1], cfg, rng)
    assert np.array_equal(one[0], np.zeros((1, 3))) and np.array_equal(one[1], np.eye(3)[None])
    assert noisy_odometry([], np.zeros((0, 3)), np.zeros((0, 3, 3)), cfg, rng)[0].shape == (0, 3)
    with pytest.raises(ValueError, match='increasing'):
        noisy_odometry(t[::-1], pos, rot, cfg, rng)


def test_noisy_odometry_increment_errors_have_the_configured_statistics():
    rng = np.random.default_rng(5)
    n = 20000
    t, pos, rot = random_walk_poses(n + 1, rng)
    cfg = OdometryConfig(translation_noise=0.05, rotation_noise=0.0035, yaw_drift=0.02)
    o_pos, o_rot = noisy_odometry(t, pos, rot, cfg, np.random.default_rng(6))
    dt = np.diff(t)
    # True increments dA, odometry increments dO, and the error E = dA^-1 dO (the noise is
    # applied on the right: dO = dA E, in the body frame).
    d_a = compose(*inverse(pos[:-1], rot[:-1]), pos[1:], rot[1:])
    d_o = compose(*inverse(o_pos[:-1], o_rot[:-1]), o_pos[1:], o_rot[1:])
    e_pos, e_rot = compose(*inverse(*d_a), *d_o)
    phi = geometry.so3_log(e_rot)
    # Normalised by the configured std, each axis should be a standard normal draw: a
    # position error of std translation_noise * |dp|, a rotation error of std
    # rotation_noise * sqrt(dt) about a mean of yaw_drift * dt on z.
    z_pos = e_pos / (cfg.translation_noise * np.linalg.norm(d_a[0], axis=1))[:, None]
    z_rot = (phi - np.outer(cfg.yaw_drift * dt, [0.0, 0.0, 1.0])) / (
        cfg.rotation_noise * np.sqrt(dt))[:, None]
    # Monte Carlo tolerance: over n = 20000 draws the sample mean of a standard normal has a
    # std of 1 / sqrt(n) = 0.0071 and the sample std a std of 1 / sqrt(2 n) = 0.005; 5 of
    # those each (0.035, 0.025) make a false failure of any of the 12 checks below ~1e-5 (the
    # seeds are fixed: the test is deterministic). Rounding in E is ~1e-13 m and rad against
    # stds of ~1e-3: nothing here.
    for z in (z_pos, z_rot):
        assert np.all(np.abs(z.mean(axis=0)) < 5 / np.sqrt(n)), z.mean(axis=0)
        assert np.all(np.abs(z.std(axis=0) - 1.0) < 5 / np.sqrt(2 * n)), z.std(axis=0)
    # The drift is there: it is 0.02 rad/s * 0.125 s = 2.5 mrad per step, and the mean of the
    # noise has a std of 0.0035 * sqrt(0.125) / sqrt(n) = 8.7e-6 rad: 5 % is 14 of those.
    assert abs(phi[:, 2].mean() / (cfg.yaw_drift * dt.mean()) - 1.0) < 0.05


def test_a_robot_at_rest_has_no_position_error_but_its_rotation_random_walks():
    k = 4001
    t = np.arange(k) * 0.25
    pos = np.tile([1.0, 2.0, 0.0], (k, 1))
    rot = np.tile(np.eye(3), (k, 1, 1))
    cfg = OdometryConfig(translation_noise=0.05, rotation_noise=0.01)
    o_pos, o_rot = noisy_odometry(t, pos, rot, cfg, np.random.default_rng(3))
    # The position error scales with the distance moved: none at rest.
    assert np.array_equal(o_pos, np.zeros((k, 3)))
    # A random walk: after 1000 s each axis has spread by 0.01 * sqrt(1000) = 0.32 rad, so the
    # rotation angle of the last pose is 0.32 rad times a chi(3) draw (typically 0.5 rad):
    # 0.05-1.3 rad (chi 0.16-4.1) holds it with probability 99.8%.
    assert 0.05 < np.linalg.norm(geometry.so3_log(o_rot[-1])) < 1.3


def sim_params_file(tmp_path, name='sim.yaml', **params) -> Path:
    """Write a sim_ranges params file."""
    path = tmp_path / name
    body = ''.join(f'    {k}: {v!r}\n' for k, v in params.items()).replace("'", '')
    path.write_text('sim_ranges:\n  ros__parameters:\n' + body)
    return path


HELIX = {'motion': 'helix', 'radius': 6.0, 'imu_rate': 5.0}
EXACT_ODOMETRY = {'odom_rate': 10.0, 'odom_translation_noise': 0.0,
                  'odom_rotation_noise': 0.0, 'host_motion': 'circle'}


@pytest.mark.parametrize('motion', ['helix', 'random_walk'])
def test_simulated_odometry_without_noise_composes_to_the_true_relative_pose(motion):
    # The random walk advances with every stamp asked for: the odometry's and the truth's must
    # come from the one walk.
    s = sim_bag.simulate(LAYOUT, {**HELIX, 'motion': motion, **EXACT_ODOMETRY}, 20.0, 100 * S)
    od = s.odometry
    host = np.array([f == 'host' for f in od.frame])
    assert host.sum() == (~host).sum() == 200
    stamps = od.t_ns[host]
    assert np.array_equal(od.t_ns[~host], stamps)
    assert stamps.tolist() == [100 * S + k * S // 10 for k in range(200)]
    h_pos, h_rot = od.position[host], od.rotation[host]
    k_pos, k_rot = od.position[~host], od.rotation[~host]
    # The truth T is at every epoch's first slot, here the odometry's stamps (both 10 Hz).
    assert np.array_equal(s.truth.stamp_ns, stamps)
    t0_pos, t0_rot = s.truth.position[0], s.truth.rotation[0]
    # H_k = A_0^-1 A_k and K_k = B_0^-1 B_k with B = A T give T_k = H_k^-1 T_0 K_k.
    got_pos, got_rot = compose(*inverse(h_pos, h_rot), *compose(t0_pos, t0_rot, k_pos, k_rot))
    # Rounding only: ~log2(200) compositions and a quaternion round trip at ~10 m (~1e-14;
    # the truth's own quaternion ~1e-16); a 10 ms slip in time would be ~6 mm. 1e-10.
    assert np.abs(got_pos - s.truth.position).max() < 1e-10
    assert np.all(geometry.rotation_error(s.truth.rotation, got_rot) < 1e-10)
    if motion == 'helix':
        # And T is the relative motion itself (Motion is deterministic for a helix).
        helix = Motion(MotionConfig(motion='helix', radius=6.0))
        want = [helix.pose((ns - 100 * S) / S) for ns in stamps]
        assert np.abs(got_pos - np.array([p for p, _ in want])).max() < 1e-10
    # The host's motion is in the odometry: without it T_k would be T_0 K_k; the host drives
    # 10 m of its 5 m circle in the 20 s, so that misses by metres.
    host_drive = np.linalg.norm(h_pos, axis=1)
    assert host_drive.max() > 5.0
    naive = compose(t0_pos, t0_rot, k_pos, k_rot)[0]
    assert np.abs(naive - s.truth.position).max() > 1.0


def test_odometry_params_leave_the_ranges_truth_and_gravity_unchanged():
    base = sim_bag.simulate(LAYOUT, HELIX, 10.0, 100 * S)
    assert base.odometry is None
    # The odometry parameters at their defaults: no odometry, the same session to the bit.
    defaults = {'odom_rate': 0.0, 'odom_translation_noise': 0.02, 'odom_rotation_noise': 0.0035,
                'odom_yaw_drift': 0.0, 'host_motion': 'static', 'host_radius': 5.0,
                'host_speed': 0.5}
    assert defaults == {k: sim_bag.DEFAULTS[k] for k in defaults}
    same = sim_bag.simulate(LAYOUT, {**HELIX, **defaults}, 10.0, 100 * S)
    with_odom = sim_bag.simulate(LAYOUT, {**HELIX, 'odom_rate': 25.0, 'host_motion': 'circle',
                                          'odom_yaw_drift': 0.01}, 10.0, 100 * S)
    assert same.odometry is None and len(with_odom.odometry) == 2 * 250
    for s in (same, with_odom):
        assert np.array_equal(s.ranges.stamp_ns, base.ranges.stamp_ns)
        assert np.array_equal(s.ranges.range, base.ranges.range)
        assert s.ranges.frame_ids() == base.ranges.frame_ids()
        assert np.array_equal(s.truth.position, base.truth.position)
        assert np.array_equal(s.truth.quaternion, base.truth.quaternion)
        assert np.array_equal(s.imu.acceleration, base.imu.acceleration)
    # The old four-value call still gives the same session.
    ranges, truth, imu, unknown = sim_bag.simulate_session(LAYOUT, HELIX, 10.0, 100 * S)
    assert np.array_equal(ranges.range, base.ranges.range) and unknown == []


@needs_rosbags
def test_the_sim_bag_tool_writes_both_odometry_topics_and_the_csv_twin(tmp_path, capsys):
    (tmp_path / 'csv').mkdir()
    params = sim_params_file(tmp_path, **HELIX, odom_rate=20.0, host_motion='circle',
                             tracked_frame='rover')
    code, out, err = run_cli(capsys, sim_bag, '--layout', ROOT / 'config/layout.yaml',
                             '--params', params, '--duration', '3', '--out', tmp_path / 'b',
                             '--csv-dir', tmp_path / 'csv')
    assert code == 0, err
    assert '120 odometry messages' in out and not err
    s = bag.read_bag(tmp_path / 'b')
    assert s.topics['host_odom'] == '/host/odom' and s.topics['tracked_odom'] == '/tracked/odom'
    frames = {(t, m.header.frame_id, m.child_frame_id) for t, _, m in
              raw_messages(tmp_path / 'b') if t.endswith('/odom')}
    assert frames == {('/host/odom', 'host_odom', 'host'),
                      ('/tracked/odom', 'rover_odom', 'rover')}
    twin = read_odometry_csv(tmp_path / 'csv/odometry.csv')
    assert np.array_equal(twin.t_ns, s.odometry.t_ns) and twin.frame == s.odometry.frame
    assert np.array_equal(twin.position, s.odometry.position)
    assert np.array_equal(twin.quaternion, s.odometry.quaternion)
    # A bad odometry parameter is refused in one line, naming it.
    bad = sim_params_file(tmp_path, 'bad.yaml', odom_rate=10.0, host_motion='figure8')
    code, out, err = run_cli(capsys, sim_bag, '--layout', ROOT / 'config/layout.yaml',
                             '--params', bad, '--out', tmp_path / 'z')
    assert code == 2 and 'host_motion' in err and err.count('\n') == 1


# ----------------------------------------------------------------------------- nodes
def make_replay(ros, **params):
    from rclpy.parameter import Parameter
    from uwb_relpose.ros.replay_ranges_node import ReplayRangesNode
    over = [Parameter(k, value=str(v) if isinstance(v, Path) else v) for k, v in params.items()]
    return ros.add(ReplayRangesNode(context=ros.context, parameter_overrides=over))


def test_replay_publishes_the_odometry_file_on_both_topics_in_time_order(tmp_path, ros):
    from nav_msgs.msg import Odometry
    from rclpy.node import Node
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Range
    from uwb_relpose.ros import node_common as nc
    from uwb_relpose.ros.replay_ranges_node import ODOM, RANGE

    ranges, odom = tmp_path / 'R.csv', tmp_path / 'O.csv'
    ranges.write_text('t,tag_id,anchor_id,range\n20.0,t0,a0,10.0\n20.1,t0,a1,10.0\n')
    odom.write_text(f'{HEADER}\n20.000000001,host,0,0,0,0,0,0,1\n'
                    '20.05,tracked,1.5,-2,0.25,0,0,0.6,0.8\n'
                    '20.1,host,0.1,0,0,0,0,0,2\n'
                    '20.2,tracked,0,0,0,0,0,0,0\n')                    # bad: skipped
    rec = ros.add(Node('recorder', context=ros.context))
    got = {'host': [], 'tracked': []}
    for robot, out in got.items():
        rec.create_subscription(Odometry, f'{robot}/odom', out.append, qos_profile_sensor_data)
    rec.create_subscription(Range, 'uwb/ranges', lambda m: None, qos_profile_sensor_data)
    # wait_for_subscribers counts uwb/ranges; start_delay gives the odometry subscriptions the
    # same time to match as the replay tests give host/imu.
    replay = make_replay(ros, ranges_file=ranges, odom_file=odom, restamp=False,
                         host_frame='deck', tracked_frame='robot2', wait_for_subscribers=1,
                         start_delay=0.5)
    # Scheduled with the other files: at 20.1 s the odometry before the range.
    at = replay.kinds[replay.stamps == 20 * S + 100_000_000].tolist()
    assert at == [ODOM, RANGE]
    assert ros.spin_until(lambda: replay.played, 10.0)
    assert ros.spin_until(lambda: len(got['host']) == 2 and len(got['tracked']) == 1, 3.0)
    assert replay.skipped_rows == 1 and replay.sent[ODOM] == 3 and replay.sent[RANGE] == 2
    host, tracked = got['host'], got['tracked'][0]
    assert [nc.to_nanoseconds(m.header.stamp) for m in host] == [20 * S + 1,
                                                                 20 * S + 100_000_000]
    assert host[0].header.frame_id == 'deck_odom' and host[0].child_frame_id == 'deck'
    assert tracked.header.frame_id == 'robot2_odom' and tracked.child_frame_id == 'robot2'
    assert nc.to_nanoseconds(tracked.header.stamp) == 20 * S + 50_000_000
    p, o = tracked.pose.pose.position, tracked.pose.pose.orientation
    assert [p.x, p.y, p.z, o.x, o.y, o.z, o.w] == [1.5, -2.0, 0.25, 0.0, 0.0, 0.6, 0.8]
    assert host[1].pose.pose.orientation.w == 1.0                  # normalised on reading
    assert not any(tracked.pose.covariance)


def sim_node(ros, params: dict, layout_params=True):
    from rclpy.parameter import Parameter
    from uwb_relpose.ros.sim_ranges_node import SimRangesNode
    base = LAYOUT.to_parameters() if layout_params else {}
    over = [Parameter(k, value=v) for k, v in {**base, **params}.items()]
    return ros.add(SimRangesNode(context=ros.context, parameter_overrides=over))


def test_sim_ranges_publishes_both_robots_odometry_that_composes_to_the_true_motion(ros):
    from nav_msgs.msg import Odometry
    from rclpy.node import Node
    from rclpy.qos import qos_profile_sensor_data
    from uwb_relpose.ros import node_common as nc

    sim = sim_node(ros, {'motion': 'circle', 'odom_rate': 20.0, 'odom_translation_noise': 0.0,
                         'odom_rotation_noise': 0.0, 'host_motion': 'circle',
                         'host_speed': 1.0, 'rate': 5.0})
    rec = ros.add(Node('recorder', context=ros.context))
    got = {'host': [], 'tracked': []}
    for robot, out in got.items():
        rec.create_subscription(Odometry, f'{robot}/odom', out.append, qos_profile_sensor_data)
    assert ros.spin_until(lambda: all(len(v) >= 12 for v in got.values()), 10.0)
    for robot, msgs in got.items():
        assert {(m.header.frame_id, m.child_frame_id) for m in msgs} == {
            (f'{robot}_odom', robot)}
    cfg = sim.odom_cfg
    motion = sim.robots[0].motion           # a circle: a pure function of time

    def world(msg):
        """Return the true (A, B) at the message's stamp (the simulation time)."""
        t = nc.to_seconds(msg.header.stamp) - sim.t0
        a = host_pose(cfg, t)
        return a, compose(*a, *motion.pose(t))

    # Messages 0 are lost while the subscriptions match: any later one serves as a reference.
    # With zero noise, odometry k seen from odometry j is the true world motion from j to k.
    for robot in ('host', 'tracked'):
        msgs = sorted(got[robot], key=lambda m: nc.to_nanoseconds(m.header.stamp))
        ref = msgs[0]
        ref_odom = nc.pose_arrays(ref.pose.pose)
        ref_world = world(ref)[0 if robot == 'host' else 1]
        for m in msgs[1:]:
            o = compose(*inverse(*ref_odom), *nc.pose_arrays(m.pose.pose))
            w = world(m)[0 if robot == 'host' else 1]
            want = compose(*inverse(*ref_world), *w)
            # The stamp is the node's float-seconds clock rounded to the ns, and float seconds
            # of Unix time have a 2.4e-7 s ulp: at ~1 m/s (the host's speed, the tracked
            # robot's circle) the poses agree to ~1e-6 m; 1e-5 holds that, while a stamp one
            # odometry period (50 ms) off would be ~5 cm out.
            assert np.abs(o[0] - want[0]).max() < 1e-5
            assert geometry.rotation_error(want[1], o[1]) < 1e-5
    assert sim.odom_sent >= 24                  # both robots' messages, as /diagnostics says


def test_sim_ranges_without_odom_rate_publishes_no_odometry(ros):
    plain = sim_node(ros, {})
    topics = {p.topic_name for p in plain.publishers}
    assert '/uwb/ranges' in topics and not any(t.endswith('/odom') for t in topics)
    assert not hasattr(plain, 'odom_timer')


def test_sim_ranges_with_several_robots_publishes_each_robots_odometry_under_its_name(ros):
    from nav_msgs.msg import Odometry
    from rclpy.node import Node
    from rclpy.qos import qos_profile_sensor_data

    fleet = {'anchor_ids': list(LAYOUT.anchor_ids),
             'anchor_positions': [float(v) for v in LAYOUT.anchors.ravel()],
             'robots': ['r1', 'r2'], 'odom_rate': 10.0}
    for r in ('r1', 'r2'):
        fleet[f'{r}.tag_ids'] = [f'{r}t{i}' for i in range(3)]
        fleet[f'{r}.tag_positions'] = [float(v) for v in LAYOUT.tags.ravel()]
    multi = sim_node(ros, fleet, layout_params=False)
    odom = sorted(p.topic_name for p in multi.publishers if p.topic_name.endswith('/odom'))
    # One host/odom for the fleet, each robot's tracked odometry under its name.
    assert odom == ['/host/odom', '/r1/tracked/odom', '/r2/tracked/odom']
    rec = ros.add(Node('recorder', context=ros.context))
    got = []
    rec.create_subscription(Odometry, 'r2/tracked/odom', got.append, qos_profile_sensor_data)
    assert ros.spin_until(lambda: len(got) >= 2, 10.0)
    assert got[-1].child_frame_id == 'r2' and got[-1].header.frame_id == 'r2_odom'


@pytest.mark.parametrize('name, value', [('host_motion', 'figure8'), ('odom_rate', -1.0)])
def test_a_bad_odometry_parameter_stops_sim_ranges_at_startup_in_one_line(ros, name, value):
    from uwb_relpose.ros import node_common as nc
    with pytest.raises(nc.StartupError, match=name) as err:
        sim_node(ros, {name: value})
    assert '\n' not in str(err.value)


def test_the_odometry_format_topics_and_replay_parameter_are_documented():
    text = (ROOT / 'doc/recorded_data.md').read_text()
    for word in ('### Odometry: `t,frame,x,y,z,qx,qy,qz,qw`', '`host_odom`, `tracked_odom`',
                 '| `odom_file` |', 'odometry.csv', '[--odom O.csv]', 'odom_sent'):
        assert word in text, word
