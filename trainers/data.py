"""Training samples from published shards, read through Hugging Face `datasets` by the dataset card's column names
(never through navdata's code): `navdata build` outputs (step rows, plus the `episodes` config for imagenav goal
photos) and `navdata mix` outputs (nav and video-QA rows in one schema).

Each sample carries its history from the same episode (or clip) by dynamic-FPS sampling, the instruction and memory
text, the target text and, for nav rows, the trajectory and stop. JPEG decoding runs in the loader workers, which
hand over uint8 frames (or a frozen encoder's cached features); normalisation happens after batching.
"""

from __future__ import annotations

import copy
import functools
import itertools
import json
import math
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from datasets import Image, List, load_dataset
from torch.utils.data import DataLoader, Dataset, IterableDataset, Sampler, get_worker_info

from trainers.config import HistoryConfig, TrainConfig
from trainers.tokenizer import ACTION, BOS, EOS, INSTRUCTION, MEMORY, THINK_OFF, encode, special_ids

MAX_INSTRUCTION_TOKENS = 48
_STEP_META = ("episode_id", "step", "timestamp", "task", "instruction", "memory", "target_text", "trajectory", "stop")
_MIX_META = ("kind", "prompt", "frame_timestamps", "memory", "target_text", "trajectory", "stop")
_REASONING = re.compile(r"^<think_on>(<think>.*?</think>)?(<summary>.*?</summary>)?", re.S)


@dataclass(frozen=True)
class FrameRef:
    """One JPEG in a source: a step's frame (`step`, row), a goal photo (`goal`, episode row) or frame `sub` of a
    mix row (`mix`, row)."""

    source: int
    kind: str
    row: int
    sub: int = 0

    def key(self) -> str:
        return f"{self.source}/{self.kind}/{self.row}/{self.sub}"


@dataclass
class SampleSpec:
    kind: str  # nav | videoqa
    instruction: str
    memory: str
    target_text: str
    frames: list[FrameRef]  # history oldest first, the current frame last
    ages: list[float]  # seconds before the current frame
    goal: FrameRef | None
    trajectory: np.ndarray | None
    stop: bool


def dynamic_fps(timestamps: Sequence[float], current: int, cfg: HistoryConfig) -> list[int]:
    """History frames kept before `current` (oldest first): walking back in time from the last kept frame, of age
    a, the next one kept lies at least 1 / f_s(a) seconds earlier, f_s(a) = f_max * exp(-a / stability): dense for
    recent frames, sparse for old ones, at most `max_frames`."""
    now, kept, last = timestamps[current], [], timestamps[current]
    for i in range(current - 1, -1, -1):
        if len(kept) >= cfg.max_frames:
            break
        if last - timestamps[i] >= 1.0 / (cfg.f_max * math.exp(-(now - last) / cfg.stability)) - 1e-6:
            kept.append(i)
            last = timestamps[i]
    return kept[::-1]


def history_side(age: float, cfg: HistoryConfig) -> int:
    """Token-grid side of a history frame: time-based grid pooling, coarser with age."""
    return max(1, round(cfg.grid * math.exp(-age / cfg.pool_decay)))


def format_memory(entries: Sequence[tuple[int, str]]) -> str:
    """Linguistic memory as the shards write it: `[step k] summary` entries, oldest first."""
    return " ".join(f"[step {k}] {text}" for k, text in entries)


def read_manifest(path: str | Path) -> dict[str, Any]:
    """The manifest of a published build or mix; a folder that is not one is a one-line ValueError."""
    path = Path(path)
    if not (path / "data").is_dir():
        raise ValueError(f"--data {path}: no data/ folder of parquet shards")
    try:
        return json.loads((path / "manifest.json").read_text())
    except FileNotFoundError:
        raise ValueError(f"--data {path}: no manifest.json (not a navdata build or mix output)") from None
    except json.JSONDecodeError:
        raise ValueError(f"--data {path}: manifest.json is not valid JSON") from None


def _provenance(path: Path, manifest: Mapping[str, Any]) -> dict[str, str]:
    return {"path": str(path), "content_hash": manifest.get("content_hash", ""),
            "recipe_hash": manifest.get("recipe_hash") or manifest.get("mix_hash", "")}


def _columns(path: Path, names: Sequence[str]) -> tuple[bool, tuple[str, ...], str]:
    """(is a mix, the metadata columns read, the frames column) of a source; missing columns are a ValueError."""
    is_mix = "kind" in names
    wanted, image = (_MIX_META, "frames") if is_mix else (_STEP_META, "image")
    missing = [c for c in (*wanted, image) if c not in names]
    if missing:
        raise ValueError(f"--data {path}: shards lack columns {', '.join(missing)}")
    return is_mix, wanted, image


def history_window(timestamps: Sequence[float], current: int, history: HistoryConfig) -> list[int]:
    """The frames a sample shows, oldest first: its dynamic-FPS history, then the current frame."""
    return [*dynamic_fps(timestamps, current, history), current]


def _trajectory(value: Any) -> np.ndarray | None:
    return None if value is None or len(value) == 0 else np.asarray(np.stack(value), np.float32)


def _mix_spec(source: int, row: int, m: Mapping[str, Any], history: HistoryConfig, goal: bool) -> SampleSpec:
    """A mix row's sample: its own frames are its history; `goal` when the row carries a goal photo."""
    ts = list(m["frame_timestamps"])
    if not ts:
        raise ValueError(f"source {source}: row {row} has no frames")
    keep = history_window(ts, len(ts) - 1, history)
    nav = m["kind"] == "nav"
    return SampleSpec(m["kind"], m["prompt"], m["memory"] or "", m["target_text"],
                      [FrameRef(source, "mix", row, k) for k in keep], [ts[-1] - ts[k] for k in keep],
                      FrameRef(source, "goal", row) if goal and nav else None,
                      _trajectory(m["trajectory"]) if nav else None, bool(m["stop"]))


def _nav_spec(source: int, m: Mapping[str, Any], rows: np.ndarray, ts: np.ndarray, goal_row: int | None,
              history: HistoryConfig) -> SampleSpec:
    """A build step's sample: `rows` (and their timestamps `ts`) are its episode's rows up to the step itself."""
    keep = history_window(ts, len(rows) - 1, history)
    return SampleSpec("nav", m["instruction"], m["memory"], m["target_text"],
                      [FrameRef(source, "step", int(rows[k])) for k in keep], [float(ts[-1] - ts[k]) for k in keep],
                      None if goal_row is None else FrameRef(source, "goal", goal_row), _trajectory(m["trajectory"]),
                      bool(m["stop"]))


class Source:
    """One published dataset directory: a build (steps + episodes) or a mix."""

    def __init__(self, index: int, path: str | Path, cache_dir: str | Path | None = None, split: str = "train",
                 episodes: int = 0, seed: int = 0):
        self.index, self.path = index, Path(path)
        self.provenance = _provenance(self.path, read_manifest(self.path))
        # `datasets` keys a local folder's cache by its name and the card's file patterns, not by its path or
        # content: two builds both called `collected` would share one cache, so each content hash gets its own
        key = (self.provenance["content_hash"] or "unhashed")[:16]
        cache = None if cache_dir is None else str(Path(cache_dir) / key)
        self.cache_dir = cache
        try:
            table = load_dataset(str(self.path), split=split, cache_dir=cache)
        except ValueError as error:  # e.g. no such split
            raise ValueError(f"--data {path}: {error}") from None
        self.is_mix, wanted, _ = _columns(self.path, table.column_names)
        self.meta = table.select_columns(list(wanted)).to_pandas()
        if self.is_mix:
            self.images = table.select_columns(["frames"]).cast_column("frames", List(Image(decode=False)))
            self.goals, self.goal_of = None, {}
            if "goal_image" in table.column_names:  # nav rows of imagenav episodes carry their goal photo
                self.goals = table.select_columns(["goal_image"]).cast_column("goal_image", Image(decode=False))
                present = table.data.column("goal_image").is_valid().to_numpy(zero_copy_only=False)
                self.goal_of = {int(r): int(r) for r in np.flatnonzero(present)}
        else:
            self.images = table.select_columns(["image"]).cast_column("image", Image(decode=False))
            self._index_episodes(split, cache)
        self.rows = np.arange(len(self.meta))  # the rows this source trains on
        if episodes and not self.is_mix and episodes < len(self.episode_rows):
            chosen = chosen_episodes(sorted(self.episode_rows), episodes, seed)
            self.rows = np.sort(np.concatenate([self.episode_rows[name] for name in chosen]))

    def _index_episodes(self, split: str, cache: str | None) -> None:
        """Rows of each episode in step order, and the goal photo row of each imagenav episode."""
        order = self.meta.sort_values(["episode_id", "step"], kind="stable")
        self.episode_rows: dict[str, np.ndarray] = {
            eid: group.index.to_numpy() for eid, group in order.groupby("episode_id", sort=False)}
        self.position = np.empty(len(self.meta), np.int64)
        for rows in self.episode_rows.values():
            self.position[rows] = np.arange(len(rows))
        self.goals, self.goal_of = None, {}
        if (self.path / "episodes").is_dir():
            episodes = load_dataset(str(self.path), "episodes", split=split, cache_dir=cache)
            self.goals = episodes.select_columns(["goal_image"]).cast_column("goal_image", Image(decode=False))
            present = [g is not None for g in self.goals["goal_image"]]
            self.goal_of = {eid: i for i, (eid, ok) in enumerate(zip(episodes["episode_id"], present, strict=True))
                            if ok}

    def __len__(self) -> int:
        return len(self.meta)

    def frame_refs(self) -> list[FrameRef]:
        """Every JPEG this source holds, for the feature cache."""
        if self.is_mix:
            return [FrameRef(self.index, "mix", r, k) for r, ts in enumerate(self.meta["frame_timestamps"])
                    for k in range(len(ts))] + [FrameRef(self.index, "goal", r) for r in sorted(self.goal_of)]
        used = self.meta["episode_id"].iloc[self.rows]
        goals = sorted({self.goal_of[e] for e in used if e in self.goal_of})
        return [FrameRef(self.index, "step", int(r)) for r in self.rows] + [FrameRef(self.index, "goal", g)
                                                                            for g in goals]

    def jpeg(self, ref: FrameRef) -> bytes:
        if ref.kind == "step":
            return self.images[ref.row]["image"]["bytes"]
        if ref.kind == "goal":
            return self.goals[ref.row]["goal_image"]["bytes"]
        return self.images[ref.row]["frames"][ref.sub]["bytes"]

    def spec(self, row: int, history: HistoryConfig) -> SampleSpec:
        m = self.meta.iloc[row]
        if self.is_mix:
            return _mix_spec(self.index, row, m, history, row in self.goal_of)
        rows = self.episode_rows[m["episode_id"]][: self.position[row] + 1]  # this episode only, up to now
        goal_row = self.goal_of.get(m["episode_id"]) if m["task"] == "imagenav" else None
        return _nav_spec(self.index, m, rows, self.meta["timestamp"].to_numpy()[rows], goal_row, history)


def chosen_episodes(names: Sequence[str], count: int, seed: int) -> list[str]:
    """The seeded subset of `count` episodes (of the sorted `names`) a run with `train_episodes` trains on."""
    return [names[i] for i in np.random.default_rng(seed).choice(len(names), count, replace=False)]


def decode_jpeg(data: bytes, size: int) -> np.ndarray:
    """RGB uint8 (size, size, 3)."""
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError("a frame is not a decodable JPEG")
    if bgr.shape[:2] != (size, size):
        bgr = cv2.resize(bgr, (size, size), interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def strip_reasoning(target: str, kind: str) -> str:
    """The no-CoT ablation's target: nav rows become `<think_off>`, QA rows keep their answer."""
    if kind == "nav":
        return THINK_OFF
    return _REASONING.sub(THINK_OFF, target) if target.startswith("<think_on>") else target


class PromptBuilder:
    """Token ids of the prompt and target parts, shared by training and the closed-loop policy."""

    def __init__(self, tokenizer: Any, cfg: TrainConfig):
        self.tokenizer, self.cfg = tokenizer, cfg
        self.ids = special_ids(tokenizer)

    def prompt(self, instruction: str, memory: str) -> list[int]:
        ids = self.ids
        text = encode(self.tokenizer, instruction)[:MAX_INSTRUCTION_TOKENS]
        mem = encode(self.tokenizer, memory)[-self.cfg.model.max_memory_tokens:] if self.cfg.use_memory else []
        return [ids[BOS], ids[INSTRUCTION], *text, ids[MEMORY], *mem]

    def target(self, target_text: str, kind: str, budget: int) -> list[int]:
        """The target tokens, then `<action>` (nav) or `<eos>` (QA), cut to `budget` tokens."""
        if not self.cfg.use_think:
            target_text = strip_reasoning(target_text, kind)
        end = self.ids[ACTION] if kind == "nav" else self.ids[EOS]
        body = encode(self.tokenizer, target_text)[: max(1, budget - 1)]
        return [*body, end]

    def visual_tokens(self, ages: Sequence[float], goal: bool, full_side: int) -> int:
        """Visual positions in the sequence: one indicator plus the pooled grid per frame, the goal photo at full
        resolution after its `<goal>` token, the current frame (age 0, last) at full resolution."""
        history = sum(1 + history_side(a, self.cfg.history) ** 2 for a in ages[:-1])
        return history + 1 + full_side**2 + ((1 + full_side**2) if goal else 0)


class NavDataset(Dataset):
    """Map-style dataset over one or more sources. Items are dicts of token ids, visual inputs (uint8 frames or
    cached features) with their ages, and the action labels."""

    def __init__(self, sources: Sequence[Source], cfg: TrainConfig, tokenizer: Any, full_side: int,
                 features: FeatureCache | None = None):
        self.sources, self.cfg, self.full_side, self.features = list(sources), cfg, full_side, features
        self.prompts = PromptBuilder(tokenizer, cfg)
        self.items = [(s.index, int(r)) for s in self.sources for r in s.rows]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict[str, Any]:
        source_index, row = self.items[i]
        source = self.sources[source_index]
        spec = source.spec(row, self.cfg.history)
        refs = ([spec.goal] if spec.goal else []) + spec.frames
        if self.features is not None:
            pixels = torch.from_numpy(self.features.lookup(refs))
        else:
            size = self.cfg.model.image_size
            pixels = torch.from_numpy(np.stack([decode_jpeg(source.jpeg(r), size) for r in refs]))
        return make_item(spec, pixels, self.prompts, self.full_side)


def make_item(spec: SampleSpec, pixels: torch.Tensor, prompts: PromptBuilder, full_side: int) -> dict[str, Any]:
    """A training item: token ids of the prompt and target, the visual inputs (goal photo first, then the frames,
    oldest first) with their ages, and the action labels."""
    cfg = prompts.cfg
    memory = spec.memory if cfg.use_memory else ""
    prompt = prompts.prompt(spec.instruction, memory)
    visual = prompts.visual_tokens(spec.ages, spec.goal is not None, full_side)
    target = prompts.target(spec.target_text, spec.kind, cfg.model.max_length - len(prompt) - visual)
    has_action = spec.trajectory is not None
    traj = np.zeros((cfg.model.horizon, 3), np.float32)
    if has_action:
        n = min(len(spec.trajectory), cfg.model.horizon)
        traj[:n] = spec.trajectory[:n]
        traj[n:] = spec.trajectory[n - 1] if n else 0.0  # a short label holds its last waypoint
    return {"prompt_ids": prompt, "target_ids": target, "visual": pixels, "ages": spec.ages,
            "has_goal": spec.goal is not None, "trajectory": torch.from_numpy(traj),
            "stop": float(spec.stop), "has_action": has_action}


def collate(items: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Lists for the variable parts; the visual inputs of the whole batch in one tensor (split by `counts`)."""
    return {"prompt_ids": [it["prompt_ids"] for it in items], "target_ids": [it["target_ids"] for it in items],
            "visual": torch.cat([it["visual"] for it in items]), "counts": [len(it["visual"]) for it in items],
            "ages": [it["ages"] for it in items], "has_goal": [it["has_goal"] for it in items],
            "trajectory": torch.stack([it["trajectory"] for it in items]),
            "stop": torch.tensor([it["stop"] for it in items]),
            "has_action": torch.tensor([it["has_action"] for it in items])}


class ResumableSampler(Sampler[int]):
    """Endless seeded shuffling, epoch after epoch (permutation e from (seed, e)), this rank's share only
    (every world_size-th index, the permutation padded by wrapping so ranks get equal counts). `start` skips the
    samples this rank already consumed, so a resumed run sees exactly the samples it would have seen."""

    def __init__(self, size: int, seed: int, rank: int = 0, world_size: int = 1, start: int = 0):
        if size < 1:
            raise ValueError("no training samples")
        self.size, self.seed, self.rank, self.world_size, self.start = size, seed, rank, world_size, start
        self.per_rank = math.ceil(size / world_size)

    def _epoch(self, epoch: int) -> np.ndarray:
        perm = np.random.default_rng([self.seed, epoch]).permutation(self.size)
        perm = np.resize(perm, self.per_rank * self.world_size)
        return perm[self.rank:: self.world_size]

    def __iter__(self) -> Iterator[int]:
        epoch, pos = divmod(self.start, self.per_rank)
        while True:
            for i in self._epoch(epoch)[pos:]:
                yield int(i)
            epoch, pos = epoch + 1, 0

    def __len__(self) -> int:
        return self.per_rank


_STREAM_BATCH = 64  # rows per read from a streamed shard


class StreamSource:
    """One published dataset directory read as a stream (`datasets` streaming over its Parquet shards): a shard at
    a time, front to back. Nothing is materialised but the imagenav goal photos (one JPEG per episode, from the
    `episodes` config); a build's history comes from the rows of the current episode, buffered as they pass, which
    the card's promise (an episode's rows are contiguous and in step order, never split across shards) makes whole.
    Rows are numbered as `Source` numbers them (the shards in order), so both give the same `FrameRef`s."""

    def __init__(self, index: int, path: str | Path, split: str = "train", episodes: int = 0, seed: int = 0):
        self.index, self.path = index, Path(path)
        manifest = read_manifest(self.path)
        self.provenance = _provenance(self.path, manifest)
        try:
            stream = load_dataset(str(self.path), split=split, streaming=True)
        except ValueError as error:  # e.g. no such split
            raise ValueError(f"--data {path}: {error}") from None
        self.is_mix, wanted, image = _columns(self.path, stream.column_names)
        goal = self.is_mix and "goal_image" in stream.column_names
        stream = stream.select_columns([*wanted, image, *(["goal_image"] if goal else [])])
        stream = stream.cast_column(image, List(Image(decode=False)) if self.is_mix else Image(decode=False))
        self.stream = stream.cast_column("goal_image", Image(decode=False)) if goal else stream
        files = sorted(e["path"] for e in manifest.get("files", {}).get("data", [])
                       if e["path"].startswith(f"data/{split}-"))
        rows = {e["path"]: e["rows"] for e in manifest["files"]["data"]} if files else {}
        if len(files) != self.stream.num_shards:
            raise ValueError(f"--data {path}: {self.stream.num_shards} {split} shards stream, but manifest.json "
                             f"lists {len(files)}")
        self.offsets = np.cumsum([0, *(rows[f] for f in files)])[:-1]  # the first row of each shard
        self.goals: dict[str, tuple[int, bytes]] = {}  # imagenav episode -> (its row in `episodes`, the JPEG)
        self.episodes: set[str] | None = None  # the episodes trained on (None: all)
        if not self.is_mix and (self.path / "episodes").is_dir():
            table = load_dataset(str(self.path), "episodes", split=split, streaming=True)
            table = table.select_columns(["episode_id", "goal_image"]).cast_column("goal_image", Image(decode=False))
            names = []
            for row, e in enumerate(table):
                names.append(e["episode_id"])
                if e["goal_image"] is not None:
                    self.goals[e["episode_id"]] = (row, e["goal_image"]["bytes"])
            if episodes and episodes < len(names):
                self.episodes = set(chosen_episodes(sorted(names), episodes, seed))
        elif episodes and not self.is_mix:
            raise ValueError(f"--data {path}: train_episodes needs the build's episodes config when streaming")

    @property
    def num_shards(self) -> int:
        return self.stream.num_shards

    @functools.cached_property
    def meta(self) -> Any:
        """The text columns the tokenizer learns from (instruction or prompt, and target_text), in one streamed
        pass; nothing else reads them whole."""
        import pandas as pd

        columns = ["prompt" if self.is_mix else "instruction", "target_text"]
        return pd.DataFrame([r for b in self.stream.select_columns(columns).iter(_STREAM_BATCH)
                             for r in (dict(zip(columns, v, strict=True)) for v in zip(*b.values(), strict=True))],
                            columns=columns)

    def samples(self, shard: int, history: HistoryConfig) -> Iterator[tuple[SampleSpec, dict[str, bytes]]]:
        """Shard `shard`'s samples in row order, each with the JPEGs its refs name (by `FrameRef.key`)."""
        row = int(self.offsets[shard])
        episode, step, rows, stamps, jpegs, finished = None, -1, [], [], {}, set()
        for batch in self.stream.shard(num_shards=self.num_shards, index=shard).iter(_STREAM_BATCH):
            for values in zip(*batch.values(), strict=True):
                m = dict(zip(batch, values, strict=True))
                if self.is_mix:
                    spec = _mix_spec(self.index, row, m, history, m.get("goal_image") is not None)
                    found = {r.key(): m["frames"][r.sub]["bytes"] for r in spec.frames}
                    if spec.goal:
                        found[spec.goal.key()] = m["goal_image"]["bytes"]
                    yield spec, found
                    row += 1
                    continue
                if m["episode_id"] != episode:
                    if m["episode_id"] in finished:
                        raise ValueError(f"--data {self.path}: the rows of episode {m['episode_id']} are not "
                                         f"contiguous in shard {shard}; streaming needs them so")
                    finished.add(episode)
                    episode, step, rows, stamps, jpegs = m["episode_id"], -1, [], [], {}
                if m["step"] <= step:
                    raise ValueError(f"--data {self.path}: episode {episode}'s rows are not in step order")
                step = m["step"]
                rows.append(row)
                stamps.append(m["timestamp"])
                jpegs[row] = m["image"]["bytes"]
                if self.episodes is None or episode in self.episodes:
                    goal = self.goals.get(episode) if m["task"] == "imagenav" else None
                    spec = _nav_spec(self.index, m, np.array(rows), np.array(stamps), None if goal is None else goal[0],
                                     history)
                    found = {r.key(): jpegs[r.row] for r in spec.frames}
                    if spec.goal:
                        found[spec.goal.key()] = goal[1]
                    yield spec, found
                row += 1


class StreamDataset(IterableDataset):
    """The samples of `StreamSource`s in a seeded, resumable order, as `NavDataset` items (uint8 frames decoded
    in the loader workers).

    A rank's sequence depends on (seed, rank, world size) only. Epoch e visits every shard of every source in the
    permutation (seed, e); a rank reads every world-th shard of it (with fewer shards than ranks: every shard,
    keeping every world-th sample), so ranks see disjoint samples; its samples then pass a shuffle buffer seeded by
    (seed, rank). Each loader worker walks that sequence (reading, not decoding) and decodes every
    num_workers-th batch, so the DataLoader's round robin hands the batches over in sequence order whatever the
    worker count. Resuming after `start` samples skips them without decoding: the same sequence, continued."""

    def __init__(self, sources: Sequence[StreamSource], cfg: TrainConfig, tokenizer: Any, full_side: int):
        self.sources, self.cfg, self.full_side = list(sources), cfg, full_side
        self.prompts = PromptBuilder(tokenizer, cfg)
        self.units = [(i, k) for i, s in enumerate(self.sources) for k in range(s.num_shards)]
        self.rank, self.world, self.start = 0, 1, 0

    def epoch(self, epoch: int, rank: int = 0, world: int = 1) -> Iterator[tuple[SampleSpec, dict[str, bytes]]]:
        """Rank `rank`'s samples of epoch `epoch`, before the shuffle buffer."""
        order = np.random.default_rng([self.cfg.seed, epoch]).permutation(len(self.units))
        by_shard = len(self.units) >= world
        count = 0
        for unit in order[rank::world] if by_shard else order:
            source, shard = self.units[unit]
            for sample in self.sources[source].samples(shard, self.cfg.history):
                if by_shard or count % world == rank:
                    yield sample
                count += 1

    def sequence(self, rank: int = 0, world: int = 1) -> Iterator[tuple[SampleSpec, dict[str, bytes]]]:
        """Rank `rank`'s endless sample sequence: epoch after epoch through a seeded shuffle buffer."""
        rng = np.random.default_rng([self.cfg.seed, rank, world])
        size, buffer = self.cfg.shuffle_buffer, []
        for e in itertools.count():
            empty = True
            for sample in self.epoch(e, rank, world):
                empty = False
                if len(buffer) < size:
                    buffer.append(sample)
                    continue
                i = int(rng.integers(size))
                buffer[i], sample = sample, buffer[i]
                yield sample
            if empty:
                raise ValueError(f"no training samples for rank {rank} of {world} in the stream")

    def item(self, spec: SampleSpec, jpegs: Mapping[str, bytes]) -> dict[str, Any]:
        refs = ([spec.goal] if spec.goal else []) + spec.frames
        size = self.cfg.model.image_size
        pixels = torch.from_numpy(np.stack([decode_jpeg(jpegs[r.key()], size) for r in refs]))
        return make_item(spec, pixels, self.prompts, self.full_side)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        info = get_worker_info()
        worker, workers = (info.id, info.num_workers) if info else (0, 1)
        batch = self.cfg.batch_size
        for n, (spec, jpegs) in enumerate(itertools.islice(self.sequence(self.rank, self.world), self.start, None)):
            if (n // batch) % workers == worker:
                yield self.item(spec, jpegs)

    def loader(self, rank: int = 0, world: int = 1, start: int = 0) -> DataLoader:
        """Batches of this rank's sequence from sample `start` on, decoded in `cfg.num_workers` processes."""
        view = copy.copy(self)
        view.rank, view.world, view.start = rank, world, start
        workers = self.cfg.num_workers
        return DataLoader(view, batch_size=self.cfg.batch_size, num_workers=workers, collate_fn=collate,
                          persistent_workers=workers > 0, prefetch_factor=4 if workers else None)


class FeatureCache:
    """Frozen-encoder features of every frame, computed once and kept beside the run: a float16 memmap
    (frames, C, h, w) and the frame keys in row order."""

    def __init__(self, folder: Path):
        self.folder = folder
        keys = json.loads((folder / "keys.json").read_text())
        self.row = {k: i for i, k in enumerate(keys)}
        self.array = np.load(folder / "features.npy", mmap_mode="r")

    def lookup(self, refs: Sequence[FrameRef]) -> np.ndarray:
        return np.stack([np.asarray(self.array[self.row[r.key()]], np.float32) for r in refs])


class _Frames(Dataset):
    def __init__(self, sources: Sequence[Source], refs: Sequence[FrameRef], size: int):
        self.sources, self.refs, self.size = sources, refs, size

    def __len__(self) -> int:
        return len(self.refs)

    def __getitem__(self, i: int) -> torch.Tensor:
        ref = self.refs[i]
        return torch.from_numpy(decode_jpeg(self.sources[ref.source].jpeg(ref), self.size))


def build_feature_cache(folder: Path, sources: Sequence[Source], encoder: torch.nn.Module, size: int,
                        workers: int, progress: bool = True) -> FeatureCache:
    """Encode every frame of `sources` once (JPEG decoding in `workers` loader processes); reuse a finished cache.
    The folder name should fingerprint the data and encoder, so a stale cache is never read."""
    from tqdm import tqdm

    if (folder / "keys.json").is_file():
        return FeatureCache(folder)
    folder.mkdir(parents=True, exist_ok=True)
    refs = [r for s in sources for r in s.frame_refs()]
    loader = torch.utils.data.DataLoader(_Frames(sources, refs, size), batch_size=64, num_workers=workers)
    tmp = folder / "features.tmp.npy"
    out = None
    done = 0
    with torch.no_grad():
        for batch in tqdm(loader, desc="caching frame features", unit="batch", disable=not progress):
            feats = encoder(batch).numpy().astype(np.float16)
            if out is None:
                out = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.float16, shape=(len(refs), *feats.shape[1:]))
            out[done: done + len(feats)] = feats
            done += len(feats)
    out.flush()
    del out
    tmp.replace(folder / "features.npy")
    (folder / "keys.tmp.json").write_text(json.dumps([r.key() for r in refs]))
    (folder / "keys.tmp.json").replace(folder / "keys.json")  # written last: marks the cache complete
    return FeatureCache(folder)
