"""`navdata ingest-rosbag`: real robot logs (ROS1 and ROS2 bags, read with `rosbags`) into the same step shards a
build writes.

Each bag is one episode. Camera frames (sensor_msgs Image rgb8/bgr8/mono8, or CompressedImage) get the robot's pose
interpolated from nav_msgs Odometry at their header stamps; a frame becomes a step when the robot has moved
`step_spacing` metres or turned `turn_step_deg` since the last step (the first and the last frame always do), the
way the simulator's experts space their steps. Trajectory labels are the next `horizon` step poses of the path
actually driven, in the robot frame (`sim.geometry.trajectory_labels`); the last step is the stop.

The episodes then go through the build itself (`navdata.build.build` with these episodes as its source): the same
think selection, annotation, filters, memory, shards, card and manifest. Real logs have no simulator facts, so
think selection fires only what motion gives (start, stop, turn decisions as `branch`) and fills to the target
ratio with evenly spaced steps; the privileged annotator and the filters that judge against simulator facts
(grounding, goal_consistency) are refused. Output is built in a temporary folder inside --out and moved into place
with the manifest last, so a failed ingestion never leaves a dataset that looks complete.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import struct
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.typesys import Stores, get_typestore

from navdata.execution.units import GivenEpisodes
from navdata.fsutil import (
    OutputRefused,
    OwnedOutput,
    claim_path,
    claim_replaceable,
    remove_written,
    sha256_file,
)
from navdata.manifest import MANIFEST
from navdata.recipe import Recipe, RecipeError, ThinkSpec, TrajectorySpec, parse_recipe
from navdata.think import NO_SIM_FACTS
from sim.geometry import trajectory_labels, wrap
from sim.records import Episode, GoalSpec, Pose, Step, StepFacts

IMAGE, COMPRESSED, ODOMETRY = "sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage", "nav_msgs/msg/Odometry"
RAW_ENCODINGS = ("rgb8", "bgr8", "mono8")
INGEST_TASKS = ("objectnav", "imagenav", "track")
SIM_FACT_ANNOTATORS = ("privileged",)
SIM_FACT_FILTERS = ("grounding", "goal_consistency")
DEFAULT_FILTERS: tuple[Any, ...] = (
    "format",
    {"name": "think_length", "options": {"min_chars": 60, "max_chars": 1500}},
    {"name": "summary_length", "options": {"min_chars": 20, "max_chars": 400}},
    "expert_agreement",
)
_TMP_PREFIX = ".ingest-tmp-"
_OUTPUTS = ("data", "episodes", "ledger", "README.md", MANIFEST)


class IngestError(Exception):
    """A bag or option that cannot be ingested (one line for the user)."""


@dataclass(frozen=True)
class IngestOptions:
    image_topic: str
    odom_topic: str
    instruction: str
    task: str = "objectnav"
    goal: str | None = None  # what to reach or follow, in words; defaults to the instruction
    goal_image: Path | None = None  # imagenav: the goal photo
    annotator: str = "openai"
    annotator_options: dict[str, Any] = field(default_factory=dict)
    filters: tuple[Any, ...] = DEFAULT_FILTERS
    name: str = "rosbag-ingest"
    seed: int = 0
    step_spacing: float = TrajectorySpec.step_spacing
    turn_step_deg: float = TrajectorySpec.turn_step_deg
    horizon: int = TrajectorySpec.horizon
    target_ratio: float = ThinkSpec.target_ratio
    max_side: int = 640  # frames larger than this are shrunk (longest side)
    max_pose_gap_s: float = 0.5  # a frame farther than this from any odometry message gets no pose
    jpeg_quality: int = 90


@dataclass
class BagLog:
    """What one bag gives: step frames with their stamps and interpolated poses, and counts for the manifest."""

    path: Path
    ros: int
    frames: list[np.ndarray]
    stamps: list[float]  # seconds, header stamps
    poses: list[Pose]
    counts: Counter[str]
    image_type: str


def _stamp(message: Any, log_time_ns: int) -> float:
    stamp = message.header.stamp
    seconds = stamp.sec + stamp.nanosec * 1e-9
    return seconds if seconds > 0 else log_time_ns * 1e-9


def _yaw(q: Any) -> float:
    return math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))


def decode_image(message: Any, msgtype: str, topic: str) -> np.ndarray | None:
    """RGB uint8 from a sensor_msgs Image or CompressedImage; None for a compressed frame that does not decode.
    An unsupported raw encoding is an IngestError (every frame of the topic would fail)."""
    if msgtype == COMPRESSED:
        bgr = cv2.imdecode(np.asarray(message.data, np.uint8), cv2.IMREAD_COLOR)
        return None if bgr is None else bgr[..., ::-1]
    encoding = message.encoding.lower()
    if encoding not in RAW_ENCODINGS:
        raise IngestError(f"{topic}: image encoding {message.encoding!r} not supported "
                          f"(supported: {', '.join(RAW_ENCODINGS)}, or sensor_msgs/CompressedImage)")
    channels = 1 if encoding == "mono8" else 3
    height, width, step = message.height, message.width, message.step
    data = np.asarray(message.data, np.uint8)
    if step < width * channels or data.size < height * step:
        return None
    pixels = data[: height * step].reshape(height, step)[:, : width * channels].reshape(height, width, channels)
    if encoding == "mono8":
        return np.repeat(pixels, 3, axis=2)
    return pixels[..., ::-1] if encoding == "bgr8" else pixels


def _shrink(rgb: np.ndarray, max_side: int) -> np.ndarray:
    scale = max_side / max(rgb.shape[:2])
    if scale >= 1:
        return np.ascontiguousarray(rgb)
    size = (max(1, round(rgb.shape[1] * scale)), max(1, round(rgb.shape[0] * scale)))
    return cv2.resize(np.ascontiguousarray(rgb), size, interpolation=cv2.INTER_AREA)


class _Odometry:
    """Poses interpolated at any stamp inside the odometry's time span (yaw unwrapped first)."""

    def __init__(self, stamps: list[float], poses: list[tuple[float, float, float]]) -> None:
        order = np.argsort(stamps, kind="stable")
        self.t = np.asarray(stamps)[order]
        xyz = np.asarray(poses)[order]
        self.x, self.y, self.yaw = xyz[:, 0], xyz[:, 1], np.unwrap(xyz[:, 2])

    def gap(self, t: float) -> float:
        """Seconds from `t` to the nearest odometry message; inf outside the odometry's span."""
        if t < self.t[0] or t > self.t[-1]:
            return math.inf
        i = int(np.searchsorted(self.t, t))
        return min(abs(self.t[min(i, len(self.t) - 1)] - t), abs(t - self.t[max(i - 1, 0)]))

    def at(self, t: float) -> Pose:
        yaw = float(np.interp(t, self.t, self.yaw))
        return Pose(float(np.interp(t, self.t, self.x)), float(np.interp(t, self.t, self.y)), wrap(yaw))


def _store_of(path: Path) -> tuple[int, Any]:
    ros1 = path.is_file() and path.suffix == ".bag"
    return (1, get_typestore(Stores.ROS1_NOETIC)) if ros1 else (2, get_typestore(Stores.ROS2_HUMBLE))


def _connection(reader: AnyReader, topic: str, msgtypes: Sequence[str], path: Path, what: str) -> Any:
    found = [c for c in reader.connections if c.topic == topic]
    if not found:
        topics = ", ".join(sorted({c.topic for c in reader.connections})) or "none"
        raise IngestError(f"{path}: no {what} topic {topic!r} in the bag (topics: {topics})")
    if found[0].msgtype not in msgtypes:
        raise IngestError(f"{path}: topic {topic!r} carries {found[0].msgtype}, expected {' or '.join(msgtypes)}")
    return found[0]


def _moved_enough(last: Pose, pose: Pose, spacing: float, turn: float) -> bool:
    turned = abs(wrap(pose.yaw - last.yaw))
    return math.hypot(pose.x - last.x, pose.y - last.y) >= spacing or turned >= turn


def read_bag(path: Path, options: IngestOptions) -> BagLog:
    """One pass over the odometry, one over the camera; only the frames that become steps are decoded."""
    ros, store = _store_of(path)
    counts: Counter[str] = Counter()
    try:
        with AnyReader([path], default_typestore=store) as reader:
            image_conn = _connection(reader, options.image_topic, (IMAGE, COMPRESSED), path, "image")
            odom_conn = _connection(reader, options.odom_topic, (ODOMETRY,), path, "odometry")
            odom_stamps, odom_poses = [], []
            for connection, log_ns, raw in reader.messages(connections=[odom_conn]):
                message = reader.deserialize(raw, connection.msgtype)
                position = message.pose.pose.position
                odom_stamps.append(_stamp(message, log_ns))
                odom_poses.append((position.x, position.y, _yaw(message.pose.pose.orientation)))
            if not odom_stamps:
                raise IngestError(f"{path}: no odometry messages on {options.odom_topic!r}")
            odometry = _Odometry(odom_stamps, odom_poses)
            counts["odometry_messages"] = len(odom_stamps)
            frames, stamps, poses = [], [], []
            pending: tuple[float, Pose, Any] | None = None  # the latest usable frame not taken, for the stop step
            turn = math.radians(options.turn_step_deg)
            for connection, log_ns, raw in reader.messages(connections=[image_conn]):
                counts["frames_total"] += 1
                message = reader.deserialize(raw, connection.msgtype)
                t = _stamp(message, log_ns)
                if odometry.gap(t) > options.max_pose_gap_s:
                    counts["frames_dropped_no_pose"] += 1
                    continue
                pose = odometry.at(t)
                if poses and not _moved_enough(poses[-1], pose, options.step_spacing, turn):
                    pending = (t, pose, message)
                    counts["frames_skipped_no_motion"] += 1
                    continue
                rgb = decode_image(message, connection.msgtype, options.image_topic)
                if rgb is None:
                    counts["frames_dropped_undecodable"] += 1
                    continue
                frames.append(_shrink(rgb, options.max_side))
                stamps.append(t)
                poses.append(pose)
                pending = None
            if pending is not None and frames:
                rgb = decode_image(pending[2], image_conn.msgtype, options.image_topic)
                if rgb is not None:
                    counts["frames_skipped_no_motion"] -= 1
                    frames.append(_shrink(rgb, options.max_side))
                    stamps.append(pending[0])
                    poses.append(pending[1])
    except AnyReaderError as error:
        raise IngestError(f"{path}: cannot read the bag (corrupt or truncated?): {error}") from None
    except (struct.error, IndexError, UnicodeDecodeError, AssertionError) as error:
        raise IngestError(f"{path}: corrupt message in the bag ({type(error).__name__}: {error})") from None
    if counts["frames_total"] == 0:
        raise IngestError(f"{path}: no messages on the image topic {options.image_topic!r}")
    if len(frames) < 2:
        raise IngestError(f"{path}: fewer than 2 frames have odometry poses and decode (of "
                          f"{counts['frames_total']} frames); check the topics and the clocks of the stamps")
    counts["steps"] = len(frames)
    return BagLog(path, ros, frames, stamps, poses, counts, image_conn.msgtype)


_NO_FACTS = StepFacts(room_id="", room_type="unknown", rooms_visited=(), room_exits=0, in_doorway=False, visible=(),
                      goal_visible=False, goal_distance=math.nan)


def bag_episode(log: BagLog, options: IngestOptions, goal_image: np.ndarray | None, digest: str) -> Episode:
    labels = trajectory_labels(log.poses, options.horizon)
    t0 = log.stamps[0]
    steps = [Step(i, round(t - t0, 6), pose, frame, label, i == len(log.frames) - 1, _NO_FACTS)
             for i, (t, pose, frame, label) in enumerate(zip(log.stamps, log.poses, log.frames, labels, strict=True))]
    goal_words = options.goal or options.instruction
    kind, category = {"track": ("person", "person"), "imagenav": ("image", "")}.get(options.task, ("category", ""))
    name = log.path.name.removesuffix(".bag")
    episode_id = f"rosbag-{name}-{digest[:8]}"
    return Episode(
        episode_id=episode_id, task=options.task, task_split="", scene_id=episode_id, scene_seed=0, split="train",
        instruction=options.instruction,
        goal=GoalSpec(kind, category, (), goal_words, None, goal_image),
        start=log.poses[0], steps=steps, geodesic_start=math.nan, camera=f"rosbag:{options.image_topic}",
        step_dt=float(np.median(np.diff(log.stamps))),  # read_bag guarantees two frames or more
        info={"facts": NO_SIM_FACTS, "bag": log.path.name, "ros": log.ros, "duration_s": round(log.stamps[-1] - t0, 3)},
    )


def bag_digest(path: Path) -> str:
    """sha256 over the bag's files (a ROS1 file, or a ROS2 folder's metadata and storage files)."""
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    lines = [f"{p.relative_to(path.parent).as_posix()}:{sha256_file(p)}" for p in files]
    return hashlib.sha256("\n".join(lines).encode()).hexdigest()


def ingest_recipe(options: IngestOptions) -> Recipe:
    """The labelling half of a build recipe (the episodes are the bags', one each, all in train)."""
    if options.annotator in SIM_FACT_ANNOTATORS:
        raise IngestError(f"the {options.annotator} annotator writes its reasoning from simulator facts (rooms, "
                          "visible objects, goal visibility) that robot logs do not have; use a VLM annotator, "
                          "e.g. --annotator openai")
    for item in options.filters:
        name = item if isinstance(item, str) else item.get("name")
        if name in SIM_FACT_FILTERS:
            raise IngestError(f"filter {name} judges against simulator facts that robot logs do not have")
    if options.annotator_options.get("grounding_hints"):
        raise IngestError("grounding_hints adds simulator facts to the prompt; robot logs have none")
    data = {
        "name": options.name,
        "seed": options.seed,
        "annotator": {"name": options.annotator, "options": options.annotator_options},
        "filters": list(options.filters),
        "trajectory": {"step_spacing": options.step_spacing, "turn_step_deg": options.turn_step_deg,
                       "horizon": options.horizon},
        "think": {"target_ratio": options.target_ratio, "triggers": ["episode_start", "stop", "branch"],
                  "fill_to_target": True},
        "splits": {"train": 1.0, "val": 0.0, "test": 0.0},
        "shards": {"jpeg_quality": options.jpeg_quality},
        "work": {"episodes_per_unit": 1},
    }
    try:
        return parse_recipe(data, simulated=False)
    except RecipeError as error:
        raise IngestError(f"{error}") from None


def parse_option_pairs(pairs: Sequence[str]) -> dict[str, Any]:
    """`k=v` strings into options; values are read as YAML scalars (numbers, true/false, null, text)."""
    options: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise IngestError(f"--annotator-option {pair!r}: expected KEY=VALUE")
        try:
            options[key.strip()] = yaml.safe_load(value) if value.strip() else ""
        except yaml.YAMLError:
            options[key.strip()] = value
    return options


def _prepare_out(out: Path, overwrite: bool) -> tuple[OwnedOutput, Path]:
    """Claim `out` (lock held) and name this run's staging folder; an earlier ingestion's output is replaced only
    with `overwrite`, and only what navdata wrote; staging folders a killed run left are removed."""
    try:
        owned = claim_replaceable(out, "ingest-rosbag", _OUTPUTS, subfolders=("data", "episodes", "ledger"),
                                  overwrite=overwrite)
    except OutputRefused as error:
        raise IngestError(str(error)) from None
    for name in sorted(p.name for p in out.iterdir()):
        if name.startswith(_TMP_PREFIX):
            remove_written(out, under=name)  # a staging folder is ours only if the write log says so
    tmp = out / f"{_TMP_PREFIX}{os.getpid()}"
    claim_path(tmp, tree_pattern=".*")  # the staging folder is wholly ours: its name is this run's
    return owned, tmp


def _publish(tmp: Path, out: Path) -> None:
    """Move the staged outputs into `out` file by file, each logged as ours first; the manifest moves last."""
    files = sorted((p for name in _OUTPUTS[:-1] if (tmp / name).exists()
                    for p in ([tmp / name] if (tmp / name).is_file() else (tmp / name).rglob("*")) if p.is_file()),
                   key=lambda p: p.as_posix())
    for source in [*files, tmp / MANIFEST]:
        target = out / source.relative_to(tmp)
        claim_path(target)
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(source, target)


def _bag_path(path: Path) -> Path:
    try:
        return path.resolve()
    except (RuntimeError, OSError) as error:  # RuntimeError: a loop of symbolic links
        raise IngestError(f"{path}: cannot resolve the bag path ({error})") from None


def ingest(bags: Sequence[Path], out: Path, options: IngestOptions, *, overwrite: bool = False,
           progress: bool = False) -> dict[str, Any]:
    """Ingest `bags` into `out`; returns the manifest. Raises IngestError (nothing complete-looking is left)."""
    from navdata.build import build

    if not bags:
        raise IngestError("name at least one bag")
    if options.task not in INGEST_TASKS:
        raise IngestError(f"task {options.task!r}: must be one of {', '.join(INGEST_TASKS)}")
    if options.task == "imagenav" and options.goal_image is None:
        raise IngestError("imagenav needs --goal-image (the photo of the goal)")
    recipe = ingest_recipe(options)
    goal_image = None
    if options.goal_image is not None:
        bgr = cv2.imread(str(options.goal_image), cv2.IMREAD_COLOR)
        if bgr is None:
            raise IngestError(f"{options.goal_image}: not a readable image")
        goal_image = _shrink(bgr[..., ::-1], options.max_side)
    paths = [_bag_path(Path(b)) for b in bags]
    for path in paths:
        if not path.exists():
            raise IngestError(f"{path}: bag not found")
    if len(set(paths)) != len(paths):
        raise IngestError("a bag is named twice")
    out = Path(out).resolve()
    owned, tmp = _prepare_out(out, overwrite)
    published = False
    try:
        episodes, records = [], []
        for path in paths:
            log = read_bag(path, options)
            digest = bag_digest(path)
            episodes.append(bag_episode(log, options, goal_image, digest))
            records.append({"path": str(path), "sha256": digest, "ros": log.ros, "image_type": log.image_type,
                            "episode_id": episodes[-1].episode_id, **dict(sorted(log.counts.items()))})
        ingest_facts = {
            "bags": records, "image_topic": options.image_topic, "odom_topic": options.odom_topic,
            "options": {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(options).items()
                        if k not in ("annotator_options", "filters")},
            "think_triggers": "episode_start, stop and branch (turn decisions) from motion; interval fill",
        }
        source = GivenEpisodes(episodes, sections={"ingest": ingest_facts}, description={"from": "ros bags"})
        build(recipe, tmp, progress=progress, source=source)
        _publish(tmp, out)
        published = True
    finally:
        remove_written(out, under=tmp.name)
        if not published and owned.fresh:
            owned.discard()  # a failed ingestion into a new folder leaves nothing
        owned.release()
    return json.loads((out / MANIFEST).read_text())
