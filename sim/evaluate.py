"""Closed-loop evaluation: a policy sees frames and an instruction, answers with waypoints and a stop flag,
and the NMPC drives the robot along them in the simulator, with collision checks, under the field's metrics."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields

import numpy as np

from sim.collect import Supervisor
from sim.layout import SceneConfig
from sim.metrics import (
    MAX_STEPS,
    SUCCESS_DISTANCE,
    GoalMetrics,
    TrackingMeter,
    TrackingResult,
    aggregate_goal,
    aggregate_tracking,
    goal_metrics,
)
from sim.nmpc import NMPCConfig, TrajectoryExecutor, UnicycleNMPC
from sim.planning import arc_lengths, resample
from sim.policy import Action, EpisodeContext, Observation, Policy, register_policy
from sim.records import TASKS, Pose, StepFacts
from sim.rollout import (
    RolloutConfig,
    Scene,
    make_specs,
    place_people,
    plan_goal_poses,
    run_expert,
    stage_people,
    to_robot_frame,
    with_goal_image,
)
from sim.tasks import FOLLOW_GAP, EpisodeSpec, EpisodeUnavailable

EPISODES_PER_SCENE = 4
OFF_ROUTE = 0.25  # metres from the target's route beyond which the tracking expert replans a way back
EVAL_SCENE_BASE = 900_000  # evaluation apartments; keep build recipes' scene seeds below this


class ExpertPolicy:
    """Shortest-path expert (goal tasks) or route follower (tracking), replanning from the true pose."""

    name = "expert"

    def __init__(self, cfg: RolloutConfig):
        self.cfg = cfg

    def reset(self, context: EpisodeContext) -> None:
        self.ctx = context
        self.state = context.privileged
        route = self.state["spec"].follow_route
        self.route_s = None if route is None else arc_lengths(route)  # tracking: arc length along the route

    def act(self, observations: Sequence[Observation], instruction: str) -> Action:
        pose: Pose = self.state["pose"]()
        if self.ctx.task == "track":
            return self._follow(pose)
        scene: Scene = self.state["scene"]
        spec: EpisodeSpec = self.state["spec"]
        try:
            plan = plan_goal_poses(scene, _on_grid(scene, pose), spec.goal.instance_ids, self.cfg)
        except EpisodeUnavailable:
            return Action(np.zeros((self.cfg.horizon, 3), np.float32), stop=True)
        at_goal = scene.grid.distance(scene.goal_field(spec.goal.instance_ids), pose.x, pose.y) < 0.05
        if len(plan) <= 1 or (at_goal and len(plan) <= 2):
            return Action(np.zeros((self.cfg.horizon, 3), np.float32), stop=True)
        arr = np.array([p.as_tuple() for p in plan[1:]])
        idx = np.minimum(np.arange(self.cfg.horizon), len(arr) - 1)
        return Action(to_robot_frame(pose, arr[idx]))

    def _follow(self, pose: Pose) -> Action:
        spec: EpisodeSpec = self.state["spec"]
        k = self.state["step"]()
        route, s_route = spec.follow_route, self.route_s
        target = spec.people[0].path
        now, prev = target[min(k, len(target) - 1)], target[max(0, min(k, len(target) - 1) - 1)]
        v_target = (now[3] - prev[3]) / self.cfg.step_dt
        near = np.flatnonzero(np.abs(s_route - self.state.setdefault("s", 0.0)) < 1.5)
        j = near[int(np.argmin(np.hypot(route[near, 0] - pose.x, route[near, 1] - pose.y)))]
        self.state["s"] = s_robot = float(s_route[j])
        waypoints = []
        for i in range(1, self.cfg.horizon + 1):
            s_goal = spec.follow_offset + now[3] + v_target * i * self.cfg.step_dt - FOLLOW_GAP
            s = float(np.clip(s_goal, s_robot, s_robot + self.cfg.track_speed * i * self.cfg.step_dt))
            x, y = np.interp(s, s_route, route[:, 0]), np.interp(s, s_route, route[:, 1])
            tx = np.interp(spec.follow_offset + now[3] + v_target * i * self.cfg.step_dt, s_route, route[:, 0])
            ty = np.interp(spec.follow_offset + now[3] + v_target * i * self.cfg.step_dt, s_route, route[:, 1])
            waypoints.append((x, y, math.atan2(ty - y, tx - x)))
        if math.hypot(route[j, 0] - pose.x, route[j, 1] - pose.y) > OFF_ROUTE:
            waypoints = self._rejoin(pose, waypoints)
        return Action(to_robot_frame(pose, np.array(waypoints)))


    def _rejoin(self, pose: Pose, waypoints: list[tuple[float, float, float]]) -> list[tuple[float, float, float]]:
        """Off the route (pushed aside by a blocked move): drive a grid path back to the first route waypoint
        instead of a straight line that may cut a wall corner."""
        scene: Scene = self.state["scene"]
        goal = np.array([scene.grid.cell(waypoints[0][0], waypoints[0][1])])
        raw = scene.grid.path(scene.grid.field(goal, expert=True), *_on_grid(scene, pose).as_tuple()[:2])
        if len(raw) < 2:
            return waypoints
        detour = resample(raw, self.cfg.track_speed * self.cfg.step_dt)[1:]
        joined = [(float(x), float(y), waypoints[0][2]) for x, y in detour] + waypoints[1:]
        return joined[: self.cfg.horizon]


class ExplorePolicy(ExpertPolicy):
    """The exploring expert in closed loop: its search as planned from the start (what it sees there depends only on
    where it stands), waypoint by waypoint, then the shortest-path expert from the true pose once the goal was in
    view. Tracking is the expert's."""

    name = "explore"

    def reset(self, context: EpisodeContext) -> None:
        super().reset(context)
        self.search: list[Pose] = []
        self.k = 0
        if context.task != "track":
            spec: EpisodeSpec = self.state["spec"]
            episode = run_expert(self.state["scene"], dataclasses.replace(spec, expert="explore"), self.cfg)
            seen = episode.info["search"]["goal_seen_at"]
            self.search = [s.pose for s in episode.steps[: len(episode.steps) if seen is None else seen + 1]]

    def act(self, observations: Sequence[Observation], instruction: str) -> Action:
        if self.k + 1 >= len(self.search):
            return super().act(observations, instruction)
        self.k += 1
        ahead = np.array([p.as_tuple() for p in self.search[self.k:]])
        return Action(to_robot_frame(self.state["pose"](), ahead[np.minimum(np.arange(self.cfg.horizon),
                                                                             len(ahead) - 1)]))


class RandomPolicy:
    """Drives forward and turns at random and stops at random: the floor any learned policy must beat."""

    name = "random"

    def __init__(self, cfg: RolloutConfig, seed: int = 0, stop_probability: float = 0.02):
        self.cfg = cfg
        self.seed = seed
        self.stop_probability = stop_probability
        self.episodes = 0

    def reset(self, context: EpisodeContext) -> None:
        self.rng = np.random.default_rng([self.seed, self.episodes])
        self.episodes += 1

    def act(self, observations: Sequence[Observation], instruction: str) -> Action:
        if self.rng.random() < self.stop_probability:
            return Action(np.zeros((self.cfg.horizon, 3), np.float32), stop=True)
        speed = self.rng.uniform(0.0, self.cfg.step_spacing)
        turn = self.rng.uniform(-self.cfg.turn_step, self.cfg.turn_step)
        pts, x, y, th = [], 0.0, 0.0, 0.0
        for _ in range(self.cfg.horizon):
            th += turn
            x, y = x + speed * math.cos(th), y + speed * math.sin(th)
            pts.append((x, y, th))
        return Action(np.array(pts, np.float32))


register_policy("expert", lambda cfg, seed, **options: ExpertPolicy(cfg))
register_policy("random", lambda cfg, seed, **options: RandomPolicy(cfg, seed))
register_policy("explore", lambda cfg, seed, **options: ExplorePolicy(cfg))


def _pushes_in(scene: Scene, here: Pose, there: Pose) -> bool:
    """True when moving from `here` to `there` touches an obstacle and gets no farther from it; moving away
    from an obstacle the robot already touches is allowed, or it could never get free."""
    grid = scene.grid
    clearance = grid.clearance[grid.cell(there.x, there.y)]
    return clearance < grid.radius and clearance <= grid.clearance[grid.cell(here.x, here.y)]


def _on_grid(scene: Scene, pose: Pose) -> Pose:
    """Snap a pose that drifted into an obstacle's inflation onto the nearest free cell."""
    if scene.grid.is_free(pose.x, pose.y):
        return pose
    x, y = scene.grid.point(*scene.grid.nearest_free_cell(pose.x, pose.y))
    return Pose(x, y, pose.yaw)


@dataclass
class TraceStep:
    """What happened at one closed-loop step: where the robot was, what it saw and knew, what was driven."""

    index: int
    timestamp: float
    pose: Pose
    rgb: np.ndarray
    action: Action | None  # what was driven; None on the step the episode ended before anyone was asked
    facts: StepFacts  # privileged facts, as an expert rollout records them (visibility at the recipe's threshold)
    actor: str = "policy"  # who drove: the policy, or the expert (collection with a Supervisor)
    expert: Action | None = None  # collection: the expert's label at this state (the DAgger relabel)
    collided: bool = False  # the driven move was blocked by an obstacle (a collision)


@dataclass
class EpisodeTrace:
    """A closed-loop episode as data: enough to relabel it with the expert and build it into shards."""

    scene_seed: int
    scene_id: str
    spec: EpisodeSpec
    goal_image: np.ndarray | None
    horizon: int
    steps: list[TraceStep]
    kind: str = "eval"  # or the collection mode (hybrid, naive, expert)
    takeover_step: int | None = None
    takeover_reason: str = ""


@dataclass
class EpisodeResult:
    episode_id: str
    task: str
    task_split: str
    scene_id: str
    instruction: str
    steps: int
    path_length: float
    collisions: int  # blocked moves into obstacles
    success: float
    spl: float | None = None
    soft_spl: float | None = None
    d0: float | None = None
    d_end: float | None = None
    called_stop: bool | None = None
    following_steps: int | None = None
    reference_length: int | None = None
    target_collision: bool | None = None
    lost: bool | None = None
    trace: EpisodeTrace | None = field(default=None, repr=False)  # with Evaluator(trace=True)


class Evaluator:
    """Runs policies in closed loop. One Scene per apartment, one NMPC per evaluator (warm between steps)."""

    def __init__(self, cfg: RolloutConfig | None = None, scene_cfg: SceneConfig | None = None,
                 trace: bool = False):
        """`trace`: keep each episode's steps (poses, frames, actions, privileged facts) in its result, for
        collecting data from closed-loop runs; it costs a visibility pass per step."""
        self.cfg = cfg or RolloutConfig()
        self.scene_cfg = scene_cfg
        self.trace = trace
        self._executors: dict[float, TrajectoryExecutor] = {}

    def _executor(self, v_max: float) -> TrajectoryExecutor:
        if v_max not in self._executors:
            self._executors[v_max] = TrajectoryExecutor(UnicycleNMPC(NMPCConfig(v_max=v_max)))
        ex = self._executors[v_max]
        ex.reset()
        return ex

    def _drive(self, scene: Scene, executor: TrajectoryExecutor, pose: Pose, action: Action) -> tuple[Pose, float, int]:
        """Execute one step of the plan. A move that would push the robot into an obstacle is blocked; as in
        habitat, the robot slides along the obstacle instead when one axis of the move is free."""
        traj = np.asarray(action.trajectory, dtype=float)
        if traj.ndim != 2 or traj.shape[1] != 3 or not np.isfinite(traj).all():
            return pose, 0.0, 0
        length, blocked = 0.0, 0
        nominal = pose  # where the controller believes the robot is; the robot itself may have slid
        for planned in executor.execute(pose, traj, self.cfg.step_dt, self.cfg.step_dt):
            dx, dy = planned.x - nominal.x, planned.y - nominal.y
            nominal = planned
            move = Pose(pose.x + dx, pose.y + dy, planned.yaw)
            if _pushes_in(scene, pose, move):
                blocked = 1
                slides = [Pose(pose.x + dx, pose.y, planned.yaw), Pose(pose.x, pose.y + dy, planned.yaw)]
                free = [m for m in slides if not _pushes_in(scene, pose, m)]
                stay = Pose(pose.x, pose.y, planned.yaw)  # blocked both ways: turn on the spot
                move = max(free, key=lambda m: math.hypot(m.x - pose.x, m.y - pose.y), default=stay)
            length += math.hypot(move.x - pose.x, move.y - pose.y)
            pose = move
        return pose, length, blocked

    def run_episode(self, scene: Scene, spec: EpisodeSpec, policy: Policy,
                    supervisor: Supervisor | None = None) -> EpisodeResult:
        """One closed-loop episode. With a `supervisor` (collection) the expert may take over from the policy, and
        labels every state reached; its trace (with trace=True) records who drove each step."""
        cfg, world = self.cfg, scene.world
        stage_people(world, spec)
        state: dict = {"pose": spec.start, "step": 0}
        goal_image = None
        if spec.task == "imagenav":
            goal_image = with_goal_image(scene, spec).goal_image  # the goal photo, rendered as in the dataset
        context = EpisodeContext(spec.task, spec.instruction, cfg.step_dt, goal_image, {
            "scene": scene, "spec": spec, "pose": lambda: state["pose"], "step": lambda: state["step"]})
        policy.reset(context)
        if supervisor is not None:
            supervisor.reset(context, SUCCESS_DISTANCE.get(spec.task, math.inf))
        recorder = _Recorder(scene, spec, goal_image, cfg, supervisor) if self.trace else None
        if spec.task == "track":
            return self._run_tracking(scene, spec, policy, state, supervisor, recorder)
        executor = self._executor(0.8)
        observations: list[Observation] = []
        metric = scene.goal_field(spec.goal.instance_ids)
        d0 = scene.grid.distance(metric, spec.start.x, spec.start.y)
        length, collisions, called_stop = 0.0, 0, False
        max_steps = min(cfg.max_steps, MAX_STEPS[spec.task])
        for k in range(max_steps):
            state["step"] = k
            pose = state["pose"]
            if recorder is not None:  # a trace records what the frame shows
                rgb, _, fractions = world.sense(pose)
            else:
                rgb, _, _ = world.render(pose, segmentation=False)
            observations.append(Observation(k, k * cfg.step_dt, rgb))
            distance = scene.grid.distance(metric, pose.x, pose.y)
            action, label, actor = self._decide(k, pose, distance, observations, spec, policy, supervisor)
            if recorder is not None:
                recorder.add(k, pose, rgb, fractions, action, distance, actor, label)
            if action.stop:
                called_stop = True
                break
            state["pose"], moved, blocked = self._drive(scene, executor, state["pose"], action)
            length += moved
            collisions += blocked
            if recorder is not None:
                recorder.trace.steps[-1].collided = bool(blocked)
        pose = state["pose"]
        d_end = scene.grid.distance(metric, pose.x, pose.y)
        m: GoalMetrics = goal_metrics(called_stop, d0, d_end, length, SUCCESS_DISTANCE[spec.task])
        return EpisodeResult(spec.episode_id, spec.task, spec.task_split, scene.scene_id, spec.instruction,
                             len(observations), round(length, 4), collisions, m.success, m.spl, m.soft_spl,
                             round(d0, 4), round(d_end, 4), called_stop,
                             trace=recorder.finish() if recorder is not None else None)

    @staticmethod
    def _decide(k: int, pose: Pose, distance: float, observations: list[Observation], spec: EpisodeSpec,
                policy: Policy, supervisor: Supervisor | None) -> tuple[Action, Action | None, str]:
        """(action to drive, the expert's label or None, who drives) at step k."""
        if supervisor is None:
            return policy.act(observations, spec.instruction), None, "policy"
        return supervisor.step(k, pose, distance, observations, spec.instruction,
                               lambda: policy.act(observations, spec.instruction))

    def _run_tracking(self, scene: Scene, spec: EpisodeSpec, policy: Policy, state: dict,
                      supervisor: Supervisor | None, recorder: _Recorder | None) -> EpisodeResult:
        cfg, world = self.cfg, scene.world
        executor = self._executor(cfg.track_speed)
        meter = TrackingMeter()
        target = spec.people[0].path
        reference = len(target)
        cap = min(cfg.max_track_steps, MAX_STEPS["track"])
        observations: list[Observation] = []
        length, collisions = 0.0, 0
        last = min(reference, cap) - 1
        slot = len(scene.layout.instances)  # the target's label index in the segmentation
        for k in range(last + 1):
            state["step"] = k
            place_people(world, spec, k)
            pose = state["pose"]
            rgb, _, fractions = world.sense(pose)
            frac = fractions.get(slot, 0.0)
            observations.append(Observation(k, k * cfg.step_dt, rgb))
            gap = math.hypot(target[k, 0] - pose.x, target[k, 1] - pose.y)
            if not meter.update(gap, frac) or k == last:
                if recorder is not None:
                    recorder.add(k, pose, rgb, fractions, None, gap, supervisor.actor if supervisor else "policy", None)
                break
            action, label, actor = self._decide(k, pose, gap, observations, spec, policy, supervisor)
            if recorder is not None:
                recorder.add(k, pose, rgb, fractions, action, gap, actor, label)
            state["pose"], moved, blocked = self._drive(scene, executor, pose, action)
            length += moved
            collisions += blocked
            if recorder is not None:
                recorder.trace.steps[-1].collided = bool(blocked)
        result = meter.finish(target_finished=not meter.ended and reference <= cap,
                              step_cap_hit=not meter.ended and reference > cap, reference_length=reference)
        return EpisodeResult(spec.episode_id, spec.task, spec.task_split, scene.scene_id, spec.instruction,
                             result.steps, round(length, 4), collisions, float(result.success),
                             following_steps=result.following_steps, reference_length=reference,
                             target_collision=result.collision, lost=result.lost,
                             trace=recorder.finish() if recorder is not None else None)

    def run(self, policy: Policy, task: str, episodes: int, seed: int, task_split: str | None = None,
            scene_base: int = EVAL_SCENE_BASE, progress: Callable[[EpisodeResult], None] | None = None,
            supervisor: Supervisor | None = None) -> list[EpisodeResult]:
        """`episodes` episodes, EPISODES_PER_SCENE per apartment, apartments seeded from `seed` (scene seeds
        `scene_base + 1000 seed + i`: evaluation apartments by default, training ones for collection)."""
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r} (choose from {', '.join(TASKS)})")
        if episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {episodes}")
        results: list[EpisodeResult] = []
        scene_index = 0
        while len(results) < episodes:
            scene = Scene.build(scene_base + seed * 1000 + scene_index, self.scene_cfg, self.cfg)
            scene_index += 1
            try:
                want = min(EPISODES_PER_SCENE, episodes - len(results))
                for spec in make_specs(scene, task, want, seed, self.cfg, task_split):
                    results.append(self.run_episode(scene, spec, policy, supervisor))
                    if progress:
                        progress(results[-1])
            except EpisodeUnavailable:
                continue
            finally:
                scene.close()
        return results


def aggregate(results: Sequence[EpisodeResult]) -> dict:
    """The benchmark's figures: SR/SPL/SoftSPL for goal tasks, SR/TR/CR (TR pooled over steps) for tracking."""
    if results and results[0].task == "track":
        tr = [TrackingResult(bool(r.success), r.following_steps or 0, r.steps, bool(r.target_collision),
                             bool(r.lost), r.reference_length or 0) for r in results]
        return aggregate_tracking(tr)
    gm = [GoalMetrics(r.success, r.spl or 0.0, r.soft_spl or 0.0, r.d0 or 0.0, r.d_end or 0.0, r.path_length)
          for r in results]
    return aggregate_goal(gm)


def result_records(results: Sequence[EpisodeResult]) -> list[dict]:
    """Per-episode figures as JSON-able records (a trace is data, not a figure: it is left out)."""
    return [{f.name: getattr(r, f.name) for f in fields(r) if f.name != "trace" and getattr(r, f.name) is not None}
            for r in results]


class _Recorder:
    """Builds an episode's trace step by step (the evaluator's `trace=True`), facts as an expert rollout has them."""

    def __init__(self, scene: Scene, spec: EpisodeSpec, goal_image: np.ndarray | None, cfg: RolloutConfig,
                 supervisor: Supervisor | None) -> None:
        self.scene, self.cfg, self.supervisor = scene, cfg, supervisor
        self.goal_ids = set(spec.goal.instance_ids)
        self.visited: list[str] = []
        self.trace = EpisodeTrace(scene.seed, scene.scene_id, spec, goal_image, cfg.horizon, [],
                                  supervisor.mode if supervisor else "eval")

    def add(self, k: int, pose: Pose, rgb: np.ndarray, fractions: dict[int, float], action: Action | None,
            goal_distance: float, actor: str, label: Action | None) -> None:
        scene = self.scene
        visible = scene.world.visible_in(pose, fractions, self.cfg.visible_fraction)
        room = scene.layout.room_at(pose.x, pose.y)
        room_id = room.room_id if room else ""
        if room_id and room_id not in self.visited:
            self.visited.append(room_id)
        facts = StepFacts(room_id, room.room_type if room else "outside", tuple(self.visited),
                          scene.room_exits(room_id), scene.in_doorway(pose.x, pose.y), visible,
                          any(v.instance_id in self.goal_ids for v in visible), round(float(goal_distance), 4))
        self.trace.steps.append(TraceStep(k, k * self.cfg.step_dt, pose, rgb, action, facts, actor, label))

    def finish(self) -> EpisodeTrace:
        if self.supervisor is not None:
            self.trace.takeover_step = self.supervisor.takeover_step
            self.trace.takeover_reason = self.supervisor.takeover_reason
        return self.trace
