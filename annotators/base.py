"""The annotator interface and registry.

An annotator takes a batch of requests and returns one response per request, in order. Offline annotators
(`privileged`) and model-backed ones (`openai` for any OpenAI-compatible server, `transformers` for a local model)
share this interface; a failure is reported in `AnnotationResponse.error`, never disguised as content.
Two conditions stop a build instead: the annotator cannot work at all (`AnnotatorUnavailable`, raised by `probe`
before any work), or its failures pass the error budget (`ErrorBudgetExceeded`). Both carry one line for the user.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Protocol

from annotators.builtin import BUILTIN_ANNOTATORS
from annotators.records import AnnotationRequest, AnnotationResponse, AnnotatorIdentity
from sim.registry import Registry

# A fractional budget is judged only once this many requests were answered, so one early failure cannot stop a build.
MIN_REQUESTS_FOR_FRACTION = 20


class AnnotatorUnavailable(Exception):
    """The annotator cannot work at all (server unreachable, model missing); one line for the user."""


class ErrorBudgetExceeded(Exception):
    """Too many requests failed; one line for the user."""


@dataclass(frozen=True)
class ErrorBudget:
    """Failed requests a build tolerates: a fraction of the requests answered so far (0 < limit < 1), or a count
    (a whole number >= 1)."""

    limit: float

    def __post_init__(self) -> None:
        if self.limit <= 0 or (self.limit >= 1 and self.limit != int(self.limit)):
            raise ValueError("error_budget: must be a fraction in (0, 1) or a whole count >= 1")

    def exceeded(self, failed: int, requested: int) -> bool:
        if self.limit >= 1:
            return failed > self.limit
        return requested >= MIN_REQUESTS_FOR_FRACTION and failed > self.limit * requested

    def describe(self) -> str:
        return f"{self.limit:.0%} of requests" if self.limit < 1 else f"{int(self.limit)} failed requests"


class Annotator(Protocol):
    Options: ClassVar[type]  # a dataclass of the options a recipe may set
    error_budget: ErrorBudget | None  # None: failures never stop the build

    @property
    def identity(self) -> AnnotatorIdentity: ...

    def probe(self) -> None:
        """Raise AnnotatorUnavailable when the annotator cannot work at all; called once before a build's units."""

    def annotate(self, requests: Sequence[AnnotationRequest]) -> list[AnnotationResponse]: ...


ANNOTATORS: Registry[type] = Registry("annotator", BUILTIN_ANNOTATORS)


def register_annotator(name: str) -> Callable[[type], type]:
    """Class decorator: make the annotator class available under `name` (in recipes: `annotator: NAME`)."""
    return ANNOTATORS.register(name)


def annotator_names() -> tuple[str, ...]:
    return ANNOTATORS.names()


def annotator_class(name: str) -> type:
    return ANNOTATORS.get(name)


def build_annotator(name: str, options: Any, workspace: Path | None = None) -> Annotator:
    """`workspace`: a directory inside the build's output where the annotator may keep state (its answer cache);
    None keeps nothing on disk."""
    return annotator_class(name)(options, workspace)
