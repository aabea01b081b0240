"""
uwb_relpose: relative 6-DOF pose of two robots from UWB tag-anchor ranges, with its CRLB.

The package is layered; each layer imports only the ones below it:

- `kernels`: the compiled (numba) arithmetic;
- `core`: the maths of one epoch (layout, model, CRLB, priors, solver, covariance, twins);
- `tracking`: range intake and tracking over time;
- `data`: recorded sessions (CSV, rosbag2) and the simulator;
- `tools`: the offline command lines (evaluate, calibrate, plan, ...);
- `ros`: the ROS 2 nodes (the only layer that imports rclpy).

Everything but `ros` needs numpy, scipy and numba, and no ROS. The names below are imported on
first use (PEP 562), so that importing a light module of the package, such as the executables'
uwb_relpose.ros.node_main, does not import numpy, scipy and numba first;
`from uwb_relpose import estimate_pose` works as usual.
"""

import importlib

from uwb_relpose import _moved

_EXPORTS = {
    'core.crlb': ('crlb_covariance', 'crlb_covariance_4dof', 'fisher_information',
                  'orientation_error_approx', 'position_error_approx',
                  'smallest_singular_value', 'UnobservableError'),
    'core.layout': ('Layout', 'LayoutError'),
    'core.model': ('predict_ranges', 'ranges_and_jacobian'),
    'core.solver': ('BatchResult', 'estimate_pose', 'estimate_pose_batch', 'multilaterate',
                    'PoseResult'),
}
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = sorted(_MODULE_OF)

_moved.install()


def __getattr__(name):
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f'module {__name__!r} has no attribute {name!r}')
    value = getattr(importlib.import_module(f'{__name__}.{module}'), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
