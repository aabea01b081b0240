"""The multi-robot parameter layout and the routing of ranges by tag id (pure)."""

from pathlib import Path

import pytest

from uwb_relpose import Layout
from uwb_relpose.core.layout import LayoutError
from uwb_relpose.data.layout_io import parameters_from_yaml
from uwb_relpose.tracking.fleet import fleet_from_parameters

ROOT = Path(__file__).resolve().parents[1]
PAPER = Layout.regular(2.5, 2.5).to_parameters()


def params(**robots):
    out = {'anchor_ids': PAPER['anchor_ids'], 'anchor_positions': PAPER['anchor_positions'],
           'robots': list(robots)}
    for name, tags in robots.items():
        out[f'{name}.tag_ids'] = tags
        out[f'{name}.tag_positions'] = PAPER['tag_positions']
    return out


def test_the_three_robot_file_gives_three_robots_sharing_the_anchors():
    fleet = fleet_from_parameters(parameters_from_yaml(ROOT / 'config/multi_robot.yaml'))
    assert [r.name for r in fleet.robots] == ['robot1', 'robot2', 'robot3']
    assert [r.tracked_frame for r in fleet.robots] == ['robot1', 'robot2', 'robot3']
    assert [r.topic('uwb/pose') for r in fleet.robots] == [
        'robot1/uwb/pose', 'robot2/uwb/pose', 'robot3/uwb/pose']
    single = fleet_from_parameters(parameters_from_yaml(ROOT / 'config/layout.yaml'))
    for r in fleet.robots:
        assert r.layout.anchor_ids == single.robots[0].layout.anchor_ids
        assert (r.layout.anchors == single.robots[0].layout.anchors).all()
    assert not fleet.single and single.single


def test_the_single_robot_layout_keeps_unprefixed_topics():
    fleet = fleet_from_parameters(dict(PAPER))
    assert fleet.single and fleet.robots[0].topic('uwb/pose') == 'uwb/pose'


def test_ranges_are_routed_by_tag_and_the_rest_is_named():
    fleet = fleet_from_parameters(params(r1=['a', 'b', 'c'], r2=['d', 'e', 'f']))
    assert fleet.route('e:a0') == (1, None)
    assert fleet.route('a:zz') == (0, None)          # the anchor is the buffer's to check
    assert fleet.route('x:a0') == (None, 'unknown_tag')
    for bad in ('ea0', 'e:', ':a0', 'e:a0:1', None):
        assert fleet.route(bad) == (None, 'malformed_frame_id')


def test_a_tag_of_two_robots_is_refused_naming_both():
    with pytest.raises(LayoutError) as err:
        fleet_from_parameters(params(r1=['a', 'b', 'c'], r2=['d', 'b', 'f']))
    text = str(err.value)
    assert "r2.tag_ids: tag 'b' also belongs to robot 'r1'" in text and '\n' not in text


@pytest.mark.parametrize('edit, needle', [
    (lambda p: p.update(robots=['r1', 'r1']), 'listed twice'),
    (lambda p: p.update(robots=['r1', '2nd']), "'2nd' is not a valid name"),
    (lambda p: p.pop('r1.tag_positions'), 'r1.tag_positions: not set'),
    (lambda p: p.update({'r1.tag_positions': [0.0] * 8}), 'r1.tag_positions'),
    (lambda p: p.update(tag_ids=['a', 'b', 'c']), 'tag_ids: set at the top level'),
    (lambda p: p.update({'r2.tracked_frame': 'r1', 'r1.tracked_frame': 'r1'}),
     "tracked_frame: ['r1']"),
    (lambda p: p.pop('anchor_ids'), 'anchor_ids: not set'),
])
def test_bad_multi_robot_parameters_fail_with_one_line_naming_them(edit, needle):
    p = params(r1=['a', 'b', 'c'], r2=['d', 'e', 'f'])
    edit(p)
    with pytest.raises(LayoutError) as err:
        fleet_from_parameters(p)
    assert needle in str(err.value) and '\n' not in str(err.value)
