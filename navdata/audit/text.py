"""Figures that tell whether reasoning teaches or templates: sentence skeletons, size-matched distinct-n, the
paper's four parts, and self-contradictions. They read only the text and the row (never the annotator's facts), so
they judge any annotator alike.
"""

from __future__ import annotations

import math
import re
from collections import Counter
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from annotators.records import OBJECT_VOCABULARY
from filters.consistency import contradictions

SIZE_MATCHED_WORDS = 8710  # the count: the first 8,710 words of reasoning
REFERENCE_TEXT = Path(__file__).resolve().parents[2] / "README.md"  # plain technical prose, for scale
_TOKEN = re.compile(r"[a-z0-9]+(?:'[a-z]+)?")
_SENTENCE = re.compile(r"(?<=[.!?])\s+")
_COLOURS = ("red", "blue", "green", "yellow", "white", "black", "gray", "grey", "orange", "purple", "pink", "brown",
            "beige", "teal", "navy", "cream", "olive")
# room types in the words they go by ("lounge" for a living room), so that a synonym is a slot, not a new skeleton
_ROOMS = ("living room", "sitting room", "lounge", "kitchen", "bedroom", "bathroom", "washroom", "office", "study",
          "corridor", "hallway", "hall", "room")
_PLACEHOLDERS = (
    (re.compile(r"\b\d+(?:\.\d+)?\b"), "NUM"),
    (re.compile(r"\b(?:" + "|".join(sorted(map(re.escape, OBJECT_VOCABULARY), key=len, reverse=True))
                + r")(?:e?s)?\b"), "OBJ"),
    (re.compile(r"\b(?:" + "|".join(_ROOMS) + r")s?(?: NUM)?\b"), "ROOM"),
    (re.compile(r"\b(?:" + "|".join(_COLOURS) + r")\b"), "COLOUR"),
    (re.compile(r"\b(?:on the left|on the right|on my left|on my right|to my left|to my right|ahead)\b"), "SIDE"),
    # a list of described things is one slot, however long: "a COLOUR OBJ SIDE, a OBJ and a COLOUR OBJ" -> THINGS
    (re.compile(r"\b(?:an?|the) (?:COLOUR )?(?:OBJ|person)(?: in (?:COLOUR ?)+)?(?: SIDE)?(?: in the ROOM)?"), "THING"),
    (re.compile(r"THING(?:(?:, | and |, and )THING)+"), "THINGS"),
)


def words(text: str) -> list[str]:
    return _TOKEN.findall(text.lower())


def sentences(text: str) -> list[str]:
    return [s for s in _SENTENCE.split(text.strip()) if s]


def skeleton(sentence: str) -> str:
    """A sentence with its numbers, objects, rooms and colours replaced by placeholders (what a template fixes)."""
    out = " ".join(sentence.lower().split())
    for pattern, name in _PLACEHOLDERS:
        out = pattern.sub(name, out)
    return out


def skeleton_figures(texts: Iterable[str], top: int = 20) -> dict[str, Any]:
    """How many sentence skeletons the texts use, and the share of sentences the `top` most common cover."""
    counts = Counter(skeleton(s) for t in texts for s in sentences(t))
    total = sum(counts.values())
    most = counts.most_common(top)
    return {"sentences": total, "skeletons": len(counts),
            "top_share": sum(n for _, n in most) / total if total else 0.0,
            "top": [[s, n] for s, n in most[:10]]}


def size_matched_distinct(texts: Iterable[str], n_words: int = SIZE_MATCHED_WORDS) -> dict[str, Any]:
    """Distinct-1/2/3 over the first `n_words` words (texts in order, n-grams within a text): distinct-n falls with
    corpus size, so only figures over the same word count compare."""
    grams: dict[int, Counter[tuple[str, ...]]] = {n: Counter() for n in (1, 2, 3)}
    used = 0
    for text in texts:
        tokens = words(text)[: n_words - used]
        used += len(tokens)
        for n, counter in grams.items():
            counter.update(tuple(tokens[i : i + n]) for i in range(len(tokens) - n + 1))
        if used >= n_words:
            break
    return {"words": used, **{f"distinct_{n}": (len(c) / sum(c.values()) if c else 0.0) for n, c in grams.items()}}


def reference_distinct(n_words: int = SIZE_MATCHED_WORDS) -> dict[str, Any]:
    """The same figure for plain prose (the project README), as a yardstick; its word count is stated."""
    text = REFERENCE_TEXT.read_text() if REFERENCE_TEXT.is_file() else ""
    return {"source": REFERENCE_TEXT.name, **size_matched_distinct(
        [re.sub(r"`[^`]*`|[#|*\-]", " ", p) for p in text.split("\n\n")], n_words)}


# --- the paper's four parts ------------------------------------------------------------------------------------
_PERCEPTION = re.compile(r"\b(see|seen|view|frame|sight|visible|notice|spot|in front of me|ahead of me|"
                         r"on my (left|right)|shows?)\b")
_DECOMPOSITION = re.compile(r"\b(usually|often|typically|tends? to|likely|likeliest|most (homes|flats|apartments)|"
                            r"normally|more often than not|i'?d look for|i would look for|best place|experience says|"
                            r"(goes|lives) in|first\b.*\bthen|"
                            r"subgoals?|to follow well|following here|above all|first(?=,)|usual layout|common sense|"
                            r"expect|bet on|belongs|rarely|seldom|deserves|"
                            r"gain little|win little|poor bet|"
                            r"plan|step one|two (parts|things)|all that is left|search is over|once i|any room|"
                            r"no telling|probably|best guess|odds are|chances are|start with|when i look for|"
                            r"mostly|mainly|turns up|shows up|two jobs|two things|what matters|"
                            r"the point (now|here) is|such a room|wrong kind of room|right room type|do not expect|"
                            r"suggests)\b")
_VISITED = re.compile(
    r"\b(already|searched|checked|ruled out|rules? out|visited|unvisited|unexplored|been (in|through|anywhere)|"
    r"been (searched|visited)|not (yet )?(searched|checked|visited|been)|haven't|"
    r"have not (looked|searched|been|checked)|"
    r"still open|left to see|came (in|through|here|from)|(passed|went) through|where i started|i was in|entered|"
    r"got here from|left behind|route so far|reached this room after|behind me|have yet to|left to explore|"
    r"unsearched|waiting to be searched|not seen yet|started|began|(begins|starts) here|crossed)\b")
_ACTION_GROUND = re.compile(r"\b(door(way)?s?|exit|opening|threshold|goal|target|person|one i (follow|am after)|"
                            r"photo|" + "|".join(_ROOMS) + "|"
                            + "|".join(sorted(map(re.escape, OBJECT_VOCABULARY), key=len, reverse=True))
                            + r")\b")
_DECISION = re.compile(r"decision\s*:", re.IGNORECASE)


def four_parts(text: str) -> dict[str, bool]:
    """Which of perception, task decomposition, visited-location assessment and a scene-tied next action a text
    has. The action counts only when the sentence just before "Decision:" refers to the scene (a room, object,
    doorway, goal or target), not a reason that fits any step ("The path continues straight ahead.")."""
    low = text.lower()
    return {"perception": bool(_PERCEPTION.search(low)), "decomposition": bool(_DECOMPOSITION.search(low)),
            "visited": bool(_VISITED.search(low)), "action": bool(_ACTION_GROUND.search(_action_reason(text)))}


def _action_reason(text: str) -> str:
    """The reason given for the decision: on the decision line after the manoeuvre ("Decision: turn left, toward
    the kitchen."), else the sentence just before that line."""
    parts = sentences(text)
    at = next((i for i in range(len(parts) - 1, -1, -1) if _DECISION.search(parts[i])), None)
    if at is None:
        return ""
    _, _, after = _DECISION.split(parts[at], 1)[1].partition(",")
    return (after or (parts[at - 1] if at else "")).lower()




def applicable_parts(row: dict[str, Any]) -> tuple[str, ...]:
    """Where each part applies: visited rooms only once the episode has memory, and not while tracking."""
    parts = ["perception", "decomposition", "action"]
    if row["task"] != "track" and row.get("memory"):
        parts.append("visited")
    return tuple(parts)


def coverage(items: Sequence[tuple[str, dict[str, Any]]]) -> dict[str, dict[str, Any]]:
    """For (think text, row) pairs: per part, the share of think steps where it applies that have it."""
    have: Counter[str] = Counter()
    apply: Counter[str] = Counter()
    for text, row in items:
        found = four_parts(text)
        for part in applicable_parts(row):
            apply[part] += 1
            have[part] += found[part]
    return {p: {"applies": apply[p], "present": have[p], "rate": have[p] / apply[p] if apply[p] else None}
            for p in ("perception", "decomposition", "visited", "action")}


# --- contradictions --------------------------------------------------------------------------------------------
def contradiction_figures(items: Sequence[tuple[str, dict[str, Any]]]) -> dict[str, Any]:
    """Counts of the `consistency` filter's text rules over (think text, row) pairs (rows give stop and task)."""
    found = [contradictions(text, row["stop"], row["task"]) for text, row in items]
    return {"texts": len(items), "with_any": sum(bool(f) for f in found), **Counter(c for f in found for c in f)}


# --- trajectories and memory ---------------------------------------------------------------------------------
SLIP_DEG = 30.0  # a segment "slips" when the heading and the direction of travel differ by more than this
_MEMORY_ROOM = re.compile(r"\b(living room|kitchen|bedroom|bathroom|office|corridor|room) (\d+)\b", re.IGNORECASE)
_MEMORY_ENTRY = re.compile(r"\[step \d+\] ")
_SEARCHED_NOTE = re.compile(r"\b(searched|ruled out|checked)\b", re.IGNORECASE)


def trajectory_figures(rows: Iterable[dict[str, Any]]) -> dict[str, Any]:
    """Label checks from the rows alone: heading slip along each label, turn labels against where the label goes,
    stand-still stops (a stop that does not end the episode) and waits that move."""
    slips: list[float] = []
    turns = contradicted = mid_stops = moving_waits = labels = 0
    for row in rows:
        points = [(0.0, 0.0, 0.0), *[tuple(p) for p in row["trajectory"]]]
        labels += 1
        for (x0, y0, t0), (x1, y1, _t1) in zip(points, points[1:], strict=False):
            if math.hypot(x1 - x0, y1 - y0) > 0.05:
                travel = math.atan2(y1 - y0, x1 - x0)
                slips.append(abs(math.degrees(math.atan2(math.sin(travel - t0), math.cos(travel - t0)))))
        manoeuvre, second = row["expert_manoeuvre"], points[min(2, len(points) - 1)]
        if manoeuvre in ("turn left", "turn right"):
            turns += 1
            contradicted += (manoeuvre == "turn left" and second[1] < -0.1) or (
                manoeuvre == "turn right" and second[1] > 0.1)
        mid_stops += manoeuvre == "stop" and not row["stop"]
        moving_waits += manoeuvre == "wait" and any(math.hypot(p[0], p[1]) > 0.05 for p in points)
    slips.sort()
    return {"labels": labels, "segments": len(slips),
            "median_slip_deg": slips[len(slips) // 2] if slips else None,
            "slip_over_30": sum(s > SLIP_DEG for s in slips) / len(slips) if slips else None,
            "turn_labels": turns, "turn_against_motion": contradicted, "stop_without_end": mid_stops,
            "wait_that_moves": moving_waits}


def memory_figures(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """What memory holds at the last step of each episode: entries, rooms named by identity, rooms noted as
    searched; and how often a room's entry repeats within one memory (one entry per room means none)."""
    last: dict[str, str] = {}
    for row in rows:
        last[row["episode_id"]] = row["memory"] or ""
    entries, rooms, searched, duplicated = [], [], 0, 0
    for memory in last.values():
        parts = [p for p in _MEMORY_ENTRY.split(memory) if p]
        entries.append(len(parts))
        named = [tuple(m.lower() for m in _MEMORY_ROOM.search(p).groups()) for p in parts if _MEMORY_ROOM.search(p)]
        rooms.append(len(set(named)))
        duplicated += len(named) - len(set(named))
        searched += sum(bool(_SEARCHED_NOTE.search(p)) for p in parts)
    n = len(last)
    return {"episodes": n, "entries_mean": sum(entries) / n if n else None,
            "entries_max": max(entries, default=0), "rooms_named_mean": sum(rooms) / n if n else None,
            "entries_naming_a_room": sum(rooms), "searched_notes": searched,
            "same_room_twice": duplicated}


BY_CONSTRUCTION = {
    "privileged": "expert agreement, grounding and goal status are true by construction: the annotator writes its "
                  "decision from the expert's manoeuvre, names only instances in the facts and states the facts' "
                  "goal status; the filters on them cannot drop anything. The four-part coverage and the "
                  "contradiction counts of this annotator follow from its clause banks, so they check the code, not "
                  "a model.",
}


def teaching_figures(items: Sequence[tuple[str, dict[str, Any]]], rows: Sequence[dict[str, Any]],
                     annotator: str) -> dict[str, Any]:
    """Every figure of the section "reasoning that teaches", for kept (think text, row) pairs."""
    texts = [t for t, _ in items]
    note = next((v for k, v in BY_CONSTRUCTION.items() if annotator.startswith(k)), "")
    return {"skeletons": skeleton_figures(texts), "size_matched": size_matched_distinct(texts),
            "reference": reference_distinct(),
            "coverage": coverage(items), "contradictions": contradiction_figures(items),
            "trajectory": trajectory_figures(rows), "memory": memory_figures(rows), "by_construction": note}
