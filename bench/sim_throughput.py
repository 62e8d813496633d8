"""Simulator throughput: raw RGB rendering against cheap visibility and the expert rollout, in one run, one process.

1. Raw render rates at --resolution on one built apartment, the camera moving along expert poses (the poses the
   rollouts visit, so the frames have the same content as a dataset's): RGB only (measured before the rollouts
   and again after them, pooled); RGB + the cheap visibility pass the rollouts use (`sim.visibility`, default
   `occlusion`), reduced to pixel fractions as a rollout's `World.sense` does; RGB + full-resolution
   segmentation, the same way.
2. Expert-rollout steps/s: `sim.rollout.rollout_episodes` for --episodes episodes of every task (16: a unit of the
   full recipe), timed end to end (scene build, episode specs, planning, rendering, visibility, facts); the four
   calls share one scene build, as a build's units of one apartment do in one worker.

Rates are also given per CPU-second of this process, which other load on a shared machine barely moves. Prints a
table, then as its last line a JSON object with the rates and rollout / raw RGB (target >= 0.65: everything a
rollout does beyond its RGB frame costs under about half a frame), plus machine info.

    python bench/sim_throughput.py [--frames 400] [--episodes 16] [--resolution 224] [--seed 0]
                                   [--explore-share 0] [--visibility occlusion]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import sim  # noqa: E402, F401  (first: picks the headless GL backend before MuJoCo loads)
from sim.records import TASKS, Pose  # noqa: E402
from sim.rollout import RolloutConfig, Scene, make_specs, plan_goal_poses, rollout_episodes  # noqa: E402
from sim.visibility import VisibilityConfig  # noqa: E402
from sim.world import World  # noqa: E402

FULL_SEGMENTATION = VisibilityConfig("segmentation", None)

TARGET_RATIO = 0.65


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=_positive, default=400, help="frames per raw render measurement (default 400)")
    p.add_argument("--episodes", type=_positive, default=16,
                   help="expert episodes per task, one rollout_episodes call each (default 16: a full-recipe unit)")
    p.add_argument("--resolution", type=int, default=224, help="square frame size in pixels (default 224)")
    p.add_argument("--seed", type=int, default=0, help="apartment seed; episodes use it too (default 0)")
    p.add_argument("--camera", default="habitat", help="camera preset (default habitat)")
    p.add_argument("--explore-share", type=float, default=0.0, help="goal episodes the exploring expert drives")
    p.add_argument("--visibility", default=None, metavar="METHOD[:RESOLUTION]",
                   help="visibility setting of the rollouts (default: the simulator's, occlusion)")
    args = p.parse_args(argv)
    if args.seed < 0:
        p.error(f"--seed must be >= 0, got {args.seed}")
    try:
        visibility = VisibilityConfig()
        if args.visibility:
            method, _, resolution = args.visibility.partition(":")
            visibility = VisibilityConfig(method, int(resolution) if resolution else None)
        args.rollout = RolloutConfig(camera=args.camera, width=args.resolution, height=args.resolution,
                                     explore_share=args.explore_share, visibility=visibility)
    except ValueError as exc:
        p.error(str(exc))
    return args


def camera_poses(scene: Scene, cfg: RolloutConfig, seed: int, want: int) -> list[Pose]:
    """Expert poses of a few goal episodes in this apartment: realistic views, in driving order."""
    poses: list[Pose] = []
    for task in ("objectnav", "imagenav"):
        for spec in make_specs(scene, task, 3, seed, cfg):
            poses += plan_goal_poses(scene, spec.start, spec.goal.instance_ids, cfg)
            if len(poses) >= want:
                return poses
    return poses


def render_fps(scene: Scene, poses: list[Pose], frames: int, visibility: bool,
               world: World | None = None) -> tuple[float, float, float]:
    """(frames/s, wall seconds, CPU seconds) of `frames` renders cycling through `poses`, after a warm-up; with
    `visibility`, each frame's pixel fractions too, as a rollout senses them."""
    world = world or scene.world
    frame = world.sense if visibility else lambda pose: world.render(pose, segmentation=False)
    for pose in poses[:10]:  # the GL context and first uploads are made here, outside the timing
        frame(pose)
    start, cpu = time.perf_counter(), time.process_time()
    for k in range(frames):
        frame(poses[k % len(poses)])
    seconds = time.perf_counter() - start
    return frames / seconds, seconds, time.process_time() - cpu


def rollout_rate(seed: int, episodes: int, cfg: RolloutConfig) -> tuple[float, int, int, float, float, dict]:
    """Steps/s over every task's expert episodes, timed from the first scene build to the last step."""
    steps = count = 0
    per_task: dict[str, dict] = {}
    start, cpu = time.perf_counter(), time.process_time()
    for task in TASKS:
        t0 = time.perf_counter()
        n = 0
        for ep in rollout_episodes(seed, task, episodes, seed=seed, rollout=cfg):
            n += len(ep.steps)
            count += 1
        per_task[task] = {"steps": n, "seconds": round(time.perf_counter() - t0, 3)}
        steps += n
    seconds = time.perf_counter() - start
    return steps / seconds, steps, count, seconds, time.process_time() - cpu, per_task


def machine_info() -> dict:
    import mujoco

    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu, "cpu_count": os.cpu_count(), "python": platform.python_version(), "mujoco": mujoco.__version__,
        "platform": platform.platform(), "mujoco_gl": os.environ.get("MUJOCO_GL"),
        "lp_num_threads": os.environ.get("LP_NUM_THREADS"),
        "openblas_num_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
    }


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    cfg = args.rollout
    vis = cfg.visibility
    scene = Scene.build(args.seed, rollout=cfg)
    full = World(scene.layout, cfg.camera, cfg.width, cfg.height, FULL_SEGMENTATION)
    try:
        poses = camera_poses(scene, cfg, args.seed, want=200)
        renders = {"rgb_fps": render_fps(scene, poses, args.frames, visibility=False),
                   "rgb_visibility_fps": render_fps(scene, poses, args.frames, visibility=True),
                   "rgb_full_segmentation_fps": render_fps(scene, poses, args.frames, True, full)}
    finally:
        full.close()
        scene.close()
    roll_sps, steps, episodes, roll_s, roll_cpu, per_task = rollout_rate(args.seed, args.episodes, cfg)
    # raw RGB again after the rollouts, pooled with the first: a machine whose speed drifts during the run (a
    # shared VM) then moves both sides of rollout / raw RGB alike, and the two halves show the drift
    scene = Scene.build(args.seed, rollout=cfg)
    try:
        again = render_fps(scene, camera_poses(scene, cfg, args.seed, want=200), args.frames, visibility=False)
    finally:
        scene.close()
    first = renders["rgb_fps"]
    rgb_halves = (args.frames / first[2], args.frames / again[2])
    renders["rgb_fps"] = (2 * args.frames / (first[1] + again[1]), first[1] + again[1], first[2] + again[2])
    wall = {name: fps for name, (fps, _, _) in renders.items()} | {"rollout_steps_per_s": roll_sps}
    # rates per CPU second: what one core does, less sensitive than wall time to other load on a shared machine
    cpu = {name: args.frames / cpu_s for name, (_, _, cpu_s) in renders.items()}
    cpu["rgb_fps"] = 2 * args.frames / renders["rgb_fps"][2]
    cpu["rollout_steps_per_s"] = steps / roll_cpu
    ratios = {f"{name.removesuffix('_fps')}_vs_rgb": round(cpu[name] / cpu["rgb_fps"], 3)
              for name in ("rgb_visibility_fps", "rgb_full_segmentation_fps")}
    ratios["rollout_vs_rgb"] = round(cpu["rollout_steps_per_s"] / cpu["rgb_fps"], 3)
    ratios["rollout_vs_rgb_wall"] = round(roll_sps / wall["rgb_fps"], 3)
    res = f"{cfg.width}x{cfg.height}"
    names = {"rgb_fps": f"raw RGB ({rgb_halves[0]:.0f} before, {rgb_halves[1]:.0f} after)",
             "rgb_visibility_fps": f"RGB + visibility ({vis.method} {vis.resolution or 'full'})",
             "rgb_full_segmentation_fps": "RGB + full-res segmentation"}
    rows = [(names[k], f"{args.frames * (2 if k == 'rgb_fps' else 1)} frames", renders[k][1], wall[k], cpu[k],
             "frames/s") for k in renders]
    rows.append((f"expert rollout, {episodes} episodes", f"{steps} steps", roll_s, roll_sps,
                 cpu["rollout_steps_per_s"], "steps/s"))
    print(f"sim throughput: apartment {args.seed} ({len(scene.layout.rooms)} rooms, "
          f"{len(scene.layout.instances)} objects), camera {cfg.camera}, {res}, "
          f"{len(poses)} expert camera poses")
    print(f"{'measurement':<38}{'work':>14}{'seconds':>10}{'rate':>10}{'per CPU s':>11}  unit")
    for name, work, secs, rate, cpu_rate, unit in rows:
        print(f"{name:<38}{work:>14}{secs:>10.2f}{rate:>10.1f}{cpu_rate:>11.1f}  {unit}")
    for task, t in per_task.items():
        rate = t["steps"] / t["seconds"] if t["seconds"] else math.nan
        print(f"  {task:<36}{t['steps']:>8} steps{t['seconds']:>10.2f}{rate:>10.1f}  steps/s")
    verdict = "meets" if ratios["rollout_vs_rgb"] >= TARGET_RATIO else "MISSES"
    print(f"rollout / raw RGB = {ratios['rollout_vs_rgb']:.2f} per CPU second ({verdict} the {TARGET_RATIO} "
          f"target; {ratios['rollout_vs_rgb_wall']:.2f} wall); RGB + visibility / RGB = "
          f"{ratios['rgb_visibility_vs_rgb']:.2f}; RGB + full segmentation / RGB = "
          f"{ratios['rgb_full_segmentation_vs_rgb']:.2f}")
    result = {
        "resolution": res, "camera": cfg.camera, "seed": args.seed, "frames": args.frames,
        "visibility": {"method": vis.method, "resolution": vis.resolution},
        **{k: round(v, 1) for k, v in wall.items()}, **ratios, "target_ratio": TARGET_RATIO,
        "rollout_steps": steps, "rollout_episodes": episodes, "rollout_seconds": round(roll_s, 3),
        "rollout_per_task": per_task, "per_cpu_second": {k: round(v, 1) for k, v in cpu.items()},
        "rgb_fps_per_cpu_s_before_after": [round(r, 1) for r in rgb_halves], "machine": machine_info(),
    }
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
