"""Annotation-quality figures for a build, recomputed from its step shards, episode files and drop ledger.

Nothing is copied from manifest.json except what only it knows (the recipe, the annotator identity): counts,
ratios, drops, agreement and grounding are recomputed from the files, so the audit is an independent check of
what the build says about itself. Model text is untrusted; this module only measures it.
"""

from __future__ import annotations

import json
import math
import re
import statistics
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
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


@dataclass
class Dataset:
    """A build read for auditing: step rows without images (in shard order), episodes, ledger, manifest."""

    root: Path
    manifest: dict[str, Any]
    scenes: ScenesSpec  # how the apartments were generated, to rebuild them for maps
    rows: list[dict[str, Any]]  # each also has "_shard" (Path) and "_row" (index in that shard)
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


def _read_parquet(path: Path, columns: list[str]) -> pa.Table:
    present = _columns(path)
    missing = [c for c in columns if c not in present]
    if missing:
        raise AuditError(f"{path}: not a navdata shard (no column {missing[0]!r})")
    try:
        return pq.read_table(path, columns=columns)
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
    rows: list[dict[str, Any]] = []
    for shard in step_files:
        for i, row in enumerate(_read_parquet(shard, columns).to_pylist()):
            row["_shard"], row["_row"] = shard, i
            rows.append(row)
    episodes: dict[str, dict[str, Any]] = {}
    for shard in sorted((root / EPISODES_DIR).glob("*.parquet")):
        for i, row in enumerate(_read_parquet(shard, EPISODE_COLUMNS).to_pylist()):
            row["_shard"], row["_row"] = shard, i
            episodes[row["episode_id"]] = row
    unknown = sorted({r["episode_id"] for r in rows} - set(episodes))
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
@dataclass(frozen=True)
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


def annotations(ds: Dataset) -> list[AnnotationView]:
    """Every annotation the build made, in row order: kept (think steps) and dropped (ledger)."""
    by_id = {r["sample_id"]: i for i, r in enumerate(ds.rows)}
    views = []
    for i, row in enumerate(ds.rows):
        if row["think"]:
            parsed = parse_response(f"<think>{row['cot']}</think><summary>{row['summary']}</summary>")
            views.append(AnnotationView(i, True, row["cot"], row["summary"], parsed.decision))
    for entry in ds.drops:
        index = by_id.get(entry["sample_id"])
        if index is None:
            raise AuditError(f"{ds.root / LEDGER}: drop of sample {entry['sample_id']} that is in no shard")
        raw = str(entry.get("response") or "")
        parsed = parse_response(raw)
        views.append(AnnotationView(index, False, parsed.think or "", parsed.summary or "", parsed.decision,
                                    str(entry["filter"]), str(entry["reason"]), str(entry.get("detail") or ""),
                                    entry.get("score"), raw))
    views.sort(key=lambda a: a.index)
    twice = [a.index for a, b in zip(views, views[1:], strict=False) if a.index == b.index]
    if twice:
        raise AuditError(f"{ds.root}: sample {ds.rows[twice[0]]['sample_id']} is both kept and in the drop ledger")
    return views


def ungrounded_objects(ds: Dataset, views: Sequence[AnnotationView]) -> dict[int, tuple[set[str], set[str]]]:
    """Per annotated row: (objects named, those neither visible so far in the episode nor named in the
    instruction, goal or memory). Needs the shards' `visible` column."""
    texts = {a.index: f"{a.think} {a.summary}" for a in views}
    out: dict[int, tuple[set[str], set[str]]] = {}
    seen: set[str] = set()
    for i, row in enumerate(ds.rows):
        if i == 0 or ds.rows[i - 1]["episode_id"] != row["episode_id"]:
            seen = set()
        seen.update(row[VISIBLE_COLUMN] or ())
        if i in texts:
            episode = ds.episodes[row["episode_id"]]
            told = named_categories(" ".join((row["instruction"], episode["goal_description"] or "",
                                              episode["goal_category"] or "", row["memory"])))
            named = named_categories(texts[i])
            out[i] = (named, named - seen - told)
    return out


def _grounding(named: Iterable[tuple[set[str], set[str]]]) -> dict[str, Any]:
    pairs = list(named)
    mentions = sum(len(n) for n, _ in pairs)
    bad = sum(len(u) for _, u in pairs)
    categories = Counter(c for _, u in pairs for c in u)
    return {"annotations": len(pairs), "objects_named": mentions, "ungrounded": bad,
            "object_rate": _rate(bad, mentions), "annotations_with_ungrounded": sum(bool(u) for _, u in pairs),
            "annotation_rate": _rate(sum(bool(u) for _, u in pairs), len(pairs)),
            "categories": dict(categories.most_common())}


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
    values: dict[str, list[float]]
    views: list[AnnotationView]


def _count_table(rows: Sequence[dict[str, Any]], key_of: Any) -> dict[str, dict[str, int]]:
    steps: Counter[str] = Counter()
    think: Counter[str] = Counter()
    episodes: dict[str, set[str]] = {}
    for row in rows:
        key = key_of(row)
        steps[key] += 1
        think[key] += bool(row["think"])
        episodes.setdefault(key, set()).add(row["episode_id"])
    return {k: {"episodes": len(episodes[k]), "steps": steps[k], "think_steps": think[k],
                "think_ratio": think[k] / steps[k]} for k in sorted(steps)}


def _episode_think_ratios(rows: Sequence[dict[str, Any]]) -> list[float]:
    steps: Counter[str] = Counter()
    think: Counter[str] = Counter()
    for row in rows:
        steps[row["episode_id"]] += 1
        think[row["episode_id"]] += bool(row["think"])
    return [think[e] / steps[e] for e in sorted(steps)]


def audit(ds: Dataset) -> Audit:
    rows, episodes = ds.rows, ds.episodes
    views = annotations(ds)
    kept = [a for a in views if a.kept]
    dropped = [a for a in views if not a.kept]
    steps, think_steps = len(rows), sum(bool(r["think"]) for r in rows)

    def goal(row: dict[str, Any]) -> str:
        return episodes[row["episode_id"]]["goal_category"] or "(none)"

    counts = {
        "tasks": _count_table(rows, lambda r: r["task"]),
        "splits": _count_table(rows, lambda r: r["split"]),
        "task_splits": _count_table(rows, lambda r: r["task"] + (f"/{r['task_split']}" if r["task_split"] else "")),
        "goal_categories": _count_table(rows, goal),
    }
    for split, entry in counts["splits"].items():
        entry["scenes"] = len({r["scene_id"] for r in rows if r["split"] == split})
    drop_rows = Counter((a.filter, a.reason) for a in dropped)
    shard_reasons = Counter(r["cot_dropped_reason"] for r in rows if r["cot_dropped_reason"])
    selected = len(views)
    figures: dict[str, Any] = {
        "dataset": {
            "name": ds.name, "path": str(ds.root), "annotator": ds.annotator,
            "content_hash": ds.manifest.get("content_hash", ""), "recipe_hash": ds.manifest.get("recipe_hash", ""),
            "steps": steps, "episodes": len({r["episode_id"] for r in rows}),
            "scenes": len({r["scene_id"] for r in rows}),
            "filters": ds.filters,
        },
        "counts": counts,
        "think": {
            "steps": steps, "think_steps": think_steps, "ratio": _rate(think_steps, steps),
            "selected": selected, "selected_ratio": _rate(selected, steps),
            "target_ratio": ds.target_ratio,
            "triggers": dict(Counter(t for r in rows if r["think"] for t in r["think_triggers"]).most_common()),
            # adaptive selection: how much an episode thinks follows its decisions, so this must spread
            "episode_ratio": length_stats(_episode_think_ratios(rows)),
        },
        "drops": {
            "annotations": selected, "dropped": len(dropped), "rate": _rate(len(dropped), selected),
            "by_filter": dict(Counter(a.filter for a in dropped).most_common()),
            "by_reason": [{"filter": f, "reason": r, "count": n} for (f, r), n in drop_rows.most_common()],
            "shards_agree": shard_reasons == Counter(a.reason for a in dropped),
        },
        "agreement": {"all": _agreement(views, rows), "kept": _agreement(kept, rows)},
    }
    values = {
        "cot_chars": [float(len(a.think)) for a in kept],
        "cot_words": [float(len(words(a.think))) for a in kept],
        "summary_chars": [float(len(a.summary)) for a in kept],
    }
    figures["lengths"] = {k: length_stats(v) for k, v in values.items()}
    figures["diversity"] = {
        field_name: {"texts": len(texts), "tokens": sum(len(words(t)) for t in texts),
                     **{f"distinct_{n}": distinct_n(texts, n) for n in NGRAM_ORDERS}}
        for field_name, texts in (("cot", [a.think for a in kept]), ("summary", [a.summary for a in kept]))
    }
    figures["repetition"] = {"cot": repetition([a.think for a in kept]),
                             "summary": repetition([a.summary for a in kept])}
    figures["teaching"] = teaching_figures([(a.think, rows[a.index]) for a in kept], rows, ds.annotator)
    if ds.has_visible:
        named = ungrounded_objects(ds, views)
        figures["grounding"] = {"kept": _grounding(named[a.index] for a in kept),
                                "all": _grounding(named[a.index] for a in views)}
    else:
        figures["grounding"] = None
    return Audit(ds, figures, values, views)

