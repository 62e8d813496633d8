"""Closed-loop evaluation with real MuJoCo rendering and the NMPC in the loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.evaluate import Action, Evaluator, ExpertPolicy, ExplorePolicy, RandomPolicy, aggregate
from sim.rollout import RolloutConfig, Scene, make_specs

CFG = RolloutConfig(width=64, height=64)


@pytest.fixture(scope="module")
def scene():
    built = Scene.build(900_123, rollout=CFG)
    yield built
    built.close()


def _spec(scene, task, index=0, split=None):
    return list(make_specs(scene, task, index + 1, seed=0, cfg=CFG, task_split=split))[index]


class NeverStops(ExpertPolicy):
    """The expert's driving without its STOP: reaches the goal, never claims it."""

    def act(self, observations, instruction):
        action = super().act(observations, instruction)
        return Action(action.trajectory, stop=False) if not action.stop else Action(np.zeros((CFG.horizon, 3)))


class StraightAhead:
    """Drives forward at full speed whatever it sees: it must hit walls and be blocked."""

    name = "straight"

    def reset(self, context):
        pass

    def act(self, observations, instruction):
        return Action(np.array([[0.5 * (k + 1), 0.0, 0.0] for k in range(CFG.horizon)], np.float32))


class Garbage:
    name = "garbage"

    def __init__(self, trajectory):
        self.trajectory = trajectory

    def reset(self, context):
        pass

    def act(self, observations, instruction):
        return Action(self.trajectory)


def test_expert_succeeds_with_high_spl(scene):
    ev = Evaluator(CFG)
    for task in ("objectnav", "imagenav", "ovon"):
        result = ev.run_episode(scene, _spec(scene, task), ExpertPolicy(CFG))
        assert result.called_stop
        assert result.success == 1.0, result
        assert result.d_end < 0.1
        assert 0.8 < result.spl <= 1.0
        assert result.collisions == 0


def test_exploring_expert_succeeds_in_closed_loop_with_lower_spl(scene):
    """It searches before it has seen the goal, so it drives farther than the shortest path for the same success."""
    ev = Evaluator(CFG)
    explore, shortest = [], []
    for task in ("objectnav", "imagenav", "ovon"):
        for index in (0, 1):
            spec = _spec(scene, task, index)
            explore.append(ev.run_episode(scene, spec, ExplorePolicy(CFG)))
            shortest.append(ev.run_episode(scene, spec, ExpertPolicy(CFG)))
    assert all(r.success == 1.0 and r.collisions == 0 for r in explore), explore
    assert all(e.path_length >= s.path_length - 0.3 for e, s in zip(explore, shortest, strict=True))
    assert np.mean([r.spl for r in explore]) < np.mean([r.spl for r in shortest])
    assert sum(r.steps for r in explore) > sum(r.steps for r in shortest)


def test_success_requires_stop(scene):
    spec = _spec(scene, "objectnav")
    expert = Evaluator(CFG).run_episode(scene, spec, ExpertPolicy(CFG))
    budget = RolloutConfig(width=64, height=64, max_steps=expert.steps + 10)
    result = Evaluator(budget).run_episode(scene, spec, NeverStops(budget))
    assert not result.called_stop
    assert result.success == 0.0 and result.spl == 0.0
    assert result.soft_spl > 0.5  # it did get there
    assert result.steps == budget.max_steps


def test_random_policy_rarely_succeeds(scene):
    ev = Evaluator(CFG)
    policy = RandomPolicy(CFG, seed=1)
    results = [ev.run_episode(scene, spec, policy) for spec in make_specs(scene, "objectnav", 4, seed=0, cfg=CFG)]
    assert aggregate(results)["SR"] <= 0.25


def test_collisions_are_blocked_not_passed_through(scene):
    ev = Evaluator(RolloutConfig(width=64, height=64, max_steps=40))
    spec = _spec(scene, "objectnav")
    result = ev.run_episode(scene, spec, StraightAhead())
    assert result.collisions > 0
    assert result.path_length < 40 * 0.8 * CFG.step_dt  # blocked moves do not count as travel
    assert result.success == 0.0


@pytest.mark.parametrize("trajectory", [np.full((8, 3), np.nan), np.zeros((3,)), np.zeros((0, 3))])
def test_malformed_policy_output_does_not_move_the_robot(scene, trajectory):
    ev = Evaluator(RolloutConfig(width=64, height=64, max_steps=5))
    result = ev.run_episode(scene, _spec(scene, "objectnav"), Garbage(trajectory))
    assert result.path_length == pytest.approx(0.0, abs=0.05)
    assert result.steps == 5


def test_tracking_expert_follows_and_standing_still_loses_the_target(scene):
    ev = Evaluator(CFG)
    spec = _spec(scene, "track", split="stt")
    follow = ev.run_episode(scene, spec, ExpertPolicy(CFG))
    assert follow.success == 1.0 and not follow.target_collision and not follow.lost
    assert follow.following_steps >= 0.7 * follow.reference_length
    still = ev.run_episode(scene, spec, Garbage(np.zeros((CFG.horizon, 3), np.float32)))
    assert still.success == 0.0
    assert still.following_steps < follow.following_steps
    figures = aggregate([follow, still])
    pooled = (follow.following_steps + still.following_steps) / (
        max(follow.reference_length, follow.steps) + max(still.reference_length, still.steps))
    assert math.isclose(figures["TR"], pooled)
    assert figures["SR"] == 0.5


@pytest.mark.parametrize("task", ["objectnav", "track"])
def test_a_trace_records_every_step_as_data_and_changes_no_figure(scene, task: str) -> None:
    spec = _spec(scene, task)
    plain = Evaluator(CFG).run_episode(scene, spec, ExpertPolicy(CFG))
    traced = Evaluator(CFG, trace=True).run_episode(scene, spec, ExpertPolicy(CFG))
    assert plain.trace is None and traced.trace is not None
    assert (traced.success, traced.steps, traced.path_length) == (plain.success, plain.steps, plain.path_length)
    steps = traced.trace.steps
    assert len(steps) == traced.steps and [s.index for s in steps] == list(range(traced.steps))
    assert steps[0].pose == spec.start and traced.trace.scene_seed == scene.seed
    assert all(s.rgb.shape == (CFG.height, CFG.width, 3) for s in steps)
    assert all(v.pixel_fraction >= CFG.visible_fraction for s in steps for v in s.facts.visible)
    assert all(s.facts.goal_visible == any(v.instance_id in spec.goal.instance_ids for v in s.facts.visible)
               for s in steps)
    moved = [math.hypot(b.pose.x - a.pose.x, b.pose.y - a.pose.y) for a, b in zip(steps, steps[1:], strict=False)]
    assert 0.95 * traced.path_length <= sum(moved) <= traced.path_length + 1e-6  # chords of a driven path
    if task == "objectnav":
        assert steps[-1].action is not None and steps[-1].action.stop and traced.success == 1.0
        assert steps[-1].facts.goal_distance < steps[0].facts.goal_distance and steps[-1].facts.room_id
        assert steps[-1].facts.rooms_visited[-1] == steps[-1].facts.room_id
    else:
        assert all(s.action is not None for s in steps[:-1]) and steps[-1].action is None
    assert "trace" not in __import__("sim.evaluate", fromlist=["result_records"]).result_records([traced])[0]
