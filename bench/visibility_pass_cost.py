"""What each visibility setting's pass costs in place: right after an RGB frame, settings rotating frame by frame.

Settings a few per cent of a step apart cannot be told apart by separate runs of the throughput benches on a shared
VM (one run's build / raw RGB spreads over 0.40-0.55), nor reliably by rollouts alternating episode by episode
(+-5 %). Here every step of every task's expert episodes in --scenes apartments is rendered once per setting, each
time as a rollout renders it (its RGB frame, then the setting's label pass over the same state, so the pass runs
with the caches the RGB pass left), the settings in rotating order; only the label passes are timed. Prints each
setting's CPU microseconds per pass and its difference from the first, then a JSON line.

    python bench/visibility_pass_cost.py [--settings merged:144 occlusion] [--scenes 2] [--first-scene 1]
                                         [--episodes 2] [--explore-share 0.5]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from visibility_agreement import candidate  # noqa: E402  (it imports sim first, which picks the GL backend)

from sim.layout import SceneConfig  # noqa: E402
from sim.records import TASKS  # noqa: E402
from sim.rollout import RolloutConfig, Scene, make_specs, place_people, run_expert, stage_people  # noqa: E402


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--settings", type=candidate, nargs="+", default=[candidate("merged:144"), candidate("occlusion")],
                   help="visibility settings to compare, METHOD[:RESOLUTION] (default merged:144 occlusion)")
    p.add_argument("--scenes", type=int, default=2, help="apartments (default 2)")
    p.add_argument("--first-scene", type=int, default=1, help="seed of the first apartment (default 1)")
    p.add_argument("--episodes", type=int, default=2, help="expert episodes per task and apartment (default 2)")
    p.add_argument("--explore-share", type=float, default=0.5, help="goal episodes the exploring expert drives")
    args = p.parse_args(argv)
    if args.scenes < 1 or args.episodes < 1 or args.first_scene < 0 or not 0 <= args.explore_share <= 1:
        p.error("--scenes and --episodes must be >= 1, --first-scene >= 0, --explore-share within [0, 1]")
    cfg = RolloutConfig(explore_share=args.explore_share)
    settings = list(dict.fromkeys(args.settings))
    cpu = dict.fromkeys(settings, 0.0)
    frames = 0
    for seed in range(args.first_scene, args.first_scene + args.scenes):
        scene = Scene.build(seed, SceneConfig(3, 8), cfg)
        world = scene.world
        try:
            specs = [spec for task in TASKS for spec in make_specs(scene, task, args.episodes, seed, cfg)]
            steps = [(spec, k, s.pose) for spec in specs for k, s in enumerate(run_expert(scene, spec, cfg).steps)]
            for setting in settings:  # each setting's pass is made before the timing
                world.render(steps[0][2], segmentation=False)
                world.fractions(setting)
            for n, (spec, k, pose) in enumerate(steps):
                stage_people(world, spec)
                place_people(world, spec, k)
                for setting in settings[n % len(settings):] + settings[:n % len(settings)]:
                    world.render(pose, segmentation=False)
                    start = time.process_time()
                    world.fractions(setting)
                    cpu[setting] += time.process_time() - start
            frames += len(steps)
        finally:
            scene.close()
    names = {s: f"{s.method}:{s.resolution or 'full'}" for s in settings}
    per_pass = {s: 1e6 * cpu[s] / frames for s in settings}
    first = settings[0]
    print(f"{frames} expert steps in {args.scenes} apartments from seed {args.first_scene} "
          f"({args.episodes} episodes per task each, explore share {args.explore_share}), 224x224")
    print(f"{'setting':<22}{'us a pass':>12}{'vs first':>12}")
    for s in settings:
        print(f"{names[s]:<22}{per_pass[s]:>12.0f}{per_pass[s] - per_pass[first]:>+10.0f} us")
    result = {"frames": frames, "us_per_pass": {names[s]: round(per_pass[s], 1) for s in settings},
              "scenes": args.scenes, "first_scene": args.first_scene, "episodes": args.episodes,
              "explore_share": args.explore_share}
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
