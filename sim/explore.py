"""An exploring expert for the goal tasks: it searches the apartment the way a person who does not know where the
goal is would, instead of driving the shortest path to a goal it has not seen.

It knows the floor plan (rooms, their types, doorways) but not where any object is. It looks around where it starts,
then picks the next room to search by how likely the goal category is there (the catalogue's room-furniture
priors: a toilet is likely in a bathroom) against how far that room is, walks to the room's middle and looks around,
and rules the room out when the goal did not show up. Rooms on the way are passed through, so it revisits rooms
whenever the floor plan makes it. The caller renders every pose and tells it nothing but whether the goal is in view;
once it is, the caller switches to the shortest path. Deterministic: the only randomness is the turning direction,
drawn from the generator the caller gives.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sim.catalog import ROOM_FURNITURE
from sim.geometry import wrap
from sim.layout import Layout, Room
from sim.planning import Field, NavGrid, drive_poses
from sim.records import Pose

UNLIKELY_PRIOR = 0.05  # the chance given to a category in a room type whose furniture list lacks it
DISTANCE_SCALE = 6.0  # metres of walking that halve a room's appeal
CHECK_NEAREST_CHANCE = 0.35  # per leg: search the nearest unsearched room rather than the likeliest
ROOM_MARGIN = 0.4  # a room's look-around point keeps this far from its walls


def category_prior(category: str, room_type: str) -> float:
    """How likely a room of `room_type` holds a `category`, from the layout generator's own furniture lists."""
    for name, chance, _count in ROOM_FURNITURE.get(room_type, ()):
        if name == category:
            return chance
    return UNLIKELY_PRIOR


@dataclass(frozen=True)
class SearchFacts:
    """What the explorer knew when it chose its current leg (recorded with every step of that leg)."""

    rooms_searched: tuple[str, ...] = ()  # rooms it has looked around in, in order
    rooms_ruled_out: tuple[str, ...] = ()  # searched rooms where the goal did not show up
    next_room: str = ""  # the room this leg heads for ("" once the goal is seen)
    reason: str = ""  # why: "start" (look around first), "prior", "nearest", "goal_seen", "exhausted"


class SearchMap:
    """What a search knows of an apartment before it starts, the same for every exploring episode of the scene and so
    made once: each room's look-around point (the free reachable cell nearest its middle, `ROOM_MARGIN` from its
    walls) and, on first use, the expert field down to it (a Dijkstra over the whole grid, about 3 ms)."""

    def __init__(self, layout: Layout, grid: NavGrid, reachable: np.ndarray) -> None:
        self.layout, self.grid = layout, grid
        self.points: dict[str, tuple[float, float]] = {}
        self._fields: dict[str, Field] = {}
        xy = grid.points(np.argwhere(grid.free & reachable))
        for room in layout.rooms:
            rect = room.rect
            inside = ((xy[:, 0] >= rect.x0 + ROOM_MARGIN) & (xy[:, 0] <= rect.x1 - ROOM_MARGIN)
                      & (xy[:, 1] >= rect.y0 + ROOM_MARGIN) & (xy[:, 1] <= rect.y1 - ROOM_MARGIN))
            if inside.any():
                cx, cy = rect.center
                pts = xy[inside]
                k = int(np.argmin(np.hypot(pts[:, 0] - cx, pts[:, 1] - cy)))
                self.points[room.room_id] = (float(pts[k, 0]), float(pts[k, 1]))

    def field_to(self, room_id: str) -> Field:
        """The expert field down to the room's look-around point: its tree walks any cell's path there."""
        if room_id not in self._fields:
            point = self.points[room_id]
            self._fields[room_id] = self.grid.field(np.array([self.grid.cell(*point)]), expert=True)
        return self._fields[room_id]


@dataclass
class Explorer:
    """Legs of a search, one at a time: `next_leg` from the robot's pose, while the goal has not been seen."""

    search_map: SearchMap
    category: str
    spacing: float
    turn_step: float
    look_turns: int  # turn steps of one look-around (a full turn less the field of view)
    rng: np.random.Generator
    searched: list[str] = field(default_factory=list)
    facts: SearchFacts = field(default_factory=SearchFacts)

    def _look_around(self, poses: list[Pose]) -> None:
        sign = 1.0 if self.rng.random() < 0.5 else -1.0
        x, y, yaw = poses[-1].as_tuple()
        for k in range(1, self.look_turns + 1):
            poses.append(Pose(x, y, float(wrap(yaw + sign * k * self.turn_step))))

    def _room_of(self, pose: Pose) -> Room | None:
        return self.search_map.layout.room_at(pose.x, pose.y)

    def next_leg(self, pose: Pose) -> list[Pose]:
        """Poses after `pose` for the next leg of the search; empty when every room has been searched."""
        poses = [pose]
        if not self.searched:  # first look around where it stands
            room = self._room_of(pose)
            if room is not None:
                self.searched.append(room.room_id)
            self.facts = SearchFacts(tuple(self.searched), (), room.room_id if room else "", "start")
            self._look_around(poses)
            return poses[1:]
        ruled_out = tuple(self.searched)
        grid, points = self.search_map.grid, self.search_map.points
        fld = grid.field(np.array([grid.cell(pose.x, pose.y)]), expert=True)
        options = []
        for room in self.search_map.layout.rooms:
            point = points.get(room.room_id)
            if room.room_id in self.searched or point is None:
                continue
            distance = grid.distance(fld, *point)
            if math.isfinite(distance):
                appeal = category_prior(self.category, room.room_type) / (1.0 + distance / DISTANCE_SCALE)
                options.append((-appeal, distance, room.room_id, point))
        if not options:
            self.facts = SearchFacts(tuple(self.searched), ruled_out, "", "exhausted")
            return []
        options.sort()
        nearest = min(options, key=lambda o: (o[1], o[2]))
        # a person searching does not always trust the priors: sometimes the nearest room is simply checked first,
        # which is how searches double back through rooms already seen
        chosen = nearest if self.rng.random() < CHECK_NEAREST_CHANCE else options[0]
        room_id, point = chosen[2], chosen[3]
        self.searched.append(room_id)
        self.facts = SearchFacts(tuple(self.searched[:-1]), ruled_out, room_id,
                                 "nearest" if room_id == nearest[2] else "prior")
        # down the field of the room's point from here: the path from here to the point
        raw = grid.path(self.search_map.field_to(room_id), pose.x, pose.y)
        poses = drive_poses(grid, pose, raw, self.spacing, self.turn_step)
        self._look_around(poses)
        return poses[1:]
