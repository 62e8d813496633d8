"""A top-down plan of an apartment: rooms, labelled furniture, doorways, paths and poses.

Pure drawing (numpy + OpenCV, no MuJoCo): the audit draws maps from scene seeds with it, and `sim.scene_sheet`
sets an episode's egocentric frames beside one. Images are RGB uint8 throughout; the plan is drawn with +y
pointing up (rows flipped), like an architect's plan.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from sim.catalog import COLORS, ROOM_NAMES
from sim.layout import Layout, Rect, Room
from sim.planning import arc_lengths
from sim.records import Pose

RGB = tuple[int, int, int]

FONT = cv2.FONT_HERSHEY_SIMPLEX
FONT_BOLD = cv2.FONT_HERSHEY_DUPLEX
AA = cv2.LINE_AA
SHIFT = 4  # sub-pixel bits for polygon and line coordinates
SUB = 1 << SHIFT

# Palette (RGB). The path blue, goal magenta and marker colours stay clear of every furniture colour.
BACKGROUND: RGB = (246, 245, 241)
OUTSIDE: RGB = (226, 224, 218)
WALL: RGB = (48, 48, 54)
TEXT: RGB = (34, 34, 38)
MUTED: RGB = (105, 105, 112)
ROOM_TEXT: RGB = (70, 62, 56)
PATH_RGB: RGB = (22, 104, 232)
PATH_CASING: RGB = (255, 255, 255)
START_RGB: RGB = (28, 160, 72)
STOP_RGB: RGB = (214, 38, 38)
GOAL_RGB: RGB = (236, 0, 160)
VIEW_RGB: RGB = (22, 104, 232)
VISIBLE_RGB: RGB = (28, 150, 70)
PERSON_RGB: RGB = (150, 60, 200)

MAP_MARGIN = 22  # pixels of plan-coloured border around the apartment, room for labels near outer walls
LABEL_SCALE = 0.42
ROOM_SCALE = 0.62
LEGEND_SCALE = 0.45

SHORT_NAMES = {
    "tv_monitor": "tv", "refrigerator": "fridge", "washing_machine": "washer", "trash_bin": "bin",
    "bookshelf": "shelf", "microwave": "microwave",
}


@dataclass(frozen=True)
class Track:
    """A person's walk to draw on the plan: (N, 2+) world points, a colour and an optional end label."""

    xy: np.ndarray
    rgb: RGB = PERSON_RGB
    label: str = ""


@dataclass(frozen=True)
class MapFrame:
    """World metres <-> plan pixels. Column grows with x; row grows as y falls (y points up)."""

    bounds: Rect
    scale: float  # pixels per metre
    left: int
    top: int

    def to_px(self, x: float, y: float) -> tuple[float, float]:
        return (self.left + (x - self.bounds.x0) * self.scale, self.top + (self.bounds.y1 - y) * self.scale)

    def to_int(self, x: float, y: float) -> tuple[int, int]:
        px, py = self.to_px(x, y)
        return int(round(px)), int(round(py))

    def rect_px(self, r: Rect) -> tuple[int, int, int, int]:
        """(col0, row0, col1, row1) of a world rectangle, inclusive-exclusive, rows top to bottom."""
        c0, r1 = self.to_px(r.x0, r.y0)
        c1, r0 = self.to_px(r.x1, r.y1)
        return int(round(c0)), int(round(r0)), int(round(c1)), int(round(r1))

    @property
    def plan_size(self) -> tuple[int, int]:
        """(width, height) in pixels of the apartment itself, margins excluded."""
        return int(math.ceil(self.bounds.width * self.scale)), int(math.ceil(self.bounds.depth * self.scale))


@dataclass(frozen=True)
class Label:
    """A placed text label: its text, its box (col0, row0, col1, row1) and the point it names."""

    text: str
    box: tuple[int, int, int, int]
    anchor: tuple[int, int]
    kind: str  # "room" | "instance" | "person"
    key: str  # room_id, instance_id, or the index into `people`


def map_frame(layout: Layout, scale_px_per_m: float = 60) -> MapFrame:
    if not scale_px_per_m > 0:
        raise ValueError(f"scale_px_per_m must be positive, got {scale_px_per_m}")
    return MapFrame(layout.bounds, float(scale_px_per_m), MAP_MARGIN, MAP_MARGIN)


def world_to_pixel(layout: Layout, x: float, y: float, scale_px_per_m: float = 60) -> tuple[int, int]:
    """(col, row) of world point (x, y) in the image `draw_map` returns for the same layout and scale."""
    return map_frame(layout, scale_px_per_m).to_int(x, y)


def floor_color(room: Room) -> RGB:
    """The plan colour of a room's floor: its floor colour, lightened so labels and furniture stand out."""
    return _rgb255(tuple(0.45 * c + 0.55 for c in room.floor_rgb))


def instance_color(color_name: str) -> RGB:
    return _rgb255(COLORS[color_name])


def short_label(instance_id: str, category: str) -> str:
    """'chair_0' stays; long category names shorten ('tv_monitor_1' -> 'tv_1')."""
    suffix = instance_id[len(category):] if instance_id.startswith(category) else ""
    return f"{SHORT_NAMES.get(category, category)}{suffix}" if suffix else instance_id


def room_names(layout: Layout) -> dict[str, str]:
    """room_id -> display name: 'kitchen', or 'bedroom 1' / 'bedroom 2' when a type repeats."""
    counts: dict[str, int] = {}
    for room in layout.rooms:
        counts[room.room_type] = counts.get(room.room_type, 0) + 1
    out, seen = {}, {}
    for room in layout.rooms:
        name = ROOM_NAMES.get(room.room_type, room.room_type.replace("_", " "))
        if counts[room.room_type] > 1:
            seen[room.room_type] = seen.get(room.room_type, 0) + 1
            name = f"{name} {seen[room.room_type]}"
        out[room.room_id] = name
    return out


# --- low-level drawing ----------------------------------------------------------------------------------------
def _rgb255(rgb) -> RGB:
    return tuple(int(round(255 * float(np.clip(c, 0.0, 1.0)))) for c in rgb)  # type: ignore[return-value]


def _shade(rgb: RGB, factor: float) -> RGB:
    return tuple(int(np.clip(c * factor, 0, 255)) for c in rgb)  # type: ignore[return-value]


def _luma(rgb: RGB) -> float:
    return 0.299 * rgb[0] + 0.587 * rgb[1] + 0.114 * rgb[2]


def _fx(v: float) -> int:
    return int(round(v * SUB))


def _pts(points) -> np.ndarray:
    return np.round(np.asarray(points, dtype=np.float64) * SUB).astype(np.int32).reshape(-1, 1, 2)


def text_size(text: str, scale: float, thickness: int = 1, font: int = FONT) -> tuple[int, int, int]:
    (w, h), base = cv2.getTextSize(text, font, scale, thickness)
    return w, h, base


def put_text(img: np.ndarray, text: str, org: tuple[int, int], scale: float, rgb: RGB, thickness: int = 1,
         font: int = FONT, halo: RGB | None = None) -> None:
    """Anti-aliased text with its baseline at org; a halo (outline) keeps it legible over busy ground."""
    if halo is not None:
        cv2.putText(img, text, org, font, scale, halo, thickness + 3, AA)
    cv2.putText(img, text, org, font, scale, rgb, thickness, AA)


def _blend_rect(img: np.ndarray, box: tuple[int, int, int, int], rgb: RGB, alpha: float) -> None:
    c0, r0, c1, r1 = box
    c0, r0 = max(c0, 0), max(r0, 0)
    c1, r1 = min(c1, img.shape[1]), min(r1, img.shape[0])
    if c1 <= c0 or r1 <= r0:
        return
    region = img[r0:r1, c0:c1].astype(np.float32)
    img[r0:r1, c0:c1] = (region * (1 - alpha) + np.array(rgb, np.float32) * alpha + 0.5).astype(np.uint8)


def _polyline(img: np.ndarray, points: np.ndarray, rgb: RGB, thickness: int) -> None:
    if len(points) >= 2:
        cv2.polylines(img, [_pts(points)], False, rgb, thickness, AA, SHIFT)


def _dashed(img: np.ndarray, points: np.ndarray, rgb: RGB, thickness: int, dash: float = 10.0,
            gap: float = 7.0) -> None:
    """A dashed polyline in pixel coordinates, dashes measured along the line."""
    if len(points) < 2:
        return
    s = arc_lengths(points)
    if s[-1] <= 0:
        return
    period = dash + gap
    start = 0.0
    while start < s[-1]:
        end = min(start + dash, s[-1])
        ts = np.concatenate([[start], s[(s > start) & (s < end)], [end]])
        pts = np.stack([np.interp(ts, s, points[:, 0]), np.interp(ts, s, points[:, 1])], axis=1)
        _polyline(img, pts, rgb, thickness)
        start += period


def circle(img: np.ndarray, center: tuple[float, float], radius: float, rgb: RGB, thickness: int = -1) -> None:
    cv2.circle(img, (_fx(center[0]), _fx(center[1])), _fx(radius), rgb, thickness, AA, SHIFT)


def _arrow_head(img: np.ndarray, tip: tuple[float, float], angle: float, size: float, rgb: RGB) -> None:
    """A filled triangle pointing along `angle` (image radians: x right, y down) with its tip at `tip`."""
    back = np.array([math.cos(angle), math.sin(angle)])
    side = np.array([-back[1], back[0]])
    t = np.array(tip)
    tri = [t, t - size * back + 0.6 * size * side, t - size * back - 0.6 * size * side]
    cv2.fillPoly(img, [_pts(tri)], rgb, AA, SHIFT)


def _octagon(center: tuple[float, float], radius: float) -> np.ndarray:
    a = np.arange(8) * math.pi / 4 + math.pi / 8
    return np.stack([center[0] + radius * np.cos(a), center[1] + radius * np.sin(a)], axis=1)


def _as_xy(path) -> np.ndarray:
    arr = np.asarray(path, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] < 2:
        raise ValueError(f"a path must be an (N, 2) or (N, 3) array of world points, got shape {arr.shape}")
    return arr


def _pose_tuple(p) -> tuple[float, float, float]:
    if isinstance(p, Pose):
        return p.as_tuple()
    x, y, *rest = p
    return float(x), float(y), float(rest[0]) if rest else 0.0


# --- label placement ------------------------------------------------------------------------------------------
class _Placer:
    """Greedy label placement: boxes never overlap each other or leave the image; other clutter costs."""

    def __init__(self, shape: tuple[int, int]):
        self.h, self.w = shape
        self.taken = np.zeros(shape, dtype=bool)
        self.cost = np.zeros(shape, dtype=np.float32)
        self.extra = None  # optional callable(box) -> additional cost

    def add_cost(self, box: tuple[int, int, int, int], value: float) -> None:
        c0, r0, c1, r1 = self._clip(box)
        if c1 > c0 and r1 > r0:
            self.cost[r0:r1, c0:c1] = np.maximum(self.cost[r0:r1, c0:c1], value)

    def add_cost_mask(self, mask: np.ndarray, value: float) -> None:
        self.cost[mask] = np.maximum(self.cost[mask], value)

    def _clip(self, box):
        c0, r0, c1, r1 = box
        return max(c0, 0), max(r0, 0), min(c1, self.w), min(r1, self.h)

    def score(self, box: tuple[int, int, int, int]) -> float | None:
        c0, r0, c1, r1 = box
        if c0 < 1 or r0 < 1 or c1 > self.w - 1 or r1 > self.h - 1:
            return None
        if self.taken[r0:r1, c0:c1].any():
            return None
        return float(self.cost[r0:r1, c0:c1].mean()) + (self.extra(box) if self.extra else 0.0)

    def place(self, candidates: list[tuple[int, int, int, int]], pad: int = 2) -> tuple[int, int, int, int]:
        """The cheapest candidate (earlier ones win ties, with a small penalty for rank); marks it taken."""
        best, best_cost = None, math.inf
        for rank, box in enumerate(candidates):
            s = self.score(box)
            if s is None:
                continue
            s += 0.02 * rank
            if s < best_cost:
                best, best_cost = box, s
        if best is None:  # everything collides: fall back to the first candidate, clamped into the image
            c0, r0, c1, r1 = candidates[0]
            dx = max(0, 1 - c0) - max(0, c1 - (self.w - 1))
            dy = max(0, 1 - r0) - max(0, r1 - (self.h - 1))
            best = (c0 + dx, r0 + dy, c1 + dx, r1 + dy)
        c0, r0, c1, r1 = self._clip((best[0] - pad, best[1] - pad, best[2] + pad, best[3] + pad))
        self.taken[r0:r1, c0:c1] = True
        return best


def _label_candidates(fp: tuple[int, int, int, int], w: int, h: int, fits_inside: bool
                      ) -> list[tuple[int, int, int, int]]:
    """Boxes of size (w, h) around a footprint box: inside if it fits, then the four sides, then further out."""
    c0, r0, c1, r1 = fp
    cx, cy = (c0 + c1) // 2, (r0 + r1) // 2
    out = []
    if fits_inside:
        out.append((cx - w // 2, cy - h // 2, cx - w // 2 + w, cy - h // 2 + h))
    for gap in (3, 3 + h + 4, 3 + 2 * (h + 4)):
        gx = gap + (w // 3 if gap > 3 else 0)
        for x in (cx - w // 2, c0, c1 - w):  # above and below: centred, then flush left / right
            out += [(x, r0 - gap - h, x + w, r0 - gap), (x, r1 + gap, x + w, r1 + gap + h)]
        for y in (cy - h // 2, r0, r1 - h):  # right and left: centred, then flush top / bottom
            out += [(c1 + gx, y, c1 + gx + w, y + h), (c0 - gx - w, y, c0 - gx, y + h)]
        out += [
            (c1 + gap, r0 - gap - h, c1 + gap + w, r0 - gap),  # above right
            (c0 - gap - w, r0 - gap - h, c0 - gap, r0 - gap),  # above left
            (c1 + gap, r1 + gap, c1 + gap + w, r1 + gap + h),  # below right
            (c0 - gap - w, r1 + gap, c0 - gap, r1 + gap + h),  # below left
        ]
    if not fits_inside:
        out.append((cx - w // 2, cy - h // 2, cx - w // 2 + w, cy - h // 2 + h))  # last resort: on top
    return out


def _label_box_size(text: str, scale: float, thickness: int = 1) -> tuple[int, int]:
    w, h, base = text_size(text, scale, thickness)
    return w + 8, h + base + 5


def place_labels(layout: Layout, scale_px_per_m: float = 60, paths: Sequence = (), poses: Sequence = (),
                 highlight: Sequence[str] = (), people: Sequence[Track] = (), hfov_deg: float = 79.0) -> list[Label]:
    """Where `draw_map` puts room names and furniture labels, given what else is drawn (deterministic).

    Labels never overlap one another and stay inside the image; they keep off paths, markers, furniture and
    walls where they can.
    """
    frame = map_frame(layout, scale_px_per_m)
    shape = _map_shape(frame, _legend_entries(paths, poses, highlight, people))
    placer = _Placer(shape)
    pw, ph = frame.plan_size
    outside = np.ones(shape, dtype=bool)
    outside[frame.top:frame.top + ph, frame.left:frame.left + pw] = False
    placer.add_cost_mask(outside, 0.6)
    for wall in layout.walls:
        placer.add_cost(frame.rect_px(wall), 0.8)
    fps = {i.instance_id: frame.rect_px(i.footprint) for i in layout.instances}
    for box in fps.values():
        placer.add_cost(box, 3.0)
    wedge_mask = np.zeros(shape, dtype=np.uint8)
    for wedge in _wedges(frame, poses, hfov_deg):
        cv2.fillPoly(wedge_mask, [_pts(wedge)], 1, AA, SHIFT)
    placer.add_cost_mask(wedge_mask > 0, 1.0)
    line_mask = np.zeros(shape, dtype=np.uint8)
    for path in paths:
        px = _path_px(frame, path)
        _polyline(line_mask, px, 1, 11)
        for end in (px[0], px[-1]):
            circle(line_mask, end, 14, 1)
    for point, badge in _badges(frame, poses, paths):
        circle(line_mask, badge, 12, 1)
        _polyline(line_mask, np.array([point, badge]), 1, 3)
    for person in people:
        px = _path_px(frame, person.xy)
        _polyline(line_mask, px, 1, 7)
    goal_ids = set(highlight)
    for inst in layout.instances:
        if inst.instance_id in goal_ids:
            c0, r0, c1, r1 = frame.rect_px(inst.footprint)
            cv2.rectangle(line_mask, (c0 - 6, r0 - 6), (c1 + 5, r1 + 5), 1, 5)
    placer.add_cost_mask(line_mask > 0, 12.0)

    room_map = np.full(shape, -1, dtype=np.int16)  # which room each pixel shows, so labels stay in their room
    for k, room in enumerate(layout.rooms):
        c0, r0, c1, r1 = frame.rect_px(room.rect)
        room_map[max(r0, 0):r1, max(c0, 0):c1] = k
    room_index = {room.room_id: k for k, room in enumerate(layout.rooms)}
    labels: list[Label] = []
    names = room_names(layout)
    for room in layout.rooms:
        text = names[room.room_id]
        w, h, base = text_size(text, ROOM_SCALE, 2, FONT_BOLD)
        w, h = w + 6, h + base + 6
        c0, r0, c1, r1 = frame.rect_px(room.rect)
        cx, cy = (c0 + c1) // 2, (r0 + r1) // 2
        cands = []
        step = max(6, int(0.25 * frame.scale))
        for dy in range(0, (r1 - r0) // 2, step):
            for dx in range(0, (c1 - c0) // 2, step):
                for sx, sy in ((1, 1), (-1, 1), (1, -1), (-1, -1)):
                    bx, by = cx + sx * dx - w // 2, cy + sy * dy - h // 2
                    if bx >= c0 + 6 and by >= r0 + 6 and bx + w <= c1 - 6 and by + h <= r1 - 6:
                        cands.append((dx * dx + dy * dy, (bx, by, bx + w, by + h)))
        cands.sort(key=lambda t: t[0])
        boxes = [b for _, b in cands] or [(cx - w // 2, cy - h // 2, cx - w // 2 + w, cy - h // 2 + h)]
        # the rank penalty only breaks near-ties: a room name leaves the centre to dodge any clutter at all
        box = _place_ranked(placer, boxes, 0.5 / max(1, len(boxes)), weight=4.0)
        labels.append(Label(text, box, (cx, cy), "room", room.room_id))
    for k, person in enumerate(people):  # a walk's label goes by its end point
        if not person.label:
            continue
        end = _path_px(frame, person.xy)[-1]
        w, h = _label_box_size(person.label, LABEL_SCALE)
        e = (int(end[0]) - 6, int(end[1]) - 6, int(end[0]) + 6, int(end[1]) + 6)
        box = placer.place(_label_candidates(e, w, h, False)[:-1])
        labels.append(Label(person.label, box, (int(end[0]), int(end[1])), "person", str(k)))
    order = sorted(layout.instances, key=lambda i: (i.footprint.area, i.instance_id))  # small pieces first
    for inst in order:
        text = short_label(inst.instance_id, inst.category)
        w, h = _label_box_size(text, LABEL_SCALE)
        fp = fps[inst.instance_id]
        tick = 2 * (_tick_size(fp) + 3)  # room left for the front tick at either end
        along_x = abs(math.cos(inst.yaw)) > 0.5
        fits = (fp[2] - fp[0]) >= w + (tick if along_x else 4) and (fp[3] - fp[1]) >= h + (4 if along_x else tick)
        region = (slice(max(fp[1], 0), fp[3]), slice(max(fp[0], 0), fp[2]))
        saved = placer.cost[region].copy()
        if fits:  # a label inside its own (big) piece hides nothing else
            placer.cost[region] = np.maximum(saved - 3.0, 0.0)
        own = room_index.get(inst.room_id, -2)
        placer.extra = lambda b, own=own: 2.0 * float(np.mean(room_map[b[1]:b[3], b[0]:b[2]] != own))
        grow = 7 if inst.instance_id in goal_ids else 0  # clear of the goal outline
        ring = (fp[0] - grow, fp[1] - grow, fp[2] + grow, fp[3] + grow)
        box = placer.place(_label_candidates(ring, w, h, fits))
        placer.extra = None
        placer.cost[region] = saved
        labels.append(Label(text, box, ((fp[0] + fp[2]) // 2, (fp[1] + fp[3]) // 2), "instance", inst.instance_id))
    return labels


def _place_ranked(placer: _Placer, boxes, rank_cost: float, weight: float = 1.0) -> tuple[int, int, int, int]:
    best, best_cost = None, math.inf
    for rank, box in enumerate(boxes):
        s = placer.score(box)
        if s is not None and weight * s + rank_cost * rank < best_cost:
            best, best_cost = box, weight * s + rank_cost * rank
    return placer.place([best if best is not None else boxes[0]], pad=0)


# --- the map --------------------------------------------------------------------------------------------------
def _legend_entries(paths, poses, highlight, people) -> list[str]:
    out = []
    if len(paths):
        out += ["path", "start", "stop"]
    if len(highlight):
        out.append("goal")
    if len(poses):
        out.append("frame")
    if len(people):
        out.append("person")
    return out


LEGEND_TEXT = {"path": "expert path", "start": "start", "stop": "stop", "goal": "goal object",
               "frame": "frame + view", "person": "person walk"}
BOTTOM_STRIP = 34  # pixels under the apartment for the scale bar and the first legend row
LEGEND_ROW = 26


def _bottom_layout(width: int, frame: MapFrame, entries: list[str]) -> tuple[list[tuple[str, int, int]], int]:
    """Legend items as (key, x, row) flowing right of the scale bar, wrapping before the axes glyph."""
    left = frame.left
    x = left + int(round(frame.scale)) + 8 + text_size("1 m", LEGEND_SCALE)[0] + 26
    right = width - 56
    row, out = 0, []
    for key in entries:
        w = 24 + text_size(LEGEND_TEXT[key], LEGEND_SCALE)[0]
        if x + w > right and x > left:
            x, row = left, row + 1
        out.append((key, x, row))
        x += w + 20
    return out, (out[-1][2] + 1 if out else 1)


def _map_shape(frame: MapFrame, entries: list[str]) -> tuple[int, int]:
    pw, ph = frame.plan_size
    width = pw + 2 * MAP_MARGIN
    _, rows = _bottom_layout(width, frame, entries)
    return ph + 2 * MAP_MARGIN + BOTTOM_STRIP + LEGEND_ROW * (rows - 1), width


def _path_px(frame: MapFrame, path) -> np.ndarray:
    arr = _as_xy(path)
    if len(arr) == 0:
        raise ValueError("a path needs at least one point")
    return np.array([frame.to_px(x, y) for x, y in arr[:, :2]], dtype=np.float64)


def _wedges(frame: MapFrame, poses: Sequence, hfov_deg: float, reach_m: float = 0.8) -> list[np.ndarray]:
    """Each pose's field of view as a pixel polygon (apex at the camera)."""
    hfov = math.radians(hfov_deg)
    out = []
    for pose in poses:
        x, y, yaw = _pose_tuple(pose)
        c = np.array(frame.to_px(x, y))
        angles = np.linspace(-yaw - hfov / 2, -yaw + hfov / 2, 12)  # image angles: rows grow as y falls
        reach = reach_m * frame.scale
        out.append(np.vstack([c, np.stack([c[0] + reach * np.cos(angles), c[1] + reach * np.sin(angles)], axis=1)]))
    return out


BADGE_R = 9


def _badges(frame: MapFrame, poses: Sequence, paths: Sequence) -> list[tuple[np.ndarray, np.ndarray]]:
    """(pose pixel, badge centre) per pose: on the pose unless that would hide a start/stop marker or another
    badge, else pushed sideways (perpendicular to the heading, off the path) with a leader line."""
    keep_clear: list[np.ndarray] = []
    dense = []
    for path in paths:
        px = _path_px(frame, path)
        keep_clear += [px[0], px[-1]]
        dense.append(px)
    line = np.vstack(dense) if dense else np.zeros((0, 2))
    out = []
    for pose in poses:
        x, y, yaw = _pose_tuple(pose)
        p = np.array(frame.to_px(x, y))

        def clear(c: np.ndarray, need: float) -> bool:
            return all(np.hypot(*(c - q)) >= need for q in keep_clear)

        badge = p
        if not clear(p, 2 * BADGE_R + 2):
            a = -yaw  # image heading
            options = [a + math.pi / 2, a - math.pi / 2, a + math.pi * 3 / 4, a - math.pi * 3 / 4, a + math.pi,
                       a + math.pi / 4, a - math.pi / 4, a]
            best, best_score = None, -math.inf
            for rank, o in enumerate(options):
                c = p + 24 * np.array([math.cos(o), math.sin(o)])
                gap = min((np.hypot(*(c - q)) for q in keep_clear), default=99.0)
                off_line = float(np.min(np.hypot(*(line - c).T))) if len(line) else 99.0
                score = min(gap, 2 * BADGE_R + 4) + min(off_line, 12.0) - 0.5 * rank
                if score > best_score:
                    best, best_score = c, score
            badge = best if best is not None else p
        keep_clear.append(badge)
        out.append((p, badge))
    return out


def draw_map(layout: Layout, scale_px_per_m: float = 60, paths: Sequence = (), poses: Sequence = (),
             highlight: Sequence[str] = (), people: Sequence[Track] = (), hfov_deg: float = 79.0) -> np.ndarray:
    """A top-down plan of `layout` as an (H, W, 3) uint8 RGB image, +y up (see `world_to_pixel`).

    paths: world polylines ((N, 2), or (N, 3) with yaw), each drawn as an expert path with a start marker (green
    dot, heading arrow when yaw is given) and a stop marker (red octagon).
    poses: robot poses (Pose or (x, y, yaw)) drawn as numbered badges 1, 2, ... with a field-of-view wedge.
    highlight: instance ids outlined in magenta as goals. people: `Track` walks, dashed, arrow at the end.
    """
    frame = map_frame(layout, scale_px_per_m)
    s = frame.scale
    entries = _legend_entries(paths, poses, highlight, people)
    shape = _map_shape(frame, entries)
    known = {inst.instance_id for inst in layout.instances}
    missing = [i for i in highlight if i not in known]
    if missing:
        raise ValueError(f"highlight: unknown instance ids {missing}")
    img = np.empty((*shape, 3), dtype=np.uint8)
    img[:] = BACKGROUND
    pw, ph = frame.plan_size
    img[frame.top:frame.top + ph, frame.left:frame.left + pw] = OUTSIDE

    for room in layout.rooms:  # floors
        c0, r0, c1, r1 = frame.rect_px(room.rect)
        cv2.rectangle(img, (c0, r0), (c1 - 1, r1 - 1), floor_color(room), -1)
    for wall in layout.walls:  # walls; doorways are the gaps the layout cut out of them
        c0, r0, c1, r1 = frame.rect_px(wall)
        cv2.rectangle(img, (c0, r0), (max(c0, c1 - 1), max(r0, r1 - 1)), WALL, -1)

    goal_set = set(highlight)
    for inst in layout.instances:  # furniture
        rgb = instance_color(inst.color)
        c0, r0, c1, r1 = frame.rect_px(inst.footprint)
        cv2.rectangle(img, (c0, r0), (c1 - 1, r1 - 1), rgb, -1)
        edge = _shade(rgb, 0.55) if _luma(rgb) > 60 else (120, 120, 126)
        cv2.rectangle(img, (c0, r0), (c1 - 1, r1 - 1), edge, 1)
        _front_tick(img, frame, inst, rgb)
    for inst in layout.instances:
        if inst.instance_id in goal_set:
            c0, r0, c1, r1 = frame.rect_px(inst.footprint)
            cv2.rectangle(img, (c0 - 5, r0 - 5), (c1 + 4, r1 + 4), (255, 255, 255), 5, AA)
            cv2.rectangle(img, (c0 - 5, r0 - 5), (c1 + 4, r1 + 4), GOAL_RGB, 3, AA)

    wedges = _wedges(frame, poses, hfov_deg)
    if wedges:  # view wedges go under the path so the path stays on top
        overlay = img.copy()
        for wedge in wedges:
            cv2.fillPoly(overlay, [_pts(wedge)], VIEW_RGB, AA, SHIFT)
        cv2.addWeighted(overlay, 0.2, img, 0.8, 0, dst=img)
        for wedge in wedges:
            _polyline(img, np.vstack([wedge, wedge[:1]]), _shade(VIEW_RGB, 0.95), 1)

    for path in paths:
        arr = _as_xy(path)
        px = _path_px(frame, arr)
        _polyline(img, px, PATH_CASING, 7)
        _polyline(img, px, PATH_RGB, 4)
        _path_chevrons(img, px, spacing=1.6 * s)

    for person in people:  # dashed, over the expert path (which often follows the same route)
        px = _path_px(frame, person.xy)
        _dashed(img, px, person.rgb, 3)
        circle(img, px[0], 6, (255, 255, 255))
        circle(img, px[0], 4, person.rgb)
        if len(px) > 1:
            d = px[-1] - px[max(0, len(px) - 4)]
            if np.hypot(*d) > 1e-6:
                _arrow_head(img, (px[-1][0], px[-1][1]), math.atan2(d[1], d[0]), 12, person.rgb)

    badges = _badges(frame, poses, paths)
    for k, (point, badge) in enumerate(badges, 1):
        if np.hypot(*(badge - point)) > 1:
            cv2.line(img, (_fx(point[0]), _fx(point[1])), (_fx(badge[0]), _fx(badge[1])), VIEW_RGB, 2, AA, SHIFT)
            circle(img, point, 3, VIEW_RGB)
        circle(img, badge, BADGE_R, (255, 255, 255))
        circle(img, badge, BADGE_R, VIEW_RGB, 2)
        text = str(k)
        tw, th, _ = text_size(text, 0.4, 1)
        put_text(img, text, (int(round(badge[0] - tw / 2)), int(round(badge[1] + th / 2))), 0.4, VIEW_RGB, 1)

    for path in paths:  # start and stop on top of everything but labels
        arr = _as_xy(path)
        px = _path_px(frame, arr)
        start, stop = px[0], px[-1]
        if arr.shape[1] >= 3:
            yaw = float(arr[0, 2])
            tip = (start[0] + 19 * math.cos(-yaw), start[1] + 19 * math.sin(-yaw))
            cv2.line(img, (_fx(start[0]), _fx(start[1])), (_fx(tip[0]), _fx(tip[1])), (255, 255, 255), 6, AA, SHIFT)
            cv2.line(img, (_fx(start[0]), _fx(start[1])), (_fx(tip[0]), _fx(tip[1])), START_RGB, 3, AA, SHIFT)
            _arrow_head(img, tip, -yaw, 9, START_RGB)
        circle(img, start, 9, (255, 255, 255))
        circle(img, start, 7, START_RGB)
        cv2.fillPoly(img, [_pts(_octagon((stop[0], stop[1]), 10))], (255, 255, 255), AA, SHIFT)
        cv2.fillPoly(img, [_pts(_octagon((stop[0], stop[1]), 8))], STOP_RGB, AA, SHIFT)
        cv2.line(img, (_fx(stop[0] - 3.5), _fx(stop[1])), (_fx(stop[0] + 3.5), _fx(stop[1])),
                 (255, 255, 255), 2, AA, SHIFT)

    for lab in place_labels(layout, scale_px_per_m, paths, poses, highlight, people, hfov_deg):
        if lab.kind == "room":
            _draw_room_label(img, lab)
        elif lab.kind == "person":
            _blend_rect(img, lab.box, (255, 255, 255), 0.86)
            rgb = people[int(lab.key)].rgb
            cv2.rectangle(img, lab.box[:2], (lab.box[2] - 1, lab.box[3] - 1), rgb, 1, AA)
            _, th, _ = text_size(lab.text, LABEL_SCALE)
            put_text(img, lab.text, (lab.box[0] + 4, lab.box[1] + 3 + th), LABEL_SCALE, _shade(rgb, 0.8), 1)
        else:
            _draw_instance_label(img, lab, layout, frame, lab.key in goal_set)

    _draw_bottom_strip(img, frame, entries)
    return img


def _front_tick(img: np.ndarray, frame: MapFrame, inst, rgb: RGB) -> None:
    """A small triangle on the footprint's front edge, pointing the way the piece faces."""
    c0, r0, c1, r1 = frame.rect_px(inst.footprint)
    w, h = c1 - c0, r1 - r0
    ang = -inst.yaw  # image angle
    ux, uy = round(math.cos(ang)), round(math.sin(ang))
    cx, cy = (c0 + c1 - 1) / 2, (r0 + r1 - 1) / 2
    half = (w / 2 if ux else h / 2) - 2
    size = _tick_size((c0, r0, c1, r1))
    tip = (cx + ux * half, cy + uy * half)
    mark = (255, 255, 255) if _luma(rgb) < 150 else (40, 40, 44)
    _arrow_head(img, tip, ang, size, mark)


def _tick_size(fp: tuple[int, int, int, int]) -> float:
    return float(np.clip(0.35 * min(fp[2] - fp[0], fp[3] - fp[1]), 4, 9))


def _path_chevrons(img: np.ndarray, px: np.ndarray, spacing: float) -> None:
    """Small white arrowheads along the path, every `spacing` pixels, showing the direction of travel."""
    if len(px) < 2:
        return
    s = arc_lengths(px)
    seg = np.diff(s)
    if s[-1] < 2 * spacing:
        return
    for d in np.arange(spacing, s[-1] - spacing * 0.6, spacing):
        k = min(max(int(np.searchsorted(s, d)) - 1, 0), len(px) - 2)
        if seg[k] < 1e-9:
            continue
        a, b = px[k], px[k + 1]
        p = a + (d - s[k]) / seg[k] * (b - a)
        ang = math.atan2(b[1] - a[1], b[0] - a[0])
        _arrow_head(img, (p[0] + 3 * math.cos(ang), p[1] + 3 * math.sin(ang)), ang, 6, (255, 255, 255))


def _draw_room_label(img: np.ndarray, lab: Label) -> None:
    c0, r0, _, _ = lab.box
    _, th, _ = text_size(lab.text, ROOM_SCALE, 2, FONT_BOLD)
    bg = tuple(int(v) for v in img[min(max(r0, 0), img.shape[0] - 1), min(max(c0, 0), img.shape[1] - 1)])
    put_text(img, lab.text, (c0 + 3, r0 + 3 + th), ROOM_SCALE, ROOM_TEXT, 2, FONT_BOLD, halo=bg)  # type: ignore[arg-type]


def _draw_instance_label(img: np.ndarray, lab: Label, layout: Layout, frame: MapFrame, goal: bool) -> None:
    inst = layout.instance(lab.key)
    fp = frame.rect_px(inst.footprint)
    c0, r0, c1, r1 = lab.box
    inside = fp[0] <= c0 and c1 <= fp[2] and fp[1] <= r0 and r1 <= fp[3]
    if not inside:  # a leader line when the label sits away from its piece
        bx = float(np.clip(lab.anchor[0], c0, c1))
        by = float(np.clip(lab.anchor[1], r0, r1))
        fx = float(np.clip(bx, fp[0], fp[2] - 1))
        fy = float(np.clip(by, fp[1], fp[3] - 1))
        if math.hypot(bx - fx, by - fy) > 5:
            cv2.line(img, (_fx(bx), _fx(by)), (_fx(fx), _fx(fy)), (90, 90, 96), 1, AA, SHIFT)
    _blend_rect(img, lab.box, (255, 255, 255), 0.86)
    border = GOAL_RGB if goal else (150, 150, 156)
    cv2.rectangle(img, (c0, r0), (c1 - 1, r1 - 1), border, 2 if goal else 1, AA)
    _, th, _ = text_size(lab.text, LABEL_SCALE)
    put_text(img, lab.text, (c0 + 4, r0 + 3 + th), LABEL_SCALE, GOAL_RGB if goal else TEXT, 1)


def _draw_bottom_strip(img: np.ndarray, frame: MapFrame, entries: list[str]) -> None:
    """Scale bar (1 m) at the left, a legend of what is drawn to its right, x/y axes at the far right."""
    y = frame.top + frame.plan_size[1] + MAP_MARGIN + BOTTOM_STRIP // 2 - 4
    x0 = frame.left
    bar = int(round(frame.scale))
    cv2.rectangle(img, (x0, y - 3), (x0 + bar // 2, y + 3), TEXT, -1)
    cv2.rectangle(img, (x0 + bar // 2, y - 3), (x0 + bar, y + 3), TEXT, 1)
    for cx in (x0, x0 + bar):
        cv2.line(img, (cx, y - 7), (cx, y + 7), TEXT, 1, AA)
    put_text(img, "1 m", (x0 + bar + 8, y + 5), LEGEND_SCALE, TEXT, 1)
    items, _ = _bottom_layout(img.shape[1], frame, entries)
    for key, x, row in items:
        yy = y + row * LEGEND_ROW
        _legend_glyph(img, key, (x + 10, yy))
        put_text(img, LEGEND_TEXT[key], (x + 24, yy + 5), LEGEND_SCALE, TEXT, 1)
    ax, ay = img.shape[1] - 44, y + 8  # axes glyph: x to the right, y up
    cv2.line(img, (ax, ay), (ax + 22, ay), MUTED, 1, AA)
    _arrow_head(img, (ax + 24, ay), 0.0, 6, MUTED)
    cv2.line(img, (ax, ay), (ax, ay - 20), MUTED, 1, AA)
    _arrow_head(img, (ax, ay - 22), -math.pi / 2, 6, MUTED)
    put_text(img, "x", (ax + 27, ay + 4), 0.4, MUTED, 1)
    put_text(img, "y", (ax + 5, ay - 16), 0.4, MUTED, 1)


def _legend_glyph(img: np.ndarray, key: str, c: tuple[int, int]) -> None:
    x, y = c
    if key == "path":
        cv2.line(img, (x - 10, y), (x + 10, y), PATH_CASING, 7, AA)
        cv2.line(img, (x - 10, y), (x + 10, y), PATH_RGB, 4, AA)
    elif key == "start":
        circle(img, (x, y), 7, START_RGB)
    elif key == "stop":
        cv2.fillPoly(img, [_pts(_octagon((x, y), 8))], STOP_RGB, AA, SHIFT)
        cv2.line(img, (x - 3, y), (x + 3, y), (255, 255, 255), 2, AA)
    elif key == "goal":
        cv2.rectangle(img, (x - 7, y - 6), (x + 7, y + 6), GOAL_RGB, 3, AA)
    elif key == "frame":
        circle(img, (x, y), 8, (255, 255, 255))
        circle(img, (x, y), 8, VIEW_RGB, 2)
        put_text(img, "1", (x - 4, y + 4), 0.4, VIEW_RGB, 1)
    elif key == "person":
        cv2.line(img, (x - 10, y), (x - 3, y), PERSON_RGB, 3, AA)
        cv2.line(img, (x + 2, y), (x + 9, y), PERSON_RGB, 3, AA)


# --- the sheet ------------------------------------------------------------------------------------------------
