"""Consistency: a text must not contradict itself or the facts of its step.

What we found by hand in the mini build, as rules: an arrival ("I stop", "I have arrived") on a step where the
episode goes on; a stop while the text says the goal is out of sight (goal tasks: a stop there ends the episode
short of the goal); a room judged by its furniture in a view said to be empty, or with nothing visible in the room
the robot stands in; a view called empty while objects are visible. Visibility is the facts' own (already at the
build's visibility threshold), so "visible" means what grounding and the goal status mean by it.
"""

from __future__ import annotations

import re

from filters.base import Annotation, Filter, Measurement, NoOptions, register_filter

ARRIVAL = re.compile(r"\b(i stop\b|so i stop|i have arrived|i am where i need to be|i am done|this is the spot|"
                     r"the task is (done|complete))", re.IGNORECASE)
GOAL_NOT_VISIBLE = re.compile(r"goal\s*:\s*not\s+visible", re.IGNORECASE)
EMPTY_VIEW = re.compile(r"\b(only walls|nothing notable|no furniture|view is empty|nothing (of note|in view)|"
                        r"bare walls)\b", re.IGNORECASE)
FURNITURE_CLAIM = re.compile(r"\b(judging by the furniture|the furniture (says|tells|shows)|by its furniture)\b",
                             re.IGNORECASE)


def contradictions(text: str, stop: bool, task: str) -> list[str]:
    """The contradictions a text shows on its own and against its step's stop flag, in the filter's reasons."""
    found = []
    if ARRIVAL.search(text) and not stop:
        found.append("stop_wording_on_non_stop")
    if stop and task != "track" and GOAL_NOT_VISIBLE.search(text):
        found.append("stop_goal_not_visible")
    if FURNITURE_CLAIM.search(text) and EMPTY_VIEW.search(text):
        found.append("room_claim_empty_view")
    return found


@register_filter
class ConsistencyFilter(Filter):
    name = "consistency"
    reasons = ("stop_wording_on_non_stop", "stop_goal_not_visible", "room_claim_empty_view",
               "room_claim_unsupported", "empty_view_contradicted")
    Options = NoOptions

    def _found(self, annotation: Annotation) -> list[str]:
        request, parsed = annotation.request, annotation.parsed
        text = parsed.think or ""
        found = contradictions(text, request.stop, request.task)
        facts = request.facts
        if FURNITURE_CLAIM.search(text) and not any(v.room_id == facts.room_id for v in facts.visible):
            found.append("room_claim_unsupported")
        if EMPTY_VIEW.search(text) and facts.visible:
            found.append("empty_view_contradicted")
        return list(dict.fromkeys(found))

    def measure(self, annotation: Annotation) -> Measurement:
        found = self._found(annotation)
        return Measurement(float(len(found)), ",".join(found))

    def threshold(self, score: float, annotation: Annotation) -> str | None:
        return self._found(annotation)[0] if score > 0 else None
