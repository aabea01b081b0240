"""Check the docstrings with ament_pep257, as a ROS 2 ament_python package does."""

import os

from ament_pep257.main import main
from lint_scope import NOT_SOURCE, python_sources, REPO
import pytest


@pytest.mark.linter
@pytest.mark.pep257
def test_pep257(monkeypatch, capsys):
    monkeypatch.chdir(REPO)  # the exclusions are relative to the working directory
    rc = main(argv=['.', '--exclude', *NOT_SOURCE])
    out, err = capsys.readouterr()
    checked = {os.path.normpath(line.split(' ', 1)[1]) for line in out.splitlines()
               if line.startswith('checking ')}
    assert rc == 0, 'Found code style errors / warnings:\n' + err
    # A linter that looked at the wrong files would pass without having checked anything.
    assert checked == python_sources()
