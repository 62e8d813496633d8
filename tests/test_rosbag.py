"""`navdata ingest-rosbag` on real ROS1 and ROS2 bags written with the `rosbags` writers (raw rgb8/bgr8/mono8 and
JPEG CompressedImage), annotated by the `openai` annotator against a real local HTTP server process
(tests/vlm_server.py, standing in for a served VLM), then checked as a user would: exit codes, `datasets` loading
(eager and streaming), counts, pose interpolation, trajectory labels and frame identity."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import datasets
import numpy as np
import pyarrow.parquet as pq
import pytest
from rosbag_fixtures import frame_level, pose_at, truncate, write_bag
from vlm_server import VLMServer

from navdata.cli import main
from navdata.manifest import verify
from navdata.sources.rosbag import IngestError, IngestOptions, ingest
from sim.records import Pose
from sim.rollout import to_robot_frame

CAMERA_OFFSET_S = 0.037  # the fixtures' first frame stamp after the first odometry message


def navdata(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "navdata.cli", *args], capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def server():
    with VLMServer("--mode", "good") as running:
        yield running


@pytest.fixture(scope="module")
def bags(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("bags")
    return {
        "ros1_bgr8": write_bag(root / "drive_ros1_bgr8.bag", ros=1, encoding="bgr8"),
        "ros1_jpeg": write_bag(root / "drive_ros1_jpeg.bag", ros=1, encoding="jpeg"),
        "ros2_rgb8": write_bag(root / "drive_ros2_rgb8", ros=2, encoding="rgb8"),
        "ros2_mono8": write_bag(root / "drive_ros2_mono8", ros=2, encoding="mono8"),
        "ros2_jpeg": write_bag(root / "drive_ros2_jpeg", ros=2, encoding="jpeg"),
    }


@pytest.fixture(scope="module")
def ingested(bags: dict[str, Path], server: VLMServer, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("ingest") / "out"
    server.reset()
    proc = navdata("ingest-rosbag", str(bags["ros1_bgr8"]), str(bags["ros2_jpeg"]), str(bags["ros2_rgb8"]),
                   str(bags["ros1_jpeg"]), str(bags["ros2_mono8"]), "--out", str(out), "--image-topic",
                   "/camera/image", "--odom-topic", "/odom", "--instruction", "Drive to the door and turn left.",
                   "--annotator", "openai", "--annotator-option", f"base_url={server.url}",
                   "--annotator-option", "model=test-vlm", "--annotator-option", "max_in_flight=4", "--quiet")
    assert proc.returncode == 0, proc.stderr
    assert "think ratio" in proc.stdout
    return out


def _rows(out: Path) -> list[dict]:
    return pq.read_table(out / "data").to_pylist()


def _decode(image: dict) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(image["bytes"], np.uint8), cv2.IMREAD_COLOR)[..., ::-1]


def test_ingestion_is_a_verified_build_that_datasets_loads(ingested: Path, tmp_path: Path) -> None:
    manifest = verify(ingested)  # the build's own verifier: hashes, counts, stage flow, ledger
    assert sorted(p.name for p in ingested.iterdir()) == [".navdata", "README.md", "data", "episodes", "ledger",
                                                          "manifest.json"]
    assert manifest["dataset"]["episodes"] == 5 and manifest["dataset"]["splits"].keys() == {"train"}
    loaded = datasets.load_dataset(str(ingested), cache_dir=str(tmp_path / "cache"))["train"]
    assert len(loaded) == manifest["dataset"]["steps"]
    assert loaded[0]["image"].size == (64, 48) and len(loaded[0]["trajectory"]) == 8
    streamed = next(iter(datasets.load_dataset(str(ingested), split="train", streaming=True)))
    assert streamed["sample_id"] == loaded[0]["sample_id"]
    episodes = datasets.load_dataset(str(ingested), "episodes", cache_dir=str(tmp_path / "cache"))["train"]
    assert sorted(episodes["camera"]) == ["rosbag:/camera/image"] * 5


def test_frame_counts_reconcile_per_bag(ingested: Path) -> None:
    manifest = json.loads((ingested / "manifest.json").read_text())
    rows = _rows(ingested)
    for bag in manifest["ingest"]["bags"]:
        accounted = bag["steps"] + sum(v for k, v in bag.items() if k.startswith(("frames_skipped", "frames_dropped")))
        assert accounted == bag["frames_total"] == 89
        assert sum(r["episode_id"] == bag["episode_id"] for r in rows) == bag["steps"]
    assert {b["ros"] for b in manifest["ingest"]["bags"]} == {1, 2}


def test_poses_are_interpolated_at_frame_stamps_and_frames_match(ingested: Path) -> None:
    for row in _rows(ingested):
        t = CAMERA_OFFSET_S + row["timestamp"]
        x, y, yaw = pose_at(t)
        pose = row["pose"]
        assert math.hypot(pose["x"] - x, pose["y"] - y) < 0.01
        assert abs((pose["yaw"] - yaw + math.pi) % (2 * math.pi) - math.pi) < math.radians(1)
        rgb = _decode(row["image"])
        assert frame_level(rgb) == round(row["timestamp"] * 10)  # the frame recorded at that stamp
        if "mono8" not in row["episode_id"]:
            assert rgb[:24, :, 2].mean() > 180 > rgb[24:, :, 2].mean() + 100  # colour order and no flip


def test_trajectory_labels_are_the_path_driven_in_the_robot_frame(ingested: Path) -> None:
    rows = _rows(ingested)
    by_episode: dict[str, list[dict]] = {}
    for row in rows:
        by_episode.setdefault(row["episode_id"], []).append(row)
    for steps in by_episode.values():
        poses = np.array([[r["pose"]["x"], r["pose"]["y"], r["pose"]["yaw"]] for r in steps])
        for i, row in enumerate(steps):
            ahead = poses[np.minimum(np.arange(i + 1, i + 9), len(steps) - 1)]
            expected = to_robot_frame(Pose(*poses[i]), ahead)
            assert np.allclose(np.array(row["trajectory"]), expected, atol=1e-4)
            assert row["stop"] == (i == len(steps) - 1)
        # steps are spaced by motion: 0.25 m straight, or 30 degrees on the spot
        moves = np.hypot(*np.diff(poses[:, :2], axis=0).T)
        turns = np.abs(np.diff(np.unwrap(poses[:, 2])))
        assert all((m >= 0.25 - 1e-6) or (t >= math.radians(30) - 1e-6) for m, t in zip(moves[:-1], turns[:-1],
                                                                                            strict=True))


def test_think_selection_uses_motion_triggers_and_annotations_are_real(ingested: Path, server: VLMServer) -> None:
    manifest = json.loads((ingested / "manifest.json").read_text())
    stages = manifest["stages"]
    selected = stages["think_selection"]["selected"]
    assert stages["annotation"]["total"] == selected
    served = server.stats()  # identical drives give identical requests, answered once from the annotator's cache
    assert 0 < served["distinct"] == served["requests"] <= selected and served["by_behaviour"] == {
        "good": served["requests"]}
    assert {k for k in stages["think_selection"] if k.startswith("trigger_")} <= {
        "trigger_episode_start", "trigger_stop", "trigger_branch", "trigger_interval"}
    assert stages["think_selection"]["fired_stop"] == stages["steps"]["episodes"]  # fired everywhere, rarely chosen
    rows = _rows(ingested)
    for steps in [[r for r in rows if r["episode_id"] == e] for e in {r["episode_id"] for r in rows}]:
        triggers = {i: r["think_triggers"] for i, r in enumerate(steps) if r["think"]}
        assert "episode_start" in triggers[0]  # the stop step rarely thinks (adaptive selection)
        branch = [i for i, t in triggers.items() if "branch" in t]
        assert len(branch) == 1 and steps[branch[0]]["expert_manoeuvre"] == "turn left"
        kept = [r for r in steps if r["think"]]
        assert all(r["target_text"].startswith("<think_on><think>") and "Decision:" in r["cot"] for r in kept)
        assert all(r["annotator"].startswith("openai") for r in kept)


def test_same_bags_same_content_hash(bags: dict[str, Path], server: VLMServer, tmp_path: Path,
                                     ingested: Path) -> None:
    options = IngestOptions("/camera/image", "/odom", "Drive to the door and turn left.",
                            annotator_options={"base_url": server.url, "model": "test-vlm", "max_in_flight": 4})
    order = [bags[k] for k in ("ros1_bgr8", "ros2_jpeg", "ros2_rgb8", "ros1_jpeg", "ros2_mono8")]
    again = ingest(order, tmp_path / "again", options)
    assert again["content_hash"] == json.loads((ingested / "manifest.json").read_text())["content_hash"]
    with pytest.raises(IngestError, match="holds an earlier navdata output"):
        ingest(order, tmp_path / "again", options)
    replaced = ingest(order[:1], tmp_path / "again", options, overwrite=True)
    assert replaced["dataset"]["episodes"] == 1 and verify(tmp_path / "again")


def _copy(path: Path, to: Path) -> Path:
    if path.is_dir():
        shutil.copytree(path, to)
    else:
        shutil.copy(path, to)
    return to


@pytest.mark.parametrize("case, needle", [
    ("missing_image_topic", "no image topic '/front/image' in the bag"),
    ("no_odometry", "no odometry topic '/odom'"),
    ("truncated_ros1", "cannot read the bag"),
    ("truncated_ros2", "cannot read the bag"),
    ("privileged", "simulator facts"),
    ("grounding_filter", "filter grounding judges against simulator facts"),
    ("bad_option", "annotator.options.max_in_flight: must be an integer"),
    ("symlink_loop", "cannot resolve the bag path"),
])
def test_bad_bags_and_options_are_one_line_exit_2_and_leave_nothing(case: str, needle: str, bags: dict[str, Path],
                                                                   server: VLMServer, tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    bag, topic, extra = bags["ros2_rgb8"], "/camera/image", [f"base_url={server.url}"]
    flags: list[str] = []
    if case == "missing_image_topic":
        topic = "/front/image"
    elif case == "no_odometry":
        bag = write_bag(tmp_path / "no_odom", ros=2, odom_topic=None)
    elif case.startswith("truncated"):
        source = bags["ros1_bgr8" if case.endswith("ros1") else "ros2_rgb8"]
        bag = truncate(_copy(source, tmp_path / f"cut{source.suffix}"))
    elif case == "privileged":
        flags = ["--annotator", "privileged"]
    elif case == "grounding_filter":
        flags = ["--filter", "format", "--filter", "grounding"]
    elif case == "bad_option":
        extra.append("max_in_flight=many")
    elif case == "symlink_loop":
        bag = tmp_path / "loop.bag"
        bag.symlink_to(tmp_path / "loop.bag")
    out = tmp_path / "out"
    args = ["ingest-rosbag", str(bag), "--out", str(out), "--image-topic", topic, "--odom-topic", "/odom",
            "--instruction", "Go.", *flags, *[a for o in extra for a in ("--annotator-option", o)], "--quiet"]
    if case == "missing_image_topic":  # once as the installed command, in its own process
        proc = navdata(*args)
        code, stderr = proc.returncode, proc.stderr
    else:
        code, stderr = main(args), capsys.readouterr().err
    assert code == 2, stderr
    assert "Traceback" not in stderr and len(stderr.strip().splitlines()) == 1
    assert needle in stderr
    assert not out.exists()  # nothing that looks like (or is part of) a dataset


def test_an_unreachable_annotator_is_one_line_and_leaves_no_dataset(bags: dict[str, Path], tmp_path: Path,
                                                                    capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    out.mkdir()
    code = main(["ingest-rosbag", str(bags["ros2_rgb8"]), "--out", str(out), "--image-topic", "/camera/image",
                 "--odom-topic", "/odom", "--instruction", "Go.", "--annotator-option",
                 "base_url=http://127.0.0.1:9/v1", "--annotator-option", "timeout_s=2", "--quiet"])
    stderr = capsys.readouterr().err
    assert code == 2 and "annotator unavailable" in stderr and len(stderr.strip().splitlines()) == 1, stderr
    assert list(out.iterdir()) == []


def test_ingestion_runs_where_mujoco_cannot_be_imported(bags: dict[str, Path], server: VLMServer,
                                                         tmp_path: Path) -> None:
    out = tmp_path / "out"
    argv = ["ingest-rosbag", str(bags["ros2_rgb8"]), "--out", str(out), "--image-topic", "/camera/image",
            "--odom-topic", "/odom", "--instruction", "Go.", "--annotator-option", f"base_url={server.url}",
            "--annotator-option", "model=test-vlm", "--quiet"]
    probe = ("import sys\n"
             "sys.modules['mujoco'] = None  # any `import mujoco` now fails\n"
             "from navdata.cli import main\n"
             f"code = main({argv!r})\n"
             "assert 'mujoco' not in sys.modules or sys.modules['mujoco'] is None\n"
             "sys.exit(code)\n")
    done = subprocess.run([sys.executable, "-c", probe], cwd=Path(__file__).resolve().parent.parent,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert verify(out, deep=True)["dataset"]["episodes"] == 1
