"""
Compile the package's numerical kernels into numba's cache, once, after installing.

    ros2 run uwb_relpose compile            # every kernel a node or an offline tool may use
    python -m uwb_relpose.tools.compile_kernels --dof 6

A node finds its kernels compiled and starts in about a second; without this step its first
start compiles what it needs (announced in its log, with the expected time). The groups
compile one at a time, each in a child process (side by side on a 2-core machine each took
2.5x as long). For a read-only install (a system package), run
it as the install's owner at install time; a user of such an install gets a copy of that cache
(uwb_relpose.kernels.compile.shipped_cache_dir).
"""

import argparse
import sys
import time
from typing import List, Optional

from uwb_relpose.kernels import compile as kernel_compile, warmup


def main(argv: Optional[List[str]] = None) -> int:
    """Compile the kernels (the groups not cached yet, or all with --force); print the times."""
    p = argparse.ArgumentParser(prog='uwb_relpose compile', description=__doc__.splitlines()[1])
    p.add_argument('--dof', type=int, choices=(4, 6), action='append',
                   help='only the kernels of this DOF (repeatable; default both)')
    p.add_argument('--parallel', action='store_true',
                   help='also the threaded versions used by batches of 64+ epochs')
    p.add_argument('--force', action='store_true', help='compile even what is cached')
    args = p.parse_args(argv)
    groups = warmup.groups_for(args.dof or (6, 4), args.parallel)
    todo = [g for g in groups if args.force or not warmup.cached(g)]
    where = kernel_compile.SHIPPED_CACHE or 'beside the sources (__pycache__)'
    if not todo:
        print(f'uwb_relpose compile: every kernel is compiled already ({where})')
        return 0
    print(f'uwb_relpose compile: compiling {", ".join(todo)} (about '
          f'{warmup.expected_seconds(todo)} s on a 2-core machine) into {where}', flush=True)
    start = time.perf_counter()
    try:
        times = warmup.compile_groups(todo)
    except RuntimeError as exc:
        print(f'uwb_relpose compile: error: {exc}', file=sys.stderr)
        return 1
    parts = ', '.join(f'{g} {t:.0f} s' for g, t in times.items())
    print(f'uwb_relpose compile: done in {time.perf_counter() - start:.0f} s ({parts})')
    return 0


if __name__ == '__main__':
    sys.exit(main())
