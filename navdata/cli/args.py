"""Argument types and the one-line failure shared by every `navdata` subcommand."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import Any

# exit codes: 1 a verify mismatch or a failed write (disk full, read-only, output pipe closed), 2 a user error,
# 3 annotator failures past the error budget, 4 a failed unit
VERIFY_FAILED, USER_ERROR, ANNOTATION_FAILED, BUILD_FAILED = 1, 2, 3, 4
IO_FAILED = 1


def fail(message: str, code: int = USER_ERROR) -> int:
    """Print one line on stderr and return the exit code: a user sees what went wrong, not a traceback."""
    print(message, file=sys.stderr)
    return code


def os_error_line(error: OSError) -> str:
    """`No space left on device: PATH` rather than `[Errno 28] ...` with a traceback."""
    reason = error.strerror or str(error)
    where = f": {error.filename}" if error.filename else ""
    return f"{reason}{where} (finished work is kept; rerun the same command to resume)"


def int_within(low: int, high: int | None = None) -> Callable[[str], int]:
    """An argparse type for an integer in [low, high]."""

    def parse(text: str) -> int:
        value = int(text)
        if high is not None and not low <= value <= high:
            raise argparse.ArgumentTypeError(f"must be within {low}..{high}")
        if value < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}")
        return value

    return parse


def positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError("must be > 0")
    return value


def ratio(text: str) -> float:
    value = float(text)
    if not 0 <= value <= 1:
        raise argparse.ArgumentTypeError("must be in [0, 1]")
    return value


def setting(text: str) -> tuple[str, Any]:
    """An argparse type for `KEY=VALUE` of --set: a dotted config key and a YAML value."""
    import yaml

    key, sep, value = text.partition("=")
    if not sep or not key or any(not part for part in key.split(".")):
        raise argparse.ArgumentTypeError(f"{text!r}: expected KEY=VALUE, e.g. collect.mode=naive")
    try:
        return key, yaml.safe_load(value)
    except yaml.YAMLError:
        raise argparse.ArgumentTypeError(f"{text!r}: the value is not valid YAML") from None
