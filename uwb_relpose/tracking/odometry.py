"""
Both robots' odometry: each robot's pose in its own odometry frame, at any rate (pure).

The relative pose T (tracked in host) of two epochs is tied by both robots' motion between
them: with A, B each robot's pose in its own odometry frame, T = A^-1 W B for an unknown but
fixed W between the two odometry frames, so T(k+1) = dA^-1 T(k) dB with the body-frame
increments dA = A(k)^-1 A(k+1) and dB = B(k)^-1 B(k+1). The odometry frames themselves (and
their drift) never enter. An OdometryBuffer holds one robot's poses and gives its pose at any
stamp (linear in position, along the geodesic in rotation between samples, a constant-velocity
extrapolation up to `timeout` past the last one); OdometryNoise gives the covariance of an
increment from the noise parameters.
"""

from bisect import bisect_right
from dataclasses import dataclass
import math
from typing import Optional, Tuple

import numpy as np

from uwb_relpose.core import geometry


# Positions beyond 1000 km are no pose of a robot in its odometry frame, nor a relative pose
# of two robots (and their squares would overflow a cost): an odometry pose or a prior out
# there is refused.
MAX_POSITION = 1e6
# A sample is a jump (one poisoned message, or the odometry starting over) when it leaves the
# constant-velocity continuation of the two before it by more than any vehicle could: with
# accelerations up to A, p(t2) - p(t1) - v dt lies within A dt (dt + dt0) / 2 (dt0, dt the two
# gaps; v the mean velocity over the first: A dt^2 / 2 from the acceleration over the gap,
# A dt0 / 2 between that mean and the velocity at t1), and the same for the rotation with the
# angular acceleration. JUMP_FLOOR_* is added to both: a visual-inertial or wheel filter
# corrects its output in steps of centimetres and a fraction of a degree, and such steps
# belong to the odometry (its factor in the window judges them), with a wide margin.
JUMP_FLOOR_POSITION = 0.2          # m
JUMP_FLOOR_ROTATION = 0.1          # rad (5.7 deg)


@dataclass
class OdometryNoise:
    """
    The error of one robot's odometry increments (the estimator's odom_* parameters).

    translation: std of each axis of an increment's position error as a fraction of the
    distance travelled; rotation: random walk of its rotation error per axis (rad per
    sqrt(s)); yaw_drift: a slow yaw-rate error (rad/s) taken as a further std of yaw_drift * dt
    per increment; floor: a random walk of the position error (m per sqrt(s)) that keeps a
    standing robot's increment from claiming perfect knowledge (wheel slip, vibration). The
    defaults and their reasons are TrackerConfig's odom_* fields (from_config).
    """

    translation: float
    rotation: float
    yaw_drift: float
    floor: float

    @classmethod
    def from_config(cls, config) -> 'OdometryNoise':
        """Return the noise a TrackerConfig's odom_* fields state."""
        return cls(config.odom_translation_noise, config.odom_rotation_noise,
                   config.odom_yaw_drift, config.odom_translation_floor)

    def covariance(self, dp: np.ndarray, dt: float) -> np.ndarray:
        """Return the (6, 6) covariance of an increment [dp, dtheta] over dt s (body frame)."""
        dt = max(float(dt), 0.0)
        var_t = (self.translation * float(np.linalg.norm(dp))) ** 2 + self.floor ** 2 * dt
        var_r = self.rotation ** 2 * dt
        cov = np.zeros((6, 6))
        cov[0, 0] = cov[1, 1] = cov[2, 2] = var_t
        cov[3, 3] = cov[4, 4] = var_r
        cov[5, 5] = var_r + (self.yaw_drift * dt) ** 2
        return cov


@dataclass
class Increment:
    """A robot's motion between two epochs in the body frame of the first: A(k+1) = A(k) dA."""

    dt_s: float
    translation: np.ndarray          # (3,) metres, in the body frame at k
    rotation: np.ndarray             # (3, 3)
    covariance: np.ndarray           # (6, 6) of [dp, dtheta] (right, body-frame errors)


class OdometryBuffer:
    """One robot's odometry poses in time order (stamps in ns), kept for `horizon` seconds."""

    def __init__(self, horizon: float = 60.0, timeout: float = 0.5,
                 max_acceleration: float = math.inf,
                 max_angular_acceleration: float = math.inf):
        self.horizon = int(horizon * 1e9)
        self.timeout = int(timeout * 1e9)
        self.max_acceleration = float(max_acceleration)
        self.max_angular_acceleration = float(max_angular_acceleration)
        self._t = []                  # lists, not deques: bisect indexes them
        self._pos = []
        self._rot = []
        self._cov = []                # each pose's covariance (6, 6) as sent, or None
        self._jumps = []              # samples refused as jumps since the last accepted one
        self.restarts = 0             # times three of them agreed: the odometry started over
        self.covariance_unusable = 0  # increments whose poses' covariances did not grow
        # Samples taken back after they were stored (_odd_one_out), and for each the stamp
        # (ns) of the sample before it: the poses after that one have moved.
        self.retracted = 0
        self.moved_after = []

    def __len__(self) -> int:
        return len(self._t)

    def add(self, stamp: int, position, rotation, covariance=None) -> Optional[str]:
        """
        Store one pose; return None or why it was rejected.

        A rejected pose changes no stored pose; a jump (_moves_on) is kept as a vote for the
        odometry having started over (three such votes that agree start the buffer over).
        """
        pos = np.asarray(position, float)
        rot = np.asarray(rotation, float)
        if stamp == 0:
            return 'odom_unset_stamp'
        if pos.shape != (3,) or rot.shape != (3, 3) or not (np.all(np.isfinite(pos))
                                                            and np.all(np.isfinite(rot))):
            return 'odom_nan'
        if np.abs(pos).max() > MAX_POSITION:
            return 'odom_out_of_range'
        if abs(np.linalg.det(rot) - 1.0) > 1e-3 or np.abs(rot @ rot.T - np.eye(3)).max() > 1e-3:
            return 'odom_bad_orientation'
        if covariance is not None:
            covariance = np.asarray(covariance, float)
            if covariance.size != 36 or not np.all(np.isfinite(covariance)) or \
                    np.abs(covariance).max() > 1e30:
                return 'odom_bad_covariance'
            covariance = covariance.reshape(6, 6)
        # Never started over by one message: a clock that really went back restarts the
        # ranges' timeline too, and the Tracker then clears the odometry (Fusion.reset).
        if self._t and stamp <= self._t[-1]:
            return 'odom_stamp_backwards'
        if len(self._t) >= 2 and not self._moves_on(self._t[-2], self._pos[-2],
                                                    self._rot[-2], self._t[-1],
                                                    self._pos[-1], self._rot[-1],
                                                    stamp, pos, rot) \
                and not self._odd_one_out(stamp, pos, rot):
            # Refused. Three refused in a row that move on from each other as a vehicle
            # would are the odometry started over (a reset, a relocalisation, or a first
            # pose that was itself wrong): so does the buffer, from those three.
            self._jumps = self._jumps[-2:] + [(int(stamp), pos.copy(), rot.copy(), covariance)]
            if len(self._jumps) < 3 or not self._moves_on(*self._jumps[0][:3],
                                                          *self._jumps[1][:3],
                                                          *self._jumps[2][:3]):
                return 'odom_jump'
            jumps = self._jumps
            self.clear()
            self.restarts += 1
            for sample in jumps:
                self._push(*sample)
            return None
        self._jumps = []
        self._push(int(stamp), pos.copy(), rot.copy(), covariance)
        if self._t[-1] - self._t[0] > 2 * self.horizon:     # trim now and then, in one go
            k = bisect_right(self._t, self._t[-1] - self.horizon)
            del self._t[:k], self._pos[:k], self._rot[:k], self._cov[:k]
        return None

    def _push(self, stamp: int, pos: np.ndarray, rot: np.ndarray, covariance) -> None:
        """Store one sample at the end (its stamp newer than every stored one)."""
        self._t.append(stamp)
        self._pos.append(pos)
        self._rot.append(rot)
        self._cov.append(covariance)

    def clear(self) -> None:
        """Forget every pose."""
        self._t.clear()
        self._pos.clear()
        self._rot.clear()
        self._cov.clear()
        self._jumps = []

    def _odd_one_out(self, stamp: int, pos: np.ndarray, rot: np.ndarray) -> bool:
        """
        Take the newest stored sample back if it, not this refused one, is the odd one out.

        A faulty sample within the bounds is stored, and the good one after it then fails
        the test against the continuation through it: the forward test alone would blame the
        wrong one. Of the two, the one farther (in units of its own bound) from the
        continuation of the two samples before the newest is the faulty one. If that is the
        newest stored sample and this one continues those two, the newest is removed (the
        stamp before it kept in moved_after, for the window) and this one is taken; returns
        True.
        """
        if len(self._t) < 3 or self._jumps:
            return False
        before = (self._t[-3], self._pos[-3], self._rot[-3], self._t[-2], self._pos[-2],
                  self._rot[-2])
        new = self._deviation(*before, stamp, pos, rot)
        newest = self._deviation(*before, self._t[-1], self._pos[-1], self._rot[-1])
        if not (new <= 1.0 and new < newest):
            return False
        self.moved_after.append(self._t[-2])
        for a in (self._t, self._pos, self._rot, self._cov):
            a.pop()
        self.retracted += 1
        return True

    def _deviation(self, t0, p0, r0, t1, p1, r1, t2, p2, r2) -> float:
        """
        Return how far sample 2 lies from the continuation of samples 0 and 1 (_moves_on).

        In units of the bounds: the larger of the position and the rotation offset, each
        over its limit; <= 1 exactly where _moves_on is True.
        """
        cont = self._continuation(t0, p0, t1, p1, t2, p2)
        if cont is None:
            return math.inf
        ratio, off, lim_p, lim_r = cont
        turn = geometry.so3_log(r0.T @ r1) * ratio
        return max(float(np.linalg.norm(off)) / lim_p,
                   _angle(r1 @ geometry.so3_exp(turn), r2) / lim_r)

    def _moves_on(self, t0, p0, r0, t1, p1, r1, t2, p2, r2) -> bool:
        """
        Return True if sample 2 continues samples 0 and 1 as a vehicle could (JUMP_FLOOR_*).

        The constant-velocity continuation of 0 -> 1 (world-frame velocity, body-frame turn
        rate) to t2, against the bounds that max_acceleration and max_angular_acceleration
        allow over the two gaps.
        """
        cont = self._continuation(t0, p0, t1, p1, t2, p2)
        if cont is None:
            return False
        ratio, off, lim_p, lim_r = cont
        if not float(off @ off) <= lim_p * lim_p:
            return False
        # The angle from the continuation is at most the turn 1 -> 2 plus the continued one
        # (the triangle inequality on SO(3)); that, from traces, settles nearly every sample.
        if _angle(r1, r2) + ratio * _angle(r0, r1) <= lim_r:
            return True
        turn = geometry.so3_log(r0.T @ r1) * ratio
        return _angle(r1 @ geometry.so3_exp(turn), r2) <= lim_r

    def _continuation(self, t0, p0, t1, p1, t2, p2):
        """
        Return (dt / dt0, position offset, position limit, rotation limit), or None.

        The offset of p2 from the constant-velocity continuation of p0 -> p1, and the bounds
        A dt (dt + dt0) / 2 plus the floors over the two gaps; None for a gap <= 0.
        """
        dt0, dt = (t1 - t0) * 1e-9, (t2 - t1) * 1e-9
        if dt <= 0.0 or dt0 <= 0.0:
            return None
        ratio, span = dt / dt0, dt * (dt + dt0) / 2.0
        return (ratio, p2 - p1 - (p1 - p0) * ratio,
                JUMP_FLOOR_POSITION + self.max_acceleration * span,
                JUMP_FLOOR_ROTATION + self.max_angular_acceleration * span)

    def newest_stamp(self) -> Optional[int]:
        """Return the newest stored stamp in ns, or None."""
        return self._t[-1] if self._t else None

    def pose_at(self, stamp: int) -> Optional[Tuple[np.ndarray, np.ndarray]]:
        """
        Return (position, rotation) at stamp, or None if the odometry does not cover it.

        Between samples: linear in position, the geodesic in rotation. After the last one, for
        at most `timeout`, the last interval's motion is continued (constant velocity); before
        the first, or further after the last, there is no pose.
        """
        ts = self._t
        if not ts or stamp < ts[0] or stamp > ts[-1] + self.timeout:
            return None
        if len(ts) == 1:                          # no motion known yet: the one pose
            return self._pos[0].copy(), self._rot[0].copy()
        i = min(bisect_right(ts, stamp) - 1, len(ts) - 2)
        t0, t1 = ts[i], ts[i + 1]
        s = (stamp - t0) / (t1 - t0)              # beyond 1: the last interval, continued
        p0, p1, r0, r1 = self._pos[i], self._pos[i + 1], self._rot[i], self._rot[i + 1]
        turn = geometry.so3_log(r0.T @ r1)
        return p0 + s * (p1 - p0), r0 @ geometry.so3_exp(s * turn)

    def covariance_at(self, stamp: int) -> Optional[np.ndarray]:
        """Return the poses' covariance at a covered stamp (linear between samples), or None."""
        ts = self._t
        if not ts or stamp < ts[0] or stamp > ts[-1] + self.timeout:
            return None
        i = min(bisect_right(ts, stamp) - 1, len(ts) - 1)
        a = self._cov[i]
        if i + 1 == len(ts) or a is None:
            return a
        b = self._cov[i + 1]
        if b is None:
            return None
        s = (stamp - ts[i]) / (ts[i + 1] - ts[i])
        return (1.0 - s) * a + s * b

    def increment(self, t0: int, t1: int, noise: OdometryNoise,
                  from_messages: bool = False) -> Optional[Increment]:
        """
        Return the body-frame motion from stamp t0 to t1 (None if not covered).

        Its covariance is the noise model's; from_messages: the growth of the poses' own
        covariances instead (as sent, nav_msgs order, in the odometry frame: a dead-reckoned
        pose's covariance grows by each step's), turned into the body frame at t0, plus the
        model's standing floor (odom_translation_floor, odom_rotation_noise over dt) so that
        an axis the messages hold constant (z of a planar odometry) is not taken as exact.
        Where the covariances did not grow (constant; or shrank, reset: not positive
        semi-definite), or a pose has none, the model's, counted in covariance_unusable.
        """
        a = self.pose_at(t0)
        b = self.pose_at(t1)
        if a is None or b is None:
            return None
        dp = a[1].T @ (b[0] - a[0])
        dt = (t1 - t0) * 1e-9
        cov = None
        if from_messages:
            c0, c1 = self.covariance_at(t0), self.covariance_at(t1)
            if c0 is not None and c1 is not None:
                grow = c1 - c0
                g = np.zeros((6, 6))
                g[:3, :3] = g[3:, 3:] = a[1].T
                grow = g @ (0.5 * (grow + grow.T)) @ g.T
                scale = float(np.abs(grow).max())
                grew = scale > 1e-12 * float(np.abs(c1).max())
                if grew and np.linalg.eigvalsh(grow)[0] >= -1e-9 * scale:
                    floor = noise.covariance(np.zeros(3), dt)
                    floor[5, 5] = floor[3, 3]      # not the yaw drift: the messages state theirs
                    cov = grow + floor
            if cov is None:
                self.covariance_unusable += 1
        return Increment(dt, dp, a[1].T @ b[1], noise.covariance(dp, dt) if cov is None else cov)


def _angle(ra: np.ndarray, rb: np.ndarray) -> float:
    """Return the angle of the rotation ra^T rb (rad), from its trace."""
    cos = 0.5 * (float(np.vdot(ra, rb)) - 1.0)
    return math.acos(min(1.0, max(-1.0, cos)))


def predict(t: np.ndarray, c: np.ndarray, host: Increment, tracked: Increment):
    """Return T(k+1) = dA^-1 T(k) dB as (position, rotation) for T(k) = (t, c)."""
    ra_t = host.rotation.T
    return ra_t @ (t + c @ tracked.translation - host.translation), ra_t @ c @ tracked.rotation


def between_jacobians(t_next: np.ndarray, c: np.ndarray, host: Increment,
                      tracked: Increment):
    """
    Return (J_k (6, 6), covariance (6, 6)) of the odometry residual between two epochs.

    The residual is e = [t(k+1) - t_pred, log(C(k+1) C_pred^T)] in the package's left
    (host-frame) chart, t_pred, C_pred = predict(t(k), C(k), dA, dB); its Jacobian with respect
    to epoch k+1's state is the identity (to first order), J_k the one with respect to epoch
    k's. The covariance maps both increments' body-frame errors (host: position, rotation;
    tracked: the same) into e: G_A = [[R_A^T, -[t_pred]x], [0, I]], G_B = [[-R_A^T C, 0],
    [0, -C_pred]].
    """
    ra_t = host.rotation.T
    cdb = c @ tracked.translation
    jk = np.zeros((6, 6))
    jk[:3, :3] = -ra_t
    jk[:3, 3:] = ra_t @ geometry.skew(cdb)
    jk[3:, 3:] = -ra_t
    c_pred = ra_t @ c @ tracked.rotation
    ga = np.zeros((6, 6))
    ga[:3, :3] = ra_t
    ga[:3, 3:] = -geometry.skew(t_next)
    ga[3:, 3:] = np.eye(3)
    gb = np.zeros((6, 6))
    gb[:3, :3] = -ra_t @ c
    gb[3:, 3:] = -c_pred
    cov = ga @ host.covariance @ ga.T + gb @ tracked.covariance @ gb.T
    return jk, 0.5 * (cov + cov.T)


def rotation_from_quaternion(q) -> Optional[np.ndarray]:
    """Return the rotation of an (x, y, z, w) quaternion, or None if it is not usable."""
    q = np.asarray(q, float)
    if q.shape != (4,) or not np.all(np.isfinite(q)) or not math.isfinite(float(q @ q)) \
            or float(q @ q) < 1e-12:
        return None
    return geometry.quaternion_to_rotation(q)
