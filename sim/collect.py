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
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from sim.policy import Action, EpisodeContext, Observation, Policy
from sim.records import Episode, Pose, Step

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


def trace_episode(trace: EpisodeTrace, split: str = "train", camera: str = "habitat", step_dt: float = 0.5) -> Episode:
    """A collected episode as the build consumes it: each step's trajectory and stop are the expert's label at
    that state, and the episode ends at the first step where the expert says stop (later steps only overshoot)."""
    steps: list[Step] = []
    for s in trace.steps:
        label = s.expert if s.expert is not None else s.action
        stop = bool(label is not None and label.stop)
        trajectory = np.zeros((trace.horizon, 3), np.float32) if label is None or stop else \
            np.asarray(label.trajectory, np.float32)
        steps.append(Step(s.index, round(s.timestamp, 4), s.pose, s.rgb, trajectory, stop, s.facts, actor=s.actor))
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
