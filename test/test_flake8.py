"""Check the package's Python with ament_flake8, as a ROS 2 ament_python package does."""

import configparser
import os
from pathlib import Path

import ament_flake8
from ament_flake8.main import main_with_errors
from lint_scope import NOT_SOURCE, python_sources, REPO
import pytest


def single_process_config(tmp_path: Path) -> Path:
    """Return a copy of ament_flake8's configuration that checks in this process (jobs = 1)."""
    # By default flake8 forks one worker per core; forking pytest once rclpy and BLAS have
    # started threads can deadlock a child, and the sources take seconds to check serially.
    config = configparser.ConfigParser()
    config.read(Path(ament_flake8.__file__).parent / 'configuration' / 'ament_flake8.ini')
    config['flake8']['jobs'] = '1'
    path = tmp_path / 'ament_flake8.ini'
    with path.open('w') as f:
        config.write(f)
    return path


@pytest.mark.flake8
@pytest.mark.linter
def test_flake8(monkeypatch, capsys, tmp_path):
    config = single_process_config(tmp_path)
    # ament_flake8 looks for AMENT_IGNORE markers from the working directory down, and flake8
    # reads exclusions that contain a slash as relative to it.
    monkeypatch.chdir(REPO)
    rc, errors = main_with_errors(argv=['--config', str(config), '.', '--exclude',
                                        *[f'./{d}' for d in NOT_SOURCE]])
    checked = {os.path.normpath(line[2:]) for line in capsys.readouterr().out.splitlines()
               if line.startswith('* ')}
    assert rc == 0, \
        'Found %d code style errors / warnings:\n' % len(errors) + '\n'.join(errors)
    # A linter that looked at the wrong files would pass without having checked anything.
    assert checked == python_sources()
