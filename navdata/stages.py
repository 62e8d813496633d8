"""Pipeline stages. Each block takes an iterator and yields records, and keeps its own counters.

Counters follow one rule for every block: total = forwarded + dropped, with dropped split by reason.
Steps are never dropped; annotations are (their step stays in its episode, marked and not a CoT target).
"""

from __future__ import annotations

import hashlib
import itertools
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field

from annotators import Annotator, annotator_class, annotator_names
from annotators.parse import parse_response
from annotators.prompt import MAX_HISTORY_FRAMES
from annotators.records import AnnotationRequest, expert_manoeuvre
from filters import Annotation, Filter, Verdict
from navdata.recipe import ThinkSpec
from navdata.records import EpisodeSamples, StepSample, sample_id_of
from navdata.think import NO_SIM_FACTS, ThinkBudget, select_think_steps
from sim.records import Episode


@dataclass
class Counters:
    total: int = 0
    forwarded: int = 0
    dropped_by_reason: Counter[str] = field(default_factory=Counter)
    extra: Counter[str] = field(default_factory=Counter)  # block-specific tallies, e.g. selected steps

    def forward(self, n: int = 1) -> None:
        self.total += n
        self.forwarded += n

    def drop(self, reason: str) -> None:
        self.total += 1
        self.dropped_by_reason[reason] += 1

    @property
    def dropped(self) -> int:
        return sum(self.dropped_by_reason.values())

    def as_dict(self) -> dict[str, int]:
        out = {"total": self.total, "forwarded": self.forwarded, "dropped": self.dropped}
        out |= {f"dropped_{r}": n for r, n in sorted(self.dropped_by_reason.items())}
        return out | dict(sorted(self.extra.items()))

    @classmethod
    def from_dict(cls, data: dict[str, int]) -> Counters:
        counters = cls(total=data["total"], forwarded=data["forwarded"])
        for key, value in data.items():
            if key.startswith("dropped_"):
                counters.dropped_by_reason[key.removeprefix("dropped_")] = value
            elif key not in ("total", "forwarded", "dropped"):
                counters.extra[key] = value
        return counters

    def add(self, other: Counters) -> None:
        self.total += other.total
        self.forwarded += other.forwarded
        self.dropped_by_reason.update(other.dropped_by_reason)
        self.extra.update(other.extra)


class StepExpansion:
    """Episodes -> per-step samples with stable ids and the expert's next manoeuvre."""

    name = "steps"

    def __init__(self) -> None:
        self.counters = Counters()

    def run(self, episodes: Iterable[Episode]) -> Iterator[EpisodeSamples]:
        for episode in episodes:
            samples = [
                StepSample(sample_id_of(episode.episode_id, s.index), s, expert_manoeuvre(s.trajectory, s.stop))
                for s in episode.steps
            ]
            self.counters.forward(len(samples))
            self.counters.extra["episodes"] += 1
            yield EpisodeSamples(episode, samples)


class ThinkSelection:
    name = "think_selection"

    def __init__(self, spec: ThinkSpec, seed: int) -> None:
        self.spec, self.seed = spec, seed
        self.budget = ThinkBudget(spec.target_ratio)  # one account per block, i.e. per work unit
        self.counters = Counters()

    def run(self, episodes: Iterable[EpisodeSamples]) -> Iterator[EpisodeSamples]:
        for item in episodes:
            episode = item.episode
            choices = select_think_steps(episode.steps, episode.task, episode.episode_id, self.spec, self.seed,
                                         sim_facts=episode.info.get("facts") != NO_SIM_FACTS, budget=self.budget)
            # the per-episode think ratio's distribution, in 5-point bins (the manifest sums them over units)
            low = min(19, int(20 * sum(c.selected for c in choices) / len(choices))) * 5
            self.counters.extra[f"episode_ratio_{low:02d}_{low + 5:02d}"] += 1
            for sample, choice in zip(item.samples, choices, strict=True):
                sample.think, sample.triggers = choice.selected, choice.triggers
                self.counters.extra["selected"] += choice.selected
                self.counters.extra.update(f"trigger_{t}" for t in choice.triggers)
                self.counters.extra.update(f"fired_{t}" for t in choice.fired)
            self.counters.forward(len(item.samples))
            yield item


class AnnotationBlock:
    """Requests -> annotations (request, raw response, parse), in annotator batches."""

    name = "annotation"

    def __init__(self, annotator: Annotator) -> None:
        self.annotator = annotator
        self.counters = Counters()

    def run(self, requests: Sequence[AnnotationRequest]) -> Iterator[Annotation]:
        responses = self.annotator.annotate(requests)
        if [r.request_id for r in responses] != [r.request_id for r in requests]:
            raise RuntimeError(f"annotator {self.annotator.identity.name} answered out of order or incompletely")
        for request, response in zip(requests, responses, strict=True):
            self.counters.forward()
            self.counters.extra["annotator_errors"] += response.error is not None
            if response.error is not None:
                self.counters.extra[f"annotator_error_{response.error}"] += 1
            yield Annotation(request, response, parse_response(response.text if response.error is None else ""))


class FilterBlock:
    """One filter as a block: kept annotations are forwarded, drops go to the drop sink with their verdict."""

    def __init__(self, judge: Filter, on_drop: Callable[[Annotation, Verdict], None]) -> None:
        self.judge, self.on_drop = judge, on_drop
        self.name = f"filter:{judge.name}"
        self.counters = Counters()

    def run(self, annotations: Iterable[Annotation]) -> Iterator[Annotation]:
        for annotation in annotations:
            verdict = self.judge.judge(annotation)
            if verdict.keep:
                self.counters.forward()
                yield annotation
            else:
                self.counters.drop(verdict.reason or "unspecified")
                self.on_drop(annotation, verdict)


class MemoryBlock:
    """Kept summaries -> the episode's linguistic memory, as `[step k] summary` entries in step order.

    `by="step"`: the last `max_entries` kept summaries (first in, first out). `by="room"`: one entry per room, the
    latest kept summary written in it (a revisit replaces the room's entry), so what was found or ruled out in a room
    stays while the robot is elsewhere; `max_entries` rooms at most, the least recently updated dropped first.
    """

    name = "memory"
    LAYOUTS = ("step", "room")

    def __init__(self, max_entries: int, by: str = "step") -> None:
        if by not in self.LAYOUTS:
            raise ValueError(f"memory: by must be one of {self.LAYOUTS}, not {by!r}")
        self.max_entries, self.by = max_entries, by
        self.counters = Counters()
        self._entries: dict[str, list[tuple[int, str, str]]] = {}

    def run(self, annotations: Iterable[Annotation]) -> Iterator[Annotation]:
        for annotation in annotations:
            request = annotation.request
            self._entries.setdefault(request.episode_id, []).append(
                (request.step, request.facts.room_id, annotation.parsed.summary or ""))
            self.counters.forward()
            yield annotation

    def memory_before(self, episode_id: str, step: int) -> str:
        earlier = [e for e in self._entries.get(episode_id, []) if e[0] < step]
        if self.by == "room":
            latest = {room: (k, room, text) for k, room, text in earlier}  # later summaries replace earlier ones
            earlier = sorted(latest.values())
        return " ".join(f"[step {k}] {text}" for k, _, text in earlier[-self.max_entries :])

    def forget(self, episode_id: str) -> None:
        self._entries.pop(episode_id, None)


def _categories_seen_before(episode: Episode) -> list[tuple[str, ...]]:
    """For each step, the categories visible at any earlier step of the episode, in order of first sight."""
    seen: dict[str, None] = {}
    prefixes = []
    for step in episode.steps:
        prefixes.append(tuple(seen))
        seen.update(dict.fromkeys(v.category for v in step.facts.visible))
    return prefixes


def memory_layout(annotator: Annotator) -> str:
    """An annotator class whose summaries each describe one room (privileged_v2) declares `memory_by = "room"`;
    looked up by the identity's registered name, so a pooled or cached annotator keeps its layout."""
    name = annotator.identity.name
    return getattr(annotator_class(name), "memory_by", "step") if name in annotator_names() else "step"


def request_seed(seed: int, sample_id: str) -> int:
    return int.from_bytes(hashlib.sha256(f"{seed}/{sample_id}".encode()).digest()[:8], "big")


class Labeling:
    """Annotation -> filters -> linguistic memory for the selected steps of a window of episodes.

    An episode's requests go in step order, because each prompt carries the memory built from the summaries
    kept so far; a round sends the next selected step of every episode in the window as one annotator batch.
    """

    def __init__(
        self,
        annotator: Annotator,
        filters: Sequence[Filter],
        memory_entries: int,
        window: int,
        seed: int,
        on_drop: Callable[[Annotation, Verdict], None],
    ) -> None:
        self.annotation = AnnotationBlock(annotator)
        self.filters = [FilterBlock(f, self._drop) for f in filters]
        self.memory = MemoryBlock(memory_entries, memory_layout(annotator))
        self.window, self.seed, self.on_drop = window, seed, on_drop
        self.label = annotator.identity.label
        self._dropped: dict[str, Verdict] = {}

    def blocks(self) -> list[AnnotationBlock | FilterBlock | MemoryBlock]:
        return [self.annotation, *self.filters, self.memory]

    def _drop(self, annotation: Annotation, verdict: Verdict) -> None:
        self._dropped[annotation.request.request_id] = verdict
        self.on_drop(annotation, verdict)

    def run(self, episodes: Iterable[EpisodeSamples]) -> Iterator[EpisodeSamples]:
        iterator = iter(episodes)
        while window := list(itertools.islice(iterator, self.window)):
            self._label(window)
            yield from window

    def _request(self, item: EpisodeSamples, index: int, seen_before: tuple[str, ...]) -> AnnotationRequest:
        episode, sample = item.episode, item.samples[index]
        step = sample.step
        frames = tuple(s.rgb for s in episode.steps[max(0, index + 1 - MAX_HISTORY_FRAMES) : index + 1])
        memory = self.memory.memory_before(episode.episode_id, step.index)
        goal_image = episode.goal.goal_image
        return AnnotationRequest(
            request_id=sample.sample_id,
            episode_id=episode.episode_id,
            step=step.index,
            task=episode.task,
            instruction=episode.instruction,
            goal_category=episode.goal.category,
            goal_description=episode.goal.description,
            frames=frames,
            goal_image=goal_image,
            memory=memory,
            trajectory=step.trajectory,
            manoeuvre=sample.manoeuvre,
            stop=step.stop,
            facts=step.facts,
            seen_before=seen_before,
            seed=request_seed(self.seed, sample.sample_id),
            goal_instance_ids=episode.goal.instance_ids,
        )

    def _label(self, window: list[EpisodeSamples]) -> None:
        pending = [[i for i, s in enumerate(item.samples) if s.think] for item in window]
        seen = [_categories_seen_before(item.episode) for item in window]
        by_id = {s.sample_id: s for item in window for s in item.samples}
        while any(pending):
            requests = []
            for item, todo, seen_before in zip(window, pending, seen, strict=True):
                if todo:
                    index = todo.pop(0)
                    requests.append(self._request(item, index, seen_before[index]))
            stream: Iterable[Annotation] = self.annotation.run(requests)
            for block in self.filters:
                stream = block.run(stream)
            kept = {a.request.request_id: a.parsed for a in self.memory.run(stream)}
            for request in requests:
                sample = by_id[request.request_id]
                if request.request_id in kept:
                    sample.cot, sample.summary = kept[request.request_id].think, kept[request.request_id].summary
                    sample.annotator = self.label
                else:
                    sample.think = False
                    sample.cot_dropped_reason = self._dropped.pop(request.request_id).reason or "unspecified"
        for item in window:
            for sample in item.samples:
                sample.memory = self.memory.memory_before(item.episode.episode_id, sample.step.index)
            self.memory.forget(item.episode.episode_id)
