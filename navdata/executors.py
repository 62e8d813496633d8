"""Executors run work units: in this process, or in local worker processes (spawned, headless GL).

An executor is anything with `map_unordered(fn, items)` yielding results as units finish; a Ray executor
(a later issue) plugs in here.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Protocol, TypeVar

from navdata.headless import configure_headless_rendering

Item = TypeVar("Item")
Result = TypeVar("Result")


class Executor(Protocol):
    def map_unordered(self, fn: Callable[[Item], Result], items: Sequence[Item]) -> Iterator[Result]: ...


class InlineExecutor:
    def map_unordered(self, fn: Callable[[Item], Result], items: Sequence[Item]) -> Iterator[Result]:
        for item in items:
            yield fn(item)


class LocalProcessExecutor:
    """`workers` spawned processes; at most 2 x workers units are in flight, so memory stays bounded."""

    def __init__(self, workers: int) -> None:
        self.workers = workers

    def map_unordered(self, fn: Callable[[Item], Result], items: Sequence[Item]) -> Iterator[Result]:
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(self.workers, mp_context=context, initializer=configure_headless_rendering) as pool:
            queue = iter(items)
            running = set()
            for item in queue:
                running.add(pool.submit(fn, item))
                if len(running) >= 2 * self.workers:
                    break
            while running:
                done, running = wait(running, return_when=FIRST_COMPLETED)
                for future in done:
                    yield future.result()
                    next_item = next(queue, None)
                    if next_item is not None:
                        running.add(pool.submit(fn, next_item))


def make_executor(workers: int) -> Executor:
    return InlineExecutor() if workers <= 1 else LocalProcessExecutor(workers)
