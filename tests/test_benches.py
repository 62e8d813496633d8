"""The simulator benches still run against the code they measure and print the figures the README quotes (their
rates are not judged here: performance targets live in the benches themselves)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "bench"))


def _last_json(*args: str) -> dict:
    done = subprocess.run([sys.executable, *args], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_visibility_pass_cost_prices_each_setting_in_place():
    out = _last_json("bench/visibility_pass_cost.py", "--scenes", "1", "--episodes", "1")
    assert out["frames"] > 20
    assert set(out["us_per_pass"]) == {"merged:144", "occlusion:full"}
    assert all(us > 0 for us in out["us_per_pass"].values())


def test_visibility_agreement_compares_candidates_with_full_resolution_segmentation():
    out = _last_json("bench/visibility_agreement.py", "--scenes", "1", "--episodes", "1", "--resolution", "64",
                     "--candidates", "occlusion", "rays:8")
    occlusion, rays = out["candidates"]["occlusion:full"], out["candidates"]["rays:8"]
    assert occlusion["frames"] == rays["frames"] > 20
    assert occlusion["pair_agreement"] >= 0.98 > rays["pair_agreement"]  # the bench tells a setting that loses facts


def test_sim_throughput_reports_rgb_visibility_and_rollout_rates():
    # the bench exits non-zero if a replayed frame differs from its rollout's: the replay renders the same frames
    out = _last_json("bench/sim_throughput.py", "--frames", "20", "--episodes", "1", "--resolution", "64")
    assert out["visibility"] == {"method": "occlusion", "resolution": None}
    rates = out["per_cpu_second"]
    assert rates["rgb_fps"] > 0 and rates["rgb_visibility_fps"] > 0 and rates["rollout_steps_per_s"] > 0
    assert rates["rgb_own_frames_fps"] > 0 and rates["rgb_camera_poses_fps"] > 0
    assert 0 < out["rollout_vs_rgb"] < 5 and 0 < out["rollout_vs_rgb_camera_poses"] < 5 and out["rollout_steps"] > 0


def test_frame_replay_renders_an_episodes_own_frames_and_stops_on_any_other():
    """The replay both ratio benches compare with renders the very frames a rollout stored, its people placed step
    by step, and a replay that drew anything else stops the bench instead of timing other frames."""
    from sim_throughput import FrameReplay

    from sim.rollout import RolloutConfig, Scene, make_specs, release_scenes, rollout_episodes

    cfg = RolloutConfig(width=64, height=64)
    episode = list(rollout_episodes(3, "track", 1, seed=0, rollout=cfg))[0]
    release_scenes()
    scene = Scene.build(3, rollout=cfg)
    try:
        replay = FrameReplay(scene.world, [episode.start])
        replay.add(scene.world, make_specs(scene, "track", 1, 0, cfg))
        assert replay.after(episode) > 0 and episode.info["people"]
        assert replay.own_frames == replay.pose_frames == len(episode.steps) > 1
        episode.steps[-1].rgb[0, 0, 0] ^= 1
        with pytest.raises(SystemExit, match="other frames"):
            replay.after(episode)
    finally:
        scene.close()


def test_pipeline_throughput_builds_real_units_beside_raw_rgb():
    out = _last_json("bench/pipeline_throughput.py", "--recipe", "manifests/mini.yaml", "--frames", "20")
    assert out["steps"] > 0 and out["units"] >= 1
    assert out["per_cpu_second"]["build_steps_per_s"] > 0 and 0 < out["build_vs_rgb"] < 5
    assert 0 < out["rollout_vs_rgb"] < 5 and 0 < out["build_vs_rgb_camera_poses"] < 5


@pytest.mark.parametrize("args", [["bench/visibility_pass_cost.py", "--scenes", "0"],
                                  ["bench/sim_throughput.py", "--visibility", "occlusion:96"]])
def test_benches_refuse_bad_arguments_in_one_line(args):
    done = subprocess.run([sys.executable, *args], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert done.stderr.strip().splitlines()[-1].startswith(("usage:", Path(args[0]).name))
