"""Expert rollouts with real MuJoCo rendering: determinism across processes and the Episode record per task.

Small frames (64x64) and a handful of short episodes keep the file fast on two CPU cores. MuJoCo is imported
only inside a test: importing it before `sim` would make it choose GLFW, which needs a display.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sim.geometry import to_robot_frame, trajectory_labels
from sim.layout import WALL_HEIGHT
from sim.mjcf import CAMERA_PRESETS, vertical_fov
from sim.planning import VIEW_RADIUS
from sim.records import Episode, Pose
from sim.rollout import RolloutConfig, Scene, make_specs, release_scenes, rollout_episodes, run_expert
from sim.tasks import MIN_START_DISTANCE
from sim.world import MIN_VISIBLE_FRACTION, World

ROOT = Path(__file__).resolve().parents[1]
SCENE_SEED = 3
RES = 64
CFG = RolloutConfig(width=RES, height=RES, depth=True)
# (task, split, count): every task, both tracking variants with people around the target
PLAN = (("objectnav", None, 2), ("ovon", None, 2), ("imagenav", None, 1), ("track", "stt", 1), ("track", "dt", 1))
GOAL_TASKS = ("objectnav", "ovon", "imagenav")

HASH_SCRIPT = r"""
import hashlib, json, sys
from sim.rollout import RolloutConfig, rollout_episodes

scene_seed, seed = int(sys.argv[1]), int(sys.argv[2])
cfg = RolloutConfig(width=64, height=64, depth=True)
out = {}
explore = RolloutConfig(width=64, height=64, depth=True, explore_share=1.0)
for task, split, rollout in (("objectnav", None, cfg), ("ovon", None, cfg), ("imagenav", None, cfg),
                             ("track", "dt", cfg), ("objectnav-explore", None, explore)):
    (ep,) = list(rollout_episodes(scene_seed, task.split("-")[0], 1, seed=seed, rollout=rollout, task_split=split))
    frames, whole = hashlib.sha256(), hashlib.sha256()
    whole.update(repr((ep.episode_id, ep.task_split, ep.instruction, ep.start, ep.geodesic_start, ep.goal.kind,
                       ep.goal.category, ep.goal.instance_ids, ep.goal.description, ep.goal.goal_pose)).encode())
    if ep.goal.goal_image is not None:
        whole.update(ep.goal.goal_image.tobytes())
    for s in ep.steps:
        frames.update(s.rgb.tobytes())
        whole.update(s.rgb.tobytes())
        whole.update(s.depth.tobytes())
        whole.update(s.trajectory.tobytes())
        whole.update(repr((s.index, s.timestamp, s.pose, s.stop, s.facts)).encode())
    out[task] = {"frames": frames.hexdigest(), "episode": whole.hexdigest(), "steps": len(ep.steps)}
print(json.dumps(out))
"""


def _hash_runs(*args: tuple[int, int]) -> list[dict]:
    """Run the hash script once per (scene_seed, seed), each in a fresh interpreter, all at once."""
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    procs = [subprocess.Popen([sys.executable, "-c", HASH_SCRIPT, str(a), str(b)], cwd=ROOT, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for a, b in args]
    out = []
    for p in procs:
        stdout, stderr = p.communicate(timeout=300)
        assert p.returncode == 0, stderr[-3000:]
        out.append(json.loads(stdout.strip().splitlines()[-1]))
    return out


def test_same_seed_gives_byte_identical_frames_and_episodes_in_two_processes() -> None:
    first, second, other = _hash_runs((SCENE_SEED, 0), (SCENE_SEED, 0), (SCENE_SEED, 1))
    assert set(first) == {"objectnav", "ovon", "imagenav", "track", "objectnav-explore"}
    assert first["objectnav-explore"]["episode"] != first["objectnav"]["episode"]
    for task in first:
        assert first[task]["steps"] >= 2
        assert first[task]["frames"] == second[task]["frames"], f"{task}: frames differ between processes"
        assert first[task]["episode"] == second[task]["episode"], f"{task}: episode records differ"
        # the hash sees the seed: another episode seed in the same apartment gives other episodes
        assert other[task]["episode"] != first[task]["episode"], f"{task}: seed does not change the episode"
        assert other[task]["frames"] != first[task]["frames"], f"{task}: seed does not change the frames"


def _digest(episodes: list[Episode]) -> str:
    whole = hashlib.sha256()
    for ep in episodes:
        whole.update(repr((ep.episode_id, ep.instruction, ep.start, ep.goal, ep.info)).encode())
        for s in ep.steps:
            for array in (s.rgb, s.depth, s.trajectory):
                whole.update(array.tobytes())
            whole.update(repr((s.pose, s.stop, s.facts)).encode())
    return whole.hexdigest()


def test_a_kept_scene_rolls_out_what_a_fresh_one_does(monkeypatch) -> None:
    """Rollouts keep their scene for the next call in the same apartment: what ran in it before (people dressed,
    goal photos taken) must not show in the episodes."""
    release_scenes()
    fresh = _digest(list(rollout_episodes(SCENE_SEED, "track", 1, seed=0, rollout=CFG, task_split="dt")))
    builds = []
    build = Scene.build.__func__
    monkeypatch.setattr(Scene, "build", classmethod(lambda cls, *a, **k: builds.append(a) or build(cls, *a, **k)))
    list(rollout_episodes(SCENE_SEED, "track", 1, seed=1, rollout=CFG, task_split="at"))
    list(rollout_episodes(SCENE_SEED, "imagenav", 1, seed=0, rollout=CFG))
    again = _digest(list(rollout_episodes(SCENE_SEED, "track", 1, seed=0, rollout=CFG, task_split="dt")))
    assert builds == [], "the kept scene was not reused"
    assert again == fresh
    list(rollout_episodes(SCENE_SEED + 1, "ovon", 1, seed=0, rollout=CFG))  # another apartment: built afresh
    assert len(builds) == 1
    release_scenes()


# --- in-process record checks --------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def rolled():
    scene = Scene.build(SCENE_SEED, rollout=CFG)
    episodes: dict[str, list[Episode]] = {}
    for task, split, count in PLAN:
        for spec in make_specs(scene, task, count, seed=0, cfg=CFG, task_split=split):
            episodes.setdefault(task, []).append(run_expert(scene, spec, CFG))
    yield scene, episodes
    scene.close()


def _all(episodes: dict[str, list[Episode]]) -> list[Episode]:
    return [ep for eps in episodes.values() for ep in eps]


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _park_everyone(world: World) -> None:
    """Tracking episodes leave their people standing; goal-task frames were rendered without them."""
    for slot in range(len(world.labels) - len(world.layout.instances)):
        world.park_person(slot)


def test_every_task_rolled_out(rolled) -> None:
    _, episodes = rolled
    assert set(episodes) == {"objectnav", "ovon", "imagenav", "track"}
    assert {ep.task_split for ep in episodes["track"]} == {"stt", "dt"}


def test_step_records_have_the_right_shapes_and_types(rolled) -> None:
    _, episodes = rolled
    for ep in _all(episodes):
        assert len(ep.steps) >= 2 and ep.camera == "habitat" and ep.step_dt == CFG.step_dt
        assert ep.start == ep.steps[0].pose
        for k, s in enumerate(ep.steps):
            assert s.index == k and s.timestamp == pytest.approx(k * CFG.step_dt)
            assert s.rgb.shape == (RES, RES, 3) and s.rgb.dtype == np.uint8
            assert s.trajectory.shape == (CFG.horizon, 3) and s.trajectory.dtype == np.float32
            assert np.isfinite(s.trajectory).all()
            assert np.abs(s.trajectory[:, 2]).max() <= math.pi + 1e-5
        frames = np.stack([s.rgb for s in ep.steps]).astype(float)
        assert frames.std(axis=(1, 2, 3)).min() > 3.0, f"{ep.episode_id}: a flat (unlit or empty) frame"
        assert np.abs(np.diff(frames, axis=0)).mean(axis=(1, 2, 3)).max() > 1.0, "frames never change"


def test_stop_only_on_the_last_step(rolled) -> None:
    _, episodes = rolled
    for ep in _all(episodes):
        stops = [s.stop for s in ep.steps]
        assert stops[-1] and not any(stops[:-1]), ep.episode_id


def test_trajectory_labels_are_later_poses_in_the_robot_frame(rolled) -> None:
    _, episodes = rolled
    for ep in _all(episodes):
        n = len(ep.steps)
        for t in sorted({0, 1, n // 2, n - 2, n - 1}):
            p = ep.steps[t].pose
            c, s = math.cos(p.yaw), math.sin(p.yaw)
            for j, (lx, ly, lt) in enumerate(ep.steps[t].trajectory.astype(float)):
                later = ep.steps[min(t + 1 + j, n - 1)].pose  # padded with the final pose
                assert p.x + c * lx - s * ly == pytest.approx(later.x, abs=1e-4), (ep.episode_id, t, j)
                assert p.y + s * lx + c * ly == pytest.approx(later.y, abs=1e-4), (ep.episode_id, t, j)
                assert abs(_wrap(p.yaw + lt - later.yaw)) < 1e-4, (ep.episode_id, t, j)
        if ep.task in GOAL_TASKS:  # the goal expert turns (at most one turn step) before it drives forwards
            for t in range(n - 1):
                lx, ly, _ = ep.steps[t].trajectory[0]
                if math.hypot(lx, ly) > 0.05:
                    assert lx > 0 and abs(ly) <= math.tan(CFG.turn_step) * lx + 1e-3, (ep.episode_id, t, lx, ly)


def test_trajectory_labels_of_all_steps_at_once_are_each_steps_own_robot_frame_bit_for_bit() -> None:
    """`trajectory_labels` works every step out in one go; each label must be the floats `to_robot_frame` gives
    that step alone (labels are stored, so a last-bit change is a different dataset)."""
    rng = np.random.default_rng(3)
    for n, horizon in ((1, 8), (2, 1), (57, 8), (200, 12)):
        poses = [Pose(*(round(float(v), 4) for v in row)) for row in rng.uniform(-15, 15, (n, 3))]
        arr = np.array([p.as_tuple() for p in poses])
        labels = trajectory_labels(poses, horizon)
        assert len(labels) == n
        for t, (pose, label) in enumerate(zip(poses, labels, strict=True)):
            alone = to_robot_frame(pose, arr[np.minimum(np.arange(t + 1, t + 1 + horizon), n - 1)])
            assert label.dtype == alone.dtype and label.shape == (horizon, 3)
            assert label.tobytes() == alone.tobytes(), (n, t)


def test_expert_poses_stay_in_free_space_and_facts_name_the_room(rolled) -> None:
    scene, episodes = rolled
    for ep in _all(episodes):
        visited = []
        for s in ep.steps:
            r, c = scene.grid.cell(s.pose.x, s.pose.y)
            assert scene.grid.clearance[r, c] >= scene.grid.radius - 0.03, (ep.episode_id, s.index)
            room = scene.layout.room_at(s.pose.x, s.pose.y)
            assert s.facts.room_id == room.room_id and s.facts.room_type == room.room_type
            if room.room_id not in visited:
                visited.append(room.room_id)
            assert s.facts.rooms_visited == tuple(visited)
            assert s.facts.room_exits == len(scene.layout.doors_of(room.room_id))


def test_goal_experts_end_at_a_view_point_seeing_the_goal(rolled) -> None:
    scene, episodes = rolled
    for task in GOAL_TASKS:
        for ep in episodes[task]:
            first, last = ep.steps[0].facts, ep.steps[-1].facts
            assert ep.info["expert_finished"]
            assert ep.geodesic_start == first.goal_distance >= MIN_START_DISTANCE - 1e-6
            assert last.goal_distance < 0.1, (ep.episode_id, last.goal_distance)  # habitat's success distance
            assert last.goal_visible, f"{ep.episode_id}: goal not in the last frame"
            assert ep.goal.instance_ids and {v.instance_id for v in last.visible} & set(ep.goal.instance_ids)
            # a shortest-path expert: never shorter than the geodesic, not much longer
            assert ep.geodesic_start - 0.3 <= ep.path_length <= 1.3 * ep.geodesic_start + 0.5, ep.episode_id
            d = np.array([s.facts.goal_distance for s in ep.steps])
            assert np.isfinite(d).all() and (np.diff(d) <= 0.05).all(), f"{ep.episode_id}: expert moved away"


def test_imagenav_goal_image_shows_its_instance(rolled) -> None:
    scene, episodes = rolled
    for ep in episodes["imagenav"]:
        g = ep.goal
        assert g.kind == "instance" and len(g.instance_ids) == 1
        assert g.goal_image is not None and g.goal_image.shape == (RES, RES, 3) and g.goal_image.dtype == np.uint8
        assert g.goal_image.astype(float).std() > 3.0
        assert isinstance(g.goal_pose, Pose)
        inst = scene.layout.instance(g.instance_ids[0])
        fp = inst.footprint
        gx, gy = g.goal_pose.x, g.goal_pose.y
        assert math.hypot(max(fp.x0 - gx, 0, gx - fp.x1), max(fp.y0 - gy, 0, gy - fp.y1)) <= VIEW_RADIUS + 0.05
        assert abs(_wrap(math.atan2(inst.y - gy, inst.x - gx) - g.goal_pose.yaw)) < 0.01  # faces the instance
        _park_everyone(scene.world)
        rgb, _, seg = scene.world.render(g.goal_pose)
        assert np.array_equal(rgb, g.goal_image), "goal photo is not what the camera sees from its goal pose"
        assert inst.instance_id in {v.instance_id for v in scene.world.visible(g.goal_pose, seg)}


def test_tracking_expert_keeps_one_to_three_metres_behind_facing_the_target(rolled) -> None:
    _, episodes = rolled
    within, total = 0, 0
    hfov = CAMERA_PRESETS["habitat"].hfov_deg
    for ep in episodes["track"]:
        assert ep.goal.kind == "person" and ep.goal.instance_ids == ("person_0",)
        assert ep.info["people"][0]["role"] == "target"
        dist = np.array([s.facts.goal_distance for s in ep.steps])
        assert dist.min() > 0.5, f"{ep.episode_id}: expert collides with the target ({dist.min():.2f} m)"
        tail = dist[3:]
        within += int(((tail >= 1.0) & (tail <= 3.0)).sum())
        total += len(tail)
        seen = [s.facts.goal_visible for s in ep.steps]
        assert np.mean(seen) >= 0.8, f"{ep.episode_id}: target seen on only {np.mean(seen):.0%} of steps"
        for s in ep.steps:
            ids = {v.instance_id: v for v in s.facts.visible}
            if s.facts.goal_visible:
                assert "person_0" in ids and ids["person_0"].category == "person"
                assert abs(ids["person_0"].bearing_deg) <= hfov / 2 + 10
                assert ids["person_0"].distance == pytest.approx(s.facts.goal_distance, abs=0.02)
        if ep.task_split == "dt":
            assert any(p["role"] == "distractor" for p in ep.info["people"])
            assert all(math.isfinite(s.facts.distractor_distance) for s in ep.steps)
    assert total > 0 and within / total >= 0.9, f"only {within}/{total} steps 1-3 m behind the target"


def test_visible_instances_are_consistent_with_the_layout(rolled) -> None:
    scene, episodes = rolled
    seen_objects = 0
    for ep in _all(episodes):
        for s in ep.steps:
            vis = s.facts.visible
            assert len({v.instance_id for v in vis}) == len(vis)
            assert sum(v.pixel_fraction for v in vis) <= 1.0 + 1e-6
            assert [v.distance for v in vis] == sorted(v.distance for v in vis)
            for v in vis:
                assert 0.0 < v.pixel_fraction <= 1.0 and v.pixel_fraction >= MIN_VISIBLE_FRACTION - 1e-9
                assert -180.0 <= v.bearing_deg <= 180.0
                if v.category == "person":
                    assert v.instance_id.startswith("person_")
                    continue
                seen_objects += 1
                inst = scene.layout.instance(v.instance_id)
                assert (v.category, v.color, v.room_id) == (inst.category, inst.color, inst.room_id)
                assert v.distance == pytest.approx(math.hypot(inst.x - s.pose.x, inst.y - s.pose.y), abs=2e-3)
                bearing = math.degrees(_wrap(math.atan2(inst.y - s.pose.y, inst.x - s.pose.x) - s.pose.yaw))
                assert abs(_wrap(math.radians(v.bearing_deg - bearing))) < math.radians(0.2)
    assert seen_objects > 20


def test_depth_is_metres_along_the_optical_axis(rolled) -> None:
    """Depth frames: right shape and dtype, plausible range, and the centre pixels agree with a MuJoCo ray cast."""
    import mujoco  # here, not at the top: sim must pick the headless GL backend before MuJoCo loads
    scene, episodes = rolled
    b = scene.layout.bounds
    far = math.sqrt(b.width**2 + b.depth**2 + WALL_HEIGHT**2) + 0.5
    world, model, data = scene.world, scene.world.model, scene.world.data
    cam = model.camera("head").id
    _park_everyone(world)
    checked = 0
    for ep in _all(episodes):
        for s in ep.steps[:: max(1, len(ep.steps) // 6)]:
            d = s.depth
            assert d is not None and d.shape == (RES, RES) and d.dtype == np.float32
            assert np.isfinite(d).all() and d.min() > 0.01 and d.max() < far, (ep.episode_id, d.min(), d.max())
            centre = d[RES // 2 - 1:RES // 2 + 1, RES // 2 - 1:RES // 2 + 1]
            if centre.max() - centre.min() > 0.02 * centre.min() or ep.task == "track":
                continue  # an edge in the middle of the frame (or a walking person): no single surface to hit
            world.render(s.pose, segmentation=False)  # poses the camera
            pnt = data.cam_xpos[cam].copy()
            axis = -data.cam_xmat[cam].reshape(3, 3)[:, 2]
            geom = np.zeros(1, dtype=np.int32)
            hit = mujoco.mj_ray(model, data, pnt, axis, None, 1, -1, geom)
            assert hit > 0
            assert float(centre.mean()) == pytest.approx(hit, rel=0.03, abs=0.02), (ep.episode_id, s.index)
            checked += 1
    assert checked >= 5


def test_near_clipping_plane_is_a_few_centimetres(rolled) -> None:
    model = rolled[0].world.model
    assert model.vis.map.znear * model.stat.extent <= 0.05


@pytest.mark.parametrize("preset", sorted(CAMERA_PRESETS))
def test_camera_preset_height_and_field_of_view(rolled, preset: str) -> None:
    """The floor seen in the bottom image row lies where the preset's height and vertical FOV put it."""
    scene, _ = rolled
    cam = CAMERA_PRESETS[preset]
    grid = scene.grid
    r, c = np.unravel_index(np.argmax(np.where(scene.reachable, grid.clearance, 0.0)), grid.shape)
    x, y = grid.point(int(r), int(c))
    with World(scene.layout, preset, RES, RES) as world:
        assert world.model.cam_fovy[0] == pytest.approx(vertical_fov(cam.hfov_deg, RES, RES), abs=1e-3)
        tan_half = math.tan(math.radians(vertical_fov(cam.hfov_deg, RES, RES)) / 2)
        row = RES - 1  # pixel centre (RES - 0.5) / RES of the way down
        below = math.atan(tan_half * (2 * (row + 0.5) / RES - 1))
        expected = cam.height / math.tan(below)  # z-depth of the floor point hit by that row
        if expected > grid.clearance[r, c] - 0.1:
            pytest.skip("no open floor that far ahead in this scene")
        for yaw in (0.0, math.pi / 2, math.pi, -math.pi / 2):
            _, depth, _ = world.render(Pose(x, y, yaw), depth=True, segmentation=False)
            assert float(depth[row, RES // 2]) == pytest.approx(expected, rel=0.03), (preset, yaw)


def _segment_distance(points: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """Distance of each point (N, 2) to a polyline (M, 2)."""
    a, b = polyline[:-1], polyline[1:]
    ab = b - a
    t = np.clip(((points[:, None, :] - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
    nearest = a + t[..., None] * ab
    return np.linalg.norm(points[:, None, :] - nearest, axis=-1).min(axis=1)


def test_nmpc_follows_every_label_within_ten_centimetres(rolled) -> None:
    """The labels are motions the evaluator's controller (same limits: top speed track_speed when tracking, 0.8 m/s
    for goals) can drive: its cross-track error from every label stays under 0.10 m."""
    from sim.nmpc import NMPCConfig, TrajectoryExecutor, UnicycleNMPC

    _, episodes = rolled
    worst = 0.0
    for ep in _all(episodes):
        v_max = CFG.track_speed if ep.task == "track" else 0.8
        executor = TrajectoryExecutor(UnicycleNMPC(NMPCConfig(v_max=v_max)))
        for s in ep.steps[:-1]:
            driven = executor.execute(s.pose, s.trajectory, CFG.step_dt, CFG.step_dt)
            c, sn = math.cos(s.pose.yaw), math.sin(s.pose.yaw)
            label = np.vstack([[0.0, 0.0], s.trajectory[:, :2].astype(float)])
            world = np.column_stack([s.pose.x + c * label[:, 0] - sn * label[:, 1],
                                     s.pose.y + sn * label[:, 0] + c * label[:, 1]])
            error = _segment_distance(np.array([(p.x, p.y) for p in driven]), world)
            worst = max(worst, float(error.max()))
    assert worst < 0.10, f"NMPC strays {worst:.3f} m from a label"


def test_tracking_labels_are_unicycle_motion_and_their_manoeuvres_agree(rolled) -> None:
    """Heading along the direction of travel, no waypoint sideways-behind the robot, turn words that match."""
    from sim.geometry import TURN_LEFT, TURN_RIGHT, expert_manoeuvre

    _, episodes = rolled
    slips = []
    for ep in episodes["track"]:
        for a, b in zip(ep.steps, ep.steps[1:], strict=False):
            if math.hypot(b.pose.x - a.pose.x, b.pose.y - a.pose.y) > 0.05:
                mid = a.pose.yaw + _wrap(b.pose.yaw - a.pose.yaw) / 2
                slips.append(abs(math.degrees(_wrap(math.atan2(b.pose.y - a.pose.y, b.pose.x - a.pose.x) - mid))))
        for s in ep.steps:
            assert s.trajectory[0, 0] >= -1e-4, (ep.episode_id, s.index, s.trajectory[0])
            manoeuvre = expert_manoeuvre(s.trajectory, s.stop)
            side = float(s.trajectory[1, 1])
            assert not (manoeuvre == TURN_LEFT and side < -0.1), (ep.episode_id, s.index)
            assert not (manoeuvre == TURN_RIGHT and side > 0.1), (ep.episode_id, s.index)
    assert slips and np.median(slips) < 5.0 and max(slips) < 30.0, (np.median(slips), max(slips))


def test_stop_is_only_the_last_manoeuvre_and_standing_still_is_waiting(rolled) -> None:
    from sim.geometry import STOP, WAIT, expert_manoeuvre

    _, episodes = rolled
    waits = 0
    for ep in _all(episodes):
        manoeuvres = [expert_manoeuvre(s.trajectory, s.stop) for s in ep.steps]
        assert manoeuvres[-1] == STOP and STOP not in manoeuvres[:-1], ep.episode_id
        for s, m in zip(ep.steps, manoeuvres, strict=True):
            if m == WAIT:
                waits += 1
                assert np.abs(s.trajectory[:2, :2]).max() < 0.05, (ep.episode_id, s.index)
    assert waits > 0  # the tracking target pauses at the end of its route: the expert waits for it


def test_dt_instructions_and_facts_name_what_tells_the_target_apart(rolled) -> None:
    """The look-alikes share the target's top, so the instruction names its trousers and the facts carry both."""
    _, episodes = rolled
    (ep,) = [e for e in episodes["track"] if e.task_split == "dt"]
    target, *others = ep.info["people"]
    assert others and all(o["shirt"] == target["shirt"] and o["pants"] != target["pants"] for o in others)
    assert f"{target['pants']} trousers" in ep.instruction and target["shirt"] in ep.instruction
    assert f"{target['pants']} trousers" in ep.goal.description
    people = [v for s in ep.steps for v in s.facts.visible if v.category == "person"]
    assert people
    by_slot = {f"person_{p['slot']}": p for p in ep.info["people"]}
    for v in people:
        p = by_slot[v.instance_id]
        assert v.outfit == f"a {p['shirt']} top and {p['pants']} trousers"


def test_nothing_below_the_visibility_threshold_is_named_or_counts_as_the_goal(rolled) -> None:
    scene, episodes = rolled
    for ep in _all(episodes):
        for s in ep.steps:
            assert all(v.pixel_fraction >= CFG.visible_fraction for v in s.facts.visible), (ep.episode_id, s.index)
            if ep.task in GOAL_TASKS:
                named = {v.instance_id for v in s.facts.visible}
                assert s.facts.goal_visible == bool(named & set(ep.goal.instance_ids)), (ep.episode_id, s.index)
    # the threshold is what decides: a frame's smaller objects are left out
    pose = episodes["objectnav"][0].steps[0].pose
    _park_everyone(scene.world)
    _, _, seg = scene.world.render(pose)
    fractions = scene.world.pixel_fractions(seg)
    named = scene.world.visible(pose, seg, CFG.visible_fraction)
    assert len(named) == sum(f >= CFG.visible_fraction for f in fractions.values())
