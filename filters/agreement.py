"""Expert agreement: the manoeuvre the reasoning decides on must be the expert trajectory's next manoeuvre."""

from __future__ import annotations

from filters.base import Annotation, Filter, Measurement, NoOptions, register_filter
from filters.rules import MISSING


@register_filter
class ExpertAgreementFilter(Filter):
    name = "expert_agreement"
    reasons = ("decision_missing", "wrong_manoeuvre")
    Options = NoOptions

    def measure(self, annotation: Annotation) -> Measurement:
        stated, expert = annotation.parsed.decision, annotation.request.manoeuvre
        if stated is None:
            return Measurement(MISSING, f"expert: {expert}")
        return Measurement(float(stated == expert), f"stated: {stated}, expert: {expert}")

    def threshold(self, score: float, annotation: Annotation) -> str | None:
        if score == MISSING:
            return "decision_missing"
        return None if score == 1.0 else "wrong_manoeuvre"
