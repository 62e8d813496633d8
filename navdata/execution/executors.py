"""Executors run work units: in this process, in local worker processes (spawned, headless GL), or as tasks on
a Ray cluster.

Every executor is a context manager whose `map_unordered(fn, items)` yields results as units finish, with a
bounded number of units in flight so memory does not grow with the dataset. All of them tell two kinds of
failure apart:
- infrastructure (a worker process died, a node was lost): the unit runs again, at most `max_retries` times;
  a unit is idempotent (atomic part files, marker last), so running it again never duplicates anything;
- application (the unit raised: a bug, a recipe the simulator rejects): never retried; the executor stops and
  raises `UnitFailed` once, with the unit's traceback.

Executors know nothing of what a unit does; a model-backed annotator's actor pool is `navdata.execution.annotator_pool`.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import multiprocessing
import os
import re
import shutil
import socket
import tempfile
import traceback
from collections import Counter, deque
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Protocol, TypeVar

Item = TypeVar("Item")
Result = TypeVar("Result")

EXECUTORS = ("local", "ray")
MAX_RETRIES = 3  # runs of a unit after the first that infrastructure failures may cost


class UnitFailed(Exception):
    """A unit raised (an application error): not retried, the build stops."""

    def __init__(self, item: Any, error: BaseException, traceback_text: str) -> None:
        super().__init__(error_summary(error))
        self.item, self.summary, self.traceback_text = item, error_summary(error), traceback_text
        # a full disk or a read-only folder is not a bug in the unit: the build reports it as such
        self.os_errno = error.errno if isinstance(error, OSError) else None


class WorkersLost(Exception):
    """The workers running a unit died more often than the retry budget allows (an infrastructure failure)."""

    def __init__(self, item: Any, summary: str) -> None:
        super().__init__(summary)
        self.item = item


class ExecutorUnavailable(Exception):
    """The executor cannot run the build as asked (no cluster at the address, not enough GPUs): one line."""


class Executor(Protocol):
    def __enter__(self) -> Executor: ...

    def __exit__(self, *exc_info: object) -> None: ...

    def map_unordered(self, fn: Callable[[Item], Result], items: Sequence[Item]) -> Iterator[Result]: ...

    def describe(self) -> dict[str, Any]:
        """What ran the build, for the manifest's timings."""
        ...


def error_summary(error: BaseException) -> str:
    """`Type: first line of the message`."""
    lines = str(error).strip().splitlines()
    return f"{type(error).__name__}: {lines[0]}" if lines else type(error).__name__


class _InProcess:
    """What the executors on this machine share: no setup, no served annotator."""

    workers = 1

    def __enter__(self) -> _InProcess:
        return self

    def __exit__(self, *exc_info: object) -> None:
        return None

    def describe(self) -> dict[str, Any]:
        return {"kind": "local", "workers": self.workers}


class InlineExecutor(_InProcess):
    def map_unordered(self, fn: Callable[[Item], Result], items: Sequence[Item]) -> Iterator[Result]:
        for item in items:
            try:
                result = fn(item)
            except Exception as error:
                raise UnitFailed(item, error, traceback.format_exc()) from error
            yield result


class LocalProcessExecutor(_InProcess):
    """`workers` spawned processes; at most 2 x workers units are in flight, so memory stays bounded.

    A worker that dies breaks the whole process pool and concurrent.futures cannot tell which unit it was running,
    so every unit then in flight is charged one attempt and resubmitted to a fresh pool.
    """

    def __init__(self, workers: int, max_retries: int = MAX_RETRIES) -> None:
        self.workers, self.max_retries = workers, max_retries

    def map_unordered(self, fn: Callable[[Item], Result], items: Sequence[Item]) -> Iterator[Result]:
        pending: deque[tuple[int, Item]] = deque(enumerate(items))
        attempts: Counter[int] = Counter()
        context = multiprocessing.get_context("spawn")
        while pending:
            pool = ProcessPoolExecutor(self.workers, mp_context=context, initializer=_init_worker,
                                       initargs=(os.getpid(),))
            running: dict[Future[Result], tuple[int, Item]] = {}
            broken = finished = False
            try:
                while running or (pending and not broken):
                    while pending and not broken and len(running) < 2 * self.workers:
                        index, item = pending.popleft()
                        try:
                            running[pool.submit(fn, item)] = (index, item)
                        except BrokenProcessPool:
                            pending.appendleft((index, item))  # never started: no attempt charged
                            broken = True
                    if not running:
                        break
                    done, _ = wait(running, return_when=FIRST_COMPLETED)
                    for future in done:
                        index, item = running.pop(future)
                        try:
                            result = future.result()
                        except BrokenProcessPool as error:
                            broken = True
                            attempts[index] += 1
                            if attempts[index] > self.max_retries:
                                raise WorkersLost(item, f"a worker process died under it {attempts[index]} times "
                                                        f"({error_summary(error)})") from None
                            pending.appendleft((index, item))
                        except Exception as error:
                            raise UnitFailed(item, error, _remote_traceback(error)) from None
                        else:
                            yield result
                finished = True
            finally:
                if not finished:  # stopped early (an error, Ctrl-C, the consumer gave up): no unit runs on
                    for process in list(getattr(pool, "_processes", {}).values()):  # the pool's live workers
                        process.kill()
                pool.shutdown(wait=True, cancel_futures=True)


def _remote_traceback(error: BaseException) -> str:
    """The worker-side traceback concurrent.futures attaches to an exception raised in a worker process."""
    remote = getattr(error.__cause__, "tb", None)
    return remote if isinstance(remote, str) else "".join(traceback.format_exception(error))


def _init_worker(driver_pid: int) -> None:
    """Worker initializer: die with the driver (a killed build leaves no worker writing into its output), and
    headless GL rasterized on the rendering thread and one BLAS thread (imports sim, which imports no MuJoCo and no
    numpy yet)."""
    die_with_parent(driver_pid)
    from sim.gl import RASTER_THREADS, configure

    configure(threads=RASTER_THREADS)


def die_with_parent(parent_pid: int) -> None:
    """Ask Linux to SIGKILL this process when its parent dies (PR_SET_PDEATHSIG); exit now if it already has."""
    import ctypes
    import signal

    pr_set_pdeathsig = 1
    with contextlib.suppress(OSError, AttributeError):  # not Linux: no parent-death signal to ask for
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(signal.SIGKILL), 0, 0, 0)
    if os.getppid() != parent_pid:
        os._exit(1)


def worker_env() -> dict[str, str]:
    """Environment of every Ray worker: headless GL, llvmpipe rasterizing on the rendering thread, one BLAS thread."""
    from sim.gl import render_env

    return render_env()


_ANSI = re.compile(r"\x1b\[[0-9;]*m")


class RayExecutor:
    """Work units as Ray tasks, one CPU each; at most `workers` units in flight (default: the cluster's CPUs).

    With no address (and no RAY_ADDRESS) it starts a local cluster of `workers` CPUs for the build and stops it
    afterwards; with one (`auto`, `HOST:PORT`) it joins that cluster and leaves it running. A process that was
    already connected (`ray.init` called before) keeps its connection. Ray retries a task whose worker or node
    died (`max_retries`); exceptions raised by the unit are not retried (`retry_exceptions=False`).
    """

    def __init__(self, workers: int | None = None, address: str | None = None,
                 max_retries: int = MAX_RETRIES) -> None:
        self.workers, self.max_retries = workers, max_retries
        self.address = address or os.environ.get("RAY_ADDRESS") or None
        self._connected_here = False
        self._temp_dir: str | None = None

    def __enter__(self) -> RayExecutor:
        import ray

        if not ray.is_initialized():
            try:
                if self.address is None:
                    # a short private path: Ray's socket paths must stay under the 107-byte limit
                    self._temp_dir = tempfile.mkdtemp(prefix="navdata-ray-")
                    ray.init(num_cpus=self.workers, include_dashboard=False, logging_level=logging.WARNING,
                             _temp_dir=self._temp_dir)
                else:
                    _check_reachable(self.address)  # Ray itself would retry an unreachable address for ever
                    ray.init(address=self.address, logging_level=logging.WARNING)
            except (ConnectionError, RuntimeError, ValueError) as error:
                self._remove_temp_dir()
                where = f"at {self.address}" if self.address else "locally"
                raise ExecutorUnavailable(f"ray: cannot start or reach a cluster {where}: "
                                          f"{error_summary(error)}") from None
            self._connected_here = True
        if self.workers is None:
            self.workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
        return self

    def __exit__(self, *exc_info: object) -> None:
        import ray

        if self._connected_here:
            ray.shutdown()
            self._connected_here = False
        self._remove_temp_dir()

    def _remove_temp_dir(self) -> None:
        if self._temp_dir is not None:
            shutil.rmtree(self._temp_dir, ignore_errors=True)
            self._temp_dir = None

    def map_unordered(self, fn: Callable[[Item], Result], items: Sequence[Item]) -> Iterator[Result]:
        import ray
        from ray.exceptions import RayError, RayTaskError

        remote = ray.remote(num_cpus=1, max_retries=self.max_retries, retry_exceptions=False,
                            runtime_env={"env_vars": worker_env()})(fn)
        queue = iter(items)
        running = {remote.remote(item): item for item in itertools.islice(queue, self.workers)}
        try:
            while running:
                (ref,), _ = ray.wait(list(running), num_returns=1)
                item = running.pop(ref)
                try:
                    result = ray.get(ref)
                except RayTaskError as error:
                    cause = innermost_error(error)
                    if isinstance(cause, RayError):  # e.g. an actor the unit called died under it
                        raise WorkersLost(item, error_summary(cause)) from None
                    raise UnitFailed(item, cause, _ANSI.sub("", str(error))) from None
                except RayError as error:
                    raise WorkersLost(item, f"{error_summary(error)} (Ray retried it {self.max_retries} times)") \
                        from None
                for next_item in itertools.islice(queue, 1):
                    running[remote.remote(next_item)] = next_item
                yield result
        finally:
            _abandon(list(running))

    def describe(self) -> dict[str, Any]:
        return {"kind": "ray", "workers": self.workers, "address": self.address or "local"}


def _check_reachable(address: str) -> None:
    """Raise ConnectionError unless something listens at a `HOST:PORT` address (`auto` and `ray://` pass)."""
    host, _, port = address.rpartition(":")
    if address == "auto" or "://" in address or not port.isdigit():
        return
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except OSError as error:
        raise ConnectionError(f"nothing answers at {address} ({error.strerror or error})") from None


def innermost_error(error: BaseException) -> BaseException:
    """The exception a chain of Ray task errors (a unit calling an actor that raised) started from."""
    from ray.exceptions import RayTaskError

    while isinstance(error, RayTaskError) and error.cause is not None:
        error = error.cause
    return error


def _abandon(refs: list[Any]) -> None:
    """Cancel the units still in flight and collect their outcomes, so Ray does not print them as unhandled."""
    import ray

    for ref in refs:
        ray.cancel(ref)
    for ref in refs:
        with contextlib.suppress(Exception):
            ray.get(ref, timeout=30)


def make_executor(workers: int | None = 1, kind: str = "local", address: str | None = None) -> Executor:
    """`local`: this process (1 worker) or spawned processes; `ray`: a Ray cluster (None workers: all its CPUs)."""
    if kind == "ray":
        return RayExecutor(workers, address)
    if kind != "local":
        raise ValueError(f"unknown executor {kind!r} (known: {', '.join(EXECUTORS)})")
    workers = workers or 1
    return InlineExecutor() if workers <= 1 else LocalProcessExecutor(workers)
