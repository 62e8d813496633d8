"""Closed-loop benchmark metrics, defined exactly as habitat-lab (goal tasks) and EVT-Bench (tracking) do.

Our numbers are only comparable with published ones if success, SPL, SoftSPL, SR, TR and CR mean the same
thing, so the thresholds and the pooling rules live here once (see shared/reference/benchmarks.md).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

# -- goal tasks (ObjectNav, OVON, InstanceImageNav)
SUCCESS_DISTANCE = {"objectnav": 0.1, "imagenav": 0.1, "ovon": 0.25}  # metres to the nearest view point
MAX_STEPS = {"objectnav": 500, "ovon": 500, "imagenav": 1000, "track": 300}

# -- tracking (EVT-Bench)
FOLLOW_DISTANCE = 3.0  # m, following needs distance <= this
COLLISION_DISTANCE = 0.5  # m, any step closer than this is a collision
LOST_DISTANCE = 4.0  # m, farther than this counts towards "lost"
LOST_PATIENCE = 20  # lost when farther than LOST_DISTANCE for MORE than this many consecutive steps
SUCCESS_MIN_DISTANCE = 1.0  # m, normal-end success needs SUCCESS_MIN_DISTANCE <= d <= FOLLOW_DISTANCE
MAX_VIEW_FRACTION = 0.30  # in view needs the target's pixel share below this
MIN_VIEW_FRACTION = 0.002  # ... and above this: about 100 px of a 224x224 image (0.2 %)


@dataclass(frozen=True)
class GoalMetrics:
    """Per-episode goal-task metrics; success is 0.0 or 1.0 so that means are rates."""

    success: float
    spl: float
    soft_spl: float
    d0: float
    d_end: float
    path_length: float


def _path_efficiency(d0: float, path_length: float) -> float:
    """d0 / max(d0, L); for d0 == 0 the limit value: 1 if the agent did not move, else 0."""
    if d0 <= 0.0:
        return 1.0 if path_length <= 0.0 else 0.0
    return d0 / max(d0, path_length)


def _progress(d0: float, d_end: float, success_distance: float) -> float:
    """max(0, 1 - d_end / d0); for d0 == 0 (already at the goal) 1 while it is still within reach, else 0."""
    if d0 > 0.0:
        return max(0.0, 1.0 - d_end / d0)
    return 1.0 if d_end < success_distance else 0.0


def goal_metrics(
    called_stop: bool, d0: float, d_end: float, path_length: float, success_distance: float
) -> GoalMetrics:
    """Success, SPL and SoftSPL of one episode (habitat-lab definitions).

    Success needs STOP and d_end < success_distance (strict). SPL = success * d0 / max(d0, L);
    SoftSPL = max(0, 1 - d_end / d0) * d0 / max(d0, L) without STOP.
    d0 == 0 (start already at a view point): progress is 1 if d_end < success_distance else 0, and the
    efficiency term is 1 only if the agent did not move (L == 0), since any motion is wasted.
    d_end may be inf (goal unreachable from the end point); d0 must be finite.
    """
    if not (math.isfinite(d0) and d0 >= 0):
        raise ValueError(f"d0 must be a finite non-negative distance, got {d0!r}")
    if math.isnan(d_end) or d_end < 0:
        raise ValueError(f"d_end must be a non-negative distance, got {d_end!r}")
    if not (math.isfinite(path_length) and path_length >= 0):
        raise ValueError(f"path_length must be a finite non-negative length, got {path_length!r}")
    if not (math.isfinite(success_distance) and success_distance > 0):
        raise ValueError(f"success_distance must be positive, got {success_distance!r}")
    success = 1.0 if (called_stop and d_end < success_distance) else 0.0
    efficiency = _path_efficiency(d0, path_length)
    progress = _progress(d0, d_end, success_distance)
    return GoalMetrics(
        success=success,
        spl=success * efficiency,
        soft_spl=progress * efficiency,
        d0=float(d0),
        d_end=float(d_end),
        path_length=float(path_length),
    )


def aggregate_goal(results: Sequence[GoalMetrics]) -> dict:
    """Benchmark means SR, SPL, SoftSPL over episodes (all 0.0 with episodes == 0 for an empty set)."""
    n = len(results)
    if n == 0:
        return {"SR": 0.0, "SPL": 0.0, "SoftSPL": 0.0, "episodes": 0}
    return {
        "SR": sum(r.success for r in results) / n,
        "SPL": sum(r.spl for r in results) / n,
        "SoftSPL": sum(r.soft_spl for r in results) / n,
        "episodes": n,
    }


@dataclass(frozen=True)
class TrackingResult:
    """Per-episode tracking outcome; `reference_length` is the expected episode length in steps."""

    success: bool
    following_steps: int
    steps: int
    collision: bool
    lost: bool
    reference_length: int = 0


class TrackingMeter:
    """Per-step EVT-Bench bookkeeping: following, collision latch and the lost counter.

    Feed `update` once per step; it returns False once a collision or loss has ended the episode, after
    which further updates are an error. A collision step still counts as following if it meets that rule.
    """

    def __init__(self, min_view_fraction: float = MIN_VIEW_FRACTION) -> None:
        if not (0.0 <= min_view_fraction < MAX_VIEW_FRACTION):
            raise ValueError(
                f"min_view_fraction must be in [0, {MAX_VIEW_FRACTION}), got {min_view_fraction!r}"
            )
        self.min_view_fraction = min_view_fraction
        self.steps = 0
        self.following_steps = 0
        self.collision = False
        self.lost = False
        self.far_streak = 0  # consecutive steps with distance > LOST_DISTANCE
        self.last_distance = math.inf
        self.last_in_view = False
        self.last_following = False

    @property
    def ended(self) -> bool:
        """Whether a collision or loss has ended the episode."""
        return self.collision or self.lost

    def in_view(self, target_pixel_fraction: float) -> bool:
        """Target visible enough to count: above the minimum share and below 30 % (too close to see it)."""
        return self.min_view_fraction < target_pixel_fraction < MAX_VIEW_FRACTION

    def update(self, distance: float, target_pixel_fraction: float) -> bool:
        """Record one step; True while the episode continues."""
        if self.ended:
            raise RuntimeError(
                "tracking episode already ended (collision or lost); start a new TrackingMeter"
            )
        if math.isnan(distance) or distance < 0:
            raise ValueError(f"distance must be a non-negative number, got {distance!r}")
        self.steps += 1
        self.last_distance = float(distance)
        self.last_in_view = self.in_view(target_pixel_fraction)
        self.last_following = distance <= FOLLOW_DISTANCE and self.last_in_view
        if self.last_following:
            self.following_steps += 1
        if distance < COLLISION_DISTANCE:
            self.collision = True
        self.far_streak = self.far_streak + 1 if distance > LOST_DISTANCE else 0
        if self.far_streak > LOST_PATIENCE:
            self.lost = True
        return not self.ended

    def finish(self, target_finished: bool, step_cap_hit: bool, reference_length: int = 0) -> TrackingResult:
        """Episode outcome.

        Success: no collision or loss, and either the target finished its path with
        1.0 <= distance <= 3.0 and the target in view at the last step, or (step cap hit) following at the
        last step. If both flags are set the target-finished rule applies. Any other ending is a failure.
        """
        if reference_length < 0:
            raise ValueError(f"reference_length must be >= 0, got {reference_length!r}")
        success = False
        if not self.ended and self.steps > 0:
            if target_finished:
                success = SUCCESS_MIN_DISTANCE <= self.last_distance <= FOLLOW_DISTANCE and self.last_in_view
            elif step_cap_hit:
                success = self.last_following
        return TrackingResult(
            success=bool(success),
            following_steps=self.following_steps,
            steps=self.steps,
            collision=self.collision,
            lost=self.lost,
            reference_length=int(reference_length),
        )


def aggregate_tracking(
    results: Sequence[TrackingResult], reference_lengths: Sequence[int] | None = None
) -> dict:
    """SR, TR and CR over episodes, TR pooled over steps so that ending early is penalised.

    TR = sum(following steps) / sum(max(reference length, actual steps)). `reference_lengths` defaults to
    each result's own `reference_length`. An empty set gives zeros with episodes == 0.
    """
    if reference_lengths is None:
        reference_lengths = [r.reference_length for r in results]
    if len(reference_lengths) != len(results):
        raise ValueError(
            f"need one reference length per episode: {len(reference_lengths)} for {len(results)} results"
        )
    n = len(results)
    if n == 0:
        return {"SR": 0.0, "TR": 0.0, "CR": 0.0, "episodes": 0}
    denominator = sum(max(int(ref), r.steps) for r, ref in zip(results, reference_lengths, strict=True))
    following = sum(r.following_steps for r in results)
    return {
        "SR": sum(1 for r in results if r.success) / n,
        "TR": following / denominator if denominator > 0 else 0.0,
        "CR": sum(1 for r in results if r.collision) / n,
        "episodes": n,
    }
