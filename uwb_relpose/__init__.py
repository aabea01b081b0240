"""
uwb_relpose: relative 6-DOF pose of two robots from UWB tag-anchor ranges, with its CRLB.

The core (this package without its *_node modules) needs only numpy and scipy.
"""

from uwb_relpose.crlb import (crlb_covariance, crlb_covariance_4dof, fisher_information,
                              orientation_error_approx, position_error_approx,
                              smallest_singular_value, UnobservableError)
from uwb_relpose.layout import Layout, LayoutError
from uwb_relpose.model import predict_ranges, ranges_and_jacobian
from uwb_relpose.solver import (BatchResult, estimate_pose, estimate_pose_batch, multilaterate,
                                PoseResult)

__all__ = [
    'BatchResult', 'Layout', 'LayoutError', 'PoseResult', 'UnobservableError',
    'crlb_covariance', 'crlb_covariance_4dof', 'estimate_pose', 'estimate_pose_batch',
    'fisher_information', 'multilaterate', 'orientation_error_approx', 'position_error_approx',
    'predict_ranges', 'ranges_and_jacobian', 'smallest_singular_value',
]
