"""Cheap visibility keeps the facts' meaning, and the lean render path draws exactly what mujoco.Renderer draws."""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator

import numpy as np
import pytest

from navdata.execution.units import rollout_config
from navdata.recipe import RecipeError, load_yaml, parse_recipe, recipe_to_dict
from sim.layout import SceneConfig
from sim.records import Pose
from sim.rollout import RolloutConfig, Scene, make_specs, place_people, plan_goal_poses, run_expert, stage_people
from sim.visibility import VisibilityConfig
from sim.visibility_check import ProbeWorld, measure_agreement
from sim.world import World

FULL = VisibilityConfig("segmentation", None)


def test_default_visibility_agrees_with_full_resolution_segmentation():
    """The issue's bar on a small fixed set of frames (every task, two apartments); a far coarser grid misses it."""
    coarse = VisibilityConfig("rays", 8)
    default, too_coarse = measure_agreement([0, 1], 2, [VisibilityConfig(), coarse], RolloutConfig(explore_share=0.5))
    assert default.frames >= 200
    assert default.pair_rate >= 0.98 and default.goal_rate >= 0.99, default.as_dict()
    assert too_coarse.pair_rate < 0.98  # the measure can tell a setting that loses the facts


def test_probe_world_times_its_candidates_in_a_rotating_order(scene_and_poses):
    """No candidate always runs right after the reference pass (its timing would carry that pass's caches);
    each frame still lists the candidates' pixel fractions in the order given."""
    scene, poses = scene_and_poses
    candidates = [VisibilityConfig("merged", 48), VisibilityConfig("segmentation", 32), VisibilityConfig("rays", 16)]
    with ProbeWorld(scene.layout, RolloutConfig(width=96, height=96), candidates) as probe:
        calls: list[VisibilityConfig] = []
        measure = probe.fractions
        probe.fractions = lambda visibility=None: calls.append(visibility) or measure(visibility)
        for pose in poses[:3]:
            probe.render(pose)
        assert calls == [*candidates, *candidates[1:], candidates[0], candidates[2], *candidates[:2]]
        assert len(probe.frames) == 3
        assert probe.frames[-1][1] == [measure(c) for c in candidates]
        assert len({tuple(f.items()) for f in probe.frames[-1][1]}) == 3  # the grids differ: so would a swap


@pytest.fixture(scope="module")
def scene_and_poses():
    cfg = RolloutConfig(width=96, height=96)
    scene = Scene.build(2, rollout=cfg)
    poses = [pose for task in ("objectnav", "imagenav") for spec in make_specs(scene, task, 2, 0, cfg)
             for pose in plan_goal_poses(scene, spec.start, spec.goal.instance_ids, cfg)]
    yield scene, poses[::3]
    scene.close()


def test_frames_depth_and_labels_match_mujoco_renderer(scene_and_poses):
    """View-frustum culling and the shared scene update change no byte of RGB, depth or full-resolution labels."""
    import mujoco  # after sim: sim picks the headless GL backend before MuJoCo loads

    scene, poses = scene_and_poses
    with World(scene.layout, "habitat", 96, 96, FULL) as world:
        reference = mujoco.Renderer(world.model, 96, 96)
        try:
            for pose in poses:
                rgb, depth, labels = world.render(pose, depth=True)
                reference.update_scene(world.data, camera="head")
                assert np.array_equal(rgb, reference.render())
                reference.enable_depth_rendering()
                assert np.array_equal(depth, reference.render())
                reference.disable_depth_rendering()
                reference.enable_segmentation_rendering()
                seg = reference.render()
                reference.disable_segmentation_rendering()
                geom = np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1)
                assert np.array_equal(labels, world._geom_label[geom])
        finally:
            reference.close()
    assert len(poses) >= 10


def test_rays_through_pixel_centres_see_what_segmentation_sees(scene_and_poses):
    """A ray grid at the frame's own size labels (almost) every pixel as the rasteriser does: same geometry,
    same row order, same camera axes."""
    scene, poses = scene_and_poses
    with World(scene.layout, "habitat", 96, 96, VisibilityConfig("rays", 96)) as world:
        agree = []
        for pose in poses:
            _, _, rays = world.render(pose)
            agree.append(np.mean(rays == world.label_image(FULL)))
            assert rays.shape == (96, 96)
    assert min(agree) > 0.97 and np.mean(agree) > 0.99


def test_label_grid_keeps_the_aspect_and_never_exceeds_the_frame():
    assert VisibilityConfig("segmentation", 96).grid(224, 224) == (96, 96)
    assert VisibilityConfig("segmentation", 96).grid(320, 240) == (96, 72)
    assert VisibilityConfig("segmentation", 96).grid(64, 64) == (64, 64)
    assert FULL.grid(224, 160) == (224, 160)
    with pytest.raises(ValueError, match="method"):
        VisibilityConfig("lidar", 96)
    with pytest.raises(ValueError, match="resolution"):
        VisibilityConfig("rays", 4)
    with pytest.raises(ValueError, match="resolution: the occlusion method counts the frame's own pixels"):
        VisibilityConfig("occlusion", 96)
    assert VisibilityConfig().grid(224, 160) == (224, 160)


def test_recipe_visibility_reaches_the_rollouts_and_the_manifest():
    data = load_yaml("manifests/mini.yaml")
    data["camera"]["visibility"] = {"method": "rays", "resolution": 48}
    recipe = parse_recipe(data)
    assert rollout_config(recipe).visibility == VisibilityConfig("rays", 48)
    assert rollout_config(recipe).depth is False  # never stored, so never rendered
    assert recipe_to_dict(recipe)["camera"]["visibility"] == {"method": "rays", "resolution": 48}  # the manifest's
    data["camera"]["visibility"] = {"method": "segmentation", "resolution": None}
    assert rollout_config(parse_recipe(data)).visibility == FULL  # full resolution stays selectable
    data["camera"]["visibility"] = {"method": "lidar"}
    with pytest.raises(RecipeError, match=r"^camera\.visibility\.method: unknown 'lidar'"):
        parse_recipe(data)
    assert parse_recipe(load_yaml("manifests/mini.yaml")).camera.visibility.config() == VisibilityConfig()


@pytest.mark.parametrize("visibility", [VisibilityConfig(), VisibilityConfig("segmentation", 64),
                                        VisibilityConfig("rays", 16)], ids=str)
def test_sense_counts_the_label_image_without_building_it(scene_and_poses, visibility):
    """A rollout's `sense` reduces the label pass straight to pixel fractions: the same frame and the same
    fractions as the label image `render` gives, people in view included."""
    scene, poses = scene_and_poses
    with World(scene.layout, "habitat", 96, 96, visibility) as world:
        person = scene.layout.instances[0]
        world.set_person(1, person.x + 0.6, person.y, 0.0)
        seen = set()
        for pose in poses:
            rgb, _, fractions = world.sense(pose)
            again, _, labels = world.render(pose)
            assert np.array_equal(rgb, again)
            assert fractions == world.pixel_fractions(labels)
            seen |= fractions.keys()
        assert len(seen) >= 5


def test_occlusion_labels_what_full_resolution_segmentation_labels(scene_and_poses):
    """The default method (the instances' stand-ins depth-tested against the RGB pass's own depth buffer) gives the
    full-resolution label image but for a rare edge pixel, people included, and facing a wall from close by; its
    occlusion queries count exactly that image's pixels; and the frames and depth maps stay mujoco.Renderer's bytes
    with the pass drawn between them (it leaves MuJoCo's GL state as it found it)."""
    import mujoco  # after sim: sim picks the headless GL backend before MuJoCo loads

    scene, poses = scene_and_poses
    with World(scene.layout, "habitat", 96, 96) as world:
        assert world.visibility.method == "occlusion"
        person = scene.layout.instances[0]
        world.set_person(1, person.x + 0.6, person.y, 0.0)
        reference = mujoco.Renderer(world.model, 96, 96)
        agree, labelled = [], set()
        try:
            for pose in poses:
                rgb, _, fractions = world.sense(pose)
                reference.update_scene(world.data, camera="head")
                assert np.array_equal(rgb, reference.render())
                again, depth, labels = world.render(pose, depth=True)
                reference.enable_depth_rendering()
                assert np.array_equal(again, rgb) and np.array_equal(depth, reference.render())
                reference.disable_depth_rendering()
                assert fractions == world.pixel_fractions(labels)
                full = world.label_image(FULL)
                agree.append(np.mean(labels == full))
                labelled |= set(np.unique(labels).tolist())
        finally:
            reference.close()
        assert min(agree) > 0.995 and np.mean(agree) > 0.999, (min(agree), np.mean(agree))
        assert len(labelled) >= 6 and len(scene.layout.instances) + 1 in labelled  # instances and person slot 1
        room = scene.layout.rooms[0].rect
        world.render(Pose(room.x0 + 0.3, room.center[1], math.pi))  # facing the room's west wall from 0.3 m
        assert np.mean(world.label_image() == world.label_image(FULL)) > 0.999
    with World(scene.layout, "go2", 96, 72) as low:  # a wider, lower camera, a frame that is not square
        agree = []
        for pose in poses:
            _, _, labels = low.render(pose)
            agree.append(np.mean(labels == low.label_image(FULL)))
        assert labels.shape == (72, 96) and np.mean(agree) > 0.999, np.mean(agree)


def test_merged_stand_in_labels_what_the_segmentation_pass_labels(scene_and_poses):
    """One mesh per instance, walls merged, no floor or ceiling: at the same grid the label images are the
    segmentation pass's but for a rare edge pixel, people included, and facing a wall from close by too."""
    scene, poses = scene_and_poses
    seg, merged = VisibilityConfig("segmentation", 64), VisibilityConfig("merged", 64)
    with World(scene.layout, "habitat", 96, 96, merged) as world:
        person = scene.layout.instances[0]
        world.set_person(1, person.x + 0.6, person.y, 0.0)
        agree, labelled = [], set()
        for pose in poses:
            _, _, labels = world.render(pose)
            reference = world.label_image(seg)
            assert labels.shape == reference.shape == (64, 64)
            agree.append(np.mean(labels == reference))
            assert set(np.unique(labels)) == set(np.unique(reference))
            labelled |= set(np.unique(labels).tolist())
        assert min(agree) > 0.995 and np.mean(agree) > 0.999
        assert len(labelled) >= 6 and len(scene.layout.instances) + 1 in labelled  # instances and person slot 1
        room = scene.layout.rooms[0].rect
        wall = Pose(room.x0 + 0.3, room.center[1], math.pi)  # facing the room's west wall from 0.3 m
        _, _, labels = world.render(wall)
        assert np.array_equal(labels, world.label_image(seg))


@contextlib.contextmanager
def _frustum_test_alone(world: World) -> Iterator[None]:
    """`world` without the walls' culling (the reference it must match) while the block runs."""
    portals = world._view.portals
    world._view.portals = None
    try:
        yield
    finally:
        world._view.portals = portals


def _same_with_and_without_walls_culling(world: World, pose: Pose, drawn: dict[bool, int]) -> None:
    """Render `pose` with the walls' culling and with the frustum test alone: the same frame and label images."""
    images = []
    for culled in (True, False):
        with contextlib.nullcontext() if culled else _frustum_test_alone(world):
            rgb, _, labels = world.render(pose)
            drawn[culled] += int((world._in_view & world._rgb_geoms).sum())
            images.append((rgb, labels, world.label_image(FULL)))
    for culled, reference in zip(*images, strict=True):
        assert np.array_equal(culled, reference)


def test_walls_cull_a_third_of_the_frustum_and_no_visible_pixel():
    """Portal culling (`sim.visibility.Portals`) leaves out the geoms behind walls: over every task's expert
    steps, people walking through doorways and exploring searches included, and from random reachable poses in
    apartments of up to 12 rooms with people anywhere, the frames and both kinds of label image are the bytes the
    frustum test alone draws, with about a third fewer geoms handed to the renderer."""
    cfg = RolloutConfig(width=96, height=96, explore_share=0.5)
    drawn = {True: 0, False: 0}
    scene = Scene.build(3, rollout=cfg)
    try:
        specs = [spec for task in ("objectnav", "track") for spec in make_specs(scene, task, 2, 0, cfg)]
        steps = [(step.pose, spec, k) for spec in specs for k, step in enumerate(run_expert(scene, spec, cfg).steps)]
        for pose, spec, k in steps[::4]:
            stage_people(scene.world, spec)
            place_people(scene.world, spec, k)
            _same_with_and_without_walls_culling(scene.world, pose, drawn)
    finally:
        scene.close()
    assert len(steps) // 4 >= 60
    rng = np.random.default_rng(0)
    for seed, rooms in ((4, SceneConfig(8, 12, room_max_size=4.0)), (5, SceneConfig(1, 3))):
        scene = Scene.build(seed, rooms, RolloutConfig(camera="go2", width=96, height=72))
        try:
            cells = np.argwhere(scene.reachable)
            for _ in range(20):
                (r, c), (pr, pc) = cells[rng.integers(len(cells), size=2)]
                scene.world.set_person(1, *scene.grid.point(int(pr), int(pc)), float(rng.uniform(-math.pi, math.pi)))
                pose = Pose(*scene.grid.point(int(r), int(c)), float(rng.uniform(-math.pi, math.pi)))
                _same_with_and_without_walls_culling(scene.world, pose, drawn)
        finally:
            scene.close()
    assert drawn[True] < 0.8 * drawn[False], drawn


def test_walls_never_cull_an_unbounded_geom(scene_and_poses):
    """A geom without a bounding radius (a plane, a height field) has no circle for the walls to hide: the walls'
    culling keeps it wherever the frustum test keeps it, as it culls the same geom with its radius."""
    scene, poses = scene_and_poses
    world = scene.world
    world.render(poses[0])
    with _frustum_test_alone(world):
        frustum = world._view.in_view(world.model, world.data)
    culled = np.flatnonzero(world._view.in_view(world.model, world.data) != frustum)
    assert len(culled) > 0
    radius = world.model.geom_rbound.copy()
    try:
        world.model.geom_rbound[culled] = 0
        assert world._view.in_view(world.model, world.data)[culled].all()
    finally:
        world.model.geom_rbound[:] = radius
