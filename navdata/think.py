"""Adaptive think selection: which steps of an episode get `<think_on>`.

Key moments fire triggers; an episode's budget is `round(target_ratio * steps)`. When more steps fire than the
budget allows, earlier triggers in the recipe's list win (ties broken by a seeded hash, so selection is
deterministic); when fewer fire and `fill_to_target` is on, the steps farthest from any selected step are added
with the trigger `interval`.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass

from annotators.records import TURN_LEFT, TURN_RIGHT, expert_manoeuvre
from navdata.recipe import ThinkSpec
from sim.records import Step

FILL_TRIGGER = "interval"
# `Episode.info["facts"]` of episodes recorded without simulator facts (robot logs): their triggers come from motion
NO_SIM_FACTS = "none"


@dataclass(frozen=True)
class ThinkChoice:
    selected: bool
    triggers: tuple[str, ...]  # for a selected step: the enabled triggers that fired there, or `interval`


def fired_triggers(steps: Sequence[Step], task: str, distractor_close_m: float) -> list[tuple[str, ...]]:
    """Triggers that fire at each step, in THINK_TRIGGERS order."""
    fired: list[tuple[str, ...]] = []
    goal_seen = False
    for i, step in enumerate(steps):
        facts, prev = step.facts, steps[i - 1].facts if i else None
        room_changed = prev is not None and facts.room_id != prev.room_id
        tracking = task == "track"
        names = {
            "episode_start": i == 0,
            "goal_first_visible": facts.goal_visible and not goal_seen,
            "new_room": room_changed and facts.room_id not in prev.rooms_visited,
            "revisit": room_changed and facts.room_id in prev.rooms_visited,
            "doorway": facts.in_doorway and (prev is None or not prev.in_doorway),
            "branch": room_changed and facts.room_exits > 1,
            "target_occluded": tracking and prev is not None and prev.goal_visible and not facts.goal_visible,
            "distractor_close": tracking
            and facts.distractor_distance < distractor_close_m
            and (prev is None or prev.distractor_distance >= distractor_close_m),
            "stop": step.stop or i == len(steps) - 1,
        }
        goal_seen = goal_seen or facts.goal_visible
        fired.append(tuple(name for name, on in names.items() if on))
    return fired


def motion_triggers(steps: Sequence[Step]) -> list[tuple[str, ...]]:
    """Triggers derivable from the driven path alone: the start, the stop, and every turn decision (`branch`: the
    next manoeuvre becomes a turn). Rooms, doorways and visibility are simulator facts a robot log lacks."""
    fired: list[tuple[str, ...]] = []
    previous = None
    for i, step in enumerate(steps):
        manoeuvre = expert_manoeuvre(step.trajectory, step.stop)
        names = {
            "episode_start": i == 0,
            "branch": manoeuvre in (TURN_LEFT, TURN_RIGHT) and manoeuvre != previous,
            "stop": step.stop or i == len(steps) - 1,
        }
        previous = manoeuvre
        fired.append(tuple(name for name, on in names.items() if on))
    return fired


def _tie_break(seed: int, episode_id: str, index: int) -> str:
    return hashlib.sha256(f"{seed}/{episode_id}/{index}".encode()).hexdigest()


def select_think_steps(
    steps: Sequence[Step], task: str, episode_id: str, spec: ThinkSpec, seed: int, *, sim_facts: bool = True
) -> list[ThinkChoice]:
    fired = fired_triggers(steps, task, spec.distractor_close_m) if sim_facts else motion_triggers(steps)
    enabled = [tuple(t for t in names if t in spec.triggers) for names in fired]
    budget = round(spec.target_ratio * len(steps))
    priority = {name: rank for rank, name in enumerate(spec.triggers)}
    candidates = [i for i, names in enumerate(enabled) if names]
    candidates.sort(key=lambda i: (min(priority[t] for t in enabled[i]), _tie_break(seed, episode_id, i)))
    selected = set(candidates[:budget])
    fills: set[int] = set()
    if spec.fill_to_target:
        while len(selected) + len(fills) < budget:
            taken = sorted(selected | fills)
            fills.add(max(range(len(steps)), key=lambda i: min((abs(i - j) for j in taken), default=len(steps))))
    return [
        ThinkChoice(True, enabled[i] + ((FILL_TRIGGER,) if i in fills else ()))
        if i in selected or i in fills
        else ThinkChoice(False, ())
        for i in range(len(steps))
    ]
