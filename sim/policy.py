"""The seam between the closed-loop evaluator and whatever drives the robot: the types a policy sees and answers
with, and an open name -> factory registry, so a learned policy (trainers' checkpoint policy) plugs in without
`sim` importing it."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np


@dataclass
class Observation:
    step: int
    timestamp: float
    rgb: np.ndarray


@dataclass
class Action:
    trajectory: np.ndarray  # (n, 3) waypoints (x, y, theta) in the robot frame, one per step_dt
    stop: bool = False


@dataclass
class EpisodeContext:
    """What a policy is told at the start of an episode. `privileged` is for the expert only."""

    task: str
    instruction: str
    step_dt: float
    goal_image: np.ndarray | None = None
    privileged: dict = field(default_factory=dict)


class Policy(Protocol):
    name: str

    def reset(self, context: EpisodeContext) -> None: ...

    def act(self, observations: Sequence[Observation], instruction: str) -> Action: ...


# factory(rollout_config, seed, **options) -> Policy; the rollout config is sim.rollout.RolloutConfig
PolicyFactory = Callable[..., Policy]
POLICIES: dict[str, PolicyFactory] = {}


def register_policy(name: str, factory: PolicyFactory) -> None:
    """Make `name` available to the evaluator and `navdata eval --policy`; re-registering replaces it."""
    POLICIES[name] = factory


def make_policy(name: str, cfg: Any, seed: int, **options: Any) -> Policy:
    """Build a registered policy; an unknown name is a ValueError listing the known ones."""
    if name not in POLICIES:
        raise ValueError(f"unknown policy {name!r} (choose from {', '.join(sorted(POLICIES))})")
    return POLICIES[name](cfg, seed, **options)
