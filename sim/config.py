"""The settings of rollouts and of visibility measurement: plain validated dataclasses, with no MuJoCo behind them,
so a recipe (or a robot-log ingestion) checks its values against the simulator's own bounds without loading it."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from sim.metrics import MAX_VIEW_FRACTION
from sim.mjcf import CAMERA_PRESETS
from sim.tasks import VISIBLE_FRACTION

VISIBILITY_METHODS = ("occlusion", "merged", "segmentation", "rays")


@dataclass(frozen=True)
class VisibilityConfig:
    """How visibility facts are measured. Bad values raise ValueError naming the field."""

    method: str = "occlusion"
    resolution: int | None = None  # samples along the frame's longer side; None: the frame's own pixels

    def __post_init__(self) -> None:
        if self.method not in VISIBILITY_METHODS:
            raise ValueError(f"method: unknown {self.method!r} (choose from {', '.join(VISIBILITY_METHODS)})")
        if self.method == "occlusion" and self.resolution is not None:
            raise ValueError(f"resolution: the occlusion method counts the frame's own pixels, so it takes null, "
                             f"got {self.resolution}")
        if self.resolution is not None and not 8 <= self.resolution <= 2048:
            raise ValueError(f"resolution: must be within 8..2048 or null, got {self.resolution}")

    def grid(self, width: int, height: int) -> tuple[int, int]:
        """(columns, rows) of the label image: the frame's aspect kept, never finer than the frame."""
        if self.resolution is None or self.resolution >= max(width, height):
            return width, height
        scale = self.resolution / max(width, height)
        return max(1, round(width * scale)), max(1, round(height * scale))


@dataclass(frozen=True)
class RolloutConfig:
    """How experts move and what each step records. Bad values raise ValueError naming the field."""

    camera: str = "habitat"
    width: int = 224
    height: int = 224
    depth: bool = False
    step_spacing: float = 0.25  # metres travelled per step (goal tasks)
    turn_step_deg: float = 30.0  # largest turn per step
    horizon: int = 8  # waypoints in each trajectory label
    step_dt: float = 0.5  # seconds per step
    max_steps: int = 500
    max_track_steps: int = 300
    track_speed: float = 1.2  # the tracking expert's top speed, m/s
    visible_fraction: float = VISIBLE_FRACTION  # share of the frame that counts as visible (objects, goal, target)
    visibility: VisibilityConfig = field(default_factory=VisibilityConfig)  # how those shares are measured
    explore_share: float = 0.0  # goal tasks: the share of episodes the exploring expert demonstrates

    def __post_init__(self) -> None:
        if self.camera not in CAMERA_PRESETS:
            raise ValueError(f"camera: unknown preset {self.camera!r} (choose from {', '.join(CAMERA_PRESETS)})")
        for name in ("width", "height"):
            if not 16 <= getattr(self, name) <= 2048:
                raise ValueError(f"{name}: must be within 16..2048, got {getattr(self, name)}")
        if not 0.05 <= self.step_spacing <= 2.0:
            raise ValueError(f"step_spacing: must be within 0.05..2.0 m, got {self.step_spacing}")
        if not 1.0 <= self.turn_step_deg <= 180.0:
            raise ValueError(f"turn_step_deg: must be within 1..180, got {self.turn_step_deg}")
        if not 1 <= self.horizon <= 64:
            raise ValueError(f"horizon: must be within 1..64, got {self.horizon}")
        for name in ("step_dt", "track_speed"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: must be a positive number, got {value}")
        if not 0.0 <= self.explore_share <= 1.0:
            raise ValueError(f"explore_share: must be within 0..1, got {self.explore_share}")
        if not 0.0 < self.visible_fraction < MAX_VIEW_FRACTION:
            raise ValueError(f"visible_fraction: must be within (0, {MAX_VIEW_FRACTION}), got {self.visible_fraction}")
        for name in ("max_steps", "max_track_steps"):
            if getattr(self, name) < 2:
                raise ValueError(f"{name}: must be >= 2, got {getattr(self, name)}")

    @property
    def turn_step(self) -> float:
        return math.radians(self.turn_step_deg)
