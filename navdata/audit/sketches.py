"""Fixed-size summaries of a stream, so that the audit's memory does not grow with the build it reads.

Each one is exact while what it has seen is small (a mini build, a test build) and switches to a standard sketch
with a stated error past its capacity:

- `HyperLogLog`: distinct count. Exact 64-bit hashes up to `SPARSE_LIMIT`, then 2^14 one-byte registers with
  Ertl's estimator (2017; no bias tables), relative standard error 1.04 / sqrt(2^14) = 0.81 %.
- `HeavyHitters`: the most frequent keys with their counts (Misra-Gries, batched). Exact while at most 2k keys were
  seen; past that each count is short of the true count by at most `error` <= N / (k + 1).
- `DistinctSample`: a uniform sample of k distinct keys (the k smallest hashes, bottom-k) with exact counts, which
  gives the distinct count (KMV, relative standard error 1 / sqrt(k - 2) = 0.78 % at k = 2^14; never above the
  number of keys added) and the share of additions whose key came more than once.
- `Distribution`: exact counts of values while at most `exact_values` distinct ones were seen, then fixed-width bins
  (quantiles to within half a bin); count, mean, min and max stay exact.

Hashes are blake2b, not Python's `hash`, so that the figures of a build are the same in every run.
"""

from __future__ import annotations

import hashlib
import heapq
import math
import statistics
from collections import Counter
from collections.abc import Hashable, Iterable, Sequence
from typing import Any

import numpy as np

HLL_PRECISION = 14  # 2^14 registers
HLL_ERROR = 1.04 / math.sqrt(1 << HLL_PRECISION)  # relative standard error of a dense estimate: 0.81 %
SPARSE_LIMIT = 1 << 16  # exact hashes held (8 bytes each, 512 KiB) before switching to registers
_Q = 64 - HLL_PRECISION  # hash bits left for the rank
DISTINCT_SAMPLE = 1 << 14  # distinct keys a DistinctSample holds
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_TOKEN_CACHE_LIMIT = 1 << 16


def hash64(text: str) -> int:
    """A well-mixed 64-bit hash that is the same in every process."""
    return int.from_bytes(hashlib.blake2b(text.encode(), digest_size=8).digest(), "little")


_tokens: dict[str, int] = {}


def token_hashes(tokens: Sequence[str]) -> np.ndarray:
    """hash64 of each token as uint64 (a bounded cache of the vocabulary makes it cheap)."""
    if len(_tokens) > _TOKEN_CACHE_LIMIT:
        _tokens.clear()
    out = np.empty(len(tokens), dtype=np.uint64)
    for i, token in enumerate(tokens):
        h = _tokens.get(token)
        if h is None:
            h = _tokens[token] = hash64(token)
        out[i] = h
    return out


def _mix(x: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser: every input bit moves every output bit."""
    x = x ^ (x >> np.uint64(30))
    x = x * np.uint64(0xBF58476D1CE4E5B9)
    x = x ^ (x >> np.uint64(27))
    x = x * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def ngram_hashes(tokens: np.ndarray, n: int) -> np.ndarray:
    """A 64-bit hash per n-gram (tokens i .. i + n - 1) from the tokens' hashes; empty when fewer than n tokens."""
    count = len(tokens) - n + 1
    if count <= 0:
        return np.empty(0, dtype=np.uint64)
    out = tokens[:count].copy()
    for j in range(1, n):
        out = _mix(out * _GOLDEN + tokens[j : j + count])
    return out


def _sigma(x: float) -> float:
    if x == 1.0:
        return math.inf
    y, z = 1.0, x
    while True:
        x *= x
        before = z
        z += x * y
        y += y
        if z == before:
            return z


def _tau(x: float) -> float:
    if x in (0.0, 1.0):
        return 0.0
    y, z = 1.0, 1.0 - x
    while True:
        x = math.sqrt(x)
        before = z
        y *= 0.5
        z -= (1.0 - x) ** 2 * y
        if z == before:
            return z / 3.0


class HyperLogLog:
    """Distinct count of a stream of 64-bit hashes: exact up to SPARSE_LIMIT distinct hashes, then HyperLogLog."""

    def __init__(self) -> None:
        self._sparse: np.ndarray | None = np.empty(0, dtype=np.uint64)  # sorted distinct hashes, until dense
        self._pending: list[np.ndarray] = []
        self._pending_size = 0
        self._registers = np.zeros(1 << HLL_PRECISION, dtype=np.uint8)

    @property
    def exact(self) -> bool:
        return self._sparse is not None

    def add(self, hashes: np.ndarray | Iterable[int]) -> None:
        hashes = np.asarray(hashes if isinstance(hashes, np.ndarray) else list(hashes), dtype=np.uint64)
        if self._sparse is None:
            self._add_dense(hashes)
            return
        self._pending.append(hashes)
        self._pending_size += len(hashes)
        if self._pending_size > SPARSE_LIMIT // 8:
            self._merge()

    def _merge(self) -> None:
        if self._sparse is None or not self._pending:
            return
        self._sparse = np.unique(np.concatenate([self._sparse, *self._pending]))
        self._pending, self._pending_size = [], 0
        if len(self._sparse) > SPARSE_LIMIT:
            sparse, self._sparse = self._sparse, None
            self._add_dense(sparse)

    def _add_dense(self, hashes: np.ndarray) -> None:
        index = (hashes >> np.uint64(_Q)).astype(np.intp)
        rest = (hashes & np.uint64((1 << _Q) - 1)).astype(np.float64)  # < 2^53: exact as a float
        rank = np.where(rest > 0, _Q + 1 - np.frexp(rest)[1], _Q + 1).astype(np.uint8)  # leading zeros + 1
        np.maximum.at(self._registers, index, rank)

    def count(self) -> int:
        """The number of distinct hashes added (an estimate once not `exact`)."""
        self._merge()
        if self._sparse is not None:
            return len(self._sparse)
        m = len(self._registers)
        c = np.bincount(self._registers, minlength=_Q + 2)
        z = m * _tau(1.0 - c[_Q + 1] / m)
        for k in range(_Q, 0, -1):
            z = 0.5 * (z + c[k])
        z += m * _sigma(c[0] / m)
        return round(m * m / (2.0 * math.log(2.0)) / z)


class HeavyHitters:
    """The most frequent keys of a stream (Misra-Gries with `capacity` counters, batched: up to 2 x capacity are
    held, then cut back to `capacity` by taking the (capacity + 1)-th largest count off every one). A reported
    count is at most `error` short of the true one, and `error` <= N / (capacity + 1); while no cut has happened
    (`exact`) the counts are the true ones."""

    def __init__(self, capacity: int = 4096) -> None:
        self.capacity = capacity
        self.counts: dict[Hashable, int] = {}
        self.total = 0
        self.error = 0

    @property
    def exact(self) -> bool:
        return self.error == 0

    def add(self, key: Hashable, n: int = 1) -> None:
        self.total += n
        self.counts[key] = self.counts.get(key, 0) + n
        if len(self.counts) > 2 * self.capacity:
            cut = sorted(self.counts.values(), reverse=True)[self.capacity]
            self.error += cut
            self.counts = {k: c - cut for k, c in self.counts.items() if c > cut}

    def most_common(self, n: int) -> list[tuple[Hashable, int]]:
        """The n keys with the largest counts, largest first (ties in first-seen order, as Counter does)."""
        return Counter(self.counts).most_common(n)


class DistinctSample:
    """The k distinct keys of smallest hash (a uniform sample of the distinct keys) with exact counts: a key
    whose hash is among the k smallest at the end was held from its first occurrence on. Exact while at most k
    distinct keys were seen."""

    def __init__(self, k: int = DISTINCT_SAMPLE) -> None:
        self.k = k
        self.n = 0  # keys added, repeats included: no estimate may exceed it
        self.counts: dict[int, int] = {}
        self._heap: list[int] = []  # -hash of each held key: the largest held hash on top
        self.exact = True

    def add(self, h: int) -> None:
        self.n += 1
        if h in self.counts:
            self.counts[h] += 1
        elif len(self.counts) < self.k:
            self.counts[h] = 1
            heapq.heappush(self._heap, -h)
        elif h < -self._heap[0]:
            del self.counts[-heapq.heapreplace(self._heap, -h)]
            self.counts[h] = 1
            self.exact = False
        else:
            self.exact = False

    def distinct(self) -> int:
        """Distinct keys seen (KMV estimate (k - 1) / largest held hash, once not exact)."""
        if self.exact:
            return len(self.counts)
        return min(self.n, round((self.k - 1) * 2.0**64 / -self._heap[0]))

    def repeated_share(self) -> float:
        """The share of added keys whose key was added more than once: over the held keys' exact counts, a ratio
        estimate from a uniform sample of distinct keys once not exact (standard error of the order of
        sqrt(p (1 - p) / k), 0.4 percentage points at k = 2^14), so the distinct count's error does not enter it."""
        total = sum(self.counts.values())
        return sum(c for c in self.counts.values() if c > 1) / total if total else 0.0


class Distribution:
    """Count, mean, min, max and quantiles of a stream of numbers: exact while at most `exact_values` distinct
    values were seen, then counted in bins `width` wide (quantiles to within width / 2)."""

    def __init__(self, width: float, exact_values: int = 4096) -> None:
        self.width, self.exact_values = width, exact_values
        self.counts: Counter[float] = Counter()
        self.binned = False
        self.n, self.total = 0, 0.0
        self.lo, self.hi = math.inf, -math.inf

    def add(self, value: float) -> None:
        self.n += 1
        self.total += value
        self.lo, self.hi = min(self.lo, value), max(self.hi, value)
        self.counts[self._key(value)] += 1
        if not self.binned and len(self.counts) > self.exact_values:
            self.binned = True
            exact, self.counts = self.counts, Counter()
            for v, c in exact.items():
                self.counts[self._key(v)] += c

    def _key(self, value: float) -> float:
        return round(value / self.width) * self.width if self.binned else value

    def items(self) -> list[tuple[float, int]]:
        """(value or bin centre, count), in increasing order."""
        return sorted(self.counts.items())

    def _at(self, rank: int, items: list[tuple[float, int]]) -> float:
        """The value at 0-based `rank` in sorted order."""
        seen = 0
        for value, c in items:
            seen += c
            if seen > rank:
                return float(value)
        return float(items[-1][0])

    def stats(self) -> dict[str, Any]:
        """As statistics over the values themselves: count, mean, median, nearest-rank p5 and p95, min, max
        (with `resolution` when the quantiles are bin centres)."""
        if not self.n:
            return {"count": 0}
        items = self.items()

        def pct(p: float) -> float:
            return self._at(min(self.n - 1, max(0, math.ceil(p / 100 * self.n) - 1)), items)

        half = self.n // 2
        median = self._at(half, items) if self.n % 2 else statistics.fmean(
            (self._at(half - 1, items), self._at(half, items)))
        out = {"count": self.n, "mean": self.total / self.n, "median": median, "p5": pct(5), "p95": pct(95),
               "min": float(self.lo), "max": float(self.hi)}
        return out | ({"resolution": self.width} if self.binned else {})


class Reservoir:
    """A seeded uniform sample of at most `k` items of a stream: the k of smallest priority hash64(seed, key), so
    that two streams holding the same keys sample the same ones."""

    def __init__(self, k: int, seed: str = "audit") -> None:
        self.k, self.seed = k, seed
        self._heap: list[tuple[int, int, Any]] = []  # (-priority, arrival, item): the largest priority on top
        self._arrivals = 0

    def add(self, key: str, item: Any) -> None:
        priority = hash64(f"{self.seed}:{key}")
        self._arrivals += 1
        entry = (-priority, self._arrivals, item)
        if len(self._heap) < self.k:
            heapq.heappush(self._heap, entry)
        elif -priority > self._heap[0][0]:
            heapq.heapreplace(self._heap, entry)

    def items(self) -> list[Any]:
        """The sampled items in arrival order."""
        return [item for _, _, item in sorted(self._heap, key=lambda e: e[1])]
