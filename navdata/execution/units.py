"""Running one work unit: rollouts -> steps -> think selection -> labeling -> unit part files + marker.

A unit writes its part files atomically and its completion marker (carrying the recipe hash) last, so a unit
either finished completely or is redone from scratch on resume.
"""

from __future__ import annotations

import json
import os
import resource
import socket
import time
from collections import Counter
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, TypeVar

import pyarrow as pa
import pyarrow.parquet as pq

from annotators import Annotator, build_annotator
from filters import Annotation, Verdict, build_filter
from navdata.fsutil import atomic_path, write_json_atomic, write_text_atomic
from navdata.plan import WorkUnit, plan_units
from navdata.recipe import Recipe
from navdata.seeding import derive_seed
from navdata.shards import EPISODE_SCHEMA, SPLITS, STEP_SCHEMA, episode_row, step_table
from navdata.stages import Labeling, StepExpansion, ThinkSelection
from sim.config import RolloutConfig
from sim.records import Episode

T = TypeVar("T")
# unit part files live until assembly copies their rows into the shards (zstd): lz4 writes and reads them about 4x
# and 2x faster than zstd, at about the same size (most of a row is its JPEG frame)
UNIT_COMPRESSION = "lz4"


class EpisodeSource(Protocol):
    """Where a build's episodes come from: it plans the work units and yields each unit's episodes. The labelling
    half of the pipeline (think selection, annotation, filters, memory, shards) is the same for every source."""

    def plan(self, recipe: Recipe) -> list[WorkUnit]: ...

    def episodes(self, recipe: Recipe, unit: WorkUnit) -> Iterable[Episode]: ...

    def manifest_sections(self) -> dict[str, Any]:
        """What the manifest records of the source (a `source` section, and any of its own)."""
        ...


def rollout_config(recipe: Recipe) -> RolloutConfig:
    """What the recipe asks of each rollout; depth is never stored, so never rendered."""
    camera, trajectory = recipe.camera, recipe.trajectory
    return RolloutConfig(
        camera=camera.preset, width=camera.width, height=camera.height, depth=False,
        step_spacing=trajectory.step_spacing, turn_step_deg=trajectory.turn_step_deg, horizon=trajectory.horizon,
        visible_fraction=camera.visible_fraction, visibility=camera.visibility.config(),
        explore_share=recipe.explore_share,
    )


def sim_episodes(recipe: Recipe, unit: WorkUnit) -> Iterator[Episode]:
    """Expert rollouts from the MuJoCo simulator."""
    from sim.gl import RASTER_THREADS, configure

    configure(threads=RASTER_THREADS)
    from sim.rollout import rollout_episodes

    yield from rollout_episodes(
        unit.scene_seed,
        unit.task,
        unit.count,
        seed=unit.seed,
        scene=recipe.scenes.to_scene_config(),
        rollout=rollout_config(recipe),
        task_split=unit.task_split,
        split=unit.split,
    )


class SimRollouts:
    """Expert rollouts in the simulator, planned from the recipe's scenes and tasks."""

    def plan(self, recipe: Recipe) -> list[WorkUnit]:
        return plan_units(recipe)

    def episodes(self, recipe: Recipe, unit: WorkUnit) -> Iterator[Episode]:
        return sim_episodes(recipe, unit)

    def manifest_sections(self) -> dict[str, Any]:
        return {"source": {"kind": "sim"}}


class GivenEpisodes:
    """Episodes recorded elsewhere (robot logs, rollouts collected in closed loop), labelled like any build. Units
    are consecutive runs of episodes of one split and task, at most `work.episodes_per_unit` each, in the order given;
    `sections` go into the manifest beside `source` (e.g. an ingestion's bag records)."""

    def __init__(self, episodes: Sequence[Episode], sections: dict[str, Any] | None = None,
                 description: dict[str, Any] | None = None) -> None:
        if not episodes:
            raise ValueError("no episodes given")
        self._episodes = list(episodes)
        self._sections = sections or {}
        self._description = description or {}
        self._by_unit: dict[str, list[Episode]] = {}

    def plan(self, recipe: Recipe) -> list[WorkUnit]:
        units: list[WorkUnit] = []
        self._by_unit = {}
        batch: list[Episode] = []

        def close() -> None:
            first = batch[0]
            index = len(units)
            unit = WorkUnit(unit_id=f"{first.split}-given{index:05d}-{first.task}", split=first.split,
                            scene_index=index, scene_seed=0, task=first.task, task_split=first.task_split or None,
                            count=len(batch), seed=derive_seed(recipe.seed, "given", index))
            units.append(unit)
            self._by_unit[unit.unit_id] = list(batch)
            batch.clear()

        for episode in self._episodes:
            if batch and (len(batch) >= recipe.work.episodes_per_unit or (episode.split, episode.task) !=
                          (batch[0].split, batch[0].task)):
                close()
            batch.append(episode)
        close()
        return sorted(units, key=lambda u: (SPLITS.index(u.split), u.scene_index))

    def episodes(self, recipe: Recipe, unit: WorkUnit) -> Iterator[Episode]:
        yield from self._by_unit[unit.unit_id]

    def manifest_sections(self) -> dict[str, Any]:
        tasks = Counter(e.task for e in self._episodes)
        return {"source": {"kind": "given", "episodes": len(self._episodes), "tasks": dict(sorted(tasks.items())),
                           **self._description}, **self._sections}


SIM_ROLLOUTS = SimRollouts()


@dataclass(frozen=True)
class UnitPaths:
    steps: Path
    episodes: Path
    ledger: Path
    marker: Path

    @classmethod
    def of(cls, work_dir: Path, unit_id: str) -> UnitPaths:
        base = work_dir / "units" / unit_id
        return cls(*(base.with_name(f"{unit_id}.{suffix}") for suffix in
                     ("steps.parquet", "episodes.parquet", "ledger.jsonl", "done.json")))


@dataclass(frozen=True)
class UnitJob:
    recipe: Recipe
    recipe_hash: str
    unit: WorkUnit
    work_dir: Path
    source: EpisodeSource = SIM_ROLLOUTS
    annotator: Annotator | None = None  # a pooled model (execution.annotator_pool); None: the unit builds its own


class _Stopwatch:
    """Inclusive seconds spent producing each stage's items (a stage's time includes the stages before it)."""

    def __init__(self) -> None:
        self.inclusive: dict[str, float] = {}

    def wrap(self, name: str, items: Iterable[T]) -> Iterator[T]:
        self.inclusive[name] = 0.0  # registered now, in pipeline order
        return self._timed(name, iter(items))

    def _timed(self, name: str, iterator: Iterator[T]) -> Iterator[T]:
        while True:
            start = time.perf_counter()
            try:
                item = next(iterator)
            except StopIteration:
                self.inclusive[name] += time.perf_counter() - start
                return
            self.inclusive[name] += time.perf_counter() - start
            yield item

    def exclusive(self) -> dict[str, float]:
        out, previous = {}, 0.0
        for name, seconds in self.inclusive.items():
            out[name] = round(seconds - previous, 6)
            previous = seconds
        return out


def annotator_workspace(work_dir: Path) -> Path:
    """Where the annotator keeps its state (the answer cache): inside the build's output, kept across resumes."""
    return work_dir / "annotator"


def ledger_entry(annotation: Annotation, verdict: Verdict) -> dict[str, Any]:
    request, response = annotation.request, annotation.response
    return {
        "sample_id": request.request_id,
        "episode_id": request.episode_id,
        "step": request.step,
        "filter": verdict.filter,
        "reason": verdict.reason,
        "score": verdict.score,
        "detail": verdict.detail,
        "expert_manoeuvre": request.manoeuvre,
        "response": response.text,
        "annotator_error": response.error,
    }


def worker_facts() -> dict[str, Any]:
    """Which process ran a unit, and its peak resident memory so far (it must not grow with the dataset)."""
    peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    return {"host": socket.gethostname(), "pid": os.getpid(), "peak_rss_mib": round(peak_kib / 1024, 1)}


def run_unit(job: UnitJob) -> dict[str, Any]:
    """Build one unit's part files and marker; returns the marker's content."""
    started, cpu_started = time.perf_counter(), time.process_time()
    recipe, unit = job.recipe, job.unit
    paths = UnitPaths.of(job.work_dir, unit.unit_id)
    drops: list[dict[str, Any]] = []
    steps = StepExpansion()
    think = ThinkSelection(recipe.think, recipe.seed)
    annotator = job.annotator
    if annotator is None:
        annotator = build_annotator(recipe.annotator.name, recipe.annotator.options, annotator_workspace(job.work_dir))
    labeling = Labeling(
        annotator=annotator,
        filters=[build_filter(f.name, f.options) for f in recipe.filters],
        memory_entries=recipe.memory.max_entries,
        window=recipe.work.annotation_batch,
        seed=recipe.seed,
        on_drop=lambda annotation, verdict: drops.append(ledger_entry(annotation, verdict)),
    )
    clock = _Stopwatch()
    stream: Iterable[Any] = clock.wrap("rollout", job.source.episodes(recipe, unit))
    stream = clock.wrap("steps", steps.run(stream))
    stream = clock.wrap("think_selection", think.run(stream))
    stream = clock.wrap("labeling", labeling.run(stream))
    episode_rows: list[tuple[str, int]] = []
    episodes: list[dict[str, Any]] = []
    quality = recipe.shards.jpeg_quality
    with atomic_path(paths.steps) as tmp, pq.ParquetWriter(tmp, STEP_SCHEMA, compression=UNIT_COMPRESSION) as writer:
        write_seconds = 0.0
        for item in stream:
            write_started = time.perf_counter()
            writer.write_table(step_table(item, quality))
            episode_rows.append((item.episode.episode_id, len(item.samples)))
            episodes.append(episode_row(item.episode, quality))
            write_seconds += time.perf_counter() - write_started
    with atomic_path(paths.episodes) as tmp:
        pq.write_table(pa.Table.from_pylist(episodes, schema=EPISODE_SCHEMA), tmp, compression=UNIT_COMPRESSION)
    write_text_atomic(paths.ledger, "".join(json.dumps(d, sort_keys=True) + "\n" for d in drops))
    if len(episode_rows) != unit.count:
        raise RuntimeError(f"unit {unit.unit_id}: the simulator gave {len(episode_rows)} of {unit.count} episodes")
    marker = {
        "unit": unit.as_dict(),
        "recipe_hash": job.recipe_hash,
        "episodes": episode_rows,
        "stages": {
            "episodes": {"total": unit.count, "forwarded": len(episode_rows), "dropped": 0},
            steps.name: steps.counters.as_dict(),
            think.name: think.counters.as_dict(),
            **{block.name: block.counters.as_dict() for block in labeling.blocks()},
        },
        "seconds": clock.exclusive()
        | {"encode_write": round(write_seconds, 6), "unit": round(time.perf_counter() - started, 6),
           "unit_cpu": round(time.process_time() - cpu_started, 6)},  # CPU, not wall: unaffected by a busy machine
        "worker": worker_facts(),
    }
    write_json_atomic(paths.marker, marker)
    return marker


def read_marker(work_dir: Path, unit_id: str, recipe_hash: str) -> dict[str, Any] | None:
    """A unit's marker if the unit finished under this recipe and its part files are all present."""
    paths = UnitPaths.of(work_dir, unit_id)
    try:
        marker = json.loads(paths.marker.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None
    parts_present = all(p.exists() for p in (paths.steps, paths.episodes, paths.ledger))
    return marker if marker.get("recipe_hash") == recipe_hash and parts_present else None
