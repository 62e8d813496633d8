"""Filter interface and registry: each filter scores an annotation, then thresholds the score.

A filter never drops silently: `judge` returns a `Verdict` with keep/drop, a reason from the filter's declared
reasons, the score and the threshold it was compared with, so thresholds can be retuned offline.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar

from annotators.records import AnnotationRequest, AnnotationResponse, ParsedResponse
from filters.builtin import BUILTIN_FILTERS
from sim.registry import Registry


@dataclass(frozen=True)
class Annotation:
    """What a filter judges: the request, the raw response and its parse."""

    request: AnnotationRequest
    response: AnnotationResponse
    parsed: ParsedResponse


@dataclass(frozen=True)
class Measurement:
    score: float
    detail: str = ""  # what the score was computed from, for the ledger


@dataclass(frozen=True)
class NoOptions:
    pass


@dataclass(frozen=True)
class Verdict:
    filter: str
    keep: bool
    reason: str | None
    score: float
    detail: str = ""


class Filter(ABC):
    """Score-then-threshold filter. Subclasses set `name`, `reasons`, `Options`, and implement the two steps:
    `measure` computes a score; `threshold` maps the score to None (keep) or one of `reasons` (drop)."""

    name: ClassVar[str]
    reasons: ClassVar[tuple[str, ...]]
    Options: ClassVar[type]

    def __init__(self, options: Any) -> None:
        self.options = options

    @abstractmethod
    def measure(self, annotation: Annotation) -> Measurement: ...

    @abstractmethod
    def threshold(self, score: float, annotation: Annotation) -> str | None: ...

    def judge(self, annotation: Annotation) -> Verdict:
        measured = self.measure(annotation)
        reason = self.threshold(measured.score, annotation)
        return Verdict(self.name, reason is None, reason, measured.score, measured.detail)


MISSING = -1.0  # score of a measurement whose input is absent (shared by every filter module)

FILTERS: Registry[type[Filter]] = Registry("filter", BUILTIN_FILTERS)


def register_filter(cls: type[Filter]) -> type[Filter]:
    """Class decorator: make the filter class available under its `name` (in recipes: `filters: [NAME]`)."""
    return FILTERS.register(cls.name)(cls)


def filter_names() -> tuple[str, ...]:
    return FILTERS.names()


def filter_class(name: str) -> type[Filter]:
    return FILTERS.get(name)


def build_filter(name: str, options: Any) -> Filter:
    return filter_class(name)(options)
