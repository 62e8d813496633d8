"""The seam between the closed-loop evaluator and whatever drives the robot: the types a policy sees and answers
with, and an open name -> factory registry, so a learned policy (trainers' checkpoint policy) plugs in without
`sim` importing it."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from sim.builtin import BUILTIN_POLICIES
from sim.registry import Registry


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


# factory(rollout_config, seed, **options) -> Policy; the rollout config is sim.config.RolloutConfig
PolicyFactory = Callable[..., Policy]
POLICIES: Registry[PolicyFactory] = Registry("policy", BUILTIN_POLICIES)


def register_policy(name: str, factory: PolicyFactory) -> None:
    """Make `name` available to the evaluator and `navdata eval --policy`."""
    POLICIES.add(name, factory)


def make_policy(name: str, cfg: Any, seed: int, **options: Any) -> Policy:
    """Build a registered policy; an unknown name is a ValueError listing the known ones."""
    try:
        factory = POLICIES.get(name)
    except KeyError as error:
        raise ValueError(error.args[0]) from None
    return factory(cfg, seed, **options)
