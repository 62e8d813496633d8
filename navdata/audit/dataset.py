"""Annotation-quality figures for a build, recomputed from its step shards, episode files and drop ledger.

The step rows are never all in memory: `Rows` reads them one Parquet row group at a time (text and labels only, no
images), and every figure is a pass over them with fixed-size accumulators (`navdata.audit.sketches`: exact while
a build is small, a sketch with a stated error past that), so a 2.9M-step build audits in the memory of a small
one. Episodes are found through a sorted index of 16 bytes an episode, the drop ledger is read in blocks, and the
sampled steps are seeded reservoirs, not a list of every annotation.

Nothing is copied from manifest.json except what only it knows (the recipe, the annotator identity): counts,
ratios, drops, agreement and grounding are recomputed from the files, so the audit is an independent check of
what the build says about itself. Model text is untrusted; this module only measures it.
"""

from __future__ import annotations

import bisect
import json
import math
import re
import zlib
from collections import Counter
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from annotators.parse import parse_response
from annotators.records import named_categories
from navdata.audit.sketches import (
    HLL_ERROR,
    DistinctSample,
    Distribution,
    HeavyHitters,
    HyperLogLog,
    Reservoir,
    hash64,
    ngram_hashes,
    token_hashes,
)
from navdata.audit.text import teaching_figures
from navdata.manifest import LEDGER, MANIFEST
from navdata.recipe import ScenesSpec
from navdata.shards import DATA_DIR, EPISODES_DIR, SPLITS

STEP_COLUMNS = ["sample_id", "episode_id", "step", "task", "task_split", "split", "scene_id", "instruction", "pose",
                "trajectory", "stop", "expert_manoeuvre", "think", "think_triggers", "cot", "summary", "memory",
                "annotator", "cot_dropped_reason"]
VISIBLE_COLUMN = "visible"
EPISODE_COLUMNS = ["episode_id", "task", "task_split", "split", "scene_id", "scene_seed", "goal_kind",
                   "goal_category", "goal_description", "num_steps", "camera"]
NGRAM_ORDERS = (1, 2, 3)
_WORD = re.compile(r"[a-z0-9]+(?:'[a-z]+)?")


class AuditError(ValueError):
    """A directory, file or option the audit cannot use (one line for the user)."""


def _read_group(shard: Path, group: int, columns: list[str]) -> pa.Table:
    """One row group's columns, on this thread: a row group is small, and reader threads each keep an allocator
    arena whose high-water mark would show in the peak."""
    try:
        return pq.ParquetFile(shard).read_row_group(group, columns=columns, use_threads=False)
    except (pa.ArrowInvalid, OSError) as error:
        raise AuditError(f"{shard}: cannot read Parquet ({str(error).splitlines()[0]})") from None


class Rows(Sequence[dict[str, Any]]):
    """A build's step rows without images, in shard order, read one row group at a time: random access keeps the
    last group read, iteration streams the groups in order, so memory is bounded by a row group however large the
    build. Each row also has "_shard" (Path) and "_row" (its index in that shard)."""

    def __init__(self, shards: Sequence[Path], columns: list[str]) -> None:
        self.columns = columns
        self._groups: list[tuple[Path, int, int]] = []  # (shard, row group, index in the shard of its first row)
        self._starts: list[int] = []  # the global index of each group's first row
        total = 0
        for shard in shards:
            meta = pq.ParquetFile(shard).metadata
            first = 0
            for group in range(meta.num_row_groups):
                self._groups.append((shard, group, first))
                self._starts.append(total)
                rows = meta.row_group(group).num_rows
                first += rows
                total += rows
        self._len = total
        self._cache: tuple[int, list[dict[str, Any]]] | None = None
        self._cell: tuple[int, str, pa.Array] | None = None  # the last row group's column read by `cell`

    def __len__(self) -> int:
        return self._len

    def _group(self, k: int, columns: list[str] | None = None) -> list[dict[str, Any]]:
        if columns is None and self._cache is not None and self._cache[0] == k:
            return self._cache[1]
        shard, group, first = self._groups[k]
        rows = _read_group(shard, group, columns or self.columns).to_pylist()
        for j, row in enumerate(rows):
            row["_shard"], row["_row"] = shard, first + j
        if columns is None:
            self._cache = (k, rows)
        return rows

    def __getitem__(self, index: int) -> dict[str, Any]:  # type: ignore[override]  # no slices: rows stream
        if index < 0:
            index += self._len
        if not 0 <= index < self._len:
            raise IndexError(index)
        k = bisect.bisect_right(self._starts, index) - 1
        return self._group(k)[index - self._starts[k]]

    def __iter__(self) -> Iterator[dict[str, Any]]:
        return self.stream()

    def cell(self, index: int, column: str) -> Any:
        """Row `index`'s value in a column the rows leave out (the frame), reading only its row group."""
        k = bisect.bisect_right(self._starts, index) - 1
        if self._cell is None or self._cell[:2] != (k, column):
            shard, group, _ = self._groups[k]
            self._cell = (k, column, _read_group(shard, group, [column]).column(column))
        return self._cell[2][index - self._starts[k]].as_py()

    def stream(self, columns: list[str] | None = None) -> Iterator[dict[str, Any]]:
        """Every row in order, one row group in memory at a time; `columns` reads only those (faster passes)."""
        for k in range(len(self._groups)):
            yield from self._group(k, columns)


class Episodes:
    """A build's episode rows by id, without holding them: a sorted index of the ids' 64-bit hashes (16 bytes an
    episode) and the last row group read, so lookups in row order (episodes are stored in the order of their
    steps) read each group once."""

    def __init__(self, shards: Sequence[Path]) -> None:
        self._shards = list(shards)
        keys, where = [], []
        self._starts: list[list[int]] = []  # per shard: the index of each row group's first row
        for k, shard in enumerate(self._shards):
            _require(shard, EPISODE_COLUMNS)
            parquet = pq.ParquetFile(shard)
            sizes = [parquet.metadata.row_group(g).num_rows for g in range(parquet.metadata.num_row_groups)]
            self._starts.append(np.cumsum([0, *sizes]).tolist()[:-1])
            for group in range(len(sizes)):  # one row group's ids at a time
                ids = _read_group(shard, group, ["episode_id"]).column("episode_id").to_pylist()
                keys.append(np.fromiter((hash64(i) for i in ids), dtype=np.uint64, count=len(ids)))
            where.append((np.uint64(k) << np.uint64(32)) | np.arange(sum(sizes), dtype=np.uint64))
        none = np.empty(0, dtype=np.uint64)
        all_keys = np.concatenate([none, *keys])
        order = np.argsort(all_keys, kind="stable")
        self._keys, self._where = all_keys[order], np.concatenate([none, *where])[order]
        self._group: tuple[int, int, list[dict[str, Any]]] | None = None
        self._last: dict[str, Any] | None = None

    def __len__(self) -> int:
        return len(self._keys)

    def get(self, episode_id: str) -> dict[str, Any] | None:
        """The episode's row (EPISODE_COLUMNS, and "_shard" and "_row"), or None when there is none."""
        if self._last is not None and self._last["episode_id"] == episode_id:
            return self._last
        h = np.uint64(hash64(episode_id))
        at = int(np.searchsorted(self._keys, h))
        while at < len(self._keys) and self._keys[at] == h:  # a 64-bit collision is checked, not assumed away
            where = int(self._where[at])
            row = self._row(where >> 32, where & 0xFFFFFFFF)
            if row["episode_id"] == episode_id:
                self._last = row
                return row
            at += 1
        return None

    def __getitem__(self, episode_id: str) -> dict[str, Any]:
        row = self.get(episode_id)
        if row is None:
            raise KeyError(episode_id)
        return row

    def __contains__(self, episode_id: object) -> bool:
        return isinstance(episode_id, str) and self.get(episode_id) is not None

    def _locate(self, k: int, index: int) -> tuple[int, int]:
        """(row group, index within it) of shard k's row `index`."""
        group = bisect.bisect_right(self._starts[k], index) - 1
        return group, index - self._starts[k][group]

    def _row(self, k: int, index: int) -> dict[str, Any]:
        group, offset = self._locate(k, index)
        if self._group is None or self._group[:2] != (k, group):
            rows = _read_group(self._shards[k], group, EPISODE_COLUMNS).to_pylist()
            for j, row in enumerate(rows):
                row["_shard"], row["_row"] = self._shards[k], self._starts[k][group] + j
            self._group = (k, group, rows)
        return self._group[2][offset]

    def cell(self, episode_id: str, column: str) -> Any:
        """The episode's value in a column the index leaves out (the goal photo), reading only its row group."""
        row = self[episode_id]
        group, offset = self._locate(self._shards.index(row["_shard"]), row["_row"])
        return _read_group(row["_shard"], group, [column]).column(column)[offset].as_py()

    def stream(self, columns: list[str]) -> Iterator[dict[str, Any]]:
        """Every episode row in file order, `columns` only, one row group at a time."""
        for shard, starts in zip(self._shards, self._starts, strict=True):
            for group in range(len(starts)):
                yield from _read_group(shard, group, columns).to_pylist()


LEDGER_BLOCK = 20_000  # drop entries held at once; a larger ledger is joined to the rows in several passes


@dataclass
class Dataset:
    """A build read for auditing: step rows without images (streamed, in shard order), episodes (looked up by
    id), the drop ledger (read in blocks), manifest."""

    root: Path
    manifest: dict[str, Any]
    scenes: ScenesSpec  # how the apartments were generated, to rebuild them for maps
    rows: Rows
    episodes: Episodes
    ledger_entries: int
    has_visible: bool  # shards carry the per-step visible categories (builds before it cannot be grounded)

    @property
    def name(self) -> str:
        return str(self.manifest.get("name", self.root.name))

    @property
    def filters(self) -> list[str]:
        return [str(f["name"]) for f in self.manifest.get("filters", [])]

    @property
    def target_ratio(self) -> float | None:
        return self.manifest["recipe"].get("think", {}).get("target_ratio")

    @property
    def annotator(self) -> str:
        a = self.manifest.get("annotator", {})
        return f"{a.get('name', '?')}@{a.get('version', '?')}:{a.get('model', '?')}"

    def drop_blocks(self) -> Iterator[dict[str, list[dict[str, Any]]]]:
        """The ledger's entries by sample id, in blocks of about LEDGER_BLOCK entries (all of one sample's in the
        same block, by a hash of its id), read again on every call; one empty block for an empty ledger."""
        blocks = max(1, math.ceil(self.ledger_entries / LEDGER_BLOCK))
        for block in range(blocks):
            pending: dict[str, list[dict[str, Any]]] = {}
            with (self.root / LEDGER).open() as f:
                for line in f:
                    entry = json.loads(line)
                    sample = str(entry["sample_id"])
                    if zlib.crc32(sample.encode()) % blocks == block:
                        pending.setdefault(sample, []).append(entry)
            yield pending

    def image_bytes(self, index: int) -> bytes:
        """JPEG bytes of row `index`'s frame, reading only its row group's image column."""
        return self.rows.cell(index, "image")["bytes"]

    def with_text(self, view: AnnotationView) -> AnnotationView:
        """A view with its reasoning and summary (the audit keeps kept views without them)."""
        if not view.kept or view.think:
            return view
        row = self.rows[view.index]
        return replace(view, think=row["cot"], summary=row["summary"])

    def goal_image(self, episode_id: str) -> bytes | None:
        """JPEG bytes of an image-goal episode's goal photo (stored once per episode), else None."""
        image = self.episodes.cell(episode_id, "goal_image")
        return None if image is None else image["bytes"]

    def history(self, index: int, frames: int) -> list[int]:
        """Row indices of the last `frames` steps of the row's episode up to and including it, oldest first."""
        episode = self.rows[index]["episode_id"]
        start = index
        while start > 0 and index - start + 1 < frames and self.rows[start - 1]["episode_id"] == episode:
            start -= 1
        return list(range(start, index + 1))

    def episode_rows(self, index: int) -> list[int]:
        episode = self.rows[index]["episode_id"]
        lo = hi = index
        while lo > 0 and self.rows[lo - 1]["episode_id"] == episode:
            lo -= 1
        while hi + 1 < len(self.rows) and self.rows[hi + 1]["episode_id"] == episode:
            hi += 1
        return list(range(lo, hi + 1))


def _columns(path: Path) -> set[str]:
    try:
        return set(pq.read_schema(path).names)
    except (pa.ArrowInvalid, OSError) as error:
        raise AuditError(f"{path}: cannot read Parquet ({str(error).splitlines()[0]})") from None


def _require(path: Path, columns: list[str]) -> None:
    """AuditError unless the shard has every one of `columns`."""
    present = _columns(path)
    missing = [c for c in columns if c not in present]
    if missing:
        raise AuditError(f"{path}: not a navdata shard (no column {missing[0]!r})")


def read_build(path: str | Path) -> Dataset:
    """Read a `navdata build` output directory; AuditError (one line) when it is not one."""
    root = Path(path)
    if not root.exists():
        raise AuditError(f"{root}: no such directory")
    if not root.is_dir():
        raise AuditError(f"{root}: not a directory")
    try:
        manifest = json.loads((root / MANIFEST).read_text())
    except FileNotFoundError:
        raise AuditError(f"{root}: not a navdata build (no {MANIFEST}; build one with `navdata build`)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise AuditError(f"{root / MANIFEST}: not valid JSON ({error})") from None
    if not isinstance(manifest, dict) or not isinstance(manifest.get("recipe"), dict):
        raise AuditError(f"{root / MANIFEST}: not a navdata build manifest (no recipe)")
    try:  # read as data: a build whose annotator plug-in is not installed here can still be audited
        scenes = ScenesSpec(**manifest["recipe"]["scenes"])
    except (KeyError, TypeError, ValueError) as error:
        raise AuditError(f"{root / MANIFEST}: recipe.scenes: not a scene description ({error})") from None
    shards = [root / DATA_DIR / f"{s}-" for s in SPLITS]
    step_files = [p for prefix in shards for p in sorted(prefix.parent.glob(prefix.name + "*.parquet"))]
    if not step_files:
        raise AuditError(f"{root}: no step shards under {DATA_DIR}/")
    has_visible = all(VISIBLE_COLUMN in _columns(p) for p in step_files)
    columns = STEP_COLUMNS + ([VISIBLE_COLUMN] if has_visible else [])
    rows = Rows(step_files, columns)
    episodes = Episodes(sorted((root / EPISODES_DIR).glob("*.parquet")))
    for shard in step_files:
        _require(shard, columns)
    last = None
    for row in rows.stream(["episode_id"]):  # one row group of one column at a time
        if row["episode_id"] != last and row["episode_id"] not in episodes:
            raise AuditError(f"{root}: episode {row['episode_id']} has steps but no row in {EPISODES_DIR}/")
        last = row["episode_id"]
    return Dataset(root, manifest, scenes, rows, episodes, _count_ledger(root / LEDGER), has_visible)


def _count_ledger(path: Path) -> int:
    """Check every line of the drop ledger (one line for the user at the first bad one) and count them."""
    if not path.exists():
        raise AuditError(f"{path}: missing (every build writes a drop ledger)")
    number = 0
    with path.open() as f:
        for number, line in enumerate(f, 1):
            try:
                entry = json.loads(line)
            except json.JSONDecodeError:
                raise AuditError(f"{path}:{number}: not a JSON line") from None
            if not isinstance(entry, dict) or not {"sample_id", "filter", "reason"} <= set(entry):
                raise AuditError(f"{path}:{number}: not a drop record (needs sample_id, filter, reason)")
    return number


# --- text measures ----------------------------------------------------------------------------------------------
def words(text: str) -> list[str]:
    """Lower-case word tokens (letters and digits, with an apostrophe suffix such as "don't")."""
    return _WORD.findall(text.lower())


def distinct_n(texts: Iterable[str], n: int) -> float:
    """Distinct-n (Li et al. 2016): distinct n-grams over all n-grams in the corpus; 0 for an empty corpus."""
    acc = _Texts()
    for text in texts:
        acc.add(text)
    return acc.diversity()[f"distinct_{n}"]


def normalise(text: str) -> str:
    """The form under which two texts count as the same: lower case, whitespace collapsed."""
    return " ".join(text.lower().split())


def repetition(texts: Iterable[str], top: int = 5) -> dict[str, Any]:
    """Share of texts whose normalised form occurs more than once (the same reasoning reused across steps)."""
    acc = _Texts()
    for text in texts:
        acc.add(text)
    return acc.repetition(top)


def _rate(part: int, whole: int) -> float | None:
    return part / whole if whole else None


def pct(value: float | None, digits: int = 1) -> str:
    return "n/a" if value is None else f"{value:.{digits}%}"


def num(value: float | None, digits: int = 0) -> str:
    return "n/a" if value is None else f"{value:,.{digits}f}"


# --- annotations: kept ones from the shards, dropped ones from the ledger -------------------------------------
@dataclass(frozen=True, slots=True)
class AnnotationView:
    """One annotation as the audit sees it, kept or dropped."""

    index: int  # the step's row
    kept: bool
    think: str
    summary: str
    decision: str | None
    filter: str = ""  # the filter that dropped it
    reason: str = ""
    detail: str = ""
    score: float | None = None  # the dropping filter's score
    raw: str = ""  # the annotator's raw response (dropped ones)
    sample_id: str = ""


ANNOTATION_COLUMNS = ["sample_id", "episode_id", "task", "think", "think_triggers", "cot", "summary",
                      "expert_manoeuvre"]


def annotated_rows(ds: Dataset, columns: Sequence[str] = ()) -> Iterator[tuple[dict[str, Any], list[AnnotationView]]]:
    """Every row (ANNOTATION_COLUMNS and `columns`) with the annotations made at it: kept (a think step, once)
    and dropped (ledger). One pass over the rows per ledger block (one for most builds), so rows come in order
    within a pass; kept views carry their text, which `Dataset.with_text` reads back once it is stripped."""
    read = list(dict.fromkeys([*ANNOTATION_COLUMNS, *columns]))
    for block, pending in enumerate(ds.drop_blocks()):
        for i, row in enumerate(ds.rows.stream(read)):
            entries = pending.pop(row["sample_id"], [])
            if len(entries) + bool(row["think"]) > 1:
                raise AuditError(f"{ds.root}: sample {row['sample_id']} is both kept and in the drop ledger")
            views = []
            if row["think"] and block == 0:
                parsed = parse_response(f"<think>{row['cot']}</think><summary>{row['summary']}</summary>")
                views.append(AnnotationView(i, True, row["cot"], row["summary"], parsed.decision,
                                            sample_id=row["sample_id"]))
            for entry in entries:
                raw = str(entry.get("response") or "")
                parsed = parse_response(raw)
                views.append(AnnotationView(i, False, parsed.think or "", parsed.summary or "", parsed.decision,
                                            str(entry["filter"]), str(entry["reason"]),
                                            str(entry.get("detail") or ""), entry.get("score"), raw,
                                            row["sample_id"]))
            yield row, views
        if pending:
            raise AuditError(f"{ds.root / LEDGER}: drop of sample {next(iter(pending))} that is in no shard")


def annotations(ds: Dataset) -> Iterator[AnnotationView]:
    """Every annotation the build made, kept views without their text (`Dataset.with_text` reads it back)."""
    for _, views in annotated_rows(ds):
        for view in views:
            yield replace(view, think="", summary="") if view.kept else view


class _Grounding:
    """Objects named that were neither visible so far in the episode nor named in the instruction, goal or
    memory (needs the shards' `visible` column)."""

    def __init__(self) -> None:
        self.annotations = self.mentions = self.bad = self.with_bad = 0
        self.categories: Counter[str] = Counter()

    def add(self, named: set[str], ungrounded: set[str]) -> None:
        self.annotations += 1
        self.mentions += len(named)
        self.bad += len(ungrounded)
        self.with_bad += bool(ungrounded)
        self.categories.update(ungrounded)

    def figures(self) -> dict[str, Any]:
        return {"annotations": self.annotations, "objects_named": self.mentions, "ungrounded": self.bad,
                "object_rate": _rate(self.bad, self.mentions), "annotations_with_ungrounded": self.with_bad,
                "annotation_rate": _rate(self.with_bad, self.annotations),
                "categories": dict(self.categories.most_common())}


class _Agreement:
    """The reasoning's decision against the expert's next manoeuvre."""

    def __init__(self) -> None:
        self.annotations = self.agree = self.missing = 0

    def add(self, view: AnnotationView, expert: str) -> None:
        self.annotations += 1
        self.agree += view.decision == expert
        self.missing += view.decision is None

    def figures(self) -> dict[str, Any]:
        return {"annotations": self.annotations, "agree": self.agree, "decision_missing": self.missing,
                "rate": _rate(self.agree, self.annotations)}


SAMPLE_POOL = 64  # kept annotations held per (task, first trigger) for the report's samples


def stratum(row: dict[str, Any]) -> tuple[str, str]:
    """The (task, first trigger) a sampled step is drawn within."""
    return row["task"], (row["think_triggers"] or ["-"])[0]


def _annotation_figures(ds: Dataset) -> tuple[dict[str, Any], dict[tuple[str, str], Reservoir],
                                               list[AnnotationView]]:
    """Drops, agreement and grounding from one pass per ledger block, with a seeded reservoir of kept views per
    stratum and the first dropped view per (filter, reason)."""
    agreement = {"all": _Agreement(), "kept": _Agreement()}
    grounding = {"all": _Grounding(), "kept": _Grounding()}
    drops: Counter[tuple[str, str]] = Counter()
    pools: dict[tuple[str, str], Reservoir] = {}
    examples: dict[tuple[str, str], AnnotationView] = {}
    selected = 0
    seen: set[str] = set()
    episode = None
    extra = ["instruction", "memory", VISIBLE_COLUMN] if ds.has_visible else []
    for row, views in annotated_rows(ds, extra):
        if ds.has_visible:
            if row["episode_id"] != episode:
                seen, episode = set(), row["episode_id"]
            seen.update(row[VISIBLE_COLUMN] or ())
        for view in views:
            selected += 1
            which = ("all", "kept") if view.kept else ("all",)
            for name in which:
                agreement[name].add(view, row["expert_manoeuvre"])
            if view.kept:
                pools.setdefault(stratum(row), Reservoir(SAMPLE_POOL)).add(
                    view.sample_id, replace(view, think="", summary=""))
            else:
                drops[view.filter, view.reason] += 1
                examples.setdefault((view.filter, view.reason), view)
            if ds.has_visible:
                goal = ds.episodes[row["episode_id"]]
                told = named_categories(" ".join((row["instruction"], goal["goal_description"] or "",
                                                  goal["goal_category"] or "", row["memory"])))
                named = named_categories(f"{view.think} {view.summary}")
                for name in which:
                    grounding[name].add(named, named - seen - told)
    dropped = sum(drops.values())
    by_filter: Counter[str] = Counter()
    for (f, _), n in drops.items():
        by_filter[f] += n
    figures = {
        "drops": {"annotations": selected, "dropped": dropped, "rate": _rate(dropped, selected),
                  "by_filter": dict(by_filter.most_common()),
                  "by_reason": [{"filter": f, "reason": r, "count": n} for (f, r), n in drops.most_common()]},
        "agreement": {k: v.figures() for k, v in agreement.items()},
        "grounding": {k: v.figures() for k, v in grounding.items()} if ds.has_visible else None,
    }
    return figures, pools, list(examples.values())


# --- the figures ------------------------------------------------------------------------------------------------
@dataclass
class Audit:
    """A dataset's figures (plain JSON-able data), the length distributions the histograms are drawn from, and
    the seeded pools of kept annotations (without their text) the report samples from."""

    dataset: Dataset
    figures: dict[str, Any]
    values: dict[str, Distribution]
    pools: dict[tuple[str, str], list[AnnotationView]]  # per (task, first trigger), in row order
    drop_examples: list[AnnotationView]  # the first dropped annotation per (filter, reason)


class _Counts:
    """Steps, think steps and episodes per key (task, split, ...), from one pass over the rows (an episode's rows
    are together, so an episode is counted where its first row is)."""

    def __init__(self) -> None:
        self.steps: Counter[str] = Counter()
        self.think: Counter[str] = Counter()
        self.episodes: Counter[str] = Counter()

    def add(self, key: str, row: dict[str, Any], first: bool) -> None:
        self.steps[key] += 1
        self.think[key] += bool(row["think"])
        self.episodes[key] += first

    def table(self) -> dict[str, dict[str, Any]]:
        return {k: {"episodes": self.episodes[k], "steps": self.steps[k], "think_steps": self.think[k],
                    "think_ratio": self.think[k] / self.steps[k]} for k in sorted(self.steps)}


REUSE_CAPACITY = 1024  # texts whose wording is held for the "most reused" list


class _Texts:
    """Distinct-n and reuse of a stream of texts in fixed memory: n-gram hashes into HyperLogLogs (exact up to
    their sparse limit), text hashes into a bottom-k sample (exact up to k distinct texts) and heavy hitters with
    the first wording of each held one."""

    def __init__(self) -> None:
        self.grams = {n: HyperLogLog() for n in NGRAM_ORDERS}
        self.totals: Counter[int] = Counter()
        self.reuse = DistinctSample()
        self.top = HeavyHitters(REUSE_CAPACITY)
        self.first: dict[int, str] = {}  # the wording of each text the heavy hitters hold, as first seen
        self.texts = self.tokens = 0

    def add(self, text: str) -> None:
        tokens = words(text)
        self.texts += 1
        self.tokens += len(tokens)
        hashes = token_hashes(tokens)
        for n in NGRAM_ORDERS:
            self.grams[n].add(ngram_hashes(hashes, n))
            self.totals[n] += max(0, len(tokens) - n + 1)
        key = hash64(normalise(text))
        self.reuse.add(key)
        self.top.add(key)
        self.first.setdefault(key, text)
        if len(self.first) > 2 * self.top.capacity + 1:  # the heavy hitters cut their tail: so does this
            self.first = {k: v for k, v in self.first.items() if k in self.top.counts}

    def diversity(self) -> dict[str, Any]:
        exact = all(g.exact for g in self.grams.values())
        return {"texts": self.texts, "tokens": self.tokens, "exact": exact,
                **({} if exact else {"relative_error": HLL_ERROR}),
                **{f"distinct_{n}": self.grams[n].count() / self.totals[n] if self.totals[n] else 0.0
                   for n in NGRAM_ORDERS}}

    def repetition(self, top: int = 5) -> dict[str, Any]:
        repeated = round(self.texts * self.reuse.repeated_share())
        return {"texts": self.texts, "distinct": self.reuse.distinct(), "repeated": repeated,
                "rate": repeated / self.texts if self.texts else 0.0, "exact": self.reuse.exact,
                "top": [[self.first[key], c] for key, c in self.top.most_common(top) if c > 1]}


def audit(ds: Dataset) -> Audit:
    """Every figure of a build, from a few passes over its rows (none holds more than a row group)."""
    rows, episodes = ds.rows, ds.episodes
    annotated, pools, examples = _annotation_figures(ds)
    tables = {name: _Counts() for name in ("tasks", "splits", "task_splits", "goal_categories")}
    split_scenes: dict[str, HyperLogLog] = {}
    shard_reasons: Counter[str] = Counter()
    triggers: Counter[str] = Counter()
    episode_ratio = Distribution(0.001)
    scenes = HyperLogLog()
    cot, summary = _Texts(), _Texts()
    values = {name: Distribution(1.0) for name in ("cot_chars", "cot_words", "summary_chars")}
    steps = think_steps = episode_count = 0
    episode, episode_steps, episode_think = None, 0, 0
    placed: tuple[str, str] | None = None  # the (split, scene) of the previous row
    columns = ["episode_id", "task", "task_split", "split", "scene_id", "think", "think_triggers", "cot", "summary",
               "cot_dropped_reason"]
    for row in rows.stream(columns):
        first = row["episode_id"] != episode
        if first:
            if episode is not None:
                episode_ratio.add(episode_think / episode_steps)
            episode, episode_steps, episode_think = row["episode_id"], 0, 0
            episode_count += 1
        steps += 1
        episode_steps += 1
        episode_think += bool(row["think"])
        think_steps += bool(row["think"])
        tables["tasks"].add(row["task"], row, first)
        tables["splits"].add(row["split"], row, first)
        tables["task_splits"].add(row["task"] + (f"/{row['task_split']}" if row["task_split"] else ""), row, first)
        tables["goal_categories"].add(episodes[row["episode_id"]]["goal_category"] or "(none)", row, first)
        if (row["split"], row["scene_id"]) != placed:  # a repeat adds nothing to a distinct count: once a run
            placed = (row["split"], row["scene_id"])
            scene = [hash64(row["scene_id"])]
            split_scenes.setdefault(row["split"], HyperLogLog()).add(scene)
            scenes.add(scene)
        if row["cot_dropped_reason"]:
            shard_reasons[row["cot_dropped_reason"]] += 1
        if row["think"]:
            triggers.update(row["think_triggers"])
            cot.add(row["cot"])
            summary.add(row["summary"])
            values["cot_chars"].add(len(row["cot"]))
            values["cot_words"].add(len(words(row["cot"])))
            values["summary_chars"].add(len(row["summary"]))
    if episode is not None:
        episode_ratio.add(episode_think / episode_steps)
    counts = {name: table.table() for name, table in tables.items()}
    for split, entry in counts["splits"].items():
        entry["scenes"] = split_scenes[split].count()
    drops = annotated["drops"]
    selected = drops["annotations"]
    ledger_reasons: Counter[str] = Counter()
    for entry in drops["by_reason"]:
        ledger_reasons[entry["reason"]] += entry["count"]
    drops["shards_agree"] = shard_reasons == ledger_reasons
    figures: dict[str, Any] = {
        "dataset": {
            "name": ds.name, "path": str(ds.root), "annotator": ds.annotator,
            "content_hash": ds.manifest.get("content_hash", ""), "recipe_hash": ds.manifest.get("recipe_hash", ""),
            "steps": steps, "episodes": episode_count, "scenes": scenes.count(),
            "filters": ds.filters,
        },
        "counts": counts,
        "think": {
            "steps": steps, "think_steps": think_steps, "ratio": _rate(think_steps, steps),
            "selected": selected, "selected_ratio": _rate(selected, steps),
            "target_ratio": ds.target_ratio,
            "triggers": dict(triggers.most_common()),
            # adaptive selection: how much an episode thinks follows its decisions, so this must spread
            "episode_ratio": episode_ratio.stats(),
        },
        "drops": drops,
        "agreement": annotated["agreement"],
    }
    figures["lengths"] = {k: v.stats() for k, v in values.items()}
    figures["diversity"] = {"cot": cot.diversity(), "summary": summary.diversity()}
    figures["repetition"] = {"cot": cot.repetition(), "summary": summary.repetition()}
    figures["teaching"] = teaching_figures(_KeptTexts(rows), rows, ds.annotator)
    figures["teaching"]["stop_distance"] = stop_distances(ds)
    figures["grounding"] = annotated["grounding"]
    return Audit(ds, figures, values, {k: sorted(p.items(), key=lambda v: v.index) for k, p in pools.items()},
                 examples)


STOP_BIN_M = 0.01  # past 4,096 distinct stop distances, quantiles are to within half of this


def stop_distances(ds: Dataset) -> dict[str, Any]:
    """Where the labels stop, against the rebuilt apartment: for each goal-task step labelled stop, the distance
    from the robot to the nearest object of the goal's category (its footprint's edge). The expert stops at a view
    point, which lies within VIEW_RADIUS of a goal's footprint; a stop further off is a label that ends short.
    Tracking has no fixed goal (the target moves and the shards do not store where), so it is left out."""
    from navdata.audit.plots import layout_of
    from sim.planning import VIEW_RADIUS

    distances, tasks, far = Distribution(STOP_BIN_M), Counter(), 0
    for row in ds.rows.stream(["episode_id", "task", "stop", "pose"]):
        episode = ds.episodes[row["episode_id"]]
        if not row["stop"] or row["task"] == "track" or not episode["goal_category"]:
            continue
        layout = layout_of(int(episode["scene_seed"]), ds.scenes)
        x, y = row["pose"]["x"], row["pose"]["y"]
        near = min((math.hypot(max(i.footprint.x0 - x, 0.0, x - i.footprint.x1),
                               max(i.footprint.y0 - y, 0.0, y - i.footprint.y1))
                    for i in layout.instances if i.category == episode["goal_category"]), default=math.inf)
        distances.add(near)
        far += near > VIEW_RADIUS
        tasks[row["task"]] += 1
    stats = distances.stats()
    return {"stops": distances.n, "by_task": dict(sorted(tasks.items())), "view_radius_m": VIEW_RADIUS,
            "median_m": stats.get("median"), "p95_m": stats.get("p95"), "max_m": stats.get("max"),
            "resolution_m": stats.get("resolution"),
            "beyond_view_radius": far, "share_within": _rate(distances.n - far, distances.n)}


class _KeptTexts:
    """The kept (reasoning, row) pairs, streamed again on every iteration (each teaching figure is one pass)."""

    def __init__(self, rows: Rows) -> None:
        self.rows = rows

    def __iter__(self) -> Iterator[tuple[str, dict[str, Any]]]:
        columns = ["episode_id", "task", "think", "cot", "stop", "memory", "think_triggers"]
        return ((row["cot"], row) for row in self.rows.stream(columns) if row["think"])
