"""`navdata audit` on real builds: figures against values recomputed here from the Parquet shards and ledger,
escaping of model text, rendering in a real headless Chromium, comparison, and the rater round trip.

Dataset A is a real build whose tight length filters drop a good share of annotations. Dataset B is a copy of A
whose kept reasoning was rewritten in its shards (an injected `<script>`, a named refrigerator, flipped decisions,
a reused text), as a faulty annotator would write them, so every figure has something non-trivial to find.
"""

from __future__ import annotations

import base64
import json
import math
import re
import shutil
import statistics
import subprocess
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from test_build import TINY

from annotators.records import named_categories
from navdata.audit.dataset import audit, distinct_n, read_build, repetition
from navdata.build import build
from navdata.cli import main
from navdata.recipe import parse_recipe
from sim.layout import SceneConfig, generate_layout

RECIPE = TINY | {
    "name": "audit-tiny",
    # tight length bounds so this build really drops annotations
    "filters": ["format", {"name": "think_length", "options": {"min_chars": 60, "max_chars": 430}},
                {"name": "summary_length", "options": {"min_chars": 95}}, "grounding", "goal_consistency",
                "expert_agreement"],
    "work": {"episodes_per_unit": 2, "annotation_batch": 2},
}
SCRIPT = "<script>alert(1)</script>"
ESCAPED = "&lt;script&gt;alert(1)&lt;/script&gt;"
FLIP = {"forward": "turn left", "turn left": "turn right", "turn right": "forward", "wait": "forward",
        "stop": "forward"}
_DECISION = re.compile(r"decision\s*:\s*(forward|turn left|turn right|wait|stop)\b", re.IGNORECASE)
_FIGURES = re.compile(r'<script type="application/json" id="audit-figures">(.*?)</script>', re.DOTALL)


def _rewrite(text: str, k: int) -> str:
    """What the faulty annotator of dataset B wrote for the k-th kept annotation."""
    if k % 3 == 0:
        text += " I also notice a refrigerator."
    if k % 4 == 1:
        text = _DECISION.sub(lambda m: f"Decision: {FLIP[m.group(1).lower()]}", text)
    return f"{text} {SCRIPT}"


def _craft_copy(source: Path, target: Path) -> None:
    shutil.copytree(source, target)
    manifest = json.loads((target / "manifest.json").read_text())
    manifest["name"] = "audit-tiny-crafted"
    (target / "manifest.json").write_text(json.dumps(manifest))
    k, first_cot = 0, None
    for shard in sorted((target / "data").glob("*.parquet")):
        table = pq.read_table(shard)
        cots = table.column("cot").to_pylist()
        for i, think in enumerate(table.column("think").to_pylist()):
            if think:
                cots[i] = _rewrite(cots[i], k)
                first_cot = first_cot or cots[i]
                if k in (2, 5):  # the same reasoning reused at two more steps
                    cots[i] = first_cot
                k += 1
        table = table.set_column(table.schema.get_field_index("cot"), "cot", pa.array(cots, pa.string()))
        pq.write_table(table, shard)


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("audit")
    build(parse_recipe(RECIPE), root / "a", progress=False)
    _craft_copy(root / "a", root / "b")
    return root / "a", root / "b"


@pytest.fixture(scope="module")
def report(built: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("report") / "report.html"
    assert main(["audit", str(built[1]), "--out", str(out), "--sample", "3", "--compare", str(built[0])]) == 0
    return out


def _figures(html: str) -> dict[str, Any]:
    return json.loads(_FIGURES.search(html).group(1))


# --- independent recomputation --------------------------------------------------------------------------------
def _steps(d: Path) -> list[dict[str, Any]]:
    rows = []
    for shard in sorted((d / "data").glob("*.parquet")):
        rows += pq.read_table(shard, columns=["sample_id", "episode_id", "step", "task", "split", "think", "cot",
                                               "summary", "memory", "instruction", "visible", "expert_manoeuvre",
                                               "cot_dropped_reason"]).to_pylist()
    return rows


def _goal(d: Path) -> dict[str, dict[str, Any]]:
    rows = []
    for shard in sorted((d / "episodes").glob("*.parquet")):
        rows += pq.read_table(shard, columns=["episode_id", "goal_category", "goal_description"]).to_pylist()
    return {r["episode_id"]: r for r in rows}


def _ngrams(texts: list[str], n: int) -> float:
    grams = [tuple(t[i:i + n]) for t in (re.findall(r"[a-z0-9]+(?:'[a-z]+)?", x.lower()) for x in texts)
             for i in range(len(t) - n + 1)]
    return len(set(grams)) / len(grams)


def _decision(text: str) -> str | None:
    found = _DECISION.findall(text)
    return found[-1].lower() if found else None


def _response_think(response: str) -> str:
    return response.split("<think>", 1)[1].split("</think>", 1)[0].strip()


def _response_summary(response: str) -> str:
    return response.split("<summary>", 1)[1].split("</summary>", 1)[0].strip()


def recompute(d: Path) -> dict[str, Any]:
    rows, goals = _steps(d), _goal(d)
    ledger = [json.loads(line) for line in (d / "ledger/drops.jsonl").read_text().splitlines()]
    kept = [r for r in rows if r["think"]]
    by_id = {r["sample_id"]: r for r in rows}
    annotated = [(r, r["cot"], r["summary"]) for r in kept]
    annotated += [(by_id[x["sample_id"]], _response_think(x["response"]), _response_summary(x["response"]))
                  for x in ledger]
    episodes: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        episodes[r["episode_id"]].append(r)

    def ungrounded(row: dict[str, Any], think: str, summary: str) -> tuple[int, int]:
        seen = {c for r in episodes[row["episode_id"]] if r["step"] <= row["step"] for c in r["visible"]}
        goal = goals[row["episode_id"]]
        told = named_categories(f"{row['instruction']} {goal['goal_description']} {goal['goal_category']} "
                                f"{row['memory']}")
        named = named_categories(f"{think} {summary}")
        return len(named), len(named - seen - told)

    grounding = [ungrounded(*a) for a in annotated]
    kept_grounding = [ungrounded(r, r["cot"], r["summary"]) for r in kept]
    counts = Counter(r["task"] for r in rows)
    return {
        "steps": len(rows),
        "tasks": {t: {"steps": n, "episodes": len({r["episode_id"] for r in rows if r["task"] == t}),
                      "think_ratio": sum(r["think"] for r in rows if r["task"] == t) / n} for t, n in counts.items()},
        "goal_episodes": Counter(goals[e]["goal_category"] for e in episodes),
        "think_ratio": len(kept) / len(rows),
        "episode_think_median": statistics.median(sum(r["think"] for r in e) / len(e) for e in episodes.values()),
        "drops": Counter((x["filter"], x["reason"]) for x in ledger),
        "shard_drops": Counter(r["cot_dropped_reason"] for r in rows if r["cot_dropped_reason"]),
        "cot_mean": statistics.fmean(len(r["cot"]) for r in kept),
        "cot_median": statistics.median(len(r["cot"]) for r in kept),
        "summary_mean": statistics.fmean(len(r["summary"]) for r in kept),
        "distinct": {n: _ngrams([r["cot"] for r in kept], n) for n in (1, 2, 3)},
        "repeated": sum(c for c in Counter(" ".join(r["cot"].lower().split()) for r in kept).values() if c > 1)
        / len(kept),
        "agreement_all": sum(_decision(t) == r["expert_manoeuvre"] for r, t, _ in annotated) / len(annotated),
        "agreement_kept": sum(_decision(r["cot"]) == r["expert_manoeuvre"] for r in kept) / len(kept),
        "ungrounded_all": sum(u for _, u in grounding) / sum(n for n, _ in grounding),
        "ungrounded_kept": sum(u for _, u in kept_grounding) / sum(n for n, _ in kept_grounding),
    }


def _check_figures(f: dict[str, Any], want: dict[str, Any]) -> None:
    assert f["dataset"]["steps"] == want["steps"]
    for task, expected in want["tasks"].items():
        got = f["counts"]["tasks"][task]
        assert (got["steps"], got["episodes"]) == (expected["steps"], expected["episodes"])
        assert got["think_ratio"] == pytest.approx(expected["think_ratio"])
    assert {k: v["episodes"] for k, v in f["counts"]["goal_categories"].items()} == dict(want["goal_episodes"])
    assert f["think"]["ratio"] == pytest.approx(want["think_ratio"])
    assert f["think"]["episode_ratio"]["median"] == pytest.approx(want["episode_think_median"])
    assert {(x["filter"], x["reason"]): x["count"] for x in f["drops"]["by_reason"]} == dict(want["drops"])
    assert f["drops"]["shards_agree"] == (Counter(r for _, r in want["drops"].elements()) == want["shard_drops"])
    assert f["lengths"]["cot_chars"]["mean"] == pytest.approx(want["cot_mean"])
    assert f["lengths"]["cot_chars"]["median"] == pytest.approx(want["cot_median"])
    assert f["lengths"]["summary_chars"]["mean"] == pytest.approx(want["summary_mean"])
    for n in (1, 2, 3):
        assert f["diversity"]["cot"][f"distinct_{n}"] == pytest.approx(want["distinct"][n])
    assert f["repetition"]["cot"]["rate"] == pytest.approx(want["repeated"])
    assert f["agreement"]["all"]["rate"] == pytest.approx(want["agreement_all"])
    assert f["agreement"]["kept"]["rate"] == pytest.approx(want["agreement_kept"])
    assert f["grounding"]["all"]["object_rate"] == pytest.approx(want["ungrounded_all"])
    assert f["grounding"]["kept"]["object_rate"] == pytest.approx(want["ungrounded_kept"])


# --- the tests ----------------------------------------------------------------------------------------------------
def test_text_measures_on_hand_worked_examples() -> None:
    assert distinct_n(["a b a b"], 1) == pytest.approx(2 / 4)
    assert distinct_n(["a b a b"], 2) == pytest.approx(2 / 3)  # "a b", "b a", "a b"
    assert distinct_n(["a b", "c"], 3) == 0.0  # no trigrams at all
    reuse = repetition(["Go left.", "go  LEFT.", "Stop.", "Turn."])
    assert (reuse["repeated"], reuse["rate"], reuse["top"]) == (2, 0.5, [["Go left.", 2]])


def test_figures_match_values_recomputed_from_the_shards(built: tuple[Path, Path], report: Path) -> None:
    a, b = built
    shown = _figures(report.read_text())["datasets"]
    for d, figures in ((b, shown[0]), (a, shown[1])):
        want = recompute(d)
        _check_figures(figures, want)
        _check_figures(audit(read_build(d)).figures, want)
    real, crafted = recompute(a), recompute(b)
    assert real["drops"] and sum(real["drops"].values()) >= 5, "the tight length filters must bite"
    assert {r for _, r in real["drops"]} >= {"think_too_long"}
    assert real["agreement_kept"] == 1.0 and real["ungrounded_kept"] == 0.0  # what the filters guarantee
    assert crafted["agreement_kept"] < 0.9 and crafted["ungrounded_kept"] > 0.0 and crafted["repeated"] > 0.0


def test_report_is_self_contained_and_escapes_model_text(built: tuple[Path, Path], report: Path) -> None:
    html = report.read_text()
    assert SCRIPT not in html and "alert(1)</script>" not in html
    assert ESCAPED in html  # shown, as text
    assert re.findall(r"<script\b[^>]*>", html) == ['<script type="application/json" id="audit-figures">']
    assert "default-src 'none'" in html  # and the page forbids scripts anyway
    assert not re.search(r'(?:src|href)="(?!data:|#)', html), "everything is embedded"
    frames = re.findall(r'src="data:image/jpeg;base64,([^"]+)"', html)
    assert len(frames) >= 2 * 3, "frames of three sampled steps per dataset"
    shard_jpegs = {row["image"]["bytes"] for d in built for shard in sorted((d / "data").glob("*.parquet"))
                   for row in pq.read_table(shard, columns=["image"]).to_pylist()}
    shard_jpegs |= {row["goal_image"]["bytes"] for shard in sorted((built[1] / "episodes").glob("*.parquet"))
                    for row in pq.read_table(shard, columns=["goal_image"]).to_pylist() if row["goal_image"]}
    assert all(base64.b64decode(f) in shard_jpegs for f in frames), "the frames are the shards' own JPEGs"
    maps = re.findall(r'alt="top-down map" src="data:image/png;base64,([^"]+)"', html)
    assert len(maps) == 6
    plan = cv2.imdecode(np.frombuffer(base64.b64decode(maps[0]), np.uint8), cv2.IMREAD_COLOR)
    assert plan.shape[0] > 150 and plan.shape[1] > 150 and plan.std() > 20
    # the maps rebuild each apartment from its seed: the recorded expert poses all lie inside its rooms
    recipe = parse_recipe(RECIPE).scenes
    scenes = SceneConfig(recipe.min_rooms, recipe.max_rooms, recipe.room_min_size, recipe.room_max_size)
    episodes = pq.read_table(next((built[0] / "episodes").glob("*.parquet")), columns=["episode_id", "scene_seed"])
    seeds = dict(zip(*episodes.to_pydict().values(), strict=True))
    poses = [r for r in pq.read_table(next((built[0] / "data").glob("*.parquet")), columns=["episode_id", "pose"])
             .to_pylist() if r["episode_id"] in seeds]
    first = poses[0]["episode_id"]
    layout = generate_layout(seeds[first], scenes)
    assert all(layout.room_at(p["pose"]["x"], p["pose"]["y"]) for p in poses if p["episode_id"] == first)


def test_report_renders_in_headless_chromium(built: tuple[Path, Path], tmp_path: Path) -> None:
    chromium = shutil.which("chromium")
    assert chromium, "Debian's chromium is needed (scripts/setup.sh installs it)"
    out = tmp_path / "single.html"
    assert main(["audit", str(built[0]), "--out", str(out), "--sample", "1", "--frames", "2"]) == 0
    shot = tmp_path / "shot.png"
    subprocess.run([chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                    "--disable-background-networking", "--disable-component-update", "--disable-sync",
                    f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}", "--window-size=1280,6000",
                    out.resolve().as_uri()], check=True, capture_output=True, timeout=120)
    page = cv2.imread(str(shot), cv2.IMREAD_COLOR)
    assert page is not None and page.shape[:2] == (6000, 1280)
    assert page.std() > 20, "a blank page"
    # the first sample's step frame is drawn at 128 x 128 CSS pixels: find it in the screenshot
    first = re.search(r'alt="step \d+" src="data:image/jpeg;base64,([^"]+)"', out.read_text()).group(1)
    frame = cv2.imdecode(np.frombuffer(base64.b64decode(first), np.uint8), cv2.IMREAD_COLOR)
    template = cv2.resize(frame, (124, 124), interpolation=cv2.INTER_LINEAR)  # inside its 2 px border
    scores = cv2.matchTemplate(page, template, cv2.TM_CCOEFF_NORMED)
    assert scores.max() > 0.8, f"the first frame is not rendered (best match {scores.max():.2f})"
    y, x = np.unravel_index(scores.argmax(), scores.shape)  # the scores' shape: the page's is wider
    region = page[y : y + 124, x : x + 124].reshape(-1, 3)
    assert len(np.unique(region // 16, axis=0)) > 10, "the frame region holds an image, not a flat fill"


def test_compare_sets_the_same_steps_side_by_side(built: tuple[Path, Path], report: Path) -> None:
    html = report.read_text()
    assert html.count('class="colhead"') >= 8  # each section has a column per dataset
    assert "A: audit-tiny-crafted" in html and "B: audit-tiny (" in html
    samples = re.findall(r"sample ([0-9a-f]{20})</div>", html)
    assert len(samples) == 6 and samples[:3] == samples[3:], "B shows the steps sampled from A"


def test_rater_round_trip(built: tuple[Path, Path], tmp_path: Path) -> None:
    a = built[0]
    sample = tmp_path / "sample.jsonl"
    assert main(["audit", str(a), "--export-sample", "10", "--out", str(sample), "--seed", "3"]) == 0
    lines = [json.loads(line) for line in sample.read_text().splitlines()]
    assert len(lines) == 10 and len({x["sample_id"] for x in lines}) == 10
    assert all(x["verdict"] is None and x["frames"][-1].startswith("data:image/jpeg;base64,") for x in lines)
    assert all(x["reasoning"] and x["expert_manoeuvre"] for x in lines)
    assert not {"kept", "reason", "filter", "think", "cot_dropped_reason"} & set(lines[0]), "raters judge blind"
    status = {r["sample_id"]: r["cot_dropped_reason"] or "kept" for r in _steps(a)}
    assert 0 < sum(status[x["sample_id"]] != "kept" for x in lines) <= 5, "dropped ones are in the sample too"
    for i, x in enumerate(lines):  # a rater who agrees with the filters except on every third line
        x["verdict"] = ("good" if status[x["sample_id"]] == "kept" else "bad") if i % 3 else \
            ("bad" if status[x["sample_id"]] == "kept" else "good")
        x["rater"] = f"rater{i % 2}"
    lines[-1]["verdict"] = None  # left unrated
    rated = tmp_path / "rated.jsonl"
    rated.write_text("".join(json.dumps(x) + "\n" for x in lines))
    out = tmp_path / "rated.html"
    assert main(["audit", str(a), "--out", str(out), "--import-ratings", str(rated), "--sample", "1"]) == 0
    ratings = _figures(out.read_text())["ratings"]
    want = Counter((x["verdict"], "kept" if status[x["sample_id"]] == "kept" else "dropped") for x in lines[:-1])
    assert ratings["confusion"] == {v: {d: want[v, d] for d in ("kept", "dropped")} for v in ("good", "bad")}
    agree = want["good", "kept"] + want["bad", "dropped"]
    assert ratings["agreement"] == pytest.approx(agree / 9) and (ratings["rated"], ratings["unrated"]) == (9, 1)
    assert "Human ratings against the filters" in out.read_text()
    # the same rater rating a sample again corrects the first verdict: still 9 ratings, the later one counts
    again = dict(lines[0], verdict="bad" if lines[0]["verdict"] == "good" else "good")
    rated.write_text(rated.read_text() + json.dumps(again) + "\n")
    assert main(["audit", str(a), "--out", str(out), "--import-ratings", str(rated), "--sample", "1"]) == 0
    recounted = _figures(out.read_text())["ratings"]
    assert (recounted["rated"], recounted["unrated"]) == (9, 1)
    assert sum(n for row in recounted["confusion"].values() for n in row.values()) == 9


def _fails_with_one_line(argv: list[str], capsys: pytest.CaptureFixture[str], needle: str) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err and needle in err, err


def test_bad_input_is_one_line_and_exit_2(built: tuple[Path, Path], tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    out = str(tmp_path / "r.html")
    _fails_with_one_line(["audit", str(tmp_path / "nope"), "--out", out], capsys, "no such directory")
    (tmp_path / "empty").mkdir()
    _fails_with_one_line(["audit", str(tmp_path / "empty"), "--out", out], capsys, "not a navdata build")
    _fails_with_one_line(["audit", str(built[0]), "--out", str(tmp_path / "r.txt")], capsys, "must end in .html")
    _fails_with_one_line(["audit", str(built[0]), "--out", str(tmp_path / "no" / "r.html")], capsys,
                         "does not exist")
    step = next(r for r in _steps(built[0]) if r["think"])
    bad = {"not json": "{oops\n", "a verdict outside good/bad": json.dumps({"sample_id": step["sample_id"],
                                                                          "verdict": "meh"}) + "\n",
           "another dataset's sample": json.dumps({"sample_id": "0" * 20, "verdict": "good"}) + "\n",
           "nothing rated": json.dumps({"sample_id": step["sample_id"], "verdict": None}) + "\n"}
    bad["nested too deeply"] = "[" * 200_000 + "\n"
    needles = ["not a JSON line", "verdict must be one of", "is not an annotation of", "no rated lines",
               "not a JSON line"]
    for k, (text, needle) in enumerate(zip(bad.values(), needles, strict=True)):
        path = tmp_path / f"bad{k}.jsonl"
        path.write_text(text)
        _fails_with_one_line(["audit", str(built[0]), "--out", out, "--import-ratings", str(path)], capsys, needle)
    _fails_with_one_line(["audit", str(built[0]), "--out", out, "--import-ratings", str(tmp_path / "none.jsonl")],
                         capsys, "ratings file not found")
    broken = tmp_path / "broken"
    shutil.copytree(built[0], broken)
    next((broken / "data").glob("*.parquet")).write_bytes(b"not parquet")
    _fails_with_one_line(["audit", str(broken), "--out", out], capsys, "cannot read Parquet")
    assert not Path(out).exists(), "nothing written on failure"


def test_shards_without_the_visible_column_still_audit(built: tuple[Path, Path], tmp_path: Path) -> None:
    old = tmp_path / "old"
    shutil.copytree(built[0], old)
    for shard in (old / "data").glob("*.parquet"):
        table = pq.read_table(shard)
        pq.write_table(table.drop_columns(["visible"]), shard)
    result = audit(read_build(old))
    assert result.figures["grounding"] is None
    assert result.figures["think"] == audit(read_build(built[0])).figures["think"]
    out = tmp_path / "old.html"
    assert main(["audit", str(old), "--out", str(out), "--sample", "0"]) == 0
    assert "rebuild to audit grounding" in out.read_text()


def test_teaching_figures_match_values_recomputed_from_the_shards(built: tuple[Path, Path]) -> None:
    from navdata.audit.text import skeleton

    a, _ = built
    texts = [r["cot"] for f in sorted((a / "data").glob("*.parquet"))
             for r in pq.read_table(f, columns=["think", "cot"]).to_pylist() if r["think"]]
    figures = audit(read_build(a)).figures["teaching"]
    sentences = [s for t in texts for s in re.split(r"(?<=[.!?])\s+", t.strip()) if s]
    counts = Counter(skeleton(s) for s in sentences)
    assert figures["skeletons"]["sentences"] == len(sentences)
    assert figures["skeletons"]["skeletons"] == len(counts)
    top = sum(n for _, n in counts.most_common(20))
    assert figures["skeletons"]["top_share"] == pytest.approx(top / len(sentences))
    budget, grams = 8710, {1: [], 2: [], 3: []}
    for text in texts:
        tokens = re.findall(r"[a-z0-9]+(?:'[a-z]+)?", text.lower())[:budget]
        budget -= len(tokens)
        for n in grams:
            grams[n] += [tuple(tokens[i : i + n]) for i in range(len(tokens) - n + 1)]
        if budget == 0:
            break
    assert figures["size_matched"]["words"] == 8710 - budget
    for n, found in grams.items():
        assert figures["size_matched"][f"distinct_{n}"] == pytest.approx(len(set(found)) / len(found))
    assert figures["reference"]["words"] > 0 and figures["by_construction"]  # privileged: the note is there


def test_rows_stream_by_row_group_and_match_the_shards(built: tuple[Path, Path]) -> None:
    rows = read_build(built[0]).rows
    want = [r for f in sorted((built[0] / "data").glob("*.parquet"), key=lambda p: (
        ("train", "val", "test").index(p.name.split("-")[0]), p.name))
            for r in pq.read_table(f, columns=["sample_id", "cot", "memory"]).to_pylist()]
    assert len(rows) == len(want) and len(rows._groups) > len(list((built[0] / "data").glob("*.parquet")))
    assert [(r["sample_id"], r["cot"], r["memory"]) for r in rows] == [tuple(w.values()) for w in want]
    for i in (len(want) - 1, 0, len(want) // 2, -1):  # random access, across row groups and back
        assert rows[i]["sample_id"] == want[i]["sample_id"]
    with pytest.raises(IndexError):
        rows[len(want)]


def _stop_distance(layout: Any, category: str, pose: dict[str, float]) -> float:
    return min(math.hypot(max(i.footprint.x0 - pose["x"], 0, pose["x"] - i.footprint.x1),
                          max(i.footprint.y0 - pose["y"], 0, pose["y"] - i.footprint.y1))
               for i in layout.instances if i.category == category)


def test_stop_distances_against_the_rebuilt_apartments(built: tuple[Path, Path], tmp_path: Path) -> None:
    a = tmp_path / "a"
    shutil.copytree(built[0], a)
    manifest = json.loads((a / "manifest.json").read_text())
    scenes = manifest["recipe"]["scenes"]
    config = SceneConfig(scenes["min_rooms"], scenes["max_rooms"], scenes["room_min_size"], scenes["room_max_size"])
    episodes = {r["episode_id"]: r for f in sorted((a / "episodes").glob("*.parquet"))
                for r in pq.read_table(f, columns=["episode_id", "scene_seed", "goal_category"]).to_pylist()}
    moved = None
    for shard in sorted((a / "data").glob("*.parquet")):  # one stop label moved out of the flat: it ends short
        table = pq.read_table(shard)
        poses, stops, tasks = (table.column(c).to_pylist() for c in ("pose", "stop", "task"))
        k = next((i for i, (s, t) in enumerate(zip(stops, tasks, strict=True)) if s and t != "track"), None)
        if moved is None and k is not None:
            poses[k] = {**poses[k], "x": poses[k]["x"] + 50.0}
            moved = k
            table = table.set_column(table.schema.get_field_index("pose"), "pose",
                                     pa.array(poses, table.schema.field("pose").type))
            pq.write_table(table, shard)
    distances = []
    for shard in sorted((a / "data").glob("*.parquet")):
        for r in pq.read_table(shard, columns=["episode_id", "task", "stop", "pose"]).to_pylist():
            if r["stop"] and r["task"] != "track":
                e = episodes[r["episode_id"]]
                distances.append(_stop_distance(generate_layout(int(e["scene_seed"]), config), e["goal_category"],
                                                r["pose"]))
    got = audit(read_build(a)).figures["teaching"]["stop_distance"]
    assert moved is not None and got["stops"] == len(distances) > 1
    assert got["median_m"] == pytest.approx(statistics.median(distances))
    assert got["max_m"] == pytest.approx(max(distances)) and max(distances) > 2.0
    assert got["beyond_view_radius"] == sum(d > 1.0 for d in distances) >= 1


def test_a_ledger_joined_in_several_blocks_gives_the_same_figures(built: tuple[Path, Path],
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    import navdata.audit.dataset as dataset

    whole = audit(read_build(built[0])).figures
    monkeypatch.setattr(dataset, "LEDGER_BLOCK", 5)  # 24 drops: five blocks, five passes over the rows
    blocks = audit(read_build(built[0])).figures
    assert whole["drops"]["dropped"] >= 20 and math.ceil(whole["drops"]["dropped"] / 5) > 1
    for key in ("drops", "agreement", "grounding"):
        assert blocks[key] == whole[key]
