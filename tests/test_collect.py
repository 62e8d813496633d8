"""Collection in closed loop with real MuJoCo and the NMPC: takeovers at the stated step, the expert's labels at
every state reached, and the trace built into an Episode."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.collect import Supervisor, TakeoverRules, trace_episode
from sim.evaluate import Action, Evaluator, ExpertPolicy
from sim.rollout import RolloutConfig, Scene, make_specs

CFG = RolloutConfig(width=64, height=64)
K = 15


@pytest.fixture(scope="module")
def scene():
    built = Scene.build(123, rollout=CFG)  # a training apartment: collection never uses evaluation seeds
    yield built
    built.close()


class Scripted:
    """A learner that ignores what it sees and drives a fixed manoeuvre every step."""

    def __init__(self, trajectory: np.ndarray) -> None:
        self.name, self.trajectory = "scripted", trajectory.astype(np.float32)

    def reset(self, context) -> None:
        pass

    def act(self, observations, instruction):
        return Action(self.trajectory)


def turn_in_place() -> Scripted:
    return Scripted(np.array([(0.0, 0.0, 0.35 * (i + 1)) for i in range(CFG.horizon)]))


def circle(radius: float = 0.4, dphi: float = 0.55) -> Scripted:
    phi = dphi * np.arange(1, CFG.horizon + 1)
    return Scripted(np.stack([radius * np.sin(phi), radius * (1 - np.cos(phi)), phi], axis=1))


def _collect(scene, learner, mode="hybrid", task="objectnav"):
    spec = next(iter(make_specs(scene, task, 1, seed=0, cfg=CFG)))
    supervisor = Supervisor(ExpertPolicy(CFG), mode, TakeoverRules(window=K))
    result = Evaluator(CFG, trace=True).run_episode(scene, spec, learner, supervisor)
    return spec, supervisor, result


def test_a_learner_turning_in_place_is_taken_over_at_exactly_step_k(scene) -> None:
    _, supervisor, result = _collect(scene, turn_in_place())
    assert (supervisor.takeover_step, supervisor.takeover_reason) == (K, "stuck")
    actors = [s.actor for s in result.trace.steps]
    assert actors[:K] == ["policy"] * K and set(actors[K:]) == {"expert"}
    assert result.success == 1.0  # the expert then drives to the goal and stops there


def test_a_circling_learner_is_taken_over_as_oscillating(scene) -> None:
    _, supervisor, result = _collect(scene, circle())
    assert supervisor.takeover_reason == "oscillating" and K <= supervisor.takeover_step <= 3 * K
    assert result.success == 1.0


def test_rules_on_hand_made_paths() -> None:
    from sim.records import Pose

    rules = TakeoverRules(window=4)
    assert rules.judge([Pose(0, 0, 0)] * 4) == ""  # not a whole window yet
    assert rules.judge([Pose(0.01 * i, 0, i) for i in range(5)]) == "stuck"
    back_and_forth = [Pose(0.5 * (i % 2), 0, 0) for i in range(5)]
    assert rules.judge(back_and_forth) == "oscillating"
    assert rules.judge([Pose(0.3 * i, 0, 0) for i in range(5)]) == ""  # driving on: fine


def test_labels_are_the_experts_at_every_state_reached_and_the_takeover_follows_its_path(scene) -> None:
    spec, supervisor, result = _collect(scene, turn_in_place())
    steps = result.trace.steps
    probe = ExpertPolicy(CFG)  # the expert asked afresh at each recorded pose gives the same label
    state = {"scene": scene, "spec": spec}
    from sim.policy import EpisodeContext

    for s in steps[:K + 3]:
        state.update(pose=lambda p=s.pose: p, step=lambda i=s.index: i)
        probe.reset(EpisodeContext(spec.task, spec.instruction, CFG.step_dt, None, state))
        expected = probe.act([], spec.instruction)
        np.testing.assert_allclose(s.expert.trajectory, expected.trajectory, atol=1e-6)
    for s in steps[:K]:  # policy steps: what was driven is the learner's turn, the label is the expert's
        assert s.actor == "policy" and not np.allclose(s.action.trajectory, s.expert.trajectory)
    for s in steps[K:]:
        assert s.actor == "expert" and s.action is s.expert
    episode = trace_episode(result.trace)
    assert [st.actor for st in episode.steps] == [s.actor for s in steps][:len(episode.steps)]
    assert episode.steps[-1].stop and not any(st.stop for st in episode.steps[:-1])
    assert episode.info["takeover_step"] == K and episode.info["takeover_reason"] == "stuck"
    goal_distances = [st.facts.goal_distance for st in episode.steps[K:]]
    assert goal_distances[-1] < 1.0 and goal_distances[-1] < goal_distances[0]  # the expert's path to the goal
    ahead = [st.trajectory[0, 0] for st in episode.steps[K:-1]]
    assert np.mean(ahead) > 0  # labels drive forward, not the learner's spin


def test_naive_never_takes_over_and_expert_mode_never_asks_the_learner(scene) -> None:
    _, naive, result = _collect(scene, turn_in_place(), mode="naive")
    assert naive.takeover_step is None and {s.actor for s in result.trace.steps} == {"policy"}
    assert result.success == 0.0

    class Refuses(Scripted):
        def act(self, observations, instruction):
            raise AssertionError("the learner was asked in expert mode")

    _, expert, result = _collect(scene, Refuses(np.zeros((CFG.horizon, 3))), mode="expert")
    assert expert.takeover_reason == "expert_only" and result.success == 1.0
    assert math.isclose(result.spl, result.spl) and {s.actor for s in result.trace.steps} == {"expert"}
