"""End-to-end build throughput against the expert rollout and raw RGB rendering, all measured in one process.

Builds the first --scenes apartments of --recipe exactly as a full build runs them: the same work units (the
recipe's `work.episodes_per_unit` episodes each, all of an apartment's episodes, one scene build per unit), the
same seeds, one worker. In the same fresh process it measures raw RGB rendering on the first apartment (the
camera moving along expert poses) before the expert rollouts of the same units alone and again after the build,
pooled, so the three rates share the machine's state. Rates are steps (frames) per CPU-second of this process:
other load on a shared machine slows the wall clock but barely moves them.

Prints a table, then on its last line JSON: the three rates, build / rollout, build / raw RGB (target >= 0.5),
rollout / raw RGB, where the build's unit time goes by stage, assembly rate, bytes per step, peak RSS.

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
from sim_throughput import camera_poses, render_fps
from navdata.build import build
from navdata.plan import plan_units
from navdata.recipe import load_recipe
from navdata.execution.units import rollout_config, sim_episodes
from sim.rollout import Scene, release_scenes

recipe_path, scenes, frames, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), Path(sys.argv[4])
full = load_recipe(recipe_path)
# the first `scenes` apartments of the full plan: same scene seeds, tasks, unit sizes and rollout seeds
recipe = dataclasses.replace(full, scenes=dataclasses.replace(full.scenes, count=scenes))
units = plan_units(recipe)
cfg = rollout_config(recipe)


def rgb_cpu_seconds():  # of `frames` raw RGB frames on the first apartment, its scene built outside the timing
    scene = Scene.build(units[0].scene_seed, rollout=cfg)
    try:
        return render_fps(scene, camera_poses(scene, cfg, 0, want=200), frames, visibility=False)[2]
    finally:
        scene.close()


# raw RGB is measured before the rollouts and again after the build, and pooled: a machine whose speed drifts
# during the run (a shared VM) moves both sides of the ratios alike, and the two halves show the drift
rgb_before = rgb_cpu_seconds()
cpu = time.process_time()
rollout_steps = sum(len(ep.steps) for u in units for ep in sim_episodes(recipe, u))
rollout_cpu = time.process_time() - cpu
release_scenes()  # the build starts without the scene the rollouts kept, as a fresh worker does
cpu = time.process_time()
manifest = build(recipe, out, progress=False).manifest
build_cpu = time.process_time() - cpu
rgb_after = rgb_cpu_seconds()
timings = manifest["timings"]
print(json.dumps({
    "units": len(units), "episodes": manifest["dataset"]["episodes"], "steps": manifest["dataset"]["steps"],
    "rgb_frames_per_cpu_s": 2 * frames / (rgb_before + rgb_after),
    "rgb_frames_per_cpu_s_before_after": [frames / rgb_before, frames / rgb_after], "rollout_steps": rollout_steps,
    "rollout_steps_per_cpu_s": rollout_steps / rollout_cpu, "build_cpu_seconds": build_cpu,
    "build_seconds": timings["build_seconds"], "assemble_seconds": timings["assemble_seconds"],
    "unit_seconds_by_stage": timings["unit_seconds_by_stage"],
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
    parser.add_argument("--frames", type=int, default=400, help="frames of the raw RGB measurement (default 400)")
    args = parser.parse_args()
    if args.scenes < 1 or args.frames < 1:
        parser.error("--scenes and --frames must be >= 1")
    run = measure(args.recipe, args.scenes, args.frames)
    build_rate = run["steps"] / run["build_cpu_seconds"]
    rgb, rollout = run["rgb_frames_per_cpu_s"], run["rollout_steps_per_cpu_s"]
    stages = run["unit_seconds_by_stage"]
    unit_wall = stages["unit"]
    print(f"{args.recipe.name}, first {args.scenes} apartment(s): {run['units']} units, {run['episodes']} episodes, "
          f"{run['steps']} steps, one worker")
    print(f"{'measurement':<46}{'per CPU-second':>16}  unit")
    before, after = run["rgb_frames_per_cpu_s_before_after"]
    for name, rate in ((f"raw render, RGB ({before:.0f} before, {after:.0f} after)", rgb),
                       ("expert rollouts (same units)", rollout),
                       ("build (units + assembly)", build_rate)):
        print(f"{name:<46}{rate:>16.1f}  steps/s")
    share = {k: round(v / unit_wall, 3) for k, v in stages.items() if k not in ("unit", "unit_cpu")}
    print("unit wall time by stage: " + ", ".join(f"{k} {v:.0%}" for k, v in share.items()))
    verdict = "meets" if build_rate / rgb >= TARGET_BUILD_VS_RGB else "MISSES"
    print(f"build / raw RGB = {build_rate / rgb:.2f} ({verdict} the {TARGET_BUILD_VS_RGB} target); "
          f"build / rollout = {build_rate / rollout:.2f}; rollout / raw RGB = {rollout / rgb:.2f}")
    result = {
        "recipe": args.recipe.name, "scenes": args.scenes, "units": run["units"], "episodes": run["episodes"],
        "steps": run["steps"],
        "per_cpu_second": {"rgb_fps": round(rgb, 1), "rollout_steps_per_s": round(rollout, 1),
                           "build_steps_per_s": round(build_rate, 1)},
        "build_vs_rgb": round(build_rate / rgb, 3), "build_vs_rollout": round(build_rate / rollout, 3),
        "rollout_vs_rgb": round(rollout / rgb, 3), "target_build_vs_rgb": TARGET_BUILD_VS_RGB,
        "rgb_fps_before_after": [round(r, 1) for r in run["rgb_frames_per_cpu_s_before_after"]],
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
