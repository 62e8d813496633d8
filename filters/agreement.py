"""Expert agreement: the manoeuvre the reasoning decides on must be the expert trajectory's next manoeuvre.

A stated `stop` where the expert goes on (waits or moves) gets its own reason: stopping ends the episode, so it is the
one disagreement that a policy trained on the text would turn into a failed episode.
"""

from __future__ import annotations

from annotators.records import STOP
from filters.base import MISSING, Annotation, Filter, Measurement, NoOptions, register_filter


@register_filter
class ExpertAgreementFilter(Filter):
    name = "expert_agreement"
    reasons = ("decision_missing", "premature_stop", "wrong_manoeuvre")
    Options = NoOptions

    def measure(self, annotation: Annotation) -> Measurement:
        stated, expert = annotation.parsed.decision, annotation.request.manoeuvre
        if stated is None:
            return Measurement(MISSING, f"expert: {expert}")
        return Measurement(float(stated == expert), f"stated: {stated}, expert: {expert}")

    def threshold(self, score: float, annotation: Annotation) -> str | None:
        if score == MISSING:
            return "decision_missing"
        if score == 1.0:
            return None
        return "premature_stop" if annotation.parsed.decision == STOP else "wrong_manoeuvre"
