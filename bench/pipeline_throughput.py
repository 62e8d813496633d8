"""End-to-end build throughput against the simulator's own rollout rate, measured in the same run.

Builds the mini recipe at two sizes (each in a fresh process, one worker) and prints, on its last line, JSON with
end-to-end steps/s, the rollout rate inside the same build, their ratio (target >= 0.7: everything beyond
rendering costs under 30 %), bytes per step, and each size's peak RSS (it must not grow with the dataset).

    python bench/pipeline_throughput.py [--recipe manifests/mini.yaml] [--episodes 24 72]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

MEASURE = """
import dataclasses, json, resource, sys
from pathlib import Path
from navdata.build import build
from navdata.recipe import load_recipe
recipe = dataclasses.replace(load_recipe(sys.argv[1]), limit_episodes=int(sys.argv[2]))
manifest = build(recipe, Path(sys.argv[3]), progress=False).manifest
steps = manifest["dataset"]["steps"]
seconds = manifest["timings"]
size = sum(e["bytes"] for group in manifest["files"].values() for e in group)
print(json.dumps({
    "episodes": manifest["dataset"]["episodes"],
    "steps": steps,
    "build_seconds": seconds["build_seconds"],
    "rollout_seconds": seconds["unit_seconds_by_stage"]["rollout"],
    "bytes": size,
    "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
}))
"""


def measure(recipe: Path, episodes: int) -> dict:
    with tempfile.TemporaryDirectory(prefix="navdata-bench-") as tmp:
        done = subprocess.run([sys.executable, "-c", MEASURE, str(recipe), str(episodes), str(Path(tmp) / "out")],
                              cwd=REPO, capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recipe", type=Path, default=REPO / "manifests" / "mini.yaml")
    parser.add_argument("--episodes", type=int, nargs=2, default=[24, 72], metavar=("SMALL", "LARGE"))
    args = parser.parse_args()
    runs = [measure(args.recipe, n) for n in args.episodes]
    large = runs[-1]
    end_to_end = large["steps"] / large["build_seconds"]
    rollout = large["steps"] / large["rollout_seconds"]
    for run in runs:
        print(f"{run['episodes']} episodes, {run['steps']} steps: {run['build_seconds']:.1f} s, "
              f"peak RSS {run['peak_rss_mib']:.0f} MiB", file=sys.stderr)
    print(json.dumps({
        "recipe": args.recipe.name,
        "end_to_end_steps_per_s": round(end_to_end, 2),
        "sim_rollout_steps_per_s": round(rollout, 2),
        "ratio": round(end_to_end / rollout, 3),
        "bytes_per_step": round(large["bytes"] / large["steps"], 1),
        "peak_rss_mib": {f"{run['steps']}_steps": round(run["peak_rss_mib"], 1) for run in runs},
    }))


if __name__ == "__main__":
    main()
