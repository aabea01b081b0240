"""
rviz markers of one epoch: anchors, tags at the estimate, 1-sigma ellipsoid, mirror twin.

Pure message building (visualization_msgs ships with the message wheels; no rclpy here), so
the markers' content is tested without DDS. Every marker is in the host frame FG.
"""

from typing import Optional

from builtin_interfaces.msg import Duration, Time
from geometry_msgs.msg import Point
import numpy as np
from std_msgs.msg import ColorRGBA

from uwb_relpose.core import geometry
from visualization_msgs.msg import Marker

ANCHOR_COLOR = (0.2, 0.4, 1.0, 1.0)
TAG_COLOR = (0.1, 0.8, 0.2, 1.0)
ELLIPSOID_COLOR = (0.1, 0.8, 0.2, 0.35)
TWIN_COLOR = (1.0, 0.45, 0.0, 0.8)       # another colour: a pose that fits as well
RADIO_DIAMETER = 0.15                     # m, the size a radio is drawn at


def ellipsoid_axes(covariance) -> tuple:
    """
    Return (diameters (3,), rotation (3, 3)) of the 1-sigma ellipsoid of a 3x3 covariance.

    The diameters are 2 sqrt(eigenvalues) (a SPHERE marker's scale is its diameter); the
    rotation's columns are the eigenvectors, made a proper rotation (det +1) for a quaternion.
    """
    cov = np.asarray(covariance, float)
    if cov.shape != (3, 3) or not np.all(np.isfinite(cov)):
        raise ValueError('covariance: position block must be a finite 3x3 matrix')
    vals, vecs = np.linalg.eigh(0.5 * (cov + cov.T))
    if np.linalg.det(vecs) < 0.0:
        vecs[:, 2] = -vecs[:, 2]
    return 2.0 * np.sqrt(np.clip(vals, 0.0, None)), vecs


def _marker(ns: str, mid: int, mtype: int, frame: str, stamp, color, lifetime: float) -> Marker:
    m = Marker()
    m.header.frame_id = frame
    m.header.stamp = stamp
    m.ns, m.id, m.type, m.action = ns, mid, mtype, Marker.ADD
    m.pose.orientation.w = 1.0
    m.color = ColorRGBA(r=color[0], g=color[1], b=color[2], a=color[3])
    sec = int(lifetime)
    m.lifetime = Duration(sec=sec, nanosec=int(round((lifetime - sec) * 1e9)))
    return m


def _points(marker: Marker, points) -> None:
    marker.points = [Point(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in points]


def _ns(robot: str, what: str) -> str:
    return f'{robot}/{what}' if robot else what


def anchor_marker(anchors, frame: str, stamp, lifetime: float = 0.0) -> Marker:
    """Return the host's anchors as one SPHERE_LIST (ns 'anchors'; lifetime 0 = forever)."""
    m = _marker('anchors', 0, Marker.SPHERE_LIST, frame, stamp, ANCHOR_COLOR, lifetime)
    m.scale.x = m.scale.y = m.scale.z = RADIO_DIAMETER
    _points(m, np.asarray(anchors, float))
    return m


def tag_marker(tags, position, rotation, ns: str, frame: str, stamp, color=TAG_COLOR,
               lifetime: float = 1.0, mid: int = 0) -> Marker:
    """Return the tags placed at a pose, t + C p_i in FG, as one SPHERE_LIST."""
    m = _marker(ns, mid, Marker.SPHERE_LIST, frame, stamp, color, lifetime)
    m.scale.x = m.scale.y = m.scale.z = RADIO_DIAMETER
    host = np.asarray(tags, float) @ np.asarray(rotation, float).T + np.asarray(position, float)
    _points(m, host)
    return m


def ellipsoid_marker(position, covariance, ns: str, frame: str, stamp,
                     lifetime: float = 1.0) -> Marker:
    """Return the 1-sigma position ellipsoid of a 6x6 (or 3x3) covariance as a SPHERE."""
    diameters, axes = ellipsoid_axes(np.asarray(covariance, float)[:3, :3])
    m = _marker(ns, 0, Marker.SPHERE, frame, stamp, ELLIPSOID_COLOR, lifetime)
    m.pose.position.x, m.pose.position.y, m.pose.position.z = (float(v) for v in position)
    q = geometry.rotation_to_quaternion(axes)
    (m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z,
     m.pose.orientation.w) = (float(v) for v in q)
    m.scale.x, m.scale.y, m.scale.z = (float(v) for v in diameters)
    return m


def delete_marker(ns: str, frame: str, stamp, mid: int = 0) -> Marker:
    """Return a DELETE for a marker that has nothing to show this time (the resolved twin)."""
    m = _marker(ns, mid, Marker.SPHERE_LIST, frame, stamp, (0.0, 0.0, 0.0, 0.0), 0.0)
    m.action = Marker.DELETE
    return m


def twins(result) -> list:
    """Return the (position, rotation) of the mirror twins of an ambiguous result."""
    if not result.ambiguous:
        return []
    out = []
    for alt in result.alternatives:
        pos, rot = np.asarray(alt['position'], float), np.asarray(alt['rotation'], float)
        # The list may hold the estimate itself: only a distinct pose is a twin.
        if np.linalg.norm(pos - result.position) > 1e-6 or \
                geometry.rotation_error(result.rotation, rot) > 1e-6:
            out.append((pos, rot))
    return out


def robot_markers(result, tags, robot: str, frame: str, stamp, lifetime: float = 1.0,
                  max_twins: int = 3) -> list:
    """
    Return the markers of one robot's published result (a PoseResult-like object).

    Namespaces `<robot>/tags`, `<robot>/ellipsoid`, `<robot>/twin` ('tags', ... for an
    unnamed single robot); the twin ids are deleted when the epoch is not ambiguous, so a
    resolved twin disappears at once.
    """
    out = [tag_marker(tags, result.position, result.rotation, _ns(robot, 'tags'), frame,
                      stamp, lifetime=lifetime)]
    if result.covariance is not None:
        out.append(ellipsoid_marker(result.position, result.covariance,
                                    _ns(robot, 'ellipsoid'), frame, stamp, lifetime))
    found = twins(result)[:max_twins]
    for k in range(max_twins):
        if k < len(found):
            out.append(tag_marker(tags, found[k][0], found[k][1], _ns(robot, 'twin'), frame,
                                  stamp, TWIN_COLOR, lifetime, mid=k))
        else:
            out.append(delete_marker(_ns(robot, 'twin'), frame, stamp, mid=k))
    return out


def marker_stamp(stamp_ns: Optional[int]) -> Time:
    """Return a builtin_interfaces/Time for integer nanoseconds (0 when None)."""
    sec, nsec = divmod(int(stamp_ns or 0), 1_000_000_000)
    return Time(sec=sec, nanosec=nsec)
