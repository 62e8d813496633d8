"""Fixture writers for video QA sources in their public formats: JSON annotation files, real mp4 files written with
OpenCV's VideoWriter, image files and ScanNet-style scene frame folders.

Every video frame carries its own index as the column of a bright vertical bar, so a test can tell exactly which
frames the sampler took (`frame_index_of`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

WIDTH, HEIGHT = 96, 48


def bar_frame(index: int) -> np.ndarray:
    """A BGR frame with a white bar at column 1 + index (readable back after lossy compression)."""
    frame = np.full((HEIGHT, WIDTH, 3), 30, np.uint8)
    frame[:, 1 + index] = 255
    return frame


def frame_index_of(rgb: np.ndarray) -> int:
    return int(np.argmax(rgb.astype(np.float32).mean(axis=(0, 2)))) - 1


def write_video(path: Path, seconds: float, fps: float) -> Path:
    """An mp4 (MPEG-4 part 2), or a Motion-JPEG AVI when `path` ends in .avi (readable up to where it is cut)."""
    count = round(seconds * fps)
    assert count <= WIDTH - 2, "the bar code holds at most WIDTH - 2 frames"
    path.parent.mkdir(parents=True, exist_ok=True)
    codec = "MJPG" if path.suffix == ".avi" else "mp4v"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*codec), fps, (WIDTH, HEIGHT))
    assert writer.isOpened()
    for i in range(count):
        writer.write(bar_frame(i))
    writer.release()
    return path


def write_truncated_copy(source: Path, path: Path) -> Path:
    path.write_bytes(source.read_bytes()[: source.stat().st_size // 2])
    return path


def write_frame_folder(folder: Path, count: int) -> Path:
    """ScanNet-style export: `0.jpg, 1.jpg, ..., 10.jpg` (numeric names, so lexicographic order would be wrong)."""
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(count):
        cv2.imwrite(str(folder / f"{i}.jpg"), bar_frame(i))
    return folder


def write_json(path: Path, rows: Any) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(rows, indent=1))
    return path


def llava_rows() -> list[Any]:
    """Four good rows (one with two QA turns), and rows that must be dropped for each reason."""
    def convo(*pairs: tuple[str, str]) -> list[dict[str, str]]:
        return [t for q, a in pairs for t in ({"from": "human", "value": q}, {"from": "gpt", "value": a})]

    return [
        {"id": "v_000", "video": "academic/v0.mp4", "data_source": "academic_source",
         "conversations": convo(("<image>\nWhat is moving in the video?", "A white bar moves to the right."))},
        {"id": "v_001", "video": "academic/v1.mp4", "data_source": "academic_source",
         "conversations": convo(("<video>\nHow many bars are there?", "One."),
                                ("Which way does it move?", "To the right."))},
        {"id": "v_002", "video": "academic/v0.mp4", "data_source": "academic_source",
         "conversations": convo(("Describe the background.", "It is dark grey."))},
        {"id": "v_003", "video": "academic/v1.mp4", "data_source": "academic_source",
         "conversations": convo(("Is the bar white?", "Yes."))},
        {"id": "v_missing", "video": "academic/nope.mp4", "conversations": convo(("q?", "a."))},
        {"id": "v_corrupt", "video": "academic/corrupt.mp4", "conversations": convo(("q?", "a."))},
        {"id": "v_cut_mp4", "video": "academic/cut.mp4", "conversations": convo(("q?", "a."))},
        {"id": "v_truncated", "video": "academic/truncated.avi", "conversations": convo(("q?", "a."))},
        {"id": "v_badconv", "video": "academic/v0.mp4", "conversations": [{"from": "gpt", "value": "a"}]},
        {"id": "v_novideo", "conversations": convo(("q?", "a."))},
        ["not", "an", "object"],
    ]


def video_r1_rows() -> list[Any]:
    base = {"problem_type": "multiple choice", "options": ["A. left", "B. right"], "data_type": "video",
            "path": "./clips/r0.mp4", "solution": "<answer>B</answer>",
            "problem": "Which way does the bar move?"}
    return [
        base | {"problem_id": 1, "process": "<think>The bar starts at the left edge and ends further right.</think>"},
        base | {"problem_id": 2, "problem_type": "numerical", "options": [], "problem": "How many bars?",
                "solution": "<answer>1</answer>"},  # no process: think off
        base | {"problem_id": 3, "data_type": "image", "path": "./images/i0.png", "problem_type": "OCR",
                "options": None, "problem": "What colour is the bar?", "solution": "<answer>white</answer>",
                "process": "<think>I see one bright column.</think>"},
        base | {"problem_id": 4, "problem_type": "free-form", "solution": "no tags"},
        base | {"problem_id": 5, "process": "<think>unclosed"},
        base | {"problem_id": 6, "data_type": "audio"},
        base | {"problem_id": 7, "problem_type": "poetry"},
        base | {"problem_id": 8, "data_type": "image", "path": "./images/missing.png"},
    ]


def scanqa_rows() -> list[Any]:
    return [
        {"scene_id": "scene0000_00", "question_id": "train-scene0000-0", "question": "What is beside the bar?",
         "answers": ["nothing", "empty wall"], "object_ids": [3], "object_names": ["wall"]},
        {"scene_id": "scene0000_00", "question_id": "train-scene0000-1", "question": "What colour is the floor?",
         "answers": ["grey"], "object_ids": [1], "object_names": ["floor"]},
        {"scene_id": "scene0001_00", "question_id": "train-scene0001-0", "question": "Where is the bar?",
         "answers": ["on the left"], "object_ids": [2], "object_names": ["bar"]},
        {"scene_id": "scene0002_00", "question_id": "test-scene0002-0", "question": "Where is the door?"},
        {"scene_id": "scene0404_00", "question_id": "train-scene0404-0", "question": "Where?", "answers": ["x"]},
    ]


def write_llava_source(root: Path) -> tuple[Path, Path]:
    """(annotation file, media root); v0 is 5.5 s at 10 fps, v1 3 s at 4 fps."""
    media = root / "llava"
    write_video(media / "academic/v0.mp4", 5.5, 10)
    write_video(media / "academic/v1.mp4", 3.0, 4)
    (media / "academic/corrupt.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + b"garbage" * 64)
    write_truncated_copy(write_video(media / "academic/long.mp4", 9.0, 10), media / "academic/cut.mp4")
    write_truncated_copy(write_video(media / "academic/long.avi", 9.0, 10), media / "academic/truncated.avi")
    return write_json(media / "0_30_s_academic_oe_v0_1_qa_processed.json", llava_rows()), media


def write_video_r1_source(root: Path) -> tuple[Path, Path]:
    media = root / "video_r1"
    write_video(media / "clips/r0.mp4", 2.5, 8)
    (media / "images").mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(media / "images/i0.png"), bar_frame(5))
    return write_json(media / "Video-R1-COT-165k.json", video_r1_rows()), media


def write_scanqa_source(root: Path) -> tuple[Path, Path]:
    """scene0000_00 as a frame folder (12 frames at 3 fps: 4 s), scene0001_00 as a video, scene0002_00 a video."""
    media = root / "scannet"
    write_frame_folder(media / "scene0000_00" / "color", 12)
    write_video(media / "scene0001_00.mp4", 2.0, 5)
    write_video(media / "scene0002_00.mp4", 1.0, 5)
    return write_json(root / "ScanQA_v1.0_train.json", scanqa_rows()), media
