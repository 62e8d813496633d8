"""The `privileged` annotator: offline and deterministic, it writes reasoning and summary from the simulator's facts.

It names only what the request shows as visible now, seen earlier in the episode, or named in the instruction,
and its decision is the expert's next manoeuvre. Phrasing varies with the request's seed.
"""

from __future__ import annotations

import random
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from annotators.base import register_annotator
from annotators.records import (
    FORWARD,
    STOP,
    TURN_LEFT,
    TURN_RIGHT,
    WAIT,
    AnnotationRequest,
    AnnotationResponse,
    AnnotatorIdentity,
    bearing_words,
    category_phrase,
)
from sim.records import VisibleInstance

_GOAL_INTROS = {
    "track": ("I am following {goal}.", "My job is to keep up with {goal}.", "I keep tracking {goal}.",
              "The person I must follow is {goal}.", "I have to stay behind {goal}."),
    "search": ("I am looking for {goal}.", "My task is to reach {goal}.", "I need to find {goal}.",
               "The instruction asks me to get to {goal}.", "I am searching this home for {goal}."),
}
_ROOM_LINES = ("I am in the {room}.", "This looks like the {room}.", "Right now I am inside the {room}.",
               "The room around me is the {room}.", "Judging by the furniture, this is the {room}.")
_SEE_LINES = ("I can see {things}.", "In view there is {things}.", "The frame shows {things}.",
              "Looking around, I notice {things}.", "My current view contains {things}.")
_EMPTY_VIEW = ("Nothing notable is in view.", "I see only walls and floor here.",
               "There is no furniture in this view.", "The view is empty apart from the walls.")
_MEMORY_LINES = ("Earlier I passed {things}.", "I remember seeing {things} before.",
                 "On the way here I saw {things}.", "My memory holds {things} from earlier views.")
_GOAL_SEEN = ("The {what} is in view about {d:.1f} m away.", "I can see the {what} roughly {d:.1f} m from me.",
              "The {what} is visible, around {d:.1f} m ahead of me.", "I have the {what} in sight at {d:.1f} m.")
_GOAL_UNSEEN = ("The goal is not in sight yet.", "I have not spotted the goal in this view.",
                "No sign of the goal here so far.", "The goal is still out of sight.")
_TARGET_LOST = ("The target is out of view, so I head to where it was going.",
                "I lost sight of the target for now, so I keep to the way it went.")
_DOORWAY = ("I am passing through a doorway.", "I am standing in a doorway between rooms.",
            "I am at the threshold between two rooms.")
_BRANCH = ("This room has {n} exits, so I must pick the right one.", "There are {n} ways out of this room.",
           "With {n} doorways here, the choice of exit matters.")
_DISTRACTOR = ("Another person is only {d:.1f} m away; I must not confuse them with the target.",
               "Someone who looks similar is {d:.1f} m away, so I keep my eyes on the right person.")
_SEARCHED = ("I have already searched {rooms} without finding it.", "{Rooms}: already checked, no sign of it there.",
             "I looked around {rooms} before and it was not there.")
_HEAD_PRIOR = ("{A_what} is often found in {a_room}, so I head for the {room}.",
               "The {room} is a likely place for {a_what}; I go there next.")
_HEAD_NEAREST = ("The {room} is the nearest room I have not searched, so I check it next.",
                 "Next I try the {room}, the closest room I have not looked in.")
_LOOK_AROUND = ("First I look around where I am.", "I turn on the spot to see this whole room first.")
_REASONS = {
    FORWARD: ("The way ahead is open, so I keep going straight.", "Moving forward brings me closer.",
              "The path continues straight ahead.", "Nothing blocks me, so I advance."),
    TURN_LEFT: ("The route continues to my left.", "I need to swing left to follow the path.",
                "The way on bends to the left.", "I should turn left to line up with the route."),
    TURN_RIGHT: ("The route continues to my right.", "I need to swing right to follow the path.",
                   "The way on bends to the right.", "I should turn right to line up with the route."),
    WAIT: ("I hold my position for a moment.", "There is no need to move yet, so I wait here.",
           "I stay where I am for now.", "I wait on the spot and keep watching."),
    STOP: ("I am close enough, so I stop here.", "I have arrived, so I stop.",
           "This is the spot; I stop.", "I am where I need to be, so I stop."),
}


def _room_name(room_id: str) -> str:
    """ "bedroom_1" -> "bedroom"."""
    return room_id.rsplit("_", 1)[0].replace("_", " ")


def _describe(instance: VisibleInstance, here: str) -> str:
    """"a red chair on the left", or "... in the bedroom" when it stands in another room than the robot."""
    where = f" in the {_room_name(instance.room_id)}" if instance.room_id and instance.room_id != here else ""
    if instance.category == "person":
        who = f"a person in {instance.outfit or instance.color}" if instance.outfit or instance.color else "a person"
        return f"{who} {bearing_words(instance)}{where}"
    colour = f"{instance.color} " if instance.color else ""
    return f"{_article(colour + category_phrase(instance.category))} {bearing_words(instance)}{where}"


def _rooms(room_ids: Sequence[str]) -> str:
    """ "the kitchen and the bedroom" (each room type once)."""
    return _join([f"the {name}" for name in dict.fromkeys(_room_name(r) for r in room_ids)])


def _article(noun_phrase: str) -> str:
    return ("an " if noun_phrase[:1].lower() in "aeiou" else "a ") + noun_phrase


def _goal_phrase(description: str) -> str:
    """Category goals arrive as bare names ("TV", "couch"); give them an article."""
    return description if description.lower().startswith(("the ", "a ", "an ")) else _article(description)


def _plural(n: int, noun: str) -> str:
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def _join(items: Sequence[str]) -> str:
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


@dataclass(frozen=True)
class PrivilegedOptions:
    max_objects: int = 3  # objects described per view
    distractor_warning_m: float = 2.0


@register_annotator("privileged")
class PrivilegedAnnotator:
    Options = PrivilegedOptions
    VERSION = "1.3.0"

    error_budget = None  # it cannot fail

    def __init__(self, options: PrivilegedOptions, workspace: Path | None = None) -> None:
        self.options = options

    @property
    def identity(self) -> AnnotatorIdentity:
        return AnnotatorIdentity("privileged", self.VERSION, "sim-facts", "none")  # it reads no prompt

    def probe(self) -> None:
        """Always ready: it needs nothing but the request."""

    @staticmethod
    def _search_lines(request: AnnotationRequest, rng: random.Random) -> list[str]:
        """What an exploring expert knew: rooms it ruled out and why it picked the next one."""
        facts, lines = request.facts, []
        if facts.goal_visible or not facts.search_reason:
            return lines
        if facts.rooms_ruled_out:
            rooms = _rooms(facts.rooms_ruled_out)
            lines.append(rng.choice(_SEARCHED).format(rooms=rooms, Rooms=rooms[0].upper() + rooms[1:]))
        room, what = _room_name(facts.next_room), category_phrase(request.goal_category)
        if room == _room_name(facts.room_id):
            room = f"other {room}"
        if facts.search_reason == "start":
            lines.append(rng.choice(_LOOK_AROUND))
        elif facts.next_room and facts.next_room != facts.room_id:
            a_what = _article(what)
            lines.append(rng.choice(_HEAD_PRIOR if facts.search_reason == "prior" else _HEAD_NEAREST).format(
                room=room, a_room=_article(room), a_what=a_what, A_what=a_what[0].upper() + a_what[1:]))
        return lines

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
        goal = _goal_phrase(request.goal_description)
        if request.task == "imagenav":
            goal = f"{goal}, which shows {_article(category_phrase(request.goal_category))}"
        tracking = request.task == "track"
        here = facts.room_id
        goal_ids = set(request.goal_instance_ids)
        goal_in_view = [v for v in facts.visible if v.instance_id in goal_ids]

        described = _join([_describe(v, here) for v in visible]) if visible else ""
        thoughts = [
            rng.choice(_GOAL_INTROS["track" if tracking else "search"]).format(goal=goal),
            rng.choice(_ROOM_LINES).format(room=room),
        ]
        if visible:
            thoughts.append(rng.choice(_SEE_LINES).format(things=described))
        else:
            thoughts.append(rng.choice(_EMPTY_VIEW))
        if remembered:
            things = _join([_article(category_phrase(c)) for c in remembered])
            thoughts.append(rng.choice(_MEMORY_LINES).format(things=things))
        if facts.in_doorway:
            thoughts.append(rng.choice(_DOORWAY))
        if facts.room_exits > 1:
            thoughts.append(rng.choice(_BRANCH).format(n=facts.room_exits))
        if tracking and facts.distractor_distance < self.options.distractor_warning_m:
            thoughts.append(rng.choice(_DISTRACTOR).format(d=facts.distractor_distance))
        if facts.goal_visible:
            # the distance to the object itself when it is in view, not to the nearest view point
            distance = min((v.distance for v in goal_in_view), default=facts.goal_distance)
            what = "target" if tracking else "goal"
            thoughts.append(rng.choice(_GOAL_SEEN).format(what=what, d=distance) + " Goal: visible.")
        else:
            lines = _TARGET_LOST if tracking else _GOAL_UNSEEN
            thoughts.append(rng.choice(lines) + " Goal: not visible.")
        thoughts += self._search_lines(request, rng)
        thoughts.append(rng.choice(_REASONS[request.manoeuvre]))
        thoughts.append(f"Decision: {request.manoeuvre}.")

        seen = described if visible else "no notable objects"
        goal_state = "the goal is in view" if facts.goal_visible else "the goal is not in view"
        visited = _plural(len(facts.rooms_visited), "room")
        summary = f"In the {room}: {seen}; {goal_state}; {visited} visited so far."
        if facts.rooms_ruled_out and not facts.goal_visible:
            summary = summary[:-1] + f"; searched without finding it: {_rooms(facts.rooms_ruled_out)}."
        return f"<think>{' '.join(thoughts)}</think><summary>{summary}</summary>"
