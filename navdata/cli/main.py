"""`navdata`: build Nav-AdaCoT-style datasets, evaluate policies in closed loop, and draw scenes.

Errors a user can cause print one line on stderr and exit 2; `--debug` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from tqdm import tqdm

from navdata.cli.args import IO_FAILED, USER_ERROR, int_within, os_error_line

_positive, _seed, _resolution = int_within(1), int_within(0), int_within(16, 2048)



def _rooms(text: str) -> tuple[int, int]:
    lo, _, hi = text.partition("-")
    try:
        return int(lo), int(hi or lo)
    except ValueError:
        raise argparse.ArgumentTypeError("expected N or MIN-MAX, e.g. 3-8") from None


def _scene_config(args: argparse.Namespace):
    """The apartment generator settings from the shared scene flags (SceneConfig validates them)."""
    from sim.layout import SceneConfig

    return SceneConfig(min_rooms=args.rooms[0], max_rooms=args.rooms[1], room_min_size=args.room_min_size,
                       room_max_size=args.room_max_size)


def _add_scene_flags(parser: argparse.ArgumentParser) -> None:
    from sim.layout import SceneConfig

    d = SceneConfig()
    parser.add_argument("--rooms", type=_rooms, default=(d.min_rooms, d.max_rooms), metavar="MIN-MAX",
                        help=f"rooms per apartment (default {d.min_rooms}-{d.max_rooms})")
    parser.add_argument("--room-min-size", type=float, default=d.room_min_size, metavar="M",
                        help=f"shortest room side in metres (default {d.room_min_size})")
    parser.add_argument("--room-max-size", type=float, default=d.room_max_size, metavar="M",
                        help=f"longest room side in metres (default {d.room_max_size})")


def _table(rows: list[tuple[str, str]]) -> str:
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k.ljust(width)}  {v}" for k, v in rows)


def run_eval(args: argparse.Namespace) -> int:
    from navdata.cli.train import policy_options
    from navdata.fsutil import write_json_atomic
    from sim.evaluate import Evaluator, aggregate, result_records
    from sim.policy import make_policy
    from sim.rollout import RolloutConfig

    if args.out:  # refuse a bad destination before the episodes are run, not after
        out = Path(args.out)
        if out.is_dir():
            raise ValueError(f"--out {args.out}: is a directory")
        if not out.resolve().parent.is_dir():
            raise ValueError(f"--out {args.out}: output directory does not exist: {out.resolve().parent}")
    cfg = RolloutConfig(camera=args.camera, width=args.resolution, height=args.resolution,
                        max_steps=args.max_steps)
    evaluator = Evaluator(cfg, _scene_config(args))  # validates the flags before any work starts
    policy = make_policy(args.policy, cfg, args.seed, **policy_options(args))
    started = time.perf_counter()
    with tqdm(total=args.episodes, desc=f"eval {args.policy} on {args.task}", unit="ep",
              disable=args.quiet) as bar:
        results = evaluator.run(policy, args.task, args.episodes, args.seed, task_split=args.split,
                                progress=lambda r: bar.update(1))
    figures = aggregate(results)
    elapsed = time.perf_counter() - started
    record = {"policy": args.policy, "task": args.task, "split": args.split, "seed": args.seed,
              "camera": args.camera, "resolution": args.resolution, "max_steps": args.max_steps,
              "aggregate": figures,
              "episodes": result_records(results), "seconds": round(elapsed, 2)}
    if hasattr(policy, "summary"):  # a learned policy's own figures (inference time, think rate)
        record["policy_stats"] = policy.summary()
    if args.out:
        write_json_atomic(Path(args.out), record)
    rows = [("policy", args.policy), ("task", args.task + (f" / {args.split}" if args.split else "")),
            ("episodes", str(figures["episodes"]))]
    rows += [(k, f"{v:.3f}") for k, v in figures.items() if k != "episodes"]
    steps = sum(r.steps for r in results)
    rows += [("steps", str(steps)), ("time", f"{elapsed:.1f} s ({steps / elapsed:.1f} steps/s)")]
    if args.out:
        rows.append(("results", args.out))
    print(_table(rows))
    return 0


def run_render_scene(args: argparse.Namespace) -> int:
    from sim.scene_sheet import render_scene_sheet

    summary = render_scene_sheet(args.seed, args.out, task=args.task, frames=args.frames,
                                 resolution=args.resolution, scene=_scene_config(args))
    print(_table([(k, str(v)) for k, v in summary.items()]))
    return 0


def build_parser() -> argparse.ArgumentParser:
    from navdata.cli.audit import register as register_audit_command
    from navdata.cli.build import register as register_build_commands
    from navdata.cli.data import register as register_data_commands
    from navdata.cli.loop import register as register_loop_command
    from navdata.cli.train import add_eval_flags, register_checkpoint_policy
    from navdata.cli.train import register as register_train_command
    from sim.config import RolloutConfig
    from sim.mjcf import CAMERA_PRESETS
    from sim.policy import POLICIES
    from sim.records import TASK_SPLITS, TASKS

    parser = argparse.ArgumentParser(
        prog="navdata",
        description="Build Nav-AdaCoT-style navigation datasets with adaptive chain-of-thought from procedural "
        "MuJoCo apartments, evaluate policies in closed loop, and draw scenes.",
    )
    parser.add_argument("--debug", action="store_true", help="show full tracebacks for errors")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    register_build_commands(sub)
    register_audit_command(sub)
    register_data_commands(sub)
    register_loop_command(sub)
    register_train_command(sub)
    register_checkpoint_policy()

    ev = sub.add_parser(
        "eval", help="run a policy in closed loop and report SR/SPL (goal tasks) or SR/TR/CR (tracking)",
        description="Closed-loop evaluation: the policy sees egocentric frames and the instruction and answers "
        "with robot-frame waypoints and a stop flag; an NMPC tracks them in the simulator. Episodes come from "
        "evaluation apartments (scene seeds 900000+), 4 per apartment.")
    ev.add_argument("--policy", choices=POLICIES.names(), default="expert", help="built-in policy (default expert)")
    ev.add_argument("--task", choices=TASKS, required=True, help="benchmark task")
    split_names = sorted({s for splits in TASK_SPLITS.values() for s in splits if s})
    ev.add_argument("--split", choices=split_names, default=None,
                    help="task split: ovon seen/synonym/unseen, track stt/dt/at (default: drawn per episode)")
    ev.add_argument("--episodes", type=_positive, default=20, help="number of episodes (default 20)")
    ev.add_argument("--seed", type=_seed, default=0, help="seed for apartments and episodes (default 0)")
    ev.add_argument("--camera", choices=tuple(CAMERA_PRESETS), default="habitat", help="camera preset")
    ev.add_argument("--resolution", type=_resolution, default=224, help="square frame size in pixels")
    ev.add_argument("--out", default=None, help="write per-episode records and aggregates to this JSON file")
    ev.add_argument("--max-steps", type=_positive, default=RolloutConfig.max_steps, metavar="N",
                    help="goal tasks: step cap per episode, at most the benchmark's "
                    f"(default {RolloutConfig.max_steps}; tracking keeps its own cap); a lower cap makes failing "
                    "learners cheaper to evaluate and changes only episodes that reach it")
    ev.add_argument("--quiet", action="store_true", help="no progress bar")
    add_eval_flags(ev)
    _add_scene_flags(ev)
    ev.set_defaults(handler=run_eval)

    rs = sub.add_parser(
        "render-scene", help="draw an apartment: top-down map with an expert path beside egocentric frames",
        description="Write a PNG: the apartment's plan (rooms, labelled furniture, doorways) with one expert "
        "episode's path, beside frames the robot saw along it.")
    rs.add_argument("--seed", type=_seed, required=True, help="apartment seed")
    rs.add_argument("--out", required=True, help="PNG file to write")
    rs.add_argument("--task", choices=TASKS, default="objectnav", help="whose expert path to draw")
    rs.add_argument("--frames", type=_positive, default=6, help="egocentric frames in the strip (default 6)")
    rs.add_argument("--resolution", type=_resolution, default=224, help="frame size in pixels")
    _add_scene_flags(rs)
    rs.set_defaults(handler=run_render_scene)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "eval" and args.split:
        from sim.records import TASK_SPLITS

        if args.split not in TASK_SPLITS[args.task]:
            parser.error(f"--split {args.split} is not a split of {args.task} "
                         f"(choose from {', '.join(s for s in TASK_SPLITS[args.task] if s) or 'none'})")
    try:
        return int(args.handler(args) or 0)
    except KeyboardInterrupt:
        print("navdata: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `navdata build ... | head`: the reader left; say so once, quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        print(f"navdata {args.command}: output pipe closed", file=sys.stderr)
        return IO_FAILED
    except (ValueError, FileNotFoundError, NotADirectoryError, PermissionError, json.JSONDecodeError) as error:
        if args.debug:
            raise
        print(f"navdata {args.command}: error: {error}", file=sys.stderr)
        return USER_ERROR
    except OSError as error:  # a full disk, a read-only folder: what was finished stays, a rerun resumes
        if args.debug:
            raise
        print(f"navdata {args.command}: error: {os_error_line(error)}", file=sys.stderr)
        return IO_FAILED

