"""The build manifest, and `verify`, which recomputes everything in it from the files and names the first
mismatch.

The numbers describing the dataset are computed from the written files by one function, used both when the
manifest is written and when it is verified.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.metadata
import json
import math
import re
import subprocess
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq

from annotators.records import AnnotatorIdentity
from filters import filter_class
from navdata.fsutil import sha256_file
from navdata.plan import WorkUnit
from navdata.recipe import Recipe, RecipeError, canonical_json, parse_recipe, recipe_hash, recipe_to_dict
from navdata.records import THINK_OFF, THINK_ON
from navdata.shards import DATA_DIR, EPISODES_DIR, SPLITS
from navdata.stages import Counters

MANIFEST = "manifest.json"
LEDGER = "ledger/drops.jsonl"
FORMAT = "nav-adacot-build/1"
_REPO = Path(__file__).resolve().parent.parent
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


def build_manifest(
    out: Path, recipe: Recipe, digest: str, units: list[WorkUnit], markers: list[dict[str, Any]],
    files: dict[str, list[dict[str, Any]]], executor: dict[str, Any], annotator: AnnotatorIdentity,
    sections: dict[str, Any], build_seconds: float, assemble_started: float,
) -> dict[str, Any]:
    """The manifest of a build whose files are written: counts recomputed from them (as `verify` does), the stage
    counters summed over the units in plan order, provenance, the source's own sections and timings."""
    facts = dataset_facts(out, [e["path"] for e in files["data"]])
    stages = _sum_stages(markers)
    facts["selected_ratio"] = selected_ratio(stages["think_selection"].get("selected", 0), facts)
    unit_seconds: Counter[str] = Counter()
    for marker in markers:
        unit_seconds.update(marker["seconds"])
    seeds: dict[str, Any] = {"recipe": recipe.seed}
    if recipe.scenes is not None:
        seeds["scenes"] = recipe.scenes.seed
    seeds["units"] = {u.unit_id: {"scene_seed": u.scene_seed, "rollout_seed": u.seed} for u in units}
    return {
        "format": FORMAT,
        "name": recipe.name,
        "recipe": recipe_to_dict(recipe),
        "recipe_hash": digest,
        "provenance": package_provenance(),
        **sections,
        "seeds": seeds,
        "annotator": dataclasses.asdict(annotator),
        "filters": [
            {"name": f.name, "thresholds": recipe_to_dict(f.options), "reasons": list(filter_class(f.name).reasons)}
            for f in recipe.filters
        ],
        "stages": stages,
        "dataset": facts,
        "files": files,
        "content_hash": content_hash(files["data"] + files["episodes"]),
        "timings": {
            "workers": executor["workers"],
            "executor": executor,
            **_worker_memory(markers),
            "build_seconds": round(build_seconds + time.perf_counter() - assemble_started, 3),
            "assemble_seconds": round(time.perf_counter() - assemble_started, 3),
            "unit_seconds_by_stage": {k: round(v, 3) for k, v in sorted(unit_seconds.items())},
        },
    }


def package_provenance() -> dict[str, Any]:
    try:
        version = importlib.metadata.version("nav-adacot")
    except importlib.metadata.PackageNotFoundError:
        import tomllib

        version = tomllib.loads((_REPO / "pyproject.toml").read_text())["project"]["version"]

    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(["git", "-C", str(_REPO), *args], capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.TimeoutExpired):
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    status = git("status", "--porcelain")
    return {"package": "nav-adacot", "version": version, "git_commit": git("rev-parse", "HEAD"),
            "git_dirty": None if status is None else bool(status)}


def _sum_stages(markers: list[dict[str, Any]]) -> dict[str, dict[str, int]]:
    totals: dict[str, Counters] = {}
    for marker in markers:
        for name, counters in marker["stages"].items():
            totals.setdefault(name, Counters()).add(Counters.from_dict(counters))
    return {name: c.as_dict() for name, c in totals.items()}


def _worker_memory(markers: list[dict[str, Any]]) -> dict[str, Any]:
    """The largest peak RSS any worker process reported, and how many processes ran units."""
    peaks: dict[str, float] = {}
    for marker in markers:
        worker = marker.get("worker")  # absent from markers written before units reported it
        if worker:
            key = f"{worker['host']}:{worker['pid']}"
            peaks[key] = max(peaks.get(key, 0.0), worker["peak_rss_mib"])
    return {"worker_peak_rss_mib": max(peaks.values(), default=None), "worker_processes": len(peaks)}


def _human_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} GiB"


def _workers_note(workers: int | None) -> str:
    """None when nothing ran in this invocation (every unit was already done)."""
    return f" ({workers} workers)" if workers else " (no units run)"


def summary_table(manifest: dict[str, Any]) -> str:
    data = manifest["dataset"]
    files = manifest["files"]
    size = sum(e["bytes"] for group in files.values() for e in group)
    rows = [
        ("steps", f"{data['steps']}"),
        ("episodes", f"{data['episodes']}"),
        ("splits", ", ".join(f"{s} {v['steps']} steps / {v['scenes']} scenes" for s, v in data["splits"].items())),
        ("think selected", f"{data['selected_ratio']:.1%}"),
        ("think ratio (kept CoT)", f"{data['think_ratio']:.1%} ({data['think_steps']} steps)"),
        ("drops", ", ".join(f"{r} {n}" for r, n in data["drops"].items()) or "none"),
        ("shards", f"{len(files['data'])} step + {len(files['episodes'])} episode files"),
        ("size", _human_bytes(size)),
        ("time", f"{manifest['timings']['build_seconds']:.1f} s" + _workers_note(manifest["timings"]["workers"])),
        ("content hash", manifest["content_hash"][:16]),
    ]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"| {k.ljust(width)} | {v} |" for k, v in rows)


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
        data = manifest["recipe"]
        recipe = parse_recipe(data, simulated=isinstance(data, dict) and data.get("scenes") is not None)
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
