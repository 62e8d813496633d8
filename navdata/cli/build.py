"""The `build` and `verify` subcommands; `register(subparsers)` adds them to the `navdata` CLI.

Failures become one line and an exit code by the table in `navdata.cli.errors`: a bad recipe or a refused output
is 2, annotator failures past the error budget 3 (rerun to resume), a unit that raised (its traceback kept under
.work/errors/) or whose workers kept dying 4, a verify mismatch 1.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from navdata.build import build
from navdata.cli.args import VERIFY_FAILED, int_within
from navdata.cli.args import fail as _fail
from navdata.cli.errors import reported
from navdata.execution.executors import EXECUTORS, make_executor
from navdata.manifest import summary_table, verify
from navdata.recipe import load_recipe


@reported("build")
def run_build(args: argparse.Namespace) -> int:
    if args.ray_address is not None and args.executor != "ray":
        return _fail("--ray-address needs --executor ray")
    recipe = load_recipe(args.recipe)
    if args.limit_episodes is not None:
        recipe = dataclasses.replace(recipe, limit_episodes=args.limit_episodes)
    executor = make_executor(args.workers, args.executor, args.ray_address)
    outcome = build(recipe, Path(args.out), executor=executor, overwrite=args.overwrite, progress=not args.quiet)
    if outcome.already_complete:
        print(f"{args.out}: already built from this recipe; nothing to do (check it with `navdata verify`).")
    elif outcome.units_resumed:
        print(f"resumed: {outcome.units_resumed} finished units reused, {outcome.units_run} run")
    print(summary_table(outcome.manifest))
    return 0


@reported("verify")
def run_verify(args: argparse.Namespace) -> int:
    from navdata.mix import MIX_FORMAT, verify_mix

    out = Path(args.dir)
    try:
        is_mix = json.loads((out / "manifest.json").read_text()).get("format") == MIX_FORMAT
    except (OSError, ValueError, AttributeError):
        is_mix = False  # verify names what is wrong with it
    try:
        manifest = verify_mix(out, args.deep) if is_mix else verify(out, args.deep)
    except (KeyError, TypeError) as error:
        return _fail(f"verify failed: manifest.json lacks or mistypes {error}", VERIFY_FAILED)
    data = manifest["dataset"]
    rows = f"{data['rows']} rows" if is_mix else f"{data['steps']} steps"
    deep = ", every row checked" if args.deep else ""
    print(f"{args.dir}: ok ({rows}, {len(manifest['files']['data'])} shards, "
          f"content hash {manifest['content_hash'][:16]}{deep})")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    build_parser = subparsers.add_parser(
        "build",
        help="build a dataset from a recipe",
        description="Roll out experts, select think steps, annotate, filter, and write Hugging Face Parquet "
        "shards plus manifest.json. Rerunning the same command resumes an interrupted build.",
    )
    build_parser.add_argument("recipe", help="recipe YAML, e.g. manifests/mini.yaml")
    build_parser.add_argument("--out", required=True, help="output directory (everything is written inside it)")
    build_parser.add_argument("--executor", choices=EXECUTORS, default="local",
                              help="local: worker processes on this machine (default); ray: tasks on a Ray cluster")
    build_parser.add_argument("--workers", type=int_within(1), default=None,
                              help="work units run in parallel (default: 1 for local, every CPU of the Ray cluster)")
    build_parser.add_argument("--ray-address", default=None, metavar="auto|HOST:PORT",
                              help="join this Ray cluster (default: RAY_ADDRESS, else start a local one for the build)")
    build_parser.add_argument("--limit-episodes", type=int_within(1), default=None, metavar="N",
                              help="build at most N episodes, spread over the recipe's units (changes the hash)")
    build_parser.add_argument("--overwrite", action="store_true",
                              help="replace a build of a different recipe in --out")
    build_parser.add_argument("--quiet", action="store_true", help="no progress bars")
    build_parser.set_defaults(handler=run_build)

    verify_parser = subparsers.add_parser(
        "verify",
        help="recompute a build's (or a mix's) manifest and check it",
        description="Recompute hashes, row counts, per-stage counts, drops and layout invariants of a build or a "
        "mix; exit 1 naming the first mismatch. --deep also re-reads every row: think rows carry a chain of "
        "thought, a summary and a target built from them, other rows are exactly <think_off>, trajectories have "
        "the horizon's shape, memory holds only earlier summaries, nothing follows an episode's stop.",
    )
    verify_parser.add_argument("dir", help="a build's or mix's output directory")
    verify_parser.add_argument("--deep", action="store_true", help="also check every row's invariants")
    verify_parser.set_defaults(handler=run_verify)
