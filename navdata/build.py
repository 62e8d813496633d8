"""`build`: plan work units, run the pending ones, then assemble shards, ledger, card and manifest.

Resume: a unit with a marker carrying this recipe's hash is not run again. Assembly is deterministic (units in
plan order, whatever order they finished in), so an interrupted-then-resumed build has the same content hash as
an uninterrupted one. An output directory built from another recipe is refused unless `overwrite`.
"""

from __future__ import annotations

import errno
import json
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm import tqdm

from annotators import ErrorBudget, ErrorBudgetExceeded, build_annotator
from annotators.records import AnnotatorIdentity
from navdata.execution.annotator_pool import AnnotatorPool
from navdata.execution.executors import Executor, UnitFailed, WorkersLost, make_executor
from navdata.execution.units import (
    SIM_ROLLOUTS,
    EpisodeSource,
    UnitJob,
    UnitPaths,
    annotator_workspace,
    read_marker,
    run_unit,
)
from navdata.fsutil import (
    OutputRefused,
    OwnedOutput,
    atomic_path,
    claim_output,
    claim_path,
    remove_temporaries,
    remove_written,
    write_json_atomic,
    write_text_atomic,
)
from navdata.manifest import (
    LEDGER,
    MANIFEST,
    build_manifest,
    file_entry,
    summary_table,
)
from navdata.plan import WorkUnit
from navdata.recipe import Recipe, recipe_hash
from navdata.shards import (
    DATA_DIR,
    EPISODES_DIR,
    SPLITS,
    EpisodeSlice,
    dataset_card,
    write_episode_file,
    write_step_shards,
)

WORK_DIR = ".work"
BUILD_STATE = f"{WORK_DIR}/build.json"
SUBFOLDERS = (DATA_DIR, EPISODES_DIR, "ledger", WORK_DIR)
# the answer cache's entries (`annotators.cache`): its writer knows nothing of the output's write log
CACHE_ENTRIES = r"[0-9a-f]{2}/\.?[0-9a-f]{64}\.json(\.tmp-.+)?"
DISK_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EIO)


class BuildRefused(Exception):
    """The output directory cannot be used for this build (one line for the user)."""


class BuildFailed(Exception):
    """A unit raised (not retried), or its workers kept dying past the retry budget (one line for the user)."""


@dataclass
class BuildOutcome:
    manifest: dict[str, Any]
    units_run: int
    units_resumed: int
    already_complete: bool = False


def _recorded_hash(out: Path) -> str | None:
    for name in (MANIFEST, BUILD_STATE):
        try:
            return json.loads((out / name).read_text())["recipe_hash"]
        except (FileNotFoundError, json.JSONDecodeError, KeyError):
            continue
    return None


def open_build_dir(out: Path, digest: str, overwrite: bool) -> OwnedOutput:
    """Claim `out` for this build (lock held until released). A folder holding another recipe's build, or another
    command's output, is refused unless `overwrite`, which removes only what navdata wrote there; a folder navdata
    did not write is always refused. Temporary files a killed run left are removed."""
    try:
        owned = claim_output(out, "build", subfolders=SUBFOLDERS)
    except OutputRefused as error:
        raise BuildRefused(str(error)) from None
    try:
        recorded = _recorded_hash(out)
        other = owned.record.get("command")
        if other != "build" or (recorded is not None and recorded != digest):
            what = f"a navdata {other} output" if other != "build" else \
                f"a build of a different recipe (hash {recorded[:12]})"
            if not overwrite:
                raise BuildRefused(f"{out}: holds {what}; pass --overwrite to replace what navdata wrote there")
            owned.reset("build")
        remove_temporaries(out)
        if not (out / BUILD_STATE).exists():
            write_json_atomic(out / BUILD_STATE, {"recipe_hash": digest})
    except BaseException:
        owned.release()
        raise
    return owned


def _finished(out: Path, digest: str) -> dict[str, Any] | None:
    """The manifest, if it belongs to this recipe and the files it lists are there, whole, with nothing else of
    ours beside them (sizes only: `verify` checks the hashes). Otherwise the build assembles again."""
    try:
        manifest = json.loads((out / MANIFEST).read_text())
        files = manifest["files"]
        listed = {e["path"]: e["bytes"] for group in ("data", "episodes", "ledger") for e in files[group]}
    except (FileNotFoundError, json.JSONDecodeError, KeyError, TypeError):
        return None
    if manifest.get("recipe_hash") != digest:
        return None
    for rel, size in listed.items():
        path = out / rel
        if not path.is_file() or path.stat().st_size != size:
            return None
    on_disk = {p.relative_to(out).as_posix() for d in (DATA_DIR, EPISODES_DIR) for p in (out / d).glob("*.parquet")}
    return manifest if on_disk <= set(listed) else None


class _Progress:
    """One bar per stage, advanced as units finish."""

    def __init__(self, episodes: int, enabled: bool) -> None:
        options = {"disable": not enabled, "dynamic_ncols": True, "leave": True}
        self.bars = {
            "episodes": tqdm(total=episodes, desc="rollout episodes", unit="ep", **options),
            "steps": tqdm(desc="steps", unit="step", **options),
            "selected": tqdm(desc="think selection", unit="step", **options),
            "kept": tqdm(desc="annotations kept", unit="cot", **options),
        }

    def advance(self, marker: dict[str, Any]) -> None:
        stages = marker["stages"]
        self.bars["episodes"].update(stages["episodes"]["forwarded"])
        self.bars["steps"].update(stages["steps"]["forwarded"])
        self.bars["selected"].update(stages["think_selection"].get("selected", 0))
        self.bars["kept"].update(stages["memory"]["forwarded"])

    def close(self) -> None:
        for bar in self.bars.values():
            bar.close()


def build(
    recipe: Recipe,
    out: Path,
    *,
    workers: int = 1,
    executor: Executor | None = None,
    overwrite: bool = False,
    progress: bool = True,
    source: EpisodeSource = SIM_ROLLOUTS,
) -> BuildOutcome:
    """Build `recipe` into `out` on `executor` (default: `workers` local processes); rerunning resumes."""
    started = time.perf_counter()
    out = Path(out).resolve()
    digest = recipe_hash(recipe)
    with open_build_dir(out, digest, overwrite):
        manifest = _finished(out, digest)
        if manifest is not None:
            remove_written(out, under=f"{WORK_DIR}/units")  # a kill after the manifest, before this cleanup
            return BuildOutcome(manifest, 0, 0, already_complete=True)
        return _build(recipe, out, digest, workers, executor, progress, source, started)


def _build(recipe: Recipe, out: Path, digest: str, workers: int, executor: Executor | None, progress: bool,
           source: EpisodeSource, started: float) -> BuildOutcome:
    work_dir = out / WORK_DIR
    claim_path(annotator_workspace(work_dir) / "cache", tree_pattern=CACHE_ENTRIES)
    units = source.plan(recipe)
    # a unit whose annotator calls failed is redone on resume: its good answers come from the annotator's cache, so
    # only the failed requests are sent again
    markers = {u.unit_id: m for u in units if (m := read_marker(work_dir, u.unit_id, digest)) is not None
               and not m["stages"]["annotation"].get("annotator_errors")}
    pending = [u for u in units if u.unit_id not in markers]
    executor = executor or make_executor(workers)
    annotator = build_annotator(recipe.annotator.name, recipe.annotator.options)
    bars = _Progress(sum(u.count for u in units), progress)
    for marker in markers.values():
        bars.advance(marker)
    ran: list[dict[str, Any]] = []
    pool_facts: dict[str, Any] = {}
    try:
        if pending:
            with executor, AnnotatorPool(recipe.annotator, annotator_workspace(work_dir), executor) as pool:
                # a pooled annotator (a model in an actor pool) was probed where it runs, not here
                if pool.annotator is None:
                    annotator.probe()  # an annotator that cannot work at all stops the build before any unit runs
                jobs = [UnitJob(recipe, digest, u, work_dir, source, pool.annotator) for u in pending]
                for marker in executor.map_unordered(run_unit, jobs):
                    markers[marker["unit"]["unit_id"]] = marker
                    bars.advance(marker)
                    ran.append(marker)
                    _check_error_budget(annotator.error_budget, ran)
            pool_facts = pool.facts()
    except UnitFailed as failure:
        if failure.os_errno in DISK_ERRNOS:  # the disk, not the unit: one line, exit 1, resumable
            raise OSError(failure.os_errno, f"{failure.summary} (in unit {failure.item.unit.unit_id}; rerun the "
                          "same command to resume)") from None
        raise BuildFailed(_unit_failure(work_dir, failure)) from None
    except WorkersLost as lost:
        raise BuildFailed(f"unit {lost.item.unit.unit_id}: its workers kept dying ({lost}); "
                          "rerun the same command to resume") from None
    finally:
        bars.close()
    manifest = assemble(out, recipe, digest, units, markers, executor.describe() | pool_facts,
                        time.perf_counter() - started, annotator.identity, source.manifest_sections())
    return BuildOutcome(manifest, len(pending), len(units) - len(pending))


def _unit_failure(work_dir: Path, failure: UnitFailed) -> str:
    """The one line reporting an application error; the traceback goes to a file inside the output."""
    unit_id = failure.item.unit.unit_id
    log = work_dir / "errors" / f"{unit_id}.txt"
    try:
        write_text_atomic(log, failure.traceback_text)
    except OSError as error:
        return f"unit {unit_id} raised {failure.summary} (not retried; its traceback could not be saved: {error})"
    return f"unit {unit_id} raised {failure.summary} (not retried; traceback in {log})"


def _check_error_budget(budget: ErrorBudget | None, ran: list[dict[str, Any]]) -> None:
    """Failed annotator requests over the units run by this invocation (a resume starts afresh) against the budget."""
    failed = sum(m["stages"]["annotation"].get("annotator_errors", 0) for m in ran)
    requested = sum(m["stages"]["annotation"]["total"] for m in ran)
    if budget is not None and budget.exceeded(failed, requested):
        reasons: Counter[str] = Counter()
        for marker in ran:
            reasons.update({k.removeprefix("annotator_error_"): v for k, v in marker["stages"]["annotation"].items()
                            if k.startswith("annotator_error_")})
        raise ErrorBudgetExceeded(
            f"{failed} of {requested} annotation requests failed ({', '.join(f'{r} {n}' for r, n in reasons.items())})"
            f", past the error budget of {budget.describe()}; fix the annotator and rerun the same command to resume")


def assemble(
    out: Path, recipe: Recipe, digest: str, units: list[WorkUnit], markers: dict[str, dict[str, Any]],
    executor: dict[str, Any], build_seconds: float, annotator: AnnotatorIdentity, sections: dict[str, Any],
) -> dict[str, Any]:
    """Write shards, episode files, ledger, card and manifest from the finished units, in plan order."""
    assemble_started = time.perf_counter()
    work_dir = out / WORK_DIR
    step_files, episode_files = [], []
    for split in SPLITS:
        split_units = [u for u in units if u.split == split]
        slices = []
        for unit in split_units:
            start = 0
            for _, rows in markers[unit.unit_id]["episodes"]:
                slices.append(EpisodeSlice(UnitPaths.of(work_dir, unit.unit_id).steps, start, rows))
                start += rows
        if not slices:
            continue
        step_files += write_step_shards(split, slices, out, recipe.shards.max_rows, recipe.shards.row_group_rows)
        episode_files.append(write_episode_file(
            split, [UnitPaths.of(work_dir, u.unit_id).episodes for u in split_units], out,
            recipe.shards.row_group_rows))
    remove_written(out, under=DATA_DIR, keep=step_files)  # shards of an earlier assembly, only ones we wrote
    remove_written(out, under=EPISODES_DIR, keep=episode_files)
    ledger = out / LEDGER
    ledger_lines = 0
    with atomic_path(ledger) as tmp, tmp.open("wb") as sink:  # streamed: the drops are never all in memory
        for unit in units:
            with UnitPaths.of(work_dir, unit.unit_id).ledger.open("rb") as part:
                for line in part:  # every unit ledger line ends in a newline
                    sink.write(line)
                    ledger_lines += 1

    files = {
        "data": [file_entry(out, p) | {"split": p.name.split("-")[0]} for p in step_files],
        "episodes": [file_entry(out, p) | {"split": p.name.split("-")[0]} for p in episode_files],
        "ledger": [file_entry(out, ledger) | {"lines": ledger_lines}],
    }
    manifest = build_manifest(out, recipe, digest, units, [markers[u.unit_id] for u in units], files, executor,
                              annotator, sections, build_seconds, assemble_started)
    facts = manifest["dataset"]
    splits = list(facts["splits"])
    write_text_atomic(out / "README.md", dataset_card(recipe.name, splits, summary_table(manifest).splitlines()))
    write_json_atomic(out / MANIFEST, manifest)
    remove_written(out, under=f"{WORK_DIR}/units")
    remove_written(out, under=f"{WORK_DIR}/errors")  # from earlier failed runs: every unit has now succeeded
    return manifest


