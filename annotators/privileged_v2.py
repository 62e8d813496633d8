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
import re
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

_ALTERNATIVES = re.compile(r"\[([^\[\]]*)\]")  # "[a|b|]" in a clause: one of a, b or nothing, seeded
# openers that may lead a sentence, so that no clause always starts the same way
_OUTFIT = re.compile(r"an? (?P<top>\w+) top and (?P<legs>\w+) trousers")  # how the simulator writes an outfit
_LEADS = ("Right now", "At the moment", "From where I am", "In this frame", "As I look around", "For now",
          "At this point", "From this spot", "Just now", "In the current view", "As things stand", "Taking stock",
          "Checking again", "On balance", "Seen from here", "At a glance", "To be sure", "Meanwhile",
          "Now", "Looking again", "From my position", "On this step", "Having looked", "As it happens",
          "Put simply", "In short", "Before moving", "With a quick look", "In my view", "For the record",
          "On reflection", "By the look of it", "Scanning the scene", "Glancing round", "All told", "As I see it",
          "Judging from here", "From the camera", "With this frame", "Going by the view",
          "Here and now", "Standing here", "To my eye", "On this view", "From what I see", "As far as I can tell",
          "On a closer look", "For my part", "In any case")
_OWN_OPENERS = ("According to", "Going by", "By the", "Finally", "At last", "Good,", "Earlier", "Before", "So far")
# phrase-level variants applied across a text, each occurrence drawn on its own: contractions and synonyms
_VARIANTS = (
    (re.compile(r"\bI am(?= [a-z])"), ("I am", "I'm")),
    (re.compile(r"\bI have (?=(been|not|already|searched|checked|lost|found|seen|passed)\b)"), ("I have ", "I've ")),
    (re.compile(r"\bhave not\b"), ("have not", "haven't")),
    (re.compile(r"\bis not\b"), ("is not", "isn't")),
    (re.compile(r"\bcannot\b"), ("cannot", "can't")),
    (re.compile(r"\bbecause\b"), ("because", "since", "as")),
    (re.compile(r", to (?=[a-z])"), (", to ", ", so as to ", ", in order to ")),
    (re.compile(r"\bthe way\b"), ("the way", "the route", "the path")),
    (re.compile(r"\babout\b"), ("about", "around", "roughly")),
    (re.compile(r"\bso I\b"), ("so I", "so I", "therefore I", "which means I")),
    (re.compile(r"\bI see\b"), ("I see", "I can see", "I make out")),
    (re.compile(r"\bthe view\b"), ("the view", "the image", "the frame")),
)
_TRACK_VARIANTS = ((re.compile(r"\bthe target\b"), ("the target", "my target", "the person I follow",
                                                      "the person I am tracking")),
                   (re.compile(r"\bthe person I follow\b"), ("the person I follow", "the person I am following",
                                                             "the one I am after", "the person I track")))
LIKELY_PRIOR = 0.5  # a room type "usually" holds a category when its furniture list gives it at least this chance
# the words a category goes by (each one the grounding vocabulary maps back to the category)
_NOUNS = {"sofa": ("sofa", "couch"), "tv_monitor": ("TV", "television", "tv monitor", "monitor"),
          "refrigerator": ("fridge", "refrigerator"), "bookshelf": ("bookshelf", "bookcase", "shelf"),
          "plant": ("plant", "potted plant", "houseplant"), "trash_bin": ("trash bin", "waste bin", "garbage can"),
          "washing_machine": ("washing machine", "washer"), "lamp": ("lamp", "floor lamp"),
          "microwave": ("microwave", "microwave oven"), "sink": ("sink", "washbasin")}


# the words a room type goes by when it is the only room of its type (memory always keeps the identity)
_ROOM_WORDS = {"living_room": ("living room", "lounge", "sitting room"), "office": ("office", "study"),
               "corridor": ("corridor", "hallway", "hall"), "bathroom": ("bathroom", "washroom")}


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
        self.openers: set[str] = set()  # openers this text has used
        self.named: set[str] = set()  # rooms this text has named, which it may then refer to by what they are
        self.known = {*self.f.rooms_visited, *self.f.rooms_ruled_out, self.f.next_room, self.here,
                      *(e.split(">", 1)[1] for e in self.f.exits_open)} - {""}

    @property
    def cat(self) -> str:
        """The goal's category in one of its words."""
        return self.noun(self.r.goal_category)

    def noun(self, category: str) -> str:
        return self.rng.choice(_NOUNS.get(category, (category_phrase(category),)))

    def pick(self, *options: str) -> str:
        """One of `options`, with its "[a|b]" alternatives resolved."""
        return _ALTERNATIVES.sub(lambda m: self.rng.choice(m.group(1).split("|")), self.rng.choice(options))

    def vary(self, text: str) -> str:
        """Contractions and synonyms, drawn per occurrence."""
        for pattern, options in _VARIANTS + (_TRACK_VARIANTS if self.tracking else ()):
            text = pattern.sub(lambda _m, o=options: self.rng.choice(o), text)
        return text

    def lead(self, sentence: str, chance: float = 0.5) -> str:
        """Sometimes put an opener in front of a sentence (not one that has its own, and each opener once a text)."""
        if not sentence or sentence.startswith(_LEADS + _OWN_OPENERS) or not self.maybe(chance):
            return sentence
        opener = self.rng.choice([o for o in _LEADS if o not in self.openers])
        self.openers.add(opener)
        first, _, rest = sentence.partition(" ")
        return f"{opener}, {first if first in ('I', 'I,') else first.lower()} {rest}".rstrip()

    def maybe(self, chance: float = 0.5) -> bool:
        return self.rng.random() < chance

    # --- small phrases ------------------------------------------------------------------------------------------
    def side(self, v: VisibleInstance) -> str:
        if v.bearing_deg > 45:
            return self.pick("far to my left", "[well|way] off to the left",
                             "at the left edge of the [view|frame|image]",
                             "[near|close to] the left edge", "[out|over] on the far left")
        if v.bearing_deg > 20:
            return self.pick("on my left", "to the left", "left of [centre|the middle]", "on the left-hand side",
                             "[at|toward] my left", "in the left half of the [view|frame]", "left of me",
                             "[a little|slightly|a bit] to my left",
                             "[over|off] to the left", "on the left side [of the view|]")
        if v.bearing_deg < -45:
            return self.pick("far to my right", "[well|way] off to the right",
                             "at the right edge of the [view|frame|image]", "[near|close to] the right edge",
                             "[out|over] on the far right")
        if v.bearing_deg < -20:
            return self.pick("on my right", "to the right", "right of [centre|the middle]", "on the right-hand side",
                             "[at|toward] my right", "in the right half of the [view|frame]", "right of me",
                             "[a little|slightly|a bit] to my right", "[over|off] to the right",
                             "on the right side [of the view|]")
        return self.pick("straight ahead", "ahead of me", "[right|just] in front of me", "dead ahead",
                         "in the middle of the [view|frame|picture]", "[roughly|more or less] straight on",
                         "[near|at] the centre of the [view|frame]")

    def dist(self, d: float) -> str:
        if d < 1.5:
            return self.pick(f"only {d:.1f} m away", f"within {d:.1f} m [of me|]", f"close by, {d:.1f} m off",
                             f"{d:.1f} m from me", f"[barely|just] {d:.1f} [m|metres] away",
                             f"[no more than|under] {d + 0.1:.1f} m [off|away]")
        return self.pick(f"about {d:.1f} m away", f"some {d:.1f} [m|metres] off", f"{d:.1f} m from me",
                         f"roughly {d:.0f} [m|metres] away", f"[a good|an estimated] {d:.1f} m [off|away]",
                         f"at [about|around] {d:.1f} m", f"[nearly|almost] {d + 0.2:.0f} m [off|away]")

    def thing(self, v: VisibleInstance) -> str:
        if v.category == "person":
            return self.pick("a person in {o}", "someone in {o}", "a person wearing {o}", "a figure in {o}").format(
                o=self.outfit(v.outfit)) if v.outfit else (f"a person in {v.color}" if v.color else "a person")
        if v.color and self.maybe(0.2):
            return f"{_article(self.noun(v.category))} in {v.color}"
        return _article(f"{v.color} {self.noun(v.category)}" if v.color else self.noun(v.category))

    def outfit(self, outfit: str) -> str:
        """"a red top and blue trousers" in one of its wordings (either garment first), the colours kept."""
        worn = _OUTFIT.fullmatch(outfit)
        if worn is None:
            return outfit
        top = f"{worn['top']} {self.pick('top', 'shirt', 'top', 'jumper')}"
        legs = f"{worn['legs']} {self.pick('trousers', 'pants', 'trousers')}"
        return self.pick(f"{_article(top)} and {legs}", f"{legs} and {_article(top)}", f"{_article(top)} with {legs}")

    def room_word(self, room_type: str) -> str:
        """A room type ("living room") in one of the words it goes by."""
        return self.rng.choice(_ROOM_WORDS.get(room_type.replace(" ", "_"), (room_type,)))

    def room(self, room_id: str, refer: bool = True) -> str:
        """A room by identity, by its type (in one of its words) when no other known room has that type, or, with
        `refer` and once it has been named, by what the facts say of it: the room I stand in, came from or
        started in."""
        if not room_id:
            return "this passage"
        named_before = room_id in self.named
        self.named.add(room_id)
        if refer and named_before and self.maybe(0.6):
            if room_id == self.here:
                return self.pick("this room", "the room I am in", "the room around me", "the room I stand in",
                                 "my current room", "the present room")
            came = self.f.exits_taken[-1].split(">", 1) if self.f.exits_taken else ["", ""]
            if came == [room_id, self.here]:
                return self.pick("the room I came from", "the room behind me", "the room I [just|] left")
            if self.f.rooms_visited[:1] == (room_id,):
                return self.pick("the room I started in", "my starting room", "the first room I [saw|searched]")
        kind = room_id.rpartition("_")[0]
        if sum(k.rpartition("_")[0] == kind for k in self.known) == 1 and self.maybe(0.85):
            return f"the {self.room_word(kind)}"
        return room_label(room_id)

    # --- 1. perception ------------------------------------------------------------------------------------------
    def perception(self) -> list[str]:
        out = []
        if self.goal_seen:
            out.append(self._goal_in_view(self.goal_seen[0]))
        elif self.tracking:
            out.append(self.pick("The person I follow is not in [this frame|the view] [right now|at the moment|].",
                                 "I have lost sight of [the target|the person I follow|them] [for now|].",
                                 "[No sign of|I cannot see] the target in the [current|present] [view|frame].",
                                 "The target has [dropped|slipped|gone] out of [view|sight|frame]."))
        inside = [v for v in self.others if v.room_id == self.here]
        beyond = [v for v in self.others if v.room_id and v.room_id != self.here]
        stand = self.pick("I am [standing|stood|positioned] in {room}.", "My position is [in|inside] {room}.",
                          "[According to|Going by|By] the floor plan, I am in {room}.", "I am [inside|within] {room}.",
                          "Where I stand is {room}.", "{Room} is [where I am|the room I am in|my current room].",
                          "I [find myself|am now|am currently] in {room}.",
                          "This is {room}, where I [stand|am] [now|].",
                          "The room around me is {room}.", "My location: {room}.", "Currently I am in {room}.",
                          "The floor plan puts me in {room}.", "I am somewhere [in|inside] {room} [right now|].",
                          "{Room} [surrounds|is all around] me.")
        here = self.room(self.here, refer=False)
        out.append(self.lead(stand.format(room=here, Room=here)))
        if inside:
            listing = _join([f"{self.thing(v)} {self.side(v)}" + (f", {self.dist(v.distance)}," if self.maybe(0.4)
                                                                    else "") for v in inside]).rstrip(",")
            out.append(self.lead(self.pick(
                "[Around|Near|About] me I [can see|see|notice] {x}.", "The [view|frame|picture] [here|now|] shows {x}.",
                "In this room I [notice|spot|make out|pick out] {x}.", "I [spot|see|notice|can make out] {x}.",
                "Visible [in the frame|from here|right now]: {x}.", "There is {x} [in view|in sight|here].",
                "My [camera|view] [picks up|takes in|shows] {x}.").format(x=listing)))
            here_type = self.f.room_type.replace("_", " ")
            fits = [v for v in inside if here_type in likely_rooms(v.category)]
            if fits and self.maybe(0.6):
                out.append(self.pick("The {o} [fits|suits|goes with] {t}.",
                                     "A {o} is what {t} [usually|typically|often] has.",
                                     "That {o} [matches|agrees with|is consistent with] the room being {t}.",
                                     "[Seeing|With] the {o}, {t} makes sense.").format(
                    o=self.noun(fits[0].category), t=_article(here_type)))
        if beyond:
            rooms = dict.fromkeys(v.room_id for v in beyond)
            for room_id in rooms:
                listed = [self.thing(v) for v in beyond if v.room_id == room_id]
                things = _join(listed)
                out.append(self.pick("Through the [doorway|door|opening] I can see into {room}: {x}.",
                                     "Beyond this room, in {room}, there is {x}.",
                                     "Past the [door|doorway|opening], {x} {be} in {room}, not in [the room "
                                     "I am in|my room|this room].",
                                     "Further off, in {room}, I [make out|can see|notice] {x}.",
                                     "{X} {be} [over|off] in {room}, [seen|visible] through the [door|doorway]."
                                     ).format(X=things[0].upper() + things[1:], be="is" if len(listed) == 1 else "are",
                                              room=self.room(room_id), x=things))
        relation = self._relation()
        if relation:
            out.append(relation)
        if not self.f.visible:
            out.append(self.lead(self.pick(
                "The [frame|view|image] holds only walls and floor.", "There is no furniture in this [view|frame].",
                "I see bare walls and floor [from here|in front of me|].", "Nothing of note is in view [here|now|].",
                "[All I see is|The camera shows] bare walls and floor.")))
        return out

    def _goal_in_view(self, v: VisibleInstance) -> str:
        if self.tracking:
            line = self.pick("The target, {x}, is {side}, {d}.",
                             "I [can see|have|spot] the person I follow, {x}, {side}, {d}.",
                             "My target is in [view|sight] {side}: {x}, {d}.",
                             "[There is|I see] {x} {side}, {d}, [the person I am following|my target|whom I follow].")
        elif self.r.task == "imagenav":
            line = self.pick("{X} is {side}, {d}, and it [matches|fits] the object in the goal photo.",
                             "The goal photo shows {a}, and {x} {side}, {d}, looks like that [same|very] view.",
                             "I [recognise|know] the place in the photo: {x} {side}, {d}.",
                             "[This|The view] matches the photo: {x} {side}, {d}.")
        else:
            line = self.pick("The goal is in [view|sight]: {x} {side}, {d}.", "There it is, {x} {side}, {d}.",
                             "I [can see|spot|have found] {x} {side}, {d}, [which is|exactly] what I am [looking|"
                             "searching] for.", "{X}, {d} and {side}, is the goal.",
                             "[Finally|At last|Good], {x} {side}, {d}.")
        x = self.thing(v)
        where = "" if v.room_id in ("", self.here) else self.pick(
            " It is in {r}, [through|past] the [doorway|door].", " It stands in {r}, not in [this room|my room]."
        ).format(r=self.room(v.room_id))
        return line.format(x=x, X=x[0].upper() + x[1:], side=self.side(v), d=self.dist(v.distance),
                           a=_article(self.cat)) + where

    def _relation(self) -> str:
        """Where two visible things stand relative to each other."""
        shown = (self.goal_seen[:1] + self.others)[:3]
        if len(shown) < 2 or not self.maybe(0.7):
            return ""
        a, b = shown[0], shown[1]
        what_a, what_b = self.noun(a.category), self.noun(b.category)
        if abs(a.distance - b.distance) > 0.8:
            near, far = (a, b) if a.distance < b.distance else (b, a)
            return self.pick("The {f} is [further|farther] back than the {n}.",
                             "The {f} is {gap:.1f} m [further|farther] [back|away] than the {n}.",
                             "[About|Some] {gap:.1f} m [beyond|behind] the {n} [stands|is] the {f}.",
                             "Behind the {n} I [can make out|see|notice] the {f}.",
                             "The {n} is [nearer to me|closer] than the {f}.",
                             "The {f} [stands|sits] [beyond|past] the {n}.").format(
                n=self.noun(near.category), f=self.noun(far.category), gap=far.distance - near.distance)
        if abs(a.bearing_deg - b.bearing_deg) > 10:
            left, right = (what_a, what_b) if a.bearing_deg > b.bearing_deg else (what_b, what_a)
            return self.pick("The {l} is [to the left of|left of] the {r}.",
                             "The {r} [stands|sits|is] to the right of the {l}.",
                             "From left to right [I see|there is|]: the {l}, then the {r}.").format(l=left, r=right)
        return self.pick("The {a} and the {b} [stand|sit] side by side.",
                         "The {a} is [right|just] next to the {b}.").format(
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
                         "The photo I was given shows {a}.", "My goal picture is of {a}.",
                         "The target image [has|contains] {a} [in it|].",
                         "What the photo shows is {a}.").format(a=_article(self.cat))]
        if same:
            out.append(self.pick("{x} {side} is the same kind of object, but not the view in the photo.",
                                 "{x} is here too, yet it is not the one the photo was taken of.").format(
                x=self.thing(same[0]), side=self.side(same[0])))
        elif not self.goal_seen:
            out.append(self.pick("Nothing here looks like the photo yet.", "This view does not match the photo.",
                                 "No {c} like the one in the photo is in sight.").format(c=self.cat))
        return out

    def _ovon(self) -> list[str]:
        related = sorted(named_categories(self.r.goal_description) - {self.r.goal_category})
        if not related:
            return []
        rel = self.noun(related[0])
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
                x=self.thing(wrong[0]), side=self.side(wrong[0]), r=rel))
        return out

    def _lookalikes(self) -> list[str]:
        people = [v for v in self.others if v.category == "person"]
        if not people:
            return []
        target = self.goal_seen[0].outfit if self.goal_seen and self.goal_seen[0].outfit else ""
        p = people[0]
        if target and p.outfit and p.outfit != target:
            return [self._apart(target, p)]
        return [self.pick("There is another person {side}, {d}; I keep my eyes on the one I follow.",
                          "Someone else is {side}, {d}, and I must not mix them up with my target.").format(
            side=self.side(p), d=self.dist(p.distance))]

    def _apart(self, target: str, other: VisibleInstance) -> str:
        """What tells the target apart from a look-alike in view: the garment whose colour differs."""
        mine, theirs = _OUTFIT.fullmatch(target), _OUTFIT.fullmatch(other.outfit)
        if mine and theirs and (mine["top"] == theirs["top"]) != (mine["legs"] == theirs["legs"]):
            differs, same = ("top", "legs") if mine["top"] != theirs["top"] else ("legs", "top")
            word = {"top": self.pick("top", "shirt"), "legs": self.pick("trousers", "pants")}
            return self.pick(
                "The person {side} also wears {s} {sw}, but {their} {dw} {be} {o}, not {t}, so that is not my target.",
                "Only the {dw} tell{z} them apart: {t} on my target, {o} on the one {side}.",
                "{S} {sw} on both of them; the {dw} {be} what differ{z}, {o} on the person {side} and {t} on mine."
            ).format(side=self.side(other), s=mine[same], S=mine[same].capitalize(), sw=word[same], dw=word[differs],
                     o=theirs[differs], t=mine[differs], their=self.pick("their", "that person's"),
                     be="is" if word[differs] in ("top", "shirt") else "are",
                     z="s" if word[differs] in ("top", "shirt") else "")
        return self.pick("The person {side} wears {o}, while my target wears {t}, so that is not them.",
                         "I tell them apart by their clothes: {t} on my target, {o} on the one {side}.",
                         "Neither garment matches: {o} on the person {side}, {t} on the one I follow.").format(
            side=self.side(other), o=self.outfit(other.outfit), t=self.outfit(target))

    # --- 2. task decomposition ----------------------------------------------------------------------------------
    def decomposition(self) -> list[str]:
        if self.tracking:
            # two subgoals, each from its own bank, in either order
            see = self.pick("keep the target in [view|sight|frame]", "[never|not] lose sight of [them|the target]",
                            "keep [them|the target] [centred|near the middle of the view|in the picture]",
                            "watch [where|which way] [they go|they head|the target goes|the target heads]")
            gap = self.pick("stay [about|some|roughly] two metres behind", "[hang|keep|hold] back [a little|two "
                            "metres|a couple of metres]", "[never|not] [crowd|bump into|rush up on] them",
                            "match [their|the target's] pace", "wait when they [wait|pause|stop]",
                            "follow [their|the target's] route [closely|step by step|]")
            first, second = (see, gap) if self.maybe() else (gap, see)
            line = self.pick("[My job|The task|What I must do] [has|comes in] two parts: {a}, and {b}.",
                             "[Two|A pair of] subgoals: {a} and {b}.", "[The|My] plan: {a}, then {b}.",
                             "[To follow well|Following here] [means|I need] to {a} and {b}.",
                             "[First|Above all], {a}; [second|besides|also], {b}.",
                             "I have two things to do: {a}, and {b}.", "Following means two jobs: {a} and {b}.",
                             "[What matters|The point] [now|here] is to {a} and {b}.").format(a=first, b=second)
            if self.goal_seen and self.maybe(0.7):  # a third subgoal from how far away the target is now
                d = self.goal_seen[0].distance
                line += self.pick(" At {d:.1f} m, I [need to|should] close the gap to about two.",
                                  " They are {d:.1f} m [off|ahead], more than I want, so I catch up.") if d > 2.6 \
                    else self.pick(" At {d:.1f} m I am close enough and must not [crowd|push] them.",
                                   " {d:.1f} m is [a good|the right] gap; I keep it.") if d > 1.4 \
                    else self.pick(" Only {d:.1f} m separates us, so I give them room.",
                                   " At {d:.1f} m I am [too close|almost on top of them] and hold back.")
                line = line.format(d=d)
            if self.f.distractor_distance < 3.0 and self.maybe(0.7):
                line += self.pick(" Look-alikes are [near|close|about], so I check the clothes before I move.",
                                  " With [a look-alike|someone similar] {d:.1f} m [away|off], the clothes are what I "
                                  "go by.", " Another person is within {d:.1f} m, so I [check|match] the colours "
                                  "[first|before each move].").format(d=self.f.distractor_distance)
            return [line]
        if self.goal_seen:
            return [self.pick("All that is left is to close the distance [and end beside it|to it|].",
                              "The search is over; [now|from here] I [only|just] approach [it|] [until it is within "
                              "reach|to within a metre|].",
                              "Once I am within reach of [it|the {c}], the task is finished.",
                              "[My plan|The plan] [now|from here] is [simple|short]: approach the {c}.").format(
                c=self.cat)]
        rooms = likely_rooms(self.r.goal_category)
        here_type = self.f.room_type.replace("_", " ")
        if not rooms:
            return [self.pick("A {c} could be in any room, so I check the rooms one by one.",
                              "There is no telling which room holds a {c}, so I go through them [in turn|one by one]."
                              ).format(
                c=self.cat)]
        named = rooms[: self.rng.randint(1, 2)]
        if here_type in rooms and here_type not in named:
            named.append(here_type)
        prior = self.pick("A {c} is [usually|typically|most often|normally] [found|kept|placed] in {a}.",
                          "{C} [tends|is likely] to be in {a}.", "Most [homes|flats|apartments] [keep|have|put] a {c} "
                          "in {a}.", "[In most homes|Usually|Typically|More often than not], the {c} is in {a}.",
                          "The [likeliest|most likely|best] place [for|to find] a {c} is {a}.",
                          "[Experience|Common sense|The usual layout] says a {c} [belongs|goes|lives] in {a}.",
                          "[I would|I'd] [expect|bet on|look for] a {c} in {a}.",
                          "If this home has a {c}, it is [probably|most likely] in {a}.",
                          "My best guess for a {c} is {a}.", "[Odds are|Chances are] a {c} is in {a}.",
                          "When I look for a {c}, I [start with|try] {a} [first|].",
                          "A {c} [mostly|mainly] [turns up|shows up] in {a}.").format(
            c=self.cat, C=_article(self.cat), a=" or ".join(_article(self.room_word(t)) for t in named))
        if here_type in rooms:
            follow = self.pick(" This is {a}, so it is worth [looking|searching|checking] [around|] here first.",
                               " I am in {a}, so this room is a [good|sensible|promising] place to [search|look].",
                               " {A} is [one of those|among them], and that is where I am.",
                               " [Luckily|Conveniently|As it happens], I am [in|standing in] {a} [now|already|].",
                               " [So|Then] [this room|the room around me] deserves a [close|careful|proper] look.",
                               " {A} is exactly such a room, so I look [carefully|closely] here.",
                               " Since this is {a}, a [thorough|careful] look here comes first.").format(
                a=_article(self.room_word(here_type)), A=_article(self.room_word(here_type)))
        else:
            follow = self.pick(" This is {a}, so I should [move on|leave|look elsewhere].",
                               " Nothing in {a} suggests a {c}, so I [head out|keep going].",
                               " {A} is [the wrong kind of room|not the right room type] for that.",
                               " I do not expect one in {a}, so I [will|] keep [moving|looking].",
                               " {A} is an unlikely place for it, so I [plan|mean|intend] to leave.",
                               " [Here|This room] is {a}, [not a good bet|a poor bet|unlikely], so I [move|go] on.",
                               " [Being|Standing] in {a}, I [gain|win] little by [staying|lingering] [here|].",
                               " {A} [rarely|seldom] [has|holds] one, so [this room|it] is not [worth|where I spend] "
                               "[my time|much time|long].", " [That rules out|This makes a poor bet of] {a} like this "
                               "one.").format(
                a=_article(self.room_word(here_type)), A=_article(self.room_word(here_type)), c=self.cat)
        out = [prior + follow]
        target_room = self.f.next_room if self.f.next_room and self.f.next_room != self.here else ""
        if target_room and self.maybe(0.8):
            out.append(self.pick("First I [reach|get to|make my way to] {room}, then I [scan|search|check] it for "
                                 "the {c}.", "Subgoal: [get to|reach] {room} and look around there.",
                                 "Step one is {room}; step two is to [search|check] it.",
                                 "[My|The] next subgoal is {room}, [to search it|to look for the {c} there]."
                                 ).format(
                room=self.room(target_room), c=self.cat))
        return out

    # --- 3. visited and unvisited rooms -------------------------------------------------------------------------
    def visited(self) -> list[str]:
        f, out = self.f, []
        earlier = [r for r in f.rooms_visited if r != self.here]
        ruled = [r for r in f.rooms_ruled_out if r != self.here] if not f.goal_visible else []
        if ruled:
            out.append(self.lead(self.pick(
                "I have already [searched|checked|been through] {x} and the {c} was not there.",
                "{X}: checked already, no {c}.", "My [notes|memory] [rule|rules] out {x}.",
                "[No|There was no] {c} in {x}, which I have already searched.",
                "{X} {be} ruled out: I [searched|checked] {them} [earlier|before] [without luck|]."
            ).format(
                x=_join([self.room(r) for r in ruled]), X=_join([self.room(r) for r in ruled]),
                be="is" if len(ruled) == 1 else "are", them="it" if len(ruled) == 1 else "them",
                c=self.cat)))
        if self.here in f.rooms_ruled_out and not f.goal_visible:
            out.append(self.pick("I have searched this room before.", "This room is already ruled out.",
                                 "I have been through {room} already [and found nothing|].").format(
                room=self.room(self.here)))
        elif earlier and not ruled:
            out.append(self.lead(self.pick(
                "So far I have been in {x} besides this room.", "Before this I [passed|went|came] through {x}.",
                "I came here by way of {x}.", "[Earlier|Before] I was in {x}.",
                "My route so far: {x}, then this room.", "I reached this room after {x}.",
                "Visited before this one: {x}.", "[Rooms|What lies] behind me: {x}.",
                "I have already [passed through|crossed|seen] {x}.").format(
                x=_join([self.room(r) for r in earlier]))))
        elif not earlier:
            out.append(self.pick("This is the first room I have been in.",
                                 "I have not been [anywhere else|in any other room|elsewhere] [yet|so far|].",
                                 "[No other room|Nowhere else] [has been searched|has been visited] [yet|so far].",
                                 "Nothing is ruled out yet; this is where I started.",
                                 "[I started here|This is where I started], so no room is ruled out yet.",
                                 "I [began|started] [here|in this room], so nothing [is|has been] ruled out [yet|].",
                                 "No room is behind me [yet|so far]; this is where I started.",
                                 "[The search|My search] [begins|starts] here; I have not been [anywhere|elsewhere] "
                                 "before."))
        unvisited = list(dict.fromkeys(e.split(">", 1)[1] for e in f.exits_open))
        if unvisited and (not self.tracking or self.maybe(0.3)):
            out.append(self.lead(self.pick(
                "Still unexplored: {x}.", "I have not been in {x} yet.",
                "[Doorways|Open doors|Exits|Openings] [lead|go] [on|through] to {x}, where I have not [been|looked].",
                "{X} {be} still [unexplored|unvisited|left to see].", "Left to explore: {x}.",
                "I have yet to [look in|see|visit|search] {x}.",
                "{X} {be} [still|] [waiting to be searched|unsearched].",
                "[Unexplored|Unvisited] [doorways|exits] lead to {x}.", "What I have not seen yet: {x}.").format(
                be="is" if len(unvisited[:3]) == 1 else "are", X=_join(
                    [self.room(r) for r in unvisited[:3]]),
                x=_join([self.room(r) for r in unvisited[:3]]))))
        if f.exits_taken and self.maybe(0.4):
            came = f.exits_taken[-1].split(">", 1)[0]
            out.append(self.pick("I came in from {room}.", "Behind me is {room}, where I came from.",
                                 "I [entered|got here] from {room}.").format(
                room=self.room(came, refer=False)))
        return out

    # --- 4. the next action -------------------------------------------------------------------------------------
    def decision(self) -> str:
        m, reason = self.r.manoeuvre, self._reason()
        landmark = self.others[0] if self.others and m != STOP and self.maybe(0.6) else None
        if landmark is not None:  # a landmark in view ties the move to this scene
            reason += self.pick(", [past|going by|keeping clear of|with|steering around|leaving] the {o} {side}",
                                "; the {o} [stays|is|remains|sits] {side}",
                                " ([the|that] {o} [is|sits|stands] {side})",
                                ", [using|with|taking] the {o} {side} as a [landmark|reference|marker]").format(
                o=f"{landmark.color} {self.noun(landmark.category)}".strip(), side=self.side(landmark))
        said = self._reason_sentence(reason) if self.maybe() else ""
        return f"{said} Decision: {m}." if said else f"Decision: {m}, {reason}."

    def _reason_sentence(self, reason: str) -> str:
        """The reason as a sentence of its own before a bare decision line ("" when it does not read as one)."""
        word, _, rest = reason.partition(" ")
        if word == "to":
            return self.pick("I [need|want|mean|have] to {r}.", "[The aim|My aim|The idea] is to {r}.",
                             "What I want [now|next|] is to {r}.").format(r=rest)
        if word in ("because", "since", "as"):
            return self.pick("[The reason|Why]: {r}.", "[This is|It is] [because|simply that] {r}.",
                             "[After all|Clearly|Here], {r}.").format(r=rest)
        if word.endswith("ing"):
            return self.pick("I am {r}.", "[Next|Now|So] I am {r}.").format(r=reason)
        return ""

    def _reason(self) -> str:
        m, f = self.r.manoeuvre, self.f
        if m == STOP:
            d = self.goal_seen[0].distance if self.goal_seen else f.goal_distance
            what = "the target" if self.tracking else f"the {self.cat}"
            bank = ("since I am {d:.1f} m from {w}, close enough", "because {w} is within reach, {d:.1f} m off",
                    "as {w} is right here, {d:.1f} m away", "[with|having] {w} [only|just] {d:.1f} m [away|off]",
                    "because [the remaining|the last] {d:.1f} m to {w} is [near enough|close enough]")
            return self.pick(*bank).format(d=d, w=what)
        if self.goal_seen:
            v, what = self.goal_seen[0], ("the target" if self.tracking else f"the {self.cat}")
            return {
                FORWARD: self.pick("because {w} is [ahead|in front of me], {d:.1f} m away",
                                   "to close the {d:.1f} m to {w}", "[heading|going] [straight|right] at {w}",
                                   "since nothing stands between me and {w}"),
                TURN_LEFT: self.pick("to bring {w} back to the [centre|middle] of the [view|frame]",
                                     "because {w} [drifts|sits|is] to my left", "[swinging|turning] toward {w}",
                                     "to face {w} [squarely|head on|]"),
                TURN_RIGHT: self.pick("to bring {w} back to the [centre|middle] of the [view|frame]",
                                      "because {w} [drifts|sits|is] to my right", "[swinging|turning] toward {w}",
                                      "to face {w} [squarely|head on|]"),
                WAIT: self.pick("since {w} has [paused|stopped for now] and I keep my distance",
                                "to let {w} move on first", "[holding|keeping] my place [behind|back from] {w}"),
            }[m].format(w=what, d=v.distance)
        if self.tracking:
            return {
                FORWARD: self.pick("to catch up along the way the target went",
                                   "[going|pressing] on [where|the way] the target [went|was heading]"),
                TURN_LEFT: self.pick("to follow the route the target took to the left",
                                     "since the target [went|turned|headed] left"),
                TURN_RIGHT: self.pick("to follow the route the target took to the right",
                                      "since the target [went|turned|headed] right"),
                WAIT: self.pick("and watch for the target to reappear", "until the target shows up again"),
            }[m]
        target_room = f.next_room if f.next_room and f.next_room != self.here else ""
        if target_room:
            room = self.room(target_room)
            return {
                FORWARD: self.pick("heading for {r}, which I have not [searched|checked|seen]",
                                   "toward {r}, the next room to [check|search]", "[on my way|making my way] to {r}",
                                   "since {r} [lies|is] [ahead|this way]"),
                TURN_LEFT: self.pick("to line up with the way to {r}", "since the way to {r} [bends|turns] left",
                                     "[because|as] {r} is [off|over] to the left"),
                TURN_RIGHT: self.pick("to line up with the way to {r}", "since the way to {r} [bends|turns] right",
                                      "[because|as] {r} is [off|over] to the right"),
                WAIT: self.pick("before I head to {r}", "[then|and then] on to {r}"),
            }[m].format(r=room)
        if f.search_reason == "start" and m in (TURN_LEFT, TURN_RIGHT):
            return self.pick("to look around {r} before I leave it", "to scan the rest of {r}",
                             "[turning|sweeping] the view across {r}", "so that I see all of {r} [first|]").format(
                r=self.room(self.here))
        if f.in_doorway:
            return self.pick("to get through this [doorway|door|opening]",
                             "to pass from this [doorway|door] into the next room",
                             "[since|as] I am [in|at] the [doorway|threshold] of {r}").format(r=self.room(self.here))
        side = {TURN_LEFT: "left", TURN_RIGHT: "right"}.get(m)
        if side and f.room_exits > 1:
            return self.pick("to take the exit on my {s} out of {r}", "toward the {s} of {r}'s {n} exits",
                             "[picking|choosing] the {s} [one|exit] of the {n} [exits|doorways] [here|in {r}]").format(
                s=side, r=self.room(self.here), n=f.room_exits)
        return {
            FORWARD: self.pick("crossing {r} toward its way out", "to keep moving through {r}",
                               "[since|as] the floor of {r} is [clear|open] ahead"),
            TURN_LEFT: self.pick("to follow the way out of {r}", "as the path through {r} [bends|turns] left"),
            TURN_RIGHT: self.pick("to follow the way out of {r}", "as the path through {r} [bends|turns] right"),
            WAIT: self.pick("while I take in {r}", "[looking|pausing] [over|in] {r}"),
        }[m].format(r=self.room(self.here))

    def goal_line(self) -> str:
        if self.goal_seen:
            return self.pick("Goal: visible.", "Goal: visible, [so the search part is done|and I know where it is]."
                             if not self.tracking else "Goal: visible, the target is [in sight|in view].")
        return self.pick("Goal: not visible.", "Goal: not visible [from here|yet|so far].",
                         "Goal: not visible, [none of what I see is|I have not found] the {c} [yet|].",
                         "Goal: not visible; [there is|I see] no {c} in [this frame|sight|the view].",
                         "Goal: not visible, the {c} is [still|] [elsewhere|out of sight|somewhere else].",
                         "Goal: not visible [at this point|for now], so the search goes on.").format(
            c=self.cat)

    # --- the summary, which becomes memory ----------------------------------------------------------------------
    def summary(self) -> str:
        """One room's note for memory: its identity, what is in it (and what was seen through its doorways), the
        goal found or ruled out there, and the exits left."""
        f, room = self.f, room_label(self.here) if self.here else "this passage"  # memory keeps the identity
        shown = self.goal_seen[:1] + self.others
        here = [self.thing(v) for v in shown if v.room_id == self.here]
        inside = _join(here) if here else ""
        bank = ("{R}: {x}", "In {r} I saw {x}", "{R} [holds|has] {x}", "[Saw|Spotted] {x} in {r}") if inside else (
            "{R}: nothing notable in it", "In {r} I saw no furniture", "{R}: [bare|empty] [walls|view]")
        parts = [self.pick(*bank).format(R=room, r=room, x=inside)]
        for other in dict.fromkeys(v.room_id for v in shown if v.room_id and v.room_id != self.here):
            parts.append(self.pick("through the [door|doorway] {x} in {r}", "{x} [seen|visible] in {r}").format(
                x=_join([self.thing(v) for v in shown if v.room_id == other]), r=room_label(other)))
        if self.goal_seen and not self.tracking and self.goal_seen[0].room_id not in ("", self.here):
            parts.append(self.pick("the {c} is in {g}, {d:.1f} m away", "[goal|the {c}] [found|located] in {g}"
                                   ).format(c=self.cat, g=room_label(self.goal_seen[0].room_id),
                                            d=self.goal_seen[0].distance))
        elif self.tracking:
            parts.append("the target in sight" if self.goal_seen else "the target out of sight")
        elif self.goal_seen:
            parts.append(self.pick("the {c} is here, {d:.1f} m away", "found the {c} [here|in it]",
                                   "[goal|the {c}] [found|located], {d:.1f} m off").format(
                c=self.cat, d=self.goal_seen[0].distance))
        elif self.here in f.rooms_ruled_out:
            parts.append(self.pick("searched, no {c}", "ruled out, the {c} is not here",
                                   "[checked|searched] [it|]: no {c}").format(c=self.cat))
        else:
            parts.append(self.pick("no {c} seen yet", "the {c} not found so far", "[still|] no sign of the {c}"
                                   ).format(c=self.cat))
        unvisited = list(dict.fromkeys(e.split(">", 1)[1] for e in f.exits_open))
        if unvisited and not self.tracking:
            parts.append(self.pick("exits left to {x}", "still to visit: {x}", "[unexplored|unvisited]: {x}",
                                   "[doors|exits] [on|lead] to {x}").format(
                x=_join([room_label(r) for r in unvisited[:3]])))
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
    perception = [w.lead(t, 0.2) for t in w.perception() + w.checks()]
    perception.insert(w.rng.randint(1, len(perception)), w.goal_line())
    middle = [[w.lead(t, 0.2) for t in part] for part in (w.decomposition(), w.visited())]
    w.rng.shuffle(middle)
    thoughts = [w.vary(t) for t in perception + middle[0] + middle[1] + [w.decision()]]
    return f"<think>{_tidy(' '.join(thoughts))}</think><summary>{_tidy(w.summary())}</summary>"


def _tidy(text: str) -> str:
    """Spaces left by empty alternatives ("in view ." -> "in view."), and every sentence starts with a capital."""
    text = re.sub(r" +([.,;:])", r"\1", re.sub(r" {2,}", " ", text)).strip()
    return re.sub(r"(^|[.!?] )([a-z])", lambda m: m.group(1) + m.group(2).upper(), text)
