"""Work units: one scene x task batch of episodes, the granularity of parallelism and of resume."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from navdata.recipe import Recipe
from navdata.seeding import derive_seed
from navdata.shards import SPLITS
from sim.records import TASKS


@dataclass(frozen=True)
class WorkUnit:
    unit_id: str
    split: str
    scene_index: int
    scene_seed: int
    task: str
    task_split: str | None
    count: int  # episodes
    seed: int  # rollout seed

    def as_dict(self) -> dict[str, object]:
        return dict(self.__dict__)


def largest_remainder(total: int, weights: Sequence[float]) -> list[int]:
    """Integers summing to `total`, proportional to `weights`; ties go to the earlier entry."""
    raw = [total * w / sum(weights) for w in weights]
    counts = [math.floor(r) for r in raw]
    order = sorted(range(len(raw)), key=lambda i: (-(raw[i] - counts[i]), i))
    for i in order[: total - sum(counts)]:
        counts[i] += 1
    return counts


def scene_splits(recipe: Recipe) -> list[str]:
    """The split of each scene: consecutive blocks of scenes, sized by the recipe's shares."""
    weights = [getattr(recipe.splits, s) for s in SPLITS]
    counts = largest_remainder(recipe.scenes.count, weights)
    return [split for split, n in zip(SPLITS, counts, strict=True) for _ in range(n)]


def plan_units(recipe: Recipe) -> list[WorkUnit]:
    """Every unit of the build, in canonical order (split, scene, task, batch)."""
    # tasks in the simulator's canonical order, so the plan never depends on the order of keys in the YAML
    total_share = sum(s.share for s in recipe.tasks.values())
    shares = {task: recipe.tasks[task].share / total_share for task in TASKS if task in recipe.tasks}
    per_scene = recipe.episodes_per_scene
    units = []
    for scene_index, split in enumerate(scene_splits(recipe)):
        scene_seed = derive_seed(recipe.scenes.seed, "scene", scene_index)
        for task, share in shares.items():
            # cumulative rounding spreads each task's fractional share evenly over the scenes
            count = math.floor(share * per_scene * (scene_index + 1)) - math.floor(share * per_scene * scene_index)
            batch_size = recipe.work.episodes_per_unit
            for batch, start in enumerate(range(0, count, batch_size)):
                units.append(WorkUnit(
                    unit_id=f"{split}-scene{scene_index:05d}-{task}-b{batch:03d}",
                    split=split,
                    scene_index=scene_index,
                    scene_seed=scene_seed,
                    task=task,
                    task_split=recipe.tasks[task].task_split,
                    count=min(batch_size, count - start),
                    seed=derive_seed(recipe.seed, "rollout", scene_index, task, batch),
                ))
    units.sort(key=lambda u: (SPLITS.index(u.split), u.scene_index, list(shares).index(u.task), u.unit_id))
    if recipe.limit_episodes is not None and recipe.limit_episodes < sum(u.count for u in units):
        counts = largest_remainder(recipe.limit_episodes, [u.count for u in units])
        units = [WorkUnit(**(u.as_dict() | {"count": n})) for u, n in zip(units, counts, strict=True) if n]
    return units
