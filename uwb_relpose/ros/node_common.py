"""rclpy glue shared by the nodes: layout parameters, message conversion, diagnostics, main()."""

from collections import Counter
import copy
import time
from typing import Optional

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Pose
import numpy as np
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data, QoSProfile

from uwb_relpose.core import geometry
from uwb_relpose.core.layout import Layout, LayoutError
# Re-exported: the nodes and the tests know them as node_common's.
from uwb_relpose.ros.node_main import make_executor, run_node, StartupError  # noqa: F401
from uwb_relpose.tracking.fleet import check_robot_names, Fleet, fleet_from_parameters, Robot

DESCRIPTIONS = {
    'tag_ids': 'Ids of the tags on the tracked robot (FB), e.g. [t0, t1, t2].',
    'tag_positions': 'Tag positions in FB, flat [x0, y0, z0, x1, ...] metres.',
    'anchor_ids': 'Ids of the anchors on the host robot (FG), e.g. [a0, a1, a2, a3].',
    'anchor_positions': 'Anchor positions in FG, flat [x0, y0, z0, x1, ...] metres.',
    'host_frame': 'Frame of the host robot that carries the anchors (FG).',
    'tracked_frame': 'Frame of the tracked robot that carries the tags (FB).',
    'robots': 'Names of the tracked robots, each with its own <name>.tag_ids, '
              '<name>.tag_positions and <name>.tracked_frame; empty: the single robot of '
              'tag_ids/tag_positions (topics without a robot prefix).',
}


class CallbackGuard:
    """
    Wrap a node's callbacks so that an exception is caught, counted and logged, never raised.

    A callback that raises inside rclpy's executor would end the node; a robot's estimator must
    outlive one bad message or one bug. errors counts them per callback (for /diagnostics),
    last_error keeps the latest one's text; the log gets one line per error, at most one a
    second per callback.
    """

    def __init__(self, node):
        self.node = node
        self.errors = Counter()
        self.last_error = ''
        self._logged = {}

    def __call__(self, fn, name: Optional[str] = None):
        """Return fn wrapped; name (default fn's) keys its count."""
        key = name or getattr(fn, '__name__', 'callback').lstrip('_')

        def guarded(*args):
            try:
                return fn(*args)
            except Exception as exc:          # noqa: B902 (any bug in any callback)
                self.errors[key] += 1
                self.last_error = f'{key}: {type(exc).__name__}: {exc}'[:200]
                now = time.monotonic()
                if now - self._logged.get(key, -10.0) >= 1.0:
                    self._logged[key] = now
                    self.node.get_logger().error(f'callback {self.last_error} (caught; '
                                                 f'{self.errors[key]} so far, see '
                                                 '/diagnostics)')
                return None
        return guarded


def ready_kernels(node, dofs=()) -> float:
    """
    Load the numerical kernels a node needs, compiling first what is not cached; return s.

    A compile is announced in the log with its expected duration (it happens once after an
    install that skipped `ros2 run uwb_relpose compile`), and is spread over the cores.
    dofs: the DOFs the node solves (none: only the geometry helpers).
    """
    from uwb_relpose.kernels import warmup
    cold = [g for g in warmup.groups_for(dofs) if not warmup.cached(g)]
    if cold:
        node.get_logger().warning(
            f'compiling the numerical kernels {", ".join(cold)} (no compiled cache yet): about '
            f'{warmup.expected_seconds(cold)} s on a 2-core machine, once; `ros2 run '
            'uwb_relpose compile` does this ahead, after installing')
        start = time.perf_counter()
        warmup.compile_groups(cold)
        node.get_logger().info(f'kernels compiled in {time.perf_counter() - start:.0f} s')
    return warmup.warm_up(dofs)


def descriptor(name: str, text: str, read_only: bool = True, lo: Optional[float] = None,
               hi: Optional[float] = None, integer: bool = False) -> ParameterDescriptor:
    """Return a ParameterDescriptor so `ros2 param describe` explains the parameter."""
    d = ParameterDescriptor(name=name, description=text, read_only=read_only)
    if lo is not None:
        if integer:
            d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
        else:
            d.floating_point_range = [FloatingPointRange(from_value=float(lo),
                                                         to_value=float(hi), step=0.0)]
    return d


def declare(node, name: str, default, text: str, **kw):
    """Declare a parameter with a descriptor and return its value."""
    try:
        return node.declare_parameter(name, default, descriptor(name, text, **kw)).value
    except Exception as exc:  # rclpy raises several types for a wrong type or out-of-range value
        raise StartupError(f'{name}: {exc}; see `ros2 param describe` or config/*.yaml') from None


def declare_layout(node) -> Layout:
    """Declare the four layout parameters of doc/design.md and build the (checked) Layout."""
    arrays = {
        'tag_ids': Parameter.Type.STRING_ARRAY,
        'tag_positions': Parameter.Type.DOUBLE_ARRAY,
        'anchor_ids': Parameter.Type.STRING_ARRAY,
        'anchor_positions': Parameter.Type.DOUBLE_ARRAY,
    }
    values = {}
    for name, ptype in arrays.items():
        d = descriptor(name, DESCRIPTIONS[name])
        try:
            values[name] = node.declare_parameter(name, ptype, d).value
        except Exception as exc:
            raise StartupError(f'{name}: {exc}; give a list (see config/layout.yaml)') from None
        if values[name] is None:
            raise StartupError(f'{name}: not set; pass the layout file, e.g. --ros-args '
                               '--params-file config/layout.yaml')
    try:
        return Layout.from_flat(values['tag_ids'], list(values['tag_positions']),
                                values['anchor_ids'], list(values['anchor_positions']))
    except LayoutError as exc:
        raise StartupError(str(exc)) from None


def declare_fleet(node, tracked_frame: str = 'tracked') -> Fleet:
    """
    Declare `robots` and the layout parameters of every robot; return the checked Fleet.

    With `robots` empty this is the single-robot layout of declare_layout(), unchanged, whose
    robot takes the node's own tracked_frame parameter.
    """
    d = descriptor('robots', DESCRIPTIONS['robots'])
    try:
        names = node.declare_parameter('robots', Parameter.Type.STRING_ARRAY, d).value
    except Exception as exc:
        raise StartupError(f'robots: {exc}; give a list of names, e.g. [robot1, robot2]') \
            from None
    if not names:
        return Fleet([Robot('', declare_layout(node), tracked_frame)])
    arrays = {'anchor_ids': Parameter.Type.STRING_ARRAY,
              'anchor_positions': Parameter.Type.DOUBLE_ARRAY,
              'tag_ids': Parameter.Type.STRING_ARRAY,
              'tag_positions': Parameter.Type.DOUBLE_ARRAY}
    params = {'robots': list(names)}
    for name, ptype in arrays.items():
        params[name] = _declare_array(node, name, ptype, DESCRIPTIONS[name])
    bad = check_robot_names(names)
    if bad is not None:            # before declaring <name>.* parameters from it
        raise StartupError(f'robots: {bad!r} is not a valid name (letters, digits, _; starts '
                           'with a letter): it becomes the topic namespace')
    for robot in names:
        for key, ptype, text in (
                ('tag_ids', Parameter.Type.STRING_ARRAY, f'Ids of the tags on {robot}.'),
                ('tag_positions', Parameter.Type.DOUBLE_ARRAY,
                 f"Tag positions in {robot}'s frame, flat [x0, y0, z0, ...] metres.")):
            params[f'{robot}.{key}'] = _declare_array(node, f'{robot}.{key}', ptype, text)
        params[f'{robot}.tracked_frame'] = declare(
            node, f'{robot}.tracked_frame', robot, f"Frame of {robot} (its pose's child "
            'frame); defaults to the robot name.')
    try:
        return fleet_from_parameters(params)
    except LayoutError as exc:
        raise StartupError(str(exc)) from None


def _declare_array(node, name: str, ptype, text: str):
    try:
        value = node.declare_parameter(name, ptype, descriptor(name, text)).value
    except Exception as exc:
        raise StartupError(f'{name}: {exc}; give a list (see config/multi_robot.yaml)') from None
    return None if value is None else list(value)


def ranges_qos(layout) -> QoSProfile:
    """
    Return qos_profile_sensor_data with a history deep enough for bursts of ranges.

    The stock depth of 5 drops most of an epoch when a driver (or sim_ranges' burst schedule)
    sends all m x n pairs at once; 4 epochs of history keep them while staying best-effort.
    `layout` is a Layout, a Fleet (every robot's pairs share the one topic) or a pair count.
    """
    if isinstance(layout, Fleet):
        pairs = sum(r.layout.m * r.layout.n for r in layout.robots)
    elif isinstance(layout, Layout):
        pairs = layout.m * layout.n
    else:
        pairs = int(layout)
    qos = copy.copy(qos_profile_sensor_data)
    qos.depth = max(qos_profile_sensor_data.depth, 4 * pairs)
    return qos


def load_calibration(layout: Layout, path: str):
    """Return the LinkCalibration in a params file (None for ''), or raise StartupError."""
    if not path:
        return None
    from uwb_relpose.tracking.calibration import load_calibration_file
    try:
        return load_calibration_file(layout, path)
    except LayoutError as exc:
        raise StartupError(f'calibration_file: {exc}') from None


def reject_changes(params) -> SetParametersResult:
    """Refuse run-time changes of read-only parameters with a reason."""
    names = ', '.join(p.name for p in params)
    return SetParametersResult(successful=False,
                               reason=f'{names}: read-only; restart the node with new values')


def to_seconds(stamp) -> float:
    """Return a builtin_interfaces/Time as float seconds."""
    return stamp.sec + stamp.nanosec * 1e-9


def to_nanoseconds(stamp) -> int:
    """Return a builtin_interfaces/Time as integer nanoseconds (exact)."""
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def from_nanoseconds(msg_time, ns: int) -> None:
    """Fill a builtin_interfaces/Time in place from integer nanoseconds (exact)."""
    msg_time.sec, msg_time.nanosec = divmod(int(ns), 1_000_000_000)


def from_seconds(msg_time, t: float) -> None:
    """Fill a builtin_interfaces/Time in place from float seconds."""
    sec = int(np.floor(t))
    msg_time.sec = sec
    msg_time.nanosec = min(int(round((t - sec) * 1e9)), 999_999_999)


def fill_pose(pose: Pose, position, rotation) -> None:
    """Fill a geometry_msgs/Pose from a position and a rotation matrix."""
    q = geometry.rotation_to_quaternion(np.asarray(rotation, float))
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in position)
    (pose.orientation.x, pose.orientation.y, pose.orientation.z,
     pose.orientation.w) = (float(v) for v in q)


def pose_arrays(pose: Pose):
    """Return (position (3,), rotation (3, 3)) of a geometry_msgs/Pose."""
    p, o = pose.position, pose.orientation
    return (np.array([p.x, p.y, p.z]),
            geometry.quaternion_to_rotation(np.array([o.x, o.y, o.z, o.w])))


def diagnostic_status(name: str, level: int, message: str, values: dict,
                      hardware_id: str = '') -> DiagnosticStatus:
    """Return a DiagnosticStatus whose values are str()-ed."""
    status = DiagnosticStatus(level=bytes([level]), name=name, message=message,
                              hardware_id=hardware_id)
    status.values = [KeyValue(key=str(k), value=_fmt(v)) for k, v in values.items()]
    return status


def diagnostic_array(node, name: str, level: int, message: str, values: dict,
                     hardware_id: str = '', more=()) -> DiagnosticArray:
    """Return a DiagnosticArray with one status (and any `more` statuses after it)."""
    arr = DiagnosticArray()
    arr.header.stamp = node.get_clock().now().to_msg()
    arr.status = [diagnostic_status(name, level, message, values, hardware_id), *more]
    return arr


def _fmt(v) -> str:
    if isinstance(v, float):
        return f'{v:.6g}'
    return str(v)


OK = DiagnosticStatus.OK[0] if isinstance(DiagnosticStatus.OK, bytes) else DiagnosticStatus.OK
WARN = DiagnosticStatus.WARN[0] if isinstance(DiagnosticStatus.WARN, bytes) else \
    DiagnosticStatus.WARN
ERROR = DiagnosticStatus.ERROR[0] if isinstance(DiagnosticStatus.ERROR, bytes) else \
    DiagnosticStatus.ERROR
