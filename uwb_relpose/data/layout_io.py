"""Read and write layouts as ROS 2 params YAML files (doc/design.md: `/**: ros__parameters:`)."""

from pathlib import Path

# parameters_from_yaml lives with Layout (core.layout): calibration files are params files too.
from uwb_relpose.core.layout import Layout, LayoutError, parameters_from_yaml  # noqa: F401
import yaml

LAYOUT_KEYS = ('tag_ids', 'tag_positions', 'anchor_ids', 'anchor_positions')


def layout_from_parameters(params: dict, source: str = 'parameters') -> Layout:
    """Build a Layout from the four flat layout parameters."""
    missing = [k for k in LAYOUT_KEYS if k not in params]
    if missing:
        raise LayoutError(f'{source}: missing layout parameter(s) {missing}; see '
                          'config/layout.yaml')
    return Layout.from_flat(params['tag_ids'], params['tag_positions'], params['anchor_ids'],
                            params['anchor_positions'])


def load_layout(path) -> Layout:
    """Read a Layout from a ROS 2 params YAML file."""
    return layout_from_parameters(parameters_from_yaml(path), str(path))


def layout_yaml(layout: Layout, comment: str = '') -> str:
    """
    Return a params file text with the layout under `/**` (read by both nodes).

    Positions are written to the micrometre: readable files, and far below any UWB accuracy.
    """
    head = ''.join(f'# {line}\n' for line in comment.splitlines())
    params = layout.to_parameters()
    for key in ('tag_positions', 'anchor_positions'):
        params[key] = [round(v, 6) + 0.0 for v in params[key]]
    body = yaml.safe_dump({'/**': {'ros__parameters': params}},
                          default_flow_style=None, sort_keys=False, width=99)
    return head + body


def save_layout(layout: Layout, path, comment: str = '') -> None:
    """Write a Layout as a ROS 2 params YAML file."""
    Path(path).write_text(layout_yaml(layout, comment))
