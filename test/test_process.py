"""
Process-level tests: colcon-build into a temporary folder and run the installed executables.

They run exactly what `ros2 run uwb_relpose <exe> --ros-args --params-file ...` runs on a ROS
machine: install/uwb_relpose/lib/uwb_relpose/<exe> with the installed config files.
"""

import os
from pathlib import Path
import shutil
import subprocess
import time

import numpy as np
import pytest

from ros_helpers import DOMAIN_ID, RosSession, stop_process

from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped  # noqa: I100
from scipy.stats import chi2

from uwb_relpose.core import geometry
from uwb_relpose.ros import node_common as nc, node_main as nm

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(shutil.which('colcon') is None, reason='colcon not installed')


@pytest.fixture(scope='module')
def install(colcon_install):
    """Return the fresh colcon install's prefix, checked for every executable and file."""
    prefix = colcon_install
    assert (prefix / 'uwb_relpose/share/ament_index/resource_index/packages/uwb_relpose').exists()
    for exe in ('sim_ranges', 'estimator', 'plan', 'monitor'):
        assert os.access(prefix / 'uwb_relpose/lib/uwb_relpose' / exe, os.X_OK), exe
    for f in ('package.xml', 'config/layout.yaml', 'config/sim_ranges.yaml',
              'config/estimator.yaml', 'config/sim_estimator.yaml', 'launch/demo_launch.py',
              'config/multi_robot.yaml', 'config/sim_ranges_consistency.yaml',
              'config/sim_ranges_odometry.yaml',
              'config/uwb_relpose.rviz', 'launch/multi_robot_launch.py'):
        assert (prefix / 'uwb_relpose/share/uwb_relpose' / f).exists(), f
    return prefix


def start(install, exe, *params, domain=DOMAIN_ID + 1):
    """Start an installed executable with params files, the way `ros2 run` does."""
    share = install / 'uwb_relpose/share/uwb_relpose/config'
    args = []
    for p in params:
        args += ['--params-file', str(p if os.path.isabs(p) else share / p)]
    script = f'source {install}/setup.bash && exec {install}/uwb_relpose/lib/uwb_relpose/{exe} ' \
        '"$@"'
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    return subprocess.Popen(['bash', '-c', script, exe, '--ros-args', *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_installed_nodes_expose_the_design_topics_with_their_types(install):
    procs = [start(install, 'sim_ranges', 'layout.yaml', 'sim_ranges.yaml', domain=DOMAIN_ID + 1),
             start(install, 'estimator', 'layout.yaml', 'estimator.yaml', 'sim_estimator.yaml',
                   domain=DOMAIN_ID + 1)]
    ros = RosSession(domain_id=DOMAIN_ID + 1)
    try:
        probe = ros.add(nc_node(ros, 'graph_probe'))
        want = {'/uwb/ranges': 'sensor_msgs/msg/Range',
                '/uwb/pose': 'geometry_msgs/msg/PoseWithCovarianceStamped',
                '/uwb/ground_truth': 'geometry_msgs/msg/PoseStamped',
                '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray'}

        def seen():
            topics = dict(probe.get_topic_names_and_types())
            return all(want[t] in topics.get(t, []) for t in want)
        assert ros.spin_until(seen, 20.0), probe.get_topic_names_and_types()
        assert ros.spin_until(lambda: probe.count_publishers('/uwb/pose') == 1
                              and probe.count_subscribers('/uwb/ranges') == 1, 10.0)
        assert ros.spin_until(lambda: {'sim_ranges', 'estimator'} <= {
            n for n, _ in probe.get_node_names_and_namespaces()}, 10.0)
        # The node that held each process's participant during its imports is gone once the
        # real node runs (and, named with a leading underscore, was hidden from `ros2 node list`).
        assert nm.BOOT_NODE_NAME.startswith('_')
        assert ros.spin_until(lambda: nm.BOOT_NODE_NAME not in {
            n for n, _ in probe.get_node_names_and_namespaces()}, 10.0), \
            probe.get_node_names_and_namespaces()
    finally:
        ros.close()
        for p in procs:
            stop_process(p)
    for p in procs:
        assert p.returncode in (0, -2), p.stderr.read()


def nc_node(ros, name):
    from rclpy.node import Node
    return Node(name, context=ros.context)


def test_errors_agree_with_the_published_covariance_over_100_poses(install, tmp_path):
    # Burst schedule: every pair of an epoch is measured at one instant, so the truth at the
    # pose's stamp is exact; at 6 m the likelihood is unimodal, the regime where the CRLB is
    # the covariance of the estimator (at 10 m a few percent of epochs find a second minimum).
    override = tmp_path / 'override.yaml'
    override.write_text('sim_ranges:\n  ros__parameters:\n    schedule: burst\n    rate: 12.5\n'
                        '    radius: 6.0\n    seed: 7\n')
    domain = DOMAIN_ID + 2
    procs = [start(install, 'sim_ranges', 'layout.yaml', 'sim_ranges.yaml', override,
                   domain=domain),
             start(install, 'estimator', 'layout.yaml', 'estimator.yaml', 'sim_estimator.yaml',
                   domain=domain)]
    ros = RosSession(domain_id=domain)
    truth, poses = {}, []
    try:
        node = ros.add(nc_node(ros, 'nees_probe'))
        node.create_subscription(PoseStamped, 'uwb/ground_truth', lambda m: truth.__setitem__(
            (m.header.stamp.sec, m.header.stamp.nanosec), m), 500)
        node.create_subscription(PoseWithCovarianceStamped, 'uwb/pose', poses.append, 500)

        def matched():
            return sum((m.header.stamp.sec, m.header.stamp.nanosec) in truth
                       for m in poses[10:])
        # Until 100 poses (after the first 10, which may still be converging) have their
        # truth: a truth message can be missed while the probe's subscription is still being
        # matched, so a fixed count of poses is not enough on a loaded machine.
        assert ros.spin_until(lambda: matched() >= 100, 90.0), \
            f'only {matched()} of {len(poses)} poses matched a ground-truth stamp'
    finally:
        ros.close()
        for p in procs:
            stop_process(p)
    nees = []
    for msg in poses[10:]:                      # the first epochs may still be converging
        key = (msg.header.stamp.sec, msg.header.stamp.nanosec)
        if key not in truth:
            continue
        t_pos, t_rot = nc.pose_arrays(truth[key].pose)
        pos, rot = nc.pose_arrays(msg.pose.pose)
        cov = np.array(msg.pose.covariance).reshape(6, 6)
        # Wire convention (doc/design.md): position and left rotation errors in the host frame.
        err = np.concatenate([pos - t_pos, geometry.so3_log(rot @ t_rot.T)])
        nees.append(err @ np.linalg.solve(cov, err))
    n = len(nees)
    # A consistent estimator's NEES sum is chi-square with 6n dof; two-sided 99.9% bounds.
    lo, hi = chi2.ppf([0.0005, 0.9995], 6 * n)
    assert lo <= np.sum(nees) <= hi, (np.mean(nees), lo / n, hi / n)


def test_installed_executable_exits_with_one_line_on_a_bad_layout(install, tmp_path):
    bad = tmp_path / 'bad.yaml'
    bad.write_text('/**:\n  ros__parameters:\n    tag_ids: [t0, t1, t2]\n'
                   '    tag_positions: [0.0, 0.0, 0.0, 1.0, 0.0]\n'
                   '    anchor_ids: [a0, a1, a2, a3]\n'
                   '    anchor_positions: [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0,'
                   ' 0.0, 1.0]\n')
    for exe in ('estimator', 'sim_ranges'):
        proc = start(install, exe, bad)
        try:
            _, err = proc.communicate(timeout=30)
        finally:
            stop_process(proc)
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert proc.returncode == 2, err
        assert len(lines) == 1 and 'tag_positions' in lines[0] and 'multiple of 3' in lines[0]


@pytest.mark.parametrize('options', [[], ['--odometry']], ids=['epoch', 'odometry'])
def test_demo_tool_runs_and_prints_errors_beside_the_crlb(options):
    env = dict(os.environ, UWB_RELPOSE_SKIP_BUILD='1', ROS_DOMAIN_ID=str(DOMAIN_ID + 3))
    if not (ROOT / 'install/setup.bash').exists():
        pytest.skip('tools/demo.sh needs the in-tree build made by tools/env.sh')
    t0 = time.monotonic()
    out = subprocess.run(['bash', str(ROOT / 'tools/demo.sh'), *options, '4'], env=env,
                         capture_output=True, text=True, timeout=90)
    assert out.returncode == 0, out.stdout + out.stderr
    assert 'crlb_pos[m]' in out.stdout and 'summary:' in out.stdout
    assert time.monotonic() - t0 < 60


def test_three_robots_in_one_estimator_each_agree_with_their_published_covariance(install):
    # The consistency override (burst ranging at 6 m) as in the single-robot test above; the
    # three robots share the one uwb/ranges topic and one estimator process.
    domain = DOMAIN_ID + 4
    procs = [start(install, 'sim_ranges', 'multi_robot.yaml', 'sim_ranges.yaml',
                   'sim_ranges_consistency.yaml', domain=domain),
             start(install, 'estimator', 'multi_robot.yaml', 'estimator.yaml',
                   'sim_estimator.yaml', domain=domain)]
    robots = ('robot1', 'robot2', 'robot3')
    ros = RosSession(domain_id=domain)
    truth = {r: {} for r in robots}
    poses = {r: [] for r in robots}
    try:
        node = ros.add(nc_node(ros, 'fleet_probe'))
        for r in robots:
            node.create_subscription(
                PoseStamped, f'{r}/uwb/ground_truth',
                lambda m, r=r: truth[r].__setitem__((m.header.stamp.sec,
                                                     m.header.stamp.nanosec), m), 500)
            node.create_subscription(PoseWithCovarianceStamped, f'{r}/uwb/pose',
                                     poses[r].append, 500)
        assert ros.spin_until(lambda: all(len(poses[r]) >= 130 for r in robots), 90.0), \
            {r: len(v) for r, v in poses.items()}
        assert node.count_publishers('/robot2/uwb/pose') == 1
        assert node.count_publishers('/uwb/pose') == 0        # no unprefixed pose with robots
    finally:
        ros.close()
        for p in procs:
            stop_process(p)
    for r in robots:
        nees = []
        for msg in poses[r][10:]:              # the first epochs may still be converging
            key = (msg.header.stamp.sec, msg.header.stamp.nanosec)
            if key not in truth[r]:
                continue
            t_pos, t_rot = nc.pose_arrays(truth[r][key].pose)
            pos, rot = nc.pose_arrays(msg.pose.pose)
            cov = np.array(msg.pose.covariance).reshape(6, 6)
            assert msg.header.frame_id == 'host'
            err = np.concatenate([pos - t_pos, geometry.so3_log(rot @ t_rot.T)])
            nees.append(err @ np.linalg.solve(cov, err))
        n = len(nees)
        assert n >= 100, f'{r}: only {n} poses matched a ground-truth stamp'
        # Chi-square with 6n dof for a consistent estimator; two-sided 99.9% bounds.
        lo, hi = chi2.ppf([0.0005, 0.9995], 6 * n)
        assert lo <= np.sum(nees) <= hi, (r, np.mean(nees), lo / n, hi / n)


def test_demo_tool_with_three_robots_prints_one_error_line_per_robot():
    env = dict(os.environ, UWB_RELPOSE_SKIP_BUILD='1', ROS_DOMAIN_ID=str(DOMAIN_ID + 5))
    if not (ROOT / 'install/setup.bash').exists():
        pytest.skip('tools/demo.sh needs the in-tree build made by tools/env.sh')
    out = subprocess.run(['bash', str(ROOT / 'tools/demo.sh'), '--robots', '3', '3'], env=env,
                         capture_output=True, text=True, timeout=90)
    assert out.returncode == 0, out.stdout + out.stderr
    lines = out.stdout.splitlines()
    for r in ('robot1', 'robot2', 'robot3'):
        assert any(ln.split()[1:2] == [r] for ln in lines if ln[:5].strip()[:1].isdigit()), r
        assert any(ln.startswith(f'summary {r}: ') for ln in lines), r


def test_demo_tool_refuses_an_unsupported_robot_count():
    env = dict(os.environ, UWB_RELPOSE_SKIP_BUILD='1')
    out = subprocess.run(['bash', str(ROOT / 'tools/demo.sh'), '--robots', '5', '3'], env=env,
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 2 and '--robots must be 1 or 3' in out.stderr


def _participant_output(profile: Path) -> str:
    """Return what a fresh process creating one ROS participant with profile prints."""
    import sys
    env = dict(os.environ, FASTRTPS_DEFAULT_PROFILES_FILE=str(profile),
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', ROS_DOMAIN_ID=str(DOMAIN_ID))
    code = "import rclpy; rclpy.init(); rclpy.create_node('profile_check'); print('ok')"
    out = subprocess.run([sys.executable, '-c', code], env=env, capture_output=True, text=True,
                         timeout=60)
    return out.stdout + out.stderr


@pytest.mark.skipif(os.environ.get('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp') !=
                    'rmw_fastrtps_cpp', reason='a Fast DDS profile (another RMW is selected)')
def test_installed_fastdds_profile_announces_every_half_second_and_loads_cleanly(
        install, tmp_path):
    import xml.etree.ElementTree as ET
    path = install / 'uwb_relpose/share/uwb_relpose/config/fastdds_discovery.xml'
    ns = {'p': 'http://www.eprosima.com'}
    profile = ET.parse(path).getroot().find('p:participant', ns)
    assert profile.get('is_default_profile') == 'true'
    lease = profile.find('p:rtps/p:builtin/p:discovery_config/p:leaseAnnouncement', ns)
    period = int(lease.find('p:sec', ns).text) + 1e-9 * int(lease.find('p:nanosec', ns).text)
    assert period == 0.5
    # Fast DDS reads the file when a participant is created and reports a bad one (XMLPARSER
    # Error, on stdout) but goes on with its defaults: only clean output shows it was used.
    out = _participant_output(path)
    assert out.strip().splitlines()[-1] == 'ok' and 'Error' not in out, out
    bad = tmp_path / 'bad.xml'
    bad.write_text(path.read_text().replace('<sec>0</sec>', '<sec>soon</sec>'))
    assert 'Error' in _participant_output(bad)          # the check above can see a bad one
