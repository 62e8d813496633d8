"""Peak memory of `navdata audit` on the mini build against a build 10x its size: it must stay flat.

Builds (or reuses) the mini recipe and the same recipe with `--scale` times the apartments (128 px, as mini), then
runs the audit on each in a fresh process and reads that process's peak RSS. A flat audit holds a bounded window of
rows and fixed-size accumulators (`navdata/audit/sketches.py`), so its peak does not follow the step count; one that
keeps every row, or a record per annotation or n-gram, grows with it.

    python bench/audit_memory.py [--work /tmp/audit-memory] [--scale 10] [--workers 2]

Prints a table, then on its last line JSON: steps and peak RSS (MiB) per build, and the ratio of the two peaks.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parent.parent
MEASURE = """
import json, resource, sys
from navdata.cli import main
if main(["audit", sys.argv[1], "--out", sys.argv[2]]):
    sys.exit("audit failed")
print(json.dumps({"peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def _build(recipe: dict, work: Path, name: str, workers: int) -> Path:
    """Build `recipe` under work/name (a rerun resumes, so an existing build is reused)."""
    path, out = work / f"{name}.yaml", work / name
    path.write_text(yaml.safe_dump(recipe, sort_keys=False))
    subprocess.run([sys.executable, "-m", "navdata.cli", "build", str(path), "--out", str(out), "--workers",
                    str(workers)], check=True, cwd=REPO, stdout=subprocess.DEVNULL)
    return out


def _audit_peak(build: Path, work: Path) -> float:
    """Peak RSS in MiB of one audit, in its own process."""
    done = subprocess.run([sys.executable, "-c", MEASURE, str(build), str(work / f"{build.name}.html")],
                          check=True, cwd=REPO, capture_output=True, text=True)
    return float(json.loads(done.stdout.strip().splitlines()[-1])["peak_rss_mib"])


def _steps(build: Path) -> int:
    return int(json.loads((build / "manifest.json").read_text())["dataset"]["steps"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=Path("/tmp/audit-memory"))
    parser.add_argument("--scale", type=int, default=10)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    mini = yaml.safe_load((REPO / "manifests" / "mini.yaml").read_text())
    large = {**mini, "name": f"{mini['name']}-x{args.scale}",
             "scenes": {**mini["scenes"], "count": mini["scenes"]["count"] * args.scale}}
    rows = []
    for name, recipe in (("mini", mini), (f"mini-x{args.scale}", large)):
        build = _build(recipe, args.work, name, args.workers)
        rows.append({"build": name, "steps": _steps(build), "peak_rss_mib": round(_audit_peak(build, args.work), 1)})
    for row in rows:
        print(f"{row['build']:<12} {row['steps']:>8,} steps  audit peak RSS {row['peak_rss_mib']:>8.1f} MiB")
    ratio = rows[1]["peak_rss_mib"] / rows[0]["peak_rss_mib"]
    print(json.dumps({"builds": rows, "peak_ratio": round(ratio, 3),
                      "steps_ratio": round(rows[1]["steps"] / rows[0]["steps"], 2)}))


if __name__ == "__main__":
    main()
