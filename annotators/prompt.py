"""The paper's composite annotation prompt, from a versioned template file in `annotators/templates/`.

Five parts: the instruction, the last k frames as images, the prior memory, the expert trajectory in words and
numbers, and the format requirements; optionally grounding hints from the privileged facts. A template is plain text
with `{field}` slots and one `{images}` line where the frames go; its hash is part of the annotator's identity (and so
of the manifest), and model-backed annotators cache by the composed prompt, so editing a template never reuses
answers given to another one. A new wording is a new file (`nav_adacot_v2.txt`), never an edit of a published one.
"""

from __future__ import annotations

import hashlib
import math
import re
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np

from annotators.records import MANOEUVRES, AnnotationRequest, bearing_words, category_phrase
from sim.records import StepFacts

MAX_HISTORY_FRAMES = 32  # frames a request carries; each annotator sends its own last k of them
DEFAULT_TEMPLATE = "nav_adacot_v2"  # v2: "wait" (stand still, go on) is not "stop" (the episode ends)
TEMPLATES_DIR = Path(__file__).resolve().parent / "templates"
_IMAGES_SLOT = "{images}"
_NAME = re.compile(r"[a-z0-9_]+")


def trajectory_numbers(trajectory: np.ndarray) -> str:
    return (
        " ".join(f"({x:.2f}, {y:.2f}, {math.degrees(t):.0f})" for x, y, t in trajectory.tolist()) or "(none)"
    )


def trajectory_words(trajectory: np.ndarray, stop: bool) -> str:
    if stop or len(trajectory) == 0:
        return "stop here."
    x, y, theta = (float(v) for v in trajectory[-1])
    turn = math.degrees(theta)
    direction = "left" if turn > 0 else "right"
    turn_words = f"turning {abs(turn):.0f} degrees {direction}" if abs(turn) >= 5 else "keeping the heading"
    side = "left" if y > 0 else "right"
    return f"travel {math.hypot(x, y):.1f} m ({x:.1f} m ahead, {abs(y):.1f} m to the {side}), {turn_words}."


def grounding_hints(facts: StepFacts) -> str:
    """The simulator's facts about the current view, for models that should ground their reasoning in them."""
    seen = [
        f"{v.color} {category_phrase(v.category)} {bearing_words(v)} at {v.distance:.1f} m".strip()
        for v in sorted(facts.visible, key=lambda v: (-v.pixel_fraction, v.instance_id))
    ]
    parts = [
        f"you are in the {facts.room_type.replace('_', ' ')}",
        f"visible now: {'; '.join(seen) if seen else 'no notable objects'}",
        f"goal visible: {'yes' if facts.goal_visible else 'no'}",
    ]
    if facts.in_doorway:
        parts.append("you are in a doorway")
    if facts.room_exits > 1:
        parts.append(f"this room has {facts.room_exits} exits")
    return "Facts from the simulator (reliable): " + ", ".join(parts) + ".\n"


@dataclass(frozen=True)
class ComposedPrompt:
    """A prompt as the chat message is built: text, then the images (frames oldest first, goal photo last), text."""

    before_images: str
    images: tuple[np.ndarray, ...]
    after_images: str


def template_names() -> tuple[str, ...]:
    return tuple(sorted(p.stem for p in TEMPLATES_DIR.glob("*.txt")))


@dataclass(frozen=True)
class PromptTemplate:
    name: str
    text: str

    @property
    def hash(self) -> str:
        return hashlib.sha256(self.text.encode()).hexdigest()[:16]

    @classmethod
    def load(cls, name: str) -> PromptTemplate:
        """The template `annotators/templates/<name>.txt`; ValueError naming the known ones otherwise."""
        return _load_template(name)

    def compose(self, request: AnnotationRequest, frames: int, hints: bool) -> ComposedPrompt:
        shown = request.frames[-frames:]
        fields = {
            "task": request.task,
            "instruction": request.instruction,
            "frame_count": len(shown),
            "goal_image_note": " A photo of the goal is attached after the frames."
            if request.goal_image is not None else "",
            "memory": request.memory or "(nothing yet)",
            "trajectory_numbers": trajectory_numbers(request.trajectory),
            "trajectory_words": trajectory_words(request.trajectory, request.stop),
            "hints": grounding_hints(request.facts) if hints else "",
            "manoeuvres": ", ".join(MANOEUVRES),
        }
        before, after = self.text.split(_IMAGES_SLOT)
        images = shown + ((request.goal_image,) if request.goal_image is not None else ())
        return ComposedPrompt(before.format(**fields).rstrip("\n"), images, after.format(**fields).lstrip("\n"))


@cache
def _load_template(name: str) -> PromptTemplate:
    known = ", ".join(template_names())
    path = TEMPLATES_DIR / f"{name}.txt"
    if not _NAME.fullmatch(name) or not path.is_file():
        raise ValueError(f"template: unknown prompt template {name!r} (known: {known})")
    text = path.read_text()
    if text.count(_IMAGES_SLOT) != 1:
        raise ValueError(f"template: {path.name} must hold exactly one {_IMAGES_SLOT} slot")
    return PromptTemplate(name, text)
