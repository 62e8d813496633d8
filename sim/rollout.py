"""Expert rollouts: shortest-path experts for goal tasks, a path-following expert for tracking.

`rollout_episodes` is what the dataset builder calls; `Scene` is shared with the closed-loop evaluator.
"""

from __future__ import annotations

import atexit
import functools
import math
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from sim.config import RolloutConfig as RolloutConfig  # re-exported: where rollouts are, callers look
from sim.explore import Explorer, SearchFacts, SearchMap
from sim.geometry import to_robot_frame as to_robot_frame  # re-exported for the evaluator
from sim.geometry import trajectory_labels, wrap
from sim.layout import Layout, SceneConfig, generate_layout
from sim.metrics import MAX_VIEW_FRACTION
from sim.mjcf import CAMERA_PRESETS
from sim.nmpc import NMPCConfig, unicycle_step
from sim.planning import Field, NavGrid, Waypoints, arc_lengths, drive_poses, turn_towards
from sim.records import TASK_SPLITS, TASKS, Episode, GoalSpec, Pose, Step, StepFacts, VisibleInstance
from sim.tasks import FOLLOW_GAP, WALK_WAYPOINTS, EpisodeSpec, EpisodeUnavailable, goal_instances, make_spec
from sim.world import World

MIN_FOLLOW_DISTANCE = 1.2  # metres; the tracking benchmark counts < 0.5 m as a collision, < 1 m as no success
DOORWAY_DEPTH = 0.4  # how far either side of a doorway still counts as "in the doorway"


def scene_id(seed: int) -> str:
    return f"apt-{seed:06d}"


@dataclass
class Scene:
    """A layout, its planning grid, the instances that can be goals, and the rendered world."""

    seed: int
    layout: Layout
    grid: NavGrid
    reachable: np.ndarray
    views: dict[str, np.ndarray]
    waypoints: Waypoints  # where people walk to, their fields cached for every episode in the scene
    world: World
    _fields: dict = field(default_factory=dict)
    _search_map: SearchMap | None = None
    # per-step facts that depend on the layout alone, worked out once per scene
    _room_exits: dict[str, int] = field(default_factory=dict)
    _open_exits: dict[tuple[str, ...], tuple[str, ...]] = field(default_factory=dict)

    @classmethod
    def build(cls, seed: int, scene: SceneConfig | None = None, rollout: RolloutConfig | None = None) -> Scene:
        rollout = rollout or RolloutConfig()
        layout = generate_layout(seed, scene or SceneConfig())
        grid = NavGrid(layout, CAMERA_PRESETS[rollout.camera].radius)
        reachable = grid.largest_component()
        world = World(layout, rollout.camera, rollout.width, rollout.height, rollout.visibility)
        return cls(seed, layout, grid, reachable, goal_instances(layout, grid, reachable),
                   Waypoints(grid, reachable, WALK_WAYPOINTS, seed), world)

    @property
    def scene_id(self) -> str:
        return scene_id(self.seed)

    def goal_field(self, instance_ids: tuple[str, ...], expert: bool = False) -> Field:
        key = (instance_ids, expert)
        if key not in self._fields:
            cells = np.concatenate([self.views[i] for i in instance_ids if i in self.views])
            self._fields[key] = self.grid.field(cells, expert=expert)
        return self._fields[key]

    def search_map(self) -> SearchMap:
        """The exploring expert's view of this apartment, shared by its exploring episodes."""
        if self._search_map is None:
            self._search_map = SearchMap(self.layout, self.grid, self.reachable)
        return self._search_map

    def room_exits(self, room_id: str) -> int:
        if room_id not in self._room_exits:
            self._room_exits[room_id] = len(self.layout.doors_of(room_id))
        return self._room_exits[room_id]

    @functools.cached_property
    def _doorways(self) -> list[tuple[float, float, float, float]]:
        """(x0, x1, y0, y1) of each doorway grown DOORWAY_DEPTH either side of its wall."""
        out = []
        for d in self.layout.doors:
            r = d.rect
            grow_x = DOORWAY_DEPTH if d.axis == "y" else 0.0
            grow_y = DOORWAY_DEPTH if d.axis == "x" else 0.0
            out.append((r.x0 - grow_x, r.x1 + grow_x, r.y0 - grow_y, r.y1 + grow_y))
        return out

    def in_doorway(self, x: float, y: float) -> bool:
        return any(x0 <= x <= x1 and y0 <= y <= y1 for x0, x1, y0, y1 in self._doorways)

    def open_exits(self, visited: tuple[str, ...]) -> tuple[str, ...]:
        """Doorways of the `visited` rooms into rooms not visited yet ("from>to"), in a stable order."""
        if visited not in self._open_exits:
            out = []
            for room_id in visited:
                for door in self.layout.doors_of(room_id):
                    other = door.rooms[1] if door.rooms[0] == room_id else door.rooms[0]
                    if other not in visited:
                        out.append(f"{room_id}>{other}")
            self._open_exits[visited] = tuple(sorted(set(out)))
        return self._open_exits[visited]

    def close(self) -> None:
        self.world.close()


def plan_goal_poses(scene: Scene, start: Pose, instance_ids: tuple[str, ...], cfg: RolloutConfig) -> list[Pose]:
    """The expert's poses from `start` to STOP: drive the shortest path, then turn to face the nearest goal."""
    fld = scene.goal_field(instance_ids, expert=True)
    raw = scene.grid.path(fld, start.x, start.y)
    if len(raw) == 0:
        raise EpisodeUnavailable("goal unreachable from start")
    poses = drive_poses(scene.grid, start, raw, cfg.step_spacing, cfg.turn_step)
    x, y = poses[-1].x, poses[-1].y
    end_cell = np.array(scene.grid.cell(x, y))
    reached = [i for i in instance_ids if i in scene.views and (scene.views[i] == end_cell).all(axis=1).any()]
    goal = min((scene.layout.instance(i) for i in reached or instance_ids),
               key=lambda inst: math.hypot(inst.x - x, inst.y - y))
    face = math.atan2(goal.y - y, goal.x - x)
    turn_towards(poses, face, cfg.turn_step)
    if abs(wrap(face - poses[-1].yaw)) > 1e-6:
        poses.append(Pose(x, y, face))
    return poses


FOLLOW_LOOKAHEAD = 0.45  # metres of route ahead of the robot that its heading aims at (pure pursuit)
FOLLOW_GAIN = 1.0  # 1/s: how fast a gap error along the route becomes speed
TURN_GAIN = 3.0  # 1/s: heading error to yaw rate
TURN_IN_PLACE_DEG = 60.0  # with a larger heading error the robot stops and turns first


def _rate_limited(current: float, wanted: float, bound: float, rate: float, dt: float) -> float:
    return float(min(max(min(max(wanted, current - rate * dt), current + rate * dt), -bound), bound))


def track_expert_poses(spec: EpisodeSpec, cfg: RolloutConfig, limits: NMPCConfig | None = None) -> list[Pose]:
    """Follow the target's route FOLLOW_GAP metres of arc behind it, driven as a unicycle.

    The motion is integrated at the NMPC's control period under its speed, yaw-rate and acceleration limits (the
    evaluator's tracking controller: top speed `track_speed`), so every label is a motion the controller can
    follow: heading along the direction of travel, turning in place when the route turns sharply, and facing the
    target while waiting for it.
    """
    limits = limits or NMPCConfig(v_max=cfg.track_speed)
    route = spec.follow_route
    assert route is not None
    s_route = arc_lengths(route)
    target = spec.people[0].path
    ticks = max(1, round(cfg.step_dt / limits.dt))
    dt = cfg.step_dt / ticks

    xs, ys = route[:, 0], route[:, 1]

    def at(arc: float) -> tuple[float, float]:
        return float(np.interp(arc, s_route, xs)), float(np.interp(arc, s_route, ys))

    pose, v, w, s = spec.start, 0.0, 0.0, 0.0
    poses = [pose]
    steps = target.tolist()  # (x, y, yaw, arc) per step as floats: a numpy scalar read costs more than the math
    for (x0, y0, _, arc0), (x1, y1, _, arc1) in zip(steps[:-1], steps[1:], strict=True):
        v_target = (arc1 - arc0) / cfg.step_dt
        for j in range(ticks):
            f = j / ticks  # the target moves linearly between its per-step positions
            tx, ty = (1 - f) * x0 + f * x1, (1 - f) * y0 + f * y1
            s_target = spec.follow_offset + (1 - f) * arc0 + f * arc1
            near = np.flatnonzero(np.abs(s_route - s) < 1.0)
            s = max(s, float(s_route[near[np.argmin(np.hypot(xs[near] - pose.x, ys[near] - pose.y))]]))
            gap = s_target - FOLLOW_GAP - s
            too_close = math.hypot(tx - pose.x, ty - pose.y) < MIN_FOLLOW_DISTANCE + 0.1
            wanted_v = 0.0 if too_close else min(max(float(v_target + FOLLOW_GAIN * gap), 0.0), limits.v_max)
            if wanted_v > 0.05 or v > 0.05:
                ax, ay = at(min(s + FOLLOW_LOOKAHEAD, s_target - MIN_FOLLOW_DISTANCE))
                heading = math.atan2(ay - pose.y, ax - pose.x) if math.hypot(ax - pose.x, ay - pose.y) > 0.05 \
                    else pose.yaw
            else:  # waiting: turn to face the target
                heading = math.atan2(ty - pose.y, tx - pose.x)
            err = float(wrap(heading - pose.yaw))
            if abs(err) > math.radians(TURN_IN_PLACE_DEG):
                wanted_v = 0.0
            else:
                wanted_v *= math.cos(err) ** 2
            # aim for a yaw rate the robot can still brake from before the heading error is gone
            wanted_w = math.copysign(min(TURN_GAIN * abs(err), math.sqrt(2 * limits.alpha_max * abs(err))), err)
            v = max(0.0, _rate_limited(v, wanted_v, limits.v_max, limits.a_max, dt))
            w = _rate_limited(w, wanted_w, limits.w_max, limits.alpha_max, dt)
            pose = unicycle_step(pose, v, w, dt)
        poses.append(Pose(round(pose.x, 5), round(pose.y, 5), round(pose.yaw, 5)))
    return poses


def stage_people(world: World, spec: EpisodeSpec) -> None:
    """Park every person slot, then dress the episode's people (their positions come per step)."""
    world.park_everyone()
    for person in spec.people:
        world.dress_person(person.slot, person.shirt, person.pants, person.skin)


def place_people(world: World, spec: EpisodeSpec, k: int) -> None:
    """Move the episode's people to where their walks put them at step k (the last pose after the end)."""
    for person in spec.people:
        x, y, yaw = person.path[min(k, len(person.path) - 1), :3]
        world.set_person(person.slot, float(x), float(y), float(yaw))


def explorer_for(scene: Scene, spec: EpisodeSpec, cfg: RolloutConfig) -> Explorer:
    """The exploring expert of an episode, its turning direction seeded by the episode id."""
    hfov = CAMERA_PRESETS[cfg.camera].hfov_deg
    rng = np.random.default_rng(zlib.crc32(spec.episode_id.encode()))
    return Explorer(scene.search_map(), spec.goal.category, cfg.step_spacing, cfg.turn_step,
                    math.ceil((360.0 - hfov) / cfg.turn_step_deg), rng)


class _Sensed(NamedTuple):
    """What a step's frame showed, kept until its facts are worked out."""

    rgb: np.ndarray
    depth: np.ndarray | None
    visible: tuple[VisibleInstance, ...]
    goal_visible: bool
    search: SearchFacts  # what the exploring expert knew at this step


def _with_facts(scene: Scene, spec: EpisodeSpec, poses: list[Pose], sensed: list[_Sensed]
                ) -> list[tuple[np.ndarray, np.ndarray | None, StepFacts]]:
    """(rgb, depth, facts) of each sensed step: where the robot is, what it has been through, how far the goal."""
    tracking = spec.task == "track"
    metric = None if tracking else scene.goal_field(spec.goal.instance_ids)
    paths = [p.path[:, :2].tolist() for p in spec.people]  # where each person is at each step, as floats
    frames, visited, taken = [], [], []
    previous = None
    for k, (rgb, depth, visible, goal_visible, search) in enumerate(sensed):
        pose = poses[k]
        room = scene.layout.room_at(pose.x, pose.y)
        room_id = room.room_id if room else "outside"
        if previous is not None and room_id != previous and "outside" not in (room_id, previous):
            taken.append(f"{previous}>{room_id}")
        previous = room_id
        if room_id not in visited:
            visited.append(room_id)
        if tracking:
            tx, ty = paths[0][min(k, len(paths[0]) - 1)]
            goal_distance = math.hypot(tx - pose.x, ty - pose.y)
            others = [math.hypot(path[min(k, len(path) - 1)][0] - pose.x, path[min(k, len(path) - 1)][1] - pose.y)
                      for path in paths[1:]]
            distractor = min(others, default=math.inf)
        else:
            goal_distance = scene.grid.distance(metric, pose.x, pose.y)
            distractor = math.inf
        rooms_visited = tuple(visited)
        facts = StepFacts(room_id, room.room_type if room else "outside", rooms_visited,
                          scene.room_exits(room_id), scene.in_doorway(pose.x, pose.y), visible, goal_visible,
                          round(float(goal_distance), 4), round(float(distractor), 4), search.rooms_ruled_out,
                          search.next_room, search.reason, tuple(taken), scene.open_exits(rooms_visited))
        frames.append((rgb, depth, facts))
    return frames


def expert_poses(scene: Scene, spec: EpisodeSpec, cfg: RolloutConfig) -> list[Pose]:
    """The expert's poses as planned before the episode renders: the whole episode, except for the exploring
    expert, which starts from its start pose and plans as it sees (`run_expert`)."""
    if spec.task == "track":
        return track_expert_poses(spec, cfg)
    if spec.expert == "explore":
        return [spec.start]
    return plan_goal_poses(scene, spec.start, spec.goal.instance_ids, cfg)


def run_expert(scene: Scene, spec: EpisodeSpec, cfg: RolloutConfig, split: str = "train",
               planned: list[Pose] | None = None) -> Episode:
    """Render the expert's episode: frames, poses, labels and privileged facts per step; `planned`: the
    `expert_poses` of the episode if the caller has them already.

    The frames come first, one after another with what is in view in each: the renderer's work runs back to back
    (about 1 % less CPU a step than with the facts worked out between frames). The exploring expert's poses grow
    leg by leg meanwhile, because what it does next depends on whether the goal is in view (at the visibility
    threshold) in the frame it just saw. The facts of every step follow.
    """
    world = scene.world
    stage_people(world, spec)
    tracking = spec.task == "track"
    explorer = explorer_for(scene, spec, cfg) if not tracking and spec.expert == "explore" else None
    poses = list(planned) if planned is not None else expert_poses(scene, spec, cfg)
    limit = cfg.max_track_steps if tracking else cfg.max_steps
    goal_ids = set(spec.goal.instance_ids)
    sensed: list[_Sensed] = []
    search = SearchFacts()
    goal_seen_at, fallback = None, False
    outfits = {f"person_{p.slot}": f"a {p.shirt} top and {p.pants} trousers" for p in spec.people}
    n_objects = len(scene.layout.instances)
    k = 0
    while k < min(len(poses), limit):
        pose = poses[k]
        place_people(world, spec, k)
        rgb, depth, fractions = world.sense(pose, depth=cfg.depth)
        visible = world.visible_in(pose, fractions, cfg.visible_fraction, outfits)
        if tracking:
            goal_visible = cfg.visible_fraction <= fractions.get(n_objects, 0.0) < MAX_VIEW_FRACTION
        else:
            goal_visible = any(v.instance_id in goal_ids for v in visible)
        if explorer is not None and goal_seen_at is None:
            if goal_visible:  # from here on it knows where the goal is
                goal_seen_at = k
                search = SearchFacts(tuple(explorer.searched), search.rooms_ruled_out, "", "goal_seen")
                poses = poses[:k + 1] + plan_goal_poses(scene, pose, spec.goal.instance_ids, cfg)[1:]
            elif k == len(poses) - 1:
                leg = explorer.next_leg(pose)
                search = explorer.facts
                if not leg:  # searched everywhere without the goal ever in view: drive to it (recorded)
                    fallback = True
                    leg = plan_goal_poses(scene, pose, spec.goal.instance_ids, cfg)[1:]
                poses += leg
        sensed.append(_Sensed(rgb, depth, visible, goal_visible, search))
        k += 1
    frames = _with_facts(scene, spec, poses, sensed)
    finished = len(poses) <= limit
    poses = poses[:len(frames)]
    labels = trajectory_labels(poses, cfg.horizon)
    steps = [Step(k, round(k * cfg.step_dt, 4), pose, rgb, labels[k], k == len(poses) - 1, facts, depth)
             for k, (pose, (rgb, depth, facts)) in enumerate(zip(poses, frames, strict=True))]
    d0 = steps[0].facts.goal_distance
    info = {"expert": "tracking" if tracking else spec.expert, "expert_finished": finished, "people": [
        {"slot": p.slot, "role": p.role, "shirt": p.shirt, "pants": p.pants, "garment": p.garment}
        for p in spec.people]}
    if explorer is not None:
        info["search"] = {"goal_seen_at": goal_seen_at, "rooms_searched": list(explorer.searched),
                          "fallback": fallback}
    goal = spec.goal
    if spec.task == "imagenav":
        goal = with_goal_image(scene, spec)
    return Episode(spec.episode_id, spec.task, spec.task_split, scene.scene_id, scene.seed, split,
                   spec.instruction, goal, spec.start, steps, d0, cfg.camera, cfg.step_dt, info)


def with_goal_image(scene: Scene, spec: EpisodeSpec) -> GoalSpec:
    """Render the goal photo from a view point 0.8-1.6 m from the instance, facing it."""
    iid = spec.goal.instance_ids[0]
    inst = scene.layout.instance(iid)
    cells = scene.views[iid]
    xy = scene.grid.points(cells)
    dist = np.hypot(xy[:, 0] - inst.x, xy[:, 1] - inst.y)
    good = np.flatnonzero((dist >= 0.8) & (dist <= 1.6))
    k = int(good[len(good) // 2]) if len(good) else int(np.argmax(dist))
    x, y = float(xy[k, 0]), float(xy[k, 1])
    pose = Pose(round(x, 4), round(y, 4), round(math.atan2(inst.y - y, inst.x - x), 4))
    scene.world.park_everyone()
    rgb, _, _ = scene.world.render(pose, segmentation=False)
    return GoalSpec(spec.goal.kind, spec.goal.category, spec.goal.instance_ids, spec.goal.description, pose, rgb)


def episode_rng(scene_seed: int, seed: int, task: str, index: int) -> np.random.Generator:
    return np.random.default_rng([scene_seed, seed, TASKS.index(task), index])


def make_specs(scene: Scene, task: str, count: int, seed: int, cfg: RolloutConfig,
               task_split: str | None = None) -> Iterator[EpisodeSpec]:
    """`count` episode specs for one scene; draws that the scene cannot host are redrawn (bounded)."""
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r} (choose from {', '.join(TASKS)})")
    made, index = 0, 0
    while made < count:
        if index >= 4 * count + 8:
            raise EpisodeUnavailable(f"scene {scene.scene_id} cannot host {count} {task} episodes")
        rng = episode_rng(scene.seed, seed, task, index)
        split = task_split if task_split is not None else str(TASK_SPLITS[task][
            int(rng.integers(len(TASK_SPLITS[task])))])
        episode_id = f"{task}-{scene.scene_id}-s{seed}-{index:04d}"
        index += 1
        try:
            spec = make_spec(task, split, episode_id, rng, scene.layout, scene.grid, scene.reachable,
                             scene.views, cfg.step_dt, scene.goal_field, scene.waypoints, cfg.max_track_steps)
        except EpisodeUnavailable:
            continue
        made += 1
        # the expert is drawn apart from the spec's own stream, so the share leaves every episode's spec unchanged
        if task != "track" and np.random.default_rng([scene.seed, seed, TASKS.index(task), index, 1]).random() \
                < cfg.explore_share:
            spec.expert = "explore"
        yield spec


_IDLE: dict[tuple, Scene] = {}  # the scene the last finished rollouts of this process used, kept for the next


def release_scenes() -> None:
    """Close the scene kept for the next rollouts (its render contexts and MuJoCo model go with it)."""
    while _IDLE:
        _IDLE.popitem()[1].close()


def _checkout_scene(key: tuple, scene: SceneConfig | None, cfg: RolloutConfig) -> Scene:
    """The kept scene of this apartment, reset to as built, else a fresh one: a build runs an apartment's units
    one after another, and building its scene (layout, view points, MuJoCo model, render contexts) costs about
    as much as rendering a hundred frames."""
    built = _IDLE.pop(key, None)
    if built is None:
        return Scene.build(key[0], scene, cfg)
    built.world.reset()
    return built


def _keep_scene(key: tuple, built: Scene) -> None:
    """Keep `built` for the next rollouts in its apartment, closing the one kept before it."""
    release_scenes()
    _IDLE[key] = built
    atexit.unregister(release_scenes)  # registered last, so it runs before the GL context's own exit handler
    atexit.register(release_scenes)


def rollout_episodes(scene_seed: int, task: str, count: int, *, seed: int, scene: SceneConfig | None = None,
                     rollout: RolloutConfig | None = None, task_split: str | None = None,
                     split: str = "train") -> Iterator[Episode]:
    """`count` expert episodes of `task` in the apartment of `scene_seed`; deterministic in its arguments.

    The scene is kept for the next call in the same apartment (one scene per process); a reused scene renders
    the same bytes as a fresh one, so the episodes do not depend on what ran before."""
    cfg = rollout or RolloutConfig()
    key = (scene_seed, scene or SceneConfig(), cfg.camera, cfg.width, cfg.height, cfg.visibility)
    built = _checkout_scene(key, scene, cfg)
    try:
        # every episode's spec and plan first, then the episodes one after another: the planning (numpy and
        # Python) and the rendering each run in one stretch, about 1-2 % less CPU than taking turns episode by
        # episode; only poses wait, the frames are made one episode at a time
        specs = list(make_specs(built, task, count, seed, cfg, task_split))
        plans = [expert_poses(built, spec, cfg) for spec in specs]
        for spec, planned in zip(specs, plans, strict=True):
            yield run_expert(built, spec, cfg, split, planned)
    except BaseException:  # a failed or abandoned run may leave the world mid-episode
        built.close()
        raise
    _keep_scene(key, built)
