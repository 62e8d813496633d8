"""The exploring expert with real MuJoCo rendering: it searches before it has seen the goal, records what it knew,
reaches the goal, and is less efficient than the shortest-path expert that knows where the goal is."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sim.explore import category_prior
from sim.metrics import SUCCESS_DISTANCE, goal_metrics
from sim.records import Episode
from sim.rollout import RolloutConfig, Scene, explorer_for, make_specs, run_expert

CFG = RolloutConfig(width=64, height=64)
SCENES = (3, 7)
GOAL_TASKS = ("objectnav", "ovon", "imagenav")


@pytest.fixture(scope="module")
def rolled():
    """Per scene, every goal task twice, each spec driven by both experts."""
    out: list[tuple[Scene, object, Episode, Episode]] = []
    scenes = [Scene.build(seed, rollout=CFG) for seed in SCENES]
    for scene in scenes:
        for task in GOAL_TASKS:
            for spec in make_specs(scene, task, 2, seed=0, cfg=CFG):
                shortest = run_expert(scene, dataclasses.replace(spec, expert="shortest"), CFG)
                explore = run_expert(scene, dataclasses.replace(spec, expert="explore"), CFG)
                out.append((scene, spec, shortest, explore))
    yield out
    for scene in scenes:
        scene.close()


def _success_spl(ep: Episode) -> tuple[float, float]:
    m = goal_metrics(True, ep.geodesic_start, ep.steps[-1].facts.goal_distance, ep.path_length,
                     SUCCESS_DISTANCE[ep.task])
    return m.success, m.spl


def test_it_never_heads_for_the_goal_before_the_goal_is_visible(rolled) -> None:
    """Up to the first frame with the goal in view (at the visibility threshold), the explorer's poses are exactly
    those of a search that knows only the floor plan and the goal's category."""
    for scene, spec, _, ep in rolled:
        seen = ep.info["search"]["goal_seen_at"]
        visible = [s.facts.goal_visible for s in ep.steps]
        assert seen is not None and not ep.info["search"]["fallback"], ep.episode_id
        assert visible[seen] and not any(visible[:seen]), ep.episode_id
        blind = explorer_for(scene, dataclasses.replace(spec, expert="explore"), CFG)
        search = [spec.start]
        while len(search) <= seen:
            leg = blind.next_leg(search[-1])
            assert leg, f"{ep.episode_id}: the search ran out before step {seen}"
            search += leg
        assert [s.pose for s in ep.steps[:seen + 1]] == search[:seen + 1], ep.episode_id
        reasons = [s.facts.search_reason for s in ep.steps]
        assert "goal_seen" not in reasons[:seen] and set(reasons[seen:]) == {"goal_seen"}, ep.episode_id


def test_it_searches_likely_rooms_first_and_records_what_it_knew(rolled) -> None:
    legs = 0
    for scene, spec, _, ep in rolled:
        ruled: tuple[str, ...] = ()
        for a, b in zip(ep.steps, ep.steps[1:], strict=False):
            assert set(ruled) <= set(b.facts.rooms_ruled_out) or b.facts.search_reason == "goal_seen"
            ruled = b.facts.rooms_ruled_out
            if b.facts.room_id != a.facts.room_id and "outside" not in (a.facts.room_id, b.facts.room_id):
                assert b.facts.exits_taken[-1] == f"{a.facts.room_id}>{b.facts.room_id}"
            for exit_ in b.facts.exits_open:
                start, end = exit_.split(">")
                assert start in b.facts.rooms_visited and end not in b.facts.rooms_visited
        heads = [s for s in ep.steps if s.facts.search_reason in ("prior", "nearest")]
        for s in heads:
            assert s.facts.next_room and s.facts.next_room not in s.facts.rooms_ruled_out
            if s.facts.search_reason == "prior":  # chosen over a nearer room for the goal's likelihood there
                room = scene.layout.room(s.facts.next_room)
                assert category_prior(spec.goal.category, room.room_type) > 0.05
        legs += len({s.facts.next_room for s in heads})
    assert legs > len(rolled) / 2  # most episodes search at least one room beyond the start


def test_it_reaches_the_goal_less_efficiently_than_the_shortest_path(rolled) -> None:
    explore = np.array([_success_spl(ep) for *_, ep in rolled])
    shortest = np.array([_success_spl(ep) for _, _, ep, _ in rolled])
    assert explore[:, 0].mean() >= 0.95 and shortest[:, 0].mean() == 1.0
    assert explore[:, 1].mean() < shortest[:, 1].mean() - 0.02
    assert all(len(e.steps) >= len(s.steps) for _, _, s, e in rolled)
    assert all(e.steps[-1].stop and not any(x.stop for x in e.steps[:-1]) for *_, e in rolled)


def test_it_is_deterministic_per_seed(rolled) -> None:
    scene, spec, _, ep = rolled[0]
    again = run_expert(scene, dataclasses.replace(spec, expert="explore"), CFG)
    assert [s.pose for s in again.steps] == [s.pose for s in ep.steps]
    assert [s.facts for s in again.steps] == [s.facts for s in ep.steps]


def test_the_explore_share_picks_experts_per_episode_without_changing_the_specs() -> None:
    scene = Scene.build(SCENES[0], rollout=CFG)
    try:
        shares = {}
        for share in (0.0, 0.5, 1.0):
            cfg = dataclasses.replace(CFG, explore_share=share)
            shares[share] = list(make_specs(scene, "objectnav", 8, seed=1, cfg=cfg))
        assert {s.expert for s in shares[0.0]} == {"shortest"} and {s.expert for s in shares[1.0]} == {"explore"}
        assert {s.expert for s in shares[0.5]} == {"shortest", "explore"}
        strip = [[dataclasses.replace(s, expert="") for s in specs] for specs in shares.values()]
        assert all(repr(x) == repr(strip[0]) for x in strip)
        assert all(s.expert == "shortest" for s in make_specs(scene, "track", 2, seed=1,
                                                              cfg=dataclasses.replace(CFG, explore_share=1.0)))
    finally:
        scene.close()
