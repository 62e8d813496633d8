"""Every failure a user can meet, and the one line and exit code it becomes: one table for every command.

Codes: 1 a verify mismatch or a failed write, 2 a user error (bad input, a refused output, an annotator or
executor that cannot work at all), 3 annotator failures past the recipe's error budget, 4 a failed work unit.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

from navdata.cli.args import ANNOTATION_FAILED, BUILD_FAILED, USER_ERROR, VERIFY_FAILED, fail


def _table() -> list[tuple[tuple[type[BaseException], ...], str, int]]:
    """(exception types, the line's prefix, exit code), first match wins; imported only when something failed."""
    from annotators import AnnotatorUnavailable, ErrorBudgetExceeded
    from navdata.build import BuildFailed, BuildRefused
    from navdata.execution.executors import ExecutorUnavailable
    from navdata.fsutil import OutputRefused
    from navdata.loop import LoopError
    from navdata.manifest import VerifyError
    from navdata.mix import MixError
    from navdata.recipe import RecipeError
    from navdata.sources.rosbag import IngestError

    return [
        ((BuildFailed,), "build failed", BUILD_FAILED),
        ((ErrorBudgetExceeded,), "{command} stopped", ANNOTATION_FAILED),
        ((AnnotatorUnavailable,), "annotator unavailable", USER_ERROR),
        ((ExecutorUnavailable,), "executor unavailable", USER_ERROR),
        ((VerifyError,), "verify failed", VERIFY_FAILED),
        ((RecipeError,), "{spec} error", USER_ERROR),
        ((BuildRefused, MixError, IngestError, LoopError, OutputRefused), "{command} refused", USER_ERROR),
    ]


def reported(command: str, spec: str = "recipe") -> Callable[[Callable[..., int]], Callable[..., int]]:
    """Decorate a command's handler: an error in the table becomes its one line and exit code (`{command}` and
    `{spec}` name the command and its input file in the line); anything else propagates to `main`."""

    def wrap(handler: Callable[..., int]) -> Callable[..., int]:
        @functools.wraps(handler)
        def run(*args: Any, **kwargs: Any) -> int:
            try:
                return handler(*args, **kwargs)
            except Exception as error:
                for types, prefix, code in _table():
                    if isinstance(error, types):
                        return fail(f"{prefix.format(command=command, spec=spec)}: {error}", code)
                raise

        return run

    return wrap
