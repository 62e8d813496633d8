"""Data safety with real processes, real signals and real files: what `--overwrite` may touch, the lock on `--out`,
no orphan workers, kill-anywhere resume, bounded inputs, a full disk, and `verify --deep`."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import yaml
from test_build import TINY, tiny_recipe, write_tiny_recipe

from navdata.build import BuildRefused, build
from navdata.fsutil import sha256_file
from navdata.manifest import VerifyError, content_hash, verify

REPO = Path(__file__).resolve().parent.parent
SMALL = {"limit_episodes": 2}  # two units of one episode: every write point of a build, quickly


def _navdata(*argv: str, env: dict[str, str] | None = None, **popen: object) -> subprocess.Popen:
    environment = os.environ | {"PYTHONPATH": str(REPO)} | (env or {})
    return subprocess.Popen([sys.executable, "-m", "navdata.cli", *argv], env=environment, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **popen)


def _run(*argv: str, env: dict[str, str] | None = None, timeout: float = 300) -> tuple[int, str, str]:
    process = _navdata(*argv, env=env)
    stdout, stderr = process.communicate(timeout=timeout)
    return process.returncode, stdout, stderr


def _one_line(stderr: str) -> str:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in stderr, stderr
    return lines[0]


def _tree(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): sha256_file(p) for p in root.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> dict:
    return build(tiny_recipe(**SMALL), tmp_path_factory.mktemp("ref") / "out", progress=False).manifest


# ---------------------------------------------------------------------------------------------------------------
# Ownership: --overwrite removes only what navdata wrote, never through a link


def test_overwrite_refuses_a_folder_navdata_did_not_write_and_deletes_nothing(tmp_path: Path) -> None:
    user = tmp_path / "U"
    (user / "data").mkdir(parents=True)
    (user / "ledger").mkdir()
    (user / "data/thesis.tex").write_text("t")
    (user / "ledger/accounts.csv").write_text("b")
    before = _tree(user)
    recipe = write_tiny_recipe(tmp_path / "tiny.yaml", **SMALL)
    code, _, stderr = _run("build", str(recipe), "--out", str(user), "--overwrite", "--quiet")
    line = _one_line(stderr)
    assert code == 2 and "not written by navdata" in line and "thesis.tex" in line
    assert _tree(user) == before and sorted(p.name for p in user.iterdir()) == ["data", "ledger"]


def test_overwrite_replaces_only_the_files_navdata_wrote(tmp_path: Path) -> None:
    out = tmp_path / "out"
    build(tiny_recipe(**SMALL), out, progress=False)
    (out / "data/notes.txt").write_text("mine")  # a user's file dropped into a folder the tool made
    (out / "mine.csv").write_text("mine")
    old_shards = {p.name for p in (out / "data").glob("*.parquet")}
    with pytest.raises(BuildRefused, match="different recipe"):
        build(tiny_recipe(limit_episodes=3), out, progress=False)
    manifest = build(tiny_recipe(limit_episodes=3), out, overwrite=True, progress=False).manifest
    assert (out / "data/notes.txt").read_text() == "mine" and (out / "mine.csv").read_text() == "mine"
    (out / "data/notes.txt").unlink()  # verify names any stray file among the shards
    verify(out, deep=True)
    assert manifest["dataset"]["episodes"] == 3
    assert {p.name for p in (out / "data").glob("*.parquet")} == {Path(e["path"]).name
                                                                   for e in manifest["files"]["data"]}
    assert old_shards  # the earlier build's shards were ours, and are gone unless rewritten under the same name


def test_a_symlinked_subfolder_is_refused_and_its_target_untouched(tmp_path: Path) -> None:
    out = tmp_path / "out"
    build(tiny_recipe(**SMALL), out, progress=False)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "precious.parquet").write_bytes(b"PAR1 not ours")
    shutil.rmtree(out / "data")
    (out / "data").symlink_to(elsewhere, target_is_directory=True)
    recipe = write_tiny_recipe(tmp_path / "tiny.yaml", **SMALL)
    for extra in ((), ("--overwrite",)):
        code, _, stderr = _run("build", str(recipe), "--out", str(out), "--quiet", *extra)
        assert code == 2 and "symbolic link" in _one_line(stderr)
        assert (elsewhere / "precious.parquet").read_bytes() == b"PAR1 not ours"


def test_mix_and_ingest_share_the_ownership_rules(tmp_path: Path) -> None:
    from navdata.mix import MixError, load_mix, mix

    user = tmp_path / "U"
    (user / "data").mkdir(parents=True)
    (user / "data/thesis.tex").write_text("t")
    spec = tmp_path / "mix.yaml"
    spec.write_text(yaml.safe_dump({"name": "m", "seed": 0, "sources": [
        {"name": "nav", "kind": "nav", "path": str(tmp_path / "missing")}]}))
    with pytest.raises(MixError, match="not written by navdata"):
        mix(load_mix(spec), user, overwrite=True)
    assert (user / "data/thesis.tex").read_text() == "t"


# ---------------------------------------------------------------------------------------------------------------
# One run at a time


def test_a_second_run_on_the_same_out_exits_at_once_naming_the_holder(tmp_path: Path) -> None:
    recipe = write_tiny_recipe(tmp_path / "tiny.yaml")
    out = tmp_path / "out"
    first = _navdata("build", str(recipe), "--out", str(out), "--quiet")
    try:
        deadline = time.monotonic() + 60
        while not (out / ".navdata/lock").exists() or not (out / ".navdata/lock").read_text().strip():
            assert first.poll() is None and time.monotonic() < deadline, first.communicate()
            time.sleep(0.05)
        # the holder is paused while it holds the lock: a tiny build can otherwise finish before a second
        # interpreter has started on a loaded machine, and the second run would then rightly go ahead
        os.kill(first.pid, signal.SIGSTOP)
        started = time.monotonic()
        code, _, stderr = _run("build", str(recipe), "--out", str(out), "--overwrite", "--quiet")
        assert code == 2 and time.monotonic() - started < 30
        assert f"another navdata run holds {out} (pid {first.pid})" in _one_line(stderr)
    finally:
        os.kill(first.pid, signal.SIGCONT)
        stdout, stderr = first.communicate(timeout=300)
    assert first.returncode == 0, stderr
    verify(out, deep=True)


def test_a_dead_holders_lock_is_taken_over(tmp_path: Path, reference: dict) -> None:
    out = tmp_path / "out"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (out / ".navdata").mkdir(parents=True)
    (out / ".navdata/owner.json").write_text(json.dumps({"tool": "navdata", "command": "build"}))
    (out / ".navdata/lock").write_text(str(dead.pid))
    assert build(tiny_recipe(**SMALL), out, progress=False).manifest["content_hash"] == reference["content_hash"]


# ---------------------------------------------------------------------------------------------------------------
# No orphans: workers die with their driver


def _children(pid: int) -> set[int]:
    """Every descendant of `pid` (from /proc)."""
    parents: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            parents[int(entry.name)] = int(fields[1])
    found, frontier = set(), {pid}
    while frontier:
        frontier = {child for child, parent in parents.items() if parent in frontier} - found
        found |= frontier
    return found


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


@pytest.mark.parametrize("signum", [signal.SIGKILL, signal.SIGTERM])
def test_workers_die_with_a_killed_driver_and_write_nothing_after(tmp_path: Path, signum: int) -> None:
    recipe = write_tiny_recipe(tmp_path / "tiny.yaml")
    out = tmp_path / "out"
    driver = _navdata("build", str(recipe), "--out", str(out), "--workers", "2", "--quiet")
    deadline = time.monotonic() + 120
    workers: set[int] = set()
    while time.monotonic() < deadline:
        workers = _children(driver.pid)
        if len(list((out / ".work/units").glob("*.done.json"))) >= 1 and len(workers) >= 2:
            break
        assert driver.poll() is None, driver.communicate()
        time.sleep(0.05)
    driver.send_signal(signum)
    driver.wait()
    time.sleep(2.0)
    assert [pid for pid in workers if _alive(pid)] == []
    before = _tree(out)
    time.sleep(1.0)
    assert _tree(out) == before  # nothing written into --out after the driver is gone


# ---------------------------------------------------------------------------------------------------------------
# Kill anywhere: a kill right before or after every atomic write resumes to the same dataset


def test_a_kill_at_every_write_point_resumes_to_the_same_content_hash(tmp_path: Path, reference: dict) -> None:
    recipe = write_tiny_recipe(tmp_path / "tiny.yaml", **SMALL)
    point = 0
    while True:
        point += 1
        out = tmp_path / f"out{point}"
        code, _, stderr = _run("build", str(recipe), "--out", str(out), "--quiet",
                               env={"NAVDATA_KILL_AT_WRITE": str(point)})
        if code == 0:
            break  # past the last write point: the sweep is complete
        assert code == -signal.SIGKILL, stderr
        resumed = build(tiny_recipe(**SMALL), out, progress=False).manifest
        verify(out, deep=True)
        assert resumed["content_hash"] == reference["content_hash"], f"write point {point}"
        assert resumed["stages"] == reference["stages"], f"write point {point}"
        assert not [p for p in out.rglob("*") if ".tmp-" in p.name], f"write point {point}"
        shutil.rmtree(out)
    assert point > 20  # two units' part files, the build state, shards, ledger, card and manifest


def test_a_manifest_that_does_not_match_its_files_is_assembled_again(tmp_path: Path, reference: dict) -> None:
    out = tmp_path / "out"
    build(tiny_recipe(**SMALL), out, progress=False)
    shard = next((out / "episodes").glob("*.parquet"))
    shard.write_bytes(shard.read_bytes()[:100])  # damaged after the fact
    outcome = build(tiny_recipe(**SMALL), out, progress=False)
    assert not outcome.already_complete and outcome.manifest["content_hash"] == reference["content_hash"]
    verify(out, deep=True)


# ---------------------------------------------------------------------------------------------------------------
# Bounded inputs: one line, exit 2, no output


@pytest.mark.parametrize(("key_path", "value", "message"), [
    ("episodes_per_scene", 10**12, "episodes_per_scene: must be in"),
    ("scenes.count", 10**12, "scenes.count: must be in"),
    ("tasks.objectnav.share", float("inf"), "tasks.objectnav.share: must be a finite number"),
    ("trajectory.horizon", 10**8, "trajectory.horizon"),
    ("scenes.max_rooms", 10**6, "scenes.max_rooms"),
    ("scenes.room_min_size", 1.0, "scenes.room_min_size"),
    ("camera.width", 3000, "camera.width"),
    ("trajectory.step_spacing", 5.0, "trajectory.step_spacing"),
    ("trajectory.horizon", 100, "trajectory.horizon"),
])
def test_out_of_bounds_recipe_values_fail_at_load(tmp_path: Path, key_path: str, value: object,
                                                  message: str) -> None:
    data = json.loads(json.dumps(TINY))
    *parents, key = key_path.split(".")
    node = data
    for name in parents:
        node = node.setdefault(name, {})
    node[key] = value
    recipe = tmp_path / "r.yaml"
    recipe.write_text(yaml.safe_dump(data))
    code, _, stderr = _run("build", str(recipe), "--out", str(tmp_path / "out"), "--limit-episodes", "2",
                           timeout=60)
    assert code == 2 and message in _one_line(stderr)
    assert not (tmp_path / "out").exists()


def test_a_device_as_recipe_is_refused_without_reading_it_whole(tmp_path: Path) -> None:
    code, _, stderr = _run("build", "/dev/zero", "--out", str(tmp_path / "out"), timeout=60)
    assert code == 2 and "larger than" in _one_line(stderr)


def test_deeply_nested_json_is_one_line(tmp_path: Path) -> None:
    from navdata.fsutil import parse_json

    with pytest.raises(json.JSONDecodeError, match="nested too deeply"):
        parse_json("[" * 200_000)


def test_a_closed_output_pipe_is_one_line(tmp_path: Path) -> None:
    recipe = write_tiny_recipe(tmp_path / "tiny.yaml", **SMALL)
    process = _navdata("build", str(recipe), "--out", str(tmp_path / "out"), "--quiet")
    process.stdout.close()  # like `| head` giving up
    stderr = process.stderr.read()
    process.wait(timeout=300)
    assert process.returncode == 1 and "output pipe closed" in _one_line(stderr)
    verify(tmp_path / "out")


def test_a_full_disk_is_one_line_and_resumes(tmp_path: Path, reference: dict) -> None:
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a small tmpfs needs root and mount(8)")
    disk = tmp_path / "disk"
    disk.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=96k", "tmpfs", str(disk)],
                      capture_output=True).returncode != 0:
        pytest.skip("this sandbox does not allow mounting a tmpfs")
    try:
        recipe = write_tiny_recipe(tmp_path / "tiny.yaml", **SMALL)
        out = disk / "out"
        code, _, stderr = _run("build", str(recipe), "--out", str(out), "--quiet")
        assert code == 1 and "No space left on device" in _one_line(stderr)
        subprocess.run(["mount", "-o", "remount,size=16m", str(disk)], check=True)
        code, _, stderr = _run("build", str(recipe), "--out", str(out), "--quiet")
        assert code == 0, stderr
        assert verify(out, deep=True)["content_hash"] == reference["content_hash"]
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)


# ---------------------------------------------------------------------------------------------------------------
# verify --deep reads rows, not only files


def _rewrite_shard_keeping_the_manifest_consistent(out: Path, change) -> None:
    """What a tamperer (or a buggy tool) could do: rewrite rows, then fix every hash the manifest records."""
    manifest = json.loads((out / "manifest.json").read_text())
    entry = manifest["files"]["data"][0]
    path = out / entry["path"]
    table = pq.read_table(path)
    rows = table.to_pylist()
    change(rows)
    pq.write_table(pa.Table.from_pylist(rows, schema=table.schema), path)
    entry |= {"sha256": sha256_file(path), "bytes": path.stat().st_size}
    manifest["content_hash"] = content_hash(manifest["files"]["data"] + manifest["files"]["episodes"])
    (out / "manifest.json").write_text(json.dumps(manifest))


@pytest.mark.parametrize(("change", "problem"), [
    (lambda rows: next(r for r in rows if r["think"]).update(cot="", target_text="garbage"), "empty cot"),
    (lambda rows: next(r for r in rows if not r["think"]).update(target_text="<think_off>go"), "not exactly"),
    (lambda rows: rows[-1].update(trajectory=rows[-1]["trajectory"][:3]), "the horizon is"),
    (lambda rows: rows[1].update(memory=f"[step 5] {uuid.uuid4()}"), "memory"),
])
def test_verify_deep_catches_a_crafted_row_that_plain_verify_passes(tmp_path: Path, change, problem: str) -> None:
    out = tmp_path / "out"
    build(tiny_recipe(**SMALL), out, progress=False)
    _rewrite_shard_keeping_the_manifest_consistent(out, change)
    verify(out)  # the files and the manifest agree
    with pytest.raises(VerifyError, match=problem):
        verify(out, deep=True)
    code, _, stderr = _run("verify", str(out), "--deep", timeout=120)
    assert code == 1 and problem in _one_line(stderr)


# ---------------------------------------------------------------------------------------------------------------
# Small ones


def test_stale_error_files_go_once_every_unit_succeeds(tmp_path: Path) -> None:
    from navdata.build import BuildFailed
    from navdata.execution.units import SimRollouts

    failures = []

    class FailsOnce(SimRollouts):
        def episodes(self, recipe, unit):
            if not failures:
                failures.append(unit.unit_id)
                raise RuntimeError("a bug that is fixed by the next run")
            return super().episodes(recipe, unit)

    fails_once = FailsOnce()

    out = tmp_path / "out"
    with pytest.raises(BuildFailed, match="a bug that is fixed"):
        build(tiny_recipe(**SMALL), out, progress=False, source=fails_once)
    assert (out / f".work/errors/{failures[0]}.txt").exists()
    build(tiny_recipe(**SMALL), out, progress=False, source=fails_once)
    assert not (out / ".work/errors").exists()
