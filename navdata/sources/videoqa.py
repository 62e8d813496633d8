"""Open-world video QA adapters: LLaVA-Video-178K, Video-R1 and ScanQA, from the files users download, into one
record type (`QASample`) that `navdata.mix` writes in the mixed schema.

Every annotation row becomes samples or one counted `QADrop` with a reason; a missing or corrupt video, a malformed
row or an unsupported type never stops the run. Frames are sampled at `VideoSpec.fps` (1 FPS, as the seed paper
does), capped at `max_frames` by subsampling that grid evenly, shrunk to `max_side` and kept as JPEG bytes.

Row formats (formats.md): LLaVA-Video-178K {id, video, data_source, conversations: [{from, value}, ...]};
Video-R1 {problem_id, problem, problem_type, options, data_type, path, solution, process};
ScanQA {scene_id, question_id, question, answers, object_ids, object_names} with frames from the ScanNet scene:
`<media_root>/<scene_id>.mp4`, or a folder `<media_root>/<scene_id>/` (or its `color/` subfolder) of JPEG/PNG
frames in capture order (numeric names sort numerically) recorded at `frame_rate` frames per second.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from navdata.fsutil import parse_json, read_text_capped, sha256_file
from navdata.shards import encode_jpeg

LLAVA_VIDEO, VIDEO_R1, SCANQA = "llava_video_178k", "video_r1", "scanqa"
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
MAX_ANNOTATION_BYTES = 4 << 30  # LLaVA-Video-178K's largest annotation file is a few hundred megabytes
_MEDIA_TOKENS = re.compile(r"<(?:image|video)>\s*")
_VIDEO_R1_TYPES = ("multiple choice", "numerical", "OCR", "free-form", "regression")
# FFmpeg's own log lines for a corrupt video would only repeat what the drop ledger records
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")


@dataclass(frozen=True)
class VideoSpec:
    """How frames are taken from videos: a `fps` grid from t = 0, at most `max_frames`, longest side `max_side`."""

    fps: float = 1.0
    max_frames: int = 32
    max_side: int = 448

    def __post_init__(self) -> None:
        if not 0 < self.fps <= 30:
            raise ValueError("fps: must be in (0, 30]")
        if self.max_frames < 1:
            raise ValueError("max_frames: must be >= 1")
        if not 16 <= self.max_side <= 4096:
            raise ValueError("max_side: must be in [16, 4096]")


@dataclass(frozen=True)
class QASample:
    """One question-answer pair over a clip, ready for the mixed schema."""

    source_format: str
    original_id: str
    turn: int  # index of the QA pair within a multi-turn row
    question: str
    answer: str
    think: bool
    cot: str  # the reasoning (Video-R1's process) when `think`, else ""
    question_type: str
    frames: tuple[bytes, ...]  # JPEG
    timestamps: tuple[float, ...]  # seconds from the clip start, one per frame
    info: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class QADrop:
    """An annotation row that produced no sample, and why (the mix ledger lists every one)."""

    source_format: str
    original_id: str
    reason: str
    detail: str = ""


class MediaError(Exception):
    """A video, image or scene that cannot be used; `reason` is the ledger's drop reason."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason


def _shrink(bgr: np.ndarray, max_side: int) -> np.ndarray:
    """BGR (or grey) frame -> RGB with its longest side at most `max_side`."""
    rgb = cv2.cvtColor(bgr, cv2.COLOR_GRAY2RGB if bgr.ndim == 2 else cv2.COLOR_BGR2RGB)
    scale = max_side / max(rgb.shape[:2])
    if scale < 1:
        size = (max(1, round(rgb.shape[1] * scale)), max(1, round(rgb.shape[0] * scale)))
        rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
    return rgb


def grid_indices(frame_count: int, frame_rate: float, spec: VideoSpec) -> list[int]:
    """Frame indices at t = 0, 1/fps, 2/fps, ... inside the clip, evenly subsampled to at most `max_frames`."""
    step = frame_rate / spec.fps
    grid = list(dict.fromkeys(i for k in range(math.ceil(frame_count / step) + 1)
                              if (i := round(k * step)) < frame_count))
    if len(grid) > spec.max_frames:
        grid = [grid[round(j)] for j in np.linspace(0, len(grid) - 1, spec.max_frames)]
    return grid


def sample_video(path: Path, spec: VideoSpec, jpeg_quality: int) -> tuple[tuple[bytes, ...], tuple[float, ...]]:
    """Decode `path` front to back (no seeking, so every codec gives exact frames) and keep the grid's frames."""
    if not path.is_file():
        raise MediaError("video_missing", f"{path}: not found")
    capture = cv2.VideoCapture(str(path))
    try:
        frame_rate = capture.get(cv2.CAP_PROP_FPS)
        frame_count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        if not capture.isOpened() or not frame_rate > 0 or frame_count <= 0:
            raise MediaError("video_unreadable", f"{path}: not a readable video")
        wanted = grid_indices(frame_count, frame_rate, spec)
        frames, stamps = [], []
        index = 0
        for target in wanted:
            while index < target and capture.grab():
                index += 1
            ok, bgr = capture.read()
            if not ok or index != target:
                break
            index += 1
            frames.append(encode_jpeg(_shrink(bgr, spec.max_side), jpeg_quality))
            stamps.append(round(target / frame_rate, 6))
    finally:
        capture.release()
    if not frames:
        raise MediaError("video_unreadable", f"{path}: no frame could be decoded")
    if len(frames) < len(wanted):
        raise MediaError("video_truncated", f"{path}: decoding stopped at {stamps[-1]:.1f} s of "
                                            f"{frame_count / frame_rate:.1f} s")
    return tuple(frames), tuple(stamps)


def _frame_files(folder: Path) -> list[Path]:
    files = [p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()]
    return sorted(files, key=lambda p: (0, int(p.stem), "") if p.stem.isdigit() else (1, 0, p.name))


def sample_frame_folder(folder: Path, frame_rate: float, spec: VideoSpec,
                        jpeg_quality: int) -> tuple[tuple[bytes, ...], tuple[float, ...]]:
    files = _frame_files(folder)
    if not files:
        raise MediaError("scene_unreadable", f"{folder}: no {'/'.join(IMAGE_SUFFIXES)} frames")
    frames, stamps = [], []
    for index in grid_indices(len(files), frame_rate, spec):
        bgr = cv2.imread(str(files[index]), cv2.IMREAD_COLOR)
        if bgr is None:
            raise MediaError("scene_unreadable", f"{files[index]}: not a readable image")
        frames.append(encode_jpeg(_shrink(bgr, spec.max_side), jpeg_quality))
        stamps.append(round(index / frame_rate, 6))
    return tuple(frames), tuple(stamps)


def read_image(path: Path, spec: VideoSpec, jpeg_quality: int) -> tuple[tuple[bytes, ...], tuple[float, ...]]:
    if not path.is_file():
        raise MediaError("image_missing", f"{path}: not found")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise MediaError("image_unreadable", f"{path}: not a readable image")
    return (encode_jpeg(_shrink(bgr, spec.max_side), jpeg_quality),), (0.0,)


class AnnotationFileError(ValueError):
    """An annotation file that cannot be read as rows at all (one line for the user)."""


def load_rows(path: Path) -> list[Any]:
    """The rows of an annotation file: a JSON list, or JSON Lines (`.jsonl`), where an unparsable line becomes a
    `_BadLine` row (dropped with reason `bad_json`). A `.json` file that is not JSON is an AnnotationFileError."""
    try:
        text = read_text_capped(path, MAX_ANNOTATION_BYTES)
    except OSError as error:
        raise AnnotationFileError(f"{path}: cannot read the annotation file ({error.strerror})") from None
    except UnicodeDecodeError:
        raise AnnotationFileError(f"{path}: annotation file is not UTF-8 text") from None
    except ValueError as error:
        raise AnnotationFileError(str(error)) from None
    if path.suffix.lower() == ".jsonl":
        rows: list[Any] = []
        for number, line in enumerate(text.splitlines(), 1):
            if line.strip():
                try:
                    rows.append(parse_json(line))
                except json.JSONDecodeError as error:
                    rows.append(_BadLine(number, error.msg))
        return rows
    try:
        data = parse_json(text)
    except json.JSONDecodeError as error:
        raise AnnotationFileError(f"{path}: invalid JSON at line {error.lineno} ({error.msg})") from None
    if not isinstance(data, list):
        raise AnnotationFileError(f"{path}: expected a JSON list of rows, got {type(data).__name__}")
    return data


@dataclass(frozen=True)
class _BadLine:
    number: int
    message: str


class _RowError(Exception):
    """A malformed annotation row; the message is the ledger detail."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason


def _text(row: dict[str, Any], key: str) -> str:
    value = row.get(key)
    if not isinstance(value, str) or not value.strip():
        raise _RowError("bad_row", f"{key}: missing or not a non-empty string")
    return value.strip()


def _row_id(row: Any, key: str, fallback: str) -> str:
    value = row.get(key) if isinstance(row, dict) else None
    return str(value) if isinstance(value, str | int) and not isinstance(value, bool) else fallback


def _tagged(text: str, tag: str) -> str | None:
    """The body of the single `<tag>...</tag>` pair in `text`; None when absent, unbalanced or empty."""
    if text.count(f"<{tag}>") != 1 or text.count(f"</{tag}>") != 1:
        return None
    start, end = text.index(f"<{tag}>") + len(tag) + 2, text.index(f"</{tag}>")
    body = text[start:end].strip() if end >= start else ""
    return body or None


class QAAdapter:
    """Reads one source's annotation files; subclasses turn a row into samples (or raise _RowError/MediaError)."""

    format: str
    id_key: str

    def __init__(self, annotations: Sequence[Path], media_root: Path, video: VideoSpec, jpeg_quality: int,
                 frame_rate: float = 30.0) -> None:
        self.annotations, self.media_root = [Path(p) for p in annotations], Path(media_root)
        self.video, self.jpeg_quality, self.frame_rate = video, jpeg_quality, frame_rate
        self.media_used: dict[str, str] = {}  # media path (relative to media_root) -> sha256, for provenance

    def _use(self, path: Path) -> None:
        if path.is_file():
            self.media_used[path.relative_to(self.media_root).as_posix()] = sha256_file(path)
        elif path.is_dir():
            for file in _frame_files(path):
                self.media_used[file.relative_to(self.media_root).as_posix()] = sha256_file(file)

    def records(self) -> Iterator[QASample | QADrop]:
        for annotation_file in self.annotations:
            for number, row in enumerate(load_rows(annotation_file)):
                original_id = _row_id(row, self.id_key, f"{annotation_file.name}#{number}")
                try:
                    if isinstance(row, _BadLine):
                        raise _RowError("bad_json", f"{annotation_file.name} line {row.number}: {row.message}")
                    if not isinstance(row, dict):
                        raise _RowError("bad_row", f"row is a {type(row).__name__}, not an object")
                    yield from self.samples(row, original_id, annotation_file)
                except (_RowError, MediaError) as error:
                    yield QADrop(self.format, original_id, error.reason, str(error))

    def samples(self, row: dict[str, Any], original_id: str, annotation_file: Path) -> list[QASample]:
        raise NotImplementedError

    def media(self, relative: str, read: Callable[[Path], tuple[tuple[bytes, ...], tuple[float, ...]]]
              ) -> tuple[tuple[bytes, ...], tuple[float, ...]]:
        root = self.media_root.resolve()
        path = (self.media_root / relative).resolve()
        if not path.is_relative_to(root):
            raise _RowError("bad_row", f"media path {relative!r} leaves the media root")
        if path.is_dir():  # every frame file too: a link inside a frame folder may point anywhere
            for file in _frame_files(path):
                if not file.resolve().is_relative_to(root):
                    raise _RowError("bad_row", f"frame {file.relative_to(path).as_posix()!r} of {relative!r} "
                                               "leaves the media root")
        frames = read(path)
        self._use(path)
        return frames


def _question_type_of(annotation_file: Path) -> str:
    """LLaVA-Video-178K groups files by kind; the kind is in the file name (e.g. `..._oe_qa_processed.json`)."""
    name = annotation_file.stem.lower()
    for kind, marks in (("caption", ("cap",)), ("multi_choice", ("mc", "multi_choice")),
                        ("open_ended", ("oe", "open_ended"))):
        if any(re.search(rf"(^|[_\-.]){mark}([_\-.]|$)", name) for mark in marks):
            return kind
    return "unknown"


class LlavaVideoAdapter(QAAdapter):
    """LLaVA-Video-178K: each human/gpt pair of a row's conversation is one sample over the row's video."""

    format, id_key = LLAVA_VIDEO, "id"

    def samples(self, row: dict[str, Any], original_id: str, annotation_file: Path) -> list[QASample]:
        video = _text(row, "video")
        turns = row.get("conversations")
        if not isinstance(turns, list) or not turns or len(turns) % 2:
            raise _RowError("bad_conversation", "conversations: must be a non-empty list of human/gpt pairs")
        pairs = []
        for k in range(0, len(turns), 2):
            human, gpt = turns[k], turns[k + 1]
            if not (isinstance(human, dict) and isinstance(gpt, dict) and human.get("from") == "human"
                    and gpt.get("from") == "gpt"):
                raise _RowError("bad_conversation", f"conversations[{k}]: expected a human turn then a gpt turn")
            question = _MEDIA_TOKENS.sub("", str(human.get("value") or "")).strip()
            answer = str(gpt.get("value") or "").strip()
            if not question or not answer:
                raise _RowError("bad_conversation", f"conversations[{k}]: empty question or answer")
            pairs.append((question, answer))
        frames, stamps = self.media(video, lambda p: sample_video(p, self.video, self.jpeg_quality))
        info = {"video": video, "data_source": row.get("data_source"), "annotation_file": annotation_file.name}
        kind = _question_type_of(annotation_file)
        return [QASample(self.format, original_id, turn, question, answer, False, "", kind, frames, stamps, info)
                for turn, (question, answer) in enumerate(pairs)]


class VideoR1Adapter(QAAdapter):
    """Video-R1 (260k / COT-165k). A row with a `process` is a chain-of-thought sample (think on, the process is
    the reasoning); a row without one (the RL set) is think off. Image rows (data_type image) are one-frame clips."""

    format, id_key = VIDEO_R1, "problem_id"

    def samples(self, row: dict[str, Any], original_id: str, annotation_file: Path) -> list[QASample]:
        problem, problem_type, path = _text(row, "problem"), _text(row, "problem_type"), _text(row, "path")
        if problem_type not in _VIDEO_R1_TYPES:
            raise _RowError("unsupported_problem_type", f"problem_type {problem_type!r}")
        data_type = row.get("data_type")
        if data_type not in ("video", "image"):
            raise _RowError("unsupported_data_type", f"data_type {data_type!r} (supported: video, image)")
        answer = _tagged(str(row.get("solution") or ""), "answer")
        if answer is None:
            raise _RowError("bad_solution", "solution: needs one non-empty <answer>...</answer>")
        process = row.get("process")
        reasoning = None
        if process not in (None, ""):
            reasoning = _tagged(str(process), "think")
            if reasoning is None:
                raise _RowError("bad_process", "process: needs one non-empty <think>...</think>")
        options = row.get("options") or []
        if not isinstance(options, list) or not all(isinstance(o, str) for o in options):
            raise _RowError("bad_row", "options: must be a list of strings")
        question = problem + ("\nOptions:\n" + "\n".join(options) if options else "")
        if data_type == "video":
            frames, stamps = self.media(path, lambda p: sample_video(p, self.video, self.jpeg_quality))
        else:
            frames, stamps = self.media(path, lambda p: read_image(p, self.video, self.jpeg_quality))
        info = {"path": path, "data_type": data_type, "data_source": row.get("data_source")}
        return [QASample(self.format, original_id, 0, question, answer, reasoning is not None, reasoning or "",
                         problem_type, frames, stamps, info)]


class ScanQAAdapter(QAAdapter):
    """ScanQA: frames from the question's ScanNet scene (a video or a folder of frames, see the module doc); the
    first of the listed answers is the target. Rows without answers (the test split) cannot be targets."""

    format, id_key = SCANQA, "question_id"
    _CACHED_SCENES = 8  # questions about one scene usually come together; decode each scene once

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._scenes: OrderedDict[str, tuple[tuple[bytes, ...], tuple[float, ...]]] = OrderedDict()

    def _scene(self, scene_id: str) -> tuple[tuple[bytes, ...], tuple[float, ...]]:
        if scene_id in self._scenes:
            self._scenes.move_to_end(scene_id)
            return self._scenes[scene_id]
        if not re.fullmatch(r"[A-Za-z0-9_\-]+", scene_id):
            raise _RowError("bad_row", f"scene_id {scene_id!r}: not a scene name")
        folder = self.media_root / scene_id
        if (folder / "color").is_dir():
            folder = folder / "color"
        if folder.is_dir():
            relative = folder.relative_to(self.media_root).as_posix()
            clip = self.media(relative, lambda p: sample_frame_folder(p, self.frame_rate, self.video,
                                                                      self.jpeg_quality))
        elif (self.media_root / f"{scene_id}.mp4").exists():
            clip = self.media(f"{scene_id}.mp4", lambda p: sample_video(p, self.video, self.jpeg_quality))
        else:
            raise MediaError("scene_missing", f"{scene_id}: no {scene_id}/ frame folder or {scene_id}.mp4")
        self._scenes[scene_id] = clip
        if len(self._scenes) > self._CACHED_SCENES:
            self._scenes.popitem(last=False)
        return clip

    def samples(self, row: dict[str, Any], original_id: str, annotation_file: Path) -> list[QASample]:
        scene_id, question = _text(row, "scene_id"), _text(row, "question")
        answers = row.get("answers")
        if not answers:
            raise _RowError("no_answer", "answers: missing or empty (a test-split row cannot be a target)")
        if not isinstance(answers, list) or not all(isinstance(a, str) and a.strip() for a in answers):
            raise _RowError("bad_row", "answers: must be a list of non-empty strings")
        frames, stamps = self._scene(scene_id)
        info = {"scene_id": scene_id, "answers": answers, "object_names": row.get("object_names")}
        return [QASample(self.format, original_id, 0, question, answers[0].strip(), False, "", "open_ended",
                         frames, stamps, info)]


QA_ADAPTERS: dict[str, type[QAAdapter]] = {a.format: a for a in (LlavaVideoAdapter, VideoR1Adapter, ScanQAAdapter)}


def media_hash(adapter: QAAdapter) -> str:
    """Identity of a source's inputs: its annotation files and every media file it read."""
    lines = [f"annotations:{p.name}:{sha256_file(p)}" for p in adapter.annotations]
    lines += [f"media:{k}:{v}" for k, v in sorted(adapter.media_used.items())]
    return hashlib.sha256("\n".join(lines).encode()).hexdigest()
