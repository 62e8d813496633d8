"""Simulator throughput: the expert rollout against raw RGB rendering of its own frames, in one run, one process.

1. Raw render rates at --resolution on one built apartment, the camera moving along expert poses (the poses the
   rollouts visit, so the frames have the same content as a dataset's): RGB only; RGB + the cheap visibility pass
   the rollouts use (`sim.visibility`, default `occlusion`), reduced to pixel fractions as a rollout's
   `World.sense` does; RGB + full-resolution segmentation, the same way. The three take turns, 20 frames at a time.
2. Expert-rollout steps/s: `sim.rollout.rollout_episodes` for --episodes episodes of every task, timed end to end
   (scene build, episode specs, planning, rendering, visibility, facts); the four calls share one scene build, as a
   build's units of one apartment do in one worker. The default, 34 of each task, is an apartment's worth: the full
   recipe runs 135 episodes in each apartment, as 8-9 units of 16 one after another on the scene they keep, so the
   scene build and the people's waypoint fields are shared by that many (16, one unit per task, shares them among
   64 and measures about 0.04 lower).
3. Beside the rollouts, episode by episode (`FrameReplay`): each finished episode's own frames rendered again, RGB
   only, in a scene of its own (the robot's poses, the people where they stood: the frames a dataset stores, each
   checked to be the same bytes), and as many frames along the expert camera poses of 1 without people.

The targets compare the rollout with 3, which share the machine's state with it: on a shared VM whose speed swings
by up to 2x for seconds at a time, rates measured a minute apart differ by more than the effects measured. Rates
are per CPU-second of this process. Prints a table, then as its last line a JSON object with the rates and rollout
/ raw RGB of its own frames (target >= 0.65: everything a rollout does beyond its RGB frame costs under about half a
frame), the same against the camera-pose frames, plus machine info.

    python bench/sim_throughput.py [--frames 400] [--episodes 34] [--resolution 224] [--seed 0]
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
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import sim  # noqa: E402, F401  (first: picks the headless GL backend before MuJoCo loads)
from sim.records import TASKS, Episode, Pose  # noqa: E402
from sim.rollout import (  # noqa: E402
    RolloutConfig,
    Scene,
    make_specs,
    place_people,
    plan_goal_poses,
    rollout_episodes,
    stage_people,
)
from sim.tasks import EpisodeSpec  # noqa: E402
from sim.visibility import VisibilityConfig  # noqa: E402
from sim.world import World  # noqa: E402

FULL_SEGMENTATION = VisibilityConfig("segmentation", None)

TARGET_RATIO = 0.65
CHUNK = 20  # frames each raw setting renders before the next takes its turn


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=_positive, default=400, help="frames per raw render measurement (default 400)")
    p.add_argument("--episodes", type=_positive, default=34,
                   help="expert episodes per task, one rollout_episodes call each, all on one scene build (default "
                        "34: the 135 episodes a full-recipe apartment runs)")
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


def render_rates(renders: dict[str, Callable[[Pose], object]], poses: list[Pose], frames: int
                 ) -> dict[str, tuple[float, float]]:
    """(wall, CPU) seconds of `frames` frames of each of `renders`, cycling through `poses`, the settings taking
    turns CHUNK frames at a time (the first of each turn rotating) after a warm-up, so drift hits them alike."""
    for render in renders.values():
        for pose in poses[:10]:  # the GL contexts and first uploads are made here, outside the timing
            render(pose)
    names = list(renders)
    spent = {name: [0.0, 0.0] for name in names}
    for turn, first in enumerate(range(0, frames, CHUNK)):
        for name in names[turn % len(names):] + names[:turn % len(names)]:
            render = renders[name]
            start, cpu = time.perf_counter(), time.process_time()
            for k in range(first, min(first + CHUNK, frames)):
                render(poses[k % len(poses)])
            spent[name][0] += time.perf_counter() - start
            spent[name][1] += time.process_time() - cpu
    return {name: (wall, cpu) for name, (wall, cpu) in spent.items()}


class FrameReplay:
    """Raw RGB rendering timed beside expert rollouts, one finished episode at a time, in scenes of its own.

    `after(episode)` renders the episode's own frames again, RGB only (its robot poses, its people where they were
    at each step: the frames a dataset stores, checked to be the same bytes), then as many frames along `poses`
    with nobody in view. Built from the same seeds, a scene of its own makes the same specs and frames.
    """

    def __init__(self, world: World, poses: list[Pose]) -> None:
        self.poses_world, self.poses = world, poses
        self._specs: dict[str, tuple[World, EpisodeSpec]] = {}
        self._next_pose = 0
        self.restart()

    def add(self, world: World, specs: Iterable[EpisodeSpec]) -> None:
        """The specs of episodes to come (made in `world`'s scene, outside any timing)."""
        self._specs.update((spec.episode_id, (world, spec)) for spec in specs)

    def after(self, episode: Episode) -> float:
        """Replay `episode`; returns all the CPU seconds this took, for the caller to leave out of its own."""
        spent = time.process_time()
        world, spec = self._specs[episode.episode_id]
        stage_people(world, spec)
        frames = []
        cpu = time.process_time()
        for k, step in enumerate(episode.steps):
            place_people(world, spec, k)
            frames.append(world.render(step.pose, segmentation=False)[0])
        self.own_cpu += time.process_time() - cpu
        self.own_frames += len(frames)
        if not all(np.array_equal(frame, step.rgb) for frame, step in zip(frames, episode.steps, strict=True)):
            sys.exit(f"the replay of {episode.episode_id} rendered other frames than its rollout")
        self.poses_world.park_everyone()
        cpu = time.process_time()
        for _ in episode.steps:
            self.poses_world.render(self.poses[self._next_pose % len(self.poses)], segmentation=False)
            self._next_pose += 1
        self.pose_cpu += time.process_time() - cpu
        self.pose_frames += len(episode.steps)
        return time.process_time() - spent

    def restart(self) -> None:
        """Zero the counts for a new measurement; the specs stay."""
        self.own_frames = self.pose_frames = 0
        self.own_cpu = self.pose_cpu = 0.0

    def rates(self) -> dict[str, float]:
        """Frames per CPU-second: the episodes' own frames, and those along the camera poses."""
        return {"rgb_own_frames_fps": self.own_frames / self.own_cpu,
                "rgb_camera_poses_fps": self.pose_frames / self.pose_cpu}


def beside(episodes: Iterable[Episode], replay: FrameReplay, spent: list[float]) -> Iterator[Episode]:
    """`episodes`, each replayed once its consumer asks for the next; the replays' CPU seconds add to spent[0]."""
    for episode in episodes:
        yield episode
        spent[0] += replay.after(episode)


def rollout_rate(seed: int, episodes: int, cfg: RolloutConfig, replay: FrameReplay
                 ) -> tuple[int, int, float, float, dict]:
    """(steps, episodes, wall s, CPU s, per task) of every task's expert episodes, timed from the first scene build
    to the last step, the replays beside them left out."""
    steps = count = 0
    per_task: dict[str, dict] = {}
    spent = [0.0]
    start, cpu = time.perf_counter(), time.process_time()
    for task in TASKS:
        t0, replayed = time.perf_counter(), spent[0]
        n = 0
        for ep in beside(rollout_episodes(seed, task, episodes, seed=seed, rollout=cfg), replay, spent):
            n += len(ep.steps)
            count += 1
        per_task[task] = {"steps": n, "seconds": round(time.perf_counter() - t0 - (spent[0] - replayed), 3)}
        steps += n
    # wall time less the replays' CPU time: they run on this core, so the two differ only by what waits
    return steps, count, time.perf_counter() - start - spent[0], time.process_time() - cpu - spent[0], per_task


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
    scene = Scene.build(args.seed, rollout=cfg)  # the raw renders, and the replays of the rollouts' frames
    full = World(scene.layout, cfg.camera, cfg.width, cfg.height, FULL_SEGMENTATION)
    try:
        poses = camera_poses(scene, cfg, args.seed, want=200)
        world = scene.world
        renders = render_rates({"rgb_fps": lambda pose: world.render(pose, segmentation=False),
                                "rgb_visibility_fps": world.sense, "rgb_full_segmentation_fps": full.sense},
                               poses, args.frames)
        replay = FrameReplay(world, poses)
        for task in TASKS:
            replay.add(world, make_specs(scene, task, args.episodes, args.seed, cfg))
        steps, episodes, roll_s, roll_cpu, per_task = rollout_rate(args.seed, args.episodes, cfg, replay)
    finally:
        full.close()
        scene.close()
    wall = {name: args.frames / seconds for name, (seconds, _) in renders.items()}
    cpu = {name: args.frames / cpu_s for name, (_, cpu_s) in renders.items()}
    cpu |= replay.rates()
    cpu["rollout_steps_per_s"] = steps / roll_cpu
    wall["rollout_steps_per_s"] = steps / roll_s
    ratios = {f"{name.removesuffix('_fps')}_vs_rgb": round(cpu[name] / cpu["rgb_fps"], 3)
              for name in ("rgb_visibility_fps", "rgb_full_segmentation_fps")}
    ratios["rollout_vs_rgb"] = round(cpu["rollout_steps_per_s"] / cpu["rgb_own_frames_fps"], 3)
    ratios["rollout_vs_rgb_camera_poses"] = round(cpu["rollout_steps_per_s"] / cpu["rgb_camera_poses_fps"], 3)
    res = f"{cfg.width}x{cfg.height}"
    rows = [("raw RGB", f"{args.frames} frames", cpu["rgb_fps"], "frames/s"),
            (f"RGB + visibility ({vis.method} {vis.resolution or 'full'})", f"{args.frames} frames",
             cpu["rgb_visibility_fps"], "frames/s"),
            ("RGB + full-res segmentation", f"{args.frames} frames", cpu["rgb_full_segmentation_fps"], "frames/s"),
            (f"expert rollout, {episodes} episodes", f"{steps} steps", cpu["rollout_steps_per_s"], "steps/s"),
            ("  beside it: raw RGB of its own frames", f"{replay.own_frames} frames", cpu["rgb_own_frames_fps"],
             "frames/s"),
            ("  beside it: raw RGB, camera poses", f"{replay.pose_frames} frames", cpu["rgb_camera_poses_fps"],
             "frames/s")]
    print(f"sim throughput: apartment {args.seed} ({len(scene.layout.rooms)} rooms, "
          f"{len(scene.layout.instances)} objects), camera {cfg.camera}, {res}, "
          f"{len(poses)} expert camera poses")
    print(f"{'measurement':<42}{'work':>14}{'per CPU s':>11}  unit")
    for name, work, cpu_rate, unit in rows:
        print(f"{name:<42}{work:>14}{cpu_rate:>11.1f}  {unit}")
    for task, t in per_task.items():
        rate = t["steps"] / t["seconds"] if t["seconds"] else math.nan
        print(f"  {task:<40}{t['steps']:>8} steps{rate:>11.1f}  steps/s (wall)")
    verdict = "meets" if ratios["rollout_vs_rgb"] >= TARGET_RATIO else "MISSES"
    print(f"rollout / raw RGB of its own frames = {ratios['rollout_vs_rgb']:.2f} per CPU second ({verdict} the "
          f"{TARGET_RATIO} target); against camera-pose frames {ratios['rollout_vs_rgb_camera_poses']:.2f}; "
          f"RGB + visibility / RGB = {ratios['rgb_visibility_vs_rgb']:.2f}; RGB + full segmentation / RGB = "
          f"{ratios['rgb_full_segmentation_vs_rgb']:.2f}")
    result = {
        "resolution": res, "camera": cfg.camera, "seed": args.seed, "frames": args.frames,
        "visibility": {"method": vis.method, "resolution": vis.resolution},
        **{k: round(v, 1) for k, v in wall.items()}, **ratios, "target_ratio": TARGET_RATIO,
        "rollout_steps": steps, "rollout_episodes": episodes, "rollout_seconds": round(roll_s, 3),
        "rollout_per_task": per_task, "per_cpu_second": {k: round(v, 1) for k, v in cpu.items()},
        "machine": machine_info(),
    }
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
