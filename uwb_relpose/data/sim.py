"""Simulated relative motion and UWB ranging (pure numpy; sim_ranges is its thin ROS wrapper)."""

from dataclasses import dataclass
from typing import Optional

import numpy as np
from numpy.typing import ArrayLike

from uwb_relpose.core import geometry
from uwb_relpose.core.layout import Layout
from uwb_relpose.core.model import predict_ranges

MOTIONS = ('static', 'circle', 'helix', 'random_walk')
SCHEDULES = ('burst', 'spread')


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
