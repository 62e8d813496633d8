"""Scaling of `navdata build` across executors, all measured in one run on the same small recipe.

Builds the recipe (capped at LARGE episodes) with 1 local worker, 2 local workers and Ray with 2 workers, each in
a fresh process, and checks the three give the same content hash. Targets: 2 local workers >= 1.6x one worker
(on 2 cores); Ray within 15 % of local with the same worker count. The Ray cluster is started before the clock
starts, as a `ray start` cluster would be; its start-up time is reported apart. Peak RSS per worker process
(the largest any worker reported in its unit markers) is measured at SMALL and LARGE episodes: it must not grow
with the dataset. Last, one worker builds the first --full-scenes apartments of the full-scale recipe exactly as
the full build runs them (the same units of `work.episodes_per_unit` episodes, every episode of each apartment,
the same seeds); its per-core rate gives the core-hours for all of the recipe's episodes.

Each run also reports the CPU time its units got (`cores_used` = unit CPU-seconds / wall seconds): on a machine
others are using, 2 workers that get ~1 core between them cannot show a 2x speedup, and this tells that apart from
a build that does not parallelise. The core-hours use steps per unit CPU-second, which such sharing barely moves.

    python bench/scaling.py [--recipe manifests/mini.yaml] [--episodes 32 96]
                            [--full-recipe manifests/nav-adacot-2.9m.yaml] [--full-scenes 1]

Prints a table, then JSON on its last line. Figures from a shared machine are pessimistic and noisy.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
CLUSTER_CORES = 64

MEASURE = """
import dataclasses, json, shutil, sys, tempfile, time
from pathlib import Path
from navdata.build import build
from navdata.execution.executors import RayExecutor, make_executor
from navdata.plan import plan_units
from navdata.recipe import load_recipe

recipe_path, episodes, out, kind, workers = sys.argv[1:6]
workers, out = int(workers), Path(out)
full = load_recipe(recipe_path)
if episodes.startswith("scenes:"):  # the first N apartments of the plan, unit for unit as the full build has them
    recipe = dataclasses.replace(full, scenes=dataclasses.replace(full.scenes, count=int(episodes[7:])))
else:
    recipe = dataclasses.replace(full, limit_episodes=int(episodes))
ray_init_seconds = None
if kind == "ray":
    import ray
    temp_dir = tempfile.mkdtemp(prefix="ray-bench-")
    started = time.perf_counter()
    ray.init(num_cpus=workers, include_dashboard=False, logging_level="WARNING", _temp_dir=temp_dir)
    ray_init_seconds = time.perf_counter() - started
    executor = RayExecutor(workers)
else:
    executor = make_executor(workers)
started = time.perf_counter()
manifest = build(recipe, out, executor=executor, progress=False).manifest
seconds = time.perf_counter() - started
if kind == "ray":
    ray.shutdown()
    shutil.rmtree(temp_dir, ignore_errors=True)
print(json.dumps({
    "steps": manifest["dataset"]["steps"],
    "episodes": manifest["dataset"]["episodes"],
    "seconds": seconds,
    "ray_init_seconds": ray_init_seconds,
    "content_hash": manifest["content_hash"],
    "worker_peak_rss_mib": manifest["timings"]["worker_peak_rss_mib"],
    "worker_processes": manifest["timings"]["worker_processes"],
    "unit_cpu_seconds": manifest["timings"]["unit_seconds_by_stage"]["unit_cpu"],
    "assemble_seconds": manifest["timings"]["assemble_seconds"],
    "planned_episodes": sum(u.count for u in plan_units(full)),
}))
"""


def measure(recipe: Path, episodes: int | str, kind: str, workers: int) -> dict:
    with tempfile.TemporaryDirectory(prefix="navdata-scaling-") as tmp:
        done = subprocess.run(
            [sys.executable, "-c", MEASURE, str(recipe), str(episodes), str(Path(tmp) / "out"), kind, str(workers)],
            cwd=REPO, capture_output=True, text=True,
        )
    if done.returncode != 0:
        sys.exit(f"{kind} x{workers} at {episodes} episodes failed:\n{done.stderr[-3000:]}")
    run = json.loads(done.stdout.strip().splitlines()[-1])
    return run | {"steps_per_s": run["steps"] / run["seconds"],
                  "cores_used": run["unit_cpu_seconds"] / run["seconds"],
                  "steps_per_cpu_s": run["steps"] / run["unit_cpu_seconds"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recipe", type=Path, default=REPO / "manifests" / "mini.yaml")
    parser.add_argument("--episodes", type=int, nargs=2, default=[32, 96], metavar=("SMALL", "LARGE"))
    parser.add_argument("--full-recipe", type=Path, default=REPO / "manifests" / "nav-adacot-2.9m.yaml")
    parser.add_argument("--full-scenes", type=int, default=1, help="apartments of the full plan to build (default 1)")
    args = parser.parse_args()
    small, large = args.episodes
    load_before = os.getloadavg()[0]

    runs = {name: measure(args.recipe, large, kind, workers)
            for name, kind, workers in (("local_1", "local", 1), ("local_2", "local", 2), ("ray_2", "ray", 2))}
    small_runs = {name: measure(args.recipe, small, kind, 2) for name, kind in (("local_2", "local"), ("ray_2", "ray"))}
    full = measure(args.full_recipe, f"scenes:{args.full_scenes}", "local", 1)
    load_after = os.getloadavg()[0]

    rate = {name: run["steps_per_s"] for name, run in runs.items()}
    speedup = rate["local_2"] / rate["local_1"]
    ray_ratio = rate["ray_2"] / rate["local_2"]
    rss = {name: {f"{small_runs[name]['steps']}_steps": small_runs[name]["worker_peak_rss_mib"],
                  f"{runs[name]['steps']}_steps": runs[name]["worker_peak_rss_mib"]} for name in small_runs}
    steps_per_episode = full["steps"] / full["episodes"]
    full_steps = full["planned_episodes"] * steps_per_episode
    core_hours = full_steps / full["steps_per_cpu_s"] / 3600
    assemble_rate = full["steps"] / full["assemble_seconds"]
    # a 64-core Ray cluster: the units spread over every core, then the driver assembles the shards alone
    cluster_hours = core_hours / CLUSTER_CORES + full_steps / assemble_rate / 3600

    print(f"{args.recipe.name}, {runs['local_1']['episodes']} episodes / {runs['local_1']['steps']} steps "
          f"(load average {load_before:.1f} before, {load_after:.1f} after, {os.cpu_count()} CPUs)")
    print("| executor | steps/s | seconds | cores used | steps/CPU-s | peak RSS/worker (MiB) | content hash     |")
    for name, run in runs.items():
        print(f"| {name:<8} | {run['steps_per_s']:7.1f} | {run['seconds']:7.1f} | {run['cores_used']:10.2f} | "
              f"{run['steps_per_cpu_s']:11.1f} | {run['worker_peak_rss_mib']:21.0f} | {run['content_hash'][:16]} |")
    print(f"2 local workers vs 1: {speedup:.2f}x (target >= 1.6); Ray vs local, 2 workers: {ray_ratio:.2f} "
          f"(target >= 0.85); Ray cluster start {runs['ray_2']['ray_init_seconds']:.1f} s (not in the rate)")
    for name, sizes in rss.items():
        by_size = ", ".join(f"{size.replace('_', ' ')}: {mib:.0f} MiB" for size, mib in sizes.items())
        print(f"peak RSS per worker, {name}: {by_size}")
    print(f"full scale ({args.full_recipe.name}): {full['steps_per_cpu_s']:.1f} steps per CPU-second "
          f"({full['steps_per_s']:.1f} steps/s wall, one worker), "
          f"{steps_per_episode:.1f} steps/episode x {full['planned_episodes']} episodes = {full_steps / 1e6:.2f}M "
          f"steps -> {core_hours:.0f} core-hours; assembly (serial, on the driver) "
          f"{assemble_rate:.0f} steps/s; on {CLUSTER_CORES} cores about {cluster_hours * 60:.0f} minutes, "
          "assembly included")
    print(json.dumps({
        "recipe": args.recipe.name,
        "steps": runs["local_1"]["steps"],
        "steps_per_s": {name: round(value, 2) for name, value in rate.items()},
        "cores_used": {name: round(run["cores_used"], 2) for name, run in runs.items()},
        "steps_per_cpu_s": {name: round(run["steps_per_cpu_s"], 2) for name, run in runs.items()},
        "speedup_2_local_vs_1": round(speedup, 3),
        "ray_vs_local_2_workers": round(ray_ratio, 3),
        "targets": {"speedup_2_local_vs_1": 1.6, "ray_vs_local_2_workers": 0.85},
        "same_content_hash": len({run["content_hash"] for run in runs.values()}) == 1,
        "ray_init_seconds": round(runs["ray_2"]["ray_init_seconds"], 2),
        "peak_rss_per_worker_mib": rss,
        "full_scale": {
            "recipe": args.full_recipe.name,
            "sample_steps": full["steps"],
            "steps_per_cpu_s": round(full["steps_per_cpu_s"], 2),
            "steps_per_s_wall_one_worker": round(full["steps_per_s"], 2),
            "steps_per_episode": round(steps_per_episode, 2),
            "planned_episodes": full["planned_episodes"],
            "estimated_steps": round(full_steps),
            "core_hours": round(core_hours, 1),
            "assemble_steps_per_s": round(assemble_rate, 1),
            f"wall_hours_{CLUSTER_CORES}_cores": round(cluster_hours, 2),
        },
        "load_average_1m": [round(load_before, 2), round(load_after, 2)],
        "cpus": os.cpu_count(),
    }))


if __name__ == "__main__":
    main()
