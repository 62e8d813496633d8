"""`navdata mix` on a real (tiny) navdata build and video QA sources written in their public formats, then the
mixture read back as a trainer would: `datasets` eager and streaming, and `stream_mixture` interleaving sources
without writing the mixture."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import datasets
import pyarrow.parquet as pq
import pytest
import yaml
from test_build import tiny_recipe
from videoqa_fixtures import write_json, write_llava_source, write_scanqa_source, write_video_r1_source

from navdata.build import build
from navdata.cli import main
from navdata.manifest import VerifyError
from navdata.mix import (
    MIXED_FEATURES,
    MixError,
    load_mix,
    mix,
    mix_counts,
    parse_mix,
    stream_mixture,
    verify_mix,
)
from navdata.recipe import RecipeError

NAV_HISTORY = 3


def navdata(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "navdata.cli", *args], capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def sources(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("sources")
    nav = root / "nav"
    build(tiny_recipe(limit_episodes=6, scenes={"count": 1, "seed": 5, "min_rooms": 3, "max_rooms": 4},
                      splits={"train": 1.0, "val": 0.0, "test": 0.0}), nav, progress=False)
    llava, llava_media = write_llava_source(root)
    # a bigger open-ended file over the same clips, so the ratios are measured on more than a handful of rows
    rows = [{"id": f"oe_{i:03d}", "video": f"academic/v{i % 2}.mp4", "data_source": "academic_source",
             "conversations": [{"from": "human", "value": f"<image>\nQuestion {i}?"},
                               {"from": "gpt", "value": f"Answer {i}."}]} for i in range(60)]
    more = write_json(llava_media / "30_60_s_academic_oe_more.json", rows)
    r1, r1_media = write_video_r1_source(root)
    scan, scan_media = write_scanqa_source(root)
    return {"root": root, "nav": nav, "llava": llava, "llava_more": more, "llava_media": llava_media, "r1": r1,
            "r1_media": r1_media, "scanqa": scan, "scanqa_media": scan_media}


def spec_data(s: dict[str, Path], **changes: object) -> dict:
    return {
        "name": "nav-plus-qa",
        "seed": 3,
        "nav_history_frames": NAV_HISTORY,
        "video": {"fps": 1.0, "max_frames": 4, "max_side": 64},
        "shards": {"max_rows": 25, "row_group_rows": 8},
        "sources": [
            {"name": "nav", "kind": "nav", "path": str(s["nav"]), "ratio": 0.6},
            {"name": "llava", "kind": "videoqa", "format": "llava_video_178k",
             "annotations": [str(s["llava"]), str(s["llava_more"])], "media_root": str(s["llava_media"]),
             "ratio": 0.3},
            {"name": "r1", "kind": "videoqa", "format": "video_r1", "annotations": [str(s["r1"])],
             "media_root": str(s["r1_media"]), "ratio": 0.05},
            {"name": "scanqa", "kind": "videoqa", "format": "scanqa", "annotations": [str(s["scanqa"])],
             "media_root": str(s["scanqa_media"]), "frame_rate": 3.0, "ratio": 0.05},
        ],
    } | changes


@pytest.fixture(scope="module")
def mixed(sources: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("mixed")
    spec = root / "mix.yaml"
    spec.write_text(yaml.safe_dump(spec_data(sources)))
    proc = navdata("mix", str(spec), "--out", str(root / "out"))
    assert proc.returncode == 0, proc.stderr
    assert "share" in proc.stdout and "content hash" in proc.stdout
    return root / "out"


def test_mix_counts_follow_ratios_caps_and_total() -> None:
    assert mix_counts([100, 100], [0.5, 0.5], [None, None], None) == [100, 100]
    assert mix_counts([100, 10], [0.8, 0.2], [None, None], None) == [40, 10]  # the small source limits the size
    assert mix_counts([100, 100], [0.8, 0.2], [None, 5], None) == [20, 5]  # so does a cap
    assert mix_counts([100, 100], [0.75, 0.25], [None, None], 20) == [15, 5]
    assert mix_counts([100, 7, 3], [None, None, None], [50, None, 1], None) == [50, 7, 1]  # caps only
    assert mix_counts([100, 50], [None, None], [None, None], 30) == [20, 10]


def test_layout_manifest_hashes_and_ratios(mixed: Path, sources: dict[str, Path]) -> None:
    manifest = json.loads((mixed / "manifest.json").read_text())
    files = sorted(p.relative_to(mixed).as_posix() for p in (mixed / "data").iterdir())
    assert files == [f"data/train-{i:05d}-of-{len(files):05d}.parquet" for i in range(len(files))]
    assert not (mixed / ".work").exists()
    nav_hash = json.loads((sources["nav"] / "manifest.json").read_text())["content_hash"]
    by_name = {s["name"]: s for s in manifest["sources"]}
    assert by_name["nav"]["content_hash"] == nav_hash
    assert all(len(s["content_hash"]) == 64 for s in manifest["sources"])
    rows = pq.read_table(mixed / "data", columns=["source", "kind"]).to_pylist()
    counted = Counter(r["source"] for r in rows)
    total = len(rows)
    assert total == manifest["dataset"]["rows"] == sum(e["rows"] for e in manifest["files"]["data"])
    for name, source in by_name.items():
        assert counted[name] == source["rows_drawn"]
        assert source["ratio_achieved"] == pytest.approx(counted[name] / total, abs=1e-6)
        assert abs(counted[name] / total - source["ratio_requested"]) <= 1.0 / total + 1e-9
    # the mixture is as large as the scarcest source allows: 3 Video-R1 samples at 5 %
    assert by_name["r1"]["rows_drawn"] == by_name["r1"]["rows_available"] == 3
    card = (mixed / "README.md").read_text()
    assert card.startswith("---\n") and "nav-plus-qa" in card


def test_qa_counts_reconcile_with_the_ledger(mixed: Path, sources: dict[str, Path]) -> None:
    manifest = json.loads((mixed / "manifest.json").read_text())
    ledger = [json.loads(line) for line in (mixed / "ledger/drops.jsonl").read_text().splitlines()]
    by_name = {s["name"]: s for s in manifest["sources"]}
    inputs = {"llava": ["llava", "llava_more"], "r1": ["r1"], "scanqa": ["scanqa"]}
    for name, keys in inputs.items():
        source = by_name[name]
        rows_in = sum(len(json.loads(sources[k].read_text())) for k in keys)
        dropped = Counter(d["reason"] for d in ledger if d["source"] == name)
        assert source["rows_in"] == rows_in == source["rows_kept"] + sum(dropped.values())
        assert source["dropped"] == dict(dropped)
    assert by_name["llava"]["rows_available"] == 5 + 60  # v_001 has two turns
    assert manifest["files"]["ledger"][0]["lines"] == len(ledger)


def test_mixed_shards_load_with_datasets_eager_and_streaming(mixed: Path, sources: dict[str, Path],
                                                              tmp_path: Path) -> None:
    loaded = datasets.load_dataset(str(mixed), cache_dir=str(tmp_path / "cache"))["train"]
    assert loaded.features == MIXED_FEATURES
    nav_steps = {r["sample_id"]: r for r in pq.read_table(sources["nav"] / "data").to_pylist()}
    for row in loaded:
        frames, stamps = row["frames"], row["frame_timestamps"]
        assert len(frames) == len(stamps) >= 1 and stamps == sorted(stamps)
        if row["kind"] == "nav":
            step = nav_steps[row["original_id"]]
            assert len(frames) == min(NAV_HISTORY, step["step"] + 1) and stamps[-1] == step["timestamp"]
            assert row["target_text"] == step["target_text"] and len(row["trajectory"]) == 8
            assert frames[-1].size == (64, 64)
        else:
            assert row["trajectory"] == [] and row["answer"]
            assert all(t.is_integer() for t in stamps)  # on the 1 FPS grid (evenly thinned past the 4-frame cap)
            assert len(frames) <= 4 and max(frames[0].size) <= 64
            prefix = f"<think_on><think>{row['cot']}</think>" if row["think"] else "<think_off>"
            assert row["target_text"] == prefix + row["answer"]
    thinking = [r for r in loaded if r["kind"] == "videoqa" and r["think"]]
    assert thinking and all(r["source_format"] == "video_r1" for r in thinking)
    streamed = list(datasets.load_dataset(str(mixed), split="train", streaming=True))
    assert [r["sample_id"] for r in streamed] == loaded["sample_id"]


def test_nav_history_frames_are_the_episode_frames_before_the_step(mixed: Path, sources: dict[str, Path]) -> None:
    nav = pq.read_table(sources["nav"] / "data", columns=["sample_id", "episode_id", "step", "image"]).to_pylist()
    frames_of = {(r["episode_id"], r["step"]): r["image"]["bytes"] for r in nav}
    ids = {r["sample_id"]: (r["episode_id"], r["step"]) for r in nav}
    table = pq.read_table(mixed / "data", columns=["kind", "original_id", "frames"]).to_pylist()
    for row in (r for r in table if r["kind"] == "nav"):
        episode, step = ids[row["original_id"]]
        expected = [frames_of[(episode, k)] for k in range(max(0, step - NAV_HISTORY + 1), step + 1)]
        assert [f["bytes"] for f in row["frames"]] == expected


def test_imagenav_nav_rows_carry_the_build_goal_photo_written_and_streamed(mixed: Path,
                                                                         sources: dict[str, Path]) -> None:
    episodes = pq.read_table(sources["nav"] / "episodes", columns=["episode_id", "goal_image"]).to_pylist()
    goals = {e["episode_id"]: e["goal_image"]["bytes"] for e in episodes if e["goal_image"]}
    assert goals
    rows = pq.read_table(mixed / "data", columns=["kind", "task", "info", "goal_image"]).to_pylist()
    imagenav = [r for r in rows if r["kind"] == "nav" and r["task"] == "imagenav"]
    assert imagenav and all(r["goal_image"]["bytes"] == goals[json.loads(r["info"])["episode_id"]] for r in imagenav)
    assert all(r["goal_image"] is None for r in rows if r not in imagenav)
    streamed = stream_mixture([sources["nav"]], nav_history_frames=NAV_HISTORY).cast_column(
        "goal_image", datasets.Image(decode=False))
    nav = [r for r in streamed if r["task"] == "imagenav"]
    assert nav and all(r["goal_image"]["bytes"] == goals[json.loads(r["info"])["episode_id"]] for r in nav)


def test_same_spec_same_hash_and_the_seed_matters(mixed: Path, sources: dict[str, Path], tmp_path: Path) -> None:
    first = json.loads((mixed / "manifest.json").read_text())
    again = mix(parse_mix(spec_data(sources)), tmp_path / "again").manifest
    assert again["content_hash"] == first["content_hash"]
    other = mix(parse_mix(spec_data(sources, seed=4)), tmp_path / "other").manifest
    assert other["content_hash"] != first["content_hash"]
    assert [s["rows_drawn"] for s in other["sources"]] == [s["rows_drawn"] for s in first["sources"]]
    with pytest.raises(MixError, match="holds an earlier navdata output"):
        mix(parse_mix(spec_data(sources)), tmp_path / "again")
    capped = mix(parse_mix(spec_data(sources, sources=[{"name": "nav", "kind": "nav", "path": str(sources["nav"]),
                                                         "cap": 10}])), tmp_path / "again", overwrite=True)
    assert capped.manifest["dataset"]["rows"] == 10


def test_stream_mixture_interleaves_without_materialising(mixed: Path, sources: dict[str, Path],
                                                          tmp_path: Path) -> None:
    qa_only = mix(parse_mix(spec_data(sources, sources=spec_data(sources)["sources"][1:2])), tmp_path / "qa").manifest
    assert qa_only["dataset"]["rows_by_kind"] == {"videoqa": 65}
    stream = stream_mixture([sources["nav"], tmp_path / "qa"], [0.7, 0.3], seed=1, nav_history_frames=NAV_HISTORY)
    assert isinstance(stream, datasets.IterableDataset) and stream.features == MIXED_FEATURES
    taken = list(stream.take(300))
    share = Counter(r["kind"] for r in taken)["nav"] / len(taken)
    assert abs(share - 0.7) < 0.08, share  # binomial sd at n=300 is 0.026
    nav_rows = [r for r in taken if r["kind"] == "nav"]
    assert nav_rows[0]["frames"][0].size == (64, 64) and len(nav_rows[NAV_HISTORY]["frames"]) == NAV_HISTORY
    again = [r["sample_id"] for r in stream_mixture([sources["nav"], tmp_path / "qa"], [0.7, 0.3], seed=1,
                                                    nav_history_frames=NAV_HISTORY).take(300)]
    assert again == [r["sample_id"] for r in taken]
    with pytest.raises(ValueError, match="probabilities"):
        stream_mixture([sources["nav"]], [0.5, 0.5])
    # the converted QA dataset is itself a source for later mixes, with no video decoded again
    reused = mix(parse_mix(spec_data(sources, sources=[
        {"name": "nav", "kind": "nav", "path": str(sources["nav"]), "ratio": 0.5},
        {"name": "qa", "kind": "dataset", "path": str(tmp_path / "qa"), "ratio": 0.5}])), tmp_path / "reused")
    assert reused.manifest["dataset"]["rows_by_kind"] == {"nav": 65, "videoqa": 65}


def test_an_annotation_file_that_is_not_json_is_one_error(sources: dict[str, Path], tmp_path: Path) -> None:
    broken = tmp_path / "broken.json"
    broken.write_text('[{"id": "a",\n')
    data = spec_data(sources)
    data["sources"][1]["annotations"] = [str(broken)]
    with pytest.raises(MixError, match=r"sources\[1\].annotations: .*broken.json: invalid JSON at line 2"):
        mix(parse_mix(data), tmp_path / "out")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("change, needle", [
    ({"seed": "x"}, "seed: must be an integer"),
    ({"sources": []}, "sources: list at least one source"),
    ({"sources": [{"name": "a", "kind": "nav"}]}, "sources[0].path: required for a nav or dataset source"),
    ({"sources": [{"name": "a", "kind": "video", "path": "x"}]}, "sources[0].kind: must be one of"),
    ({"sources": [{"name": "a", "kind": "nav", "path": "x", "ratio": 0}]}, "sources[0].ratio: must be > 0"),
    ({"sources": [{"name": "a", "kind": "nav", "path": "x", "colour": 1}]}, "sources[0].colour: unknown key"),
    ({"sources": [{"name": "a", "kind": "nav", "path": "x", "ratio": 1}, {"name": "b", "kind": "nav", "path": "y"}]},
     "sources[1].ratio: required when other sources set a ratio"),
    ({"sources": [{"name": "a", "kind": "videoqa", "format": "youtube", "annotations": ["a"], "media_root": "m"}]},
     "sources[0].format: must be one of llava_video_178k, video_r1, scanqa"),
    ({"video": {"fps": 0}}, "video.fps: must be in (0, 30]"),
    ({"sources": [{"name": "a", "kind": "nav", "path": "/nonexistent/nav"}]}, "has no manifest.json"),
])
def test_bad_mix_specs_are_one_line_and_exit_2(change: dict, needle: str, sources: dict[str, Path],
                                               tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = tmp_path / "mix.yaml"
    spec.write_text(yaml.safe_dump(spec_data(sources) | change))
    assert main(["mix", str(spec), "--out", str(tmp_path / "out")]) == 2  # the CLI entry point, in process
    stderr = capsys.readouterr().err
    assert "Traceback" not in stderr and len(stderr.strip().splitlines()) == 1
    assert needle in stderr, stderr
    assert not (tmp_path / "out").exists()


def test_the_installed_command_reports_a_bad_spec_in_one_line(tmp_path: Path) -> None:
    spec = tmp_path / "mix.yaml"
    spec.write_text("name: m\nseed: 1\nsources:\n  - {name: a, kind: nav, path: x, ratio: -1}\n")
    proc = navdata("mix", str(spec), "--out", str(tmp_path / "out"))
    assert proc.returncode == 2 and proc.stderr.strip() == "mix error: sources[0].ratio: must be > 0"
    assert not (tmp_path / "out").exists()


def test_parse_mix_rejects_duplicate_names(sources: dict[str, Path]) -> None:
    twice = spec_data(sources)
    twice["sources"] = [twice["sources"][0], twice["sources"][0]]
    with pytest.raises(RecipeError, match=r"sources\[1\].name: 'nav' used twice"):
        parse_mix(twice)


def test_the_example_spec_is_valid() -> None:
    spec = load_mix(Path(__file__).resolve().parent.parent / "manifests/mix-example.yaml")
    assert [s.kind for s in spec.sources] == ["nav", "videoqa", "videoqa", "videoqa"]


def test_verify_checks_a_mix_and_deep_catches_a_crafted_row(mixed: Path, tmp_path: Path) -> None:
    import shutil

    import pyarrow as pa

    from navdata.fsutil import sha256_file
    from navdata.manifest import content_hash

    assert verify_mix(mixed, deep=True)["format"] == "nav-adacot-mix/2"
    assert main(["verify", str(mixed), "--deep"]) == 0
    copy = tmp_path / "copy"
    shutil.copytree(mixed, copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    entry = manifest["files"]["data"][0]
    path = copy / entry["path"]
    table = pq.read_table(path)
    rows = table.to_pylist()
    qa = next(r for r in rows if r["kind"] == "videoqa")
    qa["target_text"] = "<think_off>a different answer"
    pq.write_table(pa.Table.from_pylist(rows, schema=table.schema), path)
    entry |= {"sha256": sha256_file(path), "bytes": path.stat().st_size}
    manifest["content_hash"] = content_hash(manifest["files"]["data"])
    (copy / "manifest.json").write_text(json.dumps(manifest))
    verify_mix(copy)  # files and manifest agree
    with pytest.raises(VerifyError, match="target_text is not built from its reasoning and answer"):
        verify_mix(copy, deep=True)
    assert main(["verify", str(copy), "--deep"]) == 1
