"""Helpers for the ROS tests: network-safe environment, private contexts, spinning, processes."""

import os
import random
import signal
import subprocess
import time

# doc/design.md network safety: never discover beyond this machine; a private domain per run.
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
DOMAIN_ID = int(os.environ.get('UWB_RELPOSE_TEST_DOMAIN', random.Random(os.getpid()).randint(
    120, 220)))
os.environ['ROS_DOMAIN_ID'] = str(DOMAIN_ID)

import pytest  # noqa: E402

# CI (.ci/run) always has rclpy and sets this: there a missing rclpy is a failure, not a
# skip, so a broken environment cannot pass by running none of the wire-level tests.
REQUIRE_ROS = os.environ.get('UWB_RELPOSE_REQUIRE_ROS', '') == '1'
try:
    import rclpy  # noqa: E402
except ImportError as exc:
    if REQUIRE_ROS:
        pytest.fail(f'rclpy: cannot import it ({exc}) but UWB_RELPOSE_REQUIRE_ROS=1 demands the '
                    'ROS tests; source tools/env.sh (or a ROS 2 Jazzy setup) first',
                    pytrace=False)
    pytest.skip(f'rclpy not importable ({exc}); set UWB_RELPOSE_REQUIRE_ROS=1 to make this '
                'an error', allow_module_level=True)
from rclpy.context import Context  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402


class RosSession:
    """A private rclpy context with an executor; ends everything it made on close()."""

    started = 0     # sessions opened in this process: conftest fails CI if it stays 0

    def __init__(self, domain_id: int = DOMAIN_ID):
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        RosSession.started += 1
        self.executor = SingleThreadedExecutor(context=self.context)
        self.nodes = []

    def add(self, node):
        """Register a node with the executor (and for destruction)."""
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def spin_until(self, predicate, timeout: float = 5.0) -> bool:
        """Spin until predicate() is true or the deadline passes; return predicate()."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            self.executor.spin_once(timeout_sec=0.01)
        return bool(predicate())

    def spin_for(self, seconds: float) -> None:
        """Spin for a fixed time."""
        self.spin_until(lambda: False, seconds)

    def close(self) -> None:
        """Destroy nodes, the executor and the context."""
        for n in self.nodes:
            self.executor.remove_node(n)
            n.destroy_node()
        self.executor.shutdown()
        rclpy.try_shutdown(context=self.context)


def stop_process(proc: subprocess.Popen, timeout: float = 5.0) -> None:
    """End a process started by a test: SIGINT, then SIGKILL after the timeout."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=timeout)
