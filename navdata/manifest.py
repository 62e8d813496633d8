"""The build manifest, and `verify`, which recomputes everything in it from the files and names the first
mismatch.

The numbers describing the dataset are computed from the written files by one function, used both when the
manifest is written and when it is verified.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq

from navdata.fsutil import sha256_file
from navdata.recipe import RecipeError, canonical_json, parse_recipe, recipe_hash, recipe_to_dict
from navdata.records import THINK_OFF, THINK_ON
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


def think_target(cot: str, summary: str) -> str:
    """The target text of a step with a chain of thought, as the build writes it."""
    return f"{THINK_ON}<think>{cot}</think><summary>{summary}</summary>"


def nav_row_problem(row: dict[str, Any], horizon: int | None) -> str | None:
    """What is wrong with one nav step row on its own, or None: think rows carry a chain of thought and a summary
    and a target built from them, other rows are exactly `<think_off>`, the trajectory has the horizon's shape."""
    if row["think"]:
        if not (row["cot"] or "").strip() or not (row["summary"] or "").strip():
            return "a think row with an empty cot or summary"
        if row["target_text"] != think_target(row["cot"], row["summary"]):
            return "target_text is not built from its cot and summary"
        if row["cot_dropped_reason"]:
            return "a think row whose annotation was dropped"
    elif row["target_text"] != THINK_OFF:
        return f"a row without thought whose target_text is not exactly {THINK_OFF}"
    trajectory = row["trajectory"] or []
    if horizon is not None and len(trajectory) != horizon:
        return f"trajectory has {len(trajectory)} waypoints, the horizon is {horizon}"
    if not trajectory or not all(len(w) == 3 and all(math.isfinite(v) for v in w) for w in trajectory):
        return "trajectory is not a list of finite (x, y, theta) waypoints"
    return None


_MEMORY_ENTRY = re.compile(r"\[step (\d+)\] ")


def memory_problem(memory: str, step: int, summaries: dict[int, str]) -> str | None:
    """Memory must be made of summaries of earlier kept steps of the same episode, in step order."""
    if not memory:
        return None
    parts = _MEMORY_ENTRY.split(memory)
    if parts[0]:
        return "memory does not start with a [step k] entry"
    steps = [int(k) for k in parts[1::2]]
    if any(k >= step for k in steps):
        return "memory holds a summary from this step or a later one"
    if steps != sorted(set(steps)):
        return "memory entries are not in step order"
    if any(k not in summaries for k in steps):
        return "memory names a step that has no kept summary in this episode"
    rebuilt = " ".join(f"[step {k}] {summaries[k]}" for k in steps)
    return None if rebuilt == memory else "memory text differs from the summaries it names"


_DEEP_COLUMNS = ["episode_id", "step", "think", "cot", "summary", "memory", "target_text", "trajectory", "stop",
                 "cot_dropped_reason"]


def iter_rows(path: Path, columns: list[str], batch_rows: int = 2048) -> Iterator[dict[str, Any]]:
    """Rows of a Parquet file, one record batch in memory at a time."""
    for batch in pq.ParquetFile(path).iter_batches(batch_size=batch_rows, columns=columns):
        yield from batch.to_pylist()


def check_rows(out: Path, step_files: list[str], horizon: int) -> int:
    """`verify --deep`: re-read every step row and check the row invariants; returns the rows checked."""
    checked = 0
    for relative in step_files:
        episode, summaries, stopped = None, {}, False
        for row in iter_rows(out / relative, _DEEP_COLUMNS):
            where = f"{relative}: episode {row['episode_id']} step {row['step']}"
            if row["episode_id"] != episode:
                episode, summaries, stopped = row["episode_id"], {}, False
            elif stopped:
                raise VerifyError(f"{where}: a step after the episode's stop")
            problem = nav_row_problem(row, horizon) or memory_problem(row["memory"] or "", row["step"], summaries)
            if problem:
                raise VerifyError(f"{where}: {problem}")
            if row["think"]:
                summaries[row["step"]] = row["summary"]
            stopped = bool(row["stop"])
            checked += 1
    return checked


def verify(out: Path, deep: bool = False) -> dict[str, Any]:
    """Recompute the manifest of the build in `out`; raise VerifyError naming the first mismatch. `deep` also
    re-reads every row and checks the row invariants (`check_rows`)."""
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
    if deep:
        _check_equal("rows checked", check_rows(out, [e["path"] for e in files["data"]], recipe.trajectory.horizon),
                     facts["steps"])
    return manifest
