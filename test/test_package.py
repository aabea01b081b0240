"""Package metadata, config files and the launch file (no DDS needed)."""

import ast
from pathlib import Path

import numpy as np
import pytest

from uwb_relpose import Layout
from uwb_relpose.data.layout_io import load_layout, parameters_from_yaml
import yaml

ROOT = Path(__file__).resolve().parents[1]
EXECUTABLES = {'sim_ranges', 'estimator', 'plan', 'monitor', 'replay_ranges', 'evaluate',
               'calibrate', 'compile'}


def test_package_xml_is_a_valid_ament_python_format_3_manifest():
    catkin_pkg = pytest.importorskip('catkin_pkg.package')
    pkg = catkin_pkg.parse_package(str(ROOT / 'package.xml'))
    assert pkg.name == 'uwb_relpose' and pkg.package_format == 3
    assert pkg.get_build_type() == 'ament_python'
    deps = {d.name for d in pkg.exec_depends}
    assert {'rclpy', 'sensor_msgs', 'geometry_msgs', 'diagnostic_msgs', 'python3-numpy',
            'python3-scipy', 'python3-yaml'} <= deps


def test_setup_py_installs_every_executable_under_lib_and_the_share_files():
    tree = ast.parse((ROOT / 'setup.py').read_text())
    scripts = [n.value for n in ast.walk(tree) if isinstance(n, ast.Constant)
               and isinstance(n.value, str) and ' = uwb_relpose.' in n.value]
    assert {s.split(' = ')[0] for s in scripts} == EXECUTABLES
    cfg = (ROOT / 'setup.cfg').read_text()
    assert 'install_scripts=$base/lib/uwb_relpose' in cfg
    assert (ROOT / 'resource/uwb_relpose').exists()


def test_default_layout_is_the_papers_regular_tetrahedron_and_triangle():
    layout = load_layout(ROOT / 'config/layout.yaml')
    paper = Layout.regular(2.5, 2.5)
    # The file is written to the micrometre.
    assert np.allclose(layout.anchors, paper.anchors, atol=1e-6)
    assert np.allclose(layout.tags, paper.tags, atol=1e-6)
    assert layout.anchor_shortest_altitude() == pytest.approx(2.5 * np.sqrt(2 / 3), abs=1e-5)
    assert layout.tag_shortest_altitude() == pytest.approx(2.5 * np.sqrt(3) / 2, abs=1e-5)


@pytest.mark.parametrize('name, node', [('sim_ranges.yaml', 'sim_ranges'),
                                        ('estimator.yaml', 'estimator'),
                                        ('sim_estimator.yaml', 'estimator')])
def test_node_params_files_have_their_node_section_for_any_namespace(name, node):
    # Keyed /**/<node>, so that a launch file's namespace:= does not drop the section (a
    # plain `estimator:` key matches only the node in the root namespace).
    doc = yaml.safe_load((ROOT / 'config' / name).read_text())
    assert list(doc) == [f'/**/{node}'] and 'ros__parameters' in doc[f'/**/{node}']
    assert parameters_from_yaml(ROOT / 'config' / name)


def test_estimator_params_file_matches_the_tracker_defaults():
    from uwb_relpose.tracking.tracker import TrackerConfig
    params = parameters_from_yaml(ROOT / 'config/estimator.yaml')
    defaults = TrackerConfig()
    for field in ('range_sigma', 'max_range_age', 'loss', 'gate_sigma', 'half_space',
                  'adaptive_sigma_window'):
        assert params[field] == getattr(defaults, field), field


def test_launch_file_starts_both_nodes_with_overridable_files():
    source = (ROOT / 'launch/demo_launch.py').read_text()
    tree = ast.parse(source)
    assert any(isinstance(n, ast.FunctionDef) and n.name == 'generate_launch_description'
               for n in tree.body)
    for word in ("executable='sim_ranges'", "executable='estimator'", "'layout'",
                 "'sim_params'", "'estimator_params'", "'namespace'"):
        assert word in source, word
    launch = pytest.importorskip('launch')          # not on PyPI: runs on a ROS machine
    pytest.importorskip('launch_ros')
    import runpy
    desc = runpy.run_path(str(ROOT / 'launch/demo_launch.py'))['generate_launch_description']()
    assert isinstance(desc, launch.LaunchDescription)


def test_rviz_config_shows_markers_poses_and_tf_in_the_host_frame():
    doc = yaml.safe_load((ROOT / 'config/uwb_relpose.rviz').read_text())
    manager = doc['Visualization Manager']
    assert manager['Global Options']['Fixed Frame'] == 'host'
    displays = {d['Class']: d for d in manager['Displays']}
    assert displays['rviz_default_plugins/MarkerArray']['Topic']['Value'] == '/uwb/markers'
    assert 'rviz_default_plugins/TF' in displays
    topics = {d['Topic']['Value'] for d in manager['Displays']
              if d['Class'] == 'rviz_default_plugins/PoseWithCovariance'}
    assert {'/uwb/pose', '/robot1/uwb/pose', '/robot2/uwb/pose', '/robot3/uwb/pose'} <= topics
    tree = ast.parse((ROOT / 'setup.py').read_text())
    assert any(isinstance(n, ast.Constant) and n.value == 'config/*.rviz' for n in ast.walk(tree))


def test_multi_robot_launch_file_starts_one_estimator_for_the_robots_of_the_layout():
    source = (ROOT / 'launch/multi_robot_launch.py').read_text()
    ast.parse(source)
    for word in ("executable='sim_ranges'", "executable='estimator'", "'multi_robot.yaml'",
                 "'uwb_relpose.rviz'", "'rviz'"):
        assert word in source, word
    assert source.count("executable='estimator'") == 1
    launch = pytest.importorskip('launch')          # not on PyPI: runs on a ROS machine
    pytest.importorskip('launch_ros')
    import runpy
    desc = runpy.run_path(str(ROOT / 'launch/multi_robot_launch.py'))[
        'generate_launch_description']()
    assert isinstance(desc, launch.LaunchDescription)
