"""Label-quality figures of a built dataset (issue 13): tracking slip, turn-label contradictions, mid-episode stops,
think triggers and the per-episode think-ratio distribution. Reads only the step shards.

    .venv/bin/python scripts/label_figures.py out/mini
"""

from __future__ import annotations

import json
import math
import sys
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

COLUMNS = ["episode_id", "step", "task", "pose", "trajectory", "stop", "expert_manoeuvre", "think", "think_triggers",
           "visible"]


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + math.pi) % (2 * math.pi) - math.pi


def figures(out: Path) -> dict:
    rows = []
    for shard in sorted((out / "data").glob("*.parquet")):
        rows += pq.read_table(shard, columns=COLUMNS).to_pylist()
    episodes: dict[str, list[dict]] = defaultdict(list)
    for r in rows:
        episodes[r["episode_id"]].append(r)
    slips: dict[str, list[float]] = defaultdict(list)
    contradictions, turns, behind, mid_stops = Counter(), Counter(), Counter(), Counter()
    triggers: Counter[str] = Counter()
    ratios, think_steps, stop_think = [], 0, 0
    categories: set[str] = set()
    for steps in episodes.values():
        steps.sort(key=lambda r: r["step"])
        task = steps[0]["task"]
        xy = np.array([(s["pose"]["x"], s["pose"]["y"]) for s in steps])
        yaw = np.array([s["pose"]["yaw"] for s in steps])
        d = np.diff(xy, axis=0)
        moving = np.hypot(d[:, 0], d[:, 1]) > 0.05
        mid = yaw[:-1] + _wrap(yaw[1:] - yaw[:-1]) / 2
        slip = np.degrees(np.abs(_wrap(np.arctan2(d[:, 1], d[:, 0]) - mid)))[moving]
        slips[task] += slip.tolist()
        for i, s in enumerate(steps):
            m, traj = s["expert_manoeuvre"], np.array(s["trajectory"])
            y = float(traj[min(1, len(traj) - 1), 1])
            if m in ("turn left", "turn right"):
                turns[task] += 1
                contradictions[task] += (m == "turn left" and y < -0.1) or (m == "turn right" and y > 0.1)
            behind[task] += bool(traj[0, 0] < -0.02)
            mid_stops[task] += (m == "stop" or s["stop"]) and i != len(steps) - 1
            if s["think"]:
                think_steps += 1
                stop_think += i == len(steps) - 1
                triggers.update(t for t in s["think_triggers"])
            categories.update(s["visible"])
        ratios.append(sum(s["think"] for s in steps) / len(steps))
    q = np.percentile(ratios, [0, 10, 25, 50, 75, 90, 100]).round(3).tolist()
    return {
        "steps": len(rows),
        "episodes": len(episodes),
        "slip_deg": {t: {"median": round(float(np.median(v)), 1), "over_30": round(float(np.mean(np.array(v) > 30)), 3),
                         "over_60": round(float(np.mean(np.array(v) > 60)), 3)} for t, v in sorted(slips.items())},
        "turn_labels": dict(turns), "turn_contradictions": dict(contradictions),
        "first_waypoint_behind": dict(behind), "mid_episode_stops": dict(mid_stops),
        "manoeuvres": dict(Counter(r["expert_manoeuvre"] for r in rows)),
        "think_ratio": round(think_steps / len(rows), 4), "think_steps": think_steps,
        "stop_share_of_think": round(stop_think / max(think_steps, 1), 4),
        "episode_think_ratio_quantiles_0_10_25_50_75_90_100": q,
        "triggers": dict(sorted(triggers.items())),
        "visible_categories": sorted(categories - {"person"}),
    }


if __name__ == "__main__":
    print(json.dumps(figures(Path(sys.argv[1])), indent=1))
