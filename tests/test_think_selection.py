"""Think selection: the key moments fire, the ratio lands on target, the choice is deterministic."""

from __future__ import annotations

import dataclasses

from synthetic_episodes import make_episode

from navdata.recipe import ThinkSpec
from navdata.think import FILL_TRIGGER, fired_triggers, select_think_steps


def test_key_moments_fire_where_they_happen() -> None:
    episode = make_episode(steps=20)
    fired = fired_triggers(episode.steps, "objectnav", 1.5)
    assert fired[0] == ("episode_start",)
    assert "doorway" in fired[8]
    assert {"new_room", "branch"} <= set(fired[9])
    assert fired[12] == ("goal_first_visible",)
    assert fired[19] == ("stop",)
    assert not any(fired[i] for i in (1, 5, 10, 13, 18))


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


def test_ratio_lands_on_target_and_is_deterministic() -> None:
    spec = ThinkSpec()
    for steps in (20, 37, 80):
        episode = make_episode(steps=steps)
        choices = select_think_steps(episode.steps, "objectnav", episode.episode_id, spec, seed=3)
        assert sum(c.selected for c in choices) == round(0.16 * steps)
        assert choices == select_think_steps(episode.steps, "objectnav", episode.episode_id, spec, seed=3)
        assert all(c.triggers for c in choices if c.selected)
        assert not any(c.triggers for c in choices if not c.selected)


def test_priority_order_wins_when_the_budget_is_short() -> None:
    episode = make_episode(steps=20)  # budget 3 of the 5 steps where triggers fire
    spec = ThinkSpec(triggers=("stop", "goal_first_visible", "episode_start", "doorway", "new_room"))
    chosen = [i for i, c in enumerate(select_think_steps(episode.steps, "objectnav", "e", spec, 0)) if c.selected]
    assert chosen == [0, 12, 19]


def test_fill_to_target_adds_spaced_steps_only_when_enabled() -> None:
    episode = make_episode(steps=50)  # budget 8; triggers fire at five steps (0, 8, 9, 12, 49)
    filled = select_think_steps(episode.steps, "objectnav", "e", ThinkSpec(), 0)
    fills = [i for i, c in enumerate(filled) if FILL_TRIGGER in c.triggers]
    assert fills == [21, 30, 39]  # the middle of the longest gaps
    unfilled = select_think_steps(episode.steps, "objectnav", "e", ThinkSpec(fill_to_target=False), 0)
    assert sum(c.selected for c in unfilled) == 5


def test_disabled_triggers_do_not_select() -> None:
    episode = make_episode(steps=20)
    spec = ThinkSpec(triggers=("stop",), fill_to_target=False)
    chosen = [i for i, c in enumerate(select_think_steps(episode.steps, "objectnav", "e", spec, 0)) if c.selected]
    assert chosen == [19]
