"""Scene validity over many seeds: room counts, reachability, furniture placement, catalogue coverage, goals.

Layout + planning only (plus one MuJoCo model compile per scene for the exact extents of the furniture's
parts); nothing is rendered here.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from sim.catalog import (
    BUILDERS,
    CATEGORIES,
    CATEGORY_COLORS,
    CATEGORY_NAMES,
    CATEGORY_SYNONYMS,
    COLORS,
    FOOTPRINTS,
    OBJECTNAV_CATEGORIES,
    ROOM_FURNITURE,
    ROOM_TYPES,
)
from sim.layout import ROBOT_RADII, WALL_HEIGHT, WALL_THICKNESS, Layout, SceneConfig, generate_layout
from sim.mjcf import CAMERA_PRESETS, build_mjcf
from sim.planning import VIEW_RADIUS, NavGrid, Waypoints
from sim.records import TASK_SPLITS
from sim.rollout import RolloutConfig, Scene, make_specs
from sim.tasks import (
    MAX_START_DISTANCE,
    MIN_START_DISTANCE,
    OVON_SEEN,
    OVON_UNSEEN,
    WALK_WAYPOINTS,
    _walk_path,
    goal_instances,
)

SEEDS = range(40)
GOAL_SEEDS = (0, 3, 7, 12, 21, 33)  # full episode specs (tracking routes are the slow part)
RADII = sorted({p.radius for p in CAMERA_PRESETS.values()})
EPS = 1e-6


@dataclass
class Built:
    layout: Layout
    grids: dict[float, NavGrid]  # one per camera preset radius


@pytest.fixture(scope="module")
def scenes() -> dict[int, Built]:
    out = {}
    for seed in SEEDS:
        layout = generate_layout(seed)
        out[seed] = Built(layout, {r: NavGrid(layout, r) for r in RADII})
    return out


def _interior_overlap(a, b) -> float:
    """Area shared by two axis-aligned rects given as (x0, y0, x1, y1); 0 when they only touch."""
    w = min(a[2], b[2]) - max(a[0], b[0])
    h = min(a[3], b[3]) - max(a[1], b[1])
    return max(w, 0.0) * max(h, 0.0)


def _xyxy(r) -> tuple[float, float, float, float]:
    return (r.x0, r.y0, r.x1, r.y1)


def _cell_centres(grid: NavGrid) -> tuple[np.ndarray, np.ndarray]:
    h, w = grid.shape
    xs = grid.bounds.x0 + (np.arange(w) + 0.5) * grid.res
    ys = grid.bounds.y0 + (np.arange(h) + 0.5) * grid.res
    return xs, ys


def _room_mask(grid: NavGrid, rect) -> np.ndarray:
    xs, ys = _cell_centres(grid)
    return (ys[:, None] > rect.y0) & (ys[:, None] < rect.y1) & (xs[None, :] > rect.x0) & (xs[None, :] < rect.x1)


def test_clearance_measured_around_a_footprint_agrees_with_a_full_distance_transform(scenes) -> None:
    """Placing furniture re-measures clearance only in a window around the footprint it tries; every cell must
    read as a distance transform of the whole grid reads it: the same metres where those are within the reach
    of the radii tested, beyond that reach on both sides otherwise."""
    from scipy import ndimage

    from sim.layout import GRID_RESOLUTION, Rect, _Clearance, rasterize

    rng = np.random.default_rng(5)
    for seed in list(scenes)[:8]:
        layout = scenes[seed].layout
        bounds = layout.bounds
        obstacles = rasterize(layout.walls, bounds)
        clearance = _Clearance(obstacles, bounds)
        for _ in range(12):
            x, y = rng.uniform(bounds.x0 - 0.5, bounds.x1 + 0.5), rng.uniform(bounds.y0 - 0.5, bounds.y1 + 0.5)
            hx, hy = rng.uniform(0.02, 1.2, 2)
            fp = Rect(x - hx, y - hy, x + hx, y + hy)  # some past the grid's edge, some thinner than a cell
            windowed = clearance.with_footprint(fp)
            obstacles = obstacles | rasterize([fp], bounds)
            full = ndimage.distance_transform_edt(~obstacles) * GRID_RESOLUTION
            near = full <= _Clearance.REACH
            assert np.array_equal(windowed[near], full[near]), seed
            assert (windowed[~near] > _Clearance.REACH).all(), seed
            clearance.metres = windowed  # placed: the next footprint is measured against it


# --- room counts and types ---------------------------------------------------------------------------------

def test_default_room_counts_within_3_to_8_and_varied(scenes) -> None:
    counts = Counter(len(b.layout.rooms) for b in scenes.values())
    assert set(counts) <= set(range(3, 9)), counts
    assert len(counts) >= 4, f"room counts barely vary over {len(SEEDS)} seeds: {counts}"
    assert min(counts) == 3 and max(counts) == 8, counts


@pytest.mark.parametrize(("lo", "hi", "seeds"), [(2, 4, range(16)), (5, 5, range(4)), (10, 12, range(6))])
def test_custom_room_counts_respect_min_and_max(lo: int, hi: int, seeds) -> None:
    counts = Counter()
    for seed in seeds:
        layout = generate_layout(seed, SceneConfig(min_rooms=lo, max_rooms=hi))
        counts[len(layout.rooms)] += 1
        assert len({r.room_id for r in layout.rooms}) == len(layout.rooms)
        grid = NavGrid(layout, RADII[0])
        assert np.array_equal(grid.free, grid.largest_component()), f"seed {seed}: unreachable pocket"
    assert set(counts) <= set(range(lo, hi + 1)), counts
    assert min(counts) == lo and max(counts) == hi, f"min/max never drawn: {counts}"


def test_room_sizes_respect_config() -> None:
    cfg = SceneConfig(min_rooms=4, max_rooms=6, room_min_size=3.0, room_max_size=6.0)
    for seed in range(8):
        for room in generate_layout(seed, cfg).rooms:
            assert min(room.rect.width, room.rect.depth) >= cfg.room_min_size - EPS, (seed, room)


def test_room_types_are_legal_and_rooms_tile_the_apartment(scenes) -> None:
    for seed, b in scenes.items():
        layout = b.layout
        types = [r.room_type for r in layout.rooms]
        assert set(types) <= set(ROOM_TYPES), (seed, types)
        assert types.count("living_room") == 1, (seed, types)
        assert "bathroom" in types and "kitchen" in types, (seed, types)  # every flat of 3+ rooms
        for room in layout.rooms:
            assert room.room_id.rsplit("_", 1)[0] == room.room_type
        assert sum(r.rect.area for r in layout.rooms) == pytest.approx(layout.bounds.area, rel=1e-9)
        for i, a in enumerate(layout.rooms):
            for other in layout.rooms[i + 1:]:
                assert _interior_overlap(_xyxy(a.rect), _xyxy(other.rect)) < EPS, (seed, a.room_id, other.room_id)
    drawn = Counter(t for b in scenes.values() for t in (r.room_type for r in b.layout.rooms))
    assert set(drawn) == set(ROOM_TYPES), f"some room type never appears: {drawn}"


def test_room_types_after_the_kitchen_are_drawn_per_seed(scenes) -> None:
    """Besides the living room (largest), bathroom (smallest) and corridor, rooms take types from a seeded
    shuffle: the first is always a kitchen, the next one differs between seeds (not one fixed order)."""
    second = Counter()
    for b in scenes.values():
        rooms = b.layout.rooms
        by_area = sorted(rooms, key=lambda r: r.rect.area)
        drawn = [r.room_type for r in rooms if r not in (by_area[0], by_area[-1]) and r.room_type != "corridor"]
        if drawn:
            assert drawn[0] == "kitchen", drawn
        if len(drawn) >= 2:
            second[drawn[1]] += 1
    assert len(second) >= 2, f"the second drawn room always has the same type: {second}"


# --- reachability ------------------------------------------------------------------------------------------

def test_layout_checks_every_camera_preset_radius() -> None:
    assert set(RADII) <= set(ROBOT_RADII), "sim.layout.ROBOT_RADII must list every camera preset's radius"


@pytest.mark.parametrize("radius", RADII)
def test_every_free_cell_is_reachable_by_the_planner(scenes, radius: float) -> None:
    """One Dijkstra field from any free cell reaches every other free cell: no pocket is walled off."""
    for seed, b in scenes.items():
        grid = b.grids[radius]
        free = grid.free_cells()
        assert len(free) > 0
        fld = grid.field(free[len(free) // 2:len(free) // 2 + 1])
        unreached = ~np.isfinite(fld.distance[grid.free])
        assert not unreached.any(), f"seed {seed}, radius {radius}: {int(unreached.sum())} free cells unreachable"
        assert np.array_equal(grid.largest_component(), grid.free)


@pytest.mark.parametrize("radius", RADII)
def test_every_room_and_doorway_is_reachable(scenes, radius: float) -> None:
    for seed, b in scenes.items():
        grid, layout = b.grids[radius], b.layout
        reach = grid.largest_component()
        for room in layout.rooms:
            area = float((_room_mask(grid, room.rect) & reach).sum()) * grid.res**2
            # where the robot's centre may go, so well below the floor area; furniture must leave room to move
            assert area >= 1.0, f"seed {seed}: {room.room_id} has only {area:.2f} m2 reachable"
        for door in layout.doors:
            cx, cy = door.center
            for s in (-0.5, 0.0, 0.5):  # in the opening and half a metre into either room
                px, py = (cx, cy + s) if door.axis == "x" else (cx + s, cy)
                assert reach[grid.cell(px, py)], f"seed {seed}: doorway {door.rooms} blocked at offset {s}"
        # the doors join all rooms into one graph
        linked, frontier = {layout.rooms[0].room_id}, [layout.rooms[0].room_id]
        while frontier:
            here = frontier.pop()
            for d in layout.doors_of(here):
                there = d.rooms[1] if d.rooms[0] == here else d.rooms[0]
                if there not in linked:
                    linked.add(there)
                    frontier.append(there)
        assert linked == {r.room_id for r in layout.rooms}, seed


# --- furniture -----------------------------------------------------------------------------------------------

def test_footprints_never_intersect_walls_or_each_other(scenes) -> None:
    for seed, b in scenes.items():
        layout = b.layout
        walls = [_xyxy(w) for w in layout.walls]
        fps = [(i.instance_id, _xyxy(i.footprint)) for i in layout.instances]
        for iid, fp in fps:
            assert fp[0] < fp[2] and fp[1] < fp[3]
            for w in walls:
                assert _interior_overlap(fp, w) < EPS, f"seed {seed}: {iid} intersects wall {w}"
        for k, (a, fa) in enumerate(fps):
            for c, fc in fps[k + 1:]:
                assert _interior_overlap(fa, fc) < EPS, f"seed {seed}: {a} intersects {c}"


def _part_boxes(model, data) -> dict[str, np.ndarray]:
    """World axis-aligned boxes (N, 6: x0 y0 z0 x1 y1 z1) of every geom of every furniture body."""
    out: dict[str, list] = {}
    for g in range(model.ngeom):
        name = model.body(model.geom_bodyid[g]).name
        if not name.startswith("inst/"):
            continue
        centre, half = model.geom_aabb[g, :3], model.geom_aabb[g, 3:]
        rot = data.geom_xmat[g].reshape(3, 3)
        c = data.geom_xpos[g] + rot @ centre
        e = np.abs(rot) @ half
        out.setdefault(name[5:], []).append(np.concatenate([c - e, c + e]))
    return {k: np.array(v) for k, v in out.items()}


def test_rendered_parts_never_intersect_walls_or_other_furniture(scenes) -> None:
    """The MuJoCo geoms themselves (handles, rims, lids included), not just the planning footprints."""
    import mujoco  # here, after `sim` has picked the headless GL backend (MuJoCo reads it once, on import)
    for seed in list(SEEDS)[::2]:
        layout = scenes[seed].layout
        model = mujoco.MjModel.from_xml_string(build_mjcf(layout, CAMERA_PRESETS["habitat"], 64, 64))
        data = mujoco.MjData(model)
        mujoco.mj_kinematics(model, data)
        boxes = _part_boxes(model, data)
        assert set(boxes) == {i.instance_id for i in layout.instances}
        walls = [_xyxy(w) for w in layout.walls]
        for iid, bx in boxes.items():
            assert bx[:, 2].min() >= -EPS and bx[:, 5].max() <= WALL_HEIGHT, f"seed {seed}: {iid} leaves the room"
            for part in bx:
                for w in walls:
                    assert _interior_overlap((part[0], part[1], part[3], part[4]), w) < EPS, \
                        f"seed {seed}: a part of {iid} goes into wall {w}"
        ids = sorted(boxes)
        for k, a in enumerate(ids):
            ax = (boxes[a][:, 0].min(), boxes[a][:, 1].min(), boxes[a][:, 3].max(), boxes[a][:, 4].max())
            for c in ids[k + 1:]:
                cx = (boxes[c][:, 0].min(), boxes[c][:, 1].min(), boxes[c][:, 3].max(), boxes[c][:, 4].max())
                assert _interior_overlap(ax, cx) < EPS, f"seed {seed}: {a} and {c} intersect"


def test_every_instance_inside_its_room_and_fits_it(scenes) -> None:
    t = WALL_THICKNESS / 2
    for seed, b in scenes.items():
        layout = b.layout
        for inst in layout.instances:
            room = layout.room(inst.room_id)
            r, fp = room.rect, inst.footprint
            assert r.x0 + t <= fp.x0 and fp.x1 <= r.x1 - t and r.y0 + t <= fp.y0 and fp.y1 <= r.y1 - t, \
                f"seed {seed}: {inst.instance_id} pokes out of {room.room_id}"
            assert layout.room_at(inst.x, inst.y).room_id == inst.room_id
            assert fp.contains(inst.x, inst.y)
            allowed = {c for c, _, _ in ROOM_FURNITURE[room.room_type]}
            assert inst.category in allowed, f"seed {seed}: a {inst.category} in a {room.room_type}"
            assert inst.color in CATEGORY_COLORS[inst.category]
            assert math.isclose(inst.yaw % (math.pi / 2), 0.0, abs_tol=1e-9) or \
                math.isclose(inst.yaw % (math.pi / 2), math.pi / 2, abs_tol=1e-9)
            assert 0.1 < inst.height < WALL_HEIGHT
        assert len({i.instance_id for i in layout.instances}) == len(layout.instances)


# --- catalogue -----------------------------------------------------------------------------------------------

def test_catalogue_has_objectnav_categories_and_at_least_eight_more() -> None:
    assert set(OBJECTNAV_CATEGORIES) == {"chair", "bed", "sofa", "toilet", "tv_monitor", "plant"}
    extra = set(CATEGORIES) - set(OBJECTNAV_CATEGORIES)
    assert len(extra) >= 8 and set(OBJECTNAV_CATEGORIES) <= set(CATEGORIES)
    for table in (BUILDERS, FOOTPRINTS, CATEGORY_COLORS, CATEGORY_NAMES, CATEGORY_SYNONYMS):
        assert set(table) == set(CATEGORIES)
    for cat in CATEGORIES:
        assert set(CATEGORY_COLORS[cat]) <= set(COLORS)
        parts = BUILDERS[cat](*FOOTPRINTS[cat], COLORS[CATEGORY_COLORS[cat][0]])
        assert len(parts) >= 2, cat
        for p in parts:
            assert p.kind in {"box", "cylinder", "sphere", "capsule", "ellipsoid"}
            assert all(s > 0 for s in p.size), (cat, p)
    assert set(OVON_SEEN) | set(OVON_UNSEEN) == set(CATEGORIES) and not set(OVON_SEEN) & set(OVON_UNSEEN)


def test_seeds_cover_every_category_in_varied_colours_and_sizes(scenes) -> None:
    cats = Counter(i.category for b in scenes.values() for i in b.layout.instances)
    assert set(cats) == set(CATEGORIES), f"never placed: {set(CATEGORIES) - set(cats)}"
    for cat in OBJECTNAV_CATEGORIES:
        colours = {i.color for b in scenes.values() for i in b.layout.instances if i.category == cat}
        assert len(colours) >= 2, (cat, colours)
    sizes = Counter(i.size_word for b in scenes.values() for i in b.layout.instances)
    assert {"small", "", "large"} <= set(sizes), sizes
    per_scene = [len(b.layout.instances) for b in scenes.values()]
    assert min(per_scene) >= 5, per_scene


def _top(part) -> float:
    """Height of a part's top (untilted boxes and ellipsoids, upright or lying cylinders)."""
    lying = part.kind == "cylinder" and part.euler != (0.0, 0.0, 0.0)
    return part.pos[2] + (part.size[0] if lying or part.kind == "sphere" else part.size[-1])


def test_furniture_shapes_carry_the_features_that_tell_them_apart() -> None:
    """Sofa backrest above its seat and arms at both sides; two fridge doors with handles; a microwave window; a
    thin TV panel raised above its console; a round washing-machine door facing forwards; plants coloured by their
    foliage."""
    red = COLORS["red"]
    sofa = BUILDERS["sofa"](*FOOTPRINTS["sofa"], red)
    hx, hy = FOOTPRINTS["sofa"]
    back = max(_top(p) for p in sofa if p.pos[0] < -hx + 0.3)
    seat = max(_top(p) for p in sofa if abs(p.pos[1]) < hy - 0.25 and p.pos[0] > 0)
    assert back > seat + 0.25
    assert {np.sign(p.pos[1]) for p in sofa if abs(p.pos[1]) > hy - 0.15 and _top(p) > seat} == {-1.0, 1.0}
    fridge = BUILDERS["refrigerator"](*FOOTPRINTS["refrigerator"], red)
    assert sum(p.rgb == red and p.pos[0] > 0 for p in fridge) == 2  # two doors
    assert sum(p.rgb == (0.70, 0.70, 0.72) for p in fridge) >= 2  # handles
    hx, hy = FOOTPRINTS["tv_monitor"]
    tv = BUILDERS["tv_monitor"](hx, hy, red)
    panel = max((p for p in tv if p.rgb == red), key=lambda p: p.size[1] * p.size[2])
    console = max(tv, key=lambda p: p.size[0] * p.size[1] * p.size[2])
    assert panel.size[0] < 0.025 and panel.pos[2] - panel.size[2] > _top(console) + 0.05
    hx, hy = FOOTPRINTS["washing_machine"]
    door = [p for p in BUILDERS["washing_machine"](hx, hy, red) if p.kind == "cylinder" and p.size[0] > hy * 0.4]
    assert door and all(p.euler == (0, 1.5708, 0) and p.pos[0] > hx for p in door)
    hx, hy = FOOTPRINTS["microwave"]
    window = [p for p in BUILDERS["microwave"](hx, hy, red) if p.pos[2] > 0.95 and p.size[1] > hy * 0.3
              and p.size[0] < 0.01]
    assert len(window) >= 2  # door and its window
    plant = BUILDERS["plant"](*FOOTPRINTS["plant"], COLORS["green"])
    leaves = max((p for p in plant if p.kind == "ellipsoid"), key=lambda p: p.size[0] * p.size[1] * p.size[2])
    assert leaves.rgb == COLORS["green"] and set(CATEGORY_COLORS["plant"]) <= {"green", "yellow", "red", "purple"}


def test_the_mini_recipes_apartments_hold_all_fourteen_categories() -> None:
    """The demo build names every category; washing machines stand in most apartments."""
    from navdata.plan import plan_units
    from navdata.recipe import load_recipe

    recipe = load_recipe(Path(__file__).resolve().parents[1] / "manifests" / "mini.yaml")
    layouts = [generate_layout(seed, recipe.scenes.to_scene_config())
               for seed in sorted({u.scene_seed for u in plan_units(recipe)})]
    assert {i.category for lay in layouts for i in lay.instances} == set(CATEGORIES)
    washers = [any(i.category == "washing_machine" for i in lay.instances) for lay in layouts]
    assert sum(washers) >= 0.7 * len(layouts)


# --- goals -----------------------------------------------------------------------------------------------------

def test_view_points_are_free_reachable_and_near_their_instance(scenes) -> None:
    total = with_views = 0
    for seed, b in scenes.items():
        grid = b.grids[CAMERA_PRESETS["habitat"].radius]
        reach = grid.largest_component()
        views = goal_instances(b.layout, grid, reach)
        total += len(b.layout.instances)
        with_views += len(views)
        for iid, cells in views.items():
            fp = b.layout.instance(iid).footprint
            assert reach[cells[:, 0], cells[:, 1]].all(), (seed, iid)
            for r, c in cells[:: max(1, len(cells) // 20)]:
                x, y = grid.point(int(r), int(c))
                dx = max(fp.x0 - x, 0.0, x - fp.x1)
                dy = max(fp.y0 - y, 0.0, y - fp.y1)
                assert math.hypot(dx, dy) <= VIEW_RADIUS + grid.res, (seed, iid, x, y)
    assert with_views >= 0.95 * total, f"only {with_views}/{total} instances can be goals"


@pytest.fixture(scope="module")
def goal_scenes():
    cfg = RolloutConfig(width=32, height=32)
    built = {seed: Scene.build(seed, rollout=cfg) for seed in GOAL_SEEDS}
    yield built, cfg
    for s in built.values():
        s.close()


@pytest.mark.parametrize("task", ["objectnav", "ovon", "imagenav"])
def test_goal_episodes_start_reachable_within_range(goal_scenes, task: str) -> None:
    built, cfg = goal_scenes
    splits = Counter()
    for seed, scene in built.items():
        for split in TASK_SPLITS[task]:
            for spec in make_specs(scene, task, 2, seed=5, cfg=cfg, task_split=split):
                splits[spec.task_split] += 1
                ids = spec.goal.instance_ids
                assert ids and set(ids) <= set(scene.views), (seed, spec.episode_id)
                cats = {scene.layout.instance(i).category for i in ids}
                assert cats == {spec.goal.category}
                if task == "objectnav":
                    assert spec.goal.category in OBJECTNAV_CATEGORIES
                elif task == "ovon":
                    assert spec.goal.category in (OVON_UNSEEN if split == "unseen" else OVON_SEEN)
                if spec.goal.kind == "category":  # every reachable instance of the category counts
                    assert set(ids) == {i for i in scene.views if scene.layout.instance(i).category in cats}
                else:
                    assert len(ids) == 1
                start = spec.start
                assert scene.reachable[scene.grid.cell(start.x, start.y)], (seed, spec.episode_id)
                fld = scene.grid.field(np.concatenate([scene.views[i] for i in ids]))
                d0 = scene.grid.distance(fld, start.x, start.y)
                assert math.isfinite(d0), (seed, spec.episode_id)
                assert MIN_START_DISTANCE - EPS <= d0 <= MAX_START_DISTANCE + EPS, (seed, spec.episode_id, d0)
                path = scene.grid.path(fld, start.x, start.y)
                assert len(path) >= 2
                end = scene.grid.cell(*path[-1])
                goal_cells = {tuple(c) for i in ids for c in scene.views[i]}
                assert tuple(end) in goal_cells
                assert spec.instruction.strip() and spec.goal.description.strip()
    assert set(splits) == set(TASK_SPLITS[task])


def test_tracking_episodes_start_reachable_and_people_walk_free_space(goal_scenes) -> None:
    built, cfg = goal_scenes
    for seed in GOAL_SEEDS[:3]:
        scene = built[seed]
        grid = scene.grid
        for split in TASK_SPLITS["track"]:
            for spec in make_specs(scene, "track", 1, seed=5, cfg=cfg, task_split=split):
                start = spec.start
                assert scene.reachable[grid.cell(start.x, start.y)]
                target = spec.people[0]
                assert target.role == "target" and spec.goal.instance_ids == ("person_0",)
                tx, ty = target.path[0, :2]
                fld = grid.field(np.array([grid.cell(float(tx), float(ty))]))
                assert math.isfinite(grid.distance(fld, start.x, start.y)), (seed, spec.episode_id)
                assert 2 <= len(target.path) <= cfg.max_track_steps
                for person in spec.people:
                    clear = np.array([grid.clearance[grid.cell(float(x), float(y))] for x, y in person.path[:, :2]])
                    assert clear.min() >= 0.8 * grid.radius, (seed, spec.episode_id, person.role, clear.min())
                    steps = np.linalg.norm(np.diff(person.path[:, :2], axis=0), axis=1)
                    assert steps.max() <= 1.0 * cfg.step_dt + 1e-6  # walking speed, no teleports
                roles = Counter(p.role for p in spec.people[1:])
                if split == "dt":
                    assert roles["distractor"] >= 1
                    assert all(p.shirt == target.shirt for p in spec.people if p.role == "distractor")
                if split != "at":
                    assert target.shirt in spec.instruction


def test_people_walk_between_waypoints_whose_fields_are_computed_once(goal_scenes) -> None:
    """A route's legs end at the scene's waypoints, each a shortest path down its waypoint's cached field; the
    waypoints are reachable cells drawn from the scene's seed, the same every time."""
    built, _ = goal_scenes
    scene = built[GOAL_SEEDS[0]]
    grid, waypoints = scene.grid, scene.waypoints
    assert len(waypoints) == WALK_WAYPOINTS and len({tuple(c) for c in waypoints.cells}) == len(waypoints)
    assert all(scene.reachable[r, c] for r, c in waypoints.cells)
    assert np.array_equal(Waypoints(grid, scene.reachable, WALK_WAYPOINTS, scene.seed).cells, waypoints.cells)
    assert not np.array_equal(Waypoints(grid, scene.reachable, WALK_WAYPOINTS, scene.seed + 1).cells, waypoints.cells)
    assert waypoints.field(3) is waypoints.field(3)  # computed once
    assert waypoints.field(3).distance[tuple(waypoints.cells[3])] == 0.0
    points = {waypoints.point(k) for k in range(len(waypoints))}
    start = grid.point(*(int(v) for v in np.argwhere(scene.reachable)[0]))
    legs = []
    for seed in range(4):  # a leg that would double back is not taken: a route may have fewer legs than asked
        route = _walk_path(np.random.default_rng(seed), grid, waypoints, start, legs=3)
        assert tuple(route[0]) == start and tuple(route[-1]) in points  # smoothing keeps a leg's endpoints
        legs.append(sum(tuple(p) in points for p in route[1:]))
    assert max(legs) >= 2, legs


# --- bad configuration -------------------------------------------------------------------------------------------

@pytest.mark.parametrize(("kwargs", "field"), [
    ({"min_rooms": 0}, "min_rooms"),
    ({"min_rooms": -3}, "min_rooms"),
    ({"min_rooms": 5, "max_rooms": 4}, "max_rooms"),
    ({"max_rooms": 40}, "max_rooms"),
    ({"room_min_size": -1.0}, "room_min_size"),
    ({"room_min_size": 0.0}, "room_min_size"),
    ({"room_max_size": -5.0}, "room_max_size"),
    ({"room_min_size": float("nan")}, "room_min_size"),
    ({"room_max_size": float("inf")}, "room_max_size"),
    ({"furniture_density": -0.5}, "furniture_density"),
])
def test_bad_scene_config_raises_naming_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        SceneConfig(**kwargs)


def test_good_scene_config_edges_are_accepted() -> None:
    SceneConfig(min_rooms=1, max_rooms=1)
    SceneConfig(min_rooms=12, max_rooms=12)
    SceneConfig(room_min_size=2.0, room_max_size=3.0, furniture_density=0.0)


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"camera": "fisheye"}, "camera"),
    ({"width": 0}, "width"),
    ({"height": 4096}, "height"),
    ({"step_spacing": -0.25}, "step_spacing"),
    ({"turn_step_deg": 0.0}, "turn_step_deg"),
    ({"horizon": 0}, "horizon"),
    ({"step_dt": -0.5}, "step_dt"),
    ({"max_steps": 1}, "max_steps"),
    ({"max_track_steps": 0}, "max_track_steps"),
    ({"track_speed": 0.0}, "track_speed"),
])
def test_bad_rollout_config_raises_naming_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        RolloutConfig(**kwargs)
