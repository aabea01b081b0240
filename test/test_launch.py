"""
The launch files: what they start, where they read their parameters, and how they stop.

The first tests need no launch package: they load the launch files with stand-ins of `launch`
and `launch_ros` and read the actions they return. The others run launch/demo_launch.py the
way `ros2 launch uwb_relpose demo_launch.py` does (a LaunchService in a subprocess, with the
package colcon-built into a temporary folder) and watch the ROS graph it makes. They need the
ROS 2 `launch` and `launch_ros` packages (not on PyPI: a system ROS 2 Jazzy has them) and are
skipped without them.
"""

import contextlib
import importlib.util
import os
from pathlib import Path
import re
import signal
import subprocess
import sys
import time
import types

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
STARTUP = 90.0      # s: deadline for the first pose of a fresh launch (warm kernel cache)
SERVICE = 30.0      # s: deadline for a parameter service to appear and answer
STOP = 60.0         # s: deadline for the launch to end (its SIGINT-SIGTERM-SIGKILL escalation)
NO_LAUNCH = ('the ROS 2 launch and launch_ros packages are not importable (they are not on '
             'PyPI; source a ROS 2 Jazzy installation to run the launch tests)')


def require_launch():
    """Skip unless the ROS 2 `launch` and `launch_ros` packages are importable."""
    launch = pytest.importorskip('launch', reason=NO_LAUNCH)
    pytest.importorskip('launch_ros', reason=NO_LAUNCH)
    # From the repository's root, its launch/ folder imports as an empty namespace package.
    if not hasattr(launch, 'LaunchService'):
        pytest.skip(NO_LAUNCH)
    return launch


# ---------------------------------------------------------------------------------------------
# The launch files read with stand-ins of launch and launch_ros (no launch package needed).

class Entity:
    """Stand-in of any launch class: keeps the arguments it was made with."""

    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs

    def __repr__(self):
        return f'{type(self).__name__}({self.args!r}, {self.kwargs!r})'


class LaunchConfiguration(Entity):
    """Stand-in of launch.substitutions.LaunchConfiguration."""

    def perform(self, context):
        """Return the argument's value in the stand-in context."""
        return context.launch_configurations[self.args[0]]


class IfCondition(Entity):
    """Stand-in of launch.conditions.IfCondition, with the values launch accepts."""

    def evaluate(self, context):
        """Return whether the condition's value is true; raise as launch does on others."""
        value = self.args[0].perform(context).strip().lower()
        if value not in ('true', '1', 'false', '0'):
            raise ValueError(f'invalid condition value {value!r}')
        return value in ('true', '1')


class StandInModule(types.ModuleType):
    """A module whose every name not given is a new Entity subclass of that name."""

    def __init__(self, name, **names):
        super().__init__(name)
        self.__dict__.update(names)

    def __getattr__(self, attr):
        if attr.startswith('__'):
            raise AttributeError(attr)
        cls = type(attr, (Entity,), {})
        setattr(self, attr, cls)
        return cls


def load_with_stand_ins(monkeypatch, tmp_path, name, rviz2_prefix=None):
    """Import launch/<name> against stand-ins; rviz2_prefix: where rviz2 is (None: absent)."""
    packages = pytest.importorskip('ament_index_python.packages')
    for mod in ('launch', 'launch.actions', 'launch.conditions', 'launch.substitutions',
                'launch_ros', 'launch_ros.actions'):
        monkeypatch.setitem(sys.modules, mod, StandInModule(
            mod, LaunchConfiguration=LaunchConfiguration, IfCondition=IfCondition))

    def prefix(package):
        if package == 'rviz2' and rviz2_prefix is not None:
            return str(rviz2_prefix)
        raise packages.PackageNotFoundError(f"package '{package}' not found")
    monkeypatch.setattr(packages, 'get_package_prefix', prefix)
    monkeypatch.setattr(packages, 'get_package_share_directory',
                        lambda package: str(tmp_path / 'share' / package))
    spec = importlib.util.spec_from_file_location(f'stand_in_{Path(name).stem}',
                                                  ROOT / 'launch' / name)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def started(module, **arguments):
    """Return the top-level actions, and the actions that run (conditions, opaque functions)."""
    desc = module.generate_launch_description()
    top = list(desc.args[0])
    context = types.SimpleNamespace(launch_configurations={
        e.args[0]: e.kwargs.get('default_value') for e in top
        if type(e).__name__ == 'DeclareLaunchArgument'})
    context.launch_configurations.update(arguments)
    actions = []
    for entity in top:
        condition = entity.kwargs.get('condition')
        if condition is not None and not condition.evaluate(context):
            continue
        actions.append(entity)
        if type(entity).__name__ == 'OpaqueFunction':
            actions += entity.kwargs['function'](context) or []
    return top, actions


def nodes(actions, package=None):
    """Return the Node actions among actions, {executable: node}, of one package if given."""
    return {a.kwargs['executable']: a for a in actions if type(a).__name__ == 'Node'
            and package in (None, a.kwargs['package'])}


def fake_rviz2(tmp_path, executable=True):
    """Return an install prefix holding the rviz2 package (with its executable if asked)."""
    libexec = tmp_path / 'rviz2_prefix' / 'lib' / 'rviz2'
    libexec.mkdir(parents=True)
    if executable:
        (libexec / 'rviz2').write_text('#!/bin/sh\n')
        (libexec / 'rviz2').chmod(0o755)
    return libexec.parents[1]


@pytest.mark.parametrize('case', ['rviz2 package missing', 'rviz2 executable missing'])
def test_multi_robot_launch_without_rviz2_warns_and_starts_the_nodes_without_it(
        monkeypatch, tmp_path, case):
    # A Node of a package that is not installed raises inside the launch, which then exits 1
    # and can leave the nodes started beside it running, orphaned.
    where = None if case == 'rviz2 package missing' else fake_rviz2(tmp_path, executable=False)
    module = load_with_stand_ins(monkeypatch, tmp_path, 'multi_robot_launch.py', where)
    top, actions = started(module, rviz='true')
    assert not [a for a in actions if 'rviz2' in repr(a) and type(a).__name__ != 'LogInfo'], \
        actions
    warnings = [a.kwargs['msg'] for a in actions if type(a).__name__ == 'LogInfo']
    assert len(warnings) == 1 and 'rviz2 is not installed' in warnings[0]
    assert 'sudo apt install ros-jazzy-rviz2' in warnings[0]
    assert set(nodes(actions, 'uwb_relpose')) == {'sim_ranges', 'estimator'}
    # rviz is decided before any node is started: should its check raise, nothing runs yet.
    kinds = [type(e).__name__ for e in top]
    assert kinds.index('OpaqueFunction') < kinds.index('Node')


def test_multi_robot_launch_starts_rviz2_when_installed_and_asked_for(monkeypatch, tmp_path):
    module = load_with_stand_ins(monkeypatch, tmp_path, 'multi_robot_launch.py',
                                 fake_rviz2(tmp_path))
    _, actions = started(module, rviz='true')
    rviz = nodes(actions, 'rviz2')
    assert list(rviz) == ['rviz2'], actions
    arguments = rviz['rviz2'].kwargs['arguments']
    assert arguments[0] == '-d' and arguments[1].args == ('rviz_config',)
    assert not [a for a in actions if type(a).__name__ == 'LogInfo']
    _, actions = started(module)                        # rviz defaults to false
    assert not nodes(actions, 'rviz2') and not [a for a in actions
                                                if type(a).__name__ == 'LogInfo']


@pytest.mark.parametrize('name', ['demo_launch.py', 'multi_robot_launch.py'])
def test_launch_files_require_both_nodes_and_pass_the_sim_estimator_params_last(
        monkeypatch, tmp_path, name):
    module = load_with_stand_ins(monkeypatch, tmp_path, name)
    _, actions = started(module)
    ours = nodes(actions, 'uwb_relpose')
    assert set(ours) == {'sim_ranges', 'estimator'}
    for node in ours.values():
        # on_exit=Shutdown(): the ROS 2 form of a required node (ROS 1 required="true").
        assert type(node.kwargs.get('on_exit')).__name__ == 'Shutdown', node
    files = [p.args[0] for p in ours['estimator'].kwargs['parameters']
             if isinstance(p, LaunchConfiguration)]
    assert files == ['layout', 'estimator_params', 'sim_estimator_params']
    files = [p.args[0] for p in ours['sim_ranges'].kwargs['parameters']]
    assert files == ['layout', 'sim_params']


# ---------------------------------------------------------------------------------------------
# demo_launch.py run by a LaunchService, as `ros2 launch` runs it.

# Runs in the subprocess: build the description from the launch file (importlib) and run it
# with the launch arguments, as ros2launch.api.launch_a_launch_file does.
RUNNER = """
import importlib.util
import sys

import launch
from launch import LaunchDescriptionSource
from launch.actions import IncludeLaunchDescription

path, arguments = sys.argv[1], sys.argv[2:]
spec = importlib.util.spec_from_file_location('demo_launch', path)
module = importlib.util.module_from_spec(spec)
spec.loader.exec_module(module)
description = module.generate_launch_description()
service = launch.LaunchService(argv=arguments, noninteractive=True)
service.include_launch_description(launch.LaunchDescription([IncludeLaunchDescription(
    LaunchDescriptionSource(description, location=path),
    launch_arguments=[tuple(a.split(':=', 1)) for a in arguments])]))
sys.exit(service.run())
"""


@pytest.fixture(scope='module')
def install(request):
    """Return the fresh colcon install's prefix (launch and /proc needed, checked first)."""
    require_launch()
    if not sys.platform.startswith('linux'):
        pytest.skip('the leftover-process check reads /proc')
    prefix = request.getfixturevalue('colcon_install')
    assert (prefix / 'uwb_relpose/share/uwb_relpose/launch/demo_launch.py').exists()
    return prefix


def session_processes(sid):
    """Return {pid: command line} of the live processes of session sid (from /proc)."""
    found = {}
    for entry in os.listdir('/proc'):
        if not entry.isdigit():
            continue
        try:
            stat = Path('/proc', entry, 'stat').read_text()
            cmdline = Path('/proc', entry, 'cmdline').read_bytes()
        except OSError:                     # gone meanwhile
            continue
        fields = stat[stat.rindex(')') + 2:].split()      # state ppid pgrp session ...
        if int(fields[3]) == sid and fields[0] not in 'ZX':
            found[int(entry)] = cmdline.replace(b'\0', b' ').decode(errors='replace')
    return found


def wait_until(predicate, timeout):
    """Poll predicate until true or the deadline; return its last value."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return bool(predicate())


class LaunchRun:
    """demo_launch.py in a LaunchService subprocess, in a session of its own."""

    def __init__(self, prefix, domain, folder, *arguments):
        launch_file = prefix / 'uwb_relpose/share/uwb_relpose/launch/demo_launch.py'
        env = dict(os.environ, ROS_DOMAIN_ID=str(domain),
                   ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', ROS_LOG_DIR=str(folder / 'ros_log'))
        self.log = folder / 'launch.log'
        with self.log.open('w') as out:
            # The session holds everything the launch starts, so that what it leaves is seen.
            self.proc = subprocess.Popen(
                ['bash', '-c', f'source {prefix}/setup.bash && exec "$@"', 'launch',
                 sys.executable, '-c', RUNNER, str(launch_file), *arguments],
                env=env, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                start_new_session=True)

    def output(self):
        """Return the launch's output so far."""
        return self.log.read_text(errors='replace')

    def processes(self):
        """Return {pid: command line} of the launch and all it started that still run."""
        return session_processes(self.proc.pid)

    def node_pid(self, exe):
        """Return the pid of the running installed executable exe."""
        pids = [pid for pid, cmd in self.processes().items()
                if f'/lib/uwb_relpose/{exe} ' in cmd]
        assert len(pids) == 1, self.processes()
        return pids[0]

    def wait(self, timeout=STOP):
        """Wait for the launch to end by itself; return its exit code."""
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            pytest.fail(f'the launch did not end within {timeout} s:\n{self.output()}')

    def interrupt(self):
        """Send SIGINT (Ctrl-C) to the launch process alone; return its exit code."""
        self.proc.send_signal(signal.SIGINT)
        return self.wait()

    def assert_nothing_left(self):
        """Check that no process the launch started outlives it."""
        assert self.proc.poll() is not None
        assert wait_until(lambda: not self.processes(), 10.0), \
            f'left running: {self.processes()}\n{self.output()}'

    def close(self):
        """End whatever is left (after a failure): the session's processes, by pid."""
        for pid in self.processes():
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        if self.proc.poll() is None:
            self.proc.wait(timeout=10)


def pose_counter(ros, topic):
    """Subscribe to topic in a new probe node; return the list the poses are appended to."""
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.node import Node
    node = ros.add(Node('launch_probe', context=ros.context))
    poses = []
    node.create_subscription(PoseWithCovarianceStamped, topic, poses.append, 50)
    return node, poses


def get_parameter(ros, probe, node_name, name):
    """Return the value of a parameter of a running node, through its service."""
    from rcl_interfaces.srv import GetParameters
    from rclpy.parameter import parameter_value_to_python
    client = probe.create_client(GetParameters, f'{node_name}/get_parameters')
    assert ros.spin_until(client.service_is_ready, SERVICE), f'no {node_name}/get_parameters'
    future = client.call_async(GetParameters.Request(names=[name]))
    assert ros.spin_until(future.done, SERVICE), f'{node_name}/get_parameters did not answer'
    return parameter_value_to_python(future.result().values[0])


def file_value(name, node, parameter):
    """Return a parameter's value in config/<name>, keyed /**/<node>."""
    doc = yaml.safe_load((ROOT / 'config' / name).read_text())
    return doc[f'/**/{node}']['ros__parameters'][parameter]


@contextlib.contextmanager
def running_demo(install, tmp_path, domain, namespace=''):
    """Yield the demo (in namespace) and a probe once its poses arrive; end both after."""
    from ros_helpers import RosSession      # sets the network-safe environment; needs rclpy
    arguments = [f'namespace:={namespace}'] if namespace else []
    run = LaunchRun(install, domain, tmp_path, *arguments)
    ros = None
    try:
        ros = RosSession(domain_id=domain)
        topic = f'/{namespace}/uwb/pose' if namespace else '/uwb/pose'
        probe, poses = pose_counter(ros, topic)
        assert ros.spin_until(lambda: len(poses) >= 3 or run.proc.poll() is not None,
                              STARTUP), f'{len(poses)} poses on {topic} in {STARTUP} s:\n' \
            f'{run.output()}'
        assert len(poses) >= 3, f'the launch ended (exit {run.proc.returncode}):\n{run.output()}'
        commands = ' | '.join(run.processes().values())
        for exe in ('sim_ranges', 'estimator'):        # the leftover check can see them
            assert f'/lib/uwb_relpose/{exe} ' in commands, commands
        yield run, ros, probe
    finally:
        if ros is not None:
            ros.close()
        run.close()


def test_demo_launch_publishes_poses_and_leaves_nothing_running_after_ctrl_c(install,
                                                                             tmp_path):
    from ros_helpers import DOMAIN_ID
    with running_demo(install, tmp_path, DOMAIN_ID + 6) as (run, ros, probe):
        assert get_parameter(ros, probe, '/estimator', 'link_bias_sigma') == \
            file_value('sim_estimator.yaml', 'estimator', 'link_bias_sigma')
        assert run.interrupt() == 0, run.output()
        run.assert_nothing_left()
        assert 'Caught exception' not in run.output(), run.output()


def test_demo_launch_in_a_namespace_applies_the_params_files_there(install, tmp_path):
    from ros_helpers import DOMAIN_ID
    from uwb_relpose.data.sim import MotionConfig
    from uwb_relpose.tracking.tracker import TrackerConfig
    # Values of the files that differ from the nodes' declared defaults: seen on the nodes,
    # they show that the file sections keyed /**/<node> reached /robot2/<node>.
    bias = file_value('sim_estimator.yaml', 'estimator', 'link_bias_sigma')
    motion = file_value('sim_ranges.yaml', 'sim_ranges', 'motion')
    assert bias != TrackerConfig().link_bias_sigma and motion != MotionConfig().motion
    with running_demo(install, tmp_path, DOMAIN_ID + 7, 'robot2') as (run, ros, probe):
        assert probe.count_publishers('/uwb/pose') == 0     # nothing outside the namespace
        assert get_parameter(ros, probe, '/robot2/estimator', 'link_bias_sigma') == bias
        assert get_parameter(ros, probe, '/robot2/sim_ranges', 'motion') == motion
        assert run.interrupt() == 0, run.output()
        run.assert_nothing_left()


def test_demo_launch_ends_when_a_required_node_dies(install, tmp_path):
    from ros_helpers import DOMAIN_ID
    with running_demo(install, tmp_path, DOMAIN_ID + 8) as (run, _, _):
        os.kill(run.node_pid('estimator'), signal.SIGKILL)
        run.wait()                      # by itself: it stops sim_ranges and ends
        run.assert_nothing_left()
        assert re.search(r'process\[estimator-\d+\] was required', run.output()), run.output()
