"""Adaptive think selection: which steps of an episode get `<think_on>`.

Think where a decision is made (the start, a recovery, a branch, a new room, a doorway, the goal first seen, a
revisit, the next room a search picks, the target lost or a look-alike close), rarely on straight runs, and rarely on
the stop. The recipe's `target_ratio` holds over the build, not per episode: a `ThinkBudget` carries the surplus or
shortfall from one episode to the next (one budget per work unit, so the choice does not depend on the number of
workers), and each episode's share follows how many decisions it holds. Decision-rich episodes think more, straight
ones less. Ties are broken by a seeded hash, so the selection is deterministic; with `fill_to_target` a shortfall is
filled with the steps farthest from any selected step (trigger `interval`).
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
    fired: tuple[str, ...] = ()  # the enabled triggers that fired at the step, selected or not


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
            # closed-loop collection: the expert takes the drive back from a stuck or failing learner
            "recovery": prev is not None and step.actor == "expert" and steps[i - 1].actor == "policy",
            "goal_first_visible": facts.goal_visible and not goal_seen,
            "new_room": room_changed and facts.room_id not in prev.rooms_visited,
            "revisit": room_changed and facts.room_id in prev.rooms_visited,
            # the exploring expert picks the next room to search (why is in the facts)
            "search_choice": bool(facts.next_room) and (prev is None or facts.next_room != prev.next_room),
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


# How strongly an episode's share follows its own decision density (0: every episode gets target_ratio of its steps;
# 1: its share moves one think step for every decision above or below the running average).
ADAPTIVITY = 0.7
SHARE_BOUNDS = (0.4, 2.5)  # an episode thinks on at least 0.4x and at most 2.5x target_ratio of its steps
STOP_THINK_CHANCE = 0.1  # the stop step is thought about in about one episode in ten (a decision already made)


class ThinkBudget:
    """The build's think ratio as a running account over the episodes of one work unit."""

    def __init__(self, target_ratio: float) -> None:
        self.target_ratio = target_ratio
        self.steps = 0
        self.selected = 0
        self.decisions = 0

    def allowance(self, steps: int, decisions: int) -> int:
        """Think steps for an episode of `steps` steps holding `decisions` decision steps."""
        owed = self.target_ratio * (self.steps + steps) - self.selected
        density = self.decisions / self.steps if self.steps else decisions / steps
        wanted = owed + ADAPTIVITY * (decisions - density * steps)
        low, high = (bound * self.target_ratio * steps for bound in SHARE_BOUNDS)
        return int(min(steps, max(1 if self.target_ratio > 0 else 0, round(min(max(wanted, low), high)))))

    def spend(self, steps: int, decisions: int, selected: int) -> None:
        """Book an episode's steps, decision steps and think steps."""
        self.steps += steps
        self.decisions += decisions
        self.selected += selected


def _tie_break(seed: int, episode_id: str, index: int) -> str:
    return hashlib.sha256(f"{seed}/{episode_id}/{index}".encode()).hexdigest()


def _chance(seed: int, episode_id: str, what: str) -> float:
    """A deterministic uniform draw in [0, 1) for one episode."""
    return int(hashlib.sha256(f"{seed}/{episode_id}/{what}".encode()).hexdigest()[:12], 16) / 16**12


def select_think_steps(
    steps: Sequence[Step], task: str, episode_id: str, spec: ThinkSpec, seed: int, *, sim_facts: bool = True,
    budget: ThinkBudget | None = None,
) -> list[ThinkChoice]:
    """Per step, whether it gets `<think_on>` and why. Without a `budget` the episode is its own account."""
    budget = budget or ThinkBudget(spec.target_ratio)
    fired = fired_triggers(steps, task, spec.distractor_close_m) if sim_facts else motion_triggers(steps)
    enabled = [tuple(t for t in names if t in spec.triggers) for names in fired]
    last = len(steps) - 1
    decisions = [i for i, names in enumerate(enabled) if set(names) - {"stop"}]
    count = budget.allowance(len(steps), len(decisions))
    priority = {name: rank for rank, name in enumerate(spec.triggers)}
    decisions.sort(key=lambda i: (min(priority[t] for t in enabled[i] if t != "stop"),
                                  _tie_break(seed, episode_id, i)))
    selected = set(decisions[:count])
    if "stop" in enabled[last] and last not in selected and len(selected) < count \
            and _chance(seed, episode_id, "stop") < STOP_THINK_CHANCE:
        selected.add(last)
    fills: set[int] = set()
    if spec.fill_to_target:
        free = [i for i in range(last) if i not in selected]  # the stop step is never a fill
        while len(selected) + len(fills) < count and len(fills) < len(free):
            taken = sorted(selected | fills)
            fills.add(max((i for i in free if i not in fills),
                          key=lambda i: min((abs(i - j) for j in taken), default=len(steps))))
    budget.spend(len(steps), len(decisions), len(selected) + len(fills))
    return [
        ThinkChoice(True, enabled[i] + ((FILL_TRIGGER,) if i in fills else ()), enabled[i])
        if i in selected or i in fills
        else ThinkChoice(False, (), enabled[i])
        for i in range(len(steps))
    ]
