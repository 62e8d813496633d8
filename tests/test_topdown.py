"""The top-down map and the scene sheet: geometry lands where it should, labels behave, the PNG round-trips."""

from __future__ import annotations

import math
import os

import cv2
import numpy as np
import pytest

from sim.layout import generate_layout
from sim.scene_sheet import render_scene_sheet, sample_steps, scene_sheet, write_png
from sim.topdown import (
    GOAL_RGB,
    PATH_RGB,
    Track,
    draw_map,
    floor_color,
    instance_color,
    map_frame,
    place_labels,
    world_to_pixel,
)

RES = 160  # frame size for the rendered tests: small, and shown unscaled on the sheet


def near_colour(img: np.ndarray, col: int, row: int, rgb, radius: int = 3, tol: int = 20) -> bool:
    patch = img[max(row - radius, 0):row + radius + 1, max(col - radius, 0):col + radius + 1].astype(int)
    return bool((np.abs(patch - np.array(rgb)).max(axis=2) <= tol).any())


def room_path(layout) -> np.ndarray:
    """A synthetic path across the largest room, left to right through its middle."""
    r = max(layout.rooms, key=lambda room: room.rect.area).rect
    xs = np.linspace(r.x0 + 0.4, r.x1 - 0.4, 25)
    ys = r.center[1] + 0.3 * np.sin(np.linspace(0, math.pi, 25))
    return np.stack([xs, ys, np.zeros_like(xs)], axis=1)


def test_world_to_pixel_points_y_up() -> None:
    layout = generate_layout(3)
    b = layout.bounds
    img = draw_map(layout)
    c_lo, r_lo = world_to_pixel(layout, b.x0, b.y0)
    c_hi, r_hi = world_to_pixel(layout, b.x1, b.y1)
    assert c_hi > c_lo and r_hi < r_lo  # x grows to the right, y grows upwards
    assert 0 <= c_lo < c_hi < img.shape[1] and 0 <= r_hi < r_lo < img.shape[0]
    assert (c_hi - c_lo) == pytest.approx(60 * b.width, abs=1)
    assert world_to_pixel(layout, b.x0, b.y0, scale_px_per_m=30)[0] == c_lo  # margins do not scale


def test_map_is_rgb_uint8_and_not_blank() -> None:
    layout = generate_layout(3)
    img = draw_map(layout)
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    pw, ph = map_frame(layout).plan_size
    assert img.shape[1] > pw and img.shape[0] > ph
    assert img.std() > 20
    packed = img.astype(np.int32) @ np.array([1 << 16, 1 << 8, 1])
    assert len(np.unique(packed)) > 50
    small = draw_map(layout, scale_px_per_m=30)
    assert small.shape[1] < img.shape[1] and small.shape[0] < img.shape[0]


def test_rooms_are_filled_with_distinct_floor_colours() -> None:
    for seed in (3, 5):
        layout = generate_layout(seed)
        img = draw_map(layout)
        frame = map_frame(layout)
        for room in layout.rooms:
            c0, r0, c1, r1 = frame.rect_px(room.rect)
            region = img[r0 + 4:r1 - 4, c0 + 4:c1 - 4].reshape(-1, 3)
            share = (region == np.array(floor_color(room))).all(axis=1).mean()
            assert share > 0.25, f"seed {seed}: {room.room_id} is mostly not its floor colour ({share:.2f})"
        floors = {room.floor_rgb for room in layout.rooms}
        assert len({floor_color(room) for room in layout.rooms}) == len(floors)  # lightening keeps them apart
        assert len(floors) >= 2


def test_furniture_drawn_in_instance_colour() -> None:
    layout = generate_layout(3)
    img = draw_map(layout)
    frame = map_frame(layout)
    shown = 0
    for inst in layout.instances:
        c0, r0, c1, r1 = frame.rect_px(inst.footprint)
        region = img[r0 + 1:r1 - 1, c0 + 1:c1 - 1].reshape(-1, 3)
        if (region == np.array(instance_color(inst.color))).all(axis=1).mean() > 0.3:
            shown += 1
    assert shown >= 0.9 * len(layout.instances)


def test_path_pixels_lie_on_the_path() -> None:
    layout = generate_layout(3)
    path = room_path(layout)
    bare = draw_map(layout)
    img = draw_map(layout, paths=[path])
    hits, total = 0, 0
    for k in range(3, len(path) - 3, 2):  # away from the start and stop markers
        col, row = world_to_pixel(layout, path[k, 0], path[k, 1])
        total += 1
        hits += near_colour(img, col, row, PATH_RGB)
        assert not near_colour(bare, col, row, PATH_RGB), "the path colour must not occur without the path"
    assert hits >= 0.8 * total
    # and nowhere far from it: a point 1 m off the path shows no path colour
    mid = path[len(path) // 2]
    col, row = world_to_pixel(layout, mid[0], mid[1] + 1.0)
    assert not near_colour(img, col, row, PATH_RGB, radius=2)


def test_highlight_outlines_goals_and_rejects_unknown_ids() -> None:
    layout = generate_layout(3)
    inst = layout.instances[0]
    img = draw_map(layout, highlight=[inst.instance_id])
    c0, r0, c1, r1 = map_frame(layout).rect_px(inst.footprint)
    assert near_colour(img, c0 - 5, (r0 + r1) // 2, GOAL_RGB, radius=2)
    assert not near_colour(draw_map(layout), c0 - 5, (r0 + r1) // 2, GOAL_RGB, radius=2)
    with pytest.raises(ValueError, match="highlight"):
        draw_map(layout, highlight=["no_such_thing_7"])
    with pytest.raises(ValueError, match="path"):
        draw_map(layout, paths=[np.zeros(5)])


def test_labels_stay_inside_and_apart_for_many_seeds() -> None:
    for seed in range(10):
        layout = generate_layout(seed)
        path = room_path(layout)
        people = [Track(path[::-1, :2] + [0.0, 0.4], label="target")]
        poses = [tuple(path[k]) for k in (0, 12, 24)]
        img = draw_map(layout, paths=[path], poses=poses, highlight=[layout.instances[0].instance_id],
                       people=people)
        labels = place_labels(layout, 60, [path], poses, [layout.instances[0].instance_id], people)
        assert {lab.key for lab in labels if lab.kind == "instance"} == {i.instance_id for i in layout.instances}
        assert {lab.key for lab in labels if lab.kind == "room"} == {r.room_id for r in layout.rooms}
        h, w = img.shape[:2]
        boxes = [lab.box for lab in labels]
        for lab in labels:
            c0, r0, c1, r1 = lab.box
            assert 0 <= c0 < c1 <= w and 0 <= r0 < r1 <= h, f"seed {seed}: {lab.text} runs off the image"
        for i, a in enumerate(boxes):
            for b in boxes[i + 1:]:
                overlap = min(a[2], b[2]) > max(a[0], b[0]) and min(a[3], b[3]) > max(a[1], b[1])
                assert not overlap, f"seed {seed}: labels {a} and {b} overlap"


def test_sample_steps_spread_evenly() -> None:
    assert sample_steps(41, 6) == [0, 8, 16, 24, 32, 40]
    assert sample_steps(3, 6) == [0, 1, 2]
    assert sample_steps(10, 1) == [9]
    with pytest.raises(ValueError):
        sample_steps(10, 0)


def test_write_png_is_atomic_and_round_trips(tmp_path) -> None:
    img = np.zeros((20, 30, 3), dtype=np.uint8)
    img[:, :10] = (255, 0, 0)  # red in RGB
    out = tmp_path / "x.png"
    write_png(img, str(out))
    back = cv2.imread(str(out))
    assert back is not None and (back[..., ::-1] == img).all()
    assert os.listdir(tmp_path) == ["x.png"]
    with pytest.raises(ValueError):
        write_png(img, str(tmp_path / "x.jpg"))
    with pytest.raises(FileNotFoundError):
        write_png(img, str(tmp_path / "missing" / "x.png"))
    assert os.listdir(tmp_path) == ["x.png"]


# --- rendered: one MuJoCo scene and episode ------------------------------------------------------------------
@pytest.fixture(scope="module")
def rendered():
    from sim.rollout import RolloutConfig, Scene, make_specs, run_expert

    cfg = RolloutConfig(width=RES, height=RES)
    scene = Scene.build(3, rollout=cfg)
    try:
        episode = run_expert(scene, next(make_specs(scene, "objectnav", 1, 0, cfg)), cfg)
        yield scene, episode
    finally:
        scene.close()


def find_exact(haystack: np.ndarray, needle: np.ndarray) -> bool:
    """True when `needle` occurs pixel for pixel somewhere in `haystack`."""
    res = cv2.matchTemplate(haystack, needle, cv2.TM_SQDIFF)
    _, _, (x, y), _ = cv2.minMaxLoc(res)
    h, w = needle.shape[:2]
    return bool((haystack[y:y + h, x:x + w] == needle).all())


def test_scene_sheet_layout(rendered) -> None:
    scene, episode = rendered
    sheet = scene_sheet(scene, episode, frames=6)
    plan = draw_map(scene.layout, paths=[np.zeros((2, 2))])  # same size class as the sheet's map
    h, w = sheet.shape[:2]
    assert sheet.dtype == np.uint8 and sheet.shape[2] == 3
    assert w >= plan.shape[1] and h > plan.shape[0] + 30  # the map and a title above it
    assert w * h >= plan.shape[0] * plan.shape[1] + 6 * RES * RES
    beside = w >= plan.shape[1] + RES  # frames to the right of the map, or below it
    assert beside or h >= plan.shape[0] + RES
    assert sheet.std() > 20
    for k in sample_steps(len(episode.steps), 6):  # every sampled frame is on the sheet, unscaled
        assert find_exact(sheet, episode.steps[k].rgb[32:]), f"frame of step {k} missing"  # below the badge
    assert not find_exact(sheet, np.full((RES, RES, 3), 7, dtype=np.uint8))
    fewer = scene_sheet(scene, episode, frames=2)
    assert fewer.shape[0] * fewer.shape[1] < h * w


def test_scene_sheet_marks_path_and_goal(rendered) -> None:
    scene, episode = rendered
    path = np.array([s.pose.as_tuple() for s in episode.steps])
    poses = [episode.steps[k].pose for k in sample_steps(len(episode.steps), 6)]
    img = draw_map(scene.layout, paths=[path], poses=poses, highlight=episode.goal.instance_ids)
    moving = [k for k in range(1, len(path)) if np.hypot(*(path[k, :2] - path[k - 1, :2])) > 0.1]
    mid = moving[len(moving) // 2]
    hits = [near_colour(img, *world_to_pixel(scene.layout, path[k, 0], path[k, 1]), PATH_RGB)
            for k in (mid - 2, mid, mid + 2)]
    assert sum(hits) >= 2
    goal = scene.layout.instance(episode.goal.instance_ids[0])
    c0, r0, c1, r1 = map_frame(scene.layout).rect_px(goal.footprint)
    outline = img[max(r0 - 8, 0):r1 + 8, max(c0 - 8, 0):c1 + 8].astype(int)
    assert (np.abs(outline - np.array(GOAL_RGB)).max(axis=2) <= 20).sum() > 20


def test_render_scene_sheet_writes_one_png(tmp_path) -> None:
    out = tmp_path / "scene.png"
    summary = render_scene_sheet(3, str(out), frames=3, resolution=RES)
    assert os.listdir(tmp_path) == ["scene.png"]
    img = cv2.imread(str(out))
    assert img is not None and img.shape[2] == 3
    assert [img.shape[1], img.shape[0]] == summary["size"]
    assert summary["out"] == str(out) and summary["steps"] > 1 and summary["path_length"] > 0
    assert summary["rooms"] >= 1 and summary["instances"] >= 1 and summary["frames"] == 3
    with pytest.raises(ValueError, match="task"):
        render_scene_sheet(3, str(tmp_path / "y.png"), task="dance")
    assert os.listdir(tmp_path) == ["scene.png"]
