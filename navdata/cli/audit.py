"""The `audit` subcommand; `register(subparsers)` adds it to the `navdata` CLI.

Errors a user can cause (a missing or foreign directory, a bad ratings file, clashing options) raise AuditError,
which `navdata.cli.main` prints as one line with exit code 2.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from navdata.audit.dataset import Audit, AuditError, audit, num, pct, read_build
from navdata.cli.args import int_within
from navdata.fsutil import write_text_atomic


def _out_path(text: str, suffixes: tuple[str, ...], what: str) -> Path:
    out = Path(text)
    if out.suffix.lower() not in suffixes:
        raise AuditError(f"--out {text}: {what} must end in {' or '.join(suffixes)}")
    if out.is_dir():
        raise AuditError(f"--out {text}: is a directory")
    if not out.resolve().parent.is_dir():
        raise AuditError(f"--out {text}: directory {out.resolve().parent} does not exist")
    return out


def _summary(a: Audit) -> str:
    f = a.figures
    g = f["grounding"]
    rows = [
        ("dataset", f"{f['dataset']['name']} ({f['dataset']['steps']} steps, {f['dataset']['episodes']} episodes)"),
        ("think ratio", f"{pct(f['think']['ratio'])} (target {pct(f['think']['target_ratio'], 0)})"),
        ("dropped", f"{f['drops']['dropped']} of {f['drops']['annotations']} annotations ({pct(f['drops']['rate'])})"),
        ("expert agreement", f"{pct(f['agreement']['all']['rate'])} (all annotations)"),
        ("ungrounded objects", "n/a (no visible column)" if g is None
         else f"{pct(g['kept']['object_rate'], 2)} kept, {pct(g['all']['object_rate'], 2)} before filtering"),
        ("CoT distinct-1/2/3", " / ".join(num(f["diversity"]["cot"][f"distinct_{n}"], 3) for n in (1, 2, 3))),
        ("repeated CoT / summary",
         f"{pct(f['repetition']['cot']['rate'])} / {pct(f['repetition']['summary']['rate'])}"),
    ]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k.ljust(width)}  {v}" for k, v in rows)


def run_audit(args: argparse.Namespace) -> int:
    from navdata.audit.ratings import agreement, export_sample, read_ratings

    dataset = read_build(args.dir)
    if args.export_sample is not None:
        if args.compare or args.import_ratings:
            raise AuditError("--export-sample writes a rater file; it does not combine with --compare or "
                             "--import-ratings")
        out = _out_path(args.out, (".jsonl",), "a rater sample")
        written = export_sample(dataset, args.export_sample, args.seed, out, args.frames)
        print(f"{out}: {written} annotations to rate (set each line's verdict to good or bad, then "
              f"`navdata audit {args.dir} --import-ratings {out} --out report.html`)")
        return 0
    out = _out_path(args.out, (".html", ".htm"), "a report")
    from navdata.audit.report import choose_samples, render

    audits = [audit(dataset)]
    if args.compare:
        audits.append(audit(read_build(args.compare)))
    ratings = agreement(*read_ratings(Path(args.import_ratings), dataset)) if args.import_ratings else None
    samples = choose_samples(audits, args.sample, args.seed)
    write_text_atomic(out, render(audits, samples, args.frames, ratings))
    for a in audits:
        print(_summary(a))
    if ratings:
        print(f"  raters agree with filters  {pct(ratings['agreement'])} of {ratings['rated']} rated")
    print(f"report: {out}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "audit",
        help="annotation-quality report of a build (one self-contained HTML file), or a sample for raters",
        description="Recompute a build's annotation figures from its shards and drop ledger (counts, think ratio, "
        "drops, expert agreement, lengths, diversity, reuse, ungrounded objects) and write one self-contained HTML "
        "report with sampled steps (frames, reasoning, memory, map). --compare sets a second build beside it; "
        "--export-sample writes a blind JSONL sample for human raters and --import-ratings reads their verdicts "
        "back into the report.")
    parser.add_argument("dir", help="a build's output directory")
    parser.add_argument("--out", required=True, help="report .html to write (or the .jsonl for --export-sample)")
    parser.add_argument("--sample", type=int_within(0), default=8, metavar="N",
                        help="annotated steps shown in the report (default 8)")
    parser.add_argument("--seed", type=int_within(0), default=0, help="seed for picking samples (default 0)")
    parser.add_argument("--frames", type=int_within(1), default=4, metavar="K",
                        help="frames shown per sampled step, the current one last (default 4)")
    parser.add_argument("--compare", metavar="OTHER_DIR", default=None,
                        help="a second build shown side by side (e.g. another annotator on the same recipe)")
    parser.add_argument("--export-sample", type=int_within(1), default=None, metavar="N",
                        help="write N annotations (half of them dropped ones where possible) for human raters")
    parser.add_argument("--import-ratings", metavar="FILE", default=None,
                        help="raters' JSONL (an exported sample with verdicts filled in), added to the report")
    parser.set_defaults(handler=run_audit)
