"""Episode specifications for the four tasks: goals, starts, people and instructions, drawn from a seed."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from sim.catalog import (
    CATEGORY_NAMES,
    CATEGORY_SYNONYMS,
    CLOTHING,
    GARMENTS,
    OBJECTNAV_CATEGORIES,
    ROOM_NAMES,
    SKIN_TONES,
)
from sim.layout import Instance, Layout
from sim.mjcf import PERSON_SLOTS
from sim.planning import Field, NavGrid, Waypoints, arc_lengths, resample
from sim.records import TASK_SPLITS, TASKS, GoalSpec, Pose

OVON_SEEN = ("chair", "bed", "sofa", "toilet", "tv_monitor", "plant", "table", "refrigerator", "sink", "bookshelf")
OVON_UNSEEN = ("lamp", "washing_machine", "microwave", "trash_bin")
MIN_START_DISTANCE = 1.5  # metres; habitat's OVON uses 1-30 m
MAX_START_DISTANCE = 30.0
EXPERTS = ("shortest", "explore")
# share of the frame an object's (or person's) visible pixels must cover to be named as visible or to count as the
# goal in view: 1 % is about 160 px at 128x128, so a sliver at the frame's edge is not "the sofa"
VISIBLE_FRACTION = 0.01
FOLLOW_GAP = 2.0  # the tracking expert keeps this far behind the target, along its path
ARRIVAL_PAUSE_S = 2.0  # the target stands this long at the end of its route
WALK_WAYPOINTS = 64  # reachable cells per apartment that people's walks head for (about ten a room)


class EpisodeUnavailable(ValueError):
    """This scene cannot host the requested episode (e.g. no instance of any eligible category)."""


@dataclass
class PersonSpec:
    slot: int
    shirt: str
    pants: str
    skin: tuple[float, float, float]
    garment: str
    path: np.ndarray  # (T, 4) world x, y, yaw and arc length along the route, at each step time
    role: str  # "target" | "distractor" | "bystander"


@dataclass
class EpisodeSpec:
    episode_id: str
    task: str
    task_split: str
    instruction: str
    goal: GoalSpec
    start: Pose
    people: list[PersonSpec] = field(default_factory=list)
    follow_route: np.ndarray | None = None  # tracking: (N, 2) route from the robot's start through the target's
    follow_offset: float = 0.0  # tracking: arc length of the target's start along follow_route
    expert: str = "shortest"  # goal tasks: "shortest" (knows where the goal is) or "explore" (searches for it)


OBJECT_TEMPLATES = (
    "Find a {name}.", "Go to the {name}.", "Search for a {name} and stop next to it.",
    "Where is the {name}? Navigate to it.", "Please walk over to a {name}.", "Look for a {name} in this home.",
    "Navigate to the nearest {name}.", "I need you to find a {name}.",
)
INSTANCE_TEMPLATES = (
    "Find {desc}.", "Go to {desc}.", "Navigate to {desc} and stop there.", "Walk over to {desc}.",
    "Search the home for {desc}.",
)
IMAGE_TEMPLATES = (
    "Go to the place shown in the image.", "Find the object in the picture and stop in front of it.",
    "Navigate to where this photo was taken.", "Reach the view shown in the goal image.",
)
TRACK_TEMPLATES = (
    "Follow the person in the {colour} {garment}.", "Keep following the {colour}-{garment} person.",
    "Track the person wearing a {colour} {garment}.", "Stay behind the one in the {colour} {garment}.",
)
# dt: the look-alikes wear the same top, so the instruction names what tells the target apart, its trousers
DT_TEMPLATES = (
    "Follow the person in the {colour} {garment} and {pants} trousers.",
    "Keep following the one in the {colour} {garment} with {pants} trousers, not the look-alikes.",
    "Track the person wearing a {colour} {garment} and {pants} trousers.",
    "Stay behind the person in {pants} trousers and a {colour} {garment}.",
)
AMBIGUOUS_TEMPLATES = (
    "Follow the person in front of you.", "Follow that person.", "Keep up with the person ahead.",
    "Track the person you see first.",
)


def _pick(rng: np.random.Generator, options):
    return options[int(rng.integers(len(options)))]


def goal_instances(layout: Layout, grid: NavGrid, reachable: np.ndarray) -> dict[str, np.ndarray]:
    """View points of every instance that has at least one reachable view point."""
    out = {}
    for inst in layout.instances:
        vp = grid.view_points(inst.instance_id, reachable)
        if len(vp):
            out[inst.instance_id] = vp
    return out


def describe_instance(layout: Layout, inst: Instance) -> str | None:
    """A fine-grained phrase that singles the instance out ("the red chair next to the bed"), or None."""
    same = [o for o in layout.instances if o.category == inst.category and o.instance_id != inst.instance_id]
    name = CATEGORY_NAMES[inst.category]
    others = [o for o in layout.instances if o.category != inst.category]
    near = min(others, key=lambda o: math.hypot(o.x - inst.x, o.y - inst.y), default=None)
    room = layout.room(inst.room_id)
    candidates = []
    if near is not None and math.hypot(near.x - inst.x, near.y - inst.y) < 2.0:
        candidates.append((f"the {inst.color} {name} next to the {CATEGORY_NAMES[near.category]}",
                           lambda o, n=near: o.color == inst.color and math.hypot(n.x - o.x, n.y - o.y) < 2.0))
    candidates.append((f"the {inst.color} {name} in the {ROOM_NAMES[room.room_type]}",
                       lambda o: o.color == inst.color and layout.room(o.room_id).room_type == room.room_type))
    if inst.size_word:
        candidates.append((f"the {inst.size_word} {inst.color} {name}",
                           lambda o: o.color == inst.color and o.size_word == inst.size_word))
    for text, matches in candidates:
        if not any(matches(o) for o in same):
            return text
    return None


def sample_start(rng: np.random.Generator, grid: NavGrid, reachable: np.ndarray, goal_field) -> Pose:
    """A reachable start between MIN and MAX_START_DISTANCE geodesic metres from the goal."""
    d = goal_field.distance
    ok = reachable & np.isfinite(d) & (d >= MIN_START_DISTANCE) & (d <= MAX_START_DISTANCE)
    cells = np.argwhere(ok)
    if len(cells) == 0:
        raise EpisodeUnavailable("no start cell at a valid distance from the goal")
    # favour far starts so episodes cross rooms, as habitat's episodes mostly do
    weights = d[ok] / d[ok].sum()
    r, c = cells[int(rng.choice(len(cells), p=weights))]
    x, y = grid.point(int(r), int(c))
    return Pose(round(x, 4), round(y, 4), round(float(rng.uniform(-math.pi, math.pi)), 4))


def _heading(points: np.ndarray, from_end: bool, span: float = 1.0) -> np.ndarray:
    """Unit direction of the first (or last) `span` metres of a polyline."""
    pts = points[::-1] if from_end else points
    d = np.linalg.norm(pts - pts[0], axis=1)
    k = int(np.searchsorted(d, span)) if d[-1] >= span else len(pts) - 1
    v = pts[k] - pts[0]
    v = -v if from_end else v
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-9 else v


def _walk_path(rng: np.random.Generator, grid: NavGrid, waypoints: Waypoints, start: tuple[float, float],
               legs: int) -> np.ndarray:
    """A person's route from `start` through `legs` random waypoints along shortest paths, smoothed. A new leg
    may not double back on the last one: people who turn around walk into whoever follows them. Each leg walks
    the cached field of the waypoint it heads for, so a route costs no Dijkstra of its own. A waypoint turned down
    stays turned down until the route grows (the same route gives the same verdict), so a redrawn one costs nothing:
    from a dead end most legs double back, and about half the draws were repeats."""
    route = np.asarray(start, dtype=float)[None, :]
    arriving: np.ndarray | None = None  # the heading the route arrives at its end with
    turned_down: set[int] = set()  # waypoints that cannot extend the route as it stands
    for _ in range(legs):
        here = route[-1]
        for _attempt in range(20):
            k = int(rng.integers(len(waypoints)))
            if k in turned_down:
                continue
            turned_down.add(k)
            goal = waypoints.point(k)
            if math.hypot(goal[0] - here[0], goal[1] - here[1]) < 3.0:
                continue
            leg = waypoints.leg(k, float(here[0]), float(here[1]))
            if len(leg) < 2:
                continue
            if len(route) > 1 and arriving is None:
                arriving = _heading(route, True)
            if len(route) == 1 or float(arriving @ _heading(leg, False)) > -0.2:
                route = np.concatenate([route, leg[1:]])
                arriving = None
                turned_down.clear()
                break
    return route


def _timed(rng: np.random.Generator, route: np.ndarray, dt: float, steps: int | None = None,
           speed: tuple[float, float] = (0.35, 0.9)) -> np.ndarray:
    """Positions along `route` every dt seconds at a speed that changes at random every couple of seconds.

    The arc positions come first, one random draw at a time; the points and headings along the route are then
    looked up for all of them at once (np.interp gives each the value it gives it alone)."""
    fine = resample(route, 0.02)
    s = arc_lengths(fine)
    end = s[-1]
    arcs, pos, v = [], 0.0, float(rng.uniform(*speed))
    while True:
        if rng.random() < dt / 2.0:
            v = float(rng.uniform(*speed))
        arcs.append(pos)
        if (steps is None and pos >= end) or (steps is not None and len(arcs) >= steps):
            break
        pos = min(pos + v * dt, end)
    at = np.array(arcs, dtype=float)
    ahead = np.minimum(at + 0.3, end)
    x, y = np.interp(at, s, fine[:, 0]), np.interp(at, s, fine[:, 1])
    hx, hy = np.interp(ahead, s, fine[:, 0]) - x, np.interp(ahead, s, fine[:, 1]) - y
    yaws, yaw = [], 0.0
    for dx, dy in zip(hx.tolist(), hy.tolist(), strict=True):  # standing still keeps the last heading
        if math.hypot(dx, dy) > 1e-6:
            yaw = math.atan2(dy, dx)
        yaws.append(yaw)
    return np.stack([x, y, np.array(yaws), at], axis=1)


def _loop_walk(rng, grid, reachable, waypoints: Waypoints, steps: int, dt: float) -> np.ndarray:
    cells = np.argwhere(reachable)
    r, c = cells[int(rng.integers(len(cells)))]
    route = _walk_path(rng, grid, waypoints, grid.point(int(r), int(c)), legs=4)
    return _timed(rng, route, dt, steps=steps)


def make_spec(task: str, task_split: str, episode_id: str, rng: np.random.Generator, layout: Layout,
              grid: NavGrid, reachable: np.ndarray, views: dict[str, np.ndarray], dt: float,
              goal_field: Callable[[tuple[str, ...]], Field], waypoints: Waypoints,
              max_track_steps: int = 300) -> EpisodeSpec:
    """The spec of one episode. `goal_field` gives the geodesic field of a goal's view points (a cache: the
    expert and the metrics need the same field later); people walk between the scene's `waypoints`."""
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r} (choose from {', '.join(TASKS)})")
    if task_split not in TASK_SPLITS[task]:
        raise ValueError(f"unknown split {task_split!r} for task {task} (choose from {TASK_SPLITS[task]})")
    by_cat: dict[str, list[str]] = {}
    for iid in views:
        by_cat.setdefault(layout.instance(iid).category, []).append(iid)
    if task == "track":
        return _track_spec(task_split, episode_id, rng, grid, reachable, waypoints, dt, max_track_steps)
    if task == "imagenav":
        iid = _pick(rng, sorted(views))
        goal = GoalSpec("instance", layout.instance(iid).category, (iid,), "the place in the goal image")
        instruction = _pick(rng, IMAGE_TEMPLATES)
        ids = (iid,)
    else:
        allowed = OBJECTNAV_CATEGORIES if task == "objectnav" else (
            OVON_UNSEEN if task_split == "unseen" else OVON_SEEN)
        cats = sorted(c for c in by_cat if c in allowed)
        if not cats:
            raise EpisodeUnavailable(f"scene has no reachable {task} goal category")
        category = _pick(rng, cats)
        desc = None
        if task == "ovon" and task_split != "synonym" and rng.random() < 0.5:
            iid = _pick(rng, sorted(by_cat[category]))
            desc = describe_instance(layout, layout.instance(iid))
        if desc is not None:
            ids = (iid,)
            goal = GoalSpec("instance", category, ids, desc)
            instruction = _pick(rng, INSTANCE_TEMPLATES).format(desc=desc)
        else:
            ids = tuple(sorted(by_cat[category]))
            name = _pick(rng, CATEGORY_SYNONYMS[category]) if task_split == "synonym" else CATEGORY_NAMES[category]
            goal = GoalSpec("category", category, ids, name)
            instruction = _pick(rng, OBJECT_TEMPLATES).format(name=name)
    start = sample_start(rng, grid, reachable, goal_field(ids))
    return EpisodeSpec(episode_id, task, task_split, instruction, goal, start)


def _track_spec(task_split, episode_id, rng, grid, reachable, waypoints, dt, max_steps) -> EpisodeSpec:
    cells = np.argwhere(reachable)
    for _attempt in range(10):
        r, c = cells[int(rng.integers(len(cells)))]
        route = _walk_path(rng, grid, waypoints, grid.point(int(r), int(c)), legs=int(rng.integers(2, 4)))
        length = float(np.linalg.norm(np.diff(route, axis=0), axis=1).sum())
        if length > FOLLOW_GAP + 6.0:
            break
    else:
        raise EpisodeUnavailable("no long enough walking route for a target")
    # the robot starts on the route; the target starts FOLLOW_GAP metres ahead of it
    fine = resample(route, 0.02)
    s = arc_lengths(fine)
    k = int(np.searchsorted(s, FOLLOW_GAP))
    robot_xy, target_route = fine[0], fine[k:]
    walk = _timed(rng, target_route, dt)
    # at the end of the route the target stands still for a moment, as people do when they arrive
    target_path = np.concatenate([walk, np.repeat(walk[-1:], int(round(ARRIVAL_PAUSE_S / dt)), axis=0)])[:max_steps]
    start_yaw = math.atan2(target_route[0, 1] - robot_xy[1], target_route[0, 0] - robot_xy[0])
    start = Pose(round(float(robot_xy[0]), 4), round(float(robot_xy[1]), 4), round(start_yaw, 4))
    steps = len(target_path)
    shirt = str(_pick(rng, CLOTHING))
    garment = str(_pick(rng, GARMENTS))
    pants_choices = [c for c in ("black", "blue", "gray", "brown", "white") if c != shirt]
    target = PersonSpec(0, shirt, str(_pick(rng, pants_choices)), SKIN_TONES[int(rng.integers(4))], garment,
                        target_path, "target")
    people = [target]
    n_others = {"stt": int(rng.integers(0, 2)), "dt": int(rng.integers(1, PERSON_SLOTS)),
                "at": int(rng.integers(1, 3))}[task_split]
    for slot in range(1, n_others + 1):
        if task_split == "dt":  # look-alikes: same shirt colour, other trousers
            other_shirt, role = shirt, "distractor"
            other_pants = str(_pick(rng, [c for c in pants_choices if c != target.pants] or pants_choices))
        else:
            other_shirt, role = str(_pick(rng, [c for c in CLOTHING if c != shirt])), "bystander"
            other_pants = str(_pick(rng, pants_choices))
        walk = _loop_walk(rng, grid, reachable, waypoints, steps, dt)
        people.append(PersonSpec(slot, other_shirt, other_pants, SKIN_TONES[int(rng.integers(4))],
                                 str(_pick(rng, GARMENTS)), walk, role))
    description = f"the person in the {shirt} {garment}"
    if task_split == "at":
        instruction = _pick(rng, AMBIGUOUS_TEMPLATES)
    elif task_split == "dt":
        instruction = _pick(rng, DT_TEMPLATES).format(colour=shirt, garment=garment, pants=target.pants)
        description += f" and {target.pants} trousers"
    else:
        instruction = _pick(rng, TRACK_TEMPLATES).format(colour=shirt, garment=garment)
    goal = GoalSpec("person", "person", ("person_0",), description)
    return EpisodeSpec(episode_id, "track", task_split, instruction, goal, start, people,
                       follow_route=fine, follow_offset=float(s[k]))
