"""The build on a real local Ray cluster (2 CPUs, one *logical* GPU: Ray only books it, nothing touches a GPU).

A Ray build has the local build's content hash; a worker SIGKILLed mid-unit is retried and the dataset is
identical, with no duplicate; an exception raised in a unit is never retried and is reported once; an annotator
that declares a model is served from an actor pool with its resource request. The local process executor makes
the same infrastructure / application distinction (a killed worker is retried, an exception is not).
"""

from __future__ import annotations

import argparse
import functools
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import ray
from test_build import tiny_recipe, write_tiny_recipe

from annotators.privileged import PrivilegedAnnotator
from navdata.build import BuildFailed, build
from navdata.cli import build as cli_build
from navdata.cli.args import BUILD_FAILED, USER_ERROR
from navdata.execution.executors import Executor, ExecutorUnavailable, LocalProcessExecutor, RayExecutor
from navdata.execution.units import SimRollouts
from navdata.manifest import verify
from navdata.plan import WorkUnit
from navdata.recipe import Recipe
from sim.records import Episode

# Ray workers cannot import this test module: send what it defines (the failing source) by value.
ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])


@pytest.fixture(scope="module")
def ray_cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    temp_dir = tmp_path_factory.mktemp("ray")
    if len(str(temp_dir)) > 45:  # Ray's socket paths below its temp dir must stay under 107 bytes
        temp_dir = Path(tempfile.mkdtemp(prefix="ray_test_", dir="/tmp"))
    ray.init(num_cpus=2, num_gpus=1, _temp_dir=str(temp_dir), include_dashboard=False, logging_level="WARNING")
    yield
    ray.shutdown()
    if temp_dir.name.startswith("ray_test_"):
        shutil.rmtree(temp_dir, ignore_errors=True)


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The tiny recipe (12 one-episode units) built in this process, one worker."""
    return build(tiny_recipe(), tmp_path_factory.mktemp("reference") / "out", progress=False).manifest


def _sample_ids(out: Path) -> list[str]:
    return pq.read_table(out / "data", columns=["sample_id"]).column("sample_id").to_pylist()


def _assert_same_dataset(out: Path, reference: dict) -> dict:
    manifest = verify(out)
    assert manifest["content_hash"] == reference["content_hash"]
    assert manifest["stages"] == reference["stages"]
    ids = _sample_ids(out)
    assert len(ids) == len(set(ids)) == reference["dataset"]["steps"]
    assert not list(out.rglob(".*.tmp-*"))
    return manifest


def test_ray_build_has_the_local_content_hash(ray_cluster: None, reference: dict, tmp_path: Path) -> None:
    out = tmp_path / "out"
    build(tiny_recipe(), out, executor=RayExecutor(workers=2), progress=False)
    manifest = _assert_same_dataset(out, reference)
    timings = manifest["timings"]
    assert timings["executor"] == {"kind": "ray", "workers": 2, "address": "local"}
    # the units ran in Ray worker processes, each reporting its peak RSS
    assert 1 <= timings["worker_processes"] <= 2 + 3 and timings["worker_peak_rss_mib"] > 50


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


class MidUnitKiller(threading.Thread):
    """SIGKILLs a worker while it writes a unit: a unit's steps file is open under a temporary name ending in the
    writer's pid until the unit finishes, so a temporary file still there after the kill proves the unit was cut."""

    def __init__(self, units_dir: Path, is_worker: Callable[[str], bool]) -> None:
        super().__init__(daemon=True)
        self.units_dir, self.is_worker = units_dir, is_worker
        self.killed: tuple[int, str] | None = None
        self.stop = threading.Event()

    def run(self) -> None:
        deadline = time.monotonic() + 120
        while not self.stop.is_set() and time.monotonic() < deadline:
            if list(self.units_dir.glob("*.done.json")):  # a unit already finished: the build is under way
                for tmp in self.units_dir.glob(".*.steps.parquet.tmp-*"):
                    pid = int(tmp.name.rsplit("-", 1)[1])
                    if pid != os.getpid() and self.is_worker(_cmdline(pid)) and tmp.exists():
                        os.kill(pid, signal.SIGKILL)
                        time.sleep(0.05)
                        if tmp.exists():
                            self.killed = (pid, tmp.name[1:].split(".steps.parquet")[0])
                            return
            time.sleep(0.005)


def _build_with_a_kill(executor: Executor, is_worker: Callable[[str], bool], out: Path) -> MidUnitKiller:
    killer = MidUnitKiller(out / ".work" / "units", is_worker)
    killer.start()
    try:
        build(tiny_recipe(), out, executor=executor, progress=False)
    finally:
        killer.stop.set()
        killer.join()
    return killer


def test_ray_worker_killed_mid_unit_is_retried_without_duplicates(
    ray_cluster: None, reference: dict, tmp_path: Path
) -> None:
    out = tmp_path / "out"
    killer = _build_with_a_kill(RayExecutor(workers=2), lambda cmd: cmd.startswith("ray::run_unit"), out)
    assert killer.killed is not None, "no Ray worker was caught mid-unit"
    assert not Path(f"/proc/{killer.killed[0]}").exists()
    _assert_same_dataset(out, reference)


def test_local_worker_killed_mid_unit_is_retried_without_duplicates(reference: dict, tmp_path: Path) -> None:
    out = tmp_path / "out"
    killer = _build_with_a_kill(LocalProcessExecutor(2), lambda cmd: "multiprocessing" in cmd, out)
    assert killer.killed is not None, "no local worker was caught mid-unit"
    _assert_same_dataset(out, reference)


@dataclass(frozen=True)
class FailingSource(SimRollouts):
    """The simulator, except that one unit raises (a bug): every attempt at that unit leaves a file behind."""

    unit_id: str
    attempts_dir: Path

    def episodes(self, recipe: Recipe, unit: WorkUnit) -> Iterator[Episode]:
        if unit.unit_id == self.unit_id:
            (self.attempts_dir / f"{os.getpid()}-{time.monotonic_ns()}").touch()
            raise ValueError(f"no apartment for scene {unit.scene_seed}\nsecond line of the message")
        yield from super().episodes(recipe, unit)


def _failing_source(tmp_path: Path) -> FailingSource:
    attempts = tmp_path / "attempts"
    attempts.mkdir()
    return FailingSource("train-scene00000-ovon-b000", attempts)


@pytest.mark.parametrize("kind", ["ray", "local"])
def test_an_exception_in_a_unit_is_not_retried_and_is_reported_once(
    kind: str, request: pytest.FixtureRequest, tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    source = _failing_source(tmp_path)
    if kind == "ray":
        request.getfixturevalue("ray_cluster")
    executor = RayExecutor(workers=2) if kind == "ray" else LocalProcessExecutor(2)
    out = tmp_path / "out"
    with pytest.raises(BuildFailed) as raised:
        build(tiny_recipe(), out, executor=executor, progress=False, source=source)
    message = str(raised.value)
    assert "\n" not in message
    assert message.startswith(f"unit {source.unit_id} raised ValueError: no apartment for scene ")
    assert "not retried" in message
    assert len(list(source.attempts_dir.iterdir())) == 1
    log = out / ".work" / "errors" / f"{source.unit_id}.txt"
    assert str(log) in message and "raise ValueError" in log.read_text()
    captured = capfd.readouterr()
    assert "no apartment" not in captured.out + captured.err  # Ray printed nothing of its own about it
    assert not (out / "manifest.json").exists()


def test_the_cli_reports_a_failed_unit_in_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    source = _failing_source(tmp_path)
    monkeypatch.setattr(cli_build, "build", functools.partial(build, source=source))
    args = argparse.Namespace(recipe=str(write_tiny_recipe(tmp_path / "tiny.yaml")), out=str(tmp_path / "out"),
                              executor="local", workers=1, ray_address=None, limit_episodes=None,
                              overwrite=False, quiet=True)
    assert cli_build.run_build(args) == BUILD_FAILED
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"build failed: unit {source.unit_id} raised ValueError: ")


def test_the_cli_refuses_a_ray_address_without_the_ray_executor(capsys: pytest.CaptureFixture[str]) -> None:
    args = argparse.Namespace(recipe="unused.yaml", out="unused", executor="local", workers=None,
                              ray_address="auto", limit_episodes=None, overwrite=False, quiet=True)
    assert cli_build.run_build(args) == USER_ERROR
    assert capsys.readouterr().err == "--ray-address needs --executor ray\n"


def _declare_model(monkeypatch: pytest.MonkeyPatch, resources: dict[str, float]) -> None:
    """The privileged annotator, declared (in this driver only) as needing a model with these resources."""
    monkeypatch.setattr(PrivilegedAnnotator, "model_resources", classmethod(lambda cls, options: resources),
                        raising=False)


def test_an_annotator_declaring_a_gpu_model_is_served_by_an_actor_pool(
    ray_cluster: None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    recipe = tiny_recipe(limit_episodes=4)
    local = build(recipe, tmp_path / "local", progress=False).manifest
    _declare_model(monkeypatch, {"num_gpus": 1})
    executor = RayExecutor(workers=2)
    manifest = build(recipe, tmp_path / "ray", executor=executor, progress=False).manifest
    assert manifest["content_hash"] == local["content_hash"]
    requests = manifest["stages"]["annotation"]["total"]
    assert requests > 0
    assert manifest["timings"]["executor"]["annotator_pool"] == {
        "annotator": "privileged", "replicas": 1, "num_cpus": 1.0, "num_gpus": 1.0, "requests_served": requests,
    }


def test_an_annotator_asking_for_more_gpus_than_the_cluster_has_is_refused(
    ray_cluster: None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    _declare_model(monkeypatch, {"num_gpus": 2})
    with pytest.raises(ExecutorUnavailable, match="needs 2 GPU\\(s\\) per replica; the Ray cluster has 1"):
        build(tiny_recipe(limit_episodes=1), tmp_path / "out", executor=RayExecutor(workers=2), progress=False)


def test_unit_markers_report_the_worker_and_its_peak_rss(reference: dict) -> None:
    timings = reference["timings"]
    assert timings["executor"] == {"kind": "local", "workers": 1}
    assert timings["worker_processes"] == 1 and timings["worker_peak_rss_mib"] > 50


def _blas_and_threads(_: int) -> tuple[str | None, str | None, int]:
    """In a render worker: its BLAS and llvmpipe thread settings, and its unnamed threads (OpenBLAS's bear the
    process's name; pyarrow's allocator, Ray and the like name theirs) after a matmul large enough for them."""
    import numpy as np

    a = np.ones((400, 400))
    _ = a @ a
    process = Path("/proc/self/comm").read_text()
    unnamed = sum(Path(f"/proc/self/task/{t}/comm").read_text() == process for t in os.listdir("/proc/self/task"))
    return os.environ.get("OPENBLAS_NUM_THREADS"), os.environ.get("LP_NUM_THREADS"), unnamed


def test_render_workers_run_one_blas_thread(ray_cluster: None, monkeypatch: pytest.MonkeyPatch) -> None:
    """A render process uses one core: OpenBLAS threads would only spin (1-3 % of a rollout's CPU). A spawned
    local worker has no thread beside its own even after a large matmul (on more than one core, a worker told to
    use two BLAS threads has more); a Ray worker gets the same settings."""
    with LocalProcessExecutor(1) as local:
        assert list(local.map_unordered(_blas_and_threads, [0])) == [("1", "0", 1)]
        if (os.cpu_count() or 1) > 1:
            monkeypatch.setenv("OPENBLAS_NUM_THREADS", "2")  # kept: the environment's own value wins
            [(blas, _, unnamed)] = local.map_unordered(_blas_and_threads, [0])
            assert blas == "2" and unnamed > 1
            monkeypatch.delenv("OPENBLAS_NUM_THREADS")
    with RayExecutor(workers=1) as remote:
        blas, raster, _ = next(iter(remote.map_unordered(_blas_and_threads, [0])))
    assert (blas, raster) == ("1", "0")
