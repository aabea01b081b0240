"""Check the package's Python with ament_flake8, as a ROS 2 ament_python package does."""

import configparser
from pathlib import Path

import ament_flake8
from ament_flake8.main import main_with_errors
import pytest

REPO = Path(__file__).resolve().parents[1]
# The repository is its own colcon workspace, so colcon's output sits inside it (ament_flake8
# already skips hidden folders such as .venv).
NOT_SOURCE = ['./build', './install', './log']
# TODO(lead): remove once linted
NOT_YET_LINTED = ['./uwb_relpose/solver.py', './uwb_relpose/tracker.py',
                  './uwb_relpose/evaluate.py', './benchmark/bench_core.py',
                  './benchmark/bench_real_array.py', './test/test_honest.py']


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


def python_sources() -> set:
    """Return the repository's .py files (relative paths) that the linter must see."""
    skip = {Path(p).parts[-1] for p in NOT_SOURCE}
    found = set()
    for path in REPO.rglob('*.py'):
        rel = path.relative_to(REPO)
        if rel.parts[0] in skip or any(part[0] in '._' for part in rel.parts[:-1]):
            continue
        found.add(rel.as_posix())
    return found - {Path(p).as_posix() for p in NOT_YET_LINTED}


@pytest.mark.flake8
@pytest.mark.linter
def test_flake8(monkeypatch, capsys, tmp_path):
    config = single_process_config(tmp_path)
    # ament_flake8 looks for AMENT_IGNORE markers from the working directory down.
    monkeypatch.chdir(REPO)
    rc, errors = main_with_errors(argv=['--config', str(config), '.',
                                        '--exclude', *NOT_SOURCE, *NOT_YET_LINTED])
    checked = {str(Path(line[2:])) for line in capsys.readouterr().out.splitlines()
               if line.startswith('* ')}
    assert rc == 0, \
        'Found %d code style errors / warnings:\n' % len(errors) + '\n'.join(errors)
    # A linter that looked at the wrong files would pass without having checked anything.
    assert checked == python_sources()
