"""Tags on the tracked robot (frame FB) and anchors on the host robot (frame FG)."""

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from uwb_relpose.core import geometry

# Below this many metres a layout counts as collinear / coplanar. A millimetre is far under any
# UWB range noise, so a set flatter than this carries no usable out-of-plane information.
DEFAULT_FLAT_TOLERANCE = 1e-3


class LayoutError(ValueError):
    """A layout that cannot be used; the message names the parameter and the fix."""


def parameters_from_yaml(path) -> dict:
    """Return the merged `ros__parameters` of every node section in a params file."""
    import yaml                       # here: a Layout alone needs no YAML reader
    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise LayoutError(f'{path}: cannot read the layout file ({exc.strerror})') from None
    except yaml.YAMLError as exc:
        raise LayoutError(f'{path}: not valid YAML ({str(exc).splitlines()[0]})') from None
    if not isinstance(doc, dict):
        raise LayoutError(f'{path}: expected a ROS 2 params file (`/**: ros__parameters: ...`)')
    params = {}
    for section in doc.values():
        if isinstance(section, dict) and isinstance(section.get('ros__parameters'), dict):
            params.update(section['ros__parameters'])
    if not params:
        raise LayoutError(f'{path}: no `ros__parameters` section; see config/layout.yaml')
    return params


# eq=False: the generated __eq__/__hash__ would compare and hash the position arrays as
# tuples, which raises; Layout defines both below on ids, positions and tolerance.
@dataclass(frozen=True, eq=False)
class Layout:
    """Ids and positions of the m tags (in FB) and the n anchors (in FG)."""

    tag_ids: tuple
    tags: np.ndarray
    anchor_ids: tuple
    anchors: np.ndarray
    flat_tolerance: float = DEFAULT_FLAT_TOLERANCE
    _index: dict = field(default=None, repr=False, compare=False)

    def __init__(self, tag_ids: Sequence[str], tag_positions, anchor_ids: Sequence[str],
                 anchor_positions, flat_tolerance: float = DEFAULT_FLAT_TOLERANCE):
        tags = _positions('tag_positions', tag_positions)
        anchors = _positions('anchor_positions', anchor_positions)
        tag_ids = _ids('tag_ids', tag_ids, len(tags), 'tag_positions')
        anchor_ids = _ids('anchor_ids', anchor_ids, len(anchors), 'anchor_positions')
        clash = set(tag_ids) & set(anchor_ids)
        if clash:
            raise LayoutError(f'tag_ids/anchor_ids: {sorted(clash)} used for both a tag and an '
                              'anchor; give every radio its own id')
        if len(tags) < 1 or len(anchors) < 1:
            raise LayoutError('tag_positions/anchor_positions: need at least one tag and one '
                              'anchor')
        tags.setflags(write=False)
        anchors.setflags(write=False)
        object.__setattr__(self, 'tag_ids', tag_ids)
        object.__setattr__(self, 'tags', tags)
        object.__setattr__(self, 'anchor_ids', anchor_ids)
        object.__setattr__(self, 'anchors', anchors)
        object.__setattr__(self, 'flat_tolerance', float(flat_tolerance))
        object.__setattr__(self, '_index', {
            'tag': {k: i for i, k in enumerate(tag_ids)},
            'anchor': {k: j for j, k in enumerate(anchor_ids)},
        })

    def __eq__(self, other) -> bool:
        """Return True for the same ids, the same positions (exactly) and the same tolerance."""
        if not isinstance(other, Layout):
            return NotImplemented
        return (self.tag_ids == other.tag_ids and self.anchor_ids == other.anchor_ids
                and np.array_equal(self.tags, other.tags)
                and np.array_equal(self.anchors, other.anchors)
                and self.flat_tolerance == other.flat_tolerance)

    def __hash__(self) -> int:
        """Return a hash consistent with __eq__ (the arrays are read-only, so it is stable)."""
        # + 0.0 maps -0.0 to 0.0: they are equal, so their bytes must hash alike.
        return hash((self.tag_ids, self.anchor_ids, (self.tags + 0.0).tobytes(),
                     (self.anchors + 0.0).tobytes(), self.flat_tolerance))

    @classmethod
    def from_flat(cls, tag_ids, tag_positions, anchor_ids, anchor_positions, **kw) -> 'Layout':
        """Build from the flat parameter arrays of doc/design.md ([x0, y0, z0, x1, ...])."""
        return cls(tag_ids, _flat('tag_positions', tag_positions), anchor_ids,
                   _flat('anchor_positions', anchor_positions), **kw)

    @classmethod
    def regular(cls, anchor_edge: float, tag_edge: float) -> 'Layout':
        """Return the paper's layout: regular anchor tetrahedron and regular tag triangle."""
        return cls(['t0', 't1', 't2'], geometry.regular_triangle(tag_edge),
                   ['a0', 'a1', 'a2', 'a3'], geometry.regular_tetrahedron(anchor_edge))

    def to_parameters(self) -> dict:
        """Return the layout as the flat ROS parameter dictionary of doc/design.md."""
        return {
            'tag_ids': list(self.tag_ids),
            'tag_positions': [float(v) for v in self.tags.ravel()],
            'anchor_ids': list(self.anchor_ids),
            'anchor_positions': [float(v) for v in self.anchors.ravel()],
        }

    @property
    def m(self) -> int:
        """Return the number of tags."""
        return len(self.tag_ids)

    @property
    def n(self) -> int:
        """Return the number of anchors."""
        return len(self.anchor_ids)

    def tag_index(self, tag_id: str) -> int:
        """Return the row of a tag id, or -1 if the id is unknown."""
        return self._index['tag'].get(tag_id, -1)

    def anchor_index(self, anchor_id: str) -> int:
        """Return the column of an anchor id, or -1 if the id is unknown."""
        return self._index['anchor'].get(anchor_id, -1)

    # --- geometry of the layout (paper section III) -------------------------------------
    def anchor_shortest_altitude(self) -> float:
        """Return z_a, the shortest altitude of the (best) anchor tetrahedron (Remark 1)."""
        return geometry.shortest_altitude(self.anchors, 4)

    def tag_shortest_altitude(self) -> float:
        """Return h_1, the shortest altitude of the (best) tag triangle (Remark 3)."""
        return geometry.shortest_altitude(self.tags, 3)

    def anchors_coplanar(self, tol: Optional[float] = None) -> bool:
        """Return True if all anchors lie within tol metres of one plane (mirror ambiguity)."""
        tol = self.flat_tolerance if tol is None else tol
        return self.n < 4 or geometry.planar_thickness(self.anchors)[0] <= tol

    def tags_coplanar(self, tol: Optional[float] = None) -> bool:
        """Return True if all tags lie within tol metres of one plane (always so for 3 tags)."""
        tol = self.flat_tolerance if tol is None else tol
        return self.m < 4 or geometry.planar_thickness(self.tags)[0] <= tol

    def anchors_collinear(self, tol: Optional[float] = None) -> bool:
        """Return True if all anchors lie within tol metres of one line."""
        tol = self.flat_tolerance if tol is None else tol
        return self.n < 3 or geometry.linear_thickness(self.anchors) <= tol

    def tags_collinear(self, tol: Optional[float] = None) -> bool:
        """Return True if all tags lie within tol metres of one line."""
        tol = self.flat_tolerance if tol is None else tol
        return self.m < 3 or geometry.linear_thickness(self.tags) <= tol

    def _once(self, key: str, make):
        """Return the value cached under key, made by make() on its first use."""
        cache = self._index
        if key not in cache:
            cache[key] = make()
        return cache[key]

    def kernel_arrays(self):
        """
        Return (tags, anchors, anchor centroid) as writable copies for the compiled kernels.

        The layout's own arrays are read-only (the layout is immutable); numba types those
        differently. Made once per layout; the kernels only read them.
        """
        return self._once('kernel', lambda: (self.tags.copy(), self.anchors.copy(),
                                             self.anchors.mean(0)))

    def checked_tags_coplanar(self) -> bool:
        """Return tags_coplanar() with the default tolerance, computed once per layout."""
        return self._once('tags_coplanar', self.tags_coplanar)

    def tag_plane(self):
        """Return (normal, point) of the tags' best-fit plane (computed once per layout)."""
        return self._once('tag_plane', lambda: _plane(self.tags))

    def anchor_plane(self):
        """Return (normal, point) of the anchors' best-fit plane (computed once per layout)."""
        return self._once('anchor_plane', lambda: _plane(self.anchors))

    def checked(self, dof: int = 6) -> list:
        """Return check(dof), computed once per layout (the layout is immutable)."""
        cache = self._index.setdefault('checked', {})
        if dof not in cache:
            cache[dof] = self.check(dof)
        return cache[dof]

    def checked_coplanar(self) -> bool:
        """Return anchors_coplanar() with the default tolerance, computed once per layout."""
        return self._once('coplanar', self.anchors_coplanar)

    def check(self, dof: int = 6) -> list:
        """
        Raise LayoutError if the layout cannot give a `dof` pose; return warnings otherwise.

        6-DOF needs 3 non-collinear tags (section III.C) and anchors that span 3-D or at least
        a plane (section III.A: coplanar anchors leave a mirror ambiguity, which is legal but
        warned about). 4-DOF (x, y, z, yaw) needs 2 tags.
        """
        if dof not in (4, 6):
            raise LayoutError(f'dof: must be 4 or 6, got {dof!r}')
        warnings = []
        if dof == 6:
            if self.m < 3:
                raise LayoutError(f'tag_ids: 6-DOF needs at least 3 tags, got {self.m}; add '
                                  'tags or use the 4-DOF mode (x, y, z, yaw)')
            if self.tags_collinear():
                raise LayoutError('tag_positions: the tags are collinear, so rotation about '
                                  'their line is unobservable; move one tag off the line')
        elif self.m < 2:
            raise LayoutError(f'tag_ids: 4-DOF needs at least 2 tags, got {self.m}')
        if self.n < 3 or self.anchors_collinear():
            raise LayoutError('anchor_positions: need at least 3 non-collinear anchors (4 '
                              'non-coplanar for an unambiguous pose); spread the anchors out')
        if self.anchors_coplanar():
            warnings.append('anchor_positions: the anchors are coplanar, so every pose has a '
                            'mirror twin about their plane with identical ranges (paper III.A); '
                            'raise one anchor, or resolve it with a prior or half-space choice')
        if dof == 4 and self.m == 2:
            d = self.tags[1] - self.tags[0]
            if np.linalg.norm(d[:2]) <= self.flat_tolerance:
                raise LayoutError('tag_positions: with 2 tags the tag line must not be vertical '
                                  'in 4-DOF mode (yaw about it is unobservable); offset a tag '
                                  'horizontally')
        return warnings


def _plane(points: np.ndarray) -> tuple:
    """Return (normal, point) of the best-fit plane of points, as read-only arrays."""
    _, normal, centroid = geometry.planar_thickness(points)
    normal.flags.writeable = centroid.flags.writeable = False
    return normal, centroid


def _positions(name: str, value) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise LayoutError(f'{name}: must be numbers in metres, got {value!r}') from None
    if arr.ndim == 1 and arr.size % 3 == 0:
        arr = arr.reshape(-1, 3)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise LayoutError(f'{name}: must have shape (k, 3) or be a flat list whose length is a '
                          f'multiple of 3, got shape {np.shape(arr)}')
    if not np.all(np.isfinite(arr)):
        raise LayoutError(f'{name}: contains NaN or infinite values; give finite metres')
    return arr


def _flat(name: str, value) -> np.ndarray:
    arr = np.asarray(value, dtype=float).ravel() if _is_numeric(value) else None
    if arr is None:
        raise LayoutError(f'{name}: must be a flat list of numbers [x0, y0, z0, x1, ...]')
    if arr.size % 3:
        raise LayoutError(f'{name}: length {arr.size} is not a multiple of 3; give x, y, z per '
                          'radio')
    return arr.reshape(-1, 3)


def _is_numeric(value) -> bool:
    try:
        np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return False
    return True


def _ids(name: str, ids, count: int, pos_name: str) -> tuple:
    if isinstance(ids, str):
        raise LayoutError(f'{name}: must be a list of ids, got the string {ids!r}')
    ids = tuple(str(i) for i in ids)
    if len(ids) != count:
        raise LayoutError(f'{name}: {len(ids)} ids but {pos_name} has {count} positions; give '
                          'one id per x, y, z triple')
    for i in ids:
        if not i or ':' in i or i.strip() != i:
            raise LayoutError(f'{name}: id {i!r} is empty, has spaces at its ends or contains '
                              "':' (the frame_id separator); use plain names like t0")
    seen = set()
    dups = sorted({i for i in ids if i in seen or seen.add(i)})
    if dups:
        raise LayoutError(f'{name}: duplicate ids {dups}; every radio needs its own id')
    return ids
