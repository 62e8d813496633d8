"""Small typed records that leave the simulator.

Everything downstream (navdata stages, annotators, filters, trainers) sees the simulator only through these
records, so they hold plain numbers, strings and numpy arrays: no MuJoCo objects.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sim.geometry import wrap  # noqa: F401  (re-export: records and poses travel together)

TASKS = ("objectnav", "ovon", "imagenav", "track")
TASK_SPLITS = {
    "objectnav": ("",),
    "ovon": ("seen", "synonym", "unseen"),
    "imagenav": ("",),
    "track": ("stt", "dt", "at"),
}


@dataclass(frozen=True)
class Pose:
    """Planar robot pose in the world frame (metres, radians, yaw counter-clockwise from +x)."""

    x: float
    y: float
    yaw: float

    def as_tuple(self) -> tuple[float, float, float]:
        return (self.x, self.y, self.yaw)


@dataclass(frozen=True)
class VisibleInstance:
    """One object or person seen in the current frame, from the segmentation pass."""

    instance_id: str
    category: str  # "chair", ..., or "person"
    color: str
    room_id: str
    bearing_deg: float  # positive = to the robot's left
    distance: float  # metres, camera to the instance centre
    pixel_fraction: float  # share of the image the instance covers
    outfit: str = ""  # people: the colours that tell them apart, e.g. "a red top and blue trousers"


@dataclass(frozen=True)
class StepFacts:
    """Privileged facts the simulator knows at a step; annotators may only name what is in here."""

    room_id: str
    room_type: str
    rooms_visited: tuple[str, ...]  # in order of first visit, current room included
    room_exits: int  # doorways of the current room (a decision point when > 1)
    in_doorway: bool
    visible: tuple[VisibleInstance, ...]
    goal_visible: bool
    goal_distance: float  # geodesic metres to the goal (tracking: Euclidean to the target)
    distractor_distance: float = math.inf  # tracking: nearest look-alike person, metres
    # what the expert knew: searched rooms where the goal did not show up, the room it heads for and why (exploring
    # expert: "start", "prior", "nearest", "goal_seen", "exhausted"), doorways it went through ("a>b") and doorways of
    # visited rooms into rooms not visited yet
    rooms_ruled_out: tuple[str, ...] = ()
    next_room: str = ""
    search_reason: str = ""
    exits_taken: tuple[str, ...] = ()
    exits_open: tuple[str, ...] = ()


@dataclass(frozen=True)
class LearnerStep:
    """A step the learner drove in closed loop with a sampled trajectory (collection for post-training's RL term):
    what it drove, that trajectory's log-probability under its Gaussian head, the step's reward and discounted
    return, and the memory and target text it acted on, so the trainer can recompute the log-probability."""

    trajectory: np.ndarray  # (n, 3) float32, the sampled waypoints it drove (robot frame)
    log_prob: float  # behaviour log-probability of `trajectory`
    reward: float
    ret: float  # discounted return over the learner's steps, from this one on
    memory: str
    target_text: str


@dataclass
class Step:
    index: int
    timestamp: float  # seconds since the episode start
    pose: Pose
    rgb: np.ndarray  # (H, W, 3) uint8
    trajectory: np.ndarray  # (n, 3) float32, next n waypoints (x, y, theta) in the robot frame at this step
    stop: bool
    facts: StepFacts
    depth: np.ndarray | None = None  # (H, W) float32 metres, when asked for
    actor: str = "expert"  # who drove this step: the expert, or (collected in closed loop) the "policy"
    learner: LearnerStep | None = None  # collected with a sampling learner: what it did here (its RL record)


@dataclass(frozen=True)
class GoalSpec:
    """What the agent is asked to reach or follow."""

    kind: str  # "category" | "instance" | "person"
    category: str  # the canonical category ("person" for tracking)
    instance_ids: tuple[str, ...]  # every instance that counts as the goal
    description: str  # the phrase used in the instruction, e.g. "the red chair next to the bed"
    goal_pose: Pose | None = None  # imagenav: camera pose of the goal photo
    goal_image: np.ndarray | None = field(default=None, compare=False)  # imagenav: (H, W, 3) uint8


@dataclass
class Episode:
    """One expert rollout, the unit the dataset builder consumes."""

    episode_id: str
    task: str
    task_split: str  # ovon: seen/synonym/unseen, track: stt/dt/at, else ""
    scene_id: str
    scene_seed: int
    split: str  # train / val / test, by scene
    instruction: str
    goal: GoalSpec
    start: Pose
    steps: list[Step]
    geodesic_start: float  # d0, metres
    camera: str  # camera preset name
    step_dt: float  # seconds between steps
    info: dict = field(default_factory=dict)

    @property
    def path_length(self) -> float:
        xy = np.array([(s.pose.x, s.pose.y) for s in self.steps])
        return float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum()) if len(xy) > 1 else 0.0
