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
from uwb_relpose.kernels.window import window_odometry, window_priors, window_ranges
from uwb_relpose.tracking.odometry import between_jacobians, Increment, predict

# The LM on the window: Marquardt's damping schedule, as the epoch solver's; converged when
# the step's cost (its Mahalanobis length squared in the window's information) is below
# STEP_TOL^2: a hundredth of a standard deviation changes nothing the consumer sees.
LAMBDA_INIT = 1e-4
STEP_TOL = 1e-2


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
        self._cost = None                 # and its cost
        self._odom_w = {}                 # id(epoch) -> its odometry factor's information
        self._st = None                   # the stacked measurements (_stack)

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
        window moves by a fraction of a degree.
        """
        ep = self.epochs
        kk = len(ep)
        st = {'d0': np.stack([e.d0 for e in ep]), 'sw': np.stack([e.sw for e in ep])}
        grav = np.array([e.gravity is not None for e in ep])
        up_g, up_b, gw = np.zeros((kk, 3)), np.zeros((kk, 3)), np.zeros(kk)
        pose = np.array([e.prior is not None for e in ep])
        t0, c0, info = np.zeros((kk, 3)), np.tile(np.eye(3), (kk, 1, 1)), np.zeros((kk, 6, 6))
        for k, e in enumerate(ep):
            if e.gravity is not None:
                up_g[k], up_b[k], gw[k] = e.gravity
            if e.prior is not None:
                t0[k], c0[k], info[k] = e.prior
        st['priors'] = (grav, up_g, up_b, gw, pose, t0, c0, info)
        if kk > 1:
            odo = ep[1:]
            st['odom'] = (np.array([e.host.rotation.T for e in odo]),
                          np.array([e.host.translation for e in odo]),
                          np.array([e.tracked.rotation for e in odo]),
                          np.array([e.tracked.translation for e in odo]),
                          np.array([self._odom_information(k) for k in range(1, kk)]))
        self._st = st

    def _ranges(self, k0: int, k1: int, t, c, b, want_system: bool):
        """Return the range factors of epochs k0..k1-1: cost and, if wanted, H and g parts."""
        size = k1 - k0 if want_system else 0
        out = (np.empty((size, 6, 6)), np.empty((size, 6, self.nb)), np.empty(self.nb),
               np.empty((size, 6)), np.empty(self.nb))
        cost = window_ranges(self.tags, self.anchors, t[k0:k1], c[k0:k1], b,
                             self._st['d0'][k0:k1], self._st['sw'][k0:k1], self.loss_scale,
                             *out)
        return cost, (out if want_system else None)

    def _priors(self, k0: int, k1: int, t, c, want_system: bool):
        """Return the gravity and pose priors of epochs k0..k1-1: cost, H (K, 6, 6), g (K, 6)."""
        size = k1 - k0 if want_system else 0
        h, g = np.empty((size, 6, 6)), np.empty((size, 6))
        cost = window_priors(t[k0:k1], c[k0:k1], *(a[k0:k1] for a in self._st['priors']),
                             h, g)
        return cost, h, g

    def _odometry(self, k0: int, k1: int, t, c, want_system: bool):
        """Return the odometry factors into epochs k0..k1-1 (k0 >= 1): cost, J (K, 6, 6), W, e."""
        ra_t, ta, rb, tb, w = (a[k0 - 1:k1 - 1] for a in self._st['odom'])
        jk = np.empty((k1 - k0 if want_system else 0, 6, 6))
        err = np.empty((k1 - k0, 6))
        cost = window_odometry(t[k0 - 1:k1], c[k0 - 1:k1], ra_t, ta, rb, tb, w, jk, err)
        return cost, jk, w, err

    def _odom_information(self, k: int) -> np.ndarray:
        """Return the information of the odometry factor into epoch k (computed once)."""
        e = self.epochs[k]
        w = self._odom_w.get(id(e))
        if w is None:
            tp, _ = predict(self.t[k - 1], self.c[k - 1], e.host, e.tracked)
            _, cov = between_jacobians(tp, self.c[k - 1], e.host, e.tracked)
            w = self._odom_w[id(e)] = np.linalg.inv(cov)
        return w

    def _marginal(self, t, c, b):
        """Return (cost, delta (6 + B,)) of the marginal prior at the current state."""
        if self.marg_at is None:
            delta = np.concatenate([np.zeros(6), b - self.marg_b])
        else:
            tm, cm = self.marg_at
            delta = np.concatenate([t[0] - tm, geometry.so3_log(c[0] @ cm.T), b - self.marg_b])
        cost = float(delta @ self.marg_info @ delta + 2.0 * self.marg_grad @ delta)
        return cost, delta

    def system(self, t=None, c=None, b=None, want_system: bool = True):
        """Return (cost, H (N, N), g (N,)) of the whole window at a state (default: current)."""
        t = self.t if t is None else t
        c = self.c if c is None else c
        b = self.b if b is None else b
        kk = len(self.epochs)
        cost, parts = self._ranges(0, kk, t, c, b, want_system)
        pc, ph, pg = self._priors(0, kk, t, c, want_system)
        cost += pc
        if kk > 1:
            oc, jk, w, err = self._odometry(1, kk, t, c, want_system)
            cost += oc
        mc, delta = self._marginal(t, c, b)
        cost += mc
        if not want_system:
            return cost, None, None
        n = 6 * kk + self.nb
        h_pp, h_pb, h_bb, g_p, g_b = parts
        diag = h_pp + ph
        gp = g_p + pg
        if kk > 1:
            jw = np.swapaxes(jk, 1, 2) @ w                     # J_k^T W, (K-1, 6, 6)
            diag[:-1] += jw @ jk
            diag[1:] += w
            off = jw                                           # H[k-1, k]
            gp[:-1] += np.einsum('kab,kb->ka', jw, err)
            gp[1:] += np.einsum('kab,kb->ka', w, err)
        h = np.zeros((n, n))
        hp = h[:6 * kk, :6 * kk].reshape(kk, 6, kk, 6)
        idx = np.arange(kk)
        hp[idx, :, idx, :] = diag
        if kk > 1:
            hp[idx[:-1], :, idx[1:], :] = off
            hp[idx[1:], :, idx[:-1], :] = np.swapaxes(off, 1, 2)
        nb0 = 6 * kk
        h[:nb0, nb0:] = h_pb.reshape(nb0, self.nb)
        h[nb0:, :nb0] = h[:nb0, nb0:].T
        h[nb0:, nb0:] += np.diag(h_bb)
        g = np.concatenate([gp.reshape(-1), g_b])
        sel = np.r_[0:6, nb0:n]
        h[np.ix_(sel, sel)] += self.marg_info
        g[sel] += self.marg_info @ delta + self.marg_grad
        return cost, h, g

    # ------------------------------------------------------------------ solving
    def _retract(self, step):
        kk = len(self.epochs)
        d = step[:6 * kk].reshape(kk, 6)
        return (self.t + d[:, :3], geometry.so3_exp(d[:, 3:]) @ self.c,
                self.b + step[6 * kk:])

    def solve(self, max_iterations: int = 10) -> float:
        """Run LM from the current state; return the final cost (chi-square units)."""
        self._stack()
        cost, h, g = self.system()
        lam = LAMBDA_INIT
        self.iterations = 0
        for _ in range(max_iterations):
            self.iterations += 1
            diag = np.maximum(np.diag(h), 1e-12)
            try:
                step = np.linalg.solve(h + np.diag(lam * diag), -g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            t, c, b = self._retract(step)
            # The trial's whole system at once: nearly every step is accepted.
            new_cost, new_h, new_g = self.system(t, c, b)
            if new_cost <= cost:
                small = float(step @ h @ step) < STEP_TOL ** 2
                self.t, self.c, self.b = t, c, b
                cost, h, g = new_cost, new_h, new_g
                lam = max(lam * 0.1, 1e-12)
                if small:
                    break
            else:
                lam *= 10.0
                if lam > 1e8:
                    break
        self._info = h
        self._cost = cost
        return cost

    def total_cost(self) -> float:
        """Return the cost of the whole track so far: the window's plus what was marginalised."""
        if self._cost is None:
            self._stack()
            self._cost = self.system(want_system=False)[0]
        return self._cost + self.fixed_cost

    def information(self) -> np.ndarray:
        """Return the window's information matrix at the current state (N, N)."""
        if self._info is None:
            self._stack()
            self._info = self.system()[1]
        return self._info

    def covariance(self) -> np.ndarray:
        """Return the inverse of the window's information (N, N)."""
        h = self.information()
        return np.linalg.inv(0.5 * (h + h.T))

    def newest_covariance(self) -> np.ndarray:
        """Return the newest pose's marginal covariance (6, 6): six columns of H^-1."""
        kk = len(self.epochs)
        h = self.information()
        e = np.zeros((len(h), 6))
        e[6 * (kk - 1):6 * kk] = np.eye(6)
        low = np.linalg.cholesky(0.5 * (h + h.T))
        cols = np.linalg.solve(low.T, np.linalg.solve(low, e))
        blk = cols[6 * (kk - 1):6 * kk]
        return 0.5 * (blk + blk.T)

    def bias_sigma(self) -> np.ndarray:
        """Return the link biases' marginal stds (m, n)."""
        kk = len(self.epochs)
        return np.sqrt(np.maximum(np.diag(self.covariance())[6 * kk:], 0.0)).reshape(
            self.m, self.n)

    def newest_residuals(self) -> np.ndarray:
        """Return the newest epoch's range residuals in metres (m, n), NaN where not used."""
        k = len(self.epochs) - 1
        f, _ = ranges_and_jacobian(self.tags, self.anchors, self.t[k], self.c[k])
        e = self.epochs[k]
        r = e.d0 - self.b.reshape(self.m, self.n) - f
        return np.where(e.sw > 0.0, r, np.nan)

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
        # The folded factors on x = [pose 0, pose 1, biases].
        n = 12 + nb
        h = np.zeros((n, n))
        g = np.zeros(n)
        cost, parts = self._ranges(0, 1, t, c, b, True)
        h_pp, h_pb, h_bb, g_p, g_b = parts
        h[:6, :6] += h_pp[0]
        h[:6, 12:] += h_pb[0]
        h[12:, :6] += h_pb[0].T
        h[12:, 12:] += np.diag(h_bb)
        g[:6] += g_p[0]
        g[12:] += g_b
        pc, ph, pg = self._priors(0, 1, t, c, True)
        cost += pc
        h[:6, :6] += ph[0]
        g[:6] += pg[0]
        oc, jk, w, err = self._odometry(1, 2, t, c, True)
        cost += oc
        jw = jk[0].T @ w[0]
        h[:6, :6] += jw @ jk[0]
        h[:6, 6:12] += jw
        h[6:12, :6] += jw.T
        h[6:12, 6:12] += w[0]
        g[:6] += jw @ err[0]
        g[6:12] += w[0] @ err[0]
        mc, delta = self._marginal(t, c, b)
        cost += mc
        idx = np.r_[0:6, 12:n]
        h[np.ix_(idx, idx)] += self.marg_info
        g[idx] += self.marg_info @ delta + self.marg_grad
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
            k_gain = le @ np.linalg.inv(inner)
            info = info - k_gain @ le.T
            grad = grad - k_gain @ grad[6:]
        self.marg_info = 0.5 * (info + info.T)
        self.marg_grad = grad
        self.marg_at = (t[1].copy(), c[1].copy())
        self.marg_b = b.copy()
        self._odom_w.pop(id(self.epochs[0]), None)
        self._odom_w.pop(id(self.epochs[1]), None)     # its factor left with pose 0
        self.epochs = self.epochs[1:]
        self.t, self.c = self.t[1:], self.c[1:]
        self._info = self._cost = None
