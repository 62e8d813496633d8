"""The `mix` and `ingest-rosbag` subcommands; `register(subparsers)` adds them to the `navdata` CLI.

Failures become one line and an exit code by the table in `navdata.cli.errors` (a bad MIX.yaml, a missing source,
an unreadable bag, a refused output, an annotator that cannot work: 2); nothing complete-looking is left behind.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from navdata.cli.args import int_within, positive_float, ratio
from navdata.cli.errors import reported
from navdata.recipe import ThinkSpec, TrajectorySpec


@reported("mix", spec="mix")
def run_mix(args: argparse.Namespace) -> int:
    from navdata.mix import load_mix, mix

    manifest = mix(load_mix(args.mix), Path(args.out), overwrite=args.overwrite).manifest
    width = max(len(s["name"]) for s in manifest["sources"])
    for s in manifest["sources"]:
        requested = "" if s["ratio_requested"] is None else f" (asked {s['ratio_requested']:.3f})"
        dropped = sum(s["dropped"].values())
        print(f"  {s['name'].ljust(width)}  {s['kind']:<8} {s['rows_drawn']:>7} rows  share {s['ratio_achieved']:.3f}"
              f"{requested}  dropped {dropped}  hash {s['content_hash'][:12]}")
    print(f"{args.out}: {manifest['dataset']['rows']} rows in {len(manifest['files']['data'])} shards, content hash "
          f"{manifest['content_hash'][:16]}")
    return 0


@reported("ingest")
def run_ingest(args: argparse.Namespace) -> int:
    from navdata.manifest import summary_table
    from navdata.sources.rosbag import DEFAULT_FILTERS, IngestOptions, ingest, parse_option_pairs

    options = IngestOptions(
        image_topic=args.image_topic, odom_topic=args.odom_topic, instruction=args.instruction, task=args.task,
        goal=args.goal, goal_image=Path(args.goal_image) if args.goal_image else None,
        annotator=args.annotator, annotator_options=parse_option_pairs(args.annotator_option),
        filters=tuple(args.filter) if args.filter else DEFAULT_FILTERS, name=args.name, seed=args.seed,
        step_spacing=args.step_spacing, turn_step_deg=args.turn_step_deg, horizon=args.horizon,
        target_ratio=args.target_ratio, max_side=args.max_side,
    )
    manifest = ingest([Path(b) for b in args.bags], Path(args.out), options, overwrite=args.overwrite,
                      progress=not args.quiet)
    print(summary_table(manifest))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    mix_parser = subparsers.add_parser(
        "mix", help="mix built nav datasets with open-world video QA into one dataset",
        description="Convert video QA sources (LLaVA-Video-178K, Video-R1, ScanQA) and draw from them and from "
        "navdata builds by ratios or caps with a seed; write mixed Parquet shards in one schema, a drop ledger and "
        "a manifest with every source's content hash and the ratios achieved.")
    mix_parser.add_argument("mix", help="mix spec YAML, e.g. manifests/mix-example.yaml")
    mix_parser.add_argument("--out", required=True, help="output directory (everything is written inside it)")
    mix_parser.add_argument("--overwrite", action="store_true", help="replace what an earlier mix wrote in --out")
    mix_parser.set_defaults(handler=run_mix)

    ingest_parser = subparsers.add_parser(
        "ingest-rosbag", help="turn ROS1/ROS2 robot logs into annotated step shards",
        description="Read camera frames and odometry from ROS bags (one episode per bag), label each step with the "
        "path actually driven, then run the build's think selection, VLM annotation, filters and shard writing.")
    ingest_parser.add_argument("bags", nargs="+", metavar="BAG", help="ROS1 .bag files or ROS2 bag folders")
    ingest_parser.add_argument("--out", required=True, help="output directory (everything is written inside it)")
    ingest_parser.add_argument("--image-topic", required=True, help="sensor_msgs Image or CompressedImage topic")
    ingest_parser.add_argument("--odom-topic", required=True, help="nav_msgs Odometry topic")
    ingest_parser.add_argument("--instruction", required=True, help="the instruction the robot was following")
    ingest_parser.add_argument("--task", choices=("objectnav", "imagenav", "track"), default="objectnav")
    ingest_parser.add_argument("--goal", default=None, help="the goal in words (default: the instruction)")
    ingest_parser.add_argument("--goal-image", default=None, help="imagenav: the goal photo")
    ingest_parser.add_argument("--annotator", default="openai", help="registered VLM annotator (default openai)")
    ingest_parser.add_argument("--annotator-option", action="append", default=[], metavar="KEY=VALUE",
                               help="annotator option, repeatable (e.g. base_url=http://127.0.0.1:8000/v1)")
    ingest_parser.add_argument("--filter", action="append", default=[], metavar="NAME",
                               help="filter to apply, repeatable (default: format, think_length, summary_length, "
                               "expert_agreement)")
    ingest_parser.add_argument("--name", default="rosbag-ingest", help="dataset name")
    ingest_parser.add_argument("--seed", type=int_within(0), default=0)
    spacing = TrajectorySpec  # the recipe's defaults: one place for them
    ingest_parser.add_argument("--step-spacing", type=positive_float, default=spacing.step_spacing, metavar="M",
                               help=f"metres driven between steps (default {spacing.step_spacing})")
    ingest_parser.add_argument("--turn-step-deg", type=positive_float, default=spacing.turn_step_deg, metavar="DEG",
                               help=f"degrees turned between steps (default {spacing.turn_step_deg:g})")
    ingest_parser.add_argument("--horizon", type=int_within(1), default=spacing.horizon,
                               help=f"waypoints per label (default {spacing.horizon})")
    ingest_parser.add_argument("--target-ratio", type=ratio, default=ThinkSpec.target_ratio,
                               help=f"share of think steps (default {ThinkSpec.target_ratio})")
    ingest_parser.add_argument("--max-side", type=int_within(16), default=640, help="shrink larger frames")
    ingest_parser.add_argument("--overwrite", action="store_true", help="replace an earlier ingestion in --out")
    ingest_parser.add_argument("--quiet", action="store_true", help="no progress bars")
    ingest_parser.set_defaults(handler=run_ingest)
