"""trainers/ streaming (`streaming: true`): on a real tiny build with several shards, and a real mix, the streamed
samples are the local ones (same history windows, same goal photos, same JPEG bytes), ranks split them, the order
is seeded, and a resumed stream (or run) continues exactly where it stopped. Also: an imagenav step taken into a
`navdata mix` carries the build's goal photo."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import datasets
import numpy as np
import pytest
import torch
import yaml
from safetensors.torch import load_file
from train_fixtures import build_train_only, local_source, source_tokenizer

from navdata.cli import main
from navdata.mix import mix, parse_mix
from trainers.config import load_config
from trainers.data import SampleSpec, Source, StreamDataset, StreamSource
from trainers.train import train


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_train_only(tmp_path_factory, "stream")


@pytest.fixture(scope="module")
def local(built: Path, tmp_path_factory: pytest.TempPathFactory) -> Source:
    return local_source(built, tmp_path_factory)


@pytest.fixture(scope="module")
def tokenizer(local: Source):
    return source_tokenizer(local)


def tiny(**changes: object):
    return load_config(preset="tiny", overrides={"schedule_steps": 4, "streaming": True, **changes})


def key(spec: SampleSpec) -> tuple[int, int]:
    return spec.frames[-1].source, spec.frames[-1].row


def assert_same_sample(spec: SampleSpec, jpegs: dict[str, bytes], source: Source, cfg) -> None:
    expected = source.spec(spec.frames[-1].row, cfg.history)
    assert spec.frames == expected.frames and spec.ages == expected.ages and spec.goal == expected.goal
    assert (spec.kind, spec.instruction, spec.memory, spec.target_text, spec.stop) == \
        (expected.kind, expected.instruction, expected.memory, expected.target_text, expected.stop)
    assert (spec.trajectory is None) == (expected.trajectory is None)
    if spec.trajectory is not None:
        assert np.array_equal(spec.trajectory, expected.trajectory)
    refs = ([spec.goal] if spec.goal else []) + spec.frames
    assert sorted(jpegs) == sorted(r.key() for r in refs)
    assert all(jpegs[r.key()] == source.jpeg(r) for r in refs)


def test_a_stream_yields_the_local_samples_with_their_windows_and_goal_photos(built: Path, local: Source,
                                                                               tokenizer) -> None:
    cfg = tiny(history={"max_frames": 8, "stability": 2.0})
    stream = StreamSource(0, built)
    assert stream.num_shards > 2  # the epoch's shard order is a real permutation
    ds = StreamDataset([stream], cfg, tokenizer, full_side=2)
    samples = list(ds.epoch(0))
    assert sorted(key(s) for s, _ in samples) == [(0, r) for r in range(len(local))]  # each row once
    for spec, jpegs in samples:
        assert_same_sample(spec, jpegs, local, cfg)
        episode = local.meta["episode_id"].iloc[spec.frames[-1].row]
        assert set(local.meta["episode_id"].iloc[[r.row for r in spec.frames]]) == {episode}
    imagenav = [s for s, _ in samples if local.meta["task"].iloc[s.frames[-1].row] == "imagenav"]
    assert imagenav and all(s.goal is not None for s in imagenav)
    assert max(len(s.frames) for s, _ in samples) > 2  # histories reach back
    # a seeded subset of episodes is the local run's subset
    subset = Source(0, built, cache_dir=stream.path.parent / "hf-subset", episodes=3, seed=5)
    streamed = StreamDataset([StreamSource(0, built, episodes=3, seed=5)], cfg, tokenizer, full_side=2)
    assert sorted(key(s) for s, _ in streamed.epoch(0)) == [(0, int(r)) for r in subset.rows]


@pytest.mark.parametrize("world", [2, 0])  # 0: more ranks than shards (split by sample, not by shard)
def test_ranks_see_disjoint_samples_that_cover_an_epoch(built: Path, local: Source, tokenizer, world: int) -> None:
    stream = StreamSource(0, built)
    world = world or stream.num_shards + 1
    ds = StreamDataset([stream], tiny(), tokenizer, full_side=2)
    shares = [[key(s) for s, _ in ds.epoch(1, rank, world)] for rank in range(world)]
    counts = Counter(k for share in shares for k in share)
    assert all(shares) and set(counts.values()) == {1} and len(counts) == len(local)


def test_the_order_is_seeded_and_a_resumed_loader_continues_where_it_stopped(built: Path, tokenizer) -> None:
    stream = StreamSource(0, built)

    def first(n: int, **changes: object) -> list[tuple[int, int]]:
        ds = StreamDataset([stream], tiny(shuffle_buffer=32, **changes), tokenizer, full_side=2)
        sequence = ds.sequence()
        return [key(next(sequence)[0]) for _ in range(n)]

    order = first(60)
    assert order == first(60) and order != first(60, seed=1)
    assert order != sorted(order) and len(set(order)) == 60

    def batches(start: int, count: int, workers: int) -> list[dict]:
        cfg = tiny(shuffle_buffer=32, batch_size=3, num_workers=workers)
        loader = StreamDataset([stream], cfg, tokenizer, full_side=2).loader(start=start)
        it = iter(loader)
        return [next(it) for _ in range(count)]

    straight, resumed, single = batches(0, 6, 2), batches(9, 3, 2), batches(0, 6, 0)
    for a, b in [*zip(straight[3:], resumed, strict=True), *zip(straight, single, strict=True)]:
        assert a["prompt_ids"] == b["prompt_ids"] and a["target_ids"] == b["target_ids"]
        assert torch.equal(a["visual"], b["visual"]) and torch.equal(a["trajectory"], b["trajectory"])
    assert straight[0]["visual"].dtype == torch.uint8


def test_a_streamed_run_stopped_at_two_steps_resumes_to_four_like_four_uninterrupted(built: Path,
                                                                                      tmp_path: Path) -> None:
    assert train(tiny(max_steps=2, shuffle_buffer=16), [built], tmp_path / "a", progress=False)["step"] == 2
    train(tiny(max_steps=4, shuffle_buffer=16), [built], tmp_path / "a", progress=False)
    train(tiny(max_steps=4, shuffle_buffer=16), [built], tmp_path / "b", progress=False)
    a = load_file(tmp_path / "a/checkpoints/last/model.safetensors")
    b = load_file(tmp_path / "b/checkpoints/last/model.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    two = load_file(tmp_path / "a/checkpoints/000002/model.safetensors")
    assert not all(torch.equal(two[k], a[k]) for k in a)
    meta = json.loads((tmp_path / "a/checkpoints/last/config.json").read_text())
    assert meta["train_config"]["streaming"] is True
    assert not (tmp_path / "a/hf_cache").exists()  # nothing was copied into a local dataset cache


def test_streaming_digest_and_cli(built: Path, tmp_path: Path, capsys) -> None:
    local_cfg = load_config(preset="tiny")
    assert local_cfg.digest() == load_config(preset="tiny", overrides={"shuffle_buffer": 7}).digest()
    assert local_cfg.digest() != tiny().digest() != tiny(shuffle_buffer=7).digest()
    assert main(["train", "--preset", "compact", "--streaming", "--data", str(built), "--out",
                 str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "cache_features" in err and not (tmp_path / "c").exists()
    assert main(["train", "--preset", "tiny", "--streaming", "--max-steps", "2", "--data", str(built), "--out",
                 str(tmp_path / "run"), "--quiet"]) == 0
    meta = json.loads((tmp_path / "run/checkpoints/last/config.json").read_text())
    assert meta["train_config"]["streaming"] is True and meta["step"] == 2


@pytest.fixture(scope="module")
def mixed(built: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("mix") / "mix"
    spec = {"name": "nav-mix", "seed": 2, "nav_history_frames": 3, "shards": {"max_rows": 40, "row_group_rows": 8},
            "sources": [{"name": "nav", "kind": "nav", "path": str(built)}]}
    mix(parse_mix(yaml.safe_load(yaml.safe_dump(spec))), out)
    return out


def test_imagenav_steps_from_a_mix_carry_the_build_goal_photo_local_and_streamed(mixed: Path, local: Source,
                                                                                 tokenizer, tmp_path: Path) -> None:
    cfg = tiny()
    from_mix = Source(0, mixed, cache_dir=tmp_path / "hf")
    goal_of_episode = {e: local.jpeg(spec.goal) for e, spec in
                       ((local.meta["episode_id"].iloc[r], local.spec(r, cfg.history)) for r in range(len(local)))
                       if spec.goal is not None}
    assert goal_of_episode
    stream = StreamSource(0, mixed)
    samples = list(StreamDataset([stream], cfg, tokenizer, full_side=2).epoch(0))
    assert sorted(key(s) for s, _ in samples) == [(0, r) for r in range(len(from_mix))]
    rows = datasets.load_dataset(str(mixed), split="train", cache_dir=str(tmp_path / "hf")).select_columns(
        ["task", "info"]).to_list()
    tasks = Counter()
    for spec, jpegs in samples:
        assert_same_sample(spec, jpegs, from_mix, cfg)
        row = rows[spec.frames[-1].row]
        tasks[row["task"]] += 1
        if row["task"] == "imagenav":
            assert spec.goal is not None and jpegs[spec.goal.key()] == goal_of_episode[json.loads(row["info"])[
                "episode_id"]]
        else:
            assert spec.goal is None
    assert tasks["imagenav"] > 0 and len(tasks) > 1
