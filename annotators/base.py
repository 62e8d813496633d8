"""The annotator interface and registry.

An annotator takes a batch of requests and returns one response per request, in order. Offline annotators
(`privileged`) and model-backed ones (an OpenAI-compatible HTTP client, a local transformers model) share this
interface; a failure is reported in `AnnotationResponse.error`, never disguised as content.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, ClassVar, Protocol

from annotators.records import AnnotationRequest, AnnotationResponse, AnnotatorIdentity


class Annotator(Protocol):
    Options: ClassVar[type]  # a dataclass of the options a recipe may set

    @property
    def identity(self) -> AnnotatorIdentity: ...

    def annotate(self, requests: Sequence[AnnotationRequest]) -> list[AnnotationResponse]: ...


_REGISTRY: dict[str, type] = {}


def register_annotator(name: str) -> Callable[[type], type]:
    def add(cls: type) -> type:
        if name in _REGISTRY:
            raise ValueError(f"annotator {name!r} registered twice")
        _REGISTRY[name] = cls
        return cls

    return add


def annotator_names() -> tuple[str, ...]:
    _load_builtin_annotators()
    return tuple(sorted(_REGISTRY))


def annotator_class(name: str) -> type:
    _load_builtin_annotators()
    return _REGISTRY[name]


def build_annotator(name: str, options: Any) -> Annotator:
    return annotator_class(name)(options)


def _load_builtin_annotators() -> None:
    import annotators.privileged  # noqa: F401  (registers itself)
