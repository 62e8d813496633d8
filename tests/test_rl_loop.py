"""A loop round with the RL term (tiny preset, real sim and torch): the learner samples, its steps reach the
collected shards as RL columns that pass `navdata verify`, and post-training logs the PPO parts."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import datasets
import numpy as np
import pytest
from test_loop import REPO, _spec, assert_same_result, kill_and_resume, start  # noqa: F401  (start: a fixture)

from navdata.loop import load_loop, run_loop
from navdata.manifest import verify

LAMBDA = 0.5  # large, so the RL part visibly moves the logged loss


@pytest.fixture(scope="module")
def rl_round(start, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:  # noqa: F811
    nav, checkpoint = start
    root = tmp_path_factory.mktemp("rl")
    spec_path = _spec(root / "loop.yaml", nav, checkpoint,
                      train={"steps_per_round": 2, "rl_lambda": LAMBDA, "rl_batch_size": 2})
    return root, run_loop(*load_loop(spec_path), root / "out", progress=False)


def test_an_rl_round_killed_in_post_training_resumes_to_the_same_result(rl_round, tmp_path: Path) -> None:
    root, expected = rl_round
    # killed once logp_old is recorded, inside post-training: the rerun must replay to the same weights
    report = kill_and_resume(root / "loop.yaml", tmp_path / "out", "round-00/train/rl_reference.json")
    assert_same_result(report, expected)


def test_collected_shards_carry_the_learners_rl_record_and_verify(rl_round) -> None:
    root, report = rl_round
    collected = root / "out/round-00/collected"
    manifest = verify(collected, deep=True)
    assert manifest["loop"]["learner"]["sampled"] is True
    # a cache of its own: `datasets` keys local folders' caches by folder name, and every round's is `collected`
    rows = datasets.load_dataset(str(collected), split="train", cache_dir=str(root / "hf")).to_pandas()
    policy, expert = rows[rows["actor"] == "policy"], rows[rows["actor"] == "expert"]
    assert len(policy) == report["rounds"][0]["rl"]["steps"] > 0 and len(expert) > 0
    assert policy["rl_log_prob"].notna().all() and policy["rl_return"].notna().all()
    assert expert[["rl_log_prob", "rl_reward", "rl_return", "rl_action"]].isna().all().all()
    drove = np.stack([np.stack(a) for a in policy["rl_action"]])
    label = np.stack([np.stack(t) for t in policy["trajectory"]])
    assert drove.shape == label.shape and not np.allclose(drove, label)  # it drove its sample, learns the label
    for _, episode in policy.groupby("episode_id"):  # gamma 1: each return is the reward plus the next return
        episode = episode.sort_values("step")
        r, g = episode["rl_reward"].to_numpy(), episode["rl_return"].to_numpy()
        assert g[:-1] == pytest.approx(r[:-1] + g[1:], abs=1e-4) and g[-1] == pytest.approx(r[-1], abs=1e-5)


def test_post_training_logs_the_rl_parts_and_mixes_them_by_lambda(rl_round) -> None:
    root, report = rl_round
    lines = [json.loads(x) for x in (root / "out/round-00/train/metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == [3, 4]
    # logp_old is the starting weights' on the published inputs: before the first update every ratio is 1
    assert lines[0]["rl_ratio"] == pytest.approx(1.0, abs=1e-4) and lines[0]["rl_clip_frac"] == 0.0
    rl = report["rounds"][0]["rl"]
    assert rl["rl_rows"] == rl["steps"] and rl["rl_behaviour_gap"] >= 0.0
    assert (root / "out/round-00/train/rl_reference.json").is_file()
    for x in lines:
        assert {"rl_loss", "rl_ratio", "rl_clip_frac", "rl_adv", "sft_loss"} <= x.keys()
        assert x["loss"] == pytest.approx((1 - LAMBDA) * x["sft_loss"] + LAMBDA * x["rl_loss"], abs=1e-4)
        assert 0.0 <= x["rl_clip_frac"] <= 1.0
    assert report["rounds"][0]["rl"]["rl_loss"] == pytest.approx(np.mean([x["rl_loss"] for x in lines]), abs=1e-4)
    config = json.loads((Path(report["rounds"][0]["checkpoint"]) / "config.json").read_text())
    assert config["train_config"]["rl"]["lam"] == LAMBDA


def test_the_kl_penalty_is_against_the_loops_starting_checkpoint(start, tmp_path: Path) -> None:  # noqa: F811
    nav, checkpoint = start
    spec_path = _spec(tmp_path / "loop.yaml", nav, checkpoint, rounds=2,
                      train={"steps_per_round": 2, "rl_lambda": LAMBDA, "rl_batch_size": 2, "rl_kl": 0.1})
    report = run_loop(*load_loop(spec_path), tmp_path / "out", progress=False)
    figures = []
    for r in (0, 1):
        saved = json.loads((tmp_path / f"out/round-0{r}/train/rl_reference.json").read_text())
        old, ref = np.array(saved["old_log_prob"]), np.array(saved["ref_log_prob"])  # (rows, coordinates)
        assert old.ndim == 2 and old.shape == ref.shape and old.shape[1] % 3 == 0  # (x, y, theta) per waypoint
        k1 = (old - ref).sum(1)
        assert report["rounds"][r]["rl"]["rl_kl"] == pytest.approx(k1.mean(), abs=1e-4)
        figures.append(np.abs(k1).max())
        config = json.loads((Path(report["rounds"][r]["checkpoint"]) / "config.json").read_text())
        assert config["train_config"]["rl"]["kl"] == 0.1
        assert Path(config["train_config"]["rl"]["reference"]) == checkpoint.resolve()
    # round 0 starts from the reference itself (k1 = 0); round 1 from weights post-trained away from it
    assert figures[0] < 1e-3 < figures[1]


@pytest.mark.parametrize(("train", "collect", "message"), [
    ({"rl_lambda": 1.5}, {}, "rl_lambda: must be in [0, 1]"),
    ({"rl_lambda": 0.01, "rl_clip": 0.0}, {}, "rl_clip: must be in (0, 1)"),
    ({"rl_lambda": 0.01, "rl_kl": -0.5}, {}, "rl_kl: must be >= 0"),
    ({"rl_lambda": 0.01}, {"mode": "expert"}, "needs collect.mode hybrid or naive"),
    ({}, {"rewards": {"gamma": 2.0}}, "gamma: must be in [0, 1]"),
])
def test_bad_rl_settings_are_one_line_and_exit_2(start, tmp_path: Path, train: dict, collect: dict,  # noqa: F811
                                                 message: str) -> None:
    nav, checkpoint = start
    spec_path = _spec(tmp_path / "loop.yaml", nav, checkpoint, train={"steps_per_round": 2, **train},
                      collect={"mode": "hybrid", "episodes": {"objectnav": 1}, **collect})
    proc = subprocess.run([sys.executable, "-m", "navdata.cli", "loop", str(spec_path), "--out",
                           str(tmp_path / "out"), "--quiet"], capture_output=True, text=True, cwd=REPO, timeout=300)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert message in proc.stderr
