"""Post-training's RL term: PPO-clip and REINFORCE++ advantages on hand-worked numbers, the Gaussian head's capped
log-probability, and the rewards of scripted learners driven in closed loop (real MuJoCo, the NMPC)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from sim.collect import RewardRules, SampledAction, Supervisor, TakeoverRules, trace_episode
from sim.evaluate import Evaluator, ExpertPolicy
from sim.rollout import RolloutConfig, Scene, make_specs
from trainers.rl import discounted_to_episode_end, normalised_advantages, ppo_clip, split_outputs, trajectory_log_prob

CFG = RolloutConfig(width=64, height=64)
K = 15


def test_ppo_clip_on_a_hand_worked_batch() -> None:
    ratio = torch.tensor([1.5, 0.5, 1.1, 0.7, 5.0])
    new = torch.log(ratio).requires_grad_()
    advantage = torch.tensor([1.0, 1.0, -1.0, -1.0, -1.0])
    terms = ppo_clip(new, torch.zeros(5), advantage, clip=0.2)
    # min(rA, clip(r)A): 1.5 -> 1.2 (clipped above, A > 0); 0.5 -> 0.5 (not clipped: the pessimistic side);
    # 1.1 -> -1.1 (inside); 0.7 -> -0.8 (clipped below, A < 0); 5.0 -> -5.0, bounded by the dual clip at 3 A = -3
    assert terms["rl_loss"].item() == pytest.approx(-(1.2 + 0.5 - 1.1 - 0.8 - 3.0) / 5)
    assert terms["rl_clip_frac"].item() == pytest.approx(0.8)
    assert terms["rl_ratio"].item() == pytest.approx(ratio.mean().item())
    terms["rl_loss"].backward()
    # d loss / d logp = -A r / 5 where the unclipped term is the minimum, 0 where a clipped one decides
    assert new.grad.tolist() == pytest.approx([0.0, -0.5 / 5, 1.1 / 5, 0.0, 0.0])


def test_ppo_clip_takes_one_ratio_per_coordinate_with_the_rows_advantage() -> None:
    # row 0 (A = 1): coordinates at ratios 1.5 and 1.0; row 1 (A = -1): 0.7 and 1.1
    log_ratio = torch.log(torch.tensor([[1.5, 1.0], [0.7, 1.1]]))
    terms = ppo_clip(log_ratio, torch.zeros(2, 2), torch.tensor([1.0, -1.0]), clip=0.2)
    assert terms["rl_loss"].item() == pytest.approx(-(1.2 + 1.0 - 0.8 - 1.1) / 4)
    assert terms["rl_clip_frac"].item() == pytest.approx(0.5)


def test_advantages_are_returns_normalised_over_the_batch() -> None:
    a = normalised_advantages(np.array([1.0, 2.0, 3.0, 4.0]))
    assert a.tolist() == pytest.approx([-1.5 / math.sqrt(1.25), -0.5 / math.sqrt(1.25), 0.5 / math.sqrt(1.25),
                                        1.5 / math.sqrt(1.25)], rel=1e-5)
    assert normalised_advantages(np.full(3, 7.0)).tolist() == [0.0, 0.0, 0.0]  # no signal, no push


def test_the_kl_penalty_is_carried_back_along_each_episode_in_step_order() -> None:
    # two episodes interleaved and out of step order; gamma 0.5: a's steps 1, 2, 3 hold 1, 2, 4; b's 1, 2 hold 8, 16
    values = np.array([4.0, 8.0, 1.0, 16.0, 2.0])
    episodes = np.array(["a", "b", "a", "b", "a"], dtype=object)
    steps = np.array([3, 1, 1, 2, 2])
    out = discounted_to_episode_end(values, episodes, steps, gamma=0.5)
    assert out.tolist() == [4.0, 8.0 + 0.5 * 16.0, 1.0 + 0.5 * 2.0 + 0.25 * 4.0, 16.0, 2.0 + 0.5 * 4.0]


def test_log_prob_of_the_head_with_its_std_capped() -> None:
    mean = torch.zeros(1, 8, 3)
    action = torch.full((1, 8, 3), 0.05)
    # log_std 0 (std 1, the untrained head) is capped at max_std 0.05: each coordinate is one std away
    expected = 24 * (-math.log(0.05) - 0.5 * math.log(2 * math.pi) - 0.5)
    assert trajectory_log_prob(mean, torch.zeros(1, 8, 3), action, 0.05).item() == pytest.approx(expected, rel=1e-5)
    below = torch.full((1, 8, 3), math.log(0.01))  # below the cap: the head's own std
    expected = 24 * (-math.log(0.01) - 0.5 * math.log(2 * math.pi) - 12.5)
    assert trajectory_log_prob(mean, below, action, 0.05).item() == pytest.approx(expected, rel=1e-5)


def test_split_outputs_separates_the_sft_and_rl_rows() -> None:
    out = {"logits": torch.arange(5.0)[:, None], "labels": torch.arange(5), "owner": torch.tensor([0, 0, 1, 2, 2]),
           "mean": torch.arange(3.0), "log_std": torch.arange(3.0), "stop_logit": torch.arange(3.0)}
    first, rest = split_outputs(out, 2)
    assert first["labels"].tolist() == [0, 1, 2] and first["owner"].tolist() == [0, 0, 1]
    assert rest["labels"].tolist() == [3, 4] and rest["owner"].tolist() == [0, 0]
    assert first["mean"].tolist() == [0.0, 1.0] and rest["mean"].tolist() == [2.0]


@pytest.fixture(scope="module")
def scene():
    built = Scene.build(123, rollout=CFG)  # a training apartment
    yield built
    built.close()


class SampledExpert:
    """A learner that drives the expert's trajectories, reported as samples with a made-up log-probability."""

    name = "sampled-expert"

    def __init__(self) -> None:
        self.expert = ExpertPolicy(CFG)

    def reset(self, context) -> None:
        self.expert.reset(context)
        self.k = 0

    def act(self, observations, instruction):
        self.k += 1
        a = self.expert.act(observations, instruction)
        return SampledAction(a.trajectory, a.stop, log_prob=-float(self.k), memory="", target_text="<think_off>")


class SampledTurn(SampledExpert):
    """A learner that turns in place, reported as samples."""

    def act(self, observations, instruction):
        self.k += 1
        turn = np.array([(0.0, 0.0, 0.35 * (i + 1)) for i in range(CFG.horizon)], np.float32)
        return SampledAction(turn, log_prob=-1.0, memory="m", target_text="<think_off>")


def _episode(scene, learner, rules: RewardRules, mode: str = "hybrid"):
    spec = next(iter(make_specs(scene, "objectnav", 1, seed=0, cfg=CFG)))
    supervisor = Supervisor(ExpertPolicy(CFG), mode, TakeoverRules(window=K))
    result = Evaluator(CFG, trace=True).run_episode(scene, spec, learner, supervisor)
    return result, trace_episode(result.trace, rewards=rules, success=result.success >= 1.0)


def _expected(trace, rules: RewardRules, bonus: bool) -> tuple[list[float], list[float]]:
    """Rewards and returns recomputed from the trace by the written definition."""
    steps = trace.steps
    driven = [i for i, s in enumerate(steps) if s.actor == "policy" and not s.action.stop]
    rewards = [rules.progress * (steps[i].facts.goal_distance - steps[i + 1].facts.goal_distance)
               - rules.collision * steps[i].collided for i in driven]
    if bonus:
        rewards[-1] += rules.success
    returns = [sum(rules.gamma ** k * r for k, r in enumerate(rewards[j:])) for j in range(len(rewards))]
    return rewards, returns


def test_the_learners_own_success_earns_progress_and_the_bonus(scene) -> None:
    rules = RewardRules(progress=1.0, success=2.0, collision=0.5, gamma=0.9)
    result, episode = _episode(scene, SampledExpert(), rules, mode="naive")
    assert result.success == 1.0 and result.trace.takeover_step is None
    rewards, returns = _expected(result.trace, rules, bonus=True)
    records = [s.learner for s in episode.steps if s.learner is not None]
    assert len(records) == len(rewards) >= 5
    assert [r.reward for r in records] == pytest.approx(rewards, abs=1e-5)
    assert [r.ret for r in records] == pytest.approx(returns, abs=1e-5)
    assert sum(rewards) == pytest.approx(result.d0 - result.trace.steps[-1].facts.goal_distance + 2.0
                                         - 0.5 * sum(s.collided for s in result.trace.steps), abs=1e-4)
    assert [r.log_prob for r in records] == [-float(k) for k in range(1, len(records) + 1)]
    assert episode.steps[-1].learner is None  # the stop step drove nothing


def test_a_learner_taken_over_earns_no_bonus_and_expert_steps_carry_no_reward(scene) -> None:
    rules = RewardRules(gamma=1.0)
    result, episode = _episode(scene, SampledTurn(), rules)
    assert result.trace.takeover_step == K and result.success == 1.0
    rewards, returns = _expected(result.trace, rules, bonus=False)
    learner = [s.learner for s in episode.steps[:K]]
    assert all(r is not None for r in learner) and all(s.learner is None for s in episode.steps[K:])
    assert [r.reward for r in learner] == pytest.approx(rewards, abs=1e-5)
    assert [r.ret for r in learner] == pytest.approx(returns, abs=1e-5)
    assert max(abs(r) for r in rewards) < 0.1  # turning on the spot gains no ground
    assert {r.memory for r in learner} == {"m"}
