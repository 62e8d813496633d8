"""Annotators: turn an annotation request (composite prompt + context) into reasoning and summary text."""

from annotators.base import (
    Annotator,
    AnnotatorUnavailable,
    ErrorBudget,
    ErrorBudgetExceeded,
    annotator_class,
    annotator_names,
    build_annotator,
    register_annotator,
)

__all__ = [
    "Annotator",
    "AnnotatorUnavailable",
    "ErrorBudget",
    "ErrorBudgetExceeded",
    "annotator_class",
    "annotator_names",
    "build_annotator",
    "register_annotator",
]
