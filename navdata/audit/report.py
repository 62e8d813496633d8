"""The audit report: one self-contained HTML page (images and charts embedded as data URIs, no scripts run).

All text from the dataset (reasoning, summaries, instructions, ledger details) is untrusted model or user text and
goes through `html.escape`; the figures are embedded once more as JSON (with `<`, `>` and `&` escaped) so tools
can read what the page shows.
"""

from __future__ import annotations

import heapq
import html
import json
import random
from collections.abc import Callable, Sequence
from typing import Any

from navdata.audit.dataset import SAMPLE_POOL, AnnotationView, Audit, annotations, num, pct, stratum
from navdata.audit.plots import COLOURS, bars, data_uri, histograms, step_map
from navdata.audit.sketches import DISTINCT_SAMPLE, HLL_ERROR
from sim.mjcf import CAMERA_PRESETS

FIGURES_ID = "audit-figures"
CSP = "default-src 'none'; img-src data:; style-src 'unsafe-inline'"  # even a missed escape could not run a script


def e(value: Any) -> str:
    return html.escape(str(value), quote=True)


def choose_samples(audits: Sequence[Audit], n: int, seed: int) -> list[list[AnnotationView]]:
    """`n` kept annotations of the first dataset (seeded, from its pools); for a second dataset the same steps
    where it annotated them too (two annotators on one recipe show the same step side by side), else its own
    picks."""
    # in row order, so that `_stratified` reads each row group once, not once per stratum
    first = sorted((v for pool in audits[0].pools.values() for v in pool), key=lambda v: v.index)
    picked = _stratified(first, audits[0].dataset.rows, n, random.Random(seed))
    out = [picked]
    for other in audits[1:]:
        wanted = {a.sample_id for a in picked}
        by_id = {v.sample_id: v for v in annotations(other.dataset) if v.sample_id in wanted}
        same = [by_id.get(a.sample_id) for a in picked]
        if sum(v is not None for v in same) >= len(picked) / 2:
            out.append([v for v in same if v is not None])
        else:
            own = sorted((v for pool in other.pools.values() for v in pool), key=lambda v: v.index)
            out.append(_stratified(own, other.dataset.rows, n, random.Random(seed)))
    return out


def _stratified(views: Sequence[AnnotationView], rows: Sequence[dict[str, Any]], n: int,
                rng: random.Random) -> list[AnnotationView]:
    """`n` views spread over (task, first trigger) strata, one from each in turn, so that rare tasks and
    decisions are read too; in row order."""
    strata: dict[tuple[str, str], list[AnnotationView]] = {}
    for view in views:
        strata.setdefault(stratum(rows[view.index]), []).append(view)
    pools = [rng.sample(strata[k], len(strata[k])) for k in sorted(strata)]
    picked: list[AnnotationView] = []
    while len(picked) < min(n, len(views)):
        for pool in pools:
            if pool and len(picked) < n:
                picked.append(pool.pop())
    return sorted(picked, key=lambda v: v.index)


# --- page pieces ----------------------------------------------------------------------------------------------
def _columns(audits: Sequence[Audit], cell: Callable[[int, Audit], str]) -> str:
    """One cell per dataset, side by side when there are two."""
    cells = []
    for k, a in enumerate(audits):
        head = f'<div class="colhead" style="border-color:{COLOURS[k % 2]}">{e(_label(k, a))}</div>' \
            if len(audits) > 1 else ""
        cells.append(f'<div class="col">{head}{cell(k, a)}</div>')
    return f'<div class="cols n{len(audits)}">{"".join(cells)}</div>'


def _label(k: int, a: Audit) -> str:
    return f"{'AB'[k]}: {a.dataset.name} ({a.dataset.annotator})"


def _row(*items: str) -> str:
    """Items side by side, wrapping when the column is narrow (as in a comparison)."""
    return f'<div class="row">{"".join(items)}</div>'


def _img(uri: str | None, alt: str, cls: str = "chart") -> str:
    return f'<img class="{cls}" alt="{e(alt)}" src="{uri}">' if uri else f'<p class="muted">{e(alt)}: no data</p>'


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]], numeric_from: int = 1) -> str:
    head = "".join(f"<th>{e(h)}</th>" for h in header)
    body = "".join(
        "<tr>" + "".join(f'<td class="{"num" if i >= numeric_from else ""}">{e(v)}</td>' for i, v in enumerate(r))
        + "</tr>" for r in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _glance_rows(a: Audit) -> list[tuple[str, str, str]]:
    f = a.figures
    g = f["grounding"]
    ground = "no visible column" if g is None else pct(g["kept"]["object_rate"], 2)
    ground_all = "" if g is None else f"{pct(g['all']['object_rate'], 2)} before filtering"
    return [
        ("Steps", num(f["dataset"]["steps"]), f"{f['dataset']['episodes']} episodes, {f['dataset']['scenes']} scenes"),
        ("Think ratio", pct(f["think"]["ratio"]), f"target {pct(f['think']['target_ratio'], 0)}, "
                                                 f"{f['think']['think_steps']} CoT steps"),
        ("Think ratio per episode", pct(f["think"]["episode_ratio"].get("median")),
         f"median; 5-95 %: {pct(f['think']['episode_ratio'].get('p5'))} to "
         f"{pct(f['think']['episode_ratio'].get('p95'))}"),
        ("Dropped by filters", pct(f["drops"]["rate"]), f"{f['drops']['dropped']} of {f['drops']['annotations']} "
                                                        "annotations"),
        ("Expert agreement", pct(f["agreement"]["all"]["rate"]), "decision = expert manoeuvre, all annotations"),
        ("Ungrounded objects", ground, ground_all or "objects named, not seen nor told"),
        ("CoT distinct-2", approx(num(f["diversity"]["cot"]["distinct_2"], 3), f["diversity"]["cot"]["exact"]),
         f"distinct-1 {num(f['diversity']['cot']['distinct_1'], 3)}, "
         f"distinct-3 {num(f['diversity']['cot']['distinct_3'], 3)}"),
        ("Repeated CoT", approx(pct(f["repetition"]["cot"]["rate"]), f["repetition"]["cot"]["exact"]),
         "same reasoning at another step"),
        ("Repeated summary", approx(pct(f["repetition"]["summary"]["rate"]), f["repetition"]["summary"]["exact"]),
         "same summary at another step"),
    ]


def _glance(audits: Sequence[Audit]) -> str:
    if len(audits) == 1:
        cards = "".join(f'<div class="card"><div class="k">{e(k)}</div><div class="v">{e(v)}</div>'
                        f'<div class="sub">{e(s)}</div></div>' for k, v, s in _glance_rows(audits[0]))
        return f'<div class="cards">{cards}</div>'
    rows = [_glance_rows(a) for a in audits]
    body = "".join(
        f"<tr><th>{e(k)}</th>" + "".join(
            f'<td class="num"><b style="color:{COLOURS[i % 2]}">{e(r[j][1])}</b><br>'
            f'<span class="sub">{e(r[j][2])}</span></td>' for i, r in enumerate(rows)) + "</tr>"
        for j, (k, _, _) in enumerate(rows[0]))
    head = "".join(f'<th style="color:{COLOURS[i % 2]}">{e(_label(i, a))}</th>' for i, a in enumerate(audits))
    return f'<table class="glance"><thead><tr><th></th>{head}</tr></thead><tbody>{body}</tbody></table>'


def _counts_section(audits: Sequence[Audit]) -> str:
    def tables(_: int, a: Audit) -> str:
        c = a.figures["counts"]
        header = ["", "episodes", "steps", "CoT steps", "think ratio"]

        def rows(table: dict[str, dict[str, Any]]) -> list[list[Any]]:
            return [[k, v["episodes"], f"{v['steps']:,}", v["think_steps"], pct(v["think_ratio"])]
                    for k, v in table.items()]

        split_rows = [[k, v["episodes"], f"{v['steps']:,}", v["scenes"], pct(v["think_ratio"])]
                      for k, v in c["splits"].items()]
        return _row(f"<div><h4>Per task</h4>{_table(['task', *header[1:]], rows(c['tasks']))}"
                    f"<h4>Per dataset split</h4>"
                    f"{_table(['split', 'episodes', 'steps', 'scenes', 'think ratio'], split_rows)}</div>",
                    f"<div><h4>Per task split</h4>{_table(['task / split', *header[1:]], rows(c['task_splits']))}"
                    "</div>")

    goal_charts = bars([{k: v["episodes"] for k, v in a.figures["counts"]["goal_categories"].items()}
                        for a in audits], "episodes")
    think_charts = bars([{k: v["think_ratio"] for k, v in a.figures["counts"]["tasks"].items()} for a in audits],
                        "share of steps with a kept CoT", percent=True,
                        reference=audits[0].figures["think"]["target_ratio"], reference_label="target")
    return (_section("counts", "What is in the dataset", _columns(audits, tables))
            + _section("think", "Goal categories and think ratio per task", _columns(audits, lambda k, a: _row(
                f"<div><h4>Episodes per goal category</h4>{_img(goal_charts[k], 'goals')}</div>",
                f"<div><h4>Steps with a kept CoT, per task</h4>{_img(think_charts[k], 'think ratio')}"
                f"{_triggers(a)}</div>"))))


def _triggers(a: Audit) -> str:
    items = ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in a.figures["think"]["triggers"].items())
    return f'<p class="muted">Why CoT steps were chosen (a step may have several reasons): {e(items)}</p>'


def _drops_section(audits: Sequence[Audit]) -> str:
    charts = bars([{f"{d['filter']}: {d['reason']}": d["count"] for d in a.figures["drops"]["by_reason"]}
                   for a in audits], "dropped annotations")

    def cell(k: int, a: Audit) -> str:
        d = a.figures["drops"]
        funnel = (f'<p class="funnel"><b>{d["annotations"]:,}</b> annotated &rarr; <b>{d["dropped"]:,}</b> dropped '
                  f'({pct(d["rate"])}) &rarr; <b>{d["annotations"] - d["dropped"]:,}</b> kept as CoT targets.<br>'
                  f'<span class="muted">Filters in order: {e(", ".join(a.figures["dataset"]["filters"]) or "none")}; '
                  f'an annotation is dropped by the first filter that rejects it.</span></p>')
        if not d["dropped"]:
            return funnel + '<p class="ok">No annotation was dropped.</p>'
        agree = "" if d["shards_agree"] else \
            '<p class="warn">The ledger and the shards disagree on the drop reasons: run navdata verify.</p>'
        rows = [[x["filter"], x["reason"], x["count"], pct(x["count"] / d["annotations"])] for x in d["by_reason"]]
        shown = "".join(
            f'<div class="drop"><span class="tag bad">{e(v.filter)}: {e(v.reason)}</span> '
            f'<span class="muted">score {e(num(v.score, 1))}{" · " + e(v.detail) if v.detail else ""} · sample '
            f'{e(v.sample_id)}</span><div class="text small">{e(v.think or v.raw)}</div></div>'
            for v in a.drop_examples)
        return (funnel + agree + _row(_img(charts[k], "drops"), _table(["filter", "reason", "dropped",
                                                                          "of annotated"], rows, 2))
                + f"<h4>One dropped annotation per reason</h4>{shown}")

    return _section("drops", "Where the filters bit", _columns(audits, cell))


def _agreement_cell(_: int, a: Audit) -> str:
    rows = [[name, x["annotations"], x["agree"], x["decision_missing"], pct(x["rate"])]
            for name, x in (("all annotations", a.figures["agreement"]["all"]),
                            ("kept (CoT targets)", a.figures["agreement"]["kept"]))]
    return (_table(["", "annotations", "agree", "no decision", "rate"], rows)
            + '<p class="muted">The decision on the reasoning\'s "Decision:" line against the expert trajectory\'s '
              "next manoeuvre.</p>")


def _text_section(audits: Sequence[Audit]) -> str:
    cot = histograms([a.values["cot_chars"] for a in audits], "reasoning length (characters)")
    summary = histograms([a.values["summary_chars"] for a in audits], "summary length (characters)")

    def lengths(k: int, a: Audit) -> str:
        rows = [[name, s.get("count", 0), num(s.get("mean"), 1), num(s.get("median")), num(s.get("p5")),
                 num(s.get("p95")), num(s.get("min")), num(s.get("max"))]
                for name, s in (("reasoning, characters", a.figures["lengths"]["cot_chars"]),
                                ("reasoning, words", a.figures["lengths"]["cot_words"]),
                                ("summary, characters", a.figures["lengths"]["summary_chars"]))]
        return (_row(_img(cot[k], "reasoning lengths"), _img(summary[k], "summary lengths"))
                + _table(["", "n", "mean", "median", "p5", "p95", "min", "max"], rows))

    def diversity(_: int, a: Audit) -> str:
        d, r = a.figures["diversity"], a.figures["repetition"]
        rows = [[name, f"{d[key]['tokens']:,}",
                 *(approx(num(d[key][f"distinct_{n}"], 4), d[key]["exact"]) for n in (1, 2, 3)),
                 approx(f"{r[key]['distinct']:,} / {r[key]['texts']:,}", r[key]["exact"]),
                 approx(pct(r[key]["rate"]), r[key]["exact"])]
                for name, key in (("reasoning", "cot"), ("summary", "summary"))]
        top = "".join(f'<li><span class="count">&times;{n}</span> {e(text)}</li>' for text, n in r["cot"]["top"])
        top_html = f"<h4>Most reused reasoning</h4><ol class=reused>{top}</ol>" if top else \
            '<p class="ok">No reasoning text is used twice.</p>'
        return (_table(["", "tokens", "distinct-1", "distinct-2", "distinct-3", "distinct texts", "repeated"], rows)
                + '<p class="muted">Distinct-n: distinct word n-grams over all n-grams of the kept texts '
                  "(it falls as a corpus grows, so compare datasets of similar size). Repeated: share of texts "
                  "whose lower-cased, whitespace-collapsed form occurs at another step too.</p>"
                + (_APPROX_NOTE if not all(d[k]["exact"] and r[k]["exact"] for k in ("cot", "summary")) else "")
                + top_html)

    def grounding(_: int, a: Audit) -> str:
        g = a.figures["grounding"]
        if g is None:
            return ('<p class="warn">The shards have no <code>visible</code> column (built before it existed); '
                    "rebuild to audit grounding.</p>")
        rows = [[name, x["annotations"], x["objects_named"], x["ungrounded"], pct(x["object_rate"], 2),
                 f'{x["annotations_with_ungrounded"]} ({pct(x["annotation_rate"], 1)})']
                for name, x in (("all annotated", g["all"]), ("kept", g["kept"]))]
        worst = ", ".join(f"{c.replace('_', ' ')} {n}" for c, n in g["all"]["categories"].items())
        return (_table(["", "annotations", "objects named", "ungrounded", "rate", "annotations with one"], rows)
                + (f'<p class="muted">Named without being seen or told: {e(worst)}</p>' if worst else "")
                + '<p class="muted">An object named in the reasoning or summary is grounded when its category was in '
                  "view at this step or earlier in the episode, or is named in the instruction, goal or memory.</p>")

    return (_section("agreement", "Expert agreement", _columns(audits, _agreement_cell))
            + _section("lengths", "Reasoning and summary lengths", _columns(audits, lengths))
            + _section("diversity", "Diversity and reuse", _columns(audits, diversity))
            + _section("grounding", "Objects named that were not visible or remembered", _columns(audits, grounding)))


def _teaching_section(audits: Sequence[Audit]) -> str:
    """Whether the reasoning teaches: skeletons, size-matched distinct-n beside a reference, the four parts,
    contradictions, label checks and memory."""

    def cell(_: int, a: Audit) -> str:
        t = a.figures["teaching"]
        sk, sm, ref = t["skeletons"], t["size_matched"], t["reference"]
        top = "".join(f'<li><span class="count">&times;{n}</span> {e(s)}</li>' for s, n in sk["top"])
        cov = [[p, c["applies"], c["present"], pct(c["rate"])] for p, c in t["coverage"].items()]
        con = t["contradictions"]
        tr, mem, stop = t["trajectory"], t["memory"], t["stop_distance"]
        return (
            _table(["sentences", "skeletons", "top-20 share"], [[
                f"{sk['sentences']:,}", approx(f"{sk['skeletons']:,}", "skeletons_relative_error" not in sk),
                approx(pct(sk["top_share"]), "count_error" not in sk)]])
            + ("" if sk["exact"] else _skeleton_note(sk))
            + f"<h4>Most common skeletons</h4><ol class=reused>{top}</ol>"
            + _table(["size-matched", "words", "distinct-1", "distinct-2", "distinct-3"], [
                ["reasoning", f"{sm['words']:,}", num(sm["distinct_1"], 3), num(sm["distinct_2"], 3),
                 num(sm["distinct_3"], 3)],
                [f"reference ({e(ref['source'])})", f"{ref['words']:,}", num(ref["distinct_1"], 3),
                 num(ref["distinct_2"], 3), num(ref["distinct_3"], 3)]])
            + _table(["part", "applies", "present", "coverage"], cov)
            + _table(["contradiction", "texts"], [[k, v] for k, v in con.items()])
            + _table(["label check", "value"], [[k, v if not isinstance(v, float) else num(v, 3)]
                                                for k, v in tr.items()])
            + _table(["stop labels (goal tasks)", "stops", "median m", "p95 m", "max m",
                      f"within {stop['view_radius_m']:.1f} m"],
                     [[", ".join(f"{k} {v}" for k, v in stop["by_task"].items()) or "none", stop["stops"],
                       num(stop["median_m"], 2), num(stop["p95_m"], 2), num(stop["max_m"], 2),
                       pct(stop["share_within"])]])
            + (f'<p class="muted">Stop distances past 4,096 distinct values: median and p95 to within '
               f'{stop["resolution_m"] / 2:.3f} m (binned).</p>' if stop["resolution_m"] else "")
            + _table(["memory (last step of each episode)", "value"],
                     [[k, v if not isinstance(v, float) else num(v, 2)] for k, v in mem.items()])
            + (f'<p class="warn">By construction: {e(t["by_construction"])}</p>' if t["by_construction"] else "")
            + '<p class="muted">Skeleton: a sentence with numbers, objects, rooms, colours, sides and lists of '
              "described things replaced by placeholders. Distinct-n over the first words of the reasoning only "
              "(it falls with corpus size; the reference is plain prose cut to at most the same count). A part "
              "applies to every think step, except visited rooms: goal tasks with a non-empty memory. The action "
              "counts when its reason names a room, object, doorway, goal or target. Stop labels: the distance "
              "from the robot at each stop to the nearest goal-category object's footprint in the rebuilt "
              "apartment (the expert stops at a view point, within the radius shown). Memory: a room noted as "
              "searched counts as revisited when a later think step is in it again after one in another room.</p>")

    return _section("teaching", "Reasoning that teaches", _columns(audits, cell))


GALLERY_PHOTOS = 24


def _gallery_section(audits: Sequence[Audit]) -> str:
    """The imagenav goal photos (the first few episodes), so a reader can judge what the reasoning compares with."""

    def cell(_: int, a: Audit) -> str:
        ds = a.dataset
        ids = heapq.nsmallest(GALLERY_PHOTOS, (ep["episode_id"] for ep in ds.episodes.stream(["episode_id", "task"])
                                               if ep["task"] == "imagenav"))
        tiles = []
        for episode_id in ids:
            photo = ds.goal_image(episode_id)
            if photo is not None:
                tiles.append(f'<figure class="frame goal"><img alt="goal photo" src="{data_uri("image/jpeg", photo)}">'
                             f"<figcaption>{e(episode_id[-12:])} · {e(ds.episodes[episode_id]['goal_category'])}"
                             "</figcaption></figure>")
        return f'<div class="frames">{"".join(tiles)}</div>' if tiles else '<p class="muted">No imagenav episodes.</p>'

    return _section("gallery", "Imagenav goal photos", _columns(audits, cell))


def _ratings_section(ratings: dict[str, Any] | None) -> str:
    if ratings is None:
        return ""
    c = ratings["confusion"]
    matrix = _table(["rater \\ filters", "kept", "dropped"],
                    [["good", c["good"]["kept"], c["good"]["dropped"]], ["bad", c["bad"]["kept"], c["bad"]["dropped"]]])
    reasons = _table(["dropped by", "raters: good", "raters: bad"],
                     [[k, v["good"], v["bad"]] for k, v in ratings["dropped_by_reason"].items()]) \
        if ratings["dropped_by_reason"] else ""
    raters = ", ".join(f"{k} ({v})" for k, v in ratings["raters"].items())
    kappa = "n/a" if ratings["kappa"] is None else f"{ratings['kappa']:.2f}"
    body = (f'<div class="cards"><div class="card"><div class="k">Raters agree with the filters</div>'
            f'<div class="v">{pct(ratings["agreement"])}</div><div class="sub">good = kept, bad = dropped; '
            f'Cohen\'s kappa {e(kappa)}</div></div><div class="card"><div class="k">Rated</div>'
            f'<div class="v">{ratings["rated"]}</div><div class="sub">{ratings["unrated"]} lines left unrated</div>'
            f'</div></div><p class="muted">Raters: {e(raters)}</p>{matrix}{reasons}')
    return _section("ratings", "Human ratings against the filters", body)


def _frames_html(a: Audit, view: AnnotationView, frames: int) -> str:
    ds = a.dataset
    history = ds.history(view.index, frames)
    tiles = []
    goal = ds.goal_image(ds.rows[view.index]["episode_id"])
    if goal is not None:
        tiles.append(f'<figure class="frame goal"><img alt="goal image" src="{data_uri("image/jpeg", goal)}">'
                     "<figcaption>goal image</figcaption></figure>")
    for i in history:
        now = i == view.index
        uri = data_uri("image/jpeg", ds.image_bytes(i))
        tiles.append(f'<figure class="frame{" now" if now else ""}"><img alt="step {ds.rows[i]["step"]}" '
                     f'src="{uri}"><figcaption>{"now" if now else "step " + str(ds.rows[i]["step"])}</figcaption>'
                     "</figure>")
    return f'<div class="frames">{"".join(tiles)}</div>'


def _sample_card(a: Audit, view: AnnotationView, frames: int) -> str:
    ds = a.dataset
    view = ds.with_text(view)
    row = ds.rows[view.index]
    episode = ds.episodes[row["episode_id"]]
    indices = ds.episode_rows(view.index)
    preset = CAMERA_PRESETS.get(episode["camera"])
    map_uri = step_map(episode["scene_seed"], ds.scenes, [ds.rows[i]["pose"] for i in indices], row["pose"],
                       row["trajectory"], episode["goal_category"], preset.hfov_deg if preset else 79.0)
    task = row["task"] + (f" / {row['task_split']}" if row["task_split"] else "")
    status = '<span class="tag good">kept</span>' if view.kept else \
        f'<span class="tag bad">dropped by {e(view.filter)}: {e(view.reason)}</span>'
    agrees = view.decision == row["expert_manoeuvre"]
    decision = (f'<span class="tag {"good" if agrees else "bad"}">decision {e(view.decision or "missing")} / '
                f'expert {e(row["expert_manoeuvre"])}</span>')
    visible = ", ".join(v.replace("_", " ") for v in row.get("visible") or []) or "nothing"
    triggers = ", ".join(t.replace("_", " ") for t in row["think_triggers"]) or "—"
    memory = row["memory"] or "(empty: nothing summarised earlier in the episode)"
    return f"""<article class="sample">
  <header><b>{e(task)}</b> · step {row["step"]} of {len(indices) - 1} · {e(row["episode_id"])} {status} {decision}
  <div class="instr">“{e(row["instruction"])}”</div>
  <div class="muted">why think here: {e(triggers)} · in view: {e(visible)} · sample {e(row["sample_id"])}</div></header>
  <div class="visual">{_frames_html(a, view, frames)}
    <figure class="map"><img alt="top-down map" src="{map_uri}"><figcaption>blue: the episode's expert path ·
    badge 1: the robot now · orange: this step's trajectory label · magenta: goal-category objects</figcaption>
    </figure></div>
  <div class="texts"><h5>Reasoning</h5><div class="text">{e(view.think or view.raw)}</div>
  <h5>Summary</h5><div class="text">{e(view.summary)}</div>
  <h5>Memory before this step</h5><div class="text mem">{e(memory)}</div></div>
</article>"""


def _samples_section(audits: Sequence[Audit], samples: Sequence[Sequence[AnnotationView]], frames: int) -> str:
    body = _columns(audits, lambda k, a: "".join(_sample_card(a, v, frames) for v in samples[k])
                    or '<p class="muted">No kept annotations to show.</p>')
    note = (f'<p class="muted">Drawn, seeded, from pools of up to {SAMPLE_POOL} kept annotations per (task, first '
            "trigger), each a uniform sample of its stratum.</p>")
    return _section("samples", f"A sample of annotated steps (last {frames} frames each)", note + body)


_APPROX_NOTE = (f'<p class="muted">&asymp;: estimated in fixed memory, as the build is past the exact limits: '
                f"distinct n-grams by HyperLogLog (relative standard error {HLL_ERROR:.2%}), distinct and "
                f"repeated texts from a uniform sample of {DISTINCT_SAMPLE:,} distinct texts (the smallest "
                "hashes).</p>")


def approx(value: str, exact: bool) -> str:
    """A figure, marked with "≈" when it is an estimate."""
    return value if exact else f"\u2248 {value}"


def _skeleton_note(sk: dict[str, Any]) -> str:
    parts = []
    if "skeletons_relative_error" in sk:
        parts.append(f"skeletons counted by HyperLogLog (relative standard error {sk['skeletons_relative_error']:.2%})")
    if "count_error" in sk:
        bound = 20 * sk["count_error"] / sk["sentences"] if sk["sentences"] else 0.0
        parts.append(f"the most common counted by heavy hitters: each count at most {sk['count_error']:,} short, "
                     f"the top-20 share at most {bound:.2%} short")
    return f'<p class="muted">&asymp;: {e("; ".join(parts))}.</p>'


def _section(anchor: str, title: str, body: str) -> str:
    return f'<section id="{anchor}"><h2>{e(title)}</h2>{body}</section>'


CSS = """
:root{--ink:#111827;--muted:#6b7280;--line:#e5e7eb;--bg:#f8fafc;--good:#15803d;--bad:#b91c1c}
*{box-sizing:border-box}body{margin:0;font:14px/1.45 system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;
color:var(--ink);background:var(--bg)}main{max-width:1240px;margin:0 auto;padding:20px 24px 60px}
h1{font-size:24px;margin:0 0 4px}h2{font-size:18px;margin:0 0 12px;padding-bottom:6px;border-bottom:1px solid
var(--line)}h4{margin:14px 0 6px;font-size:13px;color:#374151}h5{margin:8px 0 2px;font-size:12px;color:#374151;
text-transform:uppercase;letter-spacing:.04em}section{background:#fff;border:1px solid var(--line);border-radius:10px;
padding:16px 18px;margin:16px 0}.muted,.sub{color:var(--muted);font-size:12px}.meta{color:var(--muted)}
nav a{margin-right:12px;color:#2563eb;text-decoration:none;font-size:13px}
.cards{display:grid;grid-template-columns:repeat(4,1fr);gap:10px}.card{border:1px solid var(--line);
border-radius:8px;padding:10px 12px;background:#fff}.card .k{font-size:12px;color:var(--muted)}.card .v{font-size:24px;
font-weight:650;margin:2px 0}.cols{display:grid;gap:18px}.cols.n2{grid-template-columns:1fr 1fr}
.col{min-width:0;overflow-x:auto}.colhead{font-weight:600;border-left:4px solid;padding-left:8px;margin-bottom:8px}
table{border-collapse:collapse;margin:6px 0 10px;font-size:13px}th,td{padding:3px 10px;border-bottom:1px solid
var(--line);text-align:left}td.num{text-align:right;font-variant-numeric:tabular-nums}table.glance td{min-width:220px}
img.chart{max-width:100%;display:block;margin:4px 0}
.row{display:flex;flex-wrap:wrap;gap:8px 36px;align-items:flex-start}.row>div{max-width:560px}
.ok{color:var(--good)}.warn{color:var(--bad)}
.tag{display:inline-block;font-size:11px;padding:1px 7px;border-radius:9px;margin-left:4px;white-space:nowrap}
.tag.good{background:#dcfce7;color:var(--good)}.tag.bad{background:#fee2e2;color:var(--bad)}
.text{white-space:pre-wrap;overflow-wrap:anywhere;background:#f9fafb;border:1px solid var(--line);border-radius:6px;
padding:6px 9px;font-size:13px}.text.small{font-size:12px}.text.mem{color:#374151;font-size:12px}.drop{margin:6px 0}
ol.reused{padding-left:20px;font-size:12px}ol.reused .count{font-weight:600;color:var(--bad)}
.sample{border:1px solid var(--line);border-radius:8px;padding:12px;margin:0 0 14px}.instr{font-size:15px;margin:4px 0}
.visual{display:flex;flex-wrap:wrap;gap:12px;align-items:flex-start;margin:8px 0}.frames{display:flex;flex-wrap:wrap;
gap:6px;max-width:690px}figure{margin:0}.frame img{width:128px;height:128px;display:block;border-radius:4px;
border:2px solid transparent}.frame.now img{border-color:#2563eb}
.frame.goal img{border-color:#ec4899}.frame figcaption,.map figcaption{font-size:11px;
color:var(--muted);text-align:center}.map img{max-width:440px;width:100%;display:block;border-radius:4px}
.map{max-width:440px}.funnel{font-size:14px}code{background:#f3f4f6;padding:0 4px;border-radius:3px}
"""


def render(audits: Sequence[Audit], samples: Sequence[Sequence[AnnotationView]], frames: int,
           ratings: dict[str, Any] | None = None) -> str:
    """The whole page for one dataset, or two side by side."""
    names = " vs ".join(a.dataset.name for a in audits)
    meta = "".join(
        f'<div class="meta"><b style="color:{COLOURS[k % 2]}">{"AB"[k] + ": " if len(audits) > 1 else ""}</b>'
        f"{e(a.dataset.root)} · annotator {e(a.dataset.annotator)} · content hash "
        f"{e(a.figures['dataset']['content_hash'][:16])}</div>"
        for k, a in enumerate(audits))
    figures = {"datasets": [a.figures for a in audits], "ratings": ratings}
    payload = json.dumps(figures, sort_keys=True, default=str)
    payload = payload.replace("&", "\\u0026").replace("<", "\\u003c").replace(">", "\\u003e")
    links = " ".join(f'<a href="#{k}">{e(t)}</a>' for k, t in (
        ("counts", "counts"), ("think", "goals & think ratio"), ("drops", "drops"), ("agreement", "agreement"),
        ("lengths", "lengths"), ("diversity", "diversity"), ("grounding", "grounding"), ("teaching", "teaching"),
        *((("ratings", "ratings"),) if ratings else ()), ("samples", "samples")))
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<meta http-equiv="Content-Security-Policy" content="{CSP}">
<meta name="viewport" content="width=device-width,initial-scale=1">
<title>navdata audit: {e(names)}</title><style>{CSS}</style></head>
<body><main>
<h1>Annotation audit: {e(names)}</h1>{meta}<nav>{links}</nav>
{_section("glance", "At a glance", _glance(audits))}
{_ratings_section(ratings)}
{_counts_section(audits)}
{_drops_section(audits)}
{_text_section(audits)}
{_teaching_section(audits)}
{_gallery_section(audits)}
{_samples_section(audits, samples, frames)}
<script type="application/json" id="{FIGURES_ID}">{payload}</script>
</main></body></html>
"""
