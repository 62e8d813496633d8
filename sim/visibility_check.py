"""Agreement of cheap visibility settings with full-resolution segmentation, on the frames expert rollouts render.

The cheap settings must keep the facts' meaning: the instances above the visibility threshold, and the goal-visible
flag, as full-resolution segmentation gives them. Each rollout here runs on the reference (full resolution), so its
expert drives as it would in a reference build, and every frame it renders is also measured by each candidate
from the same GL scene, at the same instant.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from sim.layout import Layout, SceneConfig
from sim.metrics import MAX_VIEW_FRACTION
from sim.records import TASKS, Pose
from sim.rollout import RolloutConfig, Scene, make_specs, run_expert
from sim.visibility import VisibilityConfig
from sim.world import World

REFERENCE = VisibilityConfig("segmentation", None)


@dataclass
class Agreement:
    """Counts for one candidate against the reference, and its cost per frame."""

    frames: int = 0
    pairs: int = 0  # (frame, instance) pairs above the threshold in the reference, the candidate or both
    pairs_agreeing: int = 0  # ... above it in both
    goal_agreeing: int = 0  # frames whose goal-visible flag is the same
    instance_pairs: int = 0  # every (frame, instance or person slot) pair, visible or not
    seconds: float = 0.0  # CPU seconds spent in the candidate's visibility pass

    @property
    def pair_rate(self) -> float:
        return self.pairs_agreeing / self.pairs if self.pairs else 1.0

    @property
    def instance_pair_rate(self) -> float:
        """Agreement over every (frame, instance) pair: the looser reading of the bar."""
        return 1 - (self.pairs - self.pairs_agreeing) / self.instance_pairs if self.instance_pairs else 1.0

    @property
    def goal_rate(self) -> float:
        return self.goal_agreeing / self.frames if self.frames else 1.0

    def as_dict(self) -> dict[str, float]:
        return {"frames": self.frames, "pairs": self.pairs, "pair_agreement": round(self.pair_rate, 4),
                "all_instance_pair_agreement": round(self.instance_pair_rate, 5),
                "goal_agreement": round(self.goal_rate, 4), "ms_per_frame": round(1e3 * self.seconds / self.frames, 3)
                if self.frames else 0.0}


class ProbeWorld(World):
    """A reference world that also measures every segmented frame with each candidate setting."""

    def __init__(self, layout: Layout, cfg: RolloutConfig, candidates: Sequence[VisibilityConfig]) -> None:
        super().__init__(layout, cfg.camera, cfg.width, cfg.height, REFERENCE)
        self.candidates = tuple(candidates)
        self.frames: list[tuple[dict[int, float], list[dict[int, float]]]] = []  # pixel fractions per frame
        self.seconds = [0.0] * len(self.candidates)

    def render(self, pose: Pose, depth: bool = False, segmentation: bool = True
               ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        rgb, depth_img, labels = super().render(pose, depth, segmentation)
        if labels is not None:
            n = len(self.candidates)
            measured: dict[int, dict[int, float]] = {}
            for i in (k % n for k in range(len(self.frames), len(self.frames) + n)):  # rotating: none always first
                self.restore_frame()  # as right after the RGB pass, for a pass over its depth buffer
                started = time.process_time()
                measured[i] = self.fractions(self.candidates[i])  # as a rollout measures them
                self.seconds[i] += time.process_time() - started
            self.frames.append((self.pixel_fractions(labels), [measured[i] for i in range(n)]))
        return rgb, depth_img, labels

    def sense(self, pose: Pose, depth: bool = False) -> tuple[np.ndarray, np.ndarray | None, dict[int, float]]:
        """The rollout's call, through `render`, so that every frame a rollout records is probed too."""
        rgb, depth_img, labels = self.render(pose, depth)
        return rgb, depth_img, self.pixel_fractions(labels)


def _above(fractions: dict[int, float], threshold: float) -> dict[int, float]:
    return {k: f for k, f in fractions.items() if f >= threshold}


def measure_agreement(scene_seeds: Iterable[int], episodes_per_task: int, candidates: Sequence[VisibilityConfig],
                      rollout: RolloutConfig | None = None, scene: SceneConfig | None = None, seed: int = 0,
                      tasks: Sequence[str] = TASKS) -> list[Agreement]:
    """Each candidate's agreement with full-resolution segmentation over every task's expert episodes."""
    cfg = dataclasses.replace(rollout or RolloutConfig(), visibility=REFERENCE)
    threshold = cfg.visible_fraction
    results = [Agreement() for _ in candidates]
    for scene_seed in scene_seeds:
        built = Scene.build(scene_seed, scene, cfg)
        probe = ProbeWorld(built.layout, cfg, candidates)
        built.world.close()
        built.world = probe
        n_objects = len(built.layout.instances)
        try:
            for task in tasks:
                for spec in make_specs(built, task, episodes_per_task, seed, cfg):
                    probe.frames.clear()
                    probe.seconds = [0.0] * len(candidates)
                    run_expert(built, spec, cfg)
                    if task == "track":
                        goal = {n_objects + spec.people[0].slot}
                    else:
                        goal = {k for k, inst in enumerate(built.layout.instances)
                                if inst.instance_id in spec.goal.instance_ids}
                    for reference, measured in probe.frames:
                        ref = _above(reference, threshold)
                        for result, fractions in zip(results, measured, strict=True):
                            got = _above(fractions, threshold)
                            result.frames += 1
                            result.instance_pairs += len(probe.labels)
                            result.pairs += len(ref.keys() | got.keys())
                            result.pairs_agreeing += len(ref.keys() & got.keys())
                            result.goal_agreeing += _goal_visible(ref, goal, task) == _goal_visible(got, goal, task)
                    for result, seconds in zip(results, probe.seconds, strict=True):
                        result.seconds += seconds
        finally:
            built.close()
    return results


def _goal_visible(above: dict[int, float], goal: set[int], task: str) -> bool:
    """The rollout's rule: a goal instance above the threshold; the tracked person also not filling the frame."""
    if task == "track":
        return any(k in above and above[k] < MAX_VIEW_FRACTION for k in goal)
    return bool(goal & above.keys())
