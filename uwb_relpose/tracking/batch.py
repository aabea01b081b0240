"""
Many epochs of estimate_pose solved together: one batched solve per compatible group (pure).

The estimator node in timer mode solves every robot at the same tick. Each robot's epoch is an
estimate_pose call of its own; the solver's batched core solves K epochs in one pass of
vectorised iterations, so the epochs that can share a call (same settings, same kind of start
and priors, same tag/anchor geometry) are stacked and solved at once, each getting exactly the
PoseResult its own estimate_pose call would have built.
"""


from typing import List, Optional, Sequence, Tuple, Union

import numpy as np

from uwb_relpose.core.layout import Layout
from uwb_relpose.core.solver import (check_ranges, estimate_pose, layout_twin_exact,
                                     MAX_ITERATIONS, PoseResult, solve_arrays,
                                     STATUS_CONVERGED, STATUS_TEXT)
from uwb_relpose.tracking.tracker import Tracker, TrackOutput

# estimate_pose's arguments after the layout, with its defaults.
DEFAULTS = {'sigma': 0.05, 'initial': None, 'dof': 6, 'tilt': None, 'loss': 'linear',
            'loss_scale': 1.345, 'prior': None, 'gravity': None, 'half_space': 'auto',
            'max_iterations': MAX_ITERATIONS, 'link_bias_sigma': 0.0,
            'carry_resolution': False, 'unobservable_variance': None, 'up': None,
            'tilt_sigma': 0.0}
ARGUMENTS = ('ranges',) + tuple(DEFAULTS)


def _arguments(request: dict) -> dict:
    """Return a request's full argument set, refusing names estimate_pose does not take."""
    unknown = sorted(set(request) - set(ARGUMENTS))
    if unknown:
        raise ValueError(f'request: unknown estimate_pose argument(s) {unknown}; the keys are '
                         f'{list(ARGUMENTS)}')
    if 'ranges' not in request:
        raise ValueError("request: no 'ranges'; every request needs its (m, n) ranges")
    return {**DEFAULTS, **request}


def _group_key(a: dict) -> tuple:
    """Return what must be equal for two epochs to share one batched solve."""
    bias = a['link_bias_sigma']
    # solve_arrays drops an all-zero bias term entirely (None): "some bias" is a kind of its own.
    has_bias = bias is not None and bool(np.any(np.asarray(bias, float) != 0.0))
    return (a['dof'], a['loss'], float(a['loss_scale']), a['half_space'],
            int(a['max_iterations']), a['unobservable_variance'], float(a['tilt_sigma']),
            a['initial'] is None, a['prior'] is None, a['gravity'] is None, a['tilt'] is None,
            a['up'] is None, has_bias)


def _stack(args: Sequence[dict], shape: tuple) -> dict:
    """Return one solve_arrays argument set, every per-epoch array stacked on a leading K."""
    first = args[0]

    def grid(name):
        return np.stack([np.broadcast_to(np.asarray(a[name], float), shape) for a in args])

    def pair(name, shapes):
        if first[name] is None:
            return None
        parts = [a[name] for a in args]
        return tuple(np.stack([np.asarray(p[i], float).reshape(s) for p in parts])
                     for i, s in enumerate(shapes))

    out = {'d': np.stack([a['_d'] for a in args]), 'sigma': grid('sigma'),
           'link_bias_sigma': grid('link_bias_sigma'),
           'carry_resolution': np.array([bool(a['carry_resolution']) for a in args]),
           'initial': pair('initial', ((3,), (3, 3))),
           'prior': pair('prior', ((3,), (3, 3), (6, 6))),
           'gravity': pair('gravity', ((3,), (3,), ())),
           'tilt': None if first['tilt'] is None else np.stack(
               [np.asarray(a['tilt'], float).reshape(3, 3) for a in args]),
           'up': None if first['up'] is None else np.stack(
               [np.asarray(a['up'], float).reshape(3) for a in args])}
    for name in ('dof', 'loss', 'loss_scale', 'half_space', 'max_iterations',
                 'unobservable_variance', 'tilt_sigma'):
        out[name] = first[name]
    return out


def _result(layout: Layout, sol: dict, k: int, dof: int,
            unobservable_variance: Optional[float]) -> PoseResult:
    """Return epoch k of solve_arrays' answer as the PoseResult estimate_pose builds for it."""
    status = int(sol['status'][k])
    unobs = sol['unobs'][k]
    missing = bool(unobs) and unobservable_variance is None
    return PoseResult(position=sol['pos'][k], rotation=sol['rot'][k],
                      covariance=None if missing else sol['cov'][k],
                      converged=status == STATUS_CONVERGED, iterations=int(sol['iters'][k]),
                      cost=float(sol['cost'][k]), residuals=sol['res'][k],
                      status=STATUS_TEXT[status], used_ranges=int(sol['used'][k]), dof=dof,
                      ambiguous=bool(sol['ambiguous'][k]), alternatives=sol['alts'][k],
                      unobservable=unobs, resolution=sol['resolution'][k],
                      crlb=None if missing else sol['crlb'][k],
                      twin_exact=layout_twin_exact(layout))


def _solve_group(layout: Layout, args: Sequence[dict]) -> List[PoseResult]:
    """Solve epochs of one group in a single batched call."""
    s = _stack(args, (layout.m, layout.n))
    sol = solve_arrays(layout, s['d'], s['sigma'], s['initial'], s['dof'], s['tilt'],
                       s['loss'], s['loss_scale'], s['prior'], s['gravity'], s['half_space'],
                       s['max_iterations'], True, s['link_bias_sigma'], s['carry_resolution'],
                       s['unobservable_variance'], s['up'], s['tilt_sigma'])
    return [_result(layout, sol, k, s['dof'], s['unobservable_variance'])
            for k in range(len(args))]


def _alone(layout: Layout, a: dict) -> Union[PoseResult, ValueError]:
    """Solve one epoch by itself; return its result or the ValueError it raises."""
    try:
        return estimate_pose(layout, **{k: v for k, v in a.items() if k != '_d'})
    except ValueError as exc:
        return exc


def estimate_pose_list(layout: Layout, requests: Sequence[dict],
                       errors: str = 'raise') -> list:
    """
    Return estimate_pose(layout, **request) for every request, solved in batched groups.

    requests: dicts of estimate_pose's arguments (ranges required, the rest its defaults).
    Epochs with the same settings (loss, loss_scale, dof, half_space, ...), the same kind of
    start (warm or uninformed) and of priors (pose prior or not, gravity or not, tilt/up or
    not) share one batched solve; each result is what its own call would give. errors:
    'raise' raises the first bad request's ValueError, 'return' puts it in that request's place
    (the other requests are still solved).
    """
    if errors not in ('raise', 'return'):
        raise ValueError(f"errors: must be 'raise' or 'return', got {errors!r}")
    out: list = [None] * len(requests)
    groups = {}
    for idx, request in enumerate(requests):
        try:
            a = _arguments(request)
            a['_d'] = check_ranges(layout, a['ranges'], batched=False)
            groups.setdefault(_group_key(a), []).append((idx, a))
        except (ValueError, TypeError) as exc:
            out[idx] = exc if isinstance(exc, ValueError) else ValueError(f'request: {exc}')
    for members in groups.values():
        args = [a for _, a in members]
        try:
            results = _solve_group(layout, args) if len(args) > 1 else [_alone(layout, args[0])]
        except ValueError:
            # One bad epoch refuses the whole stack: solve each alone, so only it fails and
            # its error is the one its own call gives.
            results = [_alone(layout, a) for a in args]
        for (idx, _), res in zip(members, results):
            out[idx] = res
    if errors == 'raise':
        for res in out:
            if isinstance(res, ValueError):
                raise res
    return out


def _geometry_key(layout: Layout) -> tuple:
    """Return the tag/anchor geometry the solver sees (ids aside)."""
    return (layout.tags.shape, layout.tags.tobytes(), layout.anchors.shape,
            layout.anchors.tobytes())


def solve_trackers(pairs: Sequence[Tuple[Tracker, Optional[int]]]) -> List[TrackOutput]:
    """
    Solve each (tracker, now) pair's current epoch, batched; return their TrackOutputs.

    Same outputs and tracker states as calling tracker.solve(now) for each pair in turn:
    each tracker prepares its request, the requests of trackers whose layouts have the same
    geometry (ids may differ: they are the tracker's business, not the solver's) are solved
    together by estimate_pose_list, and each tracker finishes its own result (residual gate,
    publish decision, state). A tracker may appear only once.
    """
    trackers = [t for t, _ in pairs]
    if len({id(t) for t in trackers}) != len(trackers):
        raise ValueError('pairs: a tracker appears twice; its second epoch would depend on '
                         "the first one's result, so solve it in a later call")
    outputs: list = [None] * len(pairs)
    requests = {}
    for idx, (tracker, now) in enumerate(pairs):
        request = tracker.prepare(now)
        if isinstance(request, TrackOutput):
            outputs[idx] = request
        else:
            requests.setdefault(_geometry_key(tracker.layout), []).append((idx, request))
    for members in requests.values():
        layout = trackers[members[0][0]].layout
        results = estimate_pose_list(layout, [r.arguments for _, r in members], errors='return')
        for (idx, request), res in zip(members, results):
            outputs[idx] = trackers[idx].finish(
                request, None if isinstance(res, ValueError) else res)
    return outputs
