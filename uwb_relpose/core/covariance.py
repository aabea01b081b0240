"""
The published covariance: the CRLB at the estimate and the terms that make it cover the error.

What each term models (doc/solver.md derives them and gives their references):

- the CRLB (J^T W J + prior information)^-1 over the observable directions (eq. 2-6): the
  error covariance of an efficient estimator, to first order;
- constant link biases b ~ N(0, diag(bias_sd^2)), which the pose absorbs so that no residual
  shows them: the estimate moves by A b with A = B H^-1 B^T J^T W, a consider term
  + A Sigma_b A^T (Schmidt's consider covariance);
- in 4-DOF, the roll and pitch taken as known (std tilt_sd about two axes across the yaw
  axis): the same consider form, G Sigma_t G^T with G = B_t - B H^-1 B^T I B_t;
- the bound averaged over the estimate's own uncertainty (6-DOF): the CRLB belongs to the
  true pose, and the one taken at the noisy estimate is off with it; its mean over the
  estimate's unscented sigma points estimates the bound at the truth, and the published
  covariance is the larger of the two in every direction (the bound at the estimate plus the
  positive part of the average's excess);
- the orbit chart (6-DOF): two small arrays fix the distance and the relative bearings, not
  where on the circle about the host the tracked robot sits, so the likelihood is an arc
  (the "banana"); in the chart of a turn about the host it is straight, and the second moment
  of the chart's sigma points mapped back exactly is the Gaussian that covers the arc, again
  taken where it exceeds the covariance so far;
- declared variances: unobs_var along directions without information and along rotations
  weaker than kernels.covariance.WEAK_ROTATION_SIGMA, so that a consumer sees "unknown"
  instead of a false certainty.

The arithmetic is the compiled kernel uwb_relpose.kernels.covariance; this module adds the
texts that name unobservable directions and the declared variances.
"""

from collections.abc import Sequence
import math
from typing import Optional

import numpy as np

from uwb_relpose.core.crlb import AXIS_NAMES, describe_direction, UnobservableError
from uwb_relpose.kernels.covariance import pose_covariance, WEAK_ROTATION_VARIANCE  # noqa: F401

ROTATION_NAMES = AXIS_NAMES[3:]


class EmptyLists(Sequence):
    """
    K lists, each empty until read or written: a per-epoch list of texts or alternatives.

    A batch holds one per epoch, nearly all empty. K fresh lists are K objects for Python's
    garbage collector: a 10,000-epoch batch made 20,000 of them, and every other batch then
    paid a full collection (about 60 ms, 10% of an uninformed batch). Here only the lists that
    are used exist. Compares equal to the plain list of its lists.
    """

    def __init__(self, k: int):
        self._k = k
        self._lists = {}

    def __len__(self) -> int:
        return self._k

    def _index(self, i: int) -> int:
        j = i + self._k if i < 0 else i
        if not 0 <= j < self._k:
            raise IndexError(f'index {i} out of range for {self._k} lists')
        return j

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(self._k))]
        return self._lists.setdefault(self._index(i), [])

    def __setitem__(self, i, value):
        self._lists[self._index(i)] = value

    def __eq__(self, other):
        return list(self) == list(other) if isinstance(other, (Sequence, list)) else \
            NotImplemented

    def __repr__(self) -> str:
        return f'EmptyLists({list(self)!r})'


def published_covariance(jac, sw, basis, info_prior: Optional[np.ndarray] = None,
                         bias_sd: Optional[np.ndarray] = None, tilt_sd: Optional[float] = None,
                         unobs_var: Optional[float] = None, pose: Optional[tuple] = None,
                         want_texts: bool = True):
    """
    Return (pure CRLB (K, 6, 6), published covariance (K, 6, 6), direction texts per K).

    jac (K, m, n, 6) and sw (K, m, n) at the estimates; basis None (6-DOF) or the 4-DOF
    basis (K, 6, 4); info_prior (K, 6, 6); bias_sd (K, m, n) link-bias stds; tilt_sd the held
    tilt's std (4-DOF); pose (positions, rotations, host array centre,
    tags, anchors) for the averaged bound and the orbit chart (the module's text says what
    each term is). The CRLB is (B^T (J^T W J + prior) B)^-1 mapped back by B: a
    pseudo-inverse over the observable directions. With unobs_var, that variance is declared
    along each unobservable direction and along rotations weaker than WEAK_ROTATION_VARIANCE
    (the observable part keeps its value); without it the covariance of an epoch with an
    unobservable direction is NaN. want_texts=False leaves the direction texts empty (the
    covariance is the same): for covariances only used as numbers, such as a twin's.
    """
    crlb, cov, bad, vecs, wvals, wvecs, flagged = pose_covariance(
        jac, sw, basis, info_prior, bias_sd, tilt_sd, pose, unobs_var)
    k = len(cov)
    texts = EmptyLists(k)
    if not flagged:
        return crlb, cov, texts
    bad_rows = np.flatnonzero(bad.any(-1))
    if want_texts and bad_rows.size:
        p = 6 if basis is None else basis.shape[-1]
        b = None if basis is None else np.asarray(basis)
        for kk in bad_rows:
            red_dirs = vecs[kk, :p, :p][:, bad[kk, :p]]
            dirs = (red_dirs if b is None else b[kk] @ red_dirs).T
            texts[kk] = [str(UnobservableError(dirs, AXIS_NAMES))]
    if unobs_var is None:
        cov[bad_rows] = np.nan
        crlb[bad_rows] = np.nan
        return crlb, cov, texts
    if want_texts:
        # As Python floats: a text costs string formatting, not numpy calls per number. A
        # rotation direction is named by its rotation components (the rest are zero).
        rows = np.flatnonzero(~np.isnan(wvals).all(-1))
        for kk, vals, vecs in zip(rows.tolist(), wvals[rows].tolist(),
                                  np.swapaxes(wvecs[rows], 1, 2).tolist()):
            lines = texts[kk]
            for val, vec in zip(vals, vecs):
                if val == val:                                      # declared (not NaN)
                    lines.append(f'pose: weak rotation {describe_direction(vec, ROTATION_NAMES)} '
                                 f'(CRLB std {math.sqrt(val):.2f} rad): declared unobservable')
    return crlb, cov, texts
