"""
Ready the compiled kernels: compile them, or load their machine code from numba's cache.

A cold compile takes tens of seconds, a warm cache well under one. The install step
(`ros2 run uwb_relpose compile`, which tools/env.sh runs after a build) compiles every kernel
once, a group of kernels per child process; a node then only loads them (warm_up). Every
call of a kernel passes the same argument types (absent inputs as stand-in arrays), so one
tiny call of each version readies it for all calls of that version.
The groups are what a node's parameters choose between: a 6-DOF node never compiles the
4-DOF LM, and no node compiles the threaded versions (batches of 64 problems or more); the
window estimator's kernels come with the 6-DOF ones.
"""

import subprocess
import sys
import time
from typing import Dict, Iterable, List

import numpy as np

from uwb_relpose.kernels import buffer, checks, covariance, linalg, lm, rangemodel, so3, twins
from uwb_relpose.kernels import window
from uwb_relpose.kernels.compile import kernel_flags

# The cold compile of each group, measured on a 2-core x86-64 machine (seconds, rounded up);
# what the node and the compile command announce before compiling.
EXPECTED_SECONDS = {'helpers': 12, 'twins': 12, 'lm6': 14, 'lm4': 10, 'covariance': 22,
                    'parallel6': 20, 'parallel4': 15, 'window': 25}


def _problem(k: int):
    tags = np.eye(3)
    anchors = np.vstack([np.zeros(3), np.eye(3)]) * 2.0
    d = np.repeat(np.linalg.norm(tags[:, None] + [10.0, 0.0, 0.0] - anchors, axis=-1)[None],
                  k, 0)
    pos, rot = np.tile([10.0, 0.0, 0.0], (k, 1)), np.tile(np.eye(3), (k, 1, 1))
    return tags, anchors, d, np.ones_like(d), pos, rot


def _lm(dof: int, parallel: bool = False):
    tags, anchors, d, sw, pos, rot = _problem(2 if parallel else 1)
    basis = None if dof == 6 else linalg.yaw_basis(np.tile([0.0, 0.0, 1.0], (len(pos), 1)))
    return lm.levenberg_marquardt(tags, anchors, d, sw, pos, rot, basis, parallel=parallel)


def _covariance(parallel: bool = False) -> None:
    tags, anchors, d, sw, pos, rot = _problem(2 if parallel else 1)
    _, jac = rangemodel.ranges_and_jacobian(tags, anchors, pos, rot)
    covariance.pose_covariance(jac, sw, None, np.tile(np.eye(6), (len(pos), 1, 1)), sw, None,
                               (pos, rot, anchors.mean(0), tags, anchors), 1e6, parallel)


def _helpers() -> None:
    tags, anchors, d, sw, pos, rot = _problem(1)
    f, jac = rangemodel.ranges_and_jacobian(tags, anchors, pos, rot)
    rangemodel.prior_information(rot, np.eye(6)[None], (np.eye(3)[:1], np.eye(3)[:1],
                                                        np.ones(1)))
    so3.so3_log(so3.so3_exp(np.zeros((1, 3))))
    so3.procrustes_rotations(np.eye(3)[None])
    checks.rotation_checks(rot)
    checks.start_checks(pos, rot)
    bad, fewest, d0, sw, used = checks.prepare_ranges(f)
    checks.residuals_in_metres(f, sw)
    checks.grid_stats(f)
    buffer.take(np.ones((1, 1)), np.zeros((1, 1), np.int64), np.ones((1, 1), bool), True, 0,
                False, np.empty((1, 1)))


def _twins() -> None:
    k, s, m, n = 1, 2, 3, 3
    cand, code = np.empty((k, s), np.bool_), np.empty(k, np.int64)
    flags = np.ones((k, s), np.bool_)
    pos, rot = np.zeros((k, s, 3)), np.tile(np.eye(3), (k, s, 1, 1))
    twins.decide_epochs(pos, rot, np.zeros((k, s)), flags, np.ones((k, s, m, n, 6)), False,
                        np.ones((k, m, n)), np.zeros(k, np.int64), flags, flags[:, 0].copy(),
                        True, True, flags[:, 0].copy(), True, True, np.array([0.0, 0.0, 1.0]),
                        np.zeros(3), cand, code)
    twins.twin_set(pos, rot, kernel_flags(flags, 0), np.empty((k, s), np.bool_))
    twins.apart_epochs(np.ones((k, m, n, 6)), np.ones((k, m, n)), True, np.ones((k, 6, 6)),
                       pos[:, 0].copy(), pos[:, 1].copy(), rot[:, 0].copy(), rot[:, 1].copy(),
                       np.empty(k, np.bool_))
    twins.mixture_epochs(pos, rot, np.zeros((k, s)), np.zeros(k, np.int64),
                         np.zeros(1, np.int64), np.ones(1, np.int64), np.ones((k, 6, 6)),
                         np.ones((1, 6, 6)))


GROUPS = {
    'helpers': _helpers,
    'twins': _twins,
    'lm6': lambda: _lm(6),
    'lm4': lambda: _lm(4),
    'covariance': _covariance,
    'parallel6': lambda: (_lm(6, True), _covariance(True)),
    'parallel4': lambda: _lm(4, True),
    'window': window.warm,
}
# Which groups hold the compiled functions each group's run touches, for the cache test.
_ENTRY_POINTS = {
    'helpers': lambda: (*rangemodel.ENTRY_POINTS.values(), *so3.ENTRY_POINTS.values(),
                        *checks.ENTRY_POINTS.values(), buffer.take),
    'twins': lambda: (twins.decide_epochs, twins.twin_set, twins.apart_epochs,
                      twins.mixture_epochs),
    'lm6': lambda: (lm.ENTRY_POINTS['serial'],),
    'lm4': lambda: (lm.ENTRY_POINTS['serial'],),
    'covariance': lambda: (covariance.ENTRY_POINTS['serial'],),
    'parallel6': lambda: (lm.ENTRY_POINTS['parallel'], covariance.ENTRY_POINTS['parallel']),
    'parallel4': lambda: (lm.ENTRY_POINTS['parallel'],),
    'window': lambda: (window.window_lm, linalg.spd_block, linalg.spd_inverse),
}


def groups_for(dofs: Iterable[int] = (6, 4), parallel: bool = False) -> List[str]:
    """Return the kernel groups that solving problems of these DOFs uses (no DOF: helpers)."""
    dofs = list(dofs)
    if not dofs:
        return ['helpers']
    out = ['helpers', 'twins', 'covariance']
    for dof in sorted(set(dofs), reverse=True):
        out.append(f'lm{dof}')
        if parallel:
            out.append(f'parallel{dof}')
    if 6 in dofs:
        out.append('window')              # fusion 'window' (the default) runs at 6 DOF
    return out


def cached(group: str) -> bool:
    """
    Return True if numba's cache holds every entry point of a group for this source.

    (numba's index of each function: present and stamped with the source's current hash. The
    6- and 4-DOF LMs are two versions of one function, told apart by the basis argument's
    number of dimensions in the signature: 2 for 6-DOF, 3 for reduced problems.)
    """
    basis_at = {lm.ENTRY_POINTS['serial']: 3, lm.ENTRY_POINTS['parallel']: 2}   # basis arg
    try:
        for fn in _ENTRY_POINTS[group]():
            keys = fn._cache._cache_file._load_index()
            if fn in basis_at:
                ndim = 2 if group.endswith('6') else 3
                keys = [k for k in keys if getattr(k[0][basis_at[fn]], 'ndim', None) == ndim]
            if not keys:
                return False
        return True
    except (AttributeError, IndexError, OSError, TypeError):
        return False


def expected_seconds(groups: Iterable[str], processes: int = 1) -> int:
    """Return the expected cold compile of these groups, `processes` at a time (seconds)."""
    times = sorted((EXPECTED_SECONDS[g] for g in groups), reverse=True)
    lanes = [0] * max(1, min(len(times), processes))
    for t in times:                       # longest first onto the least-loaded core
        lanes[lanes.index(min(lanes))] += t
    return max(lanes) if times else 0


def compile_groups(groups: Iterable[str], processes: int = 1) -> Dict[str, float]:
    """
    Compile groups in child processes, up to `processes` at a time; return their seconds.

    Each child compiles its group into numba's cache and exits. One at a time by default:
    on the 2-core machines measured, two compiles side by side took 2.5x as long each (96 s
    against 64 s in series for the 6-DOF groups). A child that fails raises RuntimeError with
    its last line of error output.
    """
    todo = list(groups)
    limit = max(1, processes)
    running, times = {}, {}
    while todo or running:
        while todo and len(running) < limit:
            group = todo.pop(0)
            running[group] = (time.perf_counter(), subprocess.Popen(
                [sys.executable, '-m', 'uwb_relpose.kernels.warmup', group],
                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True))
        for group, (start, proc) in list(running.items()):
            if proc.poll() is None:
                continue
            err = proc.stderr.read()
            del running[group]
            if proc.returncode != 0:
                lines = err.strip().splitlines() or [f'exit code {proc.returncode}']
                raise RuntimeError(f'compiling the {group} kernels failed: {lines[-1]}')
            times[group] = time.perf_counter() - start
        time.sleep(0.05)
    return times


def warm_up(dofs: Iterable[int] = (6, 4), parallel: bool = False) -> float:
    """
    Ready the kernels for the given problem kinds in this process; return the seconds.

    dofs: the LM versions to ready (6: full pose; 4: reduced by a basis); parallel: also the
    threaded versions. Compiles here what the cache does not hold (compile_groups first
    spreads a cold compile over the cores).
    """
    start = time.perf_counter()
    for group in groups_for(dofs, parallel):
        GROUPS[group]()
    return time.perf_counter() - start


if __name__ == '__main__':
    for name in sys.argv[1:]:
        GROUPS[name]()
