"""Shared fixtures for the core tests, and an independent reference for the CRLB; no rclpy."""

import os
from pathlib import Path
import shutil
import subprocess
import sys
from typing import Optional

import numpy as np
from numpy.typing import ArrayLike
import pytest

from uwb_relpose import kernels, Layout
from uwb_relpose.kernels.compile import copy_cache, sources_digest

# Central differences with step H on ranges of ~10 m: truncation ~H^2 |f'''| / 6 ~ 1e-12,
# rounding ~eps * 10 m / H ~ 2e-9 per Jacobian entry (entries are O(1): unit vectors and lever
# arms up to a few metres). Relative to the information matrix that is ~1e-8; amplified by
# its condition number (a few hundred in these tests) a reference CRLB from it agrees with an
# exact one to ~3e-6 relative at worst (measured: 6e-9). Tests compare at 1e-5.
FD_STEP = 1e-6


def rodrigues(phi) -> np.ndarray:
    """Return exp([phi]x) by Rodrigues' formula, written out (no scipy, no uwb_relpose)."""
    phi = np.asarray(phi, float)
    ang = float(np.linalg.norm(phi))
    if ang == 0.0:
        return np.eye(3)
    x, y, z = phi / ang
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + np.sin(ang) * k + (1.0 - np.cos(ang)) * (k @ k)


def reference_ranges(tags, anchors, position, rotation) -> np.ndarray:
    """Return |t + C p_i - a_j| (m, n) pair by pair: the paper's eq. 2-3 read literally."""
    out = np.empty((len(tags), len(anchors)))
    for i, p in enumerate(np.asarray(tags, float)):
        for j, a in enumerate(np.asarray(anchors, float)):
            out[i, j] = np.sqrt(np.sum((position + rotation @ p - a) ** 2))
    return out


def reference_jacobian(tags, anchors, position, rotation) -> np.ndarray:
    """Return d ranges / d [dt, dtheta] (m*n, 6) by central differences, left perturbation."""
    position = np.asarray(position, float)
    rotation = np.asarray(rotation, float)
    cols = []
    for k in range(6):
        e = np.zeros(6)
        e[k] = FD_STEP
        plus = reference_ranges(tags, anchors, position + e[:3], rodrigues(e[3:]) @ rotation)
        minus = reference_ranges(tags, anchors, position - e[:3], rodrigues(-e[3:]) @ rotation)
        cols.append(((plus - minus) / (2.0 * FD_STEP)).ravel())
    return np.stack(cols, axis=1)


def reference_crlb(layout: Layout, position, rotation, sigma,
                   mask: Optional[ArrayLike] = None) -> np.ndarray:
    """Return the CRLB (6, 6) as the sum over used pairs of g g^T / sigma^2, inverted."""
    jac = reference_jacobian(layout.tags, layout.anchors, position, rotation)
    sig = np.broadcast_to(np.asarray(sigma, float), (layout.m, layout.n)).ravel()
    use = np.ones(layout.m * layout.n, bool) if mask is None else np.asarray(mask).ravel()
    info = np.zeros((6, 6))
    for g, s, u in zip(jac, sig, use):
        if u:
            info += np.outer(g, g) / s ** 2
    return np.linalg.inv(info)


@pytest.fixture(scope='session')
def paper_layout() -> Layout:
    """Return the paper's layout (section IV.C): 3 tags x 4 anchors, regular, 2.5 m edges."""
    return Layout.regular(2.5, 2.5)


@pytest.fixture(scope='session')
def colcon_install(tmp_path_factory) -> Path:
    """
    Build the package with colcon into a fresh folder, once per test run; return its prefix.

    As tools/env.sh does after a build, the fresh install's kernels are then compiled into its
    caches, so that no node compiles them while a test waits for its first pose. Where the
    package this run imports has a compiled cache of the same kernel sources, the fresh
    install starts from a copy of it (as a read-only install's per-user copy does), and the
    compile step only loads and checks it: a cold compile takes a minute or two. The process
    and launch tests share it; none of them writes into it.
    """
    if shutil.which('colcon') is None:
        pytest.skip('colcon not installed')
    root = Path(__file__).resolve().parents[1]
    base = tmp_path_factory.mktemp('colcon')
    cmd = ['colcon', 'build', '--base-paths', str(root), '--build-base', str(base / 'build'),
           '--install-base', str(base / 'install'), '--event-handlers', 'console_cohesion-']
    env = dict(os.environ, COLCON_LOG_PATH=str(base / 'log'))
    out = subprocess.run(cmd, cwd=base, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    prefix = base / 'install'
    built = list(prefix.glob('uwb_relpose/lib/python3*/site-packages/uwb_relpose/kernels'))
    assert len(built) == 1, built
    source = Path(kernels.__file__).parent
    if sources_digest(str(source)) == sources_digest(str(built[0])):
        (built[0] / '__pycache__').mkdir(exist_ok=True)
        copy_cache(str(source / '__pycache__'), str(built[0] / '__pycache__'))
    warm = subprocess.run(['bash', '-c', f'source {prefix}/setup.bash && cd / && exec python3 '
                           '-m uwb_relpose.tools.compile_kernels'],
                          capture_output=True, text=True, timeout=600)
    assert warm.returncode == 0, warm.stderr
    return prefix


@pytest.fixture
def ros():
    """Yield a private ROS session (its own context and executor), closed after the test."""
    from ros_helpers import RosSession      # sets the safe env first; skips without rclpy
    session = RosSession()
    yield session
    session.close()


def pytest_sessionfinish(session, exitstatus) -> None:
    """Fail a UWB_RELPOSE_REQUIRE_ROS=1 run (CI) in which no ROS session was ever opened."""
    if os.environ.get('UWB_RELPOSE_REQUIRE_ROS', '') != '1' or exitstatus != 0:
        return
    helpers = sys.modules.get('ros_helpers')
    if helpers is None or helpers.RosSession.started == 0:
        # pytest returns session.exitstatus after this hook, so this turns the run red.
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
        sys.stderr.write('UWB_RELPOSE_REQUIRE_ROS=1: no test opened a ROS session, so none of '
                         'the wire-level tests ran; run the whole suite with rclpy\n')
