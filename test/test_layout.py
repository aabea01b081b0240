"""Layout construction and validation (uwb_relpose.core.layout, layout_io)."""

import numpy as np
import pytest

from uwb_relpose import estimate_pose, Layout, LayoutError, predict_ranges
from uwb_relpose.core import geometry
from uwb_relpose.data.layout_io import layout_from_parameters, load_layout, save_layout

TAGS = geometry.regular_triangle(1.0).tolist()
ANCHORS = geometry.regular_tetrahedron(2.0).tolist()
TAG_IDS = ['t0', 't1', 't2']
ANCHOR_IDS = ['a0', 'a1', 'a2', 'a3']


def _layout(**kw):
    args = {'tag_ids': TAG_IDS, 'tag_positions': TAGS, 'anchor_ids': ANCHOR_IDS,
            'anchor_positions': ANCHORS}
    args.update(kw)
    return Layout(**args)


def test_layout_holds_ids_positions_and_index_lookups():
    lay = _layout()
    assert lay.m == 3 and lay.n == 4
    assert lay.tag_ids == tuple(TAG_IDS) and lay.anchor_ids == tuple(ANCHOR_IDS)
    assert np.allclose(lay.tags, TAGS) and np.allclose(lay.anchors, ANCHORS)
    assert lay.tag_index('t2') == 2 and lay.anchor_index('a3') == 3
    assert lay.tag_index('nope') == -1 and lay.anchor_index('t0') == -1
    assert lay.check() == []


def test_layout_arrays_are_read_only():
    lay = _layout()
    with pytest.raises(ValueError):
        lay.tags[0, 0] = 1.0
    with pytest.raises(ValueError):
        lay.anchors[0, 0] = 1.0


def test_flat_parameter_arrays_give_the_same_layout():
    flat = Layout.from_flat(TAG_IDS, np.ravel(TAGS).tolist(), ANCHOR_IDS,
                            np.ravel(ANCHORS).tolist())
    assert np.array_equal(flat.tags, _layout().tags)
    assert np.array_equal(flat.anchors, _layout().anchors)
    # The constructor also accepts flat lists whose length is a multiple of 3.
    assert np.array_equal(_layout(tag_positions=np.ravel(TAGS)).tags, flat.tags)


def test_regular_layout_is_the_papers_simplices():
    lay = Layout.regular(2.5, 1.5)
    assert lay.m == 3 and lay.n == 4
    assert lay.anchor_shortest_altitude() == pytest.approx(2.5 * np.sqrt(2.0 / 3.0))
    assert lay.tag_shortest_altitude() == pytest.approx(1.5 * np.sqrt(3.0) / 2.0)
    assert lay.check() == []


def test_parameters_round_trip_exactly_and_the_yaml_file_rounds_to_micrometres(tmp_path):
    lay = Layout.regular(2.5, 2.5)
    params = lay.to_parameters()
    assert set(params) == {'tag_ids', 'tag_positions', 'anchor_ids', 'anchor_positions'}
    assert len(params['tag_positions']) == 9 and len(params['anchor_positions']) == 12
    # to_parameters is the nodes' in-memory form: no rounding at all, bit for bit.
    back = layout_from_parameters(params)
    assert back == lay
    # layout_io writes micrometres (readable files): every value within half a micrometre,
    # and a coordinate with sub-micrometre digits comes back rounded, not as written.
    detail = np.zeros((3, 3))
    detail[0, 0] = 1.2345678e-3
    fine = _layout(tag_positions=np.array(TAGS) + detail)
    path = tmp_path / 'layout.yaml'
    save_layout(fine, path, comment='test layout')
    loaded = load_layout(path)
    assert loaded.tag_ids == fine.tag_ids and loaded.anchor_ids == fine.anchor_ids
    assert np.abs(loaded.tags - fine.tags).max() <= 5e-7
    assert np.abs(loaded.anchors - fine.anchors).max() <= 5e-7
    assert loaded.tags[0, 0] == round(fine.tags[0, 0], 6) != fine.tags[0, 0]
    assert path.read_text().startswith('# test layout\n')


# Each case: (what is wrong, a callable that must raise, the argument its message must name).
BAD_LAYOUTS = [
    ('tag positions of shape (3, 2)',
     lambda: _layout(tag_positions=[[0, 0], [1, 0], [0, 1]]), 'tag_positions'),
    ('anchor positions of shape (1, 4, 3)',
     lambda: _layout(anchor_positions=[ANCHORS]), 'anchor_positions'),
    ('flat tag list of length 8',
     lambda: Layout.from_flat(TAG_IDS, [0.0] * 8, ANCHOR_IDS, np.ravel(ANCHORS)),
     'tag_positions'),
    ('flat anchor list of length 10',
     lambda: Layout.from_flat(TAG_IDS, np.ravel(TAGS), ANCHOR_IDS, [0.0] * 10),
     'anchor_positions'),
    ('flat anchor list of length 10 to the constructor',
     lambda: _layout(anchor_positions=[0.0] * 10), 'anchor_positions'),
    ('non-numeric tag positions',
     lambda: _layout(tag_positions=[['a', 'b', 'c']] * 3), 'tag_positions'),
    ('two ids for three tags',
     lambda: _layout(tag_ids=['t0', 't1']), 'tag_ids'),
    ('five ids for four anchors',
     lambda: _layout(anchor_ids=['a0', 'a1', 'a2', 'a3', 'a4']), 'anchor_ids'),
    ('duplicate tag ids',
     lambda: _layout(tag_ids=['t0', 't1', 't0']), 'tag_ids'),
    ('duplicate anchor ids',
     lambda: _layout(anchor_ids=['a0', 'a1', 'a1', 'a3']), 'anchor_ids'),
    ('NaN in a tag position',
     lambda: _layout(tag_positions=[[0, 0, np.nan], [1, 0, 0], [0, 1, 0]]), 'tag_positions'),
    ('infinity in an anchor position',
     lambda: _layout(anchor_positions=[[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, np.inf]]),
     'anchor_positions'),
    ("':' in a tag id",
     lambda: _layout(tag_ids=['t0', 't:1', 't2']), 'tag_ids'),
    ("':' in an anchor id",
     lambda: _layout(anchor_ids=['a0', 'a1', 'a2', 'a:3']), 'anchor_ids'),
    ('an empty anchor id',
     lambda: _layout(anchor_ids=['a0', '', 'a2', 'a3']), 'anchor_ids'),
    ('ids given as one string',
     lambda: _layout(tag_ids='t0t1t2'), 'tag_ids'),
    ('the same id for a tag and an anchor',
     lambda: _layout(anchor_ids=['a0', 'a1', 'a2', 't0']), 'tag_ids/anchor_ids'),
    ('two tags for 6-DOF',
     lambda: _layout(tag_ids=['t0', 't1'], tag_positions=TAGS[:2]).check(6), 'tag_ids'),
    ('collinear tags for 6-DOF',
     lambda: _layout(tag_positions=[[0, 0, 0], [1, 0, 0], [2.5, 0, 0.0002]]).check(6),
     'tag_positions'),
    ('collinear anchors',
     lambda: _layout(anchor_positions=[[0, 0, 0], [1, 1, 0], [2, 2, 0], [3, 3, 0]]).check(),
     'anchor_positions'),
    ('only two anchors',
     lambda: _layout(anchor_ids=['a0', 'a1'], anchor_positions=ANCHORS[:2]).check(),
     'anchor_positions'),
    ('a vertical two-tag line in 4-DOF',
     lambda: _layout(tag_ids=['t0', 't1'], tag_positions=[[0, 0, 0], [0, 0, 1]]).check(4),
     'tag_positions'),
    ('dof 5',
     lambda: _layout().check(5), 'dof'),
]


@pytest.mark.parametrize('what,build,argument', BAD_LAYOUTS, ids=[c[0] for c in BAD_LAYOUTS])
def test_bad_layout_raises_layout_error_naming_the_argument(what, build, argument):
    with pytest.raises(LayoutError) as info:
        build()
    text = str(info.value)
    assert isinstance(info.value, ValueError)
    assert text.startswith(argument + ':'), text
    assert '\n' not in text


def test_solver_applies_the_layout_check():
    # A 2-tag layout is fine to build (4-DOF needs it) but 6-DOF estimation refuses it.
    lay = _layout(tag_ids=['t0', 't1'], tag_positions=[[0.5, 0, 0], [-0.5, 0.2, 0]])
    assert lay.check(4) == []
    ranges = predict_ranges(lay.tags, lay.anchors, np.array([5.0, 1.0, 0.5]), np.eye(3))
    with pytest.raises(LayoutError, match='^tag_ids:'):
        estimate_pose(lay, ranges, 0.05, dof=6)


def test_coplanar_anchors_are_legal_with_a_mirror_warning():
    square = [[1.5, 0, 0], [-1.5, 0, 0], [0, 1.5, 0], [0, -1.5, 0]]
    lay = _layout(anchor_positions=square)
    warnings = lay.check()
    assert len(warnings) == 1
    assert warnings[0].startswith('anchor_positions:') and 'coplanar' in warnings[0]
    assert 'mirror' in warnings[0] and '\n' not in warnings[0]
    assert lay.anchors_coplanar()
    normal, _ = lay.anchor_plane()
    assert abs(normal[2]) == pytest.approx(1.0)
    # Three anchors are coplanar by definition: legal, same warning.
    three = _layout(anchor_ids=['a0', 'a1', 'a2'], anchor_positions=square[:3])
    assert 'coplanar' in three.check()[0]


def test_flatness_tolerance_is_one_millimetre():
    # 0.5 mm off the plane counts as coplanar, 5 mm does not (DEFAULT_FLAT_TOLERANCE 1 mm).
    base = [[1.5, 0, 0], [-1.5, 0, 0], [0, 1.5, 0]]
    assert _layout(anchor_positions=base + [[0, -1.5, 0.0005]]).anchors_coplanar()
    assert not _layout(anchor_positions=base + [[0, -1.5, 0.005]]).anchors_coplanar()
    assert _layout(tag_positions=[[0, 0, 0], [1, 0, 0], [2, 0.0004, 0]]).tags_collinear()
    assert not _layout(tag_positions=[[0, 0, 0], [1, 0, 0], [2, 0.004, 0]]).tags_collinear()


def test_two_tags_with_a_horizontal_line_are_legal_in_4dof():
    lay = _layout(tag_ids=['t0', 't1'], tag_positions=[[0.8, 0, 0], [-0.8, 0, 0.3]])
    assert lay.check(4) == []


def test_layouts_compare_equal_by_ids_and_positions_and_hash_alike():
    # The dataclass-generated __eq__ compares the arrays as tuples and raises; __hash__ of a
    # frozen dataclass hashes them and raises too. Equality is by value, exact in positions.
    a, b = _layout(), _layout()
    assert a == b and hash(a) == hash(b)
    assert len({a, b}) == 1
    moved = np.array(ANCHORS)
    moved[3, 2] += 1e-9
    assert a != _layout(anchor_positions=moved)
    assert a != _layout(tag_ids=['t0', 't1', 'tx'])
    assert a != _layout(anchor_ids=['a0', 'a1', 'a3', 'a2'])
    assert a != Layout(TAG_IDS, TAGS, ANCHOR_IDS, ANCHORS, flat_tolerance=0.01)
    assert a != 'a layout' and a != a.to_parameters()
    # -0.0 == 0.0, so layouts differing only there are equal and must hash alike.
    zero, minus = np.array(TAGS), np.array(TAGS)
    zero[0, 0], minus[0, 0] = 0.0, -0.0
    assert _layout(tag_positions=zero) == _layout(tag_positions=minus)
    assert hash(_layout(tag_positions=zero)) == hash(_layout(tag_positions=minus))


@pytest.mark.parametrize('call', [
    lambda: Layout(TAG_IDS, TAGS, ANCHOR_IDS[:3], ANCHORS),
    lambda: layout_from_parameters({'tag_ids': TAG_IDS}),
    lambda: estimate_pose(_layout(tag_positions=[[0, 0, 0], [1, 0, 0], [2, 0, 0]]),
                          np.full((3, 4), 10.0), 0.05),
], ids=['constructor', 'parameters', 'solver'])
def test_layout_problems_are_caught_by_callers_that_catch_value_error(call):
    # Callers of the public API (the planner, the nodes' start-up) catch ValueError for every
    # bad input: a layout problem must reach them as one, with its one-line message.
    try:
        call()
    except ValueError as exc:
        assert isinstance(exc, LayoutError)
        assert '\n' not in str(exc) and ':' in str(exc)
    else:
        pytest.fail('no error for a bad layout')
