"""Video QA adapters on fixtures in the public formats: real mp4/AVI files, images, ScanNet-style frame folders."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest
from videoqa_fixtures import (
    frame_index_of,
    write_json,
    write_llava_source,
    write_scanqa_source,
    write_video,
    write_video_r1_source,
)

from navdata.sources.videoqa import QA_ADAPTERS, QADrop, QASample, VideoSpec, grid_indices, sample_video


def _decode(jpeg: bytes) -> np.ndarray:
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def _records(fmt: str, annotation: Path, media: Path, **kwargs) -> tuple[list[QASample], list[QADrop]]:
    adapter = QA_ADAPTERS[fmt]([annotation], media, VideoSpec(**kwargs), 90, 3.0)
    records = list(adapter.records())
    return [r for r in records if isinstance(r, QASample)], [r for r in records if isinstance(r, QADrop)]


def test_one_fps_sampling_takes_the_frames_at_whole_seconds(tmp_path: Path) -> None:
    video = write_video(tmp_path / "v.mp4", 5.5, 10)  # 55 frames: t = 0.0 .. 5.4 s
    frames, stamps = sample_video(video, VideoSpec(), 90)
    assert stamps == (0.0, 1.0, 2.0, 3.0, 4.0, 5.0)
    assert [frame_index_of(_decode(f)) for f in frames] == [0, 10, 20, 30, 40, 50]
    capped_frames, capped = sample_video(video, VideoSpec(max_frames=3), 90)
    assert capped == (0.0, 2.0, 5.0) and len(capped_frames) == 3  # the 1 FPS grid, evenly subsampled
    small = _decode(sample_video(video, VideoSpec(max_side=48), 90)[0][0])
    assert small.shape == (24, 48, 3)


def test_grid_indices_for_other_rates() -> None:
    assert grid_indices(90, 30.0, VideoSpec()) == [0, 30, 60]
    assert grid_indices(7, 2.0, VideoSpec(fps=1.0)) == [0, 2, 4, 6]
    assert grid_indices(3, 0.5, VideoSpec()) == [0, 1, 2]  # slower than 1 FPS: every frame, once


def test_llava_video_rows_kept_and_dropped_with_reasons(tmp_path: Path) -> None:
    annotation, media = write_llava_source(tmp_path)
    samples, drops = _records("llava_video_178k", annotation, media)
    rows_in = len(json.loads(annotation.read_text()))
    kept_rows = {s.original_id for s in samples}
    assert len(kept_rows) + len(drops) == rows_in  # every row is kept or a counted drop
    assert kept_rows == {"v_000", "v_001", "v_002", "v_003"}
    assert len(samples) == 5  # v_001 has two QA turns
    assert {d.original_id: d.reason for d in drops} == {
        "v_missing": "video_missing", "v_corrupt": "video_unreadable", "v_cut_mp4": "video_unreadable",
        "v_truncated": "video_truncated", "v_badconv": "bad_conversation", "v_novideo": "bad_row",
        f"{annotation.name}#10": "bad_row",  # the row that is a list
    }
    first = next(s for s in samples if s.original_id == "v_000")
    assert first.question == "What is moving in the video?"  # the <image> token is stripped
    assert first.answer == "A white bar moves to the right." and not first.think and first.cot == ""
    assert first.question_type == "open_ended" and first.info["data_source"] == "academic_source"
    assert first.timestamps == (0.0, 1.0, 2.0, 3.0, 4.0, 5.0)
    turns = [s for s in samples if s.original_id == "v_001"]
    assert [t.turn for t in turns] == [0, 1] and turns[0].question == "How many bars are there?"
    assert turns[0].timestamps == (0.0, 1.0, 2.0)  # 3 s at 4 fps


def test_video_r1_cot_rows_think_on_and_images_supported(tmp_path: Path) -> None:
    annotation, media = write_video_r1_source(tmp_path)
    samples, drops = _records("video_r1", annotation, media)
    by_id = {s.original_id: s for s in samples}
    assert set(by_id) == {"1", "2", "3"}
    cot = by_id["1"]
    assert cot.think and cot.cot == "The bar starts at the left edge and ends further right."
    assert cot.answer == "B" and cot.question == "Which way does the bar move?\nOptions:\nA. left\nB. right"
    assert cot.timestamps == (0.0, 1.0, 2.0)
    assert not by_id["2"].think and by_id["2"].answer == "1"
    image = by_id["3"]
    assert image.think and image.timestamps == (0.0,) and frame_index_of(_decode(image.frames[0])) == 5
    assert Counter(d.reason for d in drops) == {"bad_solution": 1, "bad_process": 1, "unsupported_data_type": 1,
                                                "unsupported_problem_type": 1, "image_missing": 1}
    assert len(samples) + len(drops) == len(json.loads(annotation.read_text()))


def test_scanqa_frames_from_scene_folders_and_videos(tmp_path: Path) -> None:
    annotation, media = write_scanqa_source(tmp_path)
    samples, drops = _records("scanqa", annotation, media)
    assert [s.original_id for s in samples] == ["train-scene0000-0", "train-scene0000-1", "train-scene0001-0"]
    folder = samples[0]
    # 12 frames recorded at 3 fps, named 0.jpg .. 11.jpg: 1 FPS takes 0, 3, 6, 9 (numeric, not lexicographic, order)
    assert folder.timestamps == (0.0, 1.0, 2.0, 3.0)
    assert [frame_index_of(_decode(f)) for f in folder.frames] == [0, 3, 6, 9]
    assert folder.answer == "nothing" and folder.info["answers"] == ["nothing", "empty wall"]
    assert samples[2].timestamps == (0.0, 1.0)
    assert {d.original_id: d.reason for d in drops} == {"test-scene0002-0": "no_answer",
                                                        "train-scene0404-0": "scene_missing"}


def test_bad_jsonl_lines_are_drops_and_a_broken_json_file_is_one_error(tmp_path: Path) -> None:
    media = tmp_path / "m"
    write_video(media / "v.mp4", 1.0, 5)
    good = {"id": "a", "video": "v.mp4", "conversations": [{"from": "human", "value": "q"},
                                                           {"from": "gpt", "value": "a"}]}
    lines = tmp_path / "rows.jsonl"
    lines.write_text(json.dumps(good) + "\n{not json\n\n" + json.dumps(good | {"id": "b"}) + "\n")
    samples, drops = _records("llava_video_178k", lines, media)
    assert [s.original_id for s in samples] == ["a", "b"]
    assert [(d.reason, d.original_id) for d in drops] == [("bad_json", "rows.jsonl#1")]
    broken = tmp_path / "broken.json"
    broken.write_text('[{"id": "a",\n  "video": ')
    with pytest.raises(ValueError, match="broken.json: invalid JSON at line 2"):
        _records("llava_video_178k", broken, media)
    with pytest.raises(ValueError, match="expected a JSON list"):
        _records("llava_video_178k", write_json(tmp_path / "obj.json", {"id": 1}), media)


def test_media_paths_cannot_leave_the_media_root(tmp_path: Path) -> None:
    write_video(tmp_path / "outside.mp4", 1.0, 5)
    rows = [{"id": "x", "video": "../outside.mp4", "conversations": [{"from": "human", "value": "q"},
                                                                     {"from": "gpt", "value": "a"}]}]
    (tmp_path / "media").mkdir()
    samples, drops = _records("llava_video_178k", write_json(tmp_path / "a.json", rows), tmp_path / "media")
    assert not samples and drops[0].reason == "bad_row" and "leaves the media root" in drops[0].detail


def test_frame_files_that_link_out_of_the_media_root_are_refused(tmp_path: Path) -> None:
    annotation, media = write_scanqa_source(tmp_path)
    outside = tmp_path / "secret.jpg"
    cv2.imwrite(str(outside), np.zeros((8, 8, 3), np.uint8))
    (media / "scene0000_00" / "color" / "99.jpg").symlink_to(outside)
    samples, drops = _records("scanqa", annotation, media)
    scene0 = [d for d in drops if d.original_id.startswith("train-scene0000")]
    assert scene0 and all(d.reason == "bad_row" and "leaves the media root" in d.detail for d in scene0)
    assert not any(s.original_id.startswith("train-scene0000") for s in samples)


def test_deeply_nested_annotation_json_is_one_error(tmp_path: Path) -> None:
    nested = tmp_path / "nested.json"
    nested.write_text("[" * 200_000)
    with pytest.raises(ValueError, match="nested too deeply"):
        _records("llava_video_178k", nested, tmp_path)
    lines = tmp_path / "nested.jsonl"
    lines.write_text("[" * 200_000 + "\n")
    samples, drops = _records("llava_video_178k", lines, tmp_path)
    assert not samples and [d.reason for d in drops] == ["bad_json"]
