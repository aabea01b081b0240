"""
uwb_relpose: relative 6-DOF pose of two robots from UWB tag-anchor ranges, with its CRLB.

The core (this package without its *_node modules) needs only numpy and scipy.

The names below are imported on first use (PEP 562), so that importing a light module of the
package, such as the executables' uwb_relpose.node_main, does not import numpy, scipy and
numba first; `from uwb_relpose import estimate_pose` works as usual.
"""

import importlib

_EXPORTS = {
    'crlb': ('crlb_covariance', 'crlb_covariance_4dof', 'fisher_information',
             'orientation_error_approx', 'position_error_approx', 'smallest_singular_value',
             'UnobservableError'),
    'layout': ('Layout', 'LayoutError'),
    'model': ('predict_ranges', 'ranges_and_jacobian'),
    'solver': ('BatchResult', 'estimate_pose', 'estimate_pose_batch', 'multilaterate',
               'PoseResult'),
}
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = sorted(_MODULE_OF)


def __getattr__(name):
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f'module {__name__!r} has no attribute {name!r}')
    value = getattr(importlib.import_module(f'{__name__}.{module}'), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
