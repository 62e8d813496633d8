"""Recipes: YAML build descriptions, validated into typed, frozen dataclasses.

Every problem is reported as one line naming the key path, e.g. `tasks.objectnav.share: must be > 0`.
The resolved recipe (all defaults filled in) is what gets hashed, stored in the manifest and compared on resume.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from annotators import annotator_class, annotator_names
from filters import filter_class, filter_names
from sim.config import RolloutConfig, VisibilityConfig
from sim.layout import SceneConfig
from sim.mjcf import CAMERA_PRESETS as SIM_CAMERAS
from sim.records import TASK_SPLITS, TASKS
from sim.tasks import EXPERTS

THINK_TRIGGERS = (
    "episode_start",
    "recovery",
    "goal_first_visible",
    "new_room",
    "revisit",
    "search_choice",
    "doorway",
    "branch",
    "target_occluded",
    "distractor_close",
    "stop",
)
CAMERA_PRESETS = tuple(SIM_CAMERAS)  # the simulator's presets, in its order
# Plan size limits, checked before anything is allocated: the full-scale recipe plans 718 scenes x 135 episodes
MAX_SCENES = 1_000_000
MAX_EPISODES_PER_SCENE = 100_000
MAX_EPISODES = 20_000_000
MAX_UNITS = 2_000_000
MAX_CONFIG_BYTES = 1 << 20  # a recipe or mix spec is a few kilobytes; /dev/zero is not one


class RecipeError(ValueError):
    """A problem in a recipe, as one line naming the key path."""


def _check(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


@dataclass(frozen=True)
class ScenesSpec:
    """How many apartments, and how they are drawn: the bounds and defaults are the simulator's (SceneConfig)."""

    count: int
    seed: int = 0
    min_rooms: int = SceneConfig.min_rooms
    max_rooms: int = SceneConfig.max_rooms
    room_min_size: float = SceneConfig.room_min_size
    room_max_size: float = SceneConfig.room_max_size

    def __post_init__(self) -> None:
        _check(0 < self.count <= MAX_SCENES, f"count: must be in [1, {MAX_SCENES}]")
        self.to_scene_config()

    def to_scene_config(self) -> SceneConfig:
        """The simulator's settings; its own checks are the recipe's (an error names the field)."""
        return SceneConfig(self.min_rooms, self.max_rooms, self.room_min_size, self.room_max_size)


@dataclass(frozen=True)
class TaskSpec:
    share: float  # relative share of episodes
    task_split: str | None = None  # ovon: seen/synonym/unseen, track: stt/dt/at; None draws one per episode

    def __post_init__(self) -> None:
        _check(self.share > 0, "share: must be > 0")


@dataclass(frozen=True)
class VisibilitySpec:
    """How each frame's visible instances and their pixel fractions are measured (sim.visibility)."""

    method: str = VisibilityConfig.method  # occlusion | merged | segmentation | rays
    resolution: int | None = VisibilityConfig.resolution  # samples along the longer side; null: every pixel

    def config(self) -> VisibilityConfig:
        return VisibilityConfig(self.method, self.resolution)


@dataclass(frozen=True)
class CameraSpec:
    preset: str = RolloutConfig.camera
    width: int = RolloutConfig.width
    height: int = RolloutConfig.height
    visible_fraction: float = RolloutConfig.visible_fraction  # share of the frame that makes an object visible
    visibility: VisibilitySpec = field(default_factory=VisibilitySpec)

    def __post_init__(self) -> None:  # the size bounds are the simulator's: see _check_rollout
        _check(self.preset in CAMERA_PRESETS, f"preset: must be one of {', '.join(CAMERA_PRESETS)}")


@dataclass(frozen=True)
class TrajectorySpec:
    """How steps are spaced and labelled; defaults and bounds are the simulator's (RolloutConfig, _check_rollout)."""

    step_spacing: float = RolloutConfig.step_spacing  # metres between steps
    turn_step_deg: float = RolloutConfig.turn_step_deg
    horizon: int = RolloutConfig.horizon  # waypoints per trajectory label


@dataclass(frozen=True)
class ThinkSpec:
    target_ratio: float = 0.16  # share of steps that get <think_on>
    triggers: tuple[str, ...] = THINK_TRIGGERS  # in priority order when the budget is short
    fill_to_target: bool = True  # top up with evenly spaced steps when triggers fall short of the ratio
    distractor_close_m: float = 1.5

    def __post_init__(self) -> None:
        _check(0 <= self.target_ratio <= 1, "target_ratio: must be in [0, 1]")
        for trigger in self.triggers:
            known = ", ".join(THINK_TRIGGERS)
            _check(trigger in THINK_TRIGGERS, f"triggers: unknown trigger {trigger!r} (known: {known})")
        _check(len(set(self.triggers)) == len(self.triggers), "triggers: listed twice")
        _check(self.distractor_close_m > 0, "distractor_close_m: must be > 0")


@dataclass(frozen=True)
class ComponentSpec:
    """A registered annotator or filter chosen by name, with its typed options."""

    name: str
    options: Any


@dataclass(frozen=True)
class MemorySpec:
    max_entries: int = 8  # kept summaries carried forward in an episode's memory

    def __post_init__(self) -> None:
        _check(self.max_entries >= 1, "max_entries: must be >= 1")


@dataclass(frozen=True)
class SplitsSpec:
    """Share of scenes per split; a scene belongs to exactly one split."""

    train: float = 0.8
    val: float = 0.1
    test: float = 0.1

    def __post_init__(self) -> None:
        for name in ("train", "val", "test"):
            _check(getattr(self, name) >= 0, f"{name}: must be >= 0")
        _check(self.train > 0, "train: must be > 0")


@dataclass(frozen=True)
class ShardSpec:
    max_rows: int = 5000  # steps per shard, never splitting an episode
    row_group_rows: int = 256
    jpeg_quality: int = 90

    def __post_init__(self) -> None:
        _check(self.max_rows >= 1, "max_rows: must be >= 1")
        _check(self.row_group_rows >= 1, "row_group_rows: must be >= 1")
        _check(1 <= self.jpeg_quality <= 100, "jpeg_quality: must be in [1, 100]")


@dataclass(frozen=True)
class WorkSpec:
    episodes_per_unit: int = 8  # a work unit is one scene x task batch; the resume granularity
    annotation_batch: int = 8  # episodes labelled in lockstep, one request per episode per annotator call

    def __post_init__(self) -> None:
        _check(self.episodes_per_unit >= 1, "episodes_per_unit: must be >= 1")
        _check(self.annotation_batch >= 1, "annotation_batch: must be >= 1")


@dataclass(frozen=True)
class Recipe:
    """A build: where episodes come from (`scenes`, `episodes_per_scene`, `tasks`: simulator rollouts) and how they
    are labelled (think selection, annotator, filters, memory, shards). A recipe for given episodes (robot logs,
    collected rollouts) has only the labelling half: its source section is absent (None)."""

    name: str
    seed: int
    annotator: ComponentSpec
    filters: tuple[ComponentSpec, ...]
    scenes: ScenesSpec | None = None
    episodes_per_scene: int | None = None
    tasks: dict[str, TaskSpec] | None = None
    camera: CameraSpec = field(default_factory=CameraSpec)
    trajectory: TrajectorySpec = field(default_factory=TrajectorySpec)
    think: ThinkSpec = field(default_factory=ThinkSpec)
    memory: MemorySpec = field(default_factory=MemorySpec)
    splits: SplitsSpec = field(default_factory=SplitsSpec)
    shards: ShardSpec = field(default_factory=ShardSpec)
    work: WorkSpec = field(default_factory=WorkSpec)
    limit_episodes: int | None = None  # cap on the total episodes (the CLI's --limit-episodes)
    # goal tasks: the share of episodes each expert demonstrates (shortest path, or exploring until the goal is seen)
    expert: dict[str, float] = field(default_factory=lambda: {"shortest": 1.0})

    def __post_init__(self) -> None:
        _check(bool(self.name), "name: must not be empty")
        for name, share in self.expert.items():
            _check(name in EXPERTS, f"expert.{name}: unknown expert (known: {', '.join(EXPERTS)})")
            _check(math.isfinite(share) and share >= 0, f"expert.{name}: must be >= 0")
        _check(sum(self.expert.values()) > 0, "expert: the shares must add up to more than 0")
        _check(self.limit_episodes is None or self.limit_episodes >= 1, "limit_episodes: must be >= 1")
        given = [self.scenes is None, self.episodes_per_scene is None, self.tasks is None]
        if all(given):
            return  # the labelling half only: the episodes are given
        for key, absent in zip(("scenes", "episodes_per_scene", "tasks"), given, strict=True):
            _check(not absent, f"{key}: required")
        assert self.scenes is not None and self.episodes_per_scene is not None and self.tasks is not None
        _check(1 <= self.episodes_per_scene <= MAX_EPISODES_PER_SCENE,
               f"episodes_per_scene: must be in [1, {MAX_EPISODES_PER_SCENE}]")
        _check(bool(self.tasks), "tasks: name at least one task")
        episodes = self.scenes.count * self.episodes_per_scene
        _check(episodes <= MAX_EPISODES, f"episodes_per_scene: scenes.count x episodes_per_scene = {episodes} "
               f"episodes, over the limit of {MAX_EPISODES}")
        units = self.scenes.count * len(self.tasks) * math.ceil(self.episodes_per_scene / self.work.episodes_per_unit)
        _check(units <= MAX_UNITS, f"work.episodes_per_unit: the plan would have {units} work units, over the limit "
               f"of {MAX_UNITS}; raise episodes_per_unit")

    @property
    def simulated(self) -> bool:
        """Whether the recipe plans simulator rollouts (else it labels given episodes)."""
        return self.scenes is not None

    @property
    def explore_share(self) -> float:
        """The share of goal-task episodes the exploring expert demonstrates."""
        return self.expert.get("explore", 0.0) / sum(self.expert.values())


# ---------------------------------------------------------------------------------------------------------------
# Conversion from plain YAML data to the dataclasses, with key paths in every error.


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _type_name(hint: Any) -> str:
    return getattr(hint, "__name__", str(hint))


def _convert(value: Any, hint: Any, path: str) -> Any:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _convert(value, inner, path)
    if dataclasses.is_dataclass(hint):
        return _to_dataclass(value, hint, path)
    if origin is tuple:
        if not isinstance(value, list):
            raise RecipeError(f"{path}: must be a list")
        return tuple(_convert(item, args[0], f"{path}[{i}]") for i, item in enumerate(value))
    if origin is dict:
        if not isinstance(value, dict):
            raise RecipeError(f"{path}: must be a mapping")
        return {str(k): _convert(v, args[1], _join(path, str(k))) for k, v in value.items()}
    if hint is bool:
        if not isinstance(value, bool):
            raise RecipeError(f"{path}: must be true or false")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise RecipeError(f"{path}: must be an integer")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise RecipeError(f"{path}: must be a number")
        if not math.isfinite(value):
            raise RecipeError(f"{path}: must be a finite number")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise RecipeError(f"{path}: must be a string")
        return value
    raise TypeError(f"{path}: unsupported recipe type {_type_name(hint)}")


def _to_dataclass(value: Any, cls: type, path: str, resolved: dict[str, Any] | None = None) -> Any:
    """Build `cls` from a mapping; `resolved` holds fields the caller has already converted."""
    resolved = resolved or {}
    if value is None:
        value = {}
    if not isinstance(value, dict):
        raise RecipeError(f"{path or 'recipe'}: must be a mapping")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in value:
        if key not in fields:
            raise RecipeError(f"{_join(path, str(key))}: unknown key (known: {', '.join(fields)})")
    kwargs = dict(resolved)
    for name, f in fields.items():
        if name in resolved:
            continue
        if name in value:
            kwargs[name] = _convert(value[name], hints[name], _join(path, name))
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise RecipeError(f"{_join(path, name)}: required")
    try:
        return cls(**kwargs)
    except ValueError as error:
        raise RecipeError(f"{_join(path, str(error))}") from None


def _component(value: Any, path: str, kind: str, names: tuple[str, ...], options_of: Any) -> ComponentSpec:
    if isinstance(value, str):
        value = {"name": value}
    if not isinstance(value, dict):
        raise RecipeError(f"{path}: must be a name or a mapping with name and options")
    for key in value:
        if key not in ("name", "options"):
            raise RecipeError(f"{_join(path, str(key))}: unknown key (known: name, options)")
    name = value.get("name")
    if not isinstance(name, str):
        raise RecipeError(f"{_join(path, 'name')}: required, a string")
    if name not in names:
        raise RecipeError(f"{_join(path, 'name')}: unknown {kind} {name!r} (known: {', '.join(names)})")
    return ComponentSpec(name, _to_dataclass(value.get("options"), options_of(name), _join(path, "options")))


def parse_recipe(data: Any, *, simulated: bool = True) -> Recipe:
    """Validate plain data (as loaded from YAML or a manifest) into a Recipe; raises RecipeError. `simulated`: the
    recipe must plan simulator rollouts (`scenes`, `episodes_per_scene`, `tasks`); else it must not (the labelling
    half of a build from given episodes)."""
    if not isinstance(data, dict):
        raise RecipeError("recipe: must be a mapping")
    data = {k: v for k, v in data.items() if simulated or k not in _SOURCE_KEYS or v is not None}
    if not simulated:
        for key in _SOURCE_KEYS:
            if key in data:
                raise RecipeError(f"{key}: not for a recipe that labels given episodes")
    elif not any(key in data for key in _SOURCE_KEYS):
        raise RecipeError("scenes: required")
    annotator = _component(data.pop("annotator", "privileged"), "annotator", "annotator", annotator_names(),
                           lambda n: annotator_class(n).Options)
    raw_filters = data.pop("filters", [])
    if not isinstance(raw_filters, list):
        raise RecipeError("filters: must be a list")
    chosen = tuple(
        _component(item, f"filters[{i}]", "filter", filter_names(), lambda n: filter_class(n).Options)
        for i, item in enumerate(raw_filters)
    )
    duplicated = [c.name for i, c in enumerate(chosen) if c.name in {d.name for d in chosen[:i]}]
    if duplicated:
        raise RecipeError(f"filters: {duplicated[0]!r} listed twice")
    raw_tasks = data.get("tasks")
    if isinstance(raw_tasks, dict):
        for task in raw_tasks:
            if task not in TASKS:
                raise RecipeError(f"tasks.{task}: unknown task (known: {', '.join(TASKS)})")
    recipe = _to_dataclass(data, Recipe, "", {"annotator": annotator, "filters": chosen})
    for task, spec in (recipe.tasks or {}).items():
        if spec.task_split is not None and spec.task_split not in TASK_SPLITS[task]:
            raise RecipeError(f"tasks.{task}.task_split: must be one of {', '.join(TASK_SPLITS[task])} or null")
    _check_rollout(recipe)
    return recipe


_SOURCE_KEYS = ("scenes", "episodes_per_scene", "tasks")
_ROLLOUT_SECTIONS = {"width": "camera", "height": "camera", "visible_fraction": "camera",
                     "step_spacing": "trajectory", "turn_step_deg": "trajectory", "horizon": "trajectory"}


def _check_rollout(recipe: Recipe) -> None:
    """The simulator's rollout settings judge the camera and trajectory sections (one set of bounds, the
    simulator's), so a bad value fails here, naming its key, and never inside a unit."""
    camera, trajectory = recipe.camera, recipe.trajectory
    try:
        RolloutConfig(camera=camera.preset, width=camera.width, height=camera.height,
                      visible_fraction=camera.visible_fraction, step_spacing=trajectory.step_spacing,
                      turn_step_deg=trajectory.turn_step_deg, horizon=trajectory.horizon)
    except ValueError as error:
        message = str(error)  # RolloutConfig names the field first: `horizon: must be within 1..64, got 100`
        section = _ROLLOUT_SECTIONS.get(message.split(":")[0], "trajectory")
        raise RecipeError(f"{section}.{message}") from None
    try:
        camera.visibility.config()
    except ValueError as error:
        raise RecipeError(f"camera.visibility.{error}") from None


def parse_config(data: Any, cls: type, path: str = "") -> Any:
    """Validate plain data into the config dataclass `cls` (recipe, mix spec, component options), with the same
    one-line key-path errors as recipes (RecipeError)."""
    return _to_dataclass(data, cls, path)


def load_recipe(path: str | Path) -> Recipe:
    return parse_recipe(load_yaml(path))


def set_dotted(into: dict[str, Any], dotted: str, value: Any) -> None:
    """Put one `--set KEY=VALUE` into a config mapping in place, creating the sections its dotted key names."""
    *sections, last = dotted.split(".")
    for part in sections:
        into = into.setdefault(part, {})
        if not isinstance(into, dict):
            raise RecipeError(f"--set {dotted}: {part} is given both as a value and as a section")
    into[last] = value


def load_yaml(path: str | Path) -> Any:
    """A YAML config file's data; an unreadable file or bad YAML is a one-line RecipeError."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            raw = f.read(MAX_CONFIG_BYTES + 1)  # bounded: a device or a huge file is refused, not read
    except FileNotFoundError:
        raise RecipeError(f"{path}: file not found") from None
    except OSError as error:
        raise RecipeError(f"{path}: cannot read ({error.strerror})") from None
    if len(raw) > MAX_CONFIG_BYTES:
        raise RecipeError(f"{path}: larger than {MAX_CONFIG_BYTES} bytes; not a recipe")
    try:
        text = raw.decode()
    except UnicodeDecodeError:
        raise RecipeError(f"{path}: not UTF-8 text") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark else ""
        raise RecipeError(f"{path}: invalid YAML{where}") from None
    return data


def recipe_to_dict(recipe: Recipe) -> dict[str, Any]:
    """Plain JSON-able data; `parse_recipe(recipe_to_dict(r)) == r`."""

    def plain(value: Any) -> Any:
        if dataclasses.is_dataclass(value):
            return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        if isinstance(value, tuple | list):
            return [plain(v) for v in value]
        return value

    return plain(recipe)


def canonical_json(data: Any) -> str:
    return json.dumps(data, sort_keys=True, separators=(",", ":"))


def recipe_hash(recipe: Recipe) -> str:
    return hashlib.sha256(canonical_json(recipe_to_dict(recipe)).encode()).hexdigest()
