"""Collecting data in closed loop: who drives each step (the learner, or the expert after a takeover), the expert's
label at every state actually reached (the DAgger relabel), and the trace turned into an `Episode`.

Takeover rules, judged over the last `window` (k) steps, i.e. poses k steps apart:
- **stuck**: every pose of the window stays within `stuck_radius` of the window's first pose (turning on the spot
  counts: a robot that turns in place from step 0 is taken over at exactly step k);
- **oscillating**: the window drove at least `oscillation_path` metres, yet ends less than `oscillation_net` of that
  from where it began (back and forth, or circling);
- **failure** (goal tasks): the learner asks to stop farther from the goal than the success distance;
- **timeout**: the learner has driven `timeout` steps.
After a takeover the expert drives to the end; the learner is not asked again.

Rewards (`RewardRules`), for each step t the learner drove with a sampled trajectory (a `SampledAction`):
- goal tasks: `progress * (d_t - d_{t+1})`, d the geodesic distance to the goal at step t and at the next recorded
  step (0 when there is none); tracking: `following` when the next step is a following step (target within
  FOLLOW_DISTANCE and in view, as EVT-Bench's TR counts it);
- minus `collision` when the move was blocked by an obstacle;
- plus `success` on the learner's last driven step when the episode succeeded with no takeover (the learner's own
  success).
The return is `G_t = sum_k gamma^k r_{t+k}` over the learner's driven steps to the end of its part of the episode
(the expert's part after a takeover earns the learner nothing). Expert-driven steps carry no reward.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from sim.metrics import FOLLOW_DISTANCE, MAX_VIEW_FRACTION, MIN_VIEW_FRACTION
from sim.policy import Action, EpisodeContext, Observation, Policy
from sim.records import Episode, LearnerStep, Pose, Step, StepFacts

if TYPE_CHECKING:  # sim.evaluate imports this module
    from sim.evaluate import EpisodeTrace

COLLECT_MODES = ("hybrid", "naive", "expert")  # hybrid: learner, expert takes over; naive: learner alone


@dataclass(frozen=True)
class TakeoverRules:
    window: int = 15  # k steps
    stuck_radius: float = 0.25  # metres
    oscillation_path: float = 1.0  # metres driven within the window
    oscillation_net: float = 0.3  # share of that path the window must end away from its start
    timeout: int = 150  # learner steps

    def __post_init__(self) -> None:
        if self.window < 2 or self.timeout < 1:
            raise ValueError("window: must be >= 2, timeout: >= 1")
        if not (self.stuck_radius > 0 and self.oscillation_path > 0 and 0 < self.oscillation_net < 1):
            raise ValueError("stuck_radius and oscillation_path must be > 0, oscillation_net in (0, 1)")

    def judge(self, poses: Sequence[Pose]) -> str:
        """"stuck", "oscillating" or "" for the trajectory so far (the last `window` steps)."""
        if len(poses) <= self.window:
            return ""
        window = np.array([(p.x, p.y) for p in poses[-self.window - 1:]])
        reach = np.hypot(*(window - window[0]).T)
        if reach.max() < self.stuck_radius:
            return "stuck"
        path = float(np.hypot(*np.diff(window, axis=0).T).sum())
        if path >= self.oscillation_path and reach[-1] < self.oscillation_net * path:
            return "oscillating"
        return ""


@dataclass
class SampledAction(Action):
    """A learner's action drawn from its trajectory distribution: the behaviour log-probability of the trajectory,
    and the memory and target text it acted on (what post-training needs to recompute that log-probability)."""

    log_prob: float = 0.0
    memory: str = ""
    target_text: str = ""


@dataclass(frozen=True)
class RewardRules:
    progress: float = 1.0  # per metre of geodesic distance gained (goal tasks)
    following: float = 0.1  # per step that ends following the target (tracking)
    success: float = 1.0  # the learner's own success, on its last driven step
    collision: float = 0.1  # per blocked move
    gamma: float = 1.0  # discount of the return (the paper: 1)

    def __post_init__(self) -> None:
        if min(self.progress, self.following, self.success, self.collision) < 0:
            raise ValueError("progress, following, success and collision must be >= 0")
        if not 0 <= self.gamma <= 1:
            raise ValueError("gamma: must be in [0, 1]")

    def rewards(self, trace: EpisodeTrace, success: bool) -> dict[int, float]:
        """Reward of each trace step (by position) the learner drove with a sampled trajectory."""
        driven = [i for i, s in enumerate(trace.steps)
                  if s.actor == "policy" and isinstance(s.action, SampledAction) and not s.action.stop]
        out: dict[int, float] = {}
        for i in driven:
            nxt = trace.steps[i + 1].facts if i + 1 < len(trace.steps) else None
            if trace.spec.task == "track":
                gain = self.following * float(nxt is not None and _following(nxt, trace.spec.goal.instance_ids))
            else:
                gain = 0.0 if nxt is None else self.progress * (trace.steps[i].facts.goal_distance - nxt.goal_distance)
            out[i] = gain - self.collision * float(trace.steps[i].collided)
        if driven and success and trace.takeover_step is None:
            out[driven[-1]] += self.success
        return out

    def returns(self, rewards: dict[int, float]) -> dict[int, float]:
        """Discounted returns over the learner's driven steps (in order), from each one to the last."""
        out, ret = {}, 0.0
        for i in sorted(rewards, reverse=True):
            ret = rewards[i] + self.gamma * ret
            out[i] = ret
        return out


def _following(facts: StepFacts, target_ids: Sequence[str]) -> bool:
    """A following step as EVT-Bench counts it: the target within FOLLOW_DISTANCE and in view."""
    share = max((v.pixel_fraction for v in facts.visible if v.instance_id in target_ids), default=0.0)
    return facts.goal_distance <= FOLLOW_DISTANCE and MIN_VIEW_FRACTION < share < MAX_VIEW_FRACTION


@dataclass
class Supervisor:
    """Decides each step who drives, and asks the expert for its label at every state reached."""

    expert: Policy
    mode: str = "hybrid"
    rules: TakeoverRules = field(default_factory=TakeoverRules)
    takeover_step: int | None = None
    takeover_reason: str = ""

    def __post_init__(self) -> None:
        if self.mode not in COLLECT_MODES:
            raise ValueError(f"collect mode {self.mode!r}: choose from {', '.join(COLLECT_MODES)}")

    def reset(self, context: EpisodeContext, success_distance: float) -> None:
        self.expert.reset(context)
        self.success_distance = success_distance
        self.poses: list[Pose] = []
        self.takeover_step, self.takeover_reason = (0, "expert_only") if self.mode == "expert" else (None, "")

    @property
    def actor(self) -> str:
        return "policy" if self.takeover_step is None else "expert"

    def step(self, k: int, pose: Pose, goal_distance: float, observations: Sequence[Observation],
             instruction: str, learner: Callable[[], Action]) -> tuple[Action, Action, str]:
        """(the action to drive, the expert's label here, who drives) at step k."""
        self.poses.append(pose)
        label = self.expert.act(observations, instruction)
        if self.takeover_step is None and self.mode == "hybrid":
            reason = self.rules.judge(self.poses) or ("timeout" if k >= self.rules.timeout else "")
            if reason:
                self.takeover_step, self.takeover_reason = k, reason
        if self.takeover_step is not None:
            return label, label, "expert"
        action = learner()
        if action.stop and self.mode == "hybrid" and goal_distance > self.success_distance:
            self.takeover_step, self.takeover_reason = k, "failure"
            return label, label, "expert"
        return action, label, "policy"


def trace_episode(trace: EpisodeTrace, split: str = "train", camera: str = "habitat", step_dt: float = 0.5,
                  rewards: RewardRules | None = None, success: bool = False) -> Episode:
    """A collected episode as the build consumes it: each step's trajectory and stop are the expert's label at
    that state, and the episode ends at the first step where the expert says stop (later steps only overshoot).
    Steps the learner drove with a sampled trajectory carry its RL record (rewards by `rewards`, default rules;
    `success`: whether the episode succeeded)."""
    rules = rewards or RewardRules()
    reward = rules.rewards(trace, success)
    ret = rules.returns(reward)
    steps: list[Step] = []
    for i, s in enumerate(trace.steps):
        label = s.expert if s.expert is not None else s.action
        stop = bool(label is not None and label.stop)
        trajectory = np.zeros((trace.horizon, 3), np.float32) if label is None or stop else \
            np.asarray(label.trajectory, np.float32)
        learner = None
        if i in reward:
            a = s.action
            learner = LearnerStep(np.asarray(a.trajectory, np.float32), float(a.log_prob), round(reward[i], 6),
                                  round(ret[i], 6), a.memory, a.target_text)
        steps.append(Step(s.index, round(s.timestamp, 4), s.pose, s.rgb, trajectory, stop, s.facts, actor=s.actor,
                          learner=learner))
        if stop:
            break
    spec = trace.spec
    goal = spec.goal if trace.goal_image is None else replace(spec.goal, goal_image=trace.goal_image)
    return Episode(
        episode_id=f"{spec.episode_id}-{trace.kind}", task=spec.task, task_split=spec.task_split,
        scene_id=trace.scene_id, scene_seed=trace.scene_seed, split=split, instruction=spec.instruction, goal=goal,
        start=spec.start, steps=steps, geodesic_start=steps[0].facts.goal_distance, camera=camera, step_dt=step_dt,
        info={"collect": trace.kind, "takeover_step": trace.takeover_step, "takeover_reason": trace.takeover_reason,
              "expert_steps": sum(s.actor == "expert" for s in steps), "policy_steps": sum(s.actor == "policy"
                                                                                          for s in steps)},
    )
