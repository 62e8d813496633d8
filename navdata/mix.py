"""`navdata mix`: navigation steps and open-world video QA in one schema, mixed by ratios or caps with a seed.

The mixed schema (`MIXED_FEATURES`) is one row per training sample whatever its kind:
`kind` nav | videoqa; `prompt` (the instruction or the question); `frames` (JPEG images, oldest first: for nav the
last `nav_history_frames` frames of the episode ending at the current one, for video QA the clip sampled at 1 FPS)
with `frame_timestamps`; `goal_image` (nav rows of imagenav episodes: the goal photo, from the build's `episodes`
config, so a trainer reading the mixture alone has it; null otherwise); `think`, `cot`, `target_text` (nav:
`<think_on><think>..</think><summary>..</summary>` or `<think_off>`; video QA: `<think_on><think>..</think>ANSWER`
or `<think_off>ANSWER`); nav-only `trajectory`, `stop`, `summary`, `memory` (empty for video QA); `source`,
`source_format`, `original_id` and a JSON `info` for provenance. Every source maps to exactly these columns, so
`datasets.interleave_datasets` can stream a mixture straight from the per-source datasets (`stream_mixture`) without
writing it.

Writing is linear in the data: QA sources are converted once into staging files, the rows to take are drawn per
source with the seed, every drawn row gets a seeded position in the output, sources are read front to back once
with each row appended to its output shard's staging file, and each shard is then ordered by position.
The manifest records every source's content hash, its drops by reason and the ratios achieved.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections import Counter, deque
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import yaml
from datasets import Features, Image, List, Value

from navdata.fsutil import (
    OutputRefused,
    OwnedOutput,
    claim_path,
    claim_replaceable,
    remove_written,
    sha256_file,
    write_json_atomic,
    write_text_atomic,
)
from navdata.manifest import FORMAT as BUILD_FORMAT
from navdata.manifest import (
    MANIFEST,
    VerifyError,
    content_hash,
    file_entry,
    iter_rows,
    nav_row_problem,
)
from navdata.plan import largest_remainder
from navdata.recipe import RecipeError, ShardSpec, canonical_json, load_yaml, parse_config, recipe_to_dict
from navdata.records import THINK_OFF, THINK_ON
from navdata.seeding import derive_seed
from navdata.shards import DATA_DIR, EPISODES_DIR, SPLITS, shard_name, write_table
from navdata.sources.videoqa import QA_ADAPTERS, AnnotationFileError, QADrop, QASample, VideoSpec, media_hash

MIX_FORMAT = "nav-adacot-mix/2"  # /2: goal_image
MIX_LEDGER = "ledger/drops.jsonl"
NAV, VIDEOQA, DATASET = "nav", "videoqa", "dataset"
SOURCE_KINDS = (NAV, VIDEOQA, DATASET)
_WORK = ".work"
_POSITION = "_position"

MIXED_FEATURES = Features({
    "sample_id": Value("string"),
    "kind": Value("string"),  # nav | videoqa
    "source": Value("string"),  # the mix source's name
    "source_format": Value("string"),  # navdata | llava_video_178k | video_r1 | scanqa
    "original_id": Value("string"),  # the step's sample_id, or the QA row's id
    "task": Value("string"),  # nav task, or the QA question type
    "prompt": Value("string"),  # instruction or question
    "frames": List(Image()),  # oldest first
    "frame_timestamps": List(Value("float64")),
    "goal_image": Image(),  # imagenav nav rows: the episode's goal photo; null otherwise
    "think": Value("bool"),
    "cot": Value("string"),
    "summary": Value("string"),
    "memory": Value("string"),
    "answer": Value("string"),
    "target_text": Value("string"),
    "trajectory": List(List(Value("float32"), length=3)),
    "stop": Value("bool"),
    "info": Value("string"),  # JSON: source-specific provenance
})
MIXED_SCHEMA = MIXED_FEATURES.arrow_schema
_STAGING_SCHEMA = MIXED_SCHEMA.append(pa.field(_POSITION, pa.int64()))


@dataclass(frozen=True)
class SourceSpec:
    """One input of a mix. `kind` nav: `path` is a `navdata build` output, `split` the split taken from it;
    `kind` videoqa: `format`, `annotations` (JSON or JSONL files) and `media_root` (videos, images or ScanNet scene
    frames; `frame_rate` is the frame rate of scene frame folders); `kind` dataset: `path` is a dataset already in
    the mixed schema (e.g. an earlier `navdata mix` output). `ratio` is the source's relative share of the mixture,
    `cap` the most rows it may give."""

    name: str
    kind: str
    path: str | None = None
    split: str = "train"
    format: str | None = None
    annotations: tuple[str, ...] = ()
    media_root: str | None = None
    frame_rate: float = 30.0
    ratio: float | None = None
    cap: int | None = None

    def __post_init__(self) -> None:
        if not self.name or not all(c.isalnum() or c in "-_." for c in self.name):
            raise ValueError("name: must be a non-empty name of letters, digits, '-', '_' or '.'")
        if self.kind not in SOURCE_KINDS:
            raise ValueError(f"kind: must be one of {', '.join(SOURCE_KINDS)}")
        if self.kind in (NAV, DATASET):
            if not self.path:
                raise ValueError("path: required for a nav or dataset source")
            for key in ("format", "media_root"):
                if getattr(self, key) is not None:
                    raise ValueError(f"{key}: only for videoqa sources")
            if self.annotations:
                raise ValueError("annotations: only for videoqa sources")
        else:
            if self.format not in QA_ADAPTERS:
                raise ValueError(f"format: must be one of {', '.join(QA_ADAPTERS)}")
            if not self.annotations:
                raise ValueError("annotations: list at least one JSON or JSONL file")
            if not self.media_root:
                raise ValueError("media_root: required for a videoqa source")
            if self.path is not None:
                raise ValueError("path: not for videoqa sources (use annotations and media_root)")
        if self.split not in SPLITS:
            raise ValueError(f"split: must be one of {', '.join(SPLITS)}")
        if self.ratio is not None and not self.ratio > 0:
            raise ValueError("ratio: must be > 0")
        if self.cap is not None and self.cap < 1:
            raise ValueError("cap: must be >= 1")
        if self.frame_rate <= 0:
            raise ValueError("frame_rate: must be > 0")


@dataclass(frozen=True)
class MixSpec:
    """A MIX.yaml. With ratios on every source, the mixture is the largest one (at most `total` rows) in which
    each source has its share without exceeding what it has (or its cap); with no ratios, every source gives all
    its rows up to its cap."""

    name: str
    seed: int
    sources: tuple[SourceSpec, ...]
    split: str = "train"  # the output split
    total: int | None = None
    nav_history_frames: int = 4
    video: VideoSpec = field(default_factory=VideoSpec)
    shards: ShardSpec = field(default_factory=ShardSpec)

    def __post_init__(self) -> None:
        if not self.name:
            raise ValueError("name: must not be empty")
        if not self.sources:
            raise ValueError("sources: list at least one source")
        if self.split not in SPLITS:
            raise ValueError(f"split: must be one of {', '.join(SPLITS)}")
        if self.total is not None and self.total < 1:
            raise ValueError("total: must be >= 1")
        if not 1 <= self.nav_history_frames <= 64:
            raise ValueError("nav_history_frames: must be in [1, 64]")


class MixError(Exception):
    """A mix that cannot be made as asked (one line for the user)."""


def parse_mix(data: Any) -> MixSpec:
    spec = parse_config(data, MixSpec)
    names = [s.name for s in spec.sources]
    for i, name in enumerate(names):
        if name in names[:i]:
            raise RecipeError(f"sources[{i}].name: {name!r} used twice")
    with_ratio = [s.ratio is not None for s in spec.sources]
    if any(with_ratio) and not all(with_ratio):
        i = with_ratio.index(False)
        raise RecipeError(f"sources[{i}].ratio: required when other sources set a ratio")
    return spec


def load_mix(path: str | Path) -> MixSpec:
    return parse_mix(load_yaml(path))


def mix_to_dict(spec: MixSpec) -> dict[str, Any]:
    return recipe_to_dict(spec)


def mix_hash(spec: MixSpec) -> str:
    return hashlib.sha256(canonical_json(mix_to_dict(spec)).encode()).hexdigest()


# ---------------------------------------------------------------------------------------------------------------
# Rows in the mixed schema.


def mixed_sample_id(source: str, original_id: str, turn: int = 0) -> str:
    return hashlib.sha256(f"{source}/{original_id}/{turn}".encode()).hexdigest()[:20]


def qa_target(think: bool, cot: str, answer: str) -> str:
    """A QA row's target: `<think_on><think>REASONING</think>ANSWER` or `<think_off>ANSWER`."""
    return (f"{THINK_ON}<think>{cot}</think>" if think else THINK_OFF) + answer


def qa_row(sample: QASample, source: str) -> dict[str, Any]:
    return {
        "sample_id": mixed_sample_id(source, sample.original_id, sample.turn),
        "kind": VIDEOQA,
        "source": source,
        "source_format": sample.source_format,
        "original_id": sample.original_id,
        "task": sample.question_type,
        "prompt": sample.question,
        "frames": [{"bytes": b, "path": None} for b in sample.frames],
        "frame_timestamps": list(sample.timestamps),
        "goal_image": None,
        "think": sample.think,
        "cot": sample.cot,
        "summary": "",
        "memory": "",
        "answer": sample.answer,
        "target_text": qa_target(sample.think, sample.cot, sample.answer),
        "trajectory": [],
        "stop": False,
        "info": json.dumps(sample.info | {"turn": sample.turn}, sort_keys=True, default=str),
    }


_NAV_INFO = ("episode_id", "step", "scene_id", "split", "task_split", "expert_manoeuvre", "think_triggers",
             "annotator", "cot_dropped_reason")


class NavToMixed:
    """Nav step rows (in episode and step order, as `navdata build` writes them) -> mixed rows whose frames are the
    episode's last `history` frames, and whose `goal_image` is the episode's goal photo in `goals` (episode id ->
    JPEG). Episodes never span shards, so this works per shard and per stream worker."""

    def __init__(self, source: str, history: int, goals: Mapping[str, bytes] | None = None) -> None:
        self.source, self.history, self.goals = source, history, goals or {}
        self._episode: str | None = None
        self._frames: deque[tuple[dict[str, Any], float]] = deque(maxlen=history)

    def row(self, step: dict[str, Any]) -> dict[str, Any]:
        if step["episode_id"] != self._episode:
            self._episode = step["episode_id"]
            self._frames.clear()
        image = step["image"]
        goal = self.goals.get(step["episode_id"])
        self._frames.append(({"bytes": image["bytes"], "path": None}, float(step["timestamp"])))
        return {
            "sample_id": mixed_sample_id(self.source, step["sample_id"]),
            "kind": NAV,
            "source": self.source,
            "source_format": "navdata",
            "original_id": step["sample_id"],
            "task": step["task"],
            "prompt": step["instruction"],
            "frames": [f for f, _ in self._frames],
            "frame_timestamps": [t for _, t in self._frames],
            "goal_image": None if goal is None else {"bytes": goal, "path": None},
            "think": step["think"],
            "cot": step["cot"],
            "summary": step["summary"],
            "memory": step["memory"],
            "answer": "",
            "target_text": step["target_text"],
            "trajectory": step["trajectory"],
            "stop": step["stop"],
            "info": json.dumps({k: step.get(k) for k in _NAV_INFO}, sort_keys=True),
        }

    def batch(self, columns: dict[str, list[Any]]) -> dict[str, list[Any]]:
        """`datasets` batched-map form: columns in, columns out."""
        names = list(columns)
        rows = [self.row(dict(zip(names, values, strict=True))) for values in zip(*columns.values(), strict=True)]
        return {name: [r[name] for r in rows] for name in MIXED_FEATURES}


# ---------------------------------------------------------------------------------------------------------------
# Sources.


def _split_files(root: Path, split: str) -> list[Path]:
    return sorted((root / DATA_DIR).glob(f"{split}-*.parquet"))


def _read_manifest(root: Path, where: str) -> dict[str, Any]:
    try:
        return json.loads((root / MANIFEST).read_text())
    except FileNotFoundError:
        raise MixError(f"{where}: {root} has no {MANIFEST} (not a finished navdata build or mix)") from None
    except json.JSONDecodeError:
        raise MixError(f"{where}: {root / MANIFEST} is not valid JSON") from None


@dataclass
class Prepared:
    """A source ready to be drawn from: its rows in order, how many, and what the manifest says about it."""

    spec: SourceSpec
    files: list[Path]  # parquet files holding its rows, in order
    rows: int
    record: dict[str, Any]  # the manifest entry
    nav: bool  # rows are nav steps (converted on the fly) rather than mixed rows
    goals: dict[str, bytes] = field(default_factory=dict)  # nav: imagenav episode id -> goal photo JPEG

    def batches(self, history: int, batch_rows: int) -> Iterator[list[dict[str, Any]]]:
        """Rows in the mixed schema, in source order."""
        convert = NavToMixed(self.spec.name, history, self.goals) if self.nav else None
        for path in self.files:
            for batch in pq.ParquetFile(path).iter_batches(batch_size=batch_rows):
                rows = batch.to_pylist()
                yield [convert.row(r) for r in rows] if convert else rows


def _prepare_nav(spec: SourceSpec, where: str) -> Prepared:
    from navdata.manifest import VerifyError, verify

    root = Path(spec.path).resolve()
    manifest = _read_manifest(root, where)
    if manifest.get("format") != BUILD_FORMAT:
        raise MixError(f"{where}.path: {root} is not a navdata build (format {manifest.get('format')!r})")
    try:
        verify(root)
    except VerifyError as error:
        raise MixError(f"{where}.path: {root} fails verification: {error}") from None
    files = _split_files(root, spec.split)
    if not files:
        raise MixError(f"{where}.split: {root} has no {spec.split} split")
    rows = sum(pq.ParquetFile(f).metadata.num_rows for f in files)
    record = {"path": str(root), "content_hash": manifest["content_hash"], "recipe_hash": manifest["recipe_hash"],
              "rows_in": rows, "rows_available": rows, "dropped": {}}
    episodes = sorted((root / EPISODES_DIR).glob(f"{spec.split}-*.parquet"))
    goals = {} if not episodes else {
        r["episode_id"]: r["goal_image"]["bytes"]
        for r in pq.read_table(episodes, columns=["episode_id", "goal_image"]).to_pylist() if r["goal_image"]}
    return Prepared(spec, files, rows, record, nav=True, goals=goals)


def _prepare_dataset(spec: SourceSpec, where: str) -> Prepared:
    root = Path(spec.path).resolve()
    manifest = _read_manifest(root, where)
    if manifest.get("format") != MIX_FORMAT:
        raise MixError(f"{where}.path: {root} is not a dataset in the mixed schema (format "
                       f"{manifest.get('format')!r})")
    files = _split_files(root, spec.split)
    if not files:
        raise MixError(f"{where}.split: {root} has no {spec.split} split")
    for path in files:
        if pq.read_schema(path).remove_metadata() != MIXED_SCHEMA.remove_metadata():
            raise MixError(f"{where}.path: {path} does not have the mixed schema")
    rows = sum(pq.ParquetFile(f).metadata.num_rows for f in files)
    record = {"path": str(root), "content_hash": manifest["content_hash"], "rows_in": rows, "rows_available": rows,
              "dropped": {}}
    return Prepared(spec, files, rows, record, nav=False)


def _prepare_videoqa(spec: SourceSpec, mix: MixSpec, where: str, work: Path,
                     ledger: list[dict[str, Any]]) -> Prepared:
    """Convert the source once into a staging file in the mixed schema; drops go to the ledger."""
    media_root = Path(spec.media_root).resolve()
    if not media_root.is_dir():
        raise MixError(f"{where}.media_root: {media_root} is not a directory")
    annotations = [Path(a).resolve() for a in spec.annotations]
    for i, path in enumerate(annotations):
        if not path.is_file():
            raise MixError(f"{where}.annotations[{i}]: {path} not found")
    adapter = QA_ADAPTERS[spec.format](annotations, media_root, mix.video, mix.shards.jpeg_quality,
                                       spec.frame_rate)
    staging = work / f"{spec.name}.parquet"
    rows_in = samples = 0
    dropped: Counter[str] = Counter()
    try:
        claim_path(staging)
        with pq.ParquetWriter(staging, MIXED_SCHEMA, compression="zstd") as writer:
            buffer: list[dict[str, Any]] = []
            for record in adapter.records():
                if isinstance(record, QADrop):
                    rows_in += 1
                    dropped[record.reason] += 1
                    ledger.append({"source": spec.name, "format": record.source_format,
                                   "original_id": record.original_id, "reason": record.reason,
                                   "detail": record.detail})
                    continue
                rows_in += record.turn == 0
                buffer.append(qa_row(record, spec.name))
                samples += 1
                if len(buffer) >= mix.shards.row_group_rows:
                    writer.write_table(pa.Table.from_pylist(buffer, schema=MIXED_SCHEMA))
                    buffer.clear()
            if buffer:
                writer.write_table(pa.Table.from_pylist(buffer, schema=MIXED_SCHEMA))
    except AnnotationFileError as error:
        raise MixError(f"{where}.annotations: {error}") from None
    record = {"format": spec.format, "media_root": str(media_root),
              "annotations": [{"path": str(p), "sha256": sha256_file(p)} for p in annotations],
              "media_files": len(adapter.media_used), "content_hash": media_hash(adapter), "rows_in": rows_in,
              "rows_kept": rows_in - sum(dropped.values()), "rows_available": samples,
              "dropped": dict(sorted(dropped.items()))}
    return Prepared(spec, [staging], samples, record, nav=False)


# ---------------------------------------------------------------------------------------------------------------
# Counts and order.


def mix_counts(available: Sequence[int], ratios: Sequence[float | None], caps: Sequence[int | None],
               total: int | None) -> list[int]:
    """Rows drawn per source. With ratios: the largest mixture (at most `total`) in which every source's share
    fits within min(available, cap); without: min(available, cap) each, scaled down to `total` if needed."""
    limits = [a if c is None else min(a, c) for a, c in zip(available, caps, strict=True)]
    if ratios[0] is None:
        counts = list(limits)
        if total is not None and sum(counts) > total:
            counts = largest_remainder(total, counts)
        return counts
    weights = [r / sum(ratios) for r in ratios]
    size = min(math.floor(limit / w + 1e-9) for limit, w in zip(limits, weights, strict=True))
    size = min(size, total) if total is not None else size
    # size * w <= limit for every source, and rounding up a share never passes the integer limit above it
    return largest_remainder(size, weights)


def _positions(counts: Sequence[int], seed: int) -> list[np.ndarray]:
    """For each source, the output positions of its drawn rows: a seeded permutation of 0..sum(counts)-1."""
    order = np.random.default_rng(derive_seed(seed, "order")).permutation(sum(counts))
    bounds = np.cumsum([0, *counts])
    return [order[bounds[i] : bounds[i + 1]] for i in range(len(counts))]


def _drawn(available: int, count: int, seed: int, name: str) -> np.ndarray:
    rng = np.random.default_rng(derive_seed(seed, "draw", name))
    return np.sort(rng.choice(available, size=count, replace=False)) if count < available else np.arange(count)


# ---------------------------------------------------------------------------------------------------------------
# The command.


@dataclass
class MixOutcome:
    manifest: dict[str, Any]


def _prepare_out(out: Path, overwrite: bool) -> OwnedOutput:
    """Claim `out` (lock held); an earlier output in it is replaced only with `overwrite`, and only what navdata
    wrote there."""
    try:
        owned = claim_replaceable(out, "mix", (DATA_DIR, "ledger", MANIFEST, "README.md"),
                                  subfolders=(DATA_DIR, "ledger", _WORK), overwrite=overwrite)
    except OutputRefused as error:
        raise MixError(str(error)) from None
    remove_written(out, under=_WORK)  # staging a killed mix left
    return owned


def mix(spec: MixSpec, out: Path, *, overwrite: bool = False) -> MixOutcome:
    """Write the mixture of `spec` into `out` (shards, ledger, card, manifest last)."""
    out = Path(out).resolve()
    owned = _prepare_out(out, overwrite)
    done = False
    try:
        outcome = _mix(spec, out, out / _WORK)
        done = True
        return outcome
    finally:
        remove_written(out, under=_WORK)  # staging only; a failed mix leaves no manifest
        if not done and owned.fresh:
            owned.discard()
        owned.release()


def _mix(spec: MixSpec, out: Path, work: Path) -> MixOutcome:
    ledger: list[dict[str, Any]] = []
    prepared = []
    for i, source in enumerate(spec.sources):
        where = f"sources[{i}]"
        if source.kind == NAV:
            prepared.append(_prepare_nav(source, where))
        elif source.kind == DATASET:
            prepared.append(_prepare_dataset(source, where))
        else:
            prepared.append(_prepare_videoqa(source, spec, where, work, ledger))
    counts = mix_counts([p.rows for p in prepared], [s.ratio for s in spec.sources],
                        [s.cap for s in spec.sources], spec.total)
    total = sum(counts)
    if total == 0:
        empty = [p.spec.name for p in prepared if p.rows == 0]
        raise MixError(f"the mixture is empty (no rows from: {', '.join(empty) or 'any source'})")
    files = _write_shards(spec, prepared, counts, out, work)
    entries = [file_entry(out, p) | {"split": spec.split} for p in files]
    ledger_path = out / MIX_LEDGER
    write_text_atomic(ledger_path, "".join(json.dumps(d, sort_keys=True) + "\n" for d in ledger))
    sources = []
    for p, count in zip(prepared, counts, strict=True):
        requested = None if p.spec.ratio is None else p.spec.ratio / sum(s.ratio for s in spec.sources)
        sources.append({"name": p.spec.name, "kind": p.spec.kind, **p.record, "cap": p.spec.cap,
                        "rows_drawn": count, "ratio_requested": None if requested is None else round(requested, 6),
                        "ratio_achieved": round(count / total, 6)})
    kinds = Counter(pq.read_table(out / DATA_DIR, columns=["kind"]).column("kind").to_pylist())
    manifest = {
        "format": MIX_FORMAT,
        "name": spec.name,
        "mix": mix_to_dict(spec),
        "mix_hash": mix_hash(spec),
        "sources": sources,
        "dataset": {"rows": total, "split": spec.split, "rows_by_source": {p.spec.name: c for p, c in
                                                                            zip(prepared, counts, strict=True)},
                    "rows_by_kind": dict(sorted(kinds.items())), "drops": _drop_totals(ledger)},
        "files": {"data": entries, "ledger": [file_entry(out, ledger_path) | {"lines": len(ledger)}]},
        "content_hash": content_hash(entries),
    }
    write_text_atomic(out / "README.md", mixed_card(spec, manifest))
    write_json_atomic(out / MANIFEST, manifest)
    return MixOutcome(manifest)


def _drop_totals(ledger: Iterable[dict[str, Any]]) -> dict[str, int]:
    return dict(sorted(Counter(f"{d['source']}:{d['reason']}" for d in ledger).items()))


def _write_shards(spec: MixSpec, prepared: list[Prepared], counts: list[int], out: Path, work: Path) -> list[Path]:
    total = sum(counts)
    per_shard = spec.shards.max_rows
    shard_count = math.ceil(total / per_shard)
    staging = [work / f"shard-{k:05d}.parquet" for k in range(shard_count)]
    for path in staging:
        claim_path(path)
    writers = [pq.ParquetWriter(p, _STAGING_SCHEMA, compression="zstd") for p in staging]
    try:
        for p, count, positions in zip(prepared, counts, _positions(counts, spec.seed), strict=True):
            if count == 0:
                continue
            drawn = _drawn(p.rows, count, spec.seed, p.spec.name)
            position_of = dict(zip(drawn.tolist(), positions.tolist(), strict=True))
            index, last = 0, int(drawn[-1])
            for rows in p.batches(spec.nav_history_frames, spec.shards.row_group_rows):
                by_shard: dict[int, list[dict[str, Any]]] = {}
                for row in rows:
                    position = position_of.get(index)
                    index += 1
                    if position is not None:
                        by_shard.setdefault(position // per_shard, []).append(row | {_POSITION: position})
                for k, chosen in by_shard.items():
                    writers[k].write_table(pa.Table.from_pylist(chosen, schema=_STAGING_SCHEMA))
                if index > last:
                    break
    finally:
        for writer in writers:
            writer.close()
    paths = []
    for k, path in enumerate(staging):
        table = pq.read_table(path).sort_by(_POSITION).drop_columns([_POSITION])
        final = out / DATA_DIR / shard_name(spec.split, k, shard_count)
        write_table(table.cast(MIXED_SCHEMA), final, spec.shards.row_group_rows)
        path.unlink()
        paths.append(final)
    return paths


def mixed_card(spec: MixSpec, manifest: dict[str, Any]) -> str:
    front = {
        "configs": [{"config_name": "default", "default": True,
                     "data_files": [{"split": spec.split, "path": f"{DATA_DIR}/{spec.split}-*"}]}],
        "dataset_info": [{"config_name": "default", "features": MIXED_FEATURES._to_yaml_list()}],
    }
    lines = [f"| {s['name']} | {s['kind']} | {s['rows_drawn']} | {s['ratio_achieved']:.3f} | "
             f"{s['content_hash'][:16]} |" for s in manifest["sources"]]
    body = "\n".join([
        f"# {spec.name}",
        "",
        "Navigation steps mixed with open-world video QA by `navdata mix` (one schema: `kind` nav | videoqa,",
        "`prompt`, `frames`, `target_text`, nav-only `trajectory`, and `goal_image` on imagenav steps).",
        "`manifest.json` holds the mix spec, every",
        "source's content hash and the ratios achieved; `ledger/drops.jsonl` lists every QA row dropped and why.",
        "",
        "| source | kind | rows | share | content hash |",
        "| --- | --- | --- | --- | --- |",
        *lines,
    ])
    return "---\n" + yaml.safe_dump(front, sort_keys=False) + "---\n\n" + body + "\n"


# ---------------------------------------------------------------------------------------------------------------
# Verifying a written mixture


_MIX_DEEP_COLUMNS = ["sample_id", "kind", "task", "think", "cot", "summary", "answer", "target_text", "trajectory",
                     "frames", "frame_timestamps", "goal_image"]


def _mixed_row_problem(row: dict[str, Any]) -> str | None:
    if len(row["frames"]) != len(row["frame_timestamps"]) or not row["frames"]:
        return "frames and frame_timestamps differ in length, or there are no frames"
    if row["goal_image"] is not None and not (row["kind"] == NAV and row["task"] == "imagenav"):
        return "a goal photo on a row that is not an imagenav step"
    if row["kind"] == NAV:
        return nav_row_problem(row | {"cot_dropped_reason": ""}, None)
    if row["kind"] != VIDEOQA:
        return f"unknown kind {row['kind']!r}"
    if not (row["answer"] or "").strip():
        return "a QA row without an answer"
    if row["trajectory"]:
        return "a QA row with a trajectory"
    expected = qa_target(row["think"], row["cot"], row["answer"])
    if row["think"] and not (row["cot"] or "").strip():
        return "a QA think row with empty reasoning"
    return None if row["target_text"] == expected else "target_text is not built from its reasoning and answer"


def verify_mix(out: Path, deep: bool = False) -> dict[str, Any]:
    """Recompute a `navdata mix` output's files, hashes and counts (and with `deep`, every row's invariants);
    raise VerifyError naming the first mismatch."""
    out = Path(out)
    try:
        manifest = json.loads((out / MANIFEST).read_text())
    except (FileNotFoundError, json.JSONDecodeError) as error:
        raise VerifyError(f"{out / MANIFEST}: not a finished mix ({type(error).__name__})") from None
    if manifest.get("format") != MIX_FORMAT:
        raise VerifyError(f"format: expected {MIX_FORMAT!r}")
    files = manifest["files"]
    listed = {e["path"] for e in files["data"]}
    for extra in sorted({p.relative_to(out).as_posix() for p in (out / DATA_DIR).glob("*")} - listed):
        raise VerifyError(f"{extra}: file not listed in the manifest")
    for entry in files["data"] + files["ledger"]:
        path = out / entry["path"]
        if not path.is_file():
            raise VerifyError(f"{entry['path']}: missing")
        for key, value in file_entry(out, path).items():
            if entry.get(key) != value:
                raise VerifyError(f"{entry['path']} {key}: manifest says {entry.get(key)!r}, file gives {value!r}")
    if manifest["content_hash"] != content_hash(files["data"]):
        raise VerifyError("content_hash: does not match the shards")
    kinds: Counter[str] = Counter()
    for entry in files["data"]:
        kinds.update(pq.read_table(out / entry["path"], columns=["kind"]).column("kind").to_pylist())
    dataset = manifest["dataset"]
    if dict(sorted(kinds.items())) != dataset["rows_by_kind"] or sum(kinds.values()) != dataset["rows"]:
        raise VerifyError(f"dataset.rows_by_kind: manifest says {dataset['rows_by_kind']}, files give {dict(kinds)}")
    drops = _drop_totals(json.loads(line) for line in (out / MIX_LEDGER).read_text().splitlines())
    if drops != dataset["drops"]:
        raise VerifyError(f"dataset.drops: manifest says {dataset['drops']}, the ledger gives {drops}")
    if deep:
        seen: set[str] = set()
        for entry in files["data"]:
            for row in iter_rows(out / entry["path"], _MIX_DEEP_COLUMNS):
                problem = _mixed_row_problem(row)
                if row["sample_id"] in seen:
                    problem = "sample_id appears twice"
                seen.add(row["sample_id"])
                if problem:
                    raise VerifyError(f"{entry['path']}: sample {row['sample_id']}: {problem}")
    return manifest


# ---------------------------------------------------------------------------------------------------------------
# Streaming: the trainer's view of a mixture that is never written.


def _streamed_goals(path: Path, split: str) -> dict[str, bytes]:
    """A build's imagenav goal photos (episode id -> JPEG), read from its `episodes` config."""
    import datasets

    if not (path / EPISODES_DIR).is_dir():
        return {}
    episodes = datasets.load_dataset(str(path), "episodes", split=split, streaming=True)
    episodes = episodes.select_columns(["episode_id", "goal_image"]).cast_column("goal_image", Image(decode=False))
    return {e["episode_id"]: e["goal_image"]["bytes"] for e in episodes if e["goal_image"] is not None}


def _load_streaming(path: Path, split: str, history: int):
    import datasets

    manifest = _read_manifest(path, str(path))
    stream = datasets.load_dataset(str(path), split=split, streaming=True)
    if manifest.get("format") == BUILD_FORMAT:
        # raw JPEG bytes in, so frames are not decoded and re-encoded; the cast afterwards makes them decode again
        stream = stream.cast_column("image", Image(decode=False))
        convert = NavToMixed(manifest["name"], history, _streamed_goals(path, split))
        return stream.map(convert.batch, batched=True, remove_columns=list(stream.column_names)).cast(MIXED_FEATURES)
    if manifest.get("format") == MIX_FORMAT:
        return stream
    raise MixError(f"{path}: not a navdata build or mix (format {manifest.get('format')!r})")


def stream_mixture(dirs: Sequence[str | Path], probabilities: Sequence[float] | None = None, seed: int = 0, *,
                   split: str = "train", nav_history_frames: int = 4,
                   stopping_strategy: str = "all_exhausted"):
    """An `IterableDataset` interleaving the datasets in `dirs` (navdata builds, mapped to the mixed schema on the
    fly with their recipe name as `source`, and mixed-schema datasets such as `navdata mix` outputs) with
    `probabilities` (default: equal), nothing materialised. "all_exhausted" restarts a finished source until every
    source has been seen whole, so the probabilities hold; "first_exhausted" stops with the first."""
    import datasets

    if probabilities is not None:
        if len(probabilities) != len(dirs) or any(p < 0 for p in probabilities) or not sum(probabilities) > 0:
            raise ValueError("probabilities: one non-negative weight per dataset, not all zero")
        probabilities = [p / sum(probabilities) for p in probabilities]
    streams = [_load_streaming(Path(d), split, nav_history_frames) for d in dirs]
    return datasets.interleave_datasets(streams, probabilities=probabilities, seed=seed,
                                        stopping_strategy=stopping_strategy)
