"""
Many tracked robots against one host: their layouts, topics and range routing (pure).

One estimator tracks N robots that share the host's anchors. Each robot has its own tags (ids
and positions in its own frame) and its own tracked_frame; the ranges of all of them arrive on
one topic, told apart by the tag id in `frame_id = "<tag>:<anchor>"`, so a tag id must belong
to exactly one robot.

Parameter layout (one YAML file, read by every node through `/**`):

    /**:
      ros__parameters:
        anchor_ids: [a0, a1, a2, a3]
        anchor_positions: [...]              # metres in FG, shared by every robot
        robots: [robot1, robot2]             # empty (the default): the single-robot layout
        robot1:
          tag_ids: [r1t0, r1t1, r1t2]
          tag_positions: [...]               # metres in robot1's own frame
          tracked_frame: robot1              # optional, defaults to the robot's name
        robot2:
          ...

Each robot's topics are the single-robot names under its name: `robot1/uwb/pose`,
`robot1/uwb/ground_truth`, `robot1/uwb/prior`, `robot1/tracked/imu`.
"""

from dataclasses import dataclass
import re
from typing import Optional, Sequence

from uwb_relpose.core.layout import Layout, LayoutError

ROBOT_NAME = re.compile(r'^[A-Za-z][A-Za-z0-9_]*$')
ROBOT_KEYS = ('tag_ids', 'tag_positions', 'tracked_frame')


@dataclass(frozen=True)
class Robot:
    """One tracked robot: its name ('' for the single-robot layout), layout and frame."""

    name: str
    layout: Layout
    tracked_frame: str

    def topic(self, relative: str) -> str:
        """Return a per-robot topic name: `<name>/<relative>`, or `relative` when unnamed."""
        return f'{self.name}/{relative}' if self.name else relative

    def label(self) -> str:
        """Return the name used in logs and diagnostics."""
        return self.name or self.tracked_frame


class Fleet:
    """The robots of one estimator, with the tag id -> robot routing of uwb/ranges."""

    def __init__(self, robots: Sequence[Robot]):
        if not robots:
            raise LayoutError('robots: need at least one robot')
        names = [r.name for r in robots]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise LayoutError(f'robots: {dup} listed twice; give every robot one entry')
        frames = [r.tracked_frame for r in robots]
        dup = sorted({f for f in frames if frames.count(f) > 1})
        if dup:
            raise LayoutError(f'tracked_frame: {dup} used by more than one robot; give each '
                              'robot its own frame')
        owner = {}
        for k, robot in enumerate(robots):
            for tag in robot.layout.tag_ids:
                if tag in owner:
                    raise LayoutError(
                        f'{robot.name}.tag_ids: tag {tag!r} also belongs to robot '
                        f'{robots[owner[tag]].name!r}; ranges are routed by tag id, so give '
                        'every tag a unique id')
                owner[tag] = k
        self.robots = tuple(robots)
        self._owner = owner

    def __len__(self) -> int:
        """Return the number of robots."""
        return len(self.robots)

    @property
    def single(self) -> bool:
        """Return True for the single-robot layout (one unnamed robot, unprefixed topics)."""
        return len(self.robots) == 1 and not self.robots[0].name

    def route(self, frame_id: str) -> tuple:
        """
        Return (robot index, None), or (None, reason) for a range no robot can take.

        Only the tag decides; the anchor and the value are checked by that robot's buffer.
        """
        parts = frame_id.split(':') if isinstance(frame_id, str) else []
        if len(parts) != 2 or not parts[0] or not parts[1]:
            return None, 'malformed_frame_id'
        k = self._owner.get(parts[0])
        if k is None:
            return None, 'unknown_tag'
        return k, None

    def tag_list(self, limit: int = 12) -> str:
        """Return the known tag ids, for an error message (shortened past `limit`)."""
        tags = list(self._owner)
        more = f', ... ({len(tags)} in all)' if len(tags) > limit else ''
        return ', '.join(tags[:limit]) + more


def robot_from_parameters(name: str, values: dict, anchor_ids, anchor_positions) -> Robot:
    """Build one named robot from its `<name>.*` parameters and the shared anchors."""
    prefix = f'{name}.' if name else ''
    for key in ('tag_ids', 'tag_positions'):
        if values.get(key) is None:
            raise LayoutError(f'{prefix}{key}: not set; every robot in `robots` needs its '
                              f'own {name}: {{tag_ids: [...], tag_positions: [...]}} section')
    try:
        layout = Layout.from_flat(list(values['tag_ids']), list(values['tag_positions']),
                                  list(anchor_ids), list(anchor_positions))
    except LayoutError as exc:
        text = str(exc)
        raise LayoutError(prefix + text if text.startswith('tag_') else text) from None
    frame = values.get('tracked_frame') or name or 'tracked'
    return Robot(name, layout, frame)


def check_robot_names(names: Sequence[str]) -> Optional[str]:
    """Return None if every robot name can be a topic namespace, else the first bad name."""
    for n in names:
        if not isinstance(n, str) or not ROBOT_NAME.match(n):
            return n
    return None


def fleet_from_parameters(params: dict) -> Fleet:
    """
    Build the fleet from a flat or nested params dict (a YAML file's ros__parameters).

    Accepts both `robot1.tag_ids` keys (what rclpy reports) and nested `robot1: {tag_ids}`
    maps (what yaml.safe_load gives), so offline tools read the same file as the nodes.
    """
    names = list(params.get('robots') or [])
    for key in ('anchor_ids', 'anchor_positions'):
        if params.get(key) is None:
            raise LayoutError(f'{key}: not set; pass the layout file, e.g. --params-file '
                              'config/layout.yaml')
    if not names:
        robot = robot_from_parameters('', params, params['anchor_ids'],
                                      params['anchor_positions'])
        return Fleet([robot])
    bad = check_robot_names(names)
    if bad is not None:
        raise LayoutError(f'robots: {bad!r} is not a valid name (letters, digits, _; starts '
                          'with a letter): it becomes the topic namespace')
    for key in ('tag_ids', 'tag_positions'):
        if params.get(key) is not None:
            raise LayoutError(f'{key}: set at the top level together with `robots`; move it '
                              'under each robot (robot1: {tag_ids: ...})')
    robots = []
    for name in names:
        nested = params.get(name) if isinstance(params.get(name), dict) else {}
        values = {k: params.get(f'{name}.{k}', nested.get(k)) for k in ROBOT_KEYS}
        robots.append(robot_from_parameters(name, values, params['anchor_ids'],
                                            params['anchor_positions']))
    return Fleet(robots)
