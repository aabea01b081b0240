"""
How a node process starts and runs: the executables' entry points and run_node().

This module imports only rclpy, on purpose. An executable first creates its DDS participant
(the rmw creates it with a context's first node), and only then imports the package's numerical
modules (numpy, scipy, numba: about a second) and warms the compiled kernels. Discovery then
runs while the process is busy importing: the participant appears together with those of the
processes started with it (a launch file, a benchmark) and is known to them by the time the
node subscribes. Under Fast DDS's defaults this matters: when the participant appeared only
after the imports, an estimator started beside a fresh feeder was matched in about one start
in three only at the feeder's next periodic announcement, 3 s later (doc/benchmarks.md,
"Start-up and DDS discovery").
"""

import importlib
import os
import signal
import sys
import tempfile
from typing import List, Optional, Union

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions

# The node that holds the participant while the real node's module is imported. A leading
# underscore hides it from `ros2 node list`; it takes no command-line remapping (so a
# `__node:=` rename cannot give two nodes one name), has no parameter services and no rosout.
BOOT_NODE_NAME = '_uwb_relpose_starting'

# Executable -> the node class it runs, imported once the participant exists.
NODES = {
    'estimator': 'uwb_relpose.ros.estimator_node:EstimatorNode',
    'sim_ranges': 'uwb_relpose.ros.sim_ranges_node:SimRangesNode',
    'monitor': 'uwb_relpose.ros.monitor_node:MonitorNode',
    'replay_ranges': 'uwb_relpose.ros.replay_ranges_node:ReplayRangesNode',
}


class StartupError(Exception):
    """A bad parameter at start-up: run_node() prints the one-line message and exits 2."""


def make_executor():
    """
    Return the executor for the nodes: rclpy's EventsExecutor where available.

    The default SingleThreadedExecutor rebuilds its wait set in Python for every callback,
    which at 1,200 ranges/s costs more CPU than the solves; the events executor dispatches
    from C++. UWB_RELPOSE_EXECUTOR=single selects the classic one.
    """
    if os.environ.get('UWB_RELPOSE_EXECUTOR', 'events') != 'single':
        try:
            from rclpy.experimental import EventsExecutor
        except ImportError:
            pass
        else:
            return EventsExecutor()
    return SingleThreadedExecutor()


def load_class(spec: str):
    """Import 'package.module:Class' and return the class."""
    module, _, name = spec.partition(':')
    return getattr(importlib.import_module(module), name)


def ensure_log_directory() -> Optional[str]:
    """
    Point ROS_LOG_DIR at a temporary directory if rcl's default one cannot be written.

    rcl logs to ROS_LOG_DIR, else $ROS_HOME/log, else ~/.ros/log, and refuses to start when
    that directory cannot be created: a read-only home (a service account, a sealed image)
    would stop every node before its first line. Returns the directory chosen, or None where
    the default works or ROS_LOG_DIR is set already (then rcl's own error stands).
    """
    if os.environ.get('ROS_LOG_DIR'):
        return None
    home = os.environ.get('ROS_HOME') or os.path.join(os.path.expanduser('~'), '.ros')
    default = os.path.join(home, 'log')
    try:
        os.makedirs(default, exist_ok=True)
        if os.access(default, os.W_OK | os.X_OK):
            return None
    except OSError:
        pass
    fallback = os.path.join(tempfile.gettempdir(), f'uwb_relpose_ros_log_{os.getuid()}')
    os.makedirs(fallback, mode=0o700, exist_ok=True)
    if os.stat(fallback).st_uid != os.getuid():        # another user's: make a private one
        fallback = tempfile.mkdtemp(prefix='uwb_relpose_ros_log_')
    os.environ['ROS_LOG_DIR'] = fallback
    print(f'uwb_relpose: {default} is not writable; logging to {fallback} (set ROS_LOG_DIR '
          'to choose)', file=sys.stderr)
    return fallback


def run_node(node_class: Union[type, str], args: Optional[List[str]] = None,
             restore_signals: bool = True) -> int:
    """
    Run a node the Jazzy-demo way; a StartupError is one line on stderr and exit code 2.

    `node_class` is the class, or 'module:Class' to import once the participant exists.
    A node with a `finished()` method (a replay at its end, a timed monitor) ends the loop
    when it returns True; its `exit_code` attribute (default 0) is returned.
    restore_signals=False (the executables) leaves SIGINT/SIGTERM ignored at the end: the
    process is about to exit, and a second Ctrl-C there (a launch file's SIGINT arriving
    while the interpreter shuts down) must not turn a clean exit into a KeyboardInterrupt.
    """
    # rclpy's own SIGINT handler shuts the context down at once, even in the middle of a
    # callback, which then fails to publish; a KeyboardInterrupt raised inside a callback is
    # swallowed by the events executor. So once the node spins, SIGINT/SIGTERM only set a
    # flag, and the loop below, which wakes at least every 0.1 s, ends cleanly. Before that
    # (the imports, the node's construction with its kernel warm-up, up to a minute of JIT
    # compile on a cold cache) no callback runs, and a signal interrupts at once.
    ensure_log_directory()
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    stop = []

    def interrupt(*_):
        raise KeyboardInterrupt

    def flag(*_):
        stop.append(True)

    signals = (signal.SIGINT, signal.SIGTERM)
    previous = [signal.signal(sig, interrupt) for sig in signals]
    node = executor = boot = None
    label = node_class if isinstance(node_class, str) else node_class.NODE_NAME
    try:
        if isinstance(node_class, str):
            boot = rclpy.create_node(BOOT_NODE_NAME, use_global_arguments=False,
                                     enable_rosout=False, start_parameter_services=False)
            node_class = load_class(node_class)
            label = node_class.NODE_NAME
        node = node_class()
        if boot is not None:
            boot.destroy_node()
            boot = None
        executor = make_executor()
        executor.add_node(node)
        for sig in signals:
            signal.signal(sig, flag)
        # spin_once with a timeout, not spin(): the loop sees a SIGINT-triggered shutdown
        # within 0.1 s whichever executor runs it.
        finished = getattr(node, 'finished', None)
        while rclpy.ok() and not stop and not (finished and finished()):
            executor.spin_once(timeout_sec=0.1)
    except StartupError as exc:
        print(f'[{label}] error: {exc}', file=sys.stderr)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        for sig in signals:         # a second Ctrl-C must not interrupt the clean-up
            signal.signal(sig, flag)
        if executor is not None:
            # Take the node out of the executor before destroying it: the events executor
            # holds the node's event handlers, and destroying one it still held once left a
            # sim_ranges spinning at 100% CPU after SIGINT instead of exiting.
            if node is not None:
                executor.remove_node(node)
            executor.shutdown(timeout_sec=1.0)
        for n in (boot, node):
            if n is not None:
                n.destroy_node()
        rclpy.try_shutdown()
        for sig, handler in zip(signals, previous):
            signal.signal(sig, handler if restore_signals else signal.SIG_IGN)
    return getattr(node, 'exit_code', 0)


def estimator(args: Optional[List[str]] = None) -> int:
    """Entry point of `ros2 run uwb_relpose estimator`."""
    return run_node(NODES['estimator'], args, restore_signals=False)


def sim_ranges(args: Optional[List[str]] = None) -> int:
    """Entry point of `ros2 run uwb_relpose sim_ranges`."""
    return run_node(NODES['sim_ranges'], args, restore_signals=False)


def monitor(args: Optional[List[str]] = None) -> int:
    """Entry point of `ros2 run uwb_relpose monitor`."""
    return run_node(NODES['monitor'], args, restore_signals=False)


def replay_ranges(args: Optional[List[str]] = None) -> int:
    """Entry point of `ros2 run uwb_relpose replay_ranges`."""
    return run_node(NODES['replay_ranges'], args, restore_signals=False)
