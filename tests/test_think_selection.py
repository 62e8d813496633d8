"""Think selection: the key moments fire, the ratio lands on target, the choice is deterministic."""

from __future__ import annotations

import dataclasses

import numpy as np
from synthetic_episodes import make_episode

from navdata.recipe import ThinkSpec
from navdata.think import FILL_TRIGGER, ThinkBudget, fired_triggers, select_think_steps


def test_key_moments_fire_where_they_happen() -> None:
    episode = make_episode(steps=20)
    fired = fired_triggers(episode.steps, "objectnav", 1.5)
    assert fired[0] == ("episode_start",)
    assert "doorway" in fired[8]
    assert {"new_room", "branch"} <= set(fired[9])
    assert fired[12] == ("goal_first_visible",)
    assert fired[19] == ("stop",)
    assert not any(fired[i] for i in (1, 5, 10, 13, 18))


def test_the_search_picking_its_next_room_is_a_decision() -> None:
    episode = make_episode(steps=20)
    for i, step in enumerate(episode.steps):
        room = "kitchen_0" if i < 11 else "bathroom_0" if i < 16 else ""  # then the goal is seen: no next room
        step.facts = dataclasses.replace(step.facts, next_room=room, search_reason="prior" if room else "goal_seen")
    fired = fired_triggers(episode.steps, "objectnav", 1.5)
    assert [i for i, names in enumerate(fired) if "search_choice" in names] == [0, 11]
    assert not any("search_choice" in names for names in fired_triggers(make_episode(steps=20).steps, "objectnav",
                                                                         1.5))


def test_the_expert_taking_over_is_a_recovery_decision() -> None:
    episode = make_episode(steps=20)  # collected in closed loop: the learner drives, the expert takes over at 7
    for i, step in enumerate(episode.steps):
        step.actor = "policy" if i < 7 else "expert"
    fired = fired_triggers(episode.steps, "objectnav", 1.5)
    assert [i for i, names in enumerate(fired) if "recovery" in names] == [7]
    assert not any("recovery" in names for names in fired_triggers(make_episode(steps=20).steps, "objectnav", 1.5))
    chosen = select_think_steps(episode.steps, "objectnav", episode.episode_id, ThinkSpec(target_ratio=0.1,
                                fill_to_target=False), seed=0)
    assert chosen[7].selected and "recovery" in chosen[7].triggers


def test_tracking_triggers() -> None:
    episode = make_episode(task="track", steps=10)
    steps = episode.steps
    steps[3].facts = dataclasses.replace(steps[3].facts, distractor_distance=1.0)
    steps[4].facts = dataclasses.replace(steps[4].facts, goal_visible=True)
    steps[5].facts = dataclasses.replace(steps[5].facts, goal_visible=False)
    fired = fired_triggers(steps, "track", 1.5)
    assert "distractor_close" in fired[3]
    assert "target_occluded" in fired[5]
    assert "target_occluded" not in fired_triggers(steps, "objectnav", 1.5)[5]


def _varied_episodes(count: int) -> list:
    """Episodes of 20-80 steps with 0-6 extra doorway passages: some decision-rich, some straight."""
    rng = np.random.default_rng(0)
    episodes = []
    for j in range(count):
        episode = make_episode(f"scene_000-objectnav-{j:04d}", steps=int(rng.integers(20, 81)))
        for i in rng.choice(np.arange(14, len(episode.steps) - 1), size=int(rng.integers(0, 7)), replace=False):
            episode.steps[i].facts = dataclasses.replace(episode.steps[i].facts, in_doorway=True)
        episodes.append(episode)
    return episodes


def _select(episodes, spec: ThinkSpec, seed: int = 3) -> list[list]:
    budget = ThinkBudget(spec.target_ratio)
    return [select_think_steps(e.steps, "objectnav", e.episode_id, spec, seed, budget=budget) for e in episodes]


def test_the_ratio_holds_over_the_build_while_episodes_vary_with_their_decisions() -> None:
    spec = ThinkSpec()
    episodes = _varied_episodes(60)
    chosen = _select(episodes, spec)
    total = sum(len(c) for c in chosen)
    selected = sum(x.selected for c in chosen for x in c)
    assert abs(selected / total - spec.target_ratio) <= 0.01, selected / total
    ratios = [sum(x.selected for x in c) / len(c) for c in chosen]
    assert max(ratios) - min(ratios) > 0.08, ratios  # not a fixed quota per episode
    decision_rich = [r for r, e in zip(ratios, episodes, strict=True)
                     if sum(s.facts.in_doorway for s in e.steps) / len(e.steps) > 0.08]
    straight = [r for r, e in zip(ratios, episodes, strict=True)
                if sum(s.facts.in_doorway for s in e.steps) / len(e.steps) < 0.03]
    assert decision_rich and straight and np.mean(decision_rich) > np.mean(straight) + 0.03
    stops = sum(c[-1].selected for c in chosen)
    assert stops <= 0.05 * selected, (stops, selected)
    assert chosen == _select(episodes, spec)  # deterministic
    assert all(x.triggers for c in chosen for x in c if x.selected)
    assert not any(x.triggers for c in chosen for x in c if not x.selected)


def test_priority_order_wins_when_the_budget_is_short() -> None:
    episode = make_episode(steps=20)  # budget 3 of the 4 decision steps (the stop is not a decision)
    spec = ThinkSpec(triggers=("stop", "goal_first_visible", "episode_start", "doorway", "new_room"))
    chosen = [i for i, c in enumerate(select_think_steps(episode.steps, "objectnav", "e", spec, 0)) if c.selected]
    assert chosen == [0, 8, 12]


def test_fill_to_target_adds_spaced_steps_only_when_enabled() -> None:
    episode = make_episode(steps=50)  # budget 8; decisions at four steps (0, 8, 9, 12)
    filled = select_think_steps(episode.steps, "objectnav", "e", ThinkSpec(), 0)
    fills = [i for i, c in enumerate(filled) if FILL_TRIGGER in c.triggers]
    assert fills == [21, 30, 39, 48]  # the middle of the longest gaps, never the stop step
    unfilled = select_think_steps(episode.steps, "objectnav", "e", ThinkSpec(fill_to_target=False), 0)
    assert sum(c.selected for c in unfilled) == 4


def test_disabled_triggers_do_not_select() -> None:
    episode = make_episode(steps=20)
    spec = ThinkSpec(triggers=("doorway",), fill_to_target=False)
    chosen = [i for i, c in enumerate(select_think_steps(episode.steps, "objectnav", "e", spec, 0)) if c.selected]
    assert chosen == [8]
