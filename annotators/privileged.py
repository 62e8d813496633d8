"""The `privileged` annotator: offline and deterministic, it writes reasoning and summary from the simulator's facts.

It names only what the request shows as visible now, seen earlier in the episode, or named in the instruction,
and its decision is the expert's next manoeuvre. Phrasing varies with the request's seed.
"""

from __future__ import annotations

import random
from collections.abc import Sequence
from dataclasses import dataclass

from annotators.base import register_annotator
from annotators.prompt import PROMPT_TEMPLATE_HASH
from annotators.records import (
    FORWARD,
    STOP,
    TURN_LEFT,
    AnnotationRequest,
    AnnotationResponse,
    AnnotatorIdentity,
    category_phrase,
)
from sim.records import VisibleInstance

_GOAL_INTROS = {
    "track": ("I am following {goal}.", "My job is to keep up with {goal}.", "I keep tracking {goal}."),
    "search": ("I am looking for {goal}.", "My task is to reach {goal}.", "I need to find {goal}."),
}
_ROOM_LINES = ("I am in the {room}.", "This looks like the {room}.", "Right now I am inside the {room}.")
_SEE_LINES = ("I can see {things}.", "In view there is {things}.", "The frame shows {things}.")
_EMPTY_VIEW = ("Nothing notable is in view.", "I see only walls and floor here.")
_MEMORY_LINES = ("Earlier I passed {things}.", "I remember seeing {things} before.")
_GOAL_SEEN = ("The goal is in view about {d:.1f} m away.", "I can see the goal roughly {d:.1f} m from me.")
_GOAL_UNSEEN = ("The goal is not in sight yet.", "I have not spotted the goal in this view.")
_TARGET_LOST = ("The target is out of view, so I head to where it was going.",)
_DOORWAY = ("I am passing through a doorway.", "I am standing in a doorway between rooms.")
_BRANCH = ("This room has {n} exits, so I must pick the right one.", "There are {n} ways out of this room.")
_DISTRACTOR = ("Another person is only {d:.1f} m away; I must not confuse them with the target.",)
_REASONS = {
    FORWARD: ("The way ahead is open, so I keep going straight.", "Moving forward brings me closer."),
    TURN_LEFT: ("The route continues to my left.", "I need to swing left to follow the path."),
    "turn right": ("The route continues to my right.", "I need to swing right to follow the path."),
    STOP: ("I am close enough, so I stop here.", "I have arrived, so I stop."),
}


def _bearing_words(instance: VisibleInstance) -> str:
    if instance.bearing_deg > 20:
        return "on the left"
    if instance.bearing_deg < -20:
        return "on the right"
    return "ahead"


def _describe(instance: VisibleInstance) -> str:
    return f"a {instance.color} {category_phrase(instance.category)} {_bearing_words(instance)}".replace(
        "  ", " "
    )


def _join(items: Sequence[str]) -> str:
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


@dataclass(frozen=True)
class PrivilegedOptions:
    max_objects: int = 3  # objects described per view
    distractor_warning_m: float = 2.0


@register_annotator("privileged")
class PrivilegedAnnotator:
    Options = PrivilegedOptions
    VERSION = "1.0.0"

    def __init__(self, options: PrivilegedOptions) -> None:
        self.options = options

    @property
    def identity(self) -> AnnotatorIdentity:
        return AnnotatorIdentity("privileged", self.VERSION, "sim-facts", PROMPT_TEMPLATE_HASH)

    def annotate(self, requests: Sequence[AnnotationRequest]) -> list[AnnotationResponse]:
        return [AnnotationResponse(r.request_id, self._write(r)) for r in requests]

    def _write(self, request: AnnotationRequest) -> str:
        rng = random.Random(request.seed)
        facts = request.facts
        visible = sorted(facts.visible, key=lambda v: (-v.pixel_fraction, v.instance_id))[
            : self.options.max_objects
        ]
        in_view = {v.category for v in facts.visible}
        remembered = [c for c in dict.fromkeys(request.seen_before) if c not in in_view][:2]
        room = facts.room_type.replace("_", " ")
        goal = request.goal_description
        tracking = request.task == "track"

        thoughts = [
            rng.choice(_GOAL_INTROS["track" if tracking else "search"]).format(goal=goal),
            rng.choice(_ROOM_LINES).format(room=room),
        ]
        if visible:
            thoughts.append(rng.choice(_SEE_LINES).format(things=_join([_describe(v) for v in visible])))
        else:
            thoughts.append(rng.choice(_EMPTY_VIEW))
        if remembered:
            things = _join([f"a {category_phrase(c)}" for c in remembered])
            thoughts.append(rng.choice(_MEMORY_LINES).format(things=things))
        if facts.in_doorway:
            thoughts.append(rng.choice(_DOORWAY))
        if facts.room_exits > 1:
            thoughts.append(rng.choice(_BRANCH).format(n=facts.room_exits))
        if tracking and facts.distractor_distance < self.options.distractor_warning_m:
            thoughts.append(rng.choice(_DISTRACTOR).format(d=facts.distractor_distance))
        if facts.goal_visible:
            thoughts.append(rng.choice(_GOAL_SEEN).format(d=facts.goal_distance) + " Goal: visible.")
        else:
            lines = _TARGET_LOST if tracking else _GOAL_UNSEEN
            thoughts.append(rng.choice(lines) + " Goal: not visible.")
        thoughts.append(rng.choice(_REASONS[request.manoeuvre]))
        thoughts.append(f"Decision: {request.manoeuvre}.")

        seen = _join([_describe(v) for v in visible]) if visible else "no notable objects"
        goal_state = "the goal is in view" if facts.goal_visible else "the goal is not in view"
        summary = (
            f"{room.capitalize()} with {seen}; {goal_state}; {len(facts.rooms_visited)} rooms visited so far."
        )
        return f"<think>{' '.join(thoughts)}</think><summary>{summary}</summary>"
