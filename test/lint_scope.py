"""What the linter tests must check: every .py file of the repository except colcon's output."""

import os
from pathlib import Path
from typing import Iterable, Set

REPO = Path(__file__).resolve().parents[1]
# The repository is its own colcon workspace, so colcon's output sits inside it; the ament
# linters skip hidden and underscore folders (.venv, __pycache__) by themselves.
NOT_SOURCE = ('build', 'install', 'log')


def python_sources(excluded: Iterable[str] = ()) -> Set[str]:
    """Return the repository's .py files as relative POSIX paths, less `excluded`."""
    found = set()
    for top, dirs, files in os.walk(REPO):
        rel = Path(top).relative_to(REPO)
        # Prune here rather than filter later: in a fresh clone .venv is a real folder.
        top_level = rel == Path('.')
        dirs[:] = [d for d in dirs if d[0] not in '._' and not (top_level and d in NOT_SOURCE)]
        found.update((rel / f).as_posix() for f in files if f.endswith('.py'))
    return found - {os.path.normpath(p) for p in excluded}
