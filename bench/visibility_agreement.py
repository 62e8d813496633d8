"""Cheap visibility against full-resolution segmentation: agreement of the facts, and the cost per frame.

Runs every task's expert episodes in --scenes apartments on the reference (the segmentation pass at the frame's
own size) and measures each rendered frame with every candidate setting too (`sim.visibility_check`): the share
of (frame, instance) pairs above the visibility threshold in either on which both agree (target >= 0.98), the
share of frames whose goal-visible flag agrees (target >= 0.99), and each candidate's CPU milliseconds per frame
beside the RGB frame's own.

    python bench/visibility_agreement.py [--scenes 3] [--first-scene 0] [--episodes 4] [--resolution 224]
                                         [--explore-share 0.5] [--candidates occlusion merged:144 ...]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import sim  # noqa: E402, F401  (first: picks the headless GL backend before MuJoCo loads)
from sim.layout import SceneConfig  # noqa: E402
from sim.records import Pose  # noqa: E402
from sim.rollout import RolloutConfig, Scene  # noqa: E402
from sim.visibility import VisibilityConfig  # noqa: E402
from sim.visibility_check import measure_agreement  # noqa: E402

TARGETS = {"pair_agreement": 0.98, "goal_agreement": 0.99}
DEFAULT_CANDIDATES = ("occlusion", "merged:144", "merged:128", "segmentation:128", "rays:32")


def candidate(text: str) -> VisibilityConfig:
    method, _, resolution = text.partition(":")
    try:
        return VisibilityConfig(method, int(resolution) if resolution else None)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def rgb_ms(cfg: RolloutConfig, seed: int, frames: int = 200) -> float:
    """CPU milliseconds of one RGB frame alone, for scale."""
    scene = Scene.build(seed, SceneConfig(3, 8), cfg)
    try:
        room = scene.layout.rooms[0].rect
        poses = [Pose(room.center[0], room.center[1], 0.1 * k) for k in range(63)]
        for pose in poses[:5]:
            scene.world.render(pose, segmentation=False)
        started = time.process_time()
        for k in range(frames):
            scene.world.render(poses[k % len(poses)], segmentation=False)
        return 1e3 * (time.process_time() - started) / frames
    finally:
        scene.close()


def main() -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", type=int, default=3, help="apartments (default 3)")
    p.add_argument("--first-scene", type=int, default=0, help="seed of the first apartment (default 0)")
    p.add_argument("--episodes", type=int, default=4, help="expert episodes per task and apartment (default 4)")
    p.add_argument("--resolution", type=int, default=224, help="square frame size (default 224)")
    p.add_argument("--explore-share", type=float, default=0.5,
                   help="goal episodes driven by the exploring expert (default 0.5, as the mini recipe)")
    p.add_argument("--candidates", type=candidate, nargs="+", default=[candidate(c) for c in DEFAULT_CANDIDATES])
    args = p.parse_args()
    cfg = RolloutConfig(width=args.resolution, height=args.resolution, explore_share=args.explore_share)
    seeds = range(args.first_scene, args.first_scene + args.scenes)
    results = measure_agreement(seeds, args.episodes, args.candidates, cfg, SceneConfig(3, 8))
    rgb = rgb_ms(cfg, 0)
    print(f"{results[0].frames} frames, {args.scenes} apartments x 4 tasks x {args.episodes} episodes, "
          f"{args.resolution}x{args.resolution}, threshold {cfg.visible_fraction:.3f}; RGB frame {rgb:.2f} ms")
    print(f"{'candidate':<20}{'pairs':>7}{'pair agr.':>11}{'goal agr.':>11}{'ms/frame':>10}{'x RGB':>8}")
    rows = {}
    for config, result in zip(args.candidates, results, strict=True):
        name = f"{config.method}:{config.resolution or 'full'}"
        row = result.as_dict() | {"vs_rgb_frame": round(result.seconds / result.frames / (rgb / 1e3), 3)}
        rows[name] = row
        ok = row["pair_agreement"] >= TARGETS["pair_agreement"] and row["goal_agreement"] >= TARGETS["goal_agreement"]
        print(f"{name:<20}{row['pairs']:>7}{row['pair_agreement']:>11.4f}{row['goal_agreement']:>11.4f}"
              f"{row['ms_per_frame']:>10.3f}{row['vs_rgb_frame']:>8.2f}{'' if ok else '  misses'}")
    out = {"frames": results[0].frames, "resolution": args.resolution, "threshold": cfg.visible_fraction,
           "rgb_ms_per_frame": round(rgb, 3), "targets": TARGETS, "candidates": rows}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
