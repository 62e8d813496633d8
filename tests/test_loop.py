"""`navdata loop` end to end with the tiny preset: a checkpoint evaluated, episodes collected with expert takeovers
on training apartments, built into verified shards, post-trained; and a loop killed mid-round resumes to the same
result."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import datasets
import pytest
import yaml
from safetensors.torch import load_file
from test_build import tiny_recipe

from navdata.build import build
from navdata.loop import load_loop, run_loop
from navdata.manifest import verify
from trainers.config import load_config
from trainers.train import train

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def start(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("loop")
    nav = root / "nav"
    build(tiny_recipe(limit_episodes=6, splits={"train": 1.0, "val": 0.0, "test": 0.0}), nav, progress=False)
    train(load_config(preset="tiny", overrides={"max_steps": 2, "schedule_steps": 6}), [nav], root / "run",
          progress=False)
    return nav, root / "run" / "checkpoints" / "last"


def _spec(path: Path, nav: Path, checkpoint: Path, **changes: object) -> Path:
    data = {
        "name": "tiny-loop", "start": str(checkpoint), "data": [str(nav)], "rounds": 1, "seed": 0,
        "collect": {"mode": "hybrid", "episodes": {"objectnav": 2},
                    "takeover": {"window": 6, "timeout": 12}},
        "evaluate": {"episodes": {"objectnav": 1}},
        "train": {"steps_per_round": 2},
        "rollout": {"width": 64, "height": 64, "max_steps": 100},
        "labeling": {"annotator": "privileged", "filters": ["format"], "camera": {"width": 64, "height": 64}},
    } | changes
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.fixture(scope="module")
def reference(start, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    nav, checkpoint = start
    root = tmp_path_factory.mktemp("reference")
    spec_path = _spec(root / "loop.yaml", nav, checkpoint)
    return spec_path, run_loop(*load_loop(spec_path), root / "out", progress=False)


def test_a_round_collects_expert_corrected_shards_on_training_apartments(start, reference) -> None:
    _, checkpoint = start
    spec_path, report = reference
    tmp_path = spec_path.parent
    row = report["rounds"][0]
    collected = tmp_path / "out/round-00/collected"
    assert row["collected"]["kept_episodes"] >= 1
    manifest = verify(collected, deep=True)
    assert manifest["source"]["kind"] == "given" and manifest["loop"]["round"] == 0
    assert manifest["loop"]["parent_checkpoint"] == str(checkpoint.resolve())
    assert all(seed < 900_000 for seed in manifest["loop"]["scene_seeds"])  # never an evaluation apartment
    rows = datasets.load_dataset(str(collected), split="train", cache_dir=str(tmp_path / "hf"))  # keyed by name
    assert set(rows["actor"]) <= {"policy", "expert"} and "expert" in set(rows["actor"])
    eval_scenes = {r["scene_id"] for r in json.loads((tmp_path / "out/round-00/eval.json").read_text())["episodes"]}
    assert eval_scenes and not eval_scenes & set(rows["scene_id"])
    assert all(int(s.split("-")[1]) < 900_000 for s in set(rows["scene_id"]))
    takeovers = row["collected"]["by_task"]["objectnav"]["takeovers"]
    assert sum(takeovers.values()) == 2  # a random tiny learner is taken over in both episodes
    new = Path(row["checkpoint"])
    assert json.loads((new / "config.json").read_text())["step"] == 4  # 2 steps on from the parent's 2
    assert {d["content_hash"] for d in json.loads((new / "config.json").read_text())["data"]} >= {
        manifest["content_hash"]}
    assert (tmp_path / "out/report.html").read_text().startswith("<!doctype html>")


def kill_and_resume(spec_path: Path, out: Path, marker: str) -> dict:
    """Run the loop in a subprocess, SIGKILL it once `out/marker` exists (while it still runs), rerun the same
    line, and return the rerun's report."""
    env = os.environ | {"PYTHONPATH": str(REPO)}
    line = [sys.executable, "-m", "navdata.cli", "loop", str(spec_path), "--out", str(out), "--quiet"]
    victim = subprocess.Popen(line, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 600
    while not (out / marker).exists():
        assert victim.poll() is None and time.monotonic() < deadline, victim.communicate()
        time.sleep(0.01)
    victim.send_signal(signal.SIGKILL)
    victim.wait()
    assert victim.returncode == -signal.SIGKILL, "the loop finished before it could be killed"
    assert not (out / "report.json").exists()
    rerun = subprocess.run(line, env=env, capture_output=True, text=True, timeout=900)
    assert rerun.returncode == 0, rerun.stderr
    return json.loads((out / "report.json").read_text())


def assert_same_result(report: dict, expected: dict) -> None:
    """The same figures in every round and at the end, and bit-identical final weights."""
    def comparable(r: dict) -> dict:
        return {"rounds": [{k: v for k, v in row.items() if k not in ("checkpoint", "parent_checkpoint")}
                           for row in r["rounds"]], "final": r["final_eval"]["figures"]}

    assert comparable(report) == comparable(expected)
    weights = load_file(str(Path(report["rounds"][-1]["checkpoint"]) / "model.safetensors"))
    reference = load_file(str(Path(expected["rounds"][-1]["checkpoint"]) / "model.safetensors"))
    assert weights.keys() == reference.keys() and all((weights[k] == reference[k]).all() for k in weights)


def test_a_loop_killed_mid_round_resumes_to_the_same_result(reference, tmp_path: Path) -> None:
    spec_path, expected_report = reference
    # killed inside the round, before its collection
    assert_same_result(kill_and_resume(spec_path, tmp_path / "out", "round-00/eval.json"), expected_report)


def test_set_puts_dotted_keys_over_the_spec_and_bad_ones_are_one_line(start, tmp_path: Path) -> None:
    nav, checkpoint = start
    spec_path = _spec(tmp_path / "loop.yaml", nav, checkpoint)
    spec, recipe = load_loop(spec_path, [("collect.mode", "naive"), ("train.rl_lambda", 0.01),
                                         ("labeling.annotator", "privileged_v2")])
    assert (spec.collect.mode, spec.train.rl_lambda, recipe.annotator.name) == ("naive", 0.01, "privileged_v2")
    assert spec.collect.episodes == {"objectnav": 2}  # the rest of the section is the file's
    for bad, message in ((["--set", "collect.mode=sideways"], "collect.mode"),
                         (["--set", "rounds=2", "--set", "rounds.extra=1"], "rounds is given both"),
                         (["--set", "collect.mode"], "expected KEY=VALUE")):  # argparse's: usage, then the line
        proc = subprocess.run([sys.executable, "-m", "navdata.cli", "loop", str(spec_path), "--out",
                               str(tmp_path / "out"), *bad], capture_output=True, text=True, cwd=REPO, timeout=120)
        assert proc.returncode == 2 and message in proc.stderr.strip().splitlines()[-1], proc.stderr
        assert "Traceback" not in proc.stderr and not (tmp_path / "out").exists()
