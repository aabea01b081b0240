"""
monitor: print the estimator's error against the simulator's ground truth, once a second.

    ros2 run uwb_relpose monitor --ros-args -p duration:=10.0

Each line: poses received in the last second, the position and rotation error of the latest
pose against the ground truth at its stamp, beside the CRLB 1-sigma (sqrt of the trace of the
published covariance blocks), and the running NEES (normalised estimation error squared,
expected 6 for a consistent estimator). With `robots` set (the multi-robot layout file) it
prints one line per robot and second, from `<robot>/uwb/pose` and `<robot>/uwb/ground_truth`.
"""

from collections import deque
from functools import partial
from typing import List, Optional

from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
import numpy as np
from rclpy.node import Node
from rclpy.parameter import Parameter

from uwb_relpose.core import geometry
from uwb_relpose.core.crlb import crlb_errors
from uwb_relpose.core.stats import chi2_quantile
from uwb_relpose.ros import node_common as nc
from uwb_relpose.tracking.fleet import check_robot_names


STARTUP_GRACE = 30.0       # s to wait for the first pose before counting without one


class RobotErrors:
    """One robot's ground truth buffer and error rows."""

    def __init__(self, name: str):
        self.name = name
        self.truth = deque(maxlen=2000)
        self.rows = []
        self.count = 0             # poses since the last printed line
        self.epochs = 0            # ground-truth epochs since the monitor started counting
        self.poses = 0             # poses since then (poses / epochs: epochs lost)


class MonitorNode(Node):
    """Compare uwb/pose with uwb/ground_truth, per robot when `robots` is set."""

    NODE_NAME = 'monitor'

    def __init__(self, **kwargs):
        super().__init__(self.NODE_NAME, **kwargs)
        self.duration = nc.declare(self, 'duration', 0.0, 'Stop this many seconds after the '
                                   'first pose (0: run until interrupted).', lo=0.0, hi=1e6)
        names = self.declare_parameter('robots', Parameter.Type.STRING_ARRAY, nc.descriptor(
            'robots', nc.DESCRIPTIONS['robots'])).value or []
        bad = check_robot_names(names)
        if bad is not None:
            raise nc.StartupError(f'robots: {bad!r} is not a valid robot name')
        self.robots = [RobotErrors(n) for n in names] or [RobotErrors('')]
        self.exit_code = None
        self.first = None          # when the first pose arrived (the duration starts then)
        for robot in self.robots:
            prefix = f'{robot.name}/' if robot.name else ''
            self.create_subscription(PoseStamped, f'{prefix}uwb/ground_truth',
                                     partial(self._on_truth, robot), 100)
            self.create_subscription(PoseWithCovarianceStamped, f'{prefix}uwb/pose',
                                     partial(self._on_pose, robot), 100)
        self.start = self.get_clock().now().nanoseconds * 1e-9
        self.create_timer(1.0, self._on_second)
        self.named = bool(names)
        head = f'{"robot":>8} ' if self.named else ''
        print(f'{"t[s]":>5} {head}{"poses":>5} {"pos_err[m]":>10} {"crlb_pos[m]":>11} '
              f'{"rot_err[rad]":>12} {"crlb_rot[rad]":>13} {"NEES":>6}', flush=True)

    def _on_truth(self, robot: RobotErrors, msg: PoseStamped) -> None:
        pos, rot = nc.pose_arrays(msg.pose)
        robot.truth.append((nc.to_seconds(msg.header.stamp), pos, rot))
        if self.first is not None:
            robot.epochs += 1

    def _on_pose(self, robot: RobotErrors, msg: PoseWithCovarianceStamped) -> None:
        if not robot.truth:
            return
        stamp = nc.to_seconds(msg.header.stamp)
        truth = _interpolate(robot.truth, stamp)
        if truth is None:
            return
        pos, rot = nc.pose_arrays(msg.pose.pose)
        cov = np.array(msg.pose.covariance).reshape(6, 6)
        err = np.concatenate([pos - truth[0], geometry.so3_log(rot @ truth[1].T)])
        # 4-DOF poses carry zero roll/pitch variance: the pseudo-inverse scores the rest.
        nees = float(err @ np.linalg.pinv(cov, hermitian=True) @ err)
        robot.rows.append((np.linalg.norm(err[:3]), np.linalg.norm(err[3:]),
                           *crlb_errors(cov), nees))
        robot.count += 1
        if self.first is not None:
            robot.poses += 1

    def _on_second(self) -> None:
        now = self.get_clock().now().nanoseconds * 1e-9
        if not any(r.rows for r in self.robots) and now - self.start < STARTUP_GRACE:
            # The nodes take a few seconds to start (imports, discovery): the duration counts
            # from the first pose, so a short demo still shows its full length of tracking.
            return
        if self.first is None:
            self.first = now - 1.0
        t = now - self.first
        for robot in self.robots:
            head = f'{robot.name:>8} ' if self.named else ''
            if robot.rows:
                e_pos, e_rot, c_pos, c_rot, _ = robot.rows[-1]
                nees = np.mean([r[4] for r in robot.rows])
                print(f'{t:5.1f} {head}{robot.count:5d} {e_pos:10.3f} {c_pos:11.3f} '
                      f'{e_rot:12.3f} {c_rot:13.3f} {nees:6.2f}', flush=True)
            else:
                print(f'{t:5.1f} {head}{0:5d}  (no pose yet)', flush=True)
            robot.count = 0
        if self.duration and t >= self.duration and self.exit_code is None:
            codes = [self._summary(robot) for robot in self.robots]
            self.exit_code = max(codes)

    def finished(self) -> bool:
        """Return True once the requested duration has passed (run_node then stops)."""
        return self.exit_code is not None

    def _summary(self, robot: RobotErrors) -> int:
        """Print a robot's RMSE and NEES; return the exit code (1 if no pose arrived)."""
        head = f'summary {robot.name}' if robot.name else 'summary'
        if not robot.rows:
            print(f'{head}: no pose received', flush=True)
            return 1
        print(summary_line(head, robot.rows, robot.poses, robot.epochs), flush=True)
        return 0


# A published covariance this wide declares a direction unknown (the estimator's
# unobservable_variance, 1e6 by default), not a bound: such a pose is left out of the CRLB's
# RMS, which one declared variance would otherwise dominate (a rotation "CRLB" of 96 rad).
DECLARED_POSITION_M = 100.0
DECLARED_ROTATION_RAD = np.pi


def summary_line(head: str, rows, poses: int, epochs: int) -> str:
    """Return the summary of error rows (pos err, rot err, CRLB pos, CRLB rot, NEES)."""
    arr = np.array(rows, float)
    n = len(arr)
    # A consistent 6-DOF estimator's NEES sum over n independent epochs is chi-square
    # with 6n dof: its two-sided 99% band for the mean.
    lo, hi = chi2_quantile([0.005, 0.995], 6 * n) / n
    declared = (arr[:, 2] > DECLARED_POSITION_M) | (arr[:, 3] > DECLARED_ROTATION_RAD)
    bound = arr[~declared]

    def rms(col):
        return f'{np.sqrt(np.mean(col ** 2)):.3f}' if len(col) else 'n/a'
    left_out = (f'; {int(declared.sum())} pose(s) declaring a direction unknown left out of '
                'the CRLB' if declared.any() else '')
    return (f'{head}: {n} poses, RMSE position {rms(arr[:, 0])} m (CRLB {rms(bound[:, 2])}), '
            f'rotation {rms(arr[:, 1])} rad (CRLB {rms(bound[:, 3])}), mean NEES '
            f'{arr[:, 4].mean():.2f} (6 if consistent; 99% band {lo:.2f}-{hi:.2f}); {poses} '
            f'poses for {epochs} simulated epochs{left_out}')


def _interpolate(samples, stamp: float):
    """Return the truth (position, rotation) at stamp by linear / geodesic interpolation."""
    times = np.array([s[0] for s in samples])
    k = int(np.searchsorted(times, stamp))
    if k == 0 or k >= len(samples):
        # Up to one truth period outside the buffer is accepted (the truth is published per
        # epoch, the pose may be stamped with a range measured just after it).
        if k == len(samples) and stamp - times[-1] <= 0.2:
            return samples[-1][1], samples[-1][2]
        return None
    (t0, p0, r0), (t1, p1, r1) = samples[k - 1], samples[k]
    a = (stamp - t0) / max(t1 - t0, 1e-9)
    rot = geometry.so3_exp(a * geometry.so3_log(r1 @ r0.T)) @ r0
    return p0 + a * (p1 - p0), rot


def main(args: Optional[List[str]] = None) -> int:
    """Run the monitor node."""
    return nc.run_node(MonitorNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
