"""The `navdata render-scene` sheet: an apartment's plan with one expert episode's path, beside frames the robot
saw along it. `scene_sheet` lays it out from a Scene and an Episode; `render_scene_sheet` rolls the episode out."""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Sequence
from typing import TYPE_CHECKING

import cv2
import numpy as np

from sim.catalog import COLORS
from sim.layout import SceneConfig
from sim.mjcf import CAMERA_PRESETS
from sim.records import TASKS, Episode
from sim.topdown import (
    BACKGROUND,
    FONT,
    FONT_BOLD,
    GOAL_RGB,
    MUTED,
    PERSON_RGB,
    TEXT,
    VIEW_RGB,
    VISIBLE_RGB,
    Track,
    circle,
    draw_map,
    instance_color,
    put_text,
    room_names,
    text_size,
)

if TYPE_CHECKING:
    from sim.rollout import Scene


TILE_GAP = 14
CAPTION_H = 40
MIN_TILE = 160  # frames smaller than this are enlarged (nearest neighbour, integer factor) for legibility
SHEET_PAD = 16


def sample_steps(n_steps: int, frames: int) -> list[int]:
    """`frames` step indices spread evenly from the first step to the last (fewer if the episode is short)."""
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    if n_steps < 1:
        raise ValueError("the episode has no steps")
    if frames == 1:
        return [n_steps - 1]
    return sorted({int(round(v)) for v in np.linspace(0, n_steps - 1, min(frames, n_steps))})


def _wrap_text(text: str, scale: float, thickness: int, font: int, width: int) -> list[str]:
    lines, cur = [], ""
    for word in text.split():
        trial = f"{cur} {word}".strip()
        if cur and text_size(trial, scale, thickness, font)[0] > width:
            lines.append(cur)
            cur = word
        else:
            cur = trial
    return [*lines, cur] if cur else lines


def _tile(rgb: np.ndarray, factor: int) -> np.ndarray:
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"frames must be (H, W, 3) RGB, got shape {rgb.shape}")
    img = np.ascontiguousarray(rgb, dtype=np.uint8)
    return cv2.resize(img, None, fx=factor, fy=factor, interpolation=cv2.INTER_NEAREST) if factor > 1 else img


def _grid_layout(map_hw: tuple[int, int], n: int, tile_hw: tuple[int, int]) -> tuple[str, int]:
    """Frames to the right of the map or below it, and how many columns: the arrangement wasting least area."""
    mh, mw = map_hw
    th, tw = tile_hw[0] + CAPTION_H + TILE_GAP, tile_hw[1] + TILE_GAP
    best, best_waste = ("right", 1), math.inf
    for cols in range(1, n + 1):
        rows = math.ceil(n / cols)
        gw, gh = cols * tw + TILE_GAP, rows * th + TILE_GAP
        for where, (w, h) in (("right", (mw + gw, max(mh, gh))), ("below", (max(mw, gw), mh + gh))):
            waste = w * h - mw * mh - n * tw * th
            # screens are landscape: penalise portrait sheets, and very wide ones
            waste *= 1.0 + 1.5 * max(0.0, h / w - 1.0) + max(0.0, w / h - 2.5)
            if waste < best_waste:
                best, best_waste = (where, cols), waste
    return best


def scene_sheet(scene: Scene, episode: Episode, frames: int = 6, scale_px_per_m: float = 60,
                people: Sequence[Track] = ()) -> np.ndarray:
    """The plan with the episode's path and goals, a title with the instruction, and sampled frames beside it."""
    layout = scene.layout
    if not episode.steps:
        raise ValueError(f"episode {episode.episode_id} has no steps")
    idx = sample_steps(len(episode.steps), frames)
    poses = [episode.steps[k].pose for k in idx]
    path = np.array([s.pose.as_tuple() for s in episode.steps], dtype=np.float64)
    known = {i.instance_id for i in layout.instances}
    goals = tuple(i for i in episode.goal.instance_ids if i in known)
    preset = CAMERA_PRESETS.get(episode.camera)
    hfov = preset.hfov_deg if preset else 79.0
    plan = draw_map(layout, scale_px_per_m, paths=[path], poses=poses, highlight=goals, people=people,
                    hfov_deg=hfov)

    res = episode.steps[0].rgb.shape[:2]
    factor = max(1, math.ceil(MIN_TILE / max(1, min(res))))
    tiles = []
    names = room_names(layout)
    n_last = len(episode.steps) - 1
    for number, k in enumerate(idx, 1):
        step = episode.steps[k]
        where = names.get(step.facts.room_id, step.facts.room_id.replace("_", " "))
        tiles.append((_tile(step.rgb, factor), str(number), f"step {k}/{n_last}" + ("  STOP" if step.stop else ""),
                      where, step.facts.goal_visible))
    if episode.goal.goal_image is not None:
        tiles.append((_tile(episode.goal.goal_image, factor), "", "goal image", episode.goal.description, None))
    tile_hw = tiles[0][0].shape[:2]

    where, cols = _grid_layout(plan.shape[:2], len(tiles), tile_hw)
    rows = math.ceil(len(tiles) / cols)
    cell_w, cell_h = tile_hw[1] + TILE_GAP, tile_hw[0] + CAPTION_H + TILE_GAP
    grid = np.empty((rows * cell_h + TILE_GAP, cols * cell_w + TILE_GAP, 3), dtype=np.uint8)
    grid[:] = BACKGROUND
    for j, (img, badge, caption, sub, visible) in enumerate(tiles):
        r, c = divmod(j, cols)
        y, x = TILE_GAP + r * cell_h, TILE_GAP + c * cell_w
        _draw_tile(grid, img, (x, y), badge, caption, sub, visible)

    if where == "right":
        body_w, body_h = plan.shape[1] + grid.shape[1], max(plan.shape[0], grid.shape[0])
    else:
        body_w, body_h = max(plan.shape[1], grid.shape[1]), plan.shape[0] + grid.shape[0]
    width = body_w + 2 * SHEET_PAD
    title = _title_block(episode, scene, width - 2 * SHEET_PAD)
    height = title.shape[0] + body_h + 2 * SHEET_PAD
    sheet = np.empty((height, width, 3), dtype=np.uint8)
    sheet[:] = BACKGROUND
    y0 = SHEET_PAD
    sheet[y0:y0 + title.shape[0], SHEET_PAD:SHEET_PAD + title.shape[1]] = title
    y0 += title.shape[0]
    if where == "right":
        sheet[y0:y0 + plan.shape[0], SHEET_PAD:SHEET_PAD + plan.shape[1]] = plan
        gx = SHEET_PAD + plan.shape[1]
        sheet[y0:y0 + grid.shape[0], gx:gx + grid.shape[1]] = grid
    else:
        mx = SHEET_PAD + (body_w - plan.shape[1]) // 2
        sheet[y0:y0 + plan.shape[0], mx:mx + plan.shape[1]] = plan
        gx = SHEET_PAD + (body_w - grid.shape[1]) // 2
        sheet[y0 + plan.shape[0]:y0 + plan.shape[0] + grid.shape[0], gx:gx + grid.shape[1]] = grid
    return sheet


def _draw_tile(grid: np.ndarray, img: np.ndarray, xy: tuple[int, int], badge: str, caption: str, sub: str,
               visible: bool | None) -> None:
    x, y = xy
    h, w = img.shape[:2]
    frame_rgb = GOAL_RGB if visible is None else VISIBLE_RGB if visible else (170, 170, 176)
    cv2.rectangle(grid, (x - 3, y - 3), (x + w + 2, y + h + 2), frame_rgb, 3 if visible is not False else 1)
    grid[y:y + h, x:x + w] = img
    if badge:
        circle(grid, (x + 15, y + 15), 11, (255, 255, 255))
        circle(grid, (x + 15, y + 15), 11, VIEW_RGB, 2)
        tw, th, _ = text_size(badge, 0.5, 1)
        put_text(grid, badge, (x + 15 - tw // 2, y + 15 + th // 2), 0.5, VIEW_RGB, 1)
    put_text(grid, caption, (x, y + h + 18), 0.5, TEXT, 1)
    extra = "goal in view" if visible else ""
    sub_w = w - (text_size(extra, 0.42)[0] + 8 if extra else 0)
    while sub and text_size(sub, 0.42)[0] > sub_w:
        sub = sub[:-2] + "." if len(sub) > 3 else ""
    put_text(grid, sub, (x, y + h + 35), 0.42, MUTED, 1)
    if extra:
        put_text(grid, extra, (x + w - text_size(extra, 0.42)[0], y + h + 35), 0.42, VISIBLE_RGB, 1)


def _title_block(episode: Episode, scene: Scene, width: int) -> np.ndarray:
    lines = _wrap_text(f"\"{episode.instruction}\"", 0.75, 1, FONT_BOLD, width)
    layout = scene.layout
    task = episode.task + (f"/{episode.task_split}" if episode.task_split else "")
    goal = ", ".join(episode.goal.instance_ids) or episode.goal.description
    meta = (f"{episode.scene_id}  |  {task}  |  goal: {goal}  |  {len(episode.steps)} steps, "
            f"path {episode.path_length:.1f} m, {'start gap' if episode.task == 'track' else 'geodesic'} "
            f"{episode.geodesic_start:.1f} m  |  "
            f"{len(layout.rooms)} rooms, {len(layout.instances)} objects")
    meta_lines = _wrap_text(meta, 0.48, 1, FONT, width)
    h = 12 + 30 * len(lines) + 22 * len(meta_lines) + 6
    block = np.empty((h, width, 3), dtype=np.uint8)
    block[:] = BACKGROUND
    y = 4
    for line in lines:
        y += 26
        put_text(block, line, (0, y), 0.75, TEXT, 1, FONT_BOLD)
        y += 4
    y += 2
    for line in meta_lines:
        y += 20
        put_text(block, line, (0, y), 0.48, MUTED, 1)
        y += 2
    return block


# --- the command ----------------------------------------------------------------------------------------------
def write_png(img: np.ndarray, out_path: str) -> None:
    """Write an RGB image as PNG atomically: a temporary file beside `out_path`, then os.replace."""
    if not str(out_path).lower().endswith(".png"):
        raise ValueError(f"out_path must end in .png, got {out_path!r}")
    directory = os.path.dirname(os.path.abspath(out_path))
    if not os.path.isdir(directory):
        raise FileNotFoundError(f"output directory does not exist: {directory}")
    ok, data = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(out_path)}.", suffix=".tmp", dir=directory)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data.tobytes())
        os.chmod(tmp, 0o644)
        os.replace(tmp, out_path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def render_scene_sheet(seed: int, out_path: str, task: str = "objectnav", frames: int = 6,
                       resolution: int = 224, scene: SceneConfig | None = None) -> dict:
    """Build scene `seed`, roll out the first expert episode of `task` (episode seed 0) and write its sheet.

    Writes nothing but `out_path` (atomically); returns a summary (rooms, instances, steps, path length, out).
    """
    from sim.rollout import RolloutConfig, Scene, make_specs, run_expert  # MuJoCo loads only when needed

    if task not in TASKS:
        raise ValueError(f"task: unknown task {task!r} (choose from {', '.join(TASKS)})")
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    if not str(out_path).lower().endswith(".png"):
        raise ValueError(f"out_path must end in .png, got {out_path!r}")
    cfg = RolloutConfig(width=resolution, height=resolution)
    built = Scene.build(seed, scene, rollout=cfg)
    try:
        spec = next(make_specs(built, task, 1, 0, cfg))
        episode = run_expert(built, spec, cfg)
        people = [Track(p.path[:, :2], instance_color(p.shirt) if p.shirt in COLORS else PERSON_RGB, p.role)
                  for p in spec.people]
        sheet = scene_sheet(built, episode, frames, people=people)
    finally:
        built.close()
    write_png(sheet, out_path)
    return {
        "seed": seed,
        "scene_id": episode.scene_id,
        "task": task,
        "episode_id": episode.episode_id,
        "instruction": episode.instruction,
        "rooms": len(built.layout.rooms),
        "instances": len(built.layout.instances),
        "steps": len(episode.steps),
        "path_length": round(episode.path_length, 3),
        "frames": len(sample_steps(len(episode.steps), frames)),
        "size": [int(sheet.shape[1]), int(sheet.shape[0])],
        "out": str(out_path),
    }
