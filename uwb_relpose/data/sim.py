"""
Simulated relative motion, UWB ranging, gravity and odometry (pure numpy).

sim_ranges is its thin ROS wrapper, sim_bag its offline twin. The relative motion is the
pose T of FB in FG; with odometry the host also moves in a world frame (pose A, host_pose),
the tracked robot's world pose is B = A T, and each robot's odometry is its own world motion
seen from its first pose, with increment noise (noisy_odometry).
"""

from dataclasses import dataclass
from typing import Optional

import numpy as np
from numpy.typing import ArrayLike

from uwb_relpose.core import geometry
from uwb_relpose.core.layout import Layout
from uwb_relpose.core.model import predict_ranges

MOTIONS = ('static', 'circle', 'helix', 'random_walk')
SCHEDULES = ('burst', 'spread')
HOST_MOTIONS = ('static', 'circle')
# The sim_ranges parameters of the odometry simulation and their OdometryConfig fields.
ODOMETRY_PARAMETERS = {'odom_rate': 'rate', 'odom_translation_noise': 'translation_noise',
                       'odom_rotation_noise': 'rotation_noise', 'odom_yaw_drift': 'yaw_drift',
                       'host_motion': 'host_motion', 'host_radius': 'host_radius',
                       'host_speed': 'host_speed'}


@dataclass
class MotionConfig:
    """Parameters of the true relative motion of FB in FG."""

    motion: str = 'circle'
    position: tuple = (10.0, 0.0, 1.0)      # static pose, and the start of the random walk
    rpy: tuple = (0.0, 0.0, 0.0)            # static orientation: roll, pitch, yaw (rad)
    radius: float = 10.0                    # circle / helix horizontal radius (m)
    angular_speed: float = 0.1              # circle / helix (rad/s)
    altitude: float = 1.0                   # circle / helix mean altitude (m)
    z_amplitude: float = 1.0                # helix altitude swing (m)
    z_period: float = 30.0                  # helix altitude period (s)
    tilt_amplitude: float = 0.1             # roll / pitch swing of the tracked robot (rad)
    walk_speed: float = 0.5                 # random walk: typical speed (m/s)
    walk_time_constant: float = 5.0         # random walk: velocity correlation time (s)
    min_distance: float = 3.0               # random walk stays within [min, max] distance
    max_distance: float = 15.0

    def validate(self) -> None:
        """Raise ValueError naming the first bad parameter."""
        if self.motion not in MOTIONS:
            raise ValueError(f'motion: must be one of {MOTIONS}, got {self.motion!r}')
        for name in ('radius', 'z_period', 'walk_time_constant', 'max_distance'):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0.0:
                raise ValueError(f'{name}: must be a positive number, got {v!r}')
        if not 0.0 <= self.min_distance < self.max_distance:
            raise ValueError('min_distance: must be >= 0 and below max_distance, got '
                             f'{self.min_distance!r} vs {self.max_distance!r}')
        if len(self.position) != 3 or len(self.rpy) != 3:
            raise ValueError('position/rpy: each must have 3 numbers')


@dataclass
class OdometryConfig:
    """
    Parameters of the simulated odometry of both robots and of the host's world motion.

    The relative motion (MotionConfig) is the same whatever the host does: the host's world
    motion only changes what each robot's odometry sees.
    """

    rate: float = 0.0                       # Hz of odometry messages per robot (0: none)
    # Std of each axis of an increment's position error (body frame), as a fraction of the
    # distance travelled in that increment.
    translation_noise: float = 0.02
    # Std of each axis of an increment's rotation error (body frame) in rad per sqrt(s): a
    # random walk, 0.0035 = 0.2 deg over a 1-s increment.
    rotation_noise: float = 0.0035
    yaw_drift: float = 0.0                  # rad/s: a constant yaw-rate error about body z
    host_motion: str = 'static'             # 'static' (at the world origin) or 'circle'
    host_radius: float = 5.0                # circle radius (m)
    host_speed: float = 0.5                 # circle speed (m/s; negative: clockwise)

    def validate(self) -> None:
        """Raise ValueError naming the first bad parameter."""
        if self.host_motion not in HOST_MOTIONS:
            raise ValueError(f'host_motion: must be one of {HOST_MOTIONS}, got '
                             f'{self.host_motion!r}')
        for name in ('rate', 'translation_noise', 'rotation_noise'):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0.0:
                raise ValueError(f'{name}: must be a number >= 0, got {v!r}')
        for name in ('yaw_drift', 'host_speed'):
            v = getattr(self, name)
            if not np.isfinite(v):
                raise ValueError(f'{name}: must be a finite number, got {v!r}')
        if not np.isfinite(self.host_radius) or self.host_radius <= 0.0:
            raise ValueError(f'host_radius: must be a positive number, got {self.host_radius!r}')

    @classmethod
    def from_parameters(cls, params: dict) -> 'OdometryConfig':
        """
        Return the validated config of sim_ranges parameters (ODOMETRY_PARAMETERS).

        Missing ones take the defaults; other keys are ignored. A ValueError names the
        parameter (odom_rate, ...), not the field.
        """
        cfg = cls(**{f: params[k] for k, f in ODOMETRY_PARAMETERS.items() if k in params})
        try:
            cfg.validate()
        except ValueError as exc:
            name, _, rest = str(exc).partition(':')
            param = {f: k for k, f in ODOMETRY_PARAMETERS.items()}.get(name, name)
            raise ValueError(f'{param}:{rest}') from None
        return cfg


def host_pose(cfg: OdometryConfig, t):
    """
    Return the host's world pose (position (3,), rotation (3, 3)) at time t (s since start).

    The world frame is the host's pose at t = 0. 'static': the identity at every time.
    'circle': the host drives a level circle of host_radius at host_speed, starting at the
    origin heading along +x (turning left for a positive speed), its yaw along its heading.
    An array of times gives (K, 3) and (K, 3, 3).
    """
    t = np.asarray(t, float)
    if cfg.host_motion == 'static':
        return np.zeros(t.shape + (3,)), np.broadcast_to(np.eye(3), t.shape + (3, 3)).copy()
    yaw = cfg.host_speed / cfg.host_radius * t
    r = cfg.host_radius
    pos = np.stack([r * np.sin(yaw), r * (1.0 - np.cos(yaw)), np.zeros_like(yaw)], -1)
    phi = np.stack([np.zeros_like(yaw), np.zeros_like(yaw), yaw], -1)
    return pos, geometry.so3_exp(phi)


def _compose(p_a, r_a, p_b, r_b):
    """Return the poses A B of stacked poses (positions (..., 3), rotations (..., 3, 3))."""
    return p_a + np.einsum('...ij,...j->...i', r_a, p_b), r_a @ r_b


def noisy_odometry(times, positions, rotations, cfg: OdometryConfig, rng):
    """
    Return one robot's odometry poses (K, 3), (K, 3, 3) from its true world poses.

    times (K,) increasing seconds, positions (K, 3) and rotations (K, 3, 3) (body -> world).
    The odometry frame is the robot's first pose, so pose 0 is the identity; each true
    body-frame increment dA = A_k^-1 A_{k+1} is then composed with noise applied on the right
    (in the body frame): a position error N(0, (translation_noise * |dp|)^2) per axis and a
    rotation error exp(N(0, rotation_noise^2 dt) per axis + yaw_drift dt about z). The noise
    is drawn from rng (both arrays in full, whatever the noise sizes, so the draws do not
    depend on them). With zero noise, pose k is A_0^-1 A_k (to rounding).
    """
    t = np.asarray(times, float).reshape(-1)
    pos = np.asarray(positions, float).reshape(-1, 3)
    rot = np.asarray(rotations, float).reshape(-1, 3, 3)
    k = len(t)
    if len(pos) != k or len(rot) != k:
        raise ValueError(f'noisy_odometry: {k} times, {len(pos)} positions and {len(rot)} '
                         'rotations')
    dt = np.diff(t)
    if np.any(~np.isfinite(dt)) or np.any(dt < 0.0):
        raise ValueError('noisy_odometry: times must be finite and increasing')
    if k == 0:
        return np.zeros((0, 3)), np.zeros((0, 3, 3))
    # The true increments in the body frame of their start.
    r_t = np.swapaxes(rot[:-1], -1, -2)
    d_pos = np.einsum('kij,kj->ki', r_t, pos[1:] - pos[:-1])
    d_rot = r_t @ rot[1:]
    e_pos = rng.normal(size=(k - 1, 3)) * (
        cfg.translation_noise * np.linalg.norm(d_pos, axis=-1))[:, None]
    e_rot = rng.normal(size=(k - 1, 3)) * (cfg.rotation_noise * np.sqrt(dt))[:, None]
    e_rot[:, 2] += cfg.yaw_drift * dt
    # Noise on the right: (d_rot, d_pos) composed with (exp(e_rot), e_pos).
    inc_pos, inc_rot = _compose(d_pos, d_rot, e_pos, geometry.so3_exp(e_rot))
    out_pos = np.concatenate([np.zeros((1, 3)), inc_pos])
    out_rot = np.concatenate([np.eye(3)[None], inc_rot])
    # Prefix products (pose k = increment 0 ... increment k-1) by doubling (Hillis-Steele):
    # log2(K) vectorised passes, whose own rounding grows with log K, not K.
    shift = 1
    while shift < k:
        p_new, r_new = _compose(out_pos[:-shift], out_rot[:-shift], out_pos[shift:],
                                out_rot[shift:])
        out_pos = np.concatenate([out_pos[:shift], p_new])
        out_rot = np.concatenate([out_rot[:shift], r_new])
        shift *= 2
    return out_pos, out_rot


def rpy_to_rotation(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Return Rz(yaw) Ry(pitch) Rx(roll) (the ROS fixed-axis convention)."""
    rz = geometry.so3_exp(np.array([0.0, 0.0, yaw]))
    ry = geometry.so3_exp(np.array([0.0, pitch, 0.0]))
    rx = geometry.so3_exp(np.array([roll, 0.0, 0.0]))
    return rz @ ry @ rx


class Motion:
    """True pose of FB in FG as a function of time (seconds since start)."""

    def __init__(self, cfg: MotionConfig, seed: int = 0):
        cfg.validate()
        self.cfg = cfg
        self._rng = np.random.default_rng(seed)
        self._walk_t = 0.0
        self._walk_pos = np.array(cfg.position, float)
        self._walk_vel = np.zeros(3)
        self._walk_yaw = float(cfg.rpy[2])

    def pose(self, t: float):
        """Return (position (3,), rotation (3, 3)) at time t."""
        c = self.cfg
        if c.motion == 'static':
            return np.array(c.position, float), rpy_to_rotation(*c.rpy)
        if c.motion in ('circle', 'helix'):
            ang = c.angular_speed * t
            z = c.altitude
            if c.motion == 'helix':
                z = z + c.z_amplitude * np.sin(2.0 * np.pi * t / c.z_period)
            pos = np.array([c.radius * np.cos(ang), c.radius * np.sin(ang), z])
            # The tracked robot drives along the circle (yaw = heading) and rocks gently.
            yaw = ang + np.pi / 2.0 * np.sign(c.angular_speed or 1.0)
            roll = c.tilt_amplitude * np.sin(0.7 * t)
            pitch = c.tilt_amplitude * np.cos(0.45 * t)
            return pos, rpy_to_rotation(roll, pitch, yaw)
        return self._random_walk(t)

    def _random_walk(self, t: float):
        """Advance an Ornstein-Uhlenbeck velocity to t (monotone time) and return the pose."""
        c = self.cfg
        dt_max = 0.05
        while self._walk_t < t:
            dt = min(dt_max, t - self._walk_t)
            a = np.exp(-dt / c.walk_time_constant)
            noise = self._rng.normal(size=3) * c.walk_speed * np.sqrt(1.0 - a * a)
            self._walk_vel = a * self._walk_vel + noise
            self._walk_vel[2] *= 0.3                    # robots climb slower than they drive
            pos = self._walk_pos + self._walk_vel * dt
            dist = np.linalg.norm(pos[:2])
            # Reflect the horizontal velocity at the distance bounds so the walk stays in range.
            if dist > c.max_distance or dist < c.min_distance:
                radial = pos[:2] / max(dist, 1e-9)
                self._walk_vel[:2] -= 2.0 * np.dot(self._walk_vel[:2], radial) * radial
                pos = self._walk_pos + self._walk_vel * dt
            if abs(pos[2] - c.position[2]) > 2.0 * c.z_amplitude:
                self._walk_vel[2] = -self._walk_vel[2]
                pos[2] = self._walk_pos[2]
            self._walk_pos = pos
            speed = np.linalg.norm(self._walk_vel[:2])
            if speed > 1e-3:
                self._walk_yaw = float(np.arctan2(self._walk_vel[1], self._walk_vel[0]))
            self._walk_t += dt
        roll = c.tilt_amplitude * np.sin(0.7 * t)
        pitch = c.tilt_amplitude * np.cos(0.45 * t)
        return self._walk_pos.copy(), rpy_to_rotation(roll, pitch, self._walk_yaw)


class RangeSimulator:
    """
    Noisy ranges for every tag-anchor pair at given poses (eq. 2-3 plus radio effects).

    Besides the paper's Gaussian noise it can add what real links show: a constant bias per
    link (m, n), one-sided non-line-of-sight outliers (with probability `nlos_probability` a
    range is longer by an exponential amount of mean `nlos_mean`), and dropouts (NaN).
    """

    def __init__(self, layout: Layout, sigma: float = 0.05, seed: int = 0,
                 bias: Optional[ArrayLike] = None,
                 nlos_probability: float = 0.0, nlos_mean: float = 1.0,
                 dropout_probability: float = 0.0):
        if not np.isfinite(sigma) or sigma < 0.0:
            raise ValueError(f'range_sigma: must be >= 0 metres, got {sigma!r}')
        for name, p in (('nlos_probability', nlos_probability),
                        ('dropout_probability', dropout_probability)):
            if not 0.0 <= p <= 1.0:
                raise ValueError(f'{name}: must be a probability in [0, 1], got {p!r}')
        if not np.isfinite(nlos_mean) or nlos_mean <= 0.0:
            raise ValueError(f'nlos_mean: must be a positive length in metres, got {nlos_mean!r}')
        self.layout = layout
        self.sigma = float(sigma)
        self.bias = np.zeros((layout.m, layout.n)) if bias is None else np.asarray(bias, float)
        if self.bias.shape != (layout.m, layout.n) or not np.all(np.isfinite(self.bias)):
            raise ValueError(f'bias: must be finite and shaped {(layout.m, layout.n)}')
        self.nlos_probability = float(nlos_probability)
        self.nlos_mean = float(nlos_mean)
        self.dropout_probability = float(dropout_probability)
        self._rng = np.random.default_rng(seed)

    def ranges(self, position, rotation) -> np.ndarray:
        """Return one noisy (m, n) range matrix (or (..., m, n) for batched poses); NaN = lost."""
        d = predict_ranges(self.layout.tags, self.layout.anchors, np.asarray(position, float),
                           np.asarray(rotation, float))
        out = d + self.bias + self._rng.normal(size=d.shape) * self.sigma
        if self.nlos_probability > 0.0:
            hit = self._rng.random(d.shape) < self.nlos_probability
            out = out + hit * self._rng.exponential(self.nlos_mean, d.shape)
        if self.dropout_probability > 0.0:
            out = np.where(self._rng.random(d.shape) < self.dropout_probability, np.nan, out)
        return np.abs(out)        # a radio reports a length, never a negative one

    def pair_order(self):
        """Return the (tag, anchor) index pairs in measurement order (tag-major, as eq. 2-4)."""
        return [(i, j) for i in range(self.layout.m) for j in range(self.layout.n)]


def gravity_up(rotation, noise: float, rng) -> tuple:
    """
    Return noisy unit up vectors (host in FG, tracked in FB) for a level host.

    noise: std (rad) of each robot's tilt error, applied as a small random rotation.
    """
    up_g = np.array([0.0, 0.0, 1.0])
    up_b = np.asarray(rotation, float).T @ up_g
    if noise > 0.0:
        up_g = geometry.so3_exp(rng.normal(size=3) * noise) @ up_g
        up_b = geometry.so3_exp(rng.normal(size=3) * noise) @ up_b
    return up_g, up_b
