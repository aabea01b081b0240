"""The executables' start: participant first (ros.node_main), a lazy package namespace."""

import os
from pathlib import Path
import subprocess
import sys

import pytest

import ros_helpers  # noqa: F401 (first: the network-safe env, and a skip without rclpy)

import uwb_relpose  # noqa: I100
from uwb_relpose.ros import node_main

HEAVY = ('numpy', 'scipy', 'numba')
ROOT = Path(__file__).resolve().parents[1]


def _modules_after(statement: str) -> set:
    """Return the heavy modules a fresh interpreter has loaded after running `statement`."""
    code = f'import sys\n{statement}\nprint(" ".join(m for m in {HEAVY!r} if m in sys.modules))'
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    return set(out.stdout.split())


def test_the_entry_module_imports_no_numerics_before_the_participant_exists():
    # Everything node_main imports comes before the node, so before the DDS participant: a
    # numpy/scipy/numba import here would delay the participant by up to a second again.
    assert _modules_after('import uwb_relpose.ros.node_main') == set()
    assert _modules_after('import uwb_relpose') == set()
    # The check itself can see an import: the lazy names do load the numerics.
    assert _modules_after('from uwb_relpose import estimate_pose') == set(HEAVY)


def test_every_public_name_resolves_lazily_and_unknown_names_fail_as_usual():
    for name in uwb_relpose.__all__:
        value = getattr(uwb_relpose, name)
        assert getattr(value, '__name__', name) == name
        assert name in dir(uwb_relpose)
    from uwb_relpose.core import solver
    assert uwb_relpose.estimate_pose is solver.estimate_pose
    with pytest.raises(AttributeError, match='no_such_name'):
        uwb_relpose.no_such_name  # noqa: B018


@pytest.mark.parametrize('exe', sorted(node_main.NODES))
def test_each_executable_runs_the_node_class_of_its_name_through_node_main(exe, monkeypatch):
    # The class is named by a string, imported only at start-up: a typo would show only when
    # the node runs, so each entry point is followed here to the class it would start.
    ran = []
    monkeypatch.setattr(node_main, 'run_node',
                        lambda spec, args, **kw: ran.append((spec, args)) or 7)
    assert getattr(node_main, exe)(['--ros-args']) == 7
    assert ran == [(node_main.NODES[exe], ['--ros-args'])]
    assert node_main.load_class(node_main.NODES[exe]).NODE_NAME == exe
    setup = (ROOT / 'setup.py').read_text()
    assert f"'{exe} = uwb_relpose.ros.node_main:{exe}'" in setup


def test_a_signal_during_a_long_start_up_ends_the_node_at_once_and_cleanly():
    # A node whose construction takes long (a cold-cache kernel compile takes about a minute)
    # and receives SIGINT meanwhile: the start-up is cut short, the exit is clean (code 0),
    # and the caller's own signal handler is back afterwards.
    code = """if True:
        import os, signal, time
        from rclpy.node import Node
        from uwb_relpose.ros import node_main
        built = []

        class SlowStart(Node):
            NODE_NAME = 'slow_start'

            def __init__(self):
                super().__init__(self.NODE_NAME)
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(30)
                built.append(True)

        def mine(*_):
            pass

        signal.signal(signal.SIGINT, mine)
        rc = node_main.run_node(SlowStart, [])
        print('built' if built else 'interrupted', rc, signal.getsignal(signal.SIGINT) is mine)
    """
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ['interrupted', '0', 'True'], out.stdout + out.stderr
    assert 'Traceback' not in out.stderr, out.stderr


def test_a_home_without_a_writable_log_directory_logs_to_a_temporary_one(tmp_path):
    # rcl refuses to start when its default log directory (~/.ros/log) cannot be made, as
    # under a read-only home. Here HOME lies below a regular file, which no user (root
    # included) can make a directory in; the node still starts, and says where it logs.
    blocker = tmp_path / 'file'
    blocker.write_text('')
    code = """if True:
        from rclpy.node import Node
        from uwb_relpose.ros import node_main

        class Once(Node):
            NODE_NAME = 'log_dir_probe'

            def __init__(self):
                super().__init__(self.NODE_NAME)
                self.get_logger().info('started')

            def finished(self):
                return True

        print(node_main.run_node(Once, []))
    """
    env = {k: v for k, v in os.environ.items() if k not in ('ROS_LOG_DIR', 'ROS_HOME')}
    env.update(HOME=str(blocker / 'home'), TMPDIR=str(tmp_path))
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=120, env=env)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ['0'], out.stdout + out.stderr
    lines = [x for x in out.stderr.splitlines() if 'is not writable' in x]
    assert len(lines) == 1 and str(tmp_path) in lines[0], out.stderr
    assert list(tmp_path.glob('uwb_relpose_ros_log_*/*')), 'nothing was logged there'
