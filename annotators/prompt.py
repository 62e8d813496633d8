"""The paper's composite annotation prompt: instruction, recent frames, prior memory, expert trajectory, format."""

from __future__ import annotations

import hashlib
import math

import numpy as np

from annotators.records import MANOEUVRES

HISTORY_FRAMES = 10

FORMAT_REQUIREMENTS = (
    "Answer in exactly this format and nothing else:\n"
    "<think>Your step-by-step reasoning about what you see, what you remember and where to go. "
    "Only name objects that are visible in the frames or mentioned in the memory. "
    'Include the sentence "Goal: visible." or "Goal: not visible." '
    'and end with "Decision: <manoeuvre>." where <manoeuvre> is one of: '
    + ", ".join(MANOEUVRES)
    + ".</think>\n"
    "<summary>One or two sentences describing the current surroundings, to be remembered later.</summary>"
)

PROMPT_TEMPLATE = (
    "You are the reasoning module of a robot performing the navigation task: {task}.\n"
    "Instruction: {instruction}\n"
    "You are given the most recent {frame_count} egocentric frames, oldest first; the last one is the current view."
    "{goal_image_note}\n"
    "Memory of the episode so far: {memory}\n"
    "The expert will move along these waypoints (robot frame: x ahead, y left, metres; heading in degrees): "
    "{trajectory_numbers}\n"
    "In words: {trajectory_words}\n"
    "Explain why this is the right move.\n"
    "{format_requirements}"
)

PROMPT_TEMPLATE_HASH = hashlib.sha256((PROMPT_TEMPLATE + FORMAT_REQUIREMENTS).encode()).hexdigest()[:16]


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


def compose_prompt(
    *,
    task: str,
    instruction: str,
    frame_count: int,
    has_goal_image: bool,
    memory: str,
    trajectory: np.ndarray,
    stop: bool,
) -> str:
    return PROMPT_TEMPLATE.format(
        task=task,
        instruction=instruction,
        frame_count=frame_count,
        goal_image_note=" A photo of the goal is attached after the frames." if has_goal_image else "",
        memory=memory or "(nothing yet)",
        trajectory_numbers=trajectory_numbers(trajectory),
        trajectory_words=trajectory_words(trajectory, stop),
        format_requirements=FORMAT_REQUIREMENTS,
    )
