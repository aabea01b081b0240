"""
The module paths of the flat layout (0.1), kept working for one release with a warning.

Until 0.2 every module sat directly in `uwb_relpose/`. An import of such a path (say
`uwb_relpose.solver`) now gives the module at its new home (`uwb_relpose.core.solver`), the
same module object, with a DeprecationWarning; `python -m` of an old command-line path (say
`python -m uwb_relpose.evaluate`) runs the new one with a FutureWarning, which is shown to
users by default. The finder is installed by the package's `__init__` and imports nothing.
"""

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import sys
import warnings

# old module name -> new module path under uwb_relpose
MOVED = {
    'lm_kernel': 'kernels.lm', 'covariance_kernel': 'kernels.covariance',
    'geometry': 'core.geometry', 'layout': 'core.layout', 'model': 'core.model',
    'crlb': 'core.crlb', 'priors': 'core.priors', 'starts': 'core.starts',
    'twins': 'core.twins', 'covariance': 'core.covariance', 'solver': 'core.solver',
    'epoch': 'tracking.epoch', 'tracker': 'tracking.tracker', 'fleet': 'tracking.fleet',
    'calibration': 'tracking.calibration', 'batch': 'tracking.batch',
    'recording': 'data.recording', 'bag': 'data.bag', 'sim': 'data.sim',
    'layout_io': 'data.layout_io', 'sim_bag': 'tools.sim_bag', 'evaluate': 'tools.evaluate',
    'calibrate': 'tools.calibrate', 'plan': 'tools.plan', 'deploy': 'tools.deploy',
    'plotting': 'tools.plotting', 'cli': 'tools.cli', 'progress': 'tools.progress',
    'node_common': 'ros.node_common', 'node_main': 'ros.node_main',
    'estimator_node': 'ros.estimator_node', 'sim_ranges_node': 'ros.sim_ranges_node',
    'replay_ranges_node': 'ros.replay_ranges_node', 'monitor_node': 'ros.monitor_node',
    'markers': 'ros.markers', 'tf_pose': 'ros.tf_pose',
}
# old path run with `python -m` -> the module that holds that command line now, where it is
# not the module the import goes to
COMMANDS = {'recording': 'tools.convert'}
PACKAGE = 'uwb_relpose'


class _MovedLoader(importlib.abc.Loader):
    """Give an old path the module at its new home; run the new command under `-m`."""

    def __init__(self, old: str):
        self.old = old
        self.new = f'{PACKAGE}.{MOVED[old]}'

    def create_module(self, spec):
        warnings.warn(f'{PACKAGE}.{self.old} moved to {self.new}; import it from there (the '
                      'old path goes in the next release)', DeprecationWarning, stacklevel=3)
        return importlib.import_module(self.new)

    def exec_module(self, module):
        """Do nothing: create_module returned the new module, already executed."""

    def get_code(self, fullname):
        """Return the code of the new command line (what runpy runs for `python -m`)."""
        new = f'{PACKAGE}.{COMMANDS.get(self.old, MOVED[self.old])}'
        warnings.warn(f'python -m {fullname} is deprecated: use python -m {new} (the old '
                      'path goes in the next release)', FutureWarning, stacklevel=2)
        return importlib.util.find_spec(new).loader.get_code(new)


class MovedFinder(importlib.abc.MetaPathFinder):
    """Find `uwb_relpose.<old>` for the modules of MOVED."""

    def find_spec(self, fullname, path=None, target=None):
        """Return a spec for an old module path, else None."""
        head, _, name = fullname.rpartition('.')
        if head != PACKAGE or name not in MOVED:
            return None
        return importlib.machinery.ModuleSpec(fullname, _MovedLoader(name))


def install() -> None:
    """Put the finder on sys.meta_path once."""
    if not any(isinstance(f, MovedFinder) for f in sys.meta_path):
        sys.meta_path.append(MovedFinder())
