"""`navdata loop`: rounds of evaluate -> collect (expert takeovers, DAgger labels) -> build -> post-train."""

from __future__ import annotations

import argparse
from pathlib import Path

from navdata.cli.args import setting
from navdata.cli.errors import reported


@reported("loop", spec="loop")
def run_loop_command(args: argparse.Namespace) -> int:
    from navdata.loop import load_loop, run_loop

    spec, recipe = load_loop(args.loop, args.set)
    report = run_loop(spec, recipe, Path(args.out).resolve(), progress=not args.quiet)
    for row in report["rounds"]:
        print(f"  round {row['round']}: {_figures(row['eval'])}  kept {row['collected']['kept_episodes']} episodes")
        if row.get("rl"):
            print("           RL term: " + "  ".join(f"{k}={v:g}" for k, v in row["rl"].items()))
    print(f"  final:   {_figures(report['final_eval']['figures'])}")
    print(f"  report   {Path(args.out) / 'report.html'}")
    return 0


def _figures(by_task: dict) -> str:
    return "  ".join(f"{task} " + " ".join(f"{k}={v:.3f}" for k, v in f.items() if k != "episodes")
                     for task, f in by_task.items())


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "loop", help="close the loop: evaluate a checkpoint, collect expert-corrected episodes, post-train, repeat",
        description="Each round evaluates the current checkpoint on the evaluation apartments, collects episodes on "
        "training apartments (hybrid: the expert takes over when the learner is stuck, oscillates, fails or times "
        "out; naive; or expert only), builds them into shards with expert (DAgger) labels, and post-trains on the "
        "original shards plus the collected ones. Rerun the same command to resume.")
    parser.add_argument("loop", help="loop spec YAML, e.g. manifests/loop-compact.yaml")
    parser.add_argument("--out", required=True, help="loop folder: one round-NN/ per round, report.json/.html")
    parser.add_argument("--set", type=setting, action="append", default=[], metavar="KEY=VALUE",
                        help="override one spec key on top of LOOP (repeatable; dotted for sections; recorded in "
                        "DIR/loop.json), e.g. --set collect.mode=naive --set train.rl_lambda=0.01")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.set_defaults(handler=run_loop_command)
