"""Filters: score-then-threshold judges of annotations, registered by name and chosen in the recipe."""

from filters.base import (
    Annotation,
    Filter,
    Verdict,
    build_filter,
    filter_class,
    filter_names,
    register_filter,
)

__all__ = [
    "Annotation",
    "Filter",
    "Verdict",
    "build_filter",
    "filter_class",
    "filter_names",
    "register_filter",
]
