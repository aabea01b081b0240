"""
The tracker's settings: the estimator node's parameters of the same names, with their checks.

One dataclass (TrackerConfig) for the per-epoch estimator and the window over time; its
defaults are the documented defaults of the estimator's parameters (doc/parameters.md).
"""

from dataclasses import dataclass

import numpy as np

from uwb_relpose.core.solver import HALF_SPACES

LOSSES = ('linear', 'huber', 'cauchy')
FUSIONS = ('window', 'epoch')
ODOM_COVARIANCES = ('parameters', 'message')


@dataclass
class TrackerConfig:
    """Estimator settings (the estimator node's parameters of the same names)."""

    range_sigma: float = 0.05
    max_range_age: float = 0.5
    # A range stamped this much ahead of the node's clock is refused: clocks of one robot's
    # computers agree to milliseconds under NTP/PTP, so 0.2 s is generous; it must not exceed
    # max_range_age, or one such range would make every other one stale.
    max_future: float = 0.2
    # A range stamped this much before the newest is a jump in time: a vote for a new
    # timeline (epoch.RangeBuffer), never enough alone.
    clock_reset: float = 2.0
    warm_start_timeout: float = 1.0
    dof: int = 6
    # Huber by default: real links have one-sided NLOS outliers of metres (paper's Gaussian
    # model does not), and at 1.345 sigma Huber keeps ~95% Gaussian efficiency.
    loss: str = 'huber'
    loss_scale: float = 1.345
    max_residual_rms: float = 1.0
    gate_sigma: float = 4.0           # |residual| / sigma beyond this: drop the range, re-solve
    half_space: str = 'auto'          # auto | above | below (the anchors' plane, +z up)
    gravity_sigma: float = 0.03       # rad, combined tilt noise of both robots' gravity
    imu_timeout: float = 0.5          # s, older gravity is not used
    prior_timeout: float = 1.0        # s, an older uwb/prior is not used
    imu_lowpass: float = 0.1          # gain of the low-pass on an Imu's linear_acceleration
    # Radios understate their noise (a public data set: reported 0.086 m, real 0.24 m). The
    # fit costs of recent epochs measure the real scale; when it exceeds the stated sigma by
    # more than the dead band, sigma is scaled up, so the chi-square tests, the gate and the
    # published covariance stay honest. 0 disables it.
    adaptive_sigma_window: int = 50
    adaptive_sigma_threshold: float = 1.2
    # Constant per-link offsets (antenna delays, cables) that the pose absorbs, so no residual
    # shows them: a consider term in the published covariance. 0.12 m is the RMS offset of an
    # uncalibrated radio in recorded data (mean +0.04 m, spread 0.11 m across links); a loaded
    # calibration replaces it per link by that link's bias standard error.
    link_bias_sigma: float = 0.12
    # Epochs with an unobservable direction (e.g. two flat arrays at equal heights) are
    # published with this variance (m^2, rad^2) along it, instead of being withheld.
    publish_unobservable: bool = True
    unobservable_variance: float = 1e6
    # 4-DOF without fresh gravity assumes level robots: the std (rad) of that assumption.
    level_sigma: float = 0.05
    # An Imu's linear_acceleration is used as gravity only while its magnitude is within this
    # fraction of g of g: beyond half a g (hard braking of a ground robot is 0.3-0.5 g) the
    # specific force points where the robot accelerates, not up.
    imu_max_acceleration_error: float = 0.5
    # Integrity (receiver autonomous integrity monitoring): an epoch whose fit fails the
    # chi-square test at this false-alarm probability has its single worst range (Baarda's
    # w-test) excluded and is solved again; if it still fails it is not published.
    integrity_false_alarm: float = 1e-3
    # Spare ranges an epoch needs beyond its DOF. With none, no fault can be detected and an
    # exactly determined set may have several exact solutions. With one, a faulty range is
    # detected but cannot be told from the others (excluding one leaves nothing to check the
    # rest with), and a second minimum may fit the spare range as well: of every 7-range
    # subset of the paper layout's 12, noise-free at three poses, 4 of 2,376 published a pose
    # outside its 3-sigma bound unflagged; of the 8-range ones none (doc/solver.md).
    min_redundancy: int = 2
    # Fusion over time (tracking.window): 'window' ties the last window_length epochs together
    # with both robots' odometry and estimates the link biases alongside (it runs per epoch,
    # and says so, while either robot's odometry is missing or stale, and in 4-DOF); 'epoch'
    # solves every epoch alone (the reference paper's estimator).
    fusion: str = 'window'
    window_length: int = 10
    # Odometry older than this (s) at an epoch, or missing, is stale (per-epoch fallback).
    odom_timeout: float = 0.5
    # Epochs further apart than this (s) are not tied by odometry: the window starts over.
    window_max_gap: float = 5.0
    # The odometry's increment errors (tracking.odometry.OdometryNoise): wheel or VIO class.
    odom_translation_noise: float = 0.02      # fraction of the distance travelled
    odom_rotation_noise: float = 0.0035       # rad per sqrt(s): 0.2 deg over 1 s
    odom_yaw_drift: float = 0.002             # rad/s of slow yaw-rate error
    odom_translation_floor: float = 0.005     # m per sqrt(s): slip and vibration at rest
    # 'parameters': the odom_* noise above; 'message': each step's covariance is the growth
    # of the odometry messages' own pose covariances (tracking.odometry), where they grow.
    odom_covariance: str = 'parameters'
    # An odometry sample that leaves the continuation of the two before it by more than these
    # allow (tracking.odometry: a poisoned message, or the odometry starting over) is refused
    # as 'odom_jump'. 2 g and 50 rad/s^2: beyond any wheeled robot's or multicopter's own
    # motion, so only a sample no vehicle could make is refused; inf: no test.
    odom_max_acceleration: float = 20.0       # m/s^2
    odom_max_angular_acceleration: float = 50.0   # rad/s^2
    # The link biases' random walk (m per sqrt(s)): slow (antenna delays drift with
    # temperature), so that a bias learnt minutes ago is trusted a little less.
    link_bias_walk: float = 0.002
    # Range errors of one link are correlated over time (multipath changes as the robots
    # move): autocorrelation exp(-dt / range_correlation_time). Measured on recorded arrays:
    # 0.52 at 1 s and 0.17 at 3 s, i.e. about 1.6 s. The window weighs each range by the
    # long-run variance of such errors, (1 + rho) / (1 - rho) times its own (rho for the
    # epochs' spacing); 0: independent errors (the simulator's).
    range_correlation_time: float = 1.6

    def validate(self) -> None:
        """Raise ValueError naming the first bad setting."""
        if self.dof not in (4, 6):
            raise ValueError(f'dof: must be 4 or 6, got {self.dof!r}')
        if self.loss not in LOSSES:
            raise ValueError(f'loss: must be one of {LOSSES}, got {self.loss!r}')
        if self.half_space not in HALF_SPACES:
            raise ValueError(f'half_space: must be one of {HALF_SPACES}, got '
                             f'{self.half_space!r}')
        for name in ('range_sigma', 'max_range_age', 'loss_scale', 'gate_sigma',
                     'gravity_sigma', 'imu_timeout', 'prior_timeout', 'max_residual_rms',
                     'unobservable_variance', 'level_sigma'):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0.0:
                raise ValueError(f'{name}: must be a positive number, got {v!r}')
        if not 0.0 < self.imu_lowpass <= 1.0:
            raise ValueError(f'imu_lowpass: must be in (0, 1], got {self.imu_lowpass!r}')
        if int(self.adaptive_sigma_window) != self.adaptive_sigma_window or \
                self.adaptive_sigma_window < 0:
            raise ValueError('adaptive_sigma_window: must be a whole number of epochs >= 0, '
                             f'got {self.adaptive_sigma_window!r}')
        if not (np.isfinite(self.link_bias_sigma) and self.link_bias_sigma >= 0.0):
            raise ValueError('link_bias_sigma: must be a std in metres >= 0, got '
                             f'{self.link_bias_sigma!r}')
        if not self.adaptive_sigma_threshold >= 1.0:
            raise ValueError('adaptive_sigma_threshold: must be >= 1 (a ratio of real to stated '
                             f'noise), got {self.adaptive_sigma_threshold!r}')
        if not (np.isfinite(self.max_future) and self.max_future >= 0.0):
            raise ValueError(f'max_future: must be a duration >= 0 s, got {self.max_future!r}')
        if self.max_future > self.max_range_age:
            raise ValueError(f'max_future: {self.max_future!r} s exceeds max_range_age '
                             f'{self.max_range_age!r} s, so one range stamped in the future '
                             'would make every other range stale; lower max_future')
        if not (np.isfinite(self.clock_reset) and self.clock_reset > self.max_range_age):
            raise ValueError(f'clock_reset: must exceed max_range_age ({self.max_range_age!r} '
                             f's): a smaller jump is an old range, not a new clock; got '
                             f'{self.clock_reset!r}')
        if not 0.0 < self.imu_max_acceleration_error < 1.0:
            raise ValueError('imu_max_acceleration_error: must be a fraction of g in (0, 1), '
                             f'got {self.imu_max_acceleration_error!r}')
        if not 0.0 < self.integrity_false_alarm < 1.0:
            raise ValueError('integrity_false_alarm: must be a probability in (0, 1), got '
                             f'{self.integrity_false_alarm!r}')
        if int(self.min_redundancy) != self.min_redundancy or self.min_redundancy < 0:
            raise ValueError('min_redundancy: must be a whole number of ranges >= 0, got '
                             f'{self.min_redundancy!r}')
        if self.odom_covariance not in ODOM_COVARIANCES:
            raise ValueError(f'odom_covariance: must be one of {ODOM_COVARIANCES}, got '
                             f'{self.odom_covariance!r}')
        if self.fusion not in FUSIONS:
            raise ValueError(f'fusion: must be one of {FUSIONS}, got {self.fusion!r}')
        if int(self.window_length) != self.window_length or self.window_length < 2:
            raise ValueError('window_length: must be a whole number of epochs >= 2, got '
                             f'{self.window_length!r}')
        for name in ('odom_timeout', 'window_max_gap'):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0.0):
                raise ValueError(f'{name}: must be a positive duration in s, got {v!r}')
        for name in ('odom_translation_noise', 'odom_rotation_noise', 'odom_yaw_drift',
                     'odom_translation_floor', 'link_bias_walk', 'range_correlation_time'):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0.0):
                raise ValueError(f'{name}: must be a number >= 0, got {v!r}')
        for name in ('odom_max_acceleration', 'odom_max_angular_acceleration'):
            v = getattr(self, name)
            if not v > 0.0:
                raise ValueError(f'{name}: must be > 0 (inf: no test), got {v!r}')
        if self.odom_translation_floor == 0.0 and self.odom_rotation_noise == 0.0:
            raise ValueError('odom_translation_floor, odom_rotation_noise: not both 0 (a '
                             'standing robot would claim perfect odometry)')
