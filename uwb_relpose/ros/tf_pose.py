"""
The relative pose as a TF transform host_frame -> tracked_frame (pure message building).

tf2_ros (the broadcaster) comes with a system ROS 2 install, not with the PyPI wheels, so the
message is built here, where it can be tested anywhere, and only the estimator broadcasts it.
"""

from geometry_msgs.msg import TransformStamped
import numpy as np

from uwb_relpose.core import geometry


def pose_transform(stamp_ns: int, host_frame: str, tracked_frame: str, position,
                   rotation) -> TransformStamped:
    """
    Return the TransformStamped of FB in FG: parent host_frame, child tracked_frame.

    TF's transform parent -> child maps child coordinates into the parent, which is exactly
    (t, C) of the range model d_ij = |t + C p_i - a_j|.
    """
    if not host_frame or not tracked_frame or host_frame == tracked_frame:
        raise ValueError('host_frame/tracked_frame: must be two different non-empty names, '
                         f'got {host_frame!r} and {tracked_frame!r}')
    msg = TransformStamped()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
    msg.header.frame_id = host_frame
    msg.child_frame_id = tracked_frame
    t = msg.transform.translation
    t.x, t.y, t.z = (float(v) for v in np.asarray(position, float))
    q = geometry.rotation_to_quaternion(np.asarray(rotation, float))
    r = msg.transform.rotation
    r.x, r.y, r.z, r.w = (float(v) for v in q)
    return msg
