"""`privileged_v2`: reasoning that teaches, written from the simulator's facts in the paper's four parts.

The first version (`privileged`) stays as it was, so older builds stay reproducible. This one writes:

- perception of what the frame shows: the goal or target first when in view, the room stood in against the room
  seen through a doorway, spatial relations between objects, colour words from the facts;
- task decomposition: object-room priors (from the layout generator's own furniture lists) and subgoals;
- visited and unvisited rooms and exits, by identity ("kitchen 2"), from the facts the expert recorded;
- the next action with a reason tied to this scene, on the `Decision:` line itself.

imagenav compares the view with the goal photo's object, ovon checks the object the description relates the goal
to, and tracking with look-alikes names what tells the target apart. Phrasing is compositional: every sentence is
built from clause banks with optional clauses chosen by the facts, and the order of sentences varies, all from the
request's seed. Only instances in `facts.visible` (already at the visibility threshold), categories seen earlier
in the episode, and what the instruction names are ever mentioned. The summary, which becomes memory, names the
room by identity and says what was found or ruled out there and which exits are left.
"""

from __future__ import annotations

import random
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from annotators.base import register_annotator
from annotators.privileged import _article, _join
from annotators.records import (
    FORWARD,
    ROOM_FURNITURE,
    STOP,
    TURN_LEFT,
    TURN_RIGHT,
    WAIT,
    AnnotationRequest,
    AnnotationResponse,
    AnnotatorIdentity,
    category_phrase,
    named_categories,
)
from sim.records import VisibleInstance

LIKELY_PRIOR = 0.5  # a room type "usually" holds a category when its furniture list gives it at least this chance


def room_label(room_id: str) -> str:
    """A room by identity: "bedroom_3" -> "bedroom 3" (the number tells two bedrooms apart)."""
    kind, _, number = room_id.rpartition("_")
    return f"{kind.replace('_', ' ')} {number}" if kind and number.isdigit() else room_id.replace("_", " ")


def likely_rooms(category: str) -> list[str]:
    """Room types where the layout generator usually puts `category`, likeliest first."""
    chances = [(chance, room) for room, items in ROOM_FURNITURE.items() for name, chance, _ in items
               if name == category and chance >= LIKELY_PRIOR]
    return [room.replace("_", " ") for _, room in sorted(chances, key=lambda c: (-c[0], c[1]))]


class _Writer:
    """One request's text: picks from clause banks with the request's seed."""

    def __init__(self, request: AnnotationRequest, max_objects: int) -> None:
        self.r, self.f, self.rng = request, request.facts, random.Random(request.seed)
        self.tracking = request.task == "track"
        goal_ids = set(request.goal_instance_ids)
        ranked = sorted(self.f.visible, key=lambda v: (-v.pixel_fraction, v.instance_id))
        self.goal_seen = [v for v in ranked if v.instance_id in goal_ids]
        self.others = [v for v in ranked if v.instance_id not in goal_ids][:max_objects]
        self.here = self.f.room_id
        self.cat = category_phrase(request.goal_category)

    def pick(self, *options: str) -> str:
        return self.rng.choice(options)

    def maybe(self, chance: float = 0.5) -> bool:
        return self.rng.random() < chance

    # --- small phrases ------------------------------------------------------------------------------------------
    def side(self, v: VisibleInstance) -> str:
        if v.bearing_deg > 45:
            return self.pick("far to my left", "well off to the left", "at the left edge of the view")
        if v.bearing_deg > 20:
            return self.pick("on my left", "to the left", "left of centre", "a little to my left")
        if v.bearing_deg < -45:
            return self.pick("far to my right", "well off to the right", "at the right edge of the view")
        if v.bearing_deg < -20:
            return self.pick("on my right", "to the right", "right of centre", "a little to my right")
        return self.pick("straight ahead", "ahead of me", "in front of me", "dead ahead", "in the middle of the view")

    def dist(self, d: float) -> str:
        if d < 1.5:
            return self.pick(f"only {d:.1f} m away", f"within {d:.1f} m", f"close by, {d:.1f} m off",
                             f"{d:.1f} m from me")
        return self.pick(f"about {d:.1f} m away", f"some {d:.1f} m off", f"{d:.1f} m from me",
                         f"roughly {d:.0f} m away")

    def thing(self, v: VisibleInstance) -> str:
        if v.category == "person":
            return f"a person in {v.outfit or v.color}" if v.outfit or v.color else "a person"
        return _article(f"{v.color} {category_phrase(v.category)}" if v.color else category_phrase(v.category))

    def room(self, room_id: str) -> str:
        return room_label(room_id) if room_id else "this passage"

    # --- 1. perception ------------------------------------------------------------------------------------------
    def perception(self) -> list[str]:
        out = []
        if self.goal_seen:
            out.append(self._goal_in_view(self.goal_seen[0]))
        elif self.tracking:
            out.append(self.pick("The person I follow is not in this frame right now.",
                                 "I have lost sight of the target for the moment.",
                                 "No sign of the target in the current view."))
        inside = [v for v in self.others if v.room_id == self.here]
        beyond = [v for v in self.others if v.room_id and v.room_id != self.here]
        stand = self.pick("I am standing in {room}.", "My position is in {room}.", "According to the floor plan, "
                          "I am in {room}.", "I am inside {room}.", "Where I stand is {room}.")
        out.append(stand.format(room=self.room(self.here)))
        if inside:
            listing = _join([f"{self.thing(v)} {self.side(v)}" for v in inside])
            out.append(self.pick("Around me I can see {x}.", "The view here shows {x}.", "In this room I notice {x}.",
                                 "I spot {x}.", "Visible in the frame: {x}.").format(x=listing))
            here_type = self.f.room_type.replace("_", " ")
            fits = [v for v in inside if here_type in likely_rooms(v.category)]
            if fits and self.maybe(0.6):
                out.append(self.pick("The {o} fits a {t}.", "A {o} is what a {t} usually has.",
                                     "That {o} matches the room being a {t}.").format(
                    o=category_phrase(fits[0].category), t=here_type))
        if beyond:
            rooms = dict.fromkeys(v.room_id for v in beyond)
            for room_id in rooms:
                things = _join([self.thing(v) for v in beyond if v.room_id == room_id])
                out.append(self.pick("Through the doorway I can see into {room}: {x}.",
                                     "Beyond this room, in {room}, there is {x}.",
                                     "Past the door, {x} stands in {room}, not in the room I am in.",
                                     "Further off, in {room}, I make out {x}.").format(
                    room=self.room(room_id), x=things))
        relation = self._relation()
        if relation:
            out.append(relation)
        if not self.f.visible:
            out.append(self.pick("The frame holds only walls and floor.", "There is no furniture in this view.",
                                 "I see bare walls and floor from here.", "Nothing of note is in view."))
        return out

    def _goal_in_view(self, v: VisibleInstance) -> str:
        if self.tracking:
            line = self.pick("The target, {x}, is {side}, {d}.", "I can see the person I follow, {x}, {side}, {d}.",
                             "My target is in view {side}: {x}, {d}.")
        elif self.r.task == "imagenav":
            line = self.pick("{X} is {side}, {d}, and it matches the object in the goal photo.",
                             "The goal photo shows {a}, and {x} {side}, {d}, looks like that same view.",
                             "I recognise the place in the photo: {x} {side}, {d}.")
        else:
            line = self.pick("The goal is in view: {x} {side}, {d}.", "There it is, {x} {side}, {d}.",
                             "I can see {x} {side}, {d}, which is what I am looking for.",
                             "{X}, {d} and {side}, is the goal.")
        x = self.thing(v)
        return line.format(x=x, X=x[0].upper() + x[1:], side=self.side(v), d=self.dist(v.distance),
                           a=_article(self.cat))

    def _relation(self) -> str:
        """Where two visible things stand relative to each other."""
        shown = (self.goal_seen[:1] + self.others)[:3]
        if len(shown) < 2 or not self.maybe(0.7):
            return ""
        a, b = shown[0], shown[1]
        what_a, what_b = category_phrase(a.category), category_phrase(b.category)
        if abs(a.distance - b.distance) > 0.8:
            near, far = (a, b) if a.distance < b.distance else (b, a)
            return self.pick("The {f} is further back than the {n}.", "Behind the {n} I can make out the {f}.",
                             "The {n} is nearer to me than the {f}.").format(
                n=category_phrase(near.category), f=category_phrase(far.category))
        if abs(a.bearing_deg - b.bearing_deg) > 10:
            left, right = (what_a, what_b) if a.bearing_deg > b.bearing_deg else (what_b, what_a)
            return self.pick("The {l} is to the left of the {r}.", "The {r} stands to the right of the {l}.",
                             "From left to right: the {l}, then the {r}.").format(l=left, r=right)
        return self.pick("The {a} and the {b} stand side by side.", "The {a} is right next to the {b}.").format(
            a=what_a, b=what_b)

    # --- task-specific checks -----------------------------------------------------------------------------------
    def checks(self) -> list[str]:
        if self.r.task == "imagenav":
            return self._imagenav()
        if self.r.task == "ovon":
            return self._ovon()
        if self.tracking:
            return self._lookalikes()
        return []

    def _imagenav(self) -> list[str]:
        same = [v for v in self.others if v.category == self.r.goal_category]
        out = [self.pick("The goal photo shows {a}.", "In the goal photo there is {a}.",
                         "What the photo shows is {a}.").format(a=_article(self.cat))]
        if same:
            out.append(self.pick("{x} {side} is the same kind of object, but not the view in the photo.",
                                 "{x} is here too, yet it is not the one the photo was taken of.").format(
                x=self.thing(same[0]).capitalize(), side=self.side(same[0])))
        elif not self.goal_seen:
            out.append(self.pick("Nothing here looks like the photo yet.", "This view does not match the photo.",
                                 "No {c} like the one in the photo is in sight.").format(c=self.cat))
        return out

    def _ovon(self) -> list[str]:
        related = sorted(named_categories(self.r.goal_description) - {self.r.goal_category})
        if not related:
            return []
        rel = category_phrase(related[0])
        near_rel = any(v.category == related[0] for v in self.f.visible)
        wrong = [v for v in self.others if v.category == self.r.goal_category]
        out = []
        if self.goal_seen:
            out.append(self.pick("The {r} beside it confirms it is the one described.",
                                 "It stands by the {r}, as the instruction says.") if near_rel else
                       self.pick("The {r} from the description is out of frame, but this is the right {c}.",
                                 "I cannot see the {r} from here, though this {c} is the described one.")
                       .format(r=rel, c=self.cat))
        if wrong:
            out.append(self.pick("{x} {side} is not by the {r}, so it is not the one I want.",
                                 "{x} is in view, but it does not fit the description with the {r}.").format(
                x=self.thing(wrong[0]).capitalize(), side=self.side(wrong[0]), r=rel))
        return out

    def _lookalikes(self) -> list[str]:
        people = [v for v in self.others if v.category == "person"]
        if not people:
            return []
        target = self.goal_seen[0].outfit if self.goal_seen and self.goal_seen[0].outfit else ""
        p = people[0]
        if target and p.outfit and p.outfit != target:
            return [self.pick("The person {side} wears {o}, while my target wears {t}, so that is not them.",
                              "I tell them apart by their clothes: {t} on my target, {o} on the one {side}.").format(
                side=self.side(p), o=p.outfit, t=target)]
        return [self.pick("There is another person {side}, {d}; I keep my eyes on the one I follow.",
                          "Someone else is {side}, {d}, and I must not mix them up with my target.").format(
            side=self.side(p), d=self.dist(p.distance))]

    # --- 2. task decomposition ----------------------------------------------------------------------------------
    def decomposition(self) -> list[str]:
        if self.tracking:
            line = self.pick("My job has two parts: keep the target in view and stay about two metres behind.",
                             "The plan is simple: keep the target in view, follow its route, and wait when it waits.",
                             "Following means two things here: keep the target in view and never crowd them.")
            if self.f.distractor_distance < 3.0 and self.maybe(0.7):
                line += self.pick(" Look-alikes are near, so I check the clothes before I move.",
                                  " With look-alikes around, the trousers are what I go by.")
            return [line]
        if self.goal_seen:
            return [self.pick("All that is left is to close the distance and stop near it.",
                              "The search is over; now I only approach and stop within reach.",
                              "Once I am within reach of it, the task is finished.")]
        rooms = likely_rooms(self.r.goal_category)
        here_type = self.f.room_type.replace("_", " ")
        if not rooms:
            return [self.pick("A {c} could be in any room, so I check the rooms one by one.",
                              "There is no telling which room holds a {c}, so I go through them in turn.").format(
                c=self.cat)]
        prior = self.pick("A {c} is usually found in {a}.", "{C}s tend to be in {a}.",
                          "Most homes keep a {c} in {a}.").format(
            c=self.cat, C=self.cat.capitalize(), a=_join([_article(t) for t in rooms[:2]]))
        if here_type in rooms:
            follow = self.pick(" This is {a}, so it is worth looking around here first.",
                               " I am in {a}, so this room is a good place to search.").format(a=_article(here_type))
        else:
            follow = self.pick(" This is {a}, so I should move on.",
                               " {A} is an unlikely place for it, so I plan to leave.").format(
                a=_article(here_type), A=_article(here_type).capitalize())
        out = [prior + follow]
        target_room = self.f.next_room if self.f.next_room and self.f.next_room != self.here else ""
        if target_room and self.maybe(0.8):
            out.append(self.pick("First I reach {room}, then I scan it for the {c}.",
                                 "Subgoal: get to {room} and look around there.",
                                 "Step one is {room}; step two is to search it.").format(
                room=self.room(target_room), c=self.cat))
        return out

    # --- 3. visited and unvisited rooms -------------------------------------------------------------------------
    def visited(self) -> list[str]:
        f, out = self.f, []
        earlier = [r for r in f.rooms_visited if r != self.here]
        ruled = [r for r in f.rooms_ruled_out if r != self.here] if not f.goal_visible else []
        if ruled:
            out.append(self.pick("I have already searched {x} and the {c} was not there.",
                                 "{X}: checked already, no {c}.", "My notes rule out {x}.").format(
                x=_join([self.room(r) for r in ruled]), X=_join([self.room(r) for r in ruled]).capitalize(),
                c=self.cat))
        if self.here in f.rooms_ruled_out and not f.goal_visible:
            out.append(self.pick("I have searched this room before.", "This room is already ruled out.",
                                 "I have been through {room} already.").format(room=self.room(self.here)))
        elif earlier and not ruled:
            out.append(self.pick("So far I have been in {x} besides this room.", "Before this I passed through {x}.",
                                 "I came here by way of {x}.").format(x=_join([self.room(r) for r in earlier])))
        elif not earlier:
            out.append(self.pick("This is the first room I have been in.", "I have not been anywhere else yet.",
                                 "Nothing is ruled out yet; this is where I started."))
        unvisited = list(dict.fromkeys(e.split(">", 1)[1] for e in f.exits_open))
        if unvisited and (not self.tracking or self.maybe(0.3)):
            out.append(self.pick("Still unexplored: {x}.", "I have not been in {x} yet.",
                                 "Doorways lead on to {x}, where I have not been.").format(
                x=_join([self.room(r) for r in unvisited[:3]])))
        if f.exits_taken and self.maybe(0.4):
            came = f.exits_taken[-1].split(">", 1)[0]
            out.append(self.pick("I came in from {room}.", "Behind me is {room}, where I came from.").format(
                room=self.room(came)))
        return out

    # --- 4. the next action -------------------------------------------------------------------------------------
    def decision(self) -> str:
        m, reason = self.r.manoeuvre, self._reason()
        return f"Decision: {m}, {reason}." if reason else f"Decision: {m}."

    def _reason(self) -> str:
        m, f = self.r.manoeuvre, self.f
        if m == STOP:
            d = self.goal_seen[0].distance if self.goal_seen else f.goal_distance
            what = "the target" if self.tracking else f"the {self.cat}"
            bank = ("since I am {d:.1f} m from {w}, close enough", "because {w} is within reach, {d:.1f} m off",
                    "as {w} is right here, {d:.1f} m away")
            return self.pick(*bank).format(d=d, w=what)
        if self.goal_seen:
            v, what = self.goal_seen[0], ("the target" if self.tracking else f"the {self.cat}")
            return {
                FORWARD: self.pick("because {w} is ahead, {d:.1f} m away", "to close the {d:.1f} m to {w}"),
                TURN_LEFT: self.pick("to bring {w} back to the centre of the view", "because {w} drifts to my left"),
                TURN_RIGHT: self.pick("to bring {w} back to the centre of the view", "because {w} drifts to my right"),
                WAIT: self.pick("since {w} has paused and I keep my distance", "to let {w} move on first"),
            }[m].format(w=what, d=v.distance)
        if self.tracking:
            return {
                FORWARD: "to catch up along the way the target went",
                TURN_LEFT: "to follow the route the target took to the left",
                TURN_RIGHT: "to follow the route the target took to the right",
                WAIT: "and watch for the target to reappear",
            }[m]
        target_room = f.next_room if f.next_room and f.next_room != self.here else ""
        if target_room:
            room = self.room(target_room)
            return {
                FORWARD: self.pick("heading for {r}, which I have not searched", "toward {r}, the next room to check"),
                TURN_LEFT: self.pick("to line up with the way to {r}", "since the way to {r} bends left"),
                TURN_RIGHT: self.pick("to line up with the way to {r}", "since the way to {r} bends right"),
                WAIT: "before I head to {r}",
            }[m].format(r=room)
        if f.search_reason == "start" and m in (TURN_LEFT, TURN_RIGHT):
            return self.pick("to look around {r} before I leave it", "to scan the rest of {r}").format(
                r=self.room(self.here))
        if f.in_doorway:
            return self.pick("to get through this doorway", "to pass from this doorway into the next room")
        side = {TURN_LEFT: "left", TURN_RIGHT: "right"}.get(m)
        if side and f.room_exits > 1:
            return self.pick("to take the exit on my {s} out of {r}", "toward the {s} of {r}'s {n} exits").format(
                s=side, r=self.room(self.here), n=f.room_exits)
        return {
            FORWARD: self.pick("crossing {r} toward its way out", "to keep moving through {r}"),
            TURN_LEFT: self.pick("to follow the way out of {r}", "as the path through {r} bends left"),
            TURN_RIGHT: self.pick("to follow the way out of {r}", "as the path through {r} bends right"),
            WAIT: "while I take in {r}",
        }[m].format(r=self.room(self.here))

    def goal_line(self) -> str:
        if self.goal_seen:
            return self.pick("Goal: visible.", "Goal: visible, so the search part is done." if not self.tracking
                             else "Goal: visible, the target is in sight.")
        return self.pick("Goal: not visible.", "Goal: not visible from here.", "Goal: not visible in this frame.")

    # --- the summary, which becomes memory ----------------------------------------------------------------------
    def summary(self) -> str:
        f, room = self.f, self.room(self.here)
        seen = _join([self.thing(v) for v in (self.goal_seen[:1] + self.others)]) if f.visible else ""
        bank = ("{R}: {x}", "In {r} I saw {x}", "{R} holds {x}") if seen else (
            "{R}: nothing notable in view", "In {r} I saw no furniture")
        parts = [self.pick(*bank).format(R=room.capitalize(), r=room, x=seen)]
        if self.tracking:
            parts.append("the target in sight" if self.goal_seen else "the target out of sight")
        elif self.goal_seen:
            parts.append(self.pick("the {c} is here, {d:.1f} m away", "found the {c} here").format(
                c=self.cat, d=self.goal_seen[0].distance))
        elif self.here in f.rooms_ruled_out:
            parts.append(self.pick("searched, no {c}", "ruled out, the {c} is not here").format(c=self.cat))
        else:
            parts.append(self.pick("no {c} seen yet", "the {c} not found so far").format(c=self.cat))
        unvisited = list(dict.fromkeys(e.split(">", 1)[1] for e in f.exits_open))
        if unvisited and not self.tracking:
            parts.append(self.pick("exits left to {x}", "still to visit: {x}").format(
                x=_join([self.room(r) for r in unvisited[:3]])))
        return "; ".join(parts) + "."


@dataclass(frozen=True)
class PrivilegedV2Options:
    max_objects: int = 3  # objects described per view, besides the goal


@register_annotator("privileged_v2")
class PrivilegedV2Annotator:
    Options = PrivilegedV2Options
    VERSION = "2.0.0"

    error_budget = None  # it cannot fail
    memory_by = "room"  # each summary describes the room it was written in, so memory keeps one entry per room

    def __init__(self, options: PrivilegedV2Options, workspace: Path | None = None) -> None:
        self.options = options

    @property
    def identity(self) -> AnnotatorIdentity:
        return AnnotatorIdentity("privileged_v2", self.VERSION, "sim-facts", "none")  # it reads no prompt

    def probe(self) -> None:
        """Always ready: it needs nothing but the request."""

    def annotate(self, requests: Sequence[AnnotationRequest]) -> list[AnnotationResponse]:
        return [AnnotationResponse(r.request_id, write(r, self.options.max_objects)) for r in requests]


def write(request: AnnotationRequest, max_objects: int = 3) -> str:
    """The reasoning and summary of one step; the four parts in a seeded order, the decision last."""
    w = _Writer(request, max_objects)
    perception = w.perception() + w.checks()
    goal = w.goal_line()
    perception.insert(w.rng.randint(1, len(perception)), goal)
    middle = [w.decomposition(), w.visited()]
    w.rng.shuffle(middle)
    thoughts = perception + middle[0] + middle[1] + [w.decision()]
    return f"<think>{' '.join(thoughts)}</think><summary>{w.summary()}</summary>"
