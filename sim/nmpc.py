"""Nonlinear MPC that turns predicted robot-frame waypoints into unicycle motion.

The policy (and the expert) emit short trajectories of (x, y, theta) waypoints in the robot frame, the way
the seed paper's real robot receives them. A receding-horizon NMPC on a kinematic unicycle tracks them under
speed, yaw-rate and acceleration limits, so closed-loop rollouts move like a real base instead of teleporting
between waypoints. The casadi problem is built once per controller and re-solved with a warm start every step.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import casadi as ca
import numpy as np

from sim.records import Pose

_ACCEPTED_STATUSES = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


def _wrap(angle: float | np.ndarray) -> float | np.ndarray:
    """Wrap angles to [-pi, pi) so poses stay comparable after many turns."""
    return (np.asarray(angle) + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class NMPCConfig:
    """Controller timing, actuator limits and cost weights.

    Limits describe the robot (a small legged or wheeled base); weights trade tracking accuracy against
    smooth, cheap controls. `v_min` = 0 forbids reversing, which a forward-only camera needs.
    """

    dt: float = 0.1  # s, control period and shooting interval
    horizon: int = 20  # shooting intervals
    v_max: float = 0.8  # m/s
    v_min: float = 0.0  # m/s; negative allows reversing
    w_max: float = 1.6  # rad/s, symmetric yaw-rate bound
    a_max: float = 1.5  # m/s^2, |dv/dt|
    alpha_max: float = 4.0  # rad/s^2, |domega/dt|
    w_position: float = 10.0  # per m^2 of position error, per stage
    w_heading: float = 1.0  # per unit of 2*(1 - cos(heading error)) ~ rad^2
    w_terminal: float = 3.0  # multiplier on the last stage's position and heading terms
    w_control: float = 0.02  # per (m/s)^2 and (rad/s)^2 of control effort
    w_rate: float = 0.5  # per unit^2 of control change between consecutive steps
    max_iter: int = 100  # IPOPT iteration cap per solve

    def __post_init__(self) -> None:
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"NMPCConfig.dt must be a positive finite number of seconds, got {self.dt!r}")
        if (
            not isinstance(self.horizon, numbers.Integral)
            or isinstance(self.horizon, bool)
            or self.horizon < 1
        ):
            raise ValueError(f"NMPCConfig.horizon must be a positive integer, got {self.horizon!r}")
        for name in ("v_max", "w_max", "a_max", "alpha_max"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"NMPCConfig.{name} must be positive and finite, got {value!r}")
        if not (math.isfinite(self.v_min) and self.v_min < self.v_max):
            raise ValueError(
                f"NMPCConfig.v_min must be finite and below v_max={self.v_max}, got {self.v_min!r}"
            )
        if self.v_min > 0:
            raise ValueError(
                f"NMPCConfig.v_min must be <= 0 so the robot can stand still, got {self.v_min!r}"
            )
        for name in ("w_position", "w_heading", "w_terminal", "w_control", "w_rate"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"NMPCConfig.{name} must be a non-negative finite weight, got {value!r}")
        if self.w_position <= 0:
            raise ValueError(
                f"NMPCConfig.w_position must be positive or nothing is tracked, got {self.w_position!r}"
            )
        if not isinstance(self.max_iter, numbers.Integral) or self.max_iter < 1:
            raise ValueError(f"NMPCConfig.max_iter must be a positive integer, got {self.max_iter!r}")


def _unicycle_rhs(state: ca.SX, control: ca.SX) -> ca.SX:
    return ca.vertcat(control[0] * ca.cos(state[2]), control[0] * ca.sin(state[2]), control[1])


def _rk4(state: ca.SX, control: ca.SX, dt: float) -> ca.SX:
    k1 = _unicycle_rhs(state, control)
    k2 = _unicycle_rhs(state + 0.5 * dt * k1, control)
    k3 = _unicycle_rhs(state + 0.5 * dt * k2, control)
    k4 = _unicycle_rhs(state + dt * k3, control)
    return state + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def _rollout(state: np.ndarray, controls: np.ndarray, dt: float) -> np.ndarray:
    """States (N+1, 3) reached by applying `controls` from `state` (a consistent guess after a fallback)."""
    xs = [np.asarray(state, dtype=float)]
    for v, w in controls:
        p = unicycle_step(Pose(*xs[-1]), float(v), float(w), dt)
        prev_yaw = xs[-1][2]
        xs.append(np.array([p.x, p.y, prev_yaw + float(_wrap(p.yaw - prev_yaw))]))
    return np.vstack(xs)


class UnicycleNMPC:
    """Multiple-shooting NMPC for a kinematic unicycle (state x, y, theta; controls v, omega).

    `solve` assumes its first control is applied (receding horizon), stores it as `last_control` and uses it
    as the start of the acceleration constraints on the next solve, so limits hold across solves.
    """

    def __init__(self, config: NMPCConfig | None = None) -> None:
        self.config = config or NMPCConfig()
        self.failures = 0  # solves where IPOPT did not converge and the fallback was returned
        self.solves = 0
        self.last_iterations = 0  # IPOPT iterations of the latest solve
        self.last_status = ""
        self.last_control = np.zeros(2)
        # Largest change the exact-limit projection made to an IPOPT solution since construction or reset:
        # near zero means the optimizer itself respected the limits and the projection only trimmed rounding.
        self.max_clip = 0.0
        self._warm_x: np.ndarray | None = None  # (N+1, 3) previous optimal states
        self._warm_u: np.ndarray | None = None  # (N, 2) previous optimal controls
        self._build()

    # -- problem construction -------------------------------------------------------------------------------
    def _build(self) -> None:
        cfg = self.config
        n = cfg.horizon
        xs = ca.SX.sym("X", 3, n + 1)
        us = ca.SX.sym("U", 2, n)
        x0 = ca.SX.sym("x0", 3)
        ref = ca.SX.sym("ref", 3, n + 1)
        u_prev = ca.SX.sym("u_prev", 2)

        cost = 0
        for k in range(1, n + 1):
            weight = cfg.w_terminal if k == n else 1.0
            err = xs[0:2, k] - ref[0:2, k]
            cost += weight * cfg.w_position * ca.sumsqr(err)
            # 2*(1 - cos e) ~ e^2 near zero and is periodic: the reference may be off by any multiple of 2*pi.
            cost += weight * cfg.w_heading * 2.0 * (1.0 - ca.cos(xs[2, k] - ref[2, k]))
        g = [xs[:, 0] - x0]
        for k in range(n):
            g.append(xs[:, k + 1] - _rk4(xs[:, k], us[:, k], cfg.dt))
        rates = []
        for k in range(n):
            prev = u_prev if k == 0 else us[:, k - 1]
            du = us[:, k] - prev
            rates.append(du)
            cost += cfg.w_control * ca.sumsqr(us[:, k]) + cfg.w_rate * ca.sumsqr(du)
        g.extend(rates)

        z = ca.vertcat(ca.reshape(xs, -1, 1), ca.reshape(us, -1, 1))
        p = ca.vertcat(x0, ca.reshape(ref, -1, 1), u_prev)
        opts = {
            "ipopt.print_level": 0,
            "print_time": False,
            "ipopt.sb": "yes",
            "ipopt.max_iter": cfg.max_iter,
            "ipopt.tol": 1e-6,
            "ipopt.acceptable_tol": 1e-4,
        }
        self._solver = ca.nlpsol(
            "unicycle_nmpc", "ipopt", {"x": z, "f": cost, "g": ca.vertcat(*g), "p": p}, opts
        )

        n_x = 3 * (n + 1)
        inf = np.inf
        lbz = np.full(n_x + 2 * n, -inf)
        ubz = np.full(n_x + 2 * n, inf)
        # casadi reshapes column-major: U flattened is [v0, w0, v1, w1, ...].
        lbz[n_x::2], ubz[n_x::2] = cfg.v_min, cfg.v_max
        lbz[n_x + 1 :: 2], ubz[n_x + 1 :: 2] = -cfg.w_max, cfg.w_max
        n_dyn = 3 * (n + 1)
        lbg = np.zeros(n_dyn + 2 * n)
        ubg = np.zeros(n_dyn + 2 * n)
        dv, dw = cfg.a_max * cfg.dt, cfg.alpha_max * cfg.dt
        lbg[n_dyn::2], ubg[n_dyn::2] = -dv, dv
        lbg[n_dyn + 1 :: 2], ubg[n_dyn + 1 :: 2] = -dw, dw
        self._n_x = n_x
        self._bounds = {"lbx": lbz, "ubx": ubz, "lbg": lbg, "ubg": ubg}

    # -- helpers
    @property
    def has_warm_start(self) -> bool:
        """Whether the next solve starts from the previous solution instead of the reference."""
        return self._warm_u is not None

    @property
    def prediction(self) -> np.ndarray | None:
        """Predicted (horizon+1, 3) states of the latest plan (None before the first solve)."""
        return None if self._warm_x is None else self._warm_x.copy()

    def reset(self) -> None:
        """Forget the warm start and the last applied control (robot at rest, new episode)."""
        self._warm_x = None
        self._warm_u = None
        self.last_control = np.zeros(2)
        self.max_clip = 0.0

    def _enforce_limits(self, controls: np.ndarray) -> np.ndarray:
        """Project a control sequence onto the hard bounds, stepping from the last applied control.

        IPOPT satisfies bounds only up to its tolerances; this makes the limits exact for whatever is applied.
        """
        cfg = self.config
        out = np.array(controls, dtype=float, copy=True)
        dv, dw = cfg.a_max * cfg.dt, cfg.alpha_max * cfg.dt
        prev = self.last_control
        for k in range(out.shape[0]):
            v = np.clip(out[k, 0], max(cfg.v_min, prev[0] - dv), min(cfg.v_max, prev[0] + dv))
            w = np.clip(out[k, 1], max(-cfg.w_max, prev[1] - dw), min(cfg.w_max, prev[1] + dw))
            out[k] = (v, w)
            prev = out[k]
        return out

    def _fallback(self) -> np.ndarray:
        """Shifted previous plan, or a rate-limited ramp to standstill when there is none."""
        n = self.config.horizon
        plan = np.vstack([self._warm_u[1:], self._warm_u[-1:]]) if self._warm_u is not None else np.zeros((n, 2))
        return self._enforce_limits(plan)

    def _initial_guess(self, state: np.ndarray, ref: np.ndarray) -> np.ndarray:
        n = self.config.horizon
        if self._warm_x is not None and self._warm_u is not None:
            xs = np.vstack([self._warm_x[1:], self._warm_x[-1:]])
            us = np.vstack([self._warm_u[1:], self._warm_u[-1:]])
            # Keep guessed headings on the same 2*pi branch as the (wrapped) current heading.
            xs[:, 2] -= 2.0 * math.pi * round((xs[0, 2] - state[2]) / (2.0 * math.pi))
            xs[0] = state
        else:
            xs = ref.copy()
            xs[0] = state
            us = np.tile(self.last_control, (n, 1))
        return np.concatenate([xs.reshape(-1), us.reshape(-1)])

    # -- public
    def solve(self, state: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """Optimal (horizon, 2) sequence of (v, omega) from `state` (3,) tracking `reference` (horizon+1, 3).

        `reference` is in the world frame at times 0, dt, ..., horizon*dt; row 0 is not penalised (it is now).
        On solver failure the shifted previous plan (or a ramp to rest) is returned and `failures` grows.
        """
        n = self.config.horizon
        state = np.asarray(state, dtype=float).reshape(-1)
        reference = np.asarray(reference, dtype=float)
        if state.shape != (3,) or not np.all(np.isfinite(state)):
            raise ValueError(f"state must be a finite (3,) array, got shape {state.shape}")
        if reference.shape != (n + 1, 3) or not np.all(np.isfinite(reference)):
            raise ValueError(f"reference must be a finite ({n + 1}, 3) array, got shape {reference.shape}")
        state = state.copy()
        state[2] = float(_wrap(state[2]))
        ref = reference.copy()
        # Reference headings continuous and on the branch nearest the current heading (only matters for the
        # cold-start guess; the cost itself is periodic).
        ref[:, 2] = np.unwrap(np.concatenate([[state[2]], ref[:, 2]]))[1:]

        z0 = self._initial_guess(state, ref)
        p = np.concatenate([state, ref.reshape(-1), self.last_control])
        self.solves += 1
        try:
            sol = self._solver(x0=z0, p=p, **self._bounds)
            stats = self._solver.stats()
            self.last_status = str(stats.get("return_status", ""))
            self.last_iterations = int(stats.get("iter_count", 0))
            z = np.asarray(sol["x"], dtype=float).reshape(-1)
            ok = (bool(stats.get("success", False)) or self.last_status in _ACCEPTED_STATUSES) and bool(
                np.all(np.isfinite(z))
            )
        except RuntimeError as exc:  # casadi raises on evaluation errors inside IPOPT
            self.last_status = f"error: {exc}"
            ok = False
        if not ok:
            self.failures += 1
            controls = self._fallback()
            self._warm_u = controls
            self._warm_x = _rollout(state, controls, self.config.dt)
        else:
            xs = z[: self._n_x].reshape(n + 1, 3)
            raw = z[self._n_x :].reshape(n, 2)
            controls = self._enforce_limits(raw)
            self.max_clip = max(self.max_clip, float(np.abs(controls - raw).max()))
            self._warm_x = xs
            self._warm_u = controls
        self.last_control = controls[0].copy()
        return controls


def _waypoint_track(
    pose: Pose, waypoints_robot: np.ndarray, waypoint_dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """Times (n+1,) and world poses (n+1, 3) of the current pose followed by the waypoints."""
    if not (math.isfinite(waypoint_dt) and waypoint_dt > 0):
        raise ValueError(f"waypoint_dt must be positive, got {waypoint_dt!r}")
    wps = np.asarray(waypoints_robot, dtype=float)
    if wps.size == 0:
        wps = np.zeros((0, 3))
    if wps.ndim != 2 or wps.shape[1] != 3 or not np.all(np.isfinite(wps)):
        raise ValueError(f"waypoints_robot must be a finite (n, 3) array, got shape {wps.shape}")
    c, s = math.cos(pose.yaw), math.sin(pose.yaw)
    xw = pose.x + c * wps[:, 0] - s * wps[:, 1]
    yw = pose.y + s * wps[:, 0] + c * wps[:, 1]
    # Relative headings unwrapped along the path (starting from 0 = current heading) so that interpolating
    # between e.g. 3.1 and -3.1 rad passes through pi instead of sweeping through 0.
    rel = np.unwrap(np.concatenate([[0.0], wps[:, 2]]))
    track = np.column_stack([np.concatenate([[pose.x], xw]), np.concatenate([[pose.y], yw]), pose.yaw + rel])
    times = waypoint_dt * np.arange(len(track), dtype=float)
    return times, track


def _sample_track(times: np.ndarray, track: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Linear interpolation of a timed track, holding the last pose after its end."""
    return np.column_stack([np.interp(query, times, track[:, i]) for i in range(3)])


def reference_from_waypoints(
    pose: Pose, waypoints_robot: np.ndarray, waypoint_dt: float, dt: float, horizon: int
) -> np.ndarray:
    """World-frame reference (horizon+1, 3) at times 0, dt, ..., horizon*dt for the NMPC.

    Waypoint k (0-based, robot frame of `pose`) is due at (k+1)*waypoint_dt; the pose itself is time 0.
    Headings come out continuous (unwrapped, not folded into [-pi, pi)); no waypoints means holding `pose`.
    """
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be positive, got {dt!r}")
    if horizon < 0:
        raise ValueError(f"horizon must be >= 0, got {horizon!r}")
    times, track = _waypoint_track(pose, waypoints_robot, waypoint_dt)
    return _sample_track(times, track, dt * np.arange(horizon + 1, dtype=float))


def unicycle_step(pose: Pose, v: float, w: float, dt: float) -> Pose:
    """Exact unicycle motion under constant (v, omega) for dt; yaw is wrapped to [-pi, pi)."""
    yaw1 = pose.yaw + w * dt
    if abs(w * dt) < 1e-9:
        # Second-order expansion avoids dividing by a vanishing yaw rate.
        mid = pose.yaw + 0.5 * w * dt
        dx, dy = v * dt * math.cos(mid), v * dt * math.sin(mid)
    else:
        dx = v / w * (math.sin(yaw1) - math.sin(pose.yaw))
        dy = -v / w * (math.cos(yaw1) - math.cos(pose.yaw))
    return Pose(float(pose.x + dx), float(pose.y + dy), float(_wrap(yaw1)))


class TrajectoryExecutor:
    """Receding-horizon execution of robot-frame waypoint plans on a simulated unicycle.

    Keeps the controller (warm start and last applied control) between calls, so a new plan starts from the
    robot's current motion and the acceleration limits hold across plan boundaries.
    """

    def __init__(self, nmpc: UnicycleNMPC | None = None) -> None:
        self.nmpc = nmpc or UnicycleNMPC()
        self.applied_controls: list[tuple[float, float]] = []  # every applied (v, omega) since reset

    @property
    def dt(self) -> float:
        return self.nmpc.config.dt

    def reset(self) -> None:
        """New episode: robot at rest, no warm start, empty control history."""
        self.nmpc.reset()
        self.applied_controls.clear()

    def execute(
        self, pose: Pose, waypoints_robot: np.ndarray, waypoint_dt: float, duration: float
    ) -> list[Pose]:
        """Track the plan for `duration` s (whole dt steps, rounded down); return the pose after each step."""
        if not (math.isfinite(duration) and duration >= 0):
            raise ValueError(f"duration must be a non-negative number of seconds, got {duration!r}")
        cfg = self.nmpc.config
        times, track = _waypoint_track(pose, waypoints_robot, waypoint_dt)
        n_steps = int(math.floor(duration / cfg.dt + 1e-9))
        offsets = cfg.dt * np.arange(cfg.horizon + 1, dtype=float)
        poses: list[Pose] = []
        current = pose
        for i in range(n_steps):
            ref = _sample_track(times, track, i * cfg.dt + offsets)
            controls = self.nmpc.solve(np.array(current.as_tuple()), ref)
            v, w = float(controls[0, 0]), float(controls[0, 1])
            current = unicycle_step(current, v, w, cfg.dt)
            self.applied_controls.append((v, w))
            poses.append(current)
        return poses
