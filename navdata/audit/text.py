"""Figures that tell whether reasoning teaches or templates: sentence skeletons, size-matched distinct-n, the
paper's four parts, and self-contradictions. They read only the text and the row (never the annotator's facts), so
they judge any annotator alike.
"""

from __future__ import annotations

import math
import re
from collections import Counter
from collections.abc import Iterable
from itertools import chain
from pathlib import Path
from typing import Any

from annotators.records import OBJECT_VOCABULARY
from filters.consistency import contradictions
from navdata.audit.sketches import HLL_ERROR, HeavyHitters, HyperLogLog, hash64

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


SKELETON_CAPACITY = 4096  # skeletons counted by the heavy hitters: exact while at most twice this many are seen


def skeleton_figures(texts: Iterable[str], top: int = 20) -> dict[str, Any]:
    """How many sentence skeletons the texts use, and the share of sentences the `top` most common cover, in fixed
    memory: the distinct count is a HyperLogLog (exact up to its sparse limit), the most common ones are heavy
    hitters (exact counts while no more than 2 x SKELETON_CAPACITY skeletons were seen; past that, each is at most
    `count_error` short, so the top share is at most top x count_error / sentences short)."""
    distinct, common = HyperLogLog(), HeavyHitters(SKELETON_CAPACITY)
    for text in texts:
        shapes = [skeleton(s) for s in sentences(text)]
        distinct.add([hash64(s) for s in shapes])
        for shape in shapes:
            common.add(shape)
    total, most = common.total, common.most_common(top)
    return {"sentences": total, "skeletons": distinct.count(),
            "top_share": sum(n for _, n in most) / total if total else 0.0,
            "top": [[s, n] for s, n in most[:10]], "exact": distinct.exact and common.exact,
            **({} if distinct.exact else {"skeletons_relative_error": HLL_ERROR}),
            **({} if common.exact else {"count_error": common.error})}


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


def coverage(items: Iterable[tuple[str, dict[str, Any]]]) -> dict[str, dict[str, Any]]:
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
def contradiction_figures(items: Iterable[tuple[str, dict[str, Any]]]) -> dict[str, Any]:
    """Counts of the `consistency` filter's text rules over (think text, row) pairs (rows give stop and task)."""
    texts = with_any = 0
    found: Counter[str] = Counter()
    for text, row in items:
        reasons = contradictions(text, row["stop"], row["task"])
        texts += 1
        with_any += bool(reasons)
        found.update(reasons)
    return {"texts": texts, "with_any": with_any, **found}


# --- trajectories and memory ---------------------------------------------------------------------------------
SLIP_DEG = 30.0  # a segment "slips" when the heading and the direction of travel differ by more than this
SLIP_BIN_DEG = 0.01
_MEMORY_ROOM = re.compile(r"\b(living room|kitchen|bedroom|bathroom|office|corridor|room) (\d+)\b", re.IGNORECASE)
_MEMORY_ENTRY = re.compile(r"\[step \d+\] ")
_SEARCHED_NOTE = re.compile(r"\b(searched|ruled out|checked)\b", re.IGNORECASE)


def trajectory_figures(rows: Iterable[dict[str, Any]]) -> dict[str, Any]:
    """Label checks from the rows alone: heading slip along each label, turn labels against where the label goes,
    stand-still stops (a stop that does not end the episode) and waits that move."""
    slips: Counter[int] = Counter()  # in SLIP_BIN_DEG bins: a median to within a bin, in memory that does not grow
    turns = contradicted = mid_stops = moving_waits = labels = over = 0
    for row in rows:
        points = [(0.0, 0.0, 0.0), *[tuple(p) for p in row["trajectory"]]]
        labels += 1
        for (x0, y0, t0), (x1, y1, _t1) in zip(points, points[1:], strict=False):
            if math.hypot(x1 - x0, y1 - y0) > 0.05:
                travel = math.atan2(y1 - y0, x1 - x0)
                slip = abs(math.degrees(math.atan2(math.sin(travel - t0), math.cos(travel - t0))))
                slips[int(slip / SLIP_BIN_DEG)] += 1
                over += slip > SLIP_DEG
        manoeuvre, second = row["expert_manoeuvre"], points[min(2, len(points) - 1)]
        if manoeuvre in ("turn left", "turn right"):
            turns += 1
            contradicted += (manoeuvre == "turn left" and second[1] < -0.1) or (
                manoeuvre == "turn right" and second[1] > 0.1)
        mid_stops += manoeuvre == "stop" and not row["stop"]
        moving_waits += manoeuvre == "wait" and any(math.hypot(p[0], p[1]) > 0.05 for p in points)
    segments = sum(slips.values())
    return {"labels": labels, "segments": segments, "median_slip_deg": _median_bin(slips, segments),
            "slip_over_30": over / segments if segments else None,
            "turn_labels": turns, "turn_against_motion": contradicted, "stop_without_end": mid_stops,
            "wait_that_moves": moving_waits}


def _median_bin(bins: Counter[int], total: int) -> float | None:
    """The centre of the bin that holds the middle value (element total // 2 in sorted order)."""
    seen = 0
    for b in sorted(bins):
        seen += bins[b]
        if seen > total // 2:
            return (b + 0.5) * SLIP_BIN_DEG
    return None


def _rooms(text: str) -> list[tuple[str, str]]:
    return [(kind.lower(), number) for kind, number in _MEMORY_ROOM.findall(text)]


class _EpisodeMemory:
    """One episode's memory, followed step by step: the rooms its memory notes as searched before each think step,
    and the rooms re-entered after that note: a think step whose summary (which names the room it was written in
    first) is in such a room, after a think step in another room."""

    def __init__(self) -> None:
        self.searched: set[tuple[str, str]] = set()
        self.revisited: set[tuple[str, str]] = set()
        self.memory = ""
        self.room: tuple[str, str] | None = None  # the room of the last think step

    def step(self, row: dict[str, Any]) -> None:
        self.memory = row["memory"] or ""
        if not row["think"]:
            return
        for part in _MEMORY_ENTRY.split(self.memory):
            named = _rooms(part)
            if named and _SEARCHED_NOTE.search(part):
                self.searched.add(named[0])
        here = (_rooms(row["summary"] or "") or [None])[0]
        if here is not None and here != self.room:
            if here in self.searched:
                self.revisited.add(here)
            self.room = here

    def last(self) -> tuple[int, int, int, int]:
        """At the episode's last step: entries, rooms named, searched notes, rooms named twice."""
        parts = [p for p in _MEMORY_ENTRY.split(self.memory) if p]
        named = [_rooms(p)[0] for p in parts if _rooms(p)]
        return len(parts), len(set(named)), sum(bool(_SEARCHED_NOTE.search(p)) for p in parts), \
            len(named) - len(set(named))


def memory_figures(rows: Iterable[dict[str, Any]]) -> dict[str, Any]:
    """What memory holds at the last step of each episode (entries, rooms named by identity, rooms noted as
    searched, a room's entry repeated within one memory), and whether memory is acted on: of the rooms noted as
    searched, how many the robot thought in again later (a revisit) and how many it kept out of (avoided). Rows in
    order, each episode's rows together (as shards store them); one episode is held at a time."""
    t: Counter[str] = Counter()  # sums over episodes, so nothing is kept per episode
    entries_max, episode, current = 0, None, _EpisodeMemory()
    for row in chain(rows, [None]):  # None: the end, which closes the last episode
        if row is None or row["episode_id"] != episode:
            if episode is not None:
                entries, rooms, notes, twice = current.last()
                t.update(episodes=1, entries=entries, rooms=rooms, notes=notes, twice=twice,
                         searched=len(current.searched), revisited=len(current.revisited))
                entries_max = max(entries_max, entries)
            if row is None:
                break
            episode, current = row["episode_id"], _EpisodeMemory()
        current.step(row)
    n = t["episodes"]
    return {"episodes": n, "entries_mean": t["entries"] / n if n else None, "entries_max": entries_max,
            "rooms_named_mean": t["rooms"] / n if n else None, "entries_naming_a_room": t["rooms"],
            "searched_notes": t["notes"], "same_room_twice": t["twice"], "rooms_noted_searched": t["searched"],
            "searched_rooms_revisited": t["revisited"],
            "revisits_avoided": (t["searched"] - t["revisited"]) / t["searched"] if t["searched"] else None}


BY_CONSTRUCTION = {
    "privileged": "expert agreement, grounding and goal status are true by construction: the annotator writes its "
                  "decision from the expert's manoeuvre, names only instances in the facts and states the facts' "
                  "goal status; the filters on them cannot drop anything. The four-part coverage and the "
                  "contradiction counts of this annotator follow from its clause banks, so they check the code, not "
                  "a model.",
}


def teaching_figures(items: Iterable[tuple[str, dict[str, Any]]], rows: Iterable[dict[str, Any]],
                     annotator: str) -> dict[str, Any]:
    """Every figure of the section "reasoning that teaches", for kept (think text, row) pairs. Each figure is
    one pass: `items` and `rows` may be streams that start again on every iteration (they are never held)."""
    note = next((v for k, v in BY_CONSTRUCTION.items() if annotator.startswith(k)), "")
    return {"skeletons": skeleton_figures(t for t, _ in items),
            "size_matched": size_matched_distinct(t for t, _ in items),
            "reference": reference_distinct(),
            "coverage": coverage(items), "contradictions": contradiction_figures(items),
            "trajectory": trajectory_figures(rows), "memory": memory_figures(rows), "by_construction": note}
