"""Hand-computed checks that our closed-loop metrics follow the benchmark definitions."""

from __future__ import annotations

import pytest

from sim.metrics import (
    COLLISION_DISTANCE,
    FOLLOW_DISTANCE,
    LOST_DISTANCE,
    LOST_PATIENCE,
    MAX_STEPS,
    MAX_VIEW_FRACTION,
    SUCCESS_DISTANCE,
    SUCCESS_MIN_DISTANCE,
    GoalMetrics,
    TrackingMeter,
    TrackingResult,
    aggregate_goal,
    aggregate_tracking,
    goal_metrics,
)

IN_VIEW = 0.05  # 5 % of the image: comfortably in view


def test_constants_match_benchmarks() -> None:
    assert SUCCESS_DISTANCE == {"objectnav": 0.1, "imagenav": 0.1, "ovon": 0.25}
    assert MAX_STEPS == {"objectnav": 500, "ovon": 500, "imagenav": 1000, "track": 300}
    assert (FOLLOW_DISTANCE, COLLISION_DISTANCE, LOST_DISTANCE, LOST_PATIENCE) == (3.0, 0.5, 4.0, 20)
    assert (SUCCESS_MIN_DISTANCE, MAX_VIEW_FRACTION) == (1.0, 0.30)


def test_spl_known_ratio() -> None:
    m = goal_metrics(True, d0=4.0, d_end=0.05, path_length=5.0, success_distance=0.1)
    assert m.success == 1.0
    assert m.spl == pytest.approx(0.8)
    # SoftSPL = (1 - 0.05/4) * 4/5
    assert m.soft_spl == pytest.approx((1 - 0.05 / 4.0) * 0.8)


def test_spl_path_shorter_than_d0_is_capped_at_one() -> None:
    m = goal_metrics(True, d0=4.0, d_end=0.0, path_length=3.0, success_distance=0.1)
    assert m.spl == pytest.approx(1.0)
    assert m.soft_spl == pytest.approx(1.0)


def test_no_stop_no_success_but_soft_spl_counts() -> None:
    m = goal_metrics(False, d0=4.0, d_end=0.05, path_length=5.0, success_distance=0.1)
    assert m.success == 0.0
    assert m.spl == 0.0
    assert m.soft_spl == pytest.approx((1 - 0.05 / 4.0) * 0.8)
    assert m.soft_spl > 0


def test_success_threshold_is_strict() -> None:
    at = goal_metrics(True, d0=4.0, d_end=0.1, path_length=4.0, success_distance=0.1)
    below = goal_metrics(True, d0=4.0, d_end=0.0999, path_length=4.0, success_distance=0.1)
    assert at.success == 0.0 and at.spl == 0.0
    assert below.success == 1.0 and below.spl == pytest.approx(1.0)
    ovon = goal_metrics(True, d0=4.0, d_end=0.2, path_length=4.0, success_distance=SUCCESS_DISTANCE["ovon"])
    assert ovon.success == 1.0


def test_soft_spl_clamped_when_ending_farther_than_start() -> None:
    m = goal_metrics(False, d0=2.0, d_end=3.0, path_length=4.0, success_distance=0.1)
    assert m.soft_spl == 0.0


def test_zero_start_distance_convention() -> None:
    still = goal_metrics(True, d0=0.0, d_end=0.0, path_length=0.0, success_distance=0.1)
    assert (still.success, still.spl, still.soft_spl) == (1.0, 1.0, 1.0)
    wandered = goal_metrics(True, d0=0.0, d_end=0.05, path_length=2.0, success_distance=0.1)
    assert wandered.success == 1.0
    assert wandered.spl == 0.0 and wandered.soft_spl == 0.0


def test_goal_metrics_rejects_bad_inputs() -> None:
    with pytest.raises(ValueError):
        goal_metrics(True, d0=-1.0, d_end=0.0, path_length=1.0, success_distance=0.1)
    with pytest.raises(ValueError):
        goal_metrics(True, d0=1.0, d_end=0.0, path_length=1.0, success_distance=0.0)


def test_aggregate_goal_means() -> None:
    results = [
        goal_metrics(True, d0=4.0, d_end=0.0, path_length=5.0, success_distance=0.1),  # SPL 0.8
        goal_metrics(False, d0=2.0, d_end=1.0, path_length=2.0, success_distance=0.1),  # soft 0.5
    ]
    agg = aggregate_goal(results)
    assert agg["episodes"] == 2
    assert agg["SR"] == pytest.approx(0.5)
    assert agg["SPL"] == pytest.approx(0.4)
    assert agg["SoftSPL"] == pytest.approx((0.8 + 0.5) / 2)
    assert isinstance(results[0], GoalMetrics)


def _run(meter: TrackingMeter, steps: list[tuple[float, float]]) -> list[bool]:
    return [meter.update(d, f) for d, f in steps]


def test_following_rule_and_view_bounds() -> None:
    meter = TrackingMeter()
    _run(
        meter,
        [
            (2.0, IN_VIEW),  # following
            (3.0, IN_VIEW),  # following: distance bound is inclusive
            (3.01, IN_VIEW),  # too far
            (2.0, 0.30),  # 30 % is not "below 30 %"
            (2.0, 0.29),  # following
            (2.0, 0.0019),  # under ~100 px of 224x224
            (2.0, 0.0),  # not visible
        ],
    )
    assert meter.steps == 7
    assert meter.following_steps == 3


def test_min_view_fraction_default_is_about_100_pixels() -> None:
    meter = TrackingMeter()
    assert meter.in_view(110 / (224 * 224))
    assert not meter.in_view(90 / (224 * 224))
    strict = TrackingMeter(min_view_fraction=0.01)
    assert not strict.in_view(0.005)


def test_collision_latches_and_ends_episode() -> None:
    meter = TrackingMeter()
    assert meter.update(2.0, IN_VIEW)
    assert not meter.update(0.49, IN_VIEW)  # collision ends the episode at once
    assert meter.collision and meter.ended
    with pytest.raises(RuntimeError):
        meter.update(2.0, IN_VIEW)  # a later good step cannot un-latch it
    result = meter.finish(target_finished=True, step_cap_hit=False)
    assert result.collision and not result.success
    assert result.steps == 2


def test_collision_boundary_is_strict() -> None:
    meter = TrackingMeter()
    assert meter.update(0.5, IN_VIEW)
    assert not meter.collision


def test_lost_needs_more_than_twenty_far_steps() -> None:
    meter = TrackingMeter()
    assert all(_run(meter, [(4.5, 0.0)] * LOST_PATIENCE))  # 20 far steps: still going
    assert not meter.lost
    assert not meter.update(4.5, 0.0)  # the 21st ends it
    assert meter.lost
    assert not meter.finish(target_finished=False, step_cap_hit=True).success


def test_near_step_resets_lost_counter() -> None:
    meter = TrackingMeter()
    steps = [(5.0, 0.0)] * 20 + [(2.0, IN_VIEW)] + [(5.0, 0.0)] * 20
    assert all(_run(meter, steps))
    assert not meter.lost
    assert meter.update(4.0, 0.0)  # exactly 4.0 is not "farther than 4.0": resets too
    assert all(_run(meter, [(5.0, 0.0)] * 20))
    assert not meter.lost


def test_normal_end_success_needs_distance_band_and_view() -> None:
    def finish_at(distance: float, fraction: float) -> bool:
        meter = TrackingMeter()
        meter.update(2.0, IN_VIEW)
        meter.update(distance, fraction)
        return meter.finish(target_finished=True, step_cap_hit=False).success

    assert finish_at(1.0, IN_VIEW)
    assert finish_at(3.0, IN_VIEW)
    assert not finish_at(0.9, IN_VIEW)  # following, but too close for a normal-end success
    assert not finish_at(3.1, IN_VIEW)
    assert not finish_at(2.0, 0.0)


def test_step_cap_success_is_following_at_last_step() -> None:
    meter = TrackingMeter()
    _run(meter, [(2.0, IN_VIEW)] * 5 + [(0.8, IN_VIEW)])
    assert meter.finish(target_finished=False, step_cap_hit=True).success  # 0.8 m still counts as following
    assert not meter.finish(target_finished=True, step_cap_hit=False).success  # the normal-end rule would not

    meter = TrackingMeter()
    _run(meter, [(2.0, IN_VIEW)] * 5 + [(2.0, 0.0)])
    assert not meter.finish(target_finished=False, step_cap_hit=True).success


def test_neither_ending_is_not_success() -> None:
    meter = TrackingMeter()
    meter.update(2.0, IN_VIEW)
    assert not meter.finish(target_finished=False, step_cap_hit=False).success


def test_tracking_rate_is_pooled_over_steps() -> None:
    # Episode A: ran its full 100 reference steps, following on 80 of them.
    a = TrackingMeter()
    _run(a, [(2.0, IN_VIEW)] * 80 + [(3.5, IN_VIEW)] * 20)
    ra = a.finish(target_finished=True, step_cap_hit=False, reference_length=100)
    # Episode B: collided after 10 steps (all following) of a 300-step reference.
    b = TrackingMeter()
    _run(b, [(2.0, IN_VIEW)] * 9 + [(0.3, IN_VIEW)])
    rb = b.finish(target_finished=False, step_cap_hit=False, reference_length=300)
    assert (ra.following_steps, ra.steps) == (80, 100)
    assert (rb.following_steps, rb.steps, rb.collision) == (10, 10, True)

    agg = aggregate_tracking([ra, rb], [100, 300])
    pooled = (80 + 10) / (100 + 300)
    per_episode_mean = (80 / 100 + 10 / 300) / 2
    assert agg["TR"] == pytest.approx(pooled)
    assert abs(pooled - per_episode_mean) > 0.1
    assert agg["SR"] == pytest.approx(0.0)  # A ended at 3.5 m: outside the success band
    assert agg["CR"] == pytest.approx(0.5)
    assert agg["episodes"] == 2
    # reference lengths default to the ones stored on the results
    assert aggregate_tracking([ra, rb]) == agg


def test_tracking_rate_uses_actual_length_when_longer() -> None:
    r = TrackingResult(success=True, following_steps=150, steps=200, collision=False, lost=False)
    agg = aggregate_tracking([r], [100])
    assert agg["TR"] == pytest.approx(150 / 200)
    assert agg["SR"] == 1.0 and agg["CR"] == 0.0


def test_aggregate_tracking_length_mismatch() -> None:
    r = TrackingResult(success=True, following_steps=1, steps=1, collision=False, lost=False)
    with pytest.raises(ValueError):
        aggregate_tracking([r], [1, 2])
