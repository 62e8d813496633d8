"""Parquet in the Hugging Face layout: step rows, episode rows (goal image stored once), the dataset card.

Features are declared both in each file's Arrow schema metadata and in the card, so `datasets` decodes images
(structs of JPEG bytes) with no custom code.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import yaml
from datasets import Features, Image, List, Value

from navdata.fsutil import atomic_path
from navdata.records import EpisodeSamples
from sim.records import Episode, Pose, Step

SPLITS = ("train", "val", "test")
DATA_DIR, EPISODES_DIR = "data", "episodes"

_POSE = {"x": Value("float32"), "y": Value("float32"), "yaw": Value("float32")}
STEP_FEATURES = Features({
    "sample_id": Value("string"),
    "episode_id": Value("string"),
    "step": Value("int32"),
    "task": Value("string"),
    "task_split": Value("string"),
    "split": Value("string"),
    "scene_id": Value("string"),
    "instruction": Value("string"),
    "image": Image(),
    "timestamp": Value("float64"),
    "pose": _POSE,
    "trajectory": List(List(Value("float32"), length=3)),
    "stop": Value("bool"),
    "expert_manoeuvre": Value("string"),
    "visible": List(Value("string")),  # categories in view, largest first: grounding audits recompute from it
    "think": Value("bool"),
    "think_triggers": List(Value("string")),
    "cot": Value("string"),
    "summary": Value("string"),
    "memory": Value("string"),
    "target_text": Value("string"),
    "annotator": Value("string"),
    "cot_dropped_reason": Value("string"),
    "actor": Value("string"),  # who drove the step: "expert", or "policy" in episodes collected in closed loop
    # post-training's RL record, on steps a sampling learner drove in closed loop (null elsewhere): the trajectory
    # it drove, its behaviour log-probability, the step's reward and discounted return, the memory and target text
    # it acted on
    "rl_action": List(List(Value("float32"), length=3)),
    "rl_log_prob": Value("float32"),
    "rl_reward": Value("float32"),
    "rl_return": Value("float32"),
    "rl_memory": Value("string"),
    "rl_target_text": Value("string"),
})
EPISODE_FEATURES = Features({
    "episode_id": Value("string"),
    "task": Value("string"),
    "task_split": Value("string"),
    "split": Value("string"),
    "scene_id": Value("string"),
    "scene_seed": Value("int64"),
    "instruction": Value("string"),
    "goal_kind": Value("string"),
    "goal_category": Value("string"),
    "goal_description": Value("string"),
    "goal_image": Image(),
    "num_steps": Value("int32"),
    "geodesic_start": Value("float32"),
    "path_length": Value("float32"),
    "camera": Value("string"),
    "step_dt": Value("float32"),
    "start_pose": _POSE,
    "info": Value("string"),  # JSON
})
STEP_SCHEMA, EPISODE_SCHEMA = STEP_FEATURES.arrow_schema, EPISODE_FEATURES.arrow_schema


def encode_jpeg(rgb: np.ndarray, quality: int) -> bytes:
    """JPEG bytes of an RGB frame (cv2 encodes BGR: its channel swap costs about 30x less than numpy's copy)."""
    ok, buffer = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buffer.tobytes()


def _pose(pose: Pose) -> dict[str, float]:
    return {"x": pose.x, "y": pose.y, "yaw": pose.yaw}


def visible_categories(step: Step) -> list[str]:
    """The categories in view at a step, by decreasing pixel share, each once."""
    ranked = sorted(step.facts.visible, key=lambda v: (-v.pixel_fraction, v.instance_id))
    return list(dict.fromkeys(v.category for v in ranked))


def rl_columns(step: Step) -> dict[str, Any]:
    """The step's RL record as columns (nulls where no sampling learner drove)."""
    r = step.learner
    if r is None:
        return dict.fromkeys(("rl_action", "rl_log_prob", "rl_reward", "rl_return", "rl_memory", "rl_target_text"))
    return {"rl_action": np.asarray(r.trajectory, np.float32).tolist(), "rl_log_prob": r.log_prob,
            "rl_reward": r.reward, "rl_return": r.ret, "rl_memory": r.memory, "rl_target_text": r.target_text}


def step_table(item: EpisodeSamples, jpeg_quality: int) -> pa.Table:
    episode = item.episode
    rows = [
        {
            "sample_id": s.sample_id,
            "episode_id": episode.episode_id,
            "step": s.step.index,
            "task": episode.task,
            "task_split": episode.task_split,
            "split": episode.split,
            "scene_id": episode.scene_id,
            "instruction": episode.instruction,
            "image": {"bytes": encode_jpeg(s.step.rgb, jpeg_quality), "path": None},
            "timestamp": s.step.timestamp,
            "pose": _pose(s.step.pose),
            "trajectory": np.asarray(s.step.trajectory, dtype=np.float32).tolist(),
            "stop": s.step.stop,
            "expert_manoeuvre": s.manoeuvre,
            "visible": visible_categories(s.step),
            "think": s.think,
            "think_triggers": list(s.triggers),
            "cot": s.cot,
            "summary": s.summary,
            "memory": s.memory,
            "target_text": s.target_text,
            "annotator": s.annotator,
            "cot_dropped_reason": s.cot_dropped_reason,
            "actor": s.step.actor,
            **rl_columns(s.step),
        }
        for s in item.samples
    ]
    return pa.Table.from_pylist(rows, schema=STEP_SCHEMA)


def episode_row(e: Episode, jpeg_quality: int) -> dict[str, Any]:
    """An episode's row: its metadata and, for imagenav, the goal photo (stored once, not per step)."""
    image = e.goal.goal_image
    return {
            "episode_id": e.episode_id,
            "task": e.task,
            "task_split": e.task_split,
            "split": e.split,
            "scene_id": e.scene_id,
            "scene_seed": e.scene_seed,
            "instruction": e.instruction,
            "goal_kind": e.goal.kind,
            "goal_category": e.goal.category,
            "goal_description": e.goal.description,
            "goal_image": None if image is None else {"bytes": encode_jpeg(image, jpeg_quality), "path": None},
            "num_steps": len(e.steps),
            "geodesic_start": e.geodesic_start,
            "path_length": e.path_length,
            "camera": e.camera,
            "step_dt": e.step_dt,
            "start_pose": _pose(e.start),
            "info": json.dumps(e.info, sort_keys=True, default=str),
    }


def write_table(table: pa.Table, path: Path, row_group_rows: int) -> None:
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, row_group_size=row_group_rows, compression="zstd")


def shard_name(split: str, index: int, count: int) -> str:
    return f"{split}-{index:05d}-of-{count:05d}.parquet"


@dataclass(frozen=True)
class EpisodeSlice:
    """Where an episode's rows sit in a unit's step file."""

    unit_file: Path
    start: int
    rows: int


def assign_shards(episodes: Sequence[EpisodeSlice], max_rows: int) -> list[list[EpisodeSlice]]:
    """Group consecutive episodes into shards of at most `max_rows` rows (more only for one long episode)."""
    shards: list[list[EpisodeSlice]] = []
    rows = 0
    for episode in episodes:
        if not shards or rows + episode.rows > max_rows:
            shards.append([])
            rows = 0
        shards[-1].append(episode)
        rows += episode.rows
    return shards


def write_step_shards(
    split: str, episodes: Sequence[EpisodeSlice], out: Path, max_rows: int, row_group_rows: int
) -> list[Path]:
    """Copy the episodes' rows, in order, into the split's shards; one unit file is read at a time."""
    groups = assign_shards(episodes, max_rows)
    paths = []
    cache: tuple[Path, pa.Table] | None = None
    for index, group in enumerate(groups):
        pieces = []
        for piece in group:
            if cache is None or cache[0] != piece.unit_file:
                cache = (piece.unit_file, pq.read_table(piece.unit_file, schema=STEP_SCHEMA))
            pieces.append(cache[1].slice(piece.start, piece.rows))
        path = out / DATA_DIR / shard_name(split, index, len(groups))
        write_table(pa.concat_tables(pieces), path, row_group_rows)
        paths.append(path)
    return paths


def write_episode_file(split: str, unit_files: Iterable[Path], out: Path, row_group_rows: int) -> Path:
    """The split's episode rows, streamed unit file by unit file: at most one row group is held in memory, and the
    row groups are the ones a single `write_table` of all rows would give."""
    path = out / EPISODES_DIR / shard_name(split, 0, 1)
    with atomic_path(path) as tmp, pq.ParquetWriter(tmp, EPISODE_SCHEMA, compression="zstd") as writer:
        held = pa.Table.from_pylist([], schema=EPISODE_SCHEMA)
        for unit_file in unit_files:
            held = pa.concat_tables([held, pq.read_table(unit_file, schema=EPISODE_SCHEMA)])
            while held.num_rows >= row_group_rows:
                writer.write_table(held.slice(0, row_group_rows), row_group_size=row_group_rows)
                held = held.slice(row_group_rows)
        if held.num_rows:
            writer.write_table(held, row_group_size=row_group_rows)
    return path


def dataset_card(name: str, splits: Sequence[str], summary_lines: Sequence[str]) -> str:
    front = {
        "configs": [
            {
                "config_name": "default",
                "default": True,
                "data_files": [{"split": s, "path": f"{DATA_DIR}/{s}-*"} for s in splits],
            },
            {
                "config_name": "episodes",
                "data_files": [{"split": s, "path": f"{EPISODES_DIR}/{s}-*"} for s in splits],
            },
        ],
        "dataset_info": [
            {"config_name": "default", "features": STEP_FEATURES._to_yaml_list()},
            {"config_name": "episodes", "features": EPISODE_FEATURES._to_yaml_list()},
        ],
    }
    body = "\n".join(
        [
            f"# {name}",
            "",
            "Navigation steps with adaptive chain-of-thought labels (`<think_on>` steps carry `<think>` and",
            "`<summary>`; the others are `<think_off>`), built by `navdata build` from expert rollouts in",
            "procedural MuJoCo apartments. `manifest.json` holds the recipe, counts, hashes and provenance;",
            "`ledger/` lists every annotation a filter dropped and why.",
            "",
            "Configs: `default` (one row per step, in step order, episodes never split across shards) and",
            "`episodes` (one row per episode, with the image-goal photo stored once).",
            "",
            *summary_lines,
        ]
    )
    return "---\n" + yaml.safe_dump(front, sort_keys=False) + "---\n\n" + body + "\n"
