"""Hand-built Episodes for unit tests of the pipeline's logic (small frames, scripted facts)."""

from __future__ import annotations

import math

import numpy as np

from sim.records import Episode, GoalSpec, Pose, Step, StepFacts, VisibleInstance

CHAIR = VisibleInstance("chair_1", "chair", "red", "room_1", 10.0, 2.0, 0.05)
SOFA = VisibleInstance("sofa_1", "sofa", "grey", "room_0", -40.0, 3.0, 0.10)


def facts(room: str = "room_0", visited: tuple[str, ...] = ("room_0",), *, exits: int = 1, doorway: bool = False,
          visible: tuple[VisibleInstance, ...] = (), goal_visible: bool = False, goal_distance: float = 5.0,
          distractor: float = math.inf) -> StepFacts:
    return StepFacts(room, "living_room" if room == "room_0" else "bedroom", visited, exits, doorway, visible,
                     goal_visible, goal_distance, distractor)


def trajectory(turn_deg: float = 0.0, n: int = 8) -> np.ndarray:
    theta = np.radians(turn_deg) * np.arange(1, n + 1) / n * 2
    xy = 0.25 * np.arange(1, n + 1)
    return np.stack([xy * np.cos(theta / 2), xy * np.sin(theta / 2), theta], axis=1).astype(np.float32)


def make_episode(episode_id: str = "scene_000-objectnav-0000", task: str = "objectnav", steps: int = 20,
                 size: int = 16, scene_id: str = "scene_000") -> Episode:
    """A chair search: living room (sofa), doorway at step 8, bedroom (chair in view from step 12), stop."""
    rng = np.random.default_rng(abs(hash(episode_id)) % 2**32)
    built = []
    for i in range(steps):
        in_bedroom = i >= 9
        step_facts = facts(
            room="room_1" if in_bedroom else "room_0",
            visited=("room_0", "room_1") if in_bedroom else ("room_0",),
            exits=2 if in_bedroom else 1,
            doorway=i == 8,
            visible=(CHAIR,) if i >= 12 else (SOFA,) if i < 6 else (),
            goal_visible=i >= 12,
            goal_distance=max(0.2, 5.0 - 0.25 * i),
        )
        last = i == steps - 1
        built.append(Step(
            index=i, timestamp=0.5 * i, pose=Pose(0.25 * i, 0.0, 0.0),
            rgb=rng.integers(0, 255, (size, size, 3), dtype=np.uint8),
            trajectory=trajectory(40.0 if i == 8 else 0.0), stop=last, facts=step_facts,
        ))
    goal = GoalSpec("category", "chair", ("chair_1",), "a chair")
    return Episode(episode_id, task, "", scene_id, 0, "train", "Find a chair.", goal, Pose(0, 0, 0), built,
                   5.0, "habitat", 0.5)
