"""The one parser of annotator output, shared by every annotator. The text is untrusted model output."""

from __future__ import annotations

import re

from annotators.records import MANOEUVRES, ParsedResponse

_TAGS = ("think", "summary")
_DECISION = re.compile(r"decision\s*:\s*(" + "|".join(MANOEUVRES) + r")\b", re.IGNORECASE)
_GOAL = re.compile(r"goal\s*:\s*(not\s+visible|visible)\b", re.IGNORECASE)


def _extract(text: str, tag: str, problems: list[str]) -> str | None:
    opens, closes = text.count(f"<{tag}>"), text.count(f"</{tag}>")
    if opens == 0 and closes == 0:
        problems.append(f"missing_{tag}")
        return None
    start, end = text.find(f"<{tag}>"), text.find(f"</{tag}>")
    if opens != 1 or closes != 1 or end < start:
        problems.append("unbalanced_tags")
        return None
    body = text[start + len(tag) + 2 : end]
    if any(f"<{other}>" in body or f"</{other}>" in body for other in _TAGS):
        problems.append("unbalanced_tags")
        return None
    return body.strip()


def parse_response(text: str) -> ParsedResponse:
    problems: list[str] = []
    think = _extract(text, "think", problems)
    summary = _extract(text, "summary", problems)
    decisions = _DECISION.findall(think or "")
    goals = _GOAL.findall(think or "")
    return ParsedResponse(
        think=think,
        summary=summary,
        decision=decisions[-1].lower() if decisions else None,
        goal_visible=(not goals[-1].lower().startswith("not")) if goals else None,
        problems=tuple(dict.fromkeys(problems)),
    )
