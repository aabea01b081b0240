"""
The ambiguity / twin policy: which other minima are twins, which were ruled out, and how.

Coplanar anchors give every pose a mirror twin about their plane; flat tags over them make it
exact (identical ranges). Here: the masks that tell a twin from the best minimum and from its
own copies, the height-held re-solve of an exact twin (what the priors hold against it is the
evidence), the decision per epoch (ruled out by a prior, the data, the half-space or
continuity, or left open), and the mixture covariance that covers an open twin.
"""

from typing import Optional

import numpy as np

from uwb_relpose.core import geometry
from uwb_relpose.core.layout import Layout
from uwb_relpose.core.starts import mirror_image
from uwb_relpose.kernels import twins as kernel
from uwb_relpose.kernels.compile import kernel_array, kernel_flags
from uwb_relpose.kernels.lm import levenberg_marquardt, STATUS_CONVERGED
from uwb_relpose.kernels.twins import AMBIGUITY_CHI2, MIRROR_CHI2, ON_PLANE  # noqa: F401


# Anchors thinner than this fraction of their spread count as near-coplanar for half_space:
# their mirror twin is then a separate minimum close in cost, which the choice of side rules
# out; for anchors that span 3-D there is no twin and the "plane" is arbitrary.
NEAR_COPLANAR_RATIO = 0.1


def anchors_nearly_coplanar(layout: Layout) -> bool:
    """Return True if the anchors' thickness is at most NEAR_COPLANAR_RATIO of their spread."""
    def near():
        thick, _, cen = geometry.planar_thickness(layout.anchors)
        spread = float(np.max(np.linalg.norm(layout.anchors - cen, axis=-1)))
        return layout.checked_coplanar() or thick <= NEAR_COPLANAR_RATIO * 2.0 * spread
    return layout._once('near_coplanar', near)


def layout_twin_exact(layout: Layout) -> bool:
    """
    Return True if every pose has a mirror twin with identical ranges (flat tags and anchors).

    Coplanar anchors reflect the tags about their plane; the reflection of a flat tag set is
    the same set turned (a rigid motion), so the twin is exact and no data can tell it apart.
    """
    return bool(layout.checked_coplanar() and layout.checked_tags_coplanar())


def _height_held_basis(layout: Layout, k: int) -> np.ndarray:
    """Return (K, 6, 5): every direction but translation across the anchors' plane."""
    def held():
        normal, _ = layout.anchor_plane()
        e1 = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(normal, e1)
        b = np.zeros((6, 5))
        b[:3, 0], b[:3, 1] = e1, e2
        b[3:, 2:] = np.eye(3)
        return b
    return np.repeat(layout._once('height_held', held)[None], k, 0)


def half_space_mask(layout, pos_s, half_space):
    """Return (K, S) True where a solution lies on the wanted side of the anchors' plane."""
    if half_space == 'auto':
        return np.ones(pos_s.shape[:2], bool)
    normal, centroid = layout.anchor_plane()
    normal = normal if normal[2] >= 0.0 else -normal      # "above" is towards +z of FG
    side = (pos_s - centroid) @ normal
    return side >= 0.0 if half_space == 'above' else side <= 0.0


# How decide() says a mirror twin was ruled out (its kernel's codes, in order).
RESOLUTIONS = ('', 'prior', 'data', 'half_space', 'continuity')


def twin_set(pos_s, rot_s, cand) -> np.ndarray:
    """Return (K, S): the open twins cand, each minimum once (see kernels.twins.twin_set)."""
    keep = np.empty(cand.shape, np.bool_)
    kernel.twin_set(kernel_array(pos_s), kernel_array(rot_s), kernel_flags(cand, 0), keep)
    return keep


def mixture_covariances(pos_s, rot_s, cost_s, best, rows, cols, cov, twin_cov) -> None:
    """Widen cov (K, 6, 6) in place to each epoch's twin mixture (kernels.twins.mixture_epochs)."""
    f64 = kernel_array
    if not (type(cov) is np.ndarray and cov.dtype == np.float64 and cov.flags.carray):
        raise ValueError('cov: must be a writable C-ordered float64 array (written in place)')
    kernel.mixture_epochs(f64(pos_s), f64(rot_s), f64(cost_s),
                          np.ascontiguousarray(best, np.int64),
                          np.ascontiguousarray(rows, np.int64),
                          np.ascontiguousarray(cols, np.int64), cov, f64(twin_cov))


_NO_INFO = np.zeros((1, 6, 6))


def exact_twin(layout: Layout, pos_b, rot_b, jac_b, d0, sw, free, tilt, level, basis, loss,
               loss_scale, priors, max_iterations, image: Optional[tuple] = None):
    """
    Return (the exact twin's LM outputs, each (K, 1, ...), apart (K,)) for the best minima.

    Flat tags over flat anchors: the best's mirror image fits the ranges exactly as well. The
    twin is that image re-solved with its height across the plane held, every other direction
    free: what the priors still hold against it then is the evidence (a rotation that gravity
    dislikes is free to turn; an altitude prior is not satisfied on the wrong side whatever
    the rest does). A free re-solve could drift back across a flat valley and pass for
    evidence that is not there. apart: the image is farther from the best than the ambiguity
    band in the data's own metric. image: the best's mirror image (mirror_image's answer for
    the same arguments) when the caller has it already.
    """
    k = len(pos_b)
    tm, cm = mirror_image(layout, pos_b, rot_b, free, tilt, level) if image is None else image
    # Apart in the data's own metric: the quadratic cost of the step to the mirror image
    # (off^T I off) beyond the ambiguity band. A mirror image within the best's own
    # uncertainty (the twins merged near the anchors' plane) cannot be ruled out: it stays a
    # candidate, whose small offset hardly widens the mixture.
    apart = np.empty(k, np.bool_)
    f64 = kernel_array
    kernel.apart_epochs(f64(jac_b), f64(sw), priors is not None,
                        f64(priors.information(rot_b)) if priors is not None else _NO_INFO,
                        f64(tm), f64(pos_b), f64(cm), f64(rot_b), apart)
    held = _height_held_basis(layout, k) if basis is None else None
    if held is None:
        # 4-DOF: the image as it is. No iterations: the kernel evaluates the cost, Jacobian
        # and residuals there.
        more = list(levenberg_marquardt(layout.tags, layout.anchors, d0, sw, tm, cm, basis,
                                        loss, loss_scale, priors, 0))
        more[4] = np.full(k, STATUS_CONVERGED)
    else:
        more = levenberg_marquardt(layout.tags, layout.anchors, d0, sw, tm, cm, held, loss,
                                   loss_scale, priors, max_iterations)
    return [a[:, None] for a in more], apart


def decide(layout: Layout, pos_s, rot_s, cost_s, conv_s, jac_s, sw, best, allowed, apart,
           has_priors: bool, carry):
    """
    Return (best (K,), open twins (K, S) of the best, resolution text per epoch).

    The solutions (K, S, ...) of every hypothesis; with an exact twin (apart not None, from
    exact_twin) its column is the last. allowed: (K, S) on the half_space side. carry: None
    (uninformed) or (K,) whether the warm start's twin was ruled out before (continuity).
    """
    k = len(best)
    mirror_always = layout.checked_coplanar()
    if cost_s.shape[1] == 1 and not mirror_always:
        return best, np.zeros((k, 1), bool), [''] * k          # one minimum: nothing to decide
    # Per epoch (compiled, one pass):
    # - Twins: converged minima distinct from the best (kernels.twins.twin_row) within its band.
    # - Flat anchors (their mirror twin was solved): with flat tags the twin is exact, so only
    #   a twin minimum that the priors made clearly worse is evidence (one that merged with
    #   the best, near the anchors' plane, tells nothing): the last column, the height-held
    #   twin, is ruled out where it fits clearly worse, and its image goes with it. 3-D tags:
    #   a twin that fits clearly worse, or fell back onto the best, is ruled out by the
    #   priors or by the data. Other minima on the same side (a weakly held tilt) are
    #   ambiguities of their own, not the mirror twin's: only a candidate across the plane
    #   keeps the twin open.
    # - Twins outside the allowed half-space are ruled out by it.
    # - Continuity: once a twin was ruled out, one that fits no better than the tracked
    #   solution does not replace it. Only the caller knows whether the track was resolved.
    exact = apart is not None
    normal, centroid = layout.anchor_plane() if mirror_always else (_ZERO3, _ZERO3)
    out_best = np.array(best, np.int64)
    cand = np.empty(cost_s.shape, np.bool_)
    code = np.empty(k, np.int64)
    f64 = kernel_array
    # A warm batch's Jacobians may be laid out hypothesis-major (solver._append_hypotheses):
    # read them so rather than copy them (a warm batch of 10,000 spent 57 ms copying).
    hyp_major = not jac_s.flags.c_contiguous and np.moveaxis(jac_s, 1, 0).flags.c_contiguous
    jac = np.moveaxis(jac_s, 1, 0) if hyp_major else jac_s
    kernel.decide_epochs(f64(pos_s), f64(rot_s), f64(cost_s), kernel_flags(conv_s, k),
                         f64(jac), hyp_major, f64(sw), out_best, kernel_flags(allowed, k),
                         kernel_flags(apart, k), exact, bool(has_priors), kernel_flags(carry, k),
                         carry is not None, mirror_always, f64(normal), f64(centroid), cand,
                         code)
    return out_best, cand, [RESOLUTIONS[c] for c in code.tolist()]


_ZERO3 = np.zeros(3)
