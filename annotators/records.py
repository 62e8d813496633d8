"""Small records exchanged between the pipeline, the annotators and the filters.

The pipeline turns a step into an `AnnotationRequest`; an annotator answers with an `AnnotationResponse` holding
untrusted text; `annotators.parse.parse_response` turns that text into a `ParsedResponse`. Filters judge the
triple. Nothing here knows about the pipeline that moves these records around.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from sim.catalog import ROOM_FURNITURE as ROOM_FURNITURE  # object-room priors: the layout's own furniture lists

# re-exported: the manoeuvre vocabulary is part of every annotator's contract
from sim.geometry import FORWARD as FORWARD
from sim.geometry import MANOEUVRES as MANOEUVRES
from sim.geometry import STOP as STOP
from sim.geometry import TURN_LEFT as TURN_LEFT
from sim.geometry import TURN_RIGHT as TURN_RIGHT
from sim.geometry import WAIT as WAIT
from sim.geometry import expert_manoeuvre as expert_manoeuvre
from sim.records import StepFacts, VisibleInstance

# Object nouns the grounding check recognises, each mapped to the simulator's canonical category.
OBJECT_VOCABULARY: dict[str, str] = {
    **{c: c for c in ("chair", "bed", "sofa", "toilet", "plant", "table", "refrigerator", "sink", "bookshelf",
                      "lamp", "microwave", "person")},
    "tv_monitor": "tv_monitor", "tv monitor": "tv_monitor", "tv": "tv_monitor", "television": "tv_monitor",
    "monitor": "tv_monitor",
    "washing_machine": "washing_machine", "washing machine": "washing_machine", "washer": "washing_machine",
    "laundry machine": "washing_machine",
    "trash_bin": "trash_bin", "trash bin": "trash_bin", "garbage can": "trash_bin", "waste bin": "trash_bin",
    "armchair": "chair", "stool": "chair", "armless chair": "chair",
    "mattress": "bed", "couch": "sofa", "settee": "sofa", "lavatory": "toilet", "wc": "toilet",
    "potted plant": "plant", "houseplant": "plant", "flower pot": "plant",
    "desk": "table", "dining table": "table", "fridge": "refrigerator", "washbasin": "sink",
    "bookcase": "bookshelf", "shelf": "bookshelf", "floor lamp": "lamp", "microwave oven": "microwave",
    "oven": "microwave", "man": "person", "woman": "person", "people": "person",
}
_OBJECT_PATTERN = re.compile(
    r"\b("
    + "|".join(sorted((re.escape(w) for w in OBJECT_VOCABULARY), key=len, reverse=True))
    + r")(?:e?s)?\b",
    re.IGNORECASE,
)


def named_categories(text: str) -> set[str]:
    """Canonical categories of the object nouns that appear in `text`."""
    return {OBJECT_VOCABULARY[m.group(1).lower()] for m in _OBJECT_PATTERN.finditer(text)}


def category_phrase(category: str) -> str:
    """How a canonical category is written in prose ("tv_monitor" -> "tv monitor")."""
    return category.replace("_", " ")


def bearing_words(instance: VisibleInstance) -> str:
    """Which side of the robot an instance is on, in words."""
    if instance.bearing_deg > 20:
        return "on the left"
    if instance.bearing_deg < -20:
        return "on the right"
    return "ahead"


@dataclass(frozen=True)
class AnnotatorIdentity:
    name: str
    version: str
    model: str
    prompt_template_hash: str

    @property
    def label(self) -> str:
        return f"{self.name}@{self.version}:{self.model}"


@dataclass(frozen=True)
class AnnotationRequest:
    """Everything the composite prompt of one step is made of (annotators compose it with their template), plus the
    privileged context that filters, grounding hints and offline annotators use."""

    request_id: str  # the step's sample_id
    episode_id: str
    step: int
    task: str
    instruction: str
    goal_category: str
    goal_description: str
    frames: tuple[np.ndarray, ...]  # up to the most recent MAX_HISTORY_FRAMES frames, oldest first, current last
    goal_image: np.ndarray | None
    memory: str  # prior linguistic memory of the episode
    trajectory: np.ndarray  # (n, 3) expert waypoints in the robot frame
    manoeuvre: str  # the expert's next manoeuvre, one of MANOEUVRES
    stop: bool  # the expert stops at this step
    facts: StepFacts
    seen_before: tuple[str, ...]  # categories visible at earlier steps of the episode
    seed: int  # for annotators that vary their phrasing
    goal_instance_ids: tuple[str, ...] = ()  # the instances that count as the goal (privileged context)


@dataclass(frozen=True)
class AnnotationResponse:
    request_id: str
    text: str  # raw model output; untrusted
    # A short snake_case reason when the annotator failed (timeout, http_429, malformed, truncated, ...); the text is
    # then a diagnostic excerpt for the drop ledger, never content.
    error: str | None = None


@dataclass(frozen=True)
class ParsedResponse:
    think: str | None  # None when the tag pair is missing
    summary: str | None
    decision: str | None  # the manoeuvre stated on the reasoning's "Decision:" line
    goal_visible: bool | None  # the goal status stated on the reasoning's "Goal:" line
    problems: tuple[str, ...]  # structural problems found while parsing, e.g. "unbalanced_tags"
