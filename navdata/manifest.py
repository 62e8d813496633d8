"""The build manifest, and `verify`, which recomputes everything in it from the files and names the first
mismatch.

The numbers describing the dataset are computed from the written files by one function, used both when the
manifest is written and when it is verified.
"""

from __future__ import annotations

import hashlib
import json
from collections import Counter
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq

from navdata.fsutil import sha256_file
from navdata.recipe import RecipeError, canonical_json, parse_recipe, recipe_hash, recipe_to_dict
from navdata.shards import DATA_DIR, EPISODES_DIR, SPLITS

MANIFEST = "manifest.json"
LEDGER = "ledger/drops.jsonl"
FORMAT = "nav-adacot-build/1"
_FACT_COLUMNS = ["episode_id", "step", "split", "scene_id", "task", "think", "cot_dropped_reason"]


class VerifyError(Exception):
    """The first way in which a build directory disagrees with its manifest."""


def file_entry(out: Path, path: Path) -> dict[str, Any]:
    entry = {"path": path.relative_to(out).as_posix(), "bytes": path.stat().st_size, "sha256": sha256_file(path)}
    if path.suffix == ".parquet":
        entry["rows"] = pq.ParquetFile(path).metadata.num_rows
    return entry


def content_hash(entries: list[dict[str, Any]]) -> str:
    """Hash of the dataset's shards (steps and episodes): their paths and sha256, nothing about timing."""
    lines = sorted(f"{e['path']}:{e['sha256']}" for e in entries)
    return hashlib.sha256("\n".join(lines).encode()).hexdigest()


def dataset_facts(out: Path, step_files: list[str]) -> dict[str, Any]:
    """Counts and layout invariants recomputed from the step shards; raises VerifyError on a broken layout."""
    episode_shard: dict[str, str] = {}
    scene_split: dict[str, str] = {}
    splits: dict[str, Counter[str]] = {s: Counter() for s in SPLITS}
    scenes: dict[str, set[str]] = {s: set() for s in SPLITS}
    tasks: Counter[str] = Counter()
    drops: Counter[str] = Counter()
    steps = think = 0
    for relative in step_files:
        shard_split = Path(relative).name.split("-")[0]
        table = pq.read_table(out / relative, columns=_FACT_COLUMNS).to_pydict()
        previous: tuple[str, int] | None = None
        for episode_id, step, split, scene_id, task, thinks, dropped in zip(*table.values(), strict=True):
            where = f"{relative}: episode {episode_id} step {step}"
            if split != shard_split:
                raise VerifyError(f"{where}: split {split!r} in a {shard_split} shard")
            if scene_split.setdefault(scene_id, split) != split:
                raise VerifyError(f"{where}: scene {scene_id} is in both {scene_split[scene_id]} and {split}")
            if previous is None or previous[0] != episode_id:
                if episode_id in episode_shard:
                    raise VerifyError(f"{where}: episode already seen in {episode_shard[episode_id]} "
                                      "(episodes must be contiguous and in one shard)")
                episode_shard[episode_id] = relative
                if step != 0:
                    raise VerifyError(f"{where}: episode does not start at step 0")
                splits[split]["episodes"] += 1
            elif step != previous[1] + 1:
                raise VerifyError(f"{where}: rows not in step order")
            previous = (episode_id, step)
            scenes[split].add(scene_id)
            splits[split]["steps"] += 1
            tasks[task] += 1
            steps += 1
            think += bool(thinks)
            if dropped:
                if thinks:
                    raise VerifyError(f"{where}: a dropped annotation is still a CoT target")
                drops[dropped] += 1
    return {
        "steps": steps,
        "episodes": len(episode_shard),
        "think_steps": think,
        "think_ratio": round(think / steps, 6) if steps else 0.0,
        "drops": dict(sorted(drops.items())),
        "tasks": dict(sorted(tasks.items())),
        "splits": {
            s: {"episodes": c["episodes"], "steps": c["steps"], "scenes": len(scenes[s])}
            for s, c in splits.items() if c["steps"]
        },
    }


def selected_ratio(selected: int, facts: dict[str, Any]) -> float:
    return round(selected / facts["steps"], 6) if facts["steps"] else 0.0


def ledger_reasons(path: Path) -> dict[str, int]:
    reasons: Counter[str] = Counter()
    with path.open() as f:
        for line in f:
            reasons[json.loads(line)["reason"]] += 1
    return dict(sorted(reasons.items()))


def _check(condition: bool, message: str) -> None:
    if not condition:
        raise VerifyError(message)


def _check_equal(name: str, recorded: Any, recomputed: Any) -> None:
    _check(recorded == recomputed, f"{name}: manifest says {recorded!r}, files give {recomputed!r}")


def _check_stage_flow(stages: dict[str, dict[str, int]], facts: dict[str, Any], filters: list[str]) -> None:
    for name, counters in stages.items():
        _check(counters["total"] == counters["forwarded"] + counters["dropped"],
               f"stages.{name}: total != forwarded + dropped")
        reasons = sum(v for k, v in counters.items() if k.startswith("dropped_"))
        _check(reasons == counters["dropped"], f"stages.{name}: drops by reason do not add up to dropped")
    _check_equal("stages.steps.total", stages["steps"]["total"], facts["steps"])
    _check_equal("stages.episodes.forwarded", stages["episodes"]["forwarded"], facts["episodes"])
    _check_equal("stages.think_selection.total", stages["think_selection"]["total"], facts["steps"])
    # in pipeline order (the recipe's filter order): the manifest's JSON keys are sorted
    flow = ["annotation", *(f"filter:{name}" for name in filters), "memory"]
    _check_equal("stages.annotation.total", stages["annotation"]["total"],
                 stages["think_selection"].get("selected", 0))
    for upstream, downstream in zip(flow, flow[1:], strict=False):
        _check_equal(f"stages.{downstream}.total", stages[downstream]["total"], stages[upstream]["forwarded"])
    _check_equal("stages.memory.forwarded", stages["memory"]["forwarded"], facts["think_steps"])
    filter_drops: Counter[str] = Counter()
    for name in flow[1:-1]:
        filter_drops.update({k.removeprefix("dropped_"): v for k, v in stages[name].items()
                             if k.startswith("dropped_")})
    _check_equal("drops by reason (filter stages)", dict(sorted(filter_drops.items())), facts["drops"])
    selected = stages["think_selection"].get("selected", 0)
    _check_equal("stages.think_selection.selected", selected, facts["think_steps"] + sum(facts["drops"].values()))


def verify(out: Path) -> dict[str, Any]:
    """Recompute the manifest of the build in `out`; raise VerifyError naming the first mismatch."""
    try:
        manifest = json.loads((out / MANIFEST).read_text())
    except FileNotFoundError:
        raise VerifyError(f"{out / MANIFEST}: not found (not a finished build)") from None
    except json.JSONDecodeError as error:
        raise VerifyError(f"{out / MANIFEST}: not valid JSON ({error.msg})") from None
    _check(manifest.get("format") == FORMAT, f"format: expected {FORMAT!r}")
    try:
        recipe = parse_recipe(manifest["recipe"])
    except RecipeError as error:
        raise VerifyError(f"recipe: {error}") from None
    _check_equal("recipe_hash", manifest["recipe_hash"], recipe_hash(recipe))
    _check(canonical_json(manifest["recipe"]) == canonical_json(recipe_to_dict(recipe)),
           "recipe: not in resolved form")

    files = manifest["files"]
    listed = {e["path"] for group in ("data", "episodes") for e in files[group]}
    on_disk = {p.relative_to(out).as_posix() for d in (DATA_DIR, EPISODES_DIR) for p in (out / d).glob("*")}
    for extra in sorted(on_disk - listed):
        raise VerifyError(f"{extra}: file not listed in the manifest")
    for group in ("data", "episodes", "ledger"):
        for entry in files[group]:
            path = out / entry["path"]
            _check(path.is_file(), f"{entry['path']}: missing")
            _check_equal(f"{entry['path']} sha256", entry["sha256"], sha256_file(path))
            _check_equal(f"{entry['path']} bytes", entry["bytes"], path.stat().st_size)
            if "rows" in entry:
                _check_equal(f"{entry['path']} rows", entry["rows"], pq.ParquetFile(path).metadata.num_rows)
    _check_equal("content_hash", manifest["content_hash"], content_hash(files["data"] + files["episodes"]))

    facts = dataset_facts(out, [e["path"] for e in files["data"]])
    for key, value in facts.items():
        _check_equal(f"dataset.{key}", manifest["dataset"].get(key), value)
    selected = manifest["stages"]["think_selection"].get("selected", 0)
    _check_equal("dataset.selected_ratio", manifest["dataset"].get("selected_ratio"), selected_ratio(selected, facts))
    episode_rows = sum(e["rows"] for e in files["episodes"])
    _check_equal("episodes rows", episode_rows, facts["episodes"])
    _check_stage_flow(manifest["stages"], facts, [f.name for f in recipe.filters])
    _check_equal("ledger reasons", ledger_reasons(out / LEDGER), facts["drops"])
    return manifest
