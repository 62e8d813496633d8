"""Closed-loop checks of the NMPC waypoint tracker: accuracy, hard limits, warm start, interpolation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.nmpc import (
    NMPCConfig,
    TrajectoryExecutor,
    UnicycleNMPC,
    reference_from_waypoints,
    unicycle_step,
)
from sim.records import Pose

CROSS_TRACK_TOL = 0.10  # m, max distance of any executed pose from the reference path
LIMIT_EPS = 1e-9  # applied controls are projected onto the limits, so only rounding is allowed
PLAN_SPEED = 0.6  # m/s along the path
WAYPOINT_DT = 0.25  # s between waypoints
N_WAYPOINTS = 8  # a 2 s plan
CALL_DURATION = 1.0  # s executed per plan before re-planning


def _dense_path(kind: str) -> tuple[np.ndarray, np.ndarray]:
    """Polyline (m, 2) of the world path and its arc length (m,)."""
    s = np.linspace(0.0, 1.0, 4001)
    if kind == "line":
        pts = np.column_stack([6.0 * s, 0.5 * 6.0 * s])  # slanted line, yaw ~ 0.46 rad
    elif kind == "s_curve":
        x = 8.0 * s
        pts = np.column_stack([x, 0.5 * np.sin(2.0 * np.pi * x / 4.0)])  # max curvature ~1.2 1/m
    elif kind == "arc":
        a = 1.5 * np.pi * s  # 270 deg of a 1.2 m circle: heading crosses +-pi
        pts = np.column_stack([1.2 * np.sin(a), 1.2 * (1.0 - np.cos(a))])
    else:
        raise ValueError(kind)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    return pts, arc


def _plan(pts: np.ndarray, arc: np.ndarray, pose: Pose, s_hint: float) -> tuple[np.ndarray, float]:
    """Robot-frame waypoints ahead of the robot's projection on the path, like an expert planner emits."""
    window = (arc > s_hint - 0.5) & (arc < s_hint + 1.5)
    idx = np.flatnonzero(window)
    i = idx[np.argmin(np.linalg.norm(pts[idx] - [pose.x, pose.y], axis=1))]
    s0 = float(arc[i])
    ss = np.minimum(s0 + PLAN_SPEED * WAYPOINT_DT * np.arange(1, N_WAYPOINTS + 1), arc[-1])
    x = np.interp(ss, arc, pts[:, 0])
    y = np.interp(ss, arc, pts[:, 1])
    ds = 1e-3
    yaw = np.arctan2(
        np.interp(ss + ds, arc, pts[:, 1]) - np.interp(ss - ds, arc, pts[:, 1]),
        np.interp(ss + ds, arc, pts[:, 0]) - np.interp(ss - ds, arc, pts[:, 0]),
    )
    c, s = math.cos(pose.yaw), math.sin(pose.yaw)
    dx, dy = x - pose.x, y - pose.y
    rel_yaw = np.angle(np.exp(1j * (yaw - pose.yaw)))
    return np.column_stack([c * dx + s * dy, -s * dx + c * dy, rel_yaw]), s0


def _cross_track(pts: np.ndarray, pose: Pose) -> float:
    return float(np.min(np.linalg.norm(pts - [pose.x, pose.y], axis=1)))


@pytest.fixture(scope="module")
def executor() -> TrajectoryExecutor:
    """One controller for the module: building the casadi problem is the slow part."""
    return TrajectoryExecutor(UnicycleNMPC())


def _assert_limits(controls: np.ndarray, cfg: NMPCConfig) -> None:
    v, w = controls[:, 0], controls[:, 1]
    assert v.max() <= cfg.v_max + LIMIT_EPS and v.min() >= cfg.v_min - LIMIT_EPS
    assert np.abs(w).max() <= cfg.w_max + LIMIT_EPS
    # from rest (the executor starts at v = w = 0) and between every consecutive pair, across plan boundaries
    full = np.vstack([[0.0, 0.0], controls])
    assert np.abs(np.diff(full[:, 0])).max() <= cfg.a_max * cfg.dt + LIMIT_EPS
    assert np.abs(np.diff(full[:, 1])).max() <= cfg.alpha_max * cfg.dt + LIMIT_EPS


@pytest.mark.parametrize("kind", ["line", "s_curve", "arc"])
def test_tracks_path_within_tolerance(executor: TrajectoryExecutor, kind: str) -> None:
    executor.reset()
    pts, arc = _dense_path(kind)
    pose = Pose(float(pts[0, 0]), float(pts[0, 1]), math.atan2(pts[1, 1] - pts[0, 1], pts[1, 0] - pts[0, 0]))
    s_hint, errors, all_poses = 0.0, [], []
    calls = 10
    for _ in range(calls):
        waypoints, s_hint = _plan(pts, arc, pose, s_hint)
        poses = executor.execute(pose, waypoints, WAYPOINT_DT, CALL_DURATION)
        assert len(poses) == round(CALL_DURATION / executor.dt)
        errors += [_cross_track(pts, p) for p in poses]
        all_poses += poses
        pose = poses[-1]
    assert max(errors) < CROSS_TRACK_TOL, f"{kind}: max cross-track {max(errors):.3f} m"
    assert executor.nmpc.failures == 0
    assert executor.nmpc.max_clip < 1e-5  # IPOPT met the limits itself; projection only trims rounding
    # it actually travelled along the path (about PLAN_SPEED for 10 s minus the start-up)
    progress = _plan(pts, arc, pose, s_hint)[1]
    assert progress > 0.8 * PLAN_SPEED * calls * CALL_DURATION
    controls = np.array(executor.applied_controls)
    assert controls.shape == (calls * 10, 2)
    _assert_limits(controls, executor.nmpc.config)
    # the poses are consistent with the applied controls and never faster than v_max
    xy = np.array([[p.x, p.y] for p in all_poses])
    assert (
        np.linalg.norm(np.diff(xy, axis=0), axis=1).max() <= executor.nmpc.config.v_max * executor.dt + 1e-9
    )


def test_limits_hold_on_an_infeasible_plan(executor: TrajectoryExecutor) -> None:
    """A plan asking for a jump behind the robot saturates speed and yaw rate without breaking any limit."""
    executor.reset()
    cfg = executor.nmpc.config
    pose = Pose(0.0, 0.0, 0.0)
    fast = np.array([[2.0 * (k + 1), 0.0, 0.0] for k in range(4)])  # 8 m/s straight ahead
    poses = executor.execute(pose, fast, 0.25, 1.0)
    behind = np.array([[-3.0, 2.0, 3.0]] * 4)  # then a demand to turn around sharply at speed
    executor.execute(poses[-1], behind, 0.25, 1.0)
    controls = np.array(executor.applied_controls)
    _assert_limits(controls, cfg)
    assert controls[:10, 0].max() == pytest.approx(cfg.v_max)  # reached and held the speed limit
    assert np.abs(controls[10:, 1]).max() == pytest.approx(cfg.w_max)
    # the robot did not stop instantly at the plan boundary: deceleration is rate-limited
    assert controls[10, 0] >= controls[9, 0] - cfg.a_max * cfg.dt - LIMIT_EPS
    assert controls[10, 0] > 0.5


def test_warm_start_is_reused() -> None:
    nmpc = UnicycleNMPC()
    cfg = nmpc.config
    pose = Pose(0.0, 0.0, 0.0)
    waypoints = np.array([[0.15 * (k + 1), 0.02 * (k + 1) ** 2, 0.08 * (k + 1)] for k in range(8)])
    ref0 = reference_from_waypoints(pose, waypoints, 0.25, cfg.dt, cfg.horizon)
    assert not nmpc.has_warm_start
    u0 = nmpc.solve(np.array(pose.as_tuple()), ref0)
    assert u0.shape == (cfg.horizon, 2)
    assert nmpc.has_warm_start
    np.testing.assert_allclose(nmpc.last_control, u0[0])

    pose1 = unicycle_step(pose, *u0[0], cfg.dt)
    state1 = np.array(pose1.as_tuple())
    ref1 = reference_from_waypoints(pose1, waypoints, 0.25, cfg.dt, cfg.horizon)  # re-planned
    warm = nmpc.solve(state1, ref1)
    warm_iters = nmpc.last_iterations

    cold_nmpc = UnicycleNMPC()
    cold_nmpc.last_control = u0[0].copy()  # same problem, no previous solution
    cold = cold_nmpc.solve(state1, ref1)
    assert nmpc.failures == 0 and cold_nmpc.failures == 0
    np.testing.assert_allclose(warm, cold, atol=1e-3)  # same optimum ...
    assert warm_iters < cold_nmpc.last_iterations  # ... reached faster from the shifted previous solution

    nmpc.reset()
    assert not nmpc.has_warm_start
    np.testing.assert_array_equal(nmpc.last_control, [0.0, 0.0])


def test_prediction_matches_the_unicycle_model() -> None:
    """The optimizer's predicted states are what the plant does under the planned controls."""
    nmpc = UnicycleNMPC()
    cfg = nmpc.config
    pose = Pose(0.5, -0.2, 3.0)  # near +pi so the heading wraps during the plan
    waypoints = np.array([[0.2 * (k + 1), 0.1 * (k + 1), 0.15 * (k + 1)] for k in range(8)])
    controls = nmpc.solve(np.array(pose.as_tuple()), reference_from_waypoints(pose, waypoints, 0.25, 0.1, 20))
    predicted = nmpc.prediction
    assert predicted is not None and predicted.shape == (cfg.horizon + 1, 3)
    rollout = [pose]
    for v, w in controls:
        rollout.append(unicycle_step(rollout[-1], float(v), float(w), cfg.dt))
    actual = np.array([p.as_tuple() for p in rollout])
    np.testing.assert_allclose(predicted[:, :2], actual[:, :2], atol=1e-4)
    yaw_err = np.angle(np.exp(1j * (predicted[:, 2] - actual[:, 2])))
    assert np.abs(yaw_err).max() < 1e-4
    assert np.abs(controls[:, 1]).max() > 0.1  # the plan really turns, so the check covers the yaw dynamics


def test_solver_failure_falls_back_within_limits() -> None:
    nmpc = UnicycleNMPC(NMPCConfig(max_iter=1))  # IPOPT cannot converge in one iteration
    cfg = nmpc.config
    pose = Pose(0.0, 0.0, 0.0)
    ref = reference_from_waypoints(
        pose, np.array([[0.5, 0.3, 0.5], [1.0, 0.8, 1.0]]), 0.5, cfg.dt, cfg.horizon
    )
    controls = nmpc.solve(np.zeros(3), ref)
    assert nmpc.failures == 1
    assert controls.shape == (cfg.horizon, 2)
    np.testing.assert_array_equal(controls, np.zeros((cfg.horizon, 2)))  # at rest, nothing to shift: stay
    nmpc.last_control = np.array([0.8, 1.6])
    controls = nmpc.solve(np.zeros(3), ref)
    assert nmpc.failures == 2
    # whatever it returns starts within the acceleration limits of the control being applied
    assert abs(controls[0, 0] - 0.8) <= cfg.a_max * cfg.dt + LIMIT_EPS
    assert abs(controls[0, 1] - 1.6) <= cfg.alpha_max * cfg.dt + LIMIT_EPS


def test_solve_rejects_bad_shapes() -> None:
    nmpc = UnicycleNMPC(NMPCConfig(horizon=5))
    with pytest.raises(ValueError):
        nmpc.solve(np.zeros(3), np.zeros((5, 3)))
    with pytest.raises(ValueError):
        nmpc.solve(np.array([0.0, np.nan, 0.0]), np.zeros((6, 3)))


def test_reference_from_waypoints_hand_case() -> None:
    pose = Pose(1.0, 2.0, math.pi / 2)  # facing +y
    # robot frame: 1 m ahead, then 1 m ahead and 1 m to the left; headings 0 then +90 deg
    waypoints = np.array([[1.0, 0.0, 0.0], [1.0, 1.0, math.pi / 2]])
    ref = reference_from_waypoints(pose, waypoints, waypoint_dt=1.0, dt=0.5, horizon=6)
    expected = np.array(
        [
            [1.0, 2.0, math.pi / 2],  # t = 0: the current pose
            [1.0, 2.5, math.pi / 2],  # t = 0.5: half-way to waypoint 0 (world (1, 3))
            [1.0, 3.0, math.pi / 2],  # t = 1.0: waypoint 0
            [0.5, 3.0, 3 * math.pi / 4],  # t = 1.5: half-way to waypoint 1 (world (0, 3), heading pi)
            [0.0, 3.0, math.pi],  # t = 2.0: waypoint 1
            [0.0, 3.0, math.pi],  # held after the end
            [0.0, 3.0, math.pi],
        ]
    )
    assert ref.shape == (7, 3)
    np.testing.assert_allclose(ref, expected, atol=1e-12)


def test_reference_angles_interpolate_without_wrap_jump() -> None:
    pose = Pose(0.0, 0.0, 0.0)
    # relative headings 170 deg then -170 deg: the short way is through 180, not back through 0
    waypoints = np.array([[0.0, 0.0, math.radians(170)], [0.0, 0.0, math.radians(-170)]])
    ref = reference_from_waypoints(pose, waypoints, waypoint_dt=1.0, dt=0.5, horizon=4)
    np.testing.assert_allclose(np.degrees(ref[:, 2]), [0.0, 85.0, 170.0, 180.0, 190.0], atol=1e-9)


def test_reference_empty_waypoints_hold_pose() -> None:
    pose = Pose(0.3, -1.0, 2.0)
    ref = reference_from_waypoints(pose, np.zeros((0, 3)), waypoint_dt=0.25, dt=0.1, horizon=3)
    np.testing.assert_allclose(ref, np.tile([0.3, -1.0, 2.0], (4, 1)))


def test_unicycle_step_closed_form() -> None:
    # quarter circle of radius v / w = 1 m in 1 s
    end = unicycle_step(Pose(0.0, 0.0, 0.0), math.pi / 2, math.pi / 2, 1.0)
    assert (end.x, end.y, end.yaw) == pytest.approx((1.0, 1.0, math.pi / 2))
    straight = unicycle_step(Pose(1.0, 1.0, math.pi), 0.5, 0.0, 2.0)
    assert (straight.x, straight.y) == pytest.approx((0.0, 1.0))
    wrapped = unicycle_step(Pose(0.0, 0.0, 3.0), 0.0, 1.0, 0.5)
    assert wrapped.yaw == pytest.approx(3.5 - 2 * math.pi)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"dt": 0.0},
        {"dt": -0.1},
        {"horizon": 0},
        {"v_max": 0.0},
        {"w_max": -1.0},
        {"a_max": 0.0},
        {"alpha_max": 0.0},
        {"v_min": 0.1},  # cannot stand still
        {"w_position": -1.0},
    ],
)
def test_invalid_config_raises(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        NMPCConfig(**kwargs)


def test_executor_rejects_negative_duration(executor: TrajectoryExecutor) -> None:
    with pytest.raises(ValueError):
        executor.execute(Pose(0.0, 0.0, 0.0), np.zeros((0, 3)), 0.25, -1.0)
