"""Annotation-quality figures for a build, recomputed from its step shards, episode files and drop ledger.

The step rows are never all in memory: `Rows` reads them one Parquet row group at a time (text and labels only, no
images), and every figure is a pass over them with bounded accumulators, so a 2.9M-step build audits in the memory
of a small one. What does grow with the build is small per item: one slotted record per annotation, one entry per
episode and distinct n-gram hashes.

Nothing is copied from manifest.json except what only it knows (the recipe, the annotator identity): counts,
ratios, drops, agreement and grounding are recomputed from the files, so the audit is an independent check of
what the build says about itself. Model text is untrusted; this module only measures it.
"""

from __future__ import annotations

import bisect
import json
import math
import re
import statistics
from array import array
from collections import Counter
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from annotators.parse import parse_response
from annotators.records import named_categories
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

    def __len__(self) -> int:
        return self._len

    def _group(self, k: int, columns: list[str] | None = None) -> list[dict[str, Any]]:
        if columns is None and self._cache is not None and self._cache[0] == k:
            return self._cache[1]
        shard, group, first = self._groups[k]
        try:
            rows = pq.ParquetFile(shard).read_row_group(group, columns=columns or self.columns).to_pylist()
        except (pa.ArrowInvalid, OSError) as error:
            raise AuditError(f"{shard}: cannot read Parquet ({str(error).splitlines()[0]})") from None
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

    def stream(self, columns: list[str] | None = None) -> Iterator[dict[str, Any]]:
        """Every row in order, one row group in memory at a time; `columns` reads only those (faster passes)."""
        for k in range(len(self._groups)):
            yield from self._group(k, columns)


@dataclass
class Dataset:
    """A build read for auditing: step rows without images (streamed, in shard order), episodes, ledger,
    manifest."""

    root: Path
    manifest: dict[str, Any]
    scenes: ScenesSpec  # how the apartments were generated, to rebuild them for maps
    rows: Rows
    episodes: dict[str, dict[str, Any]]
    drops: list[dict[str, Any]]
    has_visible: bool  # shards carry the per-step visible categories (builds before it cannot be grounded)
    _images: tuple[Path, pa.ChunkedArray] | None = field(default=None, repr=False)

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

    def image_bytes(self, index: int) -> bytes:
        """JPEG bytes of row `index`'s frame, reading one shard's image column at a time."""
        row = self.rows[index]
        if self._images is None or self._images[0] != row["_shard"]:
            self._images = (row["_shard"], pq.read_table(row["_shard"], columns=["image"]).column("image"))
        return self._images[1][row["_row"]].as_py()["bytes"]

    def with_text(self, view: AnnotationView) -> AnnotationView:
        """A view with its reasoning and summary (the audit keeps kept views without them)."""
        if not view.kept or view.think:
            return view
        row = self.rows[view.index]
        return replace(view, think=row["cot"], summary=row["summary"])

    def goal_image(self, episode_id: str) -> bytes | None:
        """JPEG bytes of an image-goal episode's goal photo (stored once per episode), else None."""
        episode = self.episodes[episode_id]
        image = pq.read_table(episode["_shard"], columns=["goal_image"]).column("goal_image")[episode["_row"]]
        return None if not image.is_valid else image.as_py()["bytes"]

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


def _read_parquet(path: Path, columns: list[str], read: list[str] | None = None) -> pa.Table:
    """The `read` columns (default: all of `columns`) of a shard that must have every one of `columns`."""
    present = _columns(path)
    missing = [c for c in columns if c not in present]
    if missing:
        raise AuditError(f"{path}: not a navdata shard (no column {missing[0]!r})")
    try:
        return pq.read_table(path, columns=read or columns)
    except (pa.ArrowInvalid, OSError) as error:
        raise AuditError(f"{path}: cannot read Parquet ({str(error).splitlines()[0]})") from None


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
    stepped: set[str] = set()
    for shard in step_files:  # one column of one shard at a time
        stepped.update(_read_parquet(shard, columns, read=["episode_id"]).column("episode_id").to_pylist())
    rows = Rows(step_files, columns)
    episodes: dict[str, dict[str, Any]] = {}
    for shard in sorted((root / EPISODES_DIR).glob("*.parquet")):
        for i, row in enumerate(_read_parquet(shard, EPISODE_COLUMNS).to_pylist()):
            row["_shard"], row["_row"] = shard, i
            episodes[row["episode_id"]] = row
    unknown = sorted(stepped - set(episodes))
    if unknown:
        raise AuditError(f"{root}: episode {unknown[0]} has steps but no row in {EPISODES_DIR}/")
    return Dataset(root, manifest, scenes, rows, episodes, _read_ledger(root / LEDGER), has_visible)


def _read_ledger(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        raise AuditError(f"{path}: missing (every build writes a drop ledger)")
    drops = []
    with path.open() as f:
        for number, line in enumerate(f, 1):
            try:
                entry = json.loads(line)
            except json.JSONDecodeError:
                raise AuditError(f"{path}:{number}: not a JSON line") from None
            if not isinstance(entry, dict) or not {"sample_id", "filter", "reason"} <= set(entry):
                raise AuditError(f"{path}:{number}: not a drop record (needs sample_id, filter, reason)")
            drops.append(entry)
    return drops


# --- text measures ----------------------------------------------------------------------------------------------
def words(text: str) -> list[str]:
    """Lower-case word tokens (letters and digits, with an apostrophe suffix such as "don't")."""
    return _WORD.findall(text.lower())


def distinct_n(texts: Iterable[str], n: int) -> float:
    """Distinct-n (Li et al. 2016): distinct n-grams over all n-grams in the corpus; 0 for an empty corpus."""
    grams: Counter[tuple[str, ...]] = Counter()
    for text in texts:
        tokens = words(text)
        grams.update(tuple(tokens[i : i + n]) for i in range(len(tokens) - n + 1))
    total = sum(grams.values())
    return len(grams) / total if total else 0.0


def normalise(text: str) -> str:
    """The form under which two texts count as the same: lower case, whitespace collapsed."""
    return " ".join(text.lower().split())


def repetition(texts: Sequence[str], top: int = 5) -> dict[str, Any]:
    """Share of texts whose normalised form occurs more than once (the same reasoning reused across steps)."""
    counts = Counter(normalise(t) for t in texts)
    first = {}
    for text in texts:
        first.setdefault(normalise(text), text)
    repeated = sum(c for c in counts.values() if c > 1)
    return {
        "texts": len(texts),
        "distinct": len(counts),
        "repeated": repeated,
        "rate": repeated / len(texts) if texts else 0.0,
        "top": [[first[text], count] for text, count in counts.most_common(top) if count > 1],  # as first written
    }


def length_stats(values: Sequence[float]) -> dict[str, float]:
    if not values:
        return {"count": 0}
    ordered = sorted(values)

    def pct(p: float) -> float:
        return float(ordered[min(len(ordered) - 1, max(0, math.ceil(p / 100 * len(ordered)) - 1))])

    return {"count": len(values), "mean": statistics.fmean(values), "median": float(statistics.median(values)),
            "p5": pct(5), "p95": pct(95), "min": float(ordered[0]), "max": float(ordered[-1])}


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


def annotations(ds: Dataset, text: bool = True) -> list[AnnotationView]:
    """Every annotation the build made, in row order: kept (think steps) and dropped (ledger), in one pass over the
    rows. With `text=False` kept views carry no reasoning (an index of them that stays small at any size;
    `Dataset.with_text` reads a view's text back)."""
    pending: dict[str, list[dict[str, Any]]] = {}
    for entry in ds.drops:
        pending.setdefault(str(entry["sample_id"]), []).append(entry)
    views = []
    for i, row in enumerate(ds.rows.stream(["sample_id", "think", "cot", "summary"])):
        entries = pending.pop(row["sample_id"], [])
        if len(entries) + bool(row["think"]) > 1:
            raise AuditError(f"{ds.root}: sample {row['sample_id']} is both kept and in the drop ledger")
        if row["think"]:
            parsed = parse_response(f"<think>{row['cot']}</think><summary>{row['summary']}</summary>")
            views.append(AnnotationView(i, True, row["cot"] if text else "", row["summary"] if text else "",
                                        parsed.decision))
        for entry in entries:
            raw = str(entry.get("response") or "")
            parsed = parse_response(raw)
            views.append(AnnotationView(i, False, parsed.think or "", parsed.summary or "", parsed.decision,
                                        str(entry["filter"]), str(entry["reason"]), str(entry.get("detail") or ""),
                                        entry.get("score"), raw))
    if pending:
        raise AuditError(f"{ds.root / LEDGER}: drop of sample {next(iter(pending))} that is in no shard")
    return views


def ungrounded_objects(ds: Dataset, views: Sequence[AnnotationView]) -> Iterator[tuple[int, set[str], set[str]]]:
    """Per annotated row, in row order: (row, objects named, those neither visible so far in the episode nor named
    in the instruction, goal or memory), in one pass over the rows. Needs the shards' `visible` column."""
    by_index: dict[int, list[AnnotationView]] = {}
    for view in views:
        by_index.setdefault(view.index, []).append(view)
    seen: set[str] = set()
    episode = None
    columns = ["episode_id", "instruction", "memory", "cot", "summary", VISIBLE_COLUMN]
    for i, row in enumerate(ds.rows.stream(columns)):
        if row["episode_id"] != episode:
            seen, episode = set(), row["episode_id"]
        seen.update(row[VISIBLE_COLUMN] or ())
        for view in by_index.get(i, ()):
            goal = ds.episodes[row["episode_id"]]
            told = named_categories(" ".join((row["instruction"], goal["goal_description"] or "",
                                              goal["goal_category"] or "", row["memory"])))
            think, summary = (row["cot"], row["summary"]) if view.kept else (view.think, view.summary)
            named = named_categories(f"{think} {summary}")
            yield i, named, named - seen - told


def _grounding(named: Iterable[tuple[set[str], set[str]]]) -> dict[str, Any]:
    mentions = bad = annotations_seen = with_bad = 0
    categories: Counter[str] = Counter()
    for n, u in named:
        annotations_seen += 1
        mentions += len(n)
        bad += len(u)
        with_bad += bool(u)
        categories.update(u)
    return {"annotations": annotations_seen, "objects_named": mentions, "ungrounded": bad,
            "object_rate": _rate(bad, mentions), "annotations_with_ungrounded": with_bad,
            "annotation_rate": _rate(with_bad, annotations_seen), "categories": dict(categories.most_common())}


def _agreement(views: Sequence[AnnotationView], rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    agree = sum(a.decision == rows[a.index]["expert_manoeuvre"] for a in views)
    missing = sum(a.decision is None for a in views)
    return {"annotations": len(views), "agree": agree, "decision_missing": missing,
            "rate": _rate(agree, len(views))}


# --- the figures ------------------------------------------------------------------------------------------------
@dataclass
class Audit:
    """A dataset's figures (plain JSON-able data) and the per-annotation values the histograms are drawn from."""

    dataset: Dataset
    figures: dict[str, Any]
    values: dict[str, Sequence[float]]
    views: list[AnnotationView]  # kept ones without their text: `Dataset.with_text` reads it


class _Counts:
    """Steps, think steps and episodes per key (task, split, ...), from one pass over the rows."""

    def __init__(self) -> None:
        self.steps: Counter[str] = Counter()
        self.think: Counter[str] = Counter()
        self.episodes: dict[str, set[str]] = {}

    def add(self, key: str, row: dict[str, Any]) -> None:
        self.steps[key] += 1
        self.think[key] += bool(row["think"])
        self.episodes.setdefault(key, set()).add(row["episode_id"])

    def table(self) -> dict[str, dict[str, Any]]:
        return {k: {"episodes": len(self.episodes[k]), "steps": self.steps[k], "think_steps": self.think[k],
                    "think_ratio": self.think[k] / self.steps[k]} for k in sorted(self.steps)}


class _Texts:
    """Distinct-n and reuse of a stream of texts, keeping n-gram and text hashes (not the texts): exact but for
    a 64-bit hash collision, and small at any corpus size."""

    def __init__(self) -> None:
        self.grams: dict[int, set[int]] = {n: set() for n in NGRAM_ORDERS}
        self.totals: Counter[int] = Counter()
        self.count: Counter[int] = Counter()
        self.first: dict[int, str] = {}  # the wording of each text seen twice (for the "most reused" list)
        self.texts = self.tokens = 0

    def add(self, text: str) -> None:
        tokens = words(text)
        self.texts += 1
        self.tokens += len(tokens)
        for n in NGRAM_ORDERS:
            self.grams[n].update(hash(tuple(tokens[i : i + n])) for i in range(len(tokens) - n + 1))
            self.totals[n] += max(0, len(tokens) - n + 1)
        key = hash(normalise(text))
        self.count[key] += 1
        if self.count[key] == 2:  # texts are not kept, only the wording of one that comes back
            self.first[key] = text

    def diversity(self) -> dict[str, Any]:
        return {"texts": self.texts, "tokens": self.tokens,
                **{f"distinct_{n}": len(self.grams[n]) / self.totals[n] if self.totals[n] else 0.0
                   for n in NGRAM_ORDERS}}

    def repetition(self, top: int = 5) -> dict[str, Any]:
        """As `repetition` of the same texts."""
        repeated = sum(c for c in self.count.values() if c > 1)
        return {"texts": self.texts, "distinct": len(self.count), "repeated": repeated,
                "rate": repeated / self.texts if self.texts else 0.0,
                "top": [[self.first[key], c] for key, c in self.count.most_common(top) if c > 1]}


def audit(ds: Dataset) -> Audit:
    """Every figure of a build, from a few passes over its rows (none holds more than a row group)."""
    rows, episodes = ds.rows, ds.episodes
    views = annotations(ds, text=False)
    kept = [a for a in views if a.kept]
    dropped = [a for a in views if not a.kept]
    tables = {name: _Counts() for name in ("tasks", "splits", "task_splits", "goal_categories")}
    split_scenes: dict[str, set[str]] = {}
    shard_reasons: Counter[str] = Counter()
    triggers: Counter[str] = Counter()
    episode_steps: Counter[str] = Counter()
    episode_think: Counter[str] = Counter()
    scenes: set[str] = set()
    cot, summary = _Texts(), _Texts()
    values = {name: array("d") for name in ("cot_chars", "cot_words", "summary_chars")}  # 8 bytes per annotation
    steps = think_steps = 0
    columns = ["episode_id", "task", "task_split", "split", "scene_id", "think", "think_triggers", "cot", "summary",
               "cot_dropped_reason"]
    for row in rows.stream(columns):
        steps += 1
        think_steps += bool(row["think"])
        tables["tasks"].add(row["task"], row)
        tables["splits"].add(row["split"], row)
        tables["task_splits"].add(row["task"] + (f"/{row['task_split']}" if row["task_split"] else ""), row)
        tables["goal_categories"].add(episodes[row["episode_id"]]["goal_category"] or "(none)", row)
        split_scenes.setdefault(row["split"], set()).add(row["scene_id"])
        scenes.add(row["scene_id"])
        episode_steps[row["episode_id"]] += 1
        episode_think[row["episode_id"]] += bool(row["think"])
        if row["cot_dropped_reason"]:
            shard_reasons[row["cot_dropped_reason"]] += 1
        if row["think"]:
            triggers.update(row["think_triggers"])
            cot.add(row["cot"])
            summary.add(row["summary"])
            values["cot_chars"].append(float(len(row["cot"])))
            values["cot_words"].append(float(len(words(row["cot"]))))
            values["summary_chars"].append(float(len(row["summary"])))
    counts = {name: table.table() for name, table in tables.items()}
    for split, entry in counts["splits"].items():
        entry["scenes"] = len(split_scenes[split])
    drop_rows = Counter((a.filter, a.reason) for a in dropped)
    selected = len(views)
    figures: dict[str, Any] = {
        "dataset": {
            "name": ds.name, "path": str(ds.root), "annotator": ds.annotator,
            "content_hash": ds.manifest.get("content_hash", ""), "recipe_hash": ds.manifest.get("recipe_hash", ""),
            "steps": steps, "episodes": len(episode_steps), "scenes": len(scenes),
            "filters": ds.filters,
        },
        "counts": counts,
        "think": {
            "steps": steps, "think_steps": think_steps, "ratio": _rate(think_steps, steps),
            "selected": selected, "selected_ratio": _rate(selected, steps),
            "target_ratio": ds.target_ratio,
            "triggers": dict(triggers.most_common()),
            # adaptive selection: how much an episode thinks follows its decisions, so this must spread
            "episode_ratio": length_stats([episode_think[e] / episode_steps[e] for e in sorted(episode_steps)]),
        },
        "drops": {
            "annotations": selected, "dropped": len(dropped), "rate": _rate(len(dropped), selected),
            "by_filter": dict(Counter(a.filter for a in dropped).most_common()),
            "by_reason": [{"filter": f, "reason": r, "count": n} for (f, r), n in drop_rows.most_common()],
            "shards_agree": shard_reasons == Counter(a.reason for a in dropped),
        },
        "agreement": {"all": _agreement(views, rows), "kept": _agreement(kept, rows)},
    }
    figures["lengths"] = {k: length_stats(v) for k, v in values.items()}
    figures["diversity"] = {"cot": cot.diversity(), "summary": summary.diversity()}
    figures["repetition"] = {"cot": cot.repetition(), "summary": summary.repetition()}
    figures["teaching"] = teaching_figures(_KeptTexts(rows), rows, ds.annotator)
    figures["teaching"]["stop_distance"] = stop_distances(ds)
    if ds.has_visible:
        figures["grounding"] = {name: _grounding((n, u) for _, n, u in ungrounded_objects(ds, which))
                                for name, which in (("kept", kept), ("all", views))}
    else:
        figures["grounding"] = None
    return Audit(ds, figures, values, views)


def stop_distances(ds: Dataset) -> dict[str, Any]:
    """Where the labels stop, against the rebuilt apartment: for each goal-task step labelled stop, the distance
    from the robot to the nearest object of the goal's category (its footprint's edge). The expert stops at a view
    point, which lies within VIEW_RADIUS of a goal's footprint; a stop further off is a label that ends short.
    Tracking has no fixed goal (the target moves and the shards do not store where), so it is left out."""
    from navdata.audit.plots import layout_of
    from sim.planning import VIEW_RADIUS

    distances, tasks = array("d"), Counter()
    for row in ds.rows.stream(["episode_id", "task", "stop", "pose"]):
        episode = ds.episodes[row["episode_id"]]
        if not row["stop"] or row["task"] == "track" or not episode["goal_category"]:
            continue
        layout = layout_of(int(episode["scene_seed"]), ds.scenes)
        x, y = row["pose"]["x"], row["pose"]["y"]
        near = min((math.hypot(max(i.footprint.x0 - x, 0.0, x - i.footprint.x1),
                               max(i.footprint.y0 - y, 0.0, y - i.footprint.y1))
                    for i in layout.instances if i.category == episode["goal_category"]), default=math.inf)
        distances.append(near)
        tasks[row["task"]] += 1
    far = [d for d in distances if d > VIEW_RADIUS]
    stats = length_stats(distances)
    return {"stops": len(distances), "by_task": dict(sorted(tasks.items())), "view_radius_m": VIEW_RADIUS,
            "median_m": stats.get("median"), "p95_m": stats.get("p95"), "max_m": stats.get("max"),
            "beyond_view_radius": len(far), "share_within": _rate(len(distances) - len(far), len(distances))}


class _KeptTexts:
    """The kept (reasoning, row) pairs, streamed again on every iteration (each teaching figure is one pass)."""

    def __init__(self, rows: Rows) -> None:
        self.rows = rows

    def __iter__(self) -> Iterator[tuple[str, dict[str, Any]]]:
        columns = ["episode_id", "task", "think", "cot", "stop", "memory", "think_triggers"]
        return ((row["cot"], row) for row in self.rows.stream(columns) if row["think"])
