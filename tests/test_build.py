"""End to end on the real simulator: a tiny recipe built, verified, loaded back with `datasets`."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import datasets
import pyarrow.parquet as pq
import pytest
import yaml

from navdata.build import BuildRefused, build
from navdata.manifest import VerifyError, verify
from navdata.recipe import Recipe, parse_recipe

TINY = {
    "name": "tiny",
    "seed": 11,
    "scenes": {"count": 3, "seed": 5, "min_rooms": 3, "max_rooms": 4},
    "episodes_per_scene": 4,
    "tasks": {"objectnav": {"share": 1}, "ovon": {"share": 1}, "imagenav": {"share": 1}, "track": {"share": 1}},
    "camera": {"width": 64, "height": 64},
    "annotator": "privileged",
    "filters": ["format", {"name": "think_length", "options": {"min_chars": 60}}, "grounding",
                "goal_consistency", "expert_agreement"],
    "splits": {"train": 0.34, "val": 0.33, "test": 0.33},
    "shards": {"max_rows": 60, "row_group_rows": 16},
    "work": {"episodes_per_unit": 1, "annotation_batch": 2},
}


def tiny_recipe(**changes: object) -> Recipe:
    return parse_recipe(TINY | changes)


def write_tiny_recipe(path: Path, **changes: object) -> Path:
    path.write_text(yaml.safe_dump(TINY | changes))
    return path


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("tiny") / "out"
    build(tiny_recipe(), out, progress=False)
    return out


def _files_under(root: Path) -> set[str]:
    return {p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file()}


def test_layout_manifest_and_verify(built: Path) -> None:
    manifest = verify(built)
    files = _files_under(built)
    assert {"manifest.json", "README.md", "ledger/drops.jsonl"} <= files
    assert not any(f.startswith(".work/units") for f in files)
    for split in ("train", "val", "test"):
        shards = sorted(f for f in files if f.startswith(f"data/{split}-"))
        assert shards == [f"data/{split}-{i:05d}-of-{len(shards):05d}.parquet" for i in range(len(shards))]
    data = manifest["dataset"]
    assert set(data["tasks"]) == {"objectnav", "ovon", "imagenav", "track"}
    assert set(data["splits"]) == {"train", "val", "test"}
    assert 0.10 < data["selected_ratio"] < 0.22
    for key in ("recipe", "recipe_hash", "provenance", "seeds", "annotator", "filters", "stages", "content_hash",
                "timings"):
        assert key in manifest
    assert manifest["annotator"]["prompt_template_hash"]
    assert {f["name"] for f in manifest["filters"]} >= {"grounding", "expert_agreement"}


def test_counts_reconcile_across_stages_and_ledger(built: Path) -> None:
    manifest = json.loads((built / "manifest.json").read_text())
    stages = manifest["stages"]
    for counters in stages.values():
        assert counters["total"] == counters["forwarded"] + counters["dropped"]
    selected = stages["think_selection"]["selected"]
    dropped = sum(stages[name]["dropped"] for name in stages if name.startswith("filter:"))
    assert selected == stages["annotation"]["total"] == manifest["dataset"]["think_steps"] + dropped
    ledger = [json.loads(line) for line in (built / "ledger/drops.jsonl").read_text().splitlines()]
    assert len(ledger) == dropped
    rows = pq.read_table(built / "data", columns=["cot_dropped_reason", "think"]).to_pylist()
    assert sum(bool(r["cot_dropped_reason"]) for r in rows) == dropped
    assert sum(r["think"] for r in rows) == manifest["dataset"]["think_steps"]


def test_loads_with_datasets_eager_and_streaming(built: Path, tmp_path: Path) -> None:
    os.environ["HF_HOME"] = str(tmp_path / "hf")
    steps = datasets.load_dataset(str(built), cache_dir=str(tmp_path / "cache"))
    train = steps["train"]
    row = train[0]
    assert row["image"].size == (64, 64)
    assert len(row["trajectory"]) == 8 and len(row["trajectory"][0]) == 3
    assert row["step"] == 0 and row["think"] and "episode_start" in row["think_triggers"]
    assert row["target_text"].startswith("<think_on><think>")
    off = next(r for r in train.select_columns(["think", "target_text"]) if not r["think"])
    assert off["target_text"] == "<think_off>"
    # memory carries the kept summaries of earlier steps of the same episode
    episode = [r for r in train.select_columns(["episode_id", "summary", "memory", "think"])
               if r["episode_id"] == row["episode_id"]]
    later_think = next(r for r in episode[1:] if r["think"])
    assert row["summary"] in later_think["memory"]
    streamed = next(iter(datasets.load_dataset(str(built), streaming=True)["train"]))
    assert streamed["sample_id"] == row["sample_id"] and streamed["image"].size == (64, 64)
    episodes = datasets.load_dataset(str(built), "episodes", cache_dir=str(tmp_path / "cache"))
    all_episodes = [r for split in episodes.values() for r in split]
    imagenav = [r for r in all_episodes if r["task"] == "imagenav"]
    assert imagenav and all(r["goal_image"] is not None for r in imagenav)
    assert all(r["goal_image"] is None for r in all_episodes if r["task"] != "imagenav")
    scenes = {split: set(d["scene_id"]) for split, d in steps.items()}
    assert not (scenes["train"] & scenes["val"]) and not (scenes["train"] & scenes["test"])


def test_same_recipe_same_hash_whatever_the_worker_count(built: Path, tmp_path: Path) -> None:
    again = build(tiny_recipe(), tmp_path / "again", workers=2, progress=False).manifest
    first = json.loads((built / "manifest.json").read_text())
    assert again["content_hash"] == first["content_hash"]
    assert again["stages"] == first["stages"]


def test_verify_catches_a_flipped_byte(built: Path, tmp_path: Path) -> None:
    copy = tmp_path / "copy"
    shutil.copytree(built, copy)
    shard = sorted((copy / "data").glob("*.parquet"))[0]
    blob = bytearray(shard.read_bytes())
    blob[len(blob) // 2] ^= 0x01
    shard.write_bytes(bytes(blob))
    with pytest.raises(VerifyError, match=f"data/{shard.name} sha256"):
        verify(copy)


def test_rerun_is_a_no_op_and_another_recipe_is_refused(built: Path) -> None:
    assert build(tiny_recipe(), built, progress=False).already_complete
    with pytest.raises(BuildRefused, match="different recipe"):
        build(tiny_recipe(seed=12), built, progress=False)
    verify(built)


def test_overwrite_replaces_a_build_of_another_recipe(tmp_path: Path) -> None:
    out = tmp_path / "out"
    build(tiny_recipe(limit_episodes=2), out, progress=False)
    outcome = build(tiny_recipe(limit_episodes=3), out, overwrite=True, progress=False)
    assert outcome.manifest["dataset"]["episodes"] == 3
    verify(out)
