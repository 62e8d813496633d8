"""Procedural apartment layouts: rooms from a binary space partition, doorways, walls and furniture.

Pure geometry (numpy only): the same seed gives the same layout on every machine. Furniture footprints are
axis-aligned (yaw in multiples of 90 degrees), which makes "never intersects a wall or another piece" exact.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from sim.catalog import (
    AGAINST_WALL,
    BUILDERS,
    CATEGORY_COLORS,
    COLORS,
    FOOTPRINTS,
    ROOM_FURNITURE,
    Part,
)

WALL_THICKNESS = 0.1
WALL_HEIGHT = 2.6
GRID_RESOLUTION = 0.05
PASSAGE_RADIUS = 0.3  # furniture must leave every doorway reachable for a body this wide
# Robot radii (sim.mjcf.CAMERA_PRESETS; a test checks they agree) for which furniture may not wall off any pocket
# of floor: at each of these and at PASSAGE_RADIUS the space a disc fits in stays one connected region.
ROBOT_RADII = (0.18, 0.25)


@dataclass(frozen=True)
class SceneConfig:
    """How apartments are drawn. Bad values raise ValueError naming the field."""

    min_rooms: int = 3
    max_rooms: int = 8
    room_min_size: float = 2.6
    room_max_size: float = 5.5
    furniture_density: float = 1.0  # scales each category's chance of appearing

    def __post_init__(self) -> None:
        for name in ("room_min_size", "room_max_size", "furniture_density"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be a finite number, got {getattr(self, name)}")
        if self.min_rooms < 1:
            raise ValueError(f"min_rooms must be >= 1, got {self.min_rooms}")
        if self.max_rooms < self.min_rooms:
            raise ValueError(f"max_rooms ({self.max_rooms}) must be >= min_rooms ({self.min_rooms})")
        if self.max_rooms > 12:
            raise ValueError(f"max_rooms must be <= 12, got {self.max_rooms}")
        if self.room_min_size < 2.0:
            raise ValueError(f"room_min_size must be >= 2.0 m, got {self.room_min_size}")
        if self.room_max_size < 1.5 * self.room_min_size:
            raise ValueError(f"room_max_size ({self.room_max_size}) must be >= 1.5 x room_min_size")
        if not 0.0 <= self.furniture_density <= 2.0:
            raise ValueError(f"furniture_density must be in [0, 2], got {self.furniture_density}")


@dataclass(frozen=True)
class Rect:
    x0: float
    y0: float
    x1: float
    y1: float

    @property
    def width(self) -> float:
        return self.x1 - self.x0

    @property
    def depth(self) -> float:
        return self.y1 - self.y0

    @property
    def area(self) -> float:
        return self.width * self.depth

    @property
    def center(self) -> tuple[float, float]:
        return ((self.x0 + self.x1) / 2, (self.y0 + self.y1) / 2)

    def contains(self, x: float, y: float) -> bool:
        return self.x0 <= x <= self.x1 and self.y0 <= y <= self.y1

    def overlaps(self, other: Rect, margin: float = 0.0) -> bool:
        return not (self.x1 + margin <= other.x0 or other.x1 + margin <= self.x0
                    or self.y1 + margin <= other.y0 or other.y1 + margin <= self.y0)


@dataclass(frozen=True)
class Room:
    room_id: str
    room_type: str
    rect: Rect
    floor_rgb: tuple[float, float, float]
    floor_rgb2: tuple[float, float, float]
    wall_rgb: tuple[float, float, float]


@dataclass(frozen=True)
class Door:
    rooms: tuple[str, str]
    axis: str  # "x": the wall runs along x (door crossed in y); "y": wall runs along y
    center: tuple[float, float]
    width: float

    @property
    def rect(self) -> Rect:
        """The doorway's opening, one wall thick."""
        cx, cy = self.center
        half, t = self.width / 2, WALL_THICKNESS / 2
        if self.axis == "x":
            return Rect(cx - half, cy - t, cx + half, cy + t)
        return Rect(cx - t, cy - half, cx + t, cy + half)


@dataclass(frozen=True)
class Instance:
    instance_id: str
    category: str
    color: str
    room_id: str
    x: float
    y: float
    yaw: float  # multiple of pi/2: the direction the front faces
    footprint: Rect  # world-frame axis-aligned footprint
    size_word: str  # "small" | "" | "large"
    parts: tuple[Part, ...]
    height: float


@dataclass
class Layout:
    seed: int
    bounds: Rect
    rooms: list[Room]
    doors: list[Door]
    walls: list[Rect]  # wall boxes in plan view
    instances: list[Instance] = field(default_factory=list)

    def room_at(self, x: float, y: float) -> Room | None:
        for room in self.rooms:
            if room.rect.contains(x, y):
                return room
        return None

    def room(self, room_id: str) -> Room:
        return next(r for r in self.rooms if r.room_id == room_id)

    def instance(self, instance_id: str) -> Instance:
        return next(i for i in self.instances if i.instance_id == instance_id)

    def doors_of(self, room_id: str) -> list[Door]:
        return [d for d in self.doors if room_id in d.rooms]


def _snap(v: float, step: float = 0.1) -> float:
    return round(round(v / step) * step, 4)


def _partition(rng: np.random.Generator, n: int, cfg: SceneConfig) -> tuple[Rect, list[Rect], list[Rect]]:
    """Split a footprint into n rooms; return the bounds, the rooms and the split segments (internal walls)."""
    mean_side = (cfg.room_min_size + cfg.room_max_size) / 2
    for attempt in range(50):
        area = n * mean_side**2 * rng.uniform(0.8, 1.0) * (1 + 0.05 * attempt)
        aspect = rng.uniform(1.0, 1.7)
        w, h = _snap(np.sqrt(area * aspect)), _snap(np.sqrt(area / aspect))
        bounds = Rect(0.0, 0.0, w, h)
        rooms, splits = [bounds], []
        while len(rooms) < n:
            splittable = [r for r in sorted(rooms, key=lambda r: -r.area)
                          if max(r.width, r.depth) >= 2 * cfg.room_min_size]
            if not splittable:
                break
            rect = splittable[0]
            vertical = rect.width >= rect.depth if abs(rect.width - rect.depth) > 0.5 else rng.random() < 0.5
            if vertical and rect.width < 2 * cfg.room_min_size:
                vertical = False
            if not vertical and rect.depth < 2 * cfg.room_min_size:
                vertical = True
            lo, hi = (rect.x0, rect.x1) if vertical else (rect.y0, rect.y1)
            cut = _snap(rng.uniform(lo + cfg.room_min_size, hi - cfg.room_min_size))
            rooms.remove(rect)
            if vertical:
                rooms += [Rect(rect.x0, rect.y0, cut, rect.y1), Rect(cut, rect.y0, rect.x1, rect.y1)]
                splits.append(Rect(cut, rect.y0, cut, rect.y1))
            else:
                rooms += [Rect(rect.x0, rect.y0, rect.x1, cut), Rect(rect.x0, cut, rect.x1, rect.y1)]
                splits.append(Rect(rect.x0, cut, rect.x1, cut))
        if len(rooms) == n:
            return bounds, sorted(rooms, key=lambda r: (r.y0, r.x0)), splits
    raise ValueError(f"could not partition an apartment into {n} rooms")


def _shared_interval(a: Rect, b: Rect) -> tuple[str, float, float, float] | None:
    """(axis, fixed coordinate, lo, hi) of the wall two rooms share, or None."""
    if abs(a.x1 - b.x0) < 1e-6 or abs(b.x1 - a.x0) < 1e-6:
        x = a.x1 if abs(a.x1 - b.x0) < 1e-6 else a.x0
        lo, hi = max(a.y0, b.y0), min(a.y1, b.y1)
        return ("y", x, lo, hi) if hi - lo > 0 else None
    if abs(a.y1 - b.y0) < 1e-6 or abs(b.y1 - a.y0) < 1e-6:
        y = a.y1 if abs(a.y1 - b.y0) < 1e-6 else a.y0
        lo, hi = max(a.x0, b.x0), min(a.x1, b.x1)
        return ("x", y, lo, hi) if hi - lo > 0 else None
    return None


def _doors(rng: np.random.Generator, rooms: list[Rect], ids: list[str]) -> list[Door]:
    """A random spanning tree of the adjacency graph plus a few loops, one doorway per edge."""
    edges = []
    for i in range(len(rooms)):
        for j in range(i + 1, len(rooms)):
            shared = _shared_interval(rooms[i], rooms[j])
            if shared and shared[3] - shared[2] >= 1.5:
                edges.append((i, j, shared))
    order = rng.permutation(len(edges))
    parent = list(range(len(rooms)))

    def find(k: int) -> int:
        while parent[k] != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    chosen = []
    for e in order:
        i, j, shared = edges[e]
        if find(i) != find(j):
            parent[find(i)] = find(j)
            chosen.append(edges[e])
        elif rng.random() < 0.25:
            chosen.append(edges[e])
    if len({find(k) for k in range(len(rooms))}) != 1:
        raise ValueError("rooms are not all connected")
    doors = []
    for i, j, (axis, fixed, lo, hi) in sorted(chosen, key=lambda e: (e[0], e[1])):
        # a shared wall may be only 1.5 m long: keep 0.25 m of wall either side of the opening
        width = min(_snap(rng.uniform(0.9, 1.1)), math.floor((hi - lo - 0.5) * 10 + 1e-6) / 10)
        a, b = lo + 0.25 + width / 2, hi - 0.25 - width / 2
        c = _snap(rng.uniform(a, max(a, b)))  # max(): a == b up to rounding on the shortest shared walls
        center = (c, fixed) if axis == "x" else (fixed, c)
        doors.append(Door((ids[i], ids[j]), axis, center, width))
    return doors


def _walls(bounds: Rect, splits: list[Rect], doors: list[Door]) -> list[Rect]:
    """Wall boxes: the outline and every split line, with the doorways cut out."""
    t = WALL_THICKNESS / 2
    outline = [Rect(bounds.x0, bounds.y0, bounds.x1, bounds.y0), Rect(bounds.x0, bounds.y1, bounds.x1, bounds.y1),
               Rect(bounds.x0, bounds.y0, bounds.x0, bounds.y1), Rect(bounds.x1, bounds.y0, bounds.x1, bounds.y1)]
    walls = []
    for line in outline + splits:
        along_x = abs(line.y0 - line.y1) < 1e-9
        lo, hi = (line.x0, line.x1) if along_x else (line.y0, line.y1)
        fixed = line.y0 if along_x else line.x0
        cuts = sorted(
            (c - d.width / 2, c + d.width / 2)
            for d in doors
            if (d.axis == "x") == along_x and abs((d.center[1] if along_x else d.center[0]) - fixed) < 1e-6
            for c in [d.center[0] if along_x else d.center[1]]
            if lo <= c <= hi
        )
        start = lo - t
        for a, b in [*cuts, (hi + t, hi + t)]:
            if a - start > 1e-6:
                walls.append(Rect(start, fixed - t, a, fixed + t) if along_x else Rect(fixed - t, start, fixed + t, a))
            start = b
    return walls


def _room_types(rng: np.random.Generator, rooms: list[Rect]) -> list[str]:
    """Largest room is the living room, smallest the bathroom, long thin ones corridors, the rest drawn."""
    n = len(rooms)
    by_area = sorted(range(n), key=lambda k: rooms[k].area)
    types = [""] * n
    types[by_area[-1]] = "living_room"
    if n >= 3:
        types[by_area[0]] = "bathroom"
    others = ["kitchen", "bedroom", "office", "bedroom", "office", "kitchen", "bedroom", "bathroom"]
    rest = others[1:]
    rng.shuffle(rest)  # every apartment of 3+ rooms gets a kitchen; the other rooms are drawn in a seeded order
    queue = itertools.cycle([others[0], *rest])  # cycles for apartments of more than ten rooms
    for k in range(n):
        if types[k]:
            continue
        r = rooms[k]
        elongated = max(r.width, r.depth) / min(r.width, r.depth) >= 1.9
        types[k] = "corridor" if elongated and n >= 5 and "corridor" not in types else next(queue)
    return types


def rasterize(rects: list[Rect], bounds: Rect, resolution: float = GRID_RESOLUTION) -> np.ndarray:
    """Boolean grid (rows = y, cols = x) marking every cell whose centre lies inside one of the rects."""
    h = int(round(bounds.depth / resolution))
    w = int(round(bounds.width / resolution))
    grid = np.zeros((h, w), dtype=bool)
    for r in rects:
        r0, r1, c0, c1 = _cell_span(r, bounds, resolution, grid.shape)
        grid[r0:r1, c0:c1] = True
    return grid


def _cell_span(r: Rect, bounds: Rect, resolution: float, shape: tuple[int, int]) -> tuple[int, int, int, int]:
    """(first row, end row, first col, end col) of the cells whose centres lie inside `r`, clipped to the grid (a
    rect wholly off the grid spans nothing: a negative end would slice from the far side)."""
    c0 = max(0, int(np.ceil((r.x0 - bounds.x0) / resolution - 0.5)))
    c1 = max(0, min(shape[1], int(np.floor((r.x1 - bounds.x0) / resolution - 0.5)) + 1))
    r0 = max(0, int(np.ceil((r.y0 - bounds.y0) / resolution - 0.5)))
    r1 = max(0, min(shape[0], int(np.floor((r.y1 - bounds.y0) / resolution - 0.5)) + 1))
    return r0, r1, c0, c1


class _Clearance:
    """Metres from each cell to the nearest obstacle placed so far, exact up to the largest radius `_connected`
    tests (beyond it a cell only ever reads as clear).

    A footprint brings obstacles nearer only within that radius of itself, so trying one re-measures a window
    around it instead of the whole grid (a full distance transform per try was most of a layout's cost)."""

    REACH = max(PASSAGE_RADIUS, *ROBOT_RADII)

    def __init__(self, obstacles: np.ndarray, bounds: Rect) -> None:
        self.bounds = bounds
        self.metres = ndimage.distance_transform_edt(~obstacles) * GRID_RESOLUTION

    def with_footprint(self, fp: Rect) -> np.ndarray:
        """The clearance once `fp` is an obstacle too (a new array)."""
        metres = self.metres.copy()
        h, w = metres.shape
        r0, r1, c0, c1 = _cell_span(fp, self.bounds, GRID_RESOLUTION, (h, w))
        if r0 < r1 and c0 < c1:
            m = math.ceil(self.REACH / GRID_RESOLUTION) + 1
            wr0, wr1, wc0, wc1 = max(0, r0 - m), min(h, r1 + m), max(0, c0 - m), min(w, c1 + m)
            clear = np.ones((wr1 - wr0, wc1 - wc0), dtype=bool)
            clear[r0 - wr0:r1 - wr0, c0 - wc0:c1 - wc0] = False
            window = metres[wr0:wr1, wc0:wc1]
            np.minimum(window, ndimage.distance_transform_edt(clear) * GRID_RESOLUTION, out=window)
        return metres


def _connected(clearance: np.ndarray, probes: list[tuple[int, int]]) -> bool:
    """True when every probe cell lies in one component of the space a PASSAGE_RADIUS disc fits in, and that
    space, as well as the space each of ROBOT_RADII fits in, is one 4-connected region (no cut-off pockets).

    `clearance` is metres to the nearest obstacle (`_Clearance`); the test is the one `sim.planning.NavGrid`
    makes, so a grid built with one of these radii has every free cell reachable."""
    for radius in (PASSAGE_RADIUS, *ROBOT_RADII):
        _, n = ndimage.label(clearance > radius)
        if n != 1:
            return False
    return all(clearance[r, c] > PASSAGE_RADIUS for r, c in probes)


def _footprint(x: float, y: float, yaw: float, hx: float, hy: float) -> Rect:
    quarter = int(round(yaw / (np.pi / 2))) % 2
    ex, ey = (hy, hx) if quarter else (hx, hy)
    return Rect(x - ex, y - ey, x + ex, y + ey)


def _place_furniture(rng: np.random.Generator, cfg: SceneConfig, bounds: Rect, rooms: list[Room],
                     doors: list[Door], walls: list[Rect]) -> list[Instance]:
    keep_out = []  # in front of and behind each doorway, so furniture never blocks one
    for d in doors:
        cx, cy = d.center
        half = d.width / 2 + 0.25
        keep_out.append(Rect(cx - half, cy - 1.0, cx + half, cy + 1.0) if d.axis == "x"
                        else Rect(cx - 1.0, cy - half, cx + 1.0, cy + half))
    clearance = _Clearance(rasterize(walls, bounds), bounds)
    probes = []
    for d in doors:  # a cell on each side of every doorway must stay connected
        cx, cy = d.center
        for s in (-0.5, 0.5):
            px, py = (cx, cy + s) if d.axis == "x" else (cx + s, cy)
            probes.append((int((py - bounds.y0) / GRID_RESOLUTION), int((px - bounds.x0) / GRID_RESOLUTION)))
    counters: dict[str, int] = {}
    placed: list[Instance] = []
    t = WALL_THICKNESS / 2
    for room in rooms:
        inner = Rect(room.rect.x0 + t + 0.02, room.rect.y0 + t + 0.02, room.rect.x1 - t - 0.02, room.rect.y1 - t - 0.02)
        for category, prob, max_count in ROOM_FURNITURE[room.room_type]:
            if rng.random() >= min(1.0, prob * cfg.furniture_density):
                continue
            for _ in range(int(rng.integers(1, max_count + 1))):
                inst = _try_place(rng, category, room, inner, keep_out, placed, clearance, probes, counters)
                if inst is not None:
                    placed.append(inst)
    return placed


def _try_place(rng, category, room, inner, keep_out, placed, clearance, probes, counters):
    scale = float(rng.uniform(0.82, 1.22))
    hx, hy = (v * scale for v in FOOTPRINTS[category])
    for _ in range(40):
        if category in AGAINST_WALL or rng.random() < 0.5:
            side = int(rng.integers(4))  # 0: south wall, 1: east, 2: north, 3: west; front faces inward
            yaw = (np.pi / 2, np.pi, -np.pi / 2, 0.0)[side]
            along = (inner.x0 + hy, inner.x1 - hy) if side in (0, 2) else (inner.y0 + hy, inner.y1 - hy)
            if along[0] >= along[1]:
                continue
            a = float(rng.uniform(*along))
            x, y = ((a, inner.y0 + hx), (inner.x1 - hx, a), (a, inner.y1 - hx), (inner.x0 + hx, a))[side]
        else:
            yaw = float(rng.integers(4)) * np.pi / 2 - np.pi / 2
            x = float(rng.uniform(inner.x0 + 0.7, inner.x1 - 0.7))
            y = float(rng.uniform(inner.y0 + 0.7, inner.y1 - 0.7))
        fp = _footprint(x, y, yaw, hx, hy)
        if not (inner.x0 <= fp.x0 and fp.x1 <= inner.x1 and inner.y0 <= fp.y0 and fp.y1 <= inner.y1):
            continue
        if any(fp.overlaps(k) for k in keep_out) or any(fp.overlaps(p.footprint, 0.12) for p in placed):
            continue
        trial = clearance.with_footprint(fp)
        if not _connected(trial, probes):
            continue
        clearance.metres = trial
        color = str(rng.choice(CATEGORY_COLORS[category]))
        index = counters.get(category, 0)
        counters[category] = index + 1
        parts = BUILDERS[category](hx, hy, COLORS[color])
        height = max(p.pos[2] + (p.size[-1] if p.kind != "sphere" else p.size[0]) for p in parts)
        size_word = "small" if scale < 0.92 else "large" if scale > 1.12 else ""
        return Instance(f"{category}_{index}", category, color, room.room_id, x, y, yaw, fp, size_word,
                        tuple(parts), float(height))
    return None


FLOOR_PALETTE = ((0.62, 0.46, 0.30), (0.75, 0.62, 0.45), (0.55, 0.55, 0.55), (0.80, 0.78, 0.72),
                 (0.45, 0.32, 0.22), (0.70, 0.70, 0.75), (0.60, 0.50, 0.42))
WALL_PALETTE = ((0.90, 0.88, 0.82), (0.80, 0.86, 0.90), (0.88, 0.82, 0.74), (0.82, 0.88, 0.80),
                (0.93, 0.90, 0.92), (0.78, 0.78, 0.82), (0.92, 0.85, 0.70))


def generate_layout(seed: int, cfg: SceneConfig | None = None) -> Layout:
    """The apartment for `seed`: rooms, doorways, walls and furniture, all from one seeded generator."""
    cfg = cfg or SceneConfig()
    rng = np.random.default_rng([seed, 7919])
    n = int(rng.integers(cfg.min_rooms, cfg.max_rooms + 1))
    bounds, rects, splits = _partition(rng, n, cfg)
    types = _room_types(rng, rects)
    counts: dict[str, int] = {}
    rooms = []
    for rect, room_type in zip(rects, types, strict=True):
        k = counts.get(room_type, 0)
        counts[room_type] = k + 1
        floor = FLOOR_PALETTE[int(rng.integers(len(FLOOR_PALETTE)))]
        floor2 = tuple(float(np.clip(c * rng.uniform(0.8, 0.92), 0, 1)) for c in floor)
        wall = WALL_PALETTE[int(rng.integers(len(WALL_PALETTE)))]
        rooms.append(Room(f"{room_type}_{k}", room_type, rect, floor, floor2, wall))  # type: ignore[arg-type]
    ids = [r.room_id for r in rooms]
    doors = _doors(rng, rects, ids)
    walls = _walls(bounds, splits, doors)
    layout = Layout(seed, bounds, rooms, doors, walls)
    layout.instances = _place_furniture(rng, cfg, bounds, rooms, doors, walls)
    return layout
