"""
Ready the compiled kernels: compile them, or load their machine code from numba's cache.

A cold compile takes tens of seconds, a warm cache well under one; a node calls warm_up() at
start-up (not inside its first epoch), and the install step runs it once so that the cache is
warm. Every call of a kernel passes the same argument types (absent inputs as stand-in arrays),
so one tiny call of each version readies it for all calls of that version; `dofs` and
`parallel` choose the versions, so a node compiles only what its parameters use.
"""

import time
from typing import Iterable

import numpy as np

from uwb_relpose.kernels import buffer, checks, covariance, lm, rangemodel, so3, twins
from uwb_relpose.kernels.compile import kernel_flags


def _lm_and_covariance(dof: int, parallel: bool) -> None:
    tags = np.eye(3)
    anchors = np.vstack([np.zeros(3), np.eye(3)]) * 2.0
    k = 2 if parallel else 1
    d = np.repeat(np.linalg.norm(tags[:, None] + [10.0, 0.0, 0.0] - anchors, axis=-1)[None],
                  k, 0)
    sw = np.ones_like(d)
    pos, rot = np.tile([10.0, 0.0, 0.0], (k, 1)), np.tile(np.eye(3), (k, 1, 1))
    basis = None if dof == 6 else lm.yaw_basis(np.tile([0.0, 0.0, 1.0], (k, 1)))
    out = lm.levenberg_marquardt(tags, anchors, d, sw, pos, rot, basis, parallel=parallel)
    covariance.pose_covariance(out[5], sw, basis, np.tile(np.eye(6), (k, 1, 1)), sw,
                               None if dof == 6 else 0.01,
                               (pos, rot, anchors.mean(0), tags, anchors), 1e6, parallel)


def _helpers() -> None:
    tags = np.eye(3)
    anchors = np.vstack([np.zeros(3), np.eye(3)]) * 2.0
    pos, rot = np.array([[10.0, 0.0, 0.0]]), np.eye(3)[None]
    f, jac = rangemodel.ranges_and_jacobian(tags, anchors, pos, rot)
    rangemodel.residual_curvature(tags, rot, f, jac, 0.0 * f, np.ones_like(f))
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


def warm_up(dofs: Iterable[int] = (6, 4), parallel: bool = False) -> float:
    """
    Ready the kernels for the given problem kinds; return the seconds it took.

    dofs: the LM versions to ready (6: full pose; 4: reduced by a basis); parallel: also the
    threaded versions (batches of kernels.compile.PARALLEL_MIN_PROBLEMS or more).
    """
    start = time.perf_counter()
    _helpers()
    _twins()
    for dof in sorted(set(dofs), reverse=True):
        _lm_and_covariance(dof, False)
        if parallel:
            _lm_and_covariance(dof, True)
    return time.perf_counter() - start
