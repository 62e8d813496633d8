"""Human ratings of annotations: a blind sample for raters (JSONL), and their verdicts read back and set against
what the filters decided.

The exported lines do not say whether the filters kept or dropped an annotation, so raters judge the text and
the frames alone; the filters' decision is looked up again from the dataset when the ratings come back.
"""

from __future__ import annotations

import json
import random
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from navdata.audit.dataset import AnnotationView, AuditError, Dataset, annotations
from navdata.audit.plots import data_uri
from navdata.audit.sketches import Reservoir
from navdata.fsutil import parse_json, read_text_capped, write_text_atomic

MAX_RATINGS_BYTES = 256 << 20  # a rater's file: a few kilobytes per rated sample

VERDICTS = ("good", "bad")
FILTER_DECISIONS = ("kept", "dropped")


def pick_for_rating(views: Iterable[AnnotationView], n: int, seed: int) -> list[AnnotationView]:
    """Up to `n` annotations, half of them dropped ones where there are enough, in a seeded random order:
    a sample of kept ones alone could not show whether the filters drop good annotations. Seeded reservoirs of
    `n` kept and `n` dropped ones, so the stream is never held."""
    pools = {kept: Reservoir(n, seed=f"rate:{seed}") for kept in (True, False)}
    for view in views:
        pools[view.kept].add(view.sample_id, view)
    kept, dropped = pools[True].items(), pools[False].items()
    take_dropped = min(len(dropped), n // 2)
    chosen = dropped[:take_dropped] + kept[: n - take_dropped]
    chosen += dropped[take_dropped : take_dropped + n - len(chosen)]  # few kept ones: more dropped ones
    random.Random(seed).shuffle(chosen)
    return chosen


def rater_line(ds: Dataset, view: AnnotationView, frames: int) -> dict[str, Any]:
    row, view = ds.rows[view.index], ds.with_text(view)
    episode = ds.episodes[row["episode_id"]]
    return {
        "sample_id": row["sample_id"],
        "dataset": ds.name,
        "content_hash": ds.manifest.get("content_hash", ""),
        "episode_id": row["episode_id"],
        "step": row["step"],
        "task": row["task"] + (f"/{row['task_split']}" if row["task_split"] else ""),
        "instruction": row["instruction"],
        "goal": episode["goal_description"],
        "memory": row["memory"],
        "reasoning": view.think or view.raw,
        "summary": view.summary,
        "expert_manoeuvre": row["expert_manoeuvre"],
        "visible": row.get("visible"),
        "frames": [data_uri("image/jpeg", ds.image_bytes(i)) for i in ds.history(view.index, frames)],
        "verdict": None,
        "verdict_options": list(VERDICTS),
        "rater": "",
        "comment": "",
    }


def export_sample(ds: Dataset, n: int, seed: int, out: Path, frames: int) -> int:
    """Write `n` blind rater lines to `out` (atomically); returns how many were written."""
    chosen = pick_for_rating(annotations(ds), n, seed)
    if not chosen:
        raise AuditError(f"{ds.root}: no annotations to rate")
    lines = [json.dumps(rater_line(ds, view, frames), ensure_ascii=False) + "\n" for view in chosen]
    write_text_atomic(out, "".join(lines))
    return len(lines)


@dataclass(frozen=True)
class Rating:
    sample_id: str
    verdict: str
    rater: str
    decision: str  # what the filters did: kept or dropped
    filter: str
    reason: str


def read_ratings(path: Path, ds: Dataset) -> tuple[list[Rating], int]:
    """The rated lines of a ratings file for `ds` and the count of lines left unrated; AuditError naming the
    first bad line."""
    try:
        text = read_text_capped(path, MAX_RATINGS_BYTES)
    except FileNotFoundError:
        raise AuditError(f"{path}: ratings file not found") from None
    except (OSError, ValueError) as error:  # UnicodeDecodeError and an oversized file are ValueErrors
        raise AuditError(f"{path}: cannot read ratings ({error})") from None
    latest: dict[tuple[str, str], tuple[str, str]] = {}  # (sample, rater): verdict; a later line counts
    where_of: dict[str, str] = {}  # the first line naming each sample, for the error naming it
    unrated = 0
    for number, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        where = f"{path}:{number}"
        try:
            entry = parse_json(line)
        except json.JSONDecodeError:
            raise AuditError(f"{where}: not a JSON line") from None
        if not isinstance(entry, dict) or not isinstance(entry.get("sample_id"), str):
            raise AuditError(f"{where}: not a rating (a JSON object with sample_id and verdict)")
        verdict = entry.get("verdict")
        if verdict in (None, ""):
            unrated += 1
            continue
        if verdict not in VERDICTS:
            raise AuditError(f"{where}: verdict must be one of {', '.join(VERDICTS)} or null, got {verdict!r}")
        rater = str(entry.get("rater") or "anonymous")
        latest[(entry["sample_id"], rater)] = (verdict, rater)
        where_of.setdefault(entry["sample_id"], where)
    if not latest:
        raise AuditError(f"{path}: no rated lines (set verdict to {' or '.join(VERDICTS)})")
    views = {v.sample_id: v for v in annotations(ds) if v.sample_id in where_of}  # one pass, rated ones only
    for sample, where in where_of.items():
        if sample not in views:
            raise AuditError(f"{where}: sample {sample} is not an annotation of {ds.root}")
    return [Rating(sample, verdict, rater, "kept" if views[sample].kept else "dropped", views[sample].filter,
                   views[sample].reason) for (sample, _), (verdict, rater) in latest.items()], unrated


def agreement(ratings: list[Rating], unrated: int) -> dict[str, Any]:
    """Raters against the filters: confusion counts, agreement (good=kept, bad=dropped) and Cohen's kappa."""
    confusion = Counter((r.verdict, r.decision) for r in ratings)
    n = len(ratings)
    agree = confusion["good", "kept"] + confusion["bad", "dropped"]
    p_good = (confusion["good", "kept"] + confusion["good", "dropped"]) / n
    p_kept = (confusion["good", "kept"] + confusion["bad", "kept"]) / n
    chance = p_good * p_kept + (1 - p_good) * (1 - p_kept)
    by_reason: dict[str, Counter[str]] = {}
    for r in ratings:
        if r.decision == "dropped":
            by_reason.setdefault(f"{r.filter}: {r.reason}", Counter())[r.verdict] += 1
    return {
        "rated": n,
        "unrated": unrated,
        "raters": dict(Counter(r.rater for r in ratings).most_common()),
        "confusion": {v: {d: confusion[v, d] for d in FILTER_DECISIONS} for v in VERDICTS},
        "agreement": agree / n,
        "kappa": (agree / n - chance) / (1 - chance) if chance < 1 else None,
        "dropped_by_reason": {k: {v: c[v] for v in VERDICTS} for k, c in sorted(by_reason.items())},
    }
