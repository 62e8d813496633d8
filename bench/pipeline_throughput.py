"""End-to-end build throughput against the expert rollout and raw RGB rendering of its frames, in one process.

Builds the first --scenes apartments of --recipe exactly as a full build runs them: the same work units (the
recipe's `work.episodes_per_unit` episodes each, all of an apartment's episodes, the apartment's scene kept from
unit to unit as a worker keeps it), the same seeds, one worker. In the same fresh process it first runs the expert
rollouts of the same units alone, then the build. Beside both, episode by episode, raw RGB is measured in scenes of
their own (`sim_throughput.FrameReplay`): each episode's own frames rendered again, RGB only, and as many frames
along expert camera poses without people; its CPU time is left out of the rollouts' and the build's. The rates
then share the machine's state with what they are compared with (a shared VM's speed swings by up to 2x for
seconds at a time). Rates are steps (frames) per CPU-second of this process.

Prints a table, then on its last line JSON: the rates, build / rollout, build / raw RGB of its own frames (target
>= 0.5), rollout / raw RGB, the same against the camera-pose frames, where the build's unit time goes by stage,
assembly rate, bytes per step, peak RSS (of this process, the replays' scenes included: `bench/scaling.py` gives a
worker's).

    python bench/pipeline_throughput.py [--recipe manifests/nav-adacot-2.9m.yaml] [--scenes 1] [--frames 400]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
TARGET_BUILD_VS_RGB = 0.5

MEASURE = """
import dataclasses, json, resource, sys, time
from pathlib import Path
sys.path.insert(0, "bench")
import sim  # first: picks the headless GL backend before MuJoCo loads
from sim_throughput import FrameReplay, beside, camera_poses
from navdata.build import build
from navdata.plan import plan_units
from navdata.recipe import load_recipe
from navdata.execution.units import SIM_ROLLOUTS, rollout_config, sim_episodes
from sim.rollout import Scene, make_specs, release_scenes

recipe_path, scenes, frames, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), Path(sys.argv[4])
full = load_recipe(recipe_path)
# the first `scenes` apartments of the full plan: same scene seeds, tasks, unit sizes and rollout seeds
recipe = dataclasses.replace(full, scenes=dataclasses.replace(full.scenes, count=scenes))
units = plan_units(recipe)
cfg = rollout_config(recipe)
# the replays' scenes and the units' specs, made before anything is timed
seeds = dict.fromkeys(u.scene_seed for u in units)
replay_scenes = {seed: Scene.build(seed, recipe.scenes.to_scene_config(), cfg) for seed in seeds}
first = replay_scenes[units[0].scene_seed]
replay = FrameReplay(first.world, camera_poses(first, cfg, 0, want=200))
for u in units:
    replay.add(replay_scenes[u.scene_seed].world,
               make_specs(replay_scenes[u.scene_seed], u.task, u.count, u.seed, cfg, u.task_split))
for k in range(frames):  # the GL contexts, first uploads and shader variants, outside the timing
    first.world.render(replay.poses[k % len(replay.poses)], segmentation=False)

spent = [0.0]
cpu = time.process_time()
rollout_steps = sum(len(ep.steps) for u in units for ep in beside(sim_episodes(recipe, u), replay, spent))
rollout_cpu = time.process_time() - cpu - spent[0]
rollout_rates = replay.rates()
release_scenes()  # the build starts without the scene the rollouts kept, as a fresh worker does


class Beside:  # the build's own episode source, each episode replayed once the build asks for the next
    def plan(self, recipe):
        return SIM_ROLLOUTS.plan(recipe)

    def episodes(self, recipe, unit):
        return beside(SIM_ROLLOUTS.episodes(recipe, unit), replay, build_spent)

    def manifest_sections(self):
        return SIM_ROLLOUTS.manifest_sections()


replay.restart()
build_spent = [0.0]
cpu = time.process_time()
manifest = build(recipe, out, progress=False, source=Beside()).manifest
build_cpu = time.process_time() - cpu - build_spent[0]
timings = manifest["timings"]
stages = timings["unit_seconds_by_stage"]
for stage in ("unit", "unit_cpu", "rollout"):  # the replays ran inside the units' rollout stage: left out
    stages[stage] -= build_spent[0]
print(json.dumps({
    "units": len(units), "episodes": manifest["dataset"]["episodes"], "steps": manifest["dataset"]["steps"],
    "rollout_steps": rollout_steps, "rollout_steps_per_cpu_s": rollout_steps / rollout_cpu,
    "rgb_beside_rollouts": rollout_rates, "rgb_beside_build": replay.rates(),
    "build_cpu_seconds": build_cpu,
    "build_seconds": timings["build_seconds"] - build_spent[0], "assemble_seconds": timings["assemble_seconds"],
    "unit_seconds_by_stage": stages,
    "bytes": sum(e["bytes"] for group in manifest["files"].values() for e in group),
    "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
}))
"""


def measure(recipe: Path, scenes: int, frames: int) -> dict:
    with tempfile.TemporaryDirectory(prefix="navdata-bench-") as tmp:
        done = subprocess.run(
            [sys.executable, "-c", MEASURE, str(recipe), str(scenes), str(frames), str(Path(tmp) / "out")],
            cwd=REPO, capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"the measurement failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recipe", type=Path, default=REPO / "manifests" / "nav-adacot-2.9m.yaml")
    parser.add_argument("--scenes", type=int, default=1, help="apartments of the plan to build (default 1)")
    parser.add_argument("--frames", type=int, default=400,
                        help="warm-up frames rendered before anything is timed (default 400)")
    args = parser.parse_args()
    if args.scenes < 1 or args.frames < 1:
        parser.error("--scenes and --frames must be >= 1")
    run = measure(args.recipe, args.scenes, args.frames)
    build_rate = run["steps"] / run["build_cpu_seconds"]
    rollout = run["rollout_steps_per_cpu_s"]
    by_rollout, by_build = run["rgb_beside_rollouts"], run["rgb_beside_build"]
    rgb, rgb_poses = by_build["rgb_own_frames_fps"], by_build["rgb_camera_poses_fps"]
    stages = run["unit_seconds_by_stage"]
    unit_wall = stages["unit"]
    print(f"{args.recipe.name}, first {args.scenes} apartment(s): {run['units']} units, {run['episodes']} episodes, "
          f"{run['steps']} steps, one worker")
    print(f"{'measurement':<50}{'per CPU-second':>16}  unit")
    for name, rate, unit in (("expert rollouts (same units)", rollout, "steps/s"),
                             ("  beside them: raw RGB of their own frames", by_rollout["rgb_own_frames_fps"],
                              "frames/s"),
                             ("  beside them: raw RGB, camera poses", by_rollout["rgb_camera_poses_fps"], "frames/s"),
                             ("build (units + assembly)", build_rate, "steps/s"),
                             ("  beside it: raw RGB of its own frames", rgb, "frames/s"),
                             ("  beside it: raw RGB, camera poses", rgb_poses, "frames/s")):
        print(f"{name:<50}{rate:>16.1f}  {unit}")
    share = {k: round(v / unit_wall, 3) for k, v in stages.items() if k not in ("unit", "unit_cpu")}
    print("unit wall time by stage: " + ", ".join(f"{k} {v:.0%}" for k, v in share.items()))
    rollout_vs_rgb = rollout / by_rollout["rgb_own_frames_fps"]
    verdict = "meets" if build_rate / rgb >= TARGET_BUILD_VS_RGB else "MISSES"
    print(f"build / raw RGB of its own frames = {build_rate / rgb:.2f} ({verdict} the {TARGET_BUILD_VS_RGB} target; "
          f"{build_rate / rgb_poses:.2f} against camera-pose frames); build / rollout = {build_rate / rollout:.2f}; "
          f"rollout / raw RGB of its own frames = {rollout_vs_rgb:.2f}")
    result = {
        "recipe": args.recipe.name, "scenes": args.scenes, "units": run["units"], "episodes": run["episodes"],
        "steps": run["steps"],
        "per_cpu_second": {"rgb_fps": round(rgb, 1), "rgb_camera_poses_fps": round(rgb_poses, 1),
                           "rollout_steps_per_s": round(rollout, 1), "build_steps_per_s": round(build_rate, 1),
                           "beside_rollouts": {k: round(v, 1) for k, v in by_rollout.items()}},
        "build_vs_rgb": round(build_rate / rgb, 3), "build_vs_rgb_camera_poses": round(build_rate / rgb_poses, 3),
        "build_vs_rollout": round(build_rate / rollout, 3), "rollout_vs_rgb": round(rollout_vs_rgb, 3),
        "rollout_vs_rgb_camera_poses": round(rollout / by_rollout["rgb_camera_poses_fps"], 3),
        "target_build_vs_rgb": TARGET_BUILD_VS_RGB,
        "build_steps_per_s_wall": round(run["steps"] / run["build_seconds"], 1),
        "unit_wall_share_by_stage": share,
        "assemble_steps_per_s": round(run["steps"] / run["assemble_seconds"], 1),
        "bytes_per_step": round(run["bytes"] / run["steps"], 1),
        "peak_rss_mib": round(run["peak_rss_mib"], 1),
    }
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
