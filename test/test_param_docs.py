"""doc/parameters.md and config/*.yaml against the nodes' own parameter declarations."""

import importlib.util
from pathlib import Path

import pytest

from ros_helpers import DOMAIN_ID  # noqa: F401 (network-safe environment before rclpy starts)

from uwb_relpose.data.layout_io import parameters_from_yaml
from uwb_relpose.ros import node_common as nc  # noqa: I100

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location('param_docs', ROOT / 'tools' / 'param_docs.py')
param_docs = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(param_docs)

# Values in config/*.yaml that deliberately differ from the declared default, and why. Every
# other value there must equal its default, so a default changed in the code cannot leave a
# stale copy in a params file (which would silently override it).
OVERRIDES = {
    ('sim_estimator.yaml', 'link_bias_sigma'): 'the simulator links are unbiased (sim_ranges '
                                               'link_bias_sigma 0); 0.12 is for a real radio',
    ('sim_estimator.yaml', 'range_correlation_time'): 'simulated range noise is white',
    ('sim_estimator.yaml', 'link_bias_walk'): 'simulated links have no bias to drift',
    ('sim_estimator.yaml', 'odom_translation_noise'): "the simulator's 2% per 20 Hz increment "
                                                      'is 1.41% between 10 Hz epochs',
    ('sim_estimator.yaml', 'odom_translation_floor'): 'the simulated odometry has no slip',
    ('sim_estimator.yaml', 'odom_yaw_drift'): 'the simulated odometry has no yaw drift',
    ('sim_ranges.yaml', 'motion'): 'the demo shows a helix (altitude changes too)',
}
NODE_FILES = {'estimator.yaml': 'estimator', 'sim_estimator.yaml': 'estimator',
              'sim_ranges.yaml': 'sim_ranges'}


@pytest.fixture(scope='module')
def tables(tmp_path_factory):
    """Return {executable: rows} from instantiating every documented node once."""
    return param_docs.all_rows(tmp_path_factory.mktemp('param_docs'))


def test_parameters_doc_is_what_the_descriptors_generate(tables):
    expected = param_docs.render(tables)
    actual = (ROOT / 'doc' / 'parameters.md').read_text()
    assert actual == expected, ('doc/parameters.md is out of date with the node declarations; '
                                'run python tools/param_docs.py')


def test_every_documented_node_has_its_parameters_and_descriptions(tables):
    assert set(tables) == {'estimator', 'sim_ranges', 'replay_ranges', 'monitor'}
    for exe, rows in tables.items():
        names = [r['name'] for r in rows]
        assert len(names) == len(set(names)), exe
        missing = [r['name'] for r in rows if not r['description']]
        assert not missing, f'{exe}: parameters without a description: {missing}'
    estimator = {r['name']: r for r in tables['estimator']}
    # Spot checks against the single source of the tracker defaults.
    from uwb_relpose.tracking.tracker import TrackerConfig
    defaults = TrackerConfig()
    for name in ('max_range_age', 'dof', 'link_bias_sigma', 'unobservable_variance'):
        assert estimator[name]['default'] == getattr(defaults, name), name
    assert estimator['dof']['range'] == '[4, 6]'


@pytest.mark.parametrize('exe', sorted(param_docs.REQUIRED))
def test_parameters_marked_required_are_refused_when_missing(exe, tmp_path):
    overrides = param_docs.minimal_overrides(tmp_path)[exe]
    cls = param_docs.node_classes()[exe]
    for name in param_docs.REQUIRED[exe]:
        rest = {k: v for k, v in overrides.items() if k != name}
        with pytest.raises(nc.StartupError, match=name):
            param_docs.collect(cls, rest)


@pytest.mark.parametrize('name', sorted(NODE_FILES))
def test_config_file_values_are_the_declared_defaults_or_listed_overrides(name, tables):
    exe = NODE_FILES[name]
    declared = {r['name']: r for r in tables[exe]}
    params = parameters_from_yaml(ROOT / 'config' / name)
    unknown = sorted(set(params) - set(declared))
    assert not unknown, f'config/{name}: not parameters of {exe}: {unknown}'
    for key, value in params.items():
        default = declared[key]['default']
        if (name, key) in OVERRIDES:
            assert value != default, (f'config/{name}: {key} is listed as an override but '
                                      'equals the default; drop it from OVERRIDES')
        else:
            assert value == default, (f'config/{name}: {key} = {value!r} but the node declares '
                                      f'{default!r}; change one, or list it in OVERRIDES')


@pytest.mark.parametrize('name', ['sim_ranges_consistency.yaml', 'sim_ranges_odometry.yaml'])
def test_demo_override_files_set_only_sim_ranges_parameters(tables, name):
    declared = {r['name'] for r in tables['sim_ranges']}
    params = parameters_from_yaml(ROOT / 'config' / name)
    assert set(params) <= declared
