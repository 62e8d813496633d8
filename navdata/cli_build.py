"""The `build` and `verify` subcommands; `register(subparsers)` adds them to the `navdata` CLI.

Errors a user can cause (a bad recipe, a missing file, a refused output directory) print one line on stderr
and exit with code 2; a verify mismatch exits with code 1.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from navdata.build import BuildRefused, build, summary_table
from navdata.manifest import VerifyError, verify
from navdata.recipe import RecipeError, load_recipe

USER_ERROR, VERIFY_FAILED = 2, 1


def _fail(message: str, code: int = USER_ERROR) -> int:
    print(message, file=sys.stderr)
    return code


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError("must be >= 1")
    return value


def run_build(args: argparse.Namespace) -> int:
    try:
        recipe = load_recipe(args.recipe)
        if args.limit_episodes is not None:
            recipe = dataclasses.replace(recipe, limit_episodes=args.limit_episodes)
        outcome = build(recipe, Path(args.out), workers=args.workers, overwrite=args.overwrite,
                        progress=not args.quiet)
    except RecipeError as error:
        return _fail(f"recipe error: {error}")
    except BuildRefused as error:
        return _fail(f"build refused: {error}")
    if outcome.already_complete:
        print(f"{args.out}: already built from this recipe; nothing to do (check it with `navdata verify`).")
    elif outcome.units_resumed:
        print(f"resumed: {outcome.units_resumed} finished units reused, {outcome.units_run} run")
    print(summary_table(outcome.manifest))
    return 0


def run_verify(args: argparse.Namespace) -> int:
    try:
        manifest = verify(Path(args.dir))
    except VerifyError as error:
        return _fail(f"verify failed: {error}", VERIFY_FAILED)
    data = manifest["dataset"]
    print(f"{args.dir}: ok ({data['steps']} steps, {len(manifest['files']['data'])} shards, "
          f"content hash {manifest['content_hash'][:16]})")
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
    build_parser.add_argument("--workers", type=_positive, default=1,
                              help="local worker processes rendering work units in parallel (default 1)")
    build_parser.add_argument("--limit-episodes", type=_positive, default=None, metavar="N",
                              help="build at most N episodes, spread over the recipe's units (changes the hash)")
    build_parser.add_argument("--overwrite", action="store_true",
                              help="replace a build of a different recipe in --out")
    build_parser.add_argument("--quiet", action="store_true", help="no progress bars")
    build_parser.set_defaults(handler=run_build)

    verify_parser = subparsers.add_parser(
        "verify",
        help="recompute a build's manifest and check it",
        description="Recompute hashes, row counts, per-stage counts, drops and layout invariants of a build; "
        "exit 1 naming the first mismatch.",
    )
    verify_parser.add_argument("dir", help="a build's output directory")
    verify_parser.set_defaults(handler=run_verify)
