"""
The window estimator: one least squares over the relative poses of the last epochs (pure).

States: the relative pose T(k) = (t(k), C(k)) of each epoch in the window (the package's left,
host-frame chart: t + dt, exp(dtheta) C) and one constant bias b_ij per tag-anchor link.
Factors (each a whitened residual; the cost is their sum of squares, in chi-square units):

- ranges: (d_ij(k) - b_ij - |t(k) + C(k) p_i - a_j|) / sigma_ij(k), robust (Huber);
- odometry: T(k+1) = dA^-1 T(k) dB between consecutive epochs, with the covariance that both
  robots' increment errors give (uwb_relpose.tracking.odometry);
- priors: both robots' gravity (relative roll and pitch) and a pose prior, per epoch;
- the marginal prior: what the epochs that left the window said about the oldest pose and the
  biases. The oldest epoch is marginalised (the Schur complement of its factors onto what it
  shares with the rest) when the window is full, so the track's information and the biases'
  carry on; the biases' information then loses a slow random walk (bias_walk^2 per second).

It starts with the biases' prior (zero mean, a std per link: a calibration's standard error,
or link_bias_sigma). Solved by Levenberg-Marquardt on the dense normal equations (6 K + links
unknowns: 96 for 10 epochs of two 6-radio arrays); the newest pose's marginal covariance
(from the window's information, the biases estimated alongside) is what is published.
"""

from dataclasses import dataclass
from typing import List, Optional

import numpy as np

from uwb_relpose.core import geometry
from uwb_relpose.core.model import ranges_and_jacobian
from uwb_relpose.kernels.compile import kernel_array
from uwb_relpose.kernels.linalg import spd_block, spd_inverse
from uwb_relpose.kernels.window import window_lm
from uwb_relpose.tracking.odometry import between_jacobians, Increment, predict

# The LM on the window: Marquardt's damping schedule, as the epoch solver's; converged when
# the step's cost (its Mahalanobis length squared in the window's information) is below
# STEP_TOL^2: a hundredth of a standard deviation changes nothing the consumer sees.
LAMBDA_INIT = 1e-4
STEP_TOL = 1e-2
# Or when a step lowers the cost by less than COST_TOL in chi-square units: a likelihood ratio
# of e^(0.0005), which no decision (the twin's, the gate's, the integrity test's) can feel.
COST_TOL = 1e-3
# Iterations per solve. The window is solved again at every epoch from where the last solve
# ended, so a budget bounds an epoch's time without ending the convergence: a full window
# converges in 1-3 iterations; a young one (2-4 epochs, the biases barely determined) may
# take 10-25, spread over its first epochs.
MAX_ITERATIONS = 10

_ZERO3, _EYE3 = np.zeros(3), np.eye(3)     # stand-ins for the marginal prior's pose
_ZERO66 = np.zeros((6, 6))                 # and for an epoch without a pose prior


@dataclass
class EpochFactors:
    """One epoch's measurements for the window."""

    stamp: int                        # ns
    d0: np.ndarray                    # (m, n) ranges, 0 where not used
    sw: np.ndarray                    # (m, n) 1/sigma of each used range, 0 where not used
    gravity: Optional[tuple] = None   # (up in FG, up in FB, 1/sigma) or None
    prior: Optional[tuple] = None     # (t0, C0, information (6, 6)) or None
    # The robots' motion since the previous epoch of the window (None for the first).
    host: Optional[Increment] = None
    tracked: Optional[Increment] = None


class PoseWindow:
    """One hypothesis of the track: the window's poses, the link biases, the marginal prior."""

    def __init__(self, tags: np.ndarray, anchors: np.ndarray, bias_sigma: np.ndarray,
                 length: int = 10, bias_walk: float = 0.002, loss_scale: float = 1.345):
        self.tags, self.anchors = kernel_array(tags), kernel_array(anchors)
        self.m, self.n = len(tags), len(anchors)
        self.nb = self.m * self.n
        self.length = int(length)
        self.bias_walk = float(bias_walk)
        self.loss_scale = float(loss_scale)
        self.epochs: List[EpochFactors] = []
        self.t = np.zeros((0, 3))
        self.c = np.zeros((0, 3, 3))
        self.b = np.zeros(self.nb)
        # The marginal prior on [oldest pose (6), biases]: information, its linear term at
        # the linearisation point (t, C, b) below, and the cost the marginalised factors kept.
        sb = np.asarray(bias_sigma, float).ravel()
        self.marg_info = np.zeros((6 + self.nb, 6 + self.nb))
        # A bias std of 0 means "known": an information of 1/(1 um)^2 holds it there.
        self.marg_info[6:, 6:] = np.diag(1.0 / np.maximum(sb, 1e-6) ** 2)
        self.marg_grad = np.zeros(6 + self.nb)
        self.marg_at = None               # (t, C) of the oldest pose when marginalised
        self.marg_b = np.zeros(self.nb)
        self.fixed_cost = 0.0
        self.iterations = 0
        self._info = None                 # the last linearisation's information (N, N)
        self._newest = None               # (that information, its newest pose's marginal)
        self._cost = None                 # and its cost
        self._odom_w = {}                 # id(epoch) -> (epoch, its odometry information)
        self._st = None                   # the stacked measurements (_stack)
        self._st_src = []                 # what they were stacked from
        self._residuals = None            # the newest epoch's, and what they were made from

    # ------------------------------------------------------------------ building
    def __len__(self) -> int:
        return len(self.epochs)

    def copy(self) -> 'PoseWindow':
        """Return an independent copy of this hypothesis."""
        out = PoseWindow.__new__(PoseWindow)
        out.__dict__.update(self.__dict__)
        out.epochs = list(self.epochs)
        for name in ('t', 'c', 'b', 'marg_info', 'marg_grad', 'marg_b'):
            setattr(out, name, getattr(self, name).copy())
        out._odom_w = dict(self._odom_w)
        out._info = None
        return out

    def add(self, epoch: EpochFactors, t0: Optional[np.ndarray] = None,
            c0: Optional[np.ndarray] = None) -> None:
        """Add an epoch; its pose starts at (t0, C0), or at the odometry's prediction."""
        if t0 is None:
            t0, c0 = predict(self.t[-1], self.c[-1], epoch.host, epoch.tracked)
        self.epochs.append(epoch)
        self.t = np.concatenate([self.t, np.asarray(t0, float)[None]])
        self.c = np.concatenate([self.c, geometry.orthonormalize(np.asarray(c0, float))[None]])
        self._info = self._cost = None

    def set_increment(self, k: int, robot: str, increment) -> None:
        """Replace a robot's odometry increment into epoch k (its sample was taken back)."""
        e = self.epochs[k]
        setattr(e, robot, increment)
        self._odom_w.pop(id(e), None)
        self._st = None
        self._info = self._cost = None

    def drop_newest(self) -> None:
        """Take the newest epoch back out (its pose and factors; the biases stay as solved)."""
        e = self.epochs.pop()
        self._odom_w.pop(id(e), None)
        self.t, self.c = self.t[:-1], self.c[:-1]
        self._info = self._cost = None

    # ------------------------------------------------------------------ the system
    def _stack(self) -> None:
        """
        Stack the epochs' measurements for the compiled factors (on every change of them).

        The odometry factors' information is taken when first needed (at the epoch's first
        linearisation) and kept: it depends on the state only through the rotations, which the
        window moves by a fraction of a degree. Kept while the epochs and their measurement
        objects are the same ones (compared by identity; held, so no id is reused).
        """
        ep = self.epochs
        src = [(e, e.d0, e.sw, e.gravity, e.prior) for e in ep]
        if self._st is not None and len(src) == len(self._st_src) and all(
                a is b for new, old in zip(src, self._st_src) for a, b in zip(new, old)):
            return
        self._st_src = src
        kk = len(ep)
        # np.array of a list, not np.stack or item assignments: a third of the time for
        # lists of ten small arrays (about 3 against 11 us each).
        st = {'d0': np.array([e.d0 for e in ep]), 'sw': np.array([e.sw for e in ep])}
        grav = [e.gravity for e in ep]
        pose = [e.prior for e in ep]
        st['priors'] = (np.array([g is not None for g in grav]),
                        np.array([_ZERO3 if g is None else g[0] for g in grav]).reshape(kk, 3),
                        np.array([_ZERO3 if g is None else g[1] for g in grav]).reshape(kk, 3),
                        np.array([0.0 if g is None else g[2] for g in grav], float),
                        np.array([p is not None for p in pose]),
                        np.array([_ZERO3 if p is None else p[0] for p in pose]).reshape(kk, 3),
                        np.array([_EYE3 if p is None else p[1] for p in pose]
                                 ).reshape(kk, 3, 3),
                        np.array([_ZERO66 if p is None else p[2] for p in pose]
                                 ).reshape(kk, 6, 6))
        odo = ep[1:]
        st['odom'] = (np.array([e.host.rotation.T for e in odo]).reshape(-1, 3, 3),
                      np.array([e.host.translation for e in odo]).reshape(-1, 3),
                      np.array([e.tracked.rotation for e in odo]).reshape(-1, 3, 3),
                      np.array([e.tracked.translation for e in odo]).reshape(-1, 3),
                      np.array([self.odometry_information(k) for k in range(1, kk)]
                               ).reshape(-1, 6, 6))
        self._st = st

    def odometry_information(self, k: int) -> np.ndarray:
        """Return the information of the odometry factor into epoch k (computed once)."""
        e = self.epochs[k]
        # Keyed by id, holding the epoch beside it: a key whose epoch has gone (replaced in a
        # copy, dropped) could otherwise match a new epoch that Python placed at its address.
        kept = self._odom_w.get(id(e))
        if kept is not None and kept[0] is e:
            return kept[1]
        tp, _ = predict(self.t[k - 1], self.c[k - 1], e.host, e.tracked)
        _, cov = between_jacobians(tp, self.c[k - 1], e.host, e.tracked)
        w = np.linalg.inv(cov)
        self._odom_w[id(e)] = (e, w)
        return w

    def _arguments(self, st, t, c, b):
        """Return the kernels' arguments before has_marg for a state and stacked factors."""
        ma_t, ma_c = self.marg_at if self.marg_at is not None else (_ZERO3, _EYE3)
        return (self.tags, self.anchors, t, c, b, st['d0'], st['sw'], self.loss_scale,
                *st['priors'], *st['odom'], self.marg_info, self.marg_grad, ma_t, ma_c,
                self.marg_b, self.marg_at is not None)

    def system(self, t=None, c=None, b=None, want_system: bool = True):
        """Return (cost, H (N, N), g (N,)) of the whole window at a state (default: current)."""
        self._stack()
        t = self.t if t is None else kernel_array(t)
        c = self.c if c is None else kernel_array(c)
        b = self.b if b is None else kernel_array(b)
        n = 6 * len(self.epochs) + self.nb
        h, g = np.empty((n, n)), np.empty(n)
        # The LM kernel without iterations: one compiled entry point for both (a second one
        # would compile the whole window's arithmetic again).
        cost, _ = window_lm(*self._arguments(self._st, t, c, b), 0, LAMBDA_INIT, 0.0, 0.0, h,
                            g)
        return (cost, h, g) if want_system else (cost, None, None)

    # ------------------------------------------------------------------ solving
    def solve(self, max_iterations: int = MAX_ITERATIONS) -> float:
        """Run LM from the current state; return the final cost (chi-square units)."""
        self._stack()
        n = 6 * len(self.epochs) + self.nb
        h, g = np.empty((n, n)), np.empty(n)
        self.t, self.c = kernel_array(self.t), kernel_array(self.c)
        cost, self.iterations = window_lm(*self._arguments(self._st, self.t, self.c, self.b),
                                          max_iterations, LAMBDA_INIT, STEP_TOL ** 2,
                                          COST_TOL, h, g)
        self._info = h
        self._cost = cost
        return cost

    def total_cost(self) -> float:
        """Return the cost of the whole track so far: the window's plus what was marginalised."""
        if self._cost is None:
            self._cost = self.system(want_system=False)[0]
        return self._cost + self.fixed_cost

    def information(self) -> np.ndarray:
        """Return the window's information matrix at the current state (N, N)."""
        if self._info is None:
            self._info = self.system()[1]
        return self._info

    def _marginal_block(self, k0: int, size: int) -> np.ndarray:
        """Return the (k0:k0+size) diagonal block of the window's covariance H^-1."""
        h = self.information()
        n = len(h)
        out = np.empty((size, size))
        if not spd_block(h, n, k0, size, np.empty((n, n)), out):
            # Not positive definite (a direction the window cannot see): the pseudo-inverse
            # states it as unknown rather than failing.
            out = np.linalg.pinv(0.5 * (h + h.T))[k0:k0 + size, k0:k0 + size]
        return out

    def newest_covariance(self) -> np.ndarray:
        """Return the newest pose's marginal covariance (6, 6) (kept until the state moves)."""
        h = self.information()
        if self._newest is None or self._newest[0] is not h:
            self._newest = (h, self._marginal_block(6 * (len(self.epochs) - 1), 6))
        return self._newest[1].copy()

    def bias_sigma(self) -> np.ndarray:
        """Return the link biases' marginal stds (m, n)."""
        cov = self._marginal_block(6 * len(self.epochs), self.nb)
        return np.sqrt(np.maximum(np.diag(cov), 0.0)).reshape(self.m, self.n)

    def newest_residuals(self) -> np.ndarray:
        """Return the newest epoch's range residuals in metres (m, n), NaN where not used."""
        k = len(self.epochs) - 1
        e = self.epochs[k]
        # Kept for the state and ranges they were computed at (the gate, the integrity test
        # and the published epoch ask for them at the same solution): compared by content.
        key = (self.t[k].tobytes(), self.c[k].tobytes(), self.b.tobytes())
        kept = self._residuals
        if kept is not None and kept[0] is e.d0 and kept[1] is e.sw and kept[2] == key:
            return kept[3].copy()
        f, _ = ranges_and_jacobian(self.tags, self.anchors, self.t[k], self.c[k])
        r = np.where(e.sw > 0.0, e.d0 - self.b.reshape(self.m, self.n) - f, np.nan)
        self._residuals = (e.d0, e.sw, key, r)
        return r.copy()

    # ------------------------------------------------------------------ marginalising
    def marginalize_oldest(self) -> None:
        """
        Fold the oldest epoch into the marginal prior on the next pose and the biases.

        The factors that touch the oldest pose (its ranges and priors, the odometry to the
        next epoch, the marginal prior) are linearised at the current state; the Schur
        complement of the oldest pose gives an information and a linear term on the next pose
        and the biases, at the current state. Then the biases' random walk over the time
        between the two epochs is added (their information shrinks), and the cost of the
        folded factors at their optimum over the oldest pose is kept (fixed_cost), so that
        two hypotheses' total costs stay comparable.
        """
        kk = len(self.epochs)
        if kk < 2:
            return
        t, c, b = self.t, self.c, self.b
        nb = self.nb
        self._stack()
        # The folded factors on x = [pose 0, pose 1, biases]: the system of the first two
        # epochs with the second one's own ranges and priors left out.
        sw = self._st['sw'][:2].copy()
        sw[1] = 0.0
        grav, up_g, up_b, gw, pose, t0, c0, info = (a[:2] for a in self._st['priors'])
        first = np.array([True, False])
        st = {'d0': self._st['d0'][:2], 'sw': sw,
              'priors': (grav & first, up_g, up_b, gw, pose & first, t0, c0, info),
              'odom': tuple(a[:1] for a in self._st['odom'])}
        n = 12 + nb
        h, g = np.empty((n, n)), np.empty(n)
        cost, _ = window_lm(*self._arguments(st, t[:2].copy(), c[:2].copy(), b.copy()), 0,
                            LAMBDA_INIT, 0.0, 0.0, h, g)
        # Schur complement of pose 0.
        h00 = h[:6, :6]
        h0r = h[:6, 6:]
        hrr = h[6:, 6:]
        sol = np.linalg.solve(h00, np.column_stack([h0r, g[:6]]))
        info = hrr - h0r.T @ sol[:, :-1]
        grad = g[6:] - h0r.T @ sol[:, -1]
        self.fixed_cost += cost - float(g[:6] @ sol[:, -1])
        # The biases' random walk over the step: Sigma_b += Q, in information form
        # (Woodbury: Lambda - Lambda E (Q^-1 + E^T Lambda E)^-1 E^T Lambda), exact for a
        # singular Lambda too; the linear term is carried the same way.
        dt = (self.epochs[1].stamp - self.epochs[0].stamp) * 1e-9
        q = self.bias_walk ** 2 * max(dt, 0.0)
        if q > 0.0:
            le = info[:, 6:]
            inner = np.eye(nb) / q + info[6:, 6:]
            inverse = np.empty((nb, nb))
            if spd_inverse(inner, nb, np.empty((nb, nb)), inverse) == 2:
                inverse = np.linalg.inv(inner)      # not reached: inner >= I / q
            k_gain = le @ inverse
            info = info - k_gain @ le.T
            grad = grad - k_gain @ grad[6:]
        self.marg_info = 0.5 * (info + info.T)
        self.marg_grad = grad
        self.marg_at = (t[1].copy(), c[1].copy())
        self.marg_b = b.copy()
        self.epochs = self.epochs[1:]
        # Epoch 1's odometry factor left with pose 0; entries of epochs no longer here (the
        # oldest, one replaced in a copy) go too.
        self._odom_w = {id(e): kept for e in self.epochs[1:]
                        if (kept := self._odom_w.get(id(e))) is not None and kept[0] is e}
        self.t, self.c = self.t[1:], self.c[1:]
        self._info = self._cost = None
