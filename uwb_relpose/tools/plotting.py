"""
Every figure of the package (matplotlib, an optional dependency imported only when plotting).

The planner (`plan --plot`) and the offline evaluator (`evaluate --plot`) call these; the
numbers they draw come from `deploy` and `evaluate`, so nothing here computes a result.
"""

import math
from typing import Optional, Sequence

import numpy as np

from uwb_relpose.core.crlb import crlb_errors
from uwb_relpose.core.layout import Layout
from uwb_relpose.tools import deploy

FACTOR_LABEL = {'distance': 'd (m)', 'anchor_size': 'L_a (m)', 'tag_size': 'L_t (m)',
                'altitude': 'z (m)'}


def pyplot():
    """Return matplotlib.pyplot on the file-only Agg backend (no display needed)."""
    import matplotlib
    matplotlib.use('Agg')
    from matplotlib import pyplot as plt
    return plt


# ----------------------------------------------------------------------------- planner
def _heat_panels(axes, layout: Layout, half_width: float, study: deploy.Study, altitude: float,
                 title: str, rings: Sequence[float] = (),
                 levels: Optional[Sequence[float]] = None) -> None:
    xs, ys, et, ephi = deploy.heat_map(layout, half_width, altitude, study.rotations(),
                                       study.sigma)
    for ax, grid, name, unit, level in zip(axes, (et, ephi), ('E_t', 'E_phi'), ('m', 'rad'),
                                           levels or (None, None)):
        mesh = ax.pcolormesh(xs, ys, grid, shading='auto', cmap='viridis')
        ax.figure.colorbar(mesh, ax=ax, label=f'CRLB {name} ({unit})')
        if level is not None and np.nanmin(grid) < level < np.nanmax(grid):
            cs = ax.contour(xs, ys, grid, levels=[level], colors='w', linewidths=1.2)
            ax.clabel(cs, fmt=f'{name} = {level:g}')
        for r in rings:
            ax.add_patch(_circle(r))
        ax.plot(*layout.anchors[:, :2].T, 'r^', ms=4)
        ax.set_aspect('equal')
        ax.set_xlabel('x (m)')
        ax.set_ylabel('y (m)')
        ax.set_title(f'{title}: CRLB {name}, z = {altitude:g} m, worst orientation',
                     fontsize=9)


def _circle(radius: float):
    from matplotlib.patches import Circle
    return Circle((0.0, 0.0), radius, fill=False, ls='--', color='w')


def _curve(ax, x, rows, key: str, style: str, label: str) -> None:
    y = [r[key] for r in rows]
    if not all(math.isnan(v) for v in y):
        ax.plot(x, y, style, label=label)


def _fine_row(factor: str, value: float, distance: float, anchor_edge: float,
              tag_edge: float) -> dict:
    la = value if factor == 'anchor_size' else anchor_edge
    lt = value if factor == 'tag_size' else tag_edge
    row = deploy.layout_geometry(Layout.regular(la, lt))
    row['distance'] = value if factor == 'distance' else distance
    return row


def plot_sweep(path, study: deploy.Study, factor: str, rows: Sequence[dict], fits: list,
               distance: float, anchor_edge: float, tag_edge: float,
               heatmap_altitude: float = 0.0) -> bool:
    """Write the sweep figure (errors vs the factor, fits, CRLB heat map); False if no rows."""
    if not rows:
        return False
    plt = pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(11, 9))
    x = [r['value'] for r in rows]
    for ax, err, unit in ((axes[0, 0], 'translation', 'm'), (axes[0, 1], 'rotation', 'rad')):
        _curve(ax, x, rows, f'mc_{err}_rmse', 'o-', 'Monte Carlo RMSE (max)')
        _curve(ax, x, rows, f'crlb_{err}', 's--', 'sqrt(trace CRLB) (max)')
        _curve(ax, x, rows, f'approx_{err}', ':', 'Remark 1' if err == 'translation'
               else 'Remark 3')
        fine = np.linspace(min(x), max(x), 100)
        for f in fits:
            if f['error'] == err and f['series'] == ('crlb' if study.crlb_only else 'mc'):
                xfn = {e: fn for e, _, fn in deploy.RELATIONS[factor]}[err]
                y = [f['slope'] * xfn(_fine_row(factor, v, distance, anchor_edge, tag_edge))
                     + f['intercept'] for v in fine]
                ax.plot(fine, y, '-', lw=0.8, color='k',
                        label=f'fit vs {f["x"]}, r = {f["r"]:.4f}')
        ax.set_xlabel(FACTOR_LABEL[factor])
        ax.set_ylabel(f'{"E_t" if err == "translation" else "E_phi"} ({unit})')
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    half = 1.2 * (max(x) if factor == 'distance' else distance)
    _heat_panels(axes[1], Layout.regular(anchor_edge, tag_edge), half, study, heatmap_altitude,
                 f'L_a {anchor_edge:g}, L_t {tag_edge:g}')
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def plot_plan(path, study: deploy.Study, result: deploy.PlanResult, d_max: float,
              translation_bound: float, rotation_bound: float,
              heatmap_altitude: float = 0.0) -> bool:
    """Write the plan figure: both steps against their bounds and the chosen layout's map."""
    plt = pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(11, 9))
    for ax, rows, key, bound, chosen, xl, yl in (
            (axes[0, 0], result.anchor_rows, 'translation', translation_bound,
             result.anchor_edge, 'anchor_edge', 'E_t (m)'),
            (axes[0, 1], result.tag_rows, 'rotation', rotation_bound, result.tag_edge,
             'tag_edge', 'E_phi (rad)')):
        x = [r[xl] for r in rows]
        _curve(ax, x, rows, f'crlb_{key}', 's--', 'sqrt(trace CRLB) (max)')
        mc = [r for r in rows if not math.isnan(r[f'mc_{key}_rmse'])]
        _curve(ax, [r[xl] for r in mc], mc, f'mc_{key}_rmse', 'o-', 'Monte Carlo RMSE (max)')
        ver = [r for r in result.verification if not math.isnan(r[f'mc_{key}_rmse'])]
        _curve(ax, [r[xl] for r in ver], ver, f'mc_{key}_rmse', 'k*',
               'verification MC (fresh noise)')
        ax.axhline(bound, color='r', lw=0.8, label=f'bound {bound:g}')
        ax.axvline(chosen, color='g', lw=0.8, label=f'chosen {chosen:g} m')
        ax.set_xlabel('L_a (m)' if xl == 'anchor_edge' else 'L_t (m)')
        ax.set_ylabel(yl)
        ax.set_ylim(0.0, 3.0 * bound)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        ax.set_title(f'step ({"i" if xl == "anchor_edge" else "ii"}) at d = {d_max:g} m',
                     fontsize=9)
    _heat_panels(axes[1], Layout.regular(result.anchor_edge, result.tag_edge), 1.2 * d_max,
                 study, heatmap_altitude, f'L_a {result.anchor_edge:g}, L_t {result.tag_edge:g}',
                 rings=(d_max,), levels=(translation_bound, rotation_bound))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def plot_bound(path, study: deploy.Study, layout: Layout, rows: Sequence[dict], title: str,
               distances: Sequence[float] = (), heatmap_altitude: float = 0.0) -> bool:
    """Write the bound figure: the layout's CRLB heat maps with the asked poses marked."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.8))
    half = 1.2 * max([r['distance'] for r in rows] + [1.0])
    _heat_panels(axes, layout, half, study, heatmap_altitude, title, rings=tuple(distances))
    for ax in axes:
        pts = [(r['x'], r['y']) for r in rows if not math.isnan(r['x'])]
        if pts:
            ax.plot(*np.array(pts).T, 'wx', ms=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


# ----------------------------------------------------------------------------- evaluator
def plot_errors(path, evaluation, scores: Optional[object] = None) -> None:
    """
    Write a PNG of the errors over time beside the CRLB 1-sigma (needs matplotlib).

    evaluation: an `evaluate.Evaluation`; scores: its `evaluate.Scores` (None: bounds only).
    """
    plt = pyplot()
    t = (evaluation.stamp_ns - evaluation.stamp_ns[0]) * 1e-9 if len(evaluation) else []
    c_pos, c_rot = crlb_errors(evaluation.covariance)
    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for ax, c, name, unit, e in ((axes[0], c_pos, 'translation', 'm', 'err_pos'),
                                 (axes[1], c_rot, 'rotation', 'rad', 'err_rot')):
        if scores is not None:
            ax.plot(t, getattr(scores, e), '.', ms=3, label=f'{name} error')
            amb = evaluation.ambiguous & scores.scored
            if amb.any():
                ax.plot(np.asarray(t)[amb], getattr(scores, e)[amb], 'rx', ms=5,
                        label='ambiguous epoch')
        ax.plot(t, c, '-', lw=1, label='CRLB 1-sigma (sqrt trace)')
        ax.set_ylabel(f'{name} ({unit})')
        ax.grid(True, alpha=0.3)
        ax.legend(loc='upper right', fontsize=8)
    axes[1].set_xlabel('time since the first pose (s)')
    fig.suptitle('uwb_relpose evaluate: per-epoch error vs CRLB')
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
