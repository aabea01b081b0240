"""UWB_RELPOSE_REQUIRE_ROS=1 (set by .ci/run) turns skipped ROS tests into failures."""

import importlib.util
import os
from pathlib import Path
import shutil
import subprocess
import sys

import pytest

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
WIRE_TEST = ('from ros_helpers import RosSession\n\n\n'
             'def test_opens_a_session():\n    RosSession().close()\n')
PURE_TEST = 'def test_pure():\n    assert True\n'


def run_suite(tmp_path: Path, body: str, require: bool, hide_rclpy: bool):
    """Run pytest on a one-file suite beside copies of this suite's conftest and ros_helpers."""
    suite = tmp_path / 'suite'
    suite.mkdir()
    for name in ('conftest.py', 'ros_helpers.py'):
        shutil.copy(HERE / name, suite / name)
    (suite / 'test_probe.py').write_text(body)
    (suite / 'test_core.py').write_text(PURE_TEST)       # a run always has some core test
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    env.pop('UWB_RELPOSE_REQUIRE_ROS', None)
    if require:
        env['UWB_RELPOSE_REQUIRE_ROS'] = '1'
    if hide_rclpy:
        # A package named rclpy that fails to import shadows the real one: "rclpy missing".
        fake = tmp_path / 'no_ros' / 'rclpy'
        fake.mkdir(parents=True)
        (fake / '__init__.py').write_text("raise ImportError('simulated: no rclpy here')\n")
        env['PYTHONPATH'] = os.pathsep.join([str(fake.parent), env.get('PYTHONPATH', '')])
    return subprocess.run([sys.executable, '-m', 'pytest', '-q', '-p', 'no:cacheprovider',
                           '-rs', str(suite)], cwd=suite, env=env, capture_output=True,
                          text=True, timeout=120)


def test_without_the_flag_a_missing_rclpy_skips(tmp_path):
    run = run_suite(tmp_path, WIRE_TEST, require=False, hide_rclpy=True)
    assert run.returncode == 0, run.stdout + run.stderr
    assert '1 passed, 1 skipped' in run.stdout and 'rclpy not importable' in run.stdout


def test_with_the_flag_a_missing_rclpy_fails(tmp_path):
    run = run_suite(tmp_path, WIRE_TEST, require=True, hide_rclpy=True)
    assert run.returncode != 0
    assert 'UWB_RELPOSE_REQUIRE_ROS=1 demands the ROS tests' in run.stdout + run.stderr
    assert 'skipped' not in run.stdout


def test_with_the_flag_a_run_that_opened_no_ros_session_fails(tmp_path):
    run = run_suite(tmp_path, PURE_TEST, require=True, hide_rclpy=False)
    assert '2 passed' in run.stdout
    assert run.returncode == pytest.ExitCode.TESTS_FAILED
    assert 'no test opened a ROS session' in run.stderr


def test_with_the_flag_and_rclpy_a_ros_test_passes(tmp_path):
    if importlib.util.find_spec('rclpy') is None:
        pytest.skip('rclpy not importable here (the other three cases still ran)')
    run = run_suite(tmp_path, WIRE_TEST, require=True, hide_rclpy=False)
    assert run.returncode == 0, run.stdout + run.stderr
    assert '2 passed' in run.stdout


def test_ci_sets_the_flag():
    text = (REPO / '.ci' / 'run').read_text()
    assert 'export UWB_RELPOSE_REQUIRE_ROS=1' in text
