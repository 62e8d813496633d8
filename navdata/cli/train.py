"""`navdata train` and the `checkpoint` policy of `navdata eval`: the CLI's side of trainers/.

`register(subparsers)` adds `train`; `register_checkpoint_policy()` puts `checkpoint` in sim's policy registry (the
trainer is imported only when such a policy is built); `add_eval_flags` / `policy_options` carry `--checkpoint`.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

from navdata.cli.args import fail, int_within, setting

# What the trainer writes under RUN, logged as the tool's: a fresh run that fails before its first checkpoint removes
# exactly these, and nothing a user put beside them
RUN_FOLDERS = ("checkpoints", "features", "hf_cache", "tokenizer", "tokenizer.tmp")
RUN_FILES = ("run.json", "run.json.tmp", "metrics.jsonl")


def run_train(args: argparse.Namespace) -> int:
    from navdata.fsutil import OutputRefused, claim_output, claim_path
    from navdata.recipe import set_dotted
    from trainers.config import PRESETS, load_config
    from trainers.data import read_manifest
    from trainers.train import train

    if args.config is None and args.preset is None:
        return fail(f"navdata train: give a CONFIG.yaml or --preset ({', '.join(PRESETS)})")
    overrides: dict[str, Any] = {"max_steps": args.max_steps} if args.max_steps else {}
    if args.streaming:
        overrides["streaming"] = True
    for key, value in args.set:
        set_dotted(overrides, key, value)
    cfg = load_config(args.config, args.preset, overrides)  # a bad config: ValueError, one line, exit 2
    for d in args.data:  # before the output is claimed: bad data leaves nothing behind
        read_manifest(d)
    if int(os.environ.get("RANK", "0")) != 0:  # under torchrun rank 0 claims the output; the others wait for it
        train(cfg, args.data, args.out, progress=False)
        return 0
    try:
        owned = claim_output(Path(args.out), "train", subfolders=("checkpoints", "features"))
    except OutputRefused as error:
        return fail(f"navdata train: {error}")
    with owned:
        if owned.record.get("command") != "train":
            return fail(f"navdata train: --out {args.out} holds a navdata {owned.record.get('command')} output, "
                        "not a training run")
        run = Path(args.out)
        for name in RUN_FOLDERS:
            claim_path(run / name, tree_pattern=".*")
        for name in RUN_FILES:
            claim_path(run / name)
        try:
            figures = train(cfg, args.data, args.out, progress=not args.quiet)
        except Exception:
            if owned.fresh and not (run / "checkpoints" / "last").exists():
                owned.discard()  # nothing to resume from: leave the folder as it was found
            raise
    print("  " + "  ".join(f"{k}={v}" for k, v in figures.items()))
    print(f"  checkpoint  {Path(args.out) / 'checkpoints' / 'last'}")
    return 0


def register(sub: Any) -> None:
    tr = sub.add_parser(
        "train", help="train a VLA on navdata build / mix outputs (rerun the same line to resume)",
        description="Train the vision-language-action model of trainers/ on the train split of published shards. "
        "Checkpoints go to OUT/checkpoints/<step>/ with a `last` pointer; rerunning the same command resumes "
        "exactly where the last checkpoint left off.")
    tr.add_argument("config", nargs="?", default=None, help="training config (manifests/train-*.yaml)")
    tr.add_argument("--data", action="append", required=True, metavar="DIR",
                    help="a navdata build or mix output (repeatable)")
    tr.add_argument("--out", required=True, metavar="RUN", help="run folder: checkpoints, metrics, feature cache")
    tr.add_argument("--preset", default=None, choices=("tiny", "compact", "smol", "large"),
                    help="preset (overrides the config's preset: key)")
    tr.add_argument("--max-steps", type=int_within(1), default=None, metavar="N", help="optimizer steps in all")
    tr.add_argument("--streaming", action="store_true",
                    help="read --data as `datasets` streams (as `streaming: true` in the config; needs "
                    "model.cache_features: false)")
    tr.add_argument("--set", type=setting, action="append", default=[], metavar="KEY=VALUE",
                    help="override one config key on top of CONFIG (repeatable; dotted for sections), e.g. "
                    "--set use_memory=false, --set model.hidden_size=384")
    tr.add_argument("--quiet", action="store_true", help="no progress bar")
    tr.set_defaults(handler=run_train)


def _checkpoint_factory(cfg: Any, seed: int, **options: Any) -> Any:
    from trainers.policy import checkpoint_policy

    return checkpoint_policy(cfg, seed, **options)


def register_checkpoint_policy() -> None:
    from sim.policy import register_policy

    register_policy("checkpoint", _checkpoint_factory)


def add_eval_flags(ev: argparse.ArgumentParser) -> None:
    ev.add_argument("--checkpoint", default=None, metavar="DIR",
                    help="with --policy checkpoint: a training checkpoint, e.g. RUN/checkpoints/last")


def policy_options(args: argparse.Namespace) -> dict[str, Any]:
    """Options for the chosen policy's factory."""
    if args.policy == "checkpoint":
        return {"checkpoint": args.checkpoint}
    if args.checkpoint:
        raise ValueError("--checkpoint is only for --policy checkpoint")
    return {}
