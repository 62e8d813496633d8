"""Rule-based checks: structure, length, grounding of named objects, consistency with the goal status."""

from __future__ import annotations

import re
from dataclasses import dataclass

from annotators.records import named_categories
from filters.base import MISSING, Annotation, Filter, Measurement, NoOptions, register_filter

# Reasons the model-backed annotators give for a failed call (http_<status> for any HTTP error status).
ANNOTATOR_FAILURES = ("timeout", "connection", "http_<status>", "malformed", "empty", "truncated")
_FAILURE_CODE = re.compile(r"[a-z][a-z0-9_]{0,39}")


@register_filter
class FormatFilter(Filter):
    """Both tag pairs present, balanced and non-empty; a failed annotator call is never content.

    A failed call is dropped with the annotator's own reason (timeout, http_429, truncated, ...), or
    `annotator_error` when that reason is not a short snake_case code.
    """

    name = "format"
    reasons = (
        *ANNOTATOR_FAILURES,
        "annotator_error",
        "missing_think",
        "missing_summary",
        "unbalanced_tags",
        "empty_think",
        "empty_summary",
    )
    Options = NoOptions

    def _problems(self, annotation: Annotation) -> list[str]:
        error = annotation.response.error
        if error is not None:
            return [error if _FAILURE_CODE.fullmatch(error) else "annotator_error"]
        parsed = annotation.parsed
        problems = list(parsed.problems)
        if parsed.think == "":
            problems.append("empty_think")
        if parsed.summary == "":
            problems.append("empty_summary")
        return problems

    def measure(self, annotation: Annotation) -> Measurement:
        problems = self._problems(annotation)
        return Measurement(float(len(problems)), ",".join(problems))

    def threshold(self, score: float, annotation: Annotation) -> str | None:
        return self._problems(annotation)[0] if score > 0 else None


@dataclass(frozen=True)
class LengthOptions:
    min_chars: int = 1
    max_chars: int = 2000

    def __post_init__(self) -> None:
        if self.min_chars < 0:
            raise ValueError("min_chars: must be >= 0")
        if self.max_chars < self.min_chars:
            raise ValueError("max_chars: must be >= min_chars")


class _LengthFilter(Filter):
    """Character count of one field within [min_chars, max_chars]."""

    field: str
    Options = LengthOptions

    def measure(self, annotation: Annotation) -> Measurement:
        text = getattr(annotation.parsed, self.field)
        return Measurement(float(len(text or "")))

    def threshold(self, score: float, annotation: Annotation) -> str | None:
        if score < self.options.min_chars:
            return f"{self.field}_too_short"
        if score > self.options.max_chars:
            return f"{self.field}_too_long"
        return None


@register_filter
class ThinkLengthFilter(_LengthFilter):
    name = "think_length"
    field = "think"
    reasons = ("think_too_short", "think_too_long")


@register_filter
class SummaryLengthFilter(_LengthFilter):
    name = "summary_length"
    field = "summary"
    reasons = ("summary_too_short", "summary_too_long")


@dataclass(frozen=True)
class GroundingOptions:
    max_ungrounded: int = 0  # objects named that are neither visible, seen earlier, nor in the instruction


@register_filter
class GroundingFilter(Filter):
    """No object named in the reasoning or summary that the robot has not seen and was not told about."""

    name = "grounding"
    reasons = ("hallucinated_object",)
    Options = GroundingOptions

    def measure(self, annotation: Annotation) -> Measurement:
        request, parsed = annotation.request, annotation.parsed
        allowed = (
            {v.category for v in request.facts.visible}
            | set(request.seen_before)
            | named_categories(
                " ".join(
                    (request.instruction, request.goal_description, request.goal_category, request.memory)
                )
            )
        )
        named = named_categories(f"{parsed.think or ''} {parsed.summary or ''}")
        ungrounded = sorted(named - allowed)
        return Measurement(float(len(ungrounded)), ",".join(ungrounded))

    def threshold(self, score: float, annotation: Annotation) -> str | None:
        return "hallucinated_object" if score > self.options.max_ungrounded else None


@register_filter
class GoalConsistencyFilter(Filter):
    """The goal status stated in the reasoning ("Goal: visible." / "Goal: not visible.") matches the sim's."""

    name = "goal_consistency"
    reasons = ("goal_status_missing", "goal_contradiction")
    Options = NoOptions

    def measure(self, annotation: Annotation) -> Measurement:
        stated = annotation.parsed.goal_visible
        if stated is None:
            return Measurement(MISSING, "no goal status stated")
        truth = annotation.request.facts.goal_visible
        return Measurement(float(stated == truth), f"stated visible={stated}, sim visible={truth}")

    def threshold(self, score: float, annotation: Annotation) -> str | None:
        if score == MISSING:
            return "goal_status_missing"
        return None if score == 1.0 else "goal_contradiction"
