"""The audit's fixed-size sketches: exact while small, within their stated error bounds past capacity."""

from __future__ import annotations

import random
import statistics
from collections import Counter

import numpy as np
import pytest

from navdata.audit import sketches as sk


def test_hyperloglog_is_exact_while_sparse_and_within_its_bound_at_200k() -> None:
    small = sk.HyperLogLog()
    for k in range(3):  # repeats do not count
        small.add([sk.hash64(f"item {i}") for i in range(1000 * (k + 1))])
    assert small.exact and small.count() == 3000
    big = sk.HyperLogLog()
    for start in range(0, 200_000, 10_000):
        big.add([sk.hash64(f"item {i}") for i in range(start, start + 10_000)])
        big.add([sk.hash64(f"item {i}") for i in range(start, start + 500)])  # seen again
    count = big.count()
    assert not big.exact and sk.SPARSE_LIMIT < 200_000
    assert abs(count - 200_000) / 200_000 < 3 * sk.HLL_ERROR  # three standard errors: 2.4 %
    assert count != 200_000  # an estimate, not a set in disguise


def test_ngram_hashes_tell_ngrams_apart_like_tuples() -> None:
    tokens = ["a", "b", "a", "b", "c", "a", "b"]
    h = sk.token_hashes(tokens)
    for n in (1, 2, 3):
        grams = [tuple(tokens[i : i + n]) for i in range(len(tokens) - n + 1)]
        assert len(set(sk.ngram_hashes(h, n).tolist())) == len(set(grams))
    assert len(sk.ngram_hashes(h[:2], 3)) == 0


def test_heavy_hitters_find_the_true_top_of_a_skewed_stream() -> None:
    rng = random.Random(0)
    stream = [min(int(rng.paretovariate(1.1)), 50_000) for _ in range(200_000)]  # Zipf-like, long tail
    truth = Counter(stream)
    hh = sk.HeavyHitters(capacity=256)
    for key in stream:
        hh.add(key)
    assert not hh.exact and hh.error <= len(stream) / 257
    top = hh.most_common(20)
    assert [k for k, _ in top] == [k for k, _ in truth.most_common(20)]
    for key, count in top:
        assert count <= truth[key] <= count + hh.error
    exact = sk.HeavyHitters(capacity=256)
    for key in "abracadabra":
        exact.add(key)
    assert exact.exact and exact.most_common(2) == [("a", 5), ("b", 2)]


def test_distinct_sample_counts_repeats() -> None:
    small = sk.DistinctSample(k=100)
    for key in [1, 2, 2, 3, 3, 3]:
        small.add(sk.hash64(str(key)))
    assert small.exact and (small.distinct(), small.repeated_share()) == (3, 5 / 6)
    big = sk.DistinctSample(k=4096)
    for i in range(50_000):  # 50k keys, every third one seen twice: 33,334 of 66,667 additions repeat a key
        for _ in range(1 + (i % 3 == 0)):
            big.add(sk.hash64(f"text {i}"))
    assert not big.exact
    assert big.distinct() == pytest.approx(50_000, rel=3 / (4096 - 2) ** 0.5)
    # the ratio estimate's standard error here: 2 / (1 + 1/3)^2 x sqrt(1/3 x 2/3 / k) = 0.0083; three of them
    assert abs(big.repeated_share() - 33_334 / 66_667) < 3 * 0.0083


def test_distribution_is_exact_then_binned() -> None:
    values = [3, 1, 4, 1, 5, 9, 2, 6]
    d = sk.Distribution(1.0)
    for v in values:
        d.add(v)
    s = d.stats()
    assert s["median"] == statistics.median(values) and s["mean"] == statistics.fmean(values)
    assert (s["min"], s["max"], s["count"]) == (1, 9, 8) and "resolution" not in s
    rng = np.random.default_rng(0)
    many = rng.uniform(0, 10, 20_000)
    d = sk.Distribution(0.01, exact_values=1000)
    for v in many:
        d.add(float(v))
    s = d.stats()
    assert s["resolution"] == 0.01 and abs(s["median"] - float(np.median(many))) <= 0.005 + 1e-9
    assert s["max"] == float(many.max()) and s["mean"] == pytest.approx(float(many.mean()))


def test_reservoir_is_seeded_and_picks_the_same_keys_in_two_streams() -> None:
    a, b = sk.Reservoir(5), sk.Reservoir(5)
    for i in range(1000):
        a.add(f"s{i}", i)
    for i in reversed(range(1000)):
        b.add(f"s{i}", i)
    assert sorted(a.items()) == sorted(b.items()) and len(a.items()) == 5


def test_audit_text_figures_past_the_exact_limits_stay_within_their_bounds() -> None:
    """A corpus past the sparse limit: distinct-n and the top skeletons against an exact recount."""
    from navdata.audit.dataset import distinct_n, words
    from navdata.audit.text import SKELETON_CAPACITY, skeleton, skeleton_figures
    from navdata.audit.text import sentences as sentences_of

    rng = random.Random(1)
    vocabulary = [f"w{i}" for i in range(3000)]
    texts = [" ".join(rng.choice(vocabulary) for _ in range(30)) for _ in range(4000)]  # ~116k distinct bigrams
    for n in (2, 3):
        grams = [tuple(t[i : i + n]) for t in map(words, texts) for i in range(len(t) - n + 1)]
        exact = len(set(grams)) / len(grams)
        assert len(set(grams)) > sk.SPARSE_LIMIT
        assert distinct_n(texts, n) == pytest.approx(exact, rel=3 * sk.HLL_ERROR)
    def name(k: int) -> str:  # letters only: numbers would become NUM in the skeleton
        return "".join("abcdefghijklmnopqrstuvwxyz"[int(d)] for d in str(k))

    common = [f"I go {name(k)} now." for k in range(20)]  # 20 frequent shapes among 5 x capacity rare ones
    sentences = [rng.choice(common) if rng.random() < 0.5 else f"Rare shape q{name(k)}."
                 for k in range(10 * SKELETON_CAPACITY)]
    texts = [" ".join(sentences[i : i + 4]) for i in range(0, len(sentences), 4)]
    figures = skeleton_figures(texts)
    counts = Counter(skeleton(s) for t in texts for s in sentences_of(t))
    assert not figures["exact"] and figures["sentences"] == sum(counts.values())
    true_share = sum(c for _, c in counts.most_common(20)) / figures["sentences"]
    bound = 20 * figures["count_error"] / figures["sentences"]
    assert true_share - bound <= figures["top_share"] <= true_share
    assert figures["skeletons"] == pytest.approx(len(counts), rel=3 * sk.HLL_ERROR)
